"""How well a silhouette splits the image's colours around a detection: the region term of
region-based pose trackers (PWP3D, Prisacariu and Reid 2012; RBOT), as a cue, not an energy to descend.

Within a region (the detection's box, grown a little), the colours under a pose's silhouette and
those beside it make two histograms; each pixel's posterior of belonging to the object is
h_in(c) / (h_in(c) + h_out(c)) of its colour c, the histograms normalised (equal priors, so that a
small silhouette is not favoured for its area). The cue is the mean posterior each pixel gives to
the side it is on, 0.5 where the two sides' colours are alike and near 1 where the silhouette
follows the object's outline and the object's colours differ from what surrounds it; lower when it
cuts the object or takes in background. It reads the photo alone, neither the detection's mask nor
the CAD's colours: it also tells apart poses whose silhouettes a mask rates alike, and serves
untextured models as well as textured ones.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import box_mask

BINS = 8  # per RGB channel: 512 colours, coarse enough for a few thousand pixels to fill
REGION_GROWTH = 1.2  # the region is the box grown by this factor about its centre: the outline's both sides
EPSILON = 1e-3  # added to every histogram bin: a colour seen on one side only is not certain


def colour_codes(rgb: np.ndarray) -> np.ndarray:
    """(..., ) int: each RGB pixel's bin of the BINS^3 histogram."""
    q = rgb.astype(np.int32) * BINS // 256
    return (q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]


def region_separation(rgb: np.ndarray, silhouettes: np.ndarray, region: np.ndarray, chunk: int = 128) -> np.ndarray:
    """(H,) the mean posterior of its own side over the `region` (S, S) pixels of the image `rgb`
    (S, S, 3), for each silhouette (H, S, S); 0.5 where the region is empty. The histograms of
    `chunk` silhouettes at a time are counted in one bincount, so that a coarse stage's thousand
    hypotheses cost a few hundred milliseconds."""
    codes = colour_codes(rgb)[region]
    out = np.full(len(silhouettes), 0.5)
    if codes.size == 0:
        return out
    colours = BINS**3
    h_all = np.bincount(codes, minlength=colours).astype(np.float64)
    for start in range(0, len(silhouettes), chunk):
        inside = silhouettes[start : start + chunk][:, region]  # (C, N)
        rows = np.arange(len(inside))[:, None] * colours
        h_in = np.bincount((rows + codes[None]).ravel(), weights=inside.ravel(), minlength=len(inside) * colours)
        h_in = h_in.reshape(len(inside), colours)
        h_out = h_all[None] - h_in
        p_in = (h_in + EPSILON) / (h_in + EPSILON).sum(1, keepdims=True)
        p_out = (h_out + EPSILON) / (h_out + EPSILON).sum(1, keepdims=True)
        posterior = (p_in / (p_in + p_out))[np.arange(len(inside))[:, None], codes[None]]  # (C, N)
        out[start : start + chunk] = np.where(inside, posterior, 1 - posterior).mean(1)
    return out


def box_region(box_xywh, size: int, growth: float = REGION_GROWTH) -> np.ndarray:
    """(size, size) bool: a box (x, y, w, h) of a size x size crop, grown by `growth` about its centre."""
    x, y, w, h = (float(v) for v in box_xywh)
    return box_mask((x + w * (1 - growth) / 2, y + h * (1 - growth) / 2, w * growth, h * growth), (size, size))


def box_separation(rgb: np.ndarray, silhouettes: np.ndarray, box_xywh) -> np.ndarray:
    """`region_separation` over a detection's box (x, y, w, h) in the (S, S) crop `rgb`, grown by
    REGION_GROWTH (the whole crop where there is no box): the cue as the coarse scorer and the pick
    take it."""
    S = rgb.shape[0]
    region = np.ones((S, S), bool) if box_xywh is None else box_region(box_xywh, S)
    return region_separation(rgb, silhouettes, region)
