"""Procedural objects: smooth compositions of primitives, deformed, textured, 5 to 30 cm across.

A shape is a signed distance function (SDF): a body primitive (ellipsoid, rounded box, cylinder,
capsule, cone, torus) with up to three more attached by smooth union and sometimes one cut away
(smooth subtraction), its space tapered, twisted and bent and its surface rippled by low-frequency
noise. Marching cubes turns it into one closed, smooth surface (scikit-image), lightly Taubin-
smoothed. That gives what concatenating `trimesh.creation` primitives does not: no faces inside the
object (surface samples and model points stay on the surface) and rounded joints.

Texture coordinates come from a box projection: every face goes to the chart of its dominant normal
axis (+x, -x, +y, ...), each chart is a tile of a 3 x 2 atlas; vertices on chart borders are
duplicated so that every vertex has one uv. Vertex normals are those of the unsplit surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..io.meshes import N_SURFACE_POINTS, ObjectModel, diameter_of
from .textures import object_texture

DIAMETER_RANGE_MM = (50.0, 300.0)
GRID = 56  # marching-cubes cells along the longest side: ~10k triangles, ~5 ms per 256x256 render
TILE = 256  # texture atlas tile side (pixels); the atlas is 3 x 2 tiles
TILE_MARGIN = 0.04  # fraction of a tile left free around each chart (no bleeding under mipmaps)
PRIMITIVES = ("ellipsoid", "box", "cylinder", "capsule", "cone", "torus")


# -- signed distance functions of primitives, each in its own frame, points (N, 3) -----------------


def _length2(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.sqrt(x * x + y * y)


def sdf_ellipsoid(p, radii):
    """Approximate (bounded) distance to an ellipsoid with semi-axes `radii`."""
    k0 = np.linalg.norm(p / radii, axis=1)
    k1 = np.linalg.norm(p / (radii * radii), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def sdf_box(p, half, rounding):
    """Box of half-sizes `half` with edges rounded by `rounding`."""
    q = np.abs(p) - (half - rounding)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(1), 0.0) - rounding


def sdf_cylinder(p, radius, half_height):
    """Capped cylinder along z."""
    dx, dz = _length2(p[:, 0], p[:, 1]) - radius, np.abs(p[:, 2]) - half_height
    return np.minimum(np.maximum(dx, dz), 0.0) + _length2(np.maximum(dx, 0.0), np.maximum(dz, 0.0))


def sdf_capsule(p, radius, half_length):
    """Segment from z = -half_length to +half_length, thickened by radius."""
    q = p.copy()
    q[:, 2] -= np.clip(q[:, 2], -half_length, half_length)
    return np.linalg.norm(q, axis=1) - radius


def sdf_torus(p, major, minor):
    """Ring in the xy plane."""
    return _length2(_length2(p[:, 0], p[:, 1]) - major, p[:, 2]) - minor


def sdf_cone(p, half_height, r_bottom, r_top):
    """Exact distance to a capped cone (frustum) along z, radius r_bottom at -h and r_top at +h.

    In the (radial, axial) half-plane the solid is a trapezoid: the distance is the nearer of the
    distance to the caps and to the slanted side, negative inside both.
    """
    r, z = _length2(p[:, 0], p[:, 1]), p[:, 2]
    cap_r = np.where(z < 0.0, r_bottom, r_top)
    ca_x, ca_y = r - np.minimum(r, cap_r), np.abs(z) - half_height
    # slanted side: segment from (r_top, h) to (r_bottom, -h)
    ex, ey = r_bottom - r_top, -2.0 * half_height
    s = np.clip(((r - r_top) * ex + (z - half_height) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    cb_x, cb_y = r - r_top - s * ex, z - half_height - s * ey
    inside = (cb_x < 0.0) & (ca_y < 0.0)
    distance = np.sqrt(np.minimum(ca_x * ca_x + ca_y * ca_y, cb_x * cb_x + cb_y * cb_y))
    return np.where(inside, -distance, distance)


def smooth_union(a, b, k):
    """Polynomial smooth minimum: union with a fillet of size ~k at the joint."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smooth_subtract(a, b, k):
    """a with b cut away, the cut's rim rounded by ~k."""
    return -smooth_union(-a, b, k)


@dataclass
class Primitive:
    """One primitive placed in the shape's frame: kind, size parameters, rotation, centre."""

    kind: str
    params: tuple
    rotation: np.ndarray  # (3, 3) primitive frame -> shape frame
    center: np.ndarray  # (3,)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        local = (points - self.center) @ self.rotation  # shape frame -> primitive frame
        return {"ellipsoid": sdf_ellipsoid, "box": sdf_box, "cylinder": sdf_cylinder, "capsule": sdf_capsule,
                "cone": sdf_cone, "torus": sdf_torus}[self.kind](local, *self.params)

    @property
    def radius(self) -> float:
        """A bound on the primitive's extent from its centre (for the sampling grid)."""
        k, p = self.kind, self.params
        if k == "ellipsoid":
            return float(np.max(p[0]))
        if k == "box":
            return float(np.linalg.norm(p[0]))
        if k in ("cylinder", "capsule"):
            return float(np.hypot(p[0], p[1]) + (p[0] if k == "capsule" else 0.0))
        if k == "cone":
            return float(np.hypot(max(p[1], p[2]), p[0]))
        return float(p[0] + p[1])


def random_primitive(rng: np.random.Generator, scale: float, center: np.ndarray) -> Primitive:
    """A primitive of size ~`scale` (unit-free) at `center`, randomly oriented."""
    kind = PRIMITIVES[rng.integers(len(PRIMITIVES))]
    s = scale
    if kind == "ellipsoid":
        params = (s * rng.uniform(0.35, 1.0, 3),)
    elif kind == "box":
        half = s * rng.uniform(0.3, 1.0, 3)
        params = (half, float(rng.uniform(0.02, 0.4) * half.min()))
    elif kind == "cylinder":
        params = (s * rng.uniform(0.3, 0.8), s * rng.uniform(0.3, 1.0))
    elif kind == "capsule":
        params = (s * rng.uniform(0.2, 0.5), s * rng.uniform(0.2, 0.8))
    elif kind == "cone":
        r1 = s * rng.uniform(0.4, 0.9)
        params = (s * rng.uniform(0.4, 1.0), r1, r1 * rng.uniform(0.0, 0.8))
    else:
        major = s * rng.uniform(0.45, 0.8)
        params = (major, major * rng.uniform(0.25, 0.5))
    rotation = Rotation.random(random_state=rng).as_matrix()
    return Primitive(kind, params, rotation, np.asarray(center, np.float64))


@dataclass
class ShapeSpec:
    """A procedural shape: primitives joined by smooth unions (the last cut away if `subtract`),
    then deformed. All lengths in units of the body's size (~1); the mesh is scaled afterwards."""

    parts: list[Primitive]
    blend: list[float]  # smoothness k of each join
    subtract: bool
    taper: float  # relative growth of x, y per unit of z
    twist: float  # radians per unit of z
    bend: float  # curvature of a bend about the y axis
    waves: np.ndarray  # (W, 3) frequency vectors of the surface ripples
    wave_phase: np.ndarray  # (W,)
    wave_amp: np.ndarray  # (W,)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        p = self._deform(points)
        d = self.parts[0].sdf(p)
        n_union = len(self.parts) - (1 if self.subtract else 0)
        for part, k in zip(self.parts[1:n_union], self.blend[1:n_union]):
            d = smooth_union(d, part.sdf(p), k)
        if self.subtract:
            d = smooth_subtract(d, self.parts[-1].sdf(p), self.blend[-1])
        ripples = np.sin(points @ self.waves.T + self.wave_phase) @ self.wave_amp
        return d + ripples

    def _deform(self, p: np.ndarray) -> np.ndarray:
        """Where each output point comes from: inverse taper, twist and bend (a space warp, so the
        SDF stays a continuous function and the surface stays closed)."""
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        if self.bend:  # rotate about y by an angle growing along x
            angle = self.bend * x
            x, z = np.cos(angle) * x - np.sin(angle) * z, np.sin(angle) * x + np.cos(angle) * z
        c, s = np.cos(self.twist * z), np.sin(self.twist * z)
        x, y = c * x - s * y, s * x + c * y
        factor = 1.0 / np.maximum(1.0 + self.taper * z, 0.3)
        return np.stack([x * factor, y * factor, z], -1)

    @property
    def radius(self) -> float:
        return max(float(np.linalg.norm(p.center)) + p.radius for p in self.parts)


def random_shape(rng: np.random.Generator) -> ShapeSpec:
    """A body primitive, 0-3 parts attached near its surface, sometimes one cut, random warps."""
    parts = [random_primitive(rng, 1.0, np.zeros(3))]
    for _ in range(rng.integers(0, 4)):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        parts.append(random_primitive(rng, rng.uniform(0.3, 0.7), direction * rng.uniform(0.4, 0.9)))
    subtract = rng.random() < 0.25
    if subtract:
        direction = rng.normal(size=3)
        parts.append(random_primitive(rng, rng.uniform(0.2, 0.5), direction / np.linalg.norm(direction) * rng.uniform(0.5, 1.0)))
    n_waves = 6
    return ShapeSpec(
        parts=parts,
        blend=[float(rng.uniform(0.03, 0.25)) for _ in parts],
        subtract=subtract,
        taper=float(rng.choice([0.0, rng.uniform(-0.4, 0.4)])),
        twist=float(rng.choice([0.0, rng.uniform(-0.8, 0.8)])),
        bend=float(rng.choice([0.0, rng.uniform(-0.4, 0.4)], p=[0.7, 0.3])),
        waves=rng.normal(0.0, 3.0, (n_waves, 3)),
        wave_phase=rng.uniform(0, 2 * np.pi, n_waves),
        wave_amp=rng.uniform(0.0, 0.012, n_waves) * rng.choice([0.0, 1.0], p=[0.4, 0.6]),
    )


def _sample_grid(spec: ShapeSpec, lo: np.ndarray, step: float, shape) -> np.ndarray:
    """The SDF on a regular grid from corner `lo` with spacing `step`, (nx, ny, nz) float32."""
    axes = [(lo[i] + step * np.arange(shape[i])).astype(np.float32) for i in range(3)]  # float32: 2x faster
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return spec.sdf(points).reshape(shape).astype(np.float32)


def shape_mesh(spec: ShapeSpec, grid: int = GRID) -> trimesh.Trimesh:
    """The shape's zero level set as a closed triangle mesh (the largest connected piece).

    A coarse pass over a cube that surely holds the shape (the warps can move the surface out of the
    parts' bounding sphere) finds its box; the fine pass spends `grid` cells on the box's longest side.
    """
    from skimage.measure import marching_cubes

    half, coarse = 1.6 * spec.radius, 24
    step = 2 * half / (coarse - 1)
    volume = _sample_grid(spec, np.full(3, -half), step, (coarse,) * 3)
    inside = np.argwhere(volume < step)
    lo = -half + step * (inside.min(0) - 1)
    hi = -half + step * (inside.max(0) + 1)
    step = float((hi - lo).max()) / (grid - 3)
    lo = lo - step
    shape = tuple(int(n) for n in np.ceil((hi - lo) / step).astype(int) + 2)
    volume = _sample_grid(spec, lo, step, shape)
    outside = np.abs(volume).max()  # close the surface at the grid's border, should it reach it
    volume[[0, -1]] = outside
    volume[:, [0, -1]] = outside
    volume[:, :, [0, -1]] = outside
    vertices, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(step, step, step))
    mesh = trimesh.Trimesh(vertices + lo, faces, process=True)
    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        mesh = max(pieces, key=lambda m: len(m.faces))
    trimesh.smoothing.filter_taubin(mesh, iterations=8)
    if mesh.volume < 0:  # outward winding
        mesh.invert()
    return mesh


def box_uv(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray):
    """Box projection into a 3 x 2 atlas: (vertex index map (V',), uv (V', 2), faces (F, 3)).

    Chart c = 2 * axis + (normal negative) holds the faces whose normal is mostly along that axis;
    the other two coordinates, normalised by the model's bounding box, give the uv inside the tile.
    """
    axis = np.abs(face_normals).argmax(1)
    chart = 2 * axis + (face_normals[np.arange(len(faces)), axis] < 0)
    lo, hi = vertices.min(0), vertices.max(0)
    span = float((hi - lo).max()) or 1.0
    corner_chart = np.repeat(chart, 3)
    corners = faces.reshape(-1)
    keys, inverse = np.unique(corners * 6 + corner_chart, return_inverse=True)
    source = keys // 6
    key_chart = keys % 6
    other = np.array([[1, 2], [1, 2], [0, 2], [0, 2], [0, 1], [0, 1]])[key_chart]
    local = (vertices[source[:, None], other] - lo[other]) / span  # in [0, 1]
    flip = key_chart % 2 == 1
    local[flip, 0] = 1.0 - local[flip, 0]  # view the negative faces from their own side
    inner = 1.0 - 2 * TILE_MARGIN
    col, row = key_chart % 3, key_chart // 3
    u = (col + TILE_MARGIN + inner * local[:, 0]) / 3.0
    v = (row + TILE_MARGIN + inner * local[:, 1]) / 2.0
    return source, np.stack([u, v], -1).astype(np.float32), inverse.reshape(-1, 3).astype(np.int32)


def bake_colors(uv: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """(V, 3) float colours: the texture at each vertex's uv (v up, texture rows top first)."""
    h, w = texture.shape[:2]
    cols = np.clip(np.round(uv[:, 0] * w - 0.5), 0, w - 1).astype(int)
    rows = np.clip(np.round((1.0 - uv[:, 1]) * h - 0.5), 0, h - 1).astype(int)
    return texture[rows, cols].astype(np.float32) / 255.0


def procedural_object(rng: np.random.Generator, obj_id: int, path: str | Path = "procedural",
                      diameter_range=DIAMETER_RANGE_MM, photos: bool = False) -> ObjectModel:
    """A new random textured object in millimetres, centred on its bounding box.

    The diameter is drawn log-uniformly in `diameter_range` (mm); `photos`: prints from the
    collected photographs and textures too (textures.object_texture).
    """
    mesh = shape_mesh(random_shape(rng))
    vertices = np.asarray(mesh.vertices, np.float64)
    vertices -= (vertices.min(0) + vertices.max(0)) / 2
    target = np.exp(rng.uniform(*np.log(diameter_range)))
    vertices *= target / diameter_of(vertices)
    vertices = vertices.astype(np.float32)
    mesh = trimesh.Trimesh(vertices, mesh.faces, process=False)
    # charts from the faces' mean vertex normal: smoother than face normals, so chart borders are too
    smooth_normals = np.asarray(mesh.vertex_normals)[mesh.faces].mean(1)
    source, uv, faces = box_uv(vertices, np.asarray(mesh.faces), smooth_normals)
    texture = object_texture(rng, 2 * TILE, 3 * TILE, photos)
    split = trimesh.Trimesh(vertices[source], faces, process=False)
    points, _ = trimesh.sample.sample_surface(split, N_SURFACE_POINTS, seed=int(rng.integers(2**31)))
    return ObjectModel(
        obj_id=obj_id,
        path=Path(path),
        vertices=np.ascontiguousarray(vertices[source]),
        faces=faces,
        normals=np.ascontiguousarray(np.asarray(mesh.vertex_normals, np.float32)[source]),
        colors=bake_colors(uv, texture),
        uv=uv,
        texture=texture,
        diameter=diameter_of(vertices),
        points=np.asarray(points, np.float32),
    )
