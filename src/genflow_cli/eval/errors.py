"""Pose errors of the BOP benchmark: VSD, MSSD, MSPD, and the classic ADD and ADD-S.

All follow the definitions of the BOP toolkit (`bop_toolkit_lib/pose_error.py`, Hodan et al., ECCV'18
and ECCVW'16), batched: N estimates against N ground-truth poses of the same object at once. Lengths
in mm, poses model-to-camera, R (N, 3, 3), t (N, 3); `pts` are the model's vertices (V, 3) as BOP
uses them; `syms` (S, 4, 4) from `symmetries.symmetry_transformations` (identity included).

Two exact shortcuts keep thousands of estimates within seconds. MSSD takes the maximum over the
vertices of a distance that is convex in the vertex, so only the vertices of the convex hull can
attain it and only they are used (MSPD's perspective division breaks the convexity: it uses every
vertex). With many symmetries (a continuous one is sampled 315 times), the maximum over a few
vertices bounds each symmetry's error from below, and a symmetry is evaluated in full only while
its bound is below the best error found so far.
"""

from __future__ import annotations

from typing import Callable, Iterator

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.poses import extreme_points

VSD_DELTA = 15.0  # mm, the visibility tolerance of BOP'19 for every dataset but ITODD
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerances, fractions of the diameter
CHUNK_ELEMENTS = 1 << 20  # points transformed at once (x 3 float64 each): bounds the memory
FEW_SYMMETRIES = 8  # up to this many, every symmetry is evaluated on every point
BOUND_POINTS = 64  # points that bound each symmetry's error from below when there are more
SYMMETRY_BLOCK = 8  # symmetries evaluated together on all points


def _batch(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(R, np.float64).reshape(-1, 3, 3), np.asarray(t, np.float64).reshape(-1, 3)


def _chunks(n: int, per_item: int) -> Iterator[slice]:
    step = max(1, CHUNK_ELEMENTS // max(1, per_item))
    for start in range(0, n, step):
        yield slice(start, min(start + step, n))


PointDistances = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _min_over_symmetries(n: int, n_syms: int, pts: np.ndarray, dists: PointDistances) -> np.ndarray:
    """(n,) min over symmetries s of max over points of dists(est, s, pts) -> (k, V) for paired
    index arrays est, s (k,). Exact, but with many symmetries (a continuous one is 315) it first
    bounds every symmetry from below by the max over a few points, then evaluates all points only
    for the symmetries whose bound is below the best value found so far, most promising first."""
    est, sym = np.repeat(np.arange(n), n_syms), np.tile(np.arange(n_syms), n)
    if n_syms <= FEW_SYMMETRIES or len(pts) <= BOUND_POINTS:
        return _max_dists(est, sym, pts, dists).reshape(n, n_syms).min(1)
    some = pts[np.linspace(0, len(pts) - 1, BOUND_POINTS).astype(int)]
    bound = _max_dists(est, sym, some, dists).reshape(n, n_syms)
    best = np.full(n, np.inf)
    for e in range(n):
        order = np.argsort(bound[e], kind="stable")
        for start in range(0, n_syms, SYMMETRY_BLOCK):
            block = order[start : start + SYMMETRY_BLOCK]
            block = block[bound[e, block] < best[e]]
            if len(block) == 0:
                break
            best[e] = min(best[e], _max_dists(np.full(len(block), e), block, pts, dists).min())
    return best


def _max_dists(est: np.ndarray, sym: np.ndarray, pts: np.ndarray, dists: PointDistances) -> np.ndarray:
    out = np.empty(len(est))
    for c in _chunks(len(est), len(pts)):
        out[c] = dists(est[c], sym[c], pts).max(1)
    return out


def mssd(R_est, t_est, R_gt, t_gt, pts: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """(N,) Maximum Symmetry-aware Surface Distance, mm: min over symmetries of the largest vertex
    displacement between the estimate and the symmetric ground truth."""
    R_est, t_est = _batch(R_est, t_est)
    R_gt, t_gt = _batch(R_gt, t_gt)
    syms = np.asarray(syms, np.float64).reshape(-1, 4, 4)

    def dists(est, sym, pts):
        # p_est - p_gt = (R_e - R_g S_R) p + (t_e - R_g S_t - t_g) for every vertex p
        A = R_est[est] - R_gt[est] @ syms[sym, :3, :3]
        b = t_est[est] - (R_gt[est] @ syms[sym, :3, 3:])[..., 0] - t_gt[est]
        diff = A @ pts.T + b[..., None]  # (k, 3, V)
        return np.sqrt((diff**2).sum(1))

    return _min_over_symmetries(len(R_est), len(syms), extreme_points(pts), dists)


def _project(R: np.ndarray, t: np.ndarray, K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(k, 2, V) pixel coordinates of `pts` (V, 3) under poses R (k, 3, 3), t (k, 3), K (k, 3, 3)."""
    uvw = K @ (R @ pts.T + t[..., None])
    return uvw[:, :2, :] / uvw[:, 2:3, :]


def mspd(R_est, t_est, R_gt, t_gt, K, pts: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """(N,) Maximum Symmetry-aware Projection Distance, px: min over symmetries of the largest
    distance between a vertex's projections under the estimate and the symmetric ground truth.
    K is (3, 3) or one per estimate (N, 3, 3)."""
    R_est, t_est = _batch(R_est, t_est)
    R_gt, t_gt = _batch(R_gt, t_gt)
    K = np.broadcast_to(np.asarray(K, np.float64).reshape(-1, 3, 3), (len(R_est), 3, 3))
    syms = np.asarray(syms, np.float64).reshape(-1, 4, 4)

    def dists(est, sym, pts):
        R_g = R_gt[est] @ syms[sym, :3, :3]
        t_g = (R_gt[est] @ syms[sym, :3, 3:])[..., 0] + t_gt[est]
        diff = _project(R_est[est], t_est[est], K[est], pts) - _project(R_g, t_g, K[est], pts)
        return np.sqrt((diff**2).sum(1))

    return _min_over_symmetries(len(R_est), len(syms), np.asarray(pts, np.float64), dists)


def add(R_est, t_est, R_gt, t_gt, pts: np.ndarray) -> np.ndarray:
    """(N,) ADD (Hinterstoisser et al., ACCV'12): mean distance between corresponding vertices, mm."""
    R_est, t_est = _batch(R_est, t_est)
    R_gt, t_gt = _batch(R_gt, t_gt)
    pts = np.asarray(pts, np.float64)
    out = np.empty(len(R_est))
    for c in _chunks(len(R_est), len(pts)):
        diff = (R_est[c] - R_gt[c]) @ pts.T + (t_est[c] - t_gt[c])[..., None]  # (n, 3, V)
        out[c] = np.sqrt((diff**2).sum(-2)).mean(-1)
    return out


def adds(R_est, t_est, R_gt, t_gt, pts: np.ndarray) -> np.ndarray:
    """(N,) ADD-S (ADI): mean distance from each ground-truth vertex to the nearest estimated vertex,
    mm. One k-d tree of the model serves every estimate: the query moves into the estimate's frame."""
    R_est, t_est = _batch(R_est, t_est)
    R_gt, t_gt = _batch(R_gt, t_gt)
    pts = np.asarray(pts, np.float64)
    tree = cKDTree(pts)
    out = np.empty(len(R_est))
    for n in range(len(R_est)):
        in_est_frame = (pts @ R_gt[n].T + t_gt[n] - t_est[n]) @ R_est[n]
        out[n] = tree.query(in_est_frame, k=1)[0].mean()
    return out


def spheres_overlap(t_est, t_gt, diameter: float) -> np.ndarray:
    """(N,) whether the bounding spheres at the two poses overlap; the toolkit sets MSSD, ADD and
    ADD-S to infinity where they do not (the centres are a diameter or more apart)."""
    t_est, t_gt = np.asarray(t_est, np.float64).reshape(-1, 3), np.asarray(t_gt, np.float64).reshape(-1, 3)
    return np.linalg.norm(t_est - t_gt, axis=1) < diameter


def sphere_projections_overlap(t_est, t_gt, radius: float) -> np.ndarray:
    """(N,) whether the images of the two bounding spheres may overlap (the toolkit's approximation,
    in normalised image coordinates); VSD is 1 wherever they do not."""
    t_est, t_gt = np.asarray(t_est, np.float64).reshape(-1, 3), np.asarray(t_gt, np.float64).reshape(-1, 3)
    z_est, z_gt = t_est[:, 2], t_gt[:, 2]
    valid = (z_est != 0) & (z_gt != 0)
    z_est, z_gt = np.where(valid, z_est, 1.0), np.where(valid, z_gt, 1.0)
    gap = np.linalg.norm(t_est[:, :2] / z_est[:, None] - t_gt[:, :2] / z_gt[:, None], axis=1)
    return valid & (gap < radius * (1.0 / z_est + 1.0 / z_gt))


def distance_image(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """Distance from the camera centre (float64, mm) of each pixel of a z-depth image; (x0, y0) is
    where `depth` sits in the full image when it is a crop of it."""
    h, w = depth.shape
    px = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    py = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((px[None, :] * d) ** 2 + (py[:, None] * d) ** 2 + d**2)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP'19 visibility: the model surface is visible where it is not more than delta behind the
    measured surface, and also where the sensor measured nothing (shiny or dark objects)."""
    behind = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((behind <= delta) | (dist_test == 0)) & (dist_model > 0)


def vsd(
    depth_test: np.ndarray,
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    K: np.ndarray,
    diameter: float,
    delta: float = VSD_DELTA,
    taus=VSD_TAUS,
) -> np.ndarray:
    """(T,) Visible Surface Discrepancy with the step cost, one value per tau (a fraction of the
    diameter): the share of the union of the visible surfaces at the two poses that is either seen
    at one pose only or seen at both with distances differing by tau x diameter or more.

    depth_test is the measured depth, depth_est and depth_gt the model rendered at the estimated and
    the ground-truth pose (z in mm, 0 where empty), all (H, W)."""
    taus = np.asarray(taus, np.float64)
    K = np.asarray(K, np.float64)
    rendered = (depth_est > 0) | (depth_gt > 0)
    rows, cols = np.flatnonzero(rendered.any(1)), np.flatnonzero(rendered.any(0))
    if len(rows) == 0:
        return np.ones(len(taus))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1  # the visibility masks lie inside
    dist_test = distance_image(depth_test[y0:y1, x0:x1], K, x0, y0)
    dist_est = distance_image(depth_est[y0:y1, x0:x1], K, x0, y0)
    dist_gt = distance_image(depth_gt[y0:y1, x0:x1], K, x0, y0)
    visib_gt = _visible(dist_test, dist_gt, delta)
    # Where the ground truth is visible, the estimate counts as visible too (ECCVW'16, eq. 14).
    visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    both = visib_gt & visib_est
    union = int((visib_gt | visib_est).sum())
    if union == 0:
        return np.ones(len(taus))
    one_only = union - int(both.sum())
    dists = np.sort(np.abs(dist_gt[both] - dist_est[both]) / diameter)
    too_far = len(dists) - np.searchsorted(dists, taus, side="left")  # count of dists >= tau
    return (too_far + one_only) / float(union)
