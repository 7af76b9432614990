"""Seconds per outer iteration of the GenFlow network (all N = 8 updates, PnP included), forward and
forward + backward (the training loss over all updates), B = 1 and 4, per preset and crop size; and
of the whole refinement loop with the genflow backend (crop, render, network, the loop's PnP) on the
shipped LM-O example image, one object and all eight; and 40 crops of the shipped preset taken
through the network at once or in chunks (on a CPU a crop costs more in a larger batch).

Run: .venv/bin/python benchmarks/network_benchmark.py [--threads 1 2] [--repeats 5] [--tables chunks]
Inputs are random images and a rendered-looking depth: a hemisphere covering about half the crop
(the share of a crop an object fills); time does not depend on the pixels' values. Each row is the
median (and minimum) over repeats after one warm-up. A shared machine slows multi-threaded runs
most (threads wait for each other at every operation), so the load average is printed and thread
counts are compared. The networks are untrained: speed does not depend on the weights.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from genflow_cli.config import GuardConfig, RefineConfig
from genflow_cli.geometry.se3 import perturb_pose
from genflow_cli.io.bop import read_camera, read_scene_gt
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.refine.genflow_backend import GenFlowBackend
from genflow_cli.refine.network import PRESETS, GenFlowNet
from genflow_cli.refine.refiner import Refiner
from genflow_cli.train.losses import refiner_loss
from machine import cpu_model

CASES = (("default", 256), ("small", 256), ("small", 128))
BATCHES = (1, 4)
TABLES = ("network", "loop", "chunks")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"




def timing(median_min: tuple[float, float]) -> str:
    return f"{median_min[0]:.3f} ({median_min[1]:.3f})"


def inputs(B: int, S: int) -> dict:
    g = torch.Generator().manual_seed(0)
    v, u = torch.meshgrid(torch.arange(S, dtype=torch.float32), torch.arange(S, dtype=torch.float32), indexing="ij")
    r2 = ((u - S / 2) ** 2 + (v - S / 2) ** 2) / (0.4 * S) ** 2
    depth = torch.where(r2 < 1, 600 - 60 * (1 - r2).clamp_min(0).sqrt(), torch.zeros(())).expand(B, S, S).contiguous()
    K = torch.tensor([[2.0 * S, 0, S / 2], [0, 2.0 * S, S / 2], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    pose = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    pose[:, 2, 3] = 660.0
    gt = pose.clone()
    gt[:, :3, 3] += torch.tensor([3.0, -2.0, 10.0], dtype=torch.float64)
    return {
        "observed": torch.rand(B, 3, S, S, generator=g),
        "rendered": torch.rand(B, 3, S, S, generator=g),
        "depth": depth,
        "K": K,
        "pose": pose,
        "gt": gt,
        "points": torch.randn(B, 512, 3, generator=g, dtype=torch.float64) * 50,
    }


def seconds(net: GenFlowNet, x: dict, backward: bool, repeats: int) -> tuple[float, float]:
    def step():
        out = net(x["observed"], x["rendered"], x["depth"], x["K"], x["pose"])
        if backward:
            refiner_loss(out, x["gt"], x["depth"], x["depth"], x["K"], x["points"]).total.backward()

    net.train(backward)
    times = []
    with torch.set_grad_enabled(backward):
        for i in range(repeats + 1):
            net.zero_grad(set_to_none=True)
            start = time.perf_counter()
            step()
            if i:  # the first is a warm-up
                times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def chunked_seconds(net: GenFlowNet, crops: int, chunks: list[int], repeats: int) -> dict[int, tuple[float, float]]:
    """Forward seconds for `crops` crops (the small preset's 128 px) taken `chunk` at a time, per
    chunk size, the sizes alternating within each repeat so that the machine's drift hits all alike."""
    x = inputs(crops, 128)
    names = ("observed", "rendered", "depth", "K", "pose")
    runs: dict[int, list[float]] = {c: [] for c in chunks}
    net.eval()
    with torch.no_grad():
        for i in range(repeats + 1):
            for chunk in chunks:
                start = time.perf_counter()
                for j in range(0, crops, chunk):
                    net(*(x[name][j:j + chunk] for name in names))
                if i:  # the first is a warm-up
                    runs[chunk].append(time.perf_counter() - start)
    return {c: (statistics.median(t), min(t)) for c, t in runs.items()}


def loop_seconds(net: GenFlowNet, n_objects: int, repeats: int) -> tuple[float, float]:
    """Per outer iteration of Refiner.refine on the example image: (time of 3 iterations - time of 1) / 2,
    so that the final render and score, paid once per call, are left out."""
    camera = read_camera(EXAMPLE / "camera.json")
    gt = read_scene_gt(EXAMPLE / "scene_gt.json")[3][:n_objects]
    meshes = MeshLibrary(EXAMPLE / "models")
    models = [meshes.get(g.obj_id) for g in gt]
    poses = perturb_pose(np.stack([g.pose for g in gt]), np.random.default_rng(0))
    image = read_rgb(EXAMPLE / "rgb" / "000003.png")
    backend = GenFlowBackend(net)
    guards = GuardConfig(min_certainty=0.0)  # an untrained network is unsure: its certainty guard would stop the loop early
    times = {}
    for iterations in (1, 3):
        refiner = Refiner(backend, RefineConfig(iterations=iterations, guards=guards))
        refiner.refine(image, camera.K, models, poses)  # warm-up: meshes uploaded, buffers allocated
        runs = []
        for _ in range(repeats):
            start = time.perf_counter()
            refiner.refine(image, camera.K, models, poses)
            runs.append(time.perf_counter() - start)
        times[iterations] = runs
    per = [(b - a) / 2 for a, b in zip(times[1], times[3])]
    return statistics.median(per), min(per)


def network_table(args) -> Table:
    table = Table(title="GenFlow network: seconds per outer iteration (8 updates), median (min)")
    for column in ("preset", "crop", "batch", "threads", "forward", "forward + backward"):
        table.add_column(column, justify="right")
    for threads in dict.fromkeys(args.threads):
        torch.set_num_threads(threads)
        for preset, size in CASES:
            torch.manual_seed(0)
            net = GenFlowNet(PRESETS[preset])
            for B in BATCHES:
                x = inputs(B, size)
                fwd = seconds(net, x, False, args.repeats)
                bwd = seconds(net, x, True, max(2, args.repeats // 2))
                table.add_row(preset, str(size), str(B), str(threads), timing(fwd), timing(bwd))
    return table


def loop_table(args) -> Table:
    loop = Table(title="Refinement loop, genflow backend (default preset, 256 crops, RGB): seconds per outer iteration")
    for column in ("objects", "threads", "median (min)"):
        loop.add_column(column, justify="right")
    for threads in dict.fromkeys(args.threads):
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        net = GenFlowNet(PRESETS["default"])
        for n in (1, 8):
            loop.add_row(str(n), str(threads), timing(loop_seconds(net, n, max(2, args.repeats // 2))))
    return loop


def chunk_table(args) -> Table:
    chunked = Table(title=f"{args.crops} crops (small preset, 128 px) through the network, this many at a time "
                          f"(genflow_backend.CPU_CHUNK): forward seconds, median (min)")
    for column in ("at a time", "threads", "seconds", "against one batch"):
        chunked.add_column(column, justify="right")
    for threads in dict.fromkeys(args.threads):
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        times = chunked_seconds(GenFlowNet(PRESETS["small"]), args.crops, args.chunks, args.repeats)
        whole = times.get(args.crops, times[max(times)])[0]
        for chunk, t in times.items():
            chunked.add_row(str(chunk), str(threads), timing(t), f"{t[0] / whole:.2f}")
    return chunked


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[torch.get_num_threads(), 1])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--crops", type=int, default=40, help="for the chunk table: an lmo-dev image's first round (8 detections x 5)")
    parser.add_argument("--chunks", type=int, nargs="+", default=[40, 20, 8, 4])
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES))
    args = parser.parse_args()
    console = Console()
    load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    console.print(f"{datetime.datetime.now():%Y-%m-%d %H:%M}  {cpu_model()}, load average {load}  "
                  f"torch {torch.__version__}")
    if "network" in args.tables:
        console.print(network_table(args))
    if "loop" in args.tables:
        console.print(loop_table(args))
    if "chunks" in args.tables:
        console.print(chunk_table(args))
    console.print(f"load average after: {' / '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
