"""Rigid motions for PnP, Kabsch and the refiner: exp/log maps, applying, composing, inverting poses.

Torch, batched (B x ...), float32 or float64. A pose is a 4x4 model-to-camera matrix. PnP updates a
pose by a left-multiplied twist, P <- exp(xi) P, with xi = (v, omega) in the camera frame (v a
translation part in mm, omega a rotation vector in radians). The exp maps switch to Taylor series
near zero, so that they, and their gradients, stay finite and exact at and around xi = 0, where
every converged PnP step ends up.

`perturb_pose` (NumPy, for data and benchmarks) draws the paper's training noise.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

SMALL_ANGLE_SQ = 1e-2  # below this squared angle (0.1 rad) the Taylor series are exact to ~1e-14


def hat(omega: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix [omega]x, so that hat(a) @ b = a x b."""
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*omega.shape[:-1], 3, 3)


def _exp_coefficients(omega: torch.Tensor):
    """A = sin(t)/t, B = (1 - cos t)/t^2, C = (t - sin t)/t^3 of the angle t = |omega|, shape (..., 1, 1).
    B is written as 2 sin^2(t/2)/t^2, which keeps float32 accurate for small t."""
    theta_sq = (omega * omega).sum(-1)
    small = theta_sq < SMALL_ANGLE_SQ
    s2 = torch.where(small, torch.ones_like(theta_sq), theta_sq)  # safe for the closed form
    theta = s2.sqrt()
    half = 0.5 * theta
    a = torch.where(small, 1 - theta_sq / 6 + theta_sq**2 / 120 - theta_sq**3 / 5040, theta.sin() / theta)
    b = torch.where(small, 0.5 - theta_sq / 24 + theta_sq**2 / 720 - theta_sq**3 / 40320, 0.5 * (half.sin() / half) ** 2)
    c = torch.where(small, 1 / 6 - theta_sq / 120 + theta_sq**2 / 5040 - theta_sq**3 / 362880, (theta - theta.sin()) / (theta * s2))
    return a[..., None, None], b[..., None, None], c[..., None, None]


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (B, 3) -> rotation matrices (B, 3, 3) (Rodrigues)."""
    a, b, _ = _exp_coefficients(omega)
    K = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + a * K + b * (K @ K)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists (B, 6) = (v, omega) -> poses (B, 4, 4): the motion of constant velocity xi for unit time."""
    v, omega = xi[..., :3], xi[..., 3:]
    a, b, c = _exp_coefficients(omega)
    K = hat(omega)
    K2 = K @ K
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a * K + b * K2
    V = eye + b * K + c * K2
    top = torch.cat([R, (V @ v[..., None])], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (B, 3, 3) -> rotation vectors (B, 3), angle in [0, pi]. Near pi the axis is
    read from the symmetric part of R, where the antisymmetric part vanishes."""
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    sin = 0.5 * vee.norm(dim=-1)
    theta = torch.atan2(sin, cos)
    tiny = torch.finfo(R.dtype).tiny
    # generic: omega = theta / (2 sin theta) * vee, with theta/sin theta -> 1 + theta^2/6 near 0
    ratio = torch.where(theta < 1e-4, 1 + theta**2 / 6, theta / sin.clamp_min(tiny))
    generic = 0.5 * ratio[..., None] * vee
    # near pi: (R + R^T)/2 - cos I = (1 - cos) a a^T; take the column of its largest diagonal entry
    S = 0.5 * (R + R.transpose(-1, -2)) - cos[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
    j = S.diagonal(dim1=-2, dim2=-1).argmax(-1)
    column = torch.take_along_dim(S, j[..., None, None].expand(*j.shape, 3, 1), -1)[..., 0]
    s_jj = torch.take_along_dim(S.diagonal(dim1=-2, dim2=-1), j[..., None], -1)[..., 0]
    axis = column / (s_jj * (1 - cos)).clamp_min(tiny).sqrt()[..., None]
    sign = torch.where((axis * vee).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
    near_pi = theta[..., None] * sign[..., None] * axis
    return torch.where((cos < -0.5)[..., None], near_pi, generic)


def se3_apply(pose: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Points (B, N, 3) mapped by poses (B, 4, 4): R X + t."""
    return points @ pose[..., :3, :3].transpose(-1, -2) + pose[..., None, :3, 3]


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The pose that applies b, then a (B, 4, 4)."""
    return a @ b


def invert(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid poses (B, 4, 4): [R^T, -R^T t]."""
    Rt = pose[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(pose)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ pose[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1
    return out


def rotation_error_deg(R1, R2):
    """Angle in degrees of the rotation between R1 and R2 (..., 3, 3); NumPy in, NumPy out, or torch.
    atan2 of the sine and cosine parts, accurate at small angles where arccos of the trace is not."""
    is_numpy = not isinstance(R1, torch.Tensor)
    # NumPy inputs are copied: they may be read-only (cached arrays), which torch will not wrap
    a, b = (torch.tensor(np.asarray(R)) if is_numpy else R for R in (R1, R2))
    D = a.transpose(-1, -2).to(b.dtype) @ b
    vee = torch.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    angle = torch.rad2deg(torch.atan2(0.5 * vee.norm(dim=-1), (D.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2))
    return angle.numpy() if is_numpy else angle


def perturb_pose(pose, rng: np.random.Generator, rot_std_deg=15.0, trans_std_mm=(10.0, 10.0, 50.0)) -> np.ndarray:
    """The paper's training noise on poses (4, 4) or (B, 4, 4), as the MegaPose/CosyPose recipe does it:
    Euler angles (static x, y, z) drawn with `rot_std_deg` per axis, the rotation applied in the object
    frame (R <- R R_noise), and a translation drawn with `trans_std_mm` per camera axis added to t.
    The paper writes the translation std as (0.01, 0.01, 0.05) "centimeters"; the recipe it follows
    is in metres, i.e. 10, 10, 50 mm. Deterministic for a given NumPy Generator."""
    pose = np.asarray(pose, np.float64)
    batch = pose.reshape(-1, 4, 4).copy()
    euler = rng.normal(0.0, np.broadcast_to(np.asarray(rot_std_deg, np.float64), 3), size=(len(batch), 3))
    trans = rng.normal(0.0, np.broadcast_to(np.asarray(trans_std_mm, np.float64), 3), size=(len(batch), 3))
    batch[:, :3, :3] = batch[:, :3, :3] @ Rotation.from_euler("xyz", euler, degrees=True).as_matrix()
    batch[:, :3, 3] += trans
    return batch.reshape(pose.shape)
