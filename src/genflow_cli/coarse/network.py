"""The coarse model (paper 3.1 and 3.4, after MegaPose): does this rendered hypothesis lie where the
refiner would bring it to the truth?

    observed crop ┐
                  ├─ 6 channels, 224 x 224 ─► EfficientNet-Lite0 (ImageNet) ─► 1280, pooled ─► LayerNorm, FC ─► logit
    render        ┘

One logit per (observed crop, render) pair; a detection's 2M hypotheses are one batch of pairs that
share the observed crop. The paper uses an ImageNet ConvNeXt; here it is the project's Lite0
(`features/encoder.py`), whose weights ship as a PyPI package, with its BatchNorm folded into the
convolutions as the refiner's encoders have it (ImageNet's statistics kept: batches of hypotheses
of one object would make poor ones).

`blocks` and `input_size` trade accuracy for CPU time: fewer Lite0 blocks (the head's 1x1 then
starts untrained) or a smaller input. The paper's model is the default, all 16 blocks at 224.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import torch
from torch import nn

from ..io import checkpoints
from ..features.encoder import (
    HEAD_CHANNELS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    STAGES,
    EfficientNetLite0,
    conv_bn,
    fold_batchnorm,
    load_imagenet_weights,
)

CHECKPOINT_FORMAT = 1
ALL_BLOCKS = sum(s[-1] for s in STAGES)


@dataclass(frozen=True)
class CoarseNetConfig:
    blocks: int = ALL_BLOCKS  # Lite0 MBConv blocks kept, 1 .. 16
    input_size: int = 224  # side of the crop and the renders
    hidden: int = 256  # width of the fully connected head


def _channels_after(blocks: int) -> int:
    done = 0
    for *_, channels, repeats in STAGES:
        done += repeats
        if done >= blocks:
            return channels
    raise ValueError(blocks)


def stacked_stem(stem: nn.Sequential) -> nn.Sequential:
    """Lite0's 3-channel stem as one for observed and rendered RGB stacked (6 channels).

    Both halves get ImageNet's filters, halved: for a render that matches the observed crop the
    stem computes exactly what it does on the crop alone, so every later layer starts where
    ImageNet left it, on the images a good hypothesis gives; how the two differ is then learned.
    (Zero-initialising the render half would blind the network to the render at first, and a fresh
    random stem would throw away what the first layer knows.)"""
    conv = stem[0]
    wide = nn.Conv2d(2 * conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, bias=False)
    with torch.no_grad():
        wide.weight.copy_(torch.cat([conv.weight, conv.weight], 1) / 2)
    return nn.Sequential(wide, *stem[1:])


class CoarseNet(nn.Module):
    def __init__(self, config: CoarseNetConfig = CoarseNetConfig(), imagenet: bool = False):
        """`imagenet`: start the backbone from the ImageNet weights (for training; a checkpoint has its own)."""
        super().__init__()
        if not 1 <= config.blocks <= ALL_BLOCKS:
            raise ValueError(f"blocks must be 1 .. {ALL_BLOCKS}, got {config.blocks}")
        self.config = c = config
        source = EfficientNetLite0()
        if imagenet:
            load_imagenet_weights(source)
        self.stem = stacked_stem(source.stem)
        self.blocks = source.blocks[: c.blocks]
        self.head = source.head if c.blocks == ALL_BLOCKS else conv_bn(_channels_after(c.blocks), HEAD_CHANNELS)
        fold_batchnorm(self)
        # pooled ReLU6 features share a large positive part; normalised, the head trains at the backbone's pace
        self.fc = nn.Sequential(nn.LayerNorm(HEAD_CHANNELS), nn.Linear(HEAD_CHANNELS, c.hidden), nn.ReLU(inplace=True),
                                nn.Linear(c.hidden, 1))
        mean, std = torch.tensor(IMAGENET_MEAN * 2).view(1, 6, 1, 1), torch.tensor(IMAGENET_STD * 2).view(1, 6, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.to(memory_format=torch.channels_last)  # oneDNN's convolutions run faster in it

    def features(self, observed: torch.Tensor, rendered: torch.Tensor) -> torch.Tensor:
        """(B, 1280) pooled backbone features of pairs of images (B, 3, S, S) in [0, 1]."""
        x = ((torch.cat([observed, rendered], 1) - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        return self.head(self.blocks(self.stem(x))).mean((2, 3))

    def forward(self, observed: torch.Tensor, rendered: torch.Tensor) -> torch.Tensor:
        """(B,) logits: > 0 where the refiner would bring the render's pose close to the truth."""
        return self.fc(self.features(observed, rendered))[:, 0]


def save_checkpoint(path: str | Path | BinaryIO, net: CoarseNet, **extra) -> None:
    """To a path or an open file (a trainer writes its checkpoints whole, through a temporary)."""
    checkpoints.save_checkpoint(path, CHECKPOINT_FORMAT, net.config, net, **extra)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, its format checked; InputError naming the file for anything else."""
    return checkpoints.read_checkpoint(path, CoarseNetConfig, CHECKPOINT_FORMAT, "coarse model")


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> CoarseNet:
    """The network a checkpoint holds, on `device`, in eval mode."""
    return checkpoints.load_network(path, CoarseNet, CoarseNetConfig, CHECKPOINT_FORMAT, "coarse model", device)
