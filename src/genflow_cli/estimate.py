"""From detections to poses, the tool's main job (paper 3.1): for every detection of an image the
coarse stage's top n hypotheses, refined together in one batch, the best refined pose kept (n = 1:
winner takes all). To spend the refiner's time where it counts, all n get the first SCREEN_ITERATIONS
outer iterations, and only each detection's best goes on for the rest.

"Best" is the mean of the coarse scorer's score in the detection's crop (which sees the detection's
mask) and the refiner backend's mean certainty over the render in its last iteration (how much of
the render the network could match: low for a pose far from the truth); with depth also the
refiner's alignment score, whose depth agreement tells apart poses that share a silhouette. On
lmo-dev (GT boxes and masks, `benchmarks/estimate_benchmark.py --masks`, 2026-12-16) the certainty
took AR_MSSD / AR_MSPD from 0.277 / 0.440 to 0.338 / 0.500 with one screening iteration, 0.371 /
0.537 with two and 0.387 / 0.570 with three (6.9, 8.1, 10.6 s/image); all five gave no more in a
replay. Without depth the alignment score is edges only, and adding it picked worse poses.

Where a detection has a mask, the refiner sees the image blanked outside it (`refine_in_mask`): the
clutter around an object misleads its flow most; on lmo-dev (same benchmark, 2026-12-17) this took
AR_MSSD / AR_MSPD from 0.387 / 0.570 to 0.536 / 0.668, but masks grown by 4 px made AR_MSSD worse
than the whole crop (0.181 against 0.274).

The score written with a pose is the detection's score times that mean for the kept pose, so that a
doubtful detection ranks low however well its pose aligns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .coarse.estimator import CoarseEstimator
from .io.detections import Detection
from .io.meshes import MeshLibrary
from .refine.refiner import Refiner

SCREEN_ITERATIONS = 3


@dataclass
class DetectionPose:
    detection: Detection
    pose: np.ndarray  # (4, 4)
    score: float
    coarse_pose: np.ndarray  # (4, 4) the kept hypothesis before refinement


@dataclass
class PoseEstimator:
    coarse: CoarseEstimator
    refiner: Refiner
    hypotheses: int = 10
    refine_in_mask: bool = True  # a detection's mask, when it has one, blanks the clutter the refiner sees

    def estimate(self, image: np.ndarray, K: np.ndarray, detections: list[Detection], meshes: MeshLibrary,
                 depth: np.ndarray | None = None) -> list[DetectionPose]:
        models, starts, owners, masks = [], [], [], []
        for i, det in enumerate(detections):
            model = meshes.get(det.obj_id)
            mask = det.mask(image.shape[:2])
            masks.append(mask)
            top = self.coarse.hypotheses(image, K, model, det.bbox, mask).top(self.hypotheses, self.coarse.config.distinct_deg)
            models += [model] * len(top.poses)
            starts.append(top.poses)
            owners += [i] * len(top.poses)
        if not models:
            return []
        initial = np.concatenate(starts)
        owners = np.array(owners)
        screen = min(SCREEN_ITERATIONS, self.refiner.iterations) if self.hypotheses > 1 else self.refiner.iterations
        within = masks if self.refine_in_mask else [None] * len(detections)
        result = self.refiner.refine(image, K, models, initial, depth, iterations=screen, masks=[within[o] for o in owners])
        best, _ = self._pick(image, K, detections, masks, models, owners, result, depth)
        kept = [models[b] for b in best]
        result = result.take(best)
        if screen < self.refiner.iterations:
            result = self.refiner.refine(image, K, kept, result.poses, depth, iterations=self.refiner.iterations - screen, masks=within)
        _, scores = self._pick(image, K, detections, masks, kept, np.arange(len(best)), result, depth)
        return [DetectionPose(det, result.poses[i], float(det.score * scores[i]), initial[b])
                for i, (det, b) in enumerate(zip(detections, best))]

    def _pick(self, image, K, detections, masks, models, owners, result, depth) -> tuple[np.ndarray, np.ndarray]:
        """Per detection, the index of its best refined pose (among those `owners` gives it) and that
        pose's score."""
        best, top = [], []
        for i, det in enumerate(detections):
            mine = np.flatnonzero(owners == i)
            cues = [self.coarse.score_poses(image, K, models[mine[0]], det.bbox, masks[i], result.poses[mine]), result.certainty[mine]]
            if depth is not None:
                cues.append(np.clip(result.scores[mine], 0, 1))
            scores = np.mean(cues, 0)
            best.append(mine[int(np.argmax(scores))])
            top.append(scores.max())
        return np.array(best), np.array(top)
