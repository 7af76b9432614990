"""Wall time spent in each stage of the pipeline, summed over a run.

The stages are the leaves of the pipeline, so that they do not overlap and their sum is the work the
pipeline itself does: `coarse.render`, `coarse.score`, `refine.render`, `refine.flow` (the network,
or the weights-free backend), `refine.pnp`, `refine.depth` and `refine.score`. What a run spends
beyond their sum is reading, cropping and writing. A run's progress bar shows the stage it is in
(`on_enter`), and its end a table of them (`summary`); `benchmarks/profile_pipeline.py` prints them
per image.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Callable

from rich.table import Table


class StageClock:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.on_enter: Callable[[str], None] | None = None  # told each stage's name as it starts

    @contextmanager
    def __call__(self, name: str):
        if self.on_enter is not None:
            self.on_enter(name)
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start
            self.calls[name] += 1

    def since(self, before: dict[str, float]) -> dict[str, float]:
        """Seconds per stage spent since `before` (a copy of `seconds` taken then); the clock is the
        process's, so a run measures its own share this way instead of resetting it."""
        spent = {name: s - before.get(name, 0.0) for name, s in self.seconds.items()}
        return {name: s for name, s in spent.items() if s > 0}

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()


stage = StageClock()  # the process's clock: `with stage("refine.pnp"): ...`


def summary(spent: dict[str, float], wall: float) -> Table:
    """A run's time in one short table: per stage its seconds and share of the run's wall time,
    slowest first, then `other` (reading, cropping, writing: the wall time less the stages)."""
    table = Table(title="time by stage", title_justify="left")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    table.add_column("share", justify="right")
    rows = sorted(spent.items(), key=lambda kv: -kv[1]) + [("other", max(wall - sum(spent.values()), 0.0))]
    for name, seconds in rows:
        table.add_row(name, f"{seconds:.1f}", f"{seconds / wall:.0%}" if wall > 0 else "-")
    table.add_section()
    table.add_row("total", f"{wall:.1f}", "100%")
    return table
