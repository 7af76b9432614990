"""Training batches for the refiner: an endless stream of fresh synthetic samples, and a fixed
validation set on objects the stream never shows.

The stream runs in DataLoader worker processes started by spawn, not fork: each builds its own
OpenGL context and object pool (`SampleGenerator` makes everything on first use), and the parent's
context (the validation renders) never crosses a fork. Every (rank, worker, start step) draws from
its own random stream; the object pool comes from the training seed alone, so all of them train on
the same objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..synth.samples import SampleGenerator, stack_samples
from ..synth.world import World

STREAM_TRAIN, STREAM_VALIDATION = 11, 12
VALIDATION_SEED_OFFSET = 1_000_003  # validation objects: another procedural pool altogether


@dataclass(frozen=True)
class DataConfig:
    batch: int = 8
    objects: int = 256  # procedural training objects
    crop_size: int = 128
    seed: int = 0
    world: World = World()  # the validation sets keep World.procedural(), comparable across runs


def to_tensors(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


class SampleStream(IterableDataset):
    """Yields batches (dicts of tensors, as `stack_samples` names them) plus each item's model points
    and diameter, which the pose loss needs. A subclass draws other batches (`drawer`) from its own
    random `stream`."""

    stream = STREAM_TRAIN

    def __init__(self, config, rank: int = 0, start_step: int = 0):
        super().__init__()
        self.config, self.rank, self.start_step = config, rank, start_step

    def __iter__(self):
        info = get_worker_info()
        worker = 0 if info is None else info.id
        c = self.config
        draw = self.drawer()
        rng = np.random.default_rng([c.seed, self.stream, self.rank, worker, self.start_step])
        while True:
            yield draw(rng)

    def drawer(self):
        """rng -> one batch; made in the process that draws (a worker), with everything it needs."""
        c = self.config
        generator = SampleGenerator(n_procedural=c.objects, seed=c.seed, crop_size=c.crop_size, world=c.world)
        return lambda rng: with_models(generator, generator.batch(c.batch, rng))


def with_models(generator: SampleGenerator, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    objects = [generator.objects[i] for i in batch["obj_index"]]
    out = to_tensors(batch)
    out["points"] = torch.from_numpy(np.stack([o.points for o in objects]).astype(np.float64))
    out["diameter"] = torch.tensor([o.diameter for o in objects], dtype=torch.float64)
    return out


def stream_loader(stream: IterableDataset, workers: int) -> DataLoader:
    """Batches of a stream from `workers` spawned processes (0: drawn in this process, for tests)."""
    extra = {"multiprocessing_context": "spawn", "prefetch_factor": 4, "persistent_workers": True} if workers else {}
    return DataLoader(stream, batch_size=None, num_workers=workers, **extra)


def sample_loader(config: DataConfig, workers: int, rank: int = 0, start_step: int = 0) -> DataLoader:
    return stream_loader(SampleStream(config, rank, start_step), workers)


@dataclass
class ValidationSet:
    """A fixed list of samples on held-out procedural objects, and the generator that holds them
    (its objects are needed to render again at the refined poses)."""

    generator: SampleGenerator
    batches: list[dict[str, torch.Tensor]]

    @classmethod
    def make(cls, size: int, crop_size: int, seed: int, batch: int = 8, objects: int = 16) -> "ValidationSet":
        generator = SampleGenerator(n_procedural=objects, seed=seed + VALIDATION_SEED_OFFSET, crop_size=crop_size)
        rng = np.random.default_rng([seed, STREAM_VALIDATION])
        samples = [generator.sample(rng) for _ in range(size)]
        batches = [with_models(generator, stack_samples(samples[i : i + batch])) for i in range(0, size, batch)]
        return cls(generator, batches)
