"""Onboarding templates (coarse/templates.py): the rotations they stand for, their match with a
detection's mask wherever the object stands in the image, and the coarse stage that starts from them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from genflow_cli.coarse.estimator import CoarseEstimator
from genflow_cli.coarse.scorer import mask_iou
from genflow_cli.coarse.templates import TEMPLATES_ENV, Templates, line_of_sight, onboard, view_rotations
from genflow_cli.config import CoarseConfig, PipelineConfig, SearchConfig, TemplateConfig
from genflow_cli.geometry.camera import crop_around_box
from genflow_cli.geometry.poses import rotation_angle_deg
from genflow_cli.io.detections import Detection
from genflow_cli.render import get_renderer
from genflow_cli.synth.objects import procedural_object

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
W, H = 640, 480
CONFIG = TemplateConfig(views=200, inplane=24)


@pytest.fixture(scope="module")
def model():
    return procedural_object(np.random.default_rng(5), 1)


@pytest.fixture(scope="module")
def templates(model):
    return Templates.render(model, CONFIG)


def _seen(model, rotation, centre_xy):
    """Mask and box of the model at a rotation, its centre at pixel offset `centre_xy` from the principal point."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    z = 5 * model.diameter
    pose[:3, 3] = [centre_xy[0] * z / K[0, 0], centre_xy[1] * z / K[1, 1], z]
    mask = get_renderer().render(model, pose, K, W, H).mask[0]
    return pose, mask, Detection.from_mask(mask, 1).bbox


def test_view_rotations_are_rotations_spread_over_the_sphere():
    R = view_rotations(50, 8)
    assert R.shape == (400, 3, 3)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    axes = R[::8, 2]  # each view's optical axis in the object's frame
    assert np.allclose(R[:, 2].reshape(50, 8, 3), axes[:, None], atol=1e-9)  # the turns keep their view's axis
    angles = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))
    np.fill_diagonal(angles, 180.0)
    assert angles.min(1).max() < 40.0  # no view far from all others (50 views: ~29 deg apart)
    turns = rotation_angle_deg(R[:8], R[:1])
    assert np.allclose(np.sort(turns), [0, 45, 45, 90, 90, 135, 135, 180], atol=1e-6)


def test_line_of_sight_turns_the_optical_axis_onto_the_box_centre():
    box = (500.0, 60.0, 41.0, 21.0)
    ray = np.linalg.inv(K) @ [520.0, 70.0, 1.0]
    assert np.allclose(line_of_sight(K, box) @ [0, 0, 1], ray / np.linalg.norm(ray))
    assert np.allclose(line_of_sight(K, (300.0, 220.0, 41.0, 41.0)), np.eye(3))


@pytest.mark.parametrize("centre_xy", [(0.0, 0.0), (230.0, -160.0)])
def test_the_template_nearest_the_truth_matches_the_mask_wherever_the_object_stands(model, templates, centre_xy):
    truth = Rotation.from_euler("xyz", [35, -50, 120], degrees=True).as_matrix()
    _, mask, box = _seen(model, truth, centre_xy)
    iou = templates.match(mask, box, CONFIG.size)
    rotations = line_of_sight(K, box) @ templates.rotations
    nearest = int(np.argmin(rotation_angle_deg(rotations, truth)))
    assert rotation_angle_deg(rotations[nearest], truth) < 15.0
    # a wrong turn direction, line of sight or fit into the box would leave the nearest template's outline off
    assert iou[nearest] > 0.8 and iou[nearest] > iou.max() - 0.05
    assert iou[nearest] > np.median(iou) + 0.1  # and the others do not all match as well
    ranked = templates.ranked(mask, box, CONFIG.size)  # screened on a coarser grid first
    assert sorted(ranked) == list(range(len(iou))) and iou[ranked[0]] == iou.max()
    assert iou[ranked[:10]].min() >= np.sort(iou)[-30]  # its best are the whole grid's best, give or take


def test_template_iou_agrees_with_the_rendered_iou(model, templates):
    truth = Rotation.from_euler("xyz", [-20, 70, 10], degrees=True).as_matrix()
    _, mask, box = _seen(model, truth, (-150.0, 90.0))
    iou = templates.match(mask, box, CONFIG.size)
    some = np.random.default_rng(0).choice(len(iou), 40, replace=False)
    estimator = CoarseEstimator()
    poses = estimator._poses(model, line_of_sight(K, box) @ templates.rotations[some], box, K)
    crop = crop_around_box(box, 128)
    rendered = mask_iou(get_renderer().render(model, poses, crop.K(K), 128, 128).mask, crop.apply(mask, nearest=True))
    assert np.abs(iou[some] - rendered).mean() < 0.04 and np.abs(iou[some] - rendered).max() < 0.1


def test_coarse_hypotheses_from_templates_start_near_the_truth_with_fewer_renders(model):
    truth = Rotation.from_euler("xyz", [35, -50, 120], degrees=True).as_matrix()
    pose, mask, box = _seen(model, truth, (180.0, 120.0))
    rgb = np.zeros((H, W, 3), np.uint8)
    config = CoarseConfig(templates=CONFIG, search=SearchConfig(rounds=2, sigma_deg=6.0))
    hyps = CoarseEstimator(config=config).hypotheses(rgb, K, model, box, mask)
    searched = len(hyps.poses) - CONFIG.candidates  # no 2M: the templates chose what to render
    assert 0 < searched <= 2 * SearchConfig.samples
    assert rotation_angle_deg(hyps.poses[0], pose) < 10.0
    boxed = CoarseEstimator(config=config).hypotheses(rgb, K, model, box)  # no mask: the templates do not apply
    assert len(boxed.poses) == 2 * CoarseConfig.rotations + searched  # the 2M, then as long a search


def test_onboarding_is_cached_and_a_broken_cache_is_made_again(model, tmp_path, monkeypatch):
    monkeypatch.setenv(TEMPLATES_ENV, str(tmp_path))
    config = TemplateConfig(views=20, inplane=6, size=24)
    made = onboard(model, config)
    [cached] = list(tmp_path.glob("*.npz"))
    with monkeypatch.context() as patch:  # the second call must load, not render
        patch.setattr(Templates, "render", classmethod(lambda cls, *a: pytest.fail("rendered again")))
        loaded = onboard(model, config)
    assert np.array_equal(loaded.masks, made.masks) and np.allclose(loaded.boxes, made.boxes)
    assert np.allclose(loaded.rotations, made.rotations)
    assert list(tmp_path.glob("*.npz")) == [cached]  # the same key: no second file
    other = onboard(model, TemplateConfig(views=20, inplane=4, size=24))  # other settings, other file
    assert len(other.masks) == 80 and len(list(tmp_path.glob("*.npz"))) == 2
    good = cached.read_bytes()
    damaged = good[: len(good) // 3] + bytes(b ^ 0xFF for b in good[len(good) // 3: len(good) // 2]) + good[len(good) // 2:]
    for broken in (b"not a zip", good[: len(good) // 2], damaged):  # foreign, truncated, corrupt: made again
        cached.write_bytes(broken)
        assert np.array_equal(onboard(model, config).masks, made.masks)
        assert np.array_equal(np.load(cached)["packed"], made.packed)
    assert not list(tmp_path.glob("*.partial"))  # no half-written file left behind


def test_onboarding_works_where_the_cache_folder_cannot_be_written(model, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(TEMPLATES_ENV, str(blocker / "templates"))  # a folder under a file: never made
    templates = onboard(model, TemplateConfig(views=10, inplane=4, size=24))
    assert templates.masks.shape == (40, 26, 26) and templates.masks.any()


def test_no_templates_is_the_papers_coarse_stage():
    assert PipelineConfig.from_options().coarse.templates.views > 0
    paper = PipelineConfig.from_options(templates=False).coarse
    assert paper.templates.views == 0 and paper.templates.inplane == TemplateConfig.inplane


def test_a_detection_the_templates_start_gets_their_hypotheses_count(model):
    truth = Rotation.from_euler("xyz", [35, -50, 120], degrees=True).as_matrix()
    _, mask, box = _seen(model, truth, (60.0, -40.0))
    rgb = np.zeros((H, W, 3), np.uint8)
    config = CoarseConfig(hypotheses=7, templates=replace(CONFIG, hypotheses=3), search=SearchConfig(rounds=1))
    estimator = CoarseEstimator(config=config)
    assert len(estimator.best(rgb, K, model, box, mask).poses) == 3  # from the templates: their n
    assert len(estimator.best(rgb, K, model, box).poses) == 7  # a box alone: the 2M's
    both = PipelineConfig.from_options(hypotheses=2).coarse  # --hypotheses sets both
    assert both.hypotheses == both.templates.hypotheses == 2
