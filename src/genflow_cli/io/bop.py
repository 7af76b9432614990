"""BOP datasets read as the BOP toolkit reads them, every value checked.

Layout (BOP-scenewise, https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/camera.json                      fx, fy, cx, cy, width, height, depth_scale
    ROOT/test_targets_bop19.json          [{scene_id, im_id, obj_id, inst_count}, ...]  (6D localization)
    ROOT/test_targets_bop24.json          [{scene_id, im_id}, ...]                      (6D detection)
    ROOT/models[_eval]/models_info.json   {obj_id: {diameter, min_x.., size_x.., symmetries_*}}
    ROOT/SPLIT[_TYPE]/SCENE/scene_camera.json   {im_id: {cam_K, depth_scale, [cam_R_w2c, cam_t_w2c]}}
    ROOT/SPLIT[_TYPE]/SCENE/scene_gt.json       {im_id: [{obj_id, cam_R_m2c, cam_t_m2c}, ...]}
    ROOT/SPLIT[_TYPE]/SCENE/scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]}
    ROOT/SPLIT[_TYPE]/SCENE/{rgb|gray}/IMID.{png|jpg|tif}, depth/IMID.{png|tif} (uint16, x depth_scale = mm)
    ROOT/SPLIT[_TYPE]/SCENE/{mask|mask_visib}/IMID_GTID.png

SCENE and IMID are zero-padded to 6 digits. Integer JSON keys (im_id, obj_id) come back as ints,
rotations as (3, 3) float64 arrays and translations as (3,) float64 arrays in millimetres.

The files are written by `bop_write.py`, the results CSV lives in `results.py`; pixels are read by
`images.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

import numpy as np

from ..errors import InputError
from ..geometry.poses import pose_matrix
from .images import IMAGE_SUFFIXES, read_depth, read_mask, read_rgb
from .jsonfile import read_json
from .validate import box, int_keyed, integer, number, numbers, pose_problem, required, rotation_problem

TARGETS_FILES = {"bop19": "test_targets_bop19.json", "bop24": "test_targets_bop24.json"}
# fx and fy in pixels lie within these multiples of the image's larger side. At 0.1 a pinhole sees
# 157 degrees across, wider than any lens that is not a fisheye (which no pinhole model fits); at
# 100 it sees 0.6 degrees, less than a 2000 mm lens on a full-frame sensor (fx = 55 sides). A focal
# length in mm (4 on a phone) or normalized intrinsics (fx about 1) fall far below, 1e300 far above.
FOCAL_PER_SIDE = (0.1, 100.0)

Annotation = TypeVar("Annotation")


# ----------------------------------------------------------------------------------------------
# Data classes
# ----------------------------------------------------------------------------------------------


class ArrayEq:
    """Dataclass equality that compares numpy fields by value (exact, NaN == NaN); fields marked
    `compare=False` are left out, as a dataclass's own equality leaves them."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in self.__dataclass_fields__.values():  # type: ignore[attr-defined]
            if not f.compare:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(a, b, equal_nan=True):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(eq=False)
class CameraInfo(ArrayEq):
    """Pinhole intrinsics; `depth_scale` turns depth-image values into mm. Optional world-to-camera
    extrinsics (R_w2c (3, 3), t_w2c (3,) mm) as some scene_camera.json files carry them."""

    K: np.ndarray
    depth_scale: float = 1.0
    width: int | None = None
    height: int | None = None
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        self.depth_scale = float(self.depth_scale)
        if self.R_w2c is not None:
            self.R_w2c = np.asarray(self.R_w2c, np.float64).reshape(3, 3)
        if self.t_w2c is not None:
            self.t_w2c = np.asarray(self.t_w2c, np.float64).reshape(3)


@dataclass(eq=False)
class GtInstance(ArrayEq):
    """One annotated object instance of scene_gt.json: model-to-camera pose, t in mm."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        self.obj_id = int(self.obj_id)
        self.R = np.asarray(self.R, np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, np.float64).reshape(3)

    @property
    def pose(self) -> np.ndarray:
        """The 4x4 model-to-camera matrix."""
        return pose_matrix(self.R, self.t)


@dataclass
class GtInfo:
    """One entry of scene_gt_info.json (same order as scene_gt.json). Boxes are (x, y, w, h) pixels.
    Pixel counts may be missing in some files (px_count_valid needs a depth image): None then."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    visib_fract: float
    px_count_all: int | None = None
    px_count_valid: int | None = None
    px_count_visib: int | None = None


@dataclass(frozen=True)
class Target:
    """A test target. BOP'19 lists (scene, image, object, instance count); BOP'24 lists only the
    image, so `obj_id` and `inst_count` are None there."""

    scene_id: int
    im_id: int
    obj_id: int | None = None
    inst_count: int | None = None


@dataclass(eq=False)
class ModelInfo(ArrayEq):
    """One entry of models_info.json, in mm. Discrete symmetries as (S, 4, 4) transforms, continuous
    ones as [{"axis": [x, y, z], "offset": [x, y, z]}] as BOP writes them."""

    diameter: float
    min_xyz: np.ndarray
    size_xyz: np.ndarray
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.diameter = float(self.diameter)
        self.min_xyz = np.asarray(self.min_xyz, np.float64).reshape(3)
        self.size_xyz = np.asarray(self.size_xyz, np.float64).reshape(3)
        self.symmetries_discrete = np.asarray(self.symmetries_discrete, np.float64).reshape(-1, 4, 4)


# ----------------------------------------------------------------------------------------------
# Readers of single files
# ----------------------------------------------------------------------------------------------


def check_intrinsics(path: Path, K: np.ndarray, depth_scale: float, where: str) -> None:
    """A camera that runs with fx = 0 or a NaN writes NaN or 1e50 translations: refuse it instead."""
    K = np.asarray(K, np.float64).reshape(3, 3)
    if not np.isfinite(K).all():
        raise InputError(path, f"{where}: K holds a non-finite number")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"{where}: fx and fy must be positive (focal lengths in pixels), got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if K[1, 0] != 0 or list(K[2]) != [0, 0, 1]:
        raise InputError(path, f"{where}: K must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] (row-major), got {K.ravel().tolist()}")
    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise InputError(path, f"{where}: depth_scale must be a positive number (depth value x depth_scale = mm), got {depth_scale:g}")


def check_in_pixels(path: Path, K: np.ndarray, width: int, height: int, where: str) -> None:
    """A camera that runs with normalized intrinsics, a focal length in mm or one of 1e300 writes
    translations of 1e5 mm or overflows the renderer: K must be in pixels of the image it is for,
    its principal point inside the image and fx, fy within FOCAL_PER_SIDE of its larger side."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise InputError(path, f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} image "
                               "(K must be in pixels)")
    low, high = (k * max(width, height) for k in FOCAL_PER_SIDE)
    if not (low <= fx <= high and low <= fy <= high):
        raise InputError(path, f"{where}: fx={fx:g}, fy={fy:g} are not focal lengths in pixels of a {width}x{height} image "
                               f"(expected {low:g} to {high:g}; normalized or mm intrinsics must be given in pixels)")


def read_camera(path: str | Path) -> CameraInfo:
    """camera.json: {cx, cy, fx, fy, height, width, [depth_scale]}."""
    path = Path(path)
    return _parse_camera(path, read_json(path))


def _parse_camera(path: Path, data: Any) -> CameraInfo:
    if not isinstance(data, dict):
        raise InputError(path, "expected a JSON object with fx, fy, cx, cy, width, height")
    vals = {k: number(path, required(path, data, k, "camera"), k, "camera") for k in ("fx", "fy", "cx", "cy")}
    width = integer(path, required(path, data, "width", "camera"), "width", "camera")
    height = integer(path, required(path, data, "height", "camera"), "height", "camera")
    depth_scale = number(path, data.get("depth_scale", 1.0), "depth_scale", "camera")
    if width <= 0 or height <= 0:
        raise InputError(path, f"camera: width and height must be positive, got {width}x{height}")
    K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    check_intrinsics(path, K, depth_scale, "camera")
    check_in_pixels(path, K, width, height, "camera")
    return CameraInfo(K=K, depth_scale=depth_scale, width=width, height=height)


def _parse_scene_camera_entry(path: Path, entry: Any, where: str) -> CameraInfo:
    if isinstance(entry, dict) and "cam_K" not in entry and "cam_model" in entry:
        raise InputError(path, f"{where}: non-pinhole 'cam_model' cameras are not supported")
    K = numbers(path, required(path, entry, "cam_K", where), 9, "cam_K", where)
    depth_scale = number(path, entry.get("depth_scale", 1.0), "depth_scale", where)
    check_intrinsics(path, K, depth_scale, where)
    R = t = None
    if "cam_R_w2c" in entry:
        R = numbers(path, entry["cam_R_w2c"], 9, "cam_R_w2c", where)
    if "cam_t_w2c" in entry:
        t = numbers(path, entry["cam_t_w2c"], 3, "cam_t_w2c", where)
    return CameraInfo(K=K, depth_scale=depth_scale, R_w2c=R, t_w2c=t)


def read_scene_camera(path: str | Path) -> dict[int, CameraInfo]:
    """scene_camera.json -> {im_id: CameraInfo} (width/height None: they live in camera.json)."""
    path = Path(path)
    return _parse_scene_camera(path, read_json(path))


def _parse_scene_camera(path: Path, data: Any) -> dict[int, CameraInfo]:
    data = int_keyed(path, data, "im_id")
    return {im_id: _parse_scene_camera_entry(path, e, f"image {im_id}") for im_id, e in data.items()}


def read_camera_file(path: str | Path) -> CameraInfo | dict[int, CameraInfo]:
    """A BOP camera.json (one K for all images) or a scene_camera.json ({im_id: K})."""
    path = Path(path)
    data = read_json(path)
    if isinstance(data, dict) and data and all(str(k).isdigit() for k in data):
        return _parse_scene_camera(path, data)
    if isinstance(data, dict) and any(k in data for k in ("fx", "fy", "cx", "cy")):  # a camera.json, which says what it lacks
        return _parse_camera(path, data)
    raise InputError(path, "not a camera file: expected a BOP camera.json (fx, fy, cx, cy, width, height) or scene_camera.json")


def camera_of(cameras: CameraInfo | dict[int, CameraInfo], im_id: int | None, path: str | Path) -> CameraInfo:
    """The camera of one image from what `read_camera_file` returned (`path` names it in errors)."""
    if isinstance(cameras, CameraInfo):
        return cameras
    if im_id is None or im_id not in cameras:
        raise InputError(path, f"has no cam_K for image id {im_id} (scene_camera.json is keyed by image id)")
    return cameras[im_id]


def check_image_size(image: Path, size: tuple[int, int], camera: CameraInfo, camera_path: Path) -> None:
    """An image must have the size its camera was calibrated at (when the camera file says it), and
    its K be in its pixels (a scene_camera.json's K meets a size only here, at its image's)."""
    if camera.width is not None and camera.height is not None and size != (camera.width, camera.height):
        raise InputError(image, f"image is {size[0]}x{size[1]} but the camera ({camera_path.name}) is {camera.width}x{camera.height}")
    check_in_pixels(camera_path, camera.K, *size, f"image {image.name}")


def _annotations(path: Path, parse: Callable[[Any, str], Annotation]) -> dict[int, list[Annotation]]:
    """{im_id: [parse(entry, where), ...]} of a file that lists annotations per image, in file order
    (scene_gt.json, scene_gt_info.json: the gt_id is the list index)."""
    data = int_keyed(path, read_json(path), "im_id")
    out: dict[int, list[Annotation]] = {}
    for im_id, entries in data.items():
        if not isinstance(entries, list):
            raise InputError(path, f"image {im_id}: expected a list of annotations")
        out[im_id] = [parse(e, f"image {im_id}, annotation {gt_id}") for gt_id, e in enumerate(entries)]
    return out


def read_scene_gt(path: str | Path) -> dict[int, list[GtInstance]]:
    """scene_gt.json -> {im_id: [GtInstance, ...]} in file order (the gt_id is the list index). Its
    poses are checked as a results file's are: a NaN or a scaled R there scores every estimate of
    that instance wrong, silently."""
    path = Path(path)

    def parse(e: Any, where: str) -> GtInstance:
        obj_id = integer(path, required(path, e, "obj_id", where), "obj_id", where)
        R = numbers(path, required(path, e, "cam_R_m2c", where), 9, "cam_R_m2c", where)
        t = numbers(path, required(path, e, "cam_t_m2c", where), 3, "cam_t_m2c", where)
        problem = pose_problem(R, t)
        if problem is not None:
            raise InputError(path, f"{where}: {problem}")
        return GtInstance(obj_id, R, t)

    return _annotations(path, parse)


def read_scene_gt_info(path: str | Path) -> dict[int, list[GtInfo]]:
    """scene_gt_info.json -> {im_id: [GtInfo, ...]} (same order as scene_gt.json)."""
    path = Path(path)

    def parse(e: Any, where: str) -> GtInfo:
        counts = {}
        for key in ("px_count_all", "px_count_valid", "px_count_visib"):
            if isinstance(e, dict) and key in e:
                counts[key] = integer(path, e[key], key, where)
        bbox_obj, bbox_visib = (tuple(int(v) for v in box(path, required(path, e, key, where), key, where))
                                for key in ("bbox_obj", "bbox_visib"))
        return GtInfo(bbox_obj=bbox_obj, bbox_visib=bbox_visib,
                      visib_fract=number(path, required(path, e, "visib_fract", where), "visib_fract", where), **counts)

    return _annotations(path, parse)


def _symmetries(path: Path, e: Any, where: str) -> tuple[np.ndarray, list[dict]]:
    """The symmetries of one models_info.json entry: (S, 4, 4) rigid transforms and continuous axes."""
    if not isinstance(e, dict):
        raise InputError(path, f"{where}: expected a JSON object, got {type(e).__name__}")
    disc = e.get("symmetries_discrete", [])
    if not isinstance(disc, list):
        raise InputError(path, f"{where}: 'symmetries_discrete' must be a list of 16-number lists")
    transforms = np.array([numbers(path, s, 16, "symmetries_discrete", where) for s in disc]).reshape(-1, 4, 4)
    for k, T in enumerate(transforms):
        problem = rotation_problem(T[:3, :3])
        if problem is None and not (np.isfinite(T).all() and list(T[3]) == [0, 0, 0, 1]):
            problem = "not a rigid transform (row-major 4x4 with the last row 0 0 0 1)"
        if problem is not None:
            raise InputError(path, f"{where}: symmetries_discrete {k}: {problem}")
    cont = e.get("symmetries_continuous", [])
    if not isinstance(cont, list):
        raise InputError(path, f"{where}: 'symmetries_continuous' must be a list")
    axes = []
    for s in cont:
        axis = numbers(path, required(path, s, "axis", where), 3, "axis", where)
        offset = numbers(path, s.get("offset", [0, 0, 0]), 3, "offset", where)
        if not (np.isfinite(axis).all() and np.isfinite(offset).all() and np.linalg.norm(axis) > 0):
            raise InputError(path, f"{where}: a continuous symmetry needs a finite, non-zero 'axis' and a finite 'offset'")
        axes.append({"axis": axis.tolist(), "offset": offset.tolist()})
    return transforms, axes


def read_symmetries(path: str | Path) -> dict[int, tuple[np.ndarray, list[dict]]]:
    """{obj_id: (discrete (S, 4, 4), continuous [{axis, offset}])} of a models_info.json, for a mesh
    folder's models_info, which may hold only what it knows (symmetries, no sizes)."""
    path = Path(path)
    data = int_keyed(path, read_json(path), "obj_id")
    return {obj_id: _symmetries(path, e, f"object {obj_id}") for obj_id, e in data.items()}


def read_models_info(path: str | Path) -> dict[int, ModelInfo]:
    """models_info.json -> {obj_id: ModelInfo}. The diameter must be a positive number: MSSD and VSD
    are fractions of it, and a NaN or negative one scores every estimate of the object wrong."""
    path = Path(path)
    data = int_keyed(path, read_json(path), "obj_id")
    out: dict[int, ModelInfo] = {}
    for obj_id, e in data.items():
        w = f"object {obj_id}"
        diameter = number(path, required(path, e, "diameter", w), "diameter", w, finite=True)
        if diameter <= 0:
            raise InputError(path, f"{w}: 'diameter' must be positive (mm), got {diameter:g}")
        mins = [number(path, required(path, e, f"min_{a}", w), f"min_{a}", w) for a in "xyz"]
        sizes = [number(path, required(path, e, f"size_{a}", w), f"size_{a}", w) for a in "xyz"]
        discrete, continuous = _symmetries(path, e, w)
        out[obj_id] = ModelInfo(diameter=diameter, min_xyz=np.array(mins), size_xyz=np.array(sizes),
                                symmetries_discrete=discrete, symmetries_continuous=continuous)
    return out


def read_targets(path: str | Path) -> list[Target]:
    """test_targets_bop19.json ({scene_id, im_id, obj_id, inst_count}) or test_targets_bop24.json
    ({scene_id, im_id}; obj_id/inst_count then None), in file order."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError(path, "expected a JSON list of targets")
    out = []
    for i, e in enumerate(data):
        w = f"target {i}"
        scene_id = integer(path, required(path, e, "scene_id", w), "scene_id", w)
        im_id = integer(path, required(path, e, "im_id", w), "im_id", w)
        obj_id = inst_count = None
        if "obj_id" in e or "inst_count" in e:
            obj_id = integer(path, required(path, e, "obj_id", w), "obj_id", w)
            inst_count = integer(path, required(path, e, "inst_count", w), "inst_count", w)
        out.append(Target(scene_id, im_id, obj_id, inst_count))
    return out


def targets_from_gt(
    scene_id: int,
    scene_gt: Mapping[int, Sequence[GtInstance]],
    scene_gt_info: Mapping[int, Sequence[GtInfo]],
    min_visib_fract: float = 0.1,
) -> list[Target]:
    """BOP'19 targets as the toolkit's enumerate_test_targets.py makes them: per image, the objects
    with at least one instance of visib_fract >= min_visib_fract, counting such instances."""
    out = []
    for im_id in sorted(scene_gt):
        counts: dict[int, int] = {}
        for gt, info in zip(scene_gt[im_id], scene_gt_info[im_id]):
            if info.visib_fract >= min_visib_fract:
                counts[gt.obj_id] = counts.get(gt.obj_id, 0) + 1
        out.extend(Target(scene_id, im_id, o, n) for o, n in counts.items())
    return out


# ----------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------


def check_split_folder(root: Path, name: str, what: str) -> None:
    """A split (or split type) names one folder of the dataset `root`: an empty name or "." would
    read the root itself as the split, and a path (../lmo/test) a folder of another dataset."""
    if not name:
        raise InputError(root, f"the {what} name is empty: give the name of a split folder of the dataset (test, val, ...)")
    if name in (".", "..") or "/" in name or "\\" in name:
        raise InputError(root, f"{what} {name!r} is not a folder name: give the name of a split folder of the dataset "
                               "(test, val, ...), not a path")


class BopDataset:
    """A BOP dataset folder, one split. Files load on first use and are cached.

    `split_type` selects e.g. ``test_primesense`` (split="test", split_type="primesense").
    """

    def __init__(self, root: str | Path, split: str = "test", split_type: str | None = None):
        self.root = Path(root)
        if self.root.is_file():
            raise InputError(self.root, "is a file, not a BOP dataset folder (the folder of camera.json, models/, test/...)")
        if not self.root.is_dir():
            raise InputError(self.root, "BOP dataset folder not found")
        check_split_folder(self.root, split, "split")
        if split_type is not None:
            check_split_folder(self.root, split_type, "split type")
        self.split = split
        self.split_type = split_type
        self.split_dir = self.root / (split if split_type is None else f"{split}_{split_type}")
        self._cache: dict[Any, Any] = {}

    # -- layout --

    def scene_dir(self, scene_id: int) -> Path:
        """SPLIT/SCENE, which must be there: every file of a scene lives in it, so a missing one is
        said of the folder, not of whichever of its files is looked for first (a folder named `2`
        is the usual cause)."""
        folder = self.split_dir / f"{int(scene_id):06d}"
        if not folder.is_dir():
            raise InputError(folder, f"scene {int(scene_id)}'s folder not found (BOP names scene folders with six digits: {folder.name})")
        return folder

    def scene_ids(self) -> list[int]:
        """Scenes of the split: its 6-digit folders."""
        if not self.split_dir.is_dir():
            raise InputError(self.split_dir, f"split folder '{self.split_dir.name}' not found")
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def im_ids(self, scene_id: int) -> list[int]:
        """Images of a scene, from scene_camera.json (every BOP image has an entry there)."""
        return sorted(self.scene_camera(scene_id))

    def _cached(self, key: Any, fn, *args):
        if key not in self._cache:
            self._cache[key] = fn(*args)
        return self._cache[key]

    # -- per-dataset files --

    def camera(self) -> CameraInfo:
        """camera.json at the root (width/height of the sensor)."""
        return self._cached("camera", read_camera, self.root / "camera.json")

    def models_dir(self, eval: bool = False) -> Path:
        """models/ (or models_eval/ with eval=True); falls back to the other one if only it exists."""
        first, second = ("models_eval", "models") if eval else ("models", "models_eval")
        if (self.root / first).is_dir() or not (self.root / second).is_dir():
            return self.root / first
        return self.root / second

    def models_info(self, eval: bool = False) -> dict[int, ModelInfo]:
        path = self.models_dir(eval) / "models_info.json"
        return self._cached(("models_info", path), read_models_info, path)

    def model_path(self, obj_id: int, eval: bool = False) -> Path:
        return self.models_dir(eval) / f"obj_{int(obj_id):06d}.ply"

    def targets_path(self, version: str | None = None) -> Path:
        """test_targets_bop19.json / _bop24.json; version None: bop19 if present, else bop24."""
        if version is None:
            for v in ("bop19", "bop24"):
                if (self.root / TARGETS_FILES[v]).is_file():
                    return self.root / TARGETS_FILES[v]
            return self.root / TARGETS_FILES["bop19"]
        if version not in TARGETS_FILES:
            raise ValueError(f"unknown targets version {version!r} (bop19 or bop24)")
        return self.root / TARGETS_FILES[version]

    def targets(self, version: str | None = None) -> list[Target]:
        path = self.targets_path(version)
        return self._cached(("targets", path), read_targets, path)

    # -- per-scene files --

    def scene_camera(self, scene_id: int) -> dict[int, CameraInfo]:
        path = self.scene_dir(scene_id) / "scene_camera.json"
        return self._cached(("scene_camera", int(scene_id)), read_scene_camera, path)

    def scene_gt(self, scene_id: int) -> dict[int, list[GtInstance]]:
        path = self.scene_dir(scene_id) / "scene_gt.json"
        return self._cached(("scene_gt", int(scene_id)), read_scene_gt, path)

    def scene_gt_info(self, scene_id: int) -> dict[int, list[GtInfo]]:
        path = self.scene_dir(scene_id) / "scene_gt_info.json"
        return self._cached(("scene_gt_info", int(scene_id)), read_scene_gt_info, path)

    def image_camera(self, scene_id: int, im_id: int) -> CameraInfo:
        """The camera of one image: scene_camera.json's K and depth_scale, with width/height from
        camera.json where that exists."""
        cams = self.scene_camera(scene_id)
        if int(im_id) not in cams:
            raise InputError(self.scene_dir(scene_id) / "scene_camera.json", f"no entry for image {im_id}")
        cam = cams[int(im_id)]
        if cam.width is None and (self.root / "camera.json").is_file():
            root_cam = self.camera()
            cam = CameraInfo(cam.K, cam.depth_scale, root_cam.width, root_cam.height, cam.R_w2c, cam.t_w2c)
        return cam

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        gts = self.scene_gt(scene_id)
        if int(im_id) not in gts:
            raise InputError(self.scene_dir(scene_id) / "scene_gt.json", f"no entry for image {im_id}")
        return gts[int(im_id)]

    # -- images --

    def _find(self, scene_id: int, folders: Sequence[str], stem: str) -> Path | None:
        for folder in folders:
            d = self.scene_dir(scene_id) / folder
            key = ("listing", d)
            if key not in self._cache:
                self._cache[key] = (
                    {p.stem: p for p in sorted(d.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
                    if d.is_dir()
                    else {}
                )
            if stem in self._cache[key]:
                return self._cache[key][stem]
        return None

    def image_path(self, scene_id: int, im_id: int, modality: str | None = None) -> Path:
        """rgb/IMID.* (png, jpg or tif), else gray/IMID.*; modality "rgb" or "gray" forces one."""
        folders = ("rgb", "gray") if modality is None else (modality,)
        p = self._find(scene_id, folders, f"{int(im_id):06d}")
        if p is None:
            raise InputError(self.scene_dir(scene_id) / folders[0], f"image {int(im_id):06d} not found")
        return p

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        p = self._find(scene_id, ("depth",), f"{int(im_id):06d}")
        if p is None:
            raise InputError(self.scene_dir(scene_id) / "depth", f"depth image {int(im_id):06d} not found")
        return p

    def has_depth(self, scene_id: int, im_id: int) -> bool:
        return self._find(scene_id, ("depth",), f"{int(im_id):06d}") is not None

    def mask_path(self, scene_id: int, im_id: int, gt_id: int, visib: bool = False) -> Path:
        """mask/IMID_GTID.png (full silhouette) or mask_visib/IMID_GTID.png (visible part)."""
        folder = "mask_visib" if visib else "mask"
        return self.scene_dir(scene_id) / folder / f"{int(im_id):06d}_{int(gt_id):06d}.png"

    def load_image(self, scene_id: int, im_id: int, modality: str | None = None) -> np.ndarray:
        return read_rgb(self.image_path(scene_id, im_id, modality))

    def load_depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """Depth in mm (float32), using the image's depth_scale from scene_camera.json."""
        return read_depth(self.depth_path(scene_id, im_id), self.image_camera(scene_id, im_id).depth_scale)

    def load_mask(self, scene_id: int, im_id: int, gt_id: int, visib: bool = False) -> np.ndarray:
        return read_mask(self.mask_path(scene_id, im_id, gt_id, visib))
