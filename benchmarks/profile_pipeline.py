"""Where `genflow bop-csv` spends its time: seconds per image in each stage, and peak memory.

Runs `genflow bop-csv` in this process (`--workers 1`: the stages' clocks are this process's) on
the first N target images of a BOP dataset (default: lmo-dev, 5 images), from detections made from
the ground truth (visible boxes, and with --masks, the default, visible masks), and prints per stage (genflow_cli/timing.py): seconds per image, share of
the pipeline's own time, calls per image; "other" is reading, cropping and writing (the pipeline's
per-image time less the stages); "setup" loads meshes and networks once. Then the peak resident
memory (and peak CUDA memory on a GPU), and the accuracy on those images (mean of AR_MSSD, AR_MSPD).

    .venv/bin/python benchmarks/profile_pipeline.py
    .venv/bin/python benchmarks/profile_pipeline.py --images 20 -- --coarse-search 0   # options after -- go to bop-csv
"""

from __future__ import annotations

import argparse
import datetime
import json
import resource
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from estimate_benchmark import ROOT, write_gt_detections
from genflow_cli.cli import app
from genflow_cli.errors import InputError
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from genflow_cli.timing import stage
from machine import cpu_model
from refine_benchmark import LMO_DEV


def first_targets(dataset: Path, n: int, out: Path) -> int:
    """A BOP'19 targets file with the targets of the dataset's first `n` target images."""
    targets = json.loads((dataset / "test_targets_bop19.json").read_text())
    images = sorted({(t["scene_id"], t["im_id"]) for t in targets})[:n]
    out.write_text(json.dumps([t for t in targets if (t["scene_id"], t["im_id"]) in images]))
    return len(images)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--boxes", action="store_true", help="detections without masks")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "profile")
    parser.add_argument("bop_csv", nargs=argparse.REMAINDER, help="options for genflow bop-csv, after --")
    args = parser.parse_args()
    extra = [a for a in args.bop_csv if a != "--"]
    args.out.mkdir(parents=True, exist_ok=True)
    dataset = BopDataset(args.dataset)
    detections = args.out / ("boxes.json" if args.boxes else "masks.json")
    write_gt_detections(dataset, detections, with_masks=not args.boxes)
    n = first_targets(args.dataset, args.images, args.out / "targets.json")
    csv = args.out / "genflow_profile-test.csv"
    csv.unlink(missing_ok=True)
    stage.reset()
    started = time.perf_counter()
    try:
        app(["bop-csv", str(args.dataset), "--detections", str(detections), "--out-dir", str(args.out), "--dataset-name", "profile",
             "--targets", str(args.out / "targets.json"), "--workers", "1", *extra], standalone_mode=False)
    except InputError as error:
        sys.exit(f"genflow: error: {error}")
    wall = time.perf_counter() - started
    rows = read_results(csv)
    per_image = {(r.scene_id, r.im_id): r.time for r in rows}
    work = sum(per_image.values())
    staged = sum(stage.seconds.values())

    table = Table(title=f"genflow bop-csv {' '.join(extra)} on {args.dataset.name}: {n} images, {len(rows)} poses, "
                        f"GT {'boxes' if args.boxes else 'boxes and masks'}")
    for column in ("stage", "s/image", "share", "calls/image"):
        table.add_column(column, justify="right" if column != "stage" else "left")
    for name, seconds in sorted(stage.seconds.items(), key=lambda kv: -kv[1]):
        table.add_row(name, f"{seconds / n:.2f}", f"{seconds / work:.0%}", f"{stage.calls[name] / n:.1f}")
    table.add_row("other (read, crop, write)", f"{(work - staged) / n:.2f}", f"{(work - staged) / work:.0%}", "")
    table.add_row("[bold]pipeline, per image[/bold]", f"[bold]{work / n:.2f}[/bold]", "100%", "")
    table.add_row("setup (meshes, networks; once)", f"{wall - work:.2f} (once)", "", "")
    console = Console(width=140)
    console.print(table)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    memory = f"peak resident memory {peak_mb:.0f} MB"
    try:
        import torch

        if torch.cuda.is_available() and torch.cuda.max_memory_allocated():
            memory += f", peak CUDA memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MB"
    except ImportError:
        pass
    images = {(r.scene_id, r.im_id) for r in rows}
    report = evaluate(rows, dataset, [t for t in dataset.targets() if (t.scene_id, t.im_id) in images], vsd=False)
    console.print(f"{memory}; mean(AR_MSSD, AR_MSPD) {(report.ar_mssd + report.ar_mspd) / 2:.3f} "
                  f"(AR_MSSD {report.ar_mssd:.3f}, AR_MSPD {report.ar_mspd:.3f}) on these images; {cpu_model()}, {datetime.date.today()}")


if __name__ == "__main__":
    main()
