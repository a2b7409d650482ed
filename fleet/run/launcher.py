"""Launcher: starts one run's processes on this host, watches them, and reaps every one.

Called by ``fleet run``. It writes the resolved scenario to the run folder, starts the world
(listening on a free loopback port), then the recorder, the channel and one process per vehicle
(connecting to the world), each a real OS process in its own session with its log in
``logs/``. The run ends when the world is done; a child that dies early, Ctrl-C or SIGTERM ends
it with a reason. Children get SIGTERM first (the world then publishes an abort so the recorder
flushes), SIGKILL after a grace period; children also carry PR_SET_PDEATHSIG so none outlives a
killed launcher.

Every run gets a fresh secret (32 random bytes, never written, never on a command line): the
launcher derives each process's password from it into ``credentials/`` (0700; one 0600 file per
process, the world's password dictionary), passes each child only the path of its own file
(``--credentials``), and removes the folder when the run ends. ``bus.json`` is 0600
(docs/keys.md §Trust).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from fleet.bus.session import write_credentials
from fleet.scenario.config import Scenario, dump_scenario

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, deadline: float) -> bool:
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.02)
    return False


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    # one thread per process: the fleet already runs one process per role, and single-threaded
    # BLAS keeps every computation bit-for-bit reproducible
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    env.setdefault("RERUN", "on")
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

    def exited(self) -> int | None:
        return self.proc.poll()


@dataclass
class RunResult:
    exit_code: int
    reason: str
    out: Path
    metrics: dict = field(default_factory=dict)


class Fleet:
    def __init__(self, sc: Scenario, out: Path, *, realtime: float = 0.0, run_id: str | None = None,
                 log_level: str = "WARNING", rrd: bool = True, start_timeout_s: float = 60.0,
                 viewer_url: str | None = None, auth: bool = True) -> None:
        self.sc, self.out = sc, out
        self.realtime = realtime
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.log_level = log_level
        self.rrd = rrd
        self.viewer_url = viewer_url  # a live viewer the recorder feeds (its owner is the caller)
        self.start_timeout_s = start_timeout_s
        self.auth = auth  # False only for measuring what authentication costs (bench_lockstep.py)
        self.children: list[Child] = []
        self.stop_requested: str | None = None

    def _spawn(self, name: str, args: list[str]) -> Child:
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        with open(log_path, "wb") as log_f:
            proc = subprocess.Popen([sys.executable, *args], stdout=log_f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True,
                                    preexec_fn=_die_with_parent)
        child = Child(name, proc, log_path)
        self.children.append(child)
        return child

    def _signal_all(self, sig: int, only: list[Child] | None = None) -> None:
        for c in only or self.children:
            if c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, sig)

    def _wait_all(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(c.proc.poll() is not None for c in self.children):
                return True
            time.sleep(0.05)
        return all(c.proc.poll() is not None for c in self.children)

    def _reap(self) -> None:
        """Nothing survives a run: TERM, then KILL, then wait on every pid (and its group)."""
        self._signal_all(signal.SIGTERM)
        if not self._wait_all(5.0):
            self._signal_all(signal.SIGKILL)
            self._wait_all(5.0)
        for c in self.children:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.proc.pid, signal.SIGKILL)  # grandchildren (e.g. a rerun viewer)
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(timeout=5.0)

    def _request_stop(self, signum: int, _frame: object) -> None:
        self.stop_requested = signal.Signals(signum).name

    def run(self) -> RunResult:
        self.out.mkdir(parents=True, exist_ok=True)
        scenario_file = self.out / "scenario.toml"
        scenario_file.write_text(dump_scenario(self.sc), encoding="utf-8")
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        bus_json = os.open(self.out / "bus.json", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(bus_json, 0o600)  # the endpoint is the owner's business only
        with os.fdopen(bus_json, "w") as f:
            f.write(json.dumps({"run_id": self.run_id, "endpoint": endpoint}) + "\n")
        creds = write_credentials(self.out / "credentials", secrets.token_bytes(32), list(self.sc.vehicle_ids)) \
            if self.auth else {}

        def own(role: str, pid: str) -> list[str]:  # a path on the command line, never the secret
            return ["--credentials", str(creds[(role, pid)])] if creds else []

        common = ["--run-id", self.run_id, "--scenario", str(scenario_file), "--log-level", self.log_level]
        t0 = time.perf_counter()
        old = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        reason, code = "", 0
        try:
            world_args = ["-m", "world", *common, *own("world", "world"), "--listen", endpoint,
                          "--start-timeout", str(self.start_timeout_s)]
            if self.realtime > 0:
                world_args += ["--realtime", str(self.realtime)]
            world = self._spawn("world", world_args)
            if not wait_port(port, time.monotonic() + 30.0):
                raise RuntimeError(f"the world process did not open {endpoint} (see {world.log})")
            connect = ["--connect", endpoint]
            rec_args = ["-m", "fleet.run.recorder", *common, *connect, *own("recorder", "recorder"),
                        "--out", str(self.out)]
            if not self.rrd:
                rec_args.append("--no-rrd")
            if self.viewer_url:
                rec_args += ["--viewer-url", self.viewer_url]
            recorder = self._spawn("recorder", rec_args)
            self._spawn("channel", ["-m", "channel", *common, *connect, *own("channel", "channel")])
            for v in self.sc.vehicles:
                self._spawn(f"vehicle-{v.id}", ["-m", "vehicle", "--id", v.id, *common, *connect,
                                                *own("vehicle", v.id)])
            reason, code = self._watch(world, recorder)
        except RuntimeError as exc:
            reason, code = str(exc), 1
        finally:
            self._reap()
            shutil.rmtree(self.out / "credentials", ignore_errors=True)  # the run's secret dies with it
            for s, h in old.items():
                signal.signal(s, h)
        wall = time.perf_counter() - t0
        metrics = self._annotate(code, reason, wall)
        return RunResult(exit_code=code, reason=reason, out=self.out, metrics=metrics)

    def _watch(self, world: Child, recorder: Child) -> tuple[str, int]:
        """Wait for the end; return (reason, exit code)."""
        failure = ""
        stop_sent = False
        while True:
            if self.stop_requested and not stop_sent:
                stop_sent = True
                failure = failure or f"interrupted ({self.stop_requested})"
                self._signal_all(signal.SIGTERM, [world])  # the world aborts the run for everyone
            for c in self.children:
                rc = c.exited()
                if rc not in (None, 0) and not failure and c is not world and c is not recorder:
                    failure = f"{c.name} exited with code {rc} (log: {c.log})"
                    self._signal_all(signal.SIGTERM, [world])
            if world.exited() is not None:
                break
            time.sleep(0.05)
        wrc = world.exited()
        # the recorder finishes once it has every goodbye (or its grace period runs out)
        deadline = time.monotonic() + 30.0
        while recorder.exited() is None and time.monotonic() < deadline:
            if self.stop_requested and not stop_sent:
                stop_sent = True
            time.sleep(0.05)
        if recorder.exited() is None:
            self._signal_all(signal.SIGTERM, [recorder])
            with contextlib.suppress(subprocess.TimeoutExpired):
                recorder.proc.wait(timeout=10.0)
        others = [c for c in self.children if c not in (world, recorder)]
        deadline = time.monotonic() + 10.0
        while any(c.exited() is None for c in others) and time.monotonic() < deadline:
            time.sleep(0.05)
        if failure:
            return failure, 1
        if wrc != 0:
            return f"world exited with code {wrc}: {_last_line(world.log)}", 1
        for c in [*others, recorder]:
            rc = c.exited()
            if rc not in (0, None):
                return f"{c.name} exited with code {rc}: {_last_line(c.log)}", 1
        return "", 0

    def _annotate(self, code: int, reason: str, wall: float) -> dict:
        """Add the launcher's view (exit codes, total wall time) to metrics.json."""
        path = self.out / "metrics.json"
        try:
            metrics = json.loads(path.read_text())
        except (OSError, ValueError):
            metrics = {"status": "failed", "reason": "the recorder wrote no metrics"}
        metrics["launcher"] = {
            "exit_code": code,
            "reason": reason,
            "run_id": self.run_id,
            "wall_time_s": wall,
            "processes": {c.name: c.proc.returncode for c in self.children},
        }
        if code != 0 and metrics.get("status") == "completed":
            metrics["status"] = "failed"
            metrics["reason"] = reason
        path.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
        return metrics


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""
