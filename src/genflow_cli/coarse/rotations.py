"""Near-uniform rotation sets of any size: super-Fibonacci spirals (Alexa, CVPR 2022).

The paper builds its M = 104 pre-defined rotations with Yershova et al.'s grid, which comes in fixed
sizes; the spiral gives a set of the same quality for any M, deterministic and without a table.
Sample i of n is the unit quaternion
    (r sin a, r cos a, R sin b, R cos b),  s = i + 1/2,  r = sqrt(s / n),  R = sqrt(1 - s / n),
    a = 2 pi s / phi,  b = 2 pi s / psi,
with phi = sqrt 2 and psi the real root of psi^4 = psi + 4.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.poses import rotation_angle_deg

PHI = np.sqrt(2.0)
PSI = 1.533751168755204288118041


def super_fibonacci(n: int) -> np.ndarray:
    """(n, 3, 3) rotation matrices spread near-uniformly over SO(3)."""
    if n < 1:
        raise ValueError(f"need at least one rotation, got {n}")
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2 * np.pi * s / PHI, 2 * np.pi * s / PSI
    quaternions = np.stack([r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)], 1)  # (x, y, z, w)
    return Rotation.from_quat(quaternions).as_matrix()


def spacing_deg(rotations: np.ndarray) -> float:
    """Mean angle from each rotation of a set to its nearest neighbour: the set's resolution."""
    angles = rotation_angle_deg(rotations[:, None], rotations[None])
    np.fill_diagonal(angles, np.inf)
    return float(angles.min(1).mean())
