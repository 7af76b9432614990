"""Multi-start refinement: refine each pose from several starts around it, keep the one that fits best.

From the paper's noise the network on a real photo sometimes locks onto the clutter next to the
object (on lmo-dev the same network gains far more on copies with the clutter blanked). A start a few
degrees or centimetres away often escapes that: the refiner runs from the given pose and from turns
of it about the camera's axes and shifts along its line of sight, all in one batch, and each pose
keeps the refined start whose render the network matches best (its mean certainty at the final pose)
and whose edges (and, with depth, whose depth) the image confirms best (the alignment score), less a
prior against ending far from the given pose (a start that ran off rarely found the object): the
rule of `selection.py`. A guarded backend (classical) refines the given pose alone: no other start
would pass its guard (see `selection.py`).
Nine starts cost nine refinements and gain on real photos; the prior, the turn's size and both cues
together each measured better than without (docs/benchmarks.md, section 3).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import StartsConfig
from ..geometry.poses import along_line_of_sight
from ..selection import fit
from ..stages import RefineResult
from .refiner import Refiner


def start_offsets(config: StartsConfig) -> list[tuple[np.ndarray, float]]:
    """The first `config.count` (rotation vector in the camera frame, depth shift in mm) of: none,
    +-x, +-y, +-z turns, +-depth shifts, then the same at twice the size, and so on."""
    offsets = [(np.zeros(3), 0.0)]
    scale = 1
    while len(offsets) < config.count:
        for axis in np.eye(3):
            offsets += [(sign * scale * np.radians(config.angle_deg) * axis, 0.0) for sign in (1, -1)]
        offsets += [(np.zeros(3), sign * scale * config.depth_mm) for sign in (1, -1)]
        scale += 1
    return offsets[: config.count]


def start_poses(pose: np.ndarray, config: StartsConfig) -> np.ndarray:
    """(config.count, 4, 4) starts around `pose` (4, 4): turned about the object's origin, or slid
    along the line of sight through it (so that its projection stays where it was)."""
    out = []
    for rotvec, shift in start_offsets(config):
        p = along_line_of_sight(pose, shift)
        p[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix() @ pose[:3, :3]
        out.append(p)
    return np.stack(out)


class MultiStartRefiner:
    """A Refiner that refines every pose from `config.count` starts and keeps the best (see the module)."""

    def __init__(self, refiner: Refiner, config: StartsConfig = StartsConfig()):
        self.refiner = refiner
        self.config = config

    @property
    def backend(self):
        return self.refiner.backend

    @property
    def iterations(self) -> int:
        return self.refiner.iterations

    def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None,
               final_scores: bool = True, updates: int | None = None) -> RefineResult:
        """As `Refiner.refine`; the result of each pose is that of its best start (the starts are always
        scored: the scores pick the best)."""
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        if self.backend.guarded:
            return self.refiner.refine(image, K, models, poses, depth, gt_poses, iterations, masks, final_scores=final_scores, updates=updates)
        n = self.config.count
        starts = np.concatenate([start_poses(p, self.config) for p in poses])

        def each(items):
            return None if items is None else [x for x in items for _ in range(n)]

        models = each(models)
        truth = None if gt_poses is None else np.repeat(gt_poses, n, 0)
        result = self.refiner.refine(image, K, models, starts, depth, truth, iterations, each(masks), final_certainty=True, updates=updates)
        moved = np.linalg.norm(result.poses[:, :3, 3] - np.repeat(poses[:, :3, 3], n, 0), axis=1)
        fits = fit([result.final_certainty, result.scores], moved / np.array([m.diameter for m in models]), self.config.move_prior)
        best = fits.reshape(-1, n).argmax(1) + n * np.arange(len(poses))
        return result.take(best)
