"""The outer render-and-compare loop (paper 3.1-3.3): crop, render at P_k-1, flow, lift, PnP -> P_k.

Batched over every object (or hypothesis) of one image. Each iteration crops around the current pose,
renders there, asks the backend for flow and weights, lifts the rendered pixels to the object's
surface and solves the weighted PnP for the pose that carries them where the flow says. With depth,
`depth.py` may improve the result further. Guards keep the last good pose when an update is not
finite, puts the object behind the camera, or jumps by more than the object's size; an update is
also refused when the backend's mean certainty over the render is below its `min_certainty` (unless
the sensor's depth chose the pose), and a `guarded` backend keeps one only when the alignment score
of its render improves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.camera import blank_outside, crop_around_pose
from ..geometry.flow import lift, pixel_grid, project_points
from ..geometry.pnp import solve_pnp
from ..io.meshes import ObjectModel
from ..timing import stage
from .backend import CropBatch, FlowBackend, FlowEstimate
from .rendering import render_crops
from .score import EdgeField, alignment_score

CROP_SIZE = 256
ITERATIONS = 5
MAX_CORRESPONDENCES = 4096  # per object and iteration; more add time, not accuracy
PNP_ITERATIONS = 10
ROBUST_ROUNDS = 2  # guarded backends: re-solve with weights of correspondences the pose explains
INLIER_PX = 3.0
MIN_CONSISTENCY = 0.6  # guarded backends: the pose must explain this share of the weighted flow
SCORE_MARGIN = 0.05  # guarded backends: and raise the alignment score by at least this much
TRUST_ROTATION_DEG = 5.0  # guarded backends: and move by no more than this per iteration
TRUST_TRANSLATION = 0.05  # of the diameter
MAX_JUMP_DEPTH = 0.2
STATUS_OK, STATUS_DIVERGED = "ok", "diverged"


@dataclass
class RefineResult:
    poses: np.ndarray  # (B, 4, 4)
    scores: np.ndarray  # (B,) alignment score at the final pose, in [0, 1]
    status: list[str]  # per object: "ok", or "diverged" (the last good pose was kept)
    accepted: np.ndarray  # (B,) how many outer iterations changed the pose
    certainty: np.ndarray  # (B,) the backend's mean certainty over the render in its last iteration
    final_certainty: np.ndarray | None = None  # (B,) the same at the final pose, when asked for

    def take(self, idx: np.ndarray) -> RefineResult:
        """The results of the items `idx`, in that order."""
        final = None if self.final_certainty is None else self.final_certainty[idx]
        return RefineResult(self.poses[idx], self.scores[idx], [self.status[i] for i in idx], self.accepted[idx],
                            self.certainty[idx], final)


def correspondences(batch: CropBatch, estimate: FlowEstimate, max_points: int = MAX_CORRESPONDENCES, seed: int = 0):
    """2D-3D correspondences for PnP: rendered pixels lifted to the object (eq. 3), their targets
    pixel + flow, and weights W, padded with zero weights to one length."""
    depth = torch.as_tensor(batch.rendered_depth, dtype=torch.float64)
    K = torch.as_tensor(batch.K, dtype=torch.float64)
    points = lift(depth, K, torch.as_tensor(batch.poses, dtype=torch.float64))
    targets = pixel_grid(*depth.shape[1:], dtype=torch.float64) + estimate.flow.to(torch.float64)
    weights = (estimate.weights.to(torch.float64) * (depth > 0)).flatten(1)
    B = len(depth)
    generator = torch.Generator().manual_seed(seed)
    out_points = torch.zeros(B, max_points, 3, dtype=torch.float64)
    out_targets = torch.zeros(B, max_points, 2, dtype=torch.float64)
    out_weights = torch.zeros(B, max_points, dtype=torch.float64)
    for b in range(B):
        idx = torch.nonzero(weights[b] > 0).squeeze(1)
        if len(idx) > max_points:
            idx = idx[torch.randperm(len(idx), generator=generator)[:max_points]]
        n = len(idx)
        out_points[b, :n] = points[b].reshape(-1, 3)[idx]
        out_targets[b, :n] = targets[b].reshape(-1, 2)[idx]
        out_weights[b, :n] = weights[b][idx]
    return out_points, out_targets, out_weights


def reprojection_error(points, targets, K, poses) -> torch.Tensor:
    """(B, N) pixel distance between each lifted point under `poses` and its flow target."""
    return (project_points(points, K, poses) - targets).norm(dim=-1)


def robust_pnp(points, targets, weights, K, poses) -> tuple[torch.Tensor, torch.Tensor]:
    """PnP re-solved with the correspondences within a shrinking pixel radius of the last pose
    (for flow with many gross errors), and the share of the weight that the final pose explains."""
    pose = solve_pnp(points, targets, weights, K, poses, iterations=PNP_ITERATIONS)
    for radius in np.geomspace(4 * INLIER_PX, INLIER_PX, ROBUST_ROUNDS):
        inliers = reprojection_error(points, targets, K, pose) < radius
        pose = solve_pnp(points, targets, weights * inliers, K, pose, iterations=PNP_ITERATIONS)
    explained = weights * (reprojection_error(points, targets, K, pose) < INLIER_PX)
    return pose, explained.sum(1) / weights.sum(1).clamp_min(1e-12)


def within_trust_region(old: np.ndarray, new: np.ndarray, diameter: float) -> bool:
    """A small step, for backends whose flow is often wrong: a wrong small step costs little."""
    rotation = np.degrees(np.arccos(np.clip((np.trace(old[:3, :3].T @ new[:3, :3]) - 1) / 2, -1, 1)))
    return rotation <= TRUST_ROTATION_DEG and np.linalg.norm(new[:3, 3] - old[:3, 3]) <= TRUST_TRANSLATION * diameter


def mean_certainty(batch: CropBatch, estimate: FlowEstimate) -> np.ndarray:
    """(B,) the backend's mean certainty over each rendered silhouette: how much of the render it matched."""
    mask = torch.as_tensor(batch.rendered_mask, dtype=estimate.certainty.dtype)
    return ((estimate.certainty * mask).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1)).numpy()


def diverged(old: np.ndarray, new: np.ndarray, diameter: float) -> bool:
    """An update to drop: not finite, object centre behind the camera, or a jump beyond the object's
    size or, for a small object, beyond the depth uncertainty of an initial pose (MAX_JUMP_DEPTH of
    its distance: the paper's noise has 50 mm std along z, more than many objects' size)."""
    return (
        not np.isfinite(new).all()
        or new[2, 3] <= 0.5 * diameter
        or np.linalg.norm(new[:3, 3] - old[:3, 3]) > max(diameter, MAX_JUMP_DEPTH * old[2, 3])
    )


class Refiner:
    """Runs `iterations` outer updates of a flow backend (plus depth refinement when given depth)."""

    def __init__(self, backend: FlowBackend, iterations: int = ITERATIONS, crop_size: int = CROP_SIZE, depth_refiner=None):
        self.backend = backend
        self.iterations = iterations
        self.crop_size = crop_size
        self.depth_refiner = depth_refiner

    def _batch(self, image, depth, K, models, poses, gt_poses, masks=None) -> CropBatch:
        crops = [crop_around_pose(m.points, p, K, self.crop_size) for m, p in zip(models, poses)]
        Ks = np.stack([c.K(K) for c in crops])
        with stage("refine.render"):
            rgb, rdepth = render_crops(models, poses, Ks, self.crop_size)
        masks = [None] * len(crops) if masks is None else masks
        return CropBatch(
            observed=np.stack([c.apply(image) if m is None else blank_outside(c.apply(image), c.apply(m, nearest=True))
                               for c, m in zip(crops, masks)]),
            rendered_rgb=rgb,
            rendered_depth=rdepth,
            K=Ks,
            poses=poses,
            observed_depth=None if depth is None else np.stack([c.apply(depth, nearest=True) for c in crops]),
            gt_poses=gt_poses,
        )

    def _scores(self, batch: CropBatch, fields: list[EdgeField], rgb: np.ndarray, rdepth: np.ndarray) -> np.ndarray:
        observed_depth = batch.observed_depth if batch.observed_depth is not None else [None] * len(fields)
        with stage("refine.score"):
            return np.array([alignment_score(f, r, d, o) for f, r, d, o in zip(fields, rgb, rdepth, observed_depth)])

    def _improves(self, batch: CropBatch, models, candidates, consistency, from_depth) -> np.ndarray:
        """For a guarded backend: does each candidate raise the alignment score (a flow update must
        also be small and explain the flow rigidly; one the sensor's depth chose need not)?"""
        with stage("refine.score"):
            fields = [EdgeField(o) for o in batch.observed]
        before = self._scores(batch, fields, batch.rendered_rgb, batch.rendered_depth)
        with stage("refine.render"):
            rgb, rdepth = render_crops(models, candidates, batch.K, self.crop_size)
        after = self._scores(batch, fields, rgb, rdepth)
        trusted = np.array([within_trust_region(p, c, m.diameter) for p, c, m in zip(batch.poses, candidates, models)])
        flow_ok = (after > before + SCORE_MARGIN) & (consistency >= MIN_CONSISTENCY) & trusted
        return np.where(from_depth, after > before, flow_ok)

    def _update(self, batch: CropBatch, models: list[ObjectModel]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One outer iteration: (candidate poses, which to keep, which diverged, mean certainty)."""
        with stage("refine.flow"):
            estimate = self.backend.estimate(batch)
        with stage("refine.pnp"):
            points, targets, weights = correspondences(batch, estimate)
            Ks, current = torch.as_tensor(batch.K), torch.as_tensor(batch.poses)
            consistency = None
            if self.backend.guarded:
                candidates, consistency = (x.numpy() for x in robust_pnp(points, targets, weights, Ks, current))
            else:
                candidates = solve_pnp(points, targets, weights, Ks, current, iterations=PNP_ITERATIONS).numpy()
        from_depth = np.zeros(len(models), bool)
        if self.depth_refiner is not None and batch.observed_depth is not None:
            with stage("refine.depth"):
                refined, from_depth = self.depth_refiner.refine(batch, estimate, candidates, models)
            for j, model in enumerate(models):  # a depth pose that jumps is dropped for the flow's
                if from_depth[j] and diverged(batch.poses[j], refined[j], model.diameter):
                    refined[j], from_depth[j] = candidates[j], False
            candidates = refined
        bad = np.array([diverged(p, c, m.diameter) for p, c, m in zip(batch.poses, candidates, models)])
        certainty = mean_certainty(batch, estimate)
        keep = ~bad & ((certainty >= self.backend.min_certainty) | from_depth)
        if self.backend.guarded:
            keep &= self._improves(batch, models, candidates, consistency, from_depth)
        return candidates, keep, bad, certainty

    def refine(
        self,
        image: np.ndarray,
        K: np.ndarray,
        models: list[ObjectModel],
        poses: np.ndarray,
        depth: np.ndarray | None = None,
        gt_poses: np.ndarray | None = None,
        iterations: int | None = None,
        masks: list[np.ndarray | None] | None = None,
        final_certainty: bool = False,
    ) -> RefineResult:
        """Refine the poses (B, 4, 4) of `models` in one image (RGB, optional depth in mm), for
        `iterations` outer updates (default: the refiner's own). `masks`: per item, None or the
        detection's (H, W) mask; the refiner then sees the image blanked outside it. With
        `final_certainty`, the backend also rates the final poses (one more pass, on the crops that
        the alignment score is computed on)."""
        poses = np.array(poses, np.float64).reshape(-1, 4, 4)
        B = len(poses)
        status = [STATUS_OK] * B
        accepted = np.zeros(B, np.int64)
        active = np.ones(B, bool)  # an item stops when an update is dropped: the next would be the same
        certainty = np.zeros(B)
        for _ in range(self.iterations if iterations is None else iterations):
            idx = np.flatnonzero(active)
            if len(idx) == 0:
                break
            sub_models = [models[i] for i in idx]
            batch = self._batch(image, depth, K, sub_models, poses[idx], None if gt_poses is None else gt_poses[idx],
                                None if masks is None else [masks[i] for i in idx])
            candidates, keep, bad, certainty[idx] = self._update(batch, sub_models)
            for i in idx[bad]:
                status[i] = STATUS_DIVERGED
            active[idx[~keep]] = False
            poses[idx[keep]] = candidates[keep]
            accepted[idx[keep]] += 1
        final = self._batch(image, depth, K, models, poses, gt_poses, masks)
        with stage("refine.score"):
            fields = [EdgeField(o) for o in final.observed]
        scores = self._scores(final, fields, final.rendered_rgb, final.rendered_depth)
        rated = None
        if final_certainty:
            with stage("refine.flow"):
                rated = mean_certainty(final, self.backend.estimate(final))
        return RefineResult(poses, scores, status, accepted, certainty, rated)


def make_refiner(backend: str, iterations: int = ITERATIONS, checkpoint=None, starts: int = 1, device="cpu"):
    """The refiner for a backend name, as the CLI offers them; `checkpoint` for genflow (default: the
    shipped one), whose network runs on `device`; `starts` > 1 refines each pose from that many
    starts around it (`starts.py`). The crop is the size the backend asks for (a network's training
    crop), else 256."""
    from ..errors import InputError
    from .classical import ClassicalBackend
    from .depth import DepthRefiner
    from .genflow_backend import GenFlowBackend
    from .oracle import OracleBackend

    backends = {"classical": ClassicalBackend, "oracle": OracleBackend, "genflow": GenFlowBackend}
    if backend not in backends:
        raise InputError(None, f"unknown backend {backend!r}: use one of {', '.join(backends)}")
    if iterations < 1:
        raise InputError(None, "--iterations must be at least 1")
    if checkpoint is not None and backend != "genflow":
        raise InputError(checkpoint, "--checkpoint is for --backend genflow")
    flow = GenFlowBackend(checkpoint, device) if backend == "genflow" else backends[backend]()
    return with_starts(Refiner(flow, iterations, getattr(flow, "crop_size", CROP_SIZE), depth_refiner=DepthRefiner()), starts)


def with_starts(refiner: Refiner, starts: int):
    """`refiner`, refining each pose from `starts` starts around it when more than one (`starts.py`)."""
    from ..errors import InputError
    from .starts import MultiStartRefiner

    if starts < 1:
        raise InputError(None, "--starts must be at least 1")
    return refiner if starts == 1 else MultiStartRefiner(refiner, starts)
