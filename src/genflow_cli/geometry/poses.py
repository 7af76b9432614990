"""Small operations on 4x4 model-to-camera poses (NumPy, millimetres) that every stage uses."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 (or (..., 4, 4)) model-to-camera matrix of rotations (..., 3, 3) and translations (..., 3)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    pose = np.zeros((*R.shape[:-2], 4, 4))
    pose[..., :3, :3], pose[..., :3, 3], pose[..., 3, 3] = R, t, 1.0
    return pose


def along_line_of_sight(pose: np.ndarray, dz: float) -> np.ndarray:
    """The pose moved along the line of sight through its origin until that lies dz mm deeper: its
    projection stays where it was, so an image-space fit is kept while its depth changes."""
    out = np.array(pose, np.float64)
    out[:3, 3] *= (pose[2, 3] + dz) / pose[2, 3]
    return out


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (degrees) of the rotations between the rotation parts of poses or rotations a and b,
    broadcast over their leading axes (the arccos of trace(a^T b), cheap for the many comparisons of
    the search and the guards; `se3.rotation_error_deg` is the accurate one for reporting errors)."""
    a, b = np.asarray(a)[..., :3, :3], np.asarray(b)[..., :3, :3]
    cos = (np.einsum("...ij,...ij->...", a, b) - 1.0) / 2.0  # trace(a^T b) = sum of elementwise products
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def extreme_points(pts: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of `pts` (all of them if the set is flat or degenerate): the
    points that decide a projected box and a maximal distance."""
    pts = np.asarray(pts, np.float64)
    try:
        return pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        return pts
