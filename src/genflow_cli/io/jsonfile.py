"""Reading text and JSON files so that every failure names the file (and a syntax error its position)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from ..errors import InputError
from .outputs import write_atomic


def read_text(path: str | Path, missing: str = "file not found") -> str:
    """A UTF-8 text file (a byte-order mark is dropped; `.gz` files are unpacked), or InputError
    (a device or a pipe, /dev/null say, is there but is no file to read)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a folder, not a file")
    if not path.exists():
        raise InputError(path, missing)
    if not path.is_file():
        raise InputError(path, "is not a regular file (a device or a pipe): give a file")
    try:
        raw = path.read_bytes()
        if path.name.endswith(".gz"):
            raw = gzip.decompress(raw)
        return raw.decode("utf-8-sig")
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; a missing file or bad syntax raises `InputError` with line and column."""
    path = Path(path)
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON the way BOP files look (indented, keys as given), in one piece (`write_atomic`)."""
    write_atomic(path, json.dumps(data, indent=2) + "\n")
