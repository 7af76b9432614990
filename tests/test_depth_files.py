"""Depth image files: which file is an image's depth (one rule for `estimate`, `refine` and
`track`), and depth that is not in mm refused as it is read, before it spoils every pose."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from cli_helpers import EXAMPLE, genflow_here, small_world
from genflow_cli.errors import InputError
from genflow_cli.io.images import depth_image_for, read_depth
from genflow_cli.io.results import read_results


def test_an_images_depth_is_its_name_then_png_tif_tiff_never_a_file_beside_it(tmp_path):
    image = tmp_path / "rgb" / "000003.jpg"
    depth = tmp_path / "depth"
    depth.mkdir()
    for name in ("000003.json", "000003.txt", "000003.exr.txt", "000003.tiff"):
        (depth / name).write_text("")
    assert depth_image_for(depth, image) == depth / "000003.tiff"
    (depth / "000003.tif").write_text("")
    assert depth_image_for(depth, image) == depth / "000003.tif"
    (depth / "000003.png").write_text("")
    assert depth_image_for(depth, image) == depth / "000003.png"
    (depth / "000003.jpg").write_text("")
    assert depth_image_for(depth, image) == depth / "000003.jpg"
    with pytest.raises(InputError) as error:
        depth_image_for(depth, image.with_name("000004.jpg"))
    assert str(error.value) == f"{depth}: no depth image for 000004.jpg (expected 000004.png, .tif or .tiff)"


def metres_tiff(path, scale=1.0):
    """The example's depth (at most 1804 mm) as a float TIFF in metres, times `scale`."""
    depth = cv2.imread(str(EXAMPLE / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000 * scale
    assert cv2.imwrite(str(path), depth)
    return path


def test_read_depth_refuses_depth_in_metres_and_takes_it_with_its_depth_scale(tmp_path):
    path = metres_tiff(tmp_path / "000003.tif")
    with pytest.raises(InputError) as error:
        read_depth(path, 1.0)
    assert str(error.value).startswith(f"{path}: depth's largest value is 1.804 mm: depth must be in mm, not metres")
    assert "set depth_scale in the camera file" in str(error.value)
    assert read_depth(path, 1000.0).max() == pytest.approx(1804, abs=0.01)


def test_read_depth_refuses_a_float_file_with_negative_readings(tmp_path):
    """As the Python API refuses such an array: fitted as mm, it would spoil every pose."""
    path = metres_tiff(tmp_path / "000003.tif", scale=-1000.0)
    with pytest.raises(InputError) as error:
        read_depth(path, 1.0)
    assert str(error.value) == f"{path}: depth holds negative values (down to -1804); depth is in mm, 0 or NaN = no reading"


def test_a_depth_image_without_a_reading_is_not_taken_for_metres(tmp_path):
    """All 0 (the sensor saw nothing) is no reading, in any unit: the image runs on its RGB."""
    path = tmp_path / "000003.png"
    assert cv2.imwrite(str(path), np.zeros((4, 4), np.uint16))
    assert not read_depth(path).any()


class Stub:
    """Stands in for the pose estimator: a pose per detection, and the depth each image was given."""

    def __init__(self):
        self.depths = []

    def estimate(self, image, K, detections, meshes, depth=None):
        from genflow_cli.stages import DetectionPose

        self.depths.append(depth)
        pose = np.eye(4)
        pose[2, 3] = 1000.0
        return [DetectionPose(d, pose, 0.5, pose) for d in detections]


def test_an_image_whose_depth_is_in_metres_is_reported_and_skipped(tmp_path, monkeypatch):
    """Of two images, the one whose depth file is in metres is skipped in one line; the other is
    written, and the run exits 1."""
    stub = Stub()
    monkeypatch.setattr("genflow_cli.cli.build_pose_estimator", lambda *args, **kwargs: stub)
    w = small_world(tmp_path / "world")
    images, depth = tmp_path / "two", tmp_path / "two_depth"
    images.mkdir()
    depth.mkdir()
    for im_id in (3, 4):
        shutil.copy(w["image"], images / f"{im_id:06d}.png")
    shutil.copy(w["depth"] / "000003.png", depth)
    metres = metres_tiff(depth / "000004.tif")
    detection = json.loads(w["detections"].read_text())[0]
    detections = tmp_path / "two.json"
    detections.write_text(json.dumps([dict(detection, image_id=i) for i in (3, 4)]))
    out = tmp_path / "poses.csv"
    result = genflow_here("estimate", images, "--meshes", w["models"], "--camera", w["camera"], "--detections", detections,
                          "--out", out, "--depth", depth, "--workers", "1")
    assert result.returncode == 1, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert line.startswith(f"scene 2 image 4 (000004.png) skipped: {metres}: depth's largest value is 1.804 mm"), line
    assert [r.im_id for r in read_results(out)] == [3] and len(stub.depths) == 1
