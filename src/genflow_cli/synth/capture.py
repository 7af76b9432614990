"""One camera image of a scene: RGB over a background, depth as a sensor stores it, instance map.

Shared by the dataset writer and the on-the-fly training samples, so that both see the same images.
Depth is quantised to uint16 steps of `depth_scale` mm (BOP's depth PNGs), readings beyond the
format's range dropped to 0, and returned in mm exactly as a reader of the PNG gets it back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..render import Renderer
from .scenes import Scene, View
from .sensor import SensorEffects

DEPTH_SCALE = 0.1  # mm per depth unit: 0.1 mm steps up to 6.5 m


@dataclass
class Capture:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) uint16, x depth_scale = mm, 0 = no reading
    depth_mm: np.ndarray  # (H, W) float32, depth * depth_scale as a reader computes it
    instance: np.ndarray  # (H, W) int16: index into scene.placements, -1 for the floor or nothing
    poses: np.ndarray  # (N, 4, 4) model-to-camera of scene.placements, mm


def capture(renderer: Renderer, scene: Scene, view: View, background: np.ndarray, rng: np.random.Generator,
            sensor: SensorEffects | None = None, depth_scale: float = DEPTH_SCALE,
            window: tuple[int, int, int, int] | None = None,
            retouch: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None) -> Capture:
    """Render the scene (its objects and floor) from `view` and apply sensor effects if given, to
    the whole image or, where a caller uses only that part, inside `window` (x0, y0, x1, y1) alone:
    only the window is rendered then (a whole render's pixels to within rounding, at a fraction of the cost),
    and the rest of the image is the background, with no depth and no instance. `retouch(rgb, depth,
    instance)` edits the rendered window in place before the sensor sees it (cutouts.py's pasting)."""
    models = [p.model for p in scene.placements] + [scene.floor]
    world = np.stack([p.pose for p in scene.placements] + [np.eye(4)])
    poses = view.world_to_camera @ world
    materials = [p.material for p in scene.placements] + [scene.floor_material]
    casters = np.array([True] * len(scene.placements) + [False])  # the floor receives shadows only
    x0, y0, x1, y1 = window if window is not None else (0, 0, view.width, view.height)
    rgb = np.array(background, np.uint8, copy=True)
    depth = np.zeros((view.height, view.width), np.float32)
    instance = np.full((view.height, view.width), -1, np.int16)
    if x1 > x0 and y1 > y0:
        K = view.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        out = renderer.render_scene(models, poses, K, x1 - x0, y1 - y0, view.light, background[y0:y1, x0:x1],
                                    lighting=view.lighting, materials=materials, casters=casters)
        rgb[y0:y1, x0:x1], depth[y0:y1, x0:x1] = out.rgb, out.depth
        instance[y0:y1, x0:x1] = np.where(out.instance == len(scene.placements), -1, out.instance)
        if retouch is not None:
            retouch(rgb[y0:y1, x0:x1], depth[y0:y1, x0:x1], instance[y0:y1, x0:x1])
        if sensor is not None:
            rgb[y0:y1, x0:x1] = sensor.apply_rgb(rng, rgb[y0:y1, x0:x1], (x0, y0), (view.width, view.height))
            depth[y0:y1, x0:x1] = sensor.apply_depth(rng, depth[y0:y1, x0:x1])
    units = np.round(depth.astype(np.float64) / depth_scale)
    depth_u16 = np.where(units <= np.iinfo(np.uint16).max, units, 0).astype(np.uint16)
    return Capture(rgb, depth_u16, depth_u16.astype(np.float32) * np.float32(depth_scale), instance, poses[:-1])
