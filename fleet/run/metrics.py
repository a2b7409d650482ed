"""Run metrics and the mission verdict from the recorded rows (``metrics.json``; docs/outputs.md
documents every key).

Where it sits: the recorder (``fleet/run/recorder.py``) calls these at the end of a run with the
rows it wrote to ``trace.csv``; ``fleet run`` prints the verdict. Pure functions of the trace rows
(and of the scenario's speed assignments), so ``fleet report`` and tests can recompute them from
``trace.csv`` alone. They read whole columns (:func:`column`) as numpy arrays, never a Python
object per row: the recorder's memory at the end of a run does not grow with its duration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from fleet.model.angles import wrap_to_pi
from fleet.model.paths import NominalFlow, Path, SpeedProfile
from fleet.scenario.coop import connected_components

CONVERGE_THRESHOLD_M = 0.5  # cross-track distance below which a vehicle counts as on the path
VDOT_TOL = 1e-4  # relative tolerance on V̇ ≤ bound (the NLP solves to 1e-6)
# the mission verdict (docs/decisions.md, "A mission verdict")
VERDICT_TAIL_FRACTION = 0.1  # "reached its path": cross-track < CONVERGE_THRESHOLD_M over the last 10 % of its rows
VERDICT_PROGRESS_RATIO = 0.8  # every target advances ≥ 80 % of its assigned progress
VERDICT_AGREEMENT_EPSILONS = 2.0  # cooperative runs: final γ disagreement ≤ 2 ε


def tail_mean(values: Sequence[float], fraction: float = 0.1) -> float:
    """Mean over the last ``fraction`` of the samples (at least one)."""
    if len(values) == 0:
        return math.nan
    n = max(1, math.ceil(len(values) * fraction))
    return float(np.mean(values[-n:]))


def tail_max(values: Sequence[float], fraction: float = 0.1) -> float:
    """Largest value over the last ``fraction`` of the samples (at least one; NaN if none)."""
    if len(values) == 0:
        return math.nan
    n = max(1, math.ceil(len(values) * fraction))
    return float(np.max(values[-n:]))


def reach_time(t: Sequence[float], err: Sequence[float], threshold: float = CONVERGE_THRESHOLD_M) -> float:
    """First time ``err`` is below ``threshold`` (NaN if never)."""
    below = np.flatnonzero(np.asarray(err, dtype=np.float64) < threshold)
    return float(t[below[0]]) if below.size else math.nan


def converge_time(t: Sequence[float], err: Sequence[float], threshold: float = CONVERGE_THRESHOLD_M) -> float:
    """First time after which ``err`` stays below ``threshold`` to the end (NaN if never)."""
    if len(t) == 0:
        return math.nan
    with np.errstate(invalid="ignore"):
        above = np.flatnonzero(~(np.asarray(err, dtype=np.float64) < threshold))
    if not above.size:
        return float(t[0])
    last = int(above[-1])
    return float(t[last + 1]) if last + 1 < len(t) else math.nan


def excursions(t: Sequence[float], err: Sequence[float], threshold: float = CONVERGE_THRESHOLD_M) -> dict[str, float]:
    """The times ``err`` rose back above ``threshold`` after first being below it: how many, when
    the last one began and the largest ``err`` among them (explains a converge_time_s much later
    than reach_time_s: it is the end of the last excursion, e.g. an obstacle detour or noise)."""
    err = np.asarray(err, dtype=np.float64)
    below = err < threshold
    count, last_start, worst = 0, math.nan, 0.0
    if below.any():
        first = int(np.argmax(below))
        above = ~below[first:]  # above[0] is False: the first row below
        starts = np.flatnonzero(above[1:] & ~above[:-1]) + 1  # rising edges
        count = int(starts.size)
        if count:
            last_start = float(t[first + int(starts[-1])])
            vals = err[first:][above]
            vals = vals[~np.isnan(vals)]  # as max() over floats: a NaN never wins
            worst = max(0.0, float(vals.max())) if vals.size else 0.0
    return {"path_excursions": float(count), "last_excursion_start_s": last_start,
            "path_excursion_max_m": worst if count else math.nan}


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def column(rows: Sequence[Mapping[str, float]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """One column of the rows: its values, NaN where a row lacks the key, and where it has it. A
    recorder's spilled rows (fleet.run.trace.SpilledRows) give it without a Python object per row."""
    if hasattr(rows, "column"):
        return rows.column(key)  # type: ignore[attr-defined]
    vals = [r.get(key) for r in rows]
    has = np.array([v is not None for v in vals], dtype=bool)
    return np.array([math.nan if v is None else v for v in vals], dtype=np.float64), has


def last_value(rows: Sequence[Mapping[str, float]], key: str) -> float:
    """The value of ``key`` in the last row that has it (NaN if none does)."""
    vals, has = column(rows, key)
    return float(vals[has][-1]) if has.any() else math.nan


def vehicle_metrics(rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Per-vehicle metrics from its trace rows (dicts with at least t, e_pos, cross_track)."""
    cols = {k: column(rows, k) for k in ("t", "e_pos", "cross_track", "saturated", "vdot", "vdot_bound",
                                          "vdot_ref", "slack", "u_d", "r_d")}
    for k in ("t", "e_pos", "cross_track"):
        if not cols[k][1].all():
            raise KeyError(k)
    t, e_pos, xt = (cols[k][0] for k in ("t", "e_pos", "cross_track"))
    out = {
        "position_error_final_m": tail_mean(e_pos),
        "position_error_last_m": float(e_pos[-1]) if len(e_pos) else math.nan,
        "cross_track_error_final_m": tail_mean(xt),
        "cross_track_error_rms_m": float(np.sqrt(np.mean(np.square(xt)))) if len(xt) else math.nan,
        "converge_time_s": converge_time(t, xt),
        "reach_time_s": reach_time(t, xt),
        "samples": float(len(rows)),
        "cross_track_max_last_10pct_m": tail_max(xt, VERDICT_TAIL_FRACTION),
    }
    out.update(excursions(t, xt))
    sat, has_sat = cols["saturated"]
    if has_sat.any():
        out["saturated_steps"] = float(np.count_nonzero(sat[has_sat] > 0.5))
    # along the contractive constraint: steps where V̇ exceeded the enforced bound with no slack used
    vdot, has_vdot = cols["vdot"]

    def exceeds(bound: str) -> np.ndarray:
        b, has_b = cols[bound]
        with np.errstate(invalid="ignore"):
            return has_vdot & has_b & (vdot > b + VDOT_TOL * np.maximum(1.0, np.abs(b)))

    if cols["vdot_bound"][1].any():
        with np.errstate(invalid="ignore"):
            no_slack = ~(cols["slack"][0] > 0.0)  # a row without a slack counts as none used
        out["vdot_above_bound_steps"] = float(np.count_nonzero(no_slack & exceeds("vdot_bound")))
        out["vdot_above_ref_steps"] = float(np.count_nonzero(exceeds("vdot_ref")))
    u_d = cols["u_d"][0][cols["u_d"][1]]
    r_d = cols["r_d"][0][cols["r_d"][1]]
    if len(r_d) > 2 and len(t) == len(r_d):
        dt = float(t[1] - t[0])
        # smoothness of the outer loop's commands: RMS of their step-to-step rate of change
        out["u_d_roughness_mps2"] = float(np.sqrt(np.mean(np.square(np.diff(u_d) / dt))))
        out["r_d_roughness_radps2"] = float(np.sqrt(np.mean(np.square(np.diff(r_d) / dt))))
    if len(u_d):
        out["u_d_max_mps"] = float(np.max(u_d))
        out["u_d_final_mps"] = tail_mean(u_d)
    return out


def estimation_metrics(rows: Sequence[dict[str, float]], current_mps: Sequence[float]) -> dict[str, float]:
    """Estimator quality against the truth: position and heading RMSE of the estimate the outer loop
    used and of the raw measurement, and the current observer's error (docs/model.md,
    #moving-horizon-estimator and #current-observer)."""
    out: dict[str, float] = {}
    truth = {k: column(rows, k)[0] for k in ("x", "y", "psi")}
    has_x = column(rows, "x")[1]
    for suffix, name in (("hat", "estimate"), ("meas", "measurement")):
        x_s, has_s = column(rows, f"x_{suffix}")
        sel = has_s & has_x
        if sel.any():
            dx = x_s[sel] - truth["x"][sel]
            dy = column(rows, f"y_{suffix}")[0][sel] - truth["y"][sel]
            dpsi = wrap_to_pi(column(rows, f"psi_{suffix}")[0][sel] - truth["psi"][sel])
            out[f"{name}_rmse_xy_m"] = float(np.sqrt(np.mean(dx**2 + dy**2)))
            out[f"{name}_rmse_psi_rad"] = float(np.sqrt(np.mean(dpsi**2)))
    cx, has_c = column(rows, "cx_hat")
    if has_c.any():
        cy = column(rows, "cy_hat")[0][has_c]
        err = np.hypot(cx[has_c] - current_mps[0], cy - current_mps[1])
        out["current_error_final_mps"] = tail_mean(err)
        out["current_error_rms_mps"] = float(np.sqrt(np.mean(np.square(err))))
        speed = math.hypot(*current_mps)
        if speed > 0:
            out["current_converge_time_s"] = converge_time(column(rows, "t")[0][has_c], err, 0.1 * speed)
    return out


def formation_metrics(ticks: Sequence[tuple[float, float, float, float]] | np.ndarray,
                      sim_time_s: float) -> dict[str, float]:
    """Cooperation (docs/model.md#cooperation) from per-tick (t, max pairwise γ error, min separation, broadcasts):
    a sequence of 4-tuples or an (n, 4) array."""
    if len(ticks) == 0:
        return {}
    a = np.asarray(ticks, dtype=np.float64).reshape(-1, 4)
    t, err, sep, sent = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    span = max(sim_time_s, float(t[-1]))
    first, last = t < 0.2 * span, t >= 0.8 * span
    return {
        "gamma_error_final": tail_mean(err),
        "formation_error_rms": float(np.sqrt(np.nanmean(err**2))),
        "gamma_error_max_last_20pct": float(np.nanmax(err[last])) if last.any() else math.nan,
        "min_separation_m": float(np.nanmin(sep)),
        "message_rate_first_20pct_hz": float(sent[first].sum() / (0.2 * span)),
        "message_rate_last_20pct_hz": float(sent[last].sum() / (0.2 * span)),
    }


def separation_metrics(closest: tuple[float, float, str, str] | None, traj_fates: Mapping[str, int],
                       vehicles: Mapping[str, Mapping[str, float]]) -> dict[str, object]:
    """The closest approach of two vehicles over the run (at the control ticks) with its pair and time,
    and the trajectory packets of collision avoidance (sent, bytes, fates at the receivers)."""
    out: dict[str, object] = {}
    if closest is not None:
        d, t, a, b = closest
        out.update(min_separation_m=float(d), min_separation_pair=[a, b], min_separation_t_s=float(t))
    sent = [vm["trajectory_packets_sent"] for vm in vehicles.values() if "trajectory_packets_sent" in vm]
    if sent:
        out["trajectory_packets_sent"] = float(sum(sent))
        out["trajectory_bytes_sent"] = float(sum(vm.get("trajectory_bytes_sent", 0.0) for vm in vehicles.values()))
        out["trajectory_fates"] = dict(sorted(traj_fates.items()))
    return out


def disagreement(rows: Mapping[str, Sequence[Mapping[str, float]]]) -> list[tuple[float, float]]:
    """(t, max_ij |(γ_i − s_i) − (γ_j − s_j)|) at every control tick where every vehicle has a row
    with γ (s_i = ``gamma_offset``, 0 when absent): the recorder's per-tick γ error, from rows.

    In ascending tick order; a tick counts when the rows with γ at it number the vehicles (a vehicle
    with two rows at one tick counts twice, as a dict of lists per tick would), and its t is that
    of the last such row, in vehicle then row order."""
    t, err = disagreement_arrays(rows)
    return list(zip(t.tolist(), err.tolist(), strict=True))


def _gamma_rows(vrows: Sequence[Mapping[str, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, γ − s, t) of a vehicle's rows that have γ."""
    g, has = column(vrows, "gamma")
    off, has_off = column(vrows, "gamma_offset")
    return (column(vrows, "k")[0][has].astype(np.int64), (g - np.where(has_off, off, 0.0))[has],
            column(vrows, "t")[0][has])


def disagreement_arrays(rows: Mapping[str, Sequence[Mapping[str, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`disagreement` as two arrays (t, error), without a Python object per tick. When every
    vehicle has at most one row per tick (a recorder's rows), vehicle by vehicle: the ticks common
    to the vehicles so far and their running max and min, so that one vehicle's columns at a time
    are in memory; otherwise every row sorted by tick."""
    k = hi = lo = t = None
    for vrows in rows.values():
        kv, thv, tv = _gamma_rows(vrows)
        if kv.size > 1 and not bool(np.all(kv[1:] > kv[:-1])):
            break  # two rows at a tick, or out of order: the general path below
        if k is None:
            k, hi, lo, t = kv, thv, thv, tv
        else:
            _, i, j = np.intersect1d(k, kv, assume_unique=True, return_indices=True)
            k, hi, lo, t = k[i], np.maximum(hi[i], thv[j]), np.minimum(lo[i], thv[j]), tv[j]
    else:
        return (np.empty(0), np.empty(0)) if k is None else (t, hi - lo)
    del k, hi, lo, t
    ks, ths, ts = [], [], []
    for vrows in rows.values():
        kv, thv, tv = _gamma_rows(vrows)
        ks.append(kv)
        ths.append(thv)
        ts.append(tv)
    if not rows or not sum(k.size for k in ks):
        return np.empty(0), np.empty(0)
    k_all = np.concatenate(ks)
    del ks
    order = np.argsort(k_all, kind="stable")  # equal ticks keep vehicle, then row, order
    k_all = k_all[order]
    th, t = np.concatenate(ths)[order], np.concatenate(ts)[order]
    del ths, ts, order
    start = np.flatnonzero(np.r_[True, k_all[1:] != k_all[:-1]])  # first row of each tick
    count = np.diff(np.r_[start, k_all.size])
    full = count == len(rows)
    err = np.maximum.reduceat(th, start) - np.minimum.reduceat(th, start)
    return t[start + count - 1][full], err[full]


def mission_verdict(
    rows: Mapping[str, Sequence[Mapping[str, float]]],
    *,
    gamma0: Mapping[str, float],
    assigned: Mapping[str, float],
    epsilon: float | None = None,
    status: str = "completed",
    reason: str = "",
    penetration_ticks: Mapping[str, float] | None = None,
    duration_s: float | None = None,
    control_step_s: float = 0.0,
    lost: Mapping[str, float] | None = None,
    lost_at_end: Sequence[str] = (),
    groups: Sequence[Sequence[str]] | None = None,
    mission_s: float | None = None,
) -> dict[str, object]:
    """Did the mission succeed? ``{"ok": bool, "failures": [one line per reason]}`` from the trace rows.

    ``rows`` per vehicle (t, k, gamma, cross_track and, where known, clearance, gamma_offset);
    ``gamma0`` the start γ and ``assigned`` the assigned progress Δγ_i of every vehicle — the
    integral of the nominal speed assignment from γ_i(0) over the time its trace covers, t_end its
    last row, Δγ_i = ∫_0^t_end ū_r(γ_nom(t)) dt with γ̇_nom = ū_r(γ_nom), γ_nom(0) = γ_i(0)
    (:func:`assigned_progress`); ``epsilon`` the ETC threshold ε of a cooperative run (None: not
    cooperative); ``duration_s`` the run's duration T (the trace must cover it to one control step
    ``control_step_s``). ok when

    1. the run completed (``status``) and every vehicle's trace reaches T − t_s;
    2. every vehicle reached its path: cross-track < 0.5 m on every row of its last 10 %;
    3. every virtual target advanced ≥ 80 % of its assigned progress, in its direction:
       sign(Δγ_i)·(γ_i(end) − γ_i(0)) ≥ 0.8·|Δγ_i| (a frozen or reversed target fails);
    4. no obstacle was entered: no row with clearance < 0 and no world tick inside one
       (``penetration_ticks``, counted by the world at every tick);
    5. in a cooperative run the final γ disagreement (mean over the last 10 % of the ticks of
       max_ij |(γ_i − s_i) − (γ_j − s_j)|, the metric gamma_error_final) is ≤ 2ε — within each of
       ``groups`` (the connected components of the graph left after the losses) when given.

    A run shorter than its mission (``mission_s`` T_m, the scenario's own duration; ``duration_s``
    T < T_m, e.g. ``fleet run --duration``) is judged on what it can show: 1 and 4 as above; 2 and
    5 over the part of the mission's last 10 % (t ≥ 0.9·T_m, :func:`mission_window_s`) that the
    run reached, not at all when it stopped before it; 3 against the assigned progress over T —
    ≥ 80 % once T ≥ 0.9·T_m, else only in its direction (a frozen or reversed target fails, a
    target held back while the fleet agrees on γ does not). The verdict says so (``short_run``,
    :func:`short_run_note`).

    Lost vehicles (``lost``: vehicle → the time it was lost, docs/decisions.md "Losing a vehicle"):
    one still lost at the end (``lost_at_end``) is judged on nothing; one that rejoined is judged
    on 2 only (it was away: its coverage and its target's progress say nothing) and on 5. The verdict
    names them (``lost``, and a line each in ``notes``).
    """
    lost = dict(lost or {})
    rows = {vid: vrows for vid, vrows in rows.items() if vid not in lost_at_end}
    failures = run_verdict(status, reason)
    for vid, vrows in rows.items():
        failures += vehicle_verdict(
            vid, vrows, gamma0=gamma0.get(vid, math.nan), assigned=assigned.get(vid, math.nan),
            penetration_ticks=(penetration_ticks or {}).get(vid, 0.0), duration_s=duration_s,
            control_step_s=control_step_s, rejoined=vid in lost, mission_s=mission_s)
    failures += agreement_verdict(rows, epsilon=epsilon, groups=groups, named=groups is not None or bool(lost),
                                  duration_s=duration_s, mission_s=mission_s)
    return verdict_result(failures, lost=lost, lost_at_end=lost_at_end, groups=groups,
                          short_run=short_run_note(duration_s, mission_s, cooperative=epsilon is not None,
                                                   completed=status == "completed"))


def mission_window_s(duration_s: float | None, mission_s: float | None) -> float | None:
    """Where a run shorter than its mission is judged on its path and agreement: from the start of
    the mission's last 10 %, (1 − 0.1)·T_m; None for a run as long as its mission or longer (or
    either unknown), which is judged over its own last 10 %."""
    if duration_s is None or mission_s is None or not duration_s < mission_s - 1e-9:
        return None
    return (1.0 - VERDICT_TAIL_FRACTION) * mission_s


def short_run_note(duration_s: float | None, mission_s: float | None, *, cooperative: bool = False,
                   completed: bool = True) -> str | None:
    """What the verdict of a run shorter than its mission judged (None for a run as long as it):
    ``stopped at 20 s of a 270 s mission: progress judged against 20 s …`` (a run that did not
    complete: ``set to stop at``)."""
    window = mission_window_s(duration_s, mission_s)
    if window is None or duration_s is None or mission_s is None:
        return None
    end = "the paths and the γ agreement" if cooperative else "the paths"
    stop = "stopped" if completed else "set to stop"
    head = f"{stop} at {duration_s:g} s of a {mission_s:g} s mission: progress judged against {duration_s:g} s"
    if duration_s < window:
        return (f"{head}, every target advancing (80 % from {window:g} s on); {end} not judged: the mission "
                f"expects them over its last 10 %, from {window:g} s")
    return f"{head}; {end} over {window:g}–{duration_s:g} s, the mission's last 10 % as far as the run went"


def run_verdict(status: str, reason: str = "") -> list[str]:
    """:func:`mission_verdict`'s check 1 of the run itself: its failure line unless it completed."""
    return [] if status == "completed" else [f"run {status}" + (f": {reason}" if reason else "")]


def vehicle_verdict(
    vid: str,
    vrows: Sequence[Mapping[str, float]],
    *,
    gamma0: float,
    assigned: float,
    penetration_ticks: float = 0.0,
    duration_s: float | None = None,
    control_step_s: float = 0.0,
    rejoined: bool = False,
    mission_s: float | None = None,
) -> list[str]:
    """:func:`mission_verdict`'s checks 1–4 of one vehicle (a vehicle that was lost and ``rejoined``:
    2 only), one line per failure; it reads t, cross_track, gamma and clearance of its rows
    alone, so the recorder judges each vehicle while its columns are in memory. ``mission_s``:
    the mission's duration, when the run (``duration_s``) may be shorter (see mission_verdict)."""
    failures: list[str] = []
    xt_all, has_xt = column(vrows, "cross_track")
    xt_all = xt_all[has_xt]
    window = mission_window_s(duration_s, mission_s)
    xt_window = xt_all[column(vrows, "t")[0][has_xt] >= window - 1e-9] if window is not None else xt_all

    def span(t_end: float) -> str:  # the rows a short run's path check read
        return f"over {window:g}–{t_end:.4g} s, the mission's last 10 % as far as the run went"

    if rejoined and (window is None or xt_window.size):  # on its path again and clear of obstacles, nothing else
        if window is None:
            xt = tail_max(xt_all, VERDICT_TAIL_FRACTION)
            where = "over the last 10 % of its rows"
        else:
            xt, where = float(np.max(xt_window)), span(last_value(vrows, "t"))
        if not xt < CONVERGE_THRESHOLD_M:
            failures.append(f"{vid}: not on its path after rejoining (cross-track up to {xt:.3g} m {where}, "
                            f"limit {CONVERGE_THRESHOLD_M:g} m)")
    if not vrows:
        failures.append(f"{vid}: no trace rows")
    if not vrows or rejoined:
        return failures
    t_end = last_value(vrows, "t")
    if duration_s is not None and t_end < duration_s - control_step_s - 1e-9:
        failures.append(f"{vid}: trace ends at {t_end:.4g} s of a {duration_s:g} s run")
    if window is None:
        xt = tail_max(xt_all, VERDICT_TAIL_FRACTION)
        if not xt < CONVERGE_THRESHOLD_M:
            failures.append(f"{vid}: not on its path (cross-track up to {xt:.3g} m over the last 10 % of the run, "
                            f"limit {CONVERGE_THRESHOLD_M:g} m)")
    elif xt_window.size:  # a short run that reached the mission's last 10 %
        xt = float(np.max(xt_window))
        if not xt < CONVERGE_THRESHOLD_M:
            failures.append(f"{vid}: not on its path (cross-track up to {xt:.3g} m {span(t_end)}, "
                            f"limit {CONVERGE_THRESHOLD_M:g} m)")
    done = last_value(vrows, "gamma") - gamma0
    if math.isfinite(assigned) and abs(assigned) > 1e-12:
        ratio = math.copysign(1.0, assigned) * done / abs(assigned)
        if window is not None and duration_s is not None and duration_s < window:  # too short for 80 %
            if not ratio > 0.0:
                failures.append(f"{vid}: virtual target did not advance in its direction ({100 * ratio:.0f} % of "
                                f"its assigned progress over {t_end:.4g} s: Δγ {done:.4g} of {assigned:.4g})")
        elif not ratio >= VERDICT_PROGRESS_RATIO:
            failures.append(f"{vid}: virtual target advanced {100 * ratio:.0f} % of its assigned progress "
                            f"(Δγ {done:.4g} of {assigned:.4g}, at least {100 * VERDICT_PROGRESS_RATIO:.0f} %)")
    clear, has_clear = column(vrows, "clearance")
    clear = clear[has_clear]
    deepest = -float(np.min(clear)) if clear.size else 0.0
    if deepest > 0.0 or penetration_ticks > 0:
        what = [f"{deepest:.3g} m deep"] if deepest > 0.0 else []
        what += [f"{penetration_ticks:.0f} world ticks inside"] if penetration_ticks > 0 else []
        failures.append(f"{vid}: entered an obstacle ({', '.join(what)})")
    return failures


def agreement_verdict(
    rows: Mapping[str, Sequence[Mapping[str, float]]],
    *,
    epsilon: float | None,
    groups: Sequence[Sequence[str]] | None = None,
    named: bool = False,
    duration_s: float | None = None,
    mission_s: float | None = None,
) -> list[str]:
    """:func:`mission_verdict`'s check 5 (``epsilon`` None: not cooperative, nothing to check) over
    every vehicle of ``rows`` (it reads t, k, gamma and gamma_offset), or within each of ``groups``;
    ``named``: the failure line names the group's vehicles. A run (``duration_s``) shorter than its
    mission (``mission_s``) is judged over the ticks of the mission's last 10 % it reached."""
    failures: list[str] = []
    window = mission_window_s(duration_s, mission_s)
    for group in [list(rows)] if groups is None else [[v for v in g if v in rows] for g in groups]:
        if epsilon is None or len(group) < 2:
            continue
        t, err = disagreement_arrays({v: rows[v] for v in group})
        what = "final γ disagreement"
        if window is None:
            final = tail_mean(err, VERDICT_TAIL_FRACTION) if err.size else math.nan
        else:
            sel = t >= window - 1e-9
            if not sel.any():
                continue  # stopped before the mission's last 10 %: nothing to judge
            final = float(np.mean(err[sel]))
            what = f"γ disagreement over {window:g}–{float(t[-1]):.4g} s"
        if not final <= VERDICT_AGREEMENT_EPSILONS * epsilon:
            among = f" among {', '.join(group)}" if named else ""
            failures.append(f"no agreement{among}: {what} {final:.3g} > 2ε = "
                            f"{VERDICT_AGREEMENT_EPSILONS * epsilon:.3g}")
    return failures


def verdict_result(
    failures: list[str],
    *,
    lost: Mapping[str, float] | None = None,
    lost_at_end: Sequence[str] = (),
    groups: Sequence[Sequence[str]] | None = None,
    short_run: str | None = None,
) -> dict[str, object]:
    """The verdict of :func:`mission_verdict` from its failure lines, naming the lost vehicles and,
    for a run shorter than its mission, what it was judged on (``short_run``, :func:`short_run_note`)."""
    out: dict[str, object] = {"ok": not failures, "failures": failures}
    if short_run:
        out["short_run"] = short_run
    if lost:
        notes = []
        for vid in sorted(lost):
            back = "" if vid in lost_at_end else ", then rejoined"
            notes.append(f"{vid} lost at {lost[vid]:g} s (its plant held at zero thrust{back})")
        if groups is not None and len(groups) > 1:
            notes.append("the losses disconnected the graph: components "
                         + " | ".join(", ".join(g) for g in groups) + " (each agrees on its own)")
        out["lost"] = sorted(lost)
        out["notes"] = notes
    return out


def verdict_line(m: Mapping[str, object]) -> str:
    """The verdict of a run's metrics.json as one line — the last line of ``fleet run``, printed by
    ``fleet.api.run`` too: ``verdict: ok`` or ``verdict: FAIL — reason; reason``, then for a run
    shorter than its mission what it was judged on, for a degraded fleet its losses."""
    v = m.get("verdict")
    failures = list(v.get("failures", [])) if isinstance(v, dict) else ["no verdict: the recorder wrote none"]
    status = m.get("status")
    if status != "completed" and not any(f.startswith("run ") for f in failures):
        failures.insert(0, f"run {status}" + (f": {m.get('reason')}" if m.get("reason") else ""))
    lost = "; ".join(v.get("notes", [])) if isinstance(v, dict) and v.get("lost") else ""
    short = v.get("short_run") if isinstance(v, dict) else None
    line = "verdict: ok" if not failures else "verdict: FAIL — " + "; ".join(failures)
    return line + (f" ({short})" if short else "") + (f" (degraded: {lost})" if lost else "")


def verdict_passed(m: Mapping[str, object]) -> bool:
    """Whether a run's metrics.json says it completed and passed its mission verdict."""
    v = m.get("verdict")
    return isinstance(v, dict) and v.get("ok") is True and m.get("status") == "completed"


def surviving_components(ids: Sequence[str], edges: Sequence[tuple[str, str]], lost: Sequence[str]) -> list[list[str]]:
    """The connected components of the communication graph without the ``lost`` vertices (and their
    edges): each sorted, in the order of their first vehicle. ``edges`` empty is the complete graph
    (``cooperation.edges``). No edge is added: the graph is the scenario's (docs/decisions.md)."""
    alive = [v for v in ids if v not in lost]
    if not edges:
        return [sorted(alive)] if alive else []
    kept = [(a, b) for a, b in edges if a in alive and b in alive]
    if not kept:  # (connected_components reads no edges as the complete graph)
        return [[v] for v in sorted(alive)]
    return connected_components(alive, kept)


def assigned_progress(path: Path, speed: SpeedProfile, gamma0: float, duration_s: float) -> float:
    """Δγ = γ_nom(T) − γ(0) under the nominal speed assignment γ̇ = ū_r(γ) alone (no ũ_c) over
    ``duration_s`` T: exact for a γ-rate profile, RK4 for a path speed (:class:`NominalFlow`)."""
    return NominalFlow(path, speed).advance(gamma0, 0.0, duration_s) - gamma0


def json_safe(obj: object) -> object:
    """NaN/inf become null so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj
