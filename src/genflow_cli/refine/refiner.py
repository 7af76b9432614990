"""The outer render-and-compare loop (paper 3.1-3.3): crop, render at P_k-1, flow, lift, PnP -> P_k.

Batched over every object (or hypothesis) of one image. Each iteration crops around the current pose,
renders there, asks the backend for flow and weights, lifts the rendered pixels to the object's
surface and solves the weighted PnP for the pose that carries them where the flow says. With depth,
`depth.py` may improve the result further. Whether the update is kept is `selection.accept_updates`:
the last good pose stays when an update diverges, when learned flow is unsure of it, or, for a
`guarded` backend, when it does not raise the alignment score of its render.
"""

from __future__ import annotations

import numpy as np
import torch

from ..config import RefineConfig
from ..features.alignment import EdgeField, alignment_score
from ..geometry.camera import blank_outside, crop_around_pose, grown
from ..geometry.flow import lift, pixel_grid, project_points
from ..geometry.pnp import solve_pnp
from ..io.meshes import ObjectModel
from ..render import get_renderer
from ..selection import accept_updates, diverged, within_trust_region
from ..stages import STATUS_DIVERGED, STATUS_OK, CropBatch, FlowBackend, FlowEstimate, RefineResult
from ..timing import stage


def correspondences(batch: CropBatch, estimate: FlowEstimate, max_points: int, seed: int = 0):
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


def robust_pnp(points, targets, weights, K, poses, config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """PnP re-solved with the correspondences within a shrinking pixel radius of the last pose
    (for flow with many gross errors), and the share of the weight that the final pose explains."""
    inlier_px, iterations = config.guards.inlier_px, config.pnp_iterations
    pose = solve_pnp(points, targets, weights, K, poses, iterations=iterations)
    for radius in np.geomspace(4 * inlier_px, inlier_px, config.guards.robust_rounds):
        inliers = reprojection_error(points, targets, K, pose) < radius
        pose = solve_pnp(points, targets, weights * inliers, K, pose, iterations=iterations)
    explained = weights * (reprojection_error(points, targets, K, pose) < inlier_px)
    return pose, explained.sum(1) / weights.sum(1).clamp_min(1e-12)


def mean_certainty(batch: CropBatch, estimate: FlowEstimate) -> np.ndarray:
    """(B,) the backend's mean certainty over each rendered silhouette: how much of the render it matched."""
    mask = torch.as_tensor(batch.rendered_mask, dtype=estimate.certainty.dtype)
    return ((estimate.certainty * mask).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1)).numpy()


class Refiner:
    """Runs `config.iterations` outer updates of a flow backend (plus depth refinement when given
    depth and a `depth_refiner`), at the config's crop size."""

    def __init__(self, backend: FlowBackend, config: RefineConfig = RefineConfig(), depth_refiner=None):
        self.backend = backend
        self.config = config
        self.depth_refiner = depth_refiner

    @property
    def iterations(self) -> int:
        return self.config.iterations

    @property
    def crop_size(self) -> int:
        return self.config.crop_size

    def _batch(self, image, depth, K, models, poses, gt_poses, masks=None, updates: int | None = None) -> CropBatch:
        crops = [crop_around_pose(m.points, p, K, self.crop_size) for m, p in zip(models, poses)]
        Ks = np.stack([c.K(K) for c in crops])
        with stage("refine.render"):
            rendered = get_renderer().render_each(models, poses, Ks, self.crop_size)
        masks = [None] * len(crops) if masks is None else masks
        band = self.config.mask_band_px
        return CropBatch(
            observed=np.stack([c.apply(image) if m is None else blank_outside(c.apply(image), c.apply(grown(m, band), nearest=True))
                               for c, m in zip(crops, masks)]),
            rendered_rgb=rendered.rgb,
            rendered_depth=rendered.depth,
            K=Ks,
            poses=poses,
            observed_depth=None if depth is None else np.stack([c.apply(depth, nearest=True) for c in crops]),
            gt_poses=gt_poses,
            masked=np.array([m is not None for m in masks]),
            updates=updates,
        )

    def _scores(self, batch: CropBatch, fields: list[EdgeField], rgb: np.ndarray, rdepth: np.ndarray) -> np.ndarray:
        observed_depth = batch.observed_depth if batch.observed_depth is not None else [None] * len(fields)
        with stage("refine.score"):
            return np.array([alignment_score(f, r, d, o) for f, r, d, o in zip(fields, rgb, rdepth, observed_depth)])

    def _score_change(self, batch: CropBatch, models, candidates) -> tuple[np.ndarray, np.ndarray]:
        """For a guarded backend: the alignment scores at the current poses and at the candidates."""
        with stage("refine.score"):
            fields = [EdgeField(o) for o in batch.observed]
        before = self._scores(batch, fields, batch.rendered_rgb, batch.rendered_depth)
        with stage("refine.render"):
            rendered = get_renderer().render_each(models, candidates, batch.K, self.crop_size)
        after = self._scores(batch, fields, rendered.rgb, rendered.depth)
        return before, after

    def _update(self, batch: CropBatch, models: list[ObjectModel]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One outer iteration: (candidate poses, which to keep, which diverged, mean certainty)."""
        with stage("refine.flow"):
            estimate = self.backend.estimate(batch)
        with stage("refine.pnp"):
            points, targets, weights = correspondences(batch, estimate, self.config.max_correspondences)
            Ks, current = torch.as_tensor(batch.K), torch.as_tensor(batch.poses)
            consistency = None
            if self.backend.guarded:
                candidates, consistency = (x.numpy() for x in robust_pnp(points, targets, weights, Ks, current, self.config))
            else:
                candidates = solve_pnp(points, targets, weights, Ks, current, iterations=self.config.pnp_iterations).numpy()
        guards = self.config.guards
        from_depth = np.zeros(len(models), bool)
        if self.depth_refiner is not None and batch.observed_depth is not None:
            with stage("refine.depth"):
                refined, from_depth = self.depth_refiner.refine(batch, estimate, candidates, models)
            for j, model in enumerate(models):  # a depth pose that jumps is dropped for the flow's
                if from_depth[j] and diverged(batch.poses[j], refined[j], model.diameter, guards):
                    refined[j], from_depth[j] = candidates[j], False
            candidates = refined
        bad = np.array([diverged(p, c, m.diameter, guards) for p, c, m in zip(batch.poses, candidates, models)])
        certainty = mean_certainty(batch, estimate)
        if not self.backend.guarded:
            return candidates, accept_updates(guards, False, bad, certainty, from_depth), bad, certainty
        before, after = self._score_change(batch, models, candidates)
        trusted = np.array([within_trust_region(p, c, m.diameter, guards) for p, c, m in zip(batch.poses, candidates, models)])
        keep = accept_updates(guards, True, bad, certainty, from_depth, before, after, consistency, trusted)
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
        final_scores: bool = True,
        updates: int | None = None,
    ) -> RefineResult:
        """Refine the poses (B, 4, 4) of `models` in one image (RGB, optional depth in mm), for
        `iterations` outer updates (default: the refiner's own). `masks`: per item, None or the
        detection's (H, W) mask; the refiner then sees the image blanked outside it (grown by the
        network's `mask_band_px`). With `final_certainty`, the backend also rates the final poses
        (one more pass, on the crops that the alignment score is computed on). Without
        `final_scores` (and `final_certainty`) the final poses are not rendered again: the result's
        scores are None. `updates`: a network backend's inner updates per iteration (None: its N)."""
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
                                None if masks is None else [masks[i] for i in idx], updates)
            candidates, keep, bad, certainty[idx] = self._update(batch, sub_models)
            for i in idx[bad]:
                status[i] = STATUS_DIVERGED
            active[idx[~keep]] = False
            poses[idx[keep]] = candidates[keep]
            accepted[idx[keep]] += 1
        if not (final_scores or final_certainty):
            return RefineResult(poses, None, status, accepted, certainty)
        final = self._batch(image, depth, K, models, poses, gt_poses, masks)
        with stage("refine.score"):
            fields = [EdgeField(o) for o in final.observed]
        scores = self._scores(final, fields, final.rendered_rgb, final.rendered_depth)
        rated = None
        if final_certainty:
            with stage("refine.flow"):
                rated = mean_certainty(final, self.backend.estimate(final))
        return RefineResult(poses, scores, status, accepted, certainty, rated)
