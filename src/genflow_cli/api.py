"""The Python API: what `genflow estimate` and `genflow refine` do, one image at a time.

    import genflow_cli as genflow
    est = genflow.Estimator(meshes="examples/lmo/models", device="auto")   # keyword options = CLI options
    cam = genflow.read_camera("examples/lmo/camera.json")                  # .K, .width, .height
    dets = genflow.load_detections("examples/lmo/detections.json")
    rgb = genflow.read_image("examples/lmo/rgb/000003.png")                # (H, W, 3) uint8 RGB
    poses = est.estimate(rgb, cam.K, dets, depth=None)   # [Pose]: obj_id, R (3x3), t (mm), score, matrix, to_json()
    refined = est.refine(rgb, cam.K, poses, depth=None)

The CLI builds its stages here (`build_pose_estimator`, `make_refiner`), so that the two give the same
poses for the same options; the defaults are the stages' own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .coarse.estimator import HYPOTHESES, CoarseConfig, CoarseEstimator
from .coarse.scorer import make_scorer
from .coarse.search import SearchConfig
from .device import resolve_device
from .errors import InputError
from .estimate import PoseEstimator
from .io.bop import read_camera
from .io.detections import Detection, load_detections, usable_detections
from .io.images import read_rgb as read_image
from .io.meshes import MeshLibrary
from .io.poses_json import pose_fields
from .refine.refiner import ITERATIONS, make_refiner, with_starts
from .refine.starts import STARTS

__all__ = ["Estimator", "Pose", "build_pose_estimator", "load_detections", "read_camera", "read_image"]

SCORER = "classical"
BACKEND = "genflow"
COARSE_SEARCH = SearchConfig.rounds


@dataclass(frozen=True)
class Pose:
    """One object's pose in the camera frame (model to camera, OpenCV axes), in millimetres."""

    obj_id: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) mm
    score: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) model-to-camera."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.R, self.t
        return out

    def to_json(self) -> dict:
        """The pose as `--format json` writes it: obj_id, score, matrix (4x4, mm), quaternion_wxyz, t (mm)."""
        return {"obj_id": self.obj_id, "score": self.score, **pose_fields(self.R, self.t)}

    @classmethod
    def from_matrix(cls, obj_id: int, matrix: np.ndarray, score: float = 1.0) -> "Pose":
        matrix = np.asarray(matrix, np.float64)
        return cls(int(obj_id), matrix[:3, :3].copy(), matrix[:3, 3].copy(), float(score))


def build_pose_estimator(backend: str = BACKEND, iterations: int = ITERATIONS, checkpoint=None, hypotheses: int = HYPOTHESES,
                         scorer: str = SCORER, coarse_checkpoint=None, refine_in_mask: bool = True,
                         coarse_search: int = COARSE_SEARCH, device: str = "auto") -> PoseEstimator:
    """The estimate pipeline for these options (as `genflow estimate` takes them)."""
    if hypotheses < 1:
        raise InputError(None, "--hypotheses must be at least 1")
    if coarse_search < 0:
        raise InputError(None, "--coarse-search must be 0 or more")
    if backend == "oracle":
        raise InputError(None, "the oracle backend is for `genflow refine --dataset` only")
    where = resolve_device(device)
    coarse = CoarseEstimator(make_scorer(scorer, coarse_checkpoint, where), CoarseConfig(search=SearchConfig(rounds=coarse_search)))
    return PoseEstimator(coarse, make_refiner(backend, iterations, checkpoint, device=where), hypotheses, refine_in_mask)


def _check_image(rgb: np.ndarray, K: np.ndarray, depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    rgb, K = np.asarray(rgb), np.asarray(K, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(None, f"rgb must be an (H, W, 3) uint8 array, is {rgb.dtype} {rgb.shape}")
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(None, "K must be a finite 3x3 intrinsics matrix with fx, fy > 0")
    if depth is not None and np.shape(depth) != rgb.shape[:2]:
        raise InputError(None, f"depth is {np.shape(depth)}, the image {rgb.shape[:2]}: they must be the same size")
    return rgb, K


class Estimator:
    """Pose estimation and refinement for one set of meshes. Keyword options are the CLI's, with its
    defaults: `backend`, `checkpoint`, `hypotheses`, `iterations`, `scorer`, `coarse_checkpoint`,
    `coarse_search`, `refine_in_mask` (estimate) and `starts` (refine)."""

    def __init__(self, meshes: str | Path | MeshLibrary, device: str = "auto", *, mesh_units: str = "mm",
                 backend: str = BACKEND, checkpoint=None, hypotheses: int = HYPOTHESES, iterations: int = ITERATIONS,
                 scorer: str = SCORER, coarse_checkpoint=None, coarse_search: int = COARSE_SEARCH,
                 refine_in_mask: bool = True, starts: int = STARTS):
        self.meshes = meshes if isinstance(meshes, MeshLibrary) else MeshLibrary(meshes, mesh_units)
        self.pipeline = build_pose_estimator(backend, iterations, checkpoint, hypotheses, scorer, coarse_checkpoint,
                                             refine_in_mask, coarse_search, device)
        self.refiner = with_starts(self.pipeline.refiner, starts)  # the pipeline's network, not a second copy

    def estimate(self, rgb: np.ndarray, K: np.ndarray, detections: list[Detection], depth: np.ndarray | None = None) -> list[Pose]:
        """A pose per detection (coarse hypotheses, refinement, the best kept); depth in mm, 0 = none."""
        rgb, K = _check_image(rgb, K, depth)
        usable = usable_detections(detections, rgb.shape[1], rgb.shape[0])  # clipped; unfit ones reported, skipped
        found = self.pipeline.estimate(rgb, K, usable, self.meshes, depth)
        return [Pose.from_matrix(p.detection.obj_id, p.pose, p.score) for p in found]

    def refine(self, rgb: np.ndarray, K: np.ndarray, poses: list[Pose], depth: np.ndarray | None = None,
               masks: list[np.ndarray | None] | None = None) -> list[Pose]:
        """The poses refined (each within its (H, W) mask where given); the score is the refiner's
        alignment score clipped to [0, 1], as `genflow refine` writes it."""
        rgb, K = _check_image(rgb, K, depth)
        if not poses:
            return []
        models = [self.meshes.get(p.obj_id) for p in poses]
        result = self.refiner.refine(rgb, K, models, np.stack([p.matrix for p in poses]), depth, masks=masks)
        return [Pose.from_matrix(p.obj_id, m, float(np.clip(s, 0, 1))) for p, m, s in zip(poses, result.poses, result.scores)]
