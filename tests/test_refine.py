"""The refinement loop: the oracle's flow brings poses home, guards hold, `genflow refine` writes CSVs."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from genflow_cli.geometry.se3 import perturb_pose, rotation_error_deg
from genflow_cli.io.bop import read_camera, read_scene_gt
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.io.results import PoseEstimate, read_results, write_results
from genflow_cli.build import make_refiner
from genflow_cli.config import GuardConfig, RefineConfig
from genflow_cli.refine.oracle import OracleBackend
from genflow_cli.refine.refiner import Refiner
from genflow_cli.stages import STATUS_DIVERGED, FlowEstimate, RefineResult
from cli_helpers import damage_png_pixels, genflow

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def orthonormal(pose):
    u, _, vt = np.linalg.svd(pose[:3, :3])
    pose = pose.copy()
    pose[:3, :3] = u @ vt
    return pose


@pytest.fixture(scope="module")
def scene():
    camera = read_camera(EXAMPLE / "camera.json")
    gt = read_scene_gt(EXAMPLE / "scene_gt.json")[3]
    meshes = MeshLibrary(EXAMPLE / "models")
    truth = np.stack([orthonormal(g.pose) for g in gt])
    rng = np.random.default_rng(7)
    initial = np.stack([perturb_pose(p, rng) for p in truth])
    return read_rgb(EXAMPLE / "rgb" / "000003.png"), camera.K, [meshes.get(g.obj_id) for g in gt], truth, initial


def test_oracle_flow_recovers_the_pose_from_paper_noise(scene):
    image, K, models, truth, initial = scene
    result = Refiner(OracleBackend(), RefineConfig(iterations=5)).refine(image, K, models, initial, gt_poses=truth)
    assert result.status == ["ok"] * len(models)
    for pose, true in zip(result.poses, truth):
        assert rotation_error_deg(pose[:3, :3], true[:3, :3]) < 0.05
        assert np.linalg.norm(pose[:3, 3] - true[:3, 3]) < 0.5
    assert (result.accepted >= 1).all()
    assert ((0 <= result.scores) & (result.scores <= 1)).all()


class WildBackend:
    """Flow that throws every pixel 5000 px away: the guard must keep the last good pose."""

    name, guarded = "wild", False

    def estimate(self, batch):
        mask = torch.as_tensor(batch.rendered_mask, dtype=torch.float32)
        flow = torch.full((*mask.shape, 2), 5000.0)
        return FlowEstimate(flow, mask, mask)


def test_divergence_guard_keeps_the_last_good_pose(scene):
    image, K, models, _, initial = scene
    result = Refiner(WildBackend(), RefineConfig(iterations=3)).refine(image, K, models[:2], initial[:2])
    assert result.status == [STATUS_DIVERGED] * 2
    np.testing.assert_array_equal(result.poses, initial[:2])
    assert (result.accepted == 0).all()


class DoubtfulOracle(OracleBackend):
    """The true flow, but matched with certainty 0.5 everywhere."""

    def estimate(self, batch):
        estimate = super().estimate(batch)
        return FlowEstimate(estimate.flow, 0.5 * estimate.certainty, estimate.sensitivity)


def test_an_update_the_backend_is_unsure_of_is_refused(scene):
    image, K, models, truth, initial = scene
    refused = Refiner(DoubtfulOracle(), RefineConfig(iterations=2, guards=GuardConfig(min_certainty=0.7))).refine(image, K, models[:2], initial[:2], gt_poses=truth[:2])
    assert refused.status == ["ok"] * 2 and (refused.accepted == 0).all()
    np.testing.assert_array_equal(refused.poses, initial[:2])
    assert np.all((refused.certainty > 0.3) & (refused.certainty <= 0.5))  # the mean over each render
    kept = Refiner(DoubtfulOracle(), RefineConfig(iterations=2, guards=GuardConfig(min_certainty=0.4))).refine(image, K, models[:2], initial[:2], gt_poses=truth[:2])
    assert (kept.accepted == 2).all()
    assert all(np.linalg.norm(p[:3, 3] - t[:3, 3]) < 1.0 for p, t in zip(kept.poses, truth[:2]))




def test_refine_command_on_dataset_and_folder(tmp_path, scene):
    _, _, models, truth, initial = scene
    dataset = tmp_path / "lmo"
    scene_dir = dataset / "test" / "000002"
    scene_dir.mkdir(parents=True)
    shutil.copytree(EXAMPLE / "models", dataset / "models")
    shutil.copy(EXAMPLE / "camera.json", dataset / "camera.json")
    for name in ("rgb", "depth"):
        shutil.copytree(EXAMPLE / name, scene_dir / name)
    for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
        shutil.copy(EXAMPLE / name, scene_dir / name)
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(2, 3, m.obj_id, 1.0, p[:3, :3], p[:3, 3]) for m, p in zip(models[:3], initial[:3])])

    out = tmp_path / "oracle.csv"
    result = genflow("refine", "--dataset", dataset, "--init", init, "--out", out, "--backend", "oracle", "--no-depth")
    assert result.returncode == 0, result.stderr
    rows = read_results(out)
    assert [r.obj_id for r in rows] == [m.obj_id for m in models[:3]]
    assert len({r.time for r in rows}) == 1 and rows[0].time > 0
    for row, true in zip(rows, truth[:3]):
        assert np.linalg.norm(row.t - true[:3, 3]) < 1.0

    out = tmp_path / "classical.csv"
    result = genflow("refine", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--init", init, "--out", out, "--iterations", 2, "--viz", tmp_path / "viz", "--backend", "classical")
    assert result.returncode == 0, result.stderr
    assert len(read_results(out)) == 3
    assert (tmp_path / "viz" / "000002_000003.png").is_file()

    result = genflow("refine", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--init", init, "--out", out, "--backend", "oracle")
    assert result.returncode == 2 and "needs ground truth" in result.stderr


def render_over_floor(model, floor_gap_mm: float, folder: Path):
    """RGB-D of `model` 800 mm away, over a floor `floor_gap_mm` behind it, and its true pose."""
    import trimesh

    from genflow_cli.io.meshes import load_mesh
    from genflow_cli.render import get_renderer

    trimesh.creation.box(extents=(800, 800, 10)).export(folder / "floor.ply")
    floor = load_mesh(folder / "floor.ply", 99)
    truth = np.eye(4)
    truth[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]]) @ np.array([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]])
    truth[:3, 3] = (20, -10, 800)
    floor_pose = np.eye(4)
    floor_pose[:3, 3] = (0, 0, 800 + floor_gap_mm)
    K = read_camera(EXAMPLE / "camera.json").K
    rendered = get_renderer().render_scene([model, floor], np.stack([truth, floor_pose]), K, 640, 480)
    return rendered.rgb, rendered.depth, K, truth


def test_depth_alignment_recovers_a_rendered_rgbd_scene(scene, tmp_path):
    """A rendered RGB-D image with a known pose: the classical backend's flow is poor, but the depth
    step (ICP against the sensor's depth) brings the pose home."""

    drill = next(m for m in scene[2] if m.obj_id == 5)
    rgb, depth, K, truth = render_over_floor(drill, 200, tmp_path)
    initial = perturb_pose(truth, np.random.default_rng(3), rot_std_deg=5.0, trans_std_mm=(5.0, 5.0, 20.0))
    result = make_refiner(backend="classical", iterations=5, starts=1).refine(rgb, K, [drill], initial[None], depth)
    before = np.linalg.norm(initial[:3, 3] - truth[:3, 3])
    after = np.linalg.norm(result.poses[0][:3, 3] - truth[:3, 3])
    assert after < 2.0 < before
    assert rotation_error_deg(result.poses[0][:3, :3], truth[:3, :3]) < 1.5


def test_depth_alignment_recovers_the_papers_noise(scene, tmp_path):
    """A start as far off as the paper's noise often is (25 degrees, 50 mm too near, 14 mm aside)
    for a small object close to the floor, where a plain ICP slides off (to 66 degrees): the depth
    fix, mean shift and turned starts bring it home."""
    from scipy.spatial.transform import Rotation


    ape = next(m for m in scene[2] if m.obj_id == 1)
    rgb, depth, K, truth = render_over_floor(ape, 0.8 * ape.diameter, tmp_path)
    initial = truth.copy()
    axis = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    initial[:3, :3] = truth[:3, :3] @ Rotation.from_rotvec(np.radians(25) * axis).as_matrix()
    initial[:3, 3] += (10, 10, -50)
    result = make_refiner(backend="classical", iterations=5, starts=1).refine(rgb, K, [ape], initial[None], depth)
    assert np.linalg.norm(result.poses[0][:3, 3] - truth[:3, 3]) < 2.0
    assert rotation_error_deg(result.poses[0][:3, :3], truth[:3, :3]) < 2.0


def test_depth_alignment_does_not_turn_what_the_depth_cannot_see(scene):
    """A cylinder turned about its own axis looks the same to the depth: the translation is fixed,
    and the turn is left about as it was (not traded for another that the depth likes as much)."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from genflow_cli.io.meshes import ObjectModel
    from genflow_cli.refine.depth import DepthRefiner
    from genflow_cli.render import get_renderer

    _, K, _, _, _ = scene
    mesh = trimesh.creation.cylinder(radius=40, height=120, sections=64)
    points = trimesh.sample.sample_surface(mesh, 2048, seed=0)[0]
    grey = np.full((len(mesh.vertices), 3), 0.6, np.float32)
    cylinder = ObjectModel(0, None, mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32),
                           mesh.vertex_normals.astype(np.float32), grey, diameter=float(np.hypot(80, 120)),
                           points=points.astype(np.float32))
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("x", 60, degrees=True).as_matrix()
    truth[:3, 3] = (0, 0, 700)
    rendered = get_renderer().render(cylinder, truth[None], K[None], 640, 480)
    initial = truth.copy()
    initial[:3, :3] = truth[:3, :3] @ Rotation.from_euler("z", 35, degrees=True).as_matrix()  # about its axis
    initial[:3, 3] += (5, -5, 30)
    refiner = make_refiner(backend="classical", iterations=5, starts=1)
    assert isinstance(refiner.depth_refiner, DepthRefiner)
    result = refiner.refine(rendered.rgb[0], K, [cylinder], initial[None], rendered.depth[0])
    assert np.linalg.norm(result.poses[0][:3, 3] - truth[:3, 3]) < 2.0
    assert rotation_error_deg(result.poses[0][:3, :3], truth[:3, :3]) < 42.0  # free to wander, it went to 60


def test_one_bad_image_is_reported_and_skipped(tmp_path, scene):
    """A run over a folder where one image's pixels do not decode: the others are refined and written."""
    _, _, models, _, initial = scene
    images = tmp_path / "rgb"
    images.mkdir()
    shutil.copy(EXAMPLE / "rgb" / "000003.png", images / "000003.png")
    shutil.copy(EXAMPLE / "rgb" / "000003.png", images / "000004.png")
    damage_png_pixels(images / "000004.png")  # the file looks whole, its pixels do not decode
    init = tmp_path / "init.csv"
    pose = initial[0]
    write_results(init, [PoseEstimate(2, im_id, models[0].obj_id, 1.0, pose[:3, :3], pose[:3, 3]) for im_id in (3, 4)])
    out = tmp_path / "refined.csv"
    result = genflow("refine", images, "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--init", init, "--out", out, "--iterations", 1)
    assert result.returncode == 1
    assert "image 4" in result.stderr and "skipped" in result.stderr and "Traceback" not in result.stderr
    assert [r.im_id for r in read_results(out)] == [3]


class _RecordingRefiner:
    """Stands in for the refiner in `run_refine`: keeps the masks it is given, returns the poses."""

    class backend:
        name = "recording"

    def __init__(self):
        self.masks = None

    def refine(self, image, K, models, poses, depth=None, gt_poses=None, masks=None):
        self.masks = masks
        n = len(poses)
        return RefineResult(poses, np.ones(n), ["ok"] * n, np.zeros(n, np.int64), np.ones(n))


def test_refine_with_detections_hands_each_pose_its_objects_mask(tmp_path, scene):
    from genflow_cli.io.detections import Detection, load_detections, write_detections
    from genflow_cli.pipeline import prepare_refine_folder, run_refine

    _, _, models, _, initial = scene
    library = MeshLibrary(EXAMPLE / "models")
    detections = load_detections(EXAMPLE / "detections.json")
    by_obj = {d.obj_id: d for d in detections}
    far = Detection(2, 3, models[1].obj_id, (0.0, 0.0, 20.0, 20.0))  # a second detection of the object, elsewhere
    dets = tmp_path / "dets.json"
    write_detections(dets, [d for d in detections if d.obj_id != models[2].obj_id] + [far])  # object 3: none
    init = tmp_path / "init.csv"
    write_results(init, [PoseEstimate(2, 3, m.obj_id, 1.0, p[:3, :3], p[:3, 3]) for m, p in zip(models[:3], initial[:3])])

    jobs = prepare_refine_folder(EXAMPLE / "rgb", EXAMPLE / "camera.json", init, library, detections=dets)
    refiner = _RecordingRefiner()
    assert run_refine(jobs, library, refiner, tmp_path / "out.csv") == 1
    for model, mask in zip(models[:2], refiner.masks[:2]):
        np.testing.assert_array_equal(mask, by_obj[model.obj_id].mask())
    assert refiner.masks[2] is None

    jobs = prepare_refine_folder(EXAMPLE / "rgb", EXAMPLE / "camera.json", init, library)
    run_refine(jobs, library, refiner, tmp_path / "out.csv")
    assert refiner.masks is None


def test_within_a_mask_the_sensor_depth_refuses_a_flow_that_pulls_the_object_nearer(scene, tmp_path):
    """What a mask 3 px too large does to the flow (it aligns the render with the mask's edge): every
    iteration the flow says the object is 60 mm nearer than it is. From the true pose, refined within
    the mask with the sensor's depth, the pose stays where the depth puts it instead of following the
    flow on every other iteration."""
    from genflow_cli.refine.depth import DepthRefiner
    from genflow_cli.render import get_renderer

    drill = next(m for m in scene[2] if m.obj_id == 5)
    rgb, depth, K, truth = render_over_floor(drill, 200, tmp_path)
    mask = get_renderer().render(drill, truth, K, rgb.shape[1], rgb.shape[0]).mask[0]
    nearer = truth.copy()
    nearer[:3, 3] *= (800 - 60) / 800  # along the line of sight: the same silhouette, larger
    refiner = Refiner(OracleBackend(), RefineConfig(iterations=3), depth_refiner=DepthRefiner())
    result = refiner.refine(rgb, K, [drill], truth[None], depth, gt_poses=nearer[None], masks=[mask])
    assert np.linalg.norm(result.poses[0][:3, 3] - truth[:3, 3]) < 5.0
    assert rotation_error_deg(result.poses[0][:3, :3], truth[:3, :3]) < 2.0


def test_a_network_trained_with_a_mask_band_sees_the_mask_grown_by_it(scene):
    """`mask_band_px`: the crop is blanked outside the detection's mask grown by the band the network
    was trained with, so that clutter just outside a mask a few pixels too small is still shown."""
    from genflow_cli.geometry.camera import grown

    image, K, models, truth, _ = scene
    mask = np.zeros(image.shape[:2], bool)
    centre = (K[:2, :2] @ (truth[0, :3, 3][:2] / truth[0, 2, 3]) + K[:2, 2]).astype(int)
    mask[centre[1] - 20: centre[1] + 20, centre[0] - 20: centre[0] + 20] = True
    plain = Refiner(OracleBackend(), RefineConfig(crop_size=128))
    shown = {}
    for band in (0, 6):
        banded = Refiner(OracleBackend(), RefineConfig(crop_size=128, mask_band_px=band))
        batch = banded._batch(image, None, K, models[:1], truth[:1], truth[:1], [mask])
        shown[band] = batch.observed[0].any(-1).sum()
        expected = plain._batch(image, None, K, models[:1], truth[:1], truth[:1], [grown(mask, band)])
        np.testing.assert_array_equal(batch.observed, expected.observed)
    assert shown[6] > 1.2 * shown[0]
