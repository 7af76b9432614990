"""Do two versions of genflow give the same poses? The main commands on the bundled example, run by
the working tree and by a git revision (checked out into a temporary worktree), and per command the
largest difference between their rows (R, t, score), with the error of each version's poses against
the example's ground truth.

    .venv/bin/python benchmarks/same_poses.py --base HEAD~3

For a change that is meant to keep behaviour (a redesign): every row should read 0.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
sys.path.insert(0, str(SRC))

from genflow_cli.geometry.se3 import rotation_error_deg  # noqa: E402
from genflow_cli.io.results import read_results  # noqa: E402
from revision import checked_out  # noqa: E402

EX = "examples/lmo"
INPUTS = [f"{EX}/rgb", "--meshes", f"{EX}/models", "--camera", f"{EX}/camera.json"]
ESTIMATE = ["estimate", *INPUTS, "--detections", f"{EX}/detections.json"]
REFINE = ["refine", *INPUTS, "--init", f"{EX}/poses_init.csv"]
DEPTH = ["--depth", f"{EX}/depth"]
COMMANDS = {
    "estimate RGB-D": ESTIMATE + DEPTH,
    "estimate RGB": ESTIMATE,
    "estimate --scorer learned --hypotheses 3": ESTIMATE + ["--scorer", "learned", "--hypotheses", "3"],
    "refine RGB-D": REFINE + DEPTH,
    "refine RGB": REFINE,
    "refine --backend classical (9 starts)": REFINE + ["--backend", "classical"],
    "refine --backend classical --starts 1 RGB-D": REFINE + ["--backend", "classical", "--starts", "1"] + DEPTH,
}


def run(src: Path, cwd: Path, args: list[str], out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(src)}
    subprocess.run([sys.executable, "-m", "genflow_cli", "-q", *args, "--out", str(out)], cwd=cwd, env=env, check=True)


def errors(path: Path) -> tuple[float, float]:
    """Median rotation (deg) and translation (mm) error against the example's ground truth."""
    truth = {r.obj_id: r for r in read_results(ROOT / EX / "poses_gt.csv")}
    rows = read_results(path)
    rot = [float(rotation_error_deg(r.R, truth[r.obj_id].R)) for r in rows]
    trans = [float(np.linalg.norm(r.t - truth[r.obj_id].t)) for r in rows]
    return float(np.median(rot)), float(np.median(trans))


def difference(a: Path, b: Path) -> float:
    rows_a, rows_b = read_results(a), read_results(b)
    if [r.obj_id for r in rows_a] != [r.obj_id for r in rows_b]:
        return float("inf")
    return max(max(np.abs(x.R - y.R).max(), np.abs(x.t - y.t).max(), abs(x.score - y.score)) for x, y in zip(rows_a, rows_b))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="git revision to compare the working tree with")
    parser.add_argument("--commands", nargs="+", default=list(COMMANDS), choices=list(COMMANDS), metavar="NAME")
    args = parser.parse_args()
    with checked_out(args.base) as base, tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        table = Table(title=f"Same poses? working tree against {args.base} (examples/lmo)")
        for col in ("command", "max |difference|", "base: median deg / mm", "tree: median deg / mm"):
            table.add_column(col, justify="right")
        for name in args.commands:
            outs = [tmp / f"{label}-{i}.csv" for i, label in enumerate(("base", "tree"))]
            run(base / "src", base, COMMANDS[name], outs[0])
            run(SRC, ROOT, COMMANDS[name], outs[1])
            cells = [f"{d:.1f} / {t:.1f}" for d, t in map(errors, outs)]
            table.add_row(name, f"{difference(*outs):.3g}", *cells)
        Console(width=140).print(table)


if __name__ == "__main__":
    main()
