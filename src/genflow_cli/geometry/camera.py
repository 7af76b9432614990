"""Square crops around an object, resized to the network's size, with the camera K adjusted to match.

The refiner works on 256x256 crops (224x224 for the coarse model): a square around the object's
projection at the current pose, or around a detection box, grown by `padding` (1.4, as CosyPose and
MegaPose crop) so that a pose that is off still fits. A crop is an affine map of pixel coordinates,
u' = a u + b; rendering with `K_crop = A K` draws exactly what cropping the full image shows. Pixel
centres sit on integer coordinates (OpenCV), so the map is written for pixel edges and shifted by 1/2.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CROP_PADDING = 1.4


@dataclass(frozen=True)
class Crop:
    """A square window of the full image: centre (cx, cy) in pixels, side in pixels, output size."""

    cx: float
    cy: float
    side: float
    size: int

    @property
    def A(self) -> np.ndarray:
        """3x3 map from full-image pixel coordinates to crop pixel coordinates."""
        scale = self.size / self.side
        left, top = self.cx + 0.5 - self.side / 2, self.cy + 0.5 - self.side / 2  # edges, in edge coordinates
        return np.array([[scale, 0.0, (0.5 - left) * scale - 0.5], [0.0, scale, (0.5 - top) * scale - 0.5], [0.0, 0.0, 1.0]])

    def K(self, K: np.ndarray) -> np.ndarray:
        """The intrinsics of the crop: render with these to get what the crop of the image shows."""
        return self.A @ np.asarray(K, np.float64)

    def to_full(self, uv: np.ndarray) -> np.ndarray:
        """Crop pixel coordinates (..., 2) back to full-image pixel coordinates."""
        scale = self.side / self.size
        A = self.A
        return (np.asarray(uv, np.float64) - A[:2, 2]) * scale

    def box(self, bbox_xywh) -> tuple[float, float, float, float]:
        """A full-image box (x, y, w, h) in crop pixels."""
        x, y, w, h = (float(v) for v in bbox_xywh)
        (x0, y0), (x1, y1) = (np.array([[x, y, 1.0], [x + w, y + h, 1.0]]) @ self.A.T)[:, :2]
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)

    def apply(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Cut and resize an image (RGB, depth or mask); outside the image is 0. Depth and masks
        take `nearest=True` so that no value is blended across an object's border."""
        flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        source = image.astype(np.uint8) if image.dtype == bool else image
        out = cv2.warpAffine(source, self.A[:2], (self.size, self.size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.astype(bool) if image.dtype == bool else out


def grown(mask: np.ndarray, margin: int) -> np.ndarray:
    """`mask` grown by `margin` pixels (shrunk if negative)."""
    if margin == 0:
        return np.asarray(mask, bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(margin) + 1,) * 2)
    return (cv2.dilate if margin > 0 else cv2.erode)(np.asarray(mask, np.uint8), kernel) > 0


def box_mask(bbox_xywh, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels of a box (x, y, w, h), clipped to the image."""
    x, y, w, h = (int(round(float(v))) for v in bbox_xywh)
    out = np.zeros(shape[:2], bool)
    out[max(y, 0): max(y + h, 0), max(x, 0): max(x + w, 0)] = True
    return out


def blank_outside(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with every pixel outside `mask` set to 0: what the refiner sees of a detection
    that has a mask (the clutter around an object misleads its flow more than anything else)."""
    return np.where(mask[..., None], image, 0).astype(image.dtype)


def crop_around_box(bbox_xywh, size: int = 256, padding: float = CROP_PADDING) -> Crop:
    """The square crop centred on a box (x, y, w, h), its side `padding` times the box's longer side."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    side = max(w, h, 1.0) * padding
    return Crop(cx=x + (w - 1) / 2, cy=y + (h - 1) / 2, side=side, size=size)


def project(points: np.ndarray, pose: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of model points (N, 3) under a 4x4 model-to-camera pose."""
    cam = np.asarray(points, np.float64) @ pose[:3, :3].T + pose[:3, 3]
    uvw = cam @ np.asarray(K, np.float64).T
    return uvw[:, :2] / np.maximum(uvw[:, 2:], 1e-9)


def projected_box(points: np.ndarray, pose: np.ndarray, K: np.ndarray) -> tuple[float, float, float, float]:
    """The box (x, y, w, h) around the projection of the model's points at a pose."""
    uv = project(points, pose, K)
    lo, hi = uv.min(0), uv.max(0)
    return float(lo[0]), float(lo[1]), float(hi[0] - lo[0] + 1), float(hi[1] - lo[1] + 1)


def box_iou(a, b) -> float:
    """Intersection over union of two boxes (x, y, w, h)."""
    ax, ay, aw, ah = (float(v) for v in a)
    bx, by, bw, bh = (float(v) for v in b)
    w = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    h = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    union = aw * ah + bw * bh - w * h
    return w * h / union if union > 0 else 0.0


def crop_around_pose(points: np.ndarray, pose: np.ndarray, K: np.ndarray, size: int = 256, padding: float = CROP_PADDING) -> Crop:
    """The crop around the object's projection at `pose` (what the refiner looks at)."""
    return crop_around_box(projected_box(points, pose, K), size, padding)
