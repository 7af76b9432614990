"""`--workers N`: a run's images on N processes of this machine, one thread each.

On a CPU the pipeline has long stretches that one thread runs (the scorer's numpy, the depth step's
ICP, PnP's many small tensor operations) while the machine's other cores idle; N one-thread
processes keep N cores busy (docs/benchmarks.md, section 8). As a Ray worker does (cluster.py), each
process builds its estimator once (`PoseWorker`) and takes one image at a time; the driver writes
each image's rows as they come back, through `pipeline.run_jobs`, so the CSV, its resume and the
per-image failure handling are the serial run's, and so are the poses (each image's random draws
are seeded from the image alone).

A process that dies (killed, out of memory, a crash in a driver library) takes the pool with it: a
new pool takes over. The images that were in flight are retried one at a time, so that the one
that kills its process is known; an image that kills it MAX_ATTEMPTS times is reported and skipped.
"""

from __future__ import annotations

import logging
import os
import signal
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from functools import partial
from pathlib import Path

from .config import PipelineConfig
from .errors import InputError

log = logging.getLogger("genflow")

MAX_ATTEMPTS = 3  # tries an image gets on processes that die under it before it is skipped
MEMORY_PER_WORKER = 2 << 30  # bytes a worker may need: its peak resident memory is about 1.3 GB on LM-O (docs section 8)
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS")  # torch, numpy's BLAS, Mesa llvmpipe


class PoseWorker:
    """One worker's state (a local process's or a Ray actor's): the work function that `build()`
    makes, built once, for every image it gets."""

    def __init__(self, build, threads: int):
        import torch

        torch.set_num_threads(threads)
        # Mesa's software renderer starts a thread per core for each GL context: N workers on one
        # machine would run N times as many render threads as it has cores
        os.environ.setdefault("LP_NUM_THREADS", str(threads))
        self.work, self.problem = None, None
        try:
            self.work = build()
        except InputError as exc:  # the run's options or inputs: the driver stops with this line
            self.problem = str(exc)

    def ready(self) -> str | None:
        """None, or why this worker cannot work (what the serial run would have said)."""
        return self.problem

    def process(self, job):
        """The image's rows, or the message of what went wrong with it (an exception of ours may
        not survive the trip back to the driver; its message does)."""
        from .pipeline import process_job

        if self.problem is not None:
            return self.problem
        try:
            return process_job(job, self.work)
        except Exception as exc:
            return str(exc)


def build_estimate_work(models: Path, mesh_units: str, config: PipelineConfig, viz: Path | None = None):
    """`estimate`'s and `bop-csv`'s work, made on the worker: the pipeline for `config` over the
    meshes in `models` (with `viz`, each image's picture drawn there too)."""
    from .build import build_pose_estimator
    from .io.meshes import MeshLibrary
    from .pipeline import estimate_work

    return estimate_work(build_pose_estimator(config), MeshLibrary(models, mesh_units), viz)


def usable_cores() -> int:
    """The cores this process may run on (its affinity, which a container or `taskset` narrows)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def default_workers(device: str) -> int:
    """`--workers`'s default: 1 where the networks run on a GPU (one process owns it); on a CPU one
    per usable core, no more than the machine's memory holds."""
    import torch

    if device != "cpu" and (device != "auto" or torch.cuda.is_available()):
        return 1
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        memory = MEMORY_PER_WORKER
    return max(1, min(usable_cores(), memory // MEMORY_PER_WORKER))


_worker: PoseWorker | None = None  # in a pool's process: its worker
_problem: str | None = None  # or why it could not be made


def _start(build, threads: int, level: int) -> None:
    """A pool process's start: its worker built once, or the reason it could not be."""
    global _worker, _problem
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the driver stops the pool
    log.setLevel(level)  # the driver's -q or -v
    try:
        _worker = PoseWorker(build, threads)
        _problem = _worker.ready()
    except Exception as exc:  # an initializer that raises would break the pool: the driver says why instead
        _problem = f"a worker process could not start: {exc}"


def _process(job):
    """(True, rows or error message) or, where the worker could not be made, (False, why)."""
    return (False, _problem) if _problem is not None else (True, _worker.process(job))


@contextmanager
def _thread_variables(threads: int):
    """The thread counts a pool's processes start with (read when a library loads, so set in the
    environment they inherit), the driver's own restored afterwards."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    os.environ.update({name: str(threads) for name in THREAD_VARIABLES})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def in_processes(build, workers: int, threads: int = 1):
    """A results source for `pipeline.run_jobs`: the jobs processed by `workers` local processes of
    `threads` threads, each running the work function that `build()` (picklable) makes."""
    if workers < 1:
        raise InputError(None, "--workers must be at least 1")

    def results(jobs):
        if not jobs:
            return
        if workers == 1:
            from .pipeline import in_process

            yield from in_process(build())(jobs)
            return
        # even one image goes to a process of `threads` threads: the thread count changes the
        # floating-point sums, and a resumed run must give the poses an uninterrupted one gives
        with _thread_variables(threads):
            yield from _Pool(build, min(workers, len(jobs)), threads).dispatch(jobs)

    return results


def estimate_here(config: PipelineConfig, models: Path, mesh_units: str, workers: int | None = None,
                  viz: Path | None = None):
    """The pipeline's results source on this machine: `workers` processes (None: `default_workers`)."""
    return in_processes(partial(build_estimate_work, Path(models), mesh_units, config, viz),
                        default_workers(config.device) if workers is None else workers)


class _Pool:
    """The processes of a run, restarted when one dies; at most one image in flight per process."""

    def __init__(self, build, count: int, threads: int):
        import multiprocessing

        self.count = count
        self.start = lambda: ProcessPoolExecutor(count, multiprocessing.get_context("spawn"), _start,
                                                 (build, threads, log.getEffectiveLevel()))

    def dispatch(self, jobs: list):
        """(job, rows or exception) for every job, as the processes finish them."""
        waiting, suspects, attempts = deque(jobs), deque(), {}
        executor, running = self.start(), {}
        try:
            while waiting or suspects or running:
                # after a crash the images that were in flight go one at a time, to find the one that kills
                queue, room = (suspects, 1) if suspects else (waiting, self.count)
                while queue and len(running) < room:
                    job = queue.popleft()
                    try:
                        running[executor.submit(_process, job)] = job
                    except BrokenProcessPool:  # a process died since the last wait
                        queue.appendleft(job)
                        if running:
                            break  # the wait below sees which image it held
                        executor.shutdown(wait=False, cancel_futures=True)  # it died idle: no image to blame
                        executor = self.start()
                alone = len(running) == 1
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                if any(_crashed(f) for f in done):
                    done, _ = wait(running)  # the others end with the pool, or ended before it broke
                crashed = []
                for future in done:
                    job = running.pop(future)
                    if _crashed(future):
                        crashed.append(job)
                        continue
                    made, rows = future.result()
                    if not made:
                        raise InputError(None, rows)
                    yield job, RuntimeError(rows) if isinstance(rows, str) else rows
                if not crashed:
                    continue
                executor.shutdown(wait=False, cancel_futures=True)
                executor = self.start()
                if not alone:
                    log.warning("a worker process died with %s in flight: each is tried again on its own",
                                ", ".join(f"scene {j.scene_id} image {j.im_id} ({j.path.name})" for j in crashed))
                    suspects.extend(crashed)
                    continue
                job = crashed[0]
                tries = attempts[id(job)] = attempts.get(id(job), 0) + 1
                if tries < MAX_ATTEMPTS:
                    log.warning("scene %d image %d (%s): its worker process died; it is tried again",
                                job.scene_id, job.im_id, job.path.name)
                    suspects.appendleft(job)
                else:
                    yield job, RuntimeError(f"its worker process died {tries} times under it")
        finally:  # the run's end, Ctrl-C or an early stop: the images in flight are not waited for
            _stop(executor)


def _stop(executor: ProcessPoolExecutor) -> None:
    """End the pool's processes now: they hold nothing that is not back with the driver, and their
    own exit (unloading torch) would keep the driver waiting most of a second. Then wait for the
    pool's manager thread (milliseconds, its processes gone): left running, it may close its wake-up
    pipe while the interpreter's exit writes to it, and Python 3.11 prints that as a traceback."""
    for process in (getattr(executor, "_processes", None) or {}).values():  # no public way before Python 3.14
        process.terminate()
    executor.shutdown(wait=True, cancel_futures=True)


def _crashed(future) -> bool:
    return isinstance(future.exception(), BrokenProcessPool)
