"""The error types that the CLI turns into one line: `InputError` (exit code 2) and `Interrupted` (130).

Anything a user can get wrong (a missing file, malformed JSON, an unknown obj_id, an image of the
wrong size, an output that cannot be written) raises `InputError` naming the file and the problem, so
that no traceback reaches them.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input: `path` is the file (or folder) at fault, `message` what is wrong with it."""

    def __init__(self, path: str | Path | None, message: str):
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class Interrupted(BaseException):
    """Ctrl-C (SIGINT) once it has left a command: the CLI's command group turns the KeyboardInterrupt
    into this, with its message (what the run kept), so that Typer, which would swallow a
    KeyboardInterrupt, lets it through to `cli.main`."""
