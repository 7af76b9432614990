"""Output paths checked before the work starts, and whole files written so that none is ever half there.

A run that computes for an hour and then finds its output folder unwritable, or that writes its
results over the detections it reads, loses the hour or the input. So every output path is checked
first (`check_output_file`, `check_output_folder`): not a folder where a file is wanted, its parent a
folder that can be written, and not one of the run's inputs (compared as files, so that a symlink or
another spelling of the same path is caught too). Whole files (`write_atomic`, or `write_atomic_with`
for a writer that streams) go to a temporary name beside the target and are renamed onto it when
complete: a crash, a full disk or Ctrl-C leaves the previous file or the complete new one, never a
part, and no temporary.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable, Iterable, Mapping

from ..errors import InputError

Inputs = Mapping[str, Iterable["str | Path | None"]]  # what each group of input files is, for the message


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino


def check_not_input(path: str | Path, inputs: Inputs) -> None:
    """InputError if `path` is (the same file as) one of `inputs`."""
    path = Path(path)
    me = _identity(path)
    if me is None:
        return  # not there yet, so not an input
    for role, paths in inputs.items():
        for p in paths:
            if p is not None and _identity(Path(p)) == me:
                raise InputError(path, f"is {role} of this run; an output never overwrites an input: write elsewhere")


def check_outside(folder: str | Path, input_folders: Iterable["str | Path | None"], datasets: Iterable["str | Path | None"] = (),
                  option: str = "--viz") -> None:
    """InputError if the output folder `folder` is one of `input_folders` (those whose files a run
    lists or reads by name: images, depth images, meshes), where its files would be taken for inputs
    on the next run or overwrite one of the same name, or lies within one of `datasets` (a BOP
    dataset or scene, whose masks are named as the pictures are)."""
    here = Path(folder).resolve()
    for given, within in [*((f, False) for f in input_folders), *((d, True) for d in datasets)]:
        if given is None or not Path(given).is_dir():
            continue
        inputs = Path(given).resolve()
        if here == inputs:
            raise InputError(folder, f"is a folder of this run's inputs: its files could be overwritten or taken for inputs; "
                                     f"give {option} a folder of its own")
        if within and inputs in here.parents:
            raise InputError(folder, f"is inside {given}, a BOP dataset or scene this run reads, whose files are named as "
                                     f"the pictures are; give {option} a folder outside it")


def scene_folder(camera_file: str | Path | None, image: str | Path | None) -> Path | None:
    """The BOP scene folder a run reads from, or None: that of a scene_camera.json above the image
    (or image folder), whose rgb/, depth/ and mask_visib/ hold files named as a run's pictures."""
    if camera_file is None or image is None or Path(camera_file).name != "scene_camera.json":
        return None
    scene = Path(camera_file).parent
    return scene if scene.resolve() in Path(image).resolve().parents else None


def _probe(folder: Path) -> None:
    """Write and remove a file in `folder`: the one check of writability that permissions, read-only
    mounts and quotas cannot fool."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(folder, f"cannot write here: {exc.strerror or exc}") from None


def check_output_folder(folder: str | Path) -> Path:
    """A folder that outputs will be written into: made if absent, and writable."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, "is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(folder, "cannot make this folder: a part of its path is a file") from None
    except OSError as exc:
        raise InputError(folder, f"cannot make this folder: {exc.strerror or exc}") from None
    _probe(folder)
    return folder


def check_output_file(path: str | Path, inputs: Inputs | None = None, suffixes: tuple[str, ...] | None = None) -> Path:
    """A file that will be written: not a folder nor a device, not an input, with a known suffix
    (when `suffixes` are given), in a folder that exists (made if absent) and can be written."""
    path = Path(path)
    if path.is_dir():  # first: a folder's name would have the wrong suffix too, and this says why
        raise InputError(path, "is a folder: give a file name")
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise InputError(path, f"output needs a file name ending in {' or '.join(suffixes)}")
    if path.exists() and not path.is_file():
        raise InputError(path, "is not a regular file")
    check_not_input(path, inputs or {})
    check_output_folder(path.parent)
    return path


def new_file_mode(path: Path) -> int:
    """The permissions a file written in place would get: the old file's, else 0666 less the umask
    (a temporary file is made 0600, and renaming it would keep that)."""
    try:
        return path.stat().st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write a whole file (`write_atomic_with`) that holds `data`."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    return write_atomic_with(path, lambda f: f.write(data))


def write_atomic_with(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Write a whole file by `write(f)` (for a writer that streams, such as torch.save): to a
    temporary name beside `path` (its folder made if absent), synced, then renamed onto it. Any
    failure (a full disk, a path through a file) is an InputError naming `path`, which is left as it
    was; the temporary goes however the write ends (Ctrl-C included), so none is ever left behind."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, new_file_mode(path))
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise InputError(path, f"cannot write: {exc.strerror or exc} (the file is left as it was)") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path
