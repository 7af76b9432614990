"""Refinement from the paper's training noise, per backend, on a BOP dataset (default: lmo-dev).

Perturbs the ground truth of every BOP'19 target (15 degrees std per Euler axis; 10, 10, 50 mm std;
a fixed seed) into a results CSV, runs `genflow refine --dataset` on it with each backend, and prints
for the initial and the refined poses: AR_MSSD, AR_MSPD (BOP'19; AR_VSD where there is depth),
ADD(-S) < 0.1 d recall, median rotation and translation errors, and seconds per object.

    .venv/bin/python benchmarks/refine_benchmark.py                       # lmo-dev, RGB
    .venv/bin/python benchmarks/refine_benchmark.py --dataset out/synth   # a `genflow synth` set, RGB-D
    .venv/bin/python benchmarks/refine_benchmark.py --backends genflow --no-depth --masks   # within GT visible masks
    .venv/bin/python benchmarks/refine_benchmark.py --backends genflow --no-depth --masks --rough-masks   # SAM/CNOS-like masks
    .venv/bin/python benchmarks/refine_benchmark.py --backends genflow --no-depth --starts 1  # one start per pose

With --masks, `genflow refine` also gets a detection file of every target's visible mask (as
estimate_benchmark makes it; --mask-margin grows them, as a sloppier detector's; --rough-masks gives
them a rough boundary 1-3 px off, as SAM-based detectors' are) and refines each pose within its mask.
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from genflow_cli.eval import evaluate
from genflow_cli.eval.errors import add, adds
from genflow_cli.geometry.se3 import perturb_pose, rotation_error_deg
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from estimate_benchmark import write_gt_detections
from machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
LMO_DEV = ROOT.parent / "shared" / "data" / "lmo-dev"


def orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def perturbed_truth(dataset: BopDataset, seed: int) -> list[PoseEstimate]:
    """Every ground-truth instance of the BOP'19 targets, moved by the paper's training noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for target in dataset.targets("bop19"):
        instances = [g for g in dataset.gt(target.scene_id, target.im_id) if g.obj_id == target.obj_id]
        for g in instances[: target.inst_count]:
            pose = g.pose
            pose[:3, :3] = orthonormal(pose[:3, :3])
            noisy = perturb_pose(pose, rng)
            rows.append(PoseEstimate(target.scene_id, target.im_id, g.obj_id, 1.0, noisy[:3, :3], noisy[:3, 3]))
    return rows


def pose_figures(rows: list[PoseEstimate], dataset: BopDataset) -> dict:
    """ADD(-S) < 0.1 d recall and median errors against the nearest ground truth of the same object."""
    info = dataset.models_info()
    from genflow_cli.io.meshes import MeshLibrary

    meshes = MeshLibrary(dataset.models_dir())
    hits, rot, trans = [], [], []
    for e in rows:
        same = [g for g in dataset.gt(e.scene_id, e.im_id) if g.obj_id == e.obj_id]
        g = min(same, key=lambda g: np.linalg.norm(g.t - e.t))
        model = meshes.get(e.obj_id)
        symmetric = len(info[e.obj_id].symmetries_discrete) or info[e.obj_id].symmetries_continuous
        error = (adds if symmetric else add)(e.R, e.t, orthonormal(g.R), g.t, model.vertices)[0]
        hits.append(error < 0.1 * info[e.obj_id].diameter)
        rot.append(rotation_error_deg(e.R, orthonormal(g.R)))
        trans.append(np.linalg.norm(e.t - g.t))
    return {"add": float(np.mean(hits)), "rot": float(np.median(rot)), "trans": float(np.median(trans))}


def seconds_per_object(rows: list[PoseEstimate]) -> float:
    per_image = {(e.scene_id, e.im_id): e.time for e in rows}
    return sum(per_image.values()) / len(rows) if rows and min(per_image.values()) >= 0 else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--backends", nargs="+", default=["oracle", "classical"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--no-depth", action="store_true", help="ignore the dataset's depth")
    parser.add_argument("--checkpoint", type=Path, default=None, help="GenFlow checkpoint for the genflow backend")
    parser.add_argument("--starts", type=int, default=None, help="`genflow refine --starts` (default: refine's own)")
    parser.add_argument("--masks", action="store_true", help="refine within the targets' GT visible masks (`refine --detections`)")
    parser.add_argument("--mask-margin", type=int, default=0, help="with --masks: grow them by this many pixels (shrink if negative)")
    parser.add_argument("--rough-masks", action="store_true", help="with --masks: a rough boundary, 1-3 px off (estimate_benchmark.rough_mask)")
    parser.add_argument("--mask-seed", type=int, default=0, help="seed of --rough-masks")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "refine_benchmark")
    args = parser.parse_args()

    dataset = BopDataset(args.dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    init = args.out / "init.csv"
    write_results(init, perturbed_truth(dataset, args.seed))
    files = {"initial": init}
    masks = []
    if args.masks:
        detections = args.out / f"gt_masks{args.mask_margin:+d}{f'_rough{args.mask_seed}' if args.rough_masks else ''}.json"
        write_gt_detections(dataset, detections, with_masks=True, margin=args.mask_margin, rough=args.rough_masks, seed=args.mask_seed)
        masks = ["--detections", str(detections)]
    for backend in args.backends:
        out = args.out / f"{backend}.csv"
        command = [sys.executable, "-m", "genflow_cli", "refine", "--dataset", str(args.dataset), "--init", str(init),
                   "--out", str(out), "--backend", backend, "--iterations", str(args.iterations)]
        if backend == "genflow" and args.checkpoint is not None:
            command += ["--checkpoint", str(args.checkpoint)]
        if args.starts is not None:
            command += ["--starts", str(args.starts)]
        subprocess.run(command + masks + (["--no-depth"] if args.no_depth else []), check=True)
        files[backend] = out

    within = f", within GT visible masks grown {args.mask_margin:+d} px{', rough' if args.rough_masks else ''}" if args.masks else ""
    table = Table(title=f"Refinement from the paper's noise: {args.dataset.name} ({'RGB' if args.no_depth else 'RGB-D where depth exists'}{within})")
    for column in ("poses", "AR_VSD", "AR_MSSD", "AR_MSPD", "ADD(-S)<0.1d", "median rot (deg)", "median t (mm)", "s/object"):
        table.add_column(column, justify="right")
    for name, path in files.items():
        rows = read_results(path)
        report = evaluate(rows, dataset, vsd=not args.no_depth)
        figures = pose_figures(rows, dataset)
        vsd = "n/a" if report.ar_vsd is None else f"{report.ar_vsd:.3f}"
        seconds = "" if name == "initial" else f"{seconds_per_object(rows):.3f}"
        table.add_row(name, vsd, f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}", f"{figures['add']:.3f}",
                      f"{figures['rot']:.2f}", f"{figures['trans']:.1f}", seconds)
    console = Console(width=150)
    console.print(table)
    starts = "refine's default starts" if args.starts is None else f"{args.starts} starts"
    console.print(f"{len(read_results(init))} objects, seed {args.seed}, {args.iterations} iterations, {starts}; "
                  f"{cpu_model()}, {datetime.date.today()}")


if __name__ == "__main__":
    main()
