"""``fleet report DIR``: the thesis's figures (§6.2) drawn from a run folder's files, as PNG.

Reads what the recorder wrote (``trace.csv``, ``events.csv``, ``metrics.json``) and the resolved
``scenario.toml`` (paths, obstacles, input bounds, vehicle order) and draws, one PNG each:

=============== =====================================================================================
paths.png       reference paths, trajectories, obstacles, start poses; formation snapshots (n > 1)
error.png       position error norm |p − p_ref(γ)| and cross-track distance vs t
controls.png    outer-loop commands u_d, r_d and the actual u, r vs t, with the input set U
vdot.png        V̇ of the applied control vs the enforced bound and the FLC bound (4.21)
gamma.png       γ_i − s_i vs t (and, for n > 1, its disagreement with the fleet mean)
u_c.png         cooperative correction speed ũ_c (only when some ũ_c ≠ 0)
comms.png       packet events per directed link, coloured by fate (only with events.csv rows)
estimates.png   estimation errors x̂ − x, … (only where an estimate differs from the truth)
compare.png     a ``fleet compare`` folder: the controllers' paths and error norms overlaid
sweep.png       a folder with ``summary.csv``: every metric against the first parameter
=============== =====================================================================================

A figure with no data is skipped. Matplotlib (the optional extra ``report``) is imported inside
:func:`make_report`, never at module import, and draws off-screen (Agg canvas, no pyplot state),
so the report is safe to call from tests and notebooks. Vehicle colours follow
:data:`fleet.run.rrlog.PALETTE` by scenario order, as in the rerun recording.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("report")

DPI = 120
SIZE_IN = (8.0, 5.0)
MATPLOTLIB_MISSING = "fleet report needs matplotlib: pip install 'cpf-fleet[report]'"
DEFAULT_U_MAX_MPS, DEFAULT_R_MAX_RADPS = 1.5, 0.5  # Table 6-2, when the scenario cannot be read
FORMATION_SNAPSHOTS = 5

# fate → colour of comms.png (EVENT_COLUMNS' fates, in that order)
FATE_COLOURS = {
    "delivered": "#2ca02c",
    "lost": "#d62728",
    "collision": "#ff7f0e",
    "half_duplex": "#9467bd",
    "out_of_range": "#8c564b",
    "outage": "#7f7f7f",
    "too_large": "#e377c2",
    "in_flight": "#17becf",
}
CONTROLLER_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")

STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8,
    "legend.framealpha": 0.85,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.4,
    "savefig.dpi": DPI,
}


class ReportError(RuntimeError):
    """A folder the report cannot draw (the message names the folder and the reason)."""


# -- reading the run folder ----------------------------------------------------------------------
@dataclass
class RunData:
    """One run folder, parsed: per-vehicle columns as float arrays (NaN where a cell is empty)."""

    run_dir: Path
    ids: list[str]
    series: dict[str, dict[str, np.ndarray]]
    events: list[dict[str, str]] = field(default_factory=list)
    scenario: Any = None  # fleet.scenario.config.Scenario, or None when scenario.toml could not be read
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        if self.scenario is not None:
            return str(self.scenario.scenario.name)
        return str(self.metrics.get("scenario") or self.run_dir.name)

    def col(self, vid: str, name: str) -> np.ndarray | None:
        """The column, or None when it is absent or every cell is empty."""
        a = self.series[vid].get(name)
        if a is None or not np.isfinite(a).any():
            return None
        return a

    def vehicle_cfg(self, vid: str) -> Any:
        if self.scenario is None:
            return None
        try:
            return self.scenario.vehicle(vid)
        except KeyError:
            return None

    def controller(self, vid: str) -> str:
        vm = (self.metrics.get("vehicles") or {}).get(vid) or {}
        if vm.get("controller"):
            return str(vm["controller"])
        v = self.vehicle_cfg(vid)
        return v.controller.value if v is not None else ""


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_trace(path: Path) -> tuple[list[str], dict[str, dict[str, np.ndarray]]]:
    """trace.csv → (vehicle ids in order of appearance, {vid: {column: array}})."""
    rows: dict[str, list[list[str]]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header or "vehicle" not in header or "t" not in header:
            raise ReportError(f"{path}: not a trace.csv (no header with t and vehicle)")
        vi = header.index("vehicle")
        for rec in reader:
            if len(rec) == len(header):  # a run cut mid-write may leave a short last line
                rows.setdefault(rec[vi], []).append(rec)
    series: dict[str, dict[str, np.ndarray]] = {}
    for vid, recs in rows.items():
        cols = list(zip(*recs, strict=True))
        series[vid] = {name: np.array([_float(c) for c in cols[j]]) for j, name in enumerate(header) if j != vi}
    return list(rows), series


def read_events(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [r for r in csv.DictReader(f) if r.get("src") and r.get("dst")]


def load_run(run_dir: Path) -> RunData:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run folder")
    trace = run_dir / "trace.csv"
    if not trace.is_file():
        raise ReportError(f"{run_dir}: no trace.csv here (a run folder of 'fleet run' or 'fleet compare' is needed)")
    ids, series = read_trace(trace)
    if not ids:
        raise ReportError(f"{trace}: no rows (the run recorded no outer-loop step)")
    scenario = None
    sc_path = run_dir / "scenario.toml"
    if sc_path.is_file():
        from fleet.scenario.config import load_scenario

        try:
            scenario = load_scenario(str(sc_path))
        except Exception as exc:  # an old folder whose scenario the schema no longer reads: draw without it
            log.warning("%s: %s; drawing without the scenario (no paths from p_ref, no obstacles)", sc_path, exc)
    metrics: dict[str, Any] = {}
    if (run_dir / "metrics.json").is_file():
        try:
            metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
        except ValueError as exc:
            log.warning("%s: %s", run_dir / "metrics.json", exc)
    if scenario is not None:  # scenario order first (stable colours), then anything else in the trace
        order = [vid for vid in scenario.vehicle_ids if vid in series]
        ids = order + [vid for vid in ids if vid not in order]
    return RunData(run_dir=run_dir, ids=ids, series=series, events=read_events(run_dir / "events.csv"),
                   scenario=scenario, metrics=metrics)


# -- helpers ---------------------------------------------------------------------------------------
def _palette() -> list[str]:
    from fleet.run.rrlog import PALETTE

    return ["#{:02x}{:02x}{:02x}".format(*c) for c in PALETTE]


def _colours(run: RunData) -> dict[str, str]:
    pal = _palette()
    index = {vid: i for i, vid in enumerate(run.scenario.vehicle_ids)} if run.scenario is not None else {}
    extra = len(index)
    out = {}
    for vid in run.ids:
        if vid not in index:
            index[vid] = extra
            extra += 1
        out[vid] = pal[index[vid] % len(pal)]
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def _gamma_unit(run: RunData) -> str:
    """rad when every path is a circle (γ is the polar angle), else the paths' own γ-units."""
    if run.scenario is not None and all(v.path.type.value == "circle" for v in run.scenario.vehicles):
        return "rad"
    return "γ-units"


def _title(run: RunData, what: str) -> str:
    return f"{run.name}: {what}"


def _figure(Figure: Any, *, size: tuple[float, float] = SIZE_IN, **kw: Any) -> Any:
    return Figure(figsize=size, layout="constrained", **kw)


def _legend(ax: Any, **kw: Any) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, **kw)


def _differs(a: np.ndarray | None, b: np.ndarray | None, tol: float = 1e-9) -> bool:
    if a is None or b is None:
        return False
    d = np.abs(a - b)
    d = d[np.isfinite(d)]
    return bool(d.size) and float(d.max()) > tol


def _ref_polyline(run: RunData, vid: str) -> np.ndarray | None:
    """Points of p_ref over the stretch of path the run used (a circle: the whole lap)."""
    s = run.series[vid]
    v = run.vehicle_cfg(vid)
    g = run.col(vid, "gamma")
    if v is None or g is None:
        xr, yr = run.col(vid, "x_ref"), run.col(vid, "y_ref")
        return None if xr is None or yr is None else np.column_stack([xr, yr])
    path = v.path.build()
    g = g[np.isfinite(g)]
    if v.path.type.value == "circle":
        lo = float(g.min())
        hi = max(float(g.max()), lo + 2 * math.pi)
        return path.polyline(lo, hi, max(400, int(60 * (hi - lo))))
    lo, hi = float(g.min()), float(g.max())
    for x, y, guess in ((s["x"][0], s["y"][0], g[0]), (s["x"][-1], s["y"][-1], g[-1])):  # where the vehicle was
        if math.isfinite(x) and math.isfinite(y):
            gp = float(path.closest_gamma(np.array([x, y]), float(guess)))
            lo, hi = min(lo, gp), max(hi, gp)
    pad = 0.05 * (hi - lo) + 1e-6
    return path.polyline(lo - pad, hi + pad, 600)


def _common_ticks(run: RunData) -> np.ndarray:
    """Ticks k present for every vehicle (the rows of one outer-loop step)."""
    common: set[float] | None = None
    for vid in run.ids:
        ks = set(run.series[vid]["k"].tolist())
        common = ks if common is None else common & ks
    return np.array(sorted(common or ()))


def _at_ticks(run: RunData, vid: str, name: str, ks: np.ndarray) -> np.ndarray:
    s = run.series[vid]
    idx = {k: i for i, k in enumerate(s["k"].tolist())}
    return np.array([s[name][idx[k]] for k in ks.tolist()])


# -- figures of one run ----------------------------------------------------------------------------
def _draw_obstacles(ax: Any, run: RunData, Circle: Any) -> None:
    if run.scenario is None:
        return
    for i, o in enumerate(run.scenario.obstacles):
        ax.add_patch(Circle(tuple(o.center), o.radius, facecolor="0.6", edgecolor="0.2", alpha=0.7, lw=1.0,
                            zorder=3, label="obstacle" if i == 0 else None))


def _start_pose(run: RunData, vid: str) -> tuple[float, float, float]:
    v = run.vehicle_cfg(vid)
    if v is not None:
        return tuple(v.start)
    s = run.series[vid]
    return float(s["x"][0]), float(s["y"][0]), float(s["psi"][0])


def _draw_start(ax: Any, pose: tuple[float, float, float], colour: str, label: str | None) -> None:
    x0, y0, psi0 = pose
    # matplotlib's (3, 0, a) triangle points up for a = 0: turn it to the heading ψ
    ax.plot([x0], [y0], marker=(3, 0, math.degrees(psi0) - 90.0), ms=11, color=colour, mec="k", mew=0.8, ls="none",
            zorder=5, label=label)


def fig_paths(run: RunData, Figure: Any, Circle: Any) -> Any:
    colours = _colours(run)
    fig = _figure(Figure)
    ax = fig.add_subplot()
    for vid in run.ids:  # trajectories first: the legend lists the vehicles, then the symbols
        s, ctrl = run.series[vid], run.controller(vid)
        ax.plot(s["x"], s["y"], color=colours[vid], lw=1.6, label=f"{vid} ({ctrl})" if ctrl else vid, zorder=3)
    multi = len(run.ids) > 1
    for vid in run.ids:
        s, c = run.series[vid], colours[vid]
        ref = _ref_polyline(run, vid)
        if ref is not None:
            ax.plot(ref[:, 0], ref[:, 1], ls="--", lw=1.0, color=c, alpha=0.6, zorder=2)
        _draw_start(ax, _start_pose(run, vid), c, None)
        ax.plot([s["x"][-1]], [s["y"][-1]], marker="o", ms=5, color=c, mec="k", mew=0.6, ls="none", zorder=5)
    # legend entries of the symbols, in a neutral colour when they stand for every vehicle
    neutral = "0.55" if multi else colours[run.ids[0]]
    ax.plot([], [], ls="--", lw=1.0, color=neutral, label="reference path p_ref(γ)")
    ax.plot([], [], marker=(3, 0, 0), ms=9, color=neutral, mec="k", mew=0.8, ls="none", label="start pose")
    ax.plot([], [], marker="o", ms=5, color=neutral, mec="k", mew=0.6, ls="none", label="end")
    _draw_obstacles(ax, run, Circle)
    if multi:
        ks = _common_ticks(run)
        if ks.size >= 2:
            picks = ks[np.unique(np.linspace(0, ks.size - 1, FORMATION_SNAPSHOTS).round().astype(int))]
            ts = _at_ticks(run, run.ids[0], "t", picks)
            xs = np.vstack([_at_ticks(run, vid, "x", picks) for vid in run.ids])  # (vehicle, snapshot)
            ys = np.vstack([_at_ticks(run, vid, "y", picks) for vid in run.ids])
            for j, t in enumerate(ts):
                ax.plot(xs[:, j], ys[:, j], color="k", lw=0.9, alpha=0.7, marker="o", ms=3.5, zorder=4,
                        label="formation (positions joined)" if j == 0 else None)
                ax.annotate(f"{t:.3g} s", (xs[-1, j], ys[-1, j]), textcoords="offset points", xytext=(5, -3),
                            fontsize=7, color="0.2", zorder=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(run, "paths and trajectories"))
    ax.legend(loc="best")
    return fig


def fig_error(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "e_pos") is not None or run.col(vid, "cross_track") is not None]
    if not have:
        return None
    fig = _figure(Figure)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for vid in have:
        s = run.series[vid]
        ax1.plot(s["t"], s["e_pos"], color=colours[vid], label=vid)
        ax2.plot(s["t"], s["cross_track"], color=colours[vid], label=vid)
    ax1.set_ylabel("|p − p_ref(γ)| [m]")
    ax1.set_title(_title(run, "position error norm and cross-track distance"))
    ax2.set_ylabel("cross-track [m]")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.set_ylim(bottom=0.0)
    _legend(ax1, loc="upper right")
    return fig


def _bounds(run: RunData, vid: str) -> tuple[float, float, float]:
    v = run.vehicle_cfg(vid)
    if v is None:
        return 0.0, DEFAULT_U_MAX_MPS, DEFAULT_R_MAX_RADPS
    return v.inputs.u_min_mps, v.inputs.u_max_mps, v.inputs.r_max_radps


def fig_controls(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "u_d") is not None or run.col(vid, "r_d") is not None]
    if not have:
        return None
    fig = _figure(Figure)
    axu, axr = fig.subplots(2, 1, sharex=True)
    for vid in have:
        s, c = run.series[vid], colours[vid]
        axu.plot(s["t"], s["u_d"], color=c, label=vid)
        axu.plot(s["t"], s["u"], color=c, lw=0.9, ls=":")
        axr.plot(s["t"], s["r_d"], color=c)
        axr.plot(s["t"], s["r"], color=c, lw=0.9, ls=":")
    for u_min, u_max, r_max in sorted({_bounds(run, vid) for vid in have}):
        axu.axhline(u_max, color="k", ls="--", lw=1.0)
        if u_min != 0.0:
            axu.axhline(u_min, color="k", ls="--", lw=1.0)
        axr.axhline(r_max, color="k", ls="--", lw=1.0)
        axr.axhline(-r_max, color="k", ls="--", lw=1.0)
    axu.plot([], [], color="0.3", label="command u_d, r_d")
    axu.plot([], [], color="0.3", lw=0.9, ls=":", label="actual u (over ground), r")
    axu.plot([], [], color="k", ls="--", lw=1.0, label="input set U")
    axu.set_ylabel("surge u [m/s]")
    axr.set_ylabel("yaw rate r [rad/s]")
    axr.set_xlabel("t [s]")
    axu.set_title(_title(run, "outer-loop commands and actual speeds"))
    handles, labels = axu.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper")
    return fig


def _vdot_exceeds(vdot: np.ndarray, bound: np.ndarray) -> np.ndarray:
    from fleet.run.metrics import VDOT_TOL

    with np.errstate(invalid="ignore"):
        return vdot > bound + VDOT_TOL * np.maximum(1.0, np.abs(bound))


def fig_vdot(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "vdot") is not None]
    if not have:
        return None
    n = len(have)
    fig = _figure(Figure, size=(SIZE_IN[0], max(SIZE_IN[1], 1.0 + 2.0 * n)))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for ax, vid in zip(axes, have, strict=True):
        s = run.series[vid]
        t, vdot = s["t"], s["vdot"]
        bound, ref = run.col(vid, "vdot_bound"), run.col(vid, "vdot_ref")
        # V̇ wide underneath, the bounds thin on top: where they coincide both stay visible
        ax.plot(t, vdot, color=colours[vid], lw=2.2, alpha=0.85, label="V̇ of the applied control", zorder=2)
        vals = [vdot]
        if ref is not None:
            ax.plot(t, ref, color="0.3", ls=":", lw=1.3, label="FLC bound −εᵀK_k tanh ε (4.21)", zorder=3)
            vals.append(ref)
        notes = []
        if bound is not None and _differs(bound, vdot, tol=1e-12):  # the FLC records its own V̇ as the bound
            ax.plot(t, bound, color="k", ls="--", lw=1.0, label="contractive bound vdot_bound", zorder=4)
            vals.append(bound)
            slack = s.get("slack")
            free = ~(slack > 0.0) if slack is not None else np.ones(vdot.shape, dtype=bool)
            over = _vdot_exceeds(vdot, bound) & free
            if over.any():
                ax.plot(t[over], vdot[over], ls="none", marker="x", ms=3.5, mew=0.9, color="#d62728", zorder=5,
                        label="V̇ > vdot_bound (no slack)")
            notes.append(f"V̇ > vdot_bound at {int(over.sum())} steps")
        if ref is not None:
            notes.append(f"V̇ > (4.21) at {int(_vdot_exceeds(vdot, ref).sum())} steps")
        ctrl = run.controller(vid)
        ax.set_title(f"{vid} ({ctrl})" + (": " + ", ".join(notes) if notes else ""), fontsize=9, loc="left")
        allv = np.abs(np.concatenate(vals))
        allv = allv[np.isfinite(allv) & (allv > 0)]
        if allv.size and allv.max() / max(float(np.percentile(allv, 50)), 1e-12) > 100:
            # decades matter (the bound shrinks to 0 with the error): logarithmic beyond ~the 5th percentile
            lin = 10 ** math.floor(math.log10(max(float(np.percentile(allv, 5)), 1e-9)))
            ax.set_yscale("symlog", linthresh=lin)
        ax.set_ylabel("V̇ [m²/s]")
        _legend(ax, loc="lower right")
    fig.suptitle(_title(run, "Lyapunov derivative V̇ vs its bounds"), fontsize=11)
    axes[-1].set_xlabel("t [s]")
    return fig


def _gamma_minus_s(run: RunData, vid: str) -> np.ndarray | None:
    g = run.col(vid, "gamma")
    if g is None:
        return None
    off = run.col(vid, "gamma_offset")
    return g - (np.nan_to_num(off, nan=0.0) if off is not None else 0.0)


def fig_gamma(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "gamma") is not None]
    if not have:
        return None
    unit = _gamma_unit(run)
    multi = len(have) > 1
    fig = _figure(Figure)
    axes = fig.subplots(2, 1, sharex=True) if multi else [fig.add_subplot()]
    for vid in have:
        axes[0].plot(run.series[vid]["t"], _gamma_minus_s(run, vid), color=colours[vid], label=vid)
    axes[0].set_ylabel(f"γ − s [{unit}]")
    axes[0].set_title(_title(run, "path parameters γ_i − s_i (formation offset removed)"))
    _legend(axes[0], loc="upper left")
    if multi:
        ks = _common_ticks(run)
        if ks.size:
            vals = {}
            for vid in have:
                off = run.col(vid, "gamma_offset")
                g = _at_ticks(run, vid, "gamma", ks)
                if off is not None:
                    g = g - np.nan_to_num(_at_ticks(run, vid, "gamma_offset", ks), nan=0.0)
                vals[vid] = g
            mean = np.mean(np.vstack(list(vals.values())), axis=0)
            t = _at_ticks(run, have[0], "t", ks)
            for vid in have:
                d = vals[vid] - mean
                d[np.abs(d) < 1e-12] = 0.0  # round-off of the mean, not disagreement
                axes[1].plot(t, d, color=colours[vid], label=vid)
        axes[1].axhline(0.0, color="k", lw=0.8)
        axes[1].set_ylabel(f"(γ_i − s_i) − mean [{unit}]")
        axes[1].set_title("coordination error: distance to the fleet mean", fontsize=9, loc="left")
    axes[-1].set_xlabel("t [s]")
    return fig


def fig_u_c(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    if not any(_differs(run.col(vid, "u_c"), np.zeros(1), tol=0.0) for vid in run.ids):
        return None  # a vehicle alone, or cooperation off: ũ_c ≡ 0
    have = [vid for vid in run.ids if run.col(vid, "u_c") is not None]
    fig = _figure(Figure)
    ax = fig.add_subplot()
    for vid in have:
        ax.plot(run.series[vid]["t"], run.series[vid]["u_c"], color=colours[vid], label=vid)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"ũ_c [{_gamma_unit(run)}/s]")
    ax.set_title(_title(run, "cooperative correction speeds ũ_c"))
    _legend(ax, loc="upper right")
    return fig


def fig_comms(run: RunData, Figure: Any) -> Any | None:
    ev = [e for e in run.events if math.isfinite(_float(e.get("t_sent", "")))]
    if not ev:
        return None
    colours = _colours(run)
    order = {vid: i for i, vid in enumerate(run.ids)}
    links = sorted({(e["src"], e["dst"]) for e in ev}, key=lambda ln: (order.get(ln[0], 99), order.get(ln[1], 99), ln))
    row = {ln: i for i, ln in enumerate(links)}
    delivered = [e for e in ev if e["fate"] == "delivered" and math.isfinite(_float(e.get("delay_s", "")))]
    n = len(links)
    fig = _figure(Figure, size=(SIZE_IN[0], max(SIZE_IN[1], 2.0 + 0.35 * n)))
    if delivered:
        ax, axd = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    else:
        ax, axd = fig.add_subplot(), None
    fates = [f for f in FATE_COLOURS if any(e["fate"] == f for e in ev)]
    fates += sorted({e["fate"] for e in ev} - set(fates))
    for f in fates:
        sel = [e for e in ev if e["fate"] == f]
        ax.scatter([_float(e["t_sent"]) for e in sel], [row[(e["src"], e["dst"])] for e in sel], marker="|",
                   s=90, linewidths=1.3, color=FATE_COLOURS.get(f, "k"), label=f"{f} ({len(sel)})", zorder=3)
    ax.set_yticks(range(n), [f"{a} → {b}" for a, b in links])
    for lab, (a, _) in zip(ax.get_yticklabels(), links, strict=True):
        lab.set_color(colours.get(a, "k"))
    ax.set_ylim(n - 0.5, -0.5)
    ax.grid(axis="y", alpha=0.0)
    ax.set_ylabel("link (sender → receiver)")
    total = len(ev)
    ok = sum(1 for e in ev if e["fate"] == "delivered")
    ax.set_title(_title(run, f"communication events at send time ({ok}/{total} delivered)"))
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), title="fate")
    if axd is not None:
        for src in sorted({e["src"] for e in delivered}, key=lambda v: order.get(v, 99)):
            sel = [e for e in delivered if e["src"] == src]
            axd.plot([_float(e["t_sent"]) for e in sel], [_float(e["delay_s"]) for e in sel], ls="none", marker=".",
                     ms=3, color=colours.get(src, "k"), label=f"from {src}")
        axd.set_ylabel("delay [s]")
        axd.set_ylim(bottom=0.0)
        axd.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
        axd.set_xlabel("t sent [s]")
    else:
        ax.set_xlabel("t sent [s]")
    return fig


def _true_relative_surge(run: RunData, vid: str) -> np.ndarray:
    """u_r = u − (R(ψ)ᵀ v_c)_x: the true surge speed relative to water (what u_meas and u_hat are)."""
    s = run.series[vid]
    cx, cy = run.scenario.current.velocity_mps if run.scenario is not None else (0.0, 0.0)
    return s["u"] - (cx * np.cos(s["psi"]) + cy * np.sin(s["psi"]))


def _observer_on(run: RunData, vid: str) -> bool:
    v = run.vehicle_cfg(vid)
    if v is not None:
        return bool(v.observer.enabled)
    cx = run.col(vid, "cx_hat")  # no scenario: an estimate that moves
    return cx is not None and _differs(cx, np.full(1, cx[np.isfinite(cx)][0]))


def fig_estimates(run: RunData, Figure: Any) -> Any | None:
    colours = _colours(run)
    cur = run.scenario.current.velocity_mps if run.scenario is not None else (0.0, 0.0)
    pos, head, surge, yaw, current = ("position [m]", "heading [rad]", "surge u_r [m/s]", "yaw rate r [rad/s]",
                                      "current [m/s]")
    # panel → [(vid, label, estimate − truth, measurement − truth or None, linestyle)]
    panels: dict[str, list[tuple[str, str, np.ndarray, np.ndarray | None, str]]] = {
        k: [] for k in (pos, head, surge, yaw, current)}

    def add(panel: str, vid: str, label: str, est: np.ndarray | None, meas: np.ndarray | None, ls: str) -> None:
        """est/meas are errors (− truth); the estimate's line, with the measurement's dots behind it."""
        zero = np.zeros(1)
        if _differs(est, zero) or (est is None and _differs(meas, zero)):
            main = est if est is not None else meas
            dots = meas if est is not None and _differs(meas, est) else None  # no dots where x̂ is the measurement
            panels[panel].append((vid, label, main, dots, ls))

    for vid in run.ids:
        s = run.series[vid]

        def err(name: str, truth: np.ndarray, vid: str = vid) -> np.ndarray | None:
            a = run.col(vid, name)
            return None if a is None else a - truth

        add(pos, vid, "x", err("x_hat", s["x"]), err("x_meas", s["x"]), "-")
        add(pos, vid, "y", err("y_hat", s["y"]), err("y_meas", s["y"]), "--")
        dh, dm = err("psi_hat", s["psi"]), err("psi_meas", s["psi"])
        add(head, vid, "ψ", None if dh is None else _wrap(dh), None if dm is None else _wrap(dm), "-")
        u_r = _true_relative_surge(run, vid)
        add(surge, vid, "u_r", err("u_hat", u_r), err("u_meas", u_r) if run.col(vid, "u_hat") is not None else None,
            "-")
        add(yaw, vid, "r", err("r_hat", s["r"]), err("r_meas", s["r"]) if run.col(vid, "r_hat") is not None else None,
            "-")
        if _observer_on(run, vid):
            add(current, vid, "c_x", err("cx_hat", np.full(s["t"].shape, cur[0])), None, "-")
            add(current, vid, "c_y", err("cy_hat", np.full(s["t"].shape, cur[1])), None, "--")
    used = {k: v for k, v in panels.items() if v}
    if not used:
        return None
    n = len(used)
    fig = _figure(Figure, size=(SIZE_IN[0], max(SIZE_IN[1], 1.0 + 1.7 * n)))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    any_meas = False
    for ax, (ylabel, lines) in zip(axes, used.items(), strict=True):
        for vid, lab, e, meas_err, ls in lines:
            t = run.series[vid]["t"]
            if meas_err is not None:
                any_meas = True
                ax.plot(t, meas_err, ls="none", marker=".", ms=2, color=colours[vid], alpha=0.3, zorder=1)
            ax.plot(t, e, ls=ls, color=colours[vid], lw=1.2, label=f"{vid} {lab}", zorder=2)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel(ylabel)
        _legend(ax, loc="upper right", ncol=min(3, len(lines)))
    note = "; dots: measurement − truth" if any_meas else ""
    axes[0].set_title(_title(run, f"estimation errors, estimate − truth{note}"))
    axes[-1].set_xlabel("t [s]")
    return fig


# -- fleet compare -------------------------------------------------------------------------------
def compare_runs(compare_dir: Path) -> list[tuple[str, Path]]:
    """(controller, run folder) of a ``fleet compare`` folder, in compare.csv's order."""
    names: list[str] = []
    with open(compare_dir / "compare.csv", newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            c = r.get("controller") or ""
            if c and c not in names:
                names.append(c)
    runs = [(c, compare_dir / c) for c in names if (compare_dir / c / "trace.csv").is_file()]
    if not runs:  # a compare.csv without controller names: every subfolder that is a run folder
        runs = [(p.name, p) for p in sorted(compare_dir.iterdir()) if (p / "trace.csv").is_file()]
    return runs


def fig_compare(runs: list[tuple[str, RunData]], Figure: Any, Circle: Any) -> Any | None:
    if not runs:
        return None
    fig = _figure(Figure, size=(11.0, 5.0))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.25])
    axp = fig.add_subplot(gs[:, 0])
    axe = fig.add_subplot(gs[0, 1])
    axx = fig.add_subplot(gs[1, 1], sharex=axe)
    first = runs[0][1]
    styles = ["-", "--", ":", "-."]
    for i, vid in enumerate(first.ids):
        ref = _ref_polyline(first, vid)
        if ref is not None:
            axp.plot(ref[:, 0], ref[:, 1], color="k", ls="--", lw=0.9, alpha=0.6,
                     label="reference path" if i == 0 else None)
        _draw_start(axp, _start_pose(first, vid), "0.8", "start pose" if i == 0 else None)
    _draw_obstacles(axp, first, Circle)
    multi = len(first.ids) > 1
    for j, (name, run) in enumerate(runs):
        c = CONTROLLER_COLOURS[j % len(CONTROLLER_COLOURS)]
        for i, vid in enumerate(run.ids):
            s, ls = run.series[vid], styles[i % len(styles)]
            lab = f"{name} {vid}" if multi else name
            axp.plot(s["x"], s["y"], color=c, ls=ls, lw=1.4, label=lab)
            axe.plot(s["t"], s["e_pos"], color=c, ls=ls, label=lab)
            axx.plot(s["t"], s["cross_track"], color=c, ls=ls, label=lab)
    axp.set_aspect("equal", adjustable="datalim")
    axp.set_xlabel("x [m]")
    axp.set_ylabel("y [m]")
    axp.set_title("paths")
    axp.legend(loc="best")
    for ax in (axe, axx):
        ax.set_yscale("log")
    axe.set_ylabel("|p − p_ref(γ)| [m]")
    axe.set_title("position error norm (log)")
    axx.set_ylabel("cross-track [m]")
    axx.set_title("cross-track distance (log)")
    axx.set_xlabel("t [s]")
    axe.tick_params(labelbottom=False)
    _legend(axe, loc="upper right")
    fig.suptitle(f"{first.name}: controllers compared ({', '.join(n for n, _ in runs)})")
    return fig


# -- sweep -----------------------------------------------------------------------------------------
def _is_number(text: str) -> bool:
    return text == "" or math.isfinite(_float(text)) or text.lower() in ("nan", "inf", "-inf")


# the metrics a sweep figure shows first, where present (formation quality against the channel)
SWEEP_METRICS = ("gamma_error_final", "formation_error_rms", "messages_sent", "messages_delivered",
                 "message_rate_last_20pct_hz", "min_separation_m")


def sweep_figure(summary_csv: Path, out: Path, *, params: Sequence[str] | None = None) -> Path | None:
    """Every numeric metric column of a sweep's ``summary.csv`` against its first parameter column.

    ``params`` names the parameter columns; by default the columns with a dot in their name (the
    scenario keys as given to ``--set``, e.g. ``channel.loss_probability``), or else the first
    column. Rows are grouped by the other parameter columns (and ``vehicle``/``controller`` where
    present): one line per group through the mean at each x, the single rows as dots. Returns the
    PNG written, or None when there is nothing numeric to plot.
    """
    _require_matplotlib()
    from matplotlib.figure import Figure

    with open(summary_csv, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        rows = list(reader)
    if not rows or not header:
        return None
    params = list(params) if params is not None else [h for h in header if "." in h] or header[:1]
    xname = params[0]
    groups_by = [p for p in params[1:] if p in header] + [h for h in ("vehicle", "controller") if h in header]
    groups_by = [g for g in groups_by if len({r.get(g, "") for r in rows}) > 1]  # a constant says nothing
    numeric = [h for h in header if all(_is_number(r.get(h) or "") for r in rows)
               and any((r.get(h) or "") != "" for r in rows)]
    skip = {"seed", "k", "run", "index", "exit_code", "ticks", "sim_time_s"}
    metrics = [h for h in numeric if h not in params and h not in groups_by and h not in skip
               and len({r.get(h) for r in rows}) > 1]  # bookkeeping and constants say nothing
    preferred = [m for m in SWEEP_METRICS if m in metrics]
    metrics = preferred or metrics[:12]
    if xname not in numeric or not metrics:
        return None
    keys = sorted({tuple(r.get(g, "") for g in groups_by) for r in rows})
    pal = _palette()
    ncols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / ncols)
    with _style():
        fig = Figure(figsize=(max(3.6 * ncols + 0.8, 6.0), 2.8 * nrows + 0.6), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
        for ax, m in zip(axes, metrics, strict=False):
            for gi, key in enumerate(keys):
                sel = [r for r in rows if tuple(r.get(g, "") for g in groups_by) == key]
                x = np.array([_float(r[xname]) for r in sel])
                y = np.array([_float(r[m]) for r in sel])
                ok = np.isfinite(x) & np.isfinite(y)
                if not ok.any():
                    continue
                c = pal[gi % len(pal)]
                lab = ", ".join(f"{g}={v}" for g, v in zip(groups_by, key, strict=True)) or None
                ax.plot(x[ok], y[ok], ls="none", marker=".", color=c, alpha=0.5)
                xs = np.unique(x[ok])
                ax.plot(xs, [float(np.mean(y[ok][x[ok] == xv])) for xv in xs], color=c, marker="o", ms=3, label=lab)
            ax.set_title(m, fontsize=9)
            ax.set_xlabel(xname)
        for ax in axes[len(metrics):]:
            ax.set_visible(False)
        if groups_by:
            _legend(axes[0], loc="best")
        fig.suptitle(f"sweep: metrics vs {xname} (lines: mean over repeats; dots: single runs)")
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        _save(fig, out, written)
    return out


# -- entry -----------------------------------------------------------------------------------------
@contextmanager
def _style() -> Iterator[None]:
    import matplotlib

    with matplotlib.rc_context(STYLE):
        yield


def _require_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
        from matplotlib.backends import backend_agg  # noqa: F401
    except ImportError as exc:
        raise ReportError(MATPLOTLIB_MISSING) from exc


def _save(fig: Any, path: Path, written: list[Path]) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # the Agg canvas, whatever backend pyplot may have elsewhere
    fig.savefig(path, dpi=DPI)
    written.append(path)


def report_run(run: RunData, out_dir: Path) -> list[Path]:
    """Every figure of one run folder that has data, written to ``out_dir``."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    makers = (
        ("paths.png", lambda: fig_paths(run, Figure, Circle)),
        ("error.png", lambda: fig_error(run, Figure)),
        ("controls.png", lambda: fig_controls(run, Figure)),
        ("vdot.png", lambda: fig_vdot(run, Figure)),
        ("gamma.png", lambda: fig_gamma(run, Figure)),
        ("u_c.png", lambda: fig_u_c(run, Figure)),
        ("comms.png", lambda: fig_comms(run, Figure)),
        ("estimates.png", lambda: fig_estimates(run, Figure)),
    )
    with _style():
        for name, make in makers:
            fig = make()
            if fig is None:
                log.info("%s: no data for %s, skipped", run.run_dir, name)
                continue
            _save(fig, out_dir / name, written)
    return written


def make_report(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Draw the figures of a run folder (``fleet run``), a ``fleet compare`` folder or a sweep folder.

    ``out_dir`` defaults to ``run_dir/report``. A compare folder gives ``compare.png`` and, under
    ``out_dir/<controller>/``, each run's own figures; a folder with ``summary.csv`` gives
    ``sweep.png``. Returns the PNG files written. Raises :class:`ReportError` (a RuntimeError) when
    matplotlib is missing or the folder holds nothing to draw.
    """
    _require_matplotlib()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run folder")
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "report"
    written: list[Path] = []
    if (run_dir / "trace.csv").is_file():
        written += report_run(load_run(run_dir), out_dir)
    elif (run_dir / "compare.csv").is_file():
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        runs = [(name, load_run(path)) for name, path in compare_runs(run_dir)]
        if not runs:
            raise ReportError(f"{run_dir}: compare.csv but no run folder with a trace.csv under it")
        out_dir.mkdir(parents=True, exist_ok=True)
        with _style():
            fig = fig_compare(runs, Figure, Circle)
            if fig is not None:
                _save(fig, out_dir / "compare.png", written)
        for name, run in runs:
            written += report_run(run, out_dir / name)
    elif not (run_dir / "summary.csv").is_file():
        raise ReportError(f"{run_dir}: no trace.csv here (a run folder of 'fleet run' or 'fleet compare' is needed)")
    if (run_dir / "summary.csv").is_file():
        out_dir.mkdir(parents=True, exist_ok=True)
        png = sweep_figure(run_dir / "summary.csv", out_dir / "sweep.png")
        if png is not None:
            written.append(png)
    return written
