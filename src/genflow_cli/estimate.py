"""From detections to poses, the tool's main job (paper 3.1): for every detection of an image the
coarse stage's top n hypotheses, all of them refined together in one batch, the best refined pose
kept (n = 1: winner takes all). "Best" is the coarse scorer's score in the detection's crop (which
sees the detection's mask); with depth it is averaged with the refiner's alignment score, whose
depth agreement tells apart poses that share a silhouette. (Without depth that score is edges only,
and on lmo-dev adding it picked worse poses: AR_MSPD 0.332 with 10 hypotheses against 0.384 with 1.)

The score written with a pose is the detection's score times the scorer's score of the kept pose,
so that a doubtful detection ranks low however well its pose aligns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .coarse.estimator import CoarseEstimator
from .errors import InputError
from .io.detections import Detection
from .io.meshes import MeshLibrary
from .refine.refiner import Refiner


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

    def estimate(self, image: np.ndarray, K: np.ndarray, detections: list[Detection], meshes: MeshLibrary,
                 depth: np.ndarray | None = None) -> list[DetectionPose]:
        models, starts, owners, masks = [], [], [], []
        for i, det in enumerate(detections):
            model = meshes.get(det.obj_id)
            mask = det.mask()
            if mask is not None and mask.shape != image.shape[:2]:
                raise InputError(det.source[0], f"{det.source[1]}: mask is {mask.shape[1]}x{mask.shape[0]}, image {image.shape[1]}x{image.shape[0]}")
            masks.append(mask)
            top = self.coarse.hypotheses(image, K, model, det.bbox, mask).top(self.hypotheses)
            models += [model] * len(top.poses)
            starts.append(top.poses)
            owners += [i] * len(top.poses)
        if not models:
            return []
        initial = np.concatenate(starts)
        result = self.refiner.refine(image, K, models, initial, depth)
        refined = result.poses
        owners = np.array(owners)
        out = []
        for i, det in enumerate(detections):
            mine = np.flatnonzero(owners == i)
            coarse = self.coarse.score_poses(image, K, models[mine[0]], det.bbox, masks[i], refined[mine])
            scores = coarse if depth is None else (coarse + np.clip(result.scores[mine], 0, 1)) / 2
            best = mine[int(np.argmax(scores))]
            out.append(DetectionPose(det, refined[best], float(det.score * scores.max()), initial[best]))
        return out
