"""Onboarding (beyond the paper; the BOP rules allow it): silhouettes of an object seen from views all
over the sphere, rendered once per object, against which a masked detection's hypotheses are ranked
without rendering.

The paper's coarse stage renders every hypothesis of every detection (2M of them, and the local search
draws hundreds more), and on a CPU those renders are most of the pipeline's time. A detection's mask
is compared with a silhouette mostly through its outline, and an outline is the same wherever the
object stands in the image, up to scale and the turn of the line of sight:

- `views` directions over the sphere (Fibonacci), each seen with `inplane` turns about the optical
  axis: one render per direction, the turns are 2D rotations of it (exact for an object on the axis);
- a detection's box centre gives its line of sight; a template's rotation R_t, seen along that line,
  is the camera-frame rotation R_los R_t (R_los turns the optical axis onto the line of sight);
- each template is scaled and centred into the detection's box by the rule `translation.py` places
  hypotheses with (the projection fits the box, centred), and its IoU with the mask is computed on a
  `grid` x `grid` sampling of the box, for all templates in a few array operations.

The best templates, as poses, are then rendered and scored like any hypothesis (estimator.py), and
the local search climbs from them. `onboard` keeps each object's templates in a cache folder, keyed by
the rendered mesh and the settings, so that a later run (or another worker) loads them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..cache import cache_folder, read_arrays, write_arrays
from ..config import TemplateConfig
from ..io.meshes import ObjectModel
from ..render import get_renderer

DISTANCE_DIAMETERS = 8.0  # the templates' camera distance, a tabletop one: their perspective is about a detection's
FILL = 0.8  # share of the template's side the object's diameter spans
CHUNK = 2048  # templates matched per array operation (bounds the index arrays' memory)
SCREEN_SHARE = 0.1  # `ranked`: the share of the templates, best on a grid of half the side, matched again on the whole
TEMPLATES_ENV = "GENFLOW_TEMPLATES"  # the cache folder, if not ~/.cache/genflow/templates
FORMAT = 2  # of the cached files: a change to how templates are made must raise it


def view_rotations(views: int, inplane: int) -> np.ndarray:
    """(views * inplane, 3, 3) rotations: the camera on `views` Fibonacci directions around the object,
    looking at it, each turned `inplane` times about its optical axis (view-major)."""
    i = np.arange(views) + 0.5
    z = 1.0 - 2.0 * i / views
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z**2)
    towards = -np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)  # the optical axis in the object's frame
    helper = np.where(np.abs(towards[:, 2:]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(helper, towards)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(towards, x)
    R_view = np.stack([x, y, towards], 1)  # rows: the camera's axes in the object's frame
    turns = Rotation.from_euler("z", (np.arange(inplane) * 2 * np.pi / inplane)[:, None]).as_matrix()
    return (turns[None] @ R_view[:, None]).reshape(-1, 3, 3)


def line_of_sight(K: np.ndarray, bbox_xywh) -> np.ndarray:
    """The rotation that turns the optical axis onto the ray through the box's centre (the smallest)."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    ray = np.linalg.solve(np.asarray(K, np.float64), [x + (w - 1) / 2, y + (h - 1) / 2, 1.0])
    ray /= np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], ray)
    angle = np.arctan2(np.linalg.norm(axis), ray[2])
    return Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()


@dataclass
class Templates:
    """One object's templates: rotations (N, 3, 3) as seen on the optical axis; silhouettes of side x
    side pixels with a border of zeros, bit-packed (N, ceil(side^2 / 8)) uint8 (3.4 MB an object at the
    defaults, 27 unpacked); the silhouettes' boxes (N, 4) as centre x, centre y, extent x, extent y in
    those pixels (extents between pixel centres, as translation.py counts)."""

    rotations: np.ndarray
    packed: np.ndarray
    side: int
    boxes: np.ndarray

    @property
    def masks(self) -> np.ndarray:
        """(N, side, side) bool."""
        return np.unpackbits(self.packed, axis=1, count=self.side * self.side).view(bool).reshape(-1, self.side, self.side)

    @classmethod
    def render(cls, model: ObjectModel, config: TemplateConfig) -> Templates:
        S = config.size
        rotations = view_rotations(config.views, config.inplane)
        per_view = rotations[:: config.inplane]
        hi = 2 * S  # rendered at twice the size, turned, then averaged down: smooth outlines
        z = DISTANCE_DIAMETERS * model.diameter
        f = FILL * hi * DISTANCE_DIAMETERS
        c = (hi - 1) / 2
        K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
        centre = (model.vertices.max(0) + model.vertices.min(0)) / 2  # on the axis: the turns are exact
        poses = np.tile(np.eye(4), (len(per_view), 1, 1))
        poses[:, :3, :3] = per_view
        poses[:, :3, 3] = np.array([0.0, 0.0, z]) - per_view @ centre
        silhouettes = get_renderer().render(model, poses, K, hi, hi).mask.astype(np.uint8) * 255
        masks = np.zeros((len(rotations), S + 2, S + 2), bool)
        boxes = np.empty((len(rotations), 4))
        for i, angle in enumerate(np.arange(config.inplane) * 360.0 / config.inplane):
            turn = cv2.getRotationMatrix2D((c, c), -angle, 1.0)  # OpenCV's angle turns the other way than +z
            for v, silhouette in enumerate(silhouettes):
                turned = cv2.warpAffine(silhouette, turn, (hi, hi), flags=cv2.INTER_LINEAR)
                n = v * config.inplane + i
                masks[n, 1:-1, 1:-1] = cv2.resize(turned, (S, S), interpolation=cv2.INTER_AREA) > 127
                x, y, w, h = cv2.boundingRect((turned > 127).astype(np.uint8))
                boxes[n] = x + (w - 1) / 2, y + (h - 1) / 2, max(w - 1, 1), max(h - 1, 1)
        # hi-res pixel centres to template pixels (u_S = u_hi / 2 - 1/4), +1 for the border
        packed = np.packbits(masks.reshape(len(masks), -1), axis=1)
        return cls(rotations, packed, S + 2, np.concatenate([boxes[:, :2] / 2 + 0.75, boxes[:, 2:] / 2], 1))

    def ranked(self, mask: np.ndarray, bbox_xywh, grid: int) -> np.ndarray:
        """Template indices, best first: all by their IoU on a grid of half the side (a quarter of the
        work), then the best `SCREEN_SHARE` of them by their IoU on the whole grid."""
        screen = np.argsort(-self.match(mask, bbox_xywh, max(grid // 2, 1)), kind="stable")
        top = screen[: max(1, int(len(screen) * SCREEN_SHARE))]
        return np.concatenate([top[np.argsort(-self.match(mask, bbox_xywh, grid, top), kind="stable")], screen[len(top):]])

    def match(self, mask: np.ndarray, bbox_xywh, grid: int, which: np.ndarray | None = None) -> np.ndarray:
        """(N,) IoU of each template (or of those `which` indexes), fitted into the box as
        `translation.py` fits a projection, with the full-image mask, both sampled on a grid x grid
        square around the box."""
        x, y, w, h = (float(v) for v in bbox_xywh)
        ex, ey = max(w - 1.0, 1.0), max(h - 1.0, 1.0)  # pixel extents, as translation.py counts them
        centre = np.array([x + ex / 2, y + ey / 2])
        offsets = ((np.arange(grid) + 0.5) / grid - 0.5) * max(ex, ey) * 1.2  # the square, a little wider than the box
        rows = np.clip(np.rint(centre[1] + offsets).astype(int), -1, mask.shape[0])
        cols = np.clip(np.rint(centre[0] + offsets).astype(int), -1, mask.shape[1])
        padded = np.pad(mask.astype(bool), 1)
        observed = padded[rows[:, None] + 1, cols[None, :] + 1]  # (G, G)
        which = np.arange(len(self.packed)) if which is None else np.asarray(which)
        boxes = self.boxes[which]
        scale = np.min(np.array([ex, ey]) / boxes[:, 2:], 1)  # image pixels per template pixel
        last = self.side - 1
        t_cols = np.clip(np.rint(boxes[:, :1] + offsets[None] / scale[:, None]), 0, last).astype(np.int32)
        t_rows = np.clip(np.rint(boxes[:, 1:2] + offsets[None] / scale[:, None]), 0, last).astype(np.int32)
        n = len(which)
        inter, area = np.empty(n), np.empty(n)
        for s in range(0, n, CHUNK):
            e = min(s + CHUNK, n)
            index = t_rows[s:e, :, None] * self.side + t_cols[s:e, None, :]
            unpacked = np.unpackbits(self.packed[which[s:e]], axis=1, count=self.side * self.side).view(bool)
            placed = np.take_along_axis(unpacked, index.reshape(e - s, -1), 1)
            inter[s:e] = (placed & observed.reshape(-1)).sum(1)
            area[s:e] = placed.sum(1)
        return inter / np.maximum(area + observed.sum() - inter, 1)


def template_folder() -> Path:
    return cache_folder(TEMPLATES_ENV, "templates")


def _key(model: ObjectModel, config: TemplateConfig) -> str:
    digest = hashlib.sha1(f"{FORMAT} {config.views} {config.inplane} {config.size}".encode())
    for array in (model.vertices, model.faces):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def onboard(model: ObjectModel, config: TemplateConfig) -> Templates:
    """The model's templates: from the cache folder if they were made before, else rendered and saved
    there."""
    path = template_folder() / f"{_key(model, config)}.npz"
    rotations = view_rotations(config.views, config.inplane)
    cached = read_arrays(path)
    if cached is not None and {"packed", "boxes"} <= cached.keys() and len(cached["packed"]) == len(cached["boxes"]) == len(rotations):
        return Templates(rotations, cached["packed"], config.size + 2, cached["boxes"])
    templates = Templates.render(model, config)
    write_arrays(path, packed=templates.packed, boxes=templates.boxes)
    return templates
