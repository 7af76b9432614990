"""`bop-csv --workers N` (and `estimate`'s over a folder): the images on N local processes of one
thread each. The serial run's rows and poses; a process killed under an image (the image retried,
nothing lost or written twice); an image that always kills its process (reported and skipped, the
others written); Ctrl-C (the run stops at once, the images done kept, a rerun finishes them); the
defaults; and one-line errors for options no worker can start with."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest

from cli_helpers import assert_one_line_error, exact_poses, genflow, genflow_here, serial_bop_csv, synth_with_detections
from genflow_cli import workers
from genflow_cli.config import PipelineConfig
from genflow_cli.io.results import read_results
from genflow_cli.pipeline import run_jobs
from genflow_cli.workers import build_estimate_work, in_processes
from scale_out import CSV, FAST, FAST_CONFIG, bop_jobs, dying_work


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Four RGB-D images of two procedural objects, with detections from their visible masks."""
    return synth_with_detections(tmp_path_factory.mktemp("workers") / "synthset", 4)


@pytest.fixture(scope="module")
def serial(dataset, tmp_path_factory):
    """The serial run's rows, with one torch thread as each worker has."""
    return serial_bop_csv(dataset, tmp_path_factory.mktemp("serial"), *FAST)


def test_workers_write_the_serial_runs_rows_and_poses(dataset, serial, tmp_path):
    result = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, *FAST, "--workers", "2")
    assert result.returncode == 0, result.stderr
    rows = read_results(tmp_path / CSV)
    assert len(rows) == len(serial) == 8
    assert exact_poses(rows) == exact_poses(serial)


def test_estimate_on_a_folder_takes_the_images_on_workers_and_draws_their_pictures(dataset, tmp_path):
    """`estimate --workers 2` over an image folder: the rows and poses of `--workers 1` with one
    thread, and each image's picture, drawn in the worker that estimated it, in the run's index."""
    folder = ("estimate", dataset / "test" / "000000" / "rgb", "--meshes", dataset / "models",
              "--camera", dataset / "test" / "000000" / "scene_camera.json", "--detections", dataset / "detections.json", *FAST)
    one = subprocess.run([sys.executable, "-m", "genflow_cli", *map(str, folder), "--out", tmp_path / "one.csv", "--workers", "1"],
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert one.returncode == 0, one.stderr
    result = genflow(*folder, "--out", tmp_path / "two.csv", "--workers", "2", "--viz", tmp_path / "viz")
    assert result.returncode == 0, result.stderr
    rows = read_results(tmp_path / "two.csv")
    assert len(rows) == 8 and sorted({r.im_id for r in rows}) == [0, 1, 2, 3]
    assert exact_poses(rows) == exact_poses(read_results(tmp_path / "one.csv"))
    assert len(list((tmp_path / "viz").glob("*.png"))) == 4
    assert (tmp_path / "viz" / "index.html").read_text().count("<img") == 4


def test_a_process_that_dies_has_its_image_tried_again(dataset, serial, tmp_path, caplog):
    library, jobs = bop_jobs(dataset)
    marker = tmp_path / "died"
    results = in_processes(partial(dying_work, marker, False, dataset / "models", FAST_CONFIG), workers=2)
    with caplog.at_level(logging.WARNING, logger="genflow"):
        written = run_jobs(jobs, library, "estimate", results, tmp_path / CSV, resume=True)
    assert marker.exists()  # a process did die
    assert "worker process died" in caplog.text and "image 1 " in caplog.text and "tried again" in caplog.text
    assert written == 4
    rows = read_results(tmp_path / CSV)
    assert len(rows) == 8  # every image once: none lost, none twice
    assert exact_poses(rows) == exact_poses(serial)


def test_an_image_that_always_kills_its_process_is_skipped_and_the_others_written(dataset, serial, tmp_path, caplog):
    library, jobs = bop_jobs(dataset)
    results = in_processes(partial(dying_work, tmp_path / "died", True, dataset / "models", FAST_CONFIG), workers=2)
    with caplog.at_level(logging.WARNING, logger="genflow"):
        written = run_jobs(jobs, library, "estimate", results, tmp_path / CSV, resume=True)
    assert written == 3
    assert f"died {workers.MAX_ATTEMPTS} times" in caplog.text
    rows = read_results(tmp_path / CSV)
    assert {r.im_id for r in rows} == {0, 2, 3}
    assert exact_poses(rows) == {k: v for k, v in exact_poses(serial).items() if k[1] != 1}


def _slow_on_image_2(models: Path, mesh_units: str, config: PipelineConfig, viz: Path | None = None):
    """bop-csv's work, except that image 2 takes two minutes."""
    work = build_estimate_work(models, mesh_units, config, viz)

    def work_or_wait(job, image, depth):
        if job.im_id == 2:
            time.sleep(120)
        return work(job, image, depth)

    return work_or_wait


def test_ctrl_c_stops_the_workers_at_once_and_keeps_the_images_done(dataset, serial, tmp_path):
    out = tmp_path / "out"
    argv = ["bop-csv", str(dataset), "--detections", str(dataset / "detections.json"), "--out-dir", str(out), *FAST, "--workers", "2"]
    code = f"""
import signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal's process has it, even if started in the background
sys.path.insert(0, {str(Path(__file__).parent)!r})
import test_workers as t
import genflow_cli.cli as cli, genflow_cli.workers as w
w.build_estimate_work = t._slow_on_image_2  # the workers unpickle it from this test module
sys.argv = ["genflow", *{argv!r}]
cli.main()
"""
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = out / (CSV + ".journal")
    deadline = time.monotonic() + 120
    while not (journal.is_file() and journal.read_text().count("\n") == 3):  # all but image 2
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=30)  # not the two minutes of image 2
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if line.startswith("genflow:")] == [
        f"genflow: interrupted: the 3 images done are in {out / CSV}; run the same command again to go on"]
    again = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", out, *FAST, "--workers", "2")
    assert again.returncode == 0, again.stderr
    rows = read_results(out / CSV)
    assert len(rows) == 8 and exact_poses(rows) == exact_poses(serial)


def test_options_a_worker_cannot_start_with_are_one_line(dataset, tmp_path):
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    for checkpoint, words in ((tmp_path / "missing.pt", "no such GenFlow checkpoint"), (broken, "not a GenFlow checkpoint")):
        result = genflow_here("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path / "out", *FAST,
                              "--workers", "2", "--checkpoint", checkpoint)
        assert_one_line_error(result, checkpoint.name, words)
        assert not (tmp_path / "out").exists()  # refused by the driver, not by its workers after the CSV was begun
    for options, words in ((["--workers", "0"], "--workers must be at least 1"), (["--workers", "2", "--ray"], "give --ray-workers")):
        result = genflow_here("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path / "bad", *options)
        assert_one_line_error(result, words)
    assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_default_workers_one_per_core_on_a_cpu_as_the_memory_allows_and_one_on_a_gpu(monkeypatch):
    assert workers.default_workers("cuda") == workers.default_workers("cuda:1") == 1
    monkeypatch.setattr(workers, "usable_cores", lambda: 8)
    pages = workers.MEMORY_PER_WORKER * 3 // os.sysconf("SC_PAGE_SIZE")  # memory for three workers
    real_sysconf = os.sysconf
    monkeypatch.setattr(os, "sysconf", lambda name: pages if name == "SC_PHYS_PAGES" else real_sysconf(name))
    assert workers.default_workers("cpu") == 3
    monkeypatch.setattr(workers, "usable_cores", lambda: 2)
    assert workers.default_workers("cpu") == 2



def test_ending_the_pool_waits_for_its_manager_thread():
    """The pool's processes are ended at once, and its manager thread has finished when `_stop`
    returns: one left running may close its wake-up pipe while the interpreter's exit writes to it,
    which Python 3.11 prints as "Exception ignored ... Bad file descriptor" (about one run in ten)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, wait

    executor = ProcessPoolExecutor(2, multiprocessing.get_context("spawn"))
    wait([executor.submit(abs, -i) for i in range(4)])
    manager, processes = executor._executor_manager_thread, list(executor._processes.values())
    began = time.perf_counter()
    workers._stop(executor)
    assert not manager.is_alive() and not any(p.is_alive() for p in processes)
    assert time.perf_counter() - began < 5  # not the processes' own exit
