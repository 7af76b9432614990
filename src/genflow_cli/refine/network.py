"""The GenFlow refiner network (paper 3.2): one outer iteration, render + observed crop -> 8 updates.

    observed, rendered crop ──► shared feature encoder (Lite0, ImageNet) ──► g at 1/4 and 1/8
                                 C1 = <g_r, g_o> at 1/4, C2 at 1/8, each a pooled pyramid
    rendered crop (+ mask, depth) ──► context encoder (Lite0, ImageNet) ──► h0, context per level
    cascade: GenFlow module on C2 for N/2 updates, then one on C1 started from its flow and pose;
    each update j:
        pose-induced flow of P^{j-1} (lifted render pixels, eq. 3, reprojected) ──► lookup in C
        ConvGRU ──► flow f^j (+ the pose-induced flow it read at), mask u^j, certainty c^j, sensitivity s^j
        F^j = convex-upsample(f^j) to the next finer level (C2: 1/4, C1: the crop), then bilinear to the crop
        W^j = c^j s^j (logits bilinearly upsampled, then sigmoid), 0 off the rendered mask
        P^j = PnP(lifted pixels -> pixel + F^j, W^j): 3 detached LM steps + 1 Gauss-Newton step
              that carries the gradient (`solve_pnp_differentiable`)
The correlation is read at the pose-induced flow, not at the predicted one: the shape constraint.
Off the rendered mask no pixel lifts, so there the lookup uses the module's own last flow.

Choices the paper leaves open, made here:
  - the inner PnP uses the rendered pixels of a regular grid with step `pnp_stride` (4: one per
    4 x 4 block, at most 64 x 64 of a 256 crop). The finest flow is convex-upsampled from 1/4, so a
    block's 16 pixels carry little more than one does; all of them would cost 16x the PnP time.
  - the certainty enters the PnP detached: the stop-gradient the paper puts on c in the pose loss
    lives here, where the pose is made, so that c learns from its BCE only.
  - the context encoder sees the rendered mask and the render's depth (standardised over the mask)
    as two extra channels, joined to its Lite0 features at each level.
  - the encoders' BatchNorm is folded into their convolutions (ImageNet's statistics kept, see
    `encoder.py`).
  - the pose-induced flow that indexes a level's lookup is that of the mean lifted point of each
    feature pixel's block (its rendered pixels): one point per feature pixel, not 16 or 64.
Images are (B, 3, S, S) float in [0, 1] (`features.encoder.images_to_tensor`), S a multiple of 8; lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry.flow import lift, pixel_grid, project_points
from ..geometry.pnp import solve_pnp_differentiable
from ..io import checkpoints
from .correlation import CorrelationPyramid
from ..features.encoder import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PYRAMID_CHANNELS,
    Lite0Pyramid,
    fold_batchnorm,
    load_imagenet_weights,
)
from .genflow_module import GenFlowModule, convex_upsample

CHECKPOINT_FORMAT = 1
STRIDES = (4, 8)  # pyramid levels: C1 at 1/4, C2 at 1/8
CASCADE_LEVELS = (1, 0)  # the cascade's modules, in order: on C2, then on C1
EXTRA_CONTEXT = 2  # rendered mask, standardised rendered depth
MIN_DEPTH_STD_MM = 1.0


@dataclass(frozen=True)
class GenFlowConfig:
    feature_dim: int = 64  # correlation features per level
    context_dim: int = 32
    hidden_dim: int = 48  # ConvGRU state
    motion_dim: int = 48  # motion-encoder output
    corr_levels: int = 4
    corr_radius: int = 3
    updates: int = 8  # N, split evenly between the C2 and the C1 module
    pnp_stride: int = 4
    lm_steps: int = 3
    crop_size: int = 256  # the crop it is trained at; any multiple of 8 runs
    mask_band_px: int = 0  # a detection's mask grown by this many image px before the crop is blanked outside it, as trained


PRESETS = {
    "default": GenFlowConfig(),
    "small": GenFlowConfig(feature_dim=32, context_dim=16, hidden_dim=32, motion_dim=32, corr_levels=3, corr_radius=2, crop_size=128),
}


@dataclass
class GenFlowUpdate:
    """What one GenFlow update j gives, at crop resolution S."""

    flow: torch.Tensor  # (B, S, S, 2) rendered pixel -> observed pixel, crop pixels
    certainty: torch.Tensor  # (B, S, S) in (0, 1)
    sensitivity: torch.Tensor  # (B, S, S) in (0, 1)
    pose: torch.Tensor  # (B, 4, 4) float64, P^j

    @property
    def weights(self) -> torch.Tensor:
        return self.certainty * self.sensitivity


@dataclass
class GenFlowOutput:
    updates: list[GenFlowUpdate]  # j = 1 .. N
    render_pose: torch.Tensor  # (B, 4, 4) float64, the pose the render shows (P^0)


def masked_pool(x: torch.Tensor, mask: torch.Tensor, stride: int) -> torch.Tensor:
    """Mean of x (B, C, S, S) over the masked pixels of each stride x stride block; 0 where none."""
    area = F.avg_pool2d(mask, stride)
    return F.avg_pool2d(x * mask, stride) / area.clamp_min(1e-6) * (area > 0)


def projection(c_in: int, c_out: int) -> nn.Sequential:
    """Encoder features -> the width the cascade works at."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 1))


class GenFlowNet(nn.Module):
    def __init__(self, config: GenFlowConfig = GenFlowConfig(), imagenet: bool = False):
        """`imagenet`: start both encoders from the ImageNet weights (for training; a checkpoint has
        its own)."""
        super().__init__()
        self.config = c = config
        self.features = Lite0Pyramid()
        self.context = Lite0Pyramid()
        for encoder in (self.features, self.context):
            if imagenet:
                load_imagenet_weights(encoder)
            fold_batchnorm(encoder)
        self.feature_proj = nn.ModuleList(projection(ch, c.feature_dim) for ch in PYRAMID_CHANNELS)
        self.context_proj = nn.ModuleList(projection(ch + EXTRA_CONTEXT, c.hidden_dim + c.context_dim) for ch in PYRAMID_CHANNELS)
        corr_channels = c.corr_levels * (2 * c.corr_radius + 1) ** 2
        # cascade[0] on C2 (1/8), upsampling to 1/4; cascade[1] on C1 (1/4), upsampling to the crop
        self.cascade = nn.ModuleList(
            GenFlowModule(corr_channels, c.context_dim, c.hidden_dim, c.motion_dim, upsample) for upsample in (2, 4)
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.to(memory_format=torch.channels_last)  # oneDNN's convolutions run ~1.5x faster in it

    def _context(self, rendered: torch.Tensor, mask: torch.Tensor, depth: torch.Tensor):
        """Per level (1/4, 1/8): initial hidden state tanh(.) and context relu(.) of the render."""
        m = mask.flatten(1).sum(1).clamp_min(1)
        mean = (depth * mask).flatten(1).sum(1) / m
        std = ((((depth - mean.view(-1, 1, 1, 1)) * mask) ** 2).flatten(1).sum(1) / m).sqrt().clamp_min(MIN_DEPTH_STD_MM)
        standardised = (depth - mean.view(-1, 1, 1, 1)) / std.view(-1, 1, 1, 1) * mask
        out = []
        for stride, feats, proj in zip(STRIDES, self.context((rendered - self.mean) / self.std), self.context_proj):
            extra = torch.cat([F.avg_pool2d(mask, stride), masked_pool(standardised, mask, stride)], 1)
            h, ctx = proj(torch.cat([feats, extra], 1)).split([self.config.hidden_dim, self.config.context_dim], 1)
            out.append((torch.tanh(h), torch.relu(ctx)))
        return out

    def forward(self, observed_rgb, rendered_rgb, rendered_depth, K_crop, pose_init, updates: int | None = None) -> GenFlowOutput:
        """observed_rgb, rendered_rgb (B, 3, S, S) in [0, 1]; rendered_depth (B, S, S) mm, 0 off the
        object; K_crop (B, 3, 3); pose_init (B, 4, 4) the pose of the render. `updates` (default N)
        out, split between the cascade's modules as N is: every update is trained to stand alone."""
        c = self.config
        total = c.updates if updates is None else updates
        if total < 2:
            raise ValueError(f"the cascade needs at least one update per module, got {total}")
        B, _, S, S2 = rendered_rgb.shape
        if S % 8 or S2 != S:
            raise ValueError(f"crops must be square with a side divisible by 8, got {S} x {S2}")
        rendered_rgb, observed_rgb = (x.contiguous(memory_format=torch.channels_last) for x in (rendered_rgb, observed_rgb))
        feats = self.features((torch.cat([rendered_rgb, observed_rgb]) - self.mean) / self.std)
        volumes = []
        for f, proj in zip(feats, self.feature_proj):
            rendered, observed = proj(f).chunk(2)
            volumes.append(CorrelationPyramid(rendered, observed, c.corr_levels, c.corr_radius))
        depth = rendered_depth.float()[:, None].contiguous(memory_format=torch.channels_last)
        mask = (depth > 0).float()
        contexts = self._context(rendered_rgb, mask, depth)

        # lifted rendered pixels (eq. 3) and the PnP's grid of them, in float64 like the PnP
        K = K_crop.to(torch.float64)
        pose = pose_init.to(torch.float64)
        points = lift(rendered_depth.to(torch.float64), K, pose)  # (B, S, S, 3)
        grid = pixel_grid(S, S, torch.float64, points.device)
        sub = slice(c.pnp_stride // 2, None, c.pnp_stride)
        pnp = _PnPGrid(points[:, sub, sub].reshape(B, -1, 3), grid[sub, sub].reshape(1, -1, 2), mask[:, 0, sub, sub].reshape(B, -1), sub)

        updates: list[GenFlowUpdate] = []
        flow = torch.zeros(B, 2, S // STRIDES[1], S // STRIDES[1], device=depth.device)  # the render is at P^0
        counts = (total // 2, total - total // 2)
        for module, level, count in zip(self.cascade, CASCADE_LEVELS, counts):
            h, ctx = contexts[level]
            stride = STRIDES[level]
            # each feature pixel stands for the mean lifted point of its block's rendered pixels
            block_points = masked_pool(points.permute(0, 3, 1, 2), mask.double(), stride).permute(0, 2, 3, 1)
            block_pixels = project_points(block_points, K, pose_init.to(torch.float64))
            rendered_blocks = F.avg_pool2d(mask, stride) > 0
            coords = pixel_grid(S // stride, S // stride, torch.float32, depth.device)
            for _ in range(count):
                # the shape constraint: read the correlation where the current pose puts each pixel
                induced = ((project_points(block_points, K, pose.detach()) - block_pixels) / stride).float()
                start = torch.where(rendered_blocks, induced.permute(0, 3, 1, 2), flow.detach())
                corr = volumes[level].lookup(coords + start.permute(0, 2, 3, 1))
                h, flow, up_mask, certainty_logits, sensitivity_logits = module(h, ctx, corr, start)
                finer = convex_upsample(flow, up_mask, module.upsample)
                scale = S // finer.shape[-1]
                full = finer if scale == 1 else scale * F.interpolate(finer, scale_factor=scale, mode="bilinear")
                full = full.permute(0, 2, 3, 1)
                certainty = torch.sigmoid(F.interpolate(certainty_logits, scale_factor=stride, mode="bilinear"))[:, 0]
                sensitivity = torch.sigmoid(F.interpolate(sensitivity_logits, scale_factor=stride, mode="bilinear"))[:, 0]
                pose = pnp.solve(full, certainty.detach() * sensitivity, K, pose, c.lm_steps)
                updates.append(GenFlowUpdate(full, certainty, sensitivity, pose))
            flow = finer  # the next module starts from this one's last flow, at its resolution
        return GenFlowOutput(updates, pose_init.to(torch.float64))


@dataclass
class _PnPGrid:
    """The rendered pixels the inner PnP uses: every `pnp_stride`-th one, lifted; weight 0 off the mask."""

    points: torch.Tensor  # (B, M, 3) float64
    pixels: torch.Tensor  # (1, M, 2) float64
    mask: torch.Tensor  # (B, M)
    sub: slice

    def solve(self, flow, weights, K, pose, lm_steps: int) -> torch.Tensor:
        """Pose from flow (B, S, S, 2) and weights W (B, S, S) at the grid pixels, from `pose`."""
        B = len(flow)
        targets = self.pixels + flow[:, self.sub, self.sub].reshape(B, -1, 2).to(torch.float64)
        w = (weights[:, self.sub, self.sub].reshape(B, -1) * self.mask).to(torch.float64)
        return solve_pnp_differentiable(self.points, targets, w, K, pose, lm_steps)


def save_checkpoint(path: str | Path | BinaryIO, net: GenFlowNet, **extra) -> None:
    """{format_version, config, state_dict} plus whatever a trainer adds (step, optimizer, ...), to a
    path or an open file (a trainer writes its checkpoints whole, through a temporary)."""
    checkpoints.save_checkpoint(path, CHECKPOINT_FORMAT, net.config, net, **extra)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, its format checked; InputError naming the file for anything else."""
    return checkpoints.read_checkpoint(path, GenFlowConfig, CHECKPOINT_FORMAT, "GenFlow")


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> GenFlowNet:
    """The network a checkpoint holds, on `device`, in eval mode."""
    return checkpoints.load_network(path, GenFlowNet, GenFlowConfig, CHECKPOINT_FORMAT, "GenFlow", device)
