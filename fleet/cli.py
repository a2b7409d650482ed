"""``fleet``: the command line (README.md, docs/scenarios.md for the scenario keys).

    fleet list                                  bundled scenarios, one line each
    fleet run SCENARIO [--out DIR] [--seed N] [--controller NAME] [--duration S]
                       [--set KEY=VALUE]… [--realtime F] [--no-rrd]
                       [--view [native|web]] [--web-port P] [--close-viewer]
    fleet compare SCENARIO [--controllers flc,mpc,lmpc] [--out DIR] [--set …]
                                                the same case with each outer loop, as a table
    fleet report DIR [--out DIR]                the thesis's figures (PNG) from a run, compare, sweep or
                                                sensitivity folder
    fleet show SCENARIO [--set …]               print the resolved scenario
    fleet --version | [-v|-q]… | --log-level LEVEL   before any command: version; the log level of the
                                                run's processes (WARNING; -v INFO, -vv DEBUG, -q ERROR)

Exit codes: 0 success, 1 the run failed, 2 bad input (one line: file, key, reason; nothing started).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import logging
import math
import os
import shutil
import sys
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


def _fmt_metric(v: object) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.3g}"
    return str(v)


def resolve_view(view: str | None) -> str | None:
    """``--view``: native where a display exists, else the web viewer."""
    if view == "auto":
        return "native" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "web"
    return view


def cmd_run(args: argparse.Namespace) -> int:
    from fleet.run.launcher import Fleet

    sc = _load(args)
    args.view = resolve_view(args.view)
    if args.realtime is not None and args.realtime <= 0:
        raise ScenarioError("--realtime", "", "must be positive")
    out = Path(args.out) if args.out else Path("runs") / (
        f"{sc.scenario.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}-s{sc.scenario.seed}")
    if out.exists() and any(out.iterdir()):
        raise ScenarioError("--out", str(out), "folder exists and is not empty")
    viewer = None
    if args.view:  # before the fleet: a viewer that cannot start starts nothing
        from fleet.run import viewer as viewers

        made = not out.exists()
        try:
            viewer = viewers.start_live(args.view, web_port=args.web_port, run_dir=out)
        except viewers.ViewerError as exc:
            if made:
                shutil.rmtree(out, ignore_errors=True)
            raise ScenarioError("--view", args.view, str(exc)) from None
    print(f"fleet: running {sc.scenario.name} ({len(sc.vehicles)} vehicle(s), {sc.scenario.duration_s:g} s "
          f"simulated) → {out}", flush=True)
    try:
        fleet = Fleet(sc, out, realtime=args.realtime or 0.0, log_level=args.log_level, rrd=not args.no_rrd,
                      viewer_url=viewer.grpc_url if viewer is not None else None)
        res = fleet.run()
        m = res.metrics
        for vid, vm in (m.get("vehicles") or {}).items():
            keys = ("controller", "converge_time_s", "cross_track_error_final_m", "position_error_final_m")
            print(f"  {vid}: " + ", ".join(f"{k}={_fmt_metric(vm.get(k))}" for k in keys))
        rtf = m.get("realtime_factor")
        print(f"  status={m.get('status')} ticks={m.get('ticks')} realtime_factor={_fmt_metric(rtf)} "
              f"wall_per_tick_ms={_fmt_metric(m.get('wall_per_tick_ms'))}", flush=True)
        if res.exit_code != 0:
            print(f"fleet: run failed: {res.reason or m.get('reason')}", file=sys.stderr)
        if viewer is not None and not viewer.alive():
            hint = "" if args.no_rrd else f"; replay the run with: fleet view {out}"
            print(f"fleet: the viewer went away during the run{hint}", flush=True)
        elif viewer is not None and not args.close_viewer and not fleet.stop_requested:
            viewers.hold_open(viewer)  # the user looks at the finished run until closing it or Ctrl-C
        return res.exit_code
    finally:
        if viewer is not None:
            viewer.stop()


def cmd_compare(args: argparse.Namespace) -> int:
    from fleet.analysis.compare import compare
    from fleet.scenario.config import Controller

    sc = _load(args)
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    valid = {c.value: c for c in Controller}
    for n in names:
        if n not in valid:
            raise ScenarioError("--controllers", n, f"unknown controller (choose from {', '.join(valid)})")
    out = Path(args.out) if args.out else Path("runs") / (
        f"compare-{sc.scenario.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and any(out.iterdir()):
        raise ScenarioError("--out", str(out), "folder exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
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
        p.add_argument("--solver", default=None, help="NLP solver of the receding-horizon loops: fatrop, ipopt, "
                       "sqpmethod")

    p_run = sub.add_parser("run", help="run a scenario as a fleet of processes")
    scenario_args(p_run)
    p_run.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/<name>-<time>-s<seed>)")
    p_run.add_argument("--realtime", type=float, default=None, metavar="F", help="pace the run to F × wall clock")
    p_run.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    p_run.add_argument("--view", nargs="?", const="auto", default=None, choices=("auto", "native", "web"),
                       help="live viewer while the fleet runs: native where a display exists, else web "
                       "(with --realtime 1 to watch it at the speed of the sea)")
    p_run.add_argument("--web-port", type=int, default=9090, help="port of the web viewer (localhost)")
    p_run.add_argument("--close-viewer", action="store_true", help="stop the live viewer when the run ends "
                       "(default: it stays open until its window is closed or Ctrl-C)")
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
                       help="less log output (-q ERROR, -qq CRITICAL)")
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


if __name__ == "__main__":
    sys.exit(main())
