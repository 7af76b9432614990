"""`genflow train refiner`: train the GenFlow network on synthetic samples made on the fly.

One step: a batch from the sample stream (`data.py`), the network's N updates from the initial pose,
the loss of `losses.py`, AdamW, gradients clipped at 1 (RAFT's recipe). The pose term starts late
and ramps in: early flows are poor, the PnP poses from them are noise, and a pose loss from the
first step teaches the network to leave the pose alone (measured). It is divided by each object's
diameter so that large objects do not dominate. Learning rate: linear warm-up, constant, then a
linear decay to a tenth over the last fifth of the steps.

Files, for `--out genflow.pt`:
  genflow.pt          the network (config, weights, step, last validation): what `--backend genflow` loads
  genflow.train.pt    the same plus optimizer state, for `--resume`
  genflow.log.jsonl   one line per logged step and per validation
Both .pt files are replaced atomically, so an interrupted run loses at most the steps since the last
checkpoint. Under `torchrun` every process trains on its own samples and DDP averages the gradients
(gloo on CPU, NCCL on CUDA); rank 0 validates, logs and writes.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from ..errors import InputError
from ..refine.network import PRESETS, GenFlowConfig, GenFlowNet, images_to_tensor, read_checkpoint, save_checkpoint
from .data import DataConfig, ValidationSet, sample_loader
from .losses import refiner_loss
from .validation import validate

CLIP_NORM = 1.0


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
    preset: str = "small"
    objects: int = 256
    seed: int = 0
    workers: int = 1
    log_every: int = 10
    checkpoint_every: int = 100
    val_every: int = 500
    val_size: int = 32
    val_iterations: int = 2


def learning_rate(c: TrainConfig, step: int) -> float:
    warm = min(1.0, (step + 1) / max(1, c.warmup))
    decay_start = c.steps * (1 - c.decay_fraction)
    decay = 1.0 if step < decay_start else 1.0 - 0.9 * (step - decay_start) / max(1.0, c.steps - decay_start)
    return c.lr * warm * max(decay, 0.1)


def pose_weight(c: TrainConfig, step: int) -> float:
    return c.pose_weight * min(1.0, max(0.0, (step - c.pose_start) / max(1, c.pose_start)))


def companion(out: Path, suffix: str) -> Path:
    """genflow.pt -> genflow.train.pt / genflow.log.jsonl."""
    return out.with_name(out.stem + suffix)


def _atomic_save(path: Path, save) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save(tmp)
    os.replace(tmp, path)


class _Distributed:
    """This process's place under torchrun (or alone)."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device.startswith("cuda"):
            if not torch.cuda.is_available():
                raise InputError(None, "--device cuda: this torch sees no CUDA device")
            device = f"cuda:{local}" if device == "cuda" else device
            torch.cuda.set_device(device)
        self.device = torch.device(device)
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def train_refiner(out: Path, config: TrainConfig, resume: bool = False, device: str = "auto",
                  console: Console | None = None, start_from: Path | None = None) -> dict:
    """Train (or resume) and return the last validation scores. `start_from`: a network checkpoint
    (e.g. the shipped one) to start from instead of ImageNet, with a fresh optimizer and step 0."""
    console = console or Console(stderr=True)
    if config.preset not in PRESETS:
        raise InputError(None, f"unknown preset {config.preset!r}: use one of {', '.join(PRESETS)}")
    place = _Distributed(device)
    try:
        return _Run(out, config, resume, place, console, start_from).run()
    finally:
        place.close()


class _Run:
    def __init__(self, out: Path, config: TrainConfig, resume: bool, place: _Distributed, console: Console,
                 start_from: Path | None = None):
        self.out, self.config, self.place, self.console = Path(out), config, place, console
        self.state_path = companion(self.out, ".train.pt")
        self.log_path = companion(self.out, ".log.jsonl")
        net_config, state, start = PRESETS[config.preset], None, None
        if resume:
            state = read_checkpoint(self.state_path)
            net_config = GenFlowConfig(**state["config"])
        elif start_from is not None:
            start = read_checkpoint(start_from)
            net_config = GenFlowConfig(**start["config"])
        self.net = GenFlowNet(net_config, imagenet=state is None and start is None).to(place.device)
        if start is not None:
            self.net.load_state_dict(start["state_dict"])
        self.optimizer = torch.optim.AdamW(self.net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.step, self.scores = 0, {}
        if state is not None:
            self.net.load_state_dict(state["state_dict"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.step, self.scores = int(state["step"]), state.get("validation", {})
        self.model = self.net
        if place.world > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.net, device_ids=[place.device.index] if place.device.type == "cuda" else None)
        self.validation = ValidationSet.make(config.val_size, net_config.crop_size, config.seed) if place.main else None

    def run(self) -> dict:
        c, place = self.config, self.place
        if self.step >= c.steps:
            return self.scores
        data = DataConfig(c.batch, c.objects, self.net.config.crop_size, c.seed)
        batches = iter(sample_loader(data, c.workers, place.rank, self.step))
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.net.train()
        columns = (TextColumn("train refiner"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                   TimeRemainingColumn())
        with Progress(*columns, console=self.console, disable=not place.main) as progress:
            task = progress.add_task("train", total=c.steps, completed=self.step, info="")
            started, first = time.perf_counter(), self.step
            while self.step < c.steps:
                losses = self._train_step(next(batches))
                self.step += 1
                progress.update(task, completed=self.step)
                if not place.main:
                    continue
                if self.step % c.log_every == 0 or self.step == c.steps:
                    rate = (self.step - first) * c.batch * place.world / (time.perf_counter() - started)
                    losses["samples_per_s"] = rate
                    self._log({"step": self.step} | losses)
                    progress.update(task, info=f"flow {losses['flow']:.2f} px  cert {losses['certainty']:.3f}  "
                                               f"pose {losses['pose']:.1f} mm  {rate:.1f} samples/s")
                if self.step % c.val_every == 0 or self.step == c.steps:
                    self.scores = validate(self.net, self.validation, c.val_iterations, place.device)
                    self._log({"step": self.step, "validation": self.scores})
                    progress.console.print(f"step {self.step}: validation " + "  ".join(f"{k} {v:.3f}" for k, v in self.scores.items()))
                if self.step % c.checkpoint_every == 0 or self.step % c.val_every == 0 or self.step == c.steps:
                    self._save()
        return self.scores

    def _train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        c, device = self.config, self.place.device
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(c, self.step)
        b = {k: v.to(device) for k, v in batch.items()}
        outputs = self.model(images_to_tensor(b["rgb"]), images_to_tensor(b["render_rgb"]), b["render_depth"], b["K"], b["pose_init"])
        loss = refiner_loss(outputs, b["pose_gt"], b["render_depth"], b["depth"], b["K"], b["points"],
                            beta=pose_weight(c, self.step), pose_scale=1.0 / b["diameter"])
        self.optimizer.zero_grad(set_to_none=True)
        total = loss.total
        if not torch.isfinite(total):
            total = sum(p.sum() * 0.0 for p in self.net.parameters())  # every rank still joins the all-reduce
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), CLIP_NORM)
        self.optimizer.step()
        return {"loss": float(loss.total.detach()), "flow": float(loss.flow[-1]), "certainty": float(loss.certainty[-1]),
                "pose": float(loss.pose[-1]), "lr": learning_rate(c, self.step)}

    def _log(self, record: dict) -> None:
        with open(self.log_path, "a") as f:
            f.write(json.dumps(record, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else v) + "\n")

    def _save(self) -> None:
        meta = {"step": self.step, "validation": self.scores, "train_config": asdict(self.config)}
        _atomic_save(self.out, lambda p: save_checkpoint(p, self.net, **meta))
        _atomic_save(self.state_path, lambda p: save_checkpoint(p, self.net, optimizer=self.optimizer.state_dict(), **meta))
