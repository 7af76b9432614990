"""`genflow track` on synthetic sequences of objects no network was trained on, and on lmo-dev's
twenty images taken as one sequence (frames far apart: a hard case), from the first frame's ground truth.

Makes the sequence set if missing (`genflow synth OUT --procedural 6 --scenes 2 --images-per-scene 100
--objects-per-scene 3 --distractors 2 --seed 303 --sensor-effects --sequence`), tracks each scene RGB
and RGB-D, and prints per run: mean(AR_MSSD, AR_MSPD) over all frames, the object-frames lost, the longest
run of frames any object was lost, and seconds per object and frame.

    .venv/bin/python benchmarks/track_benchmark.py [--frames 100] [--lmo]
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from genflow_cli.track import LOST_CERTAINTY
from machine import cpu_model
from refine_benchmark import LMO_DEV, ROOT


def make_sequences(path: Path, frames: int) -> None:
    subprocess.run([sys.executable, "-m", "genflow_cli", "synth", str(path), "--procedural", "6", "--scenes", "2",
                    "--images-per-scene", str(frames), "--objects-per-scene", "3", "--distractors", "2", "--seed", "303",
                    "--sensor-effects", "--sequence"], check=True)


def longest_loss(rows: list[PoseEstimate]) -> int:
    """The longest run of consecutive frames in which one object was lost (its score, the certainty,
    below the tracker's threshold)."""
    longest = 0
    for obj_id in {r.obj_id for r in rows}:
        run = 0
        for r in sorted((r for r in rows if r.obj_id == obj_id), key=lambda r: r.im_id):
            run = run + 1 if r.score < LOST_CERTAINTY else 0
            longest = max(longest, run)
    return longest


def run(dataset: Path, scene: int, depth: bool, work: Path) -> dict:
    data = BopDataset(dataset)
    first = data.im_ids(scene)[0]
    init, out = work / f"init_{scene}.csv", work / f"tracked_{scene}_{'rgbd' if depth else 'rgb'}.csv"
    write_results(init, [PoseEstimate(scene, first, g.obj_id, 1.0, g.R, g.t, -1) for g in data.gt(scene, first)])
    done = subprocess.run([sys.executable, "-m", "genflow_cli", "track", "--dataset", str(dataset), "--scene", str(scene),
                           "--init", str(init), "--out", str(out), *([] if depth else ["--no-depth"])],
                          check=True, capture_output=True, text=True)
    lost = done.stderr.strip().splitlines()[-1].split("(")[-1].split(")")[0] if done.stderr.strip() else ""
    rows = read_results(out)
    report = evaluate(rows, data, [t for t in data.targets() if t.scene_id == scene], vsd=False)
    objects = len(rows)
    seconds = sum({r.im_id: r.time for r in rows}.values()) / max(objects, 1)
    return {"ar": (report.ar_mssd + report.ar_mspd) / 2, "mssd": report.ar_mssd, "mspd": report.ar_mspd,
            "s_per_object": seconds, "lost": lost, "longest": longest_loss(rows)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--sequences", type=Path, default=ROOT / "out" / "track_sequences")
    parser.add_argument("--lmo", action="store_true", help="also lmo-dev's images as one sequence")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "track_benchmark")
    args = parser.parse_args()
    if not args.sequences.exists():
        make_sequences(args.sequences, args.frames)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = [(args.sequences, s, d) for s in BopDataset(args.sequences).scene_ids() for d in (False, True)]
    if args.lmo:
        runs += [(LMO_DEV, s, False) for s in BopDataset(LMO_DEV).scene_ids()]
    table = Table(title="genflow track from the first frame's ground truth (defaults: one start, 2 iterations)")
    for column in ("sequence", "input", "mean(MSSD, MSPD)", "AR_MSSD", "AR_MSPD", "object-frames lost", "longest loss (frames)", "s/object/frame"):
        table.add_column(column, justify="left" if column == "sequence" else "right")
    for dataset, scene, depth in runs:
        r = run(dataset, scene, depth, args.out / dataset.name)
        table.add_row(f"{dataset.name} scene {scene}", "RGB-D" if depth else "RGB", f"{r['ar']:.3f}", f"{r['mssd']:.3f}",
                      f"{r['mspd']:.3f}", r["lost"], str(r["longest"]), f"{r['s_per_object']:.3f}")
        Console(width=200).print(table)
    Console().print(f"{cpu_model()}, {datetime.date.today()}")


if __name__ == "__main__":
    main()
