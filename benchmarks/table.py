"""The one benchmark table: accuracy and speed on lmo-dev and on a small generated synthetic set.

    .venv/bin/python benchmarks/table.py          (or: make bench)

Accuracy: refinement from the paper's training noise (see refine_benchmark.py), AR_MSSD and AR_MSPD,
and AR_VSD where every image has depth (the synthetic set). Speed: ms per 256x256 render with
read-back, ms per outer refinement iteration and object, s per image end to end (reading, every
object, 5 iterations, writing). Then the whole pipeline (`genflow bop-csv`, coarse stage + 10
refined hypotheses per detection) from ground-truth detections (visible boxes and masks, see
estimate_benchmark.py) on both sets, and the coarse stage's ms per detection (2 x 104 renders and
scores). Prints the machine and the date.
"""

from __future__ import annotations

import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import read_results, write_results
from genflow_cli.render import get_renderer

from coarse_benchmark import detections
from estimate_benchmark import write_gt_detections
from genflow_cli.coarse.estimator import CoarseEstimator
from machine import cpu_model
from refine_benchmark import LMO_DEV, perturbed_truth

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "table"
ITERATIONS = 5
BACKENDS = ["classical", "genflow", "oracle"]  # genflow: the shipped checkpoint
SYNTH = ["--procedural", "8", "--scenes", "3", "--images-per-scene", "3", "--objects-per-scene", "5", "--seed", "101", "--sensor-effects"]


def genflow(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "genflow_cli", *args], check=True, stdout=subprocess.DEVNULL)


def ms_per_render(models_dir: Path) -> float:
    model = MeshLibrary(models_dir).get(5)
    K = np.array([[500.0, 0, 128], [0, 500.0, 128], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = (0, 0, 600)
    renderer = get_renderer()
    renderer.render(model, pose, K, 256, 256)
    start = time.perf_counter()
    for _ in range(50):
        renderer.render(model, pose, K, 256, 256)
    return (time.perf_counter() - start) / 50 * 1000


def run(dataset_dir: Path, name: str, backends: list[str], depth: bool) -> list[tuple]:
    dataset = BopDataset(dataset_dir)
    slug = dataset_dir.name
    init = OUT / f"{slug}_init.csv"
    write_results(init, perturbed_truth(dataset, seed=0))
    rows = [(name, "initial", evaluate(read_results(init), dataset, vsd=depth), None)]
    for backend in backends:
        out = OUT / f"{slug}_{backend}.csv"
        genflow("refine", "--dataset", str(dataset_dir), "--init", str(init), "--out", str(out), "--backend", backend,
                "--iterations", str(ITERATIONS), *([] if depth else ["--no-depth"]))
        results = read_results(out)
        times = {(e.scene_id, e.im_id): e.time for e in results}
        speed = (sum(times.values()) / len(times), sum(times.values()) / len(results) / ITERATIONS * 1000)
        rows.append((name, backend, evaluate(results, dataset, vsd=depth), speed))
    return rows


def estimate(dataset_dir: Path, name: str, depth: bool) -> tuple:
    """The whole pipeline from GT detections with masks: (name, report, s/image)."""
    dataset = BopDataset(dataset_dir)
    dets = OUT / f"{dataset_dir.name}_gt_detections.json"
    write_gt_detections(dataset, dets, with_masks=True)
    out_dir = OUT / f"{dataset_dir.name}_estimate"
    csv = out_dir / "genflow_bench-test.csv"
    csv.unlink(missing_ok=True)
    genflow("bop-csv", str(dataset_dir), "--detections", str(dets), "--out-dir", str(out_dir), "--dataset-name", "bench",
            *([] if depth else ["--no-depth"]))
    results = read_results(csv)
    times = {(e.scene_id, e.im_id): e.time for e in results}
    return name, evaluate(results, dataset, vsd=depth), sum(times.values()) / len(times)


def coarse_ms_per_detection(dataset_dir: Path, n: int = 20) -> float:
    dataset = BopDataset(dataset_dir)
    meshes = MeshLibrary(dataset.models_dir())
    dets = detections(dataset, meshes, with_masks=True)[:n]
    estimator = CoarseEstimator()
    estimator.hypotheses(*dets[0][2:4], meshes.get(dets[0][4].obj_id), dets[0][5], dets[0][6])  # warm-up
    start = time.perf_counter()
    for _, _, image, K, gt, box, mask in dets:
        estimator.hypotheses(image, K, meshes.get(gt.obj_id), box, mask)
    return (time.perf_counter() - start) / len(dets) * 1000


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    synth = OUT / "synth"
    if not (synth / "camera.json").is_file():
        genflow("synth", str(synth), *SYNTH)
    rows = []
    if LMO_DEV.is_dir():
        rows += run(LMO_DEV, "lmo-dev (RGB)", BACKENDS, depth=False)
    rows += run(synth, "synthetic (RGB-D)", BACKENDS, depth=True)

    table = Table(title="genflow: refinement from the paper's noise (15 deg, 10/10/50 mm)")
    for column in ("data", "poses", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "ms/object/iteration", "s/image"):
        table.add_column(column, justify="right")
    for data, poses, report, speed in rows:
        vsd = "n/a" if report.ar_vsd is None else f"{report.ar_vsd:.3f}"
        iteration, image = ("", "") if speed is None else (f"{speed[1]:.0f}", f"{speed[0]:.2f}")
        table.add_row(data, poses, vsd, f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}", f"{report.ar:.3f}", iteration, image)
    console = Console(width=150)
    console.print(table)

    pipeline = Table(title="genflow: pose estimation from ground-truth detections (boxes + visible masks), bop-csv defaults")
    for column in ("data", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "s/image"):
        pipeline.add_column(column, justify="right")
    runs = ([estimate(LMO_DEV, "lmo-dev (RGB)", depth=False)] if LMO_DEV.is_dir() else []) + [estimate(synth, "synthetic (RGB-D)", depth=True)]
    for data, report, seconds in runs:
        vsd = "n/a" if report.ar_vsd is None else f"{report.ar_vsd:.3f}"
        pipeline.add_row(data, vsd, f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}", f"{report.ar:.3f}", f"{seconds:.1f}")
    console.print(pipeline)
    models = LMO_DEV / "models" if LMO_DEV.is_dir() else ROOT / "examples" / "lmo" / "models"
    coarse_data = LMO_DEV if LMO_DEV.is_dir() else synth
    console.print(f"render 256x256 (LM-O obj 5, RGB + depth + mask read back): {ms_per_render(models):.1f} ms; "
                  f"coarse stage ({coarse_data.name}, 208 renders and scores): {coarse_ms_per_detection(coarse_data):.0f} ms/detection")
    console.print(f"{cpu_model()}, {get_renderer().gl_renderer}, {datetime.date.today()}")


if __name__ == "__main__":
    main()
