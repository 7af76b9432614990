"""`bop-csv --ray` against the serial run, and the driver's cost per image: a throughput model.

1. The same images (the first --images target images of the dataset, GT boxes and visible masks as
   `estimate_benchmark.py --masks` makes them) through `genflow bop-csv` three times, one run after
   the other: serially with one thread (torch's and Mesa llvmpipe's), with `--ray --ray-workers W` (a
   local Ray started by the run, one thread per worker), and with `--workers W` (local processes of
   one thread). Wall seconds of each whole command (Ray's start included), their ratios to the
   serial run, and whether every pose is identical; and, as the ceiling of any scale-out on the
   machine, two serial runs at once, each on half the images, without Ray.
2. The driver alone: --driver-images jobs whose work returns no pose at once, through `cluster.on_ray`
   and a results writer as `run_jobs` uses them; the driver's CPU seconds and wall seconds per image
   and the time it spends writing (each image's rows synced to disk) are what it costs to hand out an
   image and keep its rows.
3. The model: images per hour for N workers = 3600 * min(N / T, 1 / d), T the per-image seconds of a
   worker (the Ray run's mean), d the driver's CPU plus writing seconds per image; beyond N = T / d
   the driver is the bottleneck.

    .venv/bin/python benchmarks/ray_benchmark.py --images 10 --workers 2
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.table import Table

from coarse_benchmark import LMO_DEV
from estimate_benchmark import target_images, write_gt_detections
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}  # torch's and Mesa llvmpipe's threads


def bop_csv_at_once(dataset: Path, detections: Path, runs: list[tuple[Path, Path, tuple[str, ...]]]) -> float:
    """Wall seconds of `genflow bop-csv` commands started together, one per (targets, out-dir,
    extra options) of `runs`, until the last one ends."""
    commands = [[str(ROOT / ".venv" / "bin" / "genflow"), "bop-csv", str(dataset), "--detections", str(detections),
                 "--targets", str(targets), "--out-dir", str(out), "--dataset-name", "bench", *extra]
                for targets, out, extra in runs]
    start = time.perf_counter()
    running = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, **ONE_THREAD})
               for c in commands]
    for command, process in zip(commands, running):
        _, errors = process.communicate()
        if process.returncode != 0:
            sys.exit(f"{' '.join(command)} failed:\n{errors[-2000:]}")
    return time.perf_counter() - start


def first_targets(dataset: BopDataset, images: int, out: Path, part: slice = slice(None)) -> Path:
    """A targets file with the first `images` target images of the dataset (`part` of them)."""
    keep = sorted(target_images(dataset, images))[part]
    rows = [{"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": t.obj_id, "inst_count": t.inst_count or 1}
            for t in dataset.targets() if (t.scene_id, t.im_id) in keep]
    out.write_text(json.dumps(rows))
    return out


def seconds_per_image(rows) -> float:
    """The mean of the images' own seconds (every row of an image carries its image's time)."""
    times = {(r.scene_id, r.im_id): r.time for r in rows}
    return sum(times.values()) / len(times)


def no_work():
    """A worker's work that returns no pose: what is left is the image's trip through Ray and the writer."""
    return lambda job, image, depth: []


def driver_cost(dataset: Path, detections: Path, targets: Path, copies: int, workers: int) -> tuple[float, float, float, int]:
    """The driver's CPU seconds, wall seconds writing (each image's rows are synced to disk before
    the next) and wall seconds in all per image, over the target images repeated `copies` times."""
    from genflow_cli.cluster import on_ray
    from genflow_cli.io.meshes import MeshLibrary
    from genflow_cli.io.streaming import ResultsWriter
    from genflow_cli.pipeline import prepare_bop_jobs

    import ray

    bop = BopDataset(dataset)
    jobs = prepare_bop_jobs(bop, detections, MeshLibrary(bop.models_dir()), targets)
    jobs = [replace(job, im_id=job.im_id + 100000 * k) for k in range(copies) for job in jobs]
    ray.init(num_cpus=workers, logging_level="WARNING")
    try:
        with tempfile.TemporaryDirectory() as tmp, ResultsWriter(Path(tmp) / "rows.csv") as writer:
            source = on_ray(no_work, workers=workers)(jobs)
            first = next(source)  # the workers are up: from here on it is the steady state
            cpu, wall, writing = time.process_time(), time.perf_counter(), 0.0
            for job, rows in source:
                start = time.perf_counter()
                writer.commit(rows, (job.scene_id, job.im_id))
                writing += time.perf_counter() - start
            cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
            del first
    finally:
        ray.shutdown()
    n = len(jobs) - 1
    return cpu / n, writing / n, wall / n, n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=10, help="the first N target images")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--driver-images", type=int, default=400, help="jobs for the driver's cost (the images repeated)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "ray_benchmark")
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    detections = args.out / "gt_detections_masks.json"
    write_gt_detections(dataset, detections, with_masks=True)
    targets = first_targets(dataset, args.images, args.out / "targets.json")
    name = "genflow_bench-test.csv"

    runs = {}
    serial = ("--workers", "1")  # bop-csv's default is a worker per core
    for label, extra in (("serial, 1 thread", serial), (f"--ray, {args.workers} workers of 1 thread", ("--ray", "--ray-workers", str(args.workers))),
                         (f"--workers {args.workers} (local processes, no Ray)", ("--workers", str(args.workers)))):
        out = Path(tempfile.mkdtemp(dir=args.out))
        wall = bop_csv_at_once(args.dataset, detections, [(targets, out, extra)])
        runs[label] = (wall, read_results(out / name))
    halves = (first_targets(dataset, args.images, args.out / "first_half.json", slice(0, args.images // 2)),
              first_targets(dataset, args.images, args.out / "second_half.json", slice(args.images // 2, None)))
    pair_out = Path(tempfile.mkdtemp(dir=args.out))
    pair_wall = bop_csv_at_once(args.dataset, detections, [(half, pair_out / half.stem, serial) for half in halves])
    runs["2 serial runs at once, half the images each (no Ray)"] = (
        pair_wall, [r for half in halves for r in read_results(pair_out / half.stem / name)])
    (serial_wall, serial_rows), (_, ray_rows), (_, local_rows), _ = runs.values()
    key = lambda rows: {(r.scene_id, r.im_id, r.obj_id): (r.score, r.R.tobytes(), r.t.tobytes()) for r in rows}
    identical = key(serial_rows) == key(ray_rows) == key(local_rows)
    images = len({(r.scene_id, r.im_id) for r in serial_rows})

    console = Console()
    table = Table(title=f"bop-csv on the first {images} images of {args.dataset.name} ({datetime.date.today()}, {cpu_model()}, {os.cpu_count()} cores)")
    for column in ("run", "wall s", "images/hour", "mean s/image (worker)", "speed-up"):
        table.add_column(column)
    for label, (wall, rows) in runs.items():
        table.add_row(label, f"{wall:.1f}", f"{3600 * images / wall:.0f}", f"{seconds_per_image(rows):.1f}", f"{serial_wall / wall:.2f}x")
    console.print(table)
    console.print(f"identical poses: {identical} ({len(serial_rows)} rows)")

    cpu, writing, wall, n = driver_cost(args.dataset, detections, targets, max(1, args.driver_images // images), args.workers)
    console.print(f"driver, {n} images of no work through {args.workers} workers, per image: {1000 * cpu:.2f} ms CPU, "
                  f"{1000 * writing:.2f} ms writing its rows, {1000 * wall:.2f} ms wall in all")
    d = cpu + writing  # the driver's busy time per image, at most (the CPU also counts the writing's own)
    worker_s = seconds_per_image(ray_rows)
    model = Table(title=f"throughput model: 3600 * min(N / {worker_s:.1f} s, 1 / {1000 * d:.2f} ms); the driver limits beyond N = {worker_s / d:.0f}")
    model.add_column("workers N")
    model.add_column("images/hour")
    for workers in (1, 2, 8, 32, 128, 512):
        model.add_row(str(workers), f"{3600 * min(workers / worker_s, 1 / d):.0f}")
    console.print(model)


if __name__ == "__main__":
    main()
