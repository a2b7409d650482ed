"""Helpers of the process-level tests: the CLI as a subprocess, and what is left running."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

# the batch several tests look at (tests/conftest.py ``sweep_1b``): two 3 s runs of 1b, two extra delays
SWEEP_1B = ("sweep", "1b", "--duration", "3", "--grid", "channel.extra_delay_s=0,1")


def fleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleet.cli", *args]


def alive(pid: int) -> bool:
    """Is ``pid`` a live process (a zombie is not)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split(")")[-1].split()[0] == "Z")


def processes_mentioning(*texts: str) -> list[int]:
    """PIDs of live processes whose command line mentions every one of ``texts`` (the run folder is
    in every child's arguments)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if all(t in cmd for t in texts) and int(d.name) != os.getpid() and alive(int(d.name)):
                out.append(int(d.name))
    return out


def wait_for(cond, timeout_s: float, what: str):
    """Poll ``cond`` until it returns something true (returned), or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def interrupt_when(proc, cond, timeout_s: float, what: str, wait_s: float = 120) -> tuple[str, str]:
    """Ctrl-C ``proc`` once ``cond()`` holds (it must within ``timeout_s``); its (stdout, stderr).
    Killed if it outlives ``wait_s`` after the signal (or anything fails)."""
    try:
        wait_for(cond, timeout_s, what)
        proc.send_signal(signal.SIGINT)
        return proc.communicate(timeout=wait_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def assert_batch_interrupted(proc, stdout: str, stderr: str, rows: list[dict]) -> None:
    """A batch stopped by Ctrl-C in its first run: exit 1, said so, that run ``aborted`` (its exit
    code 1, the reason "interrupted"), the next one ``not_started``."""
    assert proc.returncode == 1, stdout + stderr
    assert "interrupted" in stderr
    assert rows[0]["status"] == "aborted" and rows[0]["exit_code"] == "1", rows[0]
    assert "interrupted" in rows[0]["reason"]
    assert rows[1]["status"] == "not_started"


def entry_point(module: str):
    """The module holding ``parse_args`` and ``main`` of ``python -m MODULE`` (a package's ``__main__``)."""
    import importlib
    import importlib.util

    spec = importlib.util.find_spec(module)
    return importlib.import_module(f"{module}.__main__" if spec.submodule_search_locations else module)


DECOY = 'raise SystemExit("DECOY {name}: the code of the folder the run was started from ran")\n'


def decoy_folder(root: Path) -> Path:
    """A folder holding ``world/``, ``vehicle/``, ``channel/`` and ``fleet/`` packages that fail
    loudly when imported: a process that has it first on its module path runs the wrong code."""
    for name in ("world", "vehicle", "channel", "fleet"):
        pkg = root / name
        pkg.mkdir(parents=True)
        for module in ("__init__.py", "__main__.py"):
            (pkg / module).write_text(DECOY.format(name=name))
    return root


def installed_fleet() -> list[str]:
    """The ``fleet`` command of this environment as a user runs it: its console script (its own
    folder, not the current one, first on its path), else ``python -P -m fleet``."""
    script = Path(sys.executable).with_name("fleet")
    return [str(script)] if script.is_file() else [sys.executable, "-P", "-m", "fleet"]
