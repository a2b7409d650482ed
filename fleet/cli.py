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
    fleet new NAME --from SCENARIO              write NAME.toml: a short commented file extending SCENARIO
    fleet --version | [-v|-q]… | --log-level LEVEL   before any command: version; the log level of the
                                                run's processes (WARNING; -v INFO, -vv DEBUG, -q ERROR)

Exit codes: 0 success, 1 the run failed, 2 bad input (one line: file, key, reason; nothing started),
3 the mission verdict failed (``fleet run --strict`` only; without it a failed verdict exits 0).

``fleet run`` shows its progress while the fleet runs (read from the files the recorder is writing,
so the run itself is untouched): one line redrawn in place on a terminal, a line every 10 % on a
pipe, nothing with ``-q``. It ends with a summary per vehicle, the files written, the next commands
and, on its last line, the mission verdict (``verdict`` in metrics.json, docs/outputs.md).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import importlib
import io
import logging
import math
import os
import shutil
import sys
import threading
import time
from pathlib import Path

from fleet.scenario.schema import ScenarioError

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
DEFAULT_LOG_LEVEL = "WARNING"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own exit code is 2 too; keep it one line
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _overrides(items: list[str]) -> tuple[tuple[str, object], ...]:
    from fleet.scenario.config import parse_value

    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError("--set", item, "expected KEY=VALUE")
        out.append((key.strip(), parse_value(value.strip())))
    return tuple(out)


def _load(args: argparse.Namespace):
    from fleet.scenario.config import load_scenario

    overrides = _overrides(args.set)
    if getattr(args, "solver", None):
        overrides += (("vehicles.*.mpc.solver", args.solver),)
    return load_scenario(args.scenario, overrides=overrides, seed=getattr(args, "seed", None),
                         duration_s=getattr(args, "duration", None), controller=getattr(args, "controller", None))


def cmd_list(_args: argparse.Namespace) -> int:
    from fleet.scenario.config import bundled_description, bundled_names

    names = bundled_names()
    width = max(len(n) for n in names)
    for name in names:
        print(f"{name:<{width}}  {bundled_description(name)}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from fleet.scenario.config import dump_scenario

    print(dump_scenario(_load(args)), end="")
    return 0


def cmd_new(args: argparse.Namespace) -> int:
    from fleet.scenario.template import write_new

    path = write_new(args.name, base=args.base)
    print(f"{path}: extends {args.base}; `fleet show {path}` prints it resolved, `fleet run {path}` runs it")
    return 0


def _fmt_metric(v: object) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.3g}"
    return str(v)


def resolve_view(view: str | None) -> str | None:
    """``--view``: native where a display exists, else the web viewer."""
    if view == "auto":
        return "native" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "web"
    return view


EXIT_STRICT_VERDICT = 3  # fleet run --strict: the run completed but its mission verdict failed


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
        self._offset = 0
        self._header: list[str] | None = None
        self._i_t, self._i_b = 0, None  # columns of t and of broadcast (cooperative runs) in trace.csv
        self._partial = ""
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
        try:
            with open(self.out / "trace.csv", encoding="utf-8", newline="") as f:
                f.seek(self._offset)
                chunk = f.read()
                self._offset = f.tell()
        except OSError:
            return
        text = self._partial + chunk
        lines = text.split("\n")
        self._partial = lines.pop()  # an incomplete last line waits for the next poll
        if not lines:
            return
        reader = csv.reader(io.StringIO("\n".join(lines)))
        for row in reader:
            if self._header is None:
                self._header = row
                self._i_t = row.index("t") if "t" in row else 0
                self._i_b = row.index("broadcast") if "broadcast" in row else None
                continue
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


def progress_mode(args: argparse.Namespace, stream=None) -> str:
    stream = stream if stream is not None else sys.stdout
    if _quiet(args):
        return "off"
    try:
        return "tty" if stream.isatty() else "pipe"
    except (AttributeError, ValueError):
        return "pipe"


def _quiet(args: argparse.Namespace) -> bool:
    """-q (before or after the command): no progress, no summary, and the processes' log one level down."""
    return bool(getattr(args, "quiet", 0) or getattr(args, "sub_quiet", 0))


def _verbose(args: argparse.Namespace) -> bool:
    """-v: every per-vehicle metric in the summary, and the processes' log one level up."""
    return bool(getattr(args, "verbose", 0) or getattr(args, "sub_verbose", 0)) and not _quiet(args)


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


def verdict_line(m: dict) -> str:
    """The last line of ``fleet run``: ``verdict: ok`` or ``verdict: FAIL — reason; reason``."""
    v = m.get("verdict")
    failures = list(v.get("failures", [])) if isinstance(v, dict) else ["no verdict: the recorder wrote none"]
    status = m.get("status")
    if status != "completed" and not any(f.startswith("run ") for f in failures):
        failures.insert(0, f"run {status}" + (f": {m.get('reason')}" if m.get("reason") else ""))
    lost = "; ".join(v.get("notes", [])) if isinstance(v, dict) and v.get("lost") else ""
    line = "verdict: ok" if not failures else "verdict: FAIL — " + "; ".join(failures)
    return line + (f" (degraded: {lost})" if lost else "")


def run_ending(out: Path, m: dict, *, verbose: bool = False) -> list[str]:
    """The summary, the files written and the next commands (the verdict line comes after)."""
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
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir()) if out.is_dir() else []
    lines.append(f"  files: {out}/ " + " ".join(names))
    nxt = [f"fleet report {out}"] + ([f"fleet view {out}"] if (out / "run.rrd").is_file() else [])
    lines.append("  next: " + "   ".join(nxt))
    return lines


def check_run_options(args: argparse.Namespace) -> None:
    """The options of ``fleet run`` that the scenario does not check (exit 2 before anything starts)."""
    if args.realtime is not None and not (math.isfinite(args.realtime) and args.realtime > 0):
        raise ScenarioError("--realtime", str(args.realtime), "must be a finite positive factor of wall-clock time")
    if not 0 <= args.web_port <= 65535:
        raise ScenarioError("--web-port", str(args.web_port), "must be a TCP port, 0 … 65535 (0: any free port)")
    if args.out is not None:
        check_out(args.out, "--out")


def check_out(text: str, option: str) -> None:
    """An ``--out`` value that cannot be a folder: empty, a NUL byte, too long a name."""
    if not text.strip():
        raise ScenarioError(option, repr(text), "must name a folder")
    if "\0" in text:
        raise ScenarioError(option, repr(text), "must not contain a NUL byte")
    if any(len(part.encode(errors="surrogateescape")) > 255 for part in Path(text).parts):
        raise ScenarioError(option, text[:40] + "…", "a path component is longer than 255 bytes")


def claim_out(args: argparse.Namespace, sc) -> tuple[Path, bool]:
    """The run folder, claimed atomically (fleet.run.launcher.claim_run_folder); (folder, created).

    An explicit ``--out`` that is a file, lies under a file, cannot be created or is another run's
    is bad input (exit 2); the default ``runs/<name>-<time>-s<seed>`` gets a ``-2``, ``-3`` … suffix
    when a run started in the same second already holds it."""
    from fleet.run.launcher import RunFolderError, claim_run_folder

    if args.out:
        out = Path(args.out)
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


def cmd_run(args: argparse.Namespace) -> int:
    from fleet.run.launcher import Fleet

    check_run_options(args)
    if args.compile and not os.environ.get("CPF_SOLVER_CACHE", "").strip():
        os.environ["CPF_SOLVER_CACHE"] = "on"  # read by vehicle/solver_cache.py in every vehicle process
    sc = _load(args)
    hosts = None
    if args.hosts:  # before the run folder: a bad hosts file writes nothing
        from fleet.run.hosts import load_hosts

        hosts = load_hosts(args.hosts, list(sc.vehicle_ids))
    args.view = resolve_view(args.view)
    out, made = claim_out(args, sc)
    quiet, verbose = _quiet(args), _verbose(args)
    viewer = None
    if args.view:  # before the fleet: a viewer that cannot start starts nothing
        from fleet.run import viewer as viewers

        try:
            viewer = viewers.start_live(args.view, web_port=args.web_port, run_dir=out)
        except viewers.ViewerError as exc:
            _unclaim(out, made)
            raise ScenarioError("--view", args.view, str(exc)) from None
    if not quiet:
        print(f"fleet: running {sc.scenario.name} ({len(sc.vehicles)} vehicle(s), {sc.scenario.duration_s:g} s "
              f"simulated) → {out}", flush=True)
    progress = RunProgress(out, sc.ticks * sc.time.tick_s, mode=progress_mode(args))
    try:
        fleet = Fleet(sc, out, realtime=args.realtime or 0.0, log_level=args.log_level, rrd=not args.no_rrd,
                      viewer_url=viewer.grpc_url if viewer is not None else None, claimed=True,
                      restart_lost=args.restart_lost, hosts=hosts)
        progress.start()
        res = None
        try:
            res = fleet.run()
        finally:
            progress.stop(res.metrics.get("sim_time_s") if res is not None else None)
        m = res.metrics
        if res.exit_code != 0:
            print(f"fleet: run failed: {res.reason or m.get('reason')}", file=sys.stderr)
        if quiet:
            print(f"fleet: {out}")
        else:
            print("\n".join(run_ending(out, m, verbose=verbose)))
        if viewer is not None and not viewer.alive():
            hint = "" if args.no_rrd else f"; replay the run with: fleet view {out}"
            print(f"fleet: the viewer went away during the run{hint}", flush=True)
        print(verdict_line(m), flush=True)
        if viewer is not None and viewer.alive() and not args.close_viewer and not fleet.stop_requested:
            viewers.hold_open(viewer)  # the user looks at the finished run until closing it or Ctrl-C
        if res.exit_code != 0:
            return res.exit_code
        ok = isinstance(m.get("verdict"), dict) and m["verdict"].get("ok") and m.get("status") == "completed"
        return EXIT_STRICT_VERDICT if args.strict and not ok else 0
    finally:
        if viewer is not None:
            viewer.stop()


def _unclaim(out: Path, made: bool) -> None:
    """Give back a claimed run folder nothing ran in (bad input found after the claim)."""
    if made:
        shutil.rmtree(out, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            (out / "scenario.toml").unlink()


def cmd_compare(args: argparse.Namespace) -> int:
    from fleet.analysis.compare import compare
    from fleet.scenario.config import Controller

    sc = _load(args)
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    valid = {c.value: c for c in Controller}
    for n in names:
        if n not in valid:
            raise ScenarioError("--controllers", n, f"unknown controller (choose from {', '.join(valid)})")
    if args.out is not None:
        check_out(args.out, "--out")
    out = Path(args.out) if args.out else Path("runs") / (
        f"compare-{sc.scenario.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    try:
        if out.exists() and not out.is_dir():
            raise ScenarioError("--out", str(out), "is a file, not a folder")
        if out.exists() and any(out.iterdir()):
            raise ScenarioError("--out", str(out), "folder exists and is not empty")
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScenarioError("--out", str(out), f"cannot create the folder ({exc.strerror or exc})") from None
    rows = compare(sc, [valid[n] for n in names], out, log_level=args.log_level)
    return 0 if all(r.get("status") == "completed" for r in rows) and rows else 1


def cmd_report(args: argparse.Namespace) -> int:
    from fleet.analysis.report import make_report

    try:
        written = make_report(Path(args.dir), Path(args.out) if args.out else None)
    except RuntimeError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(p)
    return 0


RUN_EPILOG = """\
progress: one line redrawn in place on a terminal, a line every 10 % on a pipe, none with -q.
The last line printed is the mission verdict ("verdict: ok" or "verdict: FAIL — reasons"; metrics.json
"verdict", docs/outputs.md).

exit codes: 0 the run completed (whatever its verdict, unless --strict), 1 the run failed,
2 bad input (one line: file, key, reason; nothing is started), 3 the run completed but its mission
verdict failed and --strict was given."""


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="fleet", description="Cooperative path following of ocean vehicles over Zenoh")
    ap.add_argument("--version", action="version", version=f"fleet (cpf-fleet) {version()}")
    ap.add_argument("--log-level", dest="global_log_level", default=None, type=str.upper, choices=LOG_LEVELS,
                    help="log level of every process (default WARNING)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v INFO, -vv DEBUG)")
    ap.add_argument("-q", "--quiet", action="count", default=0, help="less log output (-q ERROR, -qq CRITICAL)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="list the bundled scenarios").set_defaults(func=cmd_list)

    def scenario_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("scenario", help="bundled scenario name (fleet list) or a .toml file")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a scenario key, e.g. channel.loss_probability=0.3 "
                       "or vehicles.asc1.flc.delta_m=-0.2")
        p.add_argument("--seed", type=int, default=None, help="random seed (sensors, channel)")
        p.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds")
        p.add_argument("--controller", default=None, help="outer loop for every vehicle: flc, mpc, lmpc, lmpc-vt")
        p.add_argument("--solver", default=None, help="solver of the receding-horizon loops: fatrop, ipopt, "
                       "sqpmethod, rti (one Gauss-Newton QP per step)")

    p_run = sub.add_parser("run", help="run a scenario as a fleet of processes", epilog=RUN_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    scenario_args(p_run)
    p_run.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/<name>-<time>-s<seed>)")
    p_run.add_argument("--realtime", type=float, default=None, metavar="F", help="pace the run to F × wall clock")
    p_run.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    p_run.add_argument("--compile", action="store_true",
                       help="compile the solvers' NLP functions with gcc, once, cached on disk (sets "
                       "CPF_SOLVER_CACHE=on; the first run with a new problem waits for gcc, docs/scenarios.md)")
    p_run.add_argument("--hosts", default=None, metavar="FILE",
                       help="run the processes on several hosts, as FILE says (docs/multi-host.md)")
    p_run.add_argument("--restart-lost", action="store_true",
                       help="restart a lost vehicle once (python -m vehicle --rejoin): it rejoins at the next tick")
    p_run.add_argument("--view", nargs="?", const="auto", default=None, choices=("auto", "native", "web"),
                       help="live viewer while the fleet runs: native where a display exists, else web "
                       "(with --realtime 1 to watch it at the speed of the sea)")
    p_run.add_argument("--web-port", type=int, default=9090, help="port of the web viewer (localhost)")
    p_run.add_argument("--close-viewer", action="store_true", help="stop the live viewer when the run ends "
                       "(default: it stays open until its window is closed or Ctrl-C)")
    p_run.add_argument("--strict", action="store_true", help="exit 3 when the mission verdict fails (see the "
                       "exit codes below; without --strict a failed verdict is printed and exits 0)")
    p_run.add_argument("--log-level", default=None, type=str.upper, choices=LOG_LEVELS,
                       help="log level of the run's processes (default WARNING, or as -v/-q say)")
    p_run.set_defaults(func=cmd_run)

    p_cmp = sub.add_parser("compare", help="run a scenario with each outer loop and tabulate the metrics")
    scenario_args(p_cmp)
    p_cmp.add_argument("--controllers", default="flc,mpc,lmpc", help="comma-separated (default flc,mpc,lmpc)")
    p_cmp.add_argument("--out", default=None, metavar="DIR")
    p_cmp.add_argument("--log-level", default=None, type=str.upper, choices=LOG_LEVELS,
                       help="log level of the runs' processes (default WARNING, or as -v/-q say)")
    p_cmp.set_defaults(func=cmd_compare)

    p_rep = sub.add_parser("report", help="write the thesis's figures (PNG) for a run, compare, sweep or "
                           "sensitivity folder")
    p_rep.add_argument("dir", help="a run folder (fleet run), a compare folder (fleet compare) or a batch folder "
                       "(fleet sweep, fleet sensitivity)")
    p_rep.add_argument("--out", default=None, metavar="DIR", help="where to write (default DIR/report)")
    p_rep.set_defaults(func=cmd_report)

    p_show = sub.add_parser("show", help="print the resolved scenario")
    scenario_args(p_show)
    p_show.set_defaults(func=cmd_show)

    p_new = sub.add_parser("new", help="write NAME.toml, a short commented scenario that extends another")
    p_new.add_argument("name", help="the new scenario's name (NAME.toml is written, never overwritten)")
    p_new.add_argument("--from", dest="base", required=True, metavar="SCENARIO",
                       help="the scenario it extends: a bundled name (fleet list) or a .toml file")
    p_new.set_defaults(func=cmd_new)
    # more commands live in their own modules, each with add_commands(sub, scenario_args)
    for name in EXTENSIONS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.add_commands(sub, scenario_args)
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


EXTENSIONS = ("fleet.analysis.experiments", "fleet.run.viewer")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.log_level = resolve_log_level(args)
    if args.log_level != DEFAULT_LOG_LEVEL:  # asked for: this process logs at that level too
        logging.basicConfig(level=getattr(logging, args.log_level), format="fleet: %(name)s: %(levelname)s: "
                            "%(message)s")
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `fleet list | head`: the reader left; say nothing more, no traceback
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
