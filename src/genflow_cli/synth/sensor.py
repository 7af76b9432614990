"""Camera imperfections added to clean renders: vignetting, blur, white balance, colour jitter, noise,
gamma, JPEG, and depth noise and holes.

Renders are too clean: a network trained on them alone meets sharp, noise-free edges that no camera
delivers. Each effect is applied with a probability and a random strength, drawn from the caller's
Generator (deterministic for a seed). Ground truth is never changed: masks and poses stay exact, and
the BOP visibility statistics are computed from the depth image as written, as the toolkit would.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .textures import fractal_noise


@dataclass(frozen=True)
class SensorEffects:
    """Probabilities and strength ranges. Depth noise grows with the square of the distance, as
    for structured-light and stereo sensors: std = k z^2, k in `depth_noise_k` (1/mm)."""

    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # pixels
    motion_blur_prob: float = 0.1
    motion_blur_length: tuple[int, int] = (3, 9)  # pixels
    jitter_prob: float = 0.8
    brightness: tuple[float, float] = (0.75, 1.25)
    contrast: tuple[float, float] = (0.75, 1.25)
    saturation: tuple[float, float] = (0.7, 1.3)
    hue_shift_deg: float = 8.0
    noise_prob: float = 0.5
    noise_std: tuple[float, float] = (1.0, 6.0)  # 8-bit levels
    # the camera's own effects, off unless asked for (CAMERA_EFFECTS): with them off, no draws are
    # made for them, so that data made before they existed is made again the same
    vignette_prob: float = 0.0
    vignette_strength: tuple[float, float] = (0.1, 0.45)  # brightness lost in the image's corners
    white_balance_prob: float = 0.0
    white_balance: tuple[float, float] = (0.85, 1.15)  # per-channel gain
    gamma_prob: float = 0.0
    gamma: tuple[float, float] = (0.8, 1.25)
    jpeg_prob: float = 0.0
    jpeg_quality: tuple[int, int] = (30, 95)
    depth_noise_prob: float = 0.9
    depth_noise_k: tuple[float, float] = (0.5e-6, 2.5e-6)  # 1 mm std at 1 m is k = 1e-6
    edge_holes_prob: float = 0.7
    edge_jump_mm: float = 20.0  # a depth step larger than this is an edge the sensor misses
    holes_prob: float = 0.5
    holes_fraction: tuple[float, float] = (0.0, 0.05)  # of the image, in blobs

    def apply_rgb(self, rng: np.random.Generator, rgb: np.ndarray, origin: tuple[int, int] = (0, 0),
                  image_size: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W, 3) uint8 -> uint8 with vignetting, blur, motion blur, white balance, colour jitter,
        noise, gamma and JPEG compression (each maybe). `rgb` may be a window of a larger image
        (width, height) = `image_size` at `origin` (x, y): the vignette is the whole image's."""
        image = rgb.astype(np.float32)
        if self.vignette_prob > 0 and rng.random() < self.vignette_prob:
            image = image * _vignette(rgb.shape[:2], origin, image_size or rgb.shape[1::-1], rng.uniform(*self.vignette_strength))
        if rng.random() < self.blur_prob:
            image = cv2.GaussianBlur(image, (0, 0), rng.uniform(*self.blur_sigma))
        if rng.random() < self.motion_blur_prob:
            image = _motion_blur(image, int(rng.integers(*self.motion_blur_length, endpoint=True)), rng.uniform(0, 180))
        if self.white_balance_prob > 0 and rng.random() < self.white_balance_prob:
            image = image * rng.uniform(*self.white_balance, 3).astype(np.float32)
        if rng.random() < self.jitter_prob:
            image = self._jitter(rng, image)
        if rng.random() < self.noise_prob:
            image = image + rng.normal(0.0, rng.uniform(*self.noise_std), image.shape).astype(np.float32)
        if self.gamma_prob > 0 and rng.random() < self.gamma_prob:
            image = 255.0 * (np.clip(image, 0, 255) / 255.0) ** np.float32(rng.uniform(*self.gamma))
        out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
        if self.jpeg_prob > 0 and rng.random() < self.jpeg_prob:
            quality = int(rng.integers(*self.jpeg_quality, endpoint=True))
            _, data = cv2.imencode(".jpg", np.ascontiguousarray(out[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
            out = np.ascontiguousarray(cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1])
        return out

    def _jitter(self, rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
        image = image * rng.uniform(*self.brightness)
        mean = image.mean()
        image = (image - mean) * rng.uniform(*self.contrast) + mean
        grey = image.mean(2, keepdims=True)
        image = (image - grey) * rng.uniform(*self.saturation) + grey
        shift = rng.uniform(-self.hue_shift_deg, self.hue_shift_deg)
        if abs(shift) > 0.5:
            hsv = cv2.cvtColor(np.clip(image / 255.0, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
            hsv[..., 0] = (hsv[..., 0] + shift) % 360.0
            image = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
        return image

    def apply_depth(self, rng: np.random.Generator, depth: np.ndarray) -> np.ndarray:
        """(H, W) float32 mm, 0 = no reading -> the same with noise, edge dropouts and holes."""
        out = depth.astype(np.float32, copy=True)
        valid = out > 0
        if rng.random() < self.depth_noise_prob:
            k = rng.uniform(*self.depth_noise_k)
            out += (rng.standard_normal(out.shape).astype(np.float32) * np.float32(k) * out * out)
        if rng.random() < self.edge_holes_prob:
            grown = cv2.dilate(depth, np.ones((3, 3), np.uint8))
            shrunk = cv2.erode(np.where(valid, depth, np.float32(1e9)), np.ones((3, 3), np.uint8))
            edges = (grown - shrunk > self.edge_jump_mm) & valid
            width = int(rng.integers(1, 3))
            edges = cv2.dilate(edges.astype(np.uint8), np.ones((2 * width - 1, 2 * width - 1), np.uint8)) > 0
            out[edges & (rng.random(out.shape) < 0.7)] = 0
        if rng.random() < self.holes_prob:
            fraction = rng.uniform(*self.holes_fraction)
            noise = fractal_noise(rng, *out.shape, cells=rng.uniform(4, 16), octaves=3)
            out[noise > np.quantile(noise, 1.0 - fraction)] = 0
        out[~valid] = 0
        return np.maximum(out, 0)


CAMERA_PROBS = {"vignette_prob": 0.4, "white_balance_prob": 0.7, "gamma_prob": 0.5, "jpeg_prob": 0.5}


def with_camera_effects(sensor: SensorEffects) -> SensorEffects:
    """`sensor` with the camera's own effects (vignetting, white balance, gamma, JPEG) turned on."""
    return replace(sensor, **CAMERA_PROBS)


def _vignette(shape, origin, image_size, strength: float) -> np.ndarray:
    """(h, w, 1) gain: cos^4-like fall-off with the distance from the image centre, `strength` lost at
    the corners."""
    h, w = shape
    width, height = image_size
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((u + origin[0] - (width - 1) / 2) ** 2 + (v + origin[1] - (height - 1) / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
    return (1.0 - np.float32(strength) * r2)[..., None]


def _motion_blur(image: np.ndarray, length: int, angle_deg: float) -> np.ndarray:
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0
    rotation = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle_deg, 1.0)
    kernel = cv2.warpAffine(kernel, rotation, (length, length))
    return cv2.filter2D(image, -1, kernel / max(kernel.sum(), 1e-6))
