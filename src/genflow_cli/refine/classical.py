"""The weights-free backend: classical dense flow (OpenCV DIS) between render and observed crop.

Measured before (DESIGN.md): such flow rarely crosses the gap between a CAD render and a photo, so
this backend is `guarded`: the loop keeps its update only when the alignment score improves, and it
can then never make a pose worse by that score. What it can do, it does with care:
- both images are turned into the same kind of picture first (grey, locally contrast-normalised), so
  that shading and colour differences of the model matter less;
- certainty is forward-backward consistency, exp(-e^2 / 2 sigma^2), inside the rendered mask;
- sensitivity is image structure of the render (smoothed gradient magnitude, floor 0.1): flat regions
  say little about where a pixel went.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..stages import CropBatch, FlowEstimate

FB_SIGMA_PX = 1.5
SENSITIVITY_FLOOR = 0.1


def normalise(rgb: np.ndarray) -> np.ndarray:
    """Grey image with local mean removed and local contrast equalised (CLAHE), uint8."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(grey)


def _sample(flow: np.ndarray, at: np.ndarray) -> np.ndarray:
    """flow (H, W, 2) sampled bilinearly at pixel positions at (H, W, 2)."""
    return cv2.remap(flow, at[..., 0].astype(np.float32), at[..., 1].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1e4)


class ClassicalBackend:
    name = "classical"
    guarded = True

    def __init__(self, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM):
        self.dis = cv2.DISOpticalFlow_create(preset)

    def _one(self, observed: np.ndarray, rendered: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, ...]:
        a, b = normalise(rendered), normalise(observed)
        forward = self.dis.calc(a, b, None)
        backward = self.dis.calc(b, a, None)
        h, w = mask.shape
        grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).astype(np.float32)
        error = np.linalg.norm(forward + _sample(backward, grid + forward), axis=-1)
        certainty = np.exp(-(error**2) / (2 * FB_SIGMA_PX**2)) * mask
        gx = cv2.Sobel(a, cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(a, cv2.CV_32F, 0, 1)
        magnitude = cv2.GaussianBlur(np.hypot(gx, gy), (7, 7), 0)
        sensitivity = np.maximum(magnitude / (magnitude[mask].max() + 1e-6) if mask.any() else magnitude, SENSITIVITY_FLOOR)
        return forward, certainty.astype(np.float32), (sensitivity * mask).astype(np.float32)

    def estimate(self, batch: CropBatch) -> FlowEstimate:
        parts = [self._one(o, r, m) for o, r, m in zip(batch.observed, batch.rendered_rgb, batch.rendered_mask)]
        flow, certainty, sensitivity = (torch.from_numpy(np.stack(p)) for p in zip(*parts))
        return FlowEstimate(flow, certainty, sensitivity)
