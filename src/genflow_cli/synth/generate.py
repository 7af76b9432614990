"""`genflow synth`: a whole synthetic BOP dataset, deterministic for a seed.

Random streams are keyed by what they make (object k, scene s, image i of scene s), not drawn in
sequence, so one scene's images do not depend on how many scenes come before it and two runs with
the same seed and options write the same bytes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.bop import CameraInfo, GtInstance, Target, targets_from_gt
from ..io.bop_write import write_camera, write_models_info, write_targets
from ..io.meshes import DEFAULT_UNITS, MeshLibrary, ObjectModel
from ..render import get_renderer
from .capture import DEPTH_SCALE, capture
from .gt_info import instance_truth, ray_lengths
from .objects import procedural_object
from .scenes import FX_RANGE, make_scene, random_view, sequence_views
from .sensor import SensorEffects
from .textures import background_image
from .writer import SceneWriter, model_info, write_model_ply

log = logging.getLogger("genflow")

STREAM_OBJECT, STREAM_DISTRACTOR, STREAM_SCENE, STREAM_IMAGE, STREAM_SEQUENCE = 1, 2, 3, 4, 5
DISTRACTOR_POOL = 12  # procedural distractors made once per dataset; each scene draws from them
MAX_SIDE = 8192  # px a side: at 8192 a float RGB buffer takes 0.8 GB, at 100000 one 8-bit RGB image 30 GB


@dataclass
class SynthConfig:
    """What to make. objects_per_scene objects (at most all of them, one instance each) and
    `distractors` unannotated procedural objects per scene."""

    scenes: int = 5
    images_per_scene: int = 10
    objects_per_scene: int = 6
    distractors: int = 3
    width: int = 640
    height: int = 480
    split: str = "test"
    seed: int = 0
    sensor: SensorEffects | None = None
    depth_scale: float = DEPTH_SCALE
    fx_range: tuple[float, float] = FX_RANGE
    sequence: bool = False  # each scene's images are frames of one smooth camera path (scenes.sequence_views)

    def check(self) -> None:
        for name in ("scenes", "images_per_scene", "objects_per_scene", "width", "height"):
            if getattr(self, name) < 1:
                raise InputError(None, f"--{name.replace('_', '-')} must be at least 1")
        for name in ("width", "height"):
            if getattr(self, name) > MAX_SIDE:
                raise InputError(None, f"--{name} must be at most {MAX_SIDE} px, got {getattr(self, name)}")
        if self.distractors < 0:
            raise InputError(None, "--distractors must be 0 or more")
        if not self.split or "/" in self.split:
            raise InputError(None, f"--split {self.split!r} is not a folder name")


def rng_for(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *key])


def load_objects(meshes: Path | None, procedural: int, seed: int, units: str = DEFAULT_UNITS) -> list[ObjectModel]:
    """The dataset's objects: every mesh of the folder (one that fails to load is reported and
    skipped), then `procedural` new ones numbered after the highest mesh id."""
    objects: list[ObjectModel] = []
    if meshes is not None:
        library = MeshLibrary(meshes, units)
        for obj_id in library.obj_ids:
            try:
                objects.append(library.get(obj_id))
            except InputError as exc:
                log.warning("skipping object %d: %s", obj_id, exc)
        if not objects:
            raise InputError(meshes, "none of the meshes could be loaded")
    first = max((m.obj_id for m in objects), default=0) + 1
    for k in range(procedural):
        objects.append(procedural_object(rng_for(seed, STREAM_OBJECT, k), first + k))
    if not objects:
        raise InputError(None, "no objects: give --meshes DIR and/or --procedural N")
    return objects


def check_output_dir(out_dir: Path) -> None:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "is a file, not a folder: give synth a new or empty folder")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise InputError(out_dir, "output folder exists and is not empty")


def prepare(out_dir: Path, config: SynthConfig, meshes: Path | None = None, procedural: int = 0,
            units: str | None = None) -> list[ObjectModel]:
    """`genflow synth` before any file is written: check the options, load or make the objects.
    `units` is the --meshes files' (None: DEFAULT_UNITS); procedural objects are made in mm, so
    units without meshes would be an option that does nothing, and are refused."""
    config.check()
    if procedural < 0:
        raise InputError(None, "--procedural must be 0 or more")
    if units is not None and meshes is None:
        raise InputError(None, "--mesh-units needs --meshes (it is the unit of their files; procedural objects are made in mm)")
    check_output_dir(out_dir)
    return load_objects(meshes, procedural, config.seed, DEFAULT_UNITS if units is None else units)


def generate_dataset(out_dir: Path, objects: list[ObjectModel], config: SynthConfig,
                     on_image: Callable[[], None] | None = None) -> list[Target]:
    """Write the dataset into out_dir (which must be empty or absent); returns its BOP'19 targets."""
    config.check()
    check_output_dir(out_dir)
    out_dir = Path(out_dir)
    models_dir = out_dir / "models"
    for model in objects:
        write_model_ply(models_dir, model)
    write_models_info(models_dir / "models_info.json", {m.obj_id: model_info(m) for m in objects})
    nominal = np.array([[np.mean(config.fx_range) * config.width / 640, 0, (config.width - 1) / 2],
                        [0, np.mean(config.fx_range) * config.width / 640, (config.height - 1) / 2], [0, 0, 1]])
    write_camera(out_dir / "camera.json", CameraInfo(nominal, config.depth_scale, config.width, config.height))

    pool = [procedural_object(rng_for(config.seed, STREAM_DISTRACTOR, k), 0)
            for k in range(min(DISTRACTOR_POOL, config.distractors * config.scenes))]
    renderer = get_renderer()
    targets: list[Target] = []
    for scene_id in range(config.scenes):
        writer = SceneWriter(out_dir / config.split / f"{scene_id:06d}")
        _write_scene(renderer, writer, scene_id, objects, pool, config, on_image)
        writer.close()
        targets += targets_from_gt(scene_id, writer.scene_gt, writer.scene_gt_info)
    write_targets(out_dir / "test_targets_bop19.json", targets)
    return targets


def _pick(rng: np.random.Generator, items: list, n: int) -> list:
    return [items[i] for i in np.sort(rng.choice(len(items), min(n, len(items)), replace=False))]


def _write_scene(renderer, writer: SceneWriter, scene_id: int, objects, pool, config: SynthConfig, on_image) -> None:
    rng = rng_for(config.seed, STREAM_SCENE, scene_id)
    scene = make_scene(rng, _pick(rng, objects, config.objects_per_scene), _pick(rng, pool, config.distractors))
    background = background_image(rng, config.width, config.height)
    annotated = [i for i, p in enumerate(scene.placements) if p.annotated]
    path = sequence_views(rng_for(config.seed, STREAM_SEQUENCE, scene_id), scene, config.width, config.height,
                          config.images_per_scene, config.fx_range) if config.sequence else None
    for im_id in range(config.images_per_scene):
        image_rng = rng_for(config.seed, STREAM_IMAGE, scene_id, im_id)
        view = path[im_id] if path else random_view(image_rng, scene, config.width, config.height, fx_range=config.fx_range)
        shot = capture(renderer, scene, view, background, image_rng, config.sensor, config.depth_scale)
        rays = ray_lengths(view.K, config.width, config.height)
        instances, masks, visibs, infos = [], [], [], []
        for index in annotated:
            model, pose = scene.placements[index].model, shot.poses[index]
            truth = instance_truth(renderer, model, pose, view.K, shot.depth_mm, rays)
            instances.append(GtInstance(model.obj_id, pose[:3, :3], pose[:3, 3]))
            masks.append(truth.mask)
            visibs.append(truth.mask_visib)
            infos.append(truth.info)
        camera = CameraInfo(view.K, config.depth_scale, R_w2c=view.world_to_camera[:3, :3], t_w2c=view.world_to_camera[:3, 3])
        writer.add_image(im_id, shot.rgb, shot.depth, camera, instances, masks, visibs, infos)
        if on_image is not None:
            on_image()
