"""The Python API gives the poses `genflow estimate` and `genflow refine` write, for the same options."""

from __future__ import annotations

from dataclasses import replace

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import genflow_cli as genflow
from genflow_cli.cli import app
from genflow_cli.errors import InputError
from genflow_cli.io.images import read_depth
from genflow_cli.io.results import read_results

EX = Path(__file__).resolve().parents[1] / "examples" / "lmo"
FAST = {"hypotheses": 2, "iterations": 1, "coarse_search": 0}  # the same code paths, seconds instead of a minute


def _two_detections(tmp_path: Path) -> Path:
    """The example's first two detections (two objects are enough to compare; eight take a minute)."""
    path = tmp_path / "two.json"
    path.write_text(json.dumps(json.loads((EX / "detections.json").read_text())[:2]))
    return path


def _rows_by_obj(path: Path) -> dict[int, np.ndarray]:
    return {r.obj_id: r.pose for r in read_results(path)}


def test_api_estimate_matches_the_cli(tmp_path):
    out, detections = tmp_path / "cli.csv", _two_detections(tmp_path)
    result = CliRunner().invoke(app, ["estimate", str(EX / "rgb"), "--meshes", str(EX / "models"), "--camera", str(EX / "camera.json"),
                                      "--detections", str(detections), "--depth", str(EX / "depth"), "--out", str(out),
                                      "--hypotheses", "2", "--iterations", "1", "--coarse-search", "0"])
    assert result.exit_code == 0, result.output
    est = genflow.Estimator(meshes=EX / "models", device="cpu", **FAST)
    cam = genflow.read_camera(EX / "camera.json")
    dets = genflow.load_detections(detections)
    rgb = genflow.read_image(EX / "rgb" / "000003.png")
    depth = read_depth(EX / "depth" / "000003.png", cam.depth_scale)
    poses = est.estimate(rgb, cam.K, dets, depth=depth)
    cli = _rows_by_obj(out)
    assert len(poses) == len(dets) == len(cli) == 2
    for p in poses:
        assert np.allclose(p.matrix, cli[p.obj_id], atol=1e-3), p.obj_id  # the CSV keeps 6 significant digits
        assert p.R.shape == (3, 3) and p.t.shape == (3,) and 0 <= p.score <= 1


def test_api_refine_matches_the_cli(tmp_path):
    out, init = tmp_path / "cli.csv", tmp_path / "init.csv"
    lines = (EX / "poses_init.csv").read_text().splitlines()
    init.write_text("\n".join(lines[:3]) + "\n")  # the header and two poses
    result = CliRunner().invoke(app, ["refine", str(EX / "rgb"), "--meshes", str(EX / "models"), "--camera", str(EX / "camera.json"),
                                      "--init", str(init), "--out", str(out), "--starts", "1", "--iterations", "2"])
    assert result.exit_code == 0, result.output
    est = genflow.Estimator(meshes=EX / "models", device="cpu", iterations=2, starts=1)
    cam = genflow.read_camera(EX / "camera.json")
    initial = [genflow.Pose(r.obj_id, r.R, r.t) for r in read_results(init)]
    refined = est.refine(genflow.read_image(EX / "rgb" / "000003.png"), cam.K, initial)
    cli = _rows_by_obj(out)
    assert {p.obj_id for p in refined} == set(cli) and len(refined) == 2
    moved = [np.linalg.norm(p.t - q.t) for p, q in zip(refined, initial)]
    assert max(moved) > 1.0  # it refined something
    for p in refined:
        assert np.allclose(p.matrix, cli[p.obj_id], atol=1e-3)


def test_api_refuses_bad_arrays():
    est = genflow.Estimator(meshes=EX / "models", device="cpu", **FAST)
    K = genflow.read_camera(EX / "camera.json").K
    with pytest.raises(InputError, match="uint8"):
        est.estimate(np.zeros((48, 64), np.uint8), K, [])
    with pytest.raises(InputError, match="fx, fy > 0"):
        est.estimate(np.zeros((48, 64, 3), np.uint8), np.zeros((3, 3)), [])
    with pytest.raises(InputError, match="same size"):
        est.estimate(np.zeros((48, 64, 3), np.uint8), K, [], depth=np.zeros((10, 10)))


def test_a_whole_configuration_is_the_same_as_its_options():
    """`config=` takes what the CLI leaves out; the keyword options are shorthand for the same config."""
    config = genflow.PipelineConfig.from_options(device="cpu", **FAST)
    assert genflow.Estimator(meshes=EX / "models", config=config).config == genflow.Estimator(
        meshes=EX / "models", device="cpu", **FAST).config
    with pytest.raises(InputError, match="--hypotheses must be at least 1"):
        genflow.Estimator(meshes=EX / "models", hypotheses=0)
    with pytest.raises(TypeError):
        genflow.Estimator(meshes=EX / "models", hypothesis=3)  # a misspelt option is not ignored
    with pytest.raises(TypeError):
        genflow.Estimator(meshes=EX / "models", config=config, hypotheses=3)  # nor one beside a config
    with pytest.raises(InputError, match="unknown backend 'GenFlow'"):
        genflow.PipelineConfig(backend="GenFlow")  # a config made directly is checked as the CLI's options are
    with pytest.raises(InputError, match="screen_updates must be at least 2"):
        genflow.PipelineConfig(selection=replace(genflow.PipelineConfig().selection, screen_updates=1))
