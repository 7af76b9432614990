"""A light stand-in of an object for the coarse stage's renders.

The coarse stage renders 2M = 208 hypotheses per detection at 128 x 128, where the CPU rasteriser's
cost grows with the triangles (LM-O's scanned models have up to 45k); silhouettes and edges at that
size look the same with a few thousand. Quadric decimation (trimesh + fast-simplification) keeps the
shape; colours come from each new vertex's nearest original vertex, and so do a textured model's
texture coordinates, per triangle: a new triangle whose corners' coordinates lie much farther apart
in the texture than its size in the model says (`SEAM_SPREAD` times the median) spans one of the
texture's seams, where decimation merged vertices of two charts; it takes one texel, its centre's,
instead of smearing the texture between the charts (a rendered test scene's pose was once lost that
way). A scanned model of 300k triangles costs many times its proxy's render (benchmarks/proxy_benchmark.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..io.meshes import ObjectModel

SEAM_SPREAD = 3.0  # a triangle's texture coordinates this much more spread than the median's: it spans a seam
TEXTURED_FACTOR = 4  # a textured model's proxy keeps this many times the triangles: its texture needs the vertices


def coarse_proxy(model: ObjectModel, max_faces: int) -> ObjectModel:
    """The model with at most `max_faces` triangles (TEXTURED_FACTOR times as many if it is
    textured), or itself when it has no more. A texture is read between the vertices its coordinates
    come from: on dense textured objects (docs/benchmarks.md, section 8) proxies of 4000 triangles
    cost the pipeline 0.045 of AR, proxies of 16,000 nothing, at 2.5 times the whole models' speed."""
    max_faces *= TEXTURED_FACTOR if model.is_textured else 1
    if len(model.faces) <= max_faces:
        return model
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False).simplify_quadric_decimation(face_count=max_faces)
    vertices, faces = np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)
    normals = np.asarray(mesh.vertex_normals, np.float32)
    original = cKDTree(model.vertices)
    _, nearest = original.query(vertices)
    if not model.is_textured:
        return replace(model, vertices=vertices, faces=faces, normals=normals, colors=model.colors[nearest])
    corners = vertices[faces]  # (F, 3, 3): each triangle its own three vertices, for its own coordinates
    uv = model.uv[nearest][faces]  # (F, 3, 2)
    spread = np.linalg.norm(uv - uv[:, [1, 2, 0]], axis=2).sum(1) / np.maximum(np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2).sum(1), 1e-9)
    seam = spread > SEAM_SPREAD * np.median(spread)
    _, centre = original.query(corners[seam].mean(1))
    uv[seam] = model.uv[centre][:, None]
    count = 3 * len(faces)
    return replace(model, vertices=corners.reshape(count, 3), faces=np.arange(count, dtype=np.int32).reshape(-1, 3),
                   normals=normals[faces].reshape(count, 3), colors=model.colors[nearest][faces].reshape(count, 3),
                   uv=uv.reshape(count, 2))
