"""Renderer: analytic depth, lifting pixels back onto the mesh, silhouettes, textures, batching, scenes."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from genflow_cli.io.meshes import MeshLibrary, ObjectModel
from genflow_cli.render import Light, get_renderer
from genflow_cli.render import renderer as renderer_module

LMO_MODELS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-dev" / "models"
FLAT = Light(ambient=1.0, diffuse=0.0)  # colours come out exactly as the model's
W, H = 160, 120
K = np.array([[200.0, 0.0, 79.5], [0.0, 210.0, 59.5], [0.0, 0.0, 1.0]])


def model_of(mesh: trimesh.Trimesh, color=(0.7, 0.7, 0.7), uv=None, texture=None) -> ObjectModel:
    vertices = np.asarray(mesh.vertices, np.float32)
    return ObjectModel(
        obj_id=0,
        path=Path("generated"),
        vertices=vertices,
        faces=np.asarray(mesh.faces, np.int32),
        normals=np.asarray(mesh.vertex_normals, np.float32),
        colors=np.tile(np.asarray(color, np.float32), (len(vertices), 1)),
        uv=uv,
        texture=texture,
        diameter=float(np.ptp(vertices, axis=0).max()),
    )


def quad(size: float) -> trimesh.Trimesh:
    """A square in the model's z = 0 plane, centred on the origin (lit on both sides)."""
    s = size / 2
    vertices = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float64)
    return trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False)


def pose_of(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 600.0)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = t
    return pose


def rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) K^-1 (u, v, 1) at every pixel centre: camera point = depth * ray."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T


def lift_to_model(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, mask: np.ndarray) -> np.ndarray:
    points = depth[mask][:, None] * rays(K, depth.shape[1], depth.shape[0])[mask]
    return (points - pose[:3, 3]) @ pose[:3, :3]


def distance_to_mesh(points: np.ndarray, model: ObjectModel, candidates: int = 32) -> np.ndarray:
    """Distance of each point to the nearest of its `candidates` nearest triangles (by centroid).

    trimesh.proximity would need rtree, which is not a dependency; the true distance can only be
    smaller than this bound.
    """
    triangles = model.vertices[model.faces].astype(np.float64)
    _, nearest = cKDTree(triangles.mean(1)).query(points, k=candidates)
    closest = trimesh.triangles.closest_point(
        triangles[nearest.ravel()], np.repeat(points, candidates, axis=0)
    )
    return (
        np.linalg.norm(closest - np.repeat(points, candidates, axis=0), axis=1).reshape(-1, candidates).min(1)
    )


def silhouette_of(model: ObjectModel, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The projected triangles filled with cv2 at 5x resolution, sampled at the pixel centres.

    cv2 fills the pixels an edge touches; at 5x that widens the silhouette by only 0.1 pixel.
    """
    scale, shift = 5, 4
    camera = model.vertices @ pose[:3, :3].T + pose[:3, 3]
    pixels = camera[:, :2] / camera[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    triangles = np.round((pixels[model.faces] * scale + scale // 2) * (1 << shift)).astype(np.int32)
    fine = np.zeros((height * scale, width * scale), np.uint8)
    for triangle in triangles:  # one by one: cv2.fillPoly would cancel where triangles overlap
        cv2.fillConvexPoly(fine, triangle, 1, lineType=cv2.LINE_8, shift=shift)
    return fine[scale // 2 :: scale, scale // 2 :: scale].astype(bool)


@pytest.fixture(scope="module")
def renderer():
    return get_renderer()


@pytest.fixture(scope="module")
def sphere() -> ObjectModel:
    return model_of(trimesh.creation.icosphere(subdivisions=4, radius=60.0), color=(0.2, 0.6, 0.9))


@pytest.fixture(scope="module")
def lmo_model() -> ObjectModel:
    if not LMO_MODELS.is_dir():
        pytest.skip(f"shared LM-O data not found at {LMO_MODELS}")
    return MeshLibrary(LMO_MODELS).get(5)


def test_get_renderer_is_one_instance():
    assert get_renderer() is get_renderer()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_gets_a_clear_error_not_a_hang(renderer):
    pid = os.fork()
    if pid == 0:  # child: must not touch the parent's OpenGL context
        try:
            get_renderer()
        except RuntimeError:
            os._exit(0)
        os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_fronto_parallel_plane_depth_and_colour(renderer):
    out = renderer.render(model_of(quad(4000.0), color=(0.2, 0.4, 0.6)), pose_of(), K, W, H, FLAT)
    assert out.rgb.shape == (1, H, W, 3) and out.depth.shape == (1, H, W) and out.mask.shape == (1, H, W)
    assert out.rgb.dtype == np.uint8 and out.depth.dtype == np.float32 and out.mask.dtype == bool
    assert out.mask.all()
    assert np.abs(out.depth - 600.0).max() < 0.5
    assert np.abs(out.rgb.astype(int) - np.round(np.array([0.2, 0.4, 0.6]) * 255)).max() <= 1


def test_tilted_plane_depth_is_analytic(renderer):
    pose = pose_of(rotvec=(np.radians(35), np.radians(-20), 0.3), t=(30.0, -20.0, 700.0))
    out = renderer.render(model_of(quad(5000.0)), pose, K, W, H)
    normal, point = pose[:3, 2], pose[:3, 3]  # the quad's plane in the camera frame
    ray = rays(K, W, H)
    expected = (normal @ point) / (ray @ normal)
    assert out.mask[0].all()
    assert np.abs(out.depth[0] - expected).max() < 0.5


def test_pixel_centres_and_rows_follow_opencv(renderer):
    """A square projecting to u in [10.25, 20.25], v in [5.25, 12.25] covers columns 11..20, rows 6..12."""
    z = 500.0
    u0, u1, v0, v1 = 10.25, 20.25, 5.25, 12.25
    corners = np.array([[u0, v0, 1], [u1, v0, 1], [u1, v1, 1], [u0, v1, 1]]) @ np.linalg.inv(K).T * z
    mesh = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    out = renderer.render(model_of(mesh), np.eye(4), K, W, H)
    rows, cols = np.nonzero(out.mask[0])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (6, 12, 11, 20)
    assert out.mask[0].sum() == 7 * 10


@pytest.mark.parametrize("which", ["sphere", "lmo_model"])
def test_lifted_pixels_lie_on_the_mesh(renderer, which, request):
    model = request.getfixturevalue(which)
    pose = pose_of(rotvec=(0.4, -1.1, 2.0), t=(10.0, -15.0, 4 * model.diameter))
    out = renderer.render(model, pose, K, W, H)
    assert out.mask.sum() > 500
    points = lift_to_model(out.depth[0], K, pose, out.mask[0])
    points = points[np.random.default_rng(0).choice(len(points), 300, replace=False)]
    distance = distance_to_mesh(points, model)
    assert np.median(distance) < 0.1 and distance.max() < 1.0


@pytest.mark.parametrize("which", ["sphere", "lmo_model"])
def test_mask_matches_projected_triangles(renderer, which, request):
    model = request.getfixturevalue(which)
    pose = pose_of(rotvec=(-0.7, 0.5, 0.2), t=(-5.0, 8.0, 2 * model.diameter))
    mask = renderer.render(model, pose, K, W, H).mask[0]
    silhouette = silhouette_of(model, pose, K, W, H)
    iou = (mask & silhouette).sum() / (mask | silhouette).sum()
    assert iou > 0.98
    ring = np.ones((3, 3), np.uint8)
    border = cv2.dilate(silhouette.astype(np.uint8), ring) != cv2.erode(silhouette.astype(np.uint8), ring)
    assert not (mask != silhouette)[~border].any()


def test_texture_colours_and_orientation(renderer):
    """Quadrants of the image (top row first) show up where the uv (v up) puts them."""
    colours = {
        "top_left": (255, 0, 0),
        "top_right": (0, 255, 0),
        "bottom_left": (0, 0, 255),
        "bottom_right": (255, 255, 0),
    }
    image = np.zeros((64, 64, 3), np.uint8)
    image[:32, :32], image[:32, 32:] = colours["top_left"], colours["top_right"]
    image[32:, :32], image[32:, 32:] = colours["bottom_left"], colours["bottom_right"]
    mesh = quad(200.0)
    uv = (mesh.vertices[:, :2] / 200.0 + 0.5).astype(np.float32)  # (0, 0) at model (-x, -y)
    model = model_of(mesh, uv=uv, texture=image)
    # Turned half a turn about x, the model's +y points down the image and +x stays right:
    # uv v = 1 (the image's top row) sits at model +y, i.e. at the bottom of the rendered image.
    pose = pose_of(rotvec=(np.pi, 0.0, 0.0), t=(0.0, 0.0, 400.0))
    out = renderer.render(model, pose, K, W, H, FLAT)
    rgb = out.rgb[0].astype(int)

    def at(x: float, y: float) -> np.ndarray:
        p = pose[:3, :3] @ [x, y, 0.0] + pose[:3, 3]
        u, v = (K @ p)[:2] / p[2]
        return rgb[int(round(v)), int(round(u))]

    assert np.abs(at(-50, 50) - colours["top_left"]).max() <= 1
    assert np.abs(at(50, 50) - colours["top_right"]).max() <= 1
    assert np.abs(at(-50, -50) - colours["bottom_left"]).max() <= 1
    assert np.abs(at(50, -50) - colours["bottom_right"]).max() <= 1


def test_lighting_follows_the_light(renderer):
    model = model_of(quad(4000.0), color=(1.0, 1.0, 1.0))
    tilted = pose_of(rotvec=(np.radians(60), 0.0, 0.0))
    facing = renderer.render(model, pose_of(), K, W, H, Light(direction=(0, 0, 1), ambient=0.2, diffuse=0.8))
    grazing = renderer.render(model, tilted, K, W, H, Light(direction=(0, 0, 1), ambient=0.2, diffuse=0.8))
    red = renderer.render(model, pose_of(), K, W, H, Light(color=(1.0, 0.0, 0.0), ambient=1.0, diffuse=0.0))
    assert np.abs(facing.rgb.astype(int) - 255).max() <= 1
    assert np.abs(grazing.rgb.astype(int) - round(255 * (0.2 + 0.8 * np.cos(np.radians(60))))).max() <= 2
    assert (red.rgb[..., 0] >= 254).all() and (red.rgb[..., 1:] == 0).all()


@pytest.mark.parametrize("t", [(0.0, 0.0, -1000.0), (0.0, 0.0, -60.0), (0.0, 0.0, np.nan)])
def test_pose_behind_the_camera_renders_empty(renderer, sphere, t):
    out = renderer.render(sphere, pose_of(t=t), K, W, H)
    assert not out.mask.any() and not out.depth.any() and not out.rgb.any()


def test_camera_inside_the_bounding_sphere_renders_what_is_in_front(renderer):
    box = model_of(trimesh.creation.box(extents=(400.0, 400.0, 400.0)))
    out = renderer.render(box, pose_of(t=(0.0, 0.0, 0.0)), K, W, H)  # camera at the box's centre
    assert out.mask.all() and np.abs(out.depth - 200.0).max() < 0.5


@pytest.mark.parametrize("tiles_per_framebuffer", [None, 2])
def test_batched_render_equals_single_renders(renderer, sphere, tiles_per_framebuffer, monkeypatch):
    if tiles_per_framebuffer:  # the batch then spans several framebuffer fills
        monkeypatch.setattr(renderer_module, "MAX_FBO_PIXELS", tiles_per_framebuffer * W * H)
    rng = np.random.default_rng(1)
    translations = rng.uniform((-40, -30, 300), (40, 30, 900), size=(7, 3))
    poses = np.stack([pose_of(rotvec, t) for rotvec, t in zip(rng.normal(size=(7, 3)), translations)])
    poses[3, 2, 3] = -500.0  # one behind the camera, in the middle of the batch
    Ks = np.repeat(K[None], 7, axis=0)
    Ks[:, 0, 0] *= rng.uniform(0.8, 1.2, size=7)
    batch = renderer.render(sphere, poses, Ks, W, H)
    assert batch.rgb.shape == (7, H, W, 3)
    for i in range(7):
        single = renderer.render(sphere, poses[i], Ks[i], W, H)
        assert (single.mask[0] != batch.mask[i]).sum() <= 2
        both = single.mask[0] & batch.mask[i]
        # A tile's offset moves its vertices by up to 1/256 pixel (fixed-point snapping).
        assert np.abs(single.depth[0][both] - batch.depth[i][both]).max(initial=0) < 0.05
        assert np.abs(single.rgb[0][both].astype(int) - batch.rgb[i][both]).max(initial=0) <= 1
    assert not batch.mask[3].any()
    shared_k = renderer.render(sphere, poses[:2], K, W, H)
    assert shared_k.rgb.shape == (2, H, W, 3)
    with pytest.raises(ValueError):
        renderer.render(sphere, poses[:3], Ks[:2], W, H)


def test_buffers_are_uploaded_once(renderer):
    model = model_of(trimesh.creation.box(extents=(50.0, 60.0, 70.0)))
    before = renderer.n_uploads
    first = renderer.render(model, pose_of(), K, W, H)
    assert renderer.n_uploads == before + 1
    second = renderer.render(model, pose_of(), K, W, H)
    renderer.render(model, np.stack([pose_of()] * 3), K, W, H)
    assert renderer.n_uploads == before + 1
    assert np.array_equal(first.depth, second.depth)


def test_scene_z_buffers_objects_against_each_other(renderer, sphere):
    near_box = model_of(trimesh.creation.box(extents=(60.0, 60.0, 60.0)), color=(1.0, 0.0, 0.0))
    poses = np.stack(
        [pose_of(t=(0.0, 0.0, 700.0)), pose_of(t=(20.0, 10.0, 450.0)), pose_of(t=(0.0, 0.0, -300.0))]
    )
    background = np.full((H, W, 3), 17, np.uint8)
    scene = renderer.render_scene([sphere, near_box, sphere], poses, K, W, H, FLAT, background=background)
    assert scene.rgb.shape == (H, W, 3) and scene.depth.shape == (H, W) and scene.instance.dtype == np.int16
    alone = [renderer.render(m, p, K, W, H, FLAT) for m, p in zip([sphere, near_box], poses[:2])]
    depths = np.stack([np.where(a.mask[0], a.depth[0], np.inf) for a in alone])
    expected_instance = np.where(np.isinf(depths.min(0)), -1, depths.argmin(0))
    disagree = scene.instance != expected_instance
    assert disagree.sum() <= 0.002 * H * W  # only where the two surfaces are within rounding of each other
    assert set(np.unique(scene.instance)) == {-1, 0, 1}
    agree = ~disagree & (scene.instance >= 0)
    assert np.abs(scene.depth[agree] - depths.min(0)[agree]).max() < 0.5
    assert (scene.depth[scene.instance < 0] == 0).all() and (scene.rgb[scene.instance < 0] == 17).all()
    assert (scene.rgb[scene.instance == 1] == (255, 0, 0)).all()


@pytest.mark.parametrize("mesh, culls", [
    (trimesh.creation.icosphere(subdivisions=3, radius=50.0), True),  # closed, wound outward
    (trimesh.creation.box((80.0, 50.0, 30.0)), True),
    (trimesh.Trimesh(trimesh.creation.box((80.0, 50.0, 30.0)).vertices, trimesh.creation.box((80.0, 50.0, 30.0)).faces[:, ::-1]), False),  # inside out
    (trimesh.Trimesh(trimesh.creation.box((80.0, 50.0, 30.0)).vertices, trimesh.creation.box((80.0, 50.0, 30.0)).faces[2:]), False),  # one side open
    (quad(80.0), False),  # single-sided
])
def test_back_faces_are_skipped_only_where_nothing_changes(renderer, mesh, culls):
    model = model_of(mesh, color=(0.3, 0.5, 0.7))
    poses = np.stack([pose_of(rotvec, t=(20.0, -10.0, 400.0)) for rotvec in Rotation.random(12, random_state=1).as_rotvec()])
    out = renderer.render(model, poses, K, W, H)
    gpu = renderer._meshes(model)
    assert gpu.cull is culls
    with renderer.ctx:
        rgb, depth = renderer._draw_batch(gpu, poses, np.broadcast_to(K, (12, 3, 3)), W, H, cull=False)
    differ = (rgb != out.rgb).any(-1) | (depth != out.depth)
    assert differ.sum() <= 0.005 * out.mask.sum()  # culled or not, what is drawn is what the whole mesh shows
