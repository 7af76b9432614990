"""The weights-free edge score (features/alignment.py): what it rewards, and its batched form."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from genflow_cli.features import alignment
from genflow_cli.features.alignment import EdgeField
from genflow_cli.render import get_renderer
from genflow_cli.synth.objects import procedural_object

S = 128
K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])


def _renders(count: int, seed: int = 0):
    model = procedural_object(np.random.default_rng(seed), 1)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    poses[:, :3, 3] = [0.0, 0.0, 4 * model.diameter]
    out = get_renderer().render(model, poses, K, S, S)
    return out.rgb, out.mask


def _reference(field: EdgeField, rgb: np.ndarray, mask: np.ndarray) -> float:
    """The score's definition, one render at a time with OpenCV's filters; the gradient in float64,
    as the score takes it from integer differences (float32's arctan2 may put some of the many exact
    multiples of 45 degrees on the other side of an orientation bin's border: a fresh environment's,
    numpy 2.4 and OpenCV 5.1, did)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    grey[~mask] = 0
    blurred = cv2.GaussianBlur(grey, (3, 3), 0)
    ys, xs = np.nonzero(cv2.Canny(blurred, alignment.CANNY_LOW, alignment.CANNY_HIGH))
    if len(xs) == 0:
        return 0.0
    theta = np.mod(np.arctan2(cv2.Sobel(blurred, cv2.CV_64F, 0, 1)[ys, xs], cv2.Sobel(blurred, cv2.CV_64F, 1, 0)[ys, xs]), np.pi)
    d = np.minimum(field.distance[alignment._orientation_bin(theta), ys, xs], 10 * alignment.EDGE_SIGMA_PX)
    return float(np.exp(-(d**2) / (2 * alignment.EDGE_SIGMA_PX**2)).mean())


def test_a_render_scores_one_against_itself_and_less_the_further_it_is_shifted():
    rgb, mask = _renders(1)
    field = EdgeField(np.where(mask[0, ..., None], rgb[0], 0).astype(np.uint8))
    shifted = [np.roll(rgb[0], s, axis=1) for s in (0, 2, 5, 10)]
    masks = [np.roll(mask[0], s, axis=1) for s in (0, 2, 5, 10)]
    scores = field.scores(np.stack(shifted), np.stack(masks))
    assert scores[0] > 0.99 and np.all(np.diff(scores) < -0.05) and scores[-1] < 0.6  # 10 px: 3.3 sigma


def test_batched_scores_are_each_renders_own():
    rgb, mask = _renders(12, seed=1)
    observed = np.random.default_rng(2).integers(0, 255, (S, S, 3), dtype=np.uint8)
    observed = cv2.GaussianBlur(observed, (9, 9), 0)
    observed[40:90, 30:100] = rgb[3][40:90, 30:100]  # some edges of one render among noise
    field = EdgeField(observed)
    rgb[5], mask[5] = 0, False  # an empty render: no edges, score 0
    scores = field.scores(rgb, mask)
    assert scores[5] == 0.0
    assert np.allclose(scores, [_reference(field, a, b) for a, b in zip(rgb, mask)], atol=1e-6)
    assert scores[3] == scores.max()


def test_renders_cut_by_the_crop_score_in_a_batch_as_alone():
    """A render touching the top or bottom of its crop sits next to another in the batch: no filter
    may carry one's pixels into the other's score."""
    rgb, mask = _renders(6, seed=3)
    rgb, mask = np.roll(rgb, 40, axis=1), np.roll(mask, 40, axis=1)  # the objects cut by the top and bottom
    rgb[1::2], mask[1::2] = np.roll(rgb[1::2], -80, axis=1), np.roll(mask[1::2], -80, axis=1)
    assert mask[:, 0].any() and mask[:, -1].any()
    field = EdgeField(rgb[0])
    batched = field.scores(rgb, mask)
    alone = [field.score(a, b) for a, b in zip(rgb, mask)]
    assert np.allclose(batched, alone, atol=1e-9)
