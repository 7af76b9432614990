"""A weights-free score of how well a render at a pose lines up with the observed crop.

Colours of a CAD model rarely match a photo, but edges do: the object's silhouette and its strong
internal edges show up in the image too. The score is the mean, over the render's edge pixels, of
exp(-d^2 / 2 sigma^2) with d the distance to the nearest observed edge whose gradient points the same
way (up to sign), in [0, 1], higher is better. With depth, the fraction of rendered pixels whose depth
the sensor confirms is averaged in.
"""

from __future__ import annotations

import cv2
import numpy as np

EDGE_SIGMA_PX = 3.0
ORIENTATION_BINS = 8  # edges are matched only to observed edges of similar orientation (22.5 deg bins)
DEPTH_TOLERANCE_MM = 10.0
CANNY_LOW, CANNY_HIGH = 40, 100
GAP = 6  # zero rows between batched renders: blur (1) + gradient (1) + thinning (1) each side, never linked


def _edges(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canny edges and their gradient orientation in [0, pi)."""
    blurred = cv2.GaussianBlur(grey, (3, 3), 0)
    edges = cv2.Canny(blurred, CANNY_LOW, CANNY_HIGH) > 0
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1)
    return edges, np.mod(np.arctan2(gy, gx), np.pi)


def _orientation_bin(theta: np.ndarray) -> np.ndarray:
    return (theta / np.pi * ORIENTATION_BINS).astype(np.int32) % ORIENTATION_BINS


class EdgeField:
    """Distance to the nearest observed edge of each orientation bin, computed once per crop."""

    def __init__(self, observed_rgb: np.ndarray):
        grey = cv2.cvtColor(observed_rgb, cv2.COLOR_RGB2GRAY)
        edges, theta = _edges(grey)
        bins = _orientation_bin(theta)
        self.distance = np.empty((ORIENTATION_BINS, *grey.shape), np.float32)
        for b in range(ORIENTATION_BINS):
            # an edge counts for its own bin and both neighbours, so that bin borders do not matter
            near = edges & ((bins == b) | (bins == (b + 1) % ORIENTATION_BINS) | (bins == (b - 1) % ORIENTATION_BINS))
            self.distance[b] = cv2.distanceTransform((~near).astype(np.uint8), cv2.DIST_L2, 3)

    def score(self, rendered_rgb: np.ndarray, rendered_mask: np.ndarray) -> float:
        return float(self.scores(rendered_rgb[None], rendered_mask[None])[0])

    def scores(self, rendered_rgb: np.ndarray, rendered_mask: np.ndarray) -> np.ndarray:
        """(B,) scores of renders (B, S, S, 3) with their masks (B, S, S). The coarse stage scores some
        1000 renders per detection: they are filtered as one tall image, the renders `GAP` zero rows
        apart, so that no filter (the blur, Canny's gradient, thinning and linking) reaches from one
        into another; outside a render is background, as it is in the render."""
        n, h, w = rendered_mask.shape
        pitch = h + GAP
        grey = np.zeros((n * pitch + GAP, w), np.uint8)  # each render below GAP zero rows, and GAP below the last
        tiles = grey[: n * pitch].reshape(n, pitch, w)[:, GAP:]
        tiles[:] = cv2.cvtColor(rendered_rgb.reshape(n * h, w, 3), cv2.COLOR_RGB2GRAY).reshape(n, h, w)
        tiles[~rendered_mask] = 0  # the silhouette is an edge too
        blurred = cv2.GaussianBlur(grey, (3, 3), 0, borderType=cv2.BORDER_CONSTANT)
        ys, xs = np.nonzero(cv2.Canny(blurred, CANNY_LOW, CANNY_HIGH))
        item, row = np.divmod(ys, pitch)
        inside = (row >= GAP) & (item < n)
        ys, xs, item, row = ys[inside], xs[inside], item[inside], row[inside] - GAP
        # the gradient's orientation (the Sobel filter's, as _edges gives it everywhere) at the edge pixels alone
        flat = blurred.reshape(-1)

        def at(dy: int, x: np.ndarray) -> np.ndarray:
            return flat[(ys + dy) * w + x].astype(np.int32)

        left, right = np.maximum(xs - 1, 0), np.minimum(xs + 1, w - 1)
        gx = at(-1, right) + 2 * at(0, right) + at(1, right) - at(-1, left) - 2 * at(0, left) - at(1, left)
        gy = at(1, left) + 2 * at(1, xs) + at(1, right) - at(-1, left) - 2 * at(-1, xs) - at(-1, right)
        bins = _orientation_bin(np.mod(np.arctan2(gy, gx), np.pi))
        d = np.minimum(self.distance[bins, row, xs], 10 * EDGE_SIGMA_PX)  # no edges: huge
        total = np.bincount(item, np.exp(-(d**2) / (2 * EDGE_SIGMA_PX**2)), minlength=n)
        return total / np.maximum(np.bincount(item, minlength=n), 1)  # no edge pixel: 0


def depth_agreement(rendered_depth: np.ndarray, observed_depth: np.ndarray, tolerance: float = DEPTH_TOLERANCE_MM) -> float:
    """(confirmed - contradicted) / rendered pixels with a sensor reading, in [-1, 1].

    A reading within `tolerance` mm of the render confirms it; one well behind it contradicts it
    (the render floats where there is no surface); one well in front is an occluder and says
    nothing (as in VSD's visibility test), so an occluded object is not pulled onto its occluder."""
    mask = (rendered_depth > 0) & (observed_depth > 0)
    if not mask.any():
        return 0.0
    gap = observed_depth[mask] - rendered_depth[mask]
    return float(((np.abs(gap) < tolerance).sum() - (gap >= tolerance).sum()) / mask.sum())


def alignment_score(
    edges: EdgeField,
    rendered_rgb: np.ndarray,
    rendered_depth: np.ndarray,
    observed_depth: np.ndarray | None = None,
) -> float:
    """Edge agreement, averaged with depth agreement when the input has depth."""
    score = edges.score(rendered_rgb, rendered_depth > 0)
    if observed_depth is not None:
        score = 0.5 * (score + depth_agreement(rendered_depth, observed_depth))
    return score
