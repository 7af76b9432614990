"""Running the `genflow` command as a user does, and checking its one-line errors."""

from __future__ import annotations

import subprocess
import sys


def genflow(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "genflow_cli", *map(str, args)], capture_output=True, text=True)


def assert_one_line_error(result: subprocess.CompletedProcess, *words: str) -> None:
    """Exit code 2, no traceback, one line on stderr that holds every word."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def damage_png_pixels(path) -> None:
    """Garble the compressed pixels of a PNG but keep its chunks' checksums right: the file looks
    whole (size and structure check out), and only decoding it fails, as when its turn comes."""
    import struct
    import zlib

    data = bytearray(open(path, "rb").read())
    at = 8
    while data[at + 4:at + 8] != b"IDAT":
        at += 12 + struct.unpack(">I", data[at:at + 4])[0]
    n = struct.unpack(">I", data[at:at + 4])[0]
    data[at + 8 + n // 2:at + 8 + n // 2 + 64] = bytes(range(64))
    data[at + 8 + n:at + 12 + n] = struct.pack(">I", zlib.crc32(bytes(data[at + 4:at + 8 + n])))
    open(path, "wb").write(bytes(data))
