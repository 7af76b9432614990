"""Faults during runs, tried the way machines break things (issue 22): a crash in the middle of an
image's rows, a full disk, a second run on the same folder, Ctrl-C, an image or a pose that goes wrong
late, one bad image among many, detections that are not fit to become poses, depth without readings.
Nothing written may be lost, nothing wrong may be written, and a rerun of `bop-csv` must end with
every image exactly once.

The networks are stood in for by `Stub` (the ground-truth pose for every detection, and faults on
cue), so that each case costs a second; one test runs the real pipeline, one a real SIGINT.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import EXAMPLE, assert_one_line_error, damage_png_pixels, genflow_here, small_world
from genflow_cli.io.results import RESULTS_HEADER, PoseEstimate, check_consistent_times, read_results

FAST = ("--backend", "classical", "--hypotheses", "1", "--coarse-search", "0", "--iterations", "1")
GT_ROW = (EXAMPLE / "poses_gt.csv").read_text().splitlines()[1]
GT_POSE = PoseEstimate(2, 3, 1, 1, np.reshape([float(v) for v in GT_ROW.split(",")[4].split()], (3, 3)),
                       [float(v) for v in GT_ROW.split(",")[5].split()]).pose
CSV = "genflow_bop-test.csv"


class Stub:
    """Stands in for the pose estimator (or the refiner): the ground truth for every detection;
    `faults[n]` is called on the n-th image (1-based) to raise or to change what is returned."""

    def __init__(self, **faults):
        self.faults = {int(k.lstrip("_")): f for k, f in faults.items()}
        self.images = 0
        self.boxes = []
        self.depths = []

    def estimate(self, image, K, detections, meshes, depth=None):
        from genflow_cli.stages import DetectionPose

        self.images += 1
        self.boxes += [tuple(d.bbox) for d in detections]
        self.depths.append(depth)
        pose = self.faults.get(self.images, lambda: GT_POSE)()
        poses = pose if isinstance(pose, list) else [pose] * len(detections)  # a list: one per detection
        return [DetectionPose(d, p, 0.5 * d.score, GT_POSE) for d, p in zip(detections, poses)]


def raise_(exc):
    def fault():
        raise exc
    return fault


@pytest.fixture
def world(tmp_path):
    return small_world(tmp_path / "world")


@pytest.fixture
def stub(monkeypatch):
    """A Stub the CLI uses instead of the networks; `stub.faults` may be set by the test."""
    made = Stub()
    for where in ("genflow_cli.cli", "genflow_cli.build"):  # estimate's, and bop-csv's (built in the run: --workers 1)
        monkeypatch.setattr(f"{where}.build_pose_estimator", lambda *args, **kwargs: made)
    return made


def bop_csv(w, out_dir, *extra, detections=None):
    return genflow_here("bop-csv", w["bop"], "--detections", detections or w["bop"] / "detections.json", "--out-dir", out_dir,
                        *FAST, "--workers", "1", *extra)  # in this process, where the stub is


def two_images(w, tmp):
    """An image folder of two copies of the example's image (ids 3 and 4), with a detection each."""
    rgb = tmp / "two"
    rgb.mkdir()
    for im_id in (3, 4):
        shutil.copy(w["image"], rgb / f"{im_id:06d}.png")
    detection = json.loads(w["detections"].read_text())[0]
    (tmp / "two.json").write_text(json.dumps([dict(detection, image_id=i) for i in (3, 4)]))
    return rgb, tmp / "two.json"


def estimate(w, out, images=None, detections=None, *extra):
    return genflow_here("estimate", images or w["rgb"], "--meshes", w["models"], "--camera", w["camera"],
                        "--detections", detections or w["detections"], "--out", out, *FAST, "--workers", "1", *extra)  # where the stub is


@contextlib.contextmanager
def disk_full_after(nbytes: int):
    """Every write past `nbytes` into any file fails, as on a full disk (the kernel's EFBIG)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


def assert_whole(path: Path, images=(3, 4, 5), rows_per_image=1):
    """The CSV holds every image exactly once, each with its rows and one time, as `eval` needs."""
    rows = read_results(path)
    assert sorted(r.im_id for r in rows) == sorted(i for i in images for _ in range(rows_per_image))
    check_consistent_times(rows, path)
    assert all(r.time > 0 for r in rows)


def journal_lines(out_dir):
    return (out_dir / (CSV + ".journal")).read_text().splitlines()


# ----------------------------------------------------------------------------------------------
# bop-csv: a rerun after a crash inside an image's rows ends with every image exactly once
# ----------------------------------------------------------------------------------------------


def crash_inside_image_5(out_dir: Path, cut) -> None:
    """What a crash while image 5's rows were being written leaves: the CSV with `cut(rows of image
    5)` in place of them, the journal without its line."""
    path = out_dir / CSV
    lines = path.read_text().splitlines(keepends=True)
    last = [line for line in lines if line.startswith("2,5,")]
    path.write_text("".join(line for line in lines if not line.startswith("2,5,")) + cut("".join(last)))
    journal = journal_lines(out_dir)
    (out_dir / (CSV + ".journal")).write_text("".join(line + "\n" for line in journal[:-1]))


@pytest.mark.parametrize("cut", [
    lambda rows: rows[: len(rows) // 2],  # a row cut short
    lambda rows: rows.splitlines(keepends=True)[0],  # a kill between rows: the first is whole, the second missing
    lambda rows: rows.rstrip("\n")[:-3],  # the time field cut short: "...,0.0123" left as "...,0.0", still a number
    lambda rows: rows,  # every row written, the journal line not: the image is done again, not kept twice
    lambda rows: rows + "2,5,1,0.5,1 0 0 0 1",  # rows, then the start of one more
], ids=["row cut", "kill between rows", "time field cut", "journal line missing", "extra partial row"])
def test_resume_after_a_crash_inside_an_image_redoes_that_image(world, tmp_path, stub, cut):
    two_each = tmp_path / "two_each.json"  # two detections per image: BOP'24 keeps both, an image has two rows
    detections = json.loads((world["bop"] / "detections.json").read_text())
    two_each.write_text(json.dumps(detections + [dict(d, score=0.3) for d in detections]))
    out = tmp_path / "out"
    assert bop_csv(world, out, "--bop24", "--targets", world["bop"] / "test_targets_bop19.json", detections=two_each).returncode == 0
    assert_whole(out / CSV, rows_per_image=2)
    crash_inside_image_5(out, cut)

    again = Stub()
    with pytest.MonkeyPatch.context() as m:
        m.setattr("genflow_cli.build.build_pose_estimator", lambda *a, **k: again)
        result = bop_csv(world, out, "--bop24", "--targets", world["bop"] / "test_targets_bop19.json", detections=two_each)
    assert result.returncode == 0, result.stderr
    assert again.images == 1  # image 5 alone was done again
    assert_whole(out / CSV, rows_per_image=2)
    assert [line.split()[1] for line in journal_lines(out)] == ["3", "4", "5"]


def test_resume_when_the_journal_line_was_cut(world, tmp_path, stub):
    out = tmp_path / "out"
    assert bop_csv(world, out).returncode == 0
    journal = out / (CSV + ".journal")
    journal.write_text(journal.read_text()[:-4])  # a crash while its last line was written
    stub.images = 0
    assert bop_csv(world, out).returncode == 0
    assert stub.images == 1
    assert_whole(out / CSV)


def test_a_csv_without_journal_keeps_all_images_but_the_last(world, tmp_path, stub):
    out = tmp_path / "out"
    assert bop_csv(world, out).returncode == 0
    (out / (CSV + ".journal")).unlink()  # as an older genflow, or another program, leaves the file
    stub.images = 0
    result = bop_csv(world, out)
    assert result.returncode == 0 and "no journal" in result.stderr
    assert stub.images == 1
    assert_whole(out / CSV)


def test_a_csv_deleted_with_its_journal_left_starts_afresh(world, tmp_path, stub):
    out = tmp_path / "out"
    assert bop_csv(world, out).returncode == 0
    (out / CSV).unlink()
    stub.images = 0
    assert bop_csv(world, out).returncode == 0
    assert stub.images == 3
    assert_whole(out / CSV)


@pytest.mark.parametrize("damage", [
    lambda out: (out / CSV).write_text((out / CSV).read_text()[:-60]),  # the CSV shortened by hand
    lambda out: (out / CSV).write_text((out / CSV).read_text().replace("2,4,", "2,9,")),  # rows changed by hand
    lambda out: (out / (CSV + ".journal")).write_text("my notes\n"),  # the journal overwritten
], ids=["csv shortened", "csv rows changed", "journal garbage"])
def test_a_csv_that_disagrees_with_its_journal_is_refused_untouched(world, tmp_path, stub, damage):
    out = tmp_path / "out"
    assert bop_csv(world, out).returncode == 0
    damage(out)
    before = (out / CSV).read_bytes(), (out / (CSV + ".journal")).read_bytes()
    result = bop_csv(world, out)
    assert_one_line_error(result, "start afresh")
    assert ((out / CSV).read_bytes(), (out / (CSV + ".journal")).read_bytes()) == before


def test_a_second_run_on_the_same_out_dir_is_refused_while_one_runs(world, tmp_path, stub):
    out = tmp_path / "out"
    assert bop_csv(world, out, "--targets", write_targets(tmp_path, [3])).returncode == 0
    before = (out / CSV).read_bytes()
    with open(out / (CSV + ".journal"), "a+b") as held:  # what a running bop-csv holds
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_one_line_error(bop_csv(world, out), CSV, "another genflow run is writing")
    assert (out / CSV).read_bytes() == before
    assert bop_csv(world, out).returncode == 0  # the lock goes with the run that held it
    assert_whole(out / CSV)


def write_targets(tmp, im_ids):
    path = tmp / "targets.json"
    path.write_text(json.dumps([{"scene_id": 2, "im_id": i, "obj_id": 1, "inst_count": 1} for i in im_ids]))
    return path


def test_a_full_disk_keeps_the_images_done_and_a_rerun_goes_on(world, tmp_path, stub):
    out = tmp_path / "out"
    assert bop_csv(world, out, "--targets", write_targets(tmp_path, [3])).returncode == 0
    one_image = (out / CSV).stat().st_size
    with disk_full_after(one_image + 40):  # room for the journal, not for image 4's rows
        result = bop_csv(world, out)
    assert_one_line_error(result, CSV, "cannot write", "the 1 images done before are kept")
    assert [r.im_id for r in read_results(out / CSV)] == [3] and len(journal_lines(out)) == 1
    assert bop_csv(world, out).returncode == 0
    assert_whole(out / CSV)


# ----------------------------------------------------------------------------------------------
# Ctrl-C: one line, exit 130, the work done kept
# ----------------------------------------------------------------------------------------------


def test_ctrl_c_in_bop_csv_keeps_the_images_done_for_a_rerun(world, tmp_path, stub):
    stub.faults[2] = raise_(KeyboardInterrupt())
    out = tmp_path / "out"
    result = bop_csv(world, out)
    assert result.returncode == 130
    assert [line for line in result.stderr.splitlines() if line.strip()] == [
        f"genflow: interrupted: the 1 images done are in {out / CSV}; run the same command again to go on"]
    assert [r.im_id for r in read_results(out / CSV)] == [3]
    stub.faults.clear()
    assert bop_csv(world, out).returncode == 0
    assert_whole(out / CSV)


def test_ctrl_c_in_estimate_leaves_the_previous_out_and_the_images_done_beside_it(world, tmp_path, stub):
    images, detections = two_images(world, tmp_path)
    out = tmp_path / "poses.csv"
    out.write_text("the previous run's results\n")
    stub.faults[2] = raise_(KeyboardInterrupt())
    result = estimate(world, out, images, detections)
    assert result.returncode == 130
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"genflow: interrupted: {out} is left as it was; the 1 images done are in")
    assert out.read_text() == "the previous run's results\n"
    (partial,) = tmp_path.glob("poses.csv.*.partial")
    assert str(partial) in lines[0] and [r.im_id for r in read_results(partial)] == [3]


def test_ctrl_c_before_the_first_image_leaves_nothing_behind(world, tmp_path, stub):
    stub.faults[1] = raise_(KeyboardInterrupt())
    out = tmp_path / "poses.csv"
    result = estimate(world, out)
    assert result.returncode == 130 and f"{out} is left as it was" in result.stderr
    assert list(tmp_path.iterdir()) == [world["rgb"].parent]


def test_a_real_sigint_stops_bop_csv_with_one_line_and_a_rerun_finishes(world, tmp_path):
    """The signal itself, to a genflow process whose second image takes long (the stub sleeps)."""
    out = tmp_path / "out"
    argv = ["bop-csv", str(world["bop"]), "--detections", str(world["bop"] / "detections.json"), "--out-dir", str(out), *FAST, "--workers", "1"]
    code = f"""
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal's process has it, even if started in the background
sys.path.insert(0, {str(Path(__file__).parent)!r})
import test_faults_runs as t
import genflow_cli.build as build, genflow_cli.cli as cli
stub = t.Stub(_2=lambda: time.sleep(120))
build.build_pose_estimator = lambda *a, **k: stub
sys.argv = ["genflow", *{argv!r}]
cli.main()
"""
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = out / (CSV + ".journal")
    deadline = time.monotonic() + 120
    while not (journal.is_file() and journal.read_text().count("\n") == 1):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if line.startswith("genflow:")] == [
        f"genflow: interrupted: the 1 images done are in {out / CSV}; run the same command again to go on"]
    with pytest.MonkeyPatch.context() as m:
        m.setattr("genflow_cli.build.build_pose_estimator", lambda *a, **k: Stub())
        assert bop_csv(world, out).returncode == 0
    assert_whole(out / CSV)


# ----------------------------------------------------------------------------------------------
# whole files: the previous one or the complete new one, never a part
# ----------------------------------------------------------------------------------------------


def test_estimate_replaces_its_out_only_when_complete(world, tmp_path, stub):
    images, detections = two_images(world, tmp_path)
    out = tmp_path / "poses.csv"
    out.write_text("the previous run's results\n")
    assert estimate(world, out, images, detections).returncode == 0
    assert [r.im_id for r in read_results(out)] == [3, 4] and not list(tmp_path.glob("*.partial"))
    one_image = len(RESULTS_HEADER) + 1 + len(out.read_text().splitlines()[1]) + 1
    with disk_full_after(one_image + 20):
        result = estimate(world, out, images, detections)
    assert_one_line_error(result, "cannot write", f"{out} is left as it was", "the 1 images done are in")
    assert [r.im_id for r in read_results(out)] == [3, 4]  # the previous, complete file


def test_a_full_disk_leaves_render_and_eval_outputs_as_they_were(world, tmp_path):
    picture, scores = tmp_path / "o.png", tmp_path / "scores.json"
    picture.write_bytes(b"previous picture")
    scores.write_text("previous scores")
    with disk_full_after(1000):
        assert_one_line_error(genflow_here("render", world["image"], "--meshes", world["models"], "--camera", world["camera"],
                                           "--poses", world["init"], "--out", picture), "o.png", "cannot write", "left as it was")
        assert_one_line_error(genflow_here("eval", world["init"], "--dataset", world["bop"], "--no-vsd", "--json", scores),
                              "scores.json", "cannot write")
    assert picture.read_bytes() == b"previous picture" and scores.read_text() == "previous scores"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


# ----------------------------------------------------------------------------------------------
# a bad image, found before the run or late, costs that image alone: reported, skipped, exit 1, the
# rest written (a picture that cannot be written costs not even the image's poses)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault, words", [
    (lambda: np.full((4, 4), np.nan), "came out wrong"),  # a NaN pose
    (lambda: np.diag([2.0, 2.0, 2.0, 1.0]) @ GT_POSE, "not a rotation"),  # 2R
    (raise_(RuntimeError("CUDA out of memory")), "CUDA out of memory"),  # the work itself fails
], ids=["nan pose", "2R pose", "work fails"])
def test_a_pose_gone_wrong_is_reported_and_skipped_never_written(world, tmp_path, stub, fault, words):
    stub.faults[2] = fault
    out = tmp_path / "out"
    result = bop_csv(world, out)
    assert result.returncode == 1
    assert "scene 2 image 4 (000004.png) skipped" in result.stderr and words in result.stderr
    assert_whole(out / CSV, images=(3, 5))
    stub.faults.clear()
    assert bop_csv(world, out).returncode == 0  # the image skipped is tried again
    assert_whole(out / CSV)


def test_one_pose_gone_wrong_is_left_out_and_the_images_other_poses_kept(world, tmp_path, stub):
    """The image's second detection (another box of obj 1) comes out NaN: that row alone is missing."""
    first = json.loads(world["detections"].read_text())[0]
    detections = tmp_path / "two.json"
    detections.write_text(json.dumps([first, dict(first, bbox=[first["bbox"][0] + 5, *first["bbox"][1:]])]))
    stub.faults[1] = lambda: [GT_POSE, np.full((4, 4), np.nan)]
    out = tmp_path / "poses.csv"
    result = estimate(world, out, None, detections)
    assert result.returncode == 0, result.stderr
    assert "scene 2 image 3 (000003.png): the pose of obj_id 1 is left out: it came out wrong" in result.stderr
    assert [(r.im_id, r.obj_id) for r in read_results(out)] == [(3, 1)]


def test_an_image_that_does_not_decode_is_skipped_and_the_run_goes_on(world, tmp_path, stub):
    damage_png_pixels(world["bop"] / "test" / "000002" / "rgb" / "000004.png")
    out = tmp_path / "out"
    result = bop_csv(world, out)
    assert result.returncode == 1 and "000004.png) skipped: " in result.stderr and "decode" in result.stderr
    assert_whole(out / CSV, images=(3, 5))


def bop_damaged(w, tmp, damage):
    """The world with a copy of its BOP dataset changed by `damage(scene folder)`."""
    root = tmp / "bop"
    shutil.copytree(w["bop"], root, symlinks=True)
    damage(root / "test" / "000002")
    return {**w, "bop": root}


def cut_short(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:9000])


def without_camera_of_image_4(scene: Path) -> None:
    cameras = json.loads((scene / "scene_camera.json").read_text())
    del cameras["4"]
    (scene / "scene_camera.json").write_text(json.dumps(cameras))


def png(array) -> bytes:
    import cv2

    return cv2.imencode(".png", array)[1].tobytes()


@pytest.mark.parametrize("damage, words", [
    (lambda scene: cut_short(scene / "rgb" / "000004.png"), "000004.png: image file is damaged or cut short"),
    (lambda scene: (scene / "rgb" / "000004.png").unlink(), "000004.png: image file not found"),
    (without_camera_of_image_4, "scene_camera.json: no entry for image 4"),
    (lambda scene: (scene / "depth" / "000004.png").write_bytes(png(np.zeros((480, 640), np.uint8))), "'L' pixels"),
    (lambda scene: (scene / "depth" / "000004.png").write_bytes(png(np.zeros((48, 64), np.uint16))), "depth image is 64x48"),
], ids=["image cut short", "image missing", "image not in scene_camera.json", "depth 8-bit", "depth of another size"])
def test_a_bad_image_of_a_dataset_is_reported_and_skipped_and_the_rest_written(world, tmp_path, stub, damage, words):
    """Found before the run, and yet one bad file of thousands must not cost the submission."""
    out = tmp_path / "out"
    result = bop_csv(bop_damaged(world, tmp_path, damage), out)
    assert result.returncode == 1, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert "scene 2 image 4 (000004.png) skipped: " in line and words in line
    assert stub.images == 2
    assert_whole(out / CSV, images=(3, 5))


def test_when_every_image_of_a_dataset_is_bad_the_run_does_not_start(world, tmp_path, stub):
    out = tmp_path / "out"
    result = bop_csv(bop_damaged(world, tmp_path, lambda scene: [cut_short(p) for p in (scene / "rgb").iterdir()]), out)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert [n for n in (3, 4, 5) if any(f"{n:06d}.png: image file is damaged" in line for line in lines)] == [3, 4, 5]
    assert lines[-1].startswith("genflow: error: ") and "none of the 3 images can be run (the lines above say why)" in lines[-1]
    assert stub.images == 0 and not out.exists()


def test_an_image_cut_short_in_a_folder_is_reported_and_skipped_and_the_rest_written(world, tmp_path, stub):
    images, _ = two_images(world, tmp_path)
    shutil.copy(world["image"], images / "000005.png")
    cut_short(images / "000005.png")
    detection = json.loads(world["detections"].read_text())[0]
    detections = tmp_path / "three.json"
    detections.write_text(json.dumps([dict(detection, image_id=i) for i in (3, 4, 5)]))
    out = tmp_path / "poses.csv"
    result = estimate(world, out, images, detections)
    assert result.returncode == 1, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "skipped" in line]
    assert "scene 2 image 5 (000005.png) skipped: " in line and "cut short" in line
    assert [r.im_id for r in read_results(out)] == [3, 4]
    assert f"wrote {out}: 2 of 3 images" in result.stderr


def test_an_image_of_a_dataset_without_its_depth_runs_on_rgb_with_a_warning(world, tmp_path, stub):
    out = tmp_path / "out"
    result = bop_csv(bop_damaged(world, tmp_path, lambda scene: (scene / "depth" / "000004.png").unlink()), out)
    assert result.returncode == 0, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "without depth" in line]
    assert "depth: no depth image 000004" in line and "scene 2 image 4" in line
    assert [d is None for d in stub.depths] == [False, True, False]
    assert_whole(out / CSV)


def test_images_of_a_scene_without_their_depth_are_one_line(world, tmp_path, stub):
    """lmo-dev has depth for one image of its twenty: one line for the scene, not one per image."""
    def damage(scene):
        for name in ("000003.png", "000004.png"):
            (scene / "depth" / name).unlink()

    out = tmp_path / "out"
    result = bop_csv(bop_damaged(world, tmp_path, damage), out)
    assert result.returncode == 0, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "without depth" in line]
    assert "depth: no depth image for 2 of scene 2's 3 images (000003, 000004): they run without depth" in line
    assert [d is None for d in stub.depths] == [True, True, False]


def test_bop24_targets_without_the_flag_are_read_as_bop24(world, tmp_path, stub):
    targets = tmp_path / "test_targets_bop24.json"
    targets.write_text(json.dumps([{"scene_id": 2, "im_id": i} for i in (3, 4, 5)]))
    out = tmp_path / "out"
    result = bop_csv(world, out, "--targets", targets)
    assert result.returncode == 0, result.stderr
    assert "BOP'24 targets (no obj_id)" in result.stderr
    assert_whole(out / CSV)


@pytest.mark.parametrize("suffix", [".tif", ".tiff"])
def test_float_depth_without_a_reading_is_no_reading(world, tmp_path, stub, suffix):
    """NaN and infinities, as RGB-D SDKs write float TIFFs where the sensor saw nothing, are 0 as in
    a 16-bit PNG: left in, they spoil every pose fitted to the depth."""
    import cv2

    depth = cv2.imread(str(world["depth"] / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth[:10], depth[10:20] = np.nan, np.inf
    folder = tmp_path / "float_depth"
    folder.mkdir()
    assert cv2.imwrite(str(folder / f"000003{suffix}"), depth)
    result = estimate(world, tmp_path / "poses.csv", None, None, "--depth", folder)
    assert result.returncode == 0, result.stderr
    (seen,) = stub.depths
    assert np.isfinite(seen).all() and not seen[:20].any()
    assert np.array_equal(seen[20:], depth[20:])


def test_a_picture_that_cannot_be_written_is_reported_and_the_poses_are_kept(world, tmp_path, stub):
    images, detections = two_images(world, tmp_path)
    out, viz = tmp_path / "poses.csv", tmp_path / "viz"
    with disk_full_after(20000):  # room for the results, not for a picture
        result = estimate(world, out, images, detections, "--viz", viz)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if "the poses are kept" in line]
    assert [line.split(":")[0] for line in lines] == [str(viz / "000002_000003.png"), str(viz / "000002_000004.png")]
    assert all("cannot write" in line for line in lines)
    assert [r.im_id for r in read_results(out)] == [3, 4]


def test_refine_scores_are_clipped_and_a_nan_refinement_is_not_written(world, tmp_path, monkeypatch):
    from genflow_cli.stages import RefineResult

    class Refiner:
        class backend:
            name = "stub"

        calls = 0

        def refine(self, image, K, models, poses, depth=None, gt_poses=None, masks=None):
            Refiner.calls += 1
            out = poses if Refiner.calls == 1 else np.full_like(poses, np.nan)
            n = len(poses)
            return RefineResult(out, np.full(n, -0.4), ["ok"] * n, np.zeros(n, np.int64), np.ones(n))

    monkeypatch.setattr("genflow_cli.cli.make_refiner", lambda *a, **k: Refiner())
    images, _ = two_images(world, tmp_path)
    init = tmp_path / "init.csv"
    init.write_text(RESULTS_HEADER + "\n" + GT_ROW + "\n" + GT_ROW.replace("2,3,", "2,4,", 1) + "\n")
    out = tmp_path / "refined.csv"
    result = genflow_here("refine", images, "--meshes", world["models"], "--camera", world["camera"], "--init", init, "--out", out)
    assert result.returncode == 1 and "image 4" in result.stderr and "skipped" in result.stderr
    (row,) = read_results(out)
    assert row.im_id == 3 and row.score == 0.0  # -0.4 (the sensor contradicts the pose) is no support: 0


# ----------------------------------------------------------------------------------------------
# detections come from another program: unfit ones are skipped, boxes clipped to the image
# ----------------------------------------------------------------------------------------------


def with_detections(w, tmp, *changes):
    """The world's detection, then one changed copy per change, all of image 3."""
    detection = json.loads(w["detections"].read_text())[0]
    path = tmp / "dets.json"
    path.write_text(json.dumps([detection] + [dict(detection, **c) for c in changes]))
    return path


EMPTY_MASK = {"counts": [640 * 480], "size": [480, 640]}


@pytest.mark.parametrize("change, why", [
    ({"bbox": [700, 10, 40, 40]}, "has no area inside the 640x480 image"),
    ({"bbox": [-100, -100, 50, 50]}, "has no area inside"),
    ({"bbox": [10, 479.5, 40, 40]}, "has no area inside"),
    ({"segmentation": EMPTY_MASK}, "its mask is empty"),
    ({"score": 0}, "its score is 0"),
    ({"score": -0.5}, "its score is -0.5"),
], ids=["box right of the image", "box above and left", "box under half a pixel inside", "empty mask", "score 0", "score below 0"])
def test_an_unfit_detection_is_reported_and_skipped_never_a_pose(world, tmp_path, stub, change, why):
    out = tmp_path / "poses.csv"
    result = estimate(world, out, None, with_detections(world, tmp_path, change))
    assert result.returncode == 0, result.stderr
    (line,) = [line for line in result.stderr.splitlines() if "skipped: " in line]
    assert "dets.json: detection 1 (obj_id 1): skipped: " in line and why in line
    assert len(read_results(out)) == 1 and len(stub.boxes) == 1


@pytest.mark.parametrize("box, clipped", [
    ([0, 0, 1e9, 1e9], (0, 0, 640, 480)),
    ([600, 400, 100, 200], (600, 400, 40, 80)),
    ([-20, -10, 60, 40], (0, 0, 40, 30)),
], ids=["1e9 box", "over the bottom right", "over the top left"])
def test_boxes_are_clipped_to_the_image(world, tmp_path, stub, box, clipped):
    detection = json.loads(world["detections"].read_text())[0]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([dict(detection, bbox=box, segmentation={})]))
    assert estimate(world, tmp_path / "poses.csv", None, path).returncode == 0
    assert stub.boxes == [clipped]


def test_when_every_detection_is_unfit_the_run_does_not_start(world, tmp_path, stub):
    detection = json.loads(world["detections"].read_text())[0]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([dict(detection, score=0), dict(detection, segmentation=EMPTY_MASK)]))
    result = estimate(world, tmp_path / "poses.csv", None, path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert sum("skipped: " in line for line in lines) == 2
    assert lines[-1].startswith("genflow: error: ") and "every detection for these images was skipped" in lines[-1]
    assert stub.images == 0 and not (tmp_path / "poses.csv").exists()


# ----------------------------------------------------------------------------------------------
# the real thing, once: the pipeline with the weights-free backend, end to end
# ----------------------------------------------------------------------------------------------


def test_the_real_pipeline_writes_whole_files_and_resumes(world, tmp_path):
    out = tmp_path / "out"
    result = bop_csv(world, out, "--targets", write_targets(tmp_path, [3, 4]))
    assert result.returncode == 0, result.stderr
    assert_whole(out / CSV, images=(3, 4))
    assert [line.split()[:3] for line in journal_lines(out)] == [["2", "3", "1"], ["2", "4", "1"]]
    before = (out / CSV).read_bytes()
    assert bop_csv(world, out, "--targets", write_targets(tmp_path, [3, 4])).returncode == 0
    assert (out / CSV).read_bytes() == before  # nothing left to do
