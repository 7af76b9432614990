"""Where genflow talks to the person at the terminal, and `-q/--quiet`, which silences it for scripts.

Progress bars, the timing summary and the notes of what was written go to stderr, so that stdout holds
only what a command prints as its result (eval's table). With quiet set, both consoles print nothing
and `note` neither: what is left is errors, each one line on stderr from `cli.main` or the log.
"""

from __future__ import annotations

import typer
from rich.console import Console

stderr = Console(stderr=True)
stdout = Console()


def set_quiet(quiet: bool) -> None:
    stderr.quiet = stdout.quiet = quiet


def quiet() -> bool:
    return stderr.quiet


def note(message: str, err: bool = True) -> None:
    """One line for the person running the command (what was written, how much); none when quiet."""
    if not quiet():
        typer.echo(message, err=err)


def warn(message: str) -> None:
    """A warning about the run as a whole, on one line of stderr however long (the log's lines wrap
    at the terminal's width), so that a script can find it; none when quiet."""
    note(f"genflow: warning: {message}")
