"""Memory over a long `genflow bop-csv` run: does the resident memory stay flat image after image?

Builds a BOP folder of N images from lmo-dev's 20 (symbolic links, each copy a new im_id, with
GT-box-and-mask detections and targets for every copy), runs `genflow bop-csv` on it (its defaults,
or the options after --), and samples every few seconds the resident memory of the driver and of
each worker process (Linux /proc) against the images done (the run's journal). Prints the memory
at 10%, 50% and 100% of the run and the growth per 100 images from the second half of the run (a
leak shows as steady growth; the start-up's caches fill during the first images).

    .venv/bin/python benchmarks/memory_curve.py --images 1000
    .venv/bin/python benchmarks/memory_curve.py --images 200 -- --hypotheses 1 --iterations 1 --coarse-search 0
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from estimate_benchmark import ROOT, write_gt_detections
from genflow_cli.io.bop import BopDataset
from machine import cpu_model
from refine_benchmark import LMO_DEV

CSV = "genflow_copies-test.csv"


def copies(source: Path, n: int, out: Path) -> Path:
    """A BOP folder `out/copies` whose scene holds n images, copy i of source image i % 20."""
    dataset = BopDataset(source)
    (scene_id,) = dataset.scene_ids()
    src_scene, root = dataset.scene_dir(scene_id), out / "copies"
    if root.exists():
        shutil.rmtree(root)
    dst_scene = root / "test" / src_scene.name
    for kind in ("rgb", "depth"):
        (dst_scene / kind).mkdir(parents=True)
    (root / "models").symlink_to(source.resolve() / "models")
    shutil.copy(source / "camera.json", root / "camera.json")
    detections_file = out / "source_detections.json"
    write_gt_detections(dataset, detections_file, with_masks=True)
    detections = json.loads(detections_file.read_text())
    targets = json.loads((source / "test_targets_bop19.json").read_text())
    scene_files = {name: json.loads((src_scene / name).read_text()) for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")}
    ids = sorted(int(k) for k in scene_files["scene_gt.json"])
    new_files = {name: {} for name in scene_files}
    new_detections, new_targets = [], []
    for i in range(n):
        old = ids[i % len(ids)]
        for kind in ("rgb", "depth"):
            image = src_scene / kind / f"{old:06d}.png"
            if image.exists():
                (dst_scene / kind / f"{i:06d}.png").symlink_to(image.resolve())
        for name, data in scene_files.items():
            new_files[name][str(i)] = data[str(old)]
        new_detections += [dict(d, image_id=i) for d in detections if d["image_id"] == old]
        new_targets += [dict(t, im_id=i) for t in targets if t["im_id"] == old]
    for name, data in new_files.items():
        (dst_scene / name).write_text(json.dumps(data))
    (root / "test_targets_bop19.json").write_text(json.dumps(new_targets))
    (out / "detections.json").write_text(json.dumps(new_detections))
    return root


def resident_mb(pid: int) -> float:
    """VmRSS of a process in MB, 0 once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def workers_of(pid: int) -> list[int]:
    """The worker processes a bop-csv driver started (multiprocessing's spawned children, not its
    resource tracker)."""
    found = []
    try:
        kids = [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
    for kid in kids:
        try:
            if b"spawn_main" in Path(f"/proc/{kid}/cmdline").read_bytes():
                found.append(kid)
        except OSError:
            pass
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "memory_curve")
    parser.add_argument("bop_csv", nargs=argparse.REMAINDER, help="options for genflow bop-csv, after --")
    args = parser.parse_args()
    extra = [a for a in args.bop_csv if a != "--"]
    args.out.mkdir(parents=True, exist_ok=True)
    dataset = copies(LMO_DEV, args.images, args.out)
    results = args.out / "results"
    shutil.rmtree(results, ignore_errors=True)
    genflow = Path(sys.executable).with_name("genflow")
    command = [str(genflow), "bop-csv", str(dataset), "--detections", str(args.out / "detections.json"), "--out-dir", str(results), *extra]
    journal = results / (CSV + ".journal")
    samples = []  # (seconds, images done, driver MB, [worker MB ...])
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while process.poll() is None:
        done = len(journal.read_text().splitlines()) if journal.exists() else 0
        workers = [resident_mb(p) for p in workers_of(process.pid)]
        samples.append((time.perf_counter() - start, done, resident_mb(process.pid), [w for w in workers if w > 0]))
        time.sleep(args.every)
    if process.returncode != 0:
        raise SystemExit(f"bop-csv failed ({process.returncode}): {process.stderr.read()[-2000:]}")
    wall = time.perf_counter() - start
    done = len(journal.read_text().splitlines())

    def at(fraction: float):
        return min((s for s in samples if s[1] >= fraction * done), key=lambda s: s[1], default=samples[-1])

    table = Table(title=f"genflow bop-csv {' '.join(extra) or '(defaults)'}: {done} images, {wall / done:.2f} s/image wall; "
                        f"{cpu_model()}, {datetime.date.today()}")
    for column in ("images done", "driver MB", "workers MB (each)", "total MB"):
        table.add_column(column, justify="right")
    for fraction in (0.1, 0.5, 1.0):
        t, n, driver, workers = at(fraction)
        table.add_row(str(n), f"{driver:.0f}", " ".join(f"{w:.0f}" for w in workers), f"{driver + sum(workers):.0f}")
    Console().print(table)
    late = [s for s in samples if done / 2 <= s[1] < done and s[3]]  # before the workers stop
    if len(late) >= 2 and late[-1][1] > late[0][1]:
        totals = np.array([s[2] + sum(s[3]) for s in late])
        slope = np.polyfit([s[1] for s in late], totals, 1)[0]
        print(f"growth over the second half: {100 * slope:+.1f} MB per 100 images (total resident, fitted over {len(late)} samples); "
              f"peak total {max(s[2] + sum(s[3]) for s in samples):.0f} MB")


if __name__ == "__main__":
    main()
