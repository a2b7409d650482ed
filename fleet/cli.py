"""``fleet``: the command line (README.md, docs/scenarios.md for the scenario keys).

    fleet list                                  bundled scenarios, one line each
    fleet run SCENARIO [--out DIR] [--seed N] [--controller NAME] [--duration S]
                       [--set KEY=VALUE]… [--realtime F] [--no-rrd] [--strict] [-q | -v]
                       [--view [native|web]] [--web-port P] [--close-viewer]
    fleet compare SCENARIO [--controllers flc,mpc,lmpc] [--out DIR] [--set …]
                                                the same case with each outer loop, as a table
    fleet report DIR [--out DIR]                the thesis's figures (PNG) from a run, compare, sweep or
                                                sensitivity folder
    fleet show SCENARIO [--set …]               print the resolved scenario
    fleet sweep | sensitivity SCENARIO …        batches of runs (fleet/analysis/experiments.py)
    fleet view DIR [--view [native|web]]        replay recorded runs (fleet/run/viewer.py)
    fleet new NAME --from SCENARIO              write NAME.toml: a short commented file extending SCENARIO
    fleet export RUN [--format mcap] [--out FILE]   the run as an MCAP file of ROS 2 messages (extra export)
    fleet --version | [-v|-q]… | --log-level LEVEL   before any command: version; the log level of the
                                                run's processes (WARNING; -v INFO, -vv DEBUG, -q ERROR)

Exit codes: 0 success, 1 the run failed, 2 bad input (one line: file, key, reason; nothing started),
3 the mission verdict failed (``fleet run --strict`` only; without it a failed verdict exits 0),
130 interrupted by SIGINT (Ctrl-C), 143 by SIGTERM (``fleet run``: every process stopped within
seconds, the run folder holding what was recorded up to then; fleet/run/interrupt.py).

``fleet run`` shows its progress while the fleet runs (read from the files the recorder is writing,
so the run itself is untouched): one line redrawn in place on a terminal, a line every 10 % on a
pipe, nothing with ``-q``. It ends with a summary per vehicle, the files written, the next commands
and, on its last line, the mission verdict (``verdict`` in metrics.json, docs/outputs.md).

Where it sits: on top of every layer. This module alone builds the ``fleet`` parser (the command
tree at the end, :data:`COMMANDS`), and no handler sees argparse: each command's parsed arguments
become the frozen options its handler takes (:class:`RunOptions` here,
:class:`fleet.run.options.ScenarioOptions`, :class:`fleet.analysis.experiments.SweepOptions`, …).
The handlers of ``list``, ``show``, ``run``, ``compare`` and ``report`` are here; those of the
batches and of ``fleet view`` in their modules.
"""

from __future__ import annotations

from fleet.run import interrupt

if __name__ == "__main__":  # python -m fleet.cli: Ctrl-C during the second of imports below is no traceback
    interrupt.defer()

import argparse
import contextlib
import datetime
import json
import logging
import math
import os
import re
import shlex
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.analysis import experiments, reproduce
from fleet.run import export, hints
from fleet.run import viewer as viewers
from fleet.run.folder import RECORDING, SCENARIO, TRACE, RunFileError, RunFolder, RunFolderWarning, TraceTail
from fleet.run.metrics import verdict_line, verdict_passed
from fleet.run.options import ScenarioOptions
from fleet.scenario.presets import PRESET_NAMES
from fleet.scenario.schema import ScenarioError

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")  # what every --log-level takes
DEFAULT_LOG_LEVEL = "WARNING"
EXIT_STRICT_VERDICT = 3  # fleet run --strict: the run completed but its mission verdict failed


# -- the options of the commands handled here ---------------------------------------------------
@dataclass(frozen=True)
class RunOptions:
    """``fleet run``: the scenario and how its one fleet runs.

    ``out``: the run folder (None: ``runs/<name>-<time>-s<seed>``); ``realtime``: pace to that
    factor of wall clock (None: as fast as it goes); ``rrd``: write run.rrd; ``compile``: compile
    the solvers (True: ``--compile``; False: ``--no-compile``, ``CPF_SOLVER_CACHE=off``; None: the default,
    compiled unless ``CPF_SOLVER_CACHE=off``); ``hosts``: the hosts file of a multi-host run;
    ``restart_lost``: restart a lost vehicle once; ``view``: a live viewer (``auto``, ``native``,
    ``web``; None: none) on ``web_port``, stopped at the end with ``close_viewer``; ``strict``:
    exit 3 when the verdict fails; ``log_level``: of the run's processes; ``quiet``: no progress
    and no summary; ``verbose``: every per-vehicle metric in the summary."""

    scenario: ScenarioOptions
    out: str | None = None
    realtime: float | None = None
    rrd: bool = True
    compile: bool | None = None
    hosts: str | None = None
    restart_lost: bool = False
    view: str | None = None
    web_port: int = 9090
    close_viewer: bool = False
    strict: bool = False
    log_level: str = DEFAULT_LOG_LEVEL
    quiet: bool = False
    verbose: bool = False


@dataclass(frozen=True)
class CompareOptions:
    """``fleet compare``: the scenario, the outer loops as given (comma-separated), the folder
    (None: ``runs/compare-<name>-<time>``) and the runs' log level."""

    scenario: ScenarioOptions
    controllers: str = "flc,mpc,lmpc"
    out: str | None = None
    log_level: str = DEFAULT_LOG_LEVEL


@dataclass(frozen=True)
class ReportOptions:
    """``fleet report``: the folder to draw and where to write (None: ``DIR/report``)."""

    dir: str
    out: str | None = None


# -- fleet list, fleet show -------------------------------------------------------------------------
def cmd_list(_options: None = None) -> int:
    from fleet.scenario.config import bundled_description, bundled_names

    names = bundled_names()
    width = max(len(n) for n in names)
    for name in names:
        print(f"{name:<{width}}  {bundled_description(name)}")
    return 0


def cmd_show(opts: ScenarioOptions) -> int:
    from fleet.scenario.config import dump_scenario

    sc = opts.load()
    preset, changes = opts.preset_changes()
    if preset is not None:  # as TOML comments: the output stays a scenario file
        print(f"# preset {preset.name} ({preset.summary}): {len(changes)} key(s) changed, old → new, and why")
        for c in changes:
            print(f"#   {c.key}: {_toml_value(c.old)} → {_toml_value(c.new)}  ({c.why})")
    print(dump_scenario(sc), end="")
    return 0


def _toml_value(v: object) -> str:
    """A value as the scenario files write it (true, 0.005, "lmpc", [1.0, 1.0])."""
    return json.dumps(v, ensure_ascii=False)


@dataclass(frozen=True)
class NewOptions:
    """``fleet new NAME --from SCENARIO``."""

    name: str
    base: str


def cmd_new(opts: NewOptions) -> int:
    from fleet.scenario.template import write_new

    path = write_new(opts.name, base=opts.base)
    print(f"{path}: extends {opts.base}; `fleet show {path}` prints it resolved, `fleet run {path}` runs it")
    return 0


# -- fleet run --------------------------------------------------------------------------------------
def _fmt_metric(v: object) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.3g}"
    return str(v)


def resolve_view(view: str | None) -> str | None:
    """``--view``: native where a display exists, else the web viewer."""
    if view == "auto":
        return "native" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "web"
    return view


class RunProgress:
    """Progress of a running fleet, read from the run folder the recorder is writing (trace.csv is
    flushed every second): simulated time / duration, realtime factor, ETA, broadcasts so far.
    Reads files only, so the run (and its determinism) is untouched.

    ``mode`` "tty": one line redrawn in place (``\r``); "pipe": one line at every 10 %; "off": none.
    """

    def __init__(self, out: Path, duration_s: float, *, mode: str, stream=None, poll_s: float = 0.25) -> None:
        self.out, self.duration_s, self.mode, self.poll_s = out, duration_s, mode, poll_s
        self.stream = stream if stream is not None else sys.stdout
        self.t_sim = 0.0
        self.messages = 0
        self._tail = TraceTail(out / TRACE)
        self._i_t, self._i_b = 0, None  # columns of t and of broadcast (cooperative runs) in trace.csv
        self._first: tuple[float, float] | None = None  # (wall, sim) of the first row seen
        self._decile = 0
        self._drawn = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> RunProgress:
        if self.mode != "off":
            self._thread = threading.Thread(target=self._loop, name="fleet-progress", daemon=True)
            self._thread.start()
        return self

    def stop(self, sim_time_s: float | None = None) -> None:
        """Stop polling; read what is left (``sim_time_s``: how far the run got, from its metrics:
        the last trace row may be a control step short of it), print the 10 % lines still due,
        clear the in-place line."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.mode == "off":
            return
        self.poll()
        if sim_time_s is not None and math.isfinite(sim_time_s):
            self.t_sim = max(self.t_sim, sim_time_s)
        if self.mode == "pipe":
            self._pipe_lines()
        elif self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()

    def _loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.poll()
            if self.mode == "tty":
                self.stream.write("\r  " + self.line() + "\x1b[K")
                self.stream.flush()
                self._drawn = True
            else:
                self._pipe_lines()

    def _pipe_lines(self) -> None:
        reached = int(10 * self.fraction() + 1e-9)
        while self._decile < min(reached, 10):
            self._decile += 1
            self.stream.write(f"  {self.line(at_s=self.duration_s * self._decile / 10)}\n")
            self.stream.flush()

    def fraction(self) -> float:
        return min(1.0, self.t_sim / self.duration_s) if self.duration_s > 0 else 1.0

    def poll(self) -> None:
        """Read the rows appended to trace.csv since the last poll."""
        known = self._tail.header is not None
        rows = self._tail.read()  # an incomplete last line waits for the next poll
        header = self._tail.header
        if header is not None and not known:
            self._i_t = header.index("t") if "t" in header else 0
            self._i_b = header.index("broadcast") if "broadcast" in header else None
        for row in rows:
            try:
                self.t_sim = max(self.t_sim, float(row[self._i_t]))
                if self._i_b is not None and row[self._i_b] not in ("", "0", "0.0"):
                    self.messages += round(float(row[self._i_b]))
            except (ValueError, IndexError):
                continue
        if self._first is None and self.t_sim > 0:
            self._first = (time.monotonic(), self.t_sim)

    def line(self, at_s: float | None = None) -> str:
        """``P % t/T s simulated, ×F realtime, ETA …, N messages`` (messages: cooperative runs); ``at_s``
        labels the line with that simulated time (a 10 % mark passed since the last poll)."""
        t = self.t_sim if at_s is None else at_s
        rtf, eta = "starting", "ETA –"
        if self._first is not None and self.t_sim > self._first[1]:  # the rate since the first row seen
            rate = (self.t_sim - self._first[1]) / max(time.monotonic() - self._first[0], 1e-9)
            rtf = f"×{rate:.2g} realtime"
            eta = f"ETA {max(0.0, self.duration_s - self.t_sim) / rate:.0f} s"
        msgs = f", {self.messages} messages" if self._i_b is not None else ""
        pct = 100 * min(1.0, t / self.duration_s) if self.duration_s > 0 else 100.0
        return (f"{pct:3.0f} % {_secs(t)}/{self.duration_s:g} s simulated, {rtf}, "
                f"{eta}{msgs}")


def _secs(t: float) -> str:
    return f"{t:.0f}" if abs(t) >= 10 else f"{t:.2g}"


def progress_mode(quiet: bool, stream=None) -> str:
    stream = stream if stream is not None else sys.stdout
    if quiet:
        return "off"
    try:
        return "tty" if stream.isatty() else "pipe"
    except (AttributeError, ValueError):
        return "pipe"


def _finite(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def vehicle_summary(vid: str, vm: dict, sim_time_s: float) -> str:
    """One line per vehicle, every number explained (no ``None``: a missing metric says why)."""
    parts = [f"{vid} ({vm.get('controller', '?')}):"]
    reach, conv = vm.get("reach_time_s"), vm.get("converge_time_s")
    thr = "cross-track < 0.5 m"
    if not _finite(reach):
        parts.append(f"never reached its path ({thr})")
    else:
        parts.append(f"on its path ({thr}) from {reach:.3g} s")
        n = vm.get("path_excursions") or 0
        if n and _finite(conv):
            worst = vm.get("path_excursion_max_m")
            parts[-1] += (f", left it {n:.0f}× (up to {worst:.2g} m), the last from "
                          f"{vm.get('last_excursion_start_s'):.4g} s; stays on it from {conv:.4g} s")
        elif n:
            parts[-1] += (f", but off it at the end of the {sim_time_s:g} s run (left it {n:.0f}×, "
                          f"the last from {vm.get('last_excursion_start_s'):.4g} s)")
    xt, ep = vm.get("cross_track_error_final_m"), vm.get("position_error_final_m")
    if _finite(xt):
        parts.append(f"cross-track {xt:.2g} m, |p − p_ref| {ep:.2g} m (means over the last 10 %)"
                     if _finite(ep) else f"cross-track {xt:.2g} m (mean over the last 10 %)")
    ratio = vm.get("progress_ratio")
    if _finite(ratio):
        parts.append(f"target at {100 * ratio:.0f} % of its assigned progress")
    return " ".join(parts[:2]) + ("; " + "; ".join(parts[2:]) if parts[2:] else "")


def run_ending(out: Path, m: dict, *, verbose: bool = False, failed: bool = False, reason_text: str = "") -> list[str]:
    """The summary, the files written and the next commands (the verdict line comes after);
    ``failed``/``reason_text``: the launcher's exit and reason (which point the next step at a log)."""
    lines = []
    sim = m.get("sim_time_s") or 0.0
    for vid, vm in (m.get("vehicles") or {}).items():
        lines.append("  " + vehicle_summary(vid, vm, sim))
        if verbose:
            for k in sorted(vm):
                if k != "controller":
                    val = vm[k] if _finite(vm[k]) or isinstance(vm[k], str) else "– (did not occur in this run)"
                    lines.append(f"      {k} = {_fmt_metric(val)}")
    if "gamma_error_final" in m:
        g, n = m.get("gamma_error_final"), m.get("messages_sent")
        agree = f"γ disagreement {g:.2g} at the end (mean over the last 10 %)" if _finite(g) else \
            "γ disagreement unknown (no tick with every vehicle's γ)"
        lines.append(f"  fleet: {agree}, {_fmt_metric(n)} messages sent")
    rtf, wpt = m.get("realtime_factor"), m.get("wall_per_tick_ms")
    speed = f", ×{rtf:.3g} realtime" if _finite(rtf) else ""
    per_tick = f", {wpt:.3g} ms per tick" if _finite(wpt) else ""
    reason = f" ({m.get('reason')})" if m.get("reason") else ""
    ticks = m.get("ticks", 0)
    lines.append(f"  run: {m.get('status')}{reason}, {ticks} tick(s) = {sim:g} s simulated{speed}{per_tick}")
    folder = RunFolder(out)
    lines.append(f"  files: {out}/ " + " ".join(folder.listing()))
    nxt = next_steps(out, failed=failed or m.get("status") != "completed", reason=reason_text or m.get("reason") or "")
    if nxt:
        lines.append("  next: " + "   ".join(nxt))
    return lines


LOG_NAMED = re.compile(r"(?:log:|see) ([^\s()]+\.log)\b")  # "(log: runs/…/logs/vehicle-asc1.log)" in a reason
LOG_LINES = 40


def next_steps(out: Path, *, failed: bool = False, reason: str = "") -> list[str]:
    """The commands to paste after a run, as the user can type them here (fleet.run.hints): for a
    failed run first the end of the log its reason names (else of every process's log); the report
    when the trace has rows; the replay when run.rrd was written."""
    fleet = hints.fleet_command()
    folder = RunFolder(out)
    q = shlex.quote(str(out))
    steps = []
    if failed:
        named = [Path(p) for p in LOG_NAMED.findall(reason)]
        named = [p for p in named if p.is_file()]
        if named:
            steps.append(f"tail -n {LOG_LINES} {shlex.quote(str(named[0]))}")
        elif (folder.path / "logs").is_dir():
            steps.append(f"tail -n {LOG_LINES} {q}/logs/*.log")
    if _has_rows(folder.file(TRACE)):
        steps.append(f"{fleet} report {q}")
    if folder.file(RECORDING).is_file():
        steps.append(f"{fleet} view {q}")
    return steps


def _has_rows(trace: Path) -> bool:
    """Whether trace.csv holds a row below its header (a run that failed at start-up has none)."""
    try:
        with open(trace, encoding="utf-8") as f:
            return bool(f.readline()) and bool(f.readline().strip())
    except OSError:
        return False


def check_run_options(opts: RunOptions) -> None:
    """The options of ``fleet run`` that the scenario does not check (exit 2 before anything starts)."""
    if opts.realtime is not None and not (math.isfinite(opts.realtime) and opts.realtime > 0):
        raise ScenarioError("--realtime", str(opts.realtime), "must be a finite positive factor of wall-clock time")
    if not 0 <= opts.web_port <= 65535:
        raise ScenarioError("--web-port", str(opts.web_port), "must be a TCP port, 0 … 65535 (0: any free port)")
    if opts.out is not None:
        check_out(opts.out, "--out")


def check_out(text: str, option: str) -> None:
    """An ``--out`` value that cannot be a folder: empty, a NUL byte, too long a name."""
    if not text.strip():
        raise ScenarioError(option, repr(text), "must name a folder")
    if "\0" in text:
        raise ScenarioError(option, repr(text), "must not contain a NUL byte")
    if any(len(part.encode(errors="surrogateescape")) > 255 for part in Path(text).parts):
        raise ScenarioError(option, text[:40] + "…", "a path component is longer than 255 bytes")


def claim_out(out_text: str | None, sc) -> tuple[Path, bool]:
    """The run folder, claimed atomically (fleet.run.launcher.claim_run_folder); (folder, created).

    An explicit ``--out`` that is a file, lies under a file, cannot be created or is another run's
    is bad input (exit 2); the default ``runs/<name>-<time>-s<seed>`` gets a ``-2``, ``-3`` … suffix
    when a run started in the same second already holds it."""
    from fleet.run.launcher import RunFolderError, claim_run_folder

    if out_text:
        out = Path(out_text)
        try:
            return out, claim_run_folder(out)
        except RunFolderError as exc:
            raise ScenarioError("--out", str(out), str(exc).removeprefix(f"{out}: ")) from None
    stem = f"{sc.scenario.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}-s{sc.scenario.seed}"
    for i in range(1, 1000):
        out = Path("runs") / (stem if i == 1 else f"{stem}-{i}")
        try:
            return out, claim_run_folder(out)
        except RunFolderError as exc:
            if not out.is_dir():  # not a collision: runs/ itself is unusable
                raise ScenarioError("--out", str(out), str(exc).removeprefix(f"{out}: ")) from None
    raise ScenarioError("--out", str(Path("runs") / stem), "999 runs already started in this second")


def compile_setting(compile_: bool | None) -> None:
    """``--compile`` / ``--no-compile`` into ``CPF_SOLVER_CACHE``, which every process of the run reads
    (vehicle/solvers/cache.py): ``--no-compile`` sets ``off``; ``--compile`` sets ``on`` (the default cache)
    unless the variable names a directory; unset, the variable is left as it is."""
    from fleet.run.launcher import SOLVER_CACHE_OFF

    val = os.environ.get("CPF_SOLVER_CACHE", "").strip()
    if compile_ is False:
        os.environ["CPF_SOLVER_CACHE"] = "off"
    elif compile_ and (not val or val.lower() in SOLVER_CACHE_OFF):
        os.environ["CPF_SOLVER_CACHE"] = "on"


def compile_solvers(sc, *, quiet: bool) -> None:
    """Before the fleet starts: the solvers of the scenario's vehicles built into the cache where it lacks
    them, by ``python -m vehicle.precompile`` (its lines on this terminal: one per library compiled and the
    time the whole took; nothing when the cache has them all, compilation is off or the scenario has no
    solvers). A failure there is not this run's: each vehicle then builds (or reports) its own."""
    import subprocess
    import tempfile

    from fleet.run.launcher import SOLVER_CACHE_OFF
    from fleet.scenario.config import dump_scenario

    if os.environ.get("CPF_SOLVER_CACHE", "").strip().lower() in SOLVER_CACHE_OFF:
        return
    if all(v.controller.value == "flc" and not v.mhe.enabled for v in sc.vehicles):
        return
    with tempfile.TemporaryDirectory(prefix="cpf-precompile-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(dump_scenario(sc), encoding="utf-8")  # the text the launcher writes: one stamp for both
        subprocess.run([sys.executable, "-P", "-m", "vehicle.precompile", str(path), *(["-q"] if quiet else [])],
                       check=False, stdin=subprocess.DEVNULL)


def cmd_run(opts: RunOptions) -> int:
    """``fleet run``: one fleet, its progress, its summary and verdict; the exit code."""
    from fleet.run.launcher import Fleet

    check_run_options(opts)
    compile_setting(opts.compile)
    sc = opts.scenario.load()
    hosts = None
    if opts.hosts:  # before the run folder: a bad hosts file writes nothing
        from fleet.run.hosts import load_hosts

        hosts = load_hosts(opts.hosts, list(sc.vehicle_ids))
    view = resolve_view(opts.view)
    interrupt.hold()  # from the claim on, a signal stops the run (the launcher's), it no longer just exits
    out, made = claim_out(opts.out, sc)
    quiet, verbose = opts.quiet, opts.verbose
    viewer = None
    if view:  # before the fleet: a viewer that cannot start starts nothing
        try:
            viewer = viewers.start_live(view, web_port=opts.web_port, run_dir=out)
        except viewers.ViewerError as exc:
            _unclaim(out, made)
            raise ScenarioError("--view", view, str(exc)) from None
    if not quiet:
        print(f"fleet: running {sc.scenario.name} ({len(sc.vehicles)} vehicle(s), {sc.scenario.duration_s:g} s "
              f"simulated) → {out}", flush=True)
    if hosts is None:  # the solvers this host's vehicles use, compiled now (with progress) if the cache lacks them
        compile_solvers(sc, quiet=quiet)
    progress = RunProgress(out, sc.ticks * sc.time.tick_s, mode=progress_mode(quiet))
    try:
        fleet = Fleet(sc, out, realtime=opts.realtime or 0.0, log_level=opts.log_level, rrd=opts.rrd,
                      viewer_url=viewer.grpc_url if viewer is not None else None, claimed=True,
                      restart_lost=opts.restart_lost, hosts=hosts)
        progress.start()
        res = None
        try:
            res = fleet.run()
        finally:
            progress.stop(res.metrics.get("sim_time_s") if res is not None else None)
        m = res.metrics
        if fleet.stop_requested and res.reason.startswith("interrupted ("):
            print(f"fleet: {res.reason}: {interrupted_at(m, sc.ticks, sc.time.tick_s)}; {out} holds what was "
                  "recorded until then", file=sys.stderr)
        elif res.exit_code != 0:
            print(f"fleet: run failed: {res.reason or m.get('reason')}", file=sys.stderr)
        if quiet:
            print(f"fleet: {out}")
        else:
            print("\n".join(run_ending(out, m, verbose=verbose, failed=res.exit_code != 0,
                                        reason_text=res.reason or "")))
        if viewer is not None and not viewer.alive():
            replay = f"{hints.fleet_command()} view {shlex.quote(str(out))}"
            hint = "" if not opts.rrd else f"; replay the run with: {replay}"
            print(f"fleet: the viewer went away during the run{hint}", flush=True)
        print(verdict_line(m), flush=True)
        if viewer is not None and viewer.alive() and not opts.close_viewer and not fleet.stop_requested:
            viewers.hold_open(viewer)  # the user looks at the finished run until closing it or Ctrl-C
        if res.exit_code != 0:
            return res.exit_code
        return EXIT_STRICT_VERDICT if opts.strict and not verdict_passed(m) else 0
    finally:
        if viewer is not None:
            viewer.stop()


def interrupted_at(m: dict, ticks: int, tick_s: float) -> str:
    """How far an interrupted run got: ``stopped at tick 277 of 1200 (13.85 of 60 s)``, or that it
    stopped before its first tick."""
    k = m.get("ticks") or 0
    if not k:
        return "stopped before its first tick"
    return f"stopped at tick {k} of {ticks} ({k * tick_s:g} of {ticks * tick_s:g} s)"


def _unclaim(out: Path, made: bool) -> None:
    """Give back a claimed run folder nothing ran in (bad input found after the claim)."""
    folder = RunFolder(out)
    if made:
        shutil.rmtree(out, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            folder.file(SCENARIO).unlink()


# -- fleet compare, fleet report -----------------------------------------------------------------
def cmd_compare(opts: CompareOptions) -> int:
    """``fleet compare``: the scenario once per outer loop, and the table; the exit code."""
    from fleet.analysis.compare import compare
    from fleet.scenario.config import Controller

    sc = opts.scenario.load()
    names = [n.strip() for n in opts.controllers.split(",") if n.strip()]
    valid = {c.value: c for c in Controller}
    for n in names:
        if n not in valid:
            raise ScenarioError("--controllers", n, f"unknown controller (choose from {', '.join(valid)})")
    if opts.out is not None:
        check_out(opts.out, "--out")
    out = Path(opts.out) if opts.out else Path("runs") / (
        f"compare-{sc.scenario.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    try:
        if out.exists() and not out.is_dir():
            raise ScenarioError("--out", str(out), "is a file, not a folder")
        if out.exists() and any(out.iterdir()):
            raise ScenarioError("--out", str(out), "folder exists and is not empty")
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScenarioError("--out", str(out), f"cannot create the folder ({exc.strerror or exc})") from None
    rows = compare(sc, [valid[n] for n in names], out, log_level=opts.log_level)
    q = shlex.quote(str(out))
    print(f"  files: {out}/ compare.md (every column) compare.csv " + " ".join(f"{n}/" for n in names)
          + " (a run folder each)")
    fleet = hints.fleet_command()
    print(f"  next: {fleet} report {q}" + (f"   {fleet} view {q}" if any(
        RunFolder(out / n).file(RECORDING).is_file() for n in names) else ""))
    return 0 if all(r.get("status") == "completed" for r in rows) and rows else 1


def cmd_report(opts: ReportOptions) -> int:
    """``fleet report``: the figures of a folder, one PNG path a line; the exit code."""
    from fleet.analysis.report import make_report

    try:
        if (Path(opts.dir) / "reproduce.json").is_file():  # fleet reproduce: its report.md and figures, in DIR
            if opts.out:
                raise RuntimeError(f"{opts.dir}: a reproduction's report is written in its folder (no --out)")
            written = reproduce.rewrite_report(Path(opts.dir))
        else:
            written = make_report(Path(opts.dir), Path(opts.out) if opts.out else None)
    except (RuntimeError, RunFileError, ValueError) as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the figures cannot be written (a full disk, a folder not ours)
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"fleet: error: cannot write the report: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    for p in written:
        print(p)
    return 0


# -- the command tree -------------------------------------------------------------------------------
# Every subcommand of `fleet` is one entry of COMMANDS (in the order `fleet --help` lists them): a
# function that adds its parser and arguments (each with its help), a function that turns the
# parsed arguments into the frozen options its handler takes, and the handler (options → exit
# code). A new subcommand is one more entry; options several commands share have one function
# here that adds them (_scenario_arguments, _batch_arguments) and one that reads them.
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own exit code is 2 too; keep it one line
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


@dataclass(frozen=True)
class Command:
    """One subcommand: ``add(sub)`` adds its parser to ``fleet``'s sub-parsers, ``options(args)``
    reads the parsed arguments into the typed options that ``handler`` takes."""

    add: Callable[[Any], None]
    options: Callable[[argparse.Namespace], Any]
    handler: Callable[[Any], int]


RUN_EPILOG = """\
progress: one line redrawn in place on a terminal, a line every 10 % on a pipe, none with -q.
The last line printed is the mission verdict ("verdict: ok" or "verdict: FAIL — reasons"; metrics.json
"verdict", docs/outputs.md).

exit codes: 0 the run completed (whatever its verdict, unless --strict), 1 the run failed,
2 bad input (one line: file, key, reason; nothing is started), 3 the run completed but its mission
verdict failed and --strict was given."""


def _scenario_arguments(p: argparse.ArgumentParser) -> None:
    """SCENARIO and what changes it: run, compare, show, sweep, sensitivity."""
    p.add_argument("scenario", help="bundled scenario name (fleet list) or a .toml file")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help=f"a named set of key overrides, before every --set: {', '.join(PRESET_NAMES)} "
                   "(fleet show --preset NAME SCENARIO lists them; default: the file's [scenario] preset, else none)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. channel.loss_probability=0.3 "
                   "or vehicles.asc1.flc.delta_m=-0.2")
    p.add_argument("--seed", type=int, default=None, help="random seed (sensors, channel)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds")
    p.add_argument("--controller", default=None, help="outer loop for every vehicle: flc, mpc, lmpc, lmpc-vt")
    p.add_argument("--solver", default=None, help="solver of the receding-horizon loops: fatrop, ipopt, "
                   "sqpmethod, rti (one Gauss-Newton QP per step)")


def _scenario_options(a: argparse.Namespace) -> ScenarioOptions:
    return ScenarioOptions(scenario=a.scenario, set=tuple(a.set), preset=a.preset, seed=a.seed,
                           duration_s=a.duration, controller=a.controller, solver=a.solver)


def _log_level_argument(p: argparse.ArgumentParser, whose: str) -> None:
    p.add_argument("--log-level", default=None, type=str.upper, choices=LOG_LEVELS,
                   help=f"log level of {whose} processes (default WARNING, or as -v/-q say)")


def _quiet(a: argparse.Namespace) -> bool:
    """-q (before or after the command): no progress, no summary, and the processes' log one level down."""
    return bool(getattr(a, "quiet", 0) or getattr(a, "sub_quiet", 0))


def _verbose(a: argparse.Namespace) -> bool:
    """-v: every per-vehicle metric in the summary, and the processes' log one level up."""
    return bool(getattr(a, "verbose", 0) or getattr(a, "sub_verbose", 0)) and not _quiet(a)


VIEWS = ("auto", "native", "web")
DEFAULT_WEB_PORT = 9090


def _view_argument(p: argparse.ArgumentParser, text: str) -> None:
    """``--view [auto|native|web]`` of fleet run and fleet view: one spelling for both."""
    p.add_argument("--view", nargs="?", const="auto", default=None, choices=VIEWS, help=text)


def _web_port_argument(p: argparse.ArgumentParser, needs: str) -> None:
    p.add_argument("--web-port", type=int, default=None, metavar="P",
                   help=f"port of the web viewer on localhost (default {DEFAULT_WEB_PORT}; a free one if taken; "
                   f"refused {needs})")


def _web_port(a: argparse.Namespace, view: str | None) -> int:
    """``--web-port``, refused where no web viewer can start (no --view, or --view native)."""
    if a.web_port is None:
        return DEFAULT_WEB_PORT
    if not 0 <= a.web_port <= 65535:
        raise ScenarioError("--web-port", str(a.web_port), "must be a TCP port, 0 … 65535 (0: any free port)")
    if view not in ("auto", "web"):
        given = f"--view {view}" if view else "no --view"
        raise ScenarioError("--web-port", str(a.web_port), f"needs a web viewer ({given}: none is started)")
    return a.web_port


class _DeprecatedAlias(argparse.Action):
    """An old spelling kept working: sets ``dest`` to ``value`` and says on stderr what replaced it."""

    def __init__(self, option_strings: list[str], dest: str, *, alias: str, value: Any, **kw: Any) -> None:
        super().__init__(option_strings, dest, **kw)
        self.alias, self.value = alias, value

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(f"{parser.prog}: {option_string} is deprecated, use {self.alias}", file=sys.stderr)
        setattr(namespace, self.dest, self.value)


def _add_list(sub: Any) -> None:
    sub.add_parser("list", help="list the bundled scenarios")


def _add_run(sub: Any) -> None:
    p = sub.add_parser("run", help="run a scenario as a fleet of processes", epilog=RUN_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _scenario_arguments(p)
    p.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/<name>-<time>-s<seed>)")
    p.add_argument("--realtime", type=float, default=None, metavar="F", help="pace the run to F × wall clock")
    p.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="compile the solvers with gcc, once, cached on disk (the default where a C compiler "
                   "works: the first run of a new problem waits for gcc and says so); --no-compile runs them "
                   "uncompiled (CPF_SOLVER_CACHE=off; docs/scenarios.md)")
    p.add_argument("--hosts", default=None, metavar="FILE",
                   help="run the processes on several hosts, as FILE says (docs/multi-host.md)")
    p.add_argument("--restart-lost", action="store_true",
                   help="restart a lost vehicle once (python -m vehicle --rejoin): it rejoins at the next tick")
    _view_argument(p, "live viewer while the fleet runs: native where a display exists, else web "
                   "(with --realtime 1 to watch it at the speed of the sea)")
    _web_port_argument(p, "without --view, or with --view native")
    p.add_argument("--close-viewer", action="store_true", help="stop the live viewer when the run ends "
                   "(default: it stays open until its window is closed or Ctrl-C; needs --view)")
    p.add_argument("--strict", action="store_true", help="exit 3 when the mission verdict fails (see the "
                   "exit codes below; without --strict a failed verdict is printed and exits 0)")
    _log_level_argument(p, "the run's")


def _run_options(a: argparse.Namespace) -> RunOptions:
    if a.close_viewer and a.view is None:
        raise ScenarioError("--close-viewer", "", "needs --view (there is no viewer to close)")
    return RunOptions(scenario=_scenario_options(a), out=a.out, realtime=a.realtime, rrd=not a.no_rrd,
                      compile=a.compile, hosts=a.hosts, restart_lost=a.restart_lost, view=a.view,
                      web_port=_web_port(a, a.view), close_viewer=a.close_viewer, strict=a.strict,
                      log_level=a.log_level, quiet=_quiet(a), verbose=_verbose(a))


def _add_compare(sub: Any) -> None:
    p = sub.add_parser("compare", help="run a scenario with each outer loop and tabulate the metrics")
    _scenario_arguments(p)
    p.add_argument("--controllers", default="flc,mpc,lmpc", help="the outer loops to run, one run each, "
                   "comma-separated (default flc,mpc,lmpc; --controller is refused here)")
    p.add_argument("--out", default=None, metavar="DIR", help="the compare folder: one run folder per outer "
                   "loop, compare.md, compare.csv (default runs/compare-<name>-<time>; must not hold files)")
    _log_level_argument(p, "the runs'")


def _compare_options(a: argparse.Namespace) -> CompareOptions:
    if a.controller is not None:  # every vehicle gets each of --controllers in turn: one would be overridden
        raise ScenarioError("--controller", a.controller, "fleet compare runs each outer loop of --controllers in "
                            f"turn; give --controllers {a.controller} (or a list) instead")
    return CompareOptions(scenario=_scenario_options(a), controllers=a.controllers, out=a.out, log_level=a.log_level)


def _add_report(sub: Any) -> None:
    p = sub.add_parser("report", help="write the thesis's figures (PNG) for a run, compare, sweep or "
                       "sensitivity folder")
    p.add_argument("dir", help="a run folder (fleet run), a compare folder (fleet compare) or a batch folder "
                   "(fleet sweep, fleet sensitivity)")
    p.add_argument("--out", default=None, metavar="DIR", help="where to write (default DIR/report)")


def _add_show(sub: Any) -> None:
    _scenario_arguments(sub.add_parser("show", help="print the resolved scenario"))


def _add_new(sub: Any) -> None:
    p = sub.add_parser("new", help="write NAME.toml, a short commented scenario that extends another")
    p.add_argument("name", help="the new scenario's name (NAME.toml is written, never overwritten)")
    p.add_argument("--from", dest="base", required=True, metavar="SCENARIO",
                   help="the scenario it extends: a bundled name (fleet list) or a .toml file")


def _batch_arguments(p: argparse.ArgumentParser) -> None:
    """How a batch runs its fleets: sweep, sensitivity."""
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help=f"runs at a time (default: the number of cores, {os.cpu_count() or 1} here)")
    p.add_argument("--out", default=None, metavar="DIR", help="batch folder (must not exist or be empty)")
    p.add_argument("--run-timeout", type=float, default=None, metavar="S",
                   help="stop a run after S s of wall time (its row gets status timeout)")
    p.add_argument("--rrd", action="store_true", help="write each run's run.rrd (off by default in a batch)")
    p.add_argument("--resume", action="store_true",
                   help="complete the batch in --out DIR: keep the runs whose folder completed, run the others")
    _log_level_argument(p, "every run's")
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="run each fleet as a task on the Dask scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786; "
                        f"{hints.install_hint('cluster')}); --jobs defaults to its worker threads")
    p.add_argument("--cluster-tls", default=None, metavar="DIR",
                   help="the cluster's CA and client certificate (ca.pem, client.pem, client-key.pem; "
                        "python -m fleet.analysis.cluster certs DIR) for a tls:// --cluster")


def _batch_options(a: argparse.Namespace) -> experiments.BatchOptions:
    if a.cluster_tls is not None and a.cluster is None:
        raise ScenarioError("--cluster-tls", a.cluster_tls, "needs --cluster ADDRESS (the runs are local without it)")
    return experiments.BatchOptions(jobs=a.jobs, out=a.out, run_timeout_s=a.run_timeout, rrd=a.rrd, resume=a.resume,
                                    log_level=a.log_level, cluster=a.cluster, cluster_tls=a.cluster_tls)


def _add_sweep(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run the product of parameter grids × seeds, in parallel, and tabulate")
    _scenario_arguments(p)
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,…",
                   help="a scenario key (as for --set) and its values; repeat for a product")
    p.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="seeds per grid point: the scenario's seed (or --seed) + 0 … K−1 (default 1)")
    _batch_arguments(p)


def _sweep_options(a: argparse.Namespace) -> experiments.SweepOptions:
    return experiments.SweepOptions(scenario=_scenario_options(a), batch=_batch_options(a), grid=tuple(a.grid),
                                    seeds=a.seeds)


def _add_sensitivity(sub: Any) -> None:
    p = sub.add_parser("sensitivity", help="§6.3: the nominal and the sampled Mares plants, controllers nominal")
    _scenario_arguments(p)
    p.add_argument("--samples", default=None, metavar="FILE",
                   help="CSV of plants, one per line (default: the thesis's 30, Table 6-6)")
    p.add_argument("--samples-only", default=None, metavar="LIST",
                   help="run only these samples (1-based, e.g. 1-5,19), besides the nominal plant")
    _batch_arguments(p)


def _sensitivity_options(a: argparse.Namespace) -> experiments.SensitivityOptions:
    return experiments.SensitivityOptions(scenario=_scenario_options(a), batch=_batch_options(a), samples=a.samples,
                                          samples_only=a.samples_only)


def _add_reproduce(sub: Any) -> None:
    p = sub.add_parser("reproduce", help="chapter 6's scenarios on the default and the presets, claim by claim: "
                       "DIR/report.md")
    p.add_argument("target", choices=("thesis",), help="what to reproduce: thesis (chapter 6, scenarios 1a–5)")
    p.add_argument("--quick", action="store_true",
                   help=f"2 seeds of 4b and 5 instead of 10, the sampled plants {reproduce.SAMPLES_QUICK} of 30")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="shorten every run to S simulated seconds (a test of the pipeline, not a reproduction)")
    p.add_argument("--only", default="", metavar="LIST", help="these scenarios only, e.g. 4b,5 (default: 1a–5)")
    p.add_argument("--parts", default="", metavar="LIST",
                   help=f"these parts only, from {','.join(reproduce.PARTS)} (default: all)")
    p.add_argument("--presets", default="", metavar="LIST",
                   help=f"these presets only, from {','.join(reproduce.PRESETS)} (default: all)")
    _batch_arguments(p)


def _reproduce_options(a: argparse.Namespace) -> reproduce.ReproduceOptions:
    return reproduce.ReproduceOptions(target=a.target, batch=_batch_options(a), quick=a.quick, duration_s=a.duration,
                                      only=_items(a.only), parts=_items(a.parts), presets=_items(a.presets))


def _items(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def _add_view(sub: Any) -> None:
    p = sub.add_parser("view", help="replay recorded runs (run.rrd) in the rerun viewer",
                       description="Open DIR/run.rrd with the fleet's layout: the native viewer where a display "
                       "exists, else (or with --view web) the web viewer on 127.0.0.1, whose address is printed. A "
                       "folder of runs (fleet compare, fleet sweep) opens every run in it, one recording each.")
    p.add_argument("dir", help="a run folder (fleet run), a folder of runs (fleet compare/sweep) or an .rrd file")
    _view_argument(p, "which viewer (as fleet run --view): native where a display exists, else web (the default); "
                   "web: the web viewer on localhost even where a display exists")
    p.add_argument("--web", action=_DeprecatedAlias, nargs=0, dest="view", alias="--view web", value="web",
                   help="deprecated spelling of --view web")
    _web_port_argument(p, "with --view native")


def _add_export(sub: Any) -> None:
    p = sub.add_parser("export", help="write a run folder as an MCAP file of ROS 2 messages (Foxglove, ros2 bag, "
                       "PlotJuggler)", description="Write RUN's trace, packet fates, metrics and scenario as one "
                       "MCAP file with ROS 2 messages (CDR, schemas embedded); docs/outputs.md \"MCAP export\". "
                       "Needs the extra export: .venv/bin/pip install '.[export]'.")
    p.add_argument("dir", metavar="RUN", help="a run folder (fleet run)")
    p.add_argument("--format", default="mcap", choices=("mcap",), help="the file format (mcap, the default)")
    p.add_argument("--out", default=None, metavar="FILE", help="the file to write (default RUN/run.mcap)")


COMMANDS: dict[str, Command] = {
    "list": Command(_add_list, lambda a: None, cmd_list),
    "run": Command(_add_run, _run_options, cmd_run),
    "compare": Command(_add_compare, _compare_options, cmd_compare),
    "report": Command(_add_report, lambda a: ReportOptions(dir=a.dir, out=a.out), cmd_report),
    "show": Command(_add_show, _scenario_options, cmd_show),
    "new": Command(_add_new, lambda a: NewOptions(name=a.name, base=a.base), cmd_new),
    "sweep": Command(_add_sweep, _sweep_options, experiments.cmd_sweep),
    "sensitivity": Command(_add_sensitivity, _sensitivity_options, experiments.cmd_sensitivity),
    "reproduce": Command(_add_reproduce, _reproduce_options, reproduce.cmd_reproduce),
    "view": Command(_add_view, lambda a: viewers.ViewOptions(dir=a.dir, view=a.view or "auto",
                                                             web_port=_web_port(a, a.view or "auto")),
                    viewers.cmd_view),
    "export": Command(_add_export, lambda a: export.ExportOptions(dir=a.dir, out=a.out, format=a.format),
                      export.cmd_export),
}


def build_parser() -> argparse.ArgumentParser:
    """The whole ``fleet`` parser: the global options, then every entry of :data:`COMMANDS`."""
    ap = _Parser(prog="fleet", description="Cooperative path following of ocean vehicles over Zenoh")
    ap.add_argument("--version", action="version", version=f"fleet (cpf-fleet) {version()}")
    ap.add_argument("--log-level", dest="global_log_level", default=None, type=str.upper, choices=LOG_LEVELS,
                    help="log level of every process (default WARNING)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v INFO, -vv DEBUG)")
    ap.add_argument("-q", "--quiet", action="count", default=0, help="less log output (-q ERROR, -qq CRITICAL)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for command in COMMANDS.values():
        command.add(sub)
    for p in sub.choices.values():  # -v/-q after the command too (`fleet run 1b -v`); SUPPRESS keeps the global one
        p.add_argument("-v", "--verbose", dest="sub_verbose", action="count", default=argparse.SUPPRESS,
                       help="more log output (-v INFO, -vv DEBUG)")
        p.add_argument("-q", "--quiet", dest="sub_quiet", action="count", default=argparse.SUPPRESS,
                       help="less log output (-q ERROR, -qq CRITICAL)" + (
                           "; fleet run: no progress and no summary, only the run folder and the verdict"
                           if p.prog.endswith(" run") else ""))
    return ap


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("cpf-fleet")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def resolve_log_level(args: argparse.Namespace) -> str:
    """The command's ``--log-level``, else the global one, else WARNING moved by -v/-q."""
    given = getattr(args, "log_level", None) or getattr(args, "global_log_level", None)
    if given:
        return given
    steps = (getattr(args, "verbose", 0) + getattr(args, "sub_verbose", 0)
             - getattr(args, "quiet", 0) - getattr(args, "sub_quiet", 0))
    i = LOG_LEVELS.index(DEFAULT_LOG_LEVEL) - steps
    return LOG_LEVELS[min(max(i, 0), len(LOG_LEVELS) - 1)]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """``fleet ARGV`` parsed (bad input: one line, exit 2), ``log_level`` resolved."""
    args = build_parser().parse_args(argv)
    args.log_level = resolve_log_level(args)
    return args


def options_of(argv: list[str]) -> Any:
    """The typed options ``fleet ARGV`` hands its command's handler (nothing is run)."""
    args = parse_args(argv)
    return COMMANDS[args.command].options(args)


def _show_warning(message: Any, category: type[Warning], filename: str, lineno: int, file: Any = None,
                  line: str | None = None) -> None:
    """A reader's warning (a run folder cut short, fleet/run/folder.py) as one line on stderr."""
    if issubclass(category, RunFolderWarning):
        print(f"fleet: warning: {message}", file=sys.stderr)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.log_level != DEFAULT_LOG_LEVEL:  # asked for: this process logs at that level too
        logging.basicConfig(level=getattr(logging, args.log_level), format="fleet: %(name)s: %(levelname)s: "
                            "%(message)s")
    command = COMMANDS[args.command]
    compile_setting(getattr(args, "compile", None))  # the runs of every command (compare, sweep …) compile
    warnings.showwarning = _show_warning
    try:
        if args.command != "run":  # fleet run's launcher takes the signals over; the others: KeyboardInterrupt
            interrupt.restore()
        return command.handler(command.options(args))
    except ScenarioError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return interrupt.exit_code("SIGINT")
    except BrokenPipeError:  # `fleet list | head`: the reader left; say nothing more, no traceback
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
