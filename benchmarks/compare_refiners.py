"""Refiner checkpoints side by side: the test a training run passes before it ships.

For each checkpoint, refinement from the paper's noise (refine_benchmark.py's protocol: every BOP'19
target's ground truth perturbed by 15 deg / (10, 10, 50) mm, seeded), RGB, whole crop, one start, on
lmo-dev (real photos) and on a held-out synthetic set (objects no run trained on), over several
noise draws; prints AR_MSSD / AR_MSPD per set and their means over the draws.

    .venv/bin/python benchmarks/compare_refiners.py src/genflow_cli/refine/weights/genflow.pt training/refiner/genflow.pt
    .venv/bin/python benchmarks/compare_refiners.py A.pt B.pt --seeds 0 1 2 --heldout out/heldout202
    .venv/bin/python benchmarks/compare_refiners.py A.pt --grey   # the refiner renders untextured grey copies of
                                                                  # the models (CAD without colour), the photos stay

The held-out set is made if missing (`genflow synth OUT --procedural 8 --scenes 3 --images-per-scene 3
--objects-per-scene 5 --seed 202 --sensor-effects`, as the earlier figures used).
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
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results, write_results
from machine import cpu_model
from refine_benchmark import LMO_DEV, ROOT, perturbed_truth

HELDOUT = ROOT / "out" / "heldout202"


def make_heldout(path: Path) -> None:
    subprocess.run([sys.executable, "-m", "genflow_cli", "synth", str(path), "--procedural", "8", "--scenes", "3",
                    "--images-per-scene", "3", "--objects-per-scene", "5", "--seed", "202", "--sensor-effects"], check=True)


def grey_models(models: Path, out: Path) -> Path:
    """Copies of a models folder without colour or texture (the renderer shades them a uniform grey),
    with its models_info.json."""
    import shutil

    import trimesh

    out.mkdir(parents=True, exist_ok=True)
    for path in sorted(models.glob("obj_*.ply")):
        mesh = trimesh.load(path, process=False)
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(out / path.name)
    shutil.copy(models / "models_info.json", out / "models_info.json")
    return out


def refine(dataset: Path, checkpoint: Path, seed: int, work: Path, meshes: Path | None = None) -> tuple[float, float]:
    """(AR_MSSD, AR_MSPD) of one checkpoint on one noise draw (rendering `meshes` if given)."""
    data = BopDataset(dataset)
    work.mkdir(parents=True, exist_ok=True)
    init, out = work / f"init{seed}.csv", work / f"refined{seed}.csv"
    write_results(init, perturbed_truth(data, seed))
    subprocess.run([sys.executable, "-m", "genflow_cli", "refine", "--dataset", str(dataset), "--init", str(init), "--out", str(out),
                    "--backend", "genflow", "--checkpoint", str(checkpoint), "--starts", "1", "--no-depth",
                    *(["--meshes", str(meshes)] if meshes else [])],
                   check=True, stdout=subprocess.DEVNULL)
    report = evaluate(read_results(out), data, vsd=False)
    return report.ar_mssd, report.ar_mspd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--heldout", type=Path, default=HELDOUT)
    parser.add_argument("--lmo", type=Path, default=LMO_DEV)
    parser.add_argument("--grey", action="store_true", help="render untextured grey copies of the models")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "compare_refiners")
    args = parser.parse_args()
    if not (args.heldout / "test").exists() and not (args.heldout / "train_pbr").exists():
        make_heldout(args.heldout)
    sets = {"lmo-dev": args.lmo, "held-out synthetic": args.heldout}
    grey = {name: grey_models(BopDataset(path).models_dir(), args.out / "grey" / name.replace(" ", "_")) if args.grey else None
            for name, path in sets.items()}
    table = Table(title="Refinement from the paper's noise, RGB, one start (AR_MSSD / AR_MSPD)"
                        + (", the models rendered untextured grey" if args.grey else ""))
    table.add_column("checkpoint")
    for name in sets:
        for seed in args.seeds:
            table.add_column(f"{name} s{seed}", justify="right")
        table.add_column(f"{name} mean", justify="right")
    for k, checkpoint in enumerate(args.checkpoints):
        cells = []
        for name, dataset in sets.items():
            scores = [refine(dataset, checkpoint, seed, args.out / f"{k}" / name.replace(" ", "_"), grey[name]) for seed in args.seeds]
            cells += [f"{a:.3f} / {b:.3f}" for a, b in scores]
            mean = np.mean(scores, axis=0)
            cells.append(f"[bold]{mean[0]:.3f} / {mean[1]:.3f}[/bold]")
        table.add_row(str(checkpoint), *cells)
    console = Console(width=200)
    console.print(table)
    console.print(f"{cpu_model()}, {datetime.date.today()}")


if __name__ == "__main__":
    main()
