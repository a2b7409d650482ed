"""``fleet.api``: the fleet from Python (notebooks, scripts), beside the command line.

    from fleet import api
    r = api.run("1b", duration_s=20, controller="flc", vehicles__asc1__flc__delta_m=-0.2)
    r.trace          # pandas DataFrame of trace.csv, one row per vehicle per outer-loop step
    r.events         # events.csv (one row per γ packet and its fate)
    r.timing         # timing.csv (long format: t, k, vehicle, key, value)
    r.metrics        # metrics.json as a dict
    r.report()       # the figures of ``fleet report`` (PNG paths)
    r.verdict_line   # "verdict: ok", or what failed (run() prints it, as ``fleet run`` does)
    api.run("1b", check=True)  # raises MissionError when the run or its mission verdict fails
    r.to_mcap()      # the run as an MCAP file of ROS 2 messages (``fleet export``, extra ``export``)
    api.load_run("runs/1b-…")  # the same object from a folder written earlier (by the CLI too)

Where it sits: on top of the layers, beside ``fleet/cli.py`` (tests/test_layout.py). :func:`run`
loads and validates the scenario exactly as ``fleet run`` does (bundled name or file, the same
overrides) and calls the same launcher, :class:`fleet.run.launcher.Fleet`: every run is real
processes over real Zenoh, and the same scenario and seed give the same byte-identical trace.csv
as the command line. The launcher installs SIGINT/SIGTERM handlers, so :func:`run` must be called
from the main thread (a notebook's cells are). pandas is the optional extra ``api``
(``.venv/bin/pip install '.[api]'`` from the source folder); it is imported on first use, not at
import of this module.
"""

from __future__ import annotations

import datetime
import difflib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from fleet.run.folder import EVENTS, TIMING, TRACE, RunFolder
from fleet.run.hints import install_hint
from fleet.run.metrics import verdict_line, verdict_passed
from fleet.scenario.config import Scenario, load_scenario
from fleet.scenario.schema import ScenarioError

PANDAS_MISSING = "fleet.api needs pandas: {install}"  # the extra api (fleet.run.hints)

# keyword arguments of run() that are not scenario keys
_RUN_OPTIONS = ("out", "seed", "duration_s", "controller", "preset", "realtime", "rrd", "log_level", "check",
                "quiet")


class MissionError(RuntimeError):
    """``run(..., check=True)``: the run failed or its mission verdict did. The message is the
    verdict line (what failed); ``run`` is the :class:`Run`, its folder written as without check."""

    def __init__(self, run: Run) -> None:
        super().__init__(f"{run.dir}: {run.verdict_line}")
        self.run = run


def _pandas() -> Any:
    try:
        import pandas
    except ImportError as exc:
        raise ImportError(PANDAS_MISSING.format(install=install_hint("api"))) from exc
    return pandas


@dataclass
class Run:
    """One run folder, read: its tables as pandas DataFrames and its metrics as a dict."""

    dir: Path
    trace: Any  # pandas.DataFrame
    events: Any
    timing: Any
    metrics: dict[str, Any] = field(default_factory=dict)
    scenario: Scenario | None = None
    exit_code: int | None = None  # of the launcher, for a run made by run(); None when loaded

    @property
    def status(self) -> str:
        return str(self.metrics.get("status") or "unknown")

    @property
    def ok(self) -> bool:
        return self.status == "completed" and self.exit_code in (None, 0)

    @property
    def reason(self) -> str:
        return str(self.metrics.get("reason") or "")

    @property
    def verdict(self) -> dict[str, Any]:
        """The mission verdict of metrics.json: ``{"ok": …, "failures": […]}`` ({} without one)."""
        v = self.metrics.get("verdict")
        return v if isinstance(v, dict) else {}

    @property
    def passed(self) -> bool:
        """The run completed and its mission verdict is ok (what ``fleet run --strict`` exits 0 on)."""
        return self.ok and verdict_passed(self.metrics)

    @property
    def verdict_line(self) -> str:
        """The verdict as ``fleet run`` prints it last: ``verdict: ok`` or ``verdict: FAIL — …``."""
        return verdict_line(self.metrics)

    @property
    def vehicle_ids(self) -> list[str]:
        if self.scenario is not None:
            return list(self.scenario.vehicle_ids)
        return list(dict.fromkeys(self.trace["vehicle"])) if "vehicle" in self.trace else []

    def vehicle(self, vid: str) -> Any:
        """The trace rows of one vehicle (a DataFrame indexed from 0)."""
        if vid not in self.vehicle_ids:
            raise KeyError(f"no vehicle {vid!r} in {self.dir} (vehicles: {', '.join(self.vehicle_ids)})")
        return self.trace[self.trace["vehicle"] == vid].reset_index(drop=True)

    def report(self, out: str | Path | None = None) -> list[Path]:
        """The figures of ``fleet report`` (default into ``DIR/report``); the PNG paths written."""
        from fleet.analysis.report import make_report

        return make_report(self.dir, Path(out) if out is not None else None)

    def to_mcap(self, path: str | Path | None = None) -> Path:
        """The run as one MCAP file of ROS 2 messages, as ``fleet export`` (default ``DIR/run.mcap``); its path.
        Needs the extra ``export``; raises :class:`fleet.run.export.ExportError` for a folder it cannot read."""
        from fleet.run.export import export_mcap

        return export_mcap(self.dir, path)

    def __repr__(self) -> str:
        return (f"Run({str(self.dir)!r}, status={self.status!r}, vehicles={self.vehicle_ids}, "
                f"rows={len(self.trace)})")


def load_run(run_dir: str | Path) -> Run:
    """A run folder written by ``fleet run`` (or :func:`run`) as a :class:`Run` (read by
    fleet.run.folder.RunFolder, as ``fleet report`` reads it)."""
    folder = RunFolder(run_dir)
    d = folder.path
    if not folder.has_trace:
        raise FileNotFoundError(f"{d}: no trace.csv here (not a run folder of fleet run)")
    metrics = folder.metrics()
    try:
        scenario = folder.scenario()
    except ScenarioError:  # an older folder the schema no longer reads: the tables still are
        scenario = None
    _pandas()  # before the frames: without pandas, the one line that says how to get it
    return Run(dir=d, trace=folder.frame(TRACE), events=folder.frame(EVENTS), timing=folder.frame(TIMING),
               metrics=metrics, scenario=scenario, exit_code=(metrics.get("launcher") or {}).get("exit_code"))


def _scenario_key(name: str) -> str:
    """A keyword argument as a scenario key: ``channel__loss_probability`` → ``channel.loss_probability``."""
    return name.replace("__", ".")


def _default_out(sc: Scenario) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{sc.scenario.name}-{stamp}-s{sc.scenario.seed}"
    out, i = base, 1
    while out.exists():  # two runs in the same second (a loop in a notebook)
        out, i = base.with_name(f"{base.name}-{i}"), i + 1
    return out


def resolve(scenario: str | Path | Scenario, *, seed: int | None = None, duration_s: float | None = None,
            controller: str | None = None, preset: str | None = None,
            overrides: dict[str, Any] | None = None) -> Scenario:
    """The scenario as ``fleet run`` resolves it (raises ScenarioError for bad input); ``preset`` as
    ``--preset`` (fleet/scenario/presets.py), applied before the overrides."""
    items = tuple((_scenario_key(k), v) for k, v in (overrides or {}).items())
    if isinstance(scenario, Scenario):
        if items or controller is not None or preset is not None:
            raise ScenarioError("fleet.api.run", "", "overrides, controller and preset need a scenario name or "
                                "file; change a Scenario object with dataclasses.replace")
        from dataclasses import replace

        meta = scenario.scenario
        mission = meta.mission_s if meta.mission_s is not None or duration_s is None else meta.duration_s
        meta = replace(meta, seed=meta.seed if seed is None else seed, mission_s=mission,
                       duration_s=meta.duration_s if duration_s is None else float(duration_s))
        return replace(scenario, scenario=meta)
    return load_scenario(str(scenario), preset=preset, overrides=items, seed=seed, duration_s=duration_s,
                         controller=controller)


def _check_keywords(overrides: dict[str, Any]) -> None:
    """A keyword of :func:`run` that is neither one of its options nor a scenario key (``table__key``,
    or a whole top-level table): TypeError naming the function's keywords, as Python's own does."""
    tables = {f.name for f in fields(Scenario)}
    for name in overrides:
        if "__" in name or name in tables:
            continue  # a scenario key: the scenario's own check names its table's keys
        close = difflib.get_close_matches(name, [*_RUN_OPTIONS, *sorted(tables)], n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise TypeError(f"run() got an unexpected keyword argument {name!r}{hint} (its keywords: "
                        f"{', '.join(_RUN_OPTIONS)}; a scenario key with __ for its dots, e.g. "
                        "channel__loss_probability=0.3)")


def run(scenario: str | Path | Scenario, **overrides: Any) -> Run:
    """Run a scenario as a fleet of processes (as ``fleet run``) and return the :class:`Run`.

    ``scenario``: a bundled name (``"1b"``), a ``.toml`` file or a :class:`Scenario`. Keywords:
    ``out`` (run folder; default ``runs/<name>-<time>-s<seed>``, which must not hold files),
    ``seed``, ``duration_s`` (the run's length; the mission stays the scenario's own, and a shorter
    run is judged on what it can show: docs/outputs.md, "Mission verdict"), ``controller``
    (``flc``, ``mpc``, ``lmpc``, ``lmpc-vt``), ``preset`` (``"thesis"``, ``"thesis-41"``: as
    ``--preset``, applied before the other keywords), ``realtime`` (pace to that factor of wall clock),
    ``rrd`` (write run.rrd; default False), ``log_level``, ``check`` (raise :class:`MissionError`
    when the run or its mission verdict fails; default False: the run is returned, look at
    ``r.passed``, ``r.verdict_line``) and ``quiet`` (do not print the verdict line); every other
    keyword is a scenario key as for ``--set``, with ``__`` for the dots
    (``channel__loss_probability=0.3``, ``vehicles__asc1__flc__delta_m=-0.2``). A keyword that is
    neither raises TypeError; a bad scenario key or value ScenarioError, before anything starts.
    """
    from fleet.run.launcher import Fleet

    opts = {k: overrides.pop(k) for k in _RUN_OPTIONS if k in overrides}
    _check_keywords(overrides)
    _pandas()  # before the run: without pandas, the one line that says how to get it, nothing started
    sc = resolve(scenario, seed=opts.get("seed"), duration_s=opts.get("duration_s"),
                 controller=opts.get("controller"), preset=opts.get("preset"), overrides=overrides)
    out = Path(opts["out"]) if opts.get("out") is not None else _default_out(sc)
    if out.exists() and any(out.iterdir()):
        raise ScenarioError("out", str(out), "folder exists and is not empty")
    res = Fleet(sc, out, realtime=float(opts.get("realtime") or 0.0), log_level=str(opts.get("log_level", "WARNING")),
                rrd=bool(opts.get("rrd", False))).run()
    r = load_run(out) if RunFolder(out).has_trace else Run(
        dir=out, trace=_pandas().DataFrame(), events=_pandas().DataFrame(), timing=_pandas().DataFrame(),
        metrics=res.metrics, scenario=sc)
    r.exit_code = res.exit_code
    if not opts.get("quiet"):
        print(r.verdict_line, flush=True)
    if opts.get("check") and not r.passed:
        raise MissionError(r)
    return r
