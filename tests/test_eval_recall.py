"""BOP'19 recall and BOP'24 AP on cases worked out by hand: matching, valid ground truth, top-k,
thresholds, the 101-point AP, and `evaluate` on a small BOP dataset made here."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from genflow_cli.errors import InputError
from genflow_cli.eval import evaluate
from genflow_cli.eval.ap import DetectionErrors, average_precision, mean_ap
from genflow_cli.eval.matching import match_greedy, score_order
from genflow_cli.eval.recall import TargetErrors, recalls, valid_ground_truth
from genflow_cli.eval.report import AR_LABEL_BOP19, AR_LABEL_NO_VSD
from genflow_cli.io.bop import BopDataset, CameraInfo, GtInfo, GtInstance, ModelInfo, Target, targets_from_gt
from genflow_cli.io.bop_write import (
    write_camera, write_models_info, write_scene_camera, write_scene_gt, write_scene_gt_info, write_targets,
)
from genflow_cli.io.results import PoseEstimate


def test_greedy_matching_follows_score_not_the_best_assignment():
    # The first estimate takes its lowest error (gt 1), the second what is left (gt 0).
    np.testing.assert_array_equal(match_greedy([[0.1, 0.05], [0.04, 0.5]], 0.3), [1, 0])
    # Greedy, not optimal: the first takes gt 0, so the second (0.9 to gt 1) finds nothing,
    # although gt 0 -> 2nd and gt 1 -> 1st would match both.
    np.testing.assert_array_equal(match_greedy([[0.1, 0.2], [0.15, 0.9]], 0.3), [0, -1])
    # Strictly below the threshold; invalid ground truth is never matched; ties take the first.
    np.testing.assert_array_equal(match_greedy([[0.3, 0.3]], 0.3), [-1])
    np.testing.assert_array_equal(match_greedy([[0.1, 0.2]], 0.3, valid=[False, True]), [1])
    np.testing.assert_array_equal(match_greedy([[0.2, 0.2]], 0.3), [0])
    np.testing.assert_array_equal(match_greedy(np.array([[np.inf]]), 0.3), [-1])
    # Score order: decreasing, ties in the given order.
    np.testing.assert_array_equal(score_order([0.2, 0.9, 0.2, 0.5]), [1, 3, 0, 2])


def test_valid_ground_truth_is_the_inst_count_most_visible():
    objs = [1, 1, 2, 1, 3]
    visib = [0.3, 0.9, 0.5, 0.6, 0.8]
    np.testing.assert_array_equal(valid_ground_truth(objs, visib, {1: 2, 2: 1}), [False, True, True, True, False])
    np.testing.assert_array_equal(valid_ground_truth([1, 1], [0.5, 0.5], {1: 1}), [True, False])  # ties: first


def test_recall_over_thresholds_by_hand():
    # Object 1: two valid instances, one estimate 0.12 off instance 0 -> matched at thresholds
    # 0.15 .. 0.5 (8 of 10). Object 2: one valid instance, no estimate.
    t1 = TargetErrors(2, 3, 1, np.array([True, True]), {"mssd": np.array([[0.12, np.inf]])})
    t2 = TargetErrors(2, 3, 2, np.array([True]), {"mssd": np.zeros((0, 1))})
    r = recalls([t1, t2], "mssd", [1, 2, 5])
    np.testing.assert_allclose(r.overall, [0, 0] + [1 / 3] * 8)
    assert r.ar == pytest.approx(0.8 / 3)
    assert r.object_ar(1) == pytest.approx(0.4) and r.object_ar(2) == 0.0 and r.object_ar(5) == 0.0
    assert r.n_gt == 3 and r.n_gt_per_object == {1: 2, 2: 1, 5: 0}
    # VSD: one recall per (tau, threshold); an error of 0.17 at every tau -> 0.2 .. 0.5, 7 of 10.
    t3 = TargetErrors(2, 3, 1, np.array([True]), {"vsd": np.full((1, 1, 10), 0.17)})
    assert recalls([t3], "vsd", [1]).overall.shape == (10, 10)
    assert recalls([t3], "vsd", [1]).ar == pytest.approx(0.7)
    # MSPD thresholds are pixels: 5 .. 50.
    t4 = TargetErrors(2, 3, 1, np.array([True]), {"mspd": np.array([[12.0]])})
    assert recalls([t4], "mspd", [1]).ar == pytest.approx(0.8)


def test_average_precision_101_points_by_hand():
    # Hits T, F, T of 3 instances: recall 1/3, 1/3, 2/3, precision 1, 1/2, 2/3. Interpolated
    # precision 1 for r <= 1/3 (34 of the 101 levels), 2/3 for r in (1/3, 2/3] (33), then 0.
    assert average_precision([1 / 3, 1 / 3, 2 / 3], [1, 0.5, 2 / 3]) == pytest.approx(56 / 101)
    assert average_precision([0.5, 1.0], [1.0, 1.0]) == pytest.approx(1.0)
    assert average_precision([], []) == 0.0


def test_bop24_ignores_estimates_of_hidden_instances_and_averages_objects_with_visible_ones():
    # Image 1, object 1: instances visible, visible, hidden; estimates by score: off 0.12 from
    # the first, exact on the hidden one, exact on the second.
    inf = np.inf
    g1 = DetectionErrors(2, 1, 1, np.array([0.9, 0.85, 0.8]), np.array([0.8, 0.6, 0.05]),
                         {"mssd": np.array([[0.12, inf, inf], [inf, inf, 0.0], [inf, 0.0, inf]])})
    g2 = DetectionErrors(2, 2, 2, np.zeros(0), np.array([0.5]), {"mssd": np.zeros((0, 1))})
    m = mean_ap([g1, g2], "mssd", [1, 2, 3])
    # Thresholds 0.05, 0.10: the first is a false positive, the second is dropped, the third a
    # true positive: precision 1/2 up to recall 1/2 (51 of the 101 levels). From 0.15: T, T -> 1.
    assert m.per_object[1] == pytest.approx((2 * 0.5 * 51 / 101 + 8 * 1.0) / 10)
    assert m.per_object[2] == 0.0 and m.n_gt_per_object == {1: 2, 2: 1, 3: 0}
    assert m.map == pytest.approx((m.per_object[1] + 0.0) / 2)  # object 3 has no instance: left out


# ----------------------------------------------------------------------------------------------
# evaluate() on a dataset made here
# ----------------------------------------------------------------------------------------------

HALF = (30.0, 20.0, 10.0)  # half extents of object 1, a box
DIAMETER = 2 * float(np.linalg.norm(HALF))
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
Z = 610.0  # the boxes' centres; their nearest face at Z - 10 = 600 mm, so x-shifts of s mm move it s px


def gt_at(obj_id: int, x: float, y: float = 0.0) -> GtInstance:
    return GtInstance(obj_id, np.eye(3), np.array([x, y, Z]))


def make_dataset(root: Path, width: int = 640, depth: bool = False) -> BopDataset:
    """Scene 2: image 1 holds three boxes (object 1: visible, visible, 5% visible), image 2 one box
    of object 1 and a cube (object 2), every instance at the identity rotation."""
    models = root / "models"
    models.mkdir(parents=True)
    trimesh.creation.box(extents=[2 * h for h in HALF]).export(models / "obj_000001.ply")
    trimesh.creation.box(extents=[30, 30, 30]).export(models / "obj_000002.ply")
    write_models_info(models / "models_info.json", {
        1: ModelInfo(DIAMETER, -np.array(HALF), 2 * np.array(HALF)),
        2: ModelInfo(30 * 3**0.5, np.full(3, -15.0), np.full(3, 30.0)),
    })
    write_camera(root / "camera.json", CameraInfo(K, 1.0, width, 480))
    scene = root / "test" / "000002"
    gts = {1: [gt_at(1, -150), gt_at(1, 150), gt_at(1, 0, 150)], 2: [gt_at(1, 0), gt_at(2, 0, -150)]}
    visib = {1: [0.8, 0.6, 0.05], 2: [0.9, 0.5]}
    infos = {i: [GtInfo((0, 0, 1, 1), (0, 0, 1, 1), v) for v in visib[i]] for i in gts}
    write_scene_gt(scene / "scene_gt.json", gts)
    write_scene_gt_info(scene / "scene_gt_info.json", infos)
    write_scene_camera(scene / "scene_camera.json", {i: CameraInfo(K, 1.0) for i in gts})
    write_targets(root / "test_targets_bop19.json", targets_from_gt(2, gts, infos))
    if depth:
        from genflow_cli.io.meshes import MeshLibrary
        from genflow_cli.render import get_renderer

        library = MeshLibrary(models)
        (scene / "depth").mkdir()
        for im_id, im_gts in gts.items():
            poses = np.stack([np.block([[g.R, g.t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]) for g in im_gts])
            out = get_renderer().render_scene([library.get(g.obj_id) for g in im_gts], poses, K, width, 480)
            cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), np.round(out.depth).astype(np.uint16))
    return BopDataset(root)


def shifted(im_id: int, gt: GtInstance, dx: float, score: float, time: float) -> PoseEstimate:
    return PoseEstimate(2, im_id, gt.obj_id, score, gt.R, gt.t + [dx, 0, 0], time)


def hand_results(ds: BopDataset) -> list[PoseEstimate]:
    g1, g2 = ds.gt(2, 1), ds.gt(2, 2)
    return [
        shifted(1, g1[0], 0.12 * DIAMETER, 0.9, 1.5),  # A: MSSD 0.12 d, MSPD 0.12 d px = 8.98 px
        shifted(1, g1[2], 0.0, 0.85, 1.5),  # F: exact, on the hidden instance
        shifted(1, g1[1], 0.0, 0.8, 1.5),  # B: exact, but third by score for a target of 2
        PoseEstimate(2, 1, 1, 0.1, np.eye(3), np.array([0.0, -300.0, 900.0]), 1.5),  # C: nowhere
        shifted(2, g2[0], 0.32 * DIAMETER, 0.5, 0.5),  # D: MSSD 0.32 d, MSPD 23.9 px
    ]


def test_evaluate_by_hand_without_depth(tmp_path):
    ds = make_dataset(tmp_path)
    report = evaluate(hand_results(ds), ds)
    # BOP'19: targets (im 1, obj 1, 2 instances), (im 2, obj 1, 1), (im 2, obj 2, 1) -> 4 valid
    # ground truths. Image 1's top 2 by score are A and F; F is exact on the hidden (invalid)
    # instance and matches nothing; B is not scored. A is right from threshold 0.15 (MSSD) and
    # 10 px (MSPD) on, D from 0.35 and 25 px on; object 2 is missed.
    assert report.n_gt == 4 and report.n_est == 3 and report.n_rows == 5
    np.testing.assert_allclose(report.recalls["mssd"], [0, 0, 0.25, 0.25, 0.25, 0.25, 0.5, 0.5, 0.5, 0.5])
    assert report.ar_mssd == pytest.approx(0.3)
    assert report.ar_mspd == pytest.approx((3 * 0.25 + 6 * 0.5) / 10)
    assert report.ar_vsd is None and report.ar_label == AR_LABEL_NO_VSD and "no depth" in report.vsd_note
    assert report.ar == pytest.approx((report.ar_mssd + report.ar_mspd) / 2)
    obj = {o.obj_id: o for o in report.objects}
    assert (obj[1].n_gt, obj[1].n_est, obj[2].n_gt, obj[2].n_est) == (3, 3, 1, 0)
    assert obj[1].ar_mssd == pytest.approx(0.4) and obj[2].ar_mssd == 0.0
    assert report.time_per_image == pytest.approx(1.0)
    # BOP'24: all five estimates; F is matched to the hidden instance and ignored. Object 1 has 3
    # visible instances; by score A, B, D, C. MSSD: thresholds 0.05-0.10 F T F F -> AP 17/101,
    # 0.15-0.30 T T F F -> 67/101, 0.35-0.50 T T T F -> 1. Object 2 (visible, no estimate): 0.
    assert report.map_mssd == pytest.approx((2 * 17 / 101 + 4 * 67 / 101 + 4) / 10 / 2)
    assert report.map_mspd == pytest.approx((17 / 101 + 3 * 67 / 101 + 6) / 10 / 2)
    assert report.map == pytest.approx((report.map_mssd + report.map_mspd) / 2)
    assert report.n_gt_bop24 == 4 and report.n_est_bop24 == 5


def test_mspd_thresholds_scale_with_image_width(tmp_path):
    # At 1280 px wide, errors count half: A 4.49 px (all 10 thresholds), D 11.97 px (15 px on).
    ds = make_dataset(tmp_path, width=1280)
    report = evaluate(hand_results(ds), ds)
    assert report.ar_mspd == pytest.approx((10 * 0.25 + 8 * 0.25) / 10)


def test_bop24_targets_give_the_same_bop19_targets(tmp_path):
    ds = make_dataset(tmp_path)
    from_images = evaluate(hand_results(ds), ds, targets=[Target(2, 1), Target(2, 2)])
    assert from_images.to_json() == evaluate(hand_results(ds), ds).to_json()


def test_vsd_with_depth(tmp_path):
    ds = make_dataset(tmp_path, depth=True)
    exact = [PoseEstimate(2, i, g.obj_id, 1.0, g.R, g.t, -1) for i in (1, 2) for g in ds.gt(2, i)]
    report = evaluate(exact, ds)
    assert report.ar_vsd == pytest.approx(1.0) and report.ar == pytest.approx(1.0)
    assert report.ar_label == AR_LABEL_BOP19 and report.vsd_note is None
    assert report.time_per_image == -1.0
    # Moved 40 mm sideways: the boxes are 60 and 30 mm wide, so at most 20 / 100 of the union of
    # the visible surfaces is shared: VSD >= 0.8 at every tau, above every threshold.
    moved = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R, e.t + [40, 0, 0], -1) for e in exact]
    far = evaluate(moved, ds)
    assert far.ar_vsd == pytest.approx(0.0)
    assert evaluate(exact, ds, vsd=False).ar_vsd is None



def test_poses_made_in_code_are_checked_as_a_results_file_is(tmp_path):
    # evaluate() from Python gets no CSV reader's checks: a scaled R scored as some other pose, and
    # a t of 1e300 overflowed into numpy warnings. A row is named by its place in the list.
    ds = make_dataset(tmp_path)
    rows = hand_results(ds)
    for n, bad, problem in ((1, {"R": 2 * np.eye(3)}, "R is not a rotation"), (3, {"t": np.array([0, 0, 1e300])}, "lies beyond 1e+07 mm")):
        wrong = rows[:n] + [replace(rows[n], **bad)] + rows[n + 1:]
        with pytest.raises(InputError, match=re.escape(f"estimate {n + 1} (scene 2, image 1, obj 1): ") + ".*" + re.escape(problem)):
            evaluate(wrong, ds)
