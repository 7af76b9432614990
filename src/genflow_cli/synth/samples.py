"""Training samples for the refiner, made on the fly: no files, a new scene for every sample.

A sample is what one refiner step sees (paper, Sec. 3.3 and 4.1): the observed crop of a synthetic
scene image (the target among occluders and distractors, on a textured floor before a background,
with sensor effects), and the render of the target at a perturbed initial pose, both in the same
256 x 256 crop around the projection at the *initial* pose, as at test time. With them come the
crop's K, the ground-truth and initial poses, the observed depth, the target's visible mask and
full silhouette at the GT pose.

What the world holds is a `World` (world.py): the procedural one by default, the photo-like one for
training. The objects (a pool of procedural ones, or given models, and in the photo-like world the
collected household meshes), floors and backgrounds are made once and reused, so that a sample costs
two or three renders (photographs as backgrounds are cropped afresh for every sample). Everything, the pool included, is created on
first use in the process that draws samples: an OpenGL context does not survive fork, so a
DataLoader worker builds its own (give each worker its own Generator).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields, replace

import numpy as np

from ..geometry.camera import blank_outside, crop_around_pose, grown
from ..geometry.se3 import perturb_pose
from ..io.meshes import ObjectModel, load_mesh
from ..refine.network import GenFlowConfig
from ..render import Light, get_renderer
from .assets import asset_files
from .capture import Capture, capture
from .cutouts import paste_cutouts
from .detector_masks import detector_like
from .objects import procedural_object
from .scenes import CLUTTER_GAP_MM, CLUTTER_PACKING, FOOTPRINT_GAP_MM, PACKING, Scene, View, floor_model, make_scene, random_view
from .sensor import SensorEffects, with_camera_effects
from .textures import background_image
from .world import World

DEFAULT_SENSOR = SensorEffects()
N_FLOORS = 16
N_PHOTO_FLOORS = 64  # floors from collected textures: more of them, since they differ more
N_BACKGROUNDS = 32
N_ASSET_MESHES = 96  # collected household meshes in the pool, as targets and distractors
ASSET_DIAMETER_MM = (40.0, 300.0)
ASSET_TARGET_SHARE = 0.15  # of the targets; thin furniture is a poor stand-in for the objects users have  # the household meshes are scaled to a random size (log-uniform)
CLUTTER_OCCLUDERS = (4, 12)
CLUTTER_OCCLUSION_PROB = 0.7
GREY_LEVEL = (0.45, 0.85)  # an untextured CAD model's grey
MIN_Z_MM = 100.0  # an initial pose closer than this to the camera is drawn again
MAX_TRIES = 20
OCCLUSION_PROB = 0.5
LOW_ELEVATION_DEG = (5.0, 25.0)
STREAM_OBJECT, STREAM_SAMPLES, STREAM_FLOOR, STREAM_BACKGROUND, STREAM_ASSET_MESH, STREAM_GREY = 1, 5, 6, 7, 8, 9


@dataclass
class RefinerSample:
    rgb: np.ndarray  # (S, S, 3) uint8, observed crop (outside the image: 0)
    depth: np.ndarray  # (S, S) float32 mm, observed depth crop, 0 = no reading
    mask_visib: np.ndarray  # (S, S) bool, the target's visible pixels in the observed crop
    mask: np.ndarray  # (S, S) bool, the target's full silhouette at the GT pose
    K: np.ndarray  # (3, 3) intrinsics of the crop (observed and rendered alike)
    image_K: np.ndarray  # (3, 3) intrinsics of the full image the crop was cut from (for MSPD)
    pose_gt: np.ndarray  # (4, 4) model-to-camera, mm
    pose_init: np.ndarray  # (4, 4) perturbed pose, the refiner's starting point
    render_rgb: np.ndarray  # (S, S, 3) uint8, the target rendered at pose_init (default light)
    render_depth: np.ndarray  # (S, S) float32 mm
    render_mask: np.ndarray  # (S, S) bool
    obj_index: int  # index into SampleGenerator.objects (for model points, symmetries)


@dataclass
class Staged:
    """A scene set up around its target, before it is photographed: what every kind of sample starts from."""

    index: int  # the target's index into SampleGenerator.objects
    model: ObjectModel
    scene: Scene
    target: int  # the target's index into scene.placements (and the capture's instance map)
    view: View
    pose_gt: np.ndarray  # (4, 4) the target's model-to-camera pose, mm


def stack_samples(samples: list[RefinerSample]) -> dict[str, np.ndarray]:
    """A batch: every field stacked along a new first axis (torch.from_numpy each for training)."""
    return {f.name: np.stack([np.asarray(getattr(s, f.name)) for s in samples]) for f in fields(RefinerSample)}


class SampleGenerator:
    """Draws refiner training samples. `objects`: given models, else `n_procedural` procedural ones
    (made from `seed`), and the collected household meshes where `world.meshes`. Noise: the
    paper's, 15 degrees per Euler angle, (10, 10, 50) mm. With `world.clutter` the scenes hold
    CLUTTER_OCCLUDERS distractors packed close instead of `occluders`."""

    def __init__(self, objects: list[ObjectModel] | None = None, n_procedural: int = 32, seed: int = 0,
                 crop_size: int = GenFlowConfig.crop_size, width: int = 640, height: int = 480, occluders: tuple[int, int] = (1, 4),
                 sensor: SensorEffects | None = DEFAULT_SENSOR, rot_std_deg: float = 15.0,
                 trans_std_mm=(10.0, 10.0, 50.0), min_visib_fract: float = 0.3, occlusion_prob: float = OCCLUSION_PROB,
                 world: World | None = None):
        self.world = world = world or World.procedural()
        self._given = objects
        self.n_procedural = n_procedural
        self.seed = seed
        self.crop_size, self.width, self.height = crop_size, width, height
        self.occluders = CLUTTER_OCCLUDERS if world.clutter else occluders
        self.sensor = with_camera_effects(sensor) if world.camera and sensor is not None else sensor
        self.rot_std_deg, self.trans_std_mm = rot_std_deg, trans_std_mm
        self.min_visib_fract = min_visib_fract
        self.occlusion_prob = CLUTTER_OCCLUSION_PROB if world.clutter else occlusion_prob
        self._objects: list[ObjectModel] | None = None
        self._grey: dict[int, ObjectModel] = {}
        self._floors: list[ObjectModel] = []
        self._backgrounds: list[np.ndarray] = []
        self.rng = np.random.default_rng([seed, STREAM_SAMPLES])

    @property
    def objects(self) -> list[ObjectModel]:
        if self._objects is None:
            self._objects = list(self._given) if self._given else [
                procedural_object(np.random.default_rng([self.seed, STREAM_OBJECT, k]), k + 1, photos=self.world.photos)
                for k in range(self.n_procedural)]
            if self.world.meshes:
                self._objects += self._asset_models(len(self._objects))
        return self._objects

    def _asset_models(self, first: int) -> list[ObjectModel]:
        """Up to N_ASSET_MESHES collected meshes (chosen by the seed), each at a random size."""
        files = asset_files("meshes")
        rng = np.random.default_rng([self.seed, STREAM_ASSET_MESH])
        chosen = rng.permutation(len(files))[:N_ASSET_MESHES]
        models = []
        for k, index in enumerate(chosen):
            model = load_mesh(files[index], obj_id=first + k + 1)
            factor = np.exp(rng.uniform(*np.log(ASSET_DIAMETER_MM))) / model.diameter
            models.append(replace(model, vertices=model.vertices * np.float32(factor), points=model.points * np.float32(factor),
                                  diameter=model.diameter * factor))
        return models

    def rendered_model(self, index: int, rng: np.random.Generator) -> ObjectModel:
        """The model the refiner renders for target `index`: the object itself, or in `world.grey_cad`
        of the samples an untextured grey copy (users' CAD models often have no colour)."""
        model = self.objects[index]
        if self.world.grey_cad <= 0 or rng.random() >= self.world.grey_cad:
            return model
        if index not in self._grey:
            level = np.random.default_rng([self.seed, STREAM_GREY, index]).uniform(*GREY_LEVEL)
            self._grey[index] = replace(model, colors=np.full_like(model.colors, level), uv=None, texture=None)
        return self._grey[index]

    def _pooled(self, pool: list, size: int, make, rng: np.random.Generator, stream: int):
        """A random member of a pool that fills up to `size` as it is drawn from (member k made
        from its own stream, so pools are the same in every process)."""
        if len(pool) < size:
            pool.append(make(np.random.default_rng([self.seed, stream, len(pool)])))
            return pool[-1]
        return pool[rng.integers(size)]

    def sample(self, rng: np.random.Generator | None = None) -> RefinerSample:
        """One sample; a scene where the target is less than min_visib_fract visible is redrawn."""
        rng = self.rng if rng is None else rng
        for _ in range(MAX_TRIES):
            sample = self._try(rng)
            if sample is not None:
                return sample
        raise RuntimeError(f"no sample with the target at least {self.min_visib_fract:.0%} visible in {MAX_TRIES} scenes")

    def batch(self, n: int, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        return stack_samples([self.sample(rng) for _ in range(n)])

    def stage(self, rng: np.random.Generator) -> Staged:
        """A new scene around a random target and a camera on it (nothing rendered yet)."""
        objects = self.objects
        n_own = len(self._given) if self._given else self.n_procedural
        if len(objects) > n_own:  # household meshes: mostly distractors, sometimes the target
            index = int(rng.integers(n_own, len(objects))) if rng.random() < ASSET_TARGET_SHARE else int(rng.integers(n_own))
        else:
            index = int(rng.integers(len(objects)))
        model = objects[index]
        others = [objects[i] for i in rng.choice(len(objects), int(rng.integers(*self.occluders, endpoint=True)))]
        photos = self.world.photos
        floor = self._pooled(self._floors, N_PHOTO_FLOORS if photos else N_FLOORS, lambda r: floor_model(r, photos), rng, STREAM_FLOOR)
        clutter = self.world.clutter
        scene = make_scene(rng, [model], others, floor, CLUTTER_PACKING if clutter else PACKING,
                           CLUTTER_GAP_MM if clutter else FOOTPRINT_GAP_MM, materials=self.world.lighting)
        target = next(i for i, p in enumerate(scene.placements) if p.annotated)
        view = self._view(rng, scene, target, model)
        return Staged(index, model, scene, target, view, view.world_to_camera @ scene.placements[target].pose)

    def photograph(self, rng: np.random.Generator, staged: Staged, crop) -> Capture:
        """The staged scene's image over a background, sensor effects spent only where `crop` reads;
        in a world with `cutouts`, cut-out photographs pasted around the target first."""
        if self.world.photos and asset_files("photos"):
            background = background_image(np.random.default_rng(rng.integers(2**63)), self.width, self.height, photos=True)
        else:
            background = self._pooled(self._backgrounds, N_BACKGROUNDS,
                                      lambda r: background_image(r, self.width, self.height), rng, STREAM_BACKGROUND)
        sensor_rng = np.random.default_rng(rng.integers(2**63))  # drawn either way: the scenes stay the same
        retouch = None
        if self.world.cutouts and asset_files("cutouts"):  # drawn only then: the procedural world's samples stay as they were
            cutout_rng = np.random.default_rng(rng.integers(2**63))
            retouch = functools.partial(paste_cutouts, cutout_rng, target=staged.target)
        return capture(get_renderer(), staged.scene, staged.view, background, sensor_rng, self.sensor, window=self._window(crop),
                       retouch=retouch)

    def _try(self, rng: np.random.Generator) -> RefinerSample | None:
        size = self.crop_size
        staged = self.stage(rng)
        model, view, pose_gt = staged.model, staged.view, staged.pose_gt
        pose_init = perturb_pose(pose_gt, rng, self.rot_std_deg, self.trans_std_mm)
        if pose_init[2, 3] < MIN_Z_MM:
            return None
        crop = crop_around_pose(model.points, pose_init, view.K, size)
        K = crop.K(view.K)
        shot = self.photograph(rng, staged, crop)
        renderer = get_renderer()
        mask_visib = crop.apply(shot.instance == staged.target, nearest=True)
        mask = renderer.render(model, pose_gt, K, size, size).mask[0]
        if mask_visib.sum() < self.min_visib_fract * max(mask.sum(), 1):
            return None
        rendered = renderer.render(self.rendered_model(staged.index, rng), pose_init, K, size, size, Light())
        return RefinerSample(
            rgb=self._observed(crop, shot, staged.target, rng),
            depth=crop.apply(shot.depth_mm, nearest=True),
            mask_visib=mask_visib,
            mask=mask,
            K=K,
            image_K=view.K,
            pose_gt=pose_gt,
            pose_init=pose_init,
            render_rgb=rendered.rgb[0],
            render_depth=rendered.depth[0],
            render_mask=rendered.mask[0],
            obj_index=staged.index,
        )

    def _observed(self, crop, shot: Capture, target: int, rng: np.random.Generator) -> np.ndarray:
        """The observed crop; in `world.masked` of the samples blanked outside a mask of the target's
        visible pixels, detector-like with `world.mask_error`, else exact (drawn in a world that has
        the feature only: the procedural world's samples, the validation sets', stay what they were)."""
        observed = crop.apply(shot.rgb)
        if self.world.masked <= 0:
            return observed
        mask_rng = np.random.default_rng(rng.integers(2**63))
        if mask_rng.random() >= self.world.masked:
            return observed
        visible = shot.instance == target
        mask = grown(detector_like(visible, mask_rng) if self.world.mask_error else visible, self.world.mask_band_px)
        return blank_outside(observed, crop.apply(mask, nearest=True))

    def _view(self, rng: np.random.Generator, scene, target: int, model: ObjectModel):
        """A camera aimed near the target; `occlusion_prob` of the time low and from behind the
        nearest neighbour, so that it stands in front (occlusion, which random viewpoints rarely give)."""
        center = scene.placements[target].pose[:3, 3]
        aim = center + rng.normal(0.0, 0.1 * model.diameter, 3)
        steps = [p.pose[:2, 3] - center[:2] for i, p in enumerate(scene.placements) if i != target]
        if steps and rng.random() < self.occlusion_prob:
            step = min(steps, key=lambda v: float(np.hypot(*v)))
            azimuth = float(np.arctan2(step[1], step[0]) + rng.normal(0.0, np.radians(10.0)))
            return random_view(rng, scene, self.width, self.height, aim, azimuth=azimuth, elevation_deg=LOW_ELEVATION_DEG,
                               photo_lighting=self.world.lighting)
        return random_view(rng, scene, self.width, self.height, aim, photo_lighting=self.world.lighting)

    def _window(self, crop) -> tuple[int, int, int, int]:
        """The part of the image the crop reads (sensor effects are spent there only)."""
        half = crop.side / 2 + 2
        x0, y0 = max(0, int(np.floor(crop.cx - half))), max(0, int(np.floor(crop.cy - half)))
        x1, y1 = min(self.width, int(np.ceil(crop.cx + half)) + 1), min(self.height, int(np.ceil(crop.cy + half)) + 1)
        return (x0, y0, max(x0, x1), max(y0, y1))
