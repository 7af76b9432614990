"""Multi-start refinement: the starts lie where they should, and each pose keeps its best-fitting start."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from genflow_cli.geometry.se3 import rotation_error_deg
from genflow_cli.io.bop import read_camera, read_scene_gt
from genflow_cli.io.images import read_rgb
from genflow_cli.io.meshes import MeshLibrary
from genflow_cli.config import RefineConfig, StartsConfig
from genflow_cli.refine.refiner import Refiner
from genflow_cli.refine.starts import MultiStartRefiner, start_offsets, start_poses
from genflow_cli.stages import FlowEstimate, RefineResult
from cli_helpers import genflow

NINE = StartsConfig(count=9)
START_ANGLE_DEG, START_DEPTH_MM = NINE.angle_deg, NINE.depth_mm

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lmo"


def a_pose() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]) @ np.diag([1.0, -1, -1])
    pose[:3, 3] = [40.0, -25.0, 700.0]
    return pose


def test_starts_are_the_pose_its_turns_and_its_shifts_along_the_line_of_sight():
    pose = a_pose()
    starts = start_poses(pose, StartsConfig(count=13))
    np.testing.assert_array_equal(starts[0], pose)
    for turned in starts[1:7]:
        assert abs(rotation_error_deg(turned[:3, :3], pose[:3, :3]) - START_ANGLE_DEG) < 1e-6
        np.testing.assert_array_equal(turned[:3, 3], pose[:3, 3])
    for shifted, sign in zip(starts[7:9], (1, -1)):
        np.testing.assert_array_equal(shifted[:3, :3], pose[:3, :3])
        assert abs(shifted[2, 3] - (pose[2, 3] + sign * START_DEPTH_MM)) < 1e-9
        np.testing.assert_allclose(shifted[:2, 3] / shifted[2, 3], pose[:2, 3] / pose[2, 3])  # same pixel
    for turned in starts[9:13]:  # then the turns again, twice as far
        assert abs(rotation_error_deg(turned[:3, :3], pose[:3, :3]) - 2 * START_ANGLE_DEG) < 1e-6


class StillBackend:
    """No flow (poses stay where they are); certainty 1 over the render at the true pose, falling off
    within a few degrees and millimetres of it: the multi-start refiner must keep the true start."""

    name, guarded = "still", False

    def estimate(self, batch):
        mask = torch.as_tensor(batch.rendered_mask, dtype=torch.float32)
        close = [np.exp(-(rotation_error_deg(p[:3, :3], g[:3, :3]) / 2) ** 2 - (np.linalg.norm(p[:3, 3] - g[:3, 3]) / 5) ** 2)
                 for p, g in zip(batch.poses, batch.gt_poses)]
        certainty = mask * torch.tensor(close, dtype=torch.float32)[:, None, None]
        return FlowEstimate(torch.zeros(*mask.shape, 2), certainty, mask)


def test_each_pose_keeps_the_start_that_fits_best():
    camera = read_camera(EXAMPLE / "camera.json")
    gt = read_scene_gt(EXAMPLE / "scene_gt.json")[3][:2]
    meshes = MeshLibrary(EXAMPLE / "models")
    truth = np.stack([g.pose for g in gt])
    for pose in truth:
        u, _, vt = np.linalg.svd(pose[:3, :3])
        pose[:3, :3] = u @ vt
    # the first object's truth is its initial pose's 4th start (a turn about y), the second's its
    # 9th (a shift away from the camera)
    initial = truth.copy()
    initial[0, :3, :3] = Rotation.from_rotvec(start_offsets(NINE)[3][0]).as_matrix().T @ truth[0, :3, :3]
    z = truth[1, 2, 3]
    initial[1, :3, 3] = truth[1, :3, 3] * (z + START_DEPTH_MM) / z
    np.testing.assert_allclose(start_poses(initial[0], NINE)[3], truth[0], atol=1e-9)
    np.testing.assert_allclose(start_poses(initial[1], NINE)[8], truth[1], atol=1e-9)

    refiner = MultiStartRefiner(Refiner(StillBackend(), RefineConfig(iterations=1)), NINE)
    result = refiner.refine(read_rgb(EXAMPLE / "rgb" / "000003.png"), camera.K, [meshes.get(g.obj_id) for g in gt], initial, gt_poses=truth)
    for pose, true in zip(result.poses, truth):
        assert rotation_error_deg(pose[:3, :3], true[:3, :3]) < 0.1
        assert np.linalg.norm(pose[:3, 3] - true[:3, 3]) < 0.5
    assert len(result.status) == len(result.scores) == len(result.certainty) == 2


class FixedFits:
    """An inner refiner that leaves every start where it is and rates them as told (alignment scores
    `fits`, final certainty 0): the pick among the starts is then down to their fits and the prior
    against moving far."""

    iterations = 1

    def __init__(self, fits, guarded: bool = False):
        self.fits = np.asarray(fits, np.float64)
        self.backend = SimpleNamespace(guarded=guarded)
        self.calls = []

    def refine(self, image, K, models, poses, depth=None, gt_poses=None, iterations=None, masks=None, final_certainty=False, final_scores=True, updates=None):
        self.calls.append(len(poses))
        fits = np.resize(self.fits, len(poses))
        return RefineResult(poses, fits, ["ok"] * len(poses), np.zeros(len(poses)), fits, np.zeros(len(poses)))


class Round:
    def __init__(self, diameter):
        self.diameter = diameter


def test_a_start_that_moved_far_must_fit_better_by_the_move_prior():
    # start 8 is 40 mm nearer the camera and fits 0.1 better than the pose itself (start 0)
    fits = [0.5, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.6]
    refiner = MultiStartRefiner(FixedFits(fits), NINE)
    pose = a_pose()
    for diameter, kept in ((200.0, 8), (50.0, 0)):  # fit 0.05 better; prior 0.15 (40 / d)^2 = 0.006 or 0.096
        result = refiner.refine(None, None, [Round(diameter)], pose[None])
        np.testing.assert_allclose(result.poses[0], start_poses(pose, NINE)[kept])


def test_a_guarded_backend_refines_the_given_pose_alone():
    """Classical flow is guarded (an update must be a small step that raises the alignment score):
    another start's result would have to pass that guard against the given pose, so the given pose
    is refined alone, however well another start would fit."""
    pose = a_pose()
    fits = [0.5] * 9
    fits[4] = 0.9  # a turn: no move, so the prior does not decide
    for guarded, kept in ((False, 4), (True, 0)):
        inner = FixedFits(fits, guarded)
        result = MultiStartRefiner(inner, NINE).refine(None, None, [Round(100.0)], pose[None])
        np.testing.assert_allclose(result.poses[0], start_poses(pose, NINE)[kept])
        assert inner.calls == ([9] if not guarded else [1])  # a guarded backend's starts are not refined at all


def test_starts_below_one_are_an_input_error(tmp_path):
    result = genflow("refine", EXAMPLE / "rgb", "--meshes", EXAMPLE / "models", "--camera", EXAMPLE / "camera.json",
                     "--init", tmp_path / "none.csv", "--out", tmp_path / "out.csv", "--starts", 0)
    assert result.returncode == 2 and "--starts must be at least 1" in result.stderr
