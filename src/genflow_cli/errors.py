"""The error types that the CLI turns into one line: `InputError` (exit code 2) and `Interrupted` (130).

Anything a user can get wrong (a missing file, malformed JSON, an unknown obj_id, an image of the
wrong size, an output that cannot be written) raises `InputError` naming the file and the problem, so
that no traceback reaches them.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger("genflow")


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


def none_can_run(path: str | Path, faults: list[InputError | None], what: str) -> None:
    """A run none of whose items (`what`: images, frames) can be run fails before it starts: with
    the item's own line where the run has one, else with a line after each item's. `faults`: each
    item's, None where it can run."""
    if not faults or any(fault is None for fault in faults):
        return
    if len(faults) == 1:
        raise faults[0]
    for fault in faults:
        log.error("%s", fault)
    raise InputError(path, f"none of the {len(faults)} {what} can be run (the lines above say why)")
