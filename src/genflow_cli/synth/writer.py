"""Files of a synthetic BOP dataset: model PLYs, models_info, and one scene folder at a time.

Models are written as BOP has them, binary PLY in mm with x y z, nx ny nz, red green blue and, for
textured models, per-vertex texture_u texture_v and a `comment TextureFile obj_NNNNNN.png` header
line naming the texture next to it (the layout of BOP's textured models, read by the toolkit's
inout.load_ply and by trimesh). The vertex colours are the texture baked per vertex, for tools
that ignore textures. Images are PNG: rgb/ 8-bit RGB, depth/ 16-bit, masks 0/255.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io.bop import CameraInfo, GtInfo, GtInstance, ModelInfo
from ..io.bop_write import write_scene_camera, write_scene_gt, write_scene_gt_info
from ..io.meshes import ObjectModel


def model_filename(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}.ply"


def write_model_ply(models_dir: Path, model: ObjectModel) -> Path:
    """obj_NNNNNN.ply (and .png, if textured) of `model` into models_dir; returns the PLY path."""
    models_dir.mkdir(parents=True, exist_ok=True)
    path = models_dir / model_filename(model.obj_id)
    textured = model.is_textured
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if textured:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vertex = np.zeros(len(model.vertices), fields)
    for i, name in enumerate("xyz"):
        vertex[name] = model.vertices[:, i]
        vertex["n" + name] = model.normals[:, i]
    colors = np.clip(np.round(model.colors * 255.0), 0, 255).astype(np.uint8)
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, i]
    header = ["ply", "format binary_little_endian 1.0"]
    if textured:
        texture_name = path.with_suffix(".png").name
        vertex["texture_u"], vertex["texture_v"] = model.uv[:, 0], model.uv[:, 1]
        header.append(f"comment TextureFile {texture_name}")
        cv2.imwrite(str(models_dir / texture_name), cv2.cvtColor(model.texture, cv2.COLOR_RGB2BGR))
    ply_type = {"<f4": "float", "u1": "uchar"}
    header.append(f"element vertex {len(vertex)}")
    header += [f"property {ply_type[dtype]} {name}" for name, dtype in fields]
    header += [f"element face {len(model.faces)}", "property list uchar int vertex_indices", "end_header"]
    faces = np.zeros(len(model.faces), [("n", "u1"), ("index", "<i4", (3,))])
    faces["n"], faces["index"] = 3, model.faces
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + vertex.tobytes() + faces.tobytes())
    return path


def model_info(model: ObjectModel) -> ModelInfo:
    """models_info.json entry: diameter, bounding box and the symmetries the model carries."""
    lo, hi = model.vertices.min(0).astype(np.float64), model.vertices.max(0).astype(np.float64)
    return ModelInfo(model.diameter, lo, hi - lo, model.symmetries_discrete, model.symmetries_continuous)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_gray(path: Path, image: np.ndarray) -> None:
    """A uint16 depth image or a bool mask (as 0/255)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image.astype(np.uint8) * 255 if image.dtype == bool else image)


class SceneWriter:
    """Collects one scene's annotations image by image and writes its JSON files at the end."""

    def __init__(self, scene_dir: Path):
        self.dir = scene_dir
        self.scene_gt: dict[int, list[GtInstance]] = {}
        self.scene_gt_info: dict[int, list[GtInfo]] = {}
        self.scene_camera: dict[int, CameraInfo] = {}

    def add_image(self, im_id: int, rgb, depth, camera: CameraInfo, instances: list[GtInstance],
                  masks: list[np.ndarray], masks_visib: list[np.ndarray], infos: list[GtInfo]) -> None:
        name = f"{im_id:06d}"
        write_rgb(self.dir / "rgb" / f"{name}.png", rgb)
        write_gray(self.dir / "depth" / f"{name}.png", depth)
        for gt_id, (mask, visib) in enumerate(zip(masks, masks_visib)):
            write_gray(self.dir / "mask" / f"{name}_{gt_id:06d}.png", mask)
            write_gray(self.dir / "mask_visib" / f"{name}_{gt_id:06d}.png", visib)
        self.scene_gt[im_id] = instances
        self.scene_gt_info[im_id] = infos
        self.scene_camera[im_id] = camera

    def close(self) -> None:
        write_scene_camera(self.dir / "scene_camera.json", self.scene_camera)
        write_scene_gt(self.dir / "scene_gt.json", self.scene_gt)
        write_scene_gt_info(self.dir / "scene_gt_info.json", self.scene_gt_info)
