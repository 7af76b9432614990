"""Pose errors on cases worked out by hand: MSSD with symmetries, MSPD, ADD, ADD-S, VSD, the gates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from genflow_cli.eval.errors import (
    add, adds, distance_image, mspd, mssd, sphere_projections_overlap, spheres_overlap, vsd,
)
from genflow_cli.eval.symmetries import symmetry_transformations
from genflow_cli.geometry.poses import extreme_points
from genflow_cli.io.bop import ModelInfo

I = np.eye(3)


def box(a: float, b: float, c: float, n: int = 5) -> np.ndarray:
    """Points on a grid filling the box [-a, a] x [-b, b] x [-c, c] (inside points too)."""
    g = np.stack(np.meshgrid(*(np.linspace(-s, s, n) for s in (a, b, c)), indexing="ij"), -1)
    return g.reshape(-1, 3)


def rot_z(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def info(discrete=(), continuous=()) -> ModelInfo:
    return ModelInfo(100.0, np.zeros(3), np.ones(3), np.array(discrete).reshape(-1, 4, 4), list(continuous))


def half_turn_z() -> list[float]:
    T = np.eye(4)
    T[:3, :3] = rot_z(180)
    return T.ravel().tolist()


def test_mssd_translation_and_turn_by_hand():
    pts = box(30, 20, 10)
    t = np.array([0.0, 0.0, 800.0])
    syms = symmetry_transformations(info())
    # A pure shift moves every vertex by it: |(3, 4, 12)| = 13.
    assert mssd(I, t + [3, 4, 12], I, t, pts, syms) == pytest.approx([13.0])
    # A half turn about z moves the corner (30, 20, z) to (-30, -20, z): 2 * |(30, 20)|.
    assert mssd(rot_z(180), t, I, t, pts, syms) == pytest.approx([2 * math.hypot(30, 20)])


def test_mssd_and_mspd_take_the_best_symmetry():
    pts = box(30, 20, 10)
    t = np.array([10.0, -5.0, 700.0])
    syms = symmetry_transformations(info(discrete=[half_turn_z()]))
    assert syms.shape == (2, 4, 4)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    # The half-turned estimate equals the ground truth under the symmetry...
    assert mssd(rot_z(180), t, I, t, pts, syms) == pytest.approx([0.0], abs=1e-9)
    assert mspd(rot_z(180), t, I, t, K, pts, syms) == pytest.approx([0.0], abs=1e-9)
    # ...and a shift on top is all that is left: 5 mm in x.
    assert mssd(rot_z(180), t + [5, 0, 0], I, t, pts, syms) == pytest.approx([5.0])


def test_continuous_symmetry_is_sampled_in_steps_of_pi_over_315():
    # BOP: ceil(pi / 0.01) = 315 turns per full circle, about the axis through `offset`.
    offset = np.array([5.0, -3.0, 0.0])
    syms = symmetry_transformations(info(continuous=[{"axis": [0, 0, 1], "offset": offset.tolist()}]))
    assert syms.shape == (315, 4, 4)
    step = 2 * math.pi / 315
    np.testing.assert_allclose(syms[1, :3, :3], rot_z(math.degrees(step)), atol=1e-12)
    np.testing.assert_allclose(syms[7, :3, :3] @ offset + syms[7, :3, 3], offset, atol=1e-12)  # the axis stays
    # A cylinder of radius 40 about that axis, estimated turned by 100.5 steps: the nearest sample
    # is half a step away, so the rim moves by the chord 2 r sin(step / 4).
    angles = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    rim = np.stack([40 * np.cos(angles), 40 * np.sin(angles), np.zeros_like(angles)], 1)
    pts = np.concatenate([rim + [0, 0, -15], rim + [0, 0, 15]]) + offset
    turn = rot_z(math.degrees(100.5 * step))
    R_g, t_g = I, np.array([0.0, 0.0, 900.0])
    R_e, t_e = turn, offset - turn @ offset + t_g
    assert mssd(R_e, t_e, R_g, t_g, pts, syms)[0] == pytest.approx(2 * 40 * math.sin(step / 4), rel=1e-6)
    without = mssd(R_e, t_e, R_g, t_g, pts, symmetry_transformations(info()))[0]
    assert without == pytest.approx(2 * 40 * math.sin(100.5 * step / 2), rel=1e-6)


def test_combined_discrete_and_continuous_symmetries():
    # A cylinder's flip (a half turn about x) composed with all 315 turns about z.
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    syms = symmetry_transformations(info(discrete=[flip.ravel().tolist()], continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}]))
    assert syms.shape == (630, 4, 4)
    np.testing.assert_allclose(syms[315], flip, atol=1e-12)  # the flip under the zero turn


def test_mspd_by_hand():
    # Two points 10 mm either side of the optical axis at 1000 mm, f = 1000 px.
    pts = np.array([[-10.0, 0, 0], [10.0, 0, 0]])
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    t = np.array([0.0, 0.0, 1000.0])
    syms = symmetry_transformations(info())
    assert mspd(I, t + [5, 0, 0], I, t, K, pts, syms) == pytest.approx([5.0])  # 5 mm at 1 m = 5 px
    # Pushed back to 2000 mm the points land at +-5 px instead of +-10 px: 5 px off.
    assert mspd(I, t + [0, 0, 1000], I, t, K, pts, syms) == pytest.approx([5.0])
    # A turn about the optical axis by 90 degrees takes (10, 0) to (0, 10): |(10, 10)| px.
    assert mspd(rot_z(90), t, I, t, K, pts, syms) == pytest.approx([math.hypot(10, 10)])
    # The two points swap under a half turn, which the symmetry forgives.
    assert mspd(rot_z(180), t, I, t, K, pts, symmetry_transformations(info(discrete=[half_turn_z()]))) == pytest.approx([0.0], abs=1e-9)


@pytest.mark.parametrize("symmetries", [{"discrete": [half_turn_z()]}, {"continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}])
def test_batched_errors_are_the_definition_over_every_vertex_and_symmetry(symmetries):
    # Two symmetries take the plain path; 315 the bounded search: both must give the definition.
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [40, 25, 15]
    syms = symmetry_transformations(info(**symmetries))
    n = 7
    R_g = Rotation.random(n, random_state=1).as_matrix()
    R_e = Rotation.random(n, random_state=2).as_matrix()
    t_g = rng.normal(size=(n, 3)) * 20 + [0, 0, 800]
    t_e = t_g + rng.normal(size=(n, 3)) * 10
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    batch = mssd(R_e, t_e, R_g, t_g, pts, syms)
    batch_px = mspd(R_e, t_e, R_g, t_g, K, pts, syms)
    for i in range(n):
        # The definition, over every vertex (not only the hull's).
        brute = min(
            np.linalg.norm(pts @ R_e[i].T + t_e[i] - (pts @ (R_g[i] @ S[:3, :3]).T + R_g[i] @ S[:3, 3] + t_g[i]), axis=1).max()
            for S in syms
        )
        assert batch[i] == pytest.approx(brute, rel=1e-12)
        uv_e = pts @ R_e[i].T + t_e[i]
        uv_e = (uv_e @ K.T)[:, :2] / uv_e[:, 2:]
        brute_px = []
        for S in syms:
            uv_g = pts @ (R_g[i] @ S[:3, :3]).T + R_g[i] @ S[:3, 3] + t_g[i]
            brute_px.append(np.linalg.norm(uv_e - (uv_g @ K.T)[:, :2] / uv_g[:, 2:], axis=1).max())
        assert batch_px[i] == pytest.approx(min(brute_px), rel=1e-12)
    assert len(extreme_points(pts)) < len(pts)
    flat = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
    assert len(extreme_points(flat)) == 20  # degenerate: all points kept


def test_add_and_adds_by_hand():
    pts = box(30, 20, 10, n=3)
    t = np.array([0.0, 0.0, 600.0])
    assert add(I, t + [0, 6, 8], I, t, pts) == pytest.approx([10.0])
    # A half turn about z maps the grid onto itself: ADD-S 0, ADD the mean displacement 2 |(x, y)|.
    expected = np.mean(2 * np.hypot(pts[:, 0], pts[:, 1]))
    assert add(rot_z(180), t, I, t, pts) == pytest.approx([expected])
    assert adds(rot_z(180), t, I, t, pts) == pytest.approx([0.0], abs=1e-9)
    assert adds(I, t + [0, 0, 3], I, t, pts) == pytest.approx([3.0])  # grid spacing 10 > 3: nearest is itself


def test_sphere_gates():
    t = np.array([[0.0, 0, 1000]])
    assert spheres_overlap(t + [99, 0, 0], t, 100.0).tolist() == [True]
    assert spheres_overlap(t + [100, 0, 0], t, 100.0).tolist() == [False]
    # Normalised offset 0.1 against 50 * (1/1000 + 1/1000) = 0.1: touching is not overlapping.
    assert sphere_projections_overlap(t + [99, 0, 0], t, 50.0).tolist() == [True]
    assert sphere_projections_overlap(t + [100, 0, 0], t, 50.0).tolist() == [False]
    assert sphere_projections_overlap(np.array([[0.0, 0, 0]]), t, 50.0).tolist() == [False]


K_VSD = np.array([[500.0, 0, 20.0], [0, 500.0, 10.0], [0, 0, 1]])


def square(x0: int, z: float, shape=(21, 41), y0: int = 5, size: int = 10) -> np.ndarray:
    d = np.zeros(shape, np.float32)
    d[y0 : y0 + size, x0 : x0 + size] = z
    return d


def test_vsd_overlap_and_depth_difference_by_hand():
    gt = square(15, 1000.0)
    test = gt.copy()
    # Shifted by 5 columns at the same depth: 50 pixels seen at one pose only out of 150.
    np.testing.assert_allclose(vsd(test, square(20, 1000.0), gt, K_VSD, 100.0), np.full(10, 100 / 150))
    # Same silhouette 12 mm deeper (12.00x mm in distance, 0.12 of the diameter 100): every pixel
    # costs 1 for tau = 0.05 and 0.10, none from tau = 0.15 on.
    e = vsd(test, square(15, 1012.0), gt, K_VSD, 100.0)
    np.testing.assert_allclose(e, [1, 1] + [0] * 8)
    # With delta 10 the estimate lies behind the measured surface, yet where the ground truth is
    # visible it counts as visible too (ECCVW'16 eq. 14): the same values.
    np.testing.assert_allclose(vsd(test, square(15, 1012.0), gt, K_VSD, 100.0, delta=10.0), [1, 1] + [0] * 8)


def test_vsd_occlusion_and_missing_depth_by_hand():
    gt = square(15, 1000.0)
    test = gt.copy()
    test[5:15, 15:20] = 900.0  # an occluder in front of the left half: the ground truth is hidden there
    est = square(20, 1000.0)  # the estimate covers the right half and 5 columns beyond
    # visible: GT 50 px (right half), estimate 100 px (its left 50 coincide with GT's visible part,
    # its right 50 lie on the empty background at depth 0 -> missing depth counts as visible).
    np.testing.assert_allclose(vsd(test, est, gt, K_VSD, 100.0), np.full(10, 50 / 100))
    # A wall in front of the estimate's right 50 hides them: only the shared 50 are left.
    wall = test.copy()
    wall[5:15, 25:30] = 500.0
    np.testing.assert_allclose(vsd(wall, est, gt, K_VSD, 100.0), np.zeros(10), atol=1e-12)


def test_vsd_of_nothing_seen_is_one():
    empty = np.zeros((21, 41), np.float32)
    np.testing.assert_allclose(vsd(empty, empty, empty, K_VSD, 100.0), np.ones(10))
    # Both rendered but hidden behind a closer surface everywhere: no visible union either.
    wall = np.full((21, 41), 100.0, np.float32)
    np.testing.assert_allclose(vsd(wall, square(15, 1000.0), square(15, 1000.0), K_VSD, 100.0), np.ones(10))


def test_distance_image_of_a_crop_matches_the_full_image():
    depth = np.random.default_rng(0).uniform(500, 900, (21, 41)).astype(np.float32)
    full = distance_image(depth, K_VSD)
    assert full[10, 20] == pytest.approx(depth[10, 20])  # on the optical axis distance = depth
    assert full[10, 40] == pytest.approx(depth[10, 40] * math.sqrt(1 + (20 / 500) ** 2))
    np.testing.assert_array_equal(distance_image(depth[3:9, 7:30], K_VSD, 7, 3), full[3:9, 7:30])
