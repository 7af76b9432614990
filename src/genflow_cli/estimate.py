"""From detections to poses, the tool's main job (paper 3.1): for every detection of an image the
coarse stage's top n hypotheses, refined together in one batch, the best refined pose kept (n = 1:
winner takes all). To spend the refiner's time where it counts, refinement runs in rounds: all n
get the first `cull_after` outer iterations, each detection's best `cull_to` the rest of the
`screen_iterations`, and only its best goes on for the rest. A few iterations already tell the good
hypotheses from the bad, and one tells the hopeless ones (docs/benchmarks.md, sections 2 and 8).
The screening iterations run the network's first `screen_updates` inner updates only (each is
trained to stand alone): picking among hypotheses does not need them converged.

"Best" (the fit of `selection.py`) is the mean of the coarse scorer's score in the detection's crop
(which sees the detection's mask), the refiner backend's mean certainty over the render in its
last iteration (how much of the render the network could match: low for a pose far from the truth)
and a third cue. With depth it is the refiner's alignment score, whose depth agreement tells apart
poses that share a silhouette. Without depth the alignment score is edges only, and adding it picked
worse poses; there it is how well the pose's silhouette splits the colours of the detection's box
(`features/region.py`: no mask needed, and it tells apart poses whose silhouettes a mask rates
alike), at half the others' weight: at their full weight it cost held-out objects within rough
masks, and beside the depth it added nothing and cost some (docs/benchmarks.md, section 2). A box
alone scored by the coarse model (`--scorer auto`) is picked by the weights-free scorer's score as
well (edges, colour and the region): the model ranks the coarse stage's renders, not refined poses,
which it tells apart no better than chance (section 6).

Where a detection has a mask, the refiner sees the image blanked outside it (`refine_in_mask`): the
clutter around an object misleads its flow most (section 4; a mask grown by a few pixels lets much
of it back in).

The score written with a pose is the detection's score times that mean for the kept pose, so that a
doubtful detection ranks low however well its pose aligns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .coarse.estimator import CoarseEstimator
from .config import SelectionConfig
from .features.region import box_separation
from .io.meshes import MeshLibrary
from .selection import best_in_groups, fit
from .stages import Detection, DetectionPose, PoseRefiner


@dataclass
class PoseEstimator:
    """Detections -> poses: the coarse stage's n best hypotheses (its config's `hypotheses`), refined
    by `refiner` (one start each), the best kept per detection."""

    coarse: CoarseEstimator
    refiner: PoseRefiner
    config: SelectionConfig = field(default_factory=SelectionConfig)

    def estimate(self, image: np.ndarray, K: np.ndarray, detections: list[Detection], meshes: MeshLibrary,
                 depth: np.ndarray | None = None) -> list[DetectionPose]:
        models, starts, owners, masks = [], [], [], []
        for i, det in enumerate(detections):
            model = meshes.get(det.obj_id)
            mask = det.mask(image.shape[:2])
            masks.append(mask)
            top = self.coarse.best(image, K, model, det.bbox, mask, depth)
            models += [model] * len(top.poses)
            starts.append(top.poses)
            owners += [i] * len(top.poses)
        if not models:
            return []
        initial = np.concatenate(starts)
        owners = np.array(owners)
        within = masks if self.config.refine_in_mask else [None] * len(detections)
        items = np.arange(len(models))  # the hypotheses still refined, as indices into `initial`
        poses = initial
        for iterations, keep, screening in self._rounds():
            refined = [models[i] for i in items]
            result = self.refiner.refine(image, K, refined, poses, depth, iterations=iterations, masks=[within[owners[i]] for i in items],
                                         final_scores=depth is not None,  # the alignment score is a cue with depth only
                                         updates=self.config.screen_updates if screening else None)
            chosen, fits = self._pick(image, K, detections, masks, refined, owners[items], result, depth, keep)
            items, poses = items[chosen], result.poses[chosen]
        return [DetectionPose(det, poses[i], float(det.score * fits[i]), initial[items[i]]) for i, det in enumerate(detections)]

    def _rounds(self) -> list[tuple[int, int, bool]]:
        """(iterations, hypotheses each detection keeps after them, whether they screen) per round
        of refinement: all n hypotheses for `cull_after` iterations, each detection's best `cull_to`
        for the rest of the screening, its best one for the rest of the iterations."""
        total = self.refiner.iterations
        c = self.coarse.config
        if max(c.hypotheses, c.templates.hypotheses if c.templates.views else 0) == 1:
            return [(total, 1, False)]
        screen = min(self.config.screen_iterations, total)
        cull = min(self.config.cull_after, screen)
        rounds = [(cull, self.config.cull_to if cull < screen else 1, True), (screen - cull, 1, True), (total - screen, 1, False)]
        return [r for r in rounds if r[0] > 0]

    def _pick(self, image, K, detections, masks, models, owners, result, depth, keep: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Per detection, the indices of its `keep` best refined poses (among those `owners` gives it),
        detections in order, and those poses' fits."""
        fits = np.empty(len(owners))
        for i, det in enumerate(detections):
            mine = np.flatnonzero(owners == i)
            view, renders = self.coarse.rendered(image, K, models[mine[0]], det.bbox, masks[i], result.poses[mine])
            cues, weights = [self.coarse.score_poses(view, renders), result.certainty[mine]], [1.0, 1.0]
            if depth is not None:
                cues.append(np.clip(result.scores[mine], 0, 1))
                weights.append(1.0)
            elif masks[i] is None and self.coarse.box_second is not None and self.config.box_second_weight > 0:
                cues.append(self.coarse.score_poses(view, renders, self.coarse.box_second))
                weights.append(self.config.box_second_weight)
            elif self.config.region_weight > 0:
                cues.append(box_separation(view.rgb, renders.mask, view.box))
                weights.append(self.config.region_weight)
            fits[mine] = fit(cues, weights=weights)
        return best_in_groups(fits, owners, len(detections), keep)
