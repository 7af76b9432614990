"""Textures for objects, floors and backgrounds, drawn from a NumPy Generator.

Made ones (fractal noise, stripes, checkers, colour patches, text-like marks with cv2.putText), crops
of the sample photographs that scikit-image ships in its wheel (`skimage.data`), and, with
`photos=True` where `make assets` has collected them, crops of real photographs and material
textures (synth/assets.py). Every function is deterministic for a given Generator state and asset
folder.
"""

from __future__ import annotations

import functools
import string

import cv2
import numpy as np

from .assets import random_asset_image

# Photographs in scikit-image's wheel (no download); grey ones are tinted when used.
PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "retina", "brick", "grass",
          "gravel", "camera", "moon", "coins", "text", "page")
FLOOR_PHOTOS = ("brick", "grass", "gravel", "coffee", "moon", "coins")
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX,
         cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)
MARK_CHARS = string.ascii_uppercase + string.digits + "-/%&"
ASSET_SHARE = 0.75  # of photographic textures, where collected assets are used


@functools.cache
def photo(name: str) -> np.ndarray:
    """One of scikit-image's sample photographs as (H, W, 3) uint8 RGB (read once, kept)."""
    import skimage.data

    image = np.asarray(getattr(skimage.data, name)())
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = np.ascontiguousarray(image[..., :3], np.uint8)
    image.flags.writeable = False
    return image


def random_color(rng: np.random.Generator, saturation=(0.2, 1.0), value=(0.25, 1.0)) -> np.ndarray:
    """An RGB colour (3,) float in [0, 1], from a uniformly drawn hue."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def fractal_noise(rng: np.random.Generator, height: int, width: int, cells: float = 4.0, octaves: int = 4) -> np.ndarray:
    """(H, W) float in [0, 1]: octaves of random grids upsampled bicubically, each twice as fine."""
    out = np.zeros((height, width), np.float32)
    amplitude, total = 1.0, 0.0
    for octave in range(octaves):
        n = max(2, int(round(cells * 2**octave)))
        grid = rng.random((n + 1, int(np.ceil((n + 1) * width / height)) + 1), dtype=np.float32)
        out += amplitude * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amplitude
        amplitude *= 0.5
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _blend(weights: np.ndarray, colors: list[np.ndarray]) -> np.ndarray:
    """Colour map: weights (H, W) in [0, 1] interpolate piecewise-linearly through `colors`."""
    stops = np.linspace(0.0, 1.0, len(colors))
    channels = [np.interp(weights, stops, [c[i] for c in colors]) for i in range(3)]
    return np.stack(channels, -1)


def _coords(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates rotated by a random angle (for stripes and checkers at any orientation)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    angle = rng.uniform(0, np.pi)
    return u * np.cos(angle) + v * np.sin(angle), -u * np.sin(angle) + v * np.cos(angle)


def noise_texture(rng, height, width) -> np.ndarray:
    colors = [random_color(rng) for _ in range(rng.integers(2, 4))]
    return _blend(fractal_noise(rng, height, width, rng.uniform(2, 8)), colors)


def stripes_texture(rng, height, width) -> np.ndarray:
    """Stripes, warped by noise where `wobble` > 0 (wood grain, printed bands)."""
    a, _ = _coords(rng, height, width)
    period = rng.uniform(0.03, 0.25) * max(height, width)
    wobble = rng.choice([0.0, rng.uniform(0.2, 2.0)])
    phase = 2 * np.pi * a / period + wobble * 2 * np.pi * fractal_noise(rng, height, width, 3)
    weights = 0.5 + 0.5 * np.sin(phase)
    if rng.random() < 0.5:
        weights = (weights > rng.uniform(0.3, 0.7)).astype(np.float32)
    return _blend(weights, [random_color(rng), random_color(rng)])


def checkers_texture(rng, height, width) -> np.ndarray:
    a, b = _coords(rng, height, width)
    cell = rng.uniform(0.04, 0.2) * max(height, width)
    weights = ((np.floor(a / cell) + np.floor(b / cell)) % 2).astype(np.float32)
    image = _blend(weights, [random_color(rng), random_color(rng)])
    return image * (0.85 + 0.15 * fractal_noise(rng, height, width, 6)[..., None])


def patches_texture(rng, height, width) -> np.ndarray:
    """A base colour under random ellipses, rectangles and polygons of other colours."""
    image = np.ones((height, width, 3), np.float32) * random_color(rng).astype(np.float32)
    scale = max(height, width)
    for _ in range(rng.integers(3, 15)):
        color = tuple(float(c) for c in random_color(rng))
        center = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        size = rng.uniform(0.03, 0.3) * scale
        kind = rng.integers(3)
        if kind == 0:
            axes = (int(size), int(size * rng.uniform(0.3, 1.0)))
            cv2.ellipse(image, center, axes, float(rng.uniform(0, 180)), 0, 360, color, -1, cv2.LINE_AA)
        elif kind == 1:
            corner = (int(center[0] + size), int(center[1] + size * rng.uniform(0.2, 1.0)))
            cv2.rectangle(image, center, corner, color, -1)
        else:
            angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 7)))
            radii = size * rng.uniform(0.4, 1.0, len(angles))
            pts = np.stack([center[0] + radii * np.cos(angles), center[1] + radii * np.sin(angles)], -1)
            cv2.fillPoly(image, [pts.astype(np.int32)], color, cv2.LINE_AA)
    return image


def photo_texture(rng, height, width, names=PHOTOS, assets: tuple[str, ...] = ()) -> np.ndarray:
    """A random crop of a photograph, resized, flipped or not, grey ones tinted: a scikit-image
    sample among `names`, or (three times in four where there are any) a collected image of one of
    the asset kinds in `assets`."""
    source = None
    if assets and rng.random() < ASSET_SHARE:
        source = random_asset_image(rng, str(assets[int(rng.integers(len(assets)))]))
    if source is None:
        source = photo(str(rng.choice(names)))
    h, w = source.shape[:2]
    side = rng.uniform(0.3, 1.0)
    ch, cw = max(8, int(h * side)), max(8, int(w * side))
    y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    crop = cv2.resize(source[y : y + ch, x : x + cw], (width, height), interpolation=cv2.INTER_AREA)
    image = crop.astype(np.float32) / 255.0
    if rng.random() < 0.5:
        image = image[:, ::-1]
    if np.ptp(source.reshape(-1, 3).mean(0)) < 1.0:  # grey photograph: tint it
        image = image * (0.4 + 0.6 * random_color(rng, value=(0.8, 1.0))).astype(np.float32)
    return image


def add_marks(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Text-like marks (random letters and digits) and thin bars, as labels and prints show them.
    Works on uint8 (cv2.putText's only depth)."""
    image = np.ascontiguousarray(image, np.uint8)
    height, width = image.shape[:2]
    for _ in range(rng.integers(1, 6)):
        text = "".join(rng.choice(list(MARK_CHARS), rng.integers(2, 10)))
        font = int(rng.choice(FONTS))
        scale = rng.uniform(0.5, 3.0) * max(height, width) / 512
        thickness = int(rng.integers(1, 4))
        origin = (int(rng.integers(0, width * 0.8)), int(rng.integers(height * 0.1, height)))
        color = tuple(float(c) * 255 for c in random_color(rng))
        cv2.putText(image, text, origin, font, scale, color, thickness, cv2.LINE_AA)
    if rng.random() < 0.3:  # a barcode-like block
        x, y = int(rng.integers(0, width * 0.7)), int(rng.integers(0, height * 0.7))
        bar_h = int(rng.uniform(0.05, 0.2) * height)
        for _ in range(rng.integers(10, 30)):
            cv2.rectangle(image, (x, y), (x + int(rng.integers(1, 4)), y + bar_h), (12, 12, 12), -1)
            x += int(rng.integers(2, 7))
    return image


PROCEDURAL = (noise_texture, stripes_texture, checkers_texture, patches_texture)


def object_texture(rng: np.random.Generator, height: int, width: int, photos: bool = False) -> np.ndarray:
    """(H, W, 3) uint8: a procedural or photographic base, often with text-like marks on it
    (with `photos`, half of them photographic, from the collected assets where there are any)."""
    if rng.random() < (0.5 if photos else 0.25):
        image = photo_texture(rng, height, width, assets=("textures", "photos") if photos else ())
    else:
        image = PROCEDURAL[rng.integers(len(PROCEDURAL))](rng, height, width)
    image = to_uint8(image)
    return add_marks(rng, image) if rng.random() < 0.6 else image


def floor_texture(rng: np.random.Generator, size: int = 512, photos: bool = False) -> np.ndarray:
    """A square texture for the support plane (wood-like, tiles, noise or a photo; with `photos`,
    mostly the collected material textures), mirrored into 2 x 2 so that it repeats without seams."""
    half = size // 2
    kind = 0 if photos and rng.random() < 0.6 else rng.integers(4)
    if kind == 0:
        image = photo_texture(rng, half, half, FLOOR_PHOTOS, assets=("textures",) if photos else ())
    else:
        image = (stripes_texture, checkers_texture, noise_texture)[kind - 1](rng, half, half)
    image = np.vstack([np.hstack([image, image[:, ::-1]]), np.hstack([image[::-1], image[::-1, ::-1]])])
    return to_uint8(image)


def background_image(rng: np.random.Generator, width: int, height: int, photos: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 shown where no surface is: mostly photographs (with `photos`, the collected
    ones where there are any), sometimes a pattern."""
    if rng.random() < (0.85 if photos else 0.6):
        image = photo_texture(rng, height, width, assets=("photos", "textures") if photos else ())
    else:
        image = PROCEDURAL[rng.integers(len(PROCEDURAL))](rng, height, width)
    return to_uint8(image)


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.clip(np.asarray(image) * 255.0 + 0.5, 0, 255).astype(np.uint8))
