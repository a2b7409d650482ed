"""``python -m fleet.run.remote MODULE ARGS…``: one fleet process on another host, started by
``fleet run --hosts`` through the host's command prefix (fleet/run/hosts.py).

Standard input carries, as its first line, a JSON object ``{"files": {NAME: TEXT}}``: the
resolved scenario, this process's credentials and the TLS files it needs. They are written into
a fresh private folder (0700, files 0600) and ``@DIR@`` in ARGS and in the files' text is replaced
by its path, so neither the run's secret nor a password ever appears on a command line. Then
MODULE runs in this process (``world``, ``vehicle``, ``channel``, ``fleet.run.recorder``) and the
folder is removed when it ends. Standard input stays open for the whole run: its end (the
launcher reaped the run, died, or its ssh connection broke) stops the process with SIGTERM, then
SIGKILL after a grace period, so nothing outlives the run on any host.
"""

from __future__ import annotations

import json
import os
import runpy
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

GRACE_S = 10.0
MODULES = ("world", "vehicle", "channel", "fleet.run.recorder")


def _watch_stdin() -> None:
    """Block until standard input ends, then stop this process (its module's SIGTERM handler)."""
    with open(sys.stdin.fileno(), "rb", buffering=0, closefd=False) as f:
        while f.read(4096):
            pass
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in MODULES:
        print(f"error: fleet.run.remote: expected one of {', '.join(MODULES)} and its arguments", file=sys.stderr)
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
        sys.argv = [argv[0], *(a.replace("@DIR@", str(folder)) for a in argv[1:])]
        try:
            runpy.run_module(argv[0], run_name="__main__", alter_sys=True)
        except SystemExit as exc:
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        return 0
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
