"""Training samples for the coarse model (paper 3.1 and 3.4, after MegaPose), made on the fly.

A sample is a synthetic detection and a few pose hypotheses for it, each labelled with whether the
refiner would bring it close to the truth. The detection is what a detector gives at test time: the
box of the target's visible pixels (its edges jittered a little, as a detector's are), in a scene of
`SampleGenerator` (the same objects, occluders, floors, backgrounds and sensor effects as the
refiner's samples). The observed crop is cut around that box and the hypotheses are rendered in the
same crop, at the same size and light, as `CoarseEstimator` does at test time.

Hypotheses:
  positive   the ground truth perturbed with the refiner's training noise (the paper: "the same
             method used to generate the perturbed initial pose"); half of them with the translation
             the box gives for their rotation instead, which is what the coarse stage hands on;
  negative   as MegaPose makes them, never within NEGATIVE_MIN_ROT_DEG of the truth's rotation
             unless the translation is far off:
               far        the truth perturbed with several times the refiner's noise;
               viewpoint  a uniformly random rotation at the box's translation (another view of the
                          object where the detection is: most of the 2M hypotheses look like this);
               shifted    a positive's rotation at a wrong translation: moved in the image plane by
                          a good part of the diameter, or along the ray (wrong size), which is what
                          re-scoring refined hypotheses must tell apart.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial.transform import Rotation

from ..coarse.network import CoarseNetConfig
from ..coarse.translation import translations_from_box
from ..geometry.camera import crop_around_box, crop_around_pose
from ..geometry.poses import extreme_points
from ..geometry.se3 import perturb_pose, rotation_error_deg
from ..io.meshes import PerModel
from ..render import get_renderer
from .samples import MAX_TRIES, SampleGenerator

HYPOTHESES = 4  # per sample
POSITIVE_SHARE = 0.5
BOX_TRANSLATION_SHARE = 0.5  # of positives and far negatives
NEGATIVE_MIX = {"far": 0.4, "viewpoint": 0.4, "shifted": 0.2}
NEGATIVE_MIN_ROT_DEG = 45.0  # ~ the 97th percentile of the positives' rotation error (15 deg per Euler angle)
FAR_ROT_STD_DEG, FAR_TRANS_STD_MM = 45.0, (30.0, 30.0, 150.0)
SHIFT_DIAMETERS = (0.3, 0.6)  # in-plane shift of a shifted negative, in object diameters
SHIFT_DEPTH = (0.2, 0.4)  # or its relative change of depth along the ray
BOX_JITTER = 0.05  # std of each box edge's offset, as a share of the box's size
MIN_VISIBLE_PX = 16
MIN_Z_MM = 100.0
VISIBILITY_SIZE = 64  # the crop the visible fraction is measured in
WINDOW_PADDING = 3.0  # around the full projection: holds the detection's crop (box jitter included)


@dataclass
class SyntheticDetection:
    """A target in a synthetic image as a detector would report it, with its ground truth."""

    rgb: np.ndarray  # (H, W, 3) uint8, the whole image
    K: np.ndarray  # (3, 3)
    bbox: np.ndarray  # (4,) x, y, w, h: the visible pixels' box, jittered
    pose_gt: np.ndarray  # (4, 4)
    obj_index: int  # into SampleGenerator.objects


@dataclass
class CoarseSample:
    rgb: np.ndarray  # (S, S, 3) uint8, the observed crop around the box
    K: np.ndarray  # (3, 3) the crop's intrinsics
    pose_gt: np.ndarray  # (4, 4)
    poses: np.ndarray  # (H, 4, 4) hypotheses
    renders: np.ndarray  # (H, S, S, 3) uint8, the target at each hypothesis, in the crop
    labels: np.ndarray  # (H,) float32, 1 = the refiner would bring it close
    obj_index: int


def stack_coarse(samples: list[CoarseSample]) -> dict[str, np.ndarray]:
    return {f.name: np.stack([np.asarray(getattr(s, f.name)) for s in samples]) for f in fields(CoarseSample)}


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(n, random_state=rng).as_matrix()


class CoarseSampler:
    """Detections and labelled hypotheses from a `SampleGenerator`'s scenes."""

    def __init__(self, generator: SampleGenerator, crop_size: int = CoarseNetConfig.input_size, hypotheses: int = HYPOTHESES,
                 box_jitter: float = BOX_JITTER):
        self.generator, self.crop_size, self.per_sample, self.box_jitter = generator, crop_size, hypotheses, box_jitter
        self._extremes = PerModel(lambda model: extreme_points(model.vertices))

    def detection(self, rng: np.random.Generator) -> SyntheticDetection:
        """A detection of a target at least min_visib_fract visible (scenes drawn until one is)."""
        for _ in range(MAX_TRIES):
            found = self._try(rng)
            if found is not None:
                return found
        raise RuntimeError(f"no target at least {self.generator.min_visib_fract:.0%} visible in {MAX_TRIES} scenes")

    def _try(self, rng: np.random.Generator) -> SyntheticDetection | None:
        g = self.generator
        staged = g.stage(rng)
        model, K = staged.model, staged.view.K
        wide = crop_around_pose(model.points, staged.pose_gt, K, VISIBILITY_SIZE, WINDOW_PADDING)
        shot = g.photograph(rng, staged, wide)
        visible = shot.instance == staged.target
        full = get_renderer().render(model, staged.pose_gt, wide.K(K), VISIBILITY_SIZE, VISIBILITY_SIZE).mask[0]
        seen = wide.apply(visible, nearest=True)
        if visible.sum() < MIN_VISIBLE_PX or seen.sum() < g.min_visib_fract * max(full.sum(), 1):
            return None
        ys, xs = np.nonzero(visible)
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0
        w, h = x1 - x0, y1 - y0
        x0, x1 = np.array([x0, x1]) + rng.normal(0.0, self.box_jitter * w, 2)
        y0, y1 = np.array([y0, y1]) + rng.normal(0.0, self.box_jitter * h, 2)
        bbox = np.array([x0, y0, max(x1 - x0, 2.0), max(y1 - y0, 2.0)])
        return SyntheticDetection(shot.rgb, K, bbox, staged.pose_gt, staged.index)

    def box_translations(self, detection: SyntheticDetection, rotations: np.ndarray) -> np.ndarray:
        """(N, 3) what the coarse stage gives each rotation: the translation that fits the box."""
        model = self.generator.objects[detection.obj_index]
        return translations_from_box(self._extremes(model), rotations, detection.bbox, detection.K, model.diameter)

    def hypotheses(self, detection: SyntheticDetection, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 4, 4) hypotheses and their (n,) labels: round(n POSITIVE_SHARE) positives first."""
        g, gt = self.generator, detection.pose_gt
        n_pos = int(round(n * POSITIVE_SHARE))
        positives = perturb_pose(np.broadcast_to(gt, (n_pos, 4, 4)), rng, g.rot_std_deg, g.trans_std_mm)
        boxed = rng.random(n_pos) < BOX_TRANSLATION_SHARE
        if boxed.any():
            positives[boxed, :3, 3] = self.box_translations(detection, positives[boxed, :3, :3])
        kinds = rng.choice(list(NEGATIVE_MIX), n - n_pos, p=list(NEGATIVE_MIX.values()))
        negatives = np.stack([self._negative(detection, kind, rng) for kind in kinds]) if len(kinds) else np.empty((0, 4, 4))
        poses = np.concatenate([positives, negatives])
        poses[:, 2, 3] = np.maximum(poses[:, 2, 3], MIN_Z_MM)
        return poses, np.r_[np.ones(n_pos), np.zeros(n - n_pos)].astype(np.float32)

    def _negative(self, detection: SyntheticDetection, kind: str, rng: np.random.Generator) -> np.ndarray:
        gt = detection.pose_gt
        if kind == "shifted":
            pose = perturb_pose(gt, rng, self.generator.rot_std_deg, (0.0, 0.0, 0.0))
            if rng.random() < 0.5:
                angle = rng.uniform(0, 2 * np.pi)
                size = rng.uniform(*SHIFT_DIAMETERS) * self.generator.objects[detection.obj_index].diameter
                pose[:2, 3] += size * np.array([np.cos(angle), np.sin(angle)])
            else:
                pose[:3, 3] *= 1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(*SHIFT_DEPTH)
            return pose
        for _ in range(MAX_TRIES):
            if kind == "far":
                pose = perturb_pose(gt, rng, FAR_ROT_STD_DEG, FAR_TRANS_STD_MM)
                if rng.random() < BOX_TRANSLATION_SHARE:
                    pose[:3, 3] = self.box_translations(detection, pose[None, :3, :3])[0]
            else:
                pose = np.eye(4)
                pose[:3, :3] = _random_rotations(1, rng)[0]
                pose[:3, 3] = self.box_translations(detection, pose[None, :3, :3])[0]
            if rotation_error_deg(pose[:3, :3], gt[:3, :3]) >= NEGATIVE_MIN_ROT_DEG:
                return pose
        return pose  # near-impossible: MAX_TRIES draws all close to the truth

    def sample(self, rng: np.random.Generator, detection: SyntheticDetection | None = None) -> CoarseSample:
        detection = detection or self.detection(rng)
        S = self.crop_size
        crop = crop_around_box(detection.bbox, S)
        K = crop.K(detection.K)
        poses, labels = self.hypotheses(detection, rng, self.per_sample)
        model = self.generator.objects[detection.obj_index]
        renders = get_renderer().render(model, poses, K, S, S).rgb  # the light CoarseEstimator renders with
        return CoarseSample(crop.apply(detection.rgb), K, detection.pose_gt, poses, renders, labels, detection.obj_index)

    def batch(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return stack_coarse([self.sample(rng) for _ in range(n)])
