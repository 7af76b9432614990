"""Masks as real detectors make them: a few pixels off the object's true visible outline.

A SAM/CNOS mask is typically 1-3 px off along its boundary (grown or shrunk as a whole, and rough),
and the refiner, which sees the crop blanked outside the detection's mask, aligns the render's
outline with the blank edge it is given (docs/benchmarks.md, section 4). These perturb ground-truth
masks the way detectors do: for the benchmarks' worse detectors, and for training samples that
teach the refiner not to trust the edge.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry.camera import grown

ROUGH_PX = 3.0  # a rough boundary moves in and out by up to this many pixels
ROUGH_SCALE_PX = 3.0  # along the boundary the offset changes over about this many pixels
MAX_MARGIN_PX = 3  # `detector_like`: grown or shrunk by up to this many pixels
ROUGH_SHARE = 0.5  # `detector_like`: the share of masks also given a rough boundary


def rough_mask(mask: np.ndarray, rng: np.random.Generator, amplitude: float = ROUGH_PX) -> np.ndarray:
    """`mask` with its boundary moved in or out by a smooth random offset of up to `amplitude`
    pixels (most of it 1-3 px at the default), plus up to half a pixel of per-pixel jitter, so that
    the edge is rough."""
    mask = np.asarray(mask, bool)
    if not mask.any():
        return mask
    u8 = mask.astype(np.uint8)
    signed = cv2.distanceTransform(u8, cv2.DIST_L2, 5) - cv2.distanceTransform(1 - u8, cv2.DIST_L2, 5)
    field = cv2.GaussianBlur(rng.standard_normal(mask.shape).astype(np.float32), (0, 0), ROUGH_SCALE_PX)
    offset = amplitude * np.tanh(field / max(float(field.std()), 1e-6))
    jitter = rng.uniform(-0.5, 0.5, mask.shape)
    return signed + offset + jitter > 0


def detector_like(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random detector's mask of `mask`: grown or shrunk by 0 to MAX_MARGIN_PX pixels, and for
    ROUGH_SHARE of them rough as well; never empty where `mask` is not."""
    out = grown(mask, int(rng.integers(-MAX_MARGIN_PX, MAX_MARGIN_PX + 1)))
    if rng.random() < ROUGH_SHARE:
        out = rough_mask(out, rng)
    return out if out.any() or not np.any(mask) else np.asarray(mask, bool)
