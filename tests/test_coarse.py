"""Coarse estimation: rotation sets, GMM resampling, translation from a box, the scorer, and the whole
detection -> pose pipeline on a rendered scene with a known pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from genflow_cli.build import make_refiner
from genflow_cli.coarse.estimator import CoarseEstimator
from genflow_cli.coarse.gmm import gmm_rotations
from genflow_cli.coarse.rotations import spacing_deg, super_fibonacci
from genflow_cli.coarse.scorer import ClassicalScorer
from genflow_cli.coarse.search import distinct, local_search
from genflow_cli.coarse.translation import translations_from_box
from genflow_cli.config import CoarseConfig, RefineConfig, SearchConfig, SelectionConfig, TemplateConfig
from genflow_cli.estimate import PoseEstimator
from genflow_cli.geometry.camera import crop_around_box, grown
from genflow_cli.geometry.poses import along_line_of_sight, extreme_points, rotation_angle_deg
from genflow_cli.geometry.se3 import perturb_pose, rotation_error_deg
from genflow_cli.io.detections import Detection
from genflow_cli.refine.refiner import Refiner
from genflow_cli.render import get_renderer
from genflow_cli.selection import best_in_groups
from genflow_cli.stages import CoarseView, FlowEstimate, Renders
from genflow_cli.synth.objects import procedural_object
from genflow_cli.synth.textures import background_image

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
W, H = 640, 480


def _n_hypotheses(n: int) -> CoarseConfig:
    """n hypotheses for every detection, masked (the templates start them) or not: `--hypotheses n`."""
    return CoarseConfig(hypotheses=n, templates=TemplateConfig(hypotheses=n))


class _Library:
    """The one-object mesh library the pipeline asks for models."""

    def __init__(self, model):
        self.model = model

    def get(self, obj_id):
        return self.model


@pytest.fixture(scope="module")
def scene():
    """A procedural textured object at a known pose over a photo-like background: RGB, depth, mask."""
    rng = np.random.default_rng(3)
    model = procedural_object(rng, 1)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [40, -25, 70], degrees=True).as_matrix()
    pose[:3, 3] = [30.0, -20.0, 5 * model.diameter]
    out = get_renderer().render(model, pose, K, W, H)
    mask = out.mask[0]
    rgb = np.where(mask[..., None], out.rgb[0], background_image(rng, W, H))
    return model, pose, rgb, out.depth[0], mask


def test_super_fibonacci_rotations_cover_so3_better_than_random_ones():
    R = super_fibonacci(104)
    assert R.shape == (104, 3, 3)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1)
    probes = Rotation.random(2000, random_state=0).as_matrix()
    covering = rotation_angle_deg(probes[:, None], R[None]).min(1).max()
    random_covering = rotation_angle_deg(probes[:, None], Rotation.random(104, random_state=1).as_matrix()[None]).min(1).max()
    assert covering < 0.85 * random_covering
    assert spacing_deg(super_fibonacci(576)) < spacing_deg(R)  # more rotations, finer


def test_gmm_samples_stay_next_to_their_centres_across_the_angle_wrap():
    centres = Rotation.from_euler("xyz", [[179, 10, -179], [0, 0, 0]], degrees=True).as_matrix()
    samples = gmm_rotations(centres, 400, 5.0, np.random.default_rng(0))
    nearest = rotation_angle_deg(samples[:, None], centres[None]).min(1)
    assert nearest.max() < 30.0  # 5 deg per angle: a sample a turn away would be ~180
    share_first = (rotation_angle_deg(samples[:, None], centres[None]).argmin(1) == 0).mean()
    assert 0.4 < share_first < 0.6  # equal weights


def test_translation_from_the_box_recovers_the_true_one_for_the_true_rotation(scene):
    model, pose, _, _, mask = scene
    box = Detection.from_mask(mask, 1).bbox
    t = translations_from_box(extreme_points(model.vertices), pose[None, :3, :3], box, K, model.diameter)[0]
    assert np.linalg.norm(t - pose[:3, 3]) < 0.05 * model.diameter  # a pixel of box is 1% of the depth here


def test_scorer_ranks_the_true_pose_above_perturbed_ones(scene):
    model, pose, rgb, _, mask = scene
    rng = np.random.default_rng(1)
    poses = np.stack([pose] + [perturb_pose(pose, rng, 15.0, (0.0, 0.0, 0.0)) for _ in range(12)])
    crop = crop_around_box(Detection.from_mask(mask, 1).bbox, 128)
    out = get_renderer().render(model, poses, crop.K(K), 128, 128)
    renders = Renders(out.rgb, out.mask)
    for view in (CoarseView(crop.apply(rgb), crop.apply(mask.astype(np.uint8), nearest=True) > 0), CoarseView(crop.apply(rgb))):
        scores = ClassicalScorer().score(view, renders)
        assert np.argmax(scores) == 0


def test_a_box_alone_is_ranked_by_how_a_silhouette_splits_the_colours_where_edges_tell_nothing():
    """An object about as bright as what surrounds it (a reddish disc on a blue-grey ground) has
    almost no grey-level outline: the edge cue cannot place it, the colour-region cue can."""
    S = 128

    def disc(centre=(64, 64), radius=30):
        return cv2.circle(np.zeros((S, S), np.uint8), centre, radius, 1, -1) > 0

    rng = np.random.default_rng(0)
    ground, thing = rng.normal([100, 120, 140], 12, (S, S, 3)), rng.normal([160, 100, 90], 12, (S, S, 3))
    rgb = np.clip(np.where(disc()[..., None], thing, ground), 0, 255).astype(np.uint8)
    silhouettes = np.stack([disc(), disc((72, 60)), disc((64, 54)), disc(radius=36), disc(radius=24)])
    renders = Renders(np.repeat(np.where(silhouettes[..., None], 128, 0), 3, -1).astype(np.uint8), silhouettes)
    view = CoarseView(rgb, None, (34.0, 34.0, 61.0, 61.0))
    without_region = {k: w for k, w in ClassicalScorer().boxed.items() if k != "region"}
    assert np.argmax(ClassicalScorer(boxed=without_region).score(view, renders)) != 0
    scores = ClassicalScorer().score(view, renders)
    assert np.argmax(scores) == 0 and scores[0] > np.sort(scores)[-2] + 0.03


def test_coarse_hypotheses_hold_a_close_one_among_the_top_n(scene):
    model, pose, rgb, _, mask = scene
    det = Detection.from_mask(mask, 1)
    paper = CoarseConfig(templates=TemplateConfig(views=0), search=SearchConfig(rounds=0))
    hyps = CoarseEstimator(config=paper).hypotheses(rgb, K, model, det.bbox, mask)
    assert len(hyps.poses) == 208 and np.all(np.diff(hyps.scores) <= 0)  # the paper's 2M
    errors = rotation_error_deg(hyps.poses[:10, :3, :3], np.broadcast_to(pose[:3, :3], (10, 3, 3)))
    assert errors.min() < 25.0  # within the refiner's reach (the paper's training noise is ~25 deg)


def test_distinct_rotations_keep_the_order_and_their_distance():
    R = Rotation.from_euler("z", [[0], [10], [50], [55], [120]], degrees=True).as_matrix()
    assert distinct(R, np.array([1, 0, 3, 2, 4]), 10, 30.0) == [1, 3, 4]
    assert distinct(R, np.arange(5), 2, 30.0) == [0, 2]


def test_local_search_climbs_to_the_peak_from_the_best_distinct_starts():
    truth = Rotation.from_euler("xyz", [30, -50, 100], degrees=True).as_matrix()
    rng = np.random.default_rng(0)
    starts = Rotation.random(50, random_state=2).as_matrix()
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, :3] = starts

    def place(rotations):
        out = np.tile(np.eye(4), (len(rotations), 1, 1))
        out[:, :3, :3] = rotations
        return out

    def score(drawn):  # one peak, at the truth
        return -rotation_error_deg(drawn[:, :3, :3], np.broadcast_to(truth, (len(drawn), 3, 3)))

    config = SearchConfig(rounds=8, niches=4, samples=24)  # 24 rotations a round for 4 niches, then for 3
    found, scores = local_search(poses, score(poses), place, score, config, rng)
    assert len(found) == 50 + 8 * 24 and np.allclose(scores, score(found))
    assert -score(poses).max() > 20.0 and -scores.max() < 5.0


def test_the_search_puts_a_closer_hypothesis_first(scene):
    model, pose, rgb, _, mask = scene
    box = Detection.from_mask(mask, 1).bbox
    errors = []
    for search in (SearchConfig(rounds=0), SearchConfig()):
        # the box only: this blob's silhouette pins its rotation less than its edges do
        hyps = CoarseEstimator(config=CoarseConfig(search=search)).hypotheses(rgb, K, model, box)
        errors.append(rotation_error_deg(hyps.poses[0, :3, :3], pose[:3, :3]))
    assert errors[1] < 8.0 and errors[0] > errors[1] + 10.0  # a box's score peaks within a few degrees of the truth


def test_estimate_from_a_detection_to_the_pose_with_depth(scene):
    model, pose, rgb, depth, mask = scene
    estimator = PoseEstimator(CoarseEstimator(config=_n_hypotheses(10)), make_refiner(backend="classical", iterations=3, starts=1))
    found = estimator.estimate(rgb, K, [Detection.from_mask(mask, 1, score=0.5)], _Library(model), depth)
    assert len(found) == 1
    result = found[0]
    assert rotation_error_deg(result.pose[:3, :3], pose[:3, :3]) < 5.0
    assert np.linalg.norm(result.pose[:3, 3] - pose[:3, 3]) < 0.05 * model.diameter
    assert 0 < result.score <= 0.5  # the detection's score times the pose's


def test_hypotheses_whose_box_depth_the_sensor_contradicts_are_slid_onto_it(scene):
    """A box a few pixels too large around a small object fits it far too near; the sensor's depth
    within the mask puts it back. A depth within `depth_slide_share` is the refiner's to correct."""
    model, pose, _, depth, mask = scene
    coarse = CoarseEstimator()
    box = Detection.from_mask(mask, 1).bbox
    near, close = (along_line_of_sight(pose, (share - 1) * pose[2, 3]) for share in (0.6, 0.9))
    slid = coarse.onto_depth(np.stack([near, close]), model, K, box, grown(mask, 3), depth)
    assert abs(slid[0, 2, 3] - pose[2, 3]) < 0.02 * pose[2, 3]  # from 40% off
    np.testing.assert_allclose(slid[0, :3, :3], pose[:3, :3])  # along the line of sight: turned no more
    np.testing.assert_allclose(slid[1], close)  # 10% off: kept
    unread = coarse.onto_depth(near[None], model, K, box, mask, np.zeros_like(depth))
    np.testing.assert_allclose(unread[0], near)  # no reading, no move


def test_the_coarse_stage_places_a_loose_mask_by_the_sensors_depth(scene):
    model, pose, rgb, depth, mask = scene
    loose = grown(mask, 35)  # its box fits the object 40-60% too near
    box = Detection.from_mask(loose, 1).bbox
    coarse = CoarseEstimator(config=_n_hypotheses(3))
    boxed = coarse.best(rgb, K, model, box, loose).poses
    placed = coarse.best(rgb, K, model, box, loose, depth).poses
    assert np.all(boxed[:, 2, 3] < 0.8 * pose[2, 3])
    assert np.all(np.abs(placed[:, 2, 3] - pose[2, 3]) < 0.1 * pose[2, 3])  # any rotation's surface is within its size
    unread = coarse.best(rgb, K, model, box).poses  # a box alone: its pixels stand for the mask
    assert np.any(unread[:, 2, 3] < 0.8 * pose[2, 3])
    box_alone = coarse.best(rgb, K, model, box, None, depth).poses
    assert np.all(np.abs(box_alone[:, 2, 3] - pose[2, 3]) < 0.2 * pose[2, 3])  # those further off slid, the others kept


def _counted(refiner):
    """`refiner`, its refine calls recorded: (items, iterations), the poses given, the results."""
    calls, starts, results = [], [], []
    refine = refiner.refine

    def counting(image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None, final_scores=True, updates=None):
        calls.append((len(models), iterations, updates))
        starts.append(np.array(poses))
        results.append(refine(image, K, models, poses, depth, gt_poses, iterations, masks, final_scores=final_scores, updates=updates))
        return results[-1]

    refiner.refine = counting
    return refiner, calls, starts, results


def test_multi_hypothesis_screens_all_then_culls_then_refines_the_best(scene):
    """All n hypotheses get the first A outer iterations, each detection's best C the rest of the S
    screening ones, only the best the rest: n A + C (S - A) + (K - S) object iterations for a
    detection instead of n K, the screening ones with the network's first U updates. Each round
    goes on from poses the round before ended at, and the pose kept is where the last ended."""
    selection = SelectionConfig()
    A, C, S, U = selection.cull_after, selection.cull_to, selection.screen_iterations, selection.screen_updates
    model, pose, rgb, depth, mask = scene
    iterations = S + 2
    refiner, calls, starts, results = _counted(make_refiner(backend="classical", iterations=iterations, starts=1))
    found = PoseEstimator(CoarseEstimator(config=_n_hypotheses(6)), refiner).estimate(
        rgb, K, [Detection.from_mask(mask, 1)], _Library(model), depth)
    expected = [(6, A, U), (min(C, 6), S - A, U), (1, iterations - S, None)] if A < S else [(6, S, U), (1, iterations - S, None)]
    assert calls == expected
    for k in range(1, len(calls)):
        assert all(any(np.array_equal(start, ended) for ended in results[k - 1].poses) for start in starts[k])
    np.testing.assert_array_equal(found[0].pose, results[-1].poses[0])


def test_without_depth_the_refined_poses_are_not_rendered_again_for_a_score(scene):
    model, _, rgb, _, mask = scene
    refiner, _, _, results = _counted(make_refiner(backend="classical", iterations=2, starts=1))
    found = PoseEstimator(CoarseEstimator(config=_n_hypotheses(2)), refiner).estimate(
        rgb, K, [Detection.from_mask(mask, 1)], _Library(model))
    assert len(found) == 1 and all(r.scores is None for r in results)  # the alignment score is a cue with depth only
    scored = refiner.refine(rgb, K, [model], results[-1].poses[:1], iterations=1)
    unscored = refiner.refine(rgb, K, [model], results[-1].poses[:1], iterations=1, final_scores=False)
    assert np.allclose(scored.poses, unscored.poses) and scored.scores.shape == (1,)


def test_one_hypothesis_is_refined_in_one_go(scene):
    model, pose, rgb, depth, mask = scene
    refiner, calls, _, _ = _counted(make_refiner(backend="classical", iterations=4, starts=1))
    PoseEstimator(CoarseEstimator(config=_n_hypotheses(1)), refiner).estimate(rgb, K, [Detection.from_mask(mask, 1)], _Library(model))
    assert calls == [(1, 4, None)]


def test_culling_keeps_each_detections_best_fits():
    fits = np.array([0.2, 0.9, 0.5, 0.1, 0.7, 0.7, 0.3])
    groups = np.array([0, 0, 0, 1, 1, 1, 1])
    best, kept = best_in_groups(fits, groups, 2, keep=2)
    np.testing.assert_array_equal(best, [1, 2, 4, 5])  # best first; the first of a tie first
    np.testing.assert_array_equal(kept, fits[best])
    np.testing.assert_array_equal(best_in_groups(fits, groups, 2)[0], [1, 4])
    np.testing.assert_array_equal(best_in_groups(fits[:2], groups[:2], 1, keep=5)[0], [1, 0])  # fewer where fewer


class _FlatScorer:
    """A scorer that cannot tell hypotheses apart."""

    def score(self, view, renders):
        return np.zeros(len(renders.mask))


class _StillBackend:
    """Zero flow (every pose stays), matched with certainty 0.9 for the farthest pose, 0.6 otherwise."""

    name, guarded = "still", False

    def estimate(self, batch):
        mask = torch.as_tensor(batch.rendered_mask, dtype=torch.float32)
        sure = torch.full((len(mask), 1, 1), 0.6)
        sure[int(np.argmax(batch.poses[:, 2, 3]))] = 0.9
        return FlowEstimate(torch.zeros(*mask.shape, 2), sure * mask, mask)


def test_the_refined_hypothesis_the_network_is_most_certain_of_is_kept(scene):
    """When the scorer cannot choose, the backend's certainty in its last iteration does."""
    model, pose, rgb, depth, mask = scene
    detection = Detection.from_mask(mask, 1)
    coarse = CoarseEstimator(_FlatScorer(), _n_hypotheses(6))
    starts = coarse.best(rgb, K, model, detection.bbox, detection.mask()).poses  # what the estimate refines
    farthest = int(np.argmax(starts[:, 2, 3]))
    assert farthest != 0  # the flat scorer's first pick would be a different one
    found = PoseEstimator(coarse, Refiner(_StillBackend(), RefineConfig(iterations=4)), SelectionConfig(region_weight=0.0)).estimate(
        rgb, K, [detection], _Library(model))
    np.testing.assert_allclose(found[0].pose, starts[farthest], atol=1e-6)


class _EvenBackend(_StillBackend):
    """Zero flow, the same certainty for every pose: the backend cannot choose either."""

    def estimate(self, batch):
        mask = torch.as_tensor(batch.rendered_mask, dtype=torch.float32)
        return FlowEstimate(torch.zeros(*mask.shape, 2), 0.5 * mask, mask)  # (a mean of 0.5s is exact: a true tie)


@pytest.mark.parametrize("region_weight", [SelectionConfig.region_weight, 0.0])
def test_when_neither_scorer_nor_backend_can_choose_the_silhouette_that_splits_the_boxs_colours_is_kept(scene, region_weight):
    """A box alone: the flat scorer's hypotheses are turns at the box's depth; the colour-region cue
    keeps the one whose silhouette covers the object best, without it the first is kept."""
    model, pose, rgb, depth, mask = scene
    detection = Detection(None, None, 1, Detection.from_mask(mask, 1).bbox)
    coarse = CoarseEstimator(_FlatScorer(), _n_hypotheses(6))
    starts = coarse.best(rgb, K, model, detection.bbox).poses
    silhouettes = get_renderer().render(model, starts, K, W, H).mask
    iou = (silhouettes & mask).sum((1, 2)) / (silhouettes | mask).sum((1, 2))
    assert int(np.argmax(iou)) != 0
    found = PoseEstimator(coarse, Refiner(_EvenBackend(), RefineConfig(iterations=2)), SelectionConfig(region_weight=region_weight)).estimate(
        rgb, K, [detection], _Library(model))
    kept = int(np.argmin([np.abs(found[0].pose - s).max() for s in starts]))
    assert kept == (int(np.argmax(iou)) if region_weight else 0)


class _LargestScorer:
    """A scorer that prefers the largest silhouette (a stand-in for one that can tell poses apart)."""

    def score(self, view, renders):
        area = renders.mask.sum((1, 2)).astype(float)
        return area / area.max()


@pytest.mark.parametrize("second_weight", [SelectionConfig.box_second_weight, 0.0])
def test_a_box_with_a_second_scorer_is_picked_by_its_score_too(scene, second_weight):
    """`--scorer auto` for a box alone: the first scorer (the coarse model) rates the coarse stage's
    renders, not refined poses; the second's score then chooses among them as well."""
    model, pose, rgb, depth, mask = scene
    detection = Detection(None, None, 1, Detection.from_mask(mask, 1).bbox)
    coarse = CoarseEstimator(_FlatScorer(), _n_hypotheses(6), box_second=_LargestScorer())
    starts = coarse.best(rgb, K, model, detection.bbox).poses
    area = get_renderer().render(model, starts, K, W, H).mask.sum((1, 2))
    assert int(np.argmax(area)) != 0
    found = PoseEstimator(coarse, Refiner(_EvenBackend(), RefineConfig(iterations=2)),
                          SelectionConfig(region_weight=0.0, box_second_weight=second_weight)).estimate(rgb, K, [detection], _Library(model))
    kept = int(np.argmin([np.abs(found[0].pose - s).max() for s in starts]))
    assert kept == (int(np.argmax(area)) if second_weight else 0)


def test_with_depth_the_colours_are_not_a_cue(scene):
    """Beside the sensor's depth the region cue cost held-out objects (docs/benchmarks.md, section 2)."""
    model, pose, rgb, depth, mask = scene
    detection = Detection(None, None, 1, Detection.from_mask(mask, 1).bbox)
    found = [PoseEstimator(CoarseEstimator(_FlatScorer(), _n_hypotheses(4)), Refiner(_EvenBackend(), RefineConfig(iterations=2)),
                           SelectionConfig(region_weight=w)).estimate(rgb, K, [detection], _Library(model), depth)[0] for w in (1.0, 0.0)]
    np.testing.assert_array_equal(found[0].pose, found[1].pose)
    assert found[0].score == found[1].score


class _WatchingBackend(_StillBackend):
    """Keeps each observed crop it is given, with the part of the full image's `mask` it shows."""

    def __init__(self, mask):
        self.mask, self.seen = mask, []

    def estimate(self, batch):
        for observed, Kc in zip(batch.observed, batch.K):
            A = Kc @ np.linalg.inv(K)  # full image -> crop
            inside = cv2.warpAffine(self.mask.astype(np.uint8), A[:2], observed.shape[1::-1], flags=cv2.INTER_NEAREST) > 0
            self.seen.append((observed, inside))
        return super().estimate(batch)


@pytest.mark.parametrize("in_mask", [True, False])
def test_the_refiner_sees_a_masked_detection_without_its_clutter(scene, in_mask):
    model, pose, rgb, depth, mask = scene
    backend = _WatchingBackend(mask)
    PoseEstimator(CoarseEstimator(_FlatScorer(), _n_hypotheses(3)), Refiner(backend, RefineConfig(iterations=2)),
                  SelectionConfig(refine_in_mask=in_mask)).estimate(
        rgb, K, [Detection.from_mask(mask, 1)], _Library(model))
    assert len(backend.seen) == 3 + 3  # two iterations of three hypotheses (all screened)
    for observed, inside in backend.seen:
        assert 0.1 < inside.mean() < 0.9 and (observed[inside] > 0).any(-1).mean() > 0.99
        outside_blank = (observed[~inside] == 0).all(-1).mean()
        assert outside_blank == 1.0 if in_mask else outside_blank < 0.05


def test_render_proxy_is_light_and_looks_the_same(scene):
    from pathlib import Path

    from genflow_cli.coarse.proxy import coarse_proxy
    from genflow_cli.io.meshes import MeshLibrary

    model = MeshLibrary(Path(__file__).resolve().parents[1] / "examples" / "lmo" / "models").get(5)
    proxy = coarse_proxy(model, 4000)
    assert len(model.faces) > 40000 and len(proxy.faces) <= 4000
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [30, 60, -20], degrees=True).as_matrix()
    pose[:3, 3] = [0, 0, 4 * model.diameter]
    Kc = np.array([[500.0, 0, 64], [0, 500.0, 64], [0, 0, 1]])
    full, light = (get_renderer().render(m, pose, Kc, 128, 128) for m in (model, proxy))
    assert (full.mask & light.mask).sum() / (full.mask | light.mask).sum() > 0.97
    assert np.abs(full.rgb[full.mask & light.mask].astype(int) - light.rgb[full.mask & light.mask]).mean() < 10


def test_a_textured_models_proxy_keeps_its_texture_without_smearing_it_across_seams(scene):
    """Decimated too, to 4 times the triangles (a textured scan can have 300k): they take their texture
    coordinates from the nearest original vertices, except those that span a seam of the texture,
    which take one texel. The render stays close to the whole model's, nearer than with the
    coordinates carried over at the seams too."""
    from genflow_cli.coarse import proxy as proxies

    model = scene[0]
    assert model.is_textured and proxies.coarse_proxy(model, 4000) is model  # 8224 triangles: within 4 x 4000
    proxy = proxies.coarse_proxy(model, 500)
    assert len(proxy.faces) <= 4 * 500 and proxy.is_textured
    with pytest.MonkeyPatch.context() as m:
        m.setattr(proxies, "SEAM_SPREAD", np.inf)  # no triangle is taken for a seam
        smeared = proxies.coarse_proxy(model, 500)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [120, -40, 10], degrees=True).as_matrix()
    pose[:3, 3] = [0, 0, 4 * model.diameter]
    Kc = np.array([[500.0, 0, 64], [0, 500.0, 64], [0, 0, 1]])
    full, light, worse = (get_renderer().render(m, pose, Kc, 128, 128) for m in (model, proxy, smeared))
    both = full.mask & light.mask
    assert both.sum() / (full.mask | light.mask).sum() > 0.97
    seams, carried = (np.abs(full.rgb[both].astype(int) - r.rgb[both]).mean() for r in (light, worse))
    assert seams < 0.85 * carried  # measured: 5.0 against 6.8


def test_a_box_alone_gets_half_its_hypotheses_from_the_second_scorer(scene):
    model, _, rgb, _, mask = scene
    config = _n_hypotheses(4)
    box = Detection.from_mask(mask, 1).bbox
    pooled = CoarseEstimator(_FlatScorer(), config, box_second=ClassicalScorer())
    own = CoarseEstimator(_FlatScorer(), config).best(rgb, K, model, box).poses
    second = CoarseEstimator(ClassicalScorer(), config).best(rgb, K, model, box).poses
    poses = pooled.best(rgb, K, model, box).poses
    assert len(poses) == 4
    np.testing.assert_allclose(poses[:2], own[:2])
    np.testing.assert_allclose(poses[2:], second[:2])
    np.testing.assert_allclose(pooled.best(rgb, K, model, box, mask).poses,  # a masked detection: its own scorer's alone
                               CoarseEstimator(_FlatScorer(), config).best(rgb, K, model, box, mask).poses)
