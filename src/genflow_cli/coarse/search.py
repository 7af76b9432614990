"""Local search after the 2M hypotheses (beyond the paper): each of the best distinct rotations climbs
the scorer's hill.

The weights-free scorer's mask IoU is sharp: a rotation 10 degrees off already loses much of it, and
the 2M samples of the paper's coarse stage rarely land on the peak. On lmo-dev the true pose mostly
outscored the best of the 2M (docs/benchmarks.md, section 5), so the search, not the score, was what
fell short. Here the best `niches` rotations at least `separation_deg` apart (so that
one peak does not take every niche) each draw their share of `samples` rotations per round, turned
about random axes by N(0, sigma) from the niche's best so far, and keep the best; after each round
only the best `narrow` share of the niches goes on, so that later rounds spend their renders on the
peaks worth climbing, and sigma shrinks.
The translation of every drawn rotation comes from the box, as for the 2M: the mask cannot tell the
depth to a tenth of the diameter, the box can (for the true rotation, mostly within 0.1 d on lmo-dev).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import SearchConfig
from ..geometry.poses import rotation_angle_deg


def distinct(rotations: np.ndarray, order: np.ndarray, count: int, separation_deg: float) -> list[int]:
    """Indices of up to `count` rotations (H, 3, 3), taken in `order` (best first), each at least
    `separation_deg` from every one taken before it."""
    taken: list[int] = []
    for i in order:
        if not taken or rotation_angle_deg(rotations[taken], rotations[i]).min() >= separation_deg:
            taken.append(int(i))
            if len(taken) == count:
                break
    return taken


def local_search(
    poses: np.ndarray,
    scores: np.ndarray,
    place: Callable[[np.ndarray], np.ndarray],
    score: Callable[[np.ndarray], np.ndarray],
    config: SearchConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The scored poses (H, 4, 4) with every pose the search drew and scored appended.

    `place(rotations (N, 3, 3)) -> poses (N, 4, 4)` gives drawn rotations their translation; `score(poses)
    -> (N,)` renders and scores them, all of a round in one call."""
    if config.rounds < 1:
        return poses, scores
    niches = distinct(poses[:, :3, :3], np.argsort(-scores, kind="stable"), config.niches, config.separation_deg)
    best_R, best_score = poses[niches, :3, :3], scores[niches]
    sigma = config.sigma_deg
    all_poses, all_scores = [poses], [scores]
    for _ in range(config.rounds):
        per = max(config.samples // len(best_R), 1)
        turns = Rotation.from_rotvec(rng.normal(0.0, np.radians(sigma), (len(best_R) * per, 3))).as_matrix()
        drawn = place(turns @ np.repeat(best_R, per, axis=0))
        drawn_scores = score(drawn)
        all_poses.append(drawn)
        all_scores.append(drawn_scores)
        winner = drawn_scores.reshape(len(best_R), per).argmax(1) + np.arange(len(best_R)) * per
        better = drawn_scores[winner] > best_score
        best_R[better], best_score[better] = drawn[winner[better], :3, :3], drawn_scores[winner[better]]
        kept = np.argsort(-best_score, kind="stable")[: max(2, int(np.ceil(len(best_R) * config.narrow)))]
        best_R, best_score = best_R[kept], best_score[kept]
        sigma *= config.decay
    return np.concatenate(all_poses), np.concatenate(all_scores)
