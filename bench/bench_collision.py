"""Cost of the separation constraints: the L-MPC with its neighbours' rows, in process against the same
OCP without them, or in a whole fleet against warm IPOPT on the same problems.

    python bench/bench_collision.py [--repeats 5] [--scenario 6b] [--duration 30] [--solver fatrop|rti|…]
    python bench/bench_collision.py --fleet [--scenario 6d] [--solver …] [--compile] [--repeats 1]

``--fleet``: ``fleet run SCENARIO`` (real processes over Zenoh, the scenario's own channel and rules of
the road) with ``vehicles.*.mpc.shadow_solver = "ipopt"``: every step's problem is also solved by IPOPT,
warm-started from its own shifted solution, on the same inputs in the same process (vehicle/control/mpc.py);
``solve_ms`` (the primary solver) and ``shadow_solve_ms`` come from timing.csv, the slots in use
(``sep_slots``) and the fallbacks from trace.csv. Reports the median and p95 per solve over the steps with
every slot in use, over all steps, per vehicle, the closest approach and the verdict; writes
bench/results/collision-fleet-<scenario>-<solver>.json. ``--compile``: the solvers compiled (the cache).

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


def fleet_run(name: str, solver: str | None, compile_: bool, duration: float | None) -> dict:
    """One whole-fleet run of ``name`` with IPOPT as every L-MPC's shadow solver; its solve times."""
    import csv
    import subprocess
    import sys
    import tempfile

    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-collision-") as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "fleet.cli", "-q", "run", name, "--out", str(out), "--no-rrd",
               "--set", 'vehicles.*.mpc.shadow_solver="ipopt"']
        cmd += (["--solver", solver] if solver else []) + (["--compile"] if compile_ else [])
        cmd += ["--duration", repr(duration)] if duration else []
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"fleet run {name} failed: {res.stderr.strip().splitlines()[-1:]}")
        slots, fallbacks = {}, {}
        with open(out / "trace.csv", newline="") as f:
            for row in csv.DictReader(f):
                if row["sep_slots"] not in ("", None):
                    slots[(row["k"], row["vehicle"])] = float(row["sep_slots"])
                    fallbacks[(row["k"], row["vehicle"])] = float(row["fallback_kind"] or 0.0)
        times: dict[str, dict[tuple[str, str], float]] = {"solve_ms": {}, "shadow_solve_ms": {}}
        with open(out / "timing.csv", newline="") as f:
            for row in csv.DictReader(f):
                if row["key"] in times:
                    times[row["key"]][(row["k"], row["vehicle"])] = float(row["value"])
        metrics = json.loads((out / "metrics.json").read_text())
    n_max = max(slots.values(), default=0.0)
    full = [k for k, n in slots.items() if n == n_max and k in times["solve_ms"]]
    both = [k for k in full if k in times["shadow_solve_ms"]]

    def stats(keys, which):
        v = [times[which][k] for k in keys]
        return {"p50": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": len(v)} if v else {}

    vids = sorted({v for _, v in times["solve_ms"]})
    return {
        "scenario": name, "solver": solver or "scenario's", "compiled": compile_, "slots_in_use_max": n_max,
        "primary_ms_all_slots": stats(full, "solve_ms"), "ipopt_warm_ms_all_slots": stats(both, "shadow_solve_ms"),
        "primary_ms_every_step": stats(list(times["solve_ms"]), "solve_ms"),
        "ipopt_warm_ms_every_step": stats(list(times["shadow_solve_ms"]), "shadow_solve_ms"),
        "primary_ms_p50_per_vehicle": {v: stats([k for k in full if k[1] == v], "solve_ms").get("p50") for v in vids},
        "fallbacks": {str(int(kind)): sum(1 for x in fallbacks.values() if x == kind) for kind in (1, 2, 3)},
        "min_separation_m": metrics.get("min_separation_m"), "verdict": metrics.get("verdict"),
        "deadlock_breaks": metrics.get("deadlock_breaks"), "load_avg_start": load0, "load_avg_end": os.getloadavg()[0],
    }


def main_fleet(a: argparse.Namespace) -> None:
    runs = [fleet_run(a.scenario, a.solver, a.compile, a.fleet_duration) for _ in range(a.repeats)]
    out = {"scenario": a.scenario, "solver": a.solver or "scenario's", "compiled": a.compile, "runs": runs,
           "median_of_repeats": {"primary_ms_all_slots_p50": statistics.median(r["primary_ms_all_slots"]["p50"]
                                                                            for r in runs),
                                 "ipopt_warm_ms_all_slots_p50": statistics.median(
                                     r["ipopt_warm_ms_all_slots"]["p50"] for r in runs)}}
    res = Path(__file__).resolve().parent / "results"
    res.mkdir(exist_ok=True)
    (res / f"collision-fleet-{a.scenario}-{a.solver or 'default'}.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["median_of_repeats"], indent=2))
    for r in runs:
        print(f"slots in use (max) {r['slots_in_use_max']:.0f}: primary {r['primary_ms_all_slots']}, "
              f"IPOPT warm {r['ipopt_warm_ms_all_slots']}, per vehicle {r['primary_ms_p50_per_vehicle']}, "
              f"fallbacks {r['fallbacks']}, min separation {r['min_separation_m']:.3f} m, "
              f"verdict ok {r['verdict']['ok']}, load {r['load_avg_start']:.1f}–{r['load_avg_end']:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default=None, help="in process: 6b (default); --fleet: 6d (default)")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--output", default="collision.json")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override")
    ap.add_argument("--solver", default=None, help="the L-MPC solver of both OCPs (fatrop, ipopt, sqpmethod, rti)")
    ap.add_argument("--fleet", action="store_true", help="a whole fleet run against warm IPOPT (default 6d)")
    ap.add_argument("--compile", action="store_true", help="--fleet: the solvers compiled (fleet run --compile)")
    ap.add_argument("--fleet-duration", type=float, default=None, help="--fleet: the run's duration [s]")
    a = ap.parse_args()
    if a.fleet:
        a.scenario = a.scenario or "6d"
        main_fleet(a)
        return
    a.scenario = a.scenario or "6b"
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
