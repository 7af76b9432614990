"""BOP results CSV (the challenge submission format), read and written as the BOP toolkit does.

As `inout.save_bop_results` / `load_bop_results`::

    scene_id,im_id,obj_id,score,R,t,time
    2,3,1,0.93,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,1.52

R is the row-major model-to-camera rotation, t in mm, time in seconds for the whole image (the same
on every row of one image; -1 when unknown). File name: ``METHOD_DATASET-SPLIT.csv``.

Reading checks what the toolkit takes on trust (finite numbers, R a rotation); `write_results`
writes a whole file in one piece; a run writes its CSV image by image through `streaming.py`.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import InputError
from ..geometry.poses import pose_matrix
from .bop import ArrayEq
from .jsonfile import read_text
from .outputs import write_atomic
from .validate import pose_problem, poses_in_metres

log = logging.getLogger("genflow")

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass(eq=False)
class PoseEstimate(ArrayEq):
    """One row of a BOP results CSV: R (3, 3) model-to-camera, t (3,) mm, time in s (-1 unknown).
    `detection`: the index in the detections file of the detection the pose was made from (None if
    none), which the JSON results carry and the CSV, BOP's format, does not; equality leaves it out."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0
    detection: int | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        self.scene_id, self.im_id, self.obj_id = int(self.scene_id), int(self.im_id), int(self.obj_id)
        self.score = float(self.score)
        self.time = -1.0 if self.time is None else float(self.time)
        self.R = np.asarray(self.R, np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, np.float64).reshape(3)

    @property
    def pose(self) -> np.ndarray:
        """The 4x4 model-to-camera matrix."""
        return pose_matrix(self.R, self.t)


def _fmt(x: float) -> str:
    """A float as the toolkit writes it: str() of a Python float (shortest round-trip repr)."""
    return str(float(x))


def format_result_line(est: PoseEstimate) -> str:
    """One CSV row (without newline) exactly as bop_toolkit's save_bop_results writes it."""
    time = est.time
    time_s = "-1" if time is None or (float(time) < 0) else _fmt(time)
    return "{},{},{},{},{},{},{}".format(
        int(est.scene_id),
        int(est.im_id),
        int(est.obj_id),
        _fmt(est.score),
        " ".join(_fmt(v) for v in np.asarray(est.R, np.float64).ravel()),
        " ".join(_fmt(v) for v in np.asarray(est.t, np.float64).ravel()),
        time_s,
    )


def parse_result_line(line: str, path: str | Path | None = None, line_no: int | None = None) -> PoseEstimate:
    """Parse one CSV row as bop_toolkit's load_bop_results does, and check what the toolkit takes on
    trust: every number finite and R a rotation. InputError naming the line if bad."""
    where = f"line {line_no}" if line_no is not None else "line"
    elems = line.split(",")
    if len(elems) != 7:
        raise InputError(path, f"{where}: expected 7 comma-separated fields ({RESULTS_HEADER}), got {len(elems)}")
    names = ("scene_id", "im_id", "obj_id")
    ints = []
    for name, e in zip(names, elems[:3]):
        try:
            ints.append(int(e))
        except ValueError:
            raise InputError(path, f"{where}: {name} {e.strip()!r} is not an integer") from None
    try:
        score = float(elems[3])
    except ValueError:
        raise InputError(path, f"{where}: score {elems[3].strip()!r} is not a number") from None
    try:
        R = [float(v) for v in elems[4].split()]
        t = [float(v) for v in elems[5].split()]
    except ValueError:
        raise InputError(path, f"{where}: R and t must be space-separated numbers") from None
    if len(R) != 9:
        raise InputError(path, f"{where}: R must have 9 numbers (row-major 3x3), has {len(R)}")
    if len(t) != 3:
        raise InputError(path, f"{where}: t must have 3 numbers (mm), has {len(t)}")
    try:
        time = float(elems[6])
    except ValueError:
        raise InputError(path, f"{where}: time {elems[6].strip()!r} is not a number") from None
    problem = pose_problem(np.array(R), np.array(t))
    if problem is None and not (np.isfinite(score) and np.isfinite(time)):
        problem = "score and time must be finite"
    if problem is not None:
        raise InputError(path, f"{where}: {problem}")
    return PoseEstimate(ints[0], ints[1], ints[2], score, np.array(R).reshape(3, 3), np.array(t), time)


def _iter_result_lines(path: Path, text: str) -> Iterator[tuple[int, str]]:
    for line_no, line in enumerate(text.splitlines(), start=1):
        if line_no == 1 and RESULTS_HEADER in line:
            continue
        if line_no == 1 and line.strip() and not line.split(",")[0].strip().lstrip("-").isdigit():
            # a first line that is not a row is a header, and the toolkit skips only its own
            raise InputError(path, f"line 1: the header must be {RESULTS_HEADER!r}, got {line.strip()[:80]!r}")
        if not line.strip():
            continue  # the toolkit's writer never leaves blank lines; a trailing one is harmless
        yield line_no, line


def read_result_rows(path: str | Path, in_front: bool = False) -> list[tuple[int, PoseEstimate]]:
    """(line number, row) of a BOP results CSV (header optional, as for the toolkit); a bad line is
    an InputError with its number. `in_front`: every t must also have z > 0 (poses to refine or
    draw: an object at or behind the camera projects to nothing), and not all be in metres
    (`poses_in_metres`), which results to score only get a warning for."""
    path = Path(path)
    text = read_text(path, missing="results file not found")
    rows = [(n, parse_result_line(line, path, n)) for n, line in _iter_result_lines(path, text)]
    for n, row in rows:
        if in_front and row.t[2] <= 0:
            raise InputError(path, f"line {n}: t's z is {row.t[2]:g} mm: the object must be in front of the camera (z > 0)")
    metres = poses_in_metres(row.t[2] for _, row in rows)
    if metres is not None and in_front:
        raise InputError(path, metres)
    if metres is not None:  # results to score: they score 0, and this says why
        log.warning("%s: %s", path, metres)
    return rows


def read_results(path: str | Path) -> list[PoseEstimate]:
    """A BOP results CSV (header optional, as for the toolkit). Bad line -> InputError with its number."""
    return [row for _, row in read_result_rows(path)]


def results_text(estimates: Iterable[PoseEstimate]) -> str:
    """The lines of `estimates` as the CSV holds them (newline-terminated, no header)."""
    return "".join(format_result_line(est) + "\n" for est in estimates)


def write_results(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write a whole results CSV (header + one row per estimate, newline-terminated) in one piece:
    a crash leaves the previous file or the complete new one."""
    estimates = list(estimates)
    check_consistent_times(estimates, path)
    write_atomic(path, RESULTS_HEADER + "\n" + results_text(estimates))


def check_consistent_times(estimates: Iterable[PoseEstimate], path: str | Path | None = None) -> None:
    """BOP's rule: all rows of one image carry the same time (within 1 ms), or -1 if unknown."""
    times: dict[tuple[int, int], float] = {}
    for est in estimates:
        if est.time < 0:
            continue
        key = (est.scene_id, est.im_id)
        if key in times and abs(times[key] - est.time) > 0.001:
            raise InputError(path, f"scene {key[0]} image {key[1]}: rows carry different times")
        times.setdefault(key, est.time)


_NAME_PART = re.compile(r"^[A-Za-z0-9]+$")
_METHOD = re.compile(r"^[A-Za-z0-9][A-Za-z0-9-]*$")


def results_filename(method: str, dataset: str, split: str = "test", split_type: str | None = None) -> str:
    """``METHOD_DATASET-SPLIT[-SPLITTYPE].csv`` as BOP requires. METHOD may hold letters, digits and
    hyphens, never an underscore (BOP splits the name at the first one); InputError otherwise."""
    if not _METHOD.match(method or ""):
        why = "must not contain underscores" if "_" in (method or "") else "must be letters, digits and hyphens"
        raise InputError(None, f"method name {method!r} {why} (BOP result files are METHOD_DATASET-SPLIT.csv)")
    for what, part in (("dataset", dataset), ("split", split)) + ((("split type", split_type),) if split_type else ()):
        if not _NAME_PART.match(part or ""):
            raise InputError(None, f"{what} name {part!r} must be letters and digits only")
    name = f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "")
    return name + ".csv"


def parse_results_filename(path: str | Path) -> tuple[str, str, str, str | None]:
    """(method, dataset, split, split_type) of ``METHOD_DATASET-SPLIT[-TYPE][_ID].csv``."""
    name = Path(path).name.split(".")[0]
    parts = name.split("_")
    ds = parts[1].split("-") if len(parts) > 1 else []
    if len(ds) < 2 or not parts[0]:
        raise InputError(path, "results file name must be METHOD_DATASET-SPLIT.csv")
    return parts[0], ds[0], ds[1], (ds[2] if len(ds) > 2 else None)
