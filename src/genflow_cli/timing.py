"""Wall time spent in each stage of the pipeline, summed over a run.

The stages are the leaves of the pipeline, so that they do not overlap and their sum is the work the
pipeline itself does: `coarse.render`, `coarse.score`, `refine.render`, `refine.flow` (the network,
or the weights-free backend), `refine.pnp`, `refine.depth` and `refine.score`. What a run spends
beyond their sum is reading, cropping and writing. `benchmarks/profile_pipeline.py` prints them.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager


class StageClock:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start
            self.calls[name] += 1

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()


stage = StageClock()  # the process's clock: `with stage("refine.pnp"): ...`
