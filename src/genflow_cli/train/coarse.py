"""`genflow train coarse`: train the coarse model on synthetic detections made on the fly.

One step: B detections with H labelled hypotheses each (`coarse_data.py`), each (observed crop,
render) pair through the network, binary cross-entropy against the labels (the paper's loss),
AdamW with the refiner's schedule and clipping. The loop, its files (`--out coarse.pt`: coarse.pt
is what `--scorer learned --coarse-checkpoint` loads, coarse.train.pt adds the optimizer for
`--resume`, coarse.log.jsonl the log) and torchrun are `loop.py`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import BinaryIO

import torch.nn.functional as F
from rich.console import Console

from ..coarse.network import ALL_BLOCKS, CoarseNet, CoarseNetConfig, read_checkpoint, save_checkpoint
from ..config import DEFAULT_DEVICE
from ..errors import InputError
from ..features.encoder import images_to_tensor
from ..synth.coarse_samples import HYPOTHESES
from ..synth.world import World
from .coarse_data import CoarseDataConfig, CoarseValidationSet, coarse_loader
from .coarse_validation import validate_coarse
from .loop import Distributed, TrainingRun, learning_rate, train


@dataclass(frozen=True)
class CoarseTrainConfig:
    steps: int = 20000
    batch: int = 8  # detections per step and process
    hypotheses: int = HYPOTHESES  # per detection, half positive
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 200
    decay_fraction: float = 0.2
    blocks: int | None = None  # network size for a new run (None: CoarseNetConfig's, all); a resumed or --from run keeps its own
    input_size: int | None = None  # for a new run (None: CoarseNetConfig's, 224); with start_from, the checkpoint's unless given
    objects: int = 256
    seed: int = 0
    without: str = ""  # world features turned off (synth/world.py), comma-separated
    workers: int = 1
    log_every: int = 10
    checkpoint_every: int = 100
    val_every: int = 500
    val_size: int = 16
    max_minutes: float = 0.0  # stop, checkpointed, after this much wall time (0: none)


def train_coarse(out: Path, config: CoarseTrainConfig, resume: bool = False, device: str = DEFAULT_DEVICE,
                 console: Console | None = None, start_from: Path | None = None) -> dict:
    """Train (or resume) and return the last validation scores. `start_from`: a coarse checkpoint to
    start from instead of ImageNet, with a fresh optimizer and step 0."""
    if config.blocks is not None and not 1 <= config.blocks <= ALL_BLOCKS:
        raise InputError(None, f"--blocks must be 1 .. {ALL_BLOCKS}")
    if config.input_size is not None and (config.input_size < 32 or config.input_size % 32):
        raise InputError(None, "--input-size must be a multiple of 32 (Lite0's stride)")
    if config.hypotheses < 2:
        raise InputError(None, "--hypotheses must be at least 2 (a positive and a negative)")
    return train(_CoarseRun, out, config, resume, device, console, start_from)


class _CoarseRun(TrainingRun):
    label = "train coarse"

    def __init__(self, out: Path, config: CoarseTrainConfig, resume: bool, place: Distributed, console: Console,
                 start_from: Path | None = None):
        super().__init__(out, config, place, console)
        new = CoarseNetConfig(blocks=config.blocks or CoarseNetConfig.blocks, input_size=config.input_size or CoarseNetConfig.input_size)
        self.start(CoarseNet, read_checkpoint, new, resume, start_from)
        if place.main:  # what the samples hold, once the run is known to start
            console.print(World.without(config.without).describe())
        if start_from is not None and not resume and config.input_size:
            # the network pools its features: a checkpoint fine-tunes at another crop size as it is
            self.net.config = replace(self.net.config, input_size=config.input_size)
        # train_config: the network trained
        self.config = replace(config, blocks=self.net.config.blocks, input_size=self.net.config.input_size)
        self.validation = (CoarseValidationSet.make(config.val_size, self.net.config.input_size, config.seed,
                                                    config.hypotheses) if place.main else None)

    def network_options(self, kept: CoarseNetConfig, resumed: bool) -> dict[str, tuple]:
        options = {"--blocks": (self.config.blocks, kept.blocks)}
        if resumed:  # from a checkpoint, a new run may take another crop size: the network pools its features
            options["--input-size"] = (self.config.input_size, kept.input_size)
        return options

    def batches(self):
        c = self.config
        data = CoarseDataConfig(c.batch, c.objects, self.net.config.input_size, c.hypotheses, c.seed, World.without(c.without))
        return coarse_loader(data, c.workers, self.place.rank, self.step)

    def train_step(self, batch: dict) -> dict[str, float]:
        device = self.place.device
        H = batch["renders"].shape[1]
        observed = images_to_tensor(batch["rgb"], device).repeat_interleave(H, 0)
        logits = self.model(observed, images_to_tensor(batch["renders"].flatten(0, 1), device))
        labels = batch["labels"].flatten().to(device)
        loss = F.binary_cross_entropy_with_logits(logits, labels)
        self.optimize(loss)
        accuracy = ((logits.detach() > 0) == (labels > 0.5)).float().mean()
        return {"loss": float(loss.detach()), "acc": float(accuracy), "lr": learning_rate(self.config, self.step)}

    def describe(self, losses: dict[str, float]) -> str:
        return f"bce {losses['loss']:.3f}  acc {losses['acc']:.2f}"

    def validate(self) -> dict[str, float]:
        return validate_coarse(self.net, self.validation, self.place.device)

    def save_network(self, f: BinaryIO, **extra) -> None:
        save_checkpoint(f, self.net, **extra)
