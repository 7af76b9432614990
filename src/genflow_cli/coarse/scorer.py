"""Scoring rendered pose hypotheses against the observed crop (paper 3.1: the coarse model's job).

A `stages.Scorer` gives one number per hypothesis, higher = closer to the truth; every hypothesis
of a detection is scored in one call. The learned coarse model is `learned.py`; this is the
weights-free scorer, a weighted mean of some of the cues a detection offers:
  mask    IoU of the rendered silhouette with the detection's mask (when the detection has one);
  edges   agreement of rendered edges with observed edges of the same orientation (`features/alignment.py`);
  colour  agreement of the render's chroma with the photo's inside the silhouette: CAD colours are
          rarely exact, but hue survives lighting better than brightness does;
  region  how well the silhouette splits the colours around the detection's box (`features/region.py`):
          a silhouette that follows the object's outline, whatever the clutter's edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import cv2
import numpy as np

from ..features.alignment import EdgeField
from ..features.region import box_separation
from ..stages import CoarseView, Renders

CHROMA_SIGMA = 12.0  # Lab a*b* units: the spread of a CAD colour against its photo


def mask_iou(masks: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(H,) IoU of each mask (H, S, S) with one reference mask (S, S)."""
    inter = (masks & reference).sum((1, 2))
    union = (masks | reference).sum((1, 2))
    return inter / np.maximum(union, 1)


def _chroma(rgb: np.ndarray) -> np.ndarray:
    lab = cv2.cvtColor(rgb.reshape(-1, rgb.shape[-2], 3), cv2.COLOR_RGB2LAB).reshape(rgb.shape).astype(np.float32)
    return lab[..., 1:]


def colour_agreement(observed_rgb: np.ndarray, renders: Renders) -> np.ndarray:
    """(H,) mean over each silhouette of exp(-|chroma difference|^2 / 2 sigma^2), in [0, 1]."""
    diff = _chroma(renders.rgb) - _chroma(observed_rgb)[None]
    agree = np.exp(-(diff**2).sum(-1) / (2 * CHROMA_SIGMA**2))
    return (agree * renders.mask).sum((1, 2)) / np.maximum(renders.mask.sum((1, 2)), 1)


MASKED = {"mask": 1.0, "edges": 0.1}
BOXED = {"edges": 1.0, "colour": 0.5, "region": 1.0}


@dataclass
class ClassicalScorer:
    """A weighted mean of the cues, one set of weights for detections with a mask and one for boxes.
    Measured on lmo-dev with masked detections (benchmarks/coarse_benchmark.py): the mask ranks best;
    edges at a tenth of its weight break its ties (poses that share a silhouette) and put a close
    hypothesis among the top 10 more often; more edge weight, or colour, ranks worse (real clutter,
    CAD colours). A box alone has no outline to match: edges, colour, and the colour region at the
    edges' weight, which ranks a close hypothesis first more often on lmo-dev and on held-out
    synthetic objects than edges and colour alone (docs/benchmarks.md, section 6); at twice that
    weight the held-out procedural objects lose."""

    masked: dict[str, float] = field(default_factory=lambda: dict(MASKED))
    boxed: dict[str, float] = field(default_factory=lambda: dict(BOXED))

    def terms(self, view: CoarseView, renders: Renders) -> dict[str, np.ndarray]:
        """The cues that carry weight for this view, each (H,) in [0, 1]."""
        weights = self.masked if view.mask is not None else self.boxed
        out = {}
        if weights.get("mask"):
            out["mask"] = mask_iou(renders.mask, view.mask)
        if weights.get("edges"):
            edges = EdgeField(view.rgb)
            out["edges"] = edges.scores(renders.rgb, renders.mask)
        if weights.get("colour"):
            out["colour"] = colour_agreement(view.rgb, renders)
        if weights.get("region"):
            out["region"] = box_separation(view.rgb, renders.mask, view.box)
        return out

    def score(self, view: CoarseView, renders: Renders) -> np.ndarray:
        weights = self.masked if view.mask is not None else self.boxed
        terms = self.terms(view, renders)
        return sum(weights[k] * v for k, v in terms.items()) / sum(weights[k] for k in terms)
