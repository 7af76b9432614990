"""Real things beside and over the target: photographs cut out along their outline, pasted into the
rendered image before the camera's effects (the world's `cutouts` feature).

The rendered distractors (scenes.py, the `clutter` feature) are made the way the target is, so a
network can tell them from real clutter by their look; on real photos what lies around and over
an object is real. Cut-and-paste of real cut-out photographs is the cheap way to that (the
detection literature's "cut, paste and learn"): a few cut-outs around the target, behind it (they
cover the floor and the other objects, never the target), and sometimes one in front of it, which
hides part of it (the visible mask loses those pixels, and the depth there comes nearer).
"""

from __future__ import annotations

import cv2
import numpy as np

from .assets import asset_files, random_asset_image

BEHIND = (2, 6)  # cut-outs behind the target, per image
FRONT_PROB = 0.5  # the chance of one more in front of it
SIZE = (0.3, 1.2)  # a cut-out's longer side, of the target's longer box side
FRONT_SIZE = (0.3, 0.7)  # in front: smaller, so that the target stays mostly visible
SPREAD = 0.6  # centres within the target's box grown by this share of its size on each side
ROTATION_DEG = 30.0
GAIN = (0.6, 1.2)  # brightness, as the scene's light would make it
TINT = 0.08  # per-channel gain spread, the scene light's colour
FRONT_DEPTH = (0.7, 0.95)  # an occluder's depth, of the target's nearest reading


def paste_cutouts(rng: np.random.Generator, rgb: np.ndarray, depth: np.ndarray, instance: np.ndarray, target: int) -> None:
    """Paste cut-outs around the target (instance `target`) into a rendered image, in place: `rgb`
    (H, W, 3) uint8, `depth` (H, W) mm, `instance` (H, W), where a cut-out in front sets -1 (nothing
    of the scene). Nothing happens where the target is not in view or there are no cut-outs."""
    ys, xs = np.nonzero(instance == target)
    if len(ys) == 0 or not asset_files("cutouts"):
        return
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0)
    readings = depth[ys, xs][depth[ys, xs] > 0]
    nearest = float(readings.min()) if len(readings) else 0.0  # 0: no reading (an occluder gets none either)
    layers = [False] * int(rng.integers(*BEHIND, endpoint=True)) + ([True] if rng.random() < FRONT_PROB else [])
    for front in layers:
        cutout = _transformed(rng, random_asset_image(rng, "cutouts"), rng.uniform(*(FRONT_SIZE if front else SIZE)) * side)
        cx = rng.uniform(x0 - SPREAD * (x1 - x0), x1 + SPREAD * (x1 - x0))
        cy = rng.uniform(y0 - SPREAD * (y1 - y0), y1 + SPREAD * (y1 - y0))
        _paste(cutout, int(round(cx - cutout.shape[1] / 2)), int(round(cy - cutout.shape[0] / 2)), rgb, depth, instance,
               target, rng.uniform(*FRONT_DEPTH) * nearest if front else None)


def _transformed(rng: np.random.Generator, rgba: np.ndarray, size: float) -> np.ndarray:
    """The cut-out at `size` px on its longer side, turned, maybe mirrored, lit (float32 RGBA, alpha
    0-1, the colour premultiplied by it: resampled straight, the colour of the transparent pixels
    around the outline would bleed into it as a fringe)."""
    scale = max(size, 4.0) / max(rgba.shape[:2])
    h, w = max(2, int(round(rgba.shape[0] * scale))), max(2, int(round(rgba.shape[1] * scale)))
    image = rgba.astype(np.float32)
    image[..., 3] /= 255.0
    image[..., :3] *= image[..., 3:]
    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        image = image[:, ::-1]
    turn = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), rng.uniform(-ROTATION_DEG, ROTATION_DEG), 1.0)
    side = int(np.ceil(np.hypot(h, w)))
    turn[:, 2] += ((side - w) / 2, (side - h) / 2)
    image = cv2.warpAffine(np.ascontiguousarray(image), turn, (side, side), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0, 0))
    image[..., :3] *= rng.uniform(*GAIN) * rng.uniform(1 - TINT, 1 + TINT, 3)
    return image


def _paste(cutout: np.ndarray, left: int, top: int, rgb, depth, instance, target: int, front_mm: float | None) -> None:
    """Blend `cutout` into the images with its top-left corner at (left, top), clipped to them:
    behind the target (`front_mm` None) not over it; in front of it over everything, and where
    it is opaque its depth `front_mm` and the instance -1."""
    h, w = cutout.shape[:2]
    a0, b0 = max(0, top), max(0, left)
    a1, b1 = min(rgb.shape[0], top + h), min(rgb.shape[1], left + w)
    if a1 <= a0 or b1 <= b0:
        return
    piece = cutout[a0 - top:a1 - top, b0 - left:b1 - left]
    colour, alpha = piece[..., :3], piece[..., 3:]  # colour premultiplied by alpha
    if front_mm is None:
        keep = (instance[a0:a1, b0:b1] != target)[..., None]
        colour, alpha = colour * keep, alpha * keep
    region = rgb[a0:a1, b0:b1].astype(np.float32)
    rgb[a0:a1, b0:b1] = np.clip(colour + (1 - alpha) * region, 0, 255).astype(np.uint8)
    if front_mm is not None:
        opaque = alpha[..., 0] > 0.5
        depth[a0:a1, b0:b1][opaque] = front_mm
        instance[a0:a1, b0:b1][opaque] = -1
