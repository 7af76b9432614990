"""The colour-region cue (features/region.py): what it rewards, and the box region it is taken over."""

from __future__ import annotations

import cv2
import numpy as np

from genflow_cli.features.region import box_region, region_separation
from genflow_cli.geometry.camera import crop_around_box

S = 128


def _disc(centre=(64, 64), radius=30) -> np.ndarray:
    return cv2.circle(np.zeros((S, S), np.uint8), centre, radius, 1, -1) > 0


def _scene(seed: int = 0) -> np.ndarray:
    """A reddish, mottled disc on a mottled green-grey background: two colour populations that overlap a little."""
    rng = np.random.default_rng(seed)
    background = rng.normal([90, 140, 100], 25, (S, S, 3))
    thing = rng.normal([170, 80, 60], 25, (S, S, 3))
    return np.clip(np.where(_disc()[..., None], thing, background), 0, 255).astype(np.uint8)


def test_the_objects_own_outline_splits_its_colours_best():
    rgb, region = _scene(), np.ones((S, S), bool)
    silhouettes = np.stack([_disc(), _disc((72, 64)), _disc((64, 52)), _disc(radius=36), _disc(radius=24)])
    scores = region_separation(rgb, silhouettes, region)
    assert scores[0] > 0.9 and (scores[1:] < scores[0] - 0.02).all()
    assert (scores >= 0.5).all() and (scores <= 1).all()
    # 8 px off loses more than 4 px off: the cue grades, not just flags
    nearer = region_separation(rgb, np.stack([_disc((68, 64)), _disc((76, 64))]), region)
    assert scores[0] > nearer[0] > nearer[1]


def test_an_empty_region_or_a_one_coloured_image_tells_nothing():
    rgb = _scene()
    assert region_separation(rgb, _disc()[None], np.zeros((S, S), bool))[0] == 0.5
    flat = np.full((S, S, 3), 120, np.uint8)
    np.testing.assert_allclose(region_separation(flat, np.stack([_disc(), _disc(radius=10)]), np.ones((S, S), bool)), 0.5, atol=1e-3)


def test_the_region_is_the_detections_box_in_the_crop_grown_about_its_centre():
    bbox = (200.0, 100.0, 80.0, 40.0)
    crop = crop_around_box(bbox, S)
    x, y, w, h = crop.box(bbox)
    assert abs(x + w / 2 - (S / 2)) < 1 and abs(y + h / 2 - (S / 2)) < 1  # the crop is centred on the box
    assert abs(w - S / 1.4) < 1 and abs(h - S / 1.4 / 2) < 1  # its longer side padded 1.4x
    region = box_region((x, y, w, h), S, growth=1.2)
    ys, xs = np.nonzero(region)
    assert abs((xs.max() - xs.min() + 1) - 1.2 * w) <= 1.5 and abs((ys.max() - ys.min() + 1) - 1.2 * h) <= 1.5
    assert abs(xs.mean() - (x + w / 2)) < 1 and abs(ys.mean() - (y + h / 2)) < 1
