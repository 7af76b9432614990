"""`genflow bop-csv`'s pipeline under other settings than the defaults, one after the other in this
process: which trade of accuracy for time to make.

On a BOP dataset (default lmo-dev) from ground-truth boxes and visible masks (estimate_benchmark.py
--masks; or boxes alone, or the masks grown or made rough, as its options make them), with the
dataset's depth where it has it (bop-csv's default) unless --rgb, once per variant; prints per
variant AR_MSSD, AR_MSPD, their mean, the seconds per image (all of it, and the coarse and refine
stages'), the same images and detections for every variant.

    .venv/bin/python benchmarks/pipeline_variants.py                                  # default, no-templates
    .venv/bin/python benchmarks/pipeline_variants.py --variants default h5 samples64 --dataset out/heldout202
    .venv/bin/python benchmarks/pipeline_variants.py --variants default no-region --dataset out/heldout202 --rgb   # without its depth
    .venv/bin/python benchmarks/pipeline_variants.py --variants default screen-updates8 --checkpoint CKPT   # other weights

Variants: "default" (PipelineConfig()); "no-templates" (the 2M, as before onboarding templates);
"h5", "h3", "h10": hypotheses a detection (with and without templates); "samples64", "samples48":
search samples a round; "search6": 6 rounds from 12 degrees ("samples64" and "search6" are the
defaults since 12-20, kept to rebuild docs/benchmarks.md's rows); "search4", "search5": 4 or 5
rounds (the first ones: the turns as large); "search8x96": the search before 12-20 (8 rounds of 96 from 15
degrees); "candidates48": 48 templates rendered; "cull2": each detection's best 2 (not 3) go on after the
first iteration; "screen2": they go on for 2 iterations (not 3) before its best alone does; "pnp2048": the refiner's PnP
on 2048 correspondences an object (not 4096); "screen-updates8", "screen-updates2": the network's inner
updates in the screening iterations (the default 4 since 12-21; 8 before); "classical", "coarse96",
"coarse64": the weights-free scorer, at the default 128 px or a smaller coarse crop; "no-region", "region1": the pick
without the colour-region cue (features/region.py) or with it at the other cues' full weight; and "+"-joined combinations ("h5+samples64"): the
code of 12-20 before the templates is "no-templates+h10+search8x96".
"""

from __future__ import annotations

import argparse
import datetime
import time
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.table import Table

from estimate_benchmark import ROOT, gt_jobs
from genflow_cli.build import build_pose_estimator
from genflow_cli.config import PipelineConfig
from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import read_results
from genflow_cli.pipeline import estimate_work, in_process, run_jobs
from genflow_cli.timing import stage
from machine import cpu_model
from refine_benchmark import LMO_DEV


def _coarse(config: PipelineConfig, **changes) -> PipelineConfig:
    return replace(config, coarse=replace(config.coarse, **changes))


def _search(config: PipelineConfig, **changes) -> PipelineConfig:
    return _coarse(config, search=replace(config.coarse.search, **changes))


def _templates(config: PipelineConfig, **changes) -> PipelineConfig:
    return _coarse(config, templates=replace(config.coarse.templates, **changes))


def _hypotheses(config: PipelineConfig, n: int) -> PipelineConfig:
    """n for every detection, as `--hypotheses n` sets it."""
    return _coarse(_templates(config, hypotheses=n), hypotheses=n)


CHANGES = {  # name -> what it changes in a configuration
    "default": lambda c: c,
    "no-templates": lambda c: _templates(c, views=0),
    "h5": lambda c: _hypotheses(c, 5),
    "h3": lambda c: _hypotheses(c, 3),
    "h10": lambda c: _hypotheses(c, 10),
    "search8x96": lambda c: _search(c, rounds=8, samples=96, sigma_deg=15.0),
    "samples64": lambda c: _search(c, samples=64),
    "samples48": lambda c: _search(c, samples=48),
    "search6": lambda c: _search(c, rounds=6, sigma_deg=12.0),
    "search4": lambda c: _search(c, rounds=4),
    "search5": lambda c: _search(c, rounds=5),
    "candidates48": lambda c: _templates(c, candidates=48),
    "cull2": lambda c: replace(c, selection=replace(c.selection, cull_to=2)),
    "screen2": lambda c: replace(c, selection=replace(c.selection, screen_iterations=2)),
    "pnp2048": lambda c: replace(c, refine=replace(c.refine, max_correspondences=2048)),
    "screen-updates8": lambda c: replace(c, selection=replace(c.selection, screen_updates=8)),
    "screen-updates2": lambda c: replace(c, selection=replace(c.selection, screen_updates=2)),
    "no-region": lambda c: replace(c, selection=replace(c.selection, region_weight=0.0)),
    "region1": lambda c: replace(c, selection=replace(c.selection, region_weight=1.0)),
    "classical": lambda c: replace(c, scorer="classical"),
    "coarse96": lambda c: _coarse(replace(c, scorer="classical"), crop_size=96),
    "coarse64": lambda c: _coarse(replace(c, scorer="classical"), crop_size=64),
}


def variant(name: str) -> PipelineConfig:
    config = PipelineConfig()
    for part in name.split("+"):
        if part not in CHANGES:
            raise SystemExit(f"unknown variant part {part!r}: use {', '.join(CHANGES)}, joined by +")
        config = CHANGES[part](config)
    return config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--images", type=int, default=None, help="only the first N target images")
    parser.add_argument("--variants", nargs="+", default=["default", "no-templates"])
    parser.add_argument("--rgb", action="store_true", help="leave the dataset's depth unread: the RGB pipeline")
    parser.add_argument("--boxes", action="store_true", help="GT boxes alone, no masks")
    parser.add_argument("--mask-margin", type=int, default=0, help="the masks grown by this many pixels (shrunk if negative)")
    parser.add_argument("--rough-masks", action="store_true", help="the masks given a rough boundary, 1-3 px off (estimate_benchmark's)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="GenFlow weights other than the shipped ones")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "pipeline_variants")
    args = parser.parse_args()
    configs = {name: replace(variant(name), checkpoint=args.checkpoint) for name in args.variants}
    dataset = BopDataset(args.dataset)
    out = args.out / args.dataset.name
    library, jobs, targets = gt_jobs(dataset, out, args.images, not args.boxes, args.mask_margin, args.rough_masks)
    if args.rgb:
        jobs = [replace(job, depth_path=None) for job in jobs]
    given = "GT boxes alone" if args.boxes else "GT boxes and masks" + (f" grown {args.mask_margin} px" if args.mask_margin else "") + (", rough" if args.rough_masks else "")
    table = Table(title=f"bop-csv pipeline variants, {args.dataset.name}{' (RGB)' if args.rgb else ''}: {len(jobs)} images, {given} "
                        f"({cpu_model()}, {datetime.date.today()})")
    for col in ("variant", "AR_MSSD", "AR_MSPD", "mean", "s/image", "coarse s/image", "refine s/image"):
        table.add_column(col, justify="right")
    for name, config in configs.items():
        estimator = build_pose_estimator(config)
        csv = out / f"{name}_bench-test.csv"
        csv.unlink(missing_ok=True)
        stage.reset()
        start = time.perf_counter()
        run_jobs(jobs, library, "estimate", in_process(estimate_work(estimator, library)), csv)
        seconds = (time.perf_counter() - start) / len(jobs)
        coarse, refine = (sum(s for n, s in stage.seconds.items() if n.startswith(prefix)) / len(jobs) for prefix in ("coarse", "refine"))
        report = evaluate(read_results(csv), dataset, targets, vsd=False)
        table.add_row(name, f"{report.ar_mssd:.3f}", f"{report.ar_mspd:.3f}", f"{(report.ar_mssd + report.ar_mspd) / 2:.3f}",
                      f"{seconds:.1f}", f"{coarse:.1f}", f"{refine:.1f}")
        Console(width=140).print(table)


if __name__ == "__main__":
    main()
