"""Solver benchmark over whole closed-loop runs of the real fleet (processes over Zenoh).

    python bench/bench_solvers.py [--repeats 3] [--scenarios 1b,2a] [--mhe-scenario 4a-ii|none] [--set KEY=VALUE]
                                  [--solver fatrop|rti|…] [--controller lmpc|scenario] [--compile]

L-MPC: each repeat runs the scenario with the fast solver (``--solver``; default the scenario's, fatrop)
applied and warm-started IPOPT solving the same problem at every step as a shadow
(``mpc.shadow_solver = "ipopt"``), so both are timed on identical inputs in the same run. Per-solve
CPU times come from timing.csv (``solve_ms``, ``shadow_solve_ms``); agreement is the largest
difference of the first control (``shadow_du``) over the steps where both succeeded. The outer loop is
``--controller`` (default lmpc; ``scenario`` keeps each scenario's own, e.g. 5's lmpc-vt). With each
number the load average (1 min) at the start and end of the run (the VM is shared; CPU time per
solve is what counts) and, per vehicle, the tracking the applied solver achieved (``tracking``:
settle time, final and RMS cross-track error from metrics.json; smallest obstacle clearance, steps
with V̇ above its bound and the largest V̇ − bound − slack from trace.csv), so that two solvers'
closed loops can be compared from two invocations.
MHE: the estimation scenario run once with each solver per repeat (mhe_ms_* in metrics.json).
Reports medians over repeats; writes bench/results/solvers.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def run(args: list[str], out: Path) -> Path:
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", *args, "--out", str(out), "--no-rrd"],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"fleet run {' '.join(args)} failed: {res.stderr.strip()}")
    return out


def tracking(out: Path) -> dict:
    """Per vehicle: the closed loop's tracking, clearance and contractive-bound numbers of one run."""
    m = json.loads((out / "metrics.json").read_text())
    res: dict = {}
    with open(out / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    for vid, vm in m["vehicles"].items():
        vr = [r for r in rows if r["vehicle"] == vid]
        clear = [float(r["clearance"]) for r in vr if r.get("clearance")]
        margin = [float(r["vdot"]) - float(r["vdot_bound"]) - float(r["slack"] or 0.0) for r in vr
                  if r.get("vdot") and r.get("vdot_bound") and float(r.get("fallback") or 0.0) == 0.0]
        res[vid] = {
            "settle_s": vm.get("converge_time_s"), "reach_s": vm.get("reach_time_s"),
            "cross_track_final_m": vm.get("cross_track_error_final_m"),
            "cross_track_rms_m": vm.get("cross_track_error_rms_m"),
            "min_clearance_m": min(clear) if clear else None,
            "vdot_above_bound_steps": vm.get("vdot_above_bound_steps"), "slack_steps": vm.get("slack_steps"),
            "max_vdot_minus_bound": max(margin) if margin else None,
            "fallbacks": vm.get("fallbacks"),
        }  # fmt: skip
    return res


def lmpc_case(scenario: str, out: Path, extra: list[str] = (), controller: str = "lmpc") -> dict:
    ctrl = [] if controller == "scenario" else ["--controller", controller]
    load0 = os.getloadavg()[0]
    run([scenario, *ctrl, "--set", 'vehicles.*.mpc.shadow_solver="ipopt"', *extra], out)
    load1 = os.getloadavg()[0]
    with open(out / "timing.csv") as f:  # long format: t, k, vehicle, key, value
        steps: dict[tuple[str, str], dict[str, str]] = {}
        for r in csv.DictReader(f):
            steps.setdefault((r["k"], r["vehicle"]), {})[r["key"]] = r["value"]
    rows = [steps[key] for key in sorted(steps, key=lambda kv: (int(kv[0]), kv[1]))]
    fast = np.array([float(r["solve_ms"]) for r in rows])
    ipopt = np.array([float(r["shadow_solve_ms"]) for r in rows])
    both = [r for r in rows if float(r["shadow_status"]) == 0.0]
    du = max((float(r["shadow_du"]) for r in both), default=float("nan"))
    m = json.loads((out / "metrics.json").read_text())
    return {
        "steps": len(rows),
        "fast_p50_ms": float(np.median(fast)), "fast_p95_ms": float(np.percentile(fast, 95)),
        "fast_max_ms": float(fast.max()),
        "ipopt_p50_ms": float(np.median(ipopt)), "ipopt_p95_ms": float(np.percentile(ipopt, 95)),
        "ipopt_max_ms": float(ipopt.max()),
        "speedup_p50": float(np.median(ipopt) / np.median(fast)),
        "max_first_control_diff": du, "ipopt_failures": len(rows) - len(both),
        "fallbacks": sum(v.get("fallbacks", 0.0) for v in m["vehicles"].values()),
        "failures": sum(v.get("failures", 0.0) for v in m["vehicles"].values()),
        "load_avg_start": load0, "load_avg_end": load1, "tracking": tracking(out),
    }  # fmt: skip


def mhe_case(scenario: str, solver: str, out: Path, extra: list[str] = ()) -> dict:
    run([scenario, "--set", f'vehicles.*.mhe.solver="{solver}"', *extra], out)
    vm = next(iter(json.loads((out / "metrics.json").read_text())["vehicles"].values()))
    return {k: vm[k] for k in ("mhe_ms_p50", "mhe_ms_p95", "mhe_ms_max", "mhe_solves", "mhe_failures")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenarios", default="1b,2a")
    ap.add_argument("--mhe-scenario", default="4a-ii", help="'none' skips the MHE cases")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to every L-MPC run (e.g. vehicles.*.mpc.model=\"sway\")")
    ap.add_argument("--output", default="solvers.json", help="file name under bench/results/")
    ap.add_argument("--solver", default=None, help="the applied L-MPC solver (fatrop, ipopt, sqpmethod, rti); "
                    "default the scenario's")
    ap.add_argument("--controller", default="lmpc", help="outer loop of the runs; 'scenario': each scenario's own")
    ap.add_argument("--compile", action="store_true", help="compiled solvers (fleet run --compile: their NLP "
                    "functions compiled once and cached, vehicle/solvers/cache.py)")
    args = ap.parse_args()
    extra = [a for kv in args.set for a in ("--set", kv)] + (["--compile"] if args.compile else [])
    if args.solver:
        extra += ["--set", f'vehicles.*.mpc.solver="{args.solver}"']
    med = statistics.median
    result: dict = {"repeats": args.repeats, "solver": args.solver or "scenario's", "controller": args.controller,
                    "lmpc": {}, "mhe": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for sc in args.scenarios.split(","):
            runs = [lmpc_case(sc, Path(tmp) / f"{sc}-{i}", extra, args.controller) for i in range(args.repeats)]
            result["lmpc"][sc] = {k: (max(r[k] for r in runs) if k == "max_first_control_diff"
                                      else runs[0][k] if k == "tracking"  # deterministic: equal in every repeat
                                      else med(r[k] for r in runs)) for k in runs[0]}  # fmt: skip
        for solver in ("fatrop", "ipopt") if args.mhe_scenario != "none" else ():
            runs = [mhe_case(args.mhe_scenario, solver, Path(tmp) / f"mhe-{solver}-{i}",
                             ["--compile"] if args.compile else []) for i in range(args.repeats)]
            result["mhe"][solver] = {k: med(r[k] for r in runs) for k in runs[0]}
    if result["mhe"]:
        result["mhe"]["speedup_p50"] = result["mhe"]["ipopt"]["mhe_ms_p50"] / result["mhe"]["fatrop"]["mhe_ms_p50"]
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / args.output).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
