"""`bop-csv --ray`: a dataset's images as tasks on a Ray cluster, written as the serial run writes them.

Which cluster is Ray's own rule (`ray.init()`): the one `RAY_ADDRESS` names, else the one `ray start`
last started on this machine, else a local Ray started for the run and stopped after it. Every node
must see the dataset, the meshes and the output folder at the same paths (a shared filesystem), and
have genflow installed.

Each worker is an actor that builds its estimator once (meshes, networks, EGL context) and then
processes images; the driver hands an image to whichever worker is free, and writes each image's
rows as they come back through `pipeline.run_jobs`, so the CSV, its resume and the per-image failure
handling are the serial run's. An image's poses depend on the image alone (every random draw is
seeded afresh per image), so the rows are the serial run's too, in the order the images finish. A
worker that dies (killed, out of memory, a crash in a driver library) is replaced by a new one,
which Ray starts wherever there is room, and the image it held goes to the next free worker; an
image that kills its worker MAX_ATTEMPTS times is reported and skipped like any failed image.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import replace
from functools import partial
from pathlib import Path

from .config import DEFAULT_DEVICE, PipelineConfig
from .errors import InputError
from .workers import MAX_ATTEMPTS, PoseWorker, build_estimate_work

log = logging.getLogger("genflow")

RAY_EXTRA = "pip install 'genflow-cli[ray]'"
RAY_CPUS = 1.0  # CPUs (torch threads) per worker


def require_ray():
    """The ray module, or the one-line error that names the extra to install."""
    try:
        import ray
    except ImportError:
        raise InputError(None, f"--ray needs Ray, which is not installed: {RAY_EXTRA}") from None
    return ray


def check_ray_options(workers: int | None, cpus: float, gpus: float | None) -> None:
    """--ray-workers, --ray-cpus and --ray-gpus, checked before Ray starts or any output is made:
    a run refused once it has begun leaves a results file without rows behind."""
    if workers is not None and workers < 1:
        raise InputError(None, f"--ray-workers must be at least 1, got {workers}")
    if not (math.isfinite(cpus) and cpus > 0):
        raise InputError(None, f"--ray-cpus must be a number more than 0, got {cpus:g}")
    if gpus is not None and not (math.isfinite(gpus) and gpus >= 0):
        raise InputError(None, f"--ray-gpus must be a number, 0 or more, got {gpus:g}")


def estimate_on_ray(models: Path, mesh_units: str, config: PipelineConfig, workers: int | None = None, cpus: float = RAY_CPUS,
                    gpus: float | None = None):
    """The results source (for `pipeline.run_jobs`) of `bop-csv --ray` with this pipeline."""
    resolved = {name: Path(path).resolve() for name in ("checkpoint", "coarse_checkpoint")  # the workers' folder may differ
                if (path := getattr(config, name)) is not None}
    return on_ray(partial(build_estimate_work, Path(models).resolve(), mesh_units, replace(config, **resolved)), workers, cpus,
                  gpus, config.device)


def _worker_count(ray, workers: int | None, cpus: float, gpus: float, jobs: int) -> int:
    """`workers`, else as many as the cluster's CPUs (or GPUs, for GPU workers) hold; never more than the images."""
    if workers is None:
        resources = ray.cluster_resources()
        workers = int(resources.get("GPU", 0) // gpus) if gpus > 0 else int(resources.get("CPU", 1) // cpus)
    if workers < 1:
        raise InputError(None, f"the Ray cluster has room for no worker of {cpus:g} CPUs and {gpus:g} GPUs")
    return min(workers, jobs)


def _gpus_per_worker(ray, gpus: float | None, device: str) -> float:
    """The GPUs a worker asks for: `gpus`, else one where the cluster has GPUs and the device allows them."""
    if gpus is not None:
        return gpus
    return 1.0 if device != "cpu" and ray.cluster_resources().get("GPU", 0) >= 1 else 0.0


def on_ray(build, workers: int | None = None, cpus: float = RAY_CPUS, gpus: float | None = None, device: str = DEFAULT_DEVICE):
    """A results source for `pipeline.run_jobs`: the jobs processed by Ray actors, each of `cpus`
    CPUs (torch threads) and `gpus` GPUs, each running the work function that `build()` makes."""
    check_ray_options(workers, cpus, gpus)
    ray = require_ray()

    def results(jobs):
        if not jobs:
            return
        started = not ray.is_initialized()
        if started:
            ray.init(logging_level=logging.WARNING)
        pool = None
        try:
            per_gpu = _gpus_per_worker(ray, gpus, device)
            count = _worker_count(ray, workers, cpus, per_gpu, len(jobs))
            Worker = ray.remote(num_cpus=cpus, num_gpus=per_gpu, max_restarts=0)(PoseWorker)
            pool = _Pool(ray, lambda: Worker.remote(build, max(1, int(cpus))), count)
            log.info("%d Ray workers of %g CPUs and %g GPUs", count, cpus, per_gpu)
            yield from pool.dispatch(jobs)
        finally:
            if pool is not None:
                pool.close()
            if started:
                ray.shutdown()

    return results


class _Pool:
    """The workers of a run: started together (a worker that cannot start stops the run with its
    reason), each given one image at a time, and one that dies replaced by a new one."""

    def __init__(self, ray, start, count: int):
        self.ray, self.start = ray, start
        self.running: dict = {}  # task -> (worker, job)
        self.idle = [start() for _ in range(count)]
        try:
            problems = [p for p in ray.get([worker.ready.remote() for worker in self.idle]) if p is not None]
        except ray.exceptions.RayActorError as exc:
            problems = [f"a Ray worker could not start: {_cause(exc)}"]
        if problems:
            self.close()
            raise InputError(None, problems[0]) from None

    def dispatch(self, jobs: list):
        """(job, rows or exception) for every job, as the workers finish them; a job whose worker
        died goes to the next free worker, until MAX_ATTEMPTS."""
        ray, waiting, attempts = self.ray, deque(jobs), {}
        while waiting or self.running:
            while waiting and self.idle:
                worker, job = self.idle.pop(), waiting.popleft()
                self.running[worker.process.remote(job)] = (worker, job)
            (task,), _ = ray.wait(list(self.running), num_returns=1)
            worker, job = self.running.pop(task)
            try:
                rows = ray.get(task)
            except ray.exceptions.RayActorError as exc:
                ray.kill(worker, no_restart=True)
                self.idle.insert(0, self.start())  # last in line: the image goes to a worker that is up
                tries = attempts[id(job)] = attempts.get(id(job), 0) + 1
                if tries < MAX_ATTEMPTS:
                    log.warning("scene %d image %d (%s): its Ray worker died (%s); given to another",
                                job.scene_id, job.im_id, job.path.name, _cause(exc))
                    waiting.appendleft(job)
                else:
                    yield job, RuntimeError(f"its Ray worker died {tries} times under it ({_cause(exc)})")
                continue
            self.idle.append(worker)
            yield job, RuntimeError(rows) if isinstance(rows, str) else rows

    def close(self) -> None:
        for worker in [*self.idle, *(w for w, _ in self.running.values())]:
            self.ray.kill(worker, no_restart=True)


def _cause(exc: Exception) -> str:
    """The first line of what Ray says about a dead actor (its messages run to many lines)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
