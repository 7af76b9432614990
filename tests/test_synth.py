"""genflow synth: procedural objects, resting scenes without overlaps, BOP files that agree with renders
of their ground truth and score AR 1.0, toolkit-style scene_gt_info, determinism, the CLI, and the
on-the-fly refiner samples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from genflow_cli.eval import evaluate
from genflow_cli.geometry.camera import project
from genflow_cli.geometry.se3 import perturb_pose, rotation_error_deg
from genflow_cli.io.bop import BopDataset, read_targets
from genflow_cli.io.meshes import MeshLibrary, diameter_of, load_mesh
from genflow_cli.io.results import PoseEstimate
from genflow_cli.render import get_renderer
from genflow_cli.synth.generate import SynthConfig, generate_dataset
from genflow_cli.synth.gt_info import instance_truth
from genflow_cli.synth.objects import bake_colors, procedural_object
from genflow_cli.synth.samples import SampleGenerator, stack_samples
from genflow_cli.synth.scenes import make_scene
from genflow_cli.synth.sensor import SensorEffects
from genflow_cli.synth.writer import write_model_ply
from cli_helpers import assert_one_line_error, genflow, genflow_here

ROOT = Path(__file__).resolve().parents[1]
LMO_MODELS = ROOT / "examples" / "lmo" / "models"
W, H = 320, 240


def tiny(**changes) -> SynthConfig:
    settings = {"scenes": 1, "images_per_scene": 2, "objects_per_scene": 3, "distractors": 1, "width": W, "height": H, "seed": 3}
    return SynthConfig(**{**settings, **changes})


@pytest.fixture(scope="module")
def objects():
    return [procedural_object(np.random.default_rng([7, k]), k + 1) for k in range(3)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, objects) -> Path:
    root = tmp_path_factory.mktemp("clean") / "set"
    generate_dataset(root, objects, tiny())
    return root


@pytest.fixture(scope="module")
def noisy_twice(tmp_path_factory, objects) -> tuple[Path, Path]:
    """The same options and seed as `dataset` but with sensor effects, generated twice."""
    roots = [tmp_path_factory.mktemp(f"noisy{k}") / "set" for k in range(2)]
    for root in roots:
        generate_dataset(root, objects, tiny(sensor=SensorEffects()))
    return roots[0], roots[1]


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_procedural_objects_are_closed_textured_sized_and_reproducible(objects):
    for model in objects:
        assert 50.0 * 0.99 <= model.diameter <= 300.0 * 1.01
        assert model.diameter == pytest.approx(diameter_of(model.vertices), rel=1e-6)
        closed = trimesh.Trimesh(model.vertices, model.faces, process=True)  # merge the uv-seam copies
        assert closed.is_watertight and closed.volume > 0
        assert model.is_textured and model.texture.shape == (512, 768, 3)
        assert model.uv.min() >= 0.0 and model.uv.max() <= 1.0
        np.testing.assert_array_equal(model.colors, bake_colors(model.uv, model.texture))
        # vertex normals are unit and agree with the outward winding of the faces around them
        assert np.allclose(np.linalg.norm(model.normals, axis=1), 1.0, atol=1e-4)
        faces_normals = trimesh.Trimesh(model.vertices, model.faces, process=False).face_normals
        assert np.mean(np.sum(model.normals[model.faces].mean(1) * faces_normals, axis=1)) > 0.9
    again = procedural_object(np.random.default_rng([7, 0]), 1)
    np.testing.assert_array_equal(again.vertices, objects[0].vertices)
    np.testing.assert_array_equal(again.texture, objects[0].texture)
    assert len(objects[1].vertices) != len(objects[0].vertices) or not np.array_equal(objects[1].vertices, objects[0].vertices)


def test_written_model_reads_back_with_its_texture(objects, tmp_path):
    model = objects[0]
    path = write_model_ply(tmp_path, model)
    header = path.read_bytes().split(b"end_header")[0].decode()
    for line in ("format binary_little_endian 1.0", "comment TextureFile obj_000001.png", "property float x",
                 "property uchar red", "property float texture_u", "property list uchar int vertex_indices"):
        assert line in header
    loaded = load_mesh(path, obj_id=1)
    assert loaded.is_textured
    np.testing.assert_array_equal(loaded.texture, model.texture)
    def triangles(m):
        return np.sort(np.round(m.vertices[m.faces], 3).reshape(len(m.faces), -1), axis=0)
    np.testing.assert_array_equal(triangles(loaded), triangles(model))
    assert loaded.diameter == pytest.approx(model.diameter)


def test_scene_objects_rest_stably_on_the_plane_without_overlap(objects):
    rng = np.random.default_rng(11)
    scene = make_scene(rng, objects, objects[:2])
    assert [p.annotated for p in scene.placements].count(True) == 3 and len(scene.placements) == 5
    footprints = []
    for p in scene.placements:
        world = p.model.vertices.astype(np.float64) @ p.pose[:3, :3].T + p.pose[:3, 3]
        assert abs(world[:, 2].min()) < 1e-3  # touching the plane, not below it
        center_xy = p.pose[:2, 3]
        footprints.append((center_xy, np.linalg.norm(world[:, :2] - center_xy, axis=1).max()))
        # statically stable: the centre of mass lies above the contact patch
        com = trimesh.Trimesh(p.model.vertices, p.model.faces, process=True).center_mass @ p.pose[:3, :3].T + p.pose[:3, 3]
        contact = world[world[:, 2] < 1e-3 * p.model.diameter + 1e-3, :2]
        assert len(contact) >= 3 and Delaunay(contact).find_simplex(com[:2]) >= 0
    for i in range(len(footprints)):
        for j in range(i):
            (a, ra), (b, rb) = footprints[i], footprints[j]
            assert np.linalg.norm(a - b) >= ra + rb  # vertical prisms around them are disjoint


def test_dataset_reads_back_and_agrees_with_renders_of_its_ground_truth(dataset):
    ds = BopDataset(dataset)
    assert ds.scene_ids() == [0] and ds.im_ids(0) == [0, 1]
    camera = ds.camera()
    assert (camera.width, camera.height, camera.depth_scale) == (W, H, 0.1)
    library = MeshLibrary(ds.models_dir())
    infos = ds.models_info()
    assert sorted(infos) == library.obj_ids == [1, 2, 3]
    renderer = get_renderer()
    world_poses: dict[int, list[np.ndarray]] = {}
    for im_id in ds.im_ids(0):
        cam = ds.image_camera(0, im_id)
        assert ds.load_image(0, im_id).shape == (H, W, 3)
        depth = ds.load_depth(0, im_id)
        gts, gt_infos = ds.gt(0, im_id), ds.scene_gt_info(0)[im_id]
        assert len(gts) == 3 and len(gt_infos) == 3
        for gt_id, (gt, info) in enumerate(zip(gts, gt_infos)):
            model = library.get(gt.obj_id)
            assert infos[gt.obj_id].diameter == pytest.approx(model.diameter, rel=1e-5)
            out = renderer.render(model, gt.pose, cam.K, W, H)
            mask, visib = ds.load_mask(0, im_id, gt_id), ds.load_mask(0, im_id, gt_id, visib=True)
            np.testing.assert_array_equal(mask, out.mask[0])
            assert not (visib & ~mask).any()
            assert info.px_count_visib == visib.sum() and info.px_count_valid == (mask & (depth > 0)).sum()
            assert info.visib_fract == pytest.approx(info.px_count_visib / info.px_count_all)
            ys, xs = np.nonzero(visib)
            assert info.bbox_visib == (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
            if info.bbox_obj[0] >= 0 and info.bbox_obj[0] + info.bbox_obj[2] < W - 1 and info.bbox_obj[1] >= 0 \
                    and info.bbox_obj[1] + info.bbox_obj[3] < H - 1:
                assert info.px_count_all == mask.sum()
            # where the object is in front, the depth image holds its rendered depth (0.1 mm steps)
            front = visib & (np.abs(depth - out.depth[0]) < 1.0)
            assert front.sum() >= 0.9 * visib.sum()
            assert np.abs(depth - out.depth[0])[front].max() <= 0.05 + 1e-3
            world_poses.setdefault(gt.obj_id, []).append(np.linalg.inv(_w2c(cam)) @ gt.pose)
    for poses in world_poses.values():  # a static scene seen from two cameras
        np.testing.assert_allclose(poses[0], poses[1], atol=1e-6)
    targets = read_targets(dataset / "test_targets_bop19.json")
    for t in targets:
        fractions = [i.visib_fract for g, i in zip(ds.gt(0, t.im_id), ds.scene_gt_info(0)[t.im_id]) if g.obj_id == t.obj_id]
        assert max(fractions) >= 0.1 and t.inst_count == 1


def _w2c(cam) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cam.R_w2c, cam.t_w2c
    return T


def test_gt_info_counts_the_silhouette_beyond_the_image_and_tests_visibility_by_depth(objects):
    model, renderer = objects[0], get_renderer()
    K = np.array([[300.0, 0.0, (W - 1) / 2], [0.0, 300.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, 3] = (-W / 2 / 300.0 * 3 * model.diameter, 0.0, 3 * model.diameter)  # straddles the left border
    empty = np.zeros((H, W), np.float32)
    truth = instance_truth(renderer, model, pose, K, empty)
    K_large = K.copy()
    K_large[:2, 2] += (W, H)
    large = renderer.render(model, pose, K_large, 3 * W, 3 * H).mask[0]
    ys, xs = np.nonzero(large)
    assert truth.info.px_count_all == large.sum() > truth.mask.sum() > 0
    assert truth.info.bbox_obj == (xs.min() - W, ys.min() - H, xs.max() - xs.min(), ys.max() - ys.min())
    assert truth.info.bbox_obj[0] < 0
    assert truth.info.px_count_visib == truth.mask.sum()  # no depth reading: counted visible (bop19)
    assert truth.info.px_count_valid == 0
    rendered = renderer.render(model, pose, K, W, H).depth[0]
    near_front = np.where(rendered > 0, rendered - 10.0, 0).astype(np.float32)  # 10 mm in front: within delta
    assert instance_truth(renderer, model, pose, K, near_front).mask_visib.sum() == truth.mask.sum()
    occluder = np.where(rendered > 0, rendered - 20.0, 0).astype(np.float32)  # 20 mm in front: occluded
    occluded = instance_truth(renderer, model, pose, K, occluder)
    assert occluded.info.px_count_visib == 0 and occluded.info.bbox_obj == (-1, -1, -1, -1)


def test_same_seed_same_bytes_and_sensor_effects_leave_ground_truth_alone(dataset, noisy_twice):
    first, second = noisy_twice
    assert files_of(first) == files_of(second)
    clean, noisy = files_of(dataset), files_of(first)
    assert clean.keys() == noisy.keys()
    for name in clean:
        if name.endswith(("scene_gt.json", "scene_camera.json", "models_info.json")) or "/mask/" in name:
            assert clean[name] == noisy[name], name
    assert clean["test/000000/rgb/000000.png"] != noisy["test/000000/rgb/000000.png"]
    holes = [(BopDataset(r).load_depth(0, 0) == 0).mean() for r in (dataset, first)]
    assert holes[1] > holes[0]


def test_ground_truth_poses_score_ar_one_and_perturbed_ones_do_not(dataset):
    ds = BopDataset(dataset)
    gts = [(i, g) for i in ds.im_ids(0) for g in ds.gt(0, i)]
    exact = [PoseEstimate(0, i, g.obj_id, 1.0, g.R, g.t, 1.0) for i, g in gts]
    report = evaluate(exact, ds)
    assert report.ar == pytest.approx(1.0) and report.ar_vsd == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    noisy = [PoseEstimate(0, i, g.obj_id, 1.0, p[:3, :3], p[:3, 3], 1.0)
             for (i, g), p in zip(gts, perturb_pose(np.stack([g.pose for _, g in gts]), rng, 30.0, (40, 40, 150)))]
    assert evaluate(noisy, ds).ar < 0.5


def test_cli_synth_from_a_mesh_folder_and_one_line_errors(tmp_path):
    out = tmp_path / "set"
    result = genflow("synth", out, "--meshes", LMO_MODELS, "--procedural", "1", "--scenes", "1", "--images-per-scene", "1",
                     "--objects-per-scene", "3", "--distractors", "0", "--width", "160", "--height", "120")
    assert result.returncode == 0, result.stderr
    assert "1 images" in result.stdout
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert sorted(map(int, info)) == [1, 5, 6, 8, 9, 10, 11, 12, 13]  # LM-O ids, the new one after them
    assert "symmetries_discrete" in info["10"] and "symmetries_discrete" in info["11"]
    assert json.loads((out / "camera.json").read_text())["width"] == 160
    assert len(BopDataset(out).gt(0, 0)) == 3
    for args, words in (((out,), ("not empty",)), ((tmp_path / "b", "--meshes", tmp_path / "none"), ("mesh folder not found",)),
                        ((tmp_path / "c", "--scenes", "0"), ("--scenes",))):
        bad = genflow("synth", *args)
        lines = [line for line in bad.stderr.splitlines() if line.strip()]
        assert bad.returncode == 2 and len(lines) == 1 and "Traceback" not in bad.stderr
        assert all(w in lines[0] for w in words), lines[0]
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_cli_synth_refuses_images_no_memory_holds_before_writing(tmp_path):
    """100000 px a side ran out of memory in the first background, after the models were written:
    a traceback, and a folder that a rerun found not empty."""
    for option in ("--width", "--height"):
        assert_one_line_error(genflow_here("synth", tmp_path / "set", option, "100000"), option, "at most 8192")
    assert not (tmp_path / "set").exists()


@pytest.mark.parametrize("units", ["inch", "mm"])
def test_cli_synth_refuses_mesh_units_without_meshes(tmp_path, units):
    """--mesh-units is the --meshes files' unit: without them it did nothing, "inch" included."""
    result = genflow_here("synth", tmp_path / "set", "--procedural", "1", "--mesh-units", units, "--scenes", "1",
                          "--images-per-scene", "1", "--objects-per-scene", "1", "--distractors", "0", "--width", "64", "--height", "48")
    assert_one_line_error(result, "--mesh-units needs --meshes")
    assert not (tmp_path / "set").exists()


def test_refiner_samples_are_crop_pairs_around_the_initial_pose(objects):
    size = 128
    generator = SampleGenerator(objects=objects, seed=1, crop_size=size, sensor=None)
    rng = np.random.default_rng(5)
    samples = [generator.sample(rng) for _ in range(8)]
    renderer = get_renderer()
    for s in samples:
        model = objects[s.obj_index]
        assert s.rgb.shape == s.render_rgb.shape == (size, size, 3) and s.K.shape == (3, 3)
        rendered = renderer.render(model, s.pose_init, s.K, size, size)
        np.testing.assert_array_equal(rendered.mask[0], s.render_mask)
        np.testing.assert_array_equal(rendered.depth[0], s.render_depth)
        np.testing.assert_array_equal(renderer.render(model, s.pose_gt, s.K, size, size).mask[0], s.mask)
        # the crop is centred on the projection at the initial pose, whose box (in pixels counted,
        # one more than the extent) fills 1/1.4 of it
        uv = project(model.points, s.pose_init, s.K)
        centre, extent = (uv.min(0) + uv.max(0)) / 2, (uv.max(0) - uv.min(0)).max()
        uv_image = project(model.points, s.pose_init, s.image_K)
        extent_image = (uv_image.max(0) - uv_image.min(0)).max()
        np.testing.assert_allclose(centre, (size - 1) / 2, atol=1.0)
        assert extent == pytest.approx(size / 1.4 * extent_image / (extent_image + 1), rel=1e-3)
        # observed: the target's visible pixels lie in its GT silhouette, at its GT depth
        assert (s.mask_visib & s.mask).sum() >= 0.95 * s.mask_visib.sum() >= generator.min_visib_fract * 0.95 * s.mask.sum()
        gt_depth = renderer.render(model, s.pose_gt, s.K, size, size).depth[0]
        both = s.mask_visib & s.mask & (s.depth > 0)
        assert np.median(np.abs(s.depth - gt_depth)[both]) < 1.0
    angles = rotation_error_deg(np.stack([s.pose_gt[:3, :3] for s in samples]), np.stack([s.pose_init[:3, :3] for s in samples]))
    assert 5.0 < np.mean(angles) < 60.0  # the paper's noise: 15 degrees per Euler angle
    again = SampleGenerator(objects=objects, seed=1, crop_size=size, sensor=None).sample(np.random.default_rng(5))
    np.testing.assert_array_equal(again.rgb, samples[0].rgb)
    np.testing.assert_array_equal(again.pose_init, samples[0].pose_init)
    noisy = SampleGenerator(objects=objects, seed=1, crop_size=size).sample(np.random.default_rng(5))
    np.testing.assert_array_equal(noisy.pose_gt, samples[0].pose_gt)  # sensor effects touch pixels only
    assert not np.array_equal(noisy.rgb, samples[0].rgb)
    batch = stack_samples(samples[:3])
    assert batch["rgb"].shape == (3, size, size, 3) and batch["pose_gt"].shape == (3, 4, 4)
