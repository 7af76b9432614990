"""Real photographs, material textures, cut-out photographs of things and household meshes for the training world.

The procedural world (textures.py, objects.py) is what the networks fall back on; real photographs
as backgrounds, floors and object prints, and real object models as distractors, are what brings the
samples closer to real photos. Nothing can be downloaded at run time, so `make assets`
(scripts/collect_assets.py) installs Debian packages that carry such files and collects them into one
folder, each file's package and licence recorded in its manifest:

    ASSETS/photos/*.jpg     wallpapers and backgrounds (photographs and artwork), at most 1024 px a side
    ASSETS/textures/*.jpg   material textures (stone, wood, metal, fabric, paper)
    ASSETS/meshes/*.ply     textured household models baked to vertex colours, in their own units (mm)
    ASSETS/cutouts/*.png    photographs of single things (animals, food, tools, ...) cut out along their
                            outline: RGBA, transparent around the thing, at most 512 px a side
    ASSETS/manifest.json    {"files": [{"file", "kind", "package", "source", "licence"}]}

The folder is $GENFLOW_ASSETS, else ~/.cache/genflow/assets. Where it is missing or empty every
function here returns nothing and the world stays procedural: tests and `make demo` never need it.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import cv2
import numpy as np

ASSETS_ENV = "GENFLOW_ASSETS"
KINDS = ("photos", "textures", "meshes", "cutouts")
IMAGE_CACHE = 48  # decoded images kept per process (a 1024 x 768 photo is 2.4 MB)
MANIFEST = "manifest.json"


def asset_folder() -> Path:
    """Where the assets are (whether or not anything is there)."""
    configured = os.environ.get(ASSETS_ENV)
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "genflow" / "assets"


@functools.cache
def asset_files(kind: str, folder: Path | None = None) -> tuple[Path, ...]:
    """The files of one kind, sorted (every process draws the same file for the same number)."""
    if kind not in KINDS:
        raise ValueError(f"asset kind {kind!r}: one of {', '.join(KINDS)}")
    root = (folder or asset_folder()) / kind
    suffixes = {"meshes": (".ply",), "cutouts": (".png",)}.get(kind, (".jpg", ".png"))
    return tuple(sorted(p for p in root.glob("*") if p.suffix.lower() in suffixes)) if root.is_dir() else ()


@functools.lru_cache(maxsize=IMAGE_CACHE)
def read_asset_image(path: Path, alpha: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB, or with `alpha` (H, W, 4) RGBA, read-only (shared by every caller)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if alpha else cv2.IMREAD_COLOR)
    if image is None or (alpha and (image.ndim != 3 or image.shape[2] != 4)):
        raise ValueError(f"{path}: not a readable {'RGBA ' if alpha else ''}image (rerun `make assets`)")
    image = np.ascontiguousarray(image[..., [2, 1, 0, 3][:image.shape[2]]])
    image.flags.writeable = False
    return image


def random_asset_image(rng: np.random.Generator, kind: str) -> np.ndarray | None:
    """A random image of `kind` ("photos", "textures", or "cutouts", RGBA), or None where there are none."""
    files = asset_files(kind)
    return read_asset_image(files[int(rng.integers(len(files)))], alpha=kind == "cutouts") if files else None
