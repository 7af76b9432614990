"""Checks of the values that input files hold, shared by the readers of BOP files, detections and results.

A file written by another program may hold a string where a number belongs, a bool where an id
belongs (JSON's true is Python's 1), or a matrix that is no rotation; each check turns such a value
into an `InputError` that names the file and the entry (`where`), so that a user can find and fix it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

# How far R R^T may be from I, and det R from 1. LM-O's own ground truth is off by up to 0.0095 and
# 0.014 (lmo-dev's 150 poses), so 1e-3 would refuse it; a wrong matrix (zeros, 2R, a reflection) is
# off by 1 or more.
ROTATION_TOLERANCE = 0.05
# The largest translation component, mm, of a pose taken as one: 10 km, beyond any object a camera
# is asked to find (BOP's lie within 2.1 m). Past it a pose is a unit slip or garbage, and 1e300
# overflows the pose errors' squares and the renderer's projection into inf and NaN.
MAX_TRANSLATION_MM = 1e7
# The distance, mm, nearer than which nothing a camera sees lies: 10 mm is closer than any depth
# sensor measures, and a scene in metres reads at most a few tens. Depth whose largest reading, or
# poses whose largest z, is under it is in metres.
METRES_BELOW_MM = 10.0


def poses_in_metres(zs) -> str | None:
    """Why poses with these z (mm) must be in metres, or None: every one of them in front of the
    camera and nearer than METRES_BELOW_MM (one object so near could be a slip; all of them are a
    unit; a z at or behind the camera is another fault, said where it is checked)."""
    zs = np.asarray(list(zs), float)
    if len(zs) and zs.min() > 0 and zs.max() < METRES_BELOW_MM:
        return (f"every pose's z is under {METRES_BELOW_MM:g} mm (the largest {zs.max():g}): poses are in mm, "
                "these look like metres (multiply t by 1000)")
    return None


def is_int(v: Any) -> bool:
    """An integer, and not a bool (which Python counts as one)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """An int or a float, and not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def int_keyed(path: Path, data: Any, what: str) -> dict[int, Any]:
    """A JSON object keyed by integers (JSON keys are strings: "3" -> 3), `what` naming them (im_id)."""
    if not isinstance(data, dict):
        raise InputError(path, f"expected a JSON object keyed by {what}, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        if not re.fullmatch(r"-?\d+", key):
            raise InputError(path, f"key {key!r} is not an integer {what}")
        out[int(key)] = value
    return out


def required(path: Path, entry: Any, key: str, where: str) -> Any:
    """`entry[key]` of a JSON object that must have it."""
    if not isinstance(entry, dict):
        raise InputError(path, f"{where}: expected a JSON object, got {type(entry).__name__}")
    if key not in entry:
        raise InputError(path, f"{where}: missing key {key!r}")
    return entry[key]


def integer(path: Path, value: Any, key: str, where: str) -> int:
    if not is_int(value):
        raise InputError(path, f"{where}: {key!r} must be an integer, got {value!r}")
    return value


def number(path: Path, value: Any, key: str, where: str, finite: bool = False) -> float:
    """A number; with `finite`, NaN and infinities (which Python's JSON reader accepts) are refused too."""
    if not (is_number(value) and (not finite or math.isfinite(value))):
        raise InputError(path, f"{where}: {key!r} must be a {'finite ' if finite else ''}number, got {value!r}")
    return float(value)


def numbers(path: Path, value: Any, n: int, key: str, where: str) -> np.ndarray:
    """A list of n numbers as a float64 array."""
    if not isinstance(value, list) or len(value) != n or not all(is_number(v) for v in value):
        raise InputError(path, f"{where}: {key!r} must be a list of {n} numbers")
    return np.asarray(value, np.float64)


def box(path: Path, value: Any, key: str, where: str) -> tuple:
    """A box [x, y, w, h] of 4 numbers (pixels), as the file gives them (ints or floats)."""
    if not isinstance(value, list) or len(value) != 4 or not all(is_number(v) for v in value):
        raise InputError(path, f"{where}: {key!r} must be [x, y, w, h], got {value!r}")
    return tuple(value)


def rotation_problem(R: np.ndarray) -> str | None:
    """What makes a 3x3 matrix not a rotation (non-finite, not orthonormal or a reflection, beyond
    ROTATION_TOLERANCE), or None. A scaled or zero R renders and scores as something else entirely,
    so it is refused rather than refined or drawn."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    if not np.isfinite(R).all():
        return "R holds a non-finite number"
    off = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if off > ROTATION_TOLERANCE or abs(det - 1) > ROTATION_TOLERANCE:
        return f"R is not a rotation (R R^T differs from I by {off:.3g}, det {det:.3g}; a row-major rotation matrix is needed)"
    return None


def translation_problem(t: np.ndarray) -> str | None:
    """What makes a translation (mm) not one of an object in view (non-finite, or a component beyond
    MAX_TRANSLATION_MM), or None: either gives errors and renderings of inf and NaN."""
    t = np.asarray(t, np.float64).reshape(3)
    if not np.isfinite(t).all():
        return "t holds a non-finite number"
    if np.abs(t).max() > MAX_TRANSLATION_MM:
        return f"t ({' '.join(f'{v:g}' for v in t)}) lies beyond {MAX_TRANSLATION_MM:g} mm of the camera: t must be in mm"
    return None


def pose_problem(R: np.ndarray, t: np.ndarray) -> str | None:
    """What makes (R, t) not a pose (`rotation_problem`, then `translation_problem`), or None: the
    one check of every pose read, so that all readers refuse the same poses in the same words."""
    return rotation_problem(R) or translation_problem(t)
