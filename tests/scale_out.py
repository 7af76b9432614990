"""What the tests of `bop-csv --workers` (test_workers.py) and `--ray` (test_ray.py) share: the quick
pipeline settings, the dataset's CSV name, its jobs, and an estimate work that kills its process."""

from __future__ import annotations

import os
from pathlib import Path

from genflow_cli.config import PipelineConfig
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.pipeline import prepare_bop_jobs
from genflow_cli.workers import build_estimate_work

FAST = ["--hypotheses", "1", "--iterations", "1", "--coarse-search", "0"]
FAST_CONFIG = PipelineConfig.from_options(hypotheses=1, iterations=1, coarse_search=0, device="cpu")  # the same, for the API
CSV = "genflow_synthset-test.csv"


def bop_jobs(dataset: Path):
    """(mesh library, bop-csv's jobs) for a `synth_with_detections` dataset."""
    library = MeshLibrary(dataset / "models")
    return library, prepare_bop_jobs(BopDataset(dataset), dataset / "detections.json", library)


def dying_work(marker: Path, always: bool, models: Path, config: PipelineConfig):
    """The estimate work, except that a process that gets image 1 dies under it (a hard exit, as a
    crash or the OOM killer ends a process): the first one only, or, with `always`, every one."""
    work = build_estimate_work(models, "mm", config)

    def work_or_die(job, image, depth):
        if job.im_id == 1 and (always or not marker.exists()):
            marker.touch()
            os._exit(1)
        return work(job, image, depth)

    return work_or_die
