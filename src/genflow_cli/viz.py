"""Pictures for people: poses drawn over the image, each object in its own colour and labelled.

Eight objects drawn in one colour cannot be matched to the CSV's eight rows, so in `estimate` and
`refine` pictures each object has a colour of its own (the index page, `viz_index`, shows the same
colours), a label with its obj_id (or the name objects.json gives it) and score, its detection's box,
and its axes (x red, y green, z blue from the model's origin), which show a turn that a contour alone
hides. `refine` pictures show the pose before as a translucent fill and after as an outline, so that
neither hides the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .geometry.poses import pose_matrix
from .io.bop import camera_of, check_image_size, read_camera_file
from .io.detections import mask_box
from .io.images import check_image, read_rgb
from .io.meshes import MeshLibrary
from .io.outputs import check_output_file, write_atomic
from .io.results import read_result_rows
from .io.validate import pose_problem, poses_in_metres

IMAGE_OUT_SUFFIXES = (".png", ".jpg", ".jpeg")  # what --out of `genflow render` is encoded as, by its suffix

# distinct RGB colours, cycled per object
PALETTE = np.array(
    [(0, 255, 0), (255, 64, 64), (64, 160, 255), (255, 220, 0), (255, 0, 255), (0, 255, 255), (255, 128, 0), (160, 90, 255)],
    np.uint8,
)
AXIS_COLOURS = ((255, 0, 0), (0, 200, 0), (0, 90, 255))  # x, y, z: red, green, blue, as 3D tools draw them
AXIS_LENGTH = 0.25  # of the object's diameter: long enough to read a turn, short enough not to clutter
BEFORE_ALPHA = 0.45  # how strongly `refine` pictures tint the region of a pose before refinement
REFINE_LEGEND = "filled: before (initial pose)   outline: after (refined)"
FONT = cv2.FONT_HERSHEY_SIMPLEX


def colour_for(index: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[index % len(PALETTE)])


@dataclass(frozen=True)
class Label:
    """What a picture says beside one object: which it is, how sure the run is of it, and where it was
    detected (`box`, x, y, w, h in pixels; None where there was no detection, as in `refine`)."""

    obj_id: int
    score: float
    name: str | None = None  # the name objects.json gives it
    box: tuple[float, float, float, float] | None = None

    @property
    def text(self) -> str:
        who = f"{self.name} ({self.obj_id})" if self.name else f"obj {self.obj_id}"
        return f"{who} {self.score:.2f}"


def draw_contours(
    image: np.ndarray, masks: list[np.ndarray], thickness: int = 2, fill_alpha: float = 0.25,
    colours: list[tuple[int, int, int]] | None = None, halo: bool = False,
) -> np.ndarray:
    """RGB image with each mask's outline drawn (thickness 0: none) and its inside tinted by
    `fill_alpha`, each in its own colour (`colour_for` its index, or `colours`' entry). `halo` edges
    each outline in black, which keeps it visible over a bright background or over a fill of its own colour."""
    out = np.ascontiguousarray(image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, -1)).copy()
    for index, mask in enumerate(masks):
        if not mask.any():
            continue
        rgb = colours[index] if colours is not None else colour_for(index)
        inside = mask.astype(bool)
        out[inside] = ((1 - fill_alpha) * out[inside] + fill_alpha * np.array(rgb, np.float32)).astype(np.uint8)
        if thickness > 0:
            contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if halo:
                cv2.drawContours(out, contours, -1, (0, 0, 0), thickness + 2, lineType=cv2.LINE_AA)
            cv2.drawContours(out, contours, -1, rgb, thickness, lineType=cv2.LINE_AA)
    return out


def _font_scale(picture: np.ndarray) -> float:
    """Text as readable on a 640x480 image as on a 4K one."""
    return max(0.45, picture.shape[0] / 1000)


def draw_axes(picture: np.ndarray, model, pose: np.ndarray, K: np.ndarray) -> None:
    """The model's x, y and z axes from its origin, projected with K, drawn into `picture` (skipped
    where an end lies behind the camera)."""
    length = AXIS_LENGTH * model.diameter
    ends = pose[:3, :3] @ np.vstack([np.zeros(3), np.eye(3) * length]).T + pose[:3, 3:4]  # (3, 4): origin, x, y, z
    if (ends[2] <= 1e-6).any():
        return
    uvw = np.asarray(K, np.float64) @ ends
    uv = np.round(uvw[:2] / uvw[2]).astype(int).T
    if np.abs(uv).max() > 1e5:  # far outside the image: nothing to see, and cv2 wants small ints
        return
    origin = tuple(int(v) for v in uv[0])
    width = max(2, round(2 * _font_scale(picture)))
    for end, colour in zip(uv[1:], AXIS_COLOURS):
        cv2.line(picture, origin, tuple(int(v) for v in end), (0, 0, 0), width + 2, cv2.LINE_AA)
        cv2.line(picture, origin, tuple(int(v) for v in end), colour, width, cv2.LINE_AA)


def _text_colour(background: tuple[int, int, int]) -> tuple[int, int, int]:
    """Black on a light colour, white on a dark one."""
    r, g, b = background
    return (0, 0, 0) if 0.299 * r + 0.587 * g + 0.114 * b > 110 else (255, 255, 255)


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def draw_labels(picture: np.ndarray, labels: list[Label], anchors: list[tuple | None]) -> None:
    """Each label's text on a tag of its object's colour at its anchor box (x, y, w, h): above the
    box, else below it, else inside its top, whichever first clears the tags already drawn."""
    scale = _font_scale(picture)
    thickness = max(1, round(2 * scale))
    height, width = picture.shape[:2]
    taken: list[tuple[int, int, int, int]] = []
    for index, (label, anchor) in enumerate(zip(labels, anchors)):
        if anchor is None:
            continue
        (text_w, text_h), base = cv2.getTextSize(label.text, FONT, scale, thickness)
        tag_w, tag_h = text_w + 6, text_h + base + 6
        x, y, w, h = (int(round(v)) for v in anchor)
        left = min(max(x, 0), max(width - tag_w, 0))
        spots = [(left, min(max(y0, 0), max(height - tag_h, 0))) for y0 in (y - tag_h, y + h, y)]
        rects = [(sx, sy, sx + tag_w, sy + tag_h) for sx, sy in spots]
        rect = next((r for r in rects if not any(_overlaps(r, t) for t in taken)), rects[0])
        taken.append(rect)
        colour = colour_for(index)
        cv2.rectangle(picture, rect[:2], (rect[2] - 1, rect[3] - 1), colour, cv2.FILLED)
        cv2.putText(picture, label.text, (rect[0] + 3, rect[3] - base - 3), FONT, scale, _text_colour(colour), thickness,
                    cv2.LINE_AA)


def draw_legend(picture: np.ndarray, text: str) -> None:
    """One line of white text on a dark strip at the picture's top left."""
    scale = _font_scale(picture)
    thickness = max(1, round(2 * scale))
    (text_w, text_h), base = cv2.getTextSize(text, FONT, scale, thickness)
    strip = picture[: text_h + base + 8, : text_w + 8]
    strip[:] = (strip * 0.35).astype(np.uint8)
    cv2.putText(picture, text, (4, text_h + 4), FONT, scale, (255, 255, 255), thickness, cv2.LINE_AA)


def write_picture(path: Path, rgb: np.ndarray) -> Path:
    """Encode by the name's suffix (.png, .jpg) and write the file in one piece."""
    path = Path(path)
    ok, encoded = cv2.imencode(path.suffix.lower(), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(path, f"cannot encode an image as {path.suffix!r}")
    return write_atomic(path, encoded.tobytes())


def object_masks(models: list, poses, K: np.ndarray, shape: tuple[int, ...]) -> list[np.ndarray]:
    """Each object's visible pixels (the others in front hide it) at its pose."""
    from .render import get_renderer

    scene = get_renderer().render_scene(models, np.stack(poses), K, shape[1], shape[0])
    return [scene.instance == i for i in range(len(models))]


def draw_refinement(image: np.ndarray, K: np.ndarray, models: list, initial: np.ndarray, refined: np.ndarray,
                    out: Path, labels: list[Label] = ()) -> Path:
    """Each object in its colour: its initial pose's region as a translucent fill, its refined pose
    as an outline with its axes and its label (if `labels` has one per object), and a legend line
    that says which is which."""
    before = object_masks(models, initial, K, image.shape)
    after = object_masks(models, refined, K, image.shape)
    picture = draw_contours(image, before, thickness=0, fill_alpha=BEFORE_ALPHA)
    picture = draw_contours(picture, after, fill_alpha=0.0, halo=True)
    for model, pose in zip(models, refined):
        draw_axes(picture, model, pose, K)
    draw_labels(picture, labels, [mask_box(a) or mask_box(b) for a, b in zip(after, before)])
    draw_legend(picture, REFINE_LEGEND)
    return write_picture(out, picture)


def draw_estimates(image: np.ndarray, K: np.ndarray, models: list, poses: list, out: Path,
                   labels: list[Label] = ()) -> Path:
    """Each estimated pose in its object's colour: the outline of its render and its axes, and where
    `labels` has one per object, its detection's box and its label (id or name, score)."""
    if not models:
        return write_picture(out, image)
    masks = object_masks(models, poses, K, image.shape)
    picture = draw_contours(image, masks, fill_alpha=0.0, halo=True)
    for model, pose in zip(models, poses):
        draw_axes(picture, model, pose, K)
    for index, label in enumerate(labels):
        if label.box is not None:
            x, y, w, h = (int(round(v)) for v in label.box)
            cv2.rectangle(picture, (x, y), (x + w - 1, y + h - 1), colour_for(index), 1, cv2.LINE_AA)
    draw_labels(picture, labels, [label.box or mask_box(mask) for label, mask in zip(labels, masks)])
    return write_picture(out, picture)


def _poses_to_draw(
    poses_csv: Path | None, im_id: int | None, obj_id: int | None, pose: str | None
) -> list[tuple[int, np.ndarray]]:
    """(obj_id, 4x4 pose) pairs from a results CSV (rows of one image) or from --obj-id/--pose."""
    if (poses_csv is None) == (obj_id is None):
        raise InputError(None, "give either --poses CSV or --obj-id with --pose")
    if obj_id is not None:
        try:
            values = [float(v) for v in (pose or "").replace(",", " ").split()]
        except ValueError:
            values = []
        if pose is None:
            raise InputError(None, '--obj-id needs --pose "r11 r12 r13 r21 r22 r23 r31 r32 r33 tx ty tz" (row-major R, t in mm)')
        if len(values) != 12:
            raise InputError(None, '--pose needs 12 numbers: "r11 r12 r13 r21 r22 r23 r31 r32 r33 tx ty tz"')
        problem = pose_problem(np.reshape(values[:9], (3, 3)), values[9:])
        if problem is None and values[11] <= 0:
            problem = "t must have z > 0 (in front of the camera)"
        problem = problem or poses_in_metres([values[11]])
        if problem is not None:
            raise InputError(None, f"--pose: {problem}")
        return [(obj_id, pose_matrix(np.reshape(values[:9], (3, 3)), values[9:]))]
    rows = [row for _, row in read_result_rows(poses_csv, in_front=True)]
    images = sorted({e.im_id for e in rows})
    if im_id is None and len(images) > 1:
        raise InputError(poses_csv, f"holds poses of {len(images)} images: choose one with --im-id")
    picked = [e for e in rows if im_id is None or e.im_id == im_id]
    if not picked:
        raise InputError(poses_csv, f"has no rows for image id {im_id} (it has {images})")
    return [(e.obj_id, e.pose) for e in picked]


def draw_poses(
    image: Path | None,
    meshes: MeshLibrary,
    camera: Path,
    out: Path,
    poses_csv: Path | None = None,
    im_id: int | None = None,
    obj_id: int | None = None,
    pose: str | None = None,
) -> Path:
    """The `genflow render` command: objects at poses drawn over an image (visible contours) or alone."""
    from .render import get_renderer

    if image is not None and im_id is None and image.stem.isdigit():
        im_id = int(image.stem)
    cam = camera_of(read_camera_file(camera), im_id, camera)
    if image is not None:
        check_image(image)
        picture = read_rgb(image)
        height, width = picture.shape[:2]
        check_image_size(image, (width, height), cam, Path(camera))
    elif cam.width is None:
        raise InputError(camera, "has no image size: give an image to draw over, or a camera.json")
    else:
        width, height = cam.width, cam.height
    pairs = _poses_to_draw(poses_csv, im_id, obj_id, pose)
    models = [meshes.get(o) for o, _ in pairs]
    inputs = [image, camera, poses_csv, *meshes.input_files]
    check_output_file(out, {"an input file": inputs}, suffixes=IMAGE_OUT_SUFFIXES)
    scene = get_renderer().render_scene(models, np.stack([T for _, T in pairs]), cam.K, width, height)
    if image is None:
        result = scene.rgb
    else:
        result = draw_contours(picture, [scene.instance == i for i in range(len(models))])
    return write_picture(out, result)
