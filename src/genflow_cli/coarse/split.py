"""One scorer for detections with a mask, another for boxes alone (`--scorer auto`, the default).

Each kind of detection is rated by the scorer that measures best on it (docs/benchmarks.md, section
6): a mask's IoU ranks a masked detection's hypotheses better than the coarse model does, and the
coarse model ranks a box's better than edges and colour do on real photos. Both score in the same
crop, so their crop sizes must agree. (A box alone also gets half its hypotheses from the
weights-free scorer's own search, `CoarseEstimator.box_second`: the model often settles on an
object's half-turn, which edges and colour tell apart.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..stages import CoarseView, Renders, Scorer


@dataclass
class SplitScorer:
    masked: Scorer  # a detection with a mask
    boxed: Scorer  # a box alone

    def __post_init__(self):
        sizes = {s.crop_size for s in (self.masked, self.boxed) if hasattr(s, "crop_size")}
        if len(sizes) > 1:
            raise ValueError(f"the two scorers want different crops: {sorted(sizes)} px")
        if sizes:
            self.crop_size = sizes.pop()  # what CoarseEstimator crops and renders at

    def score(self, view: CoarseView, renders: Renders) -> np.ndarray:
        return (self.boxed if view.mask is None else self.masked).score(view, renders)
