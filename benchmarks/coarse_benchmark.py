"""Coarse estimation on a BOP dataset (default lmo-dev) from ground-truth boxes: how good is the best
hypothesis before refinement, per sampling strategy and scorer mix, and what it costs.

Detections are each target's visible box (scene_gt_info's bbox_visib) and, with --masks, its visible
mask (the GT render z-buffered against the other annotated objects), as a perfect detector would give.
For each variant it prints the share of instances with a hypothesis "close" to the truth (within 15
degrees, symmetry-aware, and 0.1 d): the top-scored one, any of the top n (what the refiner gets), any
of all; what bounds "any close": the share with any rotation within 15 degrees and with any
box-derived translation within 0.1 d, each alone; AR_MSSD and AR_MSPD of the top hypothesis
(BOP'19), renders and seconds per detection.

    .venv/bin/python benchmarks/coarse_benchmark.py                 # boxes only
    .venv/bin/python benchmarks/coarse_benchmark.py --masks         # boxes and visible masks
    .venv/bin/python benchmarks/coarse_benchmark.py --variants gmm grid576 mask+edges --masks
    .venv/bin/python benchmarks/coarse_benchmark.py --masks --variants default --seed 1   # other random draws
"default" is the estimator's defaults: for a masked detection the onboarding templates' best 104,
rendered, then the local search (a box alone: the 2M, then the search); "2m" the 2M (GMM sampling,
2 x 104) and the search as it was before the templates (8 rounds of 96 from 15 degrees), for masked
detections too; "gmm", "grid*" are the paper's sampling alone (no search), "search*", "samples64",
"proxy*" the 2M with another search or proxy; "templates-*" the templates' candidates with that
earlier search ("templates-8x96") or variants of it; all of these use the default scorer. The others name the cues the scorer weighs (with the default sampling and search);
"learned" is the coarse model (`--coarse-checkpoint`, default: the shipped one) with the default
sampling and search, "learned-gmm" the same without the search; "learned+mask" averages its
probability with the mask's IoU ("-gmm": without the search).
"""

from __future__ import annotations

import argparse
import datetime
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from genflow_cli.coarse.estimator import CoarseEstimator, top_distinct
from genflow_cli.coarse.learned import LearnedScorer
from genflow_cli.coarse.scorer import ClassicalScorer, mask_iou
from genflow_cli.config import CoarseConfig, SearchConfig, TemplateConfig
from genflow_cli.eval import evaluate
from genflow_cli.eval.symmetries import symmetry_transformations
from genflow_cli.geometry.camera import grown
from genflow_cli.geometry.se3 import rotation_error_deg
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.detections import mask_box
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import PoseEstimate
from genflow_cli.render import get_renderer
from machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
LMO_DEV = ROOT.parent / "shared" / "data" / "lmo-dev"

CLOSE_DEG, CLOSE_DIAMETERS = 15.0, 0.1
PAPER = SearchConfig(rounds=0)
OLD_SEARCH = SearchConfig(rounds=8, samples=96, sigma_deg=15.0)  # the search before the templates (12-17 to 12-20)
TWO_M = CoarseConfig(templates=TemplateConfig(views=0), search=OLD_SEARCH)  # the 2M rendered hypotheses, then that search
VARIANTS = {  # (config, scorer weights with a mask, scorer weights with a box only)
    "default": (CoarseConfig(), None),
    "2m": (TWO_M, None),
    "gmm": (replace(TWO_M, search=PAPER), None),
    "grid576": (replace(TWO_M, rotations=576, gmm=False, search=PAPER), None),
    "grid208": (replace(TWO_M, rotations=208, gmm=False, search=PAPER), None),
    "gmm-sigma0.25": (replace(TWO_M, sigma_fraction=0.25, search=PAPER), None),
    "gmm-sigma1": (replace(TWO_M, sigma_fraction=1.0, search=PAPER), None),
    "search4": (replace(TWO_M, search=replace(OLD_SEARCH, rounds=4)), None),
    "search12": (replace(TWO_M, search=replace(OLD_SEARCH, rounds=12)), None),
    "search8-all-niches": (replace(TWO_M, search=replace(OLD_SEARCH, narrow=1.0)), None),
    "search12-decay0.8": (replace(TWO_M, search=replace(OLD_SEARCH, rounds=12, decay=0.8)), None),
    "proxy2000": (replace(TWO_M, proxy_faces=2000), None),
    "proxy1000": (replace(TWO_M, proxy_faces=1000), None),
    "samples64": (replace(TWO_M, search=replace(OLD_SEARCH, samples=64)), None),
    "templates-8x96": (CoarseConfig(search=OLD_SEARCH), None),
    "templates-search4": (CoarseConfig(search=replace(OLD_SEARCH, rounds=4, sigma_deg=8.0)), None),
    "templates-search2": (CoarseConfig(search=replace(OLD_SEARCH, rounds=2, sigma_deg=6.0)), None),
    "templates-nosearch": (CoarseConfig(search=PAPER), None),
    "templates-search4-sigma15": (CoarseConfig(search=replace(OLD_SEARCH, rounds=4, decay=0.5)), None),
    "templates-search6": (CoarseConfig(search=replace(OLD_SEARCH, rounds=6, sigma_deg=12.0)), None),
    "templates-samples64": (CoarseConfig(search=replace(OLD_SEARCH, samples=64)), None),
    "templates-candidates48": (CoarseConfig(templates=TemplateConfig(candidates=48), search=OLD_SEARCH), None),
    "mask": (CoarseConfig(), {"mask": 1.0}),
    "mask+edges": (CoarseConfig(), {"mask": 1.0, "edges": 1.0}),
    "mask+edges0.25": (CoarseConfig(), {"mask": 1.0, "edges": 0.25}),
    "mask+edges0.1": (CoarseConfig(), {"mask": 1.0, "edges": 0.1}),
    "mask+edges+colour": (CoarseConfig(), {"mask": 1.0, "edges": 1.0, "colour": 0.5}),
    "edges": (CoarseConfig(), {"edges": 1.0}),
    "edges+colour": (CoarseConfig(), {"edges": 1.0, "colour": 0.5}),
    "colour": (CoarseConfig(), {"colour": 1.0}),
    "region": (CoarseConfig(), {"region": 1.0}),
    "edges+colour+region": (CoarseConfig(), {"edges": 1.0, "colour": 0.5, "region": 0.5}),
    "edges+colour+region1": (CoarseConfig(), {"edges": 1.0, "colour": 0.5, "region": 1.0}),
    "edges+colour+region2": (CoarseConfig(), {"edges": 1.0, "colour": 0.5, "region": 2.0}),
    "edges+region1": (CoarseConfig(), {"edges": 1.0, "region": 1.0}),
    "mask+edges0.1+region0.1": (CoarseConfig(), {"mask": 1.0, "edges": 0.1, "region": 0.1}),
    "learned": (CoarseConfig(), "learned"),
    "learned-gmm": (CoarseConfig(search=PAPER), "learned"),
    "learned+mask": (CoarseConfig(), "learned+mask"),
    "learned+mask-gmm": (CoarseConfig(search=PAPER), "learned+mask"),
}


class LearnedAndMask:
    """The coarse model's probability averaged with the mask cue (the model does not see the mask)."""

    def __init__(self, learned):
        self.learned, self.crop_size = learned, learned.crop_size

    def score(self, view, renders):
        p = self.learned.score(view, renders)
        return p if view.mask is None else (p + mask_iou(renders.mask, view.mask)) / 2


def detections(dataset: BopDataset, meshes: MeshLibrary, with_masks: bool, margin: int = 0):
    """(scene_id, im_id, image, K, gt instance, box, mask or None) per BOP'19 target instance; with
    `margin`, the masks grown by that many px (shrunk if negative) and the box their extent, as a
    worse detector's."""
    out = []
    targets = {(t.scene_id, t.im_id) for t in dataset.targets()}
    for scene_id, im_id in sorted(targets):
        camera = dataset.image_camera(scene_id, im_id)
        gts, infos = dataset.gt(scene_id, im_id), dataset.scene_gt_info(scene_id)[im_id]
        image = read_rgb(dataset.image_path(scene_id, im_id))
        instance = None
        if with_masks:
            models = [meshes.get(g.obj_id) for g in gts]
            scene = get_renderer().render_scene(models, np.stack([g.pose for g in gts]), camera.K, image.shape[1], image.shape[0])
            instance = scene.instance
        for i, (g, info) in enumerate(zip(gts, infos)):
            if info.visib_fract < 0.1:
                continue
            box, mask = info.bbox_visib, None if instance is None else grown(instance == i, margin)
            if mask is not None and not mask.any():
                mask = None  # shrunk to nothing: the box alone
            elif margin and mask is not None:
                box = mask_box(mask)
            out.append((scene_id, im_id, image, camera.K, g, box, mask))
    return out


@dataclass
class VariantFigures:
    """One row of the table: shares of the detections, AR of the top hypothesis, cost."""

    top1_close: float
    top_n_close: float
    any_close: float
    any_rotation: float  # some hypothesis within 15 degrees
    any_translation: float  # some hypothesis within 0.1 d
    ar_mssd: float
    ar_mspd: float
    renders: int  # per detection
    seconds: float  # per detection

    def cells(self) -> list[str]:
        shares = (self.top1_close, self.top_n_close, self.any_close, self.any_rotation, self.any_translation, self.ar_mssd, self.ar_mspd)
        return [f"{v:.3f}" for v in shares] + [str(self.renders), f"{self.seconds:.2f}"]


def _errors(poses, g, model, symmetries) -> tuple[np.ndarray, np.ndarray]:
    """(H,) rotation errors in degrees (symmetry-aware) and (H,) translation errors in diameters."""
    rot = np.min([rotation_error_deg(poses[:, :3, :3], g.R @ s[:3, :3]) for s in symmetries[g.obj_id]], 0)
    return rot, np.linalg.norm(poses[:, :3, 3] - g.t, axis=1) / model.diameter


def run_variant(config, scorer, dets, meshes, dataset, symmetries) -> VariantFigures:
    estimator = CoarseEstimator(scorer, config)
    results, good, top_n, any_good, any_rot, any_trans, renders = [], [], [], [], [], [], 0
    start = time.perf_counter()
    for scene_id, im_id, image, K, g, box, mask in dets:
        model = meshes.get(g.obj_id)
        hyps = estimator.hypotheses(image, K, model, box, mask)
        renders = len(hyps.poses)
        best = hyps.poses[0]
        rot, trans = _errors(hyps.poses, g, model, symmetries)
        close = (rot < CLOSE_DEG) & (trans < CLOSE_DIAMETERS)
        good.append(close[0])
        kept = top_distinct(hyps, estimator.count(mask), config.distinct_deg).poses  # what the refiner gets
        kept_rot, kept_trans = _errors(kept, g, model, symmetries)
        top_n.append(((kept_rot < CLOSE_DEG) & (kept_trans < CLOSE_DIAMETERS)).any())
        any_good.append(close.any())
        any_rot.append((rot < CLOSE_DEG).any())
        any_trans.append((trans < CLOSE_DIAMETERS).any())
        results.append(PoseEstimate(scene_id, im_id, g.obj_id, float(hyps.scores[0]), best[:3, :3], best[:3, 3]))
    seconds = (time.perf_counter() - start) / len(dets)
    done = {(d[0], d[1], d[4].obj_id) for d in dets}
    targets = [t for t in dataset.targets() if (t.scene_id, t.im_id, t.obj_id) in done]
    report = evaluate(results, dataset, targets, vsd=False)
    shares = (float(np.mean(x)) for x in (good, top_n, any_good, any_rot, any_trans))
    return VariantFigures(*shares, report.ar_mssd, report.ar_mspd, renders, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=LMO_DEV)
    parser.add_argument("--masks", action="store_true", help="give the detections visible masks")
    parser.add_argument("--variants", nargs="+", default=["default", "gmm", "grid576"], choices=sorted(VARIANTS))
    parser.add_argument("--mask-margin", type=int, default=0, help="with --masks: grow them by this many px (shrink if negative), the box their extent")
    parser.add_argument("--limit", type=int, default=None, help="only the first N instances")
    parser.add_argument("--coarse-checkpoint", type=Path, default=None, help="coarse model for the learned variant")
    parser.add_argument("--seed", type=int, default=0, help="the random draws of the GMM and the search")
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    meshes = MeshLibrary(dataset.models_dir())
    symmetries = {obj_id: symmetry_transformations(info) for obj_id, info in dataset.models_info().items()}
    dets = detections(dataset, meshes, args.masks, args.mask_margin)[: args.limit]
    table = Table(title=f"coarse estimation, {args.dataset.name}, {len(dets)} detections from GT boxes"
                        f"{f' and masks (grown {args.mask_margin:+d} px)' if args.masks else ''} ({cpu_model()}, {datetime.date.today()})")
    for col in ("variant", "top-1 close", "any of top n close", "any close", "any rot < 15", "any t < 0.1 d", "AR_MSSD top-1", "AR_MSPD top-1", "renders/det", "s/det"):
        table.add_column(col, justify="right")
    for name in args.variants:
        config, weights = VARIANTS[name]
        config = replace(config, seed=args.seed)
        if weights in ("learned", "learned+mask"):
            scorer = LearnedScorer(args.coarse_checkpoint)
            scorer = scorer if weights == "learned" else LearnedAndMask(scorer)
        else:
            scorer = ClassicalScorer() if weights is None else ClassicalScorer(masked=weights, boxed=weights)
        table.add_row(name, *run_variant(config, scorer, dets, meshes, dataset, symmetries).cells())
        Console(width=170).print(table)


if __name__ == "__main__":
    main()
