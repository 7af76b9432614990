"""2D detections (object boxes, optionally masks) that pose estimation starts from.

Two formats are read; `load_detections(path)` picks one by suffix (``.json``/``.json.gz`` or
``.csv``), else by content (a file starting with ``[`` is JSON).

1. BOP'22+ default detections (CNOS and the other BOP baselines), a JSON list::

       [{"scene_id": 2, "image_id": 3, "category_id": 1, "score": 0.98,
         "bbox": [x, y, w, h], "segmentation": {"counts": ..., "size": [h, w]}, "time": 0.41}, ...]

   category_id is the BOP obj_id, score the detector's confidence in (0, 1], bbox in pixels
   (top-left corner, width, height), time in seconds for the whole image (optional). segmentation
   (optional, may be ``{}``) is a COCO RLE, with ``counts`` either an uncompressed list of run
   lengths over the image in column-major (Fortran) order that starts with the run of zeros
   (possibly 0), as the BOP toolkit writes them, or a COCO compressed string (pycocotools). Masks
   are decoded only when `Detection.mask()` is called. A missing or empty bbox is taken from the
   mask's extent.

2. Plain boxes, for users who have nothing else: a CSV file with a header line ::

       image,obj_id,x,y,w,h,score
       000003.png,1,388,164,35,47,0.9
       000003,5,375,225,62,94,

   ``image`` is an image file name (``000003.png``) or its stem (``000003``), of a path
   (``rgb/000003.png``) its last part as of a JSON ``file_name``, matched against the images of the
   folder being processed (`match_images`); ``obj_id`` the object's id (as in the
   mesh folder); ``x,y,w,h`` the box in pixels: top-left corner, width and height, w and h > 0;
   ``score`` optional, in (0, 1] (the column may be left out or a cell left empty: 1.0). Columns may
   come in any order; blank lines are ignored. These detections have no scene_id/im_id and no mask.

Both readers drop exact repeats, detections identical in image, obj_id, box, score and mask (as
detectors and merging scripts write them), with one warning line for the file: each would become
the same pose, and a results file with a row repeated is refused by `genflow eval` (BOP'24 would
count every copy as a false positive). Detections that differ in any of these are all kept.

`write_detections` writes the BOP JSON format (e.g. detections made from ground truth), and
`mask_to_rle` encodes a mask as BOP does (uncompressed, column-major, starting with the zero run).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import InputError
from .bop_write import save_bop_json
from .jsonfile import read_text
from .validate import box, integer, is_int, number, required

log = logging.getLogger("genflow")

BOX_CSV_COLUMNS = ("image", "obj_id", "x", "y", "w", "h", "score")
BOX_CSV_REQUIRED = ("image", "obj_id", "x", "y", "w", "h")


# ----------------------------------------------------------------------------------------------
# RLE
# ----------------------------------------------------------------------------------------------


def mask_to_rle(mask: np.ndarray) -> dict:
    """(H, W) mask -> {"counts": [run lengths], "size": [H, W]}: column-major runs starting with the
    zeros (a leading 0 when the first pixel is set), as bop_toolkit's binary_mask_to_rle."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, has shape {mask.shape}")
    flat = mask.astype(bool).ravel(order="F")
    counts: list[int] = []
    if flat.size:
        if flat[0]:
            counts.append(0)
        change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        edges = np.concatenate(([0], change, [flat.size]))
        counts.extend(np.diff(edges).tolist())
    return {"counts": counts, "size": [int(mask.shape[0]), int(mask.shape[1])]}


def _string_counts(s: str) -> list[int]:
    """Run lengths of a COCO compressed RLE string (pycocotools' rleFrString)."""
    counts: list[int] = []
    p, n = 0, len(s)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise ValueError("compressed RLE string ends inside a number")
            c = ord(s[p]) - 48
            if c < 0 or c > 63:
                raise ValueError(f"invalid character {s[p]!r} in compressed RLE string")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _check_rle(rle: Any) -> tuple[int, int, Any]:
    """Validate an RLE dict; returns (h, w, counts). ValueError says what is wrong."""
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise ValueError("segmentation must be an RLE object with 'counts' and 'size'")
    size = rle["size"]
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(is_int(v) and v > 0 for v in size)
    ):
        raise ValueError(f"segmentation 'size' must be [height, width] of positive integers, got {size!r}")
    counts = rle["counts"]
    if not isinstance(counts, (list, str, bytes)):
        raise ValueError("segmentation 'counts' must be a list of run lengths or a compressed string")
    return int(size[0]), int(size[1]), counts


def rle_to_mask(rle: Mapping) -> np.ndarray:
    """Decode a BOP/COCO RLE (uncompressed list or compressed string) to an (H, W) bool mask.

    Raises ValueError on a malformed RLE (negative runs, runs longer than the image, bad string).
    Uncompressed runs that stop short of the image are padded with zeros, as the BOP toolkit does.
    """
    from pycocotools import mask as mask_util

    h, w, counts = _check_rle(rle)
    n = h * w
    if isinstance(counts, list):
        if not all(is_int(c) for c in counts):
            raise ValueError("segmentation 'counts' must be integers")
        arr = np.asarray(counts, np.int64)
        if (arr < 0).any():
            raise ValueError("segmentation 'counts' holds a negative run length")
        total = int(arr.sum())
        if total > n:
            raise ValueError(f"segmentation runs cover {total} pixels, more than {h}x{w}={n}")
        counts = [int(c) for c in counts]
        if total < n:  # pad with background
            if len(counts) % 2 == 1:
                counts[-1] += n - total
            else:
                counts.append(n - total)
        compressed = mask_util.frPyObjects({"counts": counts, "size": [h, w]}, h, w)
    else:
        s = counts.decode("ascii") if isinstance(counts, bytes) else counts
        runs = _string_counts(s)
        if any(c < 0 for c in runs):
            raise ValueError("compressed RLE string decodes to a negative run length")
        if sum(runs) != n:
            raise ValueError(f"compressed RLE covers {sum(runs)} pixels, image {h}x{w} has {n}")
        compressed = {"counts": s.encode("ascii"), "size": [h, w]}
    with warnings.catch_warnings():
        # pycocotools 2.0.x under numpy 2 warns about __array__(copy=...) on every decode
        warnings.simplefilter("ignore", DeprecationWarning)
        return mask_util.decode(compressed).astype(bool)


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) around a mask's pixels; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def _rle_bbox(rle: Mapping) -> tuple[float, float, float, float]:
    """(x, y, w, h) extent of an RLE mask; zeros for an empty mask."""
    return tuple(float(v) for v in mask_box(rle_to_mask(rle)) or (0, 0, 0, 0))  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# Detection
# ----------------------------------------------------------------------------------------------


@dataclass
class Detection:
    """One detected object instance. bbox = (x, y, w, h) in pixels, time in seconds (-1 unknown).

    BOP detections carry scene_id/im_id, and the image's name where the entry has a `file_name` (or
    `image`) field; box-CSV ones carry the image's name (scene_id/im_id None); a name given as a
    path is its last part (`_image_name`). `rle` holds the undecoded mask, if any; `source` says
    where the entry came from (file and entry/line) for error messages, `index` its place in the
    file (0-based; None for one made in code), which a pose made from it carries so that a user can
    find its detection.
    """

    scene_id: int | None
    im_id: int | None
    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float = 1.0
    time: float = -1.0
    image: str | None = None
    rle: dict | None = field(default=None, repr=False)
    source: tuple[Path | None, str] = field(default=(None, ""), repr=False, compare=False)
    index: int | None = field(default=None, compare=False)

    @property
    def image_key(self) -> tuple[int, int] | str:
        """(scene_id, im_id) for BOP detections, else the image name."""
        if self.scene_id is not None and self.im_id is not None:
            return (self.scene_id, self.im_id)
        return self.image or ""

    def has_mask(self) -> bool:
        return self.rle is not None

    def mask(self, image_shape: tuple[int, int] | None = None) -> np.ndarray | None:
        """(H, W) bool mask, decoded now (not cached); None without segmentation. With
        `image_shape` (H, W), a mask of another size is an InputError."""
        if self.rle is None:
            return None
        path, where = self.source
        try:
            mask = rle_to_mask(self.rle)
        except ValueError as exc:
            raise InputError(path, f"{where}: {exc}" if where else str(exc)) from None
        if image_shape is not None and mask.shape != tuple(image_shape):
            message = f"mask is {mask.shape[1]}x{mask.shape[0]}, image {image_shape[1]}x{image_shape[0]}"
            raise InputError(path, f"{where}: {message}" if where else message)
        return mask

    @classmethod
    def from_mask(
        cls,
        mask: np.ndarray,
        obj_id: int,
        scene_id: int | None = None,
        im_id: int | None = None,
        score: float = 1.0,
        time: float = -1.0,
        image: str | None = None,
    ) -> "Detection":
        """A detection whose box is the mask's extent (e.g. made from ground truth)."""
        mask = np.asarray(mask, bool)
        extent = mask_box(mask)
        if extent is None:
            raise ValueError("empty mask")
        bbox = tuple(float(v) for v in extent)
        return cls(scene_id, im_id, int(obj_id), bbox, float(score), float(time), image, mask_to_rle(mask))


# ----------------------------------------------------------------------------------------------
# Readers
# ----------------------------------------------------------------------------------------------


def check_box(path: Path | None, values: Sequence[float], where: str) -> tuple[float, float, float, float]:
    x, y, w, h = (float(v) for v in values)
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise InputError(path, f"{where}: box values must be finite numbers")
    if w <= 0 or h <= 0:
        raise InputError(path, f"{where}: non-positive box size (w={w:g}, h={h:g})")
    return (x, y, w, h)


def check_score(path: Path, score: float, where: str) -> None:
    """A detector's confidence is at most 1: a file with a score above (a percentage, a logit) is on
    another scale, and its poses would get scores outside the [0, 1] that the results file has."""
    if score > 1:
        raise InputError(path, f"{where}: score {score:g} is above 1: scores must be in (0, 1] (a percentage: divide by 100)")


def _image_name(given: str) -> str:
    """The image name a detection gives, as it is matched: a detector run on a user's folder may
    write the image's path (``rgb/000003.png``), and the images are matched by their own names."""
    return Path(given).name


def _parse_bop_entry(path: Path, i: int, e: Any) -> Detection:
    where = f"detection {i}"
    scene_id, im_id, obj_id = (integer(path, required(path, e, key, where), key, where)
                               for key in ("scene_id", "image_id", "category_id"))
    score = number(path, required(path, e, "score", where), "score", where, finite=True)
    check_score(path, score, where)
    time = number(path, e.get("time", -1.0), "time", where, finite=True)
    seg = e.get("segmentation")
    if seg is not None and not (isinstance(seg, dict) and not seg):
        if isinstance(seg, list):
            raise InputError(path, f"{where}: polygon segmentations are not supported, only RLE")
        try:
            _check_rle(seg)
        except ValueError as exc:
            raise InputError(path, f"{where}: {exc}") from None
        rle: dict | None = {"counts": seg["counts"], "size": list(seg["size"])}
    else:
        rle = None
    bbox = e.get("bbox")
    if bbox is None or (isinstance(bbox, list) and not bbox):
        if rle is None:
            raise InputError(path, f"{where}: has neither 'bbox' nor 'segmentation'")
        try:
            bbox = _rle_bbox(rle)
        except ValueError as exc:
            raise InputError(path, f"{where}: {exc}") from None
    else:
        bbox = box(path, bbox, "bbox", where)
    bbox = check_box(path, bbox, where)
    image = e.get("file_name", e.get("image"))  # a detector run on a user's images may name them
    if image is not None and not (isinstance(image, str) and image.strip()):
        raise InputError(path, f"{where}: 'file_name' must be the image's file name, got {image!r}")
    return Detection(scene_id, im_id, obj_id, bbox, score, time, None if image is None else _image_name(image), rle, (path, where), i)


def read_bop_detections(path: str | Path, text: str | None = None) -> list[Detection]:
    """BOP'22+/CNOS detection JSON (list of {scene_id, image_id, category_id, score, bbox,
    segmentation, time}); masks stay encoded until `Detection.mask()`."""
    path = Path(path)
    if text is None:
        text = read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, list):
        raise InputError(path, f"expected a JSON list of detections, got {type(data).__name__}")
    if not data:
        raise InputError(path, "file holds no detections")
    return _without_repeats(path, [_parse_bop_entry(path, i, e) for i, e in enumerate(data)])


def read_box_csv(path: str | Path, text: str | None = None) -> list[Detection]:
    """The plain box CSV (header ``image,obj_id,x,y,w,h[,score]``); see the module docstring."""
    path = Path(path)
    if text is None:
        text = read_text(path)
    lines = text.splitlines()
    header_no = next((n for n, line in enumerate(lines, 1) if line.strip()), None)
    if header_no is None:
        raise InputError(path, "file holds no detections")
    header = [c.strip().lower() for c in next(csv.reader([lines[header_no - 1]]))]
    missing = [c for c in BOX_CSV_REQUIRED if c not in header]
    unknown = [c for c in header if c not in BOX_CSV_COLUMNS]
    if missing or unknown or len(set(header)) != len(header):
        raise InputError(
            path,
            f"line {header_no}: header must be '{','.join(BOX_CSV_COLUMNS)}' (score optional), got {','.join(header)!r}",
        )
    col = {name: header.index(name) for name in header}
    out: list[Detection] = []
    for line_no in range(header_no + 1, len(lines) + 1):
        line = lines[line_no - 1]
        if not line.strip():
            continue
        where = f"line {line_no}"
        cells = [c.strip() for c in next(csv.reader(io.StringIO(line)))]
        if len(cells) != len(header):
            raise InputError(path, f"{where}: expected {len(header)} fields ({','.join(header)}), got {len(cells)}")
        image = cells[col["image"]]
        if not image:
            raise InputError(path, f"{where}: empty image name")
        try:
            obj_id = int(cells[col["obj_id"]])
        except ValueError:
            raise InputError(path, f"{where}: obj_id {cells[col['obj_id']]!r} is not an integer") from None
        if obj_id < 0:
            raise InputError(path, f"{where}: obj_id must not be negative, got {obj_id}")
        box = []
        for key in ("x", "y", "w", "h"):
            try:
                box.append(float(cells[col[key]]))
            except ValueError:
                raise InputError(path, f"{where}: {key} {cells[col[key]]!r} is not a number") from None
        bbox = check_box(path, box, where)
        score = 1.0
        if "score" in col and cells[col["score"]]:
            try:
                score = float(cells[col["score"]])
            except ValueError:
                raise InputError(path, f"{where}: score {cells[col['score']]!r} is not a number") from None
            if not math.isfinite(score):
                raise InputError(path, f"{where}: score must be finite")
            check_score(path, score, where)
        out.append(Detection(None, None, obj_id, bbox, score, -1.0, _image_name(image), None, (path, where), len(out)))
    if not out:
        raise InputError(path, "file holds no detections")
    return _without_repeats(path, out)


def _sameness(d: Detection) -> tuple:
    """What two detections share when they are repeats of one: the image (its ids and its name),
    obj_id, box, score and mask as written (as JSON text: comparable whatever its counts hold).
    Not the time: BOP gives it for the whole image, and no pose depends on it."""
    rle = None if d.rle is None else json.dumps(d.rle, sort_keys=True)
    return (d.scene_id, d.im_id, d.image, d.obj_id, d.bbox, d.score, rle)


def _without_repeats(path: Path, detections: list[Detection]) -> list[Detection]:
    """The detections of a file with its exact repeats left out, the first of each kept (with its
    place in the file, which its pose carries), and one warning line if there were any: each repeat
    would be the same pose again, a row that `genflow eval` refuses."""
    first: dict[tuple, Detection] = {}
    repeats: list[tuple[Detection, Detection]] = []
    for d in detections:
        key = _sameness(d)
        if key in first:
            repeats.append((d, first[key]))
        else:
            first[key] = d
    if repeats:
        (again, original), n = repeats[0], len(repeats)
        log.warning("%s: %d identical repeated detection%s dropped (%s repeats %s%s)", path, n, "" if n == 1 else "s",
                    again.source[1], original.source[1], "" if n == 1 else ", ...")
    return list(first.values())


def load_detections(path: str | Path) -> list[Detection]:
    """Detections from a BOP/CNOS JSON (.json, .json.gz) or a box CSV (.csv); other suffixes are
    told apart by content. Raises InputError for a missing, malformed or empty file."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".json", ".json.gz")):
        return read_bop_detections(path)
    if name.endswith(".csv"):
        return read_box_csv(path)
    text = read_text(path)
    if text.lstrip().startswith(("[", "{")):
        return read_bop_detections(path, text)
    return read_box_csv(path, text)


# ----------------------------------------------------------------------------------------------
# Grouping, matching, writing
# ----------------------------------------------------------------------------------------------


def group_by_image(
    detections: Iterable[Detection], sort_by_score: bool = True
) -> dict[tuple[int, int] | str, list[Detection]]:
    """{image_key: [detections]}: keys (scene_id, im_id) for BOP detections, the image name for
    box-CSV ones; images in order of first appearance, detections best score first (stable)."""
    groups: dict[Any, list[Detection]] = {}
    for d in detections:
        groups.setdefault(d.image_key, []).append(d)
    if sort_by_score:
        for k in groups:
            groups[k].sort(key=lambda d: -d.score)
    return groups


def filter_detections(
    detections: Iterable[Detection], min_score: float = 0.0, obj_ids: Iterable[int] | None = None
) -> list[Detection]:
    keep = None if obj_ids is None else set(obj_ids)
    return [d for d in detections if d.score >= min_score and (keep is None or d.obj_id in keep)]


def match_images(
    detections: Iterable[Detection], image_paths: Iterable[str | Path]
) -> tuple[dict[Path, list[Detection]], list[Detection]]:
    """Assign detections to image files: those that name their image (a box CSV, a BOP entry's
    `file_name`) by file name, else by stem; the others by image_id = the number of the file's stem
    (``000003.png`` is image 3). Returns the matched
    detections per image and those that match no image (detections of other images are normal when
    a run covers part of a dataset). InputError (naming the CSV line) for an ambiguous stem."""
    paths = [Path(p) for p in image_paths]
    by_name = {p.name: p for p in paths}
    by_stem: dict[str, list[Path]] = {}
    by_im_id: dict[int, list[Path]] = {}
    for p in paths:
        by_stem.setdefault(p.stem, []).append(p)
        if p.stem.isdigit():
            by_im_id.setdefault(int(p.stem), []).append(p)
    matched: dict[Path, list[Detection]] = {}
    unmatched: list[Detection] = []
    for d in detections:
        src, where = d.source
        if d.image is not None:
            cands = [by_name[d.image]] if d.image in by_name else by_stem.get(d.image, [])
            label = repr(d.image)
        else:
            cands = by_im_id.get(d.im_id, [])
            label = f"image_id {d.im_id}"
        if len(cands) > 1:
            names = ", ".join(sorted(c.name for c in cands))
            raise InputError(src, f"{where}: {label} is ambiguous ({names}); give the file name")
        if cands:
            matched.setdefault(cands[0], []).append(d)
        else:
            unmatched.append(d)
    return matched, unmatched


def usable_detections(detections: Iterable[Detection], width: int, height: int) -> list[Detection]:
    """The detections of one width x height image that a pose can be made from, boxes clipped to
    the image. Detections come from another program: one whose score is 0 or below, whose box has no
    area inside the image or whose mask is empty would become a confident wrong pose, so each is
    reported ("skipped: ...") and left out. A mask of another size than the image is an InputError
    (the file is for other images). Masks are decoded here once, so that this is known before a run."""
    kept = []
    for k, d in enumerate(detections):
        x, y, w, h = d.bbox
        x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
        mask = d.mask((height, width))
        if d.score <= 0:
            why = f"its score is {d.score:g} (a detector's 0 or below means no object)"
        elif x1 - x0 < 1 or y1 - y0 < 1:
            why = f"its box {[round(v, 1) for v in d.bbox]} has no area inside the {width}x{height} image"
        elif mask is not None and not mask.any():
            why = "its mask is empty"
        else:
            kept.append(replace(d, bbox=(x0, y0, x1 - x0, y1 - y0)))
            continue
        log.warning("%s (obj_id %d): skipped: %s", _place(d, k), d.obj_id, why)
    return kept


def _place(d: Detection, k: int) -> str:
    """Where a reported detection is: its file and entry or line, or for one made in code (no
    file) its index `k` in the list given, as the Python API's own checks name it."""
    path, where = d.source
    where = where or f"detections[{k}]"
    return where if path is None else f"{path}: {where}"


def detection_to_json(d: Detection) -> dict:
    """The BOP'22 JSON entry of a detection (scene_id/im_id required)."""
    if d.scene_id is None or d.im_id is None:
        raise ValueError("BOP detection files need scene_id and im_id")
    entry = {
        "bbox": [float(v) for v in d.bbox],
        "category_id": int(d.obj_id),
        "image_id": int(d.im_id),
        "scene_id": int(d.scene_id),
        "score": float(d.score),
        "segmentation": d.rle if d.rle is not None else {},
        "time": float(d.time),
    }
    if d.image is not None:
        entry["file_name"] = d.image
    return entry


def write_detections(path: str | Path, detections: Iterable[Detection]) -> None:
    """Write a BOP'22 detection JSON, laid out as the toolkit's save_json (one entry per line)."""
    save_bop_json(path, [detection_to_json(d) for d in detections])


__all__ = [
    "Detection",
    "detection_to_json",
    "filter_detections",
    "group_by_image",
    "load_detections",
    "mask_box",
    "mask_to_rle",
    "match_images",
    "read_bop_detections",
    "read_box_csv",
    "rle_to_mask",
    "usable_detections",
    "write_detections",
]
