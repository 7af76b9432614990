"""Trimmed point-to-plane ICP of a model's surface against the observed depth, for many starting
poses at once (the depth-only alignment of `depth.py`)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ICP_TRIM = 0.8  # keep this share of the closest pairs
POINT_WEIGHT = 0.1  # of the point-to-point term against the point-to-plane one
NN_EPS = 1.0  # approximate nearest neighbours (within twice the distance): ICP needs no more
CLOUD_STRIDE = 2  # observed pixels taken along each axis
NORMAL_STEP = 3  # observed normals from depth differences over this many strided pixels


class ObservedSurface:
    """The observed depth in a region (on the grid of every CLOUD_STRIDE-th pixel) as camera-frame
    points with unit normals (differences over NORMAL_STEP grid pixels, none across a hole or the
    border), to match model points against: the nearest observed point, or the one at the pixel a
    point falls on (projective: cheaper, for a pose already close)."""

    def __init__(self, depth: np.ndarray, K: np.ndarray, region: np.ndarray):
        c, s = CLOUD_STRIDE, NORMAL_STEP
        z = depth[::c, ::c].astype(np.float64)
        v, u = np.mgrid[0 : depth.shape[0] : c, 0 : depth.shape[1] : c]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        normals = np.zeros_like(cam)
        normals[s:-s, s:-s] = np.cross(cam[s:-s, 2 * s :] - cam[s:-s, : -2 * s], cam[2 * s :, s:-s] - cam[: -2 * s, s:-s])
        ok = np.zeros(z.shape, bool)
        ok[s:-s, s:-s] = (z[s:-s, 2 * s :] > 0) & (z[s:-s, : -2 * s] > 0) & (z[2 * s :, s:-s] > 0) & (z[: -2 * s, s:-s] > 0)
        norm = np.linalg.norm(normals, axis=-1)
        self.valid = region & ok & (z > 0) & (norm > 0)
        self.points = cam
        self.normals = normals / np.maximum(norm, 1e-12)[..., None]
        self.K = np.diag([1 / c, 1 / c, 1.0]) @ K  # of the grid (pixel centres at multiples of c)
        self.count = int(self.valid.sum())
        self.cloud, self.cloud_normals = cam[self.valid], self.normals[self.valid]
        self.tree = cKDTree(self.cloud) if self.count else None

    def match(self, cam: np.ndarray, radius: float, projective: bool):
        """For camera-frame points (N, 3): the distance to their match (inf: none within radius),
        the matched points and their normals."""
        if not projective:
            dist, nearest = self.tree.query(cam, eps=NN_EPS, distance_upper_bound=radius)
            nearest = np.minimum(nearest, self.count - 1)
            return dist, self.cloud[nearest], self.cloud_normals[nearest]
        h, w = self.valid.shape
        z = np.maximum(cam[:, 2], 1e-6)
        u = np.rint(self.K[0, 0] * cam[:, 0] / z + self.K[0, 2]).astype(np.int64)
        v = np.rint(self.K[1, 1] * cam[:, 1] / z + self.K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v = u.clip(0, w - 1), v.clip(0, h - 1)
        dst, n = self.points[v, u], self.normals[v, u]
        dist = np.linalg.norm(dst - cam, axis=-1)
        dist[~(inside & self.valid[v, u]) | (dist > radius)] = np.inf
        return dist, dst, n


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross, without its overhead)."""
    a0, a1, a2, b0, b1, b2 = a[..., 0], a[..., 1], a[..., 2], b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _normal_equations(q, n, e, w) -> tuple[np.ndarray, np.ndarray]:
    """(H, 6, 6), (H, 6) normal equations for the twist x = (omega, v) of dp = omega x q + v, from
    pairs (H, N) with offsets q from the centre, observed normals n, residuals e and weights w:
    point-to-plane rows (q x n, n) . x = e . n, plus POINT_WEIGHT times the point-to-point rows
    (-[q]x, I) x = e, whose sums come from the moments of (q, e, 1)."""
    X = np.concatenate([_cross(q, n), n, (e * n).sum(-1, keepdims=True)], -1)
    M = (X * w[..., None]).transpose(0, 2, 1) @ X
    F = np.concatenate([q, e, np.ones_like(w)[..., None]], -1)
    G = (F * w[..., None]).transpose(0, 2, 1) @ F
    S2, s1, sw, se, QE = G[:, :3, :3], G[:, :3, 6], G[:, 6, 6], G[:, 3:6, 6], G[:, :3, 3:6]
    H = len(w)
    point = np.zeros((H, 6, 6))
    point[:, :3, :3] = np.trace(S2, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S2
    skew = np.zeros((H, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -s1[:, 2], s1[:, 1], -s1[:, 0]
    skew -= skew.transpose(0, 2, 1)
    point[:, :3, 3:], point[:, 3:, :3] = skew, -skew
    point[:, 3:, 3:] = sw[:, None, None] * np.eye(3)
    q_cross_e = np.stack([QE[:, 1, 2] - QE[:, 2, 1], QE[:, 2, 0] - QE[:, 0, 2], QE[:, 0, 1] - QE[:, 1, 0]], -1)
    return M[:, :6, :6] + POINT_WEIGHT * point, M[:, :6, 6] + POINT_WEIGHT * np.concatenate([q_cross_e, se], -1)


def icp(poses, points, normals, observed: ObservedSurface, radii, projective: bool = False) -> np.ndarray:
    """Trimmed point-to-plane ICP of the camera-facing model points against the observed surface,
    for H starting poses (H, 4, 4) at once, one iteration per correspondence radius (mm). A weak
    point-to-point term keeps a pose from sliding along flat surfaces (background, a table), which
    point-to-plane alone leaves free. The motion is linearised about the object's centre: about the
    camera's origin, a metre away, the small-angle error of a 10 degree step is tens of mm."""
    poses = poses.copy()
    H = len(poses)
    mean = points.mean(0)
    for radius in radii:
        R, t = poses[:, :3, :3], poses[:, :3, 3]
        cam = points @ R.transpose(0, 2, 1) + t[:, None]
        use = ((normals @ R.transpose(0, 2, 1)) * cam).sum(-1) < 0  # facing the camera
        dist = np.full(use.shape, np.inf)
        dst, n = np.zeros_like(cam), np.zeros_like(cam)
        dist[use], dst[use], n[use] = observed.match(cam[use], radius, projective)
        use &= np.isfinite(dist)
        count = use.sum(1)
        ranked = np.sort(np.where(use, dist, np.inf), axis=1)
        cut = ranked[np.arange(H), np.maximum((ICP_TRIM * count).astype(int) - 1, 0)]
        w = (use & (dist <= cut[:, None])).astype(np.float64)
        centre = R @ mean + t
        lhs, rhs = _normal_equations(cam - centre[:, None], n, dst - cam, w)
        x = np.linalg.solve(lhs + 1e-6 * np.eye(6), rhs[..., None])[..., 0]
        x[count < 10] = 0
        step = np.repeat(np.eye(4)[None], H, 0)
        step[:, :3, :3] = Rotation.from_rotvec(x[:, :3]).as_matrix()
        step[:, :3, 3] = centre + x[:, 3:] - (step[:, :3, :3] @ centre[..., None])[..., 0]
        poses = step @ poses
    return poses
