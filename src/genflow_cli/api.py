"""The Python API: what `genflow estimate` and `genflow refine` do, one image at a time.

    import genflow_cli as genflow
    est = genflow.Estimator(meshes="examples/lmo/models", device="auto")   # keyword options = CLI options
    cam = genflow.read_camera("examples/lmo/camera.json")                  # .K, .width, .height
    dets = genflow.load_detections("examples/lmo/detections.json")
    rgb = genflow.read_image("examples/lmo/rgb/000003.png")                # (H, W, 3) uint8 RGB
    poses = est.estimate(rgb, cam.K, dets, depth=None)   # [Pose]: obj_id, R (3x3), t (mm), score, matrix, to_json()
    refined = est.refine(rgb, cam.K, poses, depth=None)

Keyword options are the CLI's, with its defaults (config.PipelineConfig.from_options); the stages are
built as the CLI builds them (build.py), so the two give the same poses for the same options.
"""

from __future__ import annotations

import inspect
import logging
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import trimesh

from .build import build_pose_estimator, with_starts
from .config import DEFAULT_DEVICE, PipelineConfig
from .errors import InputError
from .io.bop import check_in_pixels, check_intrinsics, read_camera
from .io.detections import Detection, check_box, check_score, load_detections, usable_detections
from .io.images import depth_in_mm, read_rgb as read_image
from .io.meshes import DEFAULT_UNITS, MESH_OBJECTS, MeshLibrary
from .io.validate import pose_problem, poses_in_metres
from .stages import Pose

__all__ = ["Estimator", "Pose", "PipelineConfig", "load_detections", "read_camera", "read_image"]

log = logging.getLogger("genflow")
OPTIONS = tuple(inspect.signature(PipelineConfig.from_options).parameters)  # the CLI's, as keywords


def _check_image(rgb: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image and K as the CLI checks a camera file and its image (K finite, of the pinhole's
    form and in pixels of this image), so that a normalized, transposed or mm K fails here and
    not as a silently wrong pose."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(None, f"rgb must be an (H, W, 3) uint8 array, is {rgb.dtype} {rgb.shape}")
    try:
        K = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        raise InputError(None, f"K must be a 3x3 matrix of numbers, got {K!r}") from None
    if K.shape != (3, 3):
        raise InputError(None, f"K must be a 3x3 intrinsics matrix, is {K.shape}")
    check_intrinsics(None, K, 1.0, "K")
    check_in_pixels(None, K, rgb.shape[1], rgb.shape[0], "K")
    return rgb, K


def _check_depth(depth: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """(H, W) float32 mm, 0 = no reading, as `read_depth` gives the CLI a depth image (NaN and
    infinities, how RGB-D SDKs mark a pixel without a reading, become 0); depth in metres or
    negative is refused (`depth_in_mm`)."""
    if depth is None:
        return None
    depth = np.asarray(depth)
    if depth.shape != shape:
        raise InputError(None, f"depth is {depth.shape}, the image {shape}: they must be the same size")
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise InputError(None, f"depth must be numbers (mm), is {depth.dtype}")
    depth = depth_in_mm(depth, None, "multiply by 1000")
    if not depth.any():  # a depth given is meant to be used: say that it cannot be
        log.warning("depth holds no reading (every pixel 0, NaN or infinite): the poses are fitted to the image alone")
    return depth


def _check_masks(masks: list[np.ndarray | None] | None, n_poses: int, shape: tuple[int, int]) -> list[np.ndarray | None] | None:
    """One (H, W) mask (or None) per pose, as bool: a mask of another size would be laid over the
    wrong pixels, and an empty one refines against nothing (the CLI skips such a detection)."""
    if masks is None:
        return None
    if len(masks) != n_poses:
        raise InputError(None, f"masks has {len(masks)} entries for {n_poses} poses: give one (or None) per pose")
    out = []
    for i, mask in enumerate(masks):
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != shape:
                raise InputError(None, f"masks[{i}] is {mask.shape}, the image {shape}: they must be the same size")
            mask = mask.astype(bool)
            if not mask.any():
                raise InputError(None, f"masks[{i}] is empty: give None to refine without a mask")
        out.append(mask)
    return out


def _check_list(items, name: str, kind: type, hint: str) -> None:
    """`items` a list (or tuple) of `kind`: a path, a single item, arrays or dicts where the list is
    expected would fail deep inside as an error about a missing attribute."""
    if not isinstance(items, (list, tuple)):
        raise TypeError(f"{name} must be a list of {kind.__name__} ({hint}), not {type(items).__name__}")
    for i, item in enumerate(items):
        if not isinstance(item, kind):
            raise TypeError(f"{name}[{i}] must be a {kind.__name__} ({hint}), not {type(item).__name__}")


def _check_poses(poses: list[Pose]) -> None:
    """Poses to refine as the CLI checks --init: finite, R a rotation, the object in front of the
    camera; any other refines into a pose that is NaN or means nothing."""
    _check_list(poses, "poses", Pose, "genflow.Pose(obj_id, R, t) or Pose.from_matrix(obj_id, matrix)")
    for i, p in enumerate(poses):
        problem = pose_problem(p.R, p.t)
        if problem is None and p.t[2] <= 0:
            problem = "t's z must be positive (the object in front of the camera)"
        if problem is not None:
            raise InputError(None, f"poses[{i}] (obj_id {p.obj_id}): {problem}")
    metres = poses_in_metres(p.t[2] for p in poses)
    if metres is not None:
        raise InputError(None, f"poses: {metres}")


def _check_detections(detections: list[Detection]) -> None:
    """Detections made in code as the readers check a detections file's: a box of finite numbers
    and positive size, a score of at most 1 (a pose's score is the detection's times its fit)."""
    _check_list(detections, "detections", Detection, "genflow.load_detections(path) reads a detections file")
    for i, d in enumerate(detections):
        path, where = d.source
        where = where or f"detections[{i}]"
        check_box(path, d.bbox, where)
        check_score(path, d.score, where)


def _mesh_library(meshes, units: str) -> MeshLibrary:
    """`Estimator`'s meshes as a MeshLibrary, which prepares meshes in memory as it does files. A
    single mesh is obj_id 1 (an object needs an id to be detected by; BOP's ids start at 1)."""
    if isinstance(meshes, MeshLibrary):
        return meshes
    if isinstance(meshes, MESH_OBJECTS):
        meshes = {1: meshes}
    if not isinstance(meshes, (str, os.PathLike, Mapping)):
        raise TypeError("meshes must be a mesh folder or file, a mapping {obj_id: trimesh.Trimesh or mesh file}, "
                        f"a trimesh.Trimesh (obj_id 1) or a MeshLibrary, not {type(meshes).__name__}")
    return MeshLibrary(meshes, units)


def _check_options(config: PipelineConfig | None, device: str, options: dict) -> None:
    """`Estimator`'s config or keyword options (not both), each of them a kind it takes: a wrong
    one would fail deep inside, in words about another function."""
    if config is not None and not isinstance(config, PipelineConfig):
        raise TypeError(f"config must be a PipelineConfig, not {type(config).__name__}")
    if config is not None and (options or device != DEFAULT_DEVICE):
        raise TypeError("give a config or options (device included), not both")
    unknown = [name for name in options if name not in OPTIONS]
    if unknown:
        raise TypeError(f"Estimator has no option {unknown[0]!r}: its options are {', '.join(OPTIONS)}")


class Estimator:
    """Pose estimation and refinement for one set of meshes, given as a folder (BOP names or
    objects.json), a single mesh file (obj_000005.ply is obj_id 5), a mapping {obj_id:
    trimesh.Trimesh (or Scene) or mesh file}, a single trimesh.Trimesh (obj_id 1) or a MeshLibrary;
    files and meshes in memory alike in `mesh_units`. A mapping's meshes have no symmetries (a
    folder's models_info.json gives them; only evaluation uses them). Keyword options are the CLI's,
    with its defaults: `backend`, `checkpoint`, `hypotheses`, `iterations`, `scorer`, `coarse_checkpoint`,
    `coarse_search`, `templates`, `refine_in_mask` (estimate) and `starts` (refine); or a whole `config`."""

    def __init__(self, meshes: str | Path | Mapping | trimesh.Trimesh | MeshLibrary, device: str = DEFAULT_DEVICE, *,
                 mesh_units: str = DEFAULT_UNITS, config: PipelineConfig | None = None, **options):
        _check_options(config, device, options)
        self.meshes = _mesh_library(meshes, mesh_units)
        self.config = config if config is not None else PipelineConfig.from_options(device=device, **options)
        self.pipeline = build_pose_estimator(self.config)
        self.refiner = with_starts(self.pipeline.refiner, self.config.refine.starts)  # the pipeline's network, not a second copy

    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: list[Detection], depth: np.ndarray | None = None) -> list[Pose]:
        """A pose per detection (coarse hypotheses, refinement, the best kept); depth in mm, 0 = none."""
        rgb, K = _check_image(rgb, K)
        depth = _check_depth(depth, rgb.shape[:2])
        _check_detections(detections)
        usable = usable_detections(detections, rgb.shape[1], rgb.shape[0])  # clipped; unfit ones reported, skipped
        found = self.pipeline.estimate(rgb, K, usable, self.meshes, depth)
        return [Pose.from_matrix(p.detection.obj_id, p.pose, p.score) for p in found]

    def refine(self, rgb: np.ndarray, K: np.ndarray, poses: list[Pose], depth: np.ndarray | None = None,
               masks: list[np.ndarray | None] | None = None) -> list[Pose]:
        """The poses refined (each within its (H, W) mask where given); the score is the refiner's
        alignment score clipped to [0, 1], as `genflow refine` writes it."""
        rgb, K = _check_image(rgb, K)
        depth = _check_depth(depth, rgb.shape[:2])
        _check_poses(poses)
        if not poses:
            return []
        masks = _check_masks(masks, len(poses), rgb.shape[:2])
        models = [self.meshes.get(p.obj_id) for p in poses]
        result = self.refiner.refine(rgb, K, models, np.stack([p.matrix for p in poses]), depth, masks=masks)
        return [Pose.from_matrix(p.obj_id, m, float(np.clip(s, 0, 1))) for p, m, s in zip(poses, result.poses, result.scores)]
