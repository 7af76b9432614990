"""From detections to poses, the tool's main job (paper 3.1): for every detection of an image the
coarse stage's top n hypotheses, refined together in one batch, the best refined pose kept (n = 1:
winner takes all). To spend the refiner's time where it counts, all n get the first
`screen_iterations` outer iterations, and only each detection's best goes on for the rest: a few
screening iterations already tell the good hypotheses from the bad (docs/benchmarks.md, section 2).

"Best" (the fit of `selection.py`) is the mean of the coarse scorer's score in the detection's crop
(which sees the detection's mask) and the refiner backend's mean certainty over the render in its
last iteration (how much of the render the network could match: low for a pose far from the truth);
with depth also the refiner's alignment score, whose depth agreement tells apart poses that share a
silhouette. Without depth the alignment score is edges only, and adding it picked worse poses.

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
            top = self.coarse.best(image, K, model, det.bbox, mask)
            models += [model] * len(top.poses)
            starts.append(top.poses)
            owners += [i] * len(top.poses)
        if not models:
            return []
        initial = np.concatenate(starts)
        owners = np.array(owners)
        iterations = self.refiner.iterations
        screen = min(self.config.screen_iterations, iterations) if self.coarse.config.hypotheses > 1 else iterations
        within = masks if self.config.refine_in_mask else [None] * len(detections)
        result = self.refiner.refine(image, K, models, initial, depth, iterations=screen, masks=[within[o] for o in owners])
        best, _ = self._pick(image, K, detections, masks, models, owners, result, depth)
        kept = [models[b] for b in best]
        result = result.take(best)
        if screen < iterations:
            result = self.refiner.refine(image, K, kept, result.poses, depth, iterations=iterations - screen, masks=within)
        _, scores = self._pick(image, K, detections, masks, kept, np.arange(len(best)), result, depth)
        return [DetectionPose(det, result.poses[i], float(det.score * scores[i]), initial[b])
                for i, (det, b) in enumerate(zip(detections, best))]

    def _pick(self, image, K, detections, masks, models, owners, result, depth) -> tuple[np.ndarray, np.ndarray]:
        """Per detection, the index of its best refined pose (among those `owners` gives it) and that
        pose's fit."""
        fits = np.empty(len(owners))
        for i, det in enumerate(detections):
            mine = np.flatnonzero(owners == i)
            cues = [self.coarse.score_poses(image, K, models[mine[0]], det.bbox, masks[i], result.poses[mine]), result.certainty[mine]]
            if depth is not None:
                cues.append(np.clip(result.scores[mine], 0, 1))
            fits[mine] = fit(cues)
        return best_in_groups(fits, owners, len(detections))
