"""``fleet sweep`` and ``fleet sensitivity``: batches of isolated fleet runs, in parallel (docs/experiments.md).

    fleet sweep SCENARIO --grid KEY=V1,V2,… [--grid …] [--seeds K] [--jobs J] [--out DIR [--resume]] [--set …]
                                    the product of the grids × K seeds, one full fleet per point
    fleet sensitivity SCENARIO [--samples FILE] [--samples-only 1-5,19] [--jobs J] [--out DIR [--resume]] [--set …]
                                    the thesis's §6.3: the nominal plant and 30 sampled Mares plants

``--resume`` completes a batch in its folder: runs whose ``metrics.json`` says completed are
kept, the others run again (the plan in ``sweep.json``/``sensitivity.json`` must agree).

Where it sits: above the launcher; fleet/cli.py parses the command lines into the frozen
:class:`SweepOptions` and :class:`SensitivityOptions` that :func:`cmd_sweep` and
:func:`cmd_sensitivity` take. Each run of a batch is a complete ``fleet run … --out DIR``
in a child process of its own (``python -m fleet.cli run``), so every run has its own run id,
its own free port and its own processes, and concurrent runs never hear each other. A
:class:`BatchRunner` keeps ``--jobs`` of them going from a thread pool (the work happens in the
children), shows one progress line on stderr, turns a failed run into a row with its exit
status, and on Ctrl-C (or SIGTERM) starts nothing new and sends SIGINT to each running
``fleet run``, whose launcher then stops its fleet cleanly (the signals are counted by a handler,
never raised into the thread pool's wait: ``_Stops``). Every scenario of a batch is loaded
and validated before anything starts (bad input: exit 2, one line, nothing written).

Why children and not ``Fleet(...).run()`` on worker threads: ``Fleet.run`` installs SIGINT and
SIGTERM handlers with ``signal.signal``, which raises ``ValueError`` outside the main thread.
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import importlib.resources
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TextIO

from fleet.analysis.tables import csv_value, markdown_table, write_dict_csv
from fleet.run.folder import RunFileError, RunFolder
from fleet.run.hints import install_hint
from fleet.run.metrics import CONVERGE_THRESHOLD_M
from fleet.run.options import ScenarioOptions, Setting
from fleet.scenario.schema import ScenarioError

STOP_GRACE_S = 45.0  # after SIGINT, how long a run may take to abort before it gets SIGKILL
NOT_STARTED = "not_started"
TIMEOUT = "timeout"
SAMPLES_RESOURCE = "data/mares_plant_samples.csv"

# The child: ``python -m fleet.cli run …`` with PR_SET_PDEATHSIG set first, so a `fleet run` never
# outlives a killed batch (its launcher then aborts its own fleet). Set here rather than with
# Popen(preexec_fn=…), which is unsafe in a process with threads. argv[1] is the batch's pid.
_CHILD = """\
import ctypes, os, runpy, signal, sys
try:
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)
sys.argv = ["fleet", *sys.argv[2:]]
runpy.run_module("fleet.cli", run_name="__main__", alter_sys=True)
"""


# -- the options of a batch (fleet/cli.py parses them) -------------------------------------------
@dataclass(frozen=True)
class BatchOptions:
    """How a batch runs its fleets: the options ``fleet sweep`` and ``fleet sensitivity`` share.

    ``jobs``: runs at a time (None: the cores here, or the cluster's worker threads); ``out``: the
    batch folder (None: ``runs/<kind>-<name>-<time>``); ``run_timeout_s``: a run's wall-time limit;
    ``rrd``: each run writes its run.rrd; ``resume``: complete the batch in ``out``;
    ``log_level``: of every run's processes; ``cluster``/``cluster_tls``: the Dask scheduler's
    address and the folder of its certificates (fleet/analysis/cluster.py)."""

    jobs: int | None = None
    out: str | None = None
    run_timeout_s: float | None = None
    rrd: bool = False
    resume: bool = False
    log_level: str = "WARNING"
    cluster: str | None = None
    cluster_tls: str | None = None


@dataclass(frozen=True)
class SweepOptions:
    """``fleet sweep``: the base scenario, the ``--grid KEY=V1,V2,…`` items as given, the seeds per
    grid point and how the batch runs."""

    scenario: ScenarioOptions
    batch: BatchOptions = field(default_factory=BatchOptions)
    grid: tuple[str, ...] = ()
    seeds: int = 1


@dataclass(frozen=True)
class SensitivityOptions:
    """``fleet sensitivity``: the scenario, the samples file (None: the thesis's 30 plants) and
    ``--samples-only`` as given, and how the batch runs."""

    scenario: ScenarioOptions
    batch: BatchOptions = field(default_factory=BatchOptions)
    samples: str | None = None
    samples_only: str | None = None


# -- command-line values ------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    key: str
    values: tuple[Setting, ...]


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,…`` at the commas outside brackets, braces and quotes (``[0,1],[2,3]`` is two)."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


def parse_grid(item: str) -> Grid:
    from fleet.scenario.config import parse_value

    key, sep, rest = item.partition("=")
    key = key.strip()
    values = split_values(rest) if sep else []
    if not key or not values or any(not v for v in values):
        raise ScenarioError("--grid", item, "expected KEY=V1,V2,… (no empty value)")
    return Grid(key, tuple(Setting(key, v, parse_value(v)) for v in values))


def _scenario_spec(spec: str) -> str:
    """A scenario file as an absolute path (the record in sweep.json works from anywhere)."""
    p = Path(spec)
    return str(p.resolve()) if p.is_file() else spec


def _run_argv(scenario: ScenarioOptions, batch: BatchOptions, settings: Sequence[Setting], *,
              seed: int) -> tuple[str, ...]:
    """Arguments of ``fleet run`` (after ``run``, before ``--out``) for one run of a batch."""
    argv = [_scenario_spec(scenario.scenario), "--seed", str(seed)]
    if scenario.preset is not None:
        argv += ["--preset", scenario.preset]
    if scenario.duration_s is not None:
        argv += ["--duration", repr(scenario.duration_s)]
    if scenario.controller:
        argv += ["--controller", scenario.controller]
    if scenario.solver:
        argv += ["--solver", scenario.solver]
    for s in settings:
        argv += ["--set", s.arg]
    argv += ["--log-level", batch.log_level or "WARNING"]
    if not batch.rrd:
        argv.append("--no-rrd")
    return tuple(argv)


def batch_folder(batch: BatchOptions, kind: str, name: str) -> Path:
    """The batch folder: new or empty, or with ``--resume`` the folder of the same batch to complete."""
    if batch.resume and not batch.out:
        raise ScenarioError("--resume", "", "needs --out DIR, the batch folder to complete")
    out = Path(batch.out) if batch.out else Path("runs") / (
        f"{kind}-{name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and not out.is_dir():
        raise ScenarioError("--out", str(out), "is a file")
    if out.exists() and any(out.iterdir()) and not batch.resume:
        raise ScenarioError("--out", str(out), "folder exists and is not empty (--resume completes a batch there)")
    return out


def write_plan(out: Path, name: str, plan: dict[str, Any], *, resume: bool) -> None:
    """``DIR/<name>`` (sweep.json, sensitivity.json): the batch's plan. With ``--resume`` in a
    folder that has one, every run of both plans must have the same ``fleet run`` arguments (a
    resumed batch may add runs, e.g. more ``--samples-only``, never change one)."""
    path = out / name
    text = json.dumps(plan, indent=2) + "\n"
    if resume and path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            old = None
        old = old if isinstance(old, dict) else None
        before = {r.get("folder"): r.get("fleet_run") for r in (old or {}).get("runs") or [] if isinstance(r, dict)}
        clash = [r["folder"] for r in plan["runs"] if r["folder"] in before and before[r["folder"]] != r["fleet_run"]]
        if not isinstance(old, dict) or not before or clash:
            raise ScenarioError("--resume", str(path), "this folder holds another batch (" + (
                f"{clash[0]} was run with other arguments)" if clash else "no runs in it)"))
    elif resume and out.exists() and any(out.iterdir()):
        raise ScenarioError("--resume", str(out), f"not a batch folder of this kind (no {name})")
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def batch_jobs(batch: BatchOptions, cluster: Any = None) -> int:
    """``--jobs``; by default the cores here, or the cluster's worker threads."""
    if batch.jobs is not None and batch.jobs < 1:
        raise ScenarioError("--jobs", str(batch.jobs), "must be at least 1")
    return batch.jobs or (cluster.threads() if cluster is not None else os.cpu_count() or 1)


def batch_cluster(batch: BatchOptions) -> Any:
    """The Dask cluster of ``--cluster ADDRESS`` (fleet/analysis/cluster.py), or None."""
    if not batch.cluster:
        return None
    from fleet.analysis.cluster import ClusterBackend

    return ClusterBackend(batch.cluster, batch.cluster_tls)


def batch_where(batch: BatchOptions) -> str:
    return f" on the cluster at {batch.cluster}" if batch.cluster else ""


def _slug(text: str, limit: int = 80) -> str:
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", text).strip("_")[:limit] or "run"


# -- the batch runner -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: its folder name under ``DIR/runs/`` and its ``fleet run`` arguments."""

    index: int
    name: str
    argv: tuple[str, ...]
    columns: dict[str, Any] = field(default_factory=dict)  # summary columns known before the run


@dataclass
class RunOutcome:
    spec: RunSpec
    exit_code: int | None  # of `fleet run` (0, 1, 2; negative: killed by that signal); None: never started
    status: str  # metrics.json status, or failed / timeout / not_started
    reason: str
    metrics: dict
    run_dir: Path
    wall_s: float = 0.0
    resumed: bool = False  # kept from an earlier pass of the batch (--resume), not run again

    @property
    def ok(self) -> bool:
        return self.exit_code == 0 and self.status == "completed"


def _fmt_duration(s: float) -> str:
    s = max(0, round(s))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class Progress:
    """``[12/96] done, 2 running, eta 3m10s`` on one line of ``stream`` (a terminal: redrawn in
    place every second; otherwise a new line each time a run ends)."""

    def __init__(self, total: int, stream: TextIO) -> None:
        self.total, self.stream = total, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self.drawn = False
        self.last_done = -1

    def line(self, done: int, running: int, failed: int) -> str:
        elapsed = time.monotonic() - self.t0
        eta = _fmt_duration(elapsed / done * (self.total - done)) if done else "?"
        bad = f", {failed} failed" if failed else ""
        return f"[{done}/{self.total}] done, {running} running{bad}, eta {eta}"

    def show(self, done: int, running: int, failed: int) -> None:
        text = self.line(done, running, failed)
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self.drawn = True
        elif done != self.last_done:
            self.stream.write(text + "\n")
        self.last_done = done
        self.stream.flush()

    def note(self, text: str) -> None:
        if self.tty and self.drawn:
            self.stream.write("\r\x1b[K")
            self.drawn = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False


class _Stops:
    """Ctrl-C and SIGTERM of a batch, counted by a handler instead of raised as
    ``KeyboardInterrupt``: the batch's loop looks at :attr:`count` between its waits, so no signal
    lands inside ``concurrent.futures.wait`` (an exception there can leave a future's lock held
    and its worker blocked for good). Installed explicitly, so a batch whose parent ignored SIGINT
    (a background job of a shell without job control) still stops on it. Outside the main thread
    (no handler can be installed there) nothing changes."""

    def __init__(self, first: Any = None) -> None:
        self.count = 0
        self.first = first  # called once, in the handler, at the first signal (nothing that takes a lock twice)
        self._old: dict[int, Any] = {}

    def _handler(self, _signum: int, _frame: object) -> None:
        self.count += 1
        if self.count == 1 and self.first is not None:
            self.first()

    def __enter__(self) -> _Stops:  # (the runner starts nothing new from the first signal on)
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *_exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _send(proc: subprocess.Popen, sig: int) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


class BatchRunner:
    """Runs :class:`RunSpec` s as ``fleet run`` children, ``jobs`` at a time.

    Run ``spec`` writes ``out/runs/<name>/`` (the run folder) and ``out/logs/<name>.log`` (what
    ``fleet run`` printed). :meth:`run` returns one :class:`RunOutcome` per spec, in order, and
    whether the batch was interrupted; it never raises for a failed run.
    """

    def __init__(self, out: Path, *, jobs: int, run_timeout_s: float | None = None,
                 stream: TextIO | None = None, label: str = "fleet", resume: bool = False,
                 cluster: Any = None) -> None:
        self.out = out
        self.cluster = cluster  # a fleet.analysis.cluster.ClusterBackend: each run a task there (--cluster)
        self.resume = resume
        self.jobs = max(1, jobs)
        self.run_timeout_s = run_timeout_s if run_timeout_s and run_timeout_s > 0 else None
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._running: dict[int, subprocess.Popen] = {}

    def completed(self, spec: RunSpec) -> RunOutcome | None:
        """The outcome of a run whose folder already completed (``metrics.json`` status
        ``completed``), or None: what ``--resume`` keeps instead of running it again."""
        run_dir = self.out / "runs" / spec.name
        try:
            metrics = RunFolder(run_dir).metrics()
        except (OSError, RunFileError):
            return None
        if metrics.get("status") != "completed":
            return None
        return RunOutcome(spec, 0, "completed", str(metrics.get("reason") or ""), metrics, run_dir, resumed=True)

    # worker side -------------------------------------------------------------------------------
    def _execute(self, spec: RunSpec) -> RunOutcome:
        run_dir = self.out / "runs" / spec.name
        log_path = self.out / "logs" / f"{spec.name}.log"
        t0 = time.monotonic()
        if self.resume:
            kept = self.completed(spec)
            if kept is not None:
                return kept
            if run_dir.exists():  # an unfinished or failed run: `fleet run --out` needs an empty folder
                shutil.rmtree(run_dir)
        if self.cluster is not None:
            return self._execute_on_cluster(spec, run_dir, log_path, t0)
        cmd = [sys.executable, "-P", "-c", _CHILD, str(os.getpid()), "run", *spec.argv, "--out", str(run_dir)]
        try:
            with self._lock:  # so that an interrupt either sees this run in _running or stops it here
                if self._stop.is_set():
                    return RunOutcome(spec, None, NOT_STARTED, "the batch was interrupted first", {}, run_dir)
                with open(log_path, "wb") as log_f:
                    proc = subprocess.Popen(cmd, stdout=log_f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            start_new_session=True)  # a terminal's Ctrl-C reaches the batch only
                self._running[spec.index] = proc
            try:
                timed_out = self._wait(proc, t0)
            finally:
                with self._lock:
                    self._running.pop(spec.index, None)
            return self._outcome(spec, proc.returncode, run_dir, log_path, time.monotonic() - t0, timed_out)
        except OSError as exc:
            return RunOutcome(spec, None, "failed", f"could not start the run: {exc}", {}, run_dir,
                              time.monotonic() - t0)

    def _execute_on_cluster(self, spec: RunSpec, run_dir: Path, log_path: Path, t0: float) -> RunOutcome:
        """The run as a task on the cluster; its files come back into ``run_dir`` and ``log_path``
        and the outcome is read from them as for a local run (fleet/analysis/cluster.py)."""
        with self._lock:
            if self._stop.is_set():
                return RunOutcome(spec, None, NOT_STARTED, "the batch was interrupted first", {}, run_dir)
            run = self.cluster.submit(spec.name, spec.argv, self.run_timeout_s, STOP_GRACE_S, _CHILD)
            self._running[spec.index] = run
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            code, timed_out, failure = self.cluster.collect(run, run_dir, log_path)
        finally:
            with self._lock:
                self._running.pop(spec.index, None)
        if code is None:
            return RunOutcome(spec, None, "failed", failure, {}, run_dir, time.monotonic() - t0)
        return self._outcome(spec, code, run_dir, log_path, time.monotonic() - t0, timed_out)

    def _wait(self, proc: subprocess.Popen, t0: float) -> bool:
        timed_out, kill_at = False, math.inf
        while True:
            try:
                proc.wait(timeout=0.25)
                return timed_out
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            if self.run_timeout_s is not None and not timed_out and now - t0 > self.run_timeout_s:
                timed_out, kill_at = True, now + STOP_GRACE_S
                _send(proc, signal.SIGINT)
            if now > kill_at:
                _send(proc, signal.SIGKILL)

    def _outcome(self, spec: RunSpec, code: int, run_dir: Path, log_path: Path, wall: float,
                 timed_out: bool) -> RunOutcome:
        try:
            metrics = RunFolder(run_dir).metrics()
        except (OSError, RunFileError):
            metrics = {}
        status = str(metrics.get("status") or "failed")
        if code != 0 and status == "completed":
            status = "failed"
        reason = str(metrics.get("reason") or (metrics.get("launcher") or {}).get("reason") or "")
        if timed_out:
            status, reason = TIMEOUT, f"stopped after --run-timeout {self.run_timeout_s:g} s" + (
                f" ({reason})" if reason else "")
        elif code < 0:
            reason = reason or f"fleet run killed by {signal.Signals(-code).name}"
        elif code != 0 and not reason:
            reason = _last_line(log_path) or f"fleet run exited with code {code}"
        return RunOutcome(spec, code, status, reason, metrics, run_dir, wall)

    # main-thread side ---------------------------------------------------------------------------
    def _signal_running(self, sig: int) -> None:
        with self._lock:
            self._stop.set()
            procs = list(self._running.values())
        for p in procs:
            _send(p, sig)

    def run(self, specs: Sequence[RunSpec]) -> tuple[list[RunOutcome], bool]:
        (self.out / "runs").mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        results: dict[int, RunOutcome] = {}
        progress = Progress(len(specs), self.stream)
        interrupted = False

        def collect(done: Iterable[Any]) -> None:
            for f in done:
                o: RunOutcome = f.result()
                results[o.spec.index] = o
                if not o.ok and o.status != NOT_STARTED:
                    progress.note(f"{self.label}: run {o.spec.name} {o.status}"
                                  f" (exit {o.exit_code}): {o.reason}")

        def show() -> None:
            with self._lock:
                running = len(self._running)
            failed = sum(1 for o in results.values() if not o.ok and o.status != NOT_STARTED)
            progress.show(len(results), running, failed)

        with _Stops(self._stop.set) as stops, ThreadPoolExecutor(max_workers=min(self.jobs, max(1, len(specs))),
                                                    thread_name_prefix="fleet-run") as pool:
            pending = {pool.submit(self._execute, s) for s in specs}
            try:
                while pending and not stops.count:
                    done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                    collect(done)
                    show()
                if stops.count:
                    interrupted = True
                    progress.note(f"{self.label}: interrupted: stopping the running fleets "
                                  "(Ctrl-C again to kill them)")
                    self._signal_running(signal.SIGINT)
                    kill_at, seen = time.monotonic() + STOP_GRACE_S, stops.count
                    while pending:
                        done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                        collect(done)
                        if time.monotonic() > kill_at or stops.count > seen:  # a second Ctrl-C: kill them
                            self._signal_running(signal.SIGKILL)
                    show()
            finally:
                progress.close()
        return [results[s.index] for s in specs], interrupted


def run_batch(out: Path, specs: Sequence[RunSpec], batch: BatchOptions, *, jobs: int, cluster: Any, label: str,
              head: str) -> tuple[list[RunOutcome], bool]:
    """A batch's runs on the :class:`BatchRunner` (``label`` names it in its lines), announced as
    ``head``, how many at a time, where and into which folder (and what a resume kept); the cluster
    is closed after. Returns the outcomes and whether the batch was interrupted."""
    runner = BatchRunner(out, jobs=jobs, run_timeout_s=batch.run_timeout_s, label=label, resume=batch.resume,
                         cluster=cluster)
    kept = sum(1 for s in specs if runner.completed(s) is not None) if batch.resume else 0
    print(f"{head}, {min(jobs, len(specs))} at a time{batch_where(batch)} → {out}"
          + (f" (resumed: {kept} completed run(s) kept)" if batch.resume else ""), flush=True)
    try:
        return runner.run(specs)
    finally:
        if cluster is not None:
            cluster.close()


# -- summary files -----------------------------------------------------------------------------
def flatten_metrics(metrics: dict) -> dict[str, Any]:
    """metrics.json as columns: the run keys, then ``<vid>.<key>`` for each vehicle.

    Left out: ``status``/``reason``/``seed`` (columns of their own), the ``launcher`` block and
    any other nested value (``links``)."""
    out: dict[str, Any] = {}
    for k in sorted(metrics):
        v = metrics[k]
        if k not in ("status", "reason", "seed") and not isinstance(v, (dict, list)):
            out[k] = v
    for vid, vm in (metrics.get("vehicles") or {}).items():
        for k in sorted(vm or {}):
            if not isinstance(vm[k], (dict, list)):
                out[f"{vid}.{k}"] = vm[k]
    return out


def write_csv(path: Path, rows: Sequence[dict[str, Any]], first: Sequence[str]) -> list[str]:
    """``first`` columns, then every other key of the rows in order of first appearance
    (run keys before vehicle keys). Returns the header."""
    return write_dict_csv(path, rows, first)


def _finite(values: Iterable[Any]) -> list[float]:
    return [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(v)]


def _mean(values: Iterable[Any]) -> float | None:
    xs = _finite(values)
    return sum(xs) / len(xs) if xs else None


def _figure_note(exc: Exception) -> str:
    return f"no figure: {exc}"


def matplotlib_missing() -> str | None:
    try:
        import matplotlib  # noqa: F401
        from matplotlib.backends import backend_agg  # noqa: F401
    except ImportError:
        return f"matplotlib is not installed ({install_hint('report')})"
    return None


# -- fleet sweep ----------------------------------------------------------------------------------
SWEEP_MEANS = (  # (title, how to get the value of one run from its metrics)
    ("γ error final", lambda m: m.get("gamma_error_final")),
    ("messages sent", lambda m: m.get("messages_sent")),
    ("to receivers", lambda m: m.get("messages_sent_to_receivers")),
    ("delivered", lambda m: m.get("messages_delivered")),
    ("cross-track final, mean of vehicles [m]",  # sweep.png draws the worst vehicle's: said in both titles
     lambda m: _mean(vm.get("cross_track_error_final_m") for vm in (m.get("vehicles") or {}).values())),
)


@dataclass(frozen=True)
class SweepPoint:
    settings: tuple[Setting, ...]  # one value per grid, in grid order

    def columns(self) -> dict[str, Any]:
        return {s.key: s.value if isinstance(s.value, (int, float, str)) else s.raw for s in self.settings}


def plan_sweep(opts: SweepOptions) -> tuple[list[Grid], list[int], list[RunSpec]]:
    """Parse and validate everything; raise ScenarioError before anything is written."""
    grids = [parse_grid(g) for g in opts.grid]
    keys = [g.key for g in grids]
    for i, k in enumerate(keys):
        if k in keys[:i]:
            raise ScenarioError("--grid", k, "the same key is given twice")
    if "scenario.seed" in keys:
        raise ScenarioError("--grid", "scenario.seed", "use --seeds K (and --seed) to repeat runs over seeds")
    if opts.seeds < 1:
        raise ScenarioError("--seeds", str(opts.seeds), "must be at least 1")
    base = opts.scenario.settings()
    sc = opts.scenario.load()  # the base scenario: --set, --seed, --duration, --controller, --solver
    seeds = [sc.scenario.seed + i for i in range(opts.seeds)]
    points = [SweepPoint(tuple(combo)) for combo in itertools.product(*(g.values for g in grids))]
    for p in points:
        try:
            opts.scenario.load(p.settings)
        except ScenarioError as exc:
            where = ", ".join(f"--grid {s.arg}" for s in p.settings)
            raise ScenarioError(exc.file, exc.key, f"{exc.reason} (with {where})") from None
    total = len(points) * len(seeds)
    width = max(3, len(str(total - 1)))
    specs = []
    for i, (p, seed) in enumerate(itertools.product(points, seeds)):
        label = ",".join(s.arg for s in p.settings)
        name = f"{i:0{width}d}-" + (f"{_slug(label)}-" if label else "") + f"s{seed}"
        specs.append(RunSpec(i, name, _run_argv(opts.scenario, opts.batch, (*base, *p.settings), seed=seed),
                             {"run": i, **p.columns(), "seed": seed}))
    return grids, seeds, specs


def sweep_rows(outcomes: Sequence[RunOutcome]) -> list[dict[str, Any]]:
    rows = []
    for o in outcomes:
        rows.append({**o.spec.columns, "exit_code": o.exit_code, "status": o.status, "reason": o.reason,
                     "folder": f"runs/{o.spec.name}", **flatten_metrics(o.metrics)})
    return rows


def sweep_means(grids: Sequence[Grid], outcomes: Sequence[RunOutcome]) -> tuple[list[str], list[list[Any]]]:
    """The mean metrics per grid point (over its seeds; runs that have the value)."""
    keys = [g.key for g in grids]
    groups: dict[tuple[str, ...], list[RunOutcome]] = {}
    for o in outcomes:
        groups.setdefault(tuple(csv_value(o.spec.columns.get(k)) for k in keys), []).append(o)
    head = [*keys, "completed", *(t for t, _ in SWEEP_MEANS)]
    rows = []
    for point, runs in groups.items():
        ok = sum(1 for o in runs if o.ok)
        rows.append([*point, f"{ok}/{len(runs)}", *(_mean(get(o.metrics) for o in runs) for _, get in SWEEP_MEANS)])
    return head, rows


def cmd_sweep(opts: SweepOptions) -> int:
    """``fleet sweep``: plan, run and tabulate the batch; the exit code (0: every run completed)."""
    batch, spec = opts.batch, opts.scenario.scenario
    grids, seeds, specs = plan_sweep(opts)
    out = batch_folder(batch, "sweep", Path(spec).stem)
    cluster = batch_cluster(batch)
    jobs = batch_jobs(batch, cluster)
    write_plan(out, "sweep.json", {
        "scenario": _scenario_spec(spec),
        "grid": {g.key: [s.raw for s in g.values] for g in grids},
        "seeds": seeds,
        "set": list(opts.scenario.set),
        "runs": [{"run": s.index, "folder": f"runs/{s.name}", "fleet_run": ["run", *s.argv]} for s in specs],
    }, resume=batch.resume)
    outcomes, interrupted = run_batch(
        out, specs, batch, jobs=jobs, cluster=cluster, label="fleet sweep",
        head=f"fleet sweep: {spec}, {len(specs)} run(s) ({len(specs) // len(seeds)} grid point(s) × "
             f"{len(seeds)} seed(s))")
    params = [g.key for g in grids]
    write_csv(out / "summary.csv", sweep_rows(outcomes), ["run", *params, "seed", "exit_code", "status", "reason"])
    head, rows = sweep_means(grids, outcomes)
    table = markdown_table(head, rows)
    (out / "summary.md").write_text(f"# sweep of {spec}: mean over {len(seeds)} seed(s)\n\n{table}\n")
    print(table)
    missing = matplotlib_missing()
    if missing:
        print(f"fleet sweep: no sweep.png: {missing}")
    else:
        from fleet.analysis.report import batch_gamma_unit, batch_scenario_name, sweep_figure

        try:
            png = sweep_figure(out / "summary.csv", out / "sweep.png", params=params or ["seed"],
                               gamma_unit=batch_gamma_unit(out), scenario=batch_scenario_name(out, {"scenario": spec}))
            print(f"fleet sweep: {png}" if png else "fleet sweep: no sweep.png (nothing numeric to plot)")
        except (RuntimeError, ValueError, OSError) as exc:
            print(f"fleet sweep: {_figure_note(exc)}")
    ok = sum(1 for o in outcomes if o.ok)
    print(f"fleet sweep: {ok}/{len(outcomes)} run(s) completed → {out / 'summary.csv'}")
    if interrupted:
        print("fleet sweep: interrupted", file=sys.stderr)
    return 0 if ok == len(outcomes) and not interrupted else 1


# -- fleet sensitivity ---------------------------------------------------------------------------
def _plant_fields() -> set[str]:
    from fleet.model.vehicles import HydroParams

    return {f.name for f in fields(HydroParams)}


def read_samples(path: Path | None) -> tuple[str, dict[str, str], list[dict[str, float]]]:
    """(label, {CSV column: HydroParams field}, one {field: value} per row) of a samples file.

    Columns are those of ``fleet.model.vehicles.SAMPLE_COLUMNS`` (Table 6-6: ``Xup`` = X_u̇, …) or
    HydroParams field names (``Xu_dot``). Without ``path``: the thesis's 30 plants (package data).
    """
    from fleet.model.vehicles import SAMPLE_COLUMNS

    if path is None:
        res = importlib.resources.files("fleet").joinpath(SAMPLES_RESOURCE)
        label, text = f"fleet/{SAMPLES_RESOURCE}", res.read_text(encoding="utf-8")
    else:
        label = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(label, "", f"cannot read the samples file ({exc.strerror or exc})") from None
    reader = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (reader.fieldnames or [])]
    known = _plant_fields()
    mapping = {}
    for c in columns:
        f = SAMPLE_COLUMNS.get(c, c if c in known else None)
        if f is None:
            raise ScenarioError(label, c, f"unknown column (expected {', '.join(SAMPLE_COLUMNS)} "
                                "or HydroParams field names)")
        mapping[c] = f
    if len(set(mapping.values())) != len(mapping):
        raise ScenarioError(label, "", "two columns name the same parameter")
    samples = []
    for i, row in enumerate(reader, start=2):
        values = {c.strip(): (v or "").strip() for c, v in row.items() if c is not None}
        if not any(values.values()):
            continue
        sample = {}
        for c, v in values.items():
            if not v:
                continue
            try:
                sample[mapping[c]] = float(v)
            except ValueError:
                raise ScenarioError(label, f"line {i}, {c}", f"expected a number, got {v!r}") from None
            if not math.isfinite(sample[mapping[c]]):
                raise ScenarioError(label, f"line {i}, {c}", "must be finite")
        samples.append(sample)
    if not samples:
        raise ScenarioError(label, "", "no samples (a header line, then one plant per line)")
    return label, mapping, samples


def _inline_table(values: dict[str, float]) -> str:
    return "{" + ", ".join(f"{k} = {float(v)!r}" for k, v in values.items()) + "}"


def plan_sensitivity(opts: SensitivityOptions) -> tuple[Any, list[str], list[RunSpec]]:
    """(scenario, Mares vehicle ids, run specs: the nominal plant, then each sample)."""
    from fleet.model.vehicles import VehicleModel

    label, col_field, samples = read_samples(Path(opts.samples) if opts.samples else None)
    columns = list(col_field)
    base = opts.scenario.settings()
    sc = opts.scenario.load()
    mares = [v for v in sc.vehicles if v.model is VehicleModel.MARES]
    if not mares:
        raise ScenarioError(opts.scenario.scenario, "vehicles", "no Mares vehicle (the §6.3 samples are Mares plants)")
    ids = [v.id for v in mares]
    chosen = parse_sample_list(opts.samples_only, len(samples)) if opts.samples_only else None
    nominal = mares[0].model.params.with_overrides(**mares[0].plant_overrides)
    seed = sc.scenario.seed  # the same noise and channel draws for every plant: only the plant differs
    width = len(str(len(samples)))
    specs = [RunSpec(0, "nominal", _run_argv(opts.scenario, opts.batch, base, seed=seed),
                     {"sample": "nominal", **{c: getattr(nominal, col_field[c]) for c in columns}})]
    for i, sample in enumerate(samples, start=1):
        if chosen is not None and i not in chosen:
            continue
        settings = tuple(
            Setting(f"vehicles.{v.id}.plant_overrides", _inline_table({**v.plant_overrides, **sample}),
                    {**v.plant_overrides, **sample})
            for v in mares)
        try:
            opts.scenario.load(settings)
        except ScenarioError as exc:
            raise ScenarioError(label, f"sample {i}", str(exc)) from None
        cols = {c: sample.get(col_field[c]) for c in columns}
        specs.append(RunSpec(i, f"sample-{i:0{width}d}", _run_argv(opts.scenario, opts.batch, (*base, *settings),
                                                                   seed=seed),
                             {"sample": i, **cols}))
    return sc, ids, specs


def parse_sample_list(text: str, n: int) -> set[int]:
    """``--samples-only``: ``1-5,19`` → {1, 2, 3, 4, 5, 19}; every number within 1 … n."""
    chosen: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not m:
            raise ScenarioError("--samples-only", text, f"expected numbers and ranges such as 1-5,19, got {part!r}")
        lo, hi = int(m[1]), int(m[2] or m[1])
        if lo > hi:
            raise ScenarioError("--samples-only", text, f"empty range {part!r}")
        if lo < 1 or hi > n:
            raise ScenarioError("--samples-only", text, f"{part!r} is outside the samples 1 … {n}")
        chosen.update(range(lo, hi + 1))
    return chosen


SENSITIVITY_VEHICLE_KEYS = ("cross_track_error_final_m", "cross_track_error_rms_m", "position_error_final_m",
                            "converge_time_s")


def converged(o: RunOutcome, vehicle_ids: Sequence[str]) -> bool:
    """Completed, and every vehicle's final cross-track error below 0.5 m."""
    vehicles = o.metrics.get("vehicles") or {}
    if not o.ok:
        return False
    for vid in vehicle_ids:
        e = (vehicles.get(vid) or {}).get("cross_track_error_final_m")
        if not isinstance(e, (int, float)) or not math.isfinite(e) or e >= CONVERGE_THRESHOLD_M:
            return False
    return True


def sensitivity_rows(sc: Any, outcomes: Sequence[RunOutcome]) -> list[dict[str, Any]]:
    ids = list(sc.vehicle_ids)
    rows = []
    for o in outcomes:
        vehicles = o.metrics.get("vehicles") or {}
        row = {"sample": o.spec.columns["sample"], "converged": int(converged(o, ids)), "exit_code": o.exit_code,
               "status": o.status, "reason": o.reason}
        for vid in ids:
            for k in SENSITIVITY_VEHICLE_KEYS:
                row[f"{vid}.{k}"] = (vehicles.get(vid) or {}).get(k)
        row["gamma_error_final"] = o.metrics.get("gamma_error_final")
        row.update({k: v for k, v in o.spec.columns.items() if k != "sample"})
        row["folder"] = f"runs/{o.spec.name}"
        rows.append(row)
    return rows


def cmd_sensitivity(opts: SensitivityOptions) -> int:
    """``fleet sensitivity``: plan, run and tabulate the batch; the exit code (0: every run completed)."""
    batch = opts.batch
    sc, mares, specs = plan_sensitivity(opts)
    out = batch_folder(batch, "sensitivity", sc.scenario.name)
    cluster = batch_cluster(batch)
    jobs = batch_jobs(batch, cluster)
    n = len(specs) - 1
    write_plan(out, "sensitivity.json", {
        "scenario": _scenario_spec(opts.scenario.scenario),
        "samples": opts.samples or f"fleet/{SAMPLES_RESOURCE}",
        "samples_only": opts.samples_only,
        "vehicles": mares,
        "set": list(opts.scenario.set),
        "runs": [{"sample": s.columns["sample"], "folder": f"runs/{s.name}", "fleet_run": ["run", *s.argv]}
                 for s in specs],
    }, resume=batch.resume)
    outcomes, interrupted = run_batch(
        out, specs, batch, jobs=jobs, cluster=cluster, label="fleet sensitivity",
        head=f"fleet sensitivity: {sc.scenario.name}, the nominal plant and {n} sampled plant(s) on {', '.join(mares)}")
    rows = sensitivity_rows(sc, outcomes)
    write_csv(out / "summary.csv", rows, list(rows[0]))  # the order of sensitivity_rows
    ids = list(sc.vehicle_ids)
    head = ["sample", "status", "converged",
            *(f"{vid} cross-track final [m]" for vid in ids), *(f"{vid} cross-track RMS [m]" for vid in ids)]
    table = markdown_table(head, [[r["sample"], r["status"], "yes" if r["converged"] else "no",
                                   *(r[f"{vid}.cross_track_error_final_m"] for vid in ids),
                                   *(r[f"{vid}.cross_track_error_rms_m"] for vid in ids)] for r in rows])
    n_conv = sum(r["converged"] for r in rows[1:])
    verdict = (f"{n_conv}/{n} sampled plant(s) converged (every vehicle's final cross-track error < "
               f"{CONVERGE_THRESHOLD_M:g} m); nominal: {'converged' if rows[0]['converged'] else 'not converged'}")
    (out / "summary.md").write_text(f"# sensitivity of {sc.scenario.name} (§6.3)\n\n{table}\n\n{verdict}\n")
    print(table)
    missing = matplotlib_missing()
    if missing:
        print(f"fleet sensitivity: no sensitivity.png: {missing}")
    else:
        from fleet.analysis.report import SensitivityRun, sensitivity_figure

        runs = [SensitivityRun(str(r["sample"]), o.run_dir, bool(r["converged"])) for r, o in zip(rows, outcomes,
                                                                                                 strict=True)]
        try:
            png = sensitivity_figure(runs, mares, out / "sensitivity.png", threshold_m=CONVERGE_THRESHOLD_M,
                                     title=f"{sc.scenario.name}: nominal plant and {n} sampled plants, controllers "
                                     f"on the nominal model ({n_conv}/{n} converged)")
            print(f"fleet sensitivity: {png}" if png else "fleet sensitivity: no sensitivity.png (no trace)")
        except (RuntimeError, ValueError, OSError) as exc:
            print(f"fleet sensitivity: {_figure_note(exc)}")
    print(f"fleet sensitivity: {verdict} → {out / 'summary.csv'}")
    if interrupted:
        print("fleet sensitivity: interrupted", file=sys.stderr)
    return 0 if all(o.ok for o in outcomes) and not interrupted else 1
