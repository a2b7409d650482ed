"""``fleet report DIR``: the thesis's figures (§6.2) drawn from a run folder's files, as PNG.

Reads what the recorder wrote (``trace.csv``, ``events.csv``, ``metrics.json``) and the resolved
``scenario.toml`` (paths, obstacles, input bounds, vehicle order), through the run-folder reader
(fleet/run/folder.py), and draws, one PNG each:

=============== =====================================================================================
paths.png       reference paths, trajectories, obstacles, start poses; formation snapshots (n > 1)
error.png       position error norm |p − p_ref(γ)| and cross-track distance vs t
controls.png    outer-loop commands u_d, r_d and the actual u, r vs t, with the input set U
vdot.png        V̇ of the applied control vs the enforced bound and the FLC bound (4.21)
gamma.png       γ_i − s_i vs t (and, for n > 1, its disagreement with the fleet mean)
u_c.png         cooperative correction speed ũ_c (only when some ũ_c ≠ 0)
comms.png       packet events per directed link, coloured by fate (only with events.csv rows)
separation.png  distance of every pair of vehicles vs t, with collision.min_separation_m (n > 1)
estimates.png   estimation errors x̂ − x, … (only where an estimate differs from the truth)
compare.png     a ``fleet compare`` folder: the controllers' paths and error norms overlaid
sweep.png       a ``fleet sweep`` folder: its metrics against the first ``--grid`` key, with units
sensitivity.png a ``fleet sensitivity`` folder: each plant's cross-track distance, the verdict's threshold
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
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from fleet.model.angles import wrap_to_pi
from fleet.run.folder import SCENARIO, TRACE, RunFileError, RunFolder
from fleet.run.hints import install_hint

log = logging.getLogger("report")

DPI = 120
SIZE_IN = (8.0, 5.0)
MATPLOTLIB_MISSING = "fleet report needs matplotlib: {install}"  # the extra report (fleet.run.hints)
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
LINE_STYLES = ("-", "--", "-.", ":")
CONTROLLER_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
# compare.png: the k-th controller's line style and width. Each is drawn narrower than the one before
# it and on top of it, so controllers whose paths coincide (the MPC and the L-MPC on 1b) both show:
# a wide solid line with a dashed, then a dotted one inside it.
CONTROLLER_LINES = (("-", 3.0), ((0, (5.0, 2.5)), 2.0), ((0, (1.2, 1.6)), 1.5), ((0, (6.0, 2.0, 1.2, 2.0)), 1.1),
                    ((0, (3.0, 1.5)), 0.9), ("-", 0.7))
VEHICLE_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")  # compare.png with several vehicles: one each
# paths.png: the trajectory wide in the vehicle's colour, its reference path thin, dark and dashed on
# top of it (underneath, a vehicle on its path hides it)
TRAJECTORY_LW = 2.2
REFERENCE_STYLE = {"ls": (0, (4.0, 3.0)), "lw": 1.0, "color": "0.1", "alpha": 0.8, "zorder": 4}
# vdot.png: the two bounds apart in colour and style, the FLC's (4.21) dotted on top of the enforced
# (4.31) dashed, so that where they coincide both show
VDOT_BOUND_STYLE = {"color": "k", "ls": "--", "lw": 1.1, "zorder": 3}
VDOT_FLC_STYLE = {"color": "#9467bd", "ls": (0, (1.0, 2.0)), "lw": 2.0, "zorder": 4, "dash_capstyle": "round"}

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


def load_run(run_dir: Path) -> RunData:
    """A run folder (fleet.run.folder.RunFolder) as the figures read it; the vehicles in
    scenario order (stable colours), then any other vehicle of the trace."""
    folder = RunFolder(run_dir)
    run_dir = folder.path
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run folder")
    if not folder.has_trace:
        raise ReportError(f"{run_dir}: no trace.csv here (a run folder of 'fleet run' or 'fleet compare' is needed)")
    try:
        trace = folder.trace()
    except RunFileError as exc:
        raise ReportError(str(exc)) from None
    if not trace.ids:
        raise ReportError(f"{folder.file(TRACE)}: no rows (the run recorded no outer-loop step)")
    ids, series = list(trace.ids), trace.series
    scenario = None
    try:
        scenario = folder.scenario()
    except Exception as exc:  # an old folder whose scenario the schema no longer reads: draw without it
        log.warning("%s: %s; drawing without the scenario (no paths from p_ref, no obstacles)",
                    folder.file(SCENARIO), exc)
    metrics: dict[str, Any] = {}
    try:
        metrics = folder.metrics()
    except RunFileError as exc:
        log.warning("%s", exc)
    if scenario is not None:  # scenario order first (stable colours), then anything else in the trace
        order = [vid for vid in scenario.vehicle_ids if vid in series]
        ids = order + [vid for vid in ids if vid not in order]
    return RunData(run_dir=run_dir, ids=ids, series=series, events=folder.events(), scenario=scenario,
                   metrics=metrics)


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
        ax.plot(s["x"], s["y"], color=colours[vid], lw=TRAJECTORY_LW, label=f"{vid} ({ctrl})" if ctrl else vid,
                zorder=3)
    multi = len(run.ids) > 1
    for vid in run.ids:
        s, c = run.series[vid], colours[vid]
        ref = _ref_polyline(run, vid)
        if ref is not None:  # on top of the trajectory, thin and dark: visible where the vehicle follows it
            ax.plot(ref[:, 0], ref[:, 1], **REFERENCE_STYLE)
        _draw_start(ax, _start_pose(run, vid), c, None)
        ax.plot([s["x"][-1]], [s["y"][-1]], marker="o", ms=5, color=c, mec="k", mew=0.6, ls="none", zorder=5)
    # legend entries of the symbols, in a neutral colour when they stand for every vehicle
    neutral = "0.55" if multi else colours[run.ids[0]]
    ax.plot([], [], **{**REFERENCE_STYLE, "label": "reference path p_ref(γ)"})
    ax.plot([], [], marker=(3, 0, 0), ms=9, color=neutral, mec="k", mew=0.8, ls="none", label="start pose")
    ax.plot([], [], marker="o", ms=5, color=neutral, mec="k", mew=0.6, ls="none", label="end")
    _draw_obstacles(ax, run, Circle)
    if multi:
        ks = _common_ticks(run)
        if ks.size >= 2:
            # the start poses are drawn already: the snapshots begin a fifth of the way in, so no
            # "0 s" label sits on the start markers
            picks = ks[np.unique(np.linspace(0, ks.size - 1, FORMATION_SNAPSHOTS + 1).round().astype(int))[1:]]
            ts = _at_ticks(run, run.ids[0], "t", picks)
            xs = np.vstack([_at_ticks(run, vid, "x", picks) for vid in run.ids])  # (vehicle, snapshot)
            ys = np.vstack([_at_ticks(run, vid, "y", picks) for vid in run.ids])
            for j, t in enumerate(ts):
                ax.plot(xs[:, j], ys[:, j], color="k", lw=0.9, alpha=0.7, marker="o", ms=3.5, zorder=4,
                        label="formation (positions joined)" if j == 0 else None)
                # the time beside the last vehicle, on the side away from the rest of the formation
                dx, dy = xs[-1, j] - xs[:, j].mean(), ys[-1, j] - ys[:, j].mean()
                norm = math.hypot(dx, dy)
                dx, dy = (dx / norm, dy / norm) if norm > 1e-9 else (1.0, 0.0)
                ax.annotate(f"{t:.3g} s", (xs[-1, j], ys[-1, j]), textcoords="offset points",
                            xytext=(7 * dx, 7 * dy), ha="left" if dx >= 0 else "right",
                            va="center" if abs(dx) >= abs(dy) else ("bottom" if dy > 0 else "top"),
                            fontsize=7, color="0.15", zorder=6,
                            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(run, "paths and trajectories"))
    fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper")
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
    from fleet.run.metrics import CONVERGE_THRESHOLD_M

    ax2.axhline(CONVERGE_THRESHOLD_M, color="0.3", ls="--", lw=0.9,
                label=f"{CONVERGE_THRESHOLD_M:g} m (converged: stays below)")
    ax1.set_ylabel("‖p − p_ref(γ)‖ [m]")
    ax1.set_title(_title(run, "position error norm and cross-track distance"))
    ax2.set_ylabel("cross-track distance [m]")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.set_ylim(bottom=0.0)
    handles, labels = ax1.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(handles + h2[-1:], labels + l2[-1:], loc="outside right upper")
    return fig


def _bounds(run: RunData, vid: str) -> tuple[float, float, float]:
    v = run.vehicle_cfg(vid)
    if v is None:
        return 0.0, DEFAULT_U_MAX_MPS, DEFAULT_R_MAX_RADPS
    return v.inputs.u_min_mps, v.inputs.u_max_mps, v.inputs.r_max_radps


def fig_controls(run: RunData, Figure: Any) -> Any | None:
    """One row per vehicle: surge (left) and yaw rate (right), command and actual in one panel, the
    input set U dashed (so command and actual of one vehicle are never confused with another's)."""
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "u_d") is not None or run.col(vid, "r_d") is not None]
    if not have:
        return None
    n = len(have)
    fig = _figure(Figure, size=(SIZE_IN[0] + 1.6, max(SIZE_IN[1], 0.9 + 2.0 * n)))
    axes = fig.subplots(n, 2, sharex=True, squeeze=False)
    for (axu, axr), vid in zip(axes, have, strict=True):
        s, c = run.series[vid], colours[vid]
        u_min, u_max, r_max = _bounds(run, vid)
        axu.plot(s["t"], s["u_d"], color=c, lw=1.6, label="command (u_d, r_d)")
        axu.plot(s["t"], s["u"], color="k", lw=0.9, ls="--", label="actual (u over ground, r)")
        axr.plot(s["t"], s["r_d"], color=c, lw=1.6)
        axr.plot(s["t"], s["r"], color="k", lw=0.9, ls="--")
        axu.axhline(u_max, color="0.4", ls=":", lw=1.1, label="input set U (Table 6-2)")
        if u_min != 0.0:
            axu.axhline(u_min, color="0.4", ls=":", lw=1.1)
        for b in (r_max, -r_max):
            axr.axhline(b, color="0.4", ls=":", lw=1.1)
        ctrl = run.controller(vid)
        axu.set_title(f"{vid} ({ctrl})" if ctrl else vid, fontsize=9, loc="left")
        axu.set_ylabel("u [m/s]")
        axr.set_ylabel("r [rad/s]")
        axu.set_ylim(min(u_min, float(np.nanmin(s["u"]))) - 0.1, u_max * 1.12)
        r_lim = max(1.15 * r_max, 1.05 * float(np.nanmax(np.abs(np.concatenate([s["r"], s["r_d"]])))))
        axr.set_ylim(-r_lim, r_lim)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(_title(run, "outer-loop commands and actual speeds"))
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside lower center", ncol=3)
    return fig


def _vdot_exceeds(vdot: np.ndarray, bound: np.ndarray) -> np.ndarray:
    from fleet.run.metrics import VDOT_TOL

    with np.errstate(invalid="ignore"):
        return vdot > bound + VDOT_TOL * np.maximum(1.0, np.abs(bound))


def _symlog_axis(ax: Any, values: np.ndarray) -> None:
    """A symmetric-log y axis where the decades matter (V̇ and its bounds shrink to 0 with the
    error): linear within ±linthresh (about the 5th percentile of |V̇|), at most four labelled
    decades a side, 0 labelled."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    a = np.abs(values)
    a = a[np.isfinite(a) & (a > 0)]
    if not a.size or a.max() / max(float(np.percentile(a, 50)), 1e-12) <= 100:
        return
    k_lo = math.floor(math.log10(max(float(np.percentile(a, 5)), 1e-9)))
    k_hi = math.ceil(math.log10(float(a.max())))
    ax.set_yscale("symlog", linthresh=10.0**k_lo, linscale=0.5)
    step = max(1, math.ceil((k_hi - k_lo - 1) / 4))
    ks = list(range(k_hi, k_lo, -step))  # not ±linthresh itself: its label would sit on the 0
    signs = [sg for sg in (1, -1) if (np.sign(values[np.isfinite(values)]) == sg).any()]
    ticks = sorted({0.0, *(sg * 10.0**k for sg in signs for k in ks)})
    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_minor_locator(NullLocator())

    def label(v: float, _pos: int) -> str:
        if v == 0:
            return "0"
        k = round(math.log10(abs(v)))
        return f"$-10^{{{k}}}$" if v < 0 else f"$10^{{{k}}}$"

    ax.yaxis.set_major_formatter(FuncFormatter(label))


def fig_vdot(run: RunData, Figure: Any) -> Any | None:
    """V̇ of the applied control against the contractive bound the OCP enforced (4.31) (at the
    saturated reference control, docs/model.md#contractive-constraint) and the FLC's own bound (4.21); one panel
    per vehicle, the legend below the panels (it is the same for each)."""
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "vdot") is not None]
    if not have:
        return None
    n = len(have)
    fig = _figure(Figure, size=(SIZE_IN[0], max(SIZE_IN[1], 1.3 + 2.0 * n)))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    entries: dict[str, Any] = {}
    for ax, vid in zip(axes, have, strict=True):
        s = run.series[vid]
        t, vdot = s["t"], s["vdot"]
        bound, ref = run.col(vid, "vdot_bound"), run.col(vid, "vdot_ref")
        # V̇ wide underneath, the bounds thin on top: where they coincide both stay visible
        ax.plot(t, vdot, color=colours[vid], lw=2.2, alpha=0.85, label=f"V̇ of the applied control ({vid})", zorder=2)
        vals = [vdot]
        if ref is not None:
            ax.plot(t, ref, label="FLC bound −(e − δ)ᵀK_k tanh(e − δ) (4.21)", **VDOT_FLC_STYLE)
            vals.append(ref)
        notes = []
        if bound is not None and _differs(bound, vdot, tol=1e-12):  # the FLC records its own V̇ as the bound
            ax.plot(t, bound, label="contractive bound enforced (4.31)", **VDOT_BOUND_STYLE)
            vals.append(bound)
            slack = s.get("slack")
            free = ~(slack > 0.0) if slack is not None else np.ones(vdot.shape, dtype=bool)
            over = _vdot_exceeds(vdot, bound) & free
            if over.any():
                ax.plot(t[over], vdot[over], ls="none", marker="x", ms=3.5, mew=0.9, color="#d62728", zorder=5,
                        label="V̇ above the enforced bound (no slack)")
            notes.append(f"above the enforced bound at {int(over.sum())} steps")
        if ref is not None:
            notes.append(f"above (4.21) at {int(_vdot_exceeds(vdot, ref).sum())} steps")
        ctrl = run.controller(vid)
        ax.set_title(f"{vid} ({ctrl})" + (": V̇ " + ", ".join(notes) if notes else ""), fontsize=9, loc="left")
        _symlog_axis(ax, np.concatenate(vals))
        ax.set_ylabel("V̇ [m²/s]")
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(lab if not lab.startswith("V̇ of the applied") else "V̇", (h, lab))
    fig.suptitle(_title(run, "Lyapunov derivative V̇ against its bounds"), fontsize=11)
    axes[-1].set_xlabel("t [s]")
    handles = [h for h, _ in entries.values()]
    labels = ["V̇ of the applied control (colour: vehicle)" if k == "V̇" and n > 1 else lab
              for k, (_, lab) in entries.items()]
    fig.legend(handles, labels, loc="outside lower center", ncol=2)
    return fig


def _gamma_minus_s(run: RunData, vid: str) -> np.ndarray | None:
    g = run.col(vid, "gamma")
    if g is None:
        return None
    off = run.col(vid, "gamma_offset")
    return g - (np.nan_to_num(off, nan=0.0) if off is not None else 0.0)


def fig_gamma(run: RunData, Figure: Any) -> Any | None:
    """One vehicle: γ against t. A fleet: the common progress (the mean of γ_i − s_i), the
    formation offsets s_i commanded (the pattern), and each vehicle's coordination error
    (γ_i − s_i) − mean, which is what consensus drives to zero (5.7)–(5.10). The γ_i − s_i
    themselves are not drawn: at the scale of a lap they lie on top of each other."""
    colours = _colours(run)
    have = [vid for vid in run.ids if run.col(vid, "gamma") is not None]
    if not have:
        return None
    unit = _gamma_unit(run)
    if len(have) == 1:
        fig = _figure(Figure)
        ax = fig.add_subplot()
        vid = have[0]
        ax.plot(run.series[vid]["t"], _gamma_minus_s(run, vid), color=colours[vid], label=vid)
        ax.set_ylabel(f"γ [{unit}]")
        ax.set_xlabel("t [s]")
        ax.set_title(_title(run, "path parameter γ of the virtual target"))
        _legend(ax, loc="upper left")
        return fig
    fig = _figure(Figure, size=(SIZE_IN[0], 6.4))
    axm, axs, axe = fig.subplots(3, 1, sharex=True, height_ratios=[1.0, 1.0, 1.6])
    ks = _common_ticks(run)
    t = _at_ticks(run, have[0], "t", ks) if ks.size else np.zeros(0)
    vals, offs = {}, {}
    for vid in have:
        g = _at_ticks(run, vid, "gamma", ks)
        off = np.zeros(g.shape)
        if run.col(vid, "gamma_offset") is not None:
            off = np.nan_to_num(_at_ticks(run, vid, "gamma_offset", ks), nan=0.0)
        vals[vid], offs[vid] = g - off, off
    if ks.size:
        mean = np.mean(np.vstack(list(vals.values())), axis=0)
        axm.plot(t, mean, color="k", lw=1.4, label="mean of γ_i − s_i")
        for i, vid in enumerate(have):  # a line style per vehicle too: equal offsets or errors stay apart
            ls = LINE_STYLES[i % len(LINE_STYLES)]
            axs.step(t, offs[vid], where="post", color=colours[vid], ls=ls, lw=1.5, label=vid)
            d = vals[vid] - mean
            d[np.abs(d) < 1e-12] = 0.0  # round-off of the mean, not disagreement
            axe.plot(t, d, color=colours[vid], ls=ls, lw=1.5, label=vid)
        # the pattern switches (any offset changes): dotted lines through every panel
        change = np.zeros(t.shape, dtype=bool)
        for o in offs.values():
            change[1:] |= np.abs(np.diff(o)) > 1e-12
        for tc in t[change]:
            for ax in (axm, axs, axe):
                ax.axvline(tc, color="0.5", ls=":", lw=0.9)
    axe.axhline(0.0, color="k", lw=0.8)
    axm.set_ylabel(f"γ̄ [{unit}]")
    axm.set_title("common progress: mean of γ_i − s_i", fontsize=9, loc="left")
    axs.set_ylabel(f"s_i [{unit}]")
    axs.set_title("formation offsets s_i (the pattern commanded; dotted: a switch)", fontsize=9, loc="left")
    axe.set_ylabel(f"(γ_i − s_i) − mean [{unit}]")
    axe.set_title("coordination error: distance to the fleet mean", fontsize=9, loc="left")
    axe.set_xlabel("t [s]")
    fig.suptitle(_title(run, "path parameters γ_i, formation offsets s_i"))
    fig.legend(*axe.get_legend_handles_labels(), loc="outside right upper")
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
    _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def fig_separation(run: RunData, Figure: Any) -> Any | None:
    """|p_i − p_j| of every pair at the common outer-loop ticks, the closest approach marked, and the
    separation ``[collision]`` keeps (min_separation_m, when the scenario has it on)."""
    if len(run.ids) < 2:
        return None
    ks = _common_ticks(run)
    if not ks.size:
        return None
    colours = _colours(run)
    first = run.ids[0]
    t = _at_ticks(run, first, "t", ks)
    fig = _figure(Figure)
    ax = fig.add_subplot()
    best = (math.inf, 0.0, "")
    for i, a in enumerate(run.ids):
        for b in run.ids[i + 1:]:
            d = np.hypot(_at_ticks(run, a, "x", ks) - _at_ticks(run, b, "x", ks),
                         _at_ticks(run, a, "y", ks) - _at_ticks(run, b, "y", ks))
            ax.plot(t, d, color=colours[a], ls="-" if i % 2 == 0 else "--", label=f"{a}–{b}")
            j = int(np.nanargmin(d))
            if d[j] < best[0]:
                best = (float(d[j]), float(t[j]), f"{a}–{b}")
    col = getattr(run.scenario, "collision", None) if run.scenario is not None else None
    if col is not None and col.enabled:
        ax.axhline(col.min_separation_m, color="r", lw=1.0, ls=":", label="min_separation_m")
    if math.isfinite(best[0]):
        ax.plot([best[1]], [best[0]], "kv", label=f"closest {best[0]:.2f} m ({best[2]}, t = {best[1]:g} s)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("separation [m]")
    ax.set_ylim(bottom=0.0)
    ax.set_title(_title(run, "distance between vehicles"))
    _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))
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
    # the run summary counts messages (each broadcast once, as messages_sent); a row here is one
    # message at one receiver, with its fate there
    sent = _packets_sent(ev)
    total = len(ev)
    ok = sum(1 for e in ev if e["fate"] == "delivered")
    ax.set_title(_title(run, f"{sent} sent; of their {total} (message, receiver) pairs {ok} delivered"), fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), title="fate at the receiver")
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


def _packets_sent(ev: list[dict[str, str]]) -> str:
    """The packets of events.csv as the run summary counts them: γ messages (``messages_sent``),
    then trajectory packets (``trajectory_packets_sent``), each broadcast once."""
    kinds: dict[str, set[tuple[str, str, str]]] = {}
    for e in ev:
        kinds.setdefault(e.get("kind") or "gamma", set()).add((e["src"], e.get("seq", ""), e["t_sent"]))
    names = {"gamma": "γ messages", "trajectory": "trajectory packets"}
    order = sorted(kinds, key=lambda k: (k not in names, k != "gamma", k))
    return " and ".join(f"{len(kinds[k])} {names.get(k, k + ' packets')}" for k in order)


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
        add(head, vid, "ψ", None if dh is None else wrap_to_pi(dh), None if dm is None else wrap_to_pi(dm), "-")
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
        _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the panel, never on the data
    note = "; dots: measurement − truth" if any_meas else ""
    title = _title(run, f"estimation errors, estimate − truth{note}")
    absent = _not_estimated(run, {vid for k, lines in used.items() if k != current for vid, *_ in lines},
                            {vid for vid, *_ in used.get(current, [])})
    if absent:  # say why a vehicle is missing (scenario 5: only AUV2 has noisy sensors and an MHE)
        fig.suptitle(title, fontsize=11)
        axes[0].set_title(absent, fontsize=8, loc="left", color="0.2")
    else:
        axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return fig


def _not_estimated(run: RunData, drawn: set[str], current: set[str]) -> str:
    """Which vehicles the pose and speed panels of estimates.png (``drawn``: those they show) leave
    out, and why: their estimate is the truth (exact sensors and no MHE, when the scenario says so);
    ``current``: the vehicles of the current panel."""
    absent = [vid for vid in run.ids if vid not in drawn]
    if not absent or not drawn:
        return ""

    def exact(vid: str) -> bool:
        v = run.vehicle_cfg(vid)
        if v is None:
            return False
        sigmas = [getattr(v.sensors, f.name) for f in fields(v.sensors) if f.name.startswith("sigma")]
        return not v.mhe.enabled and not any(sigmas)

    why = ("exact sensors and no MHE: their pose and speed estimates are the truth" if all(map(exact, absent))
           else "their pose and speed estimates equal the truth")
    where = "only in the current panel" if set(absent) <= current else "not drawn"
    return f"{', '.join(absent)} {where}: {why}"


# -- fleet compare -------------------------------------------------------------------------------
def compare_runs(compare_dir: Path) -> list[tuple[str, Path]]:
    """(controller, run folder) of a ``fleet compare`` folder, in compare.csv's order."""
    names: list[str] = []
    with open(compare_dir / "compare.csv", newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            c = r.get("controller") or ""
            if c and c not in names:
                names.append(c)
    runs = [(c, compare_dir / c) for c in names if RunFolder(compare_dir / c).has_trace]
    if not runs:  # a compare.csv without controller names: every subfolder that is a run folder
        runs = [(p.name, p) for p in sorted(compare_dir.iterdir()) if RunFolder(p).has_trace]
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
    for i, vid in enumerate(first.ids):
        ref = _ref_polyline(first, vid)
        if ref is not None:
            axp.plot(ref[:, 0], ref[:, 1], **{**REFERENCE_STYLE, "zorder": 3 + len(runs)},  # above every path
                     label="reference path" if i == 0 else None)
        _draw_start(axp, _start_pose(first, vid), "0.8", "start pose" if i == 0 else None)
    _draw_obstacles(axp, first, Circle)
    multi = len(first.ids) > 1
    for j, (name, run) in enumerate(runs):
        c = CONTROLLER_COLOURS[j % len(CONTROLLER_COLOURS)]
        ls, lw = CONTROLLER_LINES[j % len(CONTROLLER_LINES)]
        for i, vid in enumerate(run.ids):
            s = run.series[vid]
            lab = f"{name} {vid}" if multi else name
            # several vehicles: a marker each, every ~tenth of the trace, the controllers' marks staggered
            every = max(1, len(s["t"]) // 10)
            mark = {"marker": VEHICLE_MARKERS[i % len(VEHICLE_MARKERS)], "ms": 3.5,
                    "markevery": (j * every // max(1, len(runs)), every)} if multi else {}
            style = {"color": c, "ls": ls, "lw": lw, "zorder": 3 + j, "solid_capstyle": "butt", **mark}
            axp.plot(s["x"], s["y"], label=lab, **style)
            axe.plot(s["t"], s["e_pos"], label=lab, **style)
            axx.plot(s["t"], s["cross_track"], label=lab, **style)
    axp.set_aspect("equal", adjustable="datalim")
    axp.set_xlabel("x [m]")
    axp.set_ylabel("y [m]")
    axp.set_title("paths")
    for ax in (axe, axx):
        ax.set_yscale("log")
    axe.set_ylabel("‖p − p_ref(γ)‖ [m]")
    axe.set_title("position error norm (log)")
    axx.set_ylabel("cross-track [m]")
    axx.set_title("cross-track distance (log)")
    axx.set_xlabel("t [s]")
    axe.tick_params(labelbottom=False)
    fig.legend(*axp.get_legend_handles_labels(), loc="outside right upper")
    fig.suptitle(f"{first.name}: controllers compared ({', '.join(n for n, _ in runs)})")
    return fig


# -- batches: sweep and sensitivity -------------------------------------------------------------
# metric key → (what it is, unit; "γ" is the paths' γ-unit), for the titles of sweep.png
METRIC_LABELS = {
    "gamma_error_final": ("γ disagreement at the end", "γ"),
    "formation_error_rms": ("formation error, RMS", "γ"),
    "gamma_error_max_last_20pct": ("γ disagreement, max over the last 20 %", "γ"),
    "messages_sent": ("broadcasts", "packets"),
    "messages_sent_to_receivers": ("packets × receivers", "pairs"),
    "messages_delivered": ("packets delivered", "pairs"),
    "message_rate_first_20pct_hz": ("broadcast rate, first 20 %", "1/s"),
    "message_rate_last_20pct_hz": ("broadcast rate, last 20 %", "1/s"),
    "min_separation_m": ("closest approach of two vehicles", "m"),
    "cross_track_error_final_m": ("cross-track error, final", "m"),
    "cross_track_error_rms_m": ("cross-track error, RMS", "m"),
    "position_error_final_m": ("‖p − p_ref‖, final", "m"),
    "converge_time_s": ("time to converge", "s"),
    "reach_time_s": ("time to reach the path", "s"),
    "min_obstacle_clearance_m": ("obstacle clearance, min", "m"),
    "solve_ms_p50": ("solve time, median", "ms"),
    "solve_ms_p95": ("solve time, 95th percentile", "ms"),
    "estimate_rmse_xy_m": ("position estimate error, RMS", "m"),
    "realtime_factor": ("simulated / wall time", "×"),
}
_SUFFIX_UNITS = (("_mps2", "m/s²"), ("_radps2", "rad/s²"), ("_mps", "m/s"), ("_radps", "rad/s"), ("_ms", "ms"),
                 ("_hz", "1/s"), ("_rad", "rad"), ("_steps", "steps"), ("_m", "m"), ("_s", "s"))
# the sweep's panels: run metrics first (formation quality against the channel), then per-vehicle
# metrics as their worst value over the vehicles
SWEEP_METRICS = ("gamma_error_final", "formation_error_rms", "messages_sent", "messages_delivered",
                 "message_rate_last_20pct_hz", "min_separation_m")
SWEEP_VEHICLE_METRICS = ("cross_track_error_final_m", "converge_time_s")


def metric_label(key: str, *, gamma_unit: str = "γ-units") -> str:
    """A metric key of metrics.json or a summary column as a title with its unit:
    ``auv1.cross_track_error_final_m`` → ``auv1: cross-track error, final [m]``."""
    vid, _, base = key.rpartition(".")
    what, unit = METRIC_LABELS.get(base, (None, None))
    if what is None:
        unit = next((u for suf, u in _SUFFIX_UNITS if base.endswith(suf)), "")
        stem = base[: -len(next(suf for suf, u in _SUFFIX_UNITS if u == unit))] if unit else base
        what = stem.replace("_", " ")
    unit = gamma_unit if unit == "γ" else unit
    return (f"{vid}: " if vid else "") + what + (f" [{unit}]" if unit else "")


def _batch_plan(batch_dir: Path, name: str) -> dict[str, Any]:
    try:
        plan = json.loads((batch_dir / name).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return plan if isinstance(plan, dict) else {}


def batch_gamma_unit(batch_dir: Path) -> str:
    """The γ-unit of a batch's paths, from the first run folder's scenario (rad for circles)."""
    for sc_path in sorted(batch_dir.glob(f"runs/*/{SCENARIO}"))[:1]:
        try:
            sc = RunFolder(sc_path.parent).scenario()
        except Exception:  # an old folder: the generic unit
            break
        if sc is not None and all(v.path.type.value == "circle" for v in sc.vehicles):
            return "rad"
    return "γ-units"


def batch_scenario_name(batch_dir: Path, plan: dict[str, Any] | None = None) -> str:
    """The scenario of a batch, as its figures title it: its first run's resolved name, else the
    plan's scenario (a bundled name or a file's stem), else the folder's name."""
    for sc_path in sorted(batch_dir.glob(f"runs/*/{SCENARIO}"))[:1]:
        try:
            sc = RunFolder(sc_path.parent).scenario()
        except Exception:  # an old folder: the plan's name
            break
        if sc is not None:
            return str(sc.scenario.name)
    spec = (plan or {}).get("scenario")
    return Path(str(spec)).stem if spec else batch_dir.name


def _sweep_params(header: Sequence[str]) -> list[str]:
    """The parameter columns of a sweep's summary.csv when sweep.json does not say: those
    between ``run`` and ``seed`` (the order ``fleet sweep`` writes), else the first column."""
    if header and header[0] == "run" and "seed" in header:
        return list(header[1:header.index("seed")]) or ["seed"]
    return list(header[:1])


def sweep_figure(summary_csv: Path, out: Path, *, params: Sequence[str] | None = None,
                 gamma_unit: str = "γ-units", scenario: str | None = None) -> Path | None:
    """The sweep's metrics against its first parameter, one panel each, titled with units.

    ``params`` are the parameter columns (the ``--grid`` keys; by default as
    :func:`_sweep_params` finds them). Panels: the run metrics of :data:`SWEEP_METRICS`, then the
    worst vehicle's :data:`SWEEP_VEHICLE_METRICS` (or, for a summary of another shape, up to nine
    of its numeric columns), each unless all its values are zero or missing. Rows are grouped by
    the other parameters: one line per group through the mean over its repeats (seeds), each
    single run a dot; a parameter of strings is a categorical axis. The title names ``scenario``
    and says which statistics are drawn (a per-vehicle metric is its worst vehicle's, where
    summary.md's table has the vehicles' mean). Returns the PNG written, or None when there is
    nothing to plot.
    """
    _require_matplotlib()
    from matplotlib.figure import Figure

    with open(summary_csv, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        rows = list(reader)
    if not rows or not header:
        return None
    params = [p for p in (list(params) if params else _sweep_params(header)) if p in header] or header[:1]
    xname = params[0]
    groups_by = [p for p in params[1:] if len({r.get(p, "") for r in rows}) > 1]  # a constant says nothing

    def number(r: dict[str, str], k: str) -> float:
        return _float(r.get(k) or "")

    series: dict[str, list[float]] = {}  # panel title → one value per row
    worst = False  # a panel of a per-vehicle metric over several vehicles: their worst (max)
    for m in SWEEP_METRICS:
        if m in header:
            series[metric_label(m, gamma_unit=gamma_unit)] = [number(r, m) for r in rows]
    vehicles = sorted({h.rpartition(".")[0] for h in header if "." in h and h.rpartition(".")[2] in
                       SWEEP_VEHICLE_METRICS} - set(params))
    for m in SWEEP_VEHICLE_METRICS:
        cols = [f"{vid}.{m}" for vid in vehicles if f"{vid}.{m}" in header]
        if cols:
            vals = [max((number(r, c) for c in cols), key=lambda v: -math.inf if math.isnan(v) else v) for r in rows]
            who = "worst vehicle: " if len(cols) > 1 else f"{vehicles[0]}: "
            series[who + metric_label(m, gamma_unit=gamma_unit)] = vals
            worst = worst or len(cols) > 1
    if not series:  # another summary: its numeric columns
        skip = {"seed", "k", "run", "index", "exit_code", "ticks", "sim_time_s", *params}
        for h in header:
            vals = [number(r, h) for r in rows]
            if h not in skip and all(_is_number(r.get(h) or "") for r in rows) and any(np.isfinite(vals)):
                series[metric_label(h, gamma_unit=gamma_unit)] = vals
            if len(series) == 9:
                break
    # a flat line is a result (the parameter changes nothing); all zero or missing is no data
    # (e.g. the message counts of a vehicle alone)
    series = {k: v for k, v in series.items() if any(math.isfinite(x) and x != 0 for x in v)}
    if not series:
        return None
    raw_x = [r.get(xname, "") for r in rows]
    numeric_x = all(_is_number(x) and x != "" for x in raw_x)
    cats = list(dict.fromkeys(raw_x))
    xs_all = np.array([_float(x) for x in raw_x]) if numeric_x else np.array([cats.index(x) for x in raw_x], float)
    keys = sorted({tuple(r.get(g, "") for g in groups_by) for r in rows})
    pal = _palette()
    ncols = min(3, len(series))
    nrows = math.ceil(len(series) / ncols)
    with _style():
        fig = Figure(figsize=(max(6.4, 3.7 * ncols + 0.6), 2.7 * nrows + 1.2), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
        for ax, (title, ys_all) in zip(axes, series.items(), strict=False):
            y_all = np.array(ys_all)
            for gi, key in enumerate(keys):
                sel = np.array([tuple(r.get(g, "") for g in groups_by) == key for r in rows])
                x, y = xs_all[sel], y_all[sel]
                ok = np.isfinite(x) & np.isfinite(y)
                if not ok.any():
                    continue
                c = pal[gi % len(pal)]
                lab = ", ".join(f"{g} = {v}" for g, v in zip(groups_by, key, strict=True)) or "mean over seeds"
                ax.plot(x[ok], y[ok], ls="none", marker=".", color=c, alpha=0.45)
                xu = np.unique(x[ok])
                ax.plot(xu, [float(np.mean(y[ok][x[ok] == xv])) for xv in xu], color=c, marker="o", ms=3.5, label=lab)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel(xname)
            if not numeric_x:
                ax.set_xticks(range(len(cats)), cats)
        for ax in axes[len(series):]:
            ax.set_visible(False)
        handles, labels = axes[0].get_legend_handles_labels()
        handles.append(axes[0].plot([], [], ls="none", marker=".", color="0.4")[0])
        labels.append("single runs")
        fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)))
        what = "lines: mean over seeds, dots: single runs" + (
            "; worst vehicle: the largest over the vehicles (summary.md's table: their mean)" if worst else "")
        fig.suptitle(f"{scenario or 'sweep'}: metrics against {xname}\n{what}", fontsize=10)
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        written: list[Path] = []
        _save(fig, out, written)
    return out


@dataclass(frozen=True)
class SensitivityRun:
    """One run of a sensitivity batch: its sample (``"nominal"`` or 1, 2, …), folder and verdict."""

    sample: str
    run_dir: Path
    converged: bool


def read_cross_track(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """vehicle → (t, |cross-track|) from a run's trace.csv (empty when there is none)."""
    try:
        series = RunFolder(run_dir).trace().series
    except (OSError, RunFileError):
        return {}
    out = {}
    for vid, s in series.items():
        ok = np.isfinite(s["cross_track"])
        if ok.any():
            out[vid] = (s["t"][ok], np.abs(s["cross_track"][ok]))
    return out


def fig_sensitivity(runs: Sequence[SensitivityRun], vehicle_ids: Sequence[str], Figure: Any, *, title: str,
                    threshold_m: float) -> Any | None:
    """The cross-track distance of each Mares vehicle against t (as the thesis's Figure 6-65,
    but in the quantity of the verdict): the nominal plant bold, each sampled plant thin, a sample
    that did not converge in red; the verdict's threshold dashed and its window (the final 10 %
    of the rows, whose mean must stay below it) shaded."""
    traces = [(r, read_cross_track(r.run_dir)) for r in runs]
    if not any(tr for _, tr in traces):
        return None
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    n = len(vehicle_ids)
    fig = _figure(Figure, size=(SIZE_IN[0] + 1.0, 1.6 + 2.4 * n))
    axes = fig.subplots(n, 1, squeeze=False, sharex=True)[:, 0]
    samples = [(r, tr) for r, tr in traces if r.sample != "nominal"]
    nominal = [(r, tr) for r, tr in traces if r.sample == "nominal"]
    t_end = max(float(tr[vid][0][-1]) for _, tr in traces for vid in tr)
    for ax, vid in zip(axes, vehicle_ids, strict=True):
        bad_label = True
        for j, (r, tr) in enumerate(samples):
            if vid not in tr:
                continue
            if r.converged:
                ax.plot(*tr[vid], lw=0.7, alpha=0.7, color=cmap(j / max(1, len(samples) - 1)),
                        label=f"sampled plants, converged ({sum(x.converged for x, _ in samples)})" if j == 0 else None)
            else:
                ax.plot(*tr[vid], lw=1.1, color="#d62728",
                        label="sampled plant, not converged" if bad_label else None)
                bad_label = False
                t, d = tr[vid]
                ax.annotate(f"sample {r.sample}", (t[-1], d[-1]), textcoords="offset points", xytext=(-4, 4),
                            fontsize=7, color="#d62728", ha="right")
        for _r, tr in nominal:
            if vid in tr:
                ax.plot(*tr[vid], lw=2.4, color="black", label="nominal plant")
        ax.axhline(threshold_m, color="0.3", ls="--", lw=1.0, label=f"verdict: final cross-track < {threshold_m:g} m")
        ax.axvspan(0.9 * t_end, t_end, color="0.85", zorder=0, label="final 10 % (the verdict's mean)")
        ax.set_yscale("log")
        ax.set_ylabel(f"{vid}: |cross-track| [m]")
    axes[-1].set_xlabel("t [s]")
    handles, labels = {}, {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
            labels.setdefault(lab, lab)
    fig.legend(list(handles.values()), list(labels.values()), loc="outside lower center", ncol=2)
    fig.suptitle(title, fontsize=10)
    return fig


def sensitivity_figure(runs: Sequence[SensitivityRun], vehicle_ids: Sequence[str], out: Path, *, title: str,
                       threshold_m: float) -> Path | None:
    """``sensitivity.png`` (see :func:`fig_sensitivity`); None without any trace to draw."""
    _require_matplotlib()
    from matplotlib.figure import Figure

    with _style():
        return _write(fig_sensitivity(runs, vehicle_ids, Figure, title=title, threshold_m=threshold_m), Path(out))


def _is_number(text: str) -> bool:
    return text == "" or math.isfinite(_float(text)) or text.lower() in ("nan", "inf", "-inf")


def _is_sensitivity(batch_dir: Path) -> bool:
    if (batch_dir / "sensitivity.json").is_file():
        return True
    with open(batch_dir / "summary.csv", newline="", encoding="utf-8") as f:
        return (next(csv.reader(f), None) or [""])[0] == "sample"


def report_sensitivity(batch_dir: Path, out_dir: Path) -> list[Path]:
    """``sensitivity.png`` of a ``fleet sensitivity`` folder, from its summary.csv and run folders."""
    from fleet.run.metrics import CONVERGE_THRESHOLD_M

    with open(batch_dir / "summary.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    plan = _batch_plan(batch_dir, "sensitivity.json")
    ids = list(plan.get("vehicles") or [])
    if not ids and rows:
        ids = sorted({k.rpartition(".")[0] for k in rows[0] if k.endswith(".cross_track_error_final_m")})
    runs = [SensitivityRun(r["sample"], batch_dir / r["folder"], r.get("converged") == "1") for r in rows
            if r.get("folder")]
    n = sum(1 for r in runs if r.sample != "nominal")
    ok = sum(1 for r in runs if r.sample != "nominal" and r.converged)
    name = plan.get("scenario") or batch_dir.name
    title = (f"{Path(str(name)).stem}: nominal plant and {n} sampled plants, controllers on the nominal model "
             f"({ok}/{n} converged)")
    png = sensitivity_figure(runs, ids, out_dir / "sensitivity.png", title=title, threshold_m=CONVERGE_THRESHOLD_M)
    return [png] if png is not None else []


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
        raise ReportError(MATPLOTLIB_MISSING.format(install=install_hint("report"))) from exc


def _save(fig: Any, path: Path, written: list[Path]) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # the Agg canvas, whatever backend pyplot may have elsewhere
    try:
        fig.savefig(path, dpi=DPI)
    except OSError as exc:  # a full disk: no half-written figure left, the file named
        with suppress(OSError):
            path.unlink()
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    written.append(path)


RUN_FIGURES = ("paths", "error", "controls", "vdot", "gamma", "u_c", "comms", "separation", "estimates")


def _makers(run: RunData, Figure: Any, Circle: Any) -> dict[str, Callable[[], Any]]:
    """The figures of one run by name (:data:`RUN_FIGURES`), each a maker returning None without data."""
    return {
        "paths": lambda: fig_paths(run, Figure, Circle),
        "error": lambda: fig_error(run, Figure),
        "controls": lambda: fig_controls(run, Figure),
        "vdot": lambda: fig_vdot(run, Figure),
        "gamma": lambda: fig_gamma(run, Figure),
        "u_c": lambda: fig_u_c(run, Figure),
        "comms": lambda: fig_comms(run, Figure),
        "separation": lambda: fig_separation(run, Figure),
        "estimates": lambda: fig_estimates(run, Figure),
    }


def _write(fig: Any, path: Path) -> Path | None:
    """One figure (None: no data, nothing written) saved as ``path``, its folder made."""
    if fig is None:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path, [])
    return path


def report_run(run: RunData, out_dir: Path) -> list[Path]:
    """Every figure of one run folder that has data, written to ``out_dir``."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with _style():
        for name, make in _makers(run, Figure, Circle).items():
            fig = make()
            if fig is None:
                log.info("%s: no data for %s.png, skipped", run.run_dir, name)
                continue
            _save(fig, out_dir / f"{name}.png", written)
    return written


def run_figure(run: RunData, kind: str, path: Path) -> Path | None:
    """One figure of a run (``kind``, a name of :data:`RUN_FIGURES`) written to ``path``; None without its data."""
    _require_matplotlib()
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    with _style():
        fig = _makers(run, Figure, Circle)[kind]()
        return _write(fig, path)


def compare_figure(runs: list[tuple[str, RunData]], path: Path, *, title: str | None = None) -> Path | None:
    """The paths, position error norms and cross-track distances of several runs of one case, each
    labelled (``fleet compare``'s compare.png, under ``title`` if given), written to ``path``; None
    without data."""
    _require_matplotlib()
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    with _style():
        fig = fig_compare(runs, Figure, Circle)
        if fig is not None and title:
            fig.suptitle(title)
        return _write(fig, path)


def make_report(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Draw the figures of a run folder (``fleet run``), a ``fleet compare`` folder or a sweep folder
    (a reproduction's folder: fleet/analysis/reproduce.py ``rewrite_report``).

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
    if RunFolder(run_dir).has_trace:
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
        raise ReportError(f"{run_dir}: no trace.csv here (a run folder of 'fleet run', 'fleet compare', "
                          "'fleet sweep' or 'fleet sensitivity' is needed)")
    if (run_dir / "summary.csv").is_file():
        out_dir.mkdir(parents=True, exist_ok=True)
        if _is_sensitivity(run_dir):
            written += report_sensitivity(run_dir, out_dir)
        else:
            plan = _batch_plan(run_dir, "sweep.json")
            grid = plan.get("grid")
            params = list(grid) if isinstance(grid, dict) and grid else None
            png = sweep_figure(run_dir / "summary.csv", out_dir / "sweep.png", params=params,
                               gamma_unit=batch_gamma_unit(run_dir), scenario=batch_scenario_name(run_dir, plan))
            if png is not None:
                written.append(png)
    return written
