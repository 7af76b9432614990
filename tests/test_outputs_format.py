"""`--format json` (issue 25): records that hold exactly the CSV's poses, a quaternion that is the
matrix's rotation, the detection each pose came from, a file written whole like the CSV, and a
`bop-csv` rerun onto a finished JSON file refused in one line, an --out named .json written as JSON
without --format; the CSV stays byte for byte as it was; a repeated detection gives one row, which
`genflow eval` accepts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import EXAMPLE, assert_one_line_error, genflow_here, small_world
from genflow_cli.stages import Pose
from genflow_cli.io.poses_json import JsonLayout
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from genflow_cli.io.streaming import CSV, ResultsWriter

FAST = ("--backend", "classical", "--iterations", "1")


def some_rows(n_images=3, per_image=2, seed=0) -> list[PoseEstimate]:
    rng = np.random.default_rng(seed)
    return [PoseEstimate(2, im_id, 1 + k, rng.uniform(), Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                         rng.normal(0, 300, 3) + [0, 0, 1000], 0.5 + im_id, detection=per_image * im_id + k)
            for im_id in range(n_images) for k in range(per_image)]


def write(path, rows, layout):
    by_image = {}
    for r in rows:
        by_image.setdefault((r.scene_id, r.im_id), []).append(r)
    with ResultsWriter(path, layout) as writer:
        for key, mine in by_image.items():
            writer.commit(mine, key)


def names(rows):
    return {(r.scene_id, r.im_id): f"{r.im_id:06d}.png" for r in rows}


def test_json_holds_the_csvs_poses_and_quaternions_of_their_matrices(tmp_path):
    rows = some_rows()
    write(tmp_path / "p.csv", rows, CSV)
    write(tmp_path / "p.json", rows, JsonLayout(names(rows)))
    from_csv = read_results(tmp_path / "p.csv")
    records = json.loads((tmp_path / "p.json").read_text())
    assert len(records) == len(from_csv) == len(rows)
    for record, row, made in zip(records, from_csv, rows):
        matrix = np.array(record["matrix"])
        assert np.array_equal(matrix[:3, :3], row.R) and np.array_equal(matrix[:3, 3], row.t)  # exactly, not nearly
        assert np.array_equal(matrix[3], [0, 0, 0, 1]) and record["t"] == row.t.tolist()
        w, x, y, z = record["quaternion_wxyz"]
        assert w >= 0 and np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), row.R, atol=1e-12)
        assert (record["scene_id"], record["im_id"], record["obj_id"], record["score"], record["time"]) == (
            row.scene_id, row.im_id, row.obj_id, row.score, row.time)
        assert record["file_name"] == f"{row.im_id:06d}.png" and record["detection"] == made.detection
    assert Pose(1, rows[0].R, rows[0].t, 0.5).to_json()["quaternion_wxyz"] == records[0]["quaternion_wxyz"]


def test_the_csv_is_byte_for_byte_what_it_was(tmp_path):
    rows = some_rows()
    write(tmp_path / "streamed.csv", rows, CSV)
    write_results(tmp_path / "whole.csv", rows)  # the writer of the BOP format, unchanged
    assert (tmp_path / "streamed.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()


def test_an_interrupted_json_run_leaves_out_alone_and_a_partial_file_that_reads(tmp_path):
    out = tmp_path / "p.json"
    out.write_text("[]\n")
    rows = some_rows(n_images=2, per_image=1)
    with pytest.raises(KeyboardInterrupt):
        with ResultsWriter(out, JsonLayout(names(rows))) as writer:
            writer.commit(rows[:1], (2, 0))
            raise KeyboardInterrupt
    assert out.read_text() == "[]\n"
    (partial,) = tmp_path.glob("p.json.*.partial")
    assert [r["im_id"] for r in json.loads(partial.read_text())] == [0]


def test_refine_json_equals_refine_csv(tmp_path):
    w = small_world(tmp_path / "world")
    common = ("refine", w["rgb"], "--meshes", w["models"], "--camera", w["camera"], "--init", w["init"], "--starts", "1", *FAST)
    assert genflow_here(*common, "--out", tmp_path / "r.csv").returncode == 0
    done = genflow_here(*common, "--out", tmp_path / "r.json", "--format", "json")
    assert done.returncode == 0, done.stderr
    (row,), (record,) = read_results(tmp_path / "r.csv"), json.loads((tmp_path / "r.json").read_text())
    assert np.array_equal(np.array(record["matrix"])[:3], row.pose[:3]) and record["score"] == row.score
    assert record["file_name"] == "000003.png" and record["detection"] is None  # refine starts from poses, not detections
    assert_one_line_error(genflow_here(*common, "--out", tmp_path / "r.xml", "--format", "xml"), "--format must be csv or json")


class GroundTruth:
    """Stands in for the pose estimator: each detection's pose is the example's ground truth."""

    def estimate(self, image, K, detections, meshes, depth=None):
        from genflow_cli.stages import DetectionPose

        truth = read_results(EXAMPLE / "poses_gt.csv")[0].pose
        return [DetectionPose(d, truth, d.score, truth) for d in detections]


def test_bop_csv_json_carries_detection_indices_and_refuses_a_rerun(tmp_path, monkeypatch):
    monkeypatch.setattr("genflow_cli.build.build_pose_estimator", lambda *args, **kwargs: GroundTruth())
    w = small_world(tmp_path / "world")
    run = ("bop-csv", w["bop"], "--detections", w["bop"] / "detections.json", "--out-dir", tmp_path / "sub", "--format", "json",
           "--workers", "1")  # in this process, where the ground truth stands in for the pipeline
    done = genflow_here(*run)
    assert done.returncode == 0, done.stderr
    records = json.loads((tmp_path / "sub" / "genflow_bop-test.json").read_text())
    entries = json.loads((w["bop"] / "detections.json").read_text())
    assert [entries[r["detection"]]["image_id"] for r in records] == [r["im_id"] for r in records] == [3, 4, 5]
    assert_one_line_error(genflow_here(*run), "genflow_bop-test.json", "does not resume")


def test_an_out_named_json_is_written_as_json_without_format(tmp_path, monkeypatch):
    """`--out o.json` without `--format json` wrote CSV text into the .json file."""
    monkeypatch.setattr("genflow_cli.cli.build_pose_estimator", lambda *args, **kwargs: GroundTruth())
    w = small_world(tmp_path / "world")
    done = genflow_here("estimate", w["rgb"], "--meshes", w["models"], "--camera", w["camera"], "--detections", w["detections"],
                        "--out", tmp_path / "o.json")
    assert done.returncode == 0, done.stderr
    records = json.loads((tmp_path / "o.json").read_text())
    assert records and all(r["file_name"] == "000003.png" for r in records)


def test_a_repeated_detection_gives_one_row_that_eval_accepts(tmp_path, monkeypatch):
    """A detections file holding one detection twice (as detectors and merging scripts write them)
    gave two identical rows, and `genflow eval` refused the file; a detection that differs (in its
    score here) keeps its own row, as BOP'24 keeps every detection's estimate."""
    monkeypatch.setattr("genflow_cli.build.build_pose_estimator", lambda *args, **kwargs: GroundTruth())
    w = small_world(tmp_path / "world")
    entries = json.loads((w["bop"] / "detections.json").read_text())
    detections = tmp_path / "merged.json"
    detections.write_text(json.dumps(entries + [entries[0], dict(entries[0], score=entries[0]["score"] / 2)]))
    done = genflow_here("bop-csv", w["bop"], "--detections", detections, "--out-dir", tmp_path / "sub", "--bop24",
                        "--targets", w["bop"] / "test_targets_bop19.json", "--workers", "1")
    assert done.returncode == 0, done.stderr
    assert "merged.json: 1 identical repeated detection dropped" in done.stderr
    out = tmp_path / "sub" / "genflow_bop-test.csv"
    assert sorted(r.im_id for r in read_results(out)) == [3, 3, 4, 5]
    scored = genflow_here("eval", out, "--dataset", w["bop"], "--no-vsd")
    assert scored.returncode == 0, scored.stderr
