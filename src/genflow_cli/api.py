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

from pathlib import Path

import numpy as np

from .build import build_pose_estimator, with_starts
from .config import DEFAULT_DEVICE, PipelineConfig
from .errors import InputError
from .io.bop import read_camera
from .io.detections import Detection, load_detections, usable_detections
from .io.images import read_rgb as read_image
from .io.meshes import DEFAULT_UNITS, MeshLibrary
from .stages import Pose

__all__ = ["Estimator", "Pose", "PipelineConfig", "load_detections", "read_camera", "read_image"]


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
    `coarse_search`, `templates`, `refine_in_mask` (estimate) and `starts` (refine); or a whole `config`."""

    def __init__(self, meshes: str | Path | MeshLibrary, device: str = DEFAULT_DEVICE, *, mesh_units: str = DEFAULT_UNITS,
                 config: PipelineConfig | None = None, **options):
        if config is not None and (options or device != DEFAULT_DEVICE):
            raise TypeError("give a config or options (device included), not both")
        self.meshes = meshes if isinstance(meshes, MeshLibrary) else MeshLibrary(meshes, mesh_units)
        self.config = config if config is not None else PipelineConfig.from_options(device=device, **options)
        self.pipeline = build_pose_estimator(self.config)
        self.refiner = with_starts(self.pipeline.refiner, self.config.refine.starts)  # the pipeline's network, not a second copy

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
