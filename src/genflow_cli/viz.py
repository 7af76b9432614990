"""Pictures for people: poses drawn as contours of their renders over the image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .io.bop import camera_of, pose_matrix, read_camera_file, rotation_problem
from .io.images import check_image, read_rgb
from .io.meshes import MeshLibrary
from .io.outputs import check_output_file, write_atomic
from .io.results import read_result_rows

IMAGE_OUT_SUFFIXES = (".png", ".jpg", ".jpeg")  # what --out of `genflow render` is encoded as, by its suffix

# distinct BGR-free RGB colours, cycled per object
PALETTE = np.array(
    [(0, 255, 0), (255, 64, 64), (64, 160, 255), (255, 220, 0), (255, 0, 255), (0, 255, 255), (255, 128, 0), (160, 90, 255)],
    np.uint8,
)


def colour_for(index: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[index % len(PALETTE)])


def draw_contours(
    image: np.ndarray, masks: list[np.ndarray], thickness: int = 2, fill_alpha: float = 0.25, colour: tuple | None = None
) -> np.ndarray:
    """RGB image with each mask's outline drawn (and its inside lightly tinted), each in its own
    colour or all in `colour`."""
    out = np.ascontiguousarray(image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, -1)).copy()
    for index, mask in enumerate(masks):
        if not mask.any():
            continue
        rgb = colour if colour is not None else colour_for(index)
        inside = mask.astype(bool)
        out[inside] = ((1 - fill_alpha) * out[inside] + fill_alpha * np.array(rgb, np.float32)).astype(np.uint8)
        contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, rgb, thickness, lineType=cv2.LINE_AA)
    return out


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    """Encode by the name's suffix (.png, .jpg) and write the file in one piece."""
    path = Path(path)
    ok, encoded = cv2.imencode(path.suffix.lower(), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(path, f"cannot encode an image as {path.suffix!r}")
    return write_atomic(path, encoded.tobytes())


def draw_refinement(image: np.ndarray, K: np.ndarray, models: list, initial: np.ndarray, refined: np.ndarray, out: Path) -> Path:
    """Initial poses' contours in red, refined ones in green, over the image."""
    from .render import get_renderer

    height, width = image.shape[:2]
    renderer = get_renderer()
    picture = image
    for poses, colour, thickness in ((initial, (255, 60, 60), 1), (refined, (60, 255, 60), 2)):
        scene = renderer.render_scene(models, poses, K, width, height)
        picture = draw_contours(picture, [scene.instance == i for i in range(len(models))], thickness, 0.0, colour)
    return _write_png(out, picture)


def draw_estimates(image: np.ndarray, K: np.ndarray, models: list, poses: list, out: Path) -> Path:
    """Estimated poses' contours in green over the image."""
    from .render import get_renderer

    picture = image
    if models:
        scene = get_renderer().render_scene(models, np.stack(poses), K, image.shape[1], image.shape[0])
        picture = draw_contours(image, [scene.instance == i for i in range(len(models))], 2, 0.0, (60, 255, 60))
    return _write_png(out, picture)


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
        if len(values) != 12:
            raise InputError(None, '--pose needs 12 numbers: "r11 r12 r13 r21 r22 r23 r31 r32 r33 tx ty tz"')
        problem = rotation_problem(np.reshape(values[:9], (3, 3)))
        if problem is None and not (np.isfinite(values[9:]).all() and values[11] > 0):
            problem = "t must be finite with z > 0 (in front of the camera)"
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
    from .pipeline import check_image_size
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
    inputs = [image, camera, poses_csv, *meshes.paths.values()]
    check_output_file(out, {"an input file": inputs}, suffixes=IMAGE_OUT_SUFFIXES)
    scene = get_renderer().render_scene(models, np.stack([T for _, T in pairs]), cam.K, width, height)
    if image is None:
        result = scene.rgb
    else:
        result = draw_contours(picture, [scene.instance == i for i in range(len(models))])
    return _write_png(out, result)
