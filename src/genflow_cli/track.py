"""Following objects through a sequence (`genflow track`), beyond the paper.

A render-and-compare refiner is made for video: from the last frame's pose an object needs one or
two outer iterations, not a coarse search. Each frame, every tracked object's pose is predicted
from its last two (constant velocity, in the camera frame: the motion between them applied once
more), and the objects are refined together in one batch from the predictions, one start each.

An object whose render the backend matches poorly (its mean certainty in the frame's last
iteration, at the pose that iteration started from, below `lost_certainty`) is lost: its last confident pose is held, without velocity, and refined again from there next
frame; where a detection of it is given for the frame, the estimate pipeline (coarse hypotheses and
refinement) finds it again from that detection.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, none_can_run
from .io.bop import BopDataset, CameraInfo, camera_of, check_image_size, read_camera_file
from .io.detections import Detection
from .io.images import check_depth, check_image, depth_image_for, list_images, read_depth, read_rgb
from .io.meshes import MeshLibrary
from .io.outputs import check_not_input
from .io.results import read_result_rows
from .viz import colour_for, draw_contours, object_masks, write_picture

ITERATIONS = 2  # outer iterations per frame
LOST_CERTAINTY = 0.35  # mean certainty over the render below which an object is lost
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
LOST_COLOUR = (128, 128, 128)  # a lost object's contour in the overlays

log = logging.getLogger("genflow")


@dataclass(frozen=True)
class TrackConfig:
    iterations: int = ITERATIONS
    lost_certainty: float = LOST_CERTAINTY
    velocity: bool = True  # constant-velocity prediction (False: refine from the last pose)


@dataclass
class Frame:
    index: int  # position among the frames read (0: the first, which starts the tracks)
    im_id: int  # the number in the file name, else the index
    name: str
    rgb: np.ndarray  # (H, W, 3) uint8
    K: np.ndarray  # (3, 3)
    depth: np.ndarray | None = None  # (H, W) float32 mm


@dataclass
class Track:
    """One object being followed: its last confident pose, the one before (for the velocity), and
    for how many frames in a row it has been lost."""

    obj_id: int
    pose: np.ndarray
    previous: np.ndarray | None = None
    lost: int = 0


@dataclass
class TrackedPose:
    obj_id: int
    pose: np.ndarray  # (4, 4) mm
    score: float  # the backend's mean certainty over the render, in [0, 1] (recovered: the estimate's score)
    lost: bool
    recovered: bool = False  # found again from a detection this frame


def number_in(name: str) -> int | None:
    """The frame number a file name gives (the last run of digits in its stem: frame_0012.png is
    12), if any."""
    digits = re.findall(r"\d+", Path(name).stem)
    return int(digits[-1]) if digits else None


class Frames:
    """A sequence's frames, each read when its turn comes from `reads` ((name, read(index) -> Frame)
    per frame). A frame that failed the checks made before work, or fails when read (pixels that do
    not decode, depth in metres), is reported in one line and skipped: the tracks go on from the
    frame before it to the next one that reads, for one bad frame must not cost the rest. `skipped`
    counts them, for the run to exit 1. A lone frame's fault is the run's, in its own words; so is a
    sequence none of whose frames reads."""

    def __init__(self, source: Path, reads: list[tuple[str, Callable[[int], Frame]]]):
        self.source, self.reads, self.skipped = source, reads, 0

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = 0
        for k, (name, read) in enumerate(self.reads):
            try:
                frame = read(k - self.skipped)  # its index: the frames read before it
            except InputError as fault:
                if len(self.reads) == 1:
                    raise
                log.error("frame %s skipped: %s", name, fault)
                self.skipped += 1
                continue
            yield frame
        if self.skipped == len(self.reads):
            raise InputError(self.source, f"none of the {len(self.reads)} frames can be read (the lines above say why)")


def folder_frames(images: Path, camera: Path, depth: Path | None = None) -> Frames | Iterator[Frame]:
    """The images of a folder in name order (`Frames`), or the frames of a video file, each with its
    camera (one camera.json, or a scene_camera.json keyed by the frames' numbers) and its depth image
    (`depth_image_for`). All is checked now, as `estimate` checks it, and read as the frames are
    iterated: every image whole and of its camera's size (a video: its stream's frame size), every
    depth image 16-bit and of its image's size. As in `estimate`, a frame that fails is reported and
    skipped when its turn comes; a folder none of whose frames passes is refused now."""
    cameras, camera = read_camera_file(camera), Path(camera)
    if Path(images).suffix.lower() in VIDEO_SUFFIXES:
        if depth is not None:
            raise InputError(images, "is a video, which has no depth frames to pair with --depth: leave out --depth, "
                                     "or give the frames as a folder of images")
        check_image_size(Path(images), _video_size(Path(images)), camera_of(cameras, 0, camera), camera)
        return _video_frames(Path(images), cameras, camera)
    paths = list_images(images)
    ids = [number_in(p.name) if number_in(p.name) is not None else k for k, p in enumerate(paths)]
    if len(set(ids)) < len(ids):
        twice = next(p for p, i in zip(paths, ids) if ids.count(i) > 1)
        raise InputError(twice, f"another frame has its number {number_in(twice.name)}: name the frames uniquely")
    reads, faults = [], []
    for path, im_id in zip(paths, ids):
        try:
            info = camera_of(cameras, number_in(path.name), camera)
            reads.append((path.name, partial(_read_frame, path, im_id, info, _checked_files(path, info, camera, depth))))
            faults.append(None)
        except InputError as fault:  # this frame's alone: reported and skipped at its turn, as a frame that will not read
            reads.append((path.name, partial(_refused, fault)))
            faults.append(fault)
    none_can_run(Path(images), faults, "frames")  # nothing to track: refused now, before any work
    return Frames(Path(images), reads)


def _refused(fault: InputError, index: int) -> Frame:
    raise fault


def _checked_files(image: Path, info: CameraInfo, camera: Path, depth: Path | None) -> Path | None:
    """A frame's files checked as `estimate` checks them: its image whole and of its camera's size,
    its depth image (in `depth`, found as `estimate` finds it) 16-bit and of the same size. Returns
    the depth image, None without a depth folder."""
    size = check_image(image)
    check_image_size(image, size, info, camera)
    if depth is None:
        return None
    found = depth_image_for(depth, image)
    check_depth(found, size)
    return found


def _read_frame(path: Path, im_id: int, info: CameraInfo, depth: Path | None, index: int) -> Frame:
    """A frame of a folder, its image's pixels and its depth (in mm) read."""
    d = None if depth is None else read_depth(depth, info.depth_scale)
    return Frame(index, im_id, path.name, read_rgb(path), info.K, d)


def _video_size(video: Path) -> tuple[int, int]:
    """(width, height) of a video's frames, from its stream, without decoding a frame."""
    capture = cv2.VideoCapture(str(video))
    try:
        if not capture.isOpened():
            raise InputError(video, "cannot open the video (OpenCV found no decoder for it)")
        return int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        capture.release()


def _video_frames(video: Path, cameras, camera_path: Path) -> Iterator[Frame]:
    capture = cv2.VideoCapture(str(video))
    index = 0
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            info = camera_of(cameras, index, camera_path)
            yield Frame(index, index, f"{video.name}#{index}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), info.K)
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise InputError(video, "the video has no frames OpenCV can decode")


def dataset_frames(dataset: BopDataset, scene_id: int, use_depth: bool = True) -> Frames:
    """A BOP scene's images in id order (a `genflow synth --sequence` scene is a video), as `Frames`:
    an image or depth image that cannot be read is reported and skipped. The files every frame
    reads (scene_camera.json, camera.json) are read now: their fault is the run's, before any work."""
    dataset.scene_camera(scene_id)
    if (dataset.root / "camera.json").is_file():
        dataset.camera()
    return Frames(dataset.scene_dir(scene_id), [(_frame_name(dataset, scene_id, im_id),
                                                 partial(_dataset_frame, dataset, scene_id, im_id, use_depth))
                                                for im_id in dataset.im_ids(scene_id)])


def _frame_name(dataset: BopDataset, scene_id: int, im_id: int) -> str:
    """A scene image's file name, for the line that skips it; its number where the file is missing."""
    try:
        return dataset.image_path(scene_id, im_id).name
    except InputError:
        return f"{im_id:06d}"


def _dataset_frame(dataset: BopDataset, scene_id: int, im_id: int, use_depth: bool, index: int) -> Frame:
    info = dataset.image_camera(scene_id, im_id)
    depth = dataset.load_depth(scene_id, im_id) if use_depth and dataset.has_depth(scene_id, im_id) else None
    path = dataset.image_path(scene_id, im_id)
    return Frame(index, im_id, path.name, read_rgb(path), info.K, depth)


def predicted(track: Track, velocity: bool) -> np.ndarray:
    """Where the object should be this frame: the last motion once more, unless lost or new."""
    if not velocity or track.previous is None or track.lost:
        return track.pose
    motion = track.pose @ np.linalg.inv(track.previous)  # camera frame: pose = motion @ previous
    return motion @ track.pose


class Tracker:
    """Refines every track each frame from its prediction; `estimator` (a PoseEstimator), when given,
    finds a lost object again from a detection of it."""

    def __init__(self, refiner, meshes: MeshLibrary, config: TrackConfig = TrackConfig(), estimator=None):
        self.refiner, self.meshes, self.config, self.estimator = refiner, meshes, config, estimator
        self.tracks: list[Track] = []

    def start(self, poses: list[tuple[int, np.ndarray]]) -> None:
        self.tracks = [Track(obj_id, np.asarray(pose, np.float64)) for obj_id, pose in poses]

    def step(self, frame: Frame, detections: list[Detection] | None = None) -> list[TrackedPose]:
        c = self.config
        if not self.tracks:
            return []
        models = [self.meshes.get(t.obj_id) for t in self.tracks]
        starts = np.stack([predicted(t, c.velocity) for t in self.tracks])
        result = self.refiner.refine(frame.rgb, frame.K, models, starts, frame.depth, iterations=c.iterations)
        out = []
        for j, track in enumerate(self.tracks):
            certainty = float(result.certainty[j])
            if certainty >= c.lost_certainty:
                # after a loss the held pose is frames old: no velocity from it
                track.previous, track.pose, track.lost = (track.pose if track.lost == 0 else None), result.poses[j], 0
                out.append(TrackedPose(track.obj_id, track.pose, certainty, False))
                continue
            found = self._recover(frame, track, detections)
            if found is not None:
                track.previous, track.pose, track.lost = None, found.pose, 0
                out.append(TrackedPose(track.obj_id, found.pose, found.score, False, recovered=True))
            else:
                track.previous, track.lost = None, track.lost + 1
                out.append(TrackedPose(track.obj_id, track.pose, certainty, True))
        return out

    def _recover(self, frame: Frame, track: Track, detections: list[Detection] | None):
        """The estimate pipeline's pose (a DetectionPose) from the frame's best detection of the object."""
        mine = [d for d in detections or [] if d.obj_id == track.obj_id]
        if self.estimator is None or not mine:
            return None
        best = max(mine, key=lambda d: d.score)
        found = self.estimator.estimate(frame.rgb, frame.K, [best], self.meshes, frame.depth)
        return found[0] if found else None


def read_init(init: Path, scene_id: int | None = None) -> list:
    """--init's rows (those of scene `scene_id`, where the frames are a dataset's scene), checked
    before any work: a file of no rows, or of another scene's, has no pose to start from, and a
    row that repeats another (the same object at the same pose) would track one object twice."""
    numbered = read_result_rows(init, in_front=True)
    if not numbered:
        raise InputError(init, "holds no rows: give the first frame's poses (scene_id,im_id,obj_id,score,R,t,time)")
    mine = [(n, r) for n, r in numbered if scene_id is None or r.scene_id == scene_id]
    if not mine:
        scenes = ", ".join(str(s) for s in sorted({r.scene_id for _, r in numbered}))
        raise InputError(init, f"its rows are for scene {scenes}, not the tracked scene {scene_id} (--scene)")
    _refuse_repeated_rows(init, mine)
    return [r for _, r in mine]


def _refuse_repeated_rows(init: Path, numbered) -> None:
    """Two rows of one image with the same obj_id and the same pose are one instance written twice
    (two instances of an object are rows with different poses, and are both tracked)."""
    seen = {}
    for n, r in numbered:
        key = (r.scene_id, r.im_id, r.obj_id, r.R.tobytes(), r.t.tobytes())
        if key in seen:
            raise InputError(init, f"line {n} repeats line {seen[key]} (obj_id {r.obj_id} at the same pose): "
                                   "the object would be tracked twice; remove one")
        seen[key] = n


def first_frame_poses(init: Path, rows, im_id: int) -> list[tuple[int, np.ndarray]]:
    """The initial poses: the rows of the first frame's im_id, or all rows where they name one
    image only (a CSV made for that frame under another id, which a warning says)."""
    mine = [r for r in rows if r.im_id == im_id]
    if not mine and len({(r.scene_id, r.im_id) for r in rows}) == 1:
        log.warning("%s: its rows are for im_id %d, the first frame is im_id %d: they are taken as its poses",
                    init, rows[0].im_id, im_id)
        mine = rows
    if not mine:
        raise InputError(init, f"no pose for the first frame (im_id {im_id}); its rows are for im_id "
                               f"{', '.join(str(i) for i in sorted({r.im_id for r in rows})[:5])}")
    return [(r.obj_id, r.pose) for r in mine]


def scene_of(rows) -> int:
    """The scene_id of frames that have none of their own (a folder's, a video's): the one the
    initial poses' rows name, where they agree on one (a BOP scene's frames, whose ground truth
    names it), else 0."""
    scenes = {r.scene_id for r in rows}
    return scenes.pop() if len(scenes) == 1 else 0


class Overlays:
    """Pictures of the tracked poses: a PNG per frame in a folder and/or one video, each object's
    contour in its own colour (lost ones in grey)."""

    def __init__(self, folder: Path | None, video: Path | None, inputs, fps: float = 10.0):
        self.folder, self.video_path, self.inputs, self.fps, self.writer = folder, video, inputs, fps, None

    def add(self, frame: Frame, models, tracked: list[TrackedPose]) -> None:
        if (self.folder is None and self.video_path is None) or not tracked:
            return
        masks = object_masks(models, [t.pose for t in tracked], frame.K, frame.rgb.shape)
        colours = [LOST_COLOUR if t.lost else colour_for(j) for j, t in enumerate(tracked)]
        picture = draw_contours(frame.rgb, masks, colours=colours)
        if self.folder is not None:
            path = self.folder / f"{Path(frame.name).stem}.png"
            check_not_input(path, self.inputs)
            write_picture(path, picture)
        if self.video_path is not None:
            if self.writer is None:
                h, w = picture.shape[:2]
                self.writer = cv2.VideoWriter(str(self.video_path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            self.writer.write(cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
