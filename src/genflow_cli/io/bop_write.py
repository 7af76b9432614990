"""BOP dataset files written as the BOP toolkit writes them: `genflow synth` makes its datasets so.

Files have the layout of the toolkit's `inout.save_json` (one top-level entry per line, keys
sorted, floats as Python's shortest round-trip repr), so they match the toolkit's byte for byte and
read back through `bop.py` to what was written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .bop import CameraInfo, GtInfo, GtInstance, ModelInfo, Target
from .outputs import write_atomic


def save_bop_json(path: str | Path, content: Any) -> None:
    """Write JSON as the BOP toolkit's save_json: a dict one sorted key per line, a list one element
    per line, each value compact with sorted keys; no trailing newline. In one piece (`write_atomic`)."""
    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: kv[0])
        body = ",\n".join('  "{}": {}'.format(k, json.dumps(v, sort_keys=True)) for k, v in items)
        text = "{\n" + body + ("\n" if items else "") + "}"
    elif isinstance(content, list):
        body = ",\n".join("  {}".format(json.dumps(e, sort_keys=True)) for e in content)
        text = "[\n" + body + ("\n" if content else "") + "]"
    else:
        text = json.dumps(content, sort_keys=True)
    write_atomic(path, text)


def _flat(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a, np.float64).ravel()]


def camera_to_json(cam: CameraInfo) -> dict:
    """camera.json content of a CameraInfo (width and height required)."""
    if cam.width is None or cam.height is None:
        raise ValueError("camera.json needs width and height")
    out = {
        "cx": float(cam.K[0, 2]),
        "cy": float(cam.K[1, 2]),
        "depth_scale": float(cam.depth_scale),
        "fx": float(cam.K[0, 0]),
        "fy": float(cam.K[1, 1]),
        "height": int(cam.height),
        "width": int(cam.width),
    }
    return out


def write_camera(path: str | Path, cam: CameraInfo) -> None:
    save_bop_json(path, camera_to_json(cam))


def write_scene_camera(path: str | Path, scene_camera: Mapping[int, CameraInfo]) -> None:
    out = {}
    for im_id, cam in scene_camera.items():
        e: dict[str, Any] = {"cam_K": _flat(cam.K), "depth_scale": float(cam.depth_scale)}
        if cam.R_w2c is not None:
            e["cam_R_w2c"] = _flat(cam.R_w2c)
        if cam.t_w2c is not None:
            e["cam_t_w2c"] = _flat(cam.t_w2c)
        out[int(im_id)] = e
    save_bop_json(path, out)


def write_scene_gt(path: str | Path, scene_gt: Mapping[int, Sequence[GtInstance]]) -> None:
    out = {
        int(im_id): [{"cam_R_m2c": _flat(g.R), "cam_t_m2c": _flat(g.t), "obj_id": int(g.obj_id)} for g in gts]
        for im_id, gts in scene_gt.items()
    }
    save_bop_json(path, out)


def write_scene_gt_info(path: str | Path, scene_gt_info: Mapping[int, Sequence[GtInfo]]) -> None:
    out = {
        int(im_id): [
            {
                "bbox_obj": [int(v) for v in g.bbox_obj],
                "bbox_visib": [int(v) for v in g.bbox_visib],
                **{
                    key: int(getattr(g, key))
                    for key in ("px_count_all", "px_count_valid", "px_count_visib")
                    if getattr(g, key) is not None
                },
                "visib_fract": float(g.visib_fract),
            }
            for g in infos
        ]
        for im_id, infos in scene_gt_info.items()
    }
    save_bop_json(path, out)


def write_models_info(path: str | Path, models_info: Mapping[int, ModelInfo]) -> None:
    out = {}
    for obj_id, m in models_info.items():
        e: dict[str, Any] = {"diameter": float(m.diameter)}
        for i, a in enumerate("xyz"):
            e[f"min_{a}"] = float(m.min_xyz[i])
            e[f"size_{a}"] = float(m.size_xyz[i])
        if len(m.symmetries_discrete):
            e["symmetries_discrete"] = [_flat(s) for s in m.symmetries_discrete]
        if m.symmetries_continuous:
            e["symmetries_continuous"] = [
                {"axis": _flat(s["axis"]), "offset": _flat(s.get("offset", [0, 0, 0]))}
                for s in m.symmetries_continuous
            ]
        out[int(obj_id)] = e
    save_bop_json(path, out)


def write_targets(path: str | Path, targets: Iterable[Target]) -> None:
    """BOP'19 entries where obj_id is set, BOP'24 ({im_id, scene_id}) where it is None."""
    out = []
    for t in targets:
        e: dict[str, Any] = {"im_id": int(t.im_id), "scene_id": int(t.scene_id)}
        if t.obj_id is not None:
            e["obj_id"] = int(t.obj_id)
            e["inst_count"] = int(t.inst_count if t.inst_count is not None else 1)
        out.append(e)
    save_bop_json(path, out)
