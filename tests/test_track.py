"""`genflow track` and `genflow synth --sequence`: the prediction, the lost/recovered bookkeeping, a
short synthetic sequence tracked end to end through the CLI."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from genflow_cli.cli import app
from genflow_cli.errors import InputError
from genflow_cli.eval import evaluate
from genflow_cli.geometry.se3 import rotation_error_deg
from genflow_cli.io.bop import BopDataset
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from genflow_cli.track import Frame, Track, Tracker, TrackConfig, folder_frames, predicted


def pose(rotvec, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = t
    return out


def test_constant_velocity_prediction_continues_the_motion():
    motion = pose([0.02, -0.01, 0.03], [5.0, -2.0, 10.0])
    p0 = pose([0.3, 0.2, 0.1], [20.0, 10.0, 600.0])
    p1, p2 = motion @ p0, motion @ motion @ p0
    assert np.allclose(predicted(Track(1, p1, previous=p0), velocity=True), p2)
    assert np.allclose(predicted(Track(1, p1, previous=p0), velocity=False), p1)
    assert np.allclose(predicted(Track(1, p1, previous=p0, lost=2), velocity=True), p1)  # lost: no velocity
    assert np.allclose(predicted(Track(1, p1), velocity=True), p1)  # new: no velocity


@dataclass
class _Result:
    poses: np.ndarray
    certainty: np.ndarray


class _ScriptedRefiner:
    """Moves every pose 1 mm along x and reports the certainties it is given, frame by frame (the
    tracker's bookkeeping under test, not a refiner's accuracy)."""

    def __init__(self, certainties):
        self.certainties = iter(certainties)

    def refine(self, image, K, models, poses, depth=None, iterations=None):
        moved = np.array(poses, copy=True)
        moved[:, 0, 3] += 1.0
        return _Result(moved, np.asarray(next(self.certainties), float))


class _Meshes:
    def get(self, obj_id):
        return obj_id


@dataclass
class _Found:
    pose: np.ndarray
    score: float


class _Estimator:
    def __init__(self):
        self.calls = []

    def estimate(self, image, K, detections, meshes, depth=None):
        self.calls.append([d.obj_id for d in detections])
        return [_Found(pose([0, 0, 0], [0, 0, 999.0]), 0.7)]


@dataclass
class _Det:
    obj_id: int
    score: float = 1.0


def _frame(i):
    return Frame(i, i, f"{i:06d}.png", np.zeros((4, 4, 3), np.uint8), np.eye(3))


def test_lost_objects_are_held_then_found_again_from_a_detection():
    refiner = _ScriptedRefiner([[0.9, 0.9], [0.9, 0.1], [0.9, 0.2], [0.9, 0.1]])
    estimator = _Estimator()
    tracker = Tracker(refiner, _Meshes(), TrackConfig(velocity=False, lost_certainty=0.35), estimator)
    tracker.start([(1, pose([0, 0, 0], [0, 0, 500.0])), (2, pose([0, 0, 0], [100, 0, 500.0]))])
    first = tracker.step(_frame(0))
    assert [t.lost for t in first] == [False, False] and first[1].pose[0, 3] == 101.0
    second = tracker.step(_frame(1))
    assert second[1].lost and second[1].pose[0, 3] == 101.0  # held at its last confident pose
    assert tracker.tracks[1].lost == 1 and not second[0].lost
    third = tracker.step(_frame(2))
    assert third[1].lost and tracker.tracks[1].lost == 2 and estimator.calls == []  # no detection: held
    fourth = tracker.step(_frame(3), detections=[_Det(2)])
    assert fourth[1].recovered and not fourth[1].lost and fourth[1].pose[2, 3] == 999.0 and fourth[1].score == 0.7
    assert estimator.calls == [[2]] and tracker.tracks[1].lost == 0 and tracker.tracks[1].previous is None


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "seq"
    result = CliRunner().invoke(app, ["synth", str(out), "--procedural", "3", "--scenes", "1", "--images-per-scene", "12",
                                      "--objects-per-scene", "2", "--distractors", "1", "--width", "320", "--height", "240",
                                      "--seed", "5", "--sequence"])
    assert result.exit_code == 0, result.output
    return out


def test_sequence_frames_move_smoothly(sequence):
    dataset = BopDataset(sequence)
    cameras = [dataset.image_camera(0, i) for i in dataset.im_ids(0)]
    assert all(np.allclose(c.K, cameras[0].K) for c in cameras)  # one camera
    steps = [rotation_error_deg(a.R_w2c, b.R_w2c) for a, b in zip(cameras, cameras[1:])]
    assert 4.0 < min(steps) and max(steps) < 15.0  # an arc of 60-140 degrees over 11 steps
    assert max(steps) < 1.3 * min(steps)  # evenly: a path, not random views


def test_track_cli_follows_a_sequence(sequence, tmp_path):
    dataset = BopDataset(sequence)
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(0, 0, g.obj_id, 1.0, g.R, g.t, -1) for g in dataset.gt(0, 0)])
    out, video = tmp_path / "tracked.csv", tmp_path / "tracked.mp4"
    result = CliRunner().invoke(app, ["track", "--dataset", str(sequence), "--no-depth", "--init", str(init), "--out", str(out),
                                      "--video", str(video)])
    assert result.exit_code == 0, result.output
    rows = read_results(out)
    assert sorted({r.im_id for r in rows}) == list(range(12)) and len(rows) == 24
    assert video.stat().st_size > 1000
    report = evaluate(rows, dataset, vsd=False)
    assert (report.ar_mssd + report.ar_mspd) / 2 > 0.6  # from the true first pose, 12 frames 4-13 degrees apart


def test_track_refuses_an_init_for_other_frames(sequence, tmp_path):
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(0, 7, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), -1),
                         PoseEstimate(0, 8, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), -1)])
    result = CliRunner().invoke(app, ["track", "--dataset", str(sequence), "--init", str(init), "--out", str(tmp_path / "o.csv")])
    assert isinstance(result.exception, InputError) and "no pose for the first frame" in str(result.exception)
    assert not (tmp_path / "o.csv").exists()


def test_track_output_never_overwrites_an_input(sequence, tmp_path):
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(0, 0, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), -1)])
    before = init.read_bytes()
    result = CliRunner().invoke(app, ["track", "--dataset", str(sequence), "--init", str(init), "--out", str(init)])
    assert isinstance(result.exception, InputError) and init.read_bytes() == before


def test_track_starts_from_detections_without_init(sequence, tmp_path):
    """No --init: the first frame's detections go through the estimate pipeline."""
    from genflow_cli.io.detections import Detection, write_detections

    dataset = BopDataset(sequence)
    infos = dataset.scene_gt_info(0)[0]
    detections = tmp_path / "dets.json"
    write_detections(detections, [Detection(0, 0, g.obj_id, tuple(float(v) for v in info.bbox_visib))
                                  for g, info in zip(dataset.gt(0, 0), infos)])
    out = tmp_path / "tracked.csv"
    result = CliRunner().invoke(app, ["track", "--dataset", str(sequence), "--no-depth", "--detections", str(detections),
                                      "--out", str(out), "--hypotheses", "1", "--coarse-search", "0"])
    assert result.exit_code == 0, result.output
    rows = read_results(out)
    assert len(rows) == 24 and {r.obj_id for r in rows} == {g.obj_id for g in dataset.gt(0, 0)}


def test_track_reads_a_video_and_keeps_the_frame_names(sequence, tmp_path):
    """Frames from an .mp4 (OpenCV decodes it); their im_ids are their indices, and OUT.images.json
    says which frame each is."""
    import cv2

    dataset = BopDataset(sequence)
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 240))
    for im_id in dataset.im_ids(0)[:5]:
        writer.write(cv2.imread(str(dataset.image_path(0, im_id))))
    writer.release()
    camera = tmp_path / "camera.json"
    K = dataset.image_camera(0, 0).K
    camera.write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": 320, "height": 240}))
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(0, 0, g.obj_id, 1.0, g.R, g.t, -1) for g in dataset.gt(0, 0)])
    out = tmp_path / "tracked.csv"
    result = CliRunner().invoke(app, ["track", str(video), "--meshes", str(sequence / "models"), "--camera", str(camera),
                                      "--init", str(init), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert sorted({r.im_id for r in read_results(out)}) == [0, 1, 2, 3, 4]
    names = json.loads((tmp_path / "tracked.images.json").read_text())
    assert [n["file_name"] for n in names] == [f"clip.mp4#{k}" for k in range(5)]


def test_track_refuses_pictures_into_its_frames_and_an_empty_start(sequence, tmp_path):
    frames = sequence / "test" / "000000" / "rgb"
    camera = tmp_path / "camera.json"
    K = BopDataset(sequence).image_camera(0, 0).K
    camera.write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": 320, "height": 240}))
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(0, 0, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), -1)])
    before = sorted(p.stat().st_mtime_ns for p in frames.iterdir())
    result = CliRunner().invoke(app, ["track", str(frames), "--meshes", str(sequence / "models"), "--camera", str(camera),
                                      "--init", str(init), "--out", str(tmp_path / "o.csv"), "--viz", str(frames)])
    assert isinstance(result.exception, InputError) and "a folder of this run's inputs" in str(result.exception)
    assert sorted(p.stat().st_mtime_ns for p in frames.iterdir()) == before
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps([{"scene_id": 0, "image_id": 5, "category_id": 1, "score": 1.0, "bbox": [1, 1, 9, 9]}]))
    result = CliRunner().invoke(app, ["track", str(frames), "--meshes", str(sequence / "models"), "--camera", str(camera),
                                      "--detections", str(empty), "--out", str(tmp_path / "o.csv")])
    assert isinstance(result.exception, InputError) and "no object to track in the first frame" in str(result.exception)
    assert not (tmp_path / "o.csv").exists()


@pytest.fixture
def world(tmp_path):
    """The example's first object as a user's folders (cli_helpers.small_world), its frames 3 to 5
    copies of the example's image."""
    from cli_helpers import small_world

    w = small_world(tmp_path / "world")
    for folder in ("rgb", "depth"):
        for name in ("000004.png", "000005.png"):
            (w[folder] / name).write_bytes((w[folder] / "000003.png").read_bytes())
    return w


@pytest.fixture
def no_work(monkeypatch):
    """Bad input must stop `track` before any work: building the networks fails the test."""
    from genflow_cli import cli

    def work(*args, **kwargs):
        raise AssertionError("track began work before checking its input")

    monkeypatch.setattr(cli, "make_refiner", work)
    monkeypatch.setattr(cli, "build_pose_estimator", work)


def track_args(w, out, frames=None, depth=None, init=None):
    return ["track", frames or w["rgb"], "--meshes", w["models"], "--camera", w["camera"], "--init", init or w["init"],
            "--out", out, *(["--depth", depth] if depth else []), "--backend", "classical", "--iterations", "1"]


def small_frames(w, tmp):
    """An image folder whose middle frame is 320x240."""
    import cv2

    frames = tmp / "frames"
    frames.mkdir()
    for name in ("000003.png", "000004.png", "000005.png"):
        (frames / name).write_bytes(w["image"].read_bytes())
    cv2.imwrite(str(frames / "000004.png"), cv2.resize(cv2.imread(str(w["image"])), (320, 240)))
    return {"frames": frames}, ("000004.png", "image is 320x240 but the camera (camera.json) is 640x480")


def small_video(w, tmp):
    """A video of 320x240 frames."""
    import cv2

    video = tmp / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 240))
    for _ in range(3):
        writer.write(cv2.resize(cv2.imread(str(w["image"])), (320, 240)))
    writer.release()
    return {"frames": video}, ("clip.mp4", "image is 320x240 but the camera (camera.json) is 640x480")


def small_depth(w, tmp):
    """A depth folder whose middle depth image is 320x240."""
    import cv2

    depth = w["depth"] / "000004.png"
    cv2.imwrite(str(depth), cv2.resize(cv2.imread(str(depth), cv2.IMREAD_ANYDEPTH), (320, 240)))
    return {"depth": w["depth"]}, ("000004.png", "depth image is 320x240 but its RGB image is 640x480")


def test_track_checks_a_videos_stream_against_the_camera_before_any_work(world, tmp_path, no_work):
    from cli_helpers import assert_one_line_error, genflow_here

    given, words = small_video(world, tmp_path)
    out = tmp_path / "o.csv"
    assert_one_line_error(genflow_here(*track_args(world, out, **given)), *words)
    assert not out.exists()


def cut_short(w, tmp):
    """Frame 4's file cut short: found before work, as `estimate` finds it."""
    data = (w["rgb"] / "000004.png").read_bytes()
    (w["rgb"] / "000004.png").write_bytes(data[:2000])
    return {}, ("000004.png", "damaged")


@pytest.mark.parametrize("case", [small_frames, small_depth, cut_short])
def test_a_frame_that_fails_the_checks_before_work_is_skipped_as_estimate_skips_it(world, tmp_path, case):
    """Each image and depth image is checked against the camera before any work (the camera is
    640x480); one that fails costs its frame alone: one line, the tracks go on, exit 1."""
    from cli_helpers import genflow_here

    given, (name, words) = case(world, tmp_path)
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out, **given))
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert line.startswith("frame 000004.png skipped: ") and name in line and words in line, line
    assert result.returncode == 1 and [r.im_id for r in read_results(out)] == [3, 5]


def test_a_folder_none_of_whose_frames_fits_the_camera_is_refused_before_any_work(world, tmp_path, no_work):
    import cv2

    from cli_helpers import genflow_here

    for frame in world["rgb"].iterdir():
        cv2.imwrite(str(frame), cv2.resize(cv2.imread(str(frame)), (320, 240)))
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.splitlines()[-1] == f"genflow: error: {world['rgb']}: none of the 3 frames can be run (the lines above say why)"
    assert sum("is 320x240 but the camera" in line for line in result.stderr.splitlines()) == 3
    assert not out.exists()


@pytest.mark.parametrize("z", [-1112.8, 0.0])
def test_track_refuses_an_init_pose_not_in_front_of_the_camera(world, tmp_path, no_work, z):
    """As `refine` and `render` do: an object at or behind the camera projects to nothing."""
    from cli_helpers import assert_one_line_error, genflow_here

    row = world["init"].read_text().splitlines()[1].split(",")
    t = row[5].split()
    row[5] = " ".join([*t[:2], str(z)])
    init = tmp_path / "init.csv"
    init.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + ",".join(row) + "\n")
    out = tmp_path / "o.csv"
    assert_one_line_error(genflow_here(*track_args(world, out, init=init)),
                          "init.csv", "line 2", f"t's z is {z:g} mm", "in front of the camera (z > 0)")
    assert not out.exists()


def test_track_writes_the_scene_its_init_names(world, tmp_path):
    """Frames of a folder have no scene of their own: the rows are the --init rows' scene (scene 2 of
    LM-O here), so that they meet that scene's ground truth."""
    from cli_helpers import genflow_here

    assert {r.scene_id for r in read_results(world["init"])} == {2}
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out))
    assert result.returncode == 0, result.stderr
    rows = read_results(out)
    assert [(r.scene_id, r.im_id) for r in rows] == [(2, 3), (2, 4), (2, 5)]


# ----------------------------------------------------------------------------------------------
# a frame that passes the checks made before work and still fails when it is read
# ----------------------------------------------------------------------------------------------


def garbled_frame(w, tmp):
    """Frame 4's compressed pixels garbled behind right checksums: the file looks whole."""
    from cli_helpers import damage_png_pixels

    damage_png_pixels(w["rgb"] / "000004.png")
    return {}, "000004.png", w["rgb"] / "000004.png", "cannot decode image"


def bmp_cut_short(w, tmp):
    """Frame 4 a BMP cut short: its header is whole, and a BMP has no end to look for before work."""
    import shutil

    import cv2

    frames = tmp / "frames"
    shutil.copytree(w["rgb"], frames)
    (frames / "000004.png").unlink()
    data = cv2.imencode(".bmp", cv2.imread(str(w["image"])))[1].tobytes()
    (frames / "000004.bmp").write_bytes(data[: len(data) // 2])
    return {"frames": frames}, "000004.bmp", frames / "000004.bmp", "cannot decode image"


def garbled_depth(w, tmp):
    from cli_helpers import damage_png_pixels

    damage_png_pixels(w["depth"] / "000004.png")
    return {"depth": w["depth"]}, "000004.png", w["depth"] / "000004.png", "cannot decode depth image"


def depth_in_metres(w, tmp):
    """Frame 4's depth a float TIFF in metres, which the camera's depth_scale 1 takes for mm."""
    import cv2

    depth = cv2.imread(str(w["depth"] / "000004.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    (w["depth"] / "000004.png").unlink()
    assert cv2.imwrite(str(w["depth"] / "000004.tif"), depth)
    return {"depth": w["depth"]}, "000004.png", w["depth"] / "000004.tif", "depth's largest value is 1.804 mm: depth must be in mm"


@pytest.mark.parametrize("case", [garbled_frame, bmp_cut_short, garbled_depth, depth_in_metres])
def test_a_frame_that_fails_when_read_is_reported_and_skipped_and_the_rest_tracked(world, tmp_path, case):
    """One line (the frame, the file, the problem), and the tracks go on from frame 3's poses to frame 5."""
    from cli_helpers import genflow_here

    given, frame, bad, words = case(world, tmp_path)
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out, **given))
    assert "Traceback" not in result.stderr and "genflow: error" not in result.stderr, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert line.startswith(f"frame {frame} skipped: {bad}: ") and words in line, line
    assert [r.im_id for r in read_results(out)] == [3, 5]
    assert f"wrote {out}: 2 frames" in result.stderr


def test_a_track_that_skipped_a_frame_exits_1(world, tmp_path):
    from cli_helpers import genflow_here

    garbled_frame(world, tmp_path)
    assert genflow_here(*track_args(world, tmp_path / "o.csv")).returncode == 1


def test_a_dataset_frame_that_fails_when_read_is_skipped_as_a_folders_is(world, tmp_path):
    from cli_helpers import damage_png_pixels, genflow_here

    bad = world["bop"] / "test" / "000002" / "rgb" / "000004.png"
    damage_png_pixels(bad)
    out = tmp_path / "o.csv"
    result = genflow_here("track", "--dataset", world["bop"], "--scene", "2", "--init", world["init"], "--out", out,
                          "--backend", "classical", "--iterations", "1")
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert line.startswith(f"frame 000004.png skipped: {bad}: cannot decode image"), line
    assert result.returncode == 1 and [r.im_id for r in read_results(out)] == [3, 5]


def test_a_first_frame_that_fails_when_read_leaves_the_next_to_start_the_tracks(world, tmp_path):
    """The init is frame 3's (the only image it names): the tracks start from it at frame 4."""
    from cli_helpers import damage_png_pixels, genflow_here

    damage_png_pixels(world["rgb"] / "000003.png")
    frames = folder_frames(world["rgb"], world["camera"])
    assert [(f.index, f.im_id) for f in frames] == [(0, 4), (1, 5)] and frames.skipped == 1
    out = tmp_path / "o.csv"
    genflow_here(*track_args(world, out))
    assert [r.im_id for r in read_results(out)] == [4, 5]


def test_when_no_frame_can_be_read_track_fails_with_a_line_for_each(world, tmp_path):
    from cli_helpers import damage_png_pixels, genflow_here

    for frame in world["rgb"].iterdir():
        damage_png_pixels(frame)
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert [n for n in (3, 4, 5) if any(line.startswith(f"frame {n:06d}.png skipped: ") for line in lines)] == [3, 4, 5]
    assert lines[-1] == f"genflow: error: {world['rgb']}: none of the 3 frames can be read (the lines above say why)"
    assert not out.exists()


def test_a_lone_frame_that_cannot_be_read_is_one_line(world, tmp_path):
    """Nothing to go on to: the frame's fault is the run's, in its own words."""
    import shutil

    from cli_helpers import assert_one_line_error, damage_png_pixels, genflow_here

    frames = tmp_path / "one"
    frames.mkdir()
    shutil.copy(world["image"], frames / "000003.png")
    damage_png_pixels(frames / "000003.png")
    out = tmp_path / "o.csv"
    assert_one_line_error(genflow_here(*track_args(world, out, frames=frames)), f"{frames / '000003.png'}: cannot decode image")
    assert not out.exists()


# ----------------------------------------------------------------------------------------------
# a frame's depth image: found as `estimate` finds it
# ----------------------------------------------------------------------------------------------


class _NotesFirst:
    """`os.scandir` listing a folder's files in reverse name order (000003.txt, 000003.png,
    000003.json): a folder's order is the file system's, and must not decide which file is read."""

    listed = os.scandir

    def __init__(self, path="."):
        with self.listed(path) as entries:
            self.entries = sorted(entries, key=lambda e: e.name, reverse=True)

    def __enter__(self):
        return iter(self.entries)

    def __exit__(self, *exc):
        return False

    def __iter__(self):
        return iter(self.entries)


def test_track_takes_the_depth_image_not_a_file_beside_it(world, monkeypatch):
    """A sensor's SDK writes notes beside each depth image (000003.json, 000003.txt): the depth
    image is 000003.png, as `estimate` takes it."""
    from genflow_cli.io.images import read_depth

    for n in (3, 4, 5):
        (world["depth"] / f"{n:06d}.json").write_text("{}")
        (world["depth"] / f"{n:06d}.txt").write_text("notes")
    monkeypatch.setattr(os, "scandir", _NotesFirst)
    frames = list(folder_frames(world["rgb"], world["camera"], world["depth"]))
    assert [f.im_id for f in frames] == [3, 4, 5]
    assert all(np.array_equal(f.depth, read_depth(world["depth"] / f"{f.im_id:06d}.png")) for f in frames)


def test_track_names_the_depth_image_it_expects(world, tmp_path):
    from cli_helpers import genflow_here

    (world["depth"] / "000004.png").unlink()
    (world["depth"] / "000004.txt").write_text("notes")
    out = tmp_path / "o.csv"
    result = genflow_here(*track_args(world, out, depth=world["depth"]))
    assert f"frame 000004.png skipped: {world['depth']}: no depth image for 000004.png (expected 000004.png, .tif or .tiff)" in result.stderr
    assert result.returncode == 1 and [r.im_id for r in read_results(out)] == [3, 5]


# ----------------------------------------------------------------------------------------------
# options that mean nothing for the frames given, and an --init that cannot start the tracks
# ----------------------------------------------------------------------------------------------


def test_track_refuses_depth_with_a_video_or_a_dataset(world, tmp_path, no_work):
    """A video has no depth frames and a dataset has its own: --depth (here a folder that does not
    even exist) was ignored."""
    import cv2

    from cli_helpers import assert_one_line_error, genflow_here

    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (640, 480))
    writer.write(cv2.imread(str(world["image"])))
    writer.release()
    out = tmp_path / "o.csv"
    assert_one_line_error(genflow_here(*track_args(world, out, frames=video, depth=tmp_path / "nowhere")),
                          "clip.mp4", "is a video, which has no depth frames to pair with --depth")
    assert_one_line_error(genflow_here("track", "--dataset", world["bop"], "--init", world["init"], "--out", out,
                                       "--depth", world["depth"]), "--depth is for FRAMES")
    assert_one_line_error(genflow_here(*track_args(world, out), "--scene", "2"), "--scene is for --dataset")
    assert not out.exists()


def _init_of(tmp, name, *rows) -> str:
    """An --init CSV of the header and these rows."""
    path = tmp / name
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + "".join(f"{r}\n" for r in rows))
    return path


def test_track_refuses_an_init_of_no_rows_or_another_scene(world, tmp_path, no_work):
    from cli_helpers import assert_one_line_error, genflow_here

    out, row = tmp_path / "o.csv", world["init"].read_text().splitlines()[1]
    empty = _init_of(tmp_path, "empty.csv")
    assert_one_line_error(genflow_here(*track_args(world, out, init=empty)), "empty.csv", "holds no rows")
    scene_3 = _init_of(tmp_path, "scene3.csv", "3" + row[row.index(","):])  # the dataset's scene is 2
    assert_one_line_error(genflow_here("track", "--dataset", world["bop"], "--scene", "2", "--init", scene_3, "--out", out),
                          "scene3.csv", "its rows are for scene 3, not the tracked scene 2 (--scene)")
    assert not out.exists()


def test_track_refuses_a_repeated_init_row_and_tracks_two_instances_of_an_object(world, tmp_path, no_work):
    """The same object at the same pose twice is one instance written twice; at two poses it is two."""
    from cli_helpers import assert_one_line_error, genflow_here
    from genflow_cli.track import read_init

    out, row = tmp_path / "o.csv", world["init"].read_text().splitlines()[1]
    twice = _init_of(tmp_path, "twice.csv", row, row)
    assert_one_line_error(genflow_here(*track_args(world, out, init=twice)),
                          "twice.csv", "line 3 repeats line 2 (obj_id 1 at the same pose)")
    assert not out.exists()
    fields = row.split(",")
    x, y, z = fields[5].split()
    fields[5] = f"{float(x) + 100:g} {y} {z}"
    assert [r.obj_id for r in read_init(_init_of(tmp_path, "two.csv", row, ",".join(fields)))] == [1, 1]


def test_an_init_for_another_image_is_taken_for_the_first_frame_with_a_warning(caplog):
    from genflow_cli.track import first_frame_poses

    rows = [PoseEstimate(0, 5, 1, 1.0, np.eye(3), np.array([0, 0, 500.0]), -1)]
    with caplog.at_level("WARNING", logger="genflow"):
        assert [obj_id for obj_id, _ in first_frame_poses("init.csv", rows, 0)] == [1]
    assert "its rows are for im_id 5, the first frame is im_id 0" in caplog.text


def test_a_video_that_cannot_be_opened_is_one_line_without_ffmpegs_own(world, tmp_path):
    """FFmpeg writes its own complaint to the process's stderr, below Python's: the command says it once."""
    import subprocess
    import sys

    from cli_helpers import assert_one_line_error

    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    result = subprocess.run([sys.executable, "-m", "genflow_cli", *map(str, track_args(world, tmp_path / "o.csv", frames=video))],
                            capture_output=True, text=True, env=env)
    assert_one_line_error(result, "clip.mp4")


def test_track_refuses_pictures_into_the_bop_scene_its_frames_are_from(world, tmp_path, no_work):
    """Frames given as a BOP scene's rgb/ with its scene_camera.json: the pictures, named as the
    frames, would overwrite the scene's depth images or masks."""
    from cli_helpers import assert_one_line_error, genflow_here

    scene = world["bop"] / "test" / "000002"
    before = (scene / "depth" / "000004.png").read_bytes()
    assert_one_line_error(genflow_here("track", scene / "rgb", "--meshes", world["models"], "--camera", scene / "scene_camera.json",
                                       "--init", world["init"], "--out", tmp_path / "o.csv", "--viz", scene / "depth"),
                          "depth", "is inside", "a BOP dataset or scene")
    assert (scene / "depth" / "000004.png").read_bytes() == before


def test_a_dataset_frame_whose_image_is_missing_is_skipped_as_a_damaged_one_is(world, tmp_path):
    from cli_helpers import genflow_here

    (world["bop"] / "test" / "000002" / "rgb" / "000004.png").unlink()
    out = tmp_path / "o.csv"
    result = genflow_here("track", "--dataset", world["bop"], "--scene", "2", "--init", world["init"], "--out", out,
                          "--backend", "classical", "--iterations", "1")
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert line.startswith("frame 000004 skipped: ") and "image 000004 not found" in line, line
    assert result.returncode == 1 and [r.im_id for r in read_results(out)] == [3, 5]


def test_a_dataset_whose_camera_file_is_broken_is_one_line_before_any_work(world, tmp_path, no_work):
    from cli_helpers import assert_one_line_error, genflow_here

    (world["bop"] / "camera.json").write_text('{"fx": 572.4,')
    assert_one_line_error(genflow_here("track", "--dataset", world["bop"], "--scene", "2", "--init", world["init"],
                                       "--out", tmp_path / "o.csv"), "camera.json", "malformed JSON")
