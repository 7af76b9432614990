"""How much faster, and as accurate? `genflow bop-csv` with its defaults, run by a git revision (checked
out into a temporary worktree) and by the working tree, one after the other in one run, on the same
detections (each BOP'19 target's visible box and mask from the ground truth, as estimate_benchmark.py
--masks makes them): per dataset and version mean(AR_MSSD, AR_MSPD), the wall seconds per image (the
whole command's, start-up included, over the images: what a user waits) and the seconds per image
that the CSV's time column gives (an image's own, in whichever process ran it: with several worker
processes each image takes longer while more are done at once), and the tree's speed-up over the
revision in wall time. With `--repeats N` the two alternate N times, a ratio per pair and their
spread: a shared machine's speed drifts, and does not slow a two-thread process and two one-thread
ones alike.

    .venv/bin/python benchmarks/speedup.py --base f5efb4f [--repeats 3]
    .venv/bin/python benchmarks/speedup.py --base f5efb4f --datasets ../shared/data/lmo-dev out/heldout202 --images 5

Pause other work on the machine first: two processes on two cores slow each other several times.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from compare_refiners import HELDOUT, make_heldout
from estimate_benchmark import ROOT, target_images, write_gt_detections
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from machine import cpu_model
from refine_benchmark import LMO_DEV
from revision import checked_out


def bop_csv(src: Path, cwd: Path, dataset: Path, detections: Path, out: Path, extra: list[str]) -> tuple[Path, float]:
    """Run the version at `src` on the detections; the CSV it wrote and the command's wall seconds."""
    csv = out / "genflow_speedup-test.csv"
    csv.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(src)}
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "genflow_cli", "-q", "bop-csv", str(dataset), "--detections", str(detections),
                    "--out-dir", str(out), "--dataset-name", "speedup", *extra], cwd=cwd, env=env, check=True)
    return csv, time.perf_counter() - start


def figures(csv: Path, dataset: BopDataset, images: int | None) -> tuple[float, float, float]:
    """(AR_MSSD, AR_MSPD, seconds per image)."""
    rows = read_results(csv)
    keep = target_images(dataset, images)
    report = evaluate(rows, dataset, [t for t in dataset.targets() if (t.scene_id, t.im_id) in keep], vsd=False)
    per_image = {(r.scene_id, r.im_id): r.time for r in rows}
    return report.ar_mssd, report.ar_mspd, sum(per_image.values()) / len(per_image)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="git revision to compare the working tree with")
    parser.add_argument("--datasets", type=Path, nargs="+", default=[LMO_DEV, HELDOUT])
    parser.add_argument("--images", type=int, default=None, help="only the first N target images of each dataset")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "speedup")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each version, alternating: a ratio per pair")
    parser.add_argument("bop_csv", nargs=argparse.REMAINDER, help="options for both versions' bop-csv, after --")
    args = parser.parse_args()
    extra = [a for a in args.bop_csv if a != "--"]
    datasets = [p.resolve() for p in args.datasets]  # the base runs in its worktree: a relative path would miss
    if HELDOUT.resolve() in datasets and not HELDOUT.exists():
        make_heldout(HELDOUT)
    table = Table(title=f"genflow bop-csv {' '.join(extra)}: {args.base} against the working tree, GT boxes and masks "
                        f"({cpu_model()}, {datetime.date.today()})")
    for col in ("dataset", "run", "version", "images", "AR_MSSD", "AR_MSPD", "mean", "wall s/image", "CSV s/image", "speed-up (wall)"):
        table.add_column(col, justify="right")
    ratios: dict[str, list[float]] = {}
    with checked_out(args.base) as base:
        for path in datasets:
            dataset = BopDataset(path)
            out = args.out / path.name
            out.mkdir(parents=True, exist_ok=True)
            detections = out / "gt_detections.json"
            write_gt_detections(dataset, detections, with_masks=True, images=args.images)
            n = len(target_images(dataset, args.images))
            for run in range(1, args.repeats + 1):
                rows = []
                for label, src, cwd in ((args.base, base / "src", base), ("working tree", ROOT / "src", ROOT)):
                    csv, wall = bop_csv(src, cwd, path, detections, out / label.replace(" ", "_"), extra)
                    rows.append((label, *figures(csv, dataset, args.images), wall / n))
                for label, mssd, mspd, seconds, wall in rows:
                    table.add_row(path.name, str(run), label, str(n), f"{mssd:.3f}", f"{mspd:.3f}", f"{(mssd + mspd) / 2:.3f}",
                                  f"{wall:.1f}", f"{seconds:.1f}", f"{rows[0][4] / wall:.2f}x")
                ratios.setdefault(path.name, []).append(rows[0][4] / rows[1][4])
    console = Console(width=160)
    console.print(table)
    if args.repeats > 1:
        for name, values in ratios.items():
            console.print(f"{name}: speed-up {min(values):.2f}x to {max(values):.2f}x, median {statistics.median(values):.2f}x "
                          f"over {len(values)} pairs")


if __name__ == "__main__":
    main()
