"""The vehicle fork server (fleet/run/forkserver.py): a child runs MODULE.__main__'s
``main(parse_args(argv))`` as ``python -m MODULE ARGS`` would — its exit code, its output in its
log, its command line, its own session — and its exit is reported to the launcher's handle. Uses
a tiny stand-in module, not the vehicle, so it takes a second."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from fleet.run.forkserver import ForkServer

MODULE = '''
import os, sys, time
def parse_args(argv):  # as every process kind's entry point: the command line into its conf
    return list(argv)
def main(argv):
    print("args", " ".join(argv), "sid", os.getsid(0) == os.getpid(), flush=True)
    print("cmdline", open("/proc/self/cmdline", "rb").read().rstrip(b"\\0").replace(b"\\0", b" ").decode())
    if argv[0] == "exit":
        return int(argv[1])
    if argv[0] == "die":
        raise SystemExit("error: a one-line reason")
    if argv[0] == "boom":
        raise ValueError("boom")
    if argv[0] == "sleep":
        time.sleep(60)
    return 0
'''


@pytest.fixture()
def server(tmp_path, monkeypatch):
    pkg = tmp_path / "standin"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(MODULE)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    fs = ForkServer("standin", env, tmp_path / "server.log")
    yield fs, tmp_path
    fs.close(timeout_s=5.0)


def test_children_run_main_with_their_exit_code_output_and_command_line(server):
    fs, tmp = server
    cases = {"ok": (["ok", "a"], 0), "exit3": (["exit", "3"], 3), "die": (["die"], 1), "boom": (["boom"], 1)}
    kids = {name: fs.spawn(name, args, tmp / f"{name}.log") for name, (args, _code) in cases.items()}
    for name, (args, code) in cases.items():
        assert kids[name].wait(timeout=30) == code, name
        log = (tmp / f"{name}.log").read_text()
        assert f"args {' '.join(args)} sid True" in log  # its own session, its own log
        assert f"-P -m standin {' '.join(args)}" in log  # /proc/PID/cmdline as if exec'd (-P: no cwd on the path)
    assert "error: a one-line reason" in (tmp / "die.log").read_text()
    assert "ValueError: boom" in (tmp / "boom.log").read_text()
    assert len({k.pid for k in kids.values()}) == 4 and fs.proc.pid not in {k.pid for k in kids.values()}


def test_a_signalled_child_reports_minus_the_signal(server):
    fs, tmp = server
    kid = fs.spawn("sleeper", ["sleep"], tmp / "sleeper.log")
    with pytest.raises(subprocess.TimeoutExpired):
        kid.wait(timeout=0.2)
    os.killpg(kid.pid, signal.SIGTERM)  # as the launcher stops a process group
    assert kid.wait(timeout=30) == -signal.SIGTERM


def test_children_die_with_the_server(tmp_path, server):
    fs, tmp = server
    kid = fs.spawn("sleeper", ["sleep"], tmp / "sleeper.log")
    os.kill(fs.proc.pid, signal.SIGKILL)
    assert kid.wait(timeout=30) == -signal.SIGKILL  # PDEATHSIG, reported by the handle
    deadline = time.monotonic() + 30.0  # and the kernel kills the child (PR_SET_PDEATHSIG)
    while Path(f"/proc/{kid.pid}").exists() and "Z" not in _state(kid.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{kid.pid}").exists() or "Z" in _state(kid.pid)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def test_a_scenario_loaded_before_the_fork_is_reused_only_while_the_file_is_unchanged(tmp_path):
    """read_scenario_arg's cache (what the fork server fills): the same frozen Scenario for the same
    unchanged file; a rewritten file is parsed again."""
    from fleet.bus.session import read_scenario_arg
    from fleet.scenario.config import dump_scenario, load_scenario

    f = tmp_path / "scenario.toml"
    f.write_text(dump_scenario(load_scenario("scale-16")), encoding="utf-8")
    first = read_scenario_arg(str(f))
    assert read_scenario_arg(str(f)) is first
    f.write_text(dump_scenario(load_scenario("scale-16", duration_s=5.0)), encoding="utf-8")
    again = read_scenario_arg(str(f))
    assert again is not first and again.scenario.duration_s == 5.0 and first.scenario.duration_s == 60.0
