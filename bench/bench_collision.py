"""Cost of the separation constraints: the L-MPC of scenario 6b with two neighbours'
constraints against the same OCP without them, solved on identical inputs in the same run.

    python bench/bench_collision.py [--repeats 5] [--scenario 6b] [--duration 30] [--solver fatrop|rti|…]

The run: the scenario's vehicles (their L-MPCs as the fleet builds them, ``vehicle.core.build_outer_loop``)
closed around the prediction model (4.24) as the plant, every vehicle holding the others' newest plans
(ideal sharing, no channel: this measures the solver, not the acoustic link) and γ̇ the nominal one
(no cooperation). At every control step each vehicle's problem is solved by the OCP with the separation
rows (the one applied) and by the OCP of the thesis without them (``collision.enabled = false``), from
their own warm starts; ``solve_ms`` is the thread CPU time per solve (vehicle/control/mpc.py). Reports the
median and p95 per repeat and the median of the repeats' medians, the minimum separation, the fraction of
steps that took more than one iteration (the RTI's extra QPs) and the tracking (|p − p_d(γ)| over the last
10 s, every vehicle); writes bench/results/collision.json.
``--solver`` sets ``vehicles.*.mpc.solver`` for both OCPs (default the scenario's, fatrop); the load
average (1 min) at the start and end of each repeat is recorded with it (the VM is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
from pathlib import Path

import numpy as np

from fleet.scenario.config import load_scenario, parse_value
from vehicle.control.flc import OuterInput
from vehicle.cooperation.collision import HeldPlan, NeighbourPlans
from vehicle.core import build_outer_loop


def one_run(name: str, duration_s: float, overrides: tuple = ()) -> dict:
    load0 = os.getloadavg()[0]
    sc = load_scenario(name, duration_s=duration_s, controller="lmpc", overrides=overrides)
    plain_sc = dataclasses.replace(sc, collision=dataclasses.replace(sc.collision, enabled=False))
    ids = sc.vehicle_ids
    ts = sc.time.control_step_s
    with_sep = {vid: build_outer_loop(sc, vid) for vid in ids}
    without = {vid: build_outer_loop(plain_sc, vid) for vid in ids}
    stores = {vid: NeighbourPlans(sc.collision, vid=vid, control_step_s=ts, horizon=sc.vehicle(vid).mpc.horizon,
                                  ids=ids) for vid in ids}
    eta = {v.id: np.array(v.start, float) for v in sc.vehicles}
    gamma = {v.id: float(v.gamma0) for v in sc.vehicles}
    speed = {v.id: (v.path.build(), v.speed.build()) for v in sc.vehicles}
    plans: dict[str, tuple[float, np.ndarray]] = {}
    t_sep, t_plain, slots_used, fails, it_sep, it_plain = [], [], [], 0, [], []
    min_sep = np.inf
    n_steps = round(duration_s / ts)
    per_vehicle: dict[str, list[float]] = {vid: [] for vid in ids}  # solve_ms with the rows, per vehicle
    pos_err: list[float] = []  # |p − p_d(γ)| [m] of every vehicle over the last 10 s (tracking, with the rows)
    for step in range(n_steps):
        t = step * ts
        new_plans = {}
        for vid in ids:
            st = stores[vid]
            st.plans.clear()
            for src, (t0, plan) in plans.items():
                if src != vid:
                    st.plans[src] = HeldPlan(src, t0, plan, t)
            centres, radii, _ = st.slots(t, eta[vid][:2])
            with_sep[vid].set_neighbours(centres, radii)
            x = OuterInput(eta=eta[vid].copy(), v_r=0.0, current=(0.0, 0.0), gamma=gamma[vid], u_c=0.0)
            out = with_sep[vid].step(x)
            ref = without[vid].step(x)
            tel = out.telemetry
            fails += int(tel["fallback"] > 0)
            t_sep.append(tel["solve_ms"])
            per_vehicle[vid].append(tel["solve_ms"])
            t_plain.append(ref.telemetry["solve_ms"])
            it_sep.append(tel["iterations"])
            it_plain.append(ref.telemetry["iterations"])
            slots_used.append(int(tel.get("sep_slots", 0)))
            new_plans[vid] = (t, np.asarray(out.plan, float))
            # the plant: the prediction model (4.24) with the applied first control over one t_s
            c, s = np.cos(eta[vid][2]), np.sin(eta[vid][2])
            eta[vid] = eta[vid] + ts * np.array([out.u_d * c, out.u_d * s, out.r_d])
            path, sp = speed[vid]
            gamma[vid] += ts * float(sp.gamma_dot(path, gamma[vid]))
            if (n_steps - 1 - step) * ts < 10.0:
                pos_err.append(float(np.hypot(*(eta[vid][:2] - np.asarray(path.p(gamma[vid]), float).ravel()))))
        plans = new_plans
        pos = [eta[v][:2] for v in ids]
        min_sep = min(min_sep, min(float(np.hypot(*(a - b))) for i, a in enumerate(pos) for b in pos[i + 1:]))
    active = [a for a, n in zip(t_sep, slots_used, strict=True) if n == 2]
    return {
        "solves": len(t_sep),
        "solves_with_two_neighbours": len(active),
        "with_separation_ms_p50": float(np.median(t_sep)),
        "with_separation_ms_p95": float(np.percentile(t_sep, 95)),
        "with_two_neighbours_ms_p50": float(np.median(active)) if active else float("nan"),
        "with_separation_ms_p50_per_vehicle": {vid: float(np.median(v)) for vid, v in per_vehicle.items()},
        "without_ms_p50": float(np.median(t_plain)),
        "without_ms_p95": float(np.percentile(t_plain, 95)),
        "fallbacks_with_separation": fails,
        "iterations_with_separation_p50": float(np.median(it_sep)),
        "iterations_with_separation_p95": float(np.percentile(it_sep, 95)),
        "fraction_iterating_with_separation": float(np.mean(np.asarray(it_sep) > 1)),  # RTI: steps of > 1 QP
        "iterations_without_p50": float(np.median(it_plain)),
        "ms_per_iteration_with": float(np.sum(t_sep) / max(np.sum(it_sep), 1)),
        "ms_per_iteration_without": float(np.sum(t_plain) / max(np.sum(it_plain), 1)),
        "min_separation_m": min_sep,
        "position_error_last_10s_m": float(np.mean(pos_err)),
        "load_avg_start": load0,
        "load_avg_end": os.getloadavg()[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default="6b")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--output", default="collision.json")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override")
    ap.add_argument("--solver", default=None, help="the L-MPC solver of both OCPs (fatrop, ipopt, sqpmethod, rti)")
    a = ap.parse_args()
    overrides = tuple((kv.split("=", 1)[0], parse_value(kv.split("=", 1)[1])) for kv in a.set)
    if a.solver:
        overrides += (("vehicles.*.mpc.solver", a.solver),)
    runs = [one_run(a.scenario, a.duration, overrides) for _ in range(a.repeats)]
    keys = [k for k in runs[0] if k.endswith(("_ms_p50", "_ms_p95", "_p50")) or k.startswith("ms_per")]
    summary = {k: statistics.median(r[k] for r in runs) for k in keys}
    out = {"scenario": a.scenario, "duration_s": a.duration, "repeats": a.repeats, "set": a.set,
           "solver": a.solver or "scenario's", "runs": runs,
           "median_of_repeats": summary}
    res = Path(__file__).resolve().parent / "results"
    res.mkdir(exist_ok=True)
    (res / a.output).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"solves per run {runs[0]['solves']}, with both slots in use {runs[0]['solves_with_two_neighbours']}, "
          f"fallbacks {[r['fallbacks_with_separation'] for r in runs]}, "
          f"min separation {[round(r['min_separation_m'], 3) for r in runs]} m, "
          f"|p − p_d| over the last 10 s {[round(r['position_error_last_10s_m'], 3) for r in runs]} m, "
          f"steps of > 1 iteration {[round(r['fraction_iterating_with_separation'], 3) for r in runs]}")


if __name__ == "__main__":
    main()
