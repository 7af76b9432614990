"""The learned GenFlow network as a flow backend of the refinement loop.

Each outer iteration the network runs its N GenFlow updates on the crops; the loop takes the last
update's flow, certainty and sensitivity and solves its own PnP with W = c * s (at full crop
resolution, with more LM iterations than the network's inner PnP). Not guarded by the alignment
score: the network's certainty already says which matches to trust, and when it trusts few of them
(mean certainty over the render below the guards' `min_certainty`) the loop refuses the update: on
real photos such updates were more often wrong than right (docs/benchmarks.md, section 3).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import InputError
from ..features.encoder import images_to_tensor
from ..stages import CropBatch, FlowEstimate
from .network import GenFlowNet, load_checkpoint

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "genflow.pt"
# On a CPU the network takes a batch this many crops at a time: a crop costs more in a larger batch, whose
# activations no longer fit the cache (benchmarks/network_benchmark.py --tables chunks); a GPU takes the
# whole batch at once
CPU_CHUNK = 8


class GenFlowBackend:
    name = "genflow"
    guarded = False

    def __init__(self, checkpoint: str | Path | GenFlowNet | None = None, device: str | torch.device = "cpu"):
        """`checkpoint`: a checkpoint file, a network in memory, or None for the one shipped with genflow."""
        self.device = torch.device(device)
        if isinstance(checkpoint, GenFlowNet):
            self.net = checkpoint.to(self.device).eval()
        else:
            path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
            if checkpoint is None and not path.is_file():
                raise InputError(path, "no trained GenFlow checkpoint is installed: pass one, or use --backend classical")
            self.net = load_checkpoint(path, self.device)
        self.crop_size = self.net.config.crop_size  # the refiner crops at what the network was trained on
        self.mask_band_px = self.net.config.mask_band_px  # and blanks outside a mask grown as it was trained

    @torch.no_grad()
    def estimate(self, batch: CropBatch) -> FlowEstimate:
        device = self.device
        inputs = (
            images_to_tensor(batch.observed, device),
            images_to_tensor(batch.rendered_rgb, device),
            torch.as_tensor(batch.rendered_depth, device=device),
            torch.as_tensor(batch.K, device=device),
            torch.as_tensor(batch.poses, device=device),
        )
        n = max(len(batch.K), 1)  # an empty batch goes through once, as it always did
        step = CPU_CHUNK if device.type == "cpu" else n
        lasts = [self.net(*(x[i:i + step] for x in inputs), updates=batch.updates).updates[-1] for i in range(0, n, step)]
        return FlowEstimate(*(torch.cat([getattr(u, name) for u in lasts]).cpu() for name in ("flow", "certainty", "sensitivity")))
