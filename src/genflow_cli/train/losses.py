"""The refiner's training losses (paper 3.4), over all N GenFlow updates of one outer iteration.

    L = sum_j gamma^(N-j) (L_flow^j + alpha L_cert^j + beta L_pose^j),  gamma = 0.8

  L_flow  L1 end-point error |F^j - F_gt|_1 (u and v summed) of the upsampled flow, averaged over the
          rendered mask; F_gt is the flow the GT pose induces on the rendered pixels (lifted with the
          rendered depth).
  L_cert  binary cross-entropy of the certainty c^j against depth consistency: a rendered pixel
          moved by F_gt must land on the observed surface at the depth the GT pose gives it,
          |D_r->t - D_t| < d_th. d_th = 15 mm, the BOP toolkit's visibility tolerance; synthetic
          depth noise stays below 3 mm up to 1 m. A pixel that lands outside the crop is a negative;
          one that lands on a pixel without depth reading is left out.
  L_pose  the disentangled point-matching loss of eq. 5-6, as written there: with P = [R | t] from
          the PnP and P* = [R* | t*] the truth,
              D([R | t*], P*) + D([R* | (t_x, t_y, t*_z)], P*) + D([R* | (t*_x, t*_y, t_z)], P*),
          D(P1, P2) = mean over the model's points x of |P1 x - P2 x|_1, in mm. (MegaPose writes the
          middle term through the image-plane centre t_xy / t_z at the true depth; eq. 5 uses t_x,
          t_y directly, and so does this.) The stop-gradient on c in L_pose is in the network: c
          enters its PnP detached (`refine/network.py`).
The paper prints the update weight as gamma^(j-N); with gamma < 1 that would weigh the first update
most, against RAFT, whose sequence loss it follows; this uses RAFT's gamma^(N-j): the last update
weighs 1. The paper gives no alpha and beta; 1 and 1 put the three terms at comparable sizes at the
paper's noise (px, nats, mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry.flow import lift, pose_induced_flow
from ..geometry.se3 import se3_apply
from ..refine.network import GenFlowOutput

GAMMA = 0.8
ALPHA = 1.0  # certainty
BETA = 1.0  # pose, per mm
DEPTH_THRESHOLD_MM = 15.0


@dataclass
class RefinerLoss:
    total: torch.Tensor  # scalar, to backpropagate
    flow: torch.Tensor  # (N,) per update, batch means, detached (for logs)
    certainty: torch.Tensor  # (N,)
    pose: torch.Tensor  # (N,)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) mean of values (B, S, S) over each item's mask; 0 for an empty mask."""
    mask = mask.to(values.dtype)
    return (values * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1)


def flow_loss(flow: torch.Tensor, flow_gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) L1 end-point error of flow (B, S, S, 2) against flow_gt over mask (B, S, S)."""
    return masked_mean((flow - flow_gt).abs().sum(-1), mask)


def certainty_target(rendered_depth, observed_depth, K, render_pose, gt_pose, threshold: float = DEPTH_THRESHOLD_MM):
    """Depth consistency of the rendered pixels under the GT pose: (label, valid), both (B, S, S) bool.
    label: the pixel's point, at the GT pose, is the observed surface (within `threshold` mm) at the
    pixel it projects to; valid: rendered, and landing outside the crop or on a depth reading."""
    depth = rendered_depth.to(torch.float64)
    B, H, W = depth.shape
    points = lift(depth, K.to(torch.float64), render_pose.to(torch.float64)).reshape(B, -1, 3)
    camera = se3_apply(gt_pose.to(torch.float64), points)
    z = camera[..., 2]
    uvw = camera @ K.to(torch.float64).transpose(1, 2)
    uv = torch.round(uvw[..., :2] / uvw[..., 2:].clamp_min(1e-6))
    inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    index = (uv[..., 1].clamp(0, H - 1) * W + uv[..., 0].clamp(0, W - 1)).long()
    observed = torch.gather(observed_depth.to(torch.float64).reshape(B, -1), 1, index)
    label = inside & (observed > 0) & ((z - observed).abs() < threshold)
    valid = (depth.reshape(B, -1) > 0) & (~inside | (observed > 0))
    return label.reshape(B, H, W), valid.reshape(B, H, W)


def certainty_loss(certainty: torch.Tensor, label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B,) binary cross-entropy of certainty (B, S, S) in (0, 1) against label, over valid."""
    return masked_mean(F.binary_cross_entropy(certainty, label.to(certainty.dtype), reduction="none"), valid)


def point_distance(pose_a: torch.Tensor, pose_b: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B,) eq. 6: mean over points (B, M, 3) of the L1 distance between their images under two poses."""
    return (se3_apply(pose_a, points) - se3_apply(pose_b, points)).abs().sum(-1).mean(-1)


def pose_loss(pose: torch.Tensor, gt_pose: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B,) eq. 5: rotation, x-y translation and depth, each alone against the truth."""
    gt_pose = gt_pose.to(pose.dtype)
    points = points.to(pose.dtype)
    R, t = pose[:, :3, :3], pose[:, :3, 3]
    R_gt, t_gt = gt_pose[:, :3, :3], gt_pose[:, :3, 3]

    def with_parts(rotation, translation):
        top = torch.cat([rotation, translation[..., None]], -1)
        return torch.cat([top, gt_pose[:, 3:]], 1)

    return (
        point_distance(with_parts(R, t_gt), gt_pose, points)
        + point_distance(with_parts(R_gt, torch.cat([t[:, :2], t_gt[:, 2:]], 1)), gt_pose, points)
        + point_distance(with_parts(R_gt, torch.cat([t_gt[:, :2], t[:, 2:]], 1)), gt_pose, points)
    )


def refiner_loss(
    outputs: GenFlowOutput,
    gt_pose: torch.Tensor,
    rendered_depth: torch.Tensor,
    observed_depth: torch.Tensor,
    K_crop: torch.Tensor,
    model_points: torch.Tensor,
    *,
    gamma: float = GAMMA,
    alpha: float = ALPHA,
    beta: float = BETA,
    depth_threshold: float = DEPTH_THRESHOLD_MM,
    pose_scale: torch.Tensor | None = None,
) -> RefinerLoss:
    """The weighted sum over the network's updates for one batch. gt_pose (B, 4, 4); rendered and
    observed depth (B, S, S) mm, 0 = none; K_crop (B, 3, 3); model_points (B, M, 3) mm.
    `pose_scale` (B,): a factor on each item's pose loss (a trainer's 1 / diameter, so that objects
    of every size weigh alike); the logged pose loss stays in mm."""
    render_pose = outputs.render_pose
    K = K_crop.to(torch.float64)
    gt = gt_pose.to(torch.float64)
    mask = rendered_depth > 0
    flow_gt = pose_induced_flow(rendered_depth.to(torch.float64), K, render_pose, gt).float()
    label, valid = certainty_target(rendered_depth, observed_depth, K, render_pose, gt, depth_threshold)
    N = len(outputs.updates)
    terms = []
    total = 0.0
    for j, update in enumerate(outputs.updates, start=1):
        f = flow_loss(update.flow, flow_gt, mask).mean()
        c = certainty_loss(update.certainty, label, valid).mean()
        p_items = pose_loss(update.pose, gt, model_points)
        p = p_items.mean()
        scaled = p if pose_scale is None else (p_items * pose_scale.to(p_items.dtype)).mean()
        total = total + gamma ** (N - j) * (f + alpha * c + beta * scaled)
        terms.append(torch.stack([f.detach(), c.detach(), p.detach().float()]))
    terms = torch.stack(terms)
    return RefinerLoss(total, terms[:, 0], terms[:, 1], terms[:, 2])
