"""Scenes: objects resting on a textured support plane, seen by random cameras under random lights.

The world frame has the plane at z = 0 and z up, in millimetres. An object rests on a facet of its
convex hull on which it is statically stable (its centre of mass projects inside the facet), turned
by a random angle about the vertical. Objects never interpenetrate: their footprints, circles
around their vertical axes, are placed by rejection sampling without overlap (no physics engine).
A view is a camera (K near real ones, a viewpoint on a sphere around the scene looking at it, some
roll) and a directional light from above with a random colour and ambient level; in the photo-like
world (world.py) also one to three coloured lights with shadows and a material for every object.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from ..io.meshes import ObjectModel
from ..render import Light, Lighting, Material
from .textures import floor_texture

PACKING = 0.45  # fraction of the scene disk covered by footprints
FOOTPRINT_GAP_MM = 5.0
CLUTTER_PACKING = 0.7  # tabletop clutter: objects nearly touching
CLUTTER_GAP_MM = 0.5
METAL_PROB = 0.15
FLOOR_MATERIAL = Material(roughness=0.8)  # a matte support plane, where no material is drawn
PLACEMENT_TRIES = 60
ELEVATION_DEG = (20.0, 80.0)
ROLL_DEG = 20.0
FX_RANGE = (500.0, 1100.0)  # at 640 px width; scaled with the width
FILL = (0.6, 1.2)  # the scene's radius spans this fraction of half the image's smaller side
DISTANCE_MM = (250.0, 3000.0)
FLOOR_SIZE_MM = (3000.0, 4000.0)


_resting: dict[int, tuple[weakref.ref, tuple[np.ndarray, np.ndarray]]] = {}


def resting_rotations(model: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """(R (n, 3, 3), weights (n,)): rotations that set the model on each statically stable facet of
    its convex hull, with that facet's area as weight (large flat sides are likelier, as when objects
    are put down). Computed once per model (kept while the model lives)."""
    entry = _resting.get(id(model))
    if entry is None or entry[0]() is not model:
        for key in [k for k, (ref, _) in _resting.items() if ref() is None]:
            del _resting[key]
        entry = (weakref.ref(model), _stable_rotations(model.vertices.astype(np.float64), model.faces))
        _resting[id(model)] = entry
    return entry[1]


def _stable_rotations(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hull = ConvexHull(vertices)
    mesh = trimesh.Trimesh(vertices, faces, process=True)  # merged: uv-seam copies would open it
    com = mesh.center_mass if mesh.is_watertight else vertices[hull.vertices].mean(0)
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    # coplanar hull triangles form one facet: group by their plane, rounded
    keys = np.round(np.column_stack([normals, offsets / max(np.ptp(vertices, 0).max(), 1e-9)]), 4)
    _, facet = np.unique(keys, axis=0, return_inverse=True)
    facet = facet.reshape(-1)
    tri = vertices[hull.simplices]  # (T, 3, 3)
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # the centre of mass dropped onto each triangle's plane, and whether it lands inside the triangle
    foot = com - (normals @ com + offsets)[:, None] * normals
    inside = _in_triangle(foot, tri)
    stable = np.zeros(facet.max() + 1, bool)
    np.logical_or.at(stable, facet, inside)
    facet_area = np.bincount(facet, areas)
    rotations, weights = [], []
    for f in np.flatnonzero(stable):
        n = normals[facet == f][0]
        rotations.append(_rotation_between(n, np.array([0.0, 0.0, -1.0])))
        weights.append(facet_area[f])
    if not rotations:  # cannot happen for a closed hull, but keep a valid answer
        rotations, weights = [np.eye(3)], [1.0]
    weights = np.asarray(weights)
    return np.stack(rotations), weights / weights.sum()


def _in_triangle(points: np.ndarray, tri: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
    """Whether each point (T, 3) lies in its triangle (T, 3, 3) of the same plane (barycentric)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = np.where(np.abs(d00 * d11 - d01 * d01) > 0, d00 * d11 - d01 * d01, 1.0)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    return (v >= -tolerance) & (w >= -tolerance) & (v + w <= 1 + tolerance)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis, cos = np.cross(a, b), float(a @ b)
    if np.linalg.norm(axis) < 1e-12:
        if cos > 0:
            return np.eye(3)
        perpendicular = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis = perpendicular / np.linalg.norm(perpendicular)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + K + K @ K / (1 + cos)


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Placement:
    """One object in a scene: model-to-world pose (4, 4), mm; distractors are not annotated."""

    model: ObjectModel
    pose: np.ndarray
    annotated: bool = True
    material: Material = Material()


@dataclass
class Scene:
    """Objects on a plane, the plane itself (a textured square model) and the disk they occupy."""

    placements: list[Placement]
    floor: ObjectModel
    center: np.ndarray  # (3,) world, mm: the middle of the annotated objects
    radius: float  # mm, the disk around `center` that holds every footprint
    floor_material: Material = FLOOR_MATERIAL


def floor_model(rng: np.random.Generator, photos: bool = False) -> ObjectModel:
    """A square at z = 0 of 3 to 4 m, its texture (textures.floor_texture) repeated every 15 to 60 cm."""
    size = rng.uniform(*FLOOR_SIZE_MM)
    repeats = size / rng.uniform(150.0, 600.0)
    texture = floor_texture(rng, photos=photos)
    s = size / 2
    vertices = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float32)
    uv = np.array([[0, 0], [repeats, 0], [repeats, repeats], [0, repeats]], np.float32)
    mean = texture.reshape(-1, 3).mean(0) / 255.0
    return ObjectModel(
        obj_id=0,
        path=Path("floor"),
        vertices=vertices,
        faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        normals=np.tile(np.array([0, 0, 1], np.float32), (4, 1)),
        colors=np.tile(mean.astype(np.float32), (4, 1)),
        uv=uv,
        texture=texture,
        diameter=float(np.sqrt(2) * size),
    )


def _resting_pose(rng: np.random.Generator, model: ObjectModel) -> tuple[np.ndarray, float, float]:
    """(rotation model->world, footprint radius, lowest z): a stable facet down, a random yaw."""
    rotations, weights = resting_rotations(model)
    R = _yaw(rng.uniform(0, 2 * np.pi)) @ rotations[rng.choice(len(weights), p=weights)]
    rotated = model.vertices.astype(np.float64) @ R.T
    return R, float(np.linalg.norm(rotated[:, :2], axis=1).max()), float(rotated[:, 2].min())


def random_material(rng: np.random.Generator) -> Material:
    """Roughness from glossy to matte; one object in METAL_PROB is metallic."""
    metal = rng.random() < METAL_PROB
    return Material(roughness=float(rng.uniform(0.15, 0.9)), metalness=float(rng.uniform(0.5, 1.0)) if metal else 0.0)


def make_scene(rng: np.random.Generator, objects: list[ObjectModel], distractors: list[ObjectModel] = (),
               floor: ObjectModel | None = None, packing: float = PACKING, gap_mm: float = FOOTPRINT_GAP_MM,
               materials: bool = False) -> Scene:
    """Place `objects` (annotated) and `distractors` (not) on a floor without overlaps; a new floor
    unless one is given (reusing floors spares texture uploads when scenes are made by the thousand).

    Footprints go into a disk sized so that they cover about `packing` of it, `gap_mm` apart; an
    object that finds no free spot in PLACEMENT_TRIES draws grows the disk by 10% and tries again.
    With `materials`, each object and the floor get a random material (for photo-like lighting;
    without, the default one and no draws, so that procedural scenes stay what they were).
    """
    items = [(m, True) for m in objects] + [(m, False) for m in distractors]
    order = rng.permutation(len(items))
    rests = [_resting_pose(rng, items[i][0]) for i in order]
    radius = float(np.sqrt(sum(r * r for _, r, _ in rests) / packing))
    placed: list[tuple[np.ndarray, float]] = []
    placements = []
    for index, (R, r, z_min) in zip(order, rests):
        model, annotated = items[index]
        while True:
            spot = _free_spot(rng, placed, r, radius, gap_mm)
            if spot is not None:
                break
            radius *= 1.1
        placed.append((spot, r))
        pose = np.eye(4)
        pose[:3, :3] = R
        pose[:3, 3] = [spot[0], spot[1], -z_min]  # lowest point on the plane
        placements.append(Placement(model, pose, annotated, random_material(rng) if materials else Material()))
    annotated_xy = np.array([p.pose[:2, 3] for p in placements if p.annotated] or [[0.0, 0.0]])
    center = np.array([*annotated_xy.mean(0), 0.0])
    extent = max(float(np.linalg.norm(xy - center[:2])) + r for xy, r in placed) if placed else 100.0
    floor_material = Material(roughness=float(rng.uniform(0.35, 1.0))) if materials else FLOOR_MATERIAL
    return Scene(placements, floor if floor is not None else floor_model(rng), center, extent, floor_material)


def _free_spot(rng, placed, r, radius, gap_mm):
    for _ in range(PLACEMENT_TRIES):
        rho = np.sqrt(rng.random()) * max(radius - r, 0.0)
        phi = rng.uniform(0, 2 * np.pi)
        spot = np.array([rho * np.cos(phi), rho * np.sin(phi)])
        if all(np.linalg.norm(spot - q) >= r + rq + gap_mm for q, rq in placed):
            return spot
    return None


@dataclass
class View:
    """One camera on a scene: K (3, 3), world-to-camera pose (4, 4), the light in camera frame, and
    the photo-like lighting that replaces it where set."""

    K: np.ndarray
    world_to_camera: np.ndarray
    light: Light
    width: int
    height: int
    lighting: Lighting | None = None


def random_intrinsics(rng: np.random.Generator, width: int, height: int, fx_range=FX_RANGE) -> np.ndarray:
    """fx drawn in fx_range (scaled by width / 640), fy within 1% of it, principal point near centre."""
    fx = rng.uniform(*fx_range) * width / 640.0
    fy = fx * rng.uniform(0.99, 1.01)
    cx = (width - 1) / 2 + rng.uniform(-0.02, 0.02) * width
    cy = (height - 1) / 2 + rng.uniform(-0.02, 0.02) * height
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera (4, 4) of an OpenCV camera at `eye` looking at `target`, world z up,
    turned by `roll` radians about its optical axis."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight down: any horizontal x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def _travel(azimuth: float, elevation_deg: float) -> np.ndarray:
    """World direction of light coming from `azimuth` at `elevation_deg` above the plane."""
    elevation = np.radians(elevation_deg)
    return -np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])


def random_light(rng: np.random.Generator, world_to_camera: np.ndarray) -> Light:
    """A directional light from above (30 to 90 degrees up), tinted, with random ambient level."""
    azimuth, elevation_deg = rng.uniform(0, 2 * np.pi), rng.uniform(30.0, 90.0)
    travel = _travel(azimuth, elevation_deg)
    color = 1.0 - rng.uniform(0.0, 0.25, 3)
    return Light(
        direction=tuple(float(v) for v in world_to_camera[:3, :3] @ travel),
        ambient=float(rng.uniform(0.15, 0.6)),
        diffuse=float(rng.uniform(0.4, 0.9)),
        color=tuple(float(c) for c in color / color.max()),
    )


def _tint(rng: np.random.Generator, spread: float) -> np.ndarray:
    """A light's colour: warm to cool along the black-body line, a little off it, max channel 1."""
    warmth = rng.uniform(-1.0, 1.0)
    color = np.array([1.0 + 0.25 * warmth, 1.0, 1.0 - 0.3 * warmth]) * (1.0 + rng.uniform(-spread, spread, 3))
    return color / color.max()


def random_lighting(rng: np.random.Generator, world_to_camera: np.ndarray) -> Lighting:
    """A key light from above (25 to 85 degrees up) that casts shadows four times in five, up to two
    weaker fill lights from anywhere above the horizon, and an ambient of another tint."""
    n = int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
    R = world_to_camera[:3, :3]
    key = rng.uniform(0.6, 1.1)
    directions = [R @ _travel(rng.uniform(0, 2 * np.pi), rng.uniform(25.0, 85.0))]
    colors = [key * _tint(rng, 0.05)]
    for _ in range(n - 1):
        directions.append(R @ _travel(rng.uniform(0, 2 * np.pi), rng.uniform(5.0, 80.0)))
        colors.append(rng.uniform(0.15, 0.6) * key * _tint(rng, 0.1))
    ambient = rng.uniform(0.08, 0.45) * _tint(rng, 0.15)
    return Lighting(tuple(tuple(float(v) for v in d) for d in directions), tuple(tuple(float(v) for v in c) for c in colors),
                    tuple(float(v) for v in ambient), shadows=bool(rng.random() < 0.8))


SEQUENCE_ARC_DEG = (60.0, 140.0)  # a sequence's camera circles the scene this far
SEQUENCE_BOB_DEG = 10.0  # and rises and falls by this much in elevation


def sequence_views(rng: np.random.Generator, scene: Scene, width: int, height: int, frames: int,
                   fx_range=FX_RANGE) -> list[View]:
    """`frames` views of a camera moving smoothly around the scene, as a hand-held or robot camera
    films it: one K and one light (fixed in the world) for all; the azimuth sweeps an arc, the
    elevation and distance swing slowly, the aim drifts, the roll is constant."""
    K = random_intrinsics(rng, width, height, fx_range)
    start = rng.uniform(0, 2 * np.pi)
    arc = np.radians(rng.uniform(*SEQUENCE_ARC_DEG)) * rng.choice([-1.0, 1.0])
    elevation0 = rng.uniform(ELEVATION_DEG[0] + SEQUENCE_BOB_DEG, ELEVATION_DEG[1] - SEQUENCE_BOB_DEG)
    half = min(width, height) / 2
    distance0 = float(np.clip(max(scene.radius * K[0, 0] / (rng.uniform(*FILL) * half), 2.0 * scene.radius), *DISTANCE_MM))
    drift = rng.normal(0.0, 0.1 * scene.radius, 2)
    phase = rng.uniform(0, 2 * np.pi, 3)
    roll = np.radians(rng.uniform(-ROLL_DEG, ROLL_DEG))
    key_azimuth, key_elevation = rng.uniform(0, 2 * np.pi), rng.uniform(30.0, 90.0)
    light = random_light(rng, np.eye(4))  # colour and levels; its direction is set per frame below
    views = []
    for k in range(frames):
        s = k / max(frames - 1, 1)
        azimuth = start + arc * s
        elevation = np.radians(elevation0 + SEQUENCE_BOB_DEG * np.sin(2 * np.pi * s + phase[0]))
        distance = distance0 * (1.0 + 0.1 * np.sin(2 * np.pi * s + phase[1]))
        aim = scene.center + np.array([*(drift * np.sin(np.pi * s + phase[2])), 0.0])
        eye = aim + distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        world_to_camera = look_at(eye, aim, roll)
        direction = world_to_camera[:3, :3] @ _travel(key_azimuth, key_elevation)
        views.append(View(K, world_to_camera, Light(tuple(float(v) for v in direction), light.ambient, light.diffuse, light.color),
                          width, height))
    return views


def random_view(rng: np.random.Generator, scene: Scene, width: int, height: int, target: np.ndarray | None = None,
                fx_range=FX_RANGE, azimuth: float | None = None, elevation_deg=ELEVATION_DEG,
                photo_lighting: bool = False) -> View:
    """A camera looking at the scene (or at `target`, world mm) from `elevation_deg` above the
    plane (from `azimuth`, radians about world z, if given), far enough that the scene's disk spans
    about FILL of the image; with `photo_lighting`, lit by `random_lighting` too."""
    K = random_intrinsics(rng, width, height, fx_range)
    if target is None:
        offset = rng.normal(0.0, 0.15 * scene.radius, 2)
        target = scene.center + np.array([offset[0], offset[1], 0.0])
    azimuth = rng.uniform(0, 2 * np.pi) if azimuth is None else azimuth
    elevation = np.radians(rng.uniform(*elevation_deg))
    half = min(width, height) / 2
    distance = scene.radius * K[0, 0] / (rng.uniform(*FILL) * half)
    distance = float(np.clip(max(distance, 2.0 * scene.radius), *DISTANCE_MM))
    eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    world_to_camera = look_at(eye, np.asarray(target, np.float64), np.radians(rng.uniform(-ROLL_DEG, ROLL_DEG)))
    light = random_light(rng, world_to_camera)
    return View(K, world_to_camera, light, width, height, random_lighting(rng, world_to_camera) if photo_lighting else None)
