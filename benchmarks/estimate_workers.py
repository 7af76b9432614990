"""`genflow estimate` over an image folder: `--workers 1` (this process, every core's threads)
against `--workers W` (W one-thread processes), alternately, the whole command's wall time.

The folder is lmo-dev's first N target images (symlinks), the detections their GT boxes and
visible masks (estimate_benchmark.write_gt_detections), RGB; prints the seconds of every run and
how far the two settings' poses are apart (one thread's floating-point sums against two).

    .venv/bin/python benchmarks/estimate_workers.py --images 6 --workers 2 --repeats 2
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from estimate_benchmark import ROOT, target_images, write_gt_detections
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from machine import cpu_model
from refine_benchmark import LMO_DEV


def image_folder(dataset: BopDataset, images: int, out: Path) -> tuple[Path, Path, Path]:
    """(image folder, camera file, detections file) of the first `images` target images of one scene."""
    chosen = sorted(target_images(dataset, images))
    scenes = {scene for scene, _ in chosen}
    if len(scenes) != 1:
        raise SystemExit(f"the first {images} target images span scenes {sorted(scenes)}: estimate takes one scene")
    (scene,) = scenes
    folder = out / "rgb"
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.iterdir():
        old.unlink()
    for _, im_id in chosen:
        (folder / f"{im_id:06d}.png").symlink_to(dataset.image_path(scene, im_id).resolve())
    detections = out / "detections.json"
    write_gt_detections(dataset, detections, with_masks=True, images=images)
    return folder, dataset.scene_dir(scene) / "scene_camera.json", detections


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "estimate_workers")
    args = parser.parse_args()
    dataset = BopDataset(LMO_DEV)
    folder, camera, detections = image_folder(dataset, args.images, args.out)
    table = Table(title=f"genflow estimate on {args.images} lmo-dev images, GT boxes and masks, RGB ({cpu_model()}, {datetime.date.today()})")
    for col in ("run", "--workers 1 (s)", f"--workers {args.workers} (s)", "ratio"):
        table.add_column(col, justify="right")
    for run in range(1, args.repeats + 1):
        seconds = {}
        for workers in (1, args.workers):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "genflow_cli", "-q", "estimate", str(folder), "--meshes", str(dataset.models_dir()),
                            "--camera", str(camera), "--detections", str(detections), "--out", str(args.out / f"w{workers}.csv"),
                            "--workers", str(workers)], check=True)
            seconds[workers] = time.perf_counter() - start
        table.add_row(str(run), f"{seconds[1]:.1f}", f"{seconds[args.workers]:.1f}", f"{seconds[1] / seconds[args.workers]:.2f}x")
    one, many = ({(r.im_id, r.obj_id): r.t for r in read_results(args.out / f"w{w}.csv")} for w in (1, args.workers))
    apart = [float(np.abs(one[k] - many[k]).max()) for k in one] if one.keys() == many.keys() else None
    console = Console(width=120)
    console.print(table)
    console.print("the same rows; translations apart by at most %.3g mm (median %.3g)" % (max(apart), np.median(apart))
                  if apart else "the two settings wrote different rows")


if __name__ == "__main__":
    main()
