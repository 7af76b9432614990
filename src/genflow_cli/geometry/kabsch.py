"""Rigid fit between 3D point sets, plain and robust: the RGB-D step of the refiner (paper 3.3).

With depth, the flow pairs each rendered surface point (camera frame, at the current pose) with an
observed one (the image's depth, lifted); the rigid motion between the two sets corrects the pose.
`weighted_kabsch` is the least-squares fit (Kabsch, with the reflection fix); `ransac_kabsch` fits
minimal sets of 3 pairs, keeps the motion with the lowest truncated squared error (MSAC) and refits
on its inliers, since the flow and the sensor's depth both have gross outliers. NumPy, float64.
A set that does not determine a rotation (fewer than 3 pairs, or collinear) gives None.
"""

from __future__ import annotations

import numpy as np

from .poses import pose_matrix

DEGENERATE_RATIO = 1e-10  # second over first singular value of the cross-covariance: collinear below
RANSAC_CHUNK = 16  # hypotheses scored at once (memory: chunk x scored pairs x 3 floats)
RANSAC_SCORED = 4096  # hypotheses are scored on at most this many random pairs, then refit on all


def _kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray):
    """Batched weighted Kabsch: (H, N, 3), (H, N, 3), (H, N) -> R (H, 3, 3), t (H, 3), ok (H,)."""
    total = weights.sum(-1, keepdims=True)
    w = weights / np.where(total > 0, total, 1.0)
    src_c = (w[..., None] * src).sum(-2)
    dst_c = (w[..., None] * dst).sum(-2)
    cov = np.einsum("hn,hni,hnj->hij", w, src - src_c[:, None], dst - dst_c[:, None])
    U, S, Vt = np.linalg.svd(cov)
    ok = (total[:, 0] > 0) & (S[:, 1] > DEGENERATE_RATIO * S[:, 0]) & (S[:, 0] > 0)
    flip = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    D = np.tile(np.eye(3), (len(cov), 1, 1))
    D[:, 2, 2] = np.where(flip == 0, 1.0, flip)
    R = Vt.transpose(0, 2, 1) @ D @ U.transpose(0, 2, 1)
    t = dst_c - np.einsum("hij,hj->hi", R, src_c)
    return R, t, ok


def weighted_kabsch(src, dst, weights=None) -> np.ndarray | None:
    """The 4x4 rigid motion T minimising sum_i w_i |T src_i - dst_i|^2 over (N, 3) point pairs,
    a proper rotation (det +1) even when the best orthogonal fit is a reflection.
    None when fewer than 3 pairs have positive weight or they are collinear."""
    src, dst = np.asarray(src, np.float64).reshape(-1, 3), np.asarray(dst, np.float64).reshape(-1, 3)
    w = np.ones(len(src)) if weights is None else np.clip(np.asarray(weights, np.float64).reshape(-1), 0, None)
    if (w > 0).sum() < 3:
        return None
    R, t, ok = _kabsch(src[None], dst[None], w[None])
    return pose_matrix(R[0], t[0]) if ok[0] else None


def ransac_kabsch(src, dst, threshold_mm: float, iterations: int = 200, rng: np.random.Generator | None = None):
    """Robust rigid motion src -> dst (N, 3) and its inlier mask (N,) (residual below threshold_mm).
    `iterations` minimal sets of 3 pairs (200 find an all-inlier set among 40% outliers with
    probability 1 - 1e-21), each scored on up to RANSAC_SCORED random pairs; the best by MSAC is
    refit on all its inliers. Deterministic for a given `rng` (default: seed 0). Returns
    (None, all-False mask) when no sample determines a rotation."""
    src, dst = np.asarray(src, np.float64).reshape(-1, 3), np.asarray(dst, np.float64).reshape(-1, 3)
    n = len(src)
    none = (None, np.zeros(n, bool))
    if n < 3:
        return none
    rng = np.random.default_rng(0) if rng is None else rng
    samples = np.stack([rng.choice(n, 3, replace=False) for _ in range(iterations)])
    R, t, ok = _kabsch(src[samples], dst[samples], np.ones(samples.shape))
    if not ok.any():
        return none
    R, t = R[ok], t[ok]
    threshold_sq = float(threshold_mm) ** 2
    scored = rng.choice(n, RANSAC_SCORED, replace=False) if n > RANSAC_SCORED else np.arange(n)
    costs = np.concatenate(
        [_msac_cost(src[scored], dst[scored], R[i : i + RANSAC_CHUNK], t[i : i + RANSAC_CHUNK], threshold_sq) for i in range(0, len(R), RANSAC_CHUNK)]
    )
    best = int(np.argmin(costs))
    pose = pose_matrix(R[best], t[best])
    inliers = _residual_sq(src, dst, pose) < threshold_sq
    refit = weighted_kabsch(src[inliers], dst[inliers])
    if refit is not None:
        pose = refit
        inliers = _residual_sq(src, dst, pose) < threshold_sq
    return pose, inliers


def _residual_sq(src: np.ndarray, dst: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return ((src @ pose[:3, :3].T + pose[:3, 3] - dst) ** 2).sum(-1)


def _msac_cost(src, dst, R, t, threshold_sq):
    """Sum over pairs of min(residual^2, threshold^2) for each hypothesis (H,): inliers count by how
    well they fit, outliers by a constant, so ties in inlier count are broken by accuracy."""
    residual = src @ R.transpose(0, 2, 1) + t[:, None] - dst
    return np.minimum((residual * residual).sum(-1), threshold_sq).sum(-1)
