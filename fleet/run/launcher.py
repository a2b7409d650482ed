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
import csv
import ctypes
import dataclasses
import io
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.bus.options import SessionOptions
from fleet.bus.session import PEER_LISTENERS, TICK_MARK, TLS_FILES, write_credentials, write_tls
from fleet.run import interrupt
from fleet.run.forkserver import ForkServer
from fleet.run.hosts import Host, HostPlan, fetch_folder
from fleet.run.logtail import LogPump, LogTail
from fleet.run.storage import STORAGE_EXIT_CODE, StorageError, write_whole
from fleet.run.trace import EVENT_NAMES, TIMING_COLUMNS, trace_names
from fleet.scenario.config import Scenario, dump_scenario
from fleet.scenario.faults import ABORTED_EXIT_CODE, CRASH_EXIT_CODE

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


def what_is(path: Path) -> str:
    """What stands at ``path`` where a folder was wanted: ``a file``, ``a symbolic link to a missing
    'x'`` (dangling), ``a symbolic link to a file``, ``a FIFO``, ``a socket``, ``a device``."""
    if path.is_symlink():
        try:
            target = os.readlink(path)
        except OSError:
            target = "?"
        if not path.exists():
            return f"a symbolic link to {target!r}, which does not exist"
        return f"a symbolic link to {what_is(path.resolve())}"
    try:
        mode = path.stat().st_mode
    except OSError:
        return "not reachable"
    if stat.S_ISREG(mode):
        return "a file"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a folder"


def claim_run_folder(out: Path) -> bool:
    """Make ``out`` this run's, atomically; True if the folder was created here.

    ``out`` may be missing (created, parents as needed) or an empty folder; the claim itself is the
    exclusive creation (``O_CREAT | O_EXCL``) of ``out/scenario.toml``, so of two runs started into
    one folder exactly one gets it, whatever their timing (no check-then-create race)."""
    made = False
    try:
        if (out.exists() or out.is_symlink()) and not out.is_dir():
            raise RunFolderError(f"{out} is {what_is(out)}, not a folder")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except FileExistsError:  # a parent that is not a folder
            raise RunFolderError(f"{out}: a parent is a file, not a folder") from None
        try:
            out.mkdir()
            made = True
        except FileExistsError:
            if not out.is_dir():
                raise RunFolderError(f"{out} is {what_is(out)}, not a folder") from None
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
    """A process of the run as the launcher sees it: its handle, its log file and, when the
    launcher reads its output (:class:`fleet.run.logtail.LogTail`), the tail of it in memory."""

    name: str
    proc: subprocess.Popen
    log: Path
    exit_t: float | None = None  # time.monotonic() of its exit, seen by its waiter thread
    tail: LogTail | None = None

    def exited(self) -> int | None:
        return self.proc.returncode if self.exit_t is not None else None

    def wait_exit(self) -> None:  # the waiter thread: the exit time to a few ms, whatever the poll rate
        self.proc.wait()
        self.exit_t = time.monotonic()

    def lines(self) -> list[str]:
        """Its output's last lines: from memory (all it wrote, once it has exited: up to 1 s for the
        pipe to drain), else from its log file."""
        if self.tail is None:
            return _lines(self.log)
        if self.exit_t is not None:
            self.tail.wait_closed(1.0)
        return self.tail.lines()

    def log_text(self) -> str:
        """``log: PATH`` for a reason, and what the file is missing when it could not be written."""
        broken = f", incomplete: {self.tail.write_error}" if self.tail is not None and self.tail.write_error else ""
        return f"log: {self.log}{broken}"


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
    world = ["--start-timeout", str(start_timeout_s), *(["--realtime", str(realtime)] if realtime > 0 else []),
             *(["--pipelined"] if os.environ.get("CPF_WORLD_PIPELINED", "0") == "1" else [])]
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
        # direct links (docs/keys.md §Trust) unless CPF_BUS_PEER=0: the listeners' endpoints
        self.listeners = {} if os.environ.get("CPF_BUS_PEER", "1") == "0" else \
            {r: f"tcp/127.0.0.1:{free_port()}" for r in PEER_LISTENERS}

    def prepare(self) -> None:
        f = self.fleet
        bus_json = os.open(f.out / "bus.json", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(bus_json, 0o600)  # the endpoint is the owner's business only
        with os.fdopen(bus_json, "w") as fh:
            fh.write(json.dumps({"run_id": f.run_id, "endpoint": self.endpoint,
                                 **({"listeners": self.listeners} if self.listeners else {})}) + "\n")
        if f.auth:
            self.creds = write_credentials(f.out / "credentials", secrets.token_bytes(32), list(f.sc.vehicle_ids),
                                           peer=bool(self.listeners))
        if os.environ.get("FLEET_FORKSERVER", "1") != "0":  # importing while the world starts
            (f.out / "logs").mkdir(parents=True, exist_ok=True)
            parent = os.getpid()
            cache = os.environ.get("CPF_SOLVER_CACHE", "").strip().lower()
            compiling = bool(cache) and cache not in SOLVER_CACHE_OFF
            log = f.out / "logs" / "forkserver.log"
            tail = LogTail(log)
            w = f.pump.pipe(tail)
            try:
                self.forks = ForkServer("vehicle", child_env(), log, preexec=lambda: _die_with_parent(parent),
                                        preload=VEHICLE_PRELOAD, scenario=self.scenario_file,
                                        precompile=PRECOMPILE if compiling else "", stderr=w)
            finally:
                os.close(w)
            f.supervise(Child("forkserver", self.forks.proc, log, tail=tail))
            if compiling:  # every vehicle's solvers in the cache before the world's start timeout runs
                deadline = time.monotonic() + PRECOMPILE_TIMEOUT_S
                while not self.forks.wait_ready(0.2) and time.monotonic() < deadline and not f.stop_requested \
                        and self.forks.proc.poll() is None:
                    pass

    def session(self, spec: ProcessSpec) -> SessionOptions:
        world = spec.role == "world"
        cred = self.creds.get((spec.role, spec.pid))  # a path on the command line, never the secret
        connect = () if world else (self.endpoint,)
        listen = (self.endpoint,) if world else ()
        # the recorder stays a client of the world
        peer = bool(self.listeners) and spec.role in ("world", "vehicle", *self.listeners)
        if peer and spec.role in self.listeners:
            listen = (self.listeners[spec.role],)
        elif peer and spec.role == "vehicle":
            connect = (self.endpoint, *self.listeners.values())
        return SessionOptions(run_id=self.fleet.run_id, scenario=str(self.scenario_file),
                              connect=connect, listen=listen, peer=peer,
                              credentials=None if cred is None else str(cred), log_level=self.fleet.log_level)

    def popen(self, name: str, args: list[str], log_path: Path, out_fd: int) -> Any:
        """Start ``python ARGS``: a fork of the fork server for a vehicle, else an interpreter of its
        own; its output to ``out_fd`` (the launcher's pipe)."""
        parent = os.getpid()
        if self.forks is not None and args[:2] == ["-m", "vehicle"]:
            return self.forks.spawn(name, args[2:], log_path, out_fd=out_fd)
        return subprocess.Popen([sys.executable, "-P", *args], stdout=out_fd, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=child_env(), start_new_session=True,
                                preexec_fn=lambda: _die_with_parent(parent))

    def started(self, spec: ProcessSpec, child: Child) -> None:
        """After the world: its port open before anyone connects (at once if it died: with why;
        nothing more to wait for once the launcher is asked to stop)."""
        if spec.role != "world":  # the listeners are not waited for: a peer retries its links (20 ms)
            return
        alive = lambda: child.exited() is None and not self.fleet.stop_requested  # noqa: E731
        if not wait_port(self.port, time.monotonic() + 30.0, alive=alive) and not self.fleet.stop_requested:
            if child.exited() is not None:  # it died during start-up: say so at once, with why
                lines = child.lines()
                raise RuntimeError(f"world {_exit_text(child.exited())} during start-up: "
                                   f"{lines[-1] if lines else ''} ({child.log_text()})")
            raise RuntimeError(f"the world process did not open {self.endpoint} (see {child.log})")

    def stop(self) -> None:
        """Before the reap: nothing (the children are signalled directly)."""

    def close(self) -> str:
        """After the reap: the fork server goes (at once after an interrupt: a vehicle it was
        still forking dies with it), the run's secret dies with its folder."""
        if self.forks is not None:
            self.forks.close(0.0 if self.fleet.stop_requested else 10.0)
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

    def popen(self, name: str, args: list[str], log_path: Path, out_fd: int) -> Any:
        host, files = self.placed[name]
        parent = os.getpid()
        proc = subprocess.Popen(host.command(args[1:]), stdout=out_fd, stderr=subprocess.STDOUT,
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


INTERRUPT_GRACE_S = 2.0  # after Ctrl-C or SIGTERM: how long every process has to leave before SIGKILL
WORLD_GRACE_S = 10.0  # after a failure: how long the world has to abort (its stay for the recorder: 5 s)
WORLD_ABORT_TEXT = "world: run aborted at tick "  # world/node.py's last words (WorldNode.last_words)
WORLD_GONE_TEXTS = (": the world vanished", ": world process lost")  # a follower's, the recorder's last words


@dataclass(frozen=True)
class Snapshot:
    """What each live process was doing (``states``: child name → :func:`_proc_state`) at the
    moment ``who`` said ``event``: ``world-abort`` (the world's abort line) or ``world-lost`` (a
    process lost the world). A process that stopped answering is named with the state it had then,
    not with what it did later (a paused process continued afterwards exits like a consequence)."""

    t: float
    event: str
    who: str
    states: dict[str, str]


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
        self.helpers: list[Child] = []  # supervised like the children, ended by their placement (the fork server)
        self.stop_requested: str | None = None
        self.stop_t: float | None = None  # when the launcher was asked to stop (SIGINT/SIGTERM)
        self.signalled: dict[str, float] = {}  # child name → when the launcher first signalled it
        self.restart_lost = restart_lost
        self.snapshots: list[Snapshot] = []
        self.pump: LogPump | None = None  # reads every child's output (fleet/run/logtail.py)
        self._placement: LocalPlacement | HostsPlacement | None = None
        self._remote_out: str | None = None  # a non-shared recorder host's run folder (copied back at the end)
        self._specs: dict[str, ProcessSpec] = {}  # child name → what it runs
        self._judged: set[str] = set()  # children whose non-zero exit the watch has looked at
        self.lost: list[str] = []  # vehicle processes that died during the run (continue mode)

    def _start(self, spec: ProcessSpec) -> Child:
        """Start ``spec`` where its placement puts it."""
        assert self._placement is not None
        self._specs[spec.name] = spec
        return self._spawn(spec.name, ["-m", spec.module, *spec.args, *self._placement.session(spec).argv()])

    def _spawn(self, name: str, args: list[str]) -> Child:
        """Start the child ``name`` running ``python ARGS`` (``-m MODULE …``) through the placement,
        its output into the launcher's pump (its log file and its tail in memory)."""
        assert self._placement is not None and self.pump is not None
        logs = self.out / "logs"
        with contextlib.suppress(OSError):
            logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        tail = LogTail(log_path, watch=self._watches(name))
        w = self.pump.pipe(tail)
        try:
            proc = self._placement.popen(name, args, log_path, w)
        finally:
            os.close(w)
        child = Child(name, proc, log_path, tail=tail)
        threading.Thread(target=child.wait_exit, name=f"wait-{name}", daemon=True).start()
        self.children.append(child)
        return child

    def supervise(self, child: Child) -> None:
        """Watch ``child`` (a helper of the placement: the fork server) like a process of the run:
        its death is a failure, named with its exit status; its placement ends it."""
        threading.Thread(target=child.wait_exit, name=f"wait-{child.name}", daemon=True).start()
        self.helpers.append(child)

    def _watches(self, name: str) -> dict[str, Any]:
        """The lines of ``name``'s output the launcher acts on as they come (on the pump's thread)."""
        if name == "world":  # its tick 0 (startup_s), its abort: what everyone was doing then
            return {TICK_MARK.format(k=0): lambda _line: None,
                    WORLD_ABORT_TEXT: lambda _line: self._snapshot("world-abort", name)}
        return dict.fromkeys(WORLD_GONE_TEXTS, lambda _line: self._snapshot("world-lost", name))

    def _snapshot(self, event: str, who: str) -> None:
        world = next((c for c in self.children if c.name == "world"), None)
        if event == "world-lost" and world is not None and world.tail is not None and self.pump is not None:
            self.pump.drain(world.tail)  # its abort line, written before it left, comes first
        states = {c.name: _proc_state(c.proc.pid) for c in [*self.children, *self.helpers] if c.exited() is None}
        self.snapshots.append(Snapshot(time.monotonic(), event, who, states))

    def _signal_all(self, sig: int, only: list[Child] | None = None) -> None:
        """``sig`` to each child's process group (``only``: those), SIGCONT after it: a paused
        (SIGSTOP) process acts on it too."""
        for c in self.children if only is None else only:
            self.signalled.setdefault(c.name, time.monotonic())
            if c.exited() is None:
                for s in (sig, signal.SIGCONT) if sig != signal.SIGKILL else (sig,):
                    try:
                        os.killpg(c.proc.pid, s)
                    except ProcessLookupError:  # a fork not yet in its own session
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(c.proc.pid, s)
                    except PermissionError:
                        pass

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
        self.stop_requested = self.stop_requested or signal.Signals(signum).name
        self.stop_t = self.stop_t or time.monotonic()

    def run(self) -> RunResult:
        """Run the fleet (:class:`RunFolderError` if the run folder is not this run's to take): the
        launch plan, placed on this host or on the hosts of ``hosts``. Ctrl-C or SIGTERM at any
        moment (even before this call, while the ``fleet`` command was starting: fleet/run/interrupt.py)
        stops every process within :data:`INTERRUPT_GRACE_S` and exits 130 or 143."""
        if not self.claimed:
            claim_run_folder(self.out)
            self.claimed = True
        old = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        early = interrupt.pending()
        if early is not None:
            self._request_stop(getattr(signal, early), None)
        self.launch_unix_s = time.time()  # startup_s (across hosts: their clocks agree, NTP)
        t0 = time.perf_counter()
        self.pump = LogPump()
        reason, code = "", 0
        placement = None
        try:
            scenario_file = self.out / "scenario.toml"
            scenario_file.write_text(dump_scenario(self.sc), encoding="utf-8")
            placement = self._placement = LocalPlacement(self, scenario_file) if self.hosts is None \
                else HostsPlacement(self, scenario_file, self.hosts)
            self._remote_out = placement.remote_out
            placement.prepare()
            started: dict[str, Child] = {}
            for spec in launch_plan(self.sc, recorder_out=placement.recorder_out, realtime=self.realtime,
                                    start_timeout_s=self.start_timeout_s, rrd=self.rrd, viewer_url=self.viewer_url):
                if self.stop_requested:
                    break  # nothing more starts once the launcher is asked to stop
                started[spec.name] = child = self._start(spec)
                placement.started(spec, child)
            reason, code = self._watch(started.get("world"), started.get("recorder"))
        except RuntimeError as exc:
            reason, code = (self._stop_everything() if self.stop_requested else (str(exc), 1))
        except OSError as exc:  # the run folder cannot be written (bus.json, credentials: a full disk)
            where = exc.filename or self.out
            reason, code = f"launcher: cannot write the run folder: {exc.strerror or exc} ({where})", 1
            if self.stop_requested:
                reason, code = self._stop_everything()
        finally:
            failed = ""
            if placement is not None:
                placement.stop()
                self._reap()
                failed = placement.close()
            else:
                self._reap()
            if failed:
                reason, code = (f"{reason}; {failed}" if reason else failed), (code or 1)
            self.pump.close()
            for s, h in old.items():
                signal.signal(s, h)
        wall = time.perf_counter() - t0
        metrics = self._annotate(code, reason, wall)
        return RunResult(exit_code=code, reason=reason, out=self.out, metrics=metrics)

    def _watch(self, world: Child | None, recorder: Child | None) -> tuple[str, int]:
        """Wait for the end; return (reason, exit code)."""
        failure = ""
        survive = not self.sc.faults.abort_on_loss
        told: float | None = None  # when the world was told to abort after a failure
        while world is not None:
            if self.stop_requested:
                return self._stop_everything()
            failure = self._judge_exits(world, survive) or failure
            if failure and told is None:
                told = time.monotonic()
                self._signal_all(signal.SIGTERM, [world])  # the world aborts the run for everyone
            if world.exited() is not None:
                break
            if told is not None and time.monotonic() - told > WORLD_GRACE_S:
                self._signal_all(signal.SIGKILL, [world])  # it cannot abort (paused, hung)
            time.sleep(0.05)
        if world is None:  # asked to stop before the world was started
            return self._stop_everything()
        wrc = world.exited()
        # the recorder finishes once it has every goodbye (or its grace period runs out); after a
        # failure it has the world's abort (3 s of grace) or nothing to wait for (a start-up failure)
        if recorder is not None:
            deadline = time.monotonic() + (8.0 if failure or wrc != 0 else 30.0)
            while recorder.exited() is None and time.monotonic() < deadline:
                if self.stop_requested:
                    return self._stop_everything()
                time.sleep(0.05)
            if recorder.exited() is None:
                self._signal_all(signal.SIGTERM, [recorder])
                with contextlib.suppress(subprocess.TimeoutExpired):
                    recorder.proc.wait(timeout=10.0)
        others = [c for c in self.children if c not in (world, recorder)]
        deadline = time.monotonic() + (3.0 if failure else 10.0)
        while any(c.exited() is None for c in others) and time.monotonic() < deadline:
            if self.stop_requested:
                return self._stop_everything()
            time.sleep(0.05)
        failure = self._judge_exits(world, survive) or failure  # exits seen only after the world's end
        counted = self._counted(survive)
        if failure or wrc != 0 or any(c.exited() not in (0, None) for c in counted):
            return self._first_failure(world, survive) or failure, 1
        return "", 0

    def _counted(self, survive: bool) -> list[Child]:
        """The processes whose exits judge the run: a lost vehicle (continue mode: the world held
        it, the recorder reports it) is no failure; the helpers are."""
        return [c for c in self.children if not (survive and c.name in self.lost)] + self.helpers

    def _first_failure(self, world: Child | None, survive: bool) -> str:
        if world is None:
            return f"interrupted ({self.stop_requested})" if self.stop_requested else ""
        return first_failure(self._counted(survive), world, signalled=self.signalled, stop_t=self.stop_t,
                             stop_reason=f"interrupted ({self.stop_requested})", snapshots=self.snapshots)

    def _judge_exits(self, world: Child, survive: bool) -> str:
        """Look at every exit not looked at yet: a lost vehicle (noted), a vehicle that left after
        the world's abort (nothing), or a failure (its text, the first only)."""
        failure = ""
        for c in [*self.children, *self.helpers]:
            rc = c.exited()
            if rc in (None, 0) or c is world or c.name in self._judged:
                continue
            self._judged.add(c.name)
            if c.name in self.signalled and self.signalled[c.name] <= (c.exit_t or math.inf):
                continue  # the launcher's own doing (a stop, the reap): a consequence, judged by first_failure
            if self._is_vehicle(c):
                if rc == ABORTED_EXIT_CODE:
                    continue  # it left because the world aborted the run: the world says why
                if survive and (self._lockstep_started() or self._crashed_as_scheduled(c, rc)):
                    self._vehicle_lost(c, rc)
                    continue  # before the first tick a death is a start-up failure
            failure = failure or f"{c.name} {_exit_text(rc)} ({c.log_text()})"
        return failure

    def _crashed_as_scheduled(self, c: Child, rc: int) -> bool:
        """A vehicle's exit by its scheduled crash (``[[faults.events]]``): after tick 0 by
        construction, a loss whatever the launcher has seen of the world yet."""
        spec = self._specs.get(c.name)
        return rc == CRASH_EXIT_CODE and spec is not None and \
            self.sc.faults.crash_tick(spec.pid, self.sc.time.tick_s) is not None

    def _stop_everything(self) -> tuple[str, int]:
        """Ctrl-C or SIGTERM: every process is told at once (SIGTERM: each ends its loop and says
        goodbye, the recorder flushes and writes metrics.json), SIGKILL for any still there after
        :data:`INTERRUPT_GRACE_S`; the reason is the first failure in time (the interrupt, unless
        something failed before it) and the exit code 128 + the signal's number for an interrupt."""
        self.stop_t = self.stop_t or time.monotonic()
        self._signal_all(signal.SIGTERM)
        deadline = self.stop_t + INTERRUPT_GRACE_S
        while time.monotonic() < deadline and any(c.exited() is None for c in self.children):
            time.sleep(0.05)
        if any(c.exited() is None for c in self.children):
            self._signal_all(signal.SIGKILL)
            self._wait_all(1.0)
        world = next((c for c in self.children if c.name == "world"), None)
        survive = not self.sc.faults.abort_on_loss
        if world is not None:
            self._judge_exits(world, survive)
        reason = self._first_failure(world, survive) or f"interrupted ({self.stop_requested})"
        assert self.stop_requested is not None
        return reason, interrupt.exit_code(self.stop_requested) if reason.startswith("interrupted (") else 1

    def _lockstep_started(self) -> bool:
        """Has the world begun tick 0 (its line ``world: tick 0 starts …``, which it logs before it
        sends the first measurement)? Else, for a world whose output is not read here, has the
        recorder written a first trace row?"""
        world = next((c for c in self.children if c.name == "world"), None)
        if world is not None and world.tail is not None:
            return world.tail.first(TICK_MARK.format(k=0)) is not None
        if self._remote_out is not None:
            return world is not None and any(ln.startswith(TICK_MARK.format(k=0)) for ln in world.lines())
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
        if self.restart_lost and not c.name.endswith("-rejoin") and not self.stop_requested:
            self._start(self._specs[c.name].rejoining())

    def _is_vehicle(self, c: Child) -> bool:
        spec = self._specs.get(c.name)
        return spec is not None and spec.role == "vehicle"

    def _world_line(self, text: str) -> str | None:
        world = next((c for c in self.children if c.name == "world"), None)
        if world is None:
            return None
        if world.tail is not None and world.tail.first(text) is not None:
            return world.tail.first(text)
        return next((ln for ln in world.lines() if text in ln), None)

    def _startup_s(self) -> float | None:
        """Seconds from the launch to the world's tick 0 (the line it logs when the lockstep begins)."""
        mark = TICK_MARK.format(k=0)
        line = self._world_line(mark)
        if line is not None:
            with contextlib.suppress(ValueError):
                return max(0.0, float(line[line.index(mark) + len(mark):]) - self.launch_unix_s)
        return None

    def _world_ticks(self) -> int:
        """How far the world got, from its own lines: the tick of its abort, else of its last mark
        (tick 0, 10 and the end), else 0 (the lockstep never began)."""
        world = next((c for c in self.children if c.name == "world"), None)
        ticks = 0
        for line in world.lines() if world is not None else []:
            m = WORLD_ABORT.search(line) or WORLD_TICK.search(line)
            if m:
                ticks = max(ticks, int(m.group(1)))
        return ticks

    def _fallback_metrics(self, interrupted: bool, reason: str) -> dict[str, Any]:
        """metrics.json when the recorder wrote none: the run's identity and how far the world got."""
        ticks = self._world_ticks()
        why = reason if interrupted else "the recorder wrote no metrics" + (f": {reason}" if reason else "")
        return {"run_id": self.run_id, "scenario": self.sc.scenario.name, "seed": self.sc.scenario.seed,
                "status": "interrupted" if interrupted else "failed", "reason": why,
                "ticks": ticks, "sim_time_s": ticks * self.sc.time.tick_s, "vehicles": {},
                "verdict": {"ok": False, "failures": []}}

    def _ensure_headers(self) -> None:
        """Every CSV of the run folder with at least its header, whatever stopped the run and when
        (the recorder writes them as it starts; a run stopped before has none of its own)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for name, header in (("trace.csv", trace_names(self.sc.vehicle_ids, self.sc.cooperation.enabled)),
                             ("timing.csv", TIMING_COLUMNS), ("events.csv", EVENT_NAMES)):
            path = self.out / name
            with contextlib.suppress(OSError):
                if path.is_file() and path.stat().st_size > 0:
                    continue
                buf.seek(0)
                buf.truncate()
                w.writerow(header)
                path.write_text(buf.getvalue(), encoding="utf-8")

    def _annotate(self, code: int, reason: str, wall: float) -> dict:
        """Add the launcher's view (exit codes, total wall time) to metrics.json, and say there what
        the launcher knows better than the recorder: an interrupt (status ``interrupted``, the
        signal the launcher got), a failure the recorder did not see (status ``failed``)."""
        path = self.out / "metrics.json"
        interrupted = code in interrupt.EXIT_CODES.values() and reason.startswith("interrupted (")
        try:
            metrics = json.loads(path.read_text())
            if not isinstance(metrics, dict):
                raise ValueError("not an object")
        except (OSError, ValueError):
            metrics = self._fallback_metrics(interrupted, reason)
        metrics["launcher"] = {
            "exit_code": code,
            "reason": reason,
            "run_id": self.run_id,
            "wall_time_s": wall,
            "processes": {c.name: c.proc.returncode for c in [*self.children, *self.helpers]},
        }
        world_ticks = self._world_ticks()
        if isinstance(metrics.get("ticks"), int) and world_ticks > metrics["ticks"]:  # the recorder missed the end
            metrics["ticks"], metrics["sim_time_s"] = world_ticks, world_ticks * self.sc.time.tick_s
        startup = self._startup_s()
        if startup is not None:  # launch → tick 0; absent when the lockstep never began
            metrics["startup_s"] = metrics["launcher"]["startup_s"] = startup
        if self.lost:
            metrics["launcher"]["lost_processes"] = list(self.lost)
        if self._placement is not None:
            self._placement.annotate(metrics["launcher"])
        status = "interrupted" if interrupted else "failed" if code != 0 and metrics.get("status") in (
            "completed", "interrupted") else None
        if status is not None:  # the launcher's reason: the recorder saw only what it caused
            metrics["status"], metrics["reason"] = status, reason
            verdict = metrics.get("verdict")
            if isinstance(verdict, dict):
                failures = [f for f in verdict.get("failures", []) if not str(f).startswith("run ")]
                verdict["failures"] = [f"run {status}: {reason}", *failures]
                verdict["ok"] = False
        self._ensure_headers()
        try:
            write_whole(path, json.dumps(metrics, indent=2, sort_keys=True) + "\n")
        except StorageError as exc:  # the run's result is still returned (and printed)
            metrics["launcher"]["metrics_write_error"] = str(exc)
        return metrics


WORLD_ABORT = re.compile(r"world: run aborted at tick (\d+): (.*)")  # world/node.py's last words (WorldNode.last_words)
WORLD_TICK = re.compile(r"world: tick (\d+) starts at unix time ")  # fleet.bus.session.TICK_MARK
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


GONE_STATES = ("exited", "gone")  # what _proc_state says of a process that is no longer running


def first_failure(children: list[Child], world: Child, *, signalled: dict[str, float] | None = None,
                  stop_t: float | None = None, stop_reason: str = "interrupted",
                  snapshots: list[Snapshot] | tuple[Snapshot, ...] = ()) -> str:
    """The reason of a failed run: the first failure in time, with its process, tick and cause.

    A child's exit is a *cause* when it was not the launcher's doing and not a consequence of the
    world's abort: killed by a signal the launcher did not send, a traceback, or any code but 1 (a
    vehicle or the channel exits with 1, silently, when the world aborts or vanishes); the
    recorder's :data:`fleet.run.storage.STORAGE_EXIT_CODE` is named by its own last line
    (``recorder: No space left on device (RUN/trace.csv)``). The world's own abort reason (its
    last log line, ``run aborted at tick K: …``) is a cause unless it only names a lost process:
    then that process's own failure is the cause (even when it exited after the world gave up on
    it: a recorder still writing metrics.json after a full disk), or, if it was still running when
    the world aborted (``snapshots``: what each process was doing then; without one, now), that it
    stopped responding, with its state then (a paused process, a livelock). A process that lost
    the world before the world's abort line, while the world was still running (a paused or hung
    world), makes that the cause: ``world stopped responding``. The launcher's own stop (Ctrl-C,
    SIGTERM) is a cause at the time it was asked. Consequences are reported only when no cause is
    known. Empty if no child failed."""
    signalled = signalled or {}
    by_name = {c.name: c for c in children}
    abort_k, abort_reason = None, ""
    if world.exited() not in (None, 0):
        for line in reversed(world.lines()):
            m = WORLD_ABORT.search(line)
            if m:
                abort_k, abort_reason = int(m.group(1)), m.group(2)
                break
    causes: list[tuple[float, str]] = []
    effects: list[tuple[float, str]] = []
    if stop_t is not None:
        causes.append((stop_t, stop_reason))
    at_abort = next((snap for snap in snapshots if snap.event == "world-abort"), None)
    for snap in snapshots:  # a process lost the world while the world was still running
        if snap.event == "world-abort":
            break  # lost after the world's abort: it was ending, not hung
        state = snap.states.get(world.name)
        if snap.event == "world-lost" and state is not None and state not in GONE_STATES:
            causes.append((snap.t, f"world stopped responding: {snap.who} lost it ({state}; {world.log_text()})"))
            break
    def own_cause(c: Child | None) -> bool:
        """Did ``c`` end by its own failure (not the launcher's doing, not the world's abort)?"""
        rc = c.exited() if c is not None else None
        if c is None or rc in (None, 0) or c is world:
            return False
        t = c.exit_t if c.exit_t is not None else math.inf
        ours = c.name in signalled and signalled[c.name] <= t
        return not ours and (rc not in (1, ABORTED_EXIT_CODE) or any(ln.startswith("Traceback") for ln in c.lines()))

    for c in children:
        rc = c.exited()
        if rc in (None, 0):
            continue
        t = c.exit_t if c.exit_t is not None else math.inf
        if c is world and abort_k is not None:
            lost = LOST.search(abort_reason)
            if abort_reason.startswith("interrupted"):
                effects.append((t, f"world at tick {abort_k}: {abort_reason}"))
            elif lost is not None:
                name = ROLE_CHILD.get(lost.group(1), f"vehicle-{lost.group(2)}")
                who = by_name.get(name)
                if at_abort is not None:  # what it was doing when the world gave up on it
                    state = at_abort.states.get(name, "gone")
                else:
                    state = _proc_state(who.proc.pid) if who is not None and who.exited() is None else "gone"
                if own_cause(who):  # it failed itself (a full disk) and was still ending when the world gave up
                    effects.append((t, f"world at tick {abort_k}: {abort_reason}"))
                elif who is None or state not in GONE_STATES:  # running then: it stopped answering
                    causes.append((t, f"{name} stopped responding: the world lost it at tick {abort_k} "
                                      f"({state}; {who.log_text() if who else 'log: ?'})"))
                else:
                    effects.append((t, f"world at tick {abort_k}: {abort_reason}"))
            else:
                causes.append((t, f"world at tick {abort_k}: {abort_reason} ({c.log_text()})"))
            continue
        lines = c.lines()
        last = lines[-1] if lines else ""
        if rc == STORAGE_EXIT_CODE and last:  # the recorder's own words: "recorder: No space left on device (…)"
            text = f"{last.removeprefix('error: ')} ({c.log_text()})"
        else:
            text = f"{c.name} {_exit_text(rc)}" + (f": {last}" if last else "") + f" ({c.log_text()})"
        (causes if own_cause(c) else effects).append((t, text))
    pick = min(causes or effects, default=None, key=lambda e: e[0])
    if pick is None:
        return ""
    reason = pick[1]
    if abort_k is not None and not reason.startswith(("world at tick", "interrupted", "world stopped")) \
            and "the world lost it" not in reason and not abort_reason.startswith("interrupted"):
        reason += f"; the world aborted at tick {abort_k}: {abort_reason}"
    return reason


def _lines(path: Path) -> list[str]:
    try:
        return [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return []
