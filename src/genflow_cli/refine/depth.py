"""RGB-D refinement after each outer iteration (paper 3.3): RANSAC-Kabsch from the flow, and a
depth-only alignment that needs no flow at all.

1. RANSAC-Kabsch: each certain rendered pixel is a known object point; the flow says where it is in
   the observed crop, and the sensor's depth there makes it a camera-frame point: 3D-3D pairs, with
   outliers, solved by RANSAC-Kabsch. Certainty (not W = c s) filters them, as the paper argues: the
   sensitivity-weighted pixels are too few and sensor depth too noisy.
2. The depth alignment. The paper's noise (15 deg per axis, 50 mm in depth) is beyond the basin of
   a plain ICP, so the basin is widened:
   - depth first: the highest modes of (observed - rendered) depth over the render's pixels are
     the object's own surface and, often, a background or occluder; the pose slides along its
     line of sight onto each, and mean shift then centres it on the blob of observed points there;
   - trimmed point-to-plane ICP (`icp.py`) runs from all these starts at once (and from the current, the
     flow's and the Kabsch pose), coarse to fine: few points and large correspondence radii, then
     the best start turned by `start_angle_deg` about 6 axes, then the best two with many points and
     small radii;
   - starts are ranked without rendering: the depth agreement of the model's camera-facing points
     (soft, with a tolerance that grows with the sensor's noise), less priors against moving and
     turning far from the current pose, so that where the depth cannot tell (a symmetric shape, a
     heavily occluded object next to a background) the pose stays where it was.
The depth pose is kept (`selection.prefer_depth_pose`) when it improves on the current pose and the
flow's PnP pose is not clearly better (then the flow's pose goes to the loop's guards). Within a
detection's mask, where the flow's pose agrees with the depth much worse than the current pose
(`selection.depth_refuses_flow`), its depth is refused: it goes to the guards moved along its line
of sight to the current depth. The flow aligns the render with the edge of the mask it is shown,
and a mask a few pixels too large would otherwise pull the object nearer every other iteration;
in the whole crop (boxes alone) the flow's large first corrections often pass through a worse depth
fit, and refusing them cost held-out objects (docs/benchmarks.md, section 4). A pose that a full
search found is, the next iteration, only searched around in rotation: its depth was fixed already.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..config import DepthConfig
from ..geometry.kabsch import ransac_kabsch
from ..geometry.poses import along_line_of_sight, rotation_angle_deg
from ..io.meshes import ObjectModel, PerModel
from ..selection import depth_refuses_flow, prefer_depth_pose
from ..stages import CropBatch, FlowEstimate
from .icp import CLOUD_STRIDE, ObservedSurface, icp

def surface_sample(model: ObjectModel, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The model's surface samples, the first `count` in farthest-point order (spread evenly
    over the surface, so that the coarse ICP sees all of the shape, the same points every call),
    and their normals (of the nearest vertex), model frame."""
    points = model.points.astype(np.float64)
    order = [0]
    nearest = np.full(len(points), np.inf)
    for _ in range(min(count, len(points)) - 1):
        nearest = np.minimum(nearest, ((points - points[order[-1]]) ** 2).sum(1))
        order.append(int(np.argmax(nearest)))
    order += sorted(set(range(len(points))) - set(order))
    _, vertex = cKDTree(model.vertices).query(points[order])
    return points[order], model.normals[vertex].astype(np.float64)


def depth_offsets(rendered: np.ndarray, observed: np.ndarray, diameter: float, reach: float, count: int) -> list[float]:
    """How far (mm) observed surfaces lie behind the render: the `count` highest modes of their
    depth gaps within `reach`, at least half a diameter apart, highest first."""
    both = (rendered > 0) & (observed > 0)
    gap = (observed[both] - rendered[both]).astype(np.float64)
    gap = gap[np.abs(gap) < reach]
    if len(gap) < 10:
        return [0.0]
    width = float(np.clip(diameter / 20, 2.0, 20.0))
    counts, edges = np.histogram(gap, bins=max(1, int(np.ceil(2 * reach / width))), range=(-reach, reach))
    smooth = np.convolve(counts, [1, 2, 1], "same").astype(np.float64)
    centres = (edges[:-1] + edges[1:]) / 2
    out = []
    while len(out) < count and smooth.max() > 0.1 * len(gap):
        peak = centres[int(np.argmax(smooth))]
        out.append(float(np.median(gap[np.abs(gap - peak) < 1.5 * width])))
        smooth[np.abs(centres - peak) < diameter / 2] = 0
    return out or [0.0]


def recentred(pose: np.ndarray, points: np.ndarray, cloud: np.ndarray, diameter: float, steps: int) -> np.ndarray:
    """The pose moved onto the blob of observed points nearest its surface: mean shift (a ball of
    the object's radius) from the centroid of the surface the camera sees (in front of the centre)."""
    centre = pose[:3, :3] @ points.mean(0) + pose[:3, 3]
    ray = centre / np.linalg.norm(centre)
    front = np.abs((points - points.mean(0)) @ pose[:3, :3].T @ ray).mean()
    seen = centre - front * ray
    for _ in range(steps):
        near = cloud[((cloud - seen) ** 2).sum(1) < (diameter / 2) ** 2]
        if len(near) < 10:
            return pose
        seen = near.mean(0)
    out = pose.copy()
    out[:3, 3] += seen + front * ray - centre
    return out


def turned(pose: np.ndarray, centre: np.ndarray, angle_deg: float, count: int) -> np.ndarray:
    """(count, 4, 4): the pose turned by angle about `count` axes spread evenly over the sphere (a
    Fibonacci lattice), through `centre` (camera frame)."""
    k = np.arange(count) + 0.5
    z, phi = 1 - 2 * k / count, np.pi * (1 + 5**0.5) * k
    axes = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    R = Rotation.from_rotvec(axes * np.radians(angle_deg)).as_matrix()
    out = np.repeat(pose[None], count, 0)
    out[:, :3, :3] = R @ pose[:3, :3]
    out[:, :3, 3] = R @ (pose[:3, 3] - centre) + centre
    return out


def point_agreement(poses: np.ndarray, points: np.ndarray, normals: np.ndarray, depth: np.ndarray, K: np.ndarray,
                    config: DepthConfig) -> np.ndarray:
    """(H,) `features.alignment.depth_agreement` without a render, softened: over the camera-facing surface
    points (each weighted by its projected area, the cosine of its normal to the line of sight), a
    reading within the tolerance confirms by 1 - (gap / tolerance)^2, one behind it contradicts
    (-1), one in front is an occluder and says nothing; a point with no reading confirms nothing."""
    cam = points @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]
    n = normals @ poses[:, :3, :3].transpose(0, 2, 1)
    weight = np.maximum(-(n * cam).sum(-1) / np.linalg.norm(cam, axis=-1), 0.0)
    h, w = depth.shape
    z = np.maximum(cam[..., 2], 1e-6)
    u = np.rint(K[0, 0] * cam[..., 0] / z + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * cam[..., 1] / z + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    observed = np.where(inside, depth[v.clip(0, h - 1), u.clip(0, w - 1)], 0)
    gap = observed - z
    tolerance = np.maximum(config.tolerance_mm, config.noise_mm_per_m2 * (z / 1000) ** 2)
    vote = np.where(np.abs(gap) < tolerance, 1 - (gap / tolerance) ** 2, 0.0) - (gap >= tolerance)
    return (weight * (observed > 0) * vote).sum(1) / np.maximum(weight.sum(1), 1e-12)


def flow_pairs(batch: CropBatch, estimate: FlowEstimate, b: int, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(object points, observed camera points) of the certain rendered pixels of item b: where
    the flow carries each, the sensor's depth makes it a camera-frame point."""
    rendered, observed = batch.rendered_depth[b], batch.observed_depth[b]
    size = rendered.shape[0]
    v, u = np.nonzero((rendered > 0) & (estimate.certainty[b].numpy() > threshold))
    flow = estimate.flow[b].numpy()[v, u].astype(np.float64)
    tu, tv = u + flow[:, 0], v + flow[:, 1]
    qu, qv = np.rint(tu).astype(np.int64), np.rint(tv).astype(np.int64)
    inside = (qu >= 0) & (qu < size) & (qv >= 0) & (qv < size)
    z = np.zeros(len(u))
    z[inside] = observed[qv[inside], qu[inside]]
    seen = z > 0
    v, u, tu, tv, z = v[seen], u[seen], tu[seen], tv[seen], z[seen]
    K, pose = batch.K[b], batch.poses[b]
    zr = rendered[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * zr, (v - K[1, 2]) / K[1, 1] * zr, zr], -1)
    surface = (cam - pose[:3, 3]) @ pose[:3, :3]
    return surface, np.stack([(tu - K[0, 2]) / K[0, 0] * z, (tv - K[1, 2]) / K[1, 1] * z, z], -1)


def _same(a: np.ndarray, b: np.ndarray, diameter: float, config: DepthConfig) -> bool:
    """Whether two poses differ by less than `same_deg` and `same_size` of the diameter."""
    return bool(rotation_angle_deg(a, b) < config.same_deg and np.linalg.norm(a[:3, 3] - b[:3, 3]) < config.same_size * diameter)


class DepthRefiner:
    """The depth step of each refinement iteration. Each call draws its random samples from a
    generator seeded afresh, so that an image's poses never depend on the images refined before it
    in the same process: a resumed or distributed run gives the poses an uninterrupted serial one gives."""

    def __init__(self, config: DepthConfig = DepthConfig()):
        self.config = config
        self._surface = PerModel(lambda model: surface_sample(model, config.coarse_points))
        self._searched: set[bytes] = set()  # the poses the last call's full searches returned

    def score(self, poses: np.ndarray, current: np.ndarray, model: ObjectModel, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(H,) the render-free depth agreement of each pose, less the priors against moving its
        centre (in tenths of its distance) and turning it (in `start_angle_deg`) from `current`."""
        points, normals = self._surface(model)
        centres = poses[:, :3, :3] @ points.mean(0) + poses[:, :3, 3]
        start = current[:3, :3] @ points.mean(0) + current[:3, 3]
        move = np.linalg.norm(centres - start, axis=1) / (0.1 * start[2])
        c = self.config
        turn = rotation_angle_deg(poses, current) / c.start_angle_deg
        agreement = point_agreement(poses, points[:c.score_points], normals[:c.score_points], depth, K, c)
        return agreement - c.move_prior * move**2 - c.turn_prior * turn**2

    def align(self, batch: CropBatch, b: int, model: ObjectModel, extra: np.ndarray) -> np.ndarray:
        """The depth-only pose of item b, from its current pose and `extra` poses (the flow's)."""
        depth, K, pose, mask = batch.observed_depth[b], batch.K[b], batch.poses[b], batch.rendered_mask[b]
        c, d = self.config, model.diameter
        r = max(1, int(c.region_dilation * mask.shape[0] / CLOUD_STRIDE))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
        observed = ObservedSurface(depth, K, cv2.dilate(mask[::CLOUD_STRIDE, ::CLOUD_STRIDE].astype(np.uint8), kernel) > 0)
        if observed.count < 10:
            return pose
        points, normals = self._surface(model)
        score = lambda poses: self.score(poses, pose, model, depth, K)
        coarse = (points[:c.coarse_points], normals[:c.coarse_points], observed, np.maximum(np.asarray(c.coarse_radii) * d, c.min_radius_mm))
        starts = [pose, *extra.reshape(-1, 4, 4)]
        if pose.tobytes() not in self._searched:  # else its depth was fixed last iteration
            reach = max(d, 0.3 * pose[2, 3])
            slid = [along_line_of_sight(pose, dz) for dz in depth_offsets(batch.rendered_depth[b], depth, d, reach, c.depth_modes)]
            starts += slid + [recentred(p, points, observed.cloud[::4], d, c.mean_shift_steps) for p in slid]
        poses = icp(np.stack(starts), *coarse)
        base = poses[int(np.argmax(score(poses)))]
        centre = base[:3, :3] @ points.mean(0) + base[:3, 3]
        poses = np.concatenate([poses, icp(turned(base, centre, c.start_angle_deg, c.start_axes), *coarse)])
        best = np.argsort(-score(poses), kind="stable")[:c.fine_starts]
        fine = np.maximum(np.asarray(c.fine_radii) * d, c.min_radius_mm)
        poses = icp(poses[best], points[:c.fine_points], normals[:c.fine_points], observed, fine, projective=True)
        return poses[int(np.argmax(score(poses)))]

    def refine(
        self, batch: CropBatch, estimate: FlowEstimate, candidates: np.ndarray, models: list[ObjectModel]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per item the pose to take, and whether the depth chose it (else it is the flow's PnP pose,
        moved along its line of sight to the current depth where the item is refined within a mask and
        the depth refuses the flow's)."""
        c = self.config
        rng = np.random.default_rng(c.seed)
        out = candidates.copy()
        from_depth = np.zeros(len(models), bool)
        masked = batch.masked if batch.masked is not None else np.zeros(len(models), bool)
        for b, model in enumerate(models):
            starts = [candidates[b]]
            src, dst = flow_pairs(batch, estimate, b, c.certainty_threshold)
            if len(src) > c.kabsch_max_pairs:
                pick = rng.choice(len(src), c.kabsch_max_pairs, replace=False)
                src, dst = src[pick], dst[pick]
            if len(src) >= 3:
                pose, _ = ransac_kabsch(src, dst, c.ransac_threshold * model.diameter, c.ransac_iterations, rng)
                if pose is not None:
                    starts.append(pose)
            pose = self.align(batch, b, model, np.stack(starts))
            current = batch.poses[b]
            flow, now, new = self.score(np.stack([candidates[b], current, pose]), current, model, batch.observed_depth[b], batch.K[b])
            if prefer_depth_pose(c, flow, now, new, _same(pose, current, model.diameter, c)):
                out[b], from_depth[b] = pose, True
            elif masked[b] and candidates[b][2, 3] > 0 and depth_refuses_flow(c, flow, now):  # the flow's pose at the current depth
                out[b] = along_line_of_sight(candidates[b], current[2, 3] - candidates[b][2, 3])
        self._searched = {p.tobytes() for p in out[from_depth]}
        return out, from_depth
