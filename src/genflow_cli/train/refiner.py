"""`genflow train refiner`: train the GenFlow network on synthetic samples made on the fly.

One step: a batch from the sample stream (`data.py`), the network's N updates from the initial pose,
the loss of `losses.py`, AdamW, gradients clipped at 1 (RAFT's recipe). The pose term starts late
and ramps in: early flows are poor, the PnP poses from them are noise, and a pose loss from the
first step teaches the network to leave the pose alone (measured). It is divided by each object's
diameter so that large objects do not dominate. Learning rate: linear warm-up, constant, then a
linear decay to a tenth over the last fifth of the steps.

The loop, its files (`--out genflow.pt`: genflow.pt is what `--backend genflow` loads, genflow.train.pt
adds the optimizer for `--resume`, genflow.log.jsonl the log) and torchrun are `loop.py`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import BinaryIO

import torch
from rich.console import Console

from ..config import DEFAULT_DEVICE
from ..errors import InputError
from ..features.encoder import images_to_tensor
from ..refine.network import PRESETS, GenFlowConfig, GenFlowNet, read_checkpoint, save_checkpoint
from ..synth.world import World
from .data import DataConfig, ValidationSet, sample_loader
from .loop import Distributed, TrainingRun, learning_rate, train
from .losses import refiner_loss
from .validation import validate

NEW_PRESET = "small"  # a new run's network where --preset does not name one


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000
    batch: int = 8  # per process
    lr: float = 4e-4
    weight_decay: float = 1e-4
    warmup: int = 200
    decay_fraction: float = 0.2
    pose_start: int = 2000  # steps without the pose term, then as many to ramp it in
    pose_weight: float = 10.0  # per diameter
    preset: str | None = None  # a new run's network (None: NEW_PRESET); a resumed or --from run keeps its own
    objects: int = 256
    seed: int = 0
    without: str = ""  # world features turned off (synth/world.py), comma-separated
    mask_band: int | None = None  # the network's mask_band_px from now on (None: the checkpoint's or preset's)
    workers: int = 1
    log_every: int = 10
    checkpoint_every: int = 100
    val_every: int = 500
    val_size: int = 32
    val_iterations: int = 2
    max_minutes: float = 0.0  # stop, checkpointed, after this much wall time (0: none)


def pose_weight(c: TrainConfig, step: int) -> float:
    return c.pose_weight * min(1.0, max(0.0, (step - c.pose_start) / max(1, c.pose_start)))


def preset_of(config: GenFlowConfig) -> str:
    """The PRESETS name of a network's config, its mask band aside (--mask-band sets that), else
    "custom": what --preset is compared with on a run from a checkpoint, and what the run records."""
    return next((name for name, preset in PRESETS.items() if replace(config, mask_band_px=preset.mask_band_px) == preset),
                "custom")


def train_refiner(out: Path, config: TrainConfig, resume: bool = False, device: str = DEFAULT_DEVICE,
                  console: Console | None = None, start_from: Path | None = None) -> dict:
    """Train (or resume) and return the last validation scores. `start_from`: a network checkpoint
    (e.g. the shipped one) to start from instead of ImageNet, with a fresh optimizer and step 0."""
    if config.preset is not None and config.preset not in PRESETS:
        raise InputError(None, f"unknown preset {config.preset!r}: use one of {', '.join(PRESETS)}")
    return train(_Run, out, config, resume, device, console, start_from)


class _Run(TrainingRun):
    label = "train refiner"

    def __init__(self, out: Path, config: TrainConfig, resume: bool, place: Distributed, console: Console,
                 start_from: Path | None = None):
        super().__init__(out, config, place, console)
        self.start(GenFlowNet, read_checkpoint, PRESETS[config.preset or NEW_PRESET], resume, start_from)
        if config.mask_band is not None:  # the band is part of what the network is trained to see
            self.net.config = replace(self.net.config, mask_band_px=config.mask_band)
        self.config = replace(config, preset=preset_of(self.net.config))  # train_config: the network trained
        if place.main:  # what the samples hold, once the run is known to start
            console.print(self.world().describe())
        self.validation = ValidationSet.make(config.val_size, self.net.config.crop_size, config.seed) if place.main else None

    def network_options(self, kept: GenFlowConfig, resumed: bool) -> dict[str, tuple]:
        return {"--preset": (self.config.preset, preset_of(kept))}

    def world(self) -> World:
        """The samples' world: `--without`'s, masked as the network is trained to see a detection."""
        return replace(World.without(self.config.without), mask_band_px=self.net.config.mask_band_px)

    def batches(self):
        c = self.config
        data = DataConfig(c.batch, c.objects, self.net.config.crop_size, c.seed, self.world())
        return sample_loader(data, c.workers, self.place.rank, self.step)

    def train_step(self, batch: dict) -> dict[str, float]:
        c, device = self.config, self.place.device
        b = {k: v.to(device) for k, v in batch.items()}
        outputs = self.model(images_to_tensor(b["rgb"]), images_to_tensor(b["render_rgb"]), b["render_depth"], b["K"], b["pose_init"])
        if not all(torch.isfinite(u.certainty).all() and torch.isfinite(u.flow).all() for u in outputs.updates):
            # a sample the network cannot take (it crashed a run at step 890): no step, every rank
            # still joining the all-reduce, and the log shows NaN for it
            self.optimize(torch.tensor(float("nan"), device=device))
            nan = float("nan")
            return {"loss": nan, "flow": nan, "certainty": nan, "pose": nan, "lr": learning_rate(c, self.step)}
        loss = refiner_loss(outputs, b["pose_gt"], b["render_depth"], b["depth"], b["K"], b["points"],
                            beta=pose_weight(c, self.step), pose_scale=1.0 / b["diameter"])
        self.optimize(loss.total)
        return {"loss": float(loss.total.detach()), "flow": float(loss.flow[-1]), "certainty": float(loss.certainty[-1]),
                "pose": float(loss.pose[-1]), "lr": learning_rate(c, self.step)}

    def describe(self, losses: dict[str, float]) -> str:
        return f"flow {losses['flow']:.2f} px  cert {losses['certainty']:.3f}  pose {losses['pose']:.1f} mm"

    def validate(self) -> dict[str, float]:
        return validate(self.net, self.validation, self.config.val_iterations, self.place.device)

    def save_network(self, f: BinaryIO, **extra) -> None:
        save_checkpoint(f, self.net, **extra)
