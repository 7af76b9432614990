"""GMM resampling of rotations (paper eq. 1): high-scoring rotations are sparse and clustered, so
after scoring the M pre-defined ones, M more are drawn near the best k:

    p(X) = sum_i 1/k N(X | mu_i, Sigma),  mu_i = the Euler angles of the i-th best rotation.

Sigma is shared and isotropic; the paper gives no value, so its std is a fraction of the grid's
spacing (tuned on lmo-dev, see benchmarks/coarse_benchmark.py). Angles are wrapped back into
(-pi, pi] after sampling: a sample that crosses the wrap lands next to its centre, not a turn away.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

EULER = "xyz"


def wrap_angles(x: np.ndarray) -> np.ndarray:
    """Angles (radians) into (-pi, pi]."""
    return np.pi - np.mod(np.pi - x, 2 * np.pi)


def gmm_rotations(centres: np.ndarray, n: int, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations drawn from the equal-weight mixture of Gaussians over Euler angles centred
    on `centres` (k, 3, 3), std `sigma_deg` per angle."""
    mu = Rotation.from_matrix(centres).as_euler(EULER)
    component = rng.integers(len(mu), size=n)
    x = wrap_angles(mu[component] + rng.normal(0.0, np.radians(sigma_deg), (n, 3)))
    return Rotation.from_euler(EULER, x).as_matrix()
