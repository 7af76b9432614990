"""The one place that decides which pose wins: whether the refiner keeps an update, whether the depth
step's pose replaces the flow's, and which of several refined poses (starts of one pose, hypotheses
of one detection) is kept.

Keeping an update (`accept_updates`). Any update is dropped when it `diverged`: not finite, the
object's centre behind the camera, or a jump beyond the object's size or, for a small object, beyond
the depth uncertainty of an initial pose (`max_jump_depth` of its distance: the paper's noise has
50 mm std along z, more than many objects' size). Then, by the backend:
  - an unguarded backend rates its own matches (learned flow; the oracle's certainty is 1 on the
    render): an update is refused when the mean certainty over the render is below `min_certainty`
    (unless the sensor's depth chose the pose);
  - a `guarded` backend's flow is often wrong (classical): an update is kept only when it raises the
    alignment score of its render by `score_margin`, is a small step (`within_trust_region`) and the
    pose explains the flow rigidly (`min_consistency`); a pose the depth chose must raise the score.
  The guarded backend can so never make a pose worse by the alignment score.

Picking among refined poses (`fit`, `best_in_groups`): the fit is the mean of the caller's cues (each
about [0, 1]: the backend's certainty, the alignment score, the coarse scorer's score, the colours'
split; a cue may weigh less than the others), less a prior
against ending far from where the pose started. A guarded backend's poses are not picked from
several starts (refine/starts.py): a start's result would replace the given pose, so it would have
to pass the update's guard against it, a small step that raises the score; starts 15 degrees or
40 mm away never did (docs/benchmarks.md, section 15), and a pick by fit alone made poses worse.
"""

from __future__ import annotations

import numpy as np

from .config import DepthConfig, GuardConfig
from .geometry.poses import rotation_angle_deg


def diverged(old: np.ndarray, new: np.ndarray, diameter: float, guards: GuardConfig) -> bool:
    """An update to drop whatever the backend (see the module)."""
    return (
        not np.isfinite(new).all()
        or new[2, 3] <= 0.5 * diameter
        or np.linalg.norm(new[:3, 3] - old[:3, 3]) > max(diameter, guards.max_jump_depth * old[2, 3])
    )


def within_trust_region(old: np.ndarray, new: np.ndarray, diameter: float, guards: GuardConfig) -> bool:
    """A small step, for backends whose flow is often wrong: a wrong small step costs little."""
    return (rotation_angle_deg(old, new) <= guards.trust_rotation_deg
            and np.linalg.norm(new[:3, 3] - old[:3, 3]) <= guards.trust_translation * diameter)


def accept_updates(guards: GuardConfig, guarded: bool, bad: np.ndarray, certainty: np.ndarray, from_depth: np.ndarray,
                   score_before: np.ndarray | None = None, score_after: np.ndarray | None = None,
                   consistency: np.ndarray | None = None, trusted: np.ndarray | None = None) -> np.ndarray:
    """(B,) which updates the loop keeps: `bad` = diverged; the alignment scores before and after,
    `consistency` (share of the weighted flow the pose explains) and `trusted` (within the trust
    region) are for a guarded backend."""
    if not guarded:
        return ~bad & ((certainty >= guards.min_certainty) | from_depth)
    flow_ok = (score_after > score_before + guards.score_margin) & (consistency >= guards.min_consistency) & trusted
    return ~bad & np.where(from_depth, score_after > score_before, flow_ok)


def prefer_depth_pose(depth: DepthConfig, flow_score: float, current_score: float, depth_score: float, same: bool) -> bool:
    """Whether the depth step's pose replaces the flow's PnP pose (render-free depth scores): it must
    improve on the current pose, the flow's pose must not be clearly better, and it must move (else
    the pose has converged and the flow's goes to the guards)."""
    return depth_score > current_score + depth.converged_margin and depth_score >= flow_score - depth.flow_margin and not same


def depth_refuses_flow(depth: DepthConfig, flow_score: float, current_score: float) -> bool:
    """Whether the sensor's depth refuses the depth of the flow's PnP pose (render-free depth scores):
    that pose agrees with the depth clearly worse than the current one. The flow follows the edge of
    the mask it is shown, so a mask a few pixels too large pulls the object nearer."""
    return flow_score < current_score - depth.veto_margin


def fit(cues: list[np.ndarray], moved: np.ndarray | None = None, move_prior: float = 0.0,
        weights: list[float] | None = None) -> np.ndarray:
    """The mean of the cues (weighted by `weights`, if given), less `move_prior` per squared `moved`
    (a distance as a share of the object's diameter, from where the pose started)."""
    out = np.average(cues, 0, weights)
    return out if moved is None else out - move_prior * moved**2


def best_in_groups(fits: np.ndarray, groups: np.ndarray, count: int, keep: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per group 0 .. count-1, the indices of its `keep` best fits (best first, the first on ties;
    fewer where the group has fewer), groups in order, and those fits."""
    best = np.concatenate([np.flatnonzero(groups == g)[np.argsort(-fits[groups == g], kind="stable")[:keep]]
                           for g in range(count)]).astype(np.int64)
    return best, fits[best]
