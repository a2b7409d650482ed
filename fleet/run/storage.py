"""The recorder's files on disk: whole rows only, free space checked, a full disk named.

Where it sits: under the recorder (fleet/run/recorder.py ``RunRecorder``), which writes trace.csv,
timing.csv and events.csv through a :class:`RowFile` each and metrics.json with
:func:`write_whole`; fleet/run/folder.py reads them back.

A :class:`RowFile` keeps the rows written since its last :meth:`RowFile.flush` in memory and puts
them in the file with ``os.write`` on the raw descriptor, never through a buffer that flushes at
an arbitrary byte: a row is in the file whole or not at all. If the device refuses part of a flush
(ENOSPC, EDQUOT, EFBIG, EIO), the file is cut back to the end of its last complete row and
:class:`StorageError` says why, naming the file; every complete row stays. Before each flush the
free space of the device is checked against what the flush needs plus :func:`reserve_bytes` (room
for metrics.json and the last rows), so a filling disk stops the run while there is still room to
say how far it got. The header is written when the file is made, so a run stopped at any moment
leaves at least the header.
"""

from __future__ import annotations

import bisect
import contextlib
import csv
import errno
import io
import itertools
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

STORAGE_EXIT_CODE = 5  # the recorder's exit code when it cannot write the run folder (a cause, not a consequence)
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS})
FLUSH_BYTES = 1 << 20  # rows kept in memory before a flush is forced, whatever the time


class StorageError(Exception):
    """The run folder cannot take more: ``strerror`` (the system's words, e.g. "No space left on
    device") and ``path`` (the file); ``rows_kept``: the complete rows that file holds."""

    def __init__(self, code: int, path: Path, *, rows_kept: int | None = None, detail: str = "") -> None:
        self.errno, self.path, self.rows_kept = code, Path(path), rows_kept
        self.strerror = os.strerror(code)
        super().__init__(f"{self.strerror} ({path})" + (f": {detail}" if detail else ""))


def free_bytes(folder: Path) -> int:
    """Bytes an unprivileged writer may still put on ``folder``'s device (``statvfs`` f_bavail)."""
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def reserve_bytes(n_vehicles: int) -> int:
    """What the end of a run needs on the device after the last periodic flush: metrics.json
    (~2 KB a vehicle, ~150 B a directed link) and the rows still in memory, with room to spare."""
    return 64 * 1024 + 8 * 1024 * n_vehicles + 256 * n_vehicles * n_vehicles


class RowFile:
    """One CSV file of the run folder written in whole rows (:mod:`csv`, ``lineterminator="\\n"``:
    the same bytes as a :class:`csv.writer` on the file). ``reserve``: bytes that must stay free
    after each flush (0: no check)."""

    def __init__(self, path: Path, header: Sequence[Any], *, reserve: int = 0) -> None:
        self.path = Path(path)
        self.reserve = reserve
        self.rows = 0  # complete rows in the file, the header not counted
        self.failed: StorageError | None = None  # once set, nothing more is written
        self._size = 0
        self._line = io.StringIO()
        self._csv = csv.writer(self._line, lineterminator="\n")
        self._pending: list[str] = []
        self._pending_chars = 0
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.writerow(header)
        self.flush(count=False, check=False)  # the header at once, whatever comes next

    def writerow(self, row: Sequence[Any]) -> None:
        """One row into memory (formatted as csv.writer formats it); the next :meth:`flush` writes it."""
        if self.failed is not None:
            return
        self._csv.writerow(row)
        text = self._line.getvalue()
        self._line.seek(0)
        self._line.truncate()
        self._pending.append(text)
        self._pending_chars += len(text)

    @property
    def pending_bytes(self) -> int:
        """About how much the next flush writes (characters: the rows are ASCII but for names)."""
        return self._pending_chars

    def flush(self, *, count: bool = True, check: bool = True) -> None:
        """Every row in memory into the file, whole; :class:`StorageError` if the device refused
        (the rows that fit whole stay, the file ends with a complete row) or if the flush would
        leave less than :attr:`reserve` free (``check``; nothing is written then)."""
        if self.failed is not None:
            raise self.failed
        if not self._pending:
            return
        chunks = [s.encode("utf-8") for s in self._pending]
        data = b"".join(chunks)
        self._pending.clear()
        self._pending_chars = 0
        if check and self.reserve:
            free = free_bytes(self.path.parent)
            if free < len(data) + self.reserve:
                self._fail(errno.ENOSPC, f"{free // 1024} KiB free, {len(data) // 1024} KiB to write and "
                           f"{self.reserve // 1024} KiB kept for the end of the run")
        written = 0
        view = memoryview(data)
        try:
            while written < len(data):
                written += os.write(self._fd, view[written:])
        except OSError as exc:
            ends = list(itertools.accumulate(len(c) for c in chunks))
            whole = bisect.bisect_right(ends, written)  # rows entirely written
            keep = ends[whole - 1] if whole else 0
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size + keep)  # a torn last row is taken back
            self._size += keep
            self.rows += whole if count else 0
            self._fail(exc.errno or errno.EIO, "")
        self._size += len(data)
        self.rows += len(chunks) if count else 0

    def _fail(self, code: int, detail: str) -> None:
        self.failed = StorageError(code, self.path, rows_kept=self.rows, detail=detail)
        raise self.failed

    def close(self, *, sync: bool = True) -> None:
        """Flush what is left (unless the file failed), ``fsync`` it and close; raises what the flush
        or the sync raised (the descriptor is closed either way)."""
        try:
            if self.failed is None:
                self.flush()
                if sync:
                    try:
                        os.fsync(self._fd)
                    except OSError as exc:  # a write the device took and then lost
                        self._fail(exc.errno or errno.EIO, "at fsync")
        finally:
            os.close(self._fd)


def write_whole(path: Path, text: str) -> None:
    """``text`` as the file ``path``, whole or not at all: written beside it, synced, renamed over
    it. Raises :class:`StorageError` (the temporary file removed) if the device refuses."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.part")
    data = text.encode("utf-8")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view, written = memoryview(data), 0
            while written < len(data):
                written += os.write(fd, view[written:])
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise StorageError(exc.errno or errno.EIO, path) from None
