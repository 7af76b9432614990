"""Image files: list a folder (or take one file), read RGB and depth, check sizes cheaply."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from ..errors import InputError
from .validate import METRES_BELOW_MM

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def list_images(path: str | Path) -> list[Path]:
    """One image file, or the images of a folder in name order."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(path, f"not an image file (expected one of {', '.join(IMAGE_SUFFIXES)})")
        return [path]
    if not path.is_dir():
        raise InputError(path, "image file or folder not found")
    images = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(path, "folder holds no images")
    return images


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise InputError(path, "image file not found") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(path, f"cannot read image: {exc}") from None


JPEG_TAIL_BYTES = 1 << 16  # where a JPEG's end marker is looked for, from the end of the file


def check_image(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image whose file is whole, checked without decoding its pixels: a PNG's
    chunks and their checksums up to its end chunk, a JPEG's end marker. A cut-off file is then found
    before a run starts, not when its turn comes."""
    path = Path(path)
    size = image_size(path)
    try:
        with Image.open(path) as im:
            if im.format == "PNG":
                im.verify()
            elif im.format == "JPEG":
                with open(path, "rb") as f:  # phones append data after the end marker (motion photos)
                    f.seek(max(0, path.stat().st_size - JPEG_TAIL_BYTES))
                    if b"\xff\xd9" not in f.read():
                        raise OSError("the file ends before the image does")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise InputError(path, f"image file is damaged or cut short: {exc}") from None
    return size


DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I", "F")  # Pillow's names for 16-bit (older Pillows: "I") and float pixels


def check_depth(path: str | Path, size: tuple[int, int]) -> None:
    """A depth image must be one channel of 16-bit (or float) values, of the size of its RGB image
    (`size` = (width, height)): an 8-bit or colour file read as depth gives distances that are all wrong."""
    path = Path(path)
    found = check_image(path)
    with Image.open(path) as im:
        mode = im.mode
    if mode not in DEPTH_MODES:
        raise InputError(path, f"depth image has {mode!r} pixels (8-bit or colour); depth must be one channel of "
                               "16-bit values (BOP: uint16 PNG)")
    if found != tuple(size):
        raise InputError(path, f"depth image is {found[0]}x{found[1]} but its RGB image is {size[0]}x{size[1]}")


DEPTH_SUFFIXES = (".png", ".tif", ".tiff")  # what a depth image of another name than its image's may end in


def depth_image_for(depth_dir: Path, image: Path) -> Path:
    """The depth image of `image` in `depth_dir`, by one rule for `estimate`, `refine` and `track`:
    the file of its name, else of its stem and a depth image's suffix; never another file of its
    stem (000003.json, the notes a sensor's SDK writes beside its depth), which would be read as depth."""
    depth_dir, image = Path(depth_dir), Path(image)
    for candidate in (depth_dir / image.name, *(depth_dir / f"{image.stem}{suffix}" for suffix in DEPTH_SUFFIXES)):
        if candidate.is_file():
            return candidate
    raise InputError(depth_dir, f"no depth image for {image.name} (expected {image.stem}{DEPTH_SUFFIXES[0]}, "
                                f"{' or '.join(DEPTH_SUFFIXES[1:])})")


def _decode(path: Path, flags: int, missing: str, undecodable: str) -> np.ndarray:
    """The file's pixels as OpenCV reads them with `flags`; InputError `missing` or `undecodable`."""
    if not path.is_file():
        raise InputError(path, missing)
    pixels = cv2.imread(str(path), flags)
    if pixels is None:
        raise InputError(path, undecodable)
    return pixels


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; grey images are repeated to three channels, 16-bit ones scaled to 8."""
    image = _decode(Path(path), cv2.IMREAD_UNCHANGED, "image file not found", "cannot decode image")
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path, depth_scale: float = 1.0) -> np.ndarray:
    """(H, W) float32 depth in mm from a 16-bit PNG/TIF (BOP: stored value x depth_scale), 0 = no
    reading. A float image's NaN and infinities (how many RGB-D SDKs write a pixel without a
    reading) are no reading too: left in, one would spoil every pose fitted to that depth. A float
    image in metres read with depth_scale 1 would spoil every pose too, silently: it is refused."""
    path = Path(path)
    depth = _decode(path, cv2.IMREAD_ANYDEPTH, "depth image not found", "cannot decode depth image")
    if depth.ndim != 2:
        raise InputError(path, f"depth image must have one channel, has shape {depth.shape}")
    if depth.dtype not in (np.uint16, np.float32):
        raise InputError(path, f"depth image must be 16-bit, is {depth.dtype}")
    return depth_in_mm(depth.astype(np.float32) * np.float32(depth_scale), path,
                       "write it in mm, or set depth_scale in the camera file: 1000 for metres")


def depth_in_mm(depth: np.ndarray, source: Path | None, fix: str) -> np.ndarray:
    """Depth as genflow takes it, from a file or an array: float32 mm, NaN and infinities 0 (no
    reading). One whose largest reading is under METRES_BELOW_MM is in metres (no object is within
    a centimetre of a camera that sees it), and is refused, saying `fix`; so is one with negative
    readings (a float file's sign flipped), which would be fitted as mm and spoil every pose."""
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32, copy=False)  # a new array: the caller's stays
    if 0 < depth.max() < METRES_BELOW_MM:
        raise InputError(source, f"depth's largest value is {depth.max():g} mm: depth must be in mm, not metres ({fix})")
    if depth.min() < 0:
        raise InputError(source, f"depth holds negative values (down to {depth.min():g}); depth is in mm, 0 or NaN = no reading")
    return depth


def read_mask(path: str | Path) -> np.ndarray:
    """A BOP mask PNG as (H, W) bool (non-zero = object)."""
    mask = _decode(Path(path), cv2.IMREAD_GRAYSCALE, "mask not found", "cannot decode mask")
    return mask > 0
