"""The run's processes' output: a pipe each into the launcher, written to its log, its tail kept.

Where it sits: in the launcher (fleet/run/launcher.py). Every child of a run — the world, the
recorder, the channel, the vehicles (forks of the fork server get the pipe's write end over a Unix
socket: fleet/run/forkserver.py), the fork server itself, a remote process's command prefix —
writes its stdout and stderr into a pipe that one thread of the launcher (:class:`LogPump`) reads.
The pump appends what it reads to the process's file in ``logs/`` and keeps its last
:data:`TAIL_BYTES` in memory (:class:`LogTail`), so the launcher can say why a process failed even
when that file could not be written (a full disk): the reasons of docs/reliability.md come from
the tail. A line may also be *watched*: a callback runs (on the pump's thread) when a line holding
a given text arrives — the launcher notes the world's tick 0 and what every process was doing when
the world aborted.
"""

from __future__ import annotations

import contextlib
import os
import select
import selectors
import threading
from collections.abc import Callable
from pathlib import Path

TAIL_BYTES = 16 * 1024  # of each process's output, kept in memory
READ_BYTES = 64 * 1024


class LogTail:
    """One process's output as the pump read it: ``path`` (its log file; ``write_error``: why the
    file stopped taking it, e.g. a full disk), the tail in memory, the first line of each watched
    text (:meth:`first`), and whether the pipe is closed (:meth:`wait_closed`)."""

    def __init__(self, path: Path, watch: dict[str, Callable[[str], None]] | None = None) -> None:
        self.path = Path(path)
        self.watch = dict(watch or {})
        self.write_error = ""
        self._tail = bytearray()
        self._partial = b""  # a line not ended yet, for the watches
        self._first: dict[str, str] = {}
        self._closed = threading.Event()
        self._lock = threading.Lock()
        try:
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        except OSError as exc:
            self._fd, self.write_error = None, exc.strerror or str(exc)

    def feed(self, data: bytes) -> None:
        """``data`` read from the pipe: to the file (while it takes it), to the tail, to the watches."""
        if self._fd is not None:
            try:
                os.write(self._fd, data)
            except OSError as exc:  # the tail still has it; the file keeps what it took
                self.write_error = exc.strerror or str(exc)
                self._close_file()
        with self._lock:
            self._tail += data
            if len(self._tail) > TAIL_BYTES:
                del self._tail[:len(self._tail) - TAIL_BYTES]
        if self.watch:
            lines = (self._partial + data).split(b"\n")
            self._partial = lines.pop()[-TAIL_BYTES:]
            for raw in lines:
                line = raw.decode("utf-8", "replace").strip()
                for text, callback in self.watch.items():
                    if text in line:
                        with self._lock:
                            self._first.setdefault(text, line)
                        callback(line)

    def close(self) -> None:
        """The pipe is at its end (the process and any child holding it are gone)."""
        self._close_file()
        self._closed.set()

    def _close_file(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None

    def wait_closed(self, timeout_s: float) -> bool:
        """Until everything the process wrote has been read (its pipe's end), at most ``timeout_s``."""
        return self._closed.wait(timeout_s)

    def lines(self) -> list[str]:
        """The non-empty lines of the tail, oldest first (the first may be cut)."""
        with self._lock:
            text = bytes(self._tail).decode("utf-8", "replace")
        return [ln for ln in text.splitlines() if ln.strip()]

    def first(self, text: str) -> str | None:
        """The first line that held the watched ``text``, if one came."""
        with self._lock:
            return self._first.get(text)


class LogPump:
    """One thread reading every child's pipe (:meth:`pipe`) into its :class:`LogTail`."""

    def __init__(self) -> None:
        self._sel = selectors.DefaultSelector()
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()  # a new pipe to watch, or the end
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._new: list[tuple[int, LogTail]] = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="log-pump", daemon=True)
        self._thread.start()

    def pipe(self, tail: LogTail) -> int:
        """A pipe whose output goes to ``tail``: its write end, for the child (the caller closes its
        copy once the child has it)."""
        r, w = os.pipe()
        with self._lock:
            self._new.append((r, tail))
        os.write(self._wake_w, b"+")
        return w

    def _run(self) -> None:
        while True:
            for key, _ in self._sel.select(timeout=1.0):
                if key.data is None:
                    with contextlib.suppress(OSError):
                        os.read(self._wake_r, 4096)
                    continue
                tail: LogTail = key.data
                try:
                    data = os.read(key.fd, READ_BYTES)
                except OSError:
                    data = b""
                if data:
                    tail.feed(data)
                else:  # every writer closed its end
                    self._sel.unregister(key.fd)
                    os.close(key.fd)
                    tail.close()
            with self._lock:
                new, self._new = self._new, []
                stopping = self._stopping
            for r, tail in new:
                self._sel.register(r, selectors.EVENT_READ, tail)
            if stopping and len(self._sel.get_map()) == 1:
                return

    def drain(self, tail: LogTail) -> None:
        """Read what ``tail``'s pipe holds now, without waiting (on the pump's thread only: from a
        watch's callback). A callback that judges one process by another's output calls it first:
        a line the other wrote before this one is then seen before it, whatever order the select
        returned the pipes in (the world's abort line before a vehicle's "the world vanished")."""
        fd = next((key.fd for key in self._sel.get_map().values() if key.data is tail), None)
        while fd is not None and select.select([fd], [], [], 0)[0]:
            try:
                data = os.read(fd, READ_BYTES)
            except OSError:
                return
            if not data:
                return  # its end: the loop unregisters it
            tail.feed(data)

    def close(self, timeout_s: float = 2.0) -> None:
        """Read what is left, until every pipe is at its end or ``timeout_s``; then stop (a pipe a
        stray grandchild still holds is closed unread)."""
        with self._lock:
            self._stopping = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b".")
        self._thread.join(timeout_s)
        if self._thread.is_alive():  # a pipe held open: give up on it
            for key in list(self._sel.get_map().values()):
                if key.data is not None:
                    key.data.close()
            return
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._sel.close()
