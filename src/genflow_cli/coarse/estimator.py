"""Coarse estimation for one detection (paper 3.1): 2M rendered hypotheses, scored, the best n kept.

    M rotations (super-Fibonacci) ─► translation from the box ─► render in the box's crop ─► score
    top k ─► M more rotations from the GMM around them ─► translation, render, score
    best distinct rotations ─► local search (search.py; beyond the paper) ─► all by score ─► the top n
    go to the refiner

A detection with a mask, when the config has templates (templates.py; beyond the paper), skips the
2M: the object's onboarding templates, matched to the mask, name the candidates that are rendered
and scored, and the local search climbs from those.

Each step's hypotheses (the M, the GMM's M, each round of the search) are rendered in one batch, in
one crop around the detection's box, and scored in one call. The crop is the scorer's `crop_size`
where it has one (the size the learned model was trained at), else the config's.

A box alone, with a second scorer (`box_second`; `--scorer auto`), gets the best half of its n
from each scorer's own search. With the sensor's depth, the top n whose box-fitted depth the sensor
contradicts within the mask (or the box alone) are slid onto it before they go (`onto_depth`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import CoarseConfig
from ..geometry.camera import box_mask, crop_around_box, grown
from ..geometry.poses import along_line_of_sight, extreme_points, pose_matrix
from ..io.meshes import ObjectModel, PerModel
from ..render import get_renderer
from ..stages import CoarseView, Hypotheses, Renders, Scorer
from ..timing import stage
from .gmm import gmm_rotations
from .proxy import coarse_proxy
from .rotations import spacing_deg, super_fibonacci
from .scorer import ClassicalScorer
from .search import distinct, local_search
from .templates import line_of_sight, onboard
from .translation import depth_gap, translations_from_box


@dataclass
class CoarseEstimator:
    scorer: Scorer = field(default_factory=ClassicalScorer)
    config: CoarseConfig = field(default_factory=CoarseConfig)
    # a box alone also gets the best of this scorer's own hypotheses, half of its n (`--scorer auto`:
    # the weights-free scorer beside the coarse model; see `best`)
    box_second: Scorer | None = None

    def __post_init__(self):
        self.crop_size = getattr(self.scorer, "crop_size", self.config.crop_size)  # a network's: what it was trained at
        self.grid = super_fibonacci(self.config.rotations)
        self.sigma_deg = self.config.sigma_fraction * spacing_deg(self.grid)
        self._prepared = PerModel(lambda model: (extreme_points(model.vertices), coarse_proxy(model, self.config.proxy_faces)))  # and the render proxy
        self._templates = PerModel(lambda model: onboard(self._prepared(model)[1], self.config.templates))

    def _view(self, image: np.ndarray, K: np.ndarray, bbox_xywh, mask: np.ndarray | None):
        crop = crop_around_box(bbox_xywh, self.crop_size)
        mask_crop = None if mask is None else crop.apply(mask.astype(np.uint8), nearest=True) > 0
        return CoarseView(crop.apply(image), mask_crop, crop.box(bbox_xywh)), crop.K(K)

    def hypotheses(self, image: np.ndarray, K: np.ndarray, model: ObjectModel, bbox_xywh, mask: np.ndarray | None = None,
                   scorer: Scorer | None = None) -> Hypotheses:
        """All hypotheses for a detection (box, optional full-image mask): the templates' candidates
        where there is a mask and the config has templates, else 2M (M without the GMM); and those
        of the local search; ranked and searched by `scorer` (default: the estimator's)."""
        c, scorer = self.config, scorer or self.scorer
        rng = np.random.default_rng(c.seed)
        view, K_crop = self._view(image, K, bbox_xywh, mask)
        templated = self.templated(mask)
        rotations = self._candidates(model, mask, bbox_xywh, K) if templated else self.grid
        poses = self._poses(model, rotations, bbox_xywh, K)
        scores = self._score(view, model, poses, K_crop, scorer)
        if c.gmm and not templated:
            best = np.argsort(-scores, kind="stable")[: c.top_k]
            sampled = gmm_rotations(poses[best, :3, :3], c.rotations, self.sigma_deg, rng)
            more = self._poses(model, sampled, bbox_xywh, K)
            poses, scores = np.concatenate([poses, more]), np.concatenate([scores, self._score(view, model, more, K_crop, scorer)])
        poses, scores = local_search(poses, scores, lambda rotations: self._poses(model, rotations, bbox_xywh, K),
                                     lambda drawn: self._score(view, model, drawn, K_crop, scorer), c.search, rng)
        order = np.argsort(-scores, kind="stable")
        return Hypotheses(poses[order], scores[order])

    def templated(self, mask: np.ndarray | None) -> bool:
        """Whether a detection's hypotheses start from the templates (it has a mask, the config templates)."""
        return self.config.templates.views > 0 and mask is not None

    def count(self, mask: np.ndarray | None) -> int:
        """n, the hypotheses a detection gets: the templates' where they start it (their candidates
        need fewer), else the config's."""
        return self.config.templates.hypotheses if self.templated(mask) else self.config.hypotheses

    def best(self, image: np.ndarray, K: np.ndarray, model: ObjectModel, bbox_xywh, mask: np.ndarray | None = None,
             depth: np.ndarray | None = None) -> Hypotheses:
        """What the refiner starts from: the `count` best hypotheses, distinct (`top_distinct`); for a
        box alone with a `box_second` scorer, the best n - n // 2 of this scorer's and the best n // 2
        of that one's (each finds turns the other misses: docs/benchmarks.md, section 6; each half
        keeps its own scorer's scores); with the sensor's depth, each slid onto it where it
        contradicts the box (`onto_depth`)."""
        n, apart = self.count(mask), self.config.distinct_deg
        seconds = n // 2 if mask is None and self.box_second is not None else 0  # the second scorer's share
        top = top_distinct(self.hypotheses(image, K, model, bbox_xywh, mask), n - seconds, apart)
        if seconds:
            more = top_distinct(self.hypotheses(image, K, model, bbox_xywh, mask, self.box_second), seconds, apart)
            top = Hypotheses(np.concatenate([top.poses, more.poses]), np.concatenate([top.scores, more.scores]))
        if depth is None:
            return top
        region = mask if mask is not None else box_mask(bbox_xywh, depth.shape)
        return Hypotheses(self.onto_depth(top.poses, model, K, bbox_xywh, region, depth), top.scores)

    def onto_depth(self, poses: np.ndarray, model: ObjectModel, K: np.ndarray, bbox_xywh, mask: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The poses, each moved along its line of sight by the median gap between the sensor's depth
        and its render within the mask's inner part (a detector's mask edge may lie on the
        background; for a box alone the caller passes the box's pixels) where that gap is more than
        `depth_slide_share` of its distance. The box sets a hypothesis' depth from its size, and a
        box a few pixels too large around a small or thin object puts it far nearer than the sensor
        shows it, farther than the refiner's depth step reaches; a smaller gap is left to that step:
        sliding every hypothesis cost the held-out synthetic objects (docs/benchmarks.md, section 4)."""
        c = self.config
        crop = crop_around_box(bbox_xywh, self.crop_size)
        inner = crop.apply(grown(mask, -c.depth_erosion_px), nearest=True)
        region = inner if inner.sum() >= c.depth_min_pixels else crop.apply(mask, nearest=True)
        observed = crop.apply(depth.astype(np.float32), nearest=True)
        with stage("coarse.render"):
            rendered = get_renderer().render(self._prepared(model)[1], poses, crop.K(K), self.crop_size, self.crop_size).depth
        out = poses.copy()
        for i, r in enumerate(rendered):
            gap = depth_gap(r, observed, region, c.depth_min_pixels)
            if gap is not None and abs(gap) > c.depth_slide_share * poses[i][2, 3]:
                out[i] = along_line_of_sight(poses[i], gap)
        return out

    def rendered(self, image: np.ndarray, K: np.ndarray, model: ObjectModel, bbox_xywh, mask: np.ndarray | None,
                 poses: np.ndarray) -> tuple[CoarseView, Renders]:
        """The detection's crop and given poses (refined hypotheses) rendered in it: what the
        scorer rates them on (`score_poses`), and the pick's other cues too."""
        view, K_crop = self._view(image, K, bbox_xywh, mask)
        return view, self._render(model, poses, K_crop)

    def score_poses(self, view: CoarseView, renders: Renders, scorer: Scorer | None = None) -> np.ndarray:
        """(P,) the scores of poses `rendered` in the detection's crop, by `scorer` (default: the estimator's)."""
        with stage("coarse.score"):
            return (scorer or self.scorer).score(view, renders)

    def _candidates(self, model: ObjectModel, mask: np.ndarray, bbox_xywh, K) -> np.ndarray:
        """(C, 3, 3) camera-frame rotations of the templates that match the mask best, distinct."""
        c = self.config.templates
        with stage("coarse.onboard"):  # once per object and run, or loaded from the cache
            templates = self._templates(model)
        with stage("coarse.templates"):
            keep = distinct(templates.rotations, templates.ranked(mask, bbox_xywh, c.size), c.candidates, c.separation_deg)
        return line_of_sight(K, bbox_xywh) @ templates.rotations[keep]

    def _poses(self, model: ObjectModel, rotations: np.ndarray, bbox, K) -> np.ndarray:
        return pose_matrix(rotations, translations_from_box(self._prepared(model)[0], rotations, bbox, K, model.diameter))

    def _render(self, model: ObjectModel, poses: np.ndarray, K_crop) -> Renders:
        S = self.crop_size
        with stage("coarse.render"):
            out = get_renderer().render(self._prepared(model)[1], poses, K_crop, S, S)
        return Renders(out.rgb, out.mask)

    def _score(self, view: CoarseView, model: ObjectModel, poses: np.ndarray, K_crop, scorer: Scorer | None = None) -> np.ndarray:
        return self.score_poses(view, self._render(model, poses, K_crop), scorer)


def top_distinct(hyps: Hypotheses, n: int, separation_deg: float = 0.0) -> Hypotheses:
    """The best n of `hyps`, each at least `separation_deg` from the better ones kept while there are
    such, then the next best: the refiner gets distinct starts, not n copies of one peak."""
    keep = distinct(hyps.poses[:, :3, :3], np.arange(len(hyps.poses)), n, separation_deg)
    keep = sorted(keep + [i for i in range(len(hyps.poses)) if i not in keep][: n - len(keep)])
    return Hypotheses(hyps.poses[keep], hyps.scores[keep])
