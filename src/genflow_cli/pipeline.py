"""Runs over many images: gathers and checks every input before the first pose is computed.

A run that would fail on image 900 because a detection names an object without a mesh, or because
its camera file is malformed, fails here instead, in a second, with one line naming the file; so do
outputs that could not be written or would overwrite an input. An image whose own file is missing or
cut short, or that the camera file lacks, is found here too, but costs that image alone, as what can
only go wrong later does (pixels that do not decode, a pose that comes out non-finite): it is
reported and skipped, the rest is written, and the run exits 1 at the end.
"""

from __future__ import annotations

import itertools
import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import InputError, none_can_run
from .geometry.camera import box_iou, projected_box
from .io.bop import BopDataset, CameraInfo, camera_of, check_image_size, read_camera_file, read_targets
from .io.detections import Detection, load_detections, match_images, usable_detections
from .io.images import check_depth, check_image, depth_image_for, list_images, read_depth, read_rgb
from .io.meshes import MeshLibrary
from .io.outputs import check_not_input, check_output_file, check_output_folder, check_outside, scene_folder, write_atomic
from .io.poses_json import FORMAT, JsonLayout
from .io.results import PoseEstimate, read_result_rows
from .io.streaming import CSV, ResultsWriter, ResumableWriter
from .io.validate import pose_problem
from .terminal import quiet, stderr
from .timing import stage, summary
from .viz import Label, draw_estimates, draw_refinement
from .viz_index import index_path, write_run_index

log = logging.getLogger("genflow")


@dataclass
class ImageJob:
    """One image to process: where it is, its camera, its depth (if any) and its detections; or,
    where its files cannot be run, why (`fault`)."""

    path: Path
    scene_id: int
    im_id: int
    camera: CameraInfo | None  # None in a job with a fault
    depth_path: Path | None = None
    detections: list[Detection] = field(default_factory=list)
    initial: list[PoseEstimate] = field(default_factory=list)  # refine: the poses to start from
    truth: list[np.ndarray | None] = field(default_factory=list)  # refine: GT pose per initial pose, if known
    inst_counts: dict[int, int] | None = None  # bop-csv, BOP'19: estimates to keep per object
    sources: tuple[Path, ...] = ()  # the files its camera, detections and poses came from (outputs must not be these)
    fault: InputError | None = None  # why the image cannot be run (its file missing or unfit): the run reports and skips it

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    @property
    def objects(self) -> int:
        """What the job makes a pose for, the unit of a run's progress: its initial poses (refine),
        else its detections (estimate)."""
        return len(self.initial) or len(self.detections)


def _im_id(path: Path) -> int | None:
    return int(path.stem) if path.stem.isdigit() else None


def image_names_path(out: Path) -> Path:
    """Beside OUT.csv, OUT.images.json: which file each im_id of the CSV is, written where some
    image's name has no number (its im_id is then one that `_image_ids` gives it)."""
    return out.with_name(out.stem + ".images.json")


def _image_ids(paths: list[Path]) -> list[int]:
    """Each image's id: its file's number, else (a name without one) one after the largest number
    of the run, so that no two images share an id: their rows and pictures are told apart by it."""
    numbers = [_im_id(p) for p in paths]
    spare = itertools.count(max((n for n in numbers if n is not None), default=-1) + 1)
    return [next(spare) if n is None else n for n in numbers]


def _unnumbered(jobs: list[ImageJob]) -> bool:
    return any(_im_id(j.path) is None for j in jobs)


def _checked_job(image: Path, scene_id: int, im_id: int, find, detections: list[Detection], **fields) -> ImageJob:
    """The job of an image whose own files are fit: `find()` gives its camera, the camera's file
    (for messages) and its depth image (or None); the image must be whole and of its camera's size,
    its depth image (if any) 16-bit and of the same size (all that can be known before its pixels
    are read); the detections kept are those that a pose can be made from. Where one of its files is
    missing or unfit, or the camera file lacks it, the job carries that fault instead, for the run to
    report and skip: one bad image of thousands must not cost the others. `fields`: the rest of the
    ImageJob."""
    try:
        camera, camera_path, depth = find()
        size = check_image(image)
        check_image_size(image, size, camera, camera_path)
        if depth is not None:
            check_depth(depth, size)
    except InputError as fault:
        return ImageJob(image, scene_id, im_id, None, detections=detections, fault=fault, **fields)
    return ImageJob(image, scene_id, im_id, camera, depth, detections=usable_detections(detections, *size), **fields)


def _folder_job(image: Path, scene_id: int, im_id: int, cameras, camera_path: Path, depth_dir: Path | None,
                detections: list[Detection], **fields) -> ImageJob:
    """`_checked_job` of an image of a folder: its camera by its file's number (`read_camera_file`'s
    `cameras`), its depth image of the same name in `depth_dir`."""

    def find():
        depth = None if depth_dir is None else depth_image_for(depth_dir, image)
        return camera_of(cameras, _im_id(image), camera_path), camera_path, depth

    return _checked_job(image, scene_id, im_id, find, detections, **fields)


def _dataset_job(dataset: BopDataset, scene_id: int, im_id: int, image: Path, use_depth: bool,
                 detections: list[Detection], **fields) -> ImageJob:
    """`_checked_job` of an image of a BOP dataset: its camera from scene_camera.json, its depth image
    where the dataset has one and `use_depth`. The camera files that the scene's images share are
    read first, outside the image's checks: a fault in one of them is the run's, not each image's."""
    camera_path = dataset.scene_dir(scene_id) / "scene_camera.json"
    dataset.scene_camera(scene_id)
    if (dataset.root / "camera.json").is_file():
        dataset.camera()

    def find():
        depth = _dataset_depth(dataset, scene_id, im_id) if use_depth else None
        return dataset.image_camera(scene_id, im_id), camera_path, depth

    return _checked_job(image, scene_id, im_id, find, detections, **fields)


def _dataset_depth(dataset: BopDataset, scene_id: int, im_id: int) -> Path | None:
    """An image's depth image; None where the dataset has none for it (`_warn_without_depth`)."""
    return dataset.depth_path(scene_id, im_id) if dataset.has_depth(scene_id, im_id) else None


def _warn_without_depth(dataset: BopDataset, jobs: list[ImageJob]) -> None:
    """One line per scene that has depth images but not for some of the jobs' images: those run on
    RGB alone, which a user should know of (one line, not one per image: lmo-dev has depth for one
    image of its twenty)."""
    by_scene: dict[int, list[ImageJob]] = {}
    for job in jobs:
        by_scene.setdefault(job.scene_id, []).append(job)
    for scene_id, mine in sorted(by_scene.items()):
        depth_dir = dataset.scene_dir(scene_id) / "depth"
        missing = [j.im_id for j in mine if j.fault is None and j.depth_path is None]
        if not missing or not depth_dir.is_dir():
            continue
        if len(missing) == 1:
            log.warning("%s: no depth image %06d: scene %d image %d runs without depth", depth_dir, missing[0], scene_id, missing[0])
        else:
            shown = ", ".join(f"{i:06d}" for i in missing[:3]) + (", ..." if len(missing) > 3 else "")
            log.warning("%s: no depth image for %d of scene %d's %d images (%s): they run without depth",
                        depth_dir, len(missing), scene_id, len(mine), shown)


def _dataset_image(dataset: BopDataset, scene_id: int, im_id: int) -> Path:
    """A target image's file; where the dataset lacks it, the name it would have (rgb/IMID.png),
    which `_checked_job` finds missing: the image is then skipped, not the run."""
    try:
        return dataset.image_path(scene_id, im_id)
    except InputError:
        return dataset.scene_dir(scene_id) / "rgb" / f"{im_id:06d}.png"


def _depth_folder(depth: str | Path | None) -> Path | None:
    if depth is not None and not Path(depth).is_dir():
        raise InputError(depth, "depth folder not found")
    return None if depth is None else Path(depth)


def _scene_id(detections: list[Detection], detections_path: Path) -> int:
    scenes = {d.scene_id for d in detections if d.image is None}
    if len(scenes) > 1:
        raise InputError(
            detections_path,
            f"detections span scenes {sorted(scenes)}, but images are matched by image id: "
            "run one scene folder at a time, or use `genflow bop-csv` on the dataset",
        )
    return scenes.pop() if scenes else 0


def _ids(values) -> str:
    """A short list of ids for a message: '3, 4, 7' or '0 .. 1213 (900 of them)'."""
    values = sorted(set(values))
    return ", ".join(map(str, values)) if len(values) <= 6 else f"{values[0]} .. {values[-1]} ({len(values)} of them)"


def check_meshes(obj_ids: set[int], meshes: MeshLibrary, source: Path) -> None:
    """Every obj_id that `source` names has a mesh, and every such mesh loads (they are needed anyway)."""
    for obj_id in sorted(obj_ids):
        if obj_id not in meshes:
            raise InputError(source, f"obj_id {obj_id} has no mesh in {meshes.folder} (have {meshes.obj_ids})")
        meshes.get(obj_id)


def _no_usable_detections(path: Path, jobs: list[ImageJob]) -> None:
    if not any(j.detections for j in jobs):
        raise InputError(path, "every detection for these images was skipped (the lines above say why)")


def _no_fit_images(path: Path, jobs: list[ImageJob]) -> None:
    """A run none of whose images (of those it has work for) can be run fails before it starts."""
    none_can_run(path, [j.fault for j in jobs if j.objects], "images")


def prepare_jobs(
    images: str | Path,
    camera: str | Path,
    detections: str | Path,
    meshes: MeshLibrary,
    depth: str | Path | None = None,
) -> list[ImageJob]:
    """The images of a run with their cameras, depth and detections, every input checked."""
    camera_path, detections_path = Path(camera), Path(detections)
    image_paths = list_images(images)
    cameras = read_camera_file(camera_path)
    all_detections = load_detections(detections_path)
    matched, unmatched = match_images(all_detections, image_paths)
    im_ids = _image_ids(image_paths)
    if (not matched and len(image_paths) == 1 and len({d.image_key for d in all_detections}) == 1
            and all_detections[0].image is None):
        # a detector run on one user image (CNOS writes image_id 0): detections that name no file
        # and are all for one image can only be for it; an image without a number of its own takes
        # theirs, so that the rows say the image the detector said
        log.warning("%s: no detection matches %s by its number, but all are for one image (image_id %d): "
                    "taken for it", detections_path, image_paths[0].name, all_detections[0].im_id)
        matched, unmatched = {image_paths[0]: list(all_detections)}, []
        if _im_id(image_paths[0]) is None:
            im_ids = [all_detections[0].im_id]
    if not matched:
        named = sorted({d.image for d in all_detections if d.image is not None})
        wanted = f"images {', '.join(named[:4])}" if named else f"image_ids {_ids(d.im_id for d in all_detections)}"
        numbers = [i for i in map(_im_id, image_paths) if i is not None]
        given = f"numbers {_ids(numbers)}" if len(numbers) == len(image_paths) else ", ".join(p.name for p in image_paths[:4])
        raise InputError(detections_path, f"no detection matches any of the {len(image_paths)} input images: the detections "
                                          f"are for {wanted}, the images are {given} (a detection matches the image whose "
                                          "file name it gives, else the one whose name's number is its image_id)")
    if unmatched:
        log.info("%d detections are for other images and are left out", len(unmatched))
    used = [d for dets in matched.values() for d in dets]
    check_meshes({d.obj_id for d in used}, meshes, detections_path)
    scene_id = _scene_id(used, detections_path)
    depth_dir = _depth_folder(depth)

    jobs = [_folder_job(image, scene_id, im_id, cameras, camera_path, depth_dir, matched.get(image, []),
                        sources=(camera_path, detections_path))
            for image, im_id in zip(image_paths, im_ids)]
    _no_fit_images(Path(images), jobs)
    _no_usable_detections(detections_path, jobs)
    return jobs


def _read_initial(init: Path, meshes: MeshLibrary) -> dict[tuple[int, int], list[tuple[int, PoseEstimate]]]:
    """The poses to refine by (scene_id, im_id), each with its line: every row finite, a rotation,
    in front of the camera and of an object with a mesh."""
    rows = read_result_rows(init, in_front=True)
    if not rows:
        raise InputError(init, "holds no poses")
    check_meshes({e.obj_id for _, e in rows}, meshes, init)
    by_image: dict[tuple[int, int], list[tuple[int, PoseEstimate]]] = {}
    for n, e in rows:
        by_image.setdefault((e.scene_id, e.im_id), []).append((n, e))
    return by_image


def prepare_refine_folder(
    images: str | Path, camera: str | Path, init: str | Path, meshes: MeshLibrary, depth: str | Path | None = None,
    detections: str | Path | None = None,
) -> list[ImageJob]:
    """Refinement jobs for an image folder: CSV rows matched to images by im_id (the file's number);
    with `detections`, each image's detections too (their masks go to the refiner)."""
    init, camera_path = Path(init), Path(camera)
    image_paths = list_images(images)
    by_image = _read_initial(init, meshes)
    matched = match_images(load_detections(detections), image_paths)[0] if detections is not None else {}
    scenes = {s for s, _ in by_image}
    by_im_id = {i: [e for _, e in rows] for (_, i), rows in by_image.items()}
    if len(scenes) > 1:
        raise InputError(init, f"poses span scenes {sorted(scenes)}: refine one scene folder at a time, or use --dataset")
    cameras = read_camera_file(camera_path)
    depth_dir = _depth_folder(depth)
    sources = tuple(p for p in (camera_path, init, None if detections is None else Path(detections)) if p is not None)
    jobs = []
    for image in image_paths:
        im_id = _im_id(image)
        if im_id not in by_im_id:
            continue
        rows = by_im_id[im_id]
        jobs.append(_folder_job(image, rows[0].scene_id, im_id, cameras, camera_path, depth_dir, matched.get(image, []),
                                initial=rows, truth=[None] * len(rows), sources=sources))
    if not jobs:
        raise InputError(init, f"no pose is for any of the {len(image_paths)} input images: the rows are for image ids "
                               f"{_ids(by_im_id)}, matched to images by their file's number")
    if len(jobs) < len(by_im_id):
        log.info("poses of %d images are for other images than these and are left out", len(by_im_id) - len(jobs))
    _no_fit_images(Path(images), jobs)
    return jobs


def _nearest_truth(estimate: PoseEstimate, gts) -> np.ndarray | None:
    same = [g for g in gts if g.obj_id == estimate.obj_id]
    if not same:
        return None
    return min(same, key=lambda g: np.linalg.norm(g.t - estimate.t)).pose


def _bop_detections(detections: str | Path) -> dict[tuple[int, int], list[Detection]]:
    """BOP detections grouped by (scene_id, im_id)."""
    found: dict[tuple[int, int], list[Detection]] = {}
    for d in load_detections(detections):
        if d.scene_id is None or d.im_id is None:
            raise InputError(detections, "a BOP dataset needs BOP detections (scene_id and image_id per entry)")
        found.setdefault((d.scene_id, d.im_id), []).append(d)
    return found


def _check_split(dataset: BopDataset) -> None:
    if not dataset.split_dir.is_dir():
        raise InputError(dataset.split_dir, f"split folder '{dataset.split_dir.name}' not found (give --split)")


def _dataset_sources(dataset: BopDataset, scene_id: int, *files: Path | str | None) -> tuple[Path, ...]:
    """The dataset's files that a job of `scene_id` reads, and `files`."""
    scene = dataset.scene_dir(scene_id)
    own = [dataset.root / "camera.json", scene / "scene_camera.json", scene / "scene_gt.json", scene / "scene_gt_info.json"]
    return tuple(own) + tuple(Path(f) for f in files if f is not None)


def prepare_refine_dataset(dataset: BopDataset, init: str | Path, meshes: MeshLibrary, use_depth: bool = True,
                           detections: str | Path | None = None) -> list[ImageJob]:
    """Refinement jobs for the images of a BOP dataset that the CSV has rows for, with their depth
    (when the dataset has it and `use_depth`), ground truth (for the oracle and for reports) and,
    with `detections`, the image's detections (their masks go to the refiner)."""
    init = Path(init)
    _check_split(dataset)
    found = _bop_detections(detections) if detections is not None else {}
    jobs = []
    for (scene_id, im_id), numbered in sorted(_read_initial(init, meshes).items()):
        rows = [e for _, e in numbered]
        try:
            image = dataset.image_path(scene_id, im_id)
        except InputError as exc:
            raise InputError(init, f"line {numbered[0][0]}: scene {scene_id} image {im_id} is not in the dataset "
                                   f"({exc})") from None
        gt_file = dataset.scene_dir(scene_id) / "scene_gt.json"
        gts = dataset.scene_gt(scene_id).get(im_id, []) if gt_file.is_file() else []
        jobs.append(_dataset_job(dataset, scene_id, im_id, image, use_depth, found.get((scene_id, im_id), []),
                                 initial=rows, truth=[_nearest_truth(e, gts) for e in rows],
                                 sources=_dataset_sources(dataset, scene_id, init, detections)))
    _no_fit_images(dataset.split_dir, jobs)
    if use_depth:
        _warn_without_depth(dataset, jobs)
    return jobs


def prepare_bop_jobs(dataset: BopDataset, detections: str | Path, meshes: MeshLibrary, targets: str | Path | None = None,
                     bop24: bool = False, use_depth: bool = True) -> list[ImageJob]:
    """One job per target image of a BOP dataset that has detections. BOP'19 (default): the targets'
    objects only, and per object the inst_count best estimates; BOP'24 (or targets in its form, which
    name no objects to keep): every detection's estimate."""
    detections_path = Path(detections)
    _check_split(dataset)
    if targets is not None:
        targets_path = Path(targets)
        target_list = read_targets(targets)
    else:
        targets_path = dataset.targets_path("bop24" if bop24 else "bop19")
        if not targets_path.is_file():
            raise InputError(targets_path, "targets file not found (give --targets)")
        target_list = dataset.targets("bop24" if bop24 else "bop19")
    if not bop24 and all(t.obj_id is None for t in target_list):
        log.warning("%s: BOP'24 targets (no obj_id): every detection's estimate is kept, as with --bop24", targets_path)
        bop24 = True
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for t in target_list:
        counts = by_image.setdefault((t.scene_id, t.im_id), {})
        if t.obj_id is not None:
            counts[t.obj_id] = t.inst_count or 1
    found = _bop_detections(detections_path)
    jobs = []
    for (scene_id, im_id), counts in sorted(by_image.items()):
        dets = found.get((scene_id, im_id), [])
        if not bop24:
            dets = [d for d in dets if d.obj_id in counts]
        if not dets:
            continue
        check_meshes({d.obj_id for d in dets}, meshes, detections_path)
        jobs.append(_dataset_job(dataset, scene_id, im_id, _dataset_image(dataset, scene_id, im_id), use_depth, dets,
                                 inst_counts=None if bop24 else counts,
                                 sources=_dataset_sources(dataset, scene_id, detections_path, targets_path)))
    if not jobs:
        raise InputError(detections_path, f"no detection is for any of the {len(by_image)} target images: the detections are "
                                          f"for scenes {_ids(s for s, _ in found)}, the targets for scenes {_ids(s for s, _ in by_image)}"
                                          f" (images {_ids(i for _, i in by_image)}); are they of another dataset or split?")
    _no_fit_images(dataset.split_dir, jobs)
    _no_usable_detections(detections_path, jobs)
    if use_depth:
        _warn_without_depth(dataset, jobs)
    return jobs


def _report_skipped(job: ImageJob, why) -> None:
    log.error("scene %d image %d (%s) skipped: %s", job.scene_id, job.im_id, job.path.name, why)


def viz_path(viz: str | Path, job: ImageJob) -> Path:
    """Where a job's picture goes in the --viz folder."""
    return Path(viz) / f"{job.scene_id:06d}_{job.im_id:06d}.png"


def _check_outputs(jobs: list[ImageJob], meshes: MeshLibrary, out: Path, viz: str | Path | None, names: bool) -> None:
    """Before any work: the results (with `names`, the image names beside them) and the pictures can
    be written, and none of them is an input."""
    inputs = {
        "an input image": [j.path for j in jobs],
        "a depth image": [j.depth_path for j in jobs],
        "an input file": {p for j in jobs for p in j.sources} | set(meshes.input_files),
    }
    check_output_file(out, inputs)
    if names:
        check_output_file(image_names_path(out), inputs)
    if viz is not None:
        if Path(viz).resolve() == out.resolve():
            raise InputError(viz, "is also --out: give the pictures a folder of their own")
        scenes = {scene_folder(p, j.path) for j in jobs for p in j.sources}
        check_outside(viz, {j.path.parent for j in jobs} | {j.depth_path.parent for j in jobs if j.depth_path is not None}
                      | set(meshes.folders), scenes)
        check_output_folder(viz)
        for job in jobs:
            check_not_input(viz_path(viz, job), inputs)
        check_not_input(index_path(viz), inputs)


def _pose_problem(row: PoseEstimate) -> str | None:
    """Why a pose that the work made must not be written (it would be a silent wrong result)."""
    problem = pose_problem(row.R, row.t)
    if problem is None and not np.isfinite(row.score):
        problem = "the score is not finite"
    return problem


def process_job(job: ImageJob, work) -> list[PoseEstimate]:
    """One image's rows as a run writes them: its image and depth read, `work(job, image, depth)`
    run, every pose checked (one gone wrong is reported and left out), and time set to the image's
    wall seconds. Raises if any of it fails, or if every pose went wrong."""
    import time

    start, before = time.perf_counter(), dict(stage.seconds)
    image = read_rgb(job.path)
    depth = None if job.depth_path is None else read_depth(job.depth_path, job.camera.depth_scale)
    rows = work(job, image, depth)
    checked = [(row, _pose_problem(row)) for row in rows]
    wrong = [(row, problem) for row, problem in checked if problem is not None]
    if wrong and len(wrong) == len(rows):  # nothing to keep: the image is skipped (a bop-csv rerun tries it again)
        raise ValueError(f"the pose of obj_id {wrong[0][0].obj_id} came out wrong ({wrong[0][1]})")
    for row, problem in wrong:  # one object's fault must not cost the image's other poses
        log.error("scene %d image %d (%s): the pose of obj_id %d is left out: it came out wrong (%s)",
                  job.scene_id, job.im_id, job.path.name, row.obj_id, problem)
    rows = [row for row, problem in checked if problem is None]
    seconds = time.perf_counter() - start
    spent = ", ".join(f"{name} {s:.2f}" for name, s in sorted(stage.since(before).items()))
    log.debug("scene %d image %d (%s): %d objects, %d poses, %.2f s (%s)", job.scene_id, job.im_id, job.path.name,
              job.objects, len(rows), seconds, spent or "no stage")
    return [replace(row, time=seconds) for row in rows]


def in_process(work):
    """The results of jobs computed here, one after the other: for `run_jobs`."""

    def results(jobs: list[ImageJob]):
        for job in jobs:
            try:
                yield job, process_job(job, work)
            except Exception as exc:  # one bad image must not end a long run
                yield job, exc

    return results


def _writer(out: Path, jobs: list[ImageJob], resume: bool, fmt: str):
    """The results file's writer. `resume` (bop-csv): a rerun goes on where the last one stopped,
    which the CSV's journal allows; a JSON file is written whole at the end instead, so a second run
    is refused rather than silently redoing (and replacing) a finished one."""
    if fmt == "json":
        if resume and out.exists():
            raise InputError(out, "exists, and --format json does not resume (the CSV does): move it away to run again, "
                                  "or use --format csv")
        return ResultsWriter(out, JsonLayout({(j.scene_id, j.im_id): j.path.name for j in jobs}))
    return ResumableWriter(out) if resume else ResultsWriter(out, CSV)


def _progress(label: str):
    """A progress bar by object (detection or pose), with the stage at work, elapsed time and ETA;
    gone when the run ends (the time by stage follows), and never on stderr that is not a terminal,
    where it would be a line among the errors."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn("objects"), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[now]}"), console=stderr, transient=True)


def run_jobs(jobs: list[ImageJob], meshes: MeshLibrary, label: str, results, out: str | Path, resume: bool = False,
             viz: str | Path | None = None, fmt: str = FORMAT) -> int:
    """Write the rows that `results(jobs) -> iterator of (job, rows or the exception it raised)`
    makes for the jobs (`in_process(work)` here, `cluster.on_ray(...)` on a Ray cluster, in any
    order), committing each image's rows as soon as they come. One image that failed, or whose job
    carries a fault, is reported and skipped; with `resume`, images that the CSV already holds are
    not asked for. The rows go out in `fmt` (csv or json). Ctrl-C stops the run with the images done
    kept (the KeyboardInterrupt says where). The progress bar counts objects and names the stage at
    work (of work done in this process); the end is a table of the time by stage. Returns the number
    of images written."""
    import time

    out = Path(out)
    names = fmt == "csv" and _unnumbered(jobs)  # JSON records carry their file's name
    _check_outputs(jobs, meshes, out, viz, names)
    if names:
        listing = [{"scene_id": j.scene_id, "im_id": j.im_id, "file_name": j.path.name} for j in jobs]
        write_atomic(image_names_path(out), json.dumps(listing, indent=1) + "\n")
    clock, started = dict(stage.seconds), time.perf_counter()
    with _writer(out, jobs, resume, fmt) as writer, _progress(label) as progress:
        todo = [job for job in jobs if (job.scene_id, job.im_id) not in writer.done]
        written = len(jobs) - len(todo)
        for job in todo:
            if job.fault is not None:
                _report_skipped(job, job.fault)
        todo = [job for job in todo if job.fault is None]
        total = sum(j.objects for j in jobs)
        task = progress.add_task(label, total=total, completed=total - sum(j.objects for j in todo), now="")
        stage.on_enter = lambda name: progress.update(task, now=name)
        drawn = []  # (job, rows) of the images written: the index page of the pictures lists them
        try:
            for job, rows in results(todo):
                progress.advance(task, job.objects)
                if isinstance(rows, Exception):
                    _report_skipped(job, rows)
                    continue
                writer.commit(rows, (job.scene_id, job.im_id))
                drawn.append((job, rows))
                written += 1
                if rows:
                    progress.update(task, now=f"{rows[0].time:.1f} s/image")
        except KeyboardInterrupt:
            raise KeyboardInterrupt(writer.kept()) from None
        finally:
            stage.on_enter = None
    spent = stage.since(clock)
    if spent and not quiet():
        stderr.print(summary(spent, time.perf_counter() - started))
    if viz is not None:
        shown = [(viz_path(viz, j), j.path.name, rows) for j, rows in drawn]
        _write_viz(write_run_index, viz, f"genflow {label}", shown, meshes.names)
    return written


def _write_viz(write, *args) -> None:
    """`write(*args)`: a --viz file (an image's picture, the index page), where one that cannot be
    written (a full disk) is reported and the run goes on: the pictures are for a person to look
    at, the poses are what the run is for, and they must not be lost with a picture."""
    try:
        write(*args)
    except InputError as exc:
        log.error("%s; the poses are kept", exc)


def detection_masks(job: ImageJob, models, poses: np.ndarray, image_shape: tuple[int, int]) -> list[np.ndarray | None]:
    """Per initial pose, the mask of the detection of its object whose box overlaps the pose's
    projected box most (None where no detection of that object overlaps it, or it has no mask)."""
    masks = []
    for model, pose in zip(models, poses):
        box = projected_box(model.vertices, pose, job.K)
        overlaps = [(box_iou(box, d.bbox), d) for d in job.detections if d.obj_id == model.obj_id]
        iou, best = max(overlaps, key=lambda o: o[0], default=(0.0, None))
        masks.append(best.mask(image_shape) if best is not None and iou > 0 else None)
    return masks


def run_refine(jobs: list[ImageJob], meshes: MeshLibrary, refiner, out: str | Path, viz: str | Path | None = None,
               fmt: str = FORMAT) -> int:
    """Refine every job's poses, each within its detection's mask where the job has detections; with
    `viz`, a picture of the initial and the refined poses per image. The score written is the refiner's
    alignment score clipped to [0, 1] as the CSV's scores are: with depth the score falls below 0
    where the sensor contradicts a pose more than it confirms it, and such a pose has no support."""

    def work(job: ImageJob, image: np.ndarray, depth: np.ndarray | None) -> list[PoseEstimate]:
        models = [meshes.get(e.obj_id) for e in job.initial]
        poses = np.stack([e.pose for e in job.initial])
        truth = None
        if refiner.backend.name == "oracle":
            if any(t is None for t in job.truth):
                raise InputError(job.path, "the oracle backend needs ground truth for every pose")
            truth = np.stack(job.truth)
        masks = detection_masks(job, models, poses, image.shape[:2]) if job.detections else None
        result = refiner.refine(image, job.K, models, poses, depth, truth, masks=masks)
        rows = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, float(np.clip(score, 0, 1)), pose[:3, :3], pose[:3, 3])
                for e, pose, score in zip(job.initial, result.poses, result.scores)]
        if viz is not None:
            labels = [Label(r.obj_id, r.score, meshes.names.get(r.obj_id)) for r in rows]
            _write_viz(draw_refinement, image, job.K, models, poses, result.poses, viz_path(viz, job), labels)
        return rows

    return run_jobs(jobs, meshes, "refine", in_process(work), out, viz=viz, fmt=fmt)


def keep_top_instances(rows: list[PoseEstimate], inst_counts: dict[int, int]) -> list[int]:
    """BOP'19: per object, the indices of the inst_count best-scored estimates of an image (objects
    not targeted: none)."""
    kept = []
    for obj_id, count in inst_counts.items():
        mine = sorted((i for i, r in enumerate(rows) if r.obj_id == obj_id), key=lambda i: -rows[i].score)
        kept += mine[:count]
    return kept


def estimate_work(estimator, meshes: MeshLibrary, viz: str | Path | None = None):
    """`work` for `run_jobs`: a pose per detection of a job, carrying the index of its detection in
    the detections file; jobs with `inst_counts` keep only that many per object."""

    def work(job: ImageJob, image: np.ndarray, depth: np.ndarray | None) -> list[PoseEstimate]:
        found = estimator.estimate(image, job.K, job.detections, meshes, depth)
        rows = [PoseEstimate(job.scene_id, job.im_id, f.detection.obj_id, f.score, f.pose[:3, :3], f.pose[:3, 3],
                             detection=f.detection.index) for f in found]
        if job.inst_counts is not None:
            kept = keep_top_instances(rows, job.inst_counts)
            rows, found = [rows[i] for i in kept], [found[i] for i in kept]
        if viz is not None:
            labels = [Label(r.obj_id, r.score, meshes.names.get(r.obj_id), f.detection.bbox) for r, f in zip(rows, found)]
            _write_viz(draw_estimates, image, job.K, [meshes.get(r.obj_id) for r in rows], [r.pose for r in rows],
                      viz_path(viz, job), labels)
        return rows

    return work


def run_estimate(jobs: list[ImageJob], meshes: MeshLibrary, estimator, out: str | Path, viz: str | Path | None = None,
                 resume: bool = False, fmt: str = FORMAT) -> int:
    """Estimate the poses of every job here, one image after the other."""
    return run_jobs(jobs, meshes, "estimate", in_process(estimate_work(estimator, meshes, viz)), out, resume, viz, fmt)
