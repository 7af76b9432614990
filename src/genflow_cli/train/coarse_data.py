"""Training batches for the coarse model: an endless stream of synthetic detections with labelled
hypotheses (`synth/coarse_samples.py`), and a fixed validation set on held-out objects.

The stream is `data.py`'s (spawned workers, each with its own OpenGL context and random stream),
drawing coarse samples instead. A batch holds B detections of H hypotheses each: rgb (B, S, S, 3),
renders (B, H, S, S, 3), labels (B, H), poses, pose_gt, K, obj_index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..coarse.network import CoarseNetConfig
from ..synth.coarse_samples import HYPOTHESES, CoarseSampler, SyntheticDetection, stack_coarse
from ..synth.samples import SampleGenerator
from ..synth.world import World
from .data import VALIDATION_SEED_OFFSET, SampleStream, stream_loader, to_tensors

STREAM_COARSE_TRAIN, STREAM_COARSE_VALIDATION = 13, 14


@dataclass(frozen=True)
class CoarseDataConfig:
    batch: int = 8  # detections per step
    objects: int = 256
    crop_size: int = CoarseNetConfig.input_size
    hypotheses: int = HYPOTHESES  # per detection, half of them positive
    seed: int = 0
    world: World = World()


class CoarseStream(SampleStream):
    stream = STREAM_COARSE_TRAIN

    def drawer(self):
        c = self.config
        sampler = CoarseSampler(SampleGenerator(n_procedural=c.objects, seed=c.seed, world=c.world), c.crop_size, c.hypotheses)
        return lambda rng: to_tensors(sampler.batch(c.batch, rng))


def coarse_loader(config: CoarseDataConfig, workers: int, rank: int = 0, start_step: int = 0):
    return stream_loader(CoarseStream(config, rank, start_step), workers)


@dataclass
class CoarseValidationSet:
    """Fixed detections on held-out procedural objects (whole images, for `CoarseEstimator`), and
    labelled hypotheses of the same detections in batches (for the BCE and accuracy)."""

    sampler: CoarseSampler
    detections: list[SyntheticDetection]
    batches: list[dict[str, torch.Tensor]]

    @classmethod
    def make(cls, size: int, crop_size: int, seed: int, hypotheses: int = HYPOTHESES, batch: int = 8,
             objects: int = 16) -> "CoarseValidationSet":
        sampler = CoarseSampler(SampleGenerator(n_procedural=objects, seed=seed + VALIDATION_SEED_OFFSET), crop_size, hypotheses)
        rng = np.random.default_rng([seed, STREAM_COARSE_VALIDATION])
        detections = [sampler.detection(rng) for _ in range(size)]
        samples = [sampler.sample(rng, d) for d in detections]
        batches = [to_tensors(stack_coarse(samples[i : i + batch])) for i in range(0, size, batch)]
        return cls(sampler, detections, batches)
