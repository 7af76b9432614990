"""What genflow derives from a user's files once and keeps for later runs: arrays in .npz files of a
cache folder, $GENFLOW_<KIND> or else ~/.cache/genflow/<kind>.

A file is read whole or not at all (missing, cut short, another version's: the caller makes it
again), and written whole or not at all (to a temporary name, then renamed), so that runs side by
side may share a folder; a folder that cannot be written only costs the next run the work.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np


def cache_folder(env: str, kind: str) -> Path:
    configured = os.environ.get(env)
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "genflow" / kind


def read_arrays(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file, or None where there is none to read."""
    try:
        with np.load(path) as cached:
            return {name: cached[name] for name in cached.files}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error):
        return None


def write_arrays(path: Path, **arrays: np.ndarray) -> None:
    partial = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f"{path.stem}.", suffix=".partial", delete=False) as f:
            partial = Path(f.name)
            np.savez_compressed(f, **arrays)
        os.chmod(partial, 0o644)  # a shared cache folder serves every user
        os.replace(partial, path)  # whole or not at all, whoever else writes it
    except OSError:
        if partial is not None:
            partial.unlink(missing_ok=True)
