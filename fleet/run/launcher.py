"""Launcher: starts one run's processes on this host, watches them, and reaps every one.

Called by ``fleet run``. It writes the resolved scenario to the run folder and builds the run's
launch plan (:func:`launch_plan`: one :class:`ProcessSpec` per process, in start order — the
world, the recorder, the channel, one per vehicle — with its module and its own arguments); a
placement gives each its session options and starts it: :class:`LocalPlacement` on this host (the
world listening on a free loopback port, the others connecting to it, the vehicles forks of one
pre-imported interpreter), :class:`HostsPlacement` on the hosts of ``fleet run --hosts``
(fleet/run/hosts.py). Each child is a real OS process in its own session with its log in
``logs/``, its interpreter started with ``-P``: the folder the run is started from is not on its
module path, so a ``world/`` (or ``fleet/`` …) package there cannot stand in for the fleet's own
code. The run ends when the world is done; a child that dies early, Ctrl-C or SIGTERM ends
it with a reason: that of the first failure in time (:func:`first_failure`), with its process,
tick and cause — except a vehicle under ``faults.on_vehicle_loss = "continue"`` (the default): the
world holds its plant and the run goes on; with ``restart_lost`` (``fleet run --restart-lost``) it
is restarted once with ``--rejoin``. Children get SIGTERM first (the world then publishes an abort
so the recorder flushes), SIGKILL after a grace period; children also carry PR_SET_PDEATHSIG =
SIGKILL (a solve in C code does not act on SIGTERM) so none outlives a killed launcher, even
mid-solve. The run folder is created atomically (``mkdir`` without ``exist_ok``): a second run
into it fails.

Every run gets a fresh secret (32 random bytes, never written, never on a command line): the
launcher derives each process's password from it into ``credentials/`` (0700; one 0600 file per
process, the world's password dictionary), passes each child only the path of its own file
(``--credentials``), and removes the folder when the run ends. ``bus.json`` is 0600
(docs/keys.md §Trust).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.bus.options import SessionOptions
from fleet.bus.session import TICK_MARK, TLS_FILES, write_credentials, write_tls
from fleet.run.forkserver import ForkServer
from fleet.run.hosts import Host, HostPlan, fetch_folder
from fleet.scenario.config import Scenario, dump_scenario
from fleet.scenario.faults import ABORTED_EXIT_CODE

PR_SET_PDEATHSIG = 1
# what a vehicle imports lazily: the fork server imports it once for all (CasADi, the solvers' code)
# vehicle/precompile.py: the fork server compiles every vehicle's solvers (cached on disk) before the
# world starts, so that N vehicles do not race to compile and a cold cache cannot trip the world's start
# timeout; past PRECOMPILE_TIMEOUT_S the run goes on and the vehicles build their own
PRECOMPILE = "vehicle.precompile:precompile"
PRECOMPILE_TIMEOUT_S = 1800.0
SOLVER_CACHE_OFF = frozenset({"off", "0", "false", "no", "none"})  # CPF_SOLVER_CACHE values that turn it off
VEHICLE_PRELOAD = ("vehicle.core", "vehicle.control.mpc", "vehicle.estimation.mhe", "vehicle.estimation.mhe_nav",
                   "vehicle.estimation.observer")


class RunFolderError(Exception):
    """The run folder cannot be had: it holds files, is being used by another run, or cannot be made."""


def claim_run_folder(out: Path) -> bool:
    """Make ``out`` this run's, atomically; True if the folder was created here.

    ``out`` may be missing (created, parents as needed) or an empty folder; the claim itself is the
    exclusive creation (``O_CREAT | O_EXCL``) of ``out/scenario.toml``, so of two runs started into
    one folder exactly one gets it, whatever their timing (no check-then-create race)."""
    made = False
    try:
        if out.exists() and not out.is_dir():
            raise RunFolderError(f"{out} is a file, not a folder")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.mkdir()
            made = True
        except FileExistsError:
            if not out.is_dir():
                raise RunFolderError(f"{out} is a file, not a folder") from None
            if any(out.iterdir()):
                raise RunFolderError(f"{out}: folder exists and is not empty") from None
        try:
            os.close(os.open(out / "scenario.toml", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            raise RunFolderError(f"{out}: another run is using this folder") from None
    except NotADirectoryError:
        raise RunFolderError(f"{out}: a parent is a file, not a folder") from None
    except OSError as exc:
        if made:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise RunFolderError(f"{out}: cannot create the run folder ({exc.strerror or exc})") from None
    return made


def _die_with_parent(parent_pid: int) -> None:  # runs in the child between fork and exec
    # SIGKILL, not SIGTERM: a vehicle in a long solve runs C code with SIG_DFL for SIGTERM only
    # during a step, and anything else may ignore or delay a catchable signal
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the launcher died before prctl took effect
        os.kill(os.getpid(), signal.SIGKILL)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, deadline: float, alive=lambda: True) -> bool:
    """Is ``port`` open before ``deadline``? False as soon as ``alive()`` says the opener is gone."""
    while time.monotonic() < deadline and alive():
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
    exit_t: float | None = None  # time.monotonic() of its exit, seen by its waiter thread

    def exited(self) -> int | None:
        return self.proc.returncode if self.exit_t is not None else None

    def wait_exit(self) -> None:  # the waiter thread: the exit time to a few ms, whatever the poll rate
        self.proc.wait()
        self.exit_t = time.monotonic()


@dataclass
class RunResult:
    exit_code: int
    reason: str
    out: Path
    metrics: dict = field(default_factory=dict)


# -- the launch plan: every process of a run, wherever it runs -------------------------------------
@dataclass(frozen=True)
class ProcessSpec:
    """One process of a run: ``name`` (its child and log name: ``world``, ``recorder``,
    ``channel``, ``vehicle-<id>``), ``role`` and ``pid`` (its bus user and liveliness token), the
    ``module`` it runs (``python -m MODULE``) and its own ``args``. Its session options (endpoints,
    credentials, the scenario file's path) come from the placement that starts it."""

    name: str
    role: str
    pid: str
    module: str
    args: tuple[str, ...] = ()

    def rejoining(self) -> ProcessSpec:
        """The same vehicle restarted into the running lockstep (``--restart-lost``)."""
        return dataclasses.replace(self, name=f"{self.name}-rejoin", args=(*self.args, "--rejoin"))


def launch_plan(sc: Scenario, *, recorder_out: str, realtime: float = 0.0, start_timeout_s: float = 60.0,
                rrd: bool = True, viewer_url: str | None = None) -> list[ProcessSpec]:
    """The processes of a run, in the order they start: the world (the bus's router), the
    recorder, the channel, then one per vehicle. ``recorder_out``: the folder the recorder writes
    (its placement's)."""
    world = ["--start-timeout", str(start_timeout_s), *(["--realtime", str(realtime)] if realtime > 0 else [])]
    recorder = ["--out", recorder_out, *([] if rrd else ["--no-rrd"]),
                *(["--viewer-url", viewer_url] if viewer_url else [])]
    return [ProcessSpec("world", "world", "world", "world", tuple(world)),
            ProcessSpec("recorder", "recorder", "recorder", "fleet.run.recorder", tuple(recorder)),
            ProcessSpec("channel", "channel", "channel", "channel"),
            *(ProcessSpec(f"vehicle-{v.id}", "vehicle", v.id, "vehicle", ("--id", v.id)) for v in sc.vehicles)]


class LocalPlacement:
    """Every process on this host: the world listens on a free loopback port, the others connect to
    it; each gets the path of its own credential file; the vehicles are forks of one pre-imported
    interpreter (fleet/run/forkserver.py; ``FLEET_FORKSERVER=0``: each its own interpreter); every
    interpreter is ``python -P``."""

    def __init__(self, fleet: Fleet, scenario_file: Path) -> None:
        self.fleet = fleet
        self.scenario_file = scenario_file
        self.recorder_out = str(fleet.out)
        self.remote_out: str | None = None
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.creds: dict[tuple[str, str], Path] = {}
        self.forks: ForkServer | None = None

    def prepare(self) -> None:
        f = self.fleet
        bus_json = os.open(f.out / "bus.json", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(bus_json, 0o600)  # the endpoint is the owner's business only
        with os.fdopen(bus_json, "w") as fh:
            fh.write(json.dumps({"run_id": f.run_id, "endpoint": self.endpoint}) + "\n")
        if f.auth:
            self.creds = write_credentials(f.out / "credentials", secrets.token_bytes(32), list(f.sc.vehicle_ids))
        if os.environ.get("FLEET_FORKSERVER", "1") != "0":  # importing while the world starts
            (f.out / "logs").mkdir(parents=True, exist_ok=True)
            parent = os.getpid()
            cache = os.environ.get("CPF_SOLVER_CACHE", "").strip().lower()
            compiling = bool(cache) and cache not in SOLVER_CACHE_OFF
            self.forks = ForkServer("vehicle", child_env(), f.out / "logs" / "forkserver.log",
                                    preexec=lambda: _die_with_parent(parent), preload=VEHICLE_PRELOAD,
                                    scenario=self.scenario_file, precompile=PRECOMPILE if compiling else "")
            if compiling:  # every vehicle's solvers in the cache before the world's start timeout runs
                self.forks.wait_ready(PRECOMPILE_TIMEOUT_S)

    def session(self, spec: ProcessSpec) -> SessionOptions:
        world = spec.role == "world"
        cred = self.creds.get((spec.role, spec.pid))  # a path on the command line, never the secret
        return SessionOptions(run_id=self.fleet.run_id, scenario=str(self.scenario_file),
                              connect=() if world else (self.endpoint,), listen=(self.endpoint,) if world else (),
                              credentials=None if cred is None else str(cred), log_level=self.fleet.log_level)

    def popen(self, name: str, args: list[str], log_path: Path) -> Any:
        parent = os.getpid()
        if self.forks is not None and args[:2] == ["-m", "vehicle"]:
            return self.forks.spawn(name, args[2:], log_path)
        with open(log_path, "wb") as log_f:
            return subprocess.Popen([sys.executable, "-P", *args], stdout=log_f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True,
                                    preexec_fn=lambda: _die_with_parent(parent))

    def started(self, spec: ProcessSpec, child: Child) -> None:
        """After the world: its port open before anyone connects (at once if it died: with why)."""
        if spec.role != "world":
            return
        if not wait_port(self.port, time.monotonic() + 30.0, alive=lambda: child.exited() is None):
            if child.exited() is not None:  # it died during start-up: say so at once, with why
                raise RuntimeError(f"world {_exit_text(child.exited())} during start-up: "
                                   f"{_last_line(child.log)} (log: {child.log})")
            raise RuntimeError(f"the world process did not open {self.endpoint} (see {child.log})")

    def stop(self) -> None:
        """Before the reap: nothing (the children are signalled directly)."""

    def close(self) -> str:
        """After the reap: the fork server goes, the run's secret dies with its folder."""
        if self.forks is not None:
            self.forks.close()
        shutil.rmtree(self.fleet.out / "credentials", ignore_errors=True)
        return ""

    def annotate(self, launcher: dict[str, Any]) -> None:
        """Nothing to add to metrics.json's ``launcher``."""


class HostsPlacement:
    """``fleet run --hosts``: every process through its host's command prefix
    (``PREFIX… python -P -m fleet.run.remote MODULE …``), its files on standard input (kept open:
    its end stops the process). The world listens on loopback TCP (its host's processes) and on
    TLS at each of its host's addresses; every other host's processes connect over TLS with mutual
    authentication (certificates made for this run, or the user's ``tls_dir``) and their per-role
    usrpwd credentials."""

    def __init__(self, fleet: Fleet, scenario_file: Path, plan: HostPlan) -> None:
        self.fleet = fleet
        self.plan = plan
        self.scenario_text = scenario_file.read_text(encoding="utf-8")
        self.remote_out = plan.recorder_dir(fleet.run_id)  # a non-shared recorder host's run folder
        self.recorder_out = self.remote_out or str(fleet.out.resolve())
        self.placed: dict[str, tuple[Host, dict[str, str]]] = {}  # child name → its host, its stdin files

    def prepare(self) -> None:
        f, plan = self.fleet, self.plan
        self.creds = write_credentials(f.out / "credentials", secrets.token_bytes(32), list(f.sc.vehicle_ids))
        tls_dir = plan.tls_dir or write_tls(f.out / "credentials" / "tls", plan.tls_names())
        self.tls = {name: (tls_dir / name).read_text() for name in TLS_FILES}
        with open(f.out / "bus.json", "w") as fh:  # the recorder's host shares this folder
            os.fchmod(fh.fileno(), 0o600)
            fh.write(json.dumps({"run_id": f.run_id, "endpoint": plan.world_endpoint(plan.world),
                                 "listen": plan.listen_endpoints(), "hosts": plan.path}) + "\n")

    def session(self, spec: ProcessSpec) -> SessionOptions:
        host = self.plan.host_of(spec.role, spec.pid)
        own = json.loads(self.creds[(spec.role, spec.pid)].read_text())
        files = {"scenario.toml": self.scenario_text}
        world = spec.role == "world"
        if world:
            files["users"] = (self.fleet.out / "credentials" / "users").read_text()
            own["dictionary_file"] = "@DIR@/users"
            keep = ("ca.pem", "router.pem", "router-key.pem")
        else:
            keep = ("ca.pem", "client.pem", "client-key.pem")
        files.update({name: self.tls[name] for name in keep})
        own["tls"] = {"dir": "@DIR@"}
        files["credentials.json"] = json.dumps(own) + "\n"
        self.placed[spec.name] = (host, files)
        return SessionOptions(run_id=self.fleet.run_id, scenario="@DIR@/scenario.toml",
                              connect=() if world else (self.plan.world_endpoint(host),),
                              listen=tuple(self.plan.listen_endpoints()) if world else (),
                              credentials="@DIR@/credentials.json", log_level=self.fleet.log_level)

    def popen(self, name: str, args: list[str], log_path: Path) -> Any:
        host, files = self.placed[name]
        parent = os.getpid()
        with open(log_path, "wb") as log_f:
            proc = subprocess.Popen(host.command(args[1:]), stdout=log_f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.PIPE, env=child_env(), start_new_session=True,
                                    preexec_fn=lambda: _die_with_parent(parent))
        assert proc.stdin is not None
        with contextlib.suppress(OSError):
            proc.stdin.write((json.dumps({"files": files}) + "\n").encode())
            proc.stdin.flush()
        return proc

    def started(self, spec: ProcessSpec, child: Child) -> None:
        """Nothing to wait for: the clients retry until the world's router is up."""

    def stop(self) -> None:
        """Before the reap: the end of stdin stops a remote process whose prefix outlives it."""
        for c in self.fleet.children:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                c.proc.stdin.close()

    def close(self) -> str:
        """After the reap: the secret's folder goes; a remote recorder's files come home (ended,
        failed or interrupted); "" or why they could not."""
        shutil.rmtree(self.fleet.out / "credentials", ignore_errors=True)
        if self.remote_out is None:
            return ""
        return fetch_folder(self.plan.host_of("recorder", "recorder"), self.remote_out, self.fleet.out,
                            self.fleet.out / "logs" / "recorder-fetch.log")

    def annotate(self, launcher: dict[str, Any]) -> None:
        launcher["hosts"] = {h.name: [*h.roles, *(f"vehicle-{v}" for v in h.vehicles)] for h in self.plan.hosts}


class Fleet:
    def __init__(self, sc: Scenario, out: Path, *, realtime: float = 0.0, run_id: str | None = None,
                 log_level: str = "WARNING", rrd: bool = True, start_timeout_s: float = 60.0,
                 viewer_url: str | None = None, claimed: bool = False, restart_lost: bool = False,
                 auth: bool = True, hosts: HostPlan | None = None) -> None:
        self.sc, self.out = sc, out
        self.hosts = hosts  # fleet run --hosts: where each process runs (fleet/run/hosts.py)
        self.claimed = claimed  # the caller already holds the run folder (claim_run_folder)
        self.realtime = realtime
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.log_level = log_level
        self.rrd = rrd
        self.viewer_url = viewer_url  # a live viewer the recorder feeds (its owner is the caller)
        self.start_timeout_s = start_timeout_s
        self.auth = auth  # False only for measuring what authentication costs (bench_lockstep.py)
        self.children: list[Child] = []
        self.stop_requested: str | None = None
        self.stop_t: float | None = None  # when the launcher was asked to stop (SIGINT/SIGTERM)
        self.signalled: dict[str, float] = {}  # child name → when the launcher first signalled it
        self.restart_lost = restart_lost
        self._placement: LocalPlacement | HostsPlacement | None = None
        self._remote_out: str | None = None  # a non-shared recorder host's run folder (copied back at the end)
        self._specs: dict[str, ProcessSpec] = {}  # child name → what it runs
        self.lost: list[str] = []  # vehicle processes that died during the run (continue mode)

    def _start(self, spec: ProcessSpec) -> Child:
        """Start ``spec`` where its placement puts it."""
        assert self._placement is not None
        self._specs[spec.name] = spec
        return self._spawn(spec.name, ["-m", spec.module, *spec.args, *self._placement.session(spec).argv()])

    def _spawn(self, name: str, args: list[str]) -> Child:
        """Start the child ``name`` running ``python ARGS`` (``-m MODULE …``) through the placement."""
        assert self._placement is not None
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        child = Child(name, self._placement.popen(name, args, log_path), log_path)
        threading.Thread(target=child.wait_exit, name=f"wait-{name}", daemon=True).start()
        self.children.append(child)
        return child

    def _signal_all(self, sig: int, only: list[Child] | None = None) -> None:
        for c in only or self.children:
            self.signalled.setdefault(c.name, time.monotonic())
            if c.exited() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, sig)

    def _wait_all(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(c.exited() is not None for c in self.children):
                return True
            time.sleep(0.05)
        return all(c.exited() is not None for c in self.children)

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
        self.stop_t = self.stop_t or time.monotonic()

    def run(self) -> RunResult:
        """Run the fleet (:class:`RunFolderError` if the run folder is not this run's to take): the
        launch plan, placed on this host or on the hosts of ``hosts``."""
        if not self.claimed:
            claim_run_folder(self.out)
            self.claimed = True
        scenario_file = self.out / "scenario.toml"
        scenario_file.write_text(dump_scenario(self.sc), encoding="utf-8")
        self.launch_unix_s = time.time()  # startup_s (across hosts: their clocks agree, NTP)
        t0 = time.perf_counter()
        placement = self._placement = LocalPlacement(self, scenario_file) if self.hosts is None \
            else HostsPlacement(self, scenario_file, self.hosts)
        self._remote_out = placement.remote_out
        old = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        reason, code = "", 0
        try:
            placement.prepare()
            started: dict[str, Child] = {}
            for spec in launch_plan(self.sc, recorder_out=placement.recorder_out, realtime=self.realtime,
                                    start_timeout_s=self.start_timeout_s, rrd=self.rrd, viewer_url=self.viewer_url):
                started[spec.name] = child = self._start(spec)
                placement.started(spec, child)
            reason, code = self._watch(started["world"], started["recorder"])
        except RuntimeError as exc:
            reason, code = str(exc), 1
        finally:
            placement.stop()
            self._reap()
            failed = placement.close()
            if failed:
                reason, code = (f"{reason}; {failed}" if reason else failed), 1
            for s, h in old.items():
                signal.signal(s, h)
        wall = time.perf_counter() - t0
        metrics = self._annotate(code, reason, wall)
        return RunResult(exit_code=code, reason=reason, out=self.out, metrics=metrics)

    def _watch(self, world: Child, recorder: Child) -> tuple[str, int]:
        """Wait for the end; return (reason, exit code)."""
        failure = ""
        stop_sent = False
        survive = not self.sc.faults.abort_on_loss
        while True:
            if self.stop_requested and not stop_sent:
                stop_sent = True
                self.stop_t = self.stop_t or time.monotonic()
                failure = failure or f"interrupted ({self.stop_requested})"
                self._signal_all(signal.SIGTERM, [world])  # the world aborts the run for everyone
            for c in list(self.children):
                rc = c.exited()
                if rc not in (None, 0) and not failure and c is not world:
                    if rc == ABORTED_EXIT_CODE and self._is_vehicle(c):
                        continue  # it left because the world aborted the run: the world says why
                    if survive and self._is_vehicle(c) and self._lockstep_started():
                        self._vehicle_lost(c, rc)
                        continue  # before the first tick is recorded a death is a start-up failure
                    failure = f"{c.name} exited with code {rc} (log: {c.log})"
                    self._signal_all(signal.SIGTERM, [world])
            if world.exited() is not None:
                break
            time.sleep(0.05)
        wrc = world.exited()
        # the recorder finishes once it has every goodbye (or its grace period runs out); after a
        # failure it has the world's abort (3 s of grace) or nothing to wait for (a start-up failure)
        deadline = time.monotonic() + (8.0 if failure else 30.0)
        while recorder.exited() is None and time.monotonic() < deadline:
            if self.stop_requested and not stop_sent:
                stop_sent = True
            time.sleep(0.05)
        if recorder.exited() is None:
            self._signal_all(signal.SIGTERM, [recorder])
            with contextlib.suppress(subprocess.TimeoutExpired):
                recorder.proc.wait(timeout=10.0)
        others = [c for c in self.children if c not in (world, recorder)]
        deadline = time.monotonic() + (3.0 if failure else 10.0)
        while any(c.exited() is None for c in others) and time.monotonic() < deadline:
            time.sleep(0.05)
        # a lost vehicle (continue mode: the world held it, the recorder reports it) is no failure
        counted = [c for c in self.children if not (survive and c.name in self.lost)]
        if failure or wrc != 0 or any(c.exited() not in (0, None) for c in counted):
            return first_failure(counted, world, signalled=self.signalled, stop_t=self.stop_t,
                                 stop_reason=f"interrupted ({self.stop_requested})") or failure, 1
        return "", 0

    def _lockstep_started(self) -> bool:
        """Has the recorder written a first trace row (the header, then tick 0)? (A recorder on a
        host of its own writes there: then the world's tick-0 line says it.)"""
        if self._remote_out is not None:
            world = next((c for c in self.children if c.name == "world"), None)
            return world is not None and any(ln.startswith(TICK_MARK.format(k=0)) for ln in _lines(world.log))
        try:
            with open(self.out / "trace.csv", "rb") as f:
                return f.read(1 << 16).count(b"\n") >= 2
        except OSError:
            return False

    def _vehicle_lost(self, c: Child, rc: int) -> None:
        """A vehicle process died mid-run (continue mode): note it once, restart it once if asked."""
        if c.name in self.lost:
            return
        self.lost.append(c.name)
        if self.restart_lost and not c.name.endswith("-rejoin"):
            self._start(self._specs[c.name].rejoining())

    def _is_vehicle(self, c: Child) -> bool:
        spec = self._specs.get(c.name)
        return spec is not None and spec.role == "vehicle"

    def _startup_s(self) -> float | None:
        """Seconds from the launch to the world's tick 0 (the line it logs when the lockstep begins)."""
        world = next((c for c in self.children if c.name == "world"), None)
        if world is None:
            return None
        mark = TICK_MARK.format(k=0)
        for line in _lines(world.log):
            if line.startswith(mark):
                with contextlib.suppress(ValueError):
                    return max(0.0, float(line[len(mark):]) - self.launch_unix_s)
        return None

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
        startup = self._startup_s()
        if startup is not None:  # launch → tick 0; absent when the lockstep never began
            metrics["startup_s"] = metrics["launcher"]["startup_s"] = startup
        if self.lost:
            metrics["launcher"]["lost_processes"] = list(self.lost)
        if self._placement is not None:
            self._placement.annotate(metrics["launcher"])
        if code != 0 and metrics.get("status") == "completed":
            metrics["status"] = "failed"
            metrics["reason"] = reason
        path.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
        return metrics


WORLD_ABORT = re.compile(r"world: run aborted at tick (\d+): (.*)")  # world/node.py's last words (WorldNode.goodbye)
LOST = re.compile(r"(world|recorder|channel|vehicle) (\S+) disappeared")
ROLE_CHILD = {"world": "world", "recorder": "recorder", "channel": "channel"}  # role → child name (vehicle-ID)


def _exit_text(rc: int | None) -> str:
    if rc is not None and rc < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-rc).name}"
    return f"exited with code {rc}"


def _proc_state(pid: int) -> str:
    """What a live child is doing, from /proc/PID/stat: stopped, or running but silent."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "gone"
    return {"T": "stopped (SIGSTOP)", "t": "stopped by a tracer", "D": "in uninterruptible I/O",
            "Z": "exited"}.get(state, "alive but silent")


def first_failure(children: list[Child], world: Child, *, signalled: dict[str, float] | None = None,
                  stop_t: float | None = None, stop_reason: str = "interrupted") -> str:
    """The reason of a failed run: the first failure in time, with its process, tick and cause.

    A child's exit is a *cause* when it was not the launcher's doing and not a consequence of the
    world's abort: killed by a signal the launcher did not send, a traceback, or any code but 1 (a
    vehicle or the channel exits with 1, silently, when the world aborts or vanishes). The world's
    own abort reason (its last log line, ``run aborted at tick K: …``) is a cause unless it only
    names a lost process: then that process's own failure is the cause, or, if it is still alive,
    that it stopped responding (a paused process, a livelock). The launcher's own stop (Ctrl-C,
    SIGTERM) is a cause at the time it was asked. Consequences are reported only when no cause is
    known. Empty if no child failed."""
    signalled = signalled or {}
    by_name = {c.name: c for c in children}
    abort_k, abort_reason = None, ""
    if world.exited() not in (None, 0):
        for line in reversed(_lines(world.log)):
            m = WORLD_ABORT.search(line)
            if m:
                abort_k, abort_reason = int(m.group(1)), m.group(2)
                break
    causes: list[tuple[float, str]] = []
    effects: list[tuple[float, str]] = []
    if stop_t is not None:
        causes.append((stop_t, stop_reason))
    for c in children:
        rc = c.exited()
        if rc in (None, 0):
            continue
        t = c.exit_t if c.exit_t is not None else math.inf
        ours = c.name in signalled and signalled[c.name] <= t
        if c is world and abort_k is not None:
            lost = LOST.search(abort_reason)
            if abort_reason.startswith("interrupted"):
                effects.append((t, f"world at tick {abort_k}: {abort_reason}"))
            elif lost is not None:
                name = ROLE_CHILD.get(lost.group(1), f"vehicle-{lost.group(2)}")
                who = by_name.get(name)
                if who is None or who.exited() is None:  # alive: it stopped answering
                    state = _proc_state(who.proc.pid) if who is not None else "unknown"
                    causes.append((t, f"{name} stopped responding: the world lost it at tick {abort_k} "
                                      f"({state}; log: {who.log if who else '?'})"))
                else:
                    effects.append((t, f"world at tick {abort_k}: {abort_reason}"))
            else:
                causes.append((t, f"world at tick {abort_k}: {abort_reason} (log: {c.log})"))
            continue
        lines = _lines(c.log)
        last = lines[-1] if lines else ""
        traceback = any(ln.startswith("Traceback") for ln in lines)
        text = f"{c.name} {_exit_text(rc)}" + (f": {last}" if last else "") + f" (log: {c.log})"
        if ours or (rc in (1, ABORTED_EXIT_CODE) and not traceback):
            effects.append((t, text))
        else:
            causes.append((t, text))
    pick = min(causes or effects, default=None, key=lambda e: e[0])
    if pick is None:
        return ""
    reason = pick[1]
    if abort_k is not None and not reason.startswith(("world at tick", "interrupted")) \
            and "the world lost it" not in reason:
        reason += f"; the world aborted at tick {abort_k}: {abort_reason}"
    return reason


def _lines(path: Path) -> list[str]:
    try:
        return [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return []


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""
