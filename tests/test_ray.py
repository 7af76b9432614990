"""`bop-csv --ray` on a local Ray cluster of 2 CPUs: the serial run's rows and poses, a worker killed
under an image (the image retried on another, nothing lost or written twice), a resumed `--ray` run,
and the one-line error when Ray is not installed."""

from __future__ import annotations

import logging
import sys
from functools import partial

import pytest

from cli_helpers import assert_one_line_error, exact_poses, genflow, genflow_here, serial_bop_csv, synth_with_detections
import scale_out
from genflow_cli.io.results import read_results
from scale_out import CSV, FAST, FAST_CONFIG, bop_jobs, dying_work

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Four RGB-D images of two procedural objects, with detections from their visible masks."""
    return synth_with_detections(tmp_path_factory.mktemp("ray") / "synthset", 4)


@pytest.fixture(scope="module")
def serial(dataset, tmp_path_factory):
    """The serial run's rows, with one torch thread as each worker has."""
    return serial_bop_csv(dataset, tmp_path_factory.mktemp("serial"), *FAST)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, logging_level=logging.WARNING)
    yield
    ray.shutdown()


def test_ray_run_writes_the_serial_runs_rows_and_poses(dataset, serial, tmp_path):
    result = genflow("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, *FAST,
                     "--ray", "--ray-workers", "2")
    assert result.returncode == 0, result.stderr
    rows = read_results(tmp_path / CSV)
    assert len(rows) == len(serial) == 8
    assert exact_poses(rows) == exact_poses(serial)


def test_a_worker_that_dies_has_its_image_retried_on_another(dataset, serial, tmp_path, local_ray, caplog):
    from ray import cloudpickle

    from genflow_cli.cluster import on_ray
    from genflow_cli.pipeline import run_jobs

    cloudpickle.register_pickle_by_value(scale_out)  # the workers cannot import the tests' modules
    library, jobs = bop_jobs(dataset)
    marker = tmp_path / "died"
    results = on_ray(partial(dying_work, marker, False, (dataset / "models").resolve(), FAST_CONFIG), workers=2)
    with caplog.at_level(logging.WARNING, logger="genflow"):
        written = run_jobs(jobs, library, "estimate", results, tmp_path / CSV, resume=True)
    assert marker.exists()  # a worker did die
    assert "died" in caplog.text and "given to another" in caplog.text
    assert written == 4
    rows = read_results(tmp_path / CSV)
    assert len(rows) == 8  # every image once: none lost, none twice
    assert exact_poses(rows) == exact_poses(serial)


def test_a_ray_run_resumes_where_it_stopped(dataset, serial, tmp_path, local_ray):
    from genflow_cli.cluster import estimate_on_ray
    from genflow_cli.pipeline import run_jobs

    library, jobs = bop_jobs(dataset)
    source = estimate_on_ray(dataset / "models", "mm", FAST_CONFIG, workers=2)

    def stopped_after_one(todo):
        for done in source(todo):
            yield done
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_jobs(jobs, library, "estimate", stopped_after_one, tmp_path / CSV, resume=True)
    first = read_results(tmp_path / CSV)
    assert len({r.im_id for r in first}) == 1

    asked = []

    def counted(todo):
        asked.extend(j.im_id for j in todo)
        yield from source(todo)

    assert run_jobs(jobs, library, "estimate", counted, tmp_path / CSV, resume=True) == 4
    assert sorted(asked) == sorted({0, 1, 2, 3} - {first[0].im_id})  # the image done is not redone
    rows = read_results(tmp_path / CSV)
    assert len(rows) == 8 and exact_poses(rows) == exact_poses(serial)
    assert {r.time for r in rows if r.im_id == first[0].im_id} == {first[0].time}


def test_ray_not_installed_is_one_line_naming_the_extra(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as where it is not installed
    result = genflow_here("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, "--ray")
    assert_one_line_error(result, "--ray", "genflow-cli[ray]")
    assert not (tmp_path / CSV).exists()


def test_options_a_worker_cannot_start_with_are_one_line(dataset, tmp_path, local_ray):
    result = genflow_here("bop-csv", dataset, "--detections", dataset / "detections.json", "--out-dir", tmp_path, *FAST,
                          "--ray", "--checkpoint", tmp_path / "missing.pt")
    assert_one_line_error(result, "missing.pt", "no such GenFlow checkpoint")
