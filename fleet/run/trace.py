"""Columns of the run's CSV files and their formatting (docs/outputs.md documents each one).

``trace.csv`` holds one row per vehicle per outer-loop step, ordered by (tick, scenario vehicle
order), every value a deterministic function of scenario and seed, so two runs give byte-identical
files. Wall-clock measurements (any telemetry key ending in ``_ms``) and the benchmark's shadow-solver
results (``shadow_*``) go to ``timing.csv`` instead: they differ between runs by nature.
"""

from __future__ import annotations

import math

# (column, unit/meaning) — the order is the file's.
TRACE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t", "s, simulation time k·tick_s"),
    ("k", "tick"),
    ("vehicle", "vehicle id"),
    ("x", "m, true position in {I}"),
    ("y", "m, true position in {I}"),
    ("psi", "rad, true heading (continuous, not wrapped)"),
    ("u", "m/s, true surge speed over ground, {B}"),
    ("v", "m/s, true sway speed over ground, {B}"),
    ("r", "rad/s, true yaw rate"),
    ("gamma", "path parameter of the virtual target"),
    ("x_ref", "m, p_ref(γ) x"),
    ("y_ref", "m, p_ref(γ) y"),
    ("u_d", "m/s, outer-loop surge command"),
    ("r_d", "rad/s, outer-loop yaw-rate command"),
    ("tau_u", "N, inner-loop surge force command at this tick"),
    ("tau_r", "N m, inner-loop yaw moment command at this tick"),
    ("tau_u_applied", "N, actuator surge force at t (after slew limit and saturation)"),
    ("tau_r_applied", "N m, actuator yaw moment at t"),
    ("e_pos", "m, |p − p_ref(γ)| position error norm"),
    ("cross_track", "m, distance from p to the path curve"),
    ("clearance", "m, distance to the nearest obstacle boundary (empty without obstacles)"),
    ("gamma_dot", "γ-units/s, u_ref(γ) + ũ_c"),
    ("u_c", "γ-units/s, cooperative correction ũ_c"),
    ("x_meas", "m, measured x"),
    ("y_meas", "m, measured y"),
    ("psi_meas", "rad, measured heading (wrapped)"),
    ("u_meas", "m/s, measured surge speed relative to water"),
    ("r_meas", "rad/s, measured yaw rate"),
    ("x_hat", "m, estimate used by the outer loop"),
    ("y_hat", "m, estimate used by the outer loop"),
    ("psi_hat", "rad, estimate used by the outer loop"),
    ("u_hat", "m/s, estimated surge speed (MHE)"),
    ("r_hat", "rad/s, estimated yaw rate (MHE)"),
    ("v_hat", "m/s, estimated relative sway v̂_r used by the outer loop (empty where none exists)"),
    ("cx_hat", "m/s, estimated current x (observer)"),
    ("cy_hat", "m/s, estimated current y (observer)"),
    ("lyapunov", "m², V = ½|e − δ_vec|²"),
    ("vdot", "m²/s, V̇ of the applied control"),
    ("vdot_bound", "m²/s, the bound the outer loop enforced (SPEC §2.2 decision (1))"),
    ("vdot_ref", "m²/s, the FLC bound −εᵀK_k tanh ε (4.21)"),
    ("saturated", "1 if the unsaturated reference law ū_d lies outside U"),
    ("u_bar", "m/s, unsaturated reference law surge"),
    ("r_bar", "rad/s, unsaturated reference law yaw rate"),
    ("slack", "contractive-constraint slack s (0 unless the hard constraint was infeasible)"),
    ("solver_status", "0 success; see docs/outputs.md"),
    ("iterations", "solver iterations"),
    ("fallback", "1 if the saturated FLC law was applied instead of the OCP solution"),
    ("v_gamma", "γ-units/s, virtual-target speed correction (lmpc-vt)"),
    ("gamma_offset", "formation offset s_i(γ)"),
    ("lost", "1 if the vehicle is lost: no command from it, the world holds its plant at zero thrust; else 0"),
)
TRACE_NAMES = tuple(name for name, _ in TRACE_COLUMNS)

# cooperative runs add, per neighbour j, the vehicle's estimate γ̂_j (5.8) and the age of the
# information behind it, plus ξ̂_i and a broadcast flag
COOP_COLUMNS: tuple[tuple[str, str], ...] = (
    ("xi", "γ-units, ξ̂_i = (γ_i − s_i) − mean_j (γ̂_j − s_j)"),
    ("broadcast", "1 if the vehicle broadcast its information pack at this step"),
)


def trace_names(vehicle_ids: tuple[str, ...], cooperative: bool) -> tuple[str, ...]:
    """The trace.csv header of a run (fixed by the scenario, so every row has the same columns)."""
    if not cooperative:
        return TRACE_NAMES
    per = tuple(f"{stem}_{j}" for j in vehicle_ids for stem in ("gamma_hat", "info_age"))
    return TRACE_NAMES + tuple(n for n, _ in COOP_COLUMNS) + per

TIMING_COLUMNS: tuple[str, ...] = ("t", "k", "vehicle", "key", "value")  # long format, one row per timer

EVENT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_sent", "s, time the packet entered the sender's modem"),
    ("t_delivered", "s, arrival time at the receiver (empty unless delivered)"),
    ("src", "sender id"),
    ("dst", "receiver id"),
    ("seq", "sender's sequence number"),
    ("fate", "delivered | lost | collision | half_duplex | out_of_range | outage | too_large | in_flight"),
    ("delay_s", "s, t_delivered − t_sent (empty unless delivered)"),
    ("detail", "free text (e.g. the SNR of a link-budget loss)"),
)
EVENT_NAMES = tuple(name for name, _ in EVENT_COLUMNS)


def fmt(value: object) -> str:
    """Deterministic CSV text: shortest round-trip repr for floats, empty for None."""
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(value)
