"""``fleet.api``: the fleet from Python (notebooks, scripts), beside the command line.

    from fleet import api
    r = api.run("1b", duration_s=20, controller="flc", vehicles__asc1__flc__delta_m=-0.2)
    r.trace          # pandas DataFrame of trace.csv, one row per vehicle per outer-loop step
    r.events         # events.csv (one row per γ packet and its fate)
    r.timing         # timing.csv (long format: t, k, vehicle, key, value)
    r.metrics        # metrics.json as a dict
    r.report()       # the figures of ``fleet report`` (PNG paths)
    r.to_mcap()      # the run as an MCAP file of ROS 2 messages (``fleet export``, extra ``export``)
    api.load_run("runs/1b-…")  # the same object from a folder written earlier (by the CLI too)

Where it sits: on top of the layers, beside ``fleet/cli.py`` (tests/test_layout.py). :func:`run`
loads and validates the scenario exactly as ``fleet run`` does (bundled name or file, the same
overrides) and calls the same launcher, :class:`fleet.run.launcher.Fleet`: every run is real
processes over real Zenoh, and the same scenario and seed give the same byte-identical trace.csv
as the command line. The launcher installs SIGINT/SIGTERM handlers, so :func:`run` must be called
from the main thread (a notebook's cells are). pandas is the optional extra ``api``
(``pip install 'cpf-fleet[api]'``); it is imported on first use, not at import of this module.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.run.folder import EVENTS, TIMING, TRACE, RunFolder
from fleet.scenario.config import Scenario, load_scenario
from fleet.scenario.schema import ScenarioError

PANDAS_MISSING = "fleet.api needs pandas: pip install 'cpf-fleet[api]'"

# keyword arguments of run() that are not scenario keys
_RUN_OPTIONS = ("out", "seed", "duration_s", "controller", "realtime", "rrd", "log_level")


def _pandas() -> Any:
    try:
        import pandas
    except ImportError as exc:
        raise ImportError(PANDAS_MISSING) from exc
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
            controller: str | None = None, overrides: dict[str, Any] | None = None) -> Scenario:
    """The scenario as ``fleet run`` resolves it (raises ScenarioError for bad input)."""
    items = tuple((_scenario_key(k), v) for k, v in (overrides or {}).items())
    if isinstance(scenario, Scenario):
        if items or controller is not None:
            raise ScenarioError("fleet.api.run", "", "overrides and controller need a scenario name or file; "
                                "change a Scenario object with dataclasses.replace")
        from dataclasses import replace

        meta = scenario.scenario
        meta = replace(meta, seed=meta.seed if seed is None else seed,
                       duration_s=meta.duration_s if duration_s is None else float(duration_s))
        return replace(scenario, scenario=meta)
    return load_scenario(str(scenario), overrides=items, seed=seed, duration_s=duration_s, controller=controller)


def run(scenario: str | Path | Scenario, **overrides: Any) -> Run:
    """Run a scenario as a fleet of processes (as ``fleet run``) and return the :class:`Run`.

    ``scenario``: a bundled name (``"1b"``), a ``.toml`` file or a :class:`Scenario`. Keywords:
    ``out`` (run folder; default ``runs/<name>-<time>-s<seed>``, which must not hold files),
    ``seed``, ``duration_s``, ``controller`` (``flc``, ``mpc``, ``lmpc``, ``lmpc-vt``),
    ``realtime`` (pace to that factor of wall clock), ``rrd`` (write run.rrd; default False),
    ``log_level``; every other keyword is a scenario key as for ``--set``, with ``__`` for the dots
    (``channel__loss_probability=0.3``, ``vehicles__asc1__flc__delta_m=-0.2``). A run that fails
    is returned too: look at ``r.ok`` and ``r.reason``.
    """
    from fleet.run.launcher import Fleet

    opts = {k: overrides.pop(k) for k in _RUN_OPTIONS if k in overrides}
    sc = resolve(scenario, seed=opts.get("seed"), duration_s=opts.get("duration_s"),
                 controller=opts.get("controller"), overrides=overrides)
    out = Path(opts["out"]) if opts.get("out") is not None else _default_out(sc)
    if out.exists() and any(out.iterdir()):
        raise ScenarioError("out", str(out), "folder exists and is not empty")
    res = Fleet(sc, out, realtime=float(opts.get("realtime") or 0.0), log_level=str(opts.get("log_level", "WARNING")),
                rrd=bool(opts.get("rrd", False))).run()
    r = load_run(out) if RunFolder(out).has_trace else Run(
        dir=out, trace=_pandas().DataFrame(), events=_pandas().DataFrame(), timing=_pandas().DataFrame(),
        metrics=res.metrics, scenario=sc)
    r.exit_code = res.exit_code
    return r
