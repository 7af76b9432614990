"""The estimate's rounds of refinement (SelectionConfig: cull_after, cull_to, screen_iterations): which
schedule keeps the accuracy for the least refinement time.

`genflow bop-csv`'s pipeline, in this process, on a BOP dataset (default lmo-dev) from ground-truth
boxes and visible masks (estimate_benchmark.py --masks), once per schedule. The coarse hypotheses do
not depend on the schedule: each detection's are computed once and reused by every schedule, so a
schedule costs its refinement alone. Prints per schedule mean(AR_MSSD, AR_MSPD) and the seconds per
image spent in the refine stages (network, PnP, renders, depth).

    .venv/bin/python benchmarks/refine_rounds.py                          # lmo-dev: the old single cull and the default
    .venv/bin/python benchmarks/refine_rounds.py --schedules 3:1 1:3 1:2 2:3 --dataset out/heldout202

A schedule A:C gives all n hypotheses A iterations, each detection's best C the rest of the screening.
"""

from __future__ import annotations

import argparse
import datetime
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.table import Table

from estimate_benchmark import ROOT, gt_jobs
from genflow_cli.build import build_pose_estimator
from genflow_cli.config import PipelineConfig, SelectionConfig
from genflow_cli.estimate import PoseEstimator
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from genflow_cli.pipeline import estimate_work, in_process, run_jobs
from genflow_cli.timing import stage
from machine import cpu_model
from refine_benchmark import LMO_DEV


class CachedCoarse:
    """A CoarseEstimator whose `best` hypotheses are remembered per detection (image, model, box, mask;
    the depth is the image's)."""

    def __init__(self, coarse):
        self.coarse, self.config = coarse, coarse.config
        self.rendered, self.score_poses = coarse.rendered, coarse.score_poses
        self._best = {}

    def best(self, image, K, model, bbox_xywh, mask=None, depth=None):
        key = (image.tobytes(), model.obj_id, tuple(bbox_xywh), None if mask is None else mask.tobytes())
        if key not in self._best:
            self._best[key] = self.coarse.best(image, K, model, bbox_xywh, mask, depth)
        return self._best[key]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=None, help="only the first N target images")
    parser.add_argument("--schedules", nargs="+", default=["3:1", f"{SelectionConfig.cull_after}:{SelectionConfig.cull_to}"],
                        help="A:C per schedule (3:1 is the screening before rounds: all n for the 3 screening iterations)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "refine_rounds")
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    out = args.out / args.dataset.name
    library, jobs, targets = gt_jobs(dataset, out, args.images)
    base = build_pose_estimator(PipelineConfig())
    coarse = CachedCoarse(base.coarse)
    table = Table(title=f"refinement rounds, genflow bop-csv defaults otherwise, {args.dataset.name}: {len(jobs)} images, "
                        f"GT boxes and masks ({cpu_model()}, {datetime.date.today()})")
    for col in ("all n for", "then the best", "AR_MSSD", "AR_MSPD", "mean", "refine s/image"):
        table.add_column(col, justify="right")
    for schedule in args.schedules:
        cull_after, cull_to = (int(v) for v in schedule.split(":"))
        estimator = PoseEstimator(coarse, base.refiner, replace(base.config, cull_after=cull_after, cull_to=cull_to))
        csv = out / f"rounds{cull_after}-{cull_to}_bench-test.csv"
        csv.unlink(missing_ok=True)
        stage.reset()
        run_jobs(jobs, library, "estimate", in_process(estimate_work(estimator, library)), csv)
        refine = sum(seconds for name, seconds in stage.seconds.items() if name.startswith("refine")) / len(jobs)
        report = evaluate(read_results(csv), dataset, targets, vsd=False)
        table.add_row(str(cull_after), str(cull_to), f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}",
                      f"{(report.ar_mssd + report.ar_mspd) / 2:.3f}", f"{refine:.2f}")
        Console(width=140).print(table)


if __name__ == "__main__":
    main()
