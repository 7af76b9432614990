"""The `genflow` command as a user runs it: help, version, render, and one-line errors for bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from cli_helpers import assert_one_line_error, genflow, genflow_here
from genflow_cli import __version__
from genflow_cli.io.results import read_results

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def estimate(tmp_path, images=EXAMPLE / "rgb", meshes=EXAMPLE / "models", camera=EXAMPLE / "camera.json",
             detections=EXAMPLE / "detections.json", *extra):
    return genflow("estimate", images, "--meshes", meshes, "--camera", camera, "--detections", detections,
                   "--out", tmp_path / "poses.csv", *extra)


def test_help_lists_commands_and_version():
    result = genflow("--help")
    assert result.returncode == 0
    for command in ("estimate", "refine", "bop-csv", "render"):
        assert command in result.stdout
    version = genflow("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"genflow {__version__}"


def test_estimate_writes_one_timed_pose_per_detection_and_overlays(tmp_path):
    result = genflow("estimate", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--detections", EXAMPLE / "detections.json", "--out", tmp_path / "poses.csv", "--viz", tmp_path / "viz",
                     "--hypotheses", "1", "--iterations", "1")
    assert result.returncode == 0, result.stderr
    rows = read_results(tmp_path / "poses.csv")
    assert sorted(r.obj_id for r in rows) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert len({r.time for r in rows}) == 1 and rows[0].time > 0
    assert all(0 <= r.score <= 1 for r in rows)
    assert (tmp_path / "viz" / "000002_000003.png").is_file()


def test_render_overlay_and_alone(tmp_path):
    overlay = tmp_path / "overlay.png"
    result = genflow("render", EXAMPLE / "rgb" / "000003.png", "--meshes", EXAMPLE / "models",
                     "--camera", EXAMPLE / "camera.json", "--poses", EXAMPLE / "poses_gt.csv", "--out", overlay)
    assert result.returncode == 0, result.stderr
    image = cv2.imread(str(EXAMPLE / "rgb" / "000003.png"))
    drawn = cv2.imread(str(overlay))
    changed = (np.abs(drawn.astype(int) - image).sum(-1) > 30)
    # the eight objects cover about 5% of the image; the overlay changes those pixels and no others
    assert 0.02 < changed.mean() < 0.10
    assert not changed[:40].any() and not changed[-60:].any()

    alone = tmp_path / "alone.png"
    pose = "1 0 0 0 1 0 0 0 1 0 0 500"
    result = genflow("render", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--obj-id", 5, "--pose", pose, "--out", alone)
    assert result.returncode == 0, result.stderr
    picture = cv2.imread(str(alone))
    ys, xs = np.nonzero(picture.sum(-1))
    assert picture.shape == (480, 640, 3)
    # centred on the principal point (325, 242)
    assert abs((xs.min() + xs.max()) / 2 - 325) < 60 and abs((ys.min() + ys.max()) / 2 - 242) < 60


def test_missing_file(tmp_path):
    assert_one_line_error(estimate(tmp_path, detections=tmp_path / "nothere.json"), "nothere.json", "not found")
    assert_one_line_error(estimate(tmp_path, images=tmp_path / "noimages"), "noimages", "not found")


def test_malformed_json_names_file_and_position(tmp_path):
    bad = tmp_path / "camera.json"
    bad.write_text('{\n  "fx": 572.4,\n  "fy": 573.5\n  "cx": 325.2\n}\n')
    assert_one_line_error(estimate(tmp_path, camera=bad), "camera.json", "malformed JSON", "line 4")


def test_obj_id_without_mesh(tmp_path):
    detections = tmp_path / "dets.json"
    detections.write_text(json.dumps([{"scene_id": 2, "image_id": 3, "category_id": 42, "score": 1.0, "bbox": [10, 10, 50, 50]}]))
    assert_one_line_error(estimate(tmp_path, detections=detections), "dets.json", "obj_id 42 has no mesh")


def test_image_size_differs_from_camera(tmp_path):
    images = tmp_path / "rgb"
    images.mkdir()
    small = cv2.resize(cv2.imread(str(EXAMPLE / "rgb" / "000003.png")), (320, 240))
    cv2.imwrite(str(images / "000003.png"), small)
    assert_one_line_error(estimate(tmp_path, images=images), "000003.png", "320x240", "640x480")


def test_mesh_that_does_not_load(tmp_path):
    meshes = tmp_path / "models"
    shutil.copytree(EXAMPLE / "models", meshes)
    (meshes / "obj_000005.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    assert_one_line_error(estimate(tmp_path, meshes=meshes), "obj_000005.ply", "mesh")


def test_empty_detection_list(tmp_path):
    detections = tmp_path / "dets.json"
    detections.write_text("[]")
    assert_one_line_error(estimate(tmp_path, detections=detections), "dets.json", "no detections")


def test_counts_out_of_range(tmp_path):
    examples = (EXAMPLE / "rgb", EXAMPLE / "models", EXAMPLE / "camera.json", EXAMPLE / "detections.json")
    assert_one_line_error(estimate(tmp_path, *examples, "--coarse-search", "-1"), "--coarse-search must be 0 or more")
    assert_one_line_error(estimate(tmp_path, *examples, "--hypotheses", "0"), "--hypotheses must be at least 1")
    assert_one_line_error(estimate(tmp_path, *examples, "--workers", "0"), "--workers must be at least 1")


def test_render_bad_pose_string(tmp_path):
    result = genflow("render", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--obj-id", 5, "--pose", "1 2 3", "--out", tmp_path / "x.png")
    assert_one_line_error(result, "--pose needs 12 numbers")
    result = genflow_here("render", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                          "--obj-id", 5, "--out", tmp_path / "x.png")
    assert_one_line_error(result, '--obj-id needs --pose "r11')
    result = genflow_here("render", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                          "--obj-id", 5, "--pose", "1 0 0 0 1 0 0 0 1 0.1 0.2 0.9", "--out", tmp_path / "x.png")
    assert_one_line_error(result, "--pose: every pose's z is under 10 mm", "look like metres")


def test_synth_into_a_file_says_it_is_a_file(tmp_path):
    (tmp_path / "afile").write_text("mine")
    assert_one_line_error(genflow_here("synth", tmp_path / "afile", "--procedural", 1, "--scenes", 1, "--images-per-scene", 1),
                          "afile", "is a file, not a folder")
    assert (tmp_path / "afile").read_text() == "mine"
