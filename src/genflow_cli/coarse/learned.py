"""The learned coarse model as a `Scorer`: each hypothesis's probability that the refiner brings it
close to the truth.

It scores at the size it was trained at (`crop_size`, which `CoarseEstimator` crops and renders at),
looks at RGB only (a detection's mask is not an input), and runs the 2M hypotheses in chunks so that
the activations of the first stages (96 channels at half the crop's size) stay within a few hundred
MB. Probabilities, not logits, so that the score can be averaged with the refiner's and multiplied by
the detection's as the classical one is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.special import expit

from ..errors import InputError
from ..features.encoder import images_to_tensor
from ..stages import CoarseView, Renders
from .network import CoarseNet, load_checkpoint

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "coarse.pt"
CHUNK = 52  # hypotheses per forward pass: 208 = 4 chunks


class LearnedScorer:
    name = "learned"

    def __init__(self, checkpoint: str | Path | CoarseNet | None = None, device: str | torch.device = "cpu", chunk: int = CHUNK):
        """`checkpoint`: a checkpoint file, a network in memory, or None for the one shipped with genflow."""
        self.device, self.chunk = torch.device(device), chunk
        if isinstance(checkpoint, CoarseNet):
            self.net = checkpoint
        else:
            path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
            if checkpoint is None and not path.is_file():
                raise InputError(path, "no trained coarse model is installed: pass --coarse-checkpoint FILE, or use --scorer classical")
            self.net = load_checkpoint(path, self.device)
        self.crop_size = self.net.config.input_size

    @torch.no_grad()
    def logits(self, view: CoarseView, renders: Renders) -> np.ndarray:
        """(H,) float64 logits of the hypotheses (eval mode for the call, whatever the net was in)."""
        was_training = self.net.training
        self.net.eval()
        observed = images_to_tensor(view.rgb[None], self.device)
        out = []
        for start in range(0, len(renders.rgb), self.chunk):
            rendered = images_to_tensor(renders.rgb[start : start + self.chunk], self.device)
            out.append(self.net(observed.expand(len(rendered), -1, -1, -1), rendered).double().cpu())
        self.net.train(was_training)
        return torch.cat(out).numpy() if out else np.zeros(0)

    def score(self, view: CoarseView, renders: Renders) -> np.ndarray:
        return expit(self.logits(view, renders))
