"""The pipeline's stages and what passes between them (paper 3.1-3.3):

    Detection ─► coarse (a Scorer ranks rendered hypotheses) ─► Hypotheses
              ─► refine (a PoseRefiner drives a FlowBackend) ─► RefineResult
              ─► selection (selection.py: the best refined hypothesis per detection) ─► DetectionPose / Pose

This module holds those types and the protocols a stage implements, nothing that computes; coarse/
and refine/ import it (and the shared layers: geometry/, features/, render/, io/), not each other.
`config.py` holds every stage's settings, `build.py` makes the stages from them.
Poses are 4x4 model-to-camera matrices (OpenCV axes), lengths in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from .errors import InputError
from .geometry.poses import pose_matrix
from .io.detections import Detection  # read from BOP/CNOS files there, its mask decoded on demand
from .io.meshes import ObjectModel
from .io.poses_json import pose_fields

__all__ = ["CoarseView", "CropBatch", "Detection", "DetectionPose", "FlowBackend", "FlowEstimate", "Hypotheses",
           "Pose", "PoseRefiner", "RefineResult", "Renders", "Scorer"]


# --- coarse: detection -> hypotheses ------------------------------------------------------------


@dataclass
class CoarseView:
    """What a detection shows, cut to the hypotheses' crop: RGB, and the mask when the detector gave one."""

    rgb: np.ndarray  # (S, S, 3) uint8
    mask: np.ndarray | None = None  # (S, S) bool
    box: tuple[float, float, float, float] | None = None  # the detection's box (x, y, w, h) in crop pixels


@dataclass
class Renders:
    """The hypotheses rendered in the same crop."""

    rgb: np.ndarray  # (H, S, S, 3) uint8
    mask: np.ndarray  # (H, S, S) bool


class Scorer(Protocol):
    """Rates hypotheses: one number each, higher = closer to the truth, all of a detection in one call."""

    def score(self, view: CoarseView, renders: Renders) -> np.ndarray: ...


@dataclass
class Hypotheses:
    """Scored pose hypotheses of one detection, best first."""

    poses: np.ndarray  # (H, 4, 4)
    scores: np.ndarray  # (H,)


# --- refine: poses -> refined poses ----------------------------------------------------------------


@dataclass
class CropBatch:
    """One outer iteration's input for B objects, all at crop resolution S x S."""

    observed: np.ndarray  # (B, S, S, 3) uint8, the image cut at each crop
    rendered_rgb: np.ndarray  # (B, S, S, 3) uint8, render at the current pose
    rendered_depth: np.ndarray  # (B, S, S) float32 mm, 0 off the object
    K: np.ndarray  # (B, 3, 3) crop intrinsics
    poses: np.ndarray  # (B, 4, 4) current poses
    observed_depth: np.ndarray | None = None  # (B, S, S) float32 mm, when the input is RGB-D
    gt_poses: np.ndarray | None = None  # (B, 4, 4) ground truth; only the oracle may read it
    masked: np.ndarray | None = None  # (B,) bool: the observed crop is blanked outside a detection's mask
    updates: int | None = None  # a network backend's inner updates this iteration (None: its own N)

    @property
    def rendered_mask(self) -> np.ndarray:
        return self.rendered_depth > 0


@dataclass
class FlowEstimate:
    """A backend's answer per rendered pixel; the loop's weighted PnP uses W = certainty x sensitivity,
    as the paper factorises it."""

    flow: torch.Tensor  # (B, S, S, 2) from rendered pixel to observed pixel, crop pixels
    certainty: torch.Tensor  # (B, S, S) in [0, 1]: is the match right (occlusion, mismatch)
    sensitivity: torch.Tensor  # (B, S, S) >= 0: how much the pixel constrains the pose

    @property
    def weights(self) -> torch.Tensor:
        return self.certainty * self.sensitivity


class FlowBackend(Protocol):
    """Whatever estimates flow between the observed crop and the render: classical, oracle, GenFlow."""

    name: str
    guarded: bool  # its flow is often wrong: an update must raise the alignment score (selection.py)

    def estimate(self, batch: CropBatch) -> FlowEstimate: ...


STATUS_OK, STATUS_DIVERGED = "ok", "diverged"


@dataclass
class RefineResult:
    poses: np.ndarray  # (B, 4, 4)
    scores: np.ndarray | None  # (B,) alignment score at the final pose, in [0, 1] (None: not asked for)
    status: list[str]  # per object: STATUS_OK, or STATUS_DIVERGED (an update was dropped; the last good pose was kept)
    accepted: np.ndarray  # (B,) how many outer iterations changed the pose
    certainty: np.ndarray  # (B,) the backend's mean certainty over the render in its last iteration
    final_certainty: np.ndarray | None = None  # (B,) the same at the final pose, when asked for

    def take(self, idx: np.ndarray) -> RefineResult:
        """The results of the items `idx`, in that order."""
        final = None if self.final_certainty is None else self.final_certainty[idx]
        scores = None if self.scores is None else self.scores[idx]
        return RefineResult(self.poses[idx], scores, [self.status[i] for i in idx], self.accepted[idx],
                            self.certainty[idx], final)


class PoseRefiner(Protocol):
    """Refines the poses (B, 4, 4) of `models` in one image: `refine.refiner.Refiner`, or
    `refine.starts.MultiStartRefiner` around one."""

    backend: FlowBackend
    iterations: int

    def refine(self, image: np.ndarray, K: np.ndarray, models: list[ObjectModel], poses: np.ndarray,
               depth: np.ndarray | None = None, gt_poses: np.ndarray | None = None, iterations: int | None = None,
               masks: list[np.ndarray | None] | None = None, final_scores: bool = True, updates: int | None = None) -> RefineResult: ...


# --- the pipeline's outputs ------------------------------------------------------------------------------


@dataclass
class DetectionPose:
    """The estimate pipeline's result for one detection."""

    detection: Detection
    pose: np.ndarray  # (4, 4)
    score: float  # the detection's score times the kept pose's fit
    coarse_pose: np.ndarray  # (4, 4) the kept hypothesis before refinement


@dataclass(frozen=True)
class Pose:
    """One object's pose as the Python API gives it (model to camera, OpenCV axes), in millimetres."""

    obj_id: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) mm
    score: float = 1.0

    def __post_init__(self) -> None:
        """Checked (and R, t made float arrays) where a user makes a pose: an obj_id "1" would be
        looked up as a mesh that is not there, and an R or t of another shape fail deep in the
        refiner as a numpy reshape error."""
        if isinstance(self.obj_id, bool) or not isinstance(self.obj_id, (int, np.integer)):
            raise TypeError(f"Pose's obj_id must be an integer, not {self.obj_id!r}")
        R, t = self._numbers(self.R, "R", "a 3x3 rotation matrix"), self._numbers(self.t, "t", "3 numbers (mm)")
        if R.shape != (3, 3):
            raise InputError(None, f"Pose's R must be a 3x3 rotation matrix, is of shape {R.shape}")
        if t.size != 3:  # a column too, as OpenCV gives it
            raise InputError(None, f"Pose's t must be 3 numbers (mm), is of shape {t.shape}")
        for name, value in (("obj_id", int(self.obj_id)), ("R", R), ("t", t.reshape(3))):
            object.__setattr__(self, name, value)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) model-to-camera."""
        return pose_matrix(self.R, self.t)

    def to_json(self) -> dict:
        """The pose as `--format json` writes it: obj_id, score, matrix (4x4, mm), quaternion_wxyz, t (mm)."""
        return {"obj_id": self.obj_id, "score": self.score, **pose_fields(self.R, self.t)}

    @classmethod
    def from_matrix(cls, obj_id: int, matrix: np.ndarray, score: float = 1.0) -> "Pose":
        matrix = cls._numbers(matrix, "matrix", "a 4x4 model-to-camera matrix")
        if matrix.shape not in ((4, 4), (3, 4)):
            raise InputError(None, f"Pose's matrix must be a 4x4 model-to-camera matrix, is of shape {matrix.shape}")
        return cls(obj_id, matrix[:3, :3].copy(), matrix[:3, 3].copy(), float(score))

    @staticmethod
    def _numbers(value, name: str, what: str) -> np.ndarray:
        """A Pose field as a float array, or a TypeError that names the field and what it takes."""
        try:
            return np.asarray(value, np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"Pose's {name} must be {what}, not {value!r}") from None
