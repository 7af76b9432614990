"""What --help, -v and -q look like to a user: flags without value hints, -v and -q after the
subcommand, a quiet run silent, a run's time by stage at its end, a --format that contradicts the
--out file's name refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli_helpers import assert_one_line_error, genflow_here, small_world
from genflow_cli.cli import app, group_flags_first
from genflow_cli.io.results import read_results

EX = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def test_verbose_after_the_subcommand_moves_in_front():
    assert group_flags_first(["render", "x.png", "-v"]) == ["-v", "render", "x.png"]
    assert group_flags_first(["render", "--verbose", "x.png"]) == ["--verbose", "render", "x.png"]
    assert group_flags_first(["-v", "render"]) == ["-v", "render"]
    assert group_flags_first(["render", "x.png"]) == ["render", "x.png"]


def test_render_takes_verbose_after_its_arguments(tmp_path):
    out = tmp_path / "o.png"
    done = subprocess.run([sys.executable, "-m", "genflow_cli", "render", str(EX / "rgb" / "000003.png"), "--meshes", str(EX / "models"),
                           "--camera", str(EX / "camera.json"), "--poses", str(EX / "poses_gt.csv"), "--out", str(out), "-v"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > 1000 and "STREAM" not in done.stderr  # no image library chatter


def test_boolean_options_show_as_flags():
    text = CliRunner().invoke(app, ["refine", "--help"], env={"COLUMNS": "200"}).output
    line = next(l for l in text.splitlines() if "--no-depth" in l)
    assert "<bool>" not in line and "ignore the dataset's depth" in line


def test_quiet_goes_in_front_too_and_not_with_verbose():
    assert group_flags_first(["refine", "x.png", "-q", "--out", "r.csv"]) == ["-q", "refine", "x.png", "--out", "r.csv"]
    assert group_flags_first(["refine", "-q", "-v", "-q"]) == ["-q", "-v", "refine"]
    assert_one_line_error(genflow_here("render", "x.png", "-q", "-v"), "-v or -q")


def refine_args(w, out):
    return ("refine", w["rgb"], "--meshes", w["models"], "--camera", w["camera"], "--init", w["init"], "--depth", w["depth"],
            "--out", out, "--backend", "classical", "--iterations", "1", "--starts", "1")


def test_quiet_run_prints_nothing(tmp_path):
    w = small_world(tmp_path / "world")
    done = subprocess.run([sys.executable, "-m", "genflow_cli", *map(str, refine_args(w, tmp_path / "r.csv")), "-q"],
                          capture_output=True, text=True)
    assert done.returncode == 0 and (done.stdout, done.stderr) == ("", "")
    assert len(read_results(tmp_path / "r.csv")) == 1


def test_a_run_ends_with_its_time_by_stage_and_verbose_adds_each_image(tmp_path):
    w = small_world(tmp_path / "world")
    done = genflow_here(*refine_args(w, tmp_path / "r.csv"), "-v")
    assert done.returncode == 0, done.stderr
    table = done.stderr[done.stderr.index("time by stage"):]
    for row in ("refine.render", "refine.flow", "refine.pnp", "refine.depth", "refine.score", "other", "total", "100%"):
        assert row in table, table
    assert "scene 2 image 3 (000003.png): 1 objects, 1 poses" in done.stderr  # -v: the image's line


@pytest.mark.parametrize("name, fmt, named", [("x.json", "csv", "JSON"), ("x.csv", "json", "CSV"), ("X.JSON", "csv", "JSON")])
def test_a_format_that_contradicts_the_out_name_is_refused_before_any_work(tmp_path, name, fmt, named):
    """`--format csv --out x.json` wrote CSV text into the .json file (and JSON into a .csv). The
    inputs here do not exist: the line comes before any of them is read."""
    out, nowhere = tmp_path / name, tmp_path / "nowhere"
    runs = (("estimate", nowhere, "--meshes", nowhere, "--camera", nowhere, "--detections", nowhere),
            ("refine", nowhere, "--meshes", nowhere, "--camera", nowhere, "--init", nowhere))
    for run in runs:
        assert_one_line_error(genflow_here(*run, "--out", out, "--format", fmt),
                              f"--out {out} is named for {named} but --format {fmt} was given")
    assert not out.exists()


def test_an_out_named_neither_csv_nor_json_takes_either_format(tmp_path):
    w = small_world(tmp_path / "world")
    done = genflow_here(*refine_args(w, tmp_path / "r.txt"), "--format", "json")
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "r.txt").read_text())[0]["obj_id"] == 1


def test_bop_csv_help_names_the_ray_extra():
    """Rich took `[ray]` in the help for markup and showed `pip install 'genflow-cli'`."""
    text = CliRunner().invoke(app, ["bop-csv", "--help"], env={"COLUMNS": "250"}).output
    assert "pip install 'genflow-cli[ray]'" in text


@pytest.mark.parametrize("options, words", [
    (("--ray", "--ray-workers", "0"), "--ray-workers must be at least 1, got 0"),
    (("--ray", "--ray-gpus", "-0.5"), "--ray-gpus must be a number, 0 or more, got -0.5"),
    (("--ray", "--ray-cpus", "inf"), "--ray-cpus must be a number more than 0, got inf"),
    (("--ray-cpus", "2"), "--ray-cpus needs --ray"),
    (("--ray-workers", "2"), "--ray-workers needs --ray"),
    (("--ray-gpus", "1"), "--ray-gpus needs --ray"),
])
def test_ray_options_are_checked_before_any_work_and_not_ignored_without_ray(tmp_path, monkeypatch, options, words):
    """A bad --ray option was found once Ray ran and the results file (a header, an empty journal)
    had been made; without --ray the options were ignored."""
    from genflow_cli import pipeline

    def work(*args, **kwargs):
        raise AssertionError("bop-csv began work before checking its options")

    monkeypatch.setattr(pipeline, "run_jobs", work)
    bop, out = small_world(tmp_path / "world")["bop"], tmp_path / "out"
    assert_one_line_error(genflow_here("bop-csv", bop, "--detections", bop / "detections.json", "--out-dir", out, *options), words)
    assert not out.exists()
