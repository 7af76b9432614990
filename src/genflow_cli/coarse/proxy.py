"""A light stand-in of an object for the coarse stage's renders.

The coarse stage renders 2M = 208 hypotheses per detection at 128 x 128, where the CPU rasteriser's
cost grows with the triangles (LM-O's scanned models have up to 45k); silhouettes and edges at that
size look the same with a few thousand. Quadric decimation (trimesh + fast-simplification) keeps the
shape; colours come from each new vertex's nearest original vertex. Textured models are left whole:
decimation merges vertices across texture seams, and the smeared texture misleads the scorer (a
rendered test scene's pose was lost that way).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..io.meshes import ObjectModel

def coarse_proxy(model: ObjectModel, max_faces: int) -> ObjectModel:
    """The model with at most `max_faces` triangles (itself when it has no more, or is textured)."""
    if len(model.faces) <= max_faces or model.is_textured:
        return model
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False).simplify_quadric_decimation(face_count=max_faces)
    vertices = np.asarray(mesh.vertices, np.float32)
    _, nearest = cKDTree(model.vertices).query(vertices)
    return replace(
        model,
        vertices=vertices,
        faces=np.asarray(mesh.faces, np.int32),
        normals=np.asarray(mesh.vertex_normals, np.float32),
        colors=model.colors[nearest],
    )
