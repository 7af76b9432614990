"""Masks a few pixels off (issue 24, item 1): the benchmarks' detector-like perturbations, and the
refiner's depth against a mask edge that is off.

With the sensor's depth the depth step has the last word on the depth, and the test guards it. From
RGB the mask's edge still sets the depth: that test pins the issue's target and fails today, so it
is marked xfail (strict): a change that makes the refiner robust to the mask edge turns it into a
failure until the marker is removed, and the test then guards the robustness (docs/benchmarks.md
section 4)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from genflow_cli.geometry.camera import grown  # noqa: E402
from genflow_cli.synth.detector_masks import detector_like, rough_mask  # noqa: E402

EXAMPLE = ROOT / "examples" / "lmo"


def disc(radius: int = 40, size: int = 160) -> np.ndarray:
    mask = np.zeros((size, size), np.uint8)
    cv2.circle(mask, (size // 2, size // 2), radius, 1, -1)
    return mask.astype(bool)


def boundary_offsets(mask: np.ndarray, radius: int = 40, size: int = 160) -> np.ndarray:
    """How far out (px) the mask's boundary lies from the disc's along 180 rays from its centre."""
    c = size // 2
    steps = np.arange(radius - 10, radius + 10, 0.25)
    out = []
    for a in np.linspace(0, 2 * np.pi, 180, endpoint=False):
        xs, ys = np.rint(c + steps * np.cos(a)).astype(int), np.rint(c + steps * np.sin(a)).astype(int)
        out.append(steps[np.argmin(mask[ys, xs])] - radius)
    return np.array(out)


def test_rough_mask_moves_the_boundary_in_and_out_by_up_to_3_px_and_is_seeded():
    mask = disc()
    rough = rough_mask(mask, np.random.default_rng(0))
    offsets = boundary_offsets(rough)
    assert np.abs(offsets).max() <= 3.75  # 3 px and the half-pixel jitter, on a grid
    assert 0.75 <= np.abs(offsets).mean() <= 2.5  # mostly 1-3 px off
    assert offsets.min() < -1 and offsets.max() > 1  # both in and out: not a plain erosion or dilation
    np.testing.assert_array_equal(rough, rough_mask(mask, np.random.default_rng(0)))
    assert not np.array_equal(rough, rough_mask(mask, np.random.default_rng(1)))
    assert not rough_mask(np.zeros((8, 8), bool), np.random.default_rng(0)).any()


def test_grown_grows_and_shrinks_by_the_margin():
    mask = disc()
    assert np.median(boundary_offsets(grown(mask, 3))) == pytest.approx(3, abs=0.5)
    assert np.median(boundary_offsets(grown(mask, -3))) == pytest.approx(-3, abs=0.5)
    np.testing.assert_array_equal(grown(mask, 0), mask)


def test_detector_like_masks_are_off_by_up_to_3_px_in_both_directions_some_rough():
    mask = disc()
    medians, spreads = [], []
    for seed in range(40):
        offsets = boundary_offsets(detector_like(mask, np.random.default_rng(seed)))
        assert np.abs(offsets).max() <= 6.75  # grown 3 px, then 3 px rough and the jitter
        medians.append(np.median(offsets))
        spreads.append(offsets.std())
    assert min(medians) <= -2 and max(medians) >= 2  # shrunk and grown
    assert sum(s < 0.5 for s in spreads) >= 10 and sum(s > 0.75 for s in spreads) >= 10  # clean and rough ones
    assert not detector_like(np.zeros((8, 8), bool), np.random.default_rng(0)).any()


def depth_errors_within_masks_3_px_off(with_depth: bool) -> np.ndarray:
    """|dz| (mm) of the objects of examples/lmo image 3 refined from the true poses within their GT
    masks grown and shrunk by 3 px (3 iterations, one start), from RGB or with the image's depth."""
    from genflow_cli.build import make_refiner
    from genflow_cli.io.bop import read_camera, read_scene_gt
    from genflow_cli.io.images import read_depth, read_rgb
    from genflow_cli.io.meshes import MeshLibrary
    from genflow_cli.render import get_renderer

    camera = read_camera(EXAMPLE / "camera.json")
    gt = read_scene_gt(EXAMPLE / "scene_gt.json")[3]
    meshes = MeshLibrary(EXAMPLE / "models")
    models = [meshes.get(g.obj_id) for g in gt]
    truth = []
    for g in gt:
        u, _, vt = np.linalg.svd(g.pose[:3, :3])
        pose = g.pose.copy()
        pose[:3, :3] = u @ vt
        truth.append(pose)
    truth = np.stack(truth)
    image = read_rgb(EXAMPLE / "rgb" / "000003.png")
    depth = read_depth(EXAMPLE / "depth" / "000003.png", camera.depth_scale) if with_depth else None
    instance = get_renderer().render_scene(models, truth, camera.K, image.shape[1], image.shape[0]).instance
    masks = [grown(instance == i, margin) for margin in (3, -3) for i in range(len(gt))]
    keep = [i for i, m in enumerate(masks) if m.any()]
    refiner = make_refiner(iterations=3, starts=1)
    both = np.concatenate([truth, truth])[keep]
    result = refiner.refine(image, camera.K, [(models + models)[i] for i in keep], both.copy(), depth,
                            masks=[masks[i] for i in keep])
    return np.abs(result.poses[:, 2, 3] - both[:, 2, 3])


@pytest.mark.xfail(strict=True, reason="issue 24 item 1, open: from RGB the refiner's depth follows the mask edge "
                   "(examples/lmo from the truth, masks grown 3 px: median |dz| 37 mm on 2026-12-18)")
def test_from_rgb_the_depth_does_not_follow_a_mask_edge_3_px_off():
    """From RGB, the objects stay within 15 mm of the truth in depth (median): the mask's edge alone
    must not set the depth. Within the exact masks the median is about 6 mm (2026-12-18)."""
    assert np.median(depth_errors_within_masks_3_px_off(with_depth=False)) < 15.0


def test_with_the_sensors_depth_the_depth_does_not_follow_a_mask_edge_3_px_off():
    """With the image's depth, the depth step refuses the flow's pull towards the mask's edge."""
    assert np.median(depth_errors_within_masks_3_px_off(with_depth=True)) < 15.0
