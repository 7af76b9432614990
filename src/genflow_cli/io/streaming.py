"""Results CSVs written while a run goes on, one image at a time, so that nothing written is lost.

Each image's rows are committed together: one write, flushed and synced, so a crash, a kill or a
full disk never leaves part of an image behind as if it were whole (a failed write is cut back to the
last whole image).

- `ResultsWriter` (`estimate`, `refine`, and `bop-csv --format json`) makes a new file, the BOP CSV
  or, with another `layout` (`poses_json.JsonLayout`), JSON. The rows go to ``OUT.XXXX.partial``
  beside it, and only the finished run renames that onto OUT: an interrupted or failed run leaves
  the previous OUT as it was, and the images it did in the partial file.
- `ResumableWriter` (`bop-csv`) grows one file over several runs. After each image's rows it appends
  ``scene_id im_id rows bytes`` to a journal beside the CSV (``OUT.journal``); a rerun trusts exactly
  the images the journal lists, cuts off whatever a crash left after them, and does the rest. The
  journal is also the run's lock (flock, released by the system however the process ends): a second
  run on the same file is refused instead of interleaving its rows with the first one's. It writes
  the CSV only: its recovery reads the file back row by row.
"""

from __future__ import annotations

import fcntl
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .outputs import new_file_mode
from .results import RESULTS_HEADER, PoseEstimate, parse_result_line, results_text

log = logging.getLogger("genflow")

HEADER = (RESULTS_HEADER + "\n").encode()
JOURNAL_SUFFIX = ".journal"


class CsvLayout:
    """How a results file is laid out in bytes: the BOP CSV, its header, then each image's lines.
    `first`: no row is in the file yet (a layout with separators between rows needs to know)."""

    header = HEADER
    footer = b""

    def image(self, rows: list[PoseEstimate], first: bool) -> bytes:
        return results_text(rows).encode()


CSV = CsvLayout()


def _check_image(rows: list[PoseEstimate], key: tuple[int, int]) -> None:
    if any((r.scene_id, r.im_id) != key for r in rows):
        raise ValueError(f"a commit holds the rows of image {key} only")


def _open(path: Path, mode: str):
    """The file unbuffered: a write that fails leaves nothing queued that a later flush could add."""
    try:
        return open(path, mode, buffering=0)
    except OSError as exc:
        raise InputError(path, f"cannot write: {exc.strerror or exc}") from None


class _Appender:
    """An open file that grows by whole commits: a write that fails is cut back to the last one."""

    def __init__(self, f, path: Path, size: int):
        self._f, self.path = f, path
        self.cut_to(size)

    def append(self, data: bytes, why: str) -> None:
        size = self.size
        try:
            rest = memoryview(data)
            while rest:
                rest = rest[self._f.write(rest):]
            os.fsync(self._f.fileno())
        except OSError as exc:
            self.cut_to(size)
            raise InputError(self.path, f"cannot write: {exc.strerror or exc}; {why}") from None
        except BaseException:  # Ctrl-C halfway: the file holds whole commits only
            self.cut_to(size)
            raise
        self.size += len(data)

    def cut_to(self, size: int) -> None:
        self.size = size
        try:
            self._f.seek(size)
            self._f.truncate()
        except OSError:
            pass  # shut as it is: the journal, or the rename that never happens, decides what counts

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            pass  # every commit was synced when it was made


class ResultsWriter:
    """A new results file, written image by image to a partial file and renamed onto `path` when
    the context manager's block ends without an exception; after one, the partial file stays if it
    holds any image's rows (closed by the layout's footer, so that it reads), and `kept()` says where."""

    def __init__(self, path: str | Path, layout=CSV):
        self.path = Path(path)
        self.layout = layout
        self.images = self.rows = 0
        self.done: set[tuple[int, int]] = set()  # a new file has none yet
        try:
            fd, partial = tempfile.mkstemp(dir=self.path.parent, prefix=f"{self.path.name}.", suffix=".partial")
            f = os.fdopen(fd, "r+b", buffering=0)
        except OSError as exc:
            raise InputError(self.path, f"cannot write beside it: {exc.strerror or exc}") from None
        self.partial = Path(partial)
        self._out = _Appender(f, self.partial, 0)
        try:
            self._out.append(layout.header, f"{self.path} is left as it was")
        except InputError:
            self._out.close()
            self.partial.unlink()
            raise

    def commit(self, rows: list[PoseEstimate], key: tuple[int, int]) -> None:
        """Add one image's rows, all at once (none is fine)."""
        _check_image(rows, key)
        self._out.append(self.layout.image(rows, first=self.rows == 0), self.kept())
        self.images += 1
        self.rows += len(rows)

    def kept(self) -> str:
        """Where the work is if the run stops now."""
        if self.images == 0:
            return f"{self.path} is left as it was"
        return f"{self.path} is left as it was; the {self.images} images done are in {self.partial}"

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is not None:
            if self.images:
                try:
                    self._out.append(self.layout.footer, self.kept())
                except InputError:
                    pass  # the error that ended the run is the one to report
            self._out.close()
            if self.images == 0:
                self.partial.unlink(missing_ok=True)
            return
        try:
            self._out.append(self.layout.footer, self.kept())
        finally:
            self._out.close()
        try:
            os.chmod(self.partial, new_file_mode(self.path))
            os.replace(self.partial, self.path)
        except OSError as exc:
            raise InputError(self.path, f"cannot write: {exc.strerror or exc}; {self.kept()}") from None


@dataclass(frozen=True)
class _Entry:
    """A journal line: an image done, its number of rows, and the CSV's size once they were in."""

    scene_id: int
    im_id: int
    rows: int
    end: int


class ResumableWriter:
    """A results CSV that a rerun resumes: `done` holds the images it already has in full."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.journal_path = self.path.with_name(self.path.name + JOURNAL_SUFFIX)
        new_journal = not self.journal_path.exists()
        journal = _open(self.journal_path, "a+b")
        try:
            fcntl.flock(journal, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            journal.close()
            raise InputError(self.path, f"another genflow run is writing this file ({self.journal_path.name} is locked): "
                                        "wait for it to end, or give another --out-dir") from None
        try:
            entries, journal_size = self._read_journal(journal)
            entries, csv_size, rewrite = self._recover(entries)
            self._journal = _Appender(journal, self.journal_path, 0 if rewrite else journal_size)
            if rewrite:
                self._journal.append("".join(f"{e.scene_id} {e.im_id} {e.rows} {e.end}\n" for e in entries).encode(),
                                     "nothing was changed")
            self._csv = _Appender(_open(self.path, "r+b"), self.path, csv_size)
            if csv_size == 0:
                self._csv.append(HEADER, "nothing was written")
        except BaseException:
            if new_journal and self.journal_path.stat().st_size == 0:
                self.journal_path.unlink()  # refused before anything was done: leave no trace
            journal.close()
            raise
        self.done = {(e.scene_id, e.im_id) for e in entries}
        self.images = len(self.done)

    def _read_journal(self, journal) -> tuple[list[_Entry], int]:
        """The journal's complete lines (a last line cut by a crash is not one) and their size."""
        journal.seek(0)
        raw = journal.read()
        complete = raw[: raw.rfind(b"\n") + 1]
        entries = []
        for n, line in enumerate(complete.decode("utf-8", "replace").splitlines(), start=1):
            fields = line.split()
            if len(fields) != 4 or not all(f.isdigit() for f in fields):
                raise InputError(self.journal_path, f"line {n}: expected 'scene_id im_id rows bytes', got {line[:60]!r} "
                                                    "(genflow's record of the images done; delete it and the CSV to start afresh)")
            entries.append(_Entry(*map(int, fields)))
        return entries, len(complete)

    def _complete_rows(self, raw: bytes) -> tuple[list[tuple[PoseEstimate, int]], int]:
        """The rows of the CSV's newline-ended lines, each with the CSV's size up to its end, and
        the header's size. The header must be BOP's: another file is not ours to append to."""
        lines = raw.split(b"\n")[:-1]  # what follows the last newline is not a whole line
        first = lines[0].decode("utf-8", "replace").strip() if lines else ""
        if first != RESULTS_HEADER:
            raise InputError(self.path, f"line 1: not a results CSV (the header must be {RESULTS_HEADER!r}); "
                                        "give another --out-dir or move it away")
        rows, offset = [], len(lines[0]) + 1
        for n, line in enumerate(lines[1:], start=2):
            offset += len(line) + 1
            try:
                text = line.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InputError(self.path, f"line {n}: cannot read: {exc}") from None
            if text.strip():
                rows.append((parse_result_line(text, self.path, n), offset))
        return rows, len(lines[0]) + 1

    def _recover(self, entries: list[_Entry]) -> tuple[list[_Entry], int, bool]:
        """The images the CSV holds in full, the CSV's size with just those (what a crash left after
        them is cut off), and whether the journal must be written anew. A CSV without a journal
        (from an older genflow or another program) keeps all its images but the last, which is done
        again, as it may have been cut short."""
        raw = self.path.read_bytes() if self.path.is_file() else b""
        if not raw.strip() or HEADER.startswith(raw):
            _open(self.path, "wb").close()
            return [], 0, bool(entries)
        if entries:
            end = entries[-1].end
            if len(raw) < end:
                raise InputError(self.path, f"is shorter ({len(raw)} bytes) than its journal {self.journal_path.name} records "
                                            f"({end} bytes): it was changed by hand; move both away to start afresh")
            rows, _ = self._complete_rows(raw[:end])
            at = 0
            for e in entries:
                mine = rows[at:at + e.rows]
                if len(mine) != e.rows or any((r.scene_id, r.im_id) != (e.scene_id, e.im_id) for r, _ in mine):
                    raise InputError(self.path, f"does not hold the rows its journal {self.journal_path.name} records for "
                                                f"scene {e.scene_id} image {e.im_id}: it was changed by hand; move both away to start afresh")
                at += e.rows
            if len(raw) > end:
                log.warning("%s: cut off %d bytes after its last whole image (a run stopped in the middle of an image, "
                            "which is done again)", self.path, len(raw) - end)
            return entries, end, False
        rows, end = self._complete_rows(raw)
        if not rows:
            return [], end, False
        last = (rows[-1][0].scene_id, rows[-1][0].im_id)
        kept = len(rows)
        while kept and (rows[kept - 1][0].scene_id, rows[kept - 1][0].im_id) == last:
            kept -= 1
        entries = []
        for row, offset in rows[:kept]:
            key = (row.scene_id, row.im_id)
            count = entries.pop().rows + 1 if entries and (entries[-1].scene_id, entries[-1].im_id) == key else 1
            entries.append(_Entry(*key, count, offset))
        log.warning("%s has no journal beside it: keeping its %d images but the last, scene %d image %d, which is done "
                    "again in case it was cut short", self.path, len({(e.scene_id, e.im_id) for e in entries}), *last)
        return entries, entries[-1].end if entries else end, True

    def commit(self, rows: list[PoseEstimate], key: tuple[int, int]) -> None:
        """Add one image's rows, all at once (none is fine: the image is done too)."""
        why = f"the {self.images} images done before are kept in {self.path}; run the same command again to go on"
        before = self._csv.size
        _check_image(rows, key)
        self._csv.append(CSV.image(rows, first=False), why)
        try:
            self._journal.append(f"{key[0]} {key[1]} {len(rows)} {self._csv.size}\n".encode(), why)
        except BaseException:  # the journal does not list the image, so the CSV must not hold it
            self._csv.cut_to(before)
            raise
        self.done.add(key)
        self.images += 1

    def kept(self) -> str:
        return f"the {self.images} images done are in {self.path}; run the same command again to go on"

    def __enter__(self) -> "ResumableWriter":
        return self

    def __exit__(self, *_) -> None:
        self._csv.close()
        self._journal.close()  # and with it the lock
