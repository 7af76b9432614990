"""Translation of a rotation hypothesis from the detection box (paper 3.1: the model's points must
fall about inside the 2D box).

For each rotation the depth is the one at which the projection's size fits the box, and the
centre is moved until the projection's box is centred on the detection's. A detector's box often
covers only the visible part of an occluded object, which shrinks one side more than the other:
the depth comes from the side that fits at the nearer depth (the less-shrunk one). Perspective
makes the size depend on the position as well, so both are iterated a few times. The refiner
corrects what remains.

A box (x, y, w, h) counts pixels: its first and last pixel centres are w - 1 apart, the extent that
the projected points span. Give the model's extreme points (its hull's vertices): surface samples
fall short of the true extent, and every pixel of extent is ~1% of the depth at LM-O's sizes.
"""

from __future__ import annotations

import numpy as np

ITERATIONS = 3


def _projected_boxes(turned: np.ndarray, t: np.ndarray, K: np.ndarray, cam: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """(M, 4) boxes (x0, y0, x1, y1) of points turned by M rotations, (M, 3, P), then moved by t (M, 3).
    `cam` (M, 3, P) and `ratio` (M, 2, P) are scratch arrays: made once per `translations_from_box`,
    not per call (fresh arrays of this size cost more in page faults than in arithmetic)."""
    np.add(turned, t[:, :, None], out=cam)
    np.divide(cam[:, :2], np.maximum(cam[:, 2:], 1e-6, out=cam[:, 2:]), out=ratio)
    f, c = K[[0, 1], [0, 1], None], K[:2, 2, None]  # f > 0: the extreme pixels are the extreme ratios'
    return np.concatenate([ratio.min(2) * f[:, 0] + c[:, 0], ratio.max(2) * f[:, 0] + c[:, 0]], 1)


def translations_from_box(points: np.ndarray, rotations: np.ndarray, bbox_xywh, K: np.ndarray, diameter: float) -> np.ndarray:
    """(M, 3) translations, mm, that put the object under each rotation (M, 3, 3) into the box."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    w, h = max(w - 1.0, 1.0), max(h - 1.0, 1.0)  # pixel count -> extent between pixel centres
    centre = np.array([x + w / 2, y + h / 2])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.full(len(rotations), fx * diameter / max(w, h))  # a first guess: the diameter spans the box
    t = np.stack([(centre[0] - cx) / fx * z, (centre[1] - cy) / fy * z, z], 1)
    turned = rotations @ np.asarray(points, np.float64).T  # (M, 3, P)
    scratch = np.empty_like(turned), np.empty_like(turned[:, :2])
    for _ in range(ITERATIONS):
        boxes = _projected_boxes(turned, t, K, *scratch)
        scale = np.min((boxes[:, 2:] - boxes[:, :2]) / [w, h], 1)  # > 1: the projection is too big
        t = t * np.maximum(scale, 1e-3)[:, None]  # along the same ray, to the depth that fits
        boxes = _projected_boxes(turned, t, K, *scratch)
        shift = centre - (boxes[:, :2] + boxes[:, 2:]) / 2  # pixels the projection's box is off-centre
        t[:, :2] += shift * t[:, 2:] / [fx, fy]
    return t


def depth_gap(rendered: np.ndarray, observed: np.ndarray, region: np.ndarray, min_pixels: int) -> float | None:
    """The median (observed - rendered) depth, mm, over the pixels of `region` where both are known:
    how far the sensor's surface lies behind a render (None where fewer than `min_pixels` tell)."""
    both = region & (rendered > 0) & (observed > 0)
    return float(np.median(observed[both] - rendered[both])) if both.sum() >= min_pixels else None
