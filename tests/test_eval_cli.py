"""`genflow eval` as a user runs it, on the shipped LM-O example laid out as a BOP dataset: the
table, the JSON (the same numbers as `evaluate` from Python), and one-line errors for bad input."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from genflow_cli.eval import evaluate
from genflow_cli.io.bop import BopDataset, read_scene_gt, read_scene_gt_info, targets_from_gt
from genflow_cli.io.bop_write import write_targets
from genflow_cli.io.results import read_results, write_results
from cli_helpers import assert_one_line_error, genflow, genflow_here, small_world

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"




@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """examples/lmo as BOP lays it out: scene 2, image 3, with its depth."""
    root = tmp_path_factory.mktemp("lmo")
    shutil.copytree(EXAMPLE / "models", root / "models")
    shutil.copy(EXAMPLE / "camera.json", root / "camera.json")
    scene = root / "test" / "000002"
    for folder in ("rgb", "depth"):
        shutil.copytree(EXAMPLE / folder, scene / folder)
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        shutil.copy(EXAMPLE / name, scene / name)
    targets = targets_from_gt(2, read_scene_gt(scene / "scene_gt.json"), read_scene_gt_info(scene / "scene_gt_info.json"))
    write_targets(root / "test_targets_bop19.json", targets)
    return root


def test_ground_truth_scores_one_with_vsd(dataset, tmp_path):
    out = tmp_path / "scores.json"
    result = genflow("eval", EXAMPLE / "poses_gt.csv", "--dataset", dataset, "--json", out)
    assert result.returncode == 0, result.stderr
    for word in ("AR_VSD", "AR_MSSD", "AR_MSPD", "all", "BOP'24 mAP 1.000", "AR = mean(AR_VSD, AR_MSSD, AR_MSPD)"):
        assert word in result.stdout, result.stdout
    scores = json.loads(out.read_text())
    n_targets = len(BopDataset(dataset).targets())
    assert scores["ar"] == scores["ar_vsd"] == scores["ar_mssd"] == scores["ar_mspd"] == 1.0
    assert scores["n_gt"] == n_targets and scores["n_est"] == n_targets and scores["n_rows"] == 8
    assert set(scores["objects"]) == {str(t.obj_id) for t in BopDataset(dataset).targets()}
    assert scores["bop24"]["map"] == 1.0
    assert scores["time_per_image"] == -1.0  # the example CSV carries no times


def test_cli_json_is_what_evaluate_returns(dataset, tmp_path):
    rng = np.random.default_rng(4)
    rows = read_results(EXAMPLE / "poses_gt.csv")
    for r in rows:
        r.R = Rotation.from_euler("xyz", rng.normal(0, 6, 3), degrees=True).as_matrix() @ r.R
        r.t = r.t + rng.normal(0, 8, 3)
        r.score, r.time = float(rng.uniform()), 0.8
    csv = tmp_path / "noisy_lmo-test.csv"
    write_results(csv, rows)
    out = tmp_path / "scores.json"
    targets = dataset / "test_targets_bop19.json"
    result = genflow("eval", csv, "--dataset", dataset, "--targets", targets, "--json", out, "--no-vsd")
    assert result.returncode == 0, result.stderr
    scores = json.loads(out.read_text())
    expected = evaluate(read_results(csv), BopDataset(dataset), vsd=False).to_json()
    assert {k: v for k, v in scores.items() if k not in ("results", "targets")} == expected
    assert scores["ar_vsd"] is None and "not comparable" in scores["ar_label"] and "VSD unavailable" in result.stdout
    assert 0.0 < scores["ar_mssd"] < 1.0 and scores["time_per_image"] == pytest.approx(0.8)


def test_bad_input_is_one_line(dataset, tmp_path):
    gt_csv = EXAMPLE / "poses_gt.csv"
    assert_one_line_error(genflow("eval", tmp_path / "none.csv", "--dataset", dataset), "none.csv", "not found")
    assert_one_line_error(genflow("eval", gt_csv, "--dataset", tmp_path / "nowhere"), "nowhere", "not found")
    assert_one_line_error(genflow("eval", gt_csv, "--dataset", dataset, "--split", "val"), "val", "not found")
    assert_one_line_error(genflow("eval", gt_csv, "--dataset", dataset, "--targets", tmp_path / "t.json"), "t.json")

    lines = gt_csv.read_text().splitlines()
    unknown = tmp_path / "unknown_lmo-test.csv"
    unknown.write_text("\n".join(lines + [lines[1].replace("2,3,1,", "2,3,99,", 1)]) + "\n")
    assert_one_line_error(genflow("eval", unknown, "--dataset", dataset), "unknown_lmo-test.csv", "obj_id 99")

    broken = tmp_path / "broken_lmo-test.csv"
    broken.write_text("\n".join(lines[:2] + ["2,3,5,1.0,1 0 0 0 1 0 0 0 1,0 0"]) + "\n")
    assert_one_line_error(genflow("eval", broken, "--dataset", dataset), "broken_lmo-test.csv", "line 3")

    times = tmp_path / "times_lmo-test.csv"
    rows = [line.rsplit(",", 1)[0] + f",{0.5 + n}" for n, line in enumerate(lines[1:3])]
    times.write_text("\n".join(lines[:1] + rows) + "\n")
    assert_one_line_error(genflow("eval", times, "--dataset", dataset), "times_lmo-test.csv", "different times")

    scene = tmp_path / "scene_lmo-test.csv"
    scene.write_text("\n".join(lines[:1] + [lines[1].replace("2,3,", "7,3,", 1)]) + "\n")
    assert_one_line_error(genflow("eval", scene, "--dataset", dataset), "scene 7")


WARNING = "genflow: warning: results cover 1 of 3 target images; the others score 0; --only-present scores those images alone"


def test_results_for_part_of_the_targets_warn_and_only_present_scores_them_alone(tmp_path):
    w = small_world(tmp_path / "world")  # three target images; w["init"] is the ground truth of the first
    part = genflow_here("eval", w["init"], "--dataset", w["bop"], "--json", tmp_path / "all.json")
    assert part.returncode == 0, part.stderr
    assert [line for line in part.stderr.splitlines() if "warning" in line] == [WARNING]
    scores = json.loads((tmp_path / "all.json").read_text())
    assert scores["ar"] == pytest.approx(1 / 3) and (scores["n_images"], scores["n_images_with_results"]) == (3, 1)

    alone = genflow_here("eval", w["init"], "--dataset", w["bop"], "--only-present", "--json", tmp_path / "alone.json")
    assert alone.returncode == 0 and "warning" not in alone.stderr, alone.stderr
    scores = json.loads((tmp_path / "alone.json").read_text())
    assert scores["ar"] == 1.0 and scores["n_images"] == 1 and scores["n_gt"] == 1

    others = tmp_path / "others.json"
    others.write_text(json.dumps([{"scene_id": 2, "im_id": i, "obj_id": 1, "inst_count": 1} for i in (4, 5)]))
    assert_one_line_error(genflow_here("eval", w["init"], "--dataset", w["bop"], "--targets", others, "--only-present"),
                          "init.csv", "none of the 2 target images")


def test_vsd_is_scored_on_the_images_that_have_depth(tmp_path):
    w = small_world(tmp_path / "world")
    (w["bop"] / "test" / "000002" / "depth" / "000004.png").unlink()
    done = genflow_here("eval", w["init"], "--dataset", w["bop"], "--json", tmp_path / "s.json")
    assert done.returncode == 0, done.stderr
    scores = json.loads((tmp_path / "s.json").read_text())
    assert (scores["vsd_images"], scores["n_images"]) == (2, 3)
    assert scores["ar_vsd"] == 0.5 and scores["ar_mssd"] == pytest.approx(1 / 3)  # image 3 of 3 and 5; of 3, 4 and 5
    assert "AR_VSD on the 2 of 3 images with depth" in scores["ar_label"] and "not comparable" in scores["ar_label"]
    assert "AR_VSD on the 2 of 3 images" in " ".join(done.stdout.split())


def _gt_lines() -> list[str]:
    return (EXAMPLE / "poses_gt.csv").read_text().splitlines()


def test_targets_that_would_score_silently_wrong_are_one_line_errors(dataset, tmp_path):
    gt_csv = EXAMPLE / "poses_gt.csv"
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    assert_one_line_error(genflow("eval", gt_csv, "--dataset", dataset, "--targets", empty, "--no-vsd"), "empty.json", "no targets")
    targets = json.loads((dataset / "test_targets_bop19.json").read_text())
    for count in (0, -1):
        none = tmp_path / f"count{count}.json"
        none.write_text(json.dumps([{**targets[0], "inst_count": count}] + targets[1:]))
        assert_one_line_error(genflow("eval", gt_csv, "--dataset", dataset, "--targets", none, "--no-vsd"),
                              none.name, "target 0", "inst_count must be at least 1")
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps(targets + targets[:1]))
    assert_one_line_error(genflow("eval", gt_csv, "--dataset", dataset, "--targets", twice, "--no-vsd"),
                          "twice.json", f"target {len(targets)} repeats target 0")


def test_rows_that_would_score_silently_wrong_are_one_line_errors(dataset, tmp_path):
    lines = _gt_lines()
    twice = tmp_path / "twice_lmo-test.csv"
    twice.write_text("\n".join(lines + lines[1:2]) + "\n")
    assert_one_line_error(genflow("eval", twice, "--dataset", dataset, "--no-vsd"),
                          "twice_lmo-test.csv", f"line {len(lines) + 1} repeats line 2")
    behind = tmp_path / "behind_lmo-test.csv"  # all the ground truth turned behind the camera: MSPD counted some correct
    rows = read_results(EXAMPLE / "poses_gt.csv")
    for r in rows:
        r.t = -r.t
    write_results(behind, rows)
    assert_one_line_error(genflow("eval", behind, "--dataset", dataset, "--no-vsd"),
                          "behind_lmo-test.csv", "line 2 (scene 2, image 3, obj 1)", "in front of the camera")


def test_a_results_file_named_for_another_split_is_refused(dataset, tmp_path):
    root = tmp_path / "lmo"
    shutil.copytree(dataset, root)
    shutil.copytree(root / "test", root / "val")
    val = tmp_path / "genflow_lmo-val.csv"
    shutil.copy(EXAMPLE / "poses_gt.csv", val)
    assert_one_line_error(genflow("eval", val, "--dataset", root, "--no-vsd"), "genflow_lmo-val.csv", "'val'", "--split val")
    assert genflow("eval", val, "--dataset", root, "--split", "val", "--no-vsd").returncode == 0
    other = tmp_path / "genflow_lmo-dev.csv"  # a split the dataset does not have: a name of the user's
    shutil.copy(EXAMPLE / "poses_gt.csv", other)
    assert genflow("eval", other, "--dataset", root, "--no-vsd").returncode == 0


def _copy(dataset: Path, tmp_path: Path) -> Path:
    """A copy of the dataset to damage (the module's is shared)."""
    return Path(shutil.copytree(dataset, tmp_path / "lmo"))


def test_json_never_overwrites_a_file_eval_reads(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    for read in ("models/obj_000005.ply", "test/000002/depth/000003.png", "test/000002/rgb/000003.png"):
        before = (root / read).read_bytes()
        assert_one_line_error(genflow_here("eval", EXAMPLE / "poses_gt.csv", "--dataset", root, "--no-vsd", "--json", root / read),
                              read.rsplit("/", 1)[1], "eval reads", "write elsewhere")
        assert (root / read).read_bytes() == before


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_corrupt_ground_truth_is_one_line(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    info, gt = root / "models" / "models_info.json", root / "test" / "000002" / "scene_gt.json"
    _edit_json(info, lambda d: d["5"].update(diameter=-5))
    assert_one_line_error(genflow_here("eval", EXAMPLE / "poses_gt.csv", "--dataset", root, "--no-vsd"),
                          "models_info.json", "object 5", "'diameter' must be positive")
    shutil.copy(dataset / "models" / "models_info.json", info)
    _edit_json(gt, lambda d: d["3"][1].update(cam_R_m2c=[2, 0, 0, 0, 2, 0, 0, 0, 2]))
    assert_one_line_error(genflow_here("eval", EXAMPLE / "poses_gt.csv", "--dataset", root, "--no-vsd"),
                          "scene_gt.json", "image 3, annotation 1", "not a rotation")


def test_depth_of_another_size_than_the_image_is_refused(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    depth = root / "test" / "000002" / "depth" / "000003.png"
    Image.fromarray(np.asarray(Image.open(depth))[:100, :100]).save(depth)  # VSD scored 0, silently
    assert_one_line_error(genflow_here("eval", EXAMPLE / "poses_gt.csv", "--dataset", root),
                          "000003.png", "depth image is 100x100 but its image is 640x480")


def test_a_translation_beyond_any_camera_is_refused(dataset, tmp_path):
    far = tmp_path / "far_lmo-test.csv"  # numpy's overflow warnings, and a score, where a line belongs
    far.write_text("\n".join(_gt_lines()[:2] + ["2,3,5,1.0,1 0 0 0 1 0 0 0 1,0 0 1e300,-1"]) + "\n")
    assert_one_line_error(genflow_here("eval", far, "--dataset", dataset, "--no-vsd"),
                          "far_lmo-test.csv", "line 3: t (0 0 1e+300) lies beyond 1e+07 mm")


def test_a_dataset_or_split_that_names_no_dataset_folder_is_one_line(dataset, tmp_path):
    gt_csv = EXAMPLE / "poses_gt.csv"
    assert_one_line_error(genflow_here("eval", gt_csv, "--dataset", gt_csv), "poses_gt.csv", "is a file, not a BOP dataset folder")
    assert_one_line_error(genflow_here("eval", gt_csv, "--dataset", dataset, "--split", ""), "split name is empty")
    for path in ("../lmo/test", ".", str(dataset / "test")):
        assert_one_line_error(genflow_here("eval", gt_csv, "--dataset", dataset, "--split", path),
                              f"split {path!r} is not a folder name")


def test_eval_says_when_the_results_look_like_metres(dataset, tmp_path):
    """They score 0, as poses that far off do; the warning says why."""
    metres = tmp_path / "metres.csv"
    write_results(metres, [replace(r, t=r.t / 1000) for r in read_results(EXAMPLE / "poses_gt.csv")])
    result = genflow_here("eval", metres, "--dataset", dataset, "--no-vsd")
    assert result.returncode == 0, result.stderr
    assert "every pose's z is under 10 mm" in result.stderr and "look like metres" in result.stderr
