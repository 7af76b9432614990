"""The Python API gives the poses `genflow estimate` and `genflow refine` write, for the same options."""

from __future__ import annotations

from dataclasses import replace

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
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
    with pytest.raises(InputError, match="fx and fy must be positive"):
        est.estimate(np.zeros((48, 64, 3), np.uint8), np.zeros((3, 3)), [])
    with pytest.raises(InputError, match="same size"):
        est.estimate(np.zeros((480, 640, 3), np.uint8), K, [], depth=np.zeros((10, 10)))


@pytest.fixture(scope="module")
def cheap():
    """The cheapest estimator the API allows (one start, one iteration) and the example's image."""
    est = genflow.Estimator(meshes=EX / "models", device="cpu", hypotheses=1, iterations=1, coarse_search=0, starts=1)
    cam = genflow.read_camera(EX / "camera.json")
    init = [genflow.Pose(r.obj_id, r.R, r.t) for r in read_results(EX / "poses_init.csv")[:1]]
    return est, genflow.read_image(EX / "rgb" / "000003.png"), cam, init


@pytest.mark.parametrize("K, match", [
    ([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 2]], "row-major"),  # not a pinhole's K
    (np.array([[0.9, 0, 0.5], [0, 0.9, 0.5], [0, 0, 1]]), "not focal lengths in pixels"),  # normalized
    ([[572.4, 0, 3253], [0, 573.6, 242.0], [0, 0, 1]], "principal point"),
    ("K", "3x3 matrix of numbers"),
])
def test_a_K_the_cli_would_refuse_is_refused(cheap, K, match):
    est, rgb, _, init = cheap
    with pytest.raises(InputError, match=match):
        est.refine(rgb, K, init)


@pytest.mark.parametrize("scale, match", [(1e-3, "not metres"), (-1.0, "negative")])
def test_depth_in_metres_or_negative_is_refused(cheap, scale, match):
    est, rgb, cam, init = cheap
    depth = read_depth(EX / "depth" / "000003.png", cam.depth_scale) * scale
    with pytest.raises(InputError, match=match):
        est.refine(rgb, cam.K, init, depth=depth)


def test_nan_depth_is_no_reading_as_in_a_depth_file(cheap):
    est, rgb, cam, init = cheap
    depth = read_depth(EX / "depth" / "000003.png", cam.depth_scale)
    with_nan = np.where(depth == 0, np.nan, depth)
    assert np.isnan(with_nan).any()
    [a], [b] = est.refine(rgb, cam.K, init, depth=depth), est.refine(rgb, cam.K, init, depth=with_nan)
    assert np.isfinite(b.matrix).all() and np.allclose(a.matrix, b.matrix) and a.score == pytest.approx(b.score)


@pytest.mark.parametrize("masks, match", [
    ([], "1 poses"),
    ([np.ones((10, 10), bool)], "same size"),
    ([np.zeros((480, 640), np.uint8)], "empty"),
])
def test_masks_must_be_one_per_pose_of_the_image_size(cheap, masks, match):
    est, rgb, cam, init = cheap
    with pytest.raises(InputError, match=match):
        est.refine(rgb, cam.K, init, masks=masks)


@pytest.mark.parametrize("change, match", [
    (lambda p: genflow.Pose(p.obj_id, 2 * p.R, p.t), "not a rotation"),
    (lambda p: genflow.Pose(p.obj_id, p.R, -p.t), "in front of the camera"),
    (lambda p: genflow.Pose(p.obj_id, p.R, p.t * np.nan), "non-finite"),
    (lambda p: genflow.Pose(p.obj_id, p.R, p.t / 1000), "look like metres"),
])
def test_poses_to_refine_are_checked_as_init_rows_are(cheap, change, match):
    est, rgb, cam, init = cheap
    with pytest.raises(InputError, match=match):
        est.refine(rgb, cam.K, [change(init[0])])


@pytest.mark.parametrize("bbox, score, match", [
    ([300, 200, -50, -50], 1.0, "non-positive box size"),
    (np.array([np.nan, 200, 50, 50]), 1.0, "finite"),
    ((300, 200, 50, 50), 5.0, "above 1"),
])
def test_detections_made_in_code_are_checked_as_a_file_is(cheap, bbox, score, match):
    est, rgb, cam, _ = cheap
    with pytest.raises(InputError, match=match):
        est.estimate(rgb, cam.K, [genflow.api.Detection(None, None, 1, bbox, score)])


def test_meshes_in_memory_give_the_poses_of_their_folder(cheap):
    """A Python user's meshes in memory (a mapping of meshes and files, or one mesh: obj_id 1) are
    prepared as a folder's files are, in the units given, and give the same poses."""
    est, rgb, cam, _ = cheap
    ape = trimesh.load(EX / "models" / "obj_000001.ply", process=False)  # as genflow reads files
    dets = genflow.load_detections(EX / "detections.json")[:1]
    assert dets[0].obj_id == 1
    mapping = genflow.Estimator(meshes={1: ape, 5: str(EX / "models" / "obj_000005.ply")}, config=est.config)
    assert mapping.meshes.obj_ids == [1, 5]
    [a], [b] = est.estimate(rgb, cam.K, dets), mapping.estimate(rgb, cam.K, dets)
    assert np.allclose(a.matrix, b.matrix, atol=1e-6) and a.score == pytest.approx(b.score)
    one = genflow.Estimator(meshes=ape.copy().apply_scale(0.1), mesh_units="cm", config=est.config)
    assert one.meshes.obj_ids == [1]
    assert one.meshes.get(1).diameter == pytest.approx(est.meshes.get(1).diameter, rel=1e-6)


@pytest.mark.parametrize("meshes, match", [
    (42, r"^meshes must be a mesh folder or file, a mapping \{obj_id: trimesh.Trimesh or mesh file\}, .* not int$"),
    ([EX / "models"], "^meshes must be a mesh folder or file, .* not list$"),
    ({1: np.zeros((3, 3))}, r"meshes\[1\] must be a trimesh.Trimesh or a mesh file's path"),
])
def test_meshes_of_another_kind_are_refused_saying_what_is_taken(meshes, match):
    with pytest.raises(TypeError, match=match):
        genflow.Estimator(meshes=meshes, device="cpu", **FAST)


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


@pytest.mark.parametrize("fields, error, match", [
    (("1", np.eye(3), [0, 0, 500.0]), TypeError, "Pose's obj_id must be an integer, not '1'"),  # was "obj_id 1 has no mesh"
    ((1, np.eye(4), [0, 0, 500.0]), InputError, r"Pose's R must be a 3x3 rotation matrix, is of shape \(4, 4\)"),
    ((1, np.eye(3), [0, 500.0]), InputError, r"Pose's t must be 3 numbers \(mm\), is of shape \(2,\)"),
    ((1, "eye", [0, 0, 500.0]), TypeError, "Pose's R must be a 3x3 rotation matrix, not 'eye'"),
])
def test_a_pose_is_checked_when_made(fields, error, match):
    with pytest.raises(error, match=match):
        genflow.Pose(*fields)
    assert genflow.Pose(np.int64(1), np.eye(3), np.array([[0], [0], [500.0]])).t.shape == (3,)  # OpenCV's column


@pytest.mark.parametrize("call, match", [
    (lambda est, rgb, K, init: est.refine(rgb, K, [init[0].matrix]), r"^poses\[0\] must be a Pose \(.*\), not ndarray$"),
    (lambda est, rgb, K, init: est.refine(rgb, K, init[0]), r"^poses must be a list of Pose \(.*\), not Pose$"),
    (lambda est, rgb, K, init: est.estimate(rgb, K, None), r"^detections must be a list of Detection \(.*\), not NoneType$"),
    (lambda est, rgb, K, init: est.estimate(rgb, K, str(EX / "detections.json")), "genflow.load_detections.*not str$"),
    (lambda est, rgb, K, init: est.estimate(rgb, K, [{"obj_id": 1, "bbox": [1, 1, 9, 9]}]), r"^detections\[0\] must be a Detection"),
])
def test_arguments_of_another_kind_are_refused_saying_what_is_taken(cheap, call, match):
    """Arrays, dicts, a path or None where the list of poses or detections goes failed deep inside."""
    est, rgb, cam, init = cheap
    with pytest.raises(TypeError, match=match):
        call(est, rgb, cam.K, init)


def test_a_config_or_an_option_of_another_kind_is_refused_in_words():
    with pytest.raises(TypeError, match="^config must be a PipelineConfig, not str$"):
        genflow.Estimator(meshes=EX / "models", config="x")
    with pytest.raises(TypeError, match="^Estimator has no option 'bogus': its options are backend, checkpoint, "):
        genflow.Estimator(meshes=EX / "models", bogus=1)


def test_depth_with_no_reading_is_warned_of(cheap, caplog):
    """Depth entirely NaN was taken as no depth without a word."""
    est, rgb, cam, init = cheap
    with caplog.at_level("WARNING", logger="genflow"):
        est.refine(rgb, cam.K, init, depth=np.full(rgb.shape[:2], np.nan))
    assert "depth holds no reading" in caplog.text
