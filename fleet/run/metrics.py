"""Run metrics from the recorded rows (``metrics.json``; docs/outputs.md documents every key).

Pure functions of the trace rows, so ``fleet report`` and tests can recompute them from
``trace.csv`` alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

CONVERGE_THRESHOLD_M = 0.5  # cross-track distance below which a vehicle counts as on the path
VDOT_TOL = 1e-4  # relative tolerance on V̇ ≤ bound (the NLP solves to 1e-6)


def tail_mean(values: Sequence[float], fraction: float = 0.1) -> float:
    """Mean over the last ``fraction`` of the samples (at least one)."""
    if not values:
        return math.nan
    n = max(1, math.ceil(len(values) * fraction))
    return float(np.mean(values[-n:]))


def reach_time(t: Sequence[float], err: Sequence[float], threshold: float = CONVERGE_THRESHOLD_M) -> float:
    """First time ``err`` is below ``threshold`` (NaN if never)."""
    return next((float(ti) for ti, e in zip(t, err, strict=True) if e < threshold), math.nan)


def converge_time(t: Sequence[float], err: Sequence[float], threshold: float = CONVERGE_THRESHOLD_M) -> float:
    """First time after which ``err`` stays below ``threshold`` to the end (NaN if never)."""
    if not t:
        return math.nan
    above = [i for i, e in enumerate(err) if not e < threshold]
    if not above:
        return float(t[0])
    last = above[-1]
    return float(t[last + 1]) if last + 1 < len(t) else math.nan


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def vehicle_metrics(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """Per-vehicle metrics from its trace rows (dicts with at least t, e_pos, cross_track)."""
    t = [r["t"] for r in rows]
    e_pos = [r["e_pos"] for r in rows]
    xt = [r["cross_track"] for r in rows]
    out = {
        "position_error_final_m": tail_mean(e_pos),
        "position_error_last_m": e_pos[-1] if e_pos else math.nan,
        "cross_track_error_final_m": tail_mean(xt),
        "cross_track_error_rms_m": float(np.sqrt(np.mean(np.square(xt)))) if xt else math.nan,
        "converge_time_s": converge_time(t, xt),
        "reach_time_s": reach_time(t, xt),
        "samples": float(len(rows)),
    }
    sat = [r.get("saturated") for r in rows if r.get("saturated") is not None]
    if sat:
        out["saturated_steps"] = float(sum(1 for s in sat if s > 0.5))
    # along the contractive constraint: steps where V̇ exceeded the enforced bound with no slack used
    def exceeds(r: dict[str, float], bound: str) -> bool:
        return "vdot" in r and bound in r and r["vdot"] > r[bound] + VDOT_TOL * max(1.0, abs(r[bound]))

    if any("vdot_bound" in r for r in rows):
        no_slack = [r for r in rows if not r.get("slack", 0.0) > 0.0]
        out["vdot_above_bound_steps"] = float(sum(1 for r in no_slack if exceeds(r, "vdot_bound")))
        out["vdot_above_ref_steps"] = float(sum(1 for r in rows if exceeds(r, "vdot_ref")))
    u_d = [r.get("u_d") for r in rows if r.get("u_d") is not None]
    r_d = [r.get("r_d") for r in rows if r.get("r_d") is not None]
    if len(r_d) > 2 and len(t) == len(r_d):
        dt = float(t[1] - t[0])
        # smoothness of the outer loop's commands: RMS of their step-to-step rate of change
        out["u_d_roughness_mps2"] = float(np.sqrt(np.mean(np.square(np.diff(u_d) / dt))))
        out["r_d_roughness_radps2"] = float(np.sqrt(np.mean(np.square(np.diff(r_d) / dt))))
    if u_d:
        out["u_d_max_mps"] = float(max(u_d))
        out["u_d_final_mps"] = tail_mean(u_d)
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def estimation_metrics(rows: Sequence[dict[str, float]], current_mps: Sequence[float]) -> dict[str, float]:
    """Estimator quality against the truth: position and heading RMSE of the estimate the outer loop
    used and of the raw measurement, and the current observer's error (SPEC §2.4–2.5)."""
    out: dict[str, float] = {}
    for suffix, name in (("hat", "estimate"), ("meas", "measurement")):
        sel = [r for r in rows if f"x_{suffix}" in r and "x" in r]
        if sel:
            dx = np.array([r[f"x_{suffix}"] - r["x"] for r in sel])
            dy = np.array([r[f"y_{suffix}"] - r["y"] for r in sel])
            dpsi = _wrap(np.array([r[f"psi_{suffix}"] - r["psi"] for r in sel]))
            out[f"{name}_rmse_xy_m"] = float(np.sqrt(np.mean(dx**2 + dy**2)))
            out[f"{name}_rmse_psi_rad"] = float(np.sqrt(np.mean(dpsi**2)))
    cur = [r for r in rows if "cx_hat" in r]
    if cur:
        err = [math.hypot(r["cx_hat"] - current_mps[0], r["cy_hat"] - current_mps[1]) for r in cur]
        out["current_error_final_mps"] = tail_mean(err)
        out["current_error_rms_mps"] = float(np.sqrt(np.mean(np.square(err))))
        speed = math.hypot(*current_mps)
        if speed > 0:
            out["current_converge_time_s"] = converge_time([r["t"] for r in cur], err, 0.1 * speed)
    return out


def formation_metrics(ticks: Sequence[tuple[float, float, float, float]], sim_time_s: float) -> dict[str, float]:
    """Cooperation (SPEC §3) from per-tick (t, max pairwise γ error, min separation, broadcasts)."""
    if not ticks:
        return {}
    t = np.array([x[0] for x in ticks])
    err = np.array([x[1] for x in ticks])
    sep = np.array([x[2] for x in ticks])
    sent = np.array([x[3] for x in ticks])
    span = max(sim_time_s, float(t[-1]))
    first, last = t < 0.2 * span, t >= 0.8 * span
    return {
        "gamma_error_final": tail_mean(list(err)),
        "formation_error_rms": float(np.sqrt(np.nanmean(err**2))),
        "gamma_error_max_last_20pct": float(np.nanmax(err[last])) if last.any() else math.nan,
        "min_separation_m": float(np.nanmin(sep)),
        "message_rate_first_20pct_hz": float(sent[first].sum() / (0.2 * span)),
        "message_rate_last_20pct_hz": float(sent[last].sum() / (0.2 * span)),
    }


def json_safe(obj: object) -> object:
    """NaN/inf become null so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj
