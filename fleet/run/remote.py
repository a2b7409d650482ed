"""``python -P -m fleet.run.remote MODULE ARGS…``: one fleet process on another host, started by
``fleet run --hosts`` through the host's command prefix (fleet/run/hosts.py).

Standard input carries, as its first line, a JSON object ``{"files": {NAME: TEXT}}``: the
resolved scenario, this process's credentials and the TLS files it needs. They are written into
a fresh private folder (0700, files 0600) and ``@DIR@`` in ARGS and in the files' text is replaced
by its path, so neither the run's secret nor a password ever appears on a command line. Then
MODULE runs in this process (``world``, ``vehicle``, ``channel``, ``fleet.run.recorder``) and the
folder is removed when it ends. Standard input stays open for the whole run: its end (the
launcher reaped the run, died, or its ssh connection broke) stops the process with SIGTERM, then
SIGKILL after a grace period, so nothing outlives the run on any host.

A recorder whose ``--out`` is a folder of its host (``WORKDIR/cpf-fleet-run-RUNID``: a host
that does not share the launcher's files) makes that folder (it must be new, 0700) and holds a
lock on it for as long as it runs. After the run the launcher copies it back through the same
prefix: ``python -P -m fleet.run.remote fetch DIR`` waits for that lock (the recorder has ended, or
was killed) and writes DIR as a tar stream to standard output; ``… remove DIR`` deletes it.
``@TMP@`` in ARGS stands for this host's temp folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import runpy
import shutil
import signal
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

GRACE_S = 10.0
MODULES = ("world", "vehicle", "channel", "fleet.run.recorder")
RUN_DIR_PREFIX = "cpf-fleet-run-"  # fleet.run.hosts.RUN_DIR_PREFIX: only such folders are fetched or removed
NO_FOLDER = 3  # fetch's exit code when the folder does not exist
FETCH_WAIT_S = GRACE_S + 20.0  # a recorder still finishing (or in its SIGTERM grace) after the launcher's reap


def _tmp(arg: str) -> str:
    return arg.replace("@TMP@", tempfile.gettempdir())


def _run_dir(arg: str) -> Path | None:
    d = Path(_tmp(arg))
    return d if d.is_absolute() and d.name.startswith(RUN_DIR_PREFIX) and ".." not in d.parts else None


def _lock(d: Path, flags: int) -> int:
    fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, flags)
    except OSError:
        os.close(fd)
        raise
    return fd


def fetch(arg: str) -> int:
    """Write the run folder ``arg`` as a tar stream to standard output once its recorder has ended."""
    d = _run_dir(arg)
    if d is None:
        print(f"error: fleet.run.remote fetch: {arg}: not a recorder's run folder", file=sys.stderr)
        return 2
    if not d.is_dir():
        print(f"error: fleet.run.remote fetch: {d}: no such folder (the recorder never started)", file=sys.stderr)
        return NO_FOLDER
    deadline = time.monotonic() + FETCH_WAIT_S
    while True:
        try:
            fd = _lock(d, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() > deadline:
                print(f"error: fleet.run.remote fetch: {d}: its recorder still runs after {FETCH_WAIT_S:g} s",
                      file=sys.stderr)
                return 1
            time.sleep(0.1)
    try:
        with tarfile.open(fileobj=sys.stdout.buffer, mode="w|") as tar:
            for p in sorted(d.rglob("*")):
                if p.is_file() or p.is_dir():
                    tar.add(p, arcname=str(p.relative_to(d)), recursive=False)
        sys.stdout.buffer.flush()
    finally:
        os.close(fd)
    return 0


def remove(arg: str) -> int:
    d = _run_dir(arg)
    if d is None:
        print(f"error: fleet.run.remote remove: {arg}: not a recorder's run folder", file=sys.stderr)
        return 2
    shutil.rmtree(d, ignore_errors=True)
    return 1 if d.exists() else 0


def _watch_stdin() -> None:
    """Block until standard input ends, then stop this process (its module's SIGTERM handler)."""
    with open(sys.stdin.fileno(), "rb", buffering=0, closefd=False) as f:
        while f.read(4096):
            pass
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] in ("fetch", "remove"):
        return fetch(argv[1]) if argv[0] == "fetch" else remove(argv[1])
    if not argv or argv[0] not in MODULES:
        print(f"error: fleet.run.remote: expected one of {', '.join(MODULES)} and its arguments, or fetch|remove "
              "DIR", file=sys.stderr)
        return 2
    line = b""
    stdin = sys.stdin.fileno()
    while not line.endswith(b"\n"):  # unbuffered: what follows the line is the watcher's
        chunk = os.read(stdin, 1)
        if not chunk:
            break
        line += chunk
    try:
        files = json.loads(line)["files"]
    except (ValueError, KeyError, TypeError):
        print("error: fleet.run.remote: standard input: expected one JSON line {\"files\": {…}}", file=sys.stderr)
        return 2
    args = [_tmp(a) for a in argv[1:]]
    out = _run_dir(args[args.index("--out") + 1]) if argv[0] == "fleet.run.recorder" and "--out" in args[:-1] \
        else None
    lock = None
    if out is not None:  # a folder of this host: new, and locked while the recorder writes it
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.mkdir(mode=0o700)
        except OSError as exc:
            print(f"error: fleet.run.remote: {out}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        lock = _lock(out, fcntl.LOCK_EX)
    folder = Path(tempfile.mkdtemp(prefix="cpf-fleet-"))  # 0700
    try:
        for name, text in files.items():
            if "/" in name or name.startswith("."):
                print(f"error: fleet.run.remote: bad file name {name!r}", file=sys.stderr)
                return 2
            fd = os.open(folder / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text.replace("@DIR@", str(folder)))
        threading.Thread(target=_watch_stdin, name="stdin-watch", daemon=True).start()
        sys.argv = [argv[0], *(a.replace("@DIR@", str(folder)) for a in args)]
        try:
            runpy.run_module(argv[0], run_name="__main__", alter_sys=True)
        except SystemExit as exc:
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        return 0
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        if lock is not None:
            with contextlib.suppress(OSError):
                os.close(lock)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
