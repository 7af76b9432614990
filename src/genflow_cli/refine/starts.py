"""Multi-start refinement: refine each pose from several starts around it, keep the one that fits best.

From the paper's noise the network on a real photo sometimes locks onto the clutter next to the
object (on lmo-dev the same network gains far more on copies with the clutter blanked). A start a few
degrees or centimetres away often escapes that: the refiner runs from the given pose and from turns
of it about the camera's axes and shifts along its line of sight, all in one batch, and each pose
keeps the refined start whose render the network matches best (its mean certainty at the final pose)
and whose edges (and, with depth, whose depth) the image confirms best (the alignment score), less a
prior against ending far from the given pose (a start that ran off rarely found the object).
On lmo-dev (RGB, the paper's noise, three draws; `benchmarks/refine_benchmark.py --no-depth
--backends genflow --seed S [--starts 1]`, 2026-12-17) nine starts took AR_MSSD / AR_MSPD from
0.437 / 0.709 to 0.528 / 0.784, for nine times the work (0.496 / 0.767 without the prior); turns of
10 instead of 15 degrees gave 0.482 / 0.755 without it, and either cue alone picked worse than both
(certainty 0.479 / 0.749, edges 0.467 / 0.729, with 10 degrees and no prior).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .refiner import RefineResult, Refiner

START_ANGLE_DEG = 15.0  # a turn about one camera axis: the std of the paper's noise per axis
START_DEPTH_MM = 40.0  # a shift along the line of sight (the noise's 50 mm std in depth)
STARTS = 9  # the given pose, turns of +-START_ANGLE_DEG about x, y, z, shifts of +-START_DEPTH_MM
MOVE_PRIOR = 0.3  # fit lost per squared diameter that a result's centre lies from the given pose's


def start_offsets(n: int) -> list[tuple[np.ndarray, float]]:
    """The first `n` (rotation vector in the camera frame, depth shift in mm) of: none, +-x, +-y,
    +-z turns, +-depth shifts, then the same at twice the size, and so on."""
    offsets = [(np.zeros(3), 0.0)]
    scale = 1
    while len(offsets) < n:
        for axis in np.eye(3):
            offsets += [(sign * scale * np.radians(START_ANGLE_DEG) * axis, 0.0) for sign in (1, -1)]
        offsets += [(np.zeros(3), sign * scale * START_DEPTH_MM) for sign in (1, -1)]
        scale += 1
    return offsets[:n]


def start_poses(pose: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4) starts around `pose` (4, 4): turned about the object's origin, or slid along the
    line of sight through it (so that its projection stays where it was)."""
    out = []
    for rotvec, shift in start_offsets(n):
        p = pose.copy()
        p[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix() @ pose[:3, :3]
        p[:3, 3] *= (pose[2, 3] + shift) / pose[2, 3]
        out.append(p)
    return np.stack(out)


class MultiStartRefiner:
    """A Refiner that refines every pose from `starts` starts and keeps the best (see the module)."""

    def __init__(self, refiner: Refiner, starts: int = STARTS):
        self.refiner = refiner
        self.starts = starts
        self.backend = refiner.backend

    def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None) -> RefineResult:
        """As `Refiner.refine`; the result of each pose is that of its best start."""
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        n = self.starts
        starts = np.concatenate([start_poses(p, n) for p in poses])

        def each(items):
            return None if items is None else [x for x in items for _ in range(n)]

        models = each(models)
        truth = None if gt_poses is None else np.repeat(gt_poses, n, 0)
        result = self.refiner.refine(image, K, models, starts, depth, truth, iterations, each(masks), final_certainty=True)
        moved = np.linalg.norm(result.poses[:, :3, 3] - np.repeat(poses[:, :3, 3], n, 0), axis=1)
        diameters = np.array([m.diameter for m in models])
        fit = result.final_certainty + result.scores - MOVE_PRIOR * (moved / diameters) ** 2
        best = fit.reshape(-1, n).argmax(1) + n * np.arange(len(poses))
        return result.take(best)
