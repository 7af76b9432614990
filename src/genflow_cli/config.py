"""The settings of every stage, each default defined here once (frozen dataclasses).

    PipelineConfig
    ├── scorer, backend, checkpoints, device        which stages (`build.py` makes them)
    ├── coarse: CoarseConfig                        hypotheses (coarse/)
    │   ├── templates: TemplateConfig               onboarding templates for masked detections
    │   └── search: SearchConfig                    the local search
    ├── refine: RefineConfig                        the render-and-compare loop (refine/refiner.py)
    │   ├── guards: GuardConfig                     when an update is kept (selection.py)
    │   ├── depth: DepthConfig                      the RGB-D step (refine/depth.py)
    │   └── starts: StartsConfig                    multi-start refinement (refine/starts.py)
    └── selection: SelectionConfig                  which refined hypothesis a detection keeps

`PipelineConfig.from_options` takes the CLI's options (and the Python API's keyword options, the
same names): the CLI is options -> configuration -> build -> run. Lengths in mm, angles in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class SearchConfig:
    """The local search after the templates' candidates or the 2M hypotheses (coarse/search.py);
    the defaults were chosen on lmo-dev's bop-csv pipeline (docs/benchmarks.md, section 8)."""

    rounds: int = 6  # 0: no search
    niches: int = 16
    samples: int = 64  # rotations drawn per round, over all niches
    sigma_deg: float = 12.0  # first round's turn, per axis
    decay: float = 0.7  # sigma's factor per round
    separation_deg: float = 30.0
    narrow: float = 0.75  # share of the niches kept after each round (the best, at least 2): 16, 12, 9, 7, ...


@dataclass(frozen=True)
class TemplateConfig:
    """Onboarding templates that rank a masked detection's hypotheses without rendering (coarse/templates.py)."""

    views: int = 300  # directions over the sphere (0: no templates, the paper's 2M rendered hypotheses)
    inplane: int = 36  # turns about the optical axis per direction
    size: int = 48  # template side, pixels; the box is sampled on as many points a side
    candidates: int = 104  # the best templates, at least `separation_deg` apart, rendered and scored
    separation_deg: float = 10.0
    hypotheses: int = 5  # n for a detection the templates start: 10 add time, not accuracy (docs section 8)


@dataclass(frozen=True)
class CoarseConfig:
    """Coarse hypotheses of one detection (coarse/estimator.py)."""

    rotations: int = 104  # M, super-Fibonacci
    top_k: int = 16  # k, the GMM's centres
    hypotheses: int = 10  # n, the paper's: refined per detection from the 2M, the best kept (1: winner takes all)
    sigma_fraction: float = 0.5  # GMM std per Euler angle, as a share of the grid's spacing
    gmm: bool = True  # False: score the M grid rotations only (the paper's naive sampling)
    crop_size: int = 128  # scoring resolution (a learned scorer's own where it has one)
    proxy_faces: int = 4000  # triangles of the stand-in the hypotheses are rendered with (coarse/proxy.py)
    templates: TemplateConfig = TemplateConfig()
    search: SearchConfig = SearchConfig()
    distinct_deg: float = 30.0  # the n hypotheses for the refiner are this far apart
    # with depth (estimator.onto_depth): a hypothesis whose box-fitted depth is more than
    # `depth_slide_share` of its distance off the sensor's is slid onto it (0.15 and less cost the
    # held-out synthetic objects; docs/benchmarks.md, section 4); the sensor is read `depth_erosion_px`
    # inside the edge of the mask (or of the box alone), where `depth_min_pixels` have a reading
    depth_slide_share: float = 0.2
    depth_erosion_px: int = 3
    depth_min_pixels: int = 20
    seed: int = 0


@dataclass(frozen=True)
class GuardConfig:
    """When the loop keeps an update (selection.accept_updates)."""

    # unguarded backends (learned flow; the oracle's certainty is 1 on the render): refuse an update
    # whose mean certainty over the render is lower
    min_certainty: float = 0.5
    max_jump_depth: float = 0.2  # an update may move the centre by the diameter or this share of its distance
    robust_rounds: int = 2  # guarded backends: re-solve with weights of correspondences the pose explains
    inlier_px: float = 3.0
    min_consistency: float = 0.6  # guarded backends: the pose must explain this share of the weighted flow
    score_margin: float = 0.05  # guarded backends: and raise the alignment score by at least this much
    trust_rotation_deg: float = 5.0  # guarded backends: and move by no more than this per iteration
    trust_translation: float = 0.05  # of the diameter


@dataclass(frozen=True)
class DepthConfig:
    """The RGB-D step of each iteration (refine/depth.py)."""

    certainty_threshold: float = 0.5  # flow pixels trusted for RANSAC-Kabsch
    ransac_threshold: float = 0.05  # of the object's diameter
    ransac_iterations: int = 50  # minimal samples: all-inlier with probability 0.999 at 50% outliers
    kabsch_max_pairs: int = 500
    flow_margin: float = 0.02  # a depth pose is kept unless the flow's PnP pose scores this much better,
    converged_margin: float = 0.005  # if it scores this much better than the current pose
    same_deg: float = 3.0  # and moves more than this or same_size of the diameter: else converged
    same_size: float = 0.05
    veto_margin: float = 0.1  # within a mask, a flow pose this much worse in depth than the current one keeps the current depth
    depth_modes: int = 2  # depth fixes tried: the highest modes of the depth gaps
    mean_shift_steps: int = 5
    start_angle_deg: float = 30.0  # the best ICP start is turned by this about start_axes axes
    start_axes: int = 6
    coarse_points: int = 200
    coarse_radii: tuple[float, ...] = tuple(np.geomspace(0.3, 0.05, 8))  # ICP radii, shares of the diameter
    fine_points: int = 800
    fine_radii: tuple[float, ...] = tuple(np.geomspace(0.08, 0.015, 6))
    fine_starts: int = 2
    min_radius_mm: float = 4.0  # about the sensor's noise: a smaller radius only drops good pairs
    region_dilation: float = 0.1  # of the crop: the observed points considered are those near the render
    score_points: int = 1024  # model points that score a pose
    tolerance_mm: float = 15.0  # a reading this close confirms a point fully at 0 mm, not at all at the tolerance,
    noise_mm_per_m2: float = 5.0  # which grows with the sensor's noise, as z^2 for stereo and structured light
    move_prior: float = 0.1  # score lost per squared tenth of the distance that the object's centre moves
    turn_prior: float = 0.05  # and per squared start_angle_deg that it turns
    seed: int = 0


@dataclass(frozen=True)
class StartsConfig:
    """Multi-start refinement (refine/starts.py)."""

    count: int = 9  # the given pose, turns of +-angle_deg about x, y, z, shifts of +-depth_mm
    angle_deg: float = 15.0  # a turn about one camera axis: the std of the paper's noise per axis
    depth_mm: float = 40.0  # a shift along the line of sight (the noise's 50 mm std in depth)
    move_prior: float = 0.15  # fit lost per squared diameter that a result's centre lies from the given pose's


@dataclass(frozen=True)
class RefineConfig:
    """The render-and-compare loop (refine/refiner.py)."""

    iterations: int = 5
    crop_size: int = 256  # a network's training crop where the backend has one
    mask_band_px: int = 0  # a detection's mask grown by this before the blanking: a network's training band where it has one
    max_correspondences: int = 4096  # per object and iteration; more add time, not accuracy
    pnp_iterations: int = 10
    guards: GuardConfig = GuardConfig()
    depth: DepthConfig = DepthConfig()
    starts: StartsConfig = StartsConfig()


@dataclass(frozen=True)
class SelectionConfig:
    """How the estimate pipeline refines a detection's hypotheses and keeps one (estimate.py)."""

    screen_iterations: int = 3  # the hypotheses get these iterations; each detection's best the rest
    cull_after: int = 1  # all n hypotheses get this many of the screening iterations,
    cull_to: int = 3  # then only each detection's best `cull_to` the others (docs/benchmarks.md, section 8)
    # the GenFlow network's inner updates in each screening iteration (its N = 8 in the others): as
    # accurate on lmo-dev and held-out objects, a quarter less network time a crop (section 8)
    screen_updates: int = 4
    refine_in_mask: bool = True  # a detection's mask, when it has one, blanks the clutter the refiner sees
    # without depth the pick also weighs how well each refined pose's silhouette splits the box's
    # colours (features/region.py), at this share of the other cues' weight (0: not at all; at 1 it
    # cost held-out objects within rough masks: docs/benchmarks.md, section 2)
    region_weight: float = 0.5
    # without depth, a box alone whose coarse stage has a second scorer (`--scorer auto`: the coarse
    # model first, the weights-free scorer second) is picked by that second score too, at this
    # weight beside the first score's and the certainty's 1 (in place of the region's share above,
    # which that score holds): the sum of its cues' weights, as if each were a cue of the pick (the
    # model's probability alone tells refined poses apart no better than chance; docs/benchmarks.md, section 6)
    box_second_weight: float = 2.5


DEFAULT_DEVICE = "auto"  # `--device` of every command: CUDA where torch sees it (device.resolve_device)
SCORERS = ("auto", "classical", "learned")
BACKENDS = ("genflow", "classical", "oracle")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything `genflow estimate` and `genflow refine` run with."""

    scorer: str = "auto"  # coarse/scorer.py (weights-free), coarse/learned.py, or auto: classical for masks; for boxes half the hypotheses learned, half classical (coarse/split.py, CoarseEstimator.box_second)
    backend: str = "genflow"  # refine/genflow_backend.py; classical (weights-free); oracle (ground truth)
    checkpoint: Path | None = None  # GenFlow weights (None: the shipped ones)
    coarse_checkpoint: Path | None = None  # coarse-model weights for the learned and auto scorers (None: the shipped ones)
    device: str = DEFAULT_DEVICE
    coarse: CoarseConfig = CoarseConfig()
    refine: RefineConfig = RefineConfig()
    selection: SelectionConfig = SelectionConfig()

    def __post_init__(self):
        """One-line errors, in the CLI's terms, for settings no stage can run with."""
        if self.scorer not in SCORERS:
            raise InputError(None, f"unknown scorer {self.scorer!r}: use one of {', '.join(SCORERS)}")
        if self.backend not in BACKENDS:
            raise InputError(None, f"unknown backend {self.backend!r}: use one of {', '.join(BACKENDS)}")
        if self.checkpoint is not None and self.backend != "genflow":
            raise InputError(self.checkpoint, "--checkpoint is for --backend genflow")
        if self.coarse_checkpoint is not None and self.scorer == "classical":
            raise InputError(self.coarse_checkpoint, "--coarse-checkpoint is for --scorer learned or auto")
        for name, value, least in (("--hypotheses", min(self.coarse.hypotheses, self.coarse.templates.hypotheses), 1), ("--iterations", self.refine.iterations, 1),
                                   ("--starts", self.refine.starts.count, 1), ("--coarse-search", self.coarse.search.rounds, 0)):
            if value < least:
                raise InputError(None, f"{name} must be {'at least 1' if least else '0 or more'}")
        if self.selection.screen_updates < 2:  # not an option of the CLI: named as the config names it
            raise InputError(None, "selection.screen_updates must be at least 2: one update for each module of the network's cascade")

    @classmethod
    def from_options(cls, *, backend: str = backend, checkpoint=None, iterations: int = RefineConfig.iterations,
                     hypotheses: int | None = None, scorer: str = scorer, coarse_checkpoint=None,
                     coarse_search: int = SearchConfig.rounds, refine_in_mask: bool = SelectionConfig.refine_in_mask,
                     starts: int = StartsConfig.count, templates: bool = TemplateConfig.views > 0,
                     device: str = device) -> PipelineConfig:
        """The configuration for the CLI's options (the other settings at their defaults); `hypotheses`
        sets n for every detection (None: each kind's default)."""
        base = cls()
        tpl = base.coarse.templates if templates else replace(base.coarse.templates, views=0)
        coarse = replace(base.coarse, search=replace(base.coarse.search, rounds=coarse_search), templates=tpl)
        if hypotheses is not None:
            coarse = replace(coarse, hypotheses=hypotheses, templates=replace(tpl, hypotheses=hypotheses))
        return cls(scorer=scorer, backend=backend, checkpoint=checkpoint, coarse_checkpoint=coarse_checkpoint, device=device,
                   coarse=coarse,
                   refine=replace(base.refine, iterations=iterations, starts=replace(base.refine.starts, count=starts)),
                   selection=replace(base.selection, refine_in_mask=refine_in_mask))
