"""The coarse stage's renders (128 x 128, batches of 64, read-back included) of a model and of its
render proxy (coarse/proxy.py): a dense textured scan, the case the proxy once left whole, and an
LM-O model with vertex colours.

Run: .venv/bin/python benchmarks/proxy_benchmark.py
The textured model is generated: an icosphere of 327,680 triangles, 100 mm across, with a random
texture over a longitude-latitude map (as dense as a photogrammetry scan). LM-O's obj_000005 when
../shared/data/lmo-dev exists.

`--write-meshes DIR` instead writes five dense textured objects for a pipeline run (docs section 8):
procedural objects (synth/objects.py, seeds [204, k]) subdivided twice, 100k-240k triangles, with
their textures, each in its own folder, named by DIR/objects.json:

    .venv/bin/python benchmarks/proxy_benchmark.py --write-meshes out/dense_models
    .venv/bin/genflow synth out/heldout_dense --meshes out/dense_models --scenes 3 --images-per-scene 3 \
        --objects-per-scene 5 --seed 205 --sensor-effects
    .venv/bin/python benchmarks/estimate_benchmark.py --dataset out/heldout_dense --masks
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from rich.console import Console
from rich.table import Table
from scipy.spatial.transform import Rotation

from genflow_cli.coarse.proxy import coarse_proxy
from genflow_cli.config import CoarseConfig
from genflow_cli.io.meshes import MeshLibrary, ObjectModel
from genflow_cli.render import get_renderer
from genflow_cli.synth.objects import procedural_object
from machine import cpu_model
from render_benchmark import LMO_MODELS

SIZE = CoarseConfig.crop_size
BATCH = 64
REPEATS = 3


def textured_scan() -> ObjectModel:
    mesh = trimesh.creation.icosphere(subdivisions=7, radius=50.0)
    v = np.asarray(mesh.vertices, np.float32)
    uv = np.stack([0.5 + np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi), 0.5 + np.arcsin(np.clip(v[:, 2] / 50, -1, 1)) / np.pi], 1)
    texture = (np.random.default_rng(0).random((512, 1024, 3)) * 255).astype(np.uint8)
    return ObjectModel(obj_id=0, path=Path("textured icosphere"), vertices=v, faces=np.asarray(mesh.faces, np.int32),
                       normals=np.asarray(mesh.vertex_normals, np.float32), colors=np.full_like(v, 0.5),
                       uv=uv.astype(np.float32), texture=texture, diameter=100.0)


def write_dense_meshes(out: Path, count: int = 5) -> None:
    """`count` procedural textured objects, each subdivided twice (16 times the triangles; a new
    vertex, an edge's midpoint, gets the mean of the edge's texture coordinates)."""
    out.mkdir(parents=True, exist_ok=True)
    names = {}
    for k in range(count):
        model = procedural_object(np.random.default_rng([204, k]), k + 1)
        vertices, faces, uv = model.vertices.astype(np.float64), model.faces, model.uv.astype(np.float64)
        for _ in range(2):
            finer, finer_faces = trimesh.remesh.subdivide(vertices, faces)
            finer_uv, _ = trimesh.remesh.subdivide(np.c_[uv, np.zeros(len(uv))], faces)  # the same edges, the same order
            vertices, faces, uv = finer, finer_faces, finer_uv[:, :2]
        visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(model.texture))
        (out / f"object{k + 1}").mkdir(exist_ok=True)  # its own folder: every OBJ export names its material alike
        trimesh.Trimesh(vertices, faces, visual=visual, process=False).export(out / f"object{k + 1}" / "model.obj")
        names[str(k + 1)] = f"object{k + 1}/model.obj"
        print(f"object {k + 1}: {len(faces):,} triangles")
    (out / "objects.json").write_text(json.dumps(names, indent=1) + "\n")


def ms_per_render(model: ObjectModel) -> float:
    """Best of REPEATS: milliseconds a render in batches of BATCH random rotations."""
    renderer = get_renderer()
    distance = 4.0 * model.diameter
    focal = 0.6 * SIZE * distance / model.diameter
    K = np.array([[focal, 0, SIZE / 2], [0, focal, SIZE / 2], [0, 0, 1]])
    poses = np.tile(np.eye(4), (BATCH, 1, 1))
    poses[:, :3, :3] = Rotation.random(BATCH, random_state=0).as_matrix()
    poses[:, :3, 3] = (0.0, 0.0, distance)
    renderer.render(model, poses[:2], K, SIZE, SIZE)  # upload outside the timing
    best = np.inf
    for _ in range(REPEATS):
        start = time.perf_counter()
        renderer.render(model, poses, K, SIZE, SIZE)
        best = min(best, (time.perf_counter() - start) / BATCH)
    return 1000 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write-meshes", type=Path, default=None, help="write the dense textured objects here instead")
    args = parser.parse_args()
    if args.write_meshes is not None:
        write_dense_meshes(args.write_meshes)
        return
    models = [("textured icosphere (generated)", textured_scan())]
    if LMO_MODELS.is_dir():
        models.append(("LM-O obj_000005", MeshLibrary(LMO_MODELS).get(5)))
    table = Table(title=f"Coarse renders, {SIZE} x {SIZE} in batches of {BATCH} ({cpu_model()}, {datetime.date.today()})")
    for column in ("mesh", "triangles", "ms/render", f"proxy ({CoarseConfig.proxy_faces} max)", "proxy ms/render", "speed-up"):
        table.add_column(column, justify="left" if column == "mesh" else "right")
    for name, model in models:
        start = time.perf_counter()
        proxy = coarse_proxy(model, CoarseConfig.proxy_faces)
        made = time.perf_counter() - start
        full, light = ms_per_render(model), ms_per_render(proxy)
        table.add_row(name, f"{len(model.faces):,}", f"{full:.2f}", f"{len(proxy.faces):,} (made in {made:.1f} s)", f"{light:.2f}",
                      f"{full / light:.1f}x")
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
