"""The interface between the refinement loop and whatever estimates flow: classical, oracle, GenFlow.

Each outer iteration hands a backend the observed crops and the renders at the current poses; the
backend answers, per rendered pixel, where that pixel is in the observed crop (the flow), how sure it
is (certainty) and how much the pixel tells about the pose (sensitivity). The loop turns these into
a pose with the weighted PnP, W = certainty x sensitivity, as the paper factorises it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch


@dataclass
class CropBatch:
    """One outer iteration's input for B objects, all at crop resolution S x S."""

    observed: np.ndarray  # (B, S, S, 3) uint8, the image cut at each crop
    rendered_rgb: np.ndarray  # (B, S, S, 3) uint8, render at the current pose
    rendered_depth: np.ndarray  # (B, S, S) float32 mm, 0 off the object
    K: np.ndarray  # (B, 3, 3) crop intrinsics
    poses: np.ndarray  # (B, 4, 4) current poses
    observed_depth: np.ndarray | None = None  # (B, S, S) float32 mm, when the input is RGB-D
    gt_poses: np.ndarray | None = None  # (B, 4, 4) ground truth; only the oracle may read it

    @property
    def rendered_mask(self) -> np.ndarray:
        return self.rendered_depth > 0


@dataclass
class FlowEstimate:
    flow: torch.Tensor  # (B, S, S, 2) from rendered pixel to observed pixel, crop pixels
    certainty: torch.Tensor  # (B, S, S) in [0, 1]: is the match right (occlusion, mismatch)
    sensitivity: torch.Tensor  # (B, S, S) >= 0: how much the pixel constrains the pose

    @property
    def weights(self) -> torch.Tensor:
        return self.certainty * self.sensitivity


class FlowBackend(Protocol):
    name: str
    guarded: bool  # keep an update only if the alignment score improves (for unreliable flow)
    min_certainty: float  # refuse an update whose mean certainty over the render is lower (0: never)

    def estimate(self, batch: CropBatch) -> FlowEstimate: ...
