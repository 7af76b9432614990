"""Results as JSON, for users outside BOP: one record per pose, with the pose as a 4x4 matrix and as
a quaternion, and the image file and detection it came from (`--format json`).

    [
    {"file_name": "000003.png", "scene_id": 2, "im_id": 3, "obj_id": 1, "detection": 0, "score": 0.93,
     "matrix": [[r11, r12, r13, tx], [r21, r22, r23, ty], [r31, r32, r33, tz], [0, 0, 0, 1]],
     "quaternion_wxyz": [w, x, y, z], "t": [tx, ty, tz], "time": 1.52}
    ]

The pose maps model to camera (OpenCV axes), row-major, in mm, as in the BOP CSV; the quaternion is
its rotation, scalar first, with w >= 0. `detection` is the 0-based index of the entry in the
detections file that the pose was made from (null where there was none, as for `refine`). Numbers
are written in full (shortest round-trip form), so the file holds exactly the CSV's poses. A run
writes the file as it writes the CSV (`streaming.ResultsWriter`), never half of it.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..geometry.poses import pose_matrix
from .results import PoseEstimate

FORMATS = ("csv", "json")
FORMAT = "csv"  # BOP's, which `genflow eval`, `refine --init` and the BOP toolkit read
FORMAT_HELP = ("Output format: csv (the BOP results CSV) or json (a list of records: file_name, scene_id, im_id, obj_id, "
               "detection index, score, 4x4 matrix in mm, quaternion_wxyz (w, x, y, z), t in mm, time).")


def pose_fields(R: np.ndarray, t: np.ndarray) -> dict:
    """The pose's JSON fields: `matrix` (4x4, row-major, mm), `quaternion_wxyz` and `t` (mm)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    matrix = pose_matrix(R, t)
    x, y, z, w = Rotation.from_matrix(R).as_quat(canonical=True)  # scipy's order is scalar last
    return {"matrix": matrix.tolist(), "quaternion_wxyz": [float(w), float(x), float(y), float(z)], "t": t.tolist()}


def pose_record(row: PoseEstimate, file_name: str) -> dict:
    """One row of the results as its JSON record."""
    return {"file_name": file_name, "scene_id": row.scene_id, "im_id": row.im_id, "obj_id": row.obj_id,
            "detection": row.detection, "score": row.score, **pose_fields(row.R, row.t), "time": row.time}


class JsonLayout:
    """The JSON list laid out for `ResultsWriter`: "[", the records one per line with commas
    between them, "]". `file_names`: each (scene_id, im_id)'s image file name."""

    header = b"["
    footer = b"\n]\n"

    def __init__(self, file_names: dict[tuple[int, int], str]):
        self.file_names = file_names

    def image(self, rows: list[PoseEstimate], first: bool) -> bytes:
        records = [json.dumps(pose_record(r, self.file_names[(r.scene_id, r.im_id)])) for r in rows]
        return "".join(("\n" if first and k == 0 else ",\n") + text for k, text in enumerate(records)).encode()


def check_format(fmt: str) -> None:
    """--format is one of FORMATS (one line, before any work, as every option)."""
    if fmt not in FORMATS:
        raise InputError(None, f"--format must be {' or '.join(FORMATS)}, got {fmt!r}")
