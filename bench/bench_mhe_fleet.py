"""The sway-aware MHE's solve time in a whole fleet run, against warm IPOPT on the same problems.

Runs ``fleet run 5`` (real processes) with ``vehicles.auv2.mhe.shadow_solver = "ipopt"``: AUV2's
vehicle process solves every MHE window with its solver (the scenario's: by default one Gauss-Newton
step per sample; ``--mhe-solver`` overrides it; applied) and again with IPOPT
(warm-started from its own previous solution, not applied), and logs both CPU times (thread time
of the solver call) to ``timing.csv`` (``mhe_ms``, ``mhe_shadow_ms``) with the largest state
difference between the two (``shadow_mhe_dx``). Prints medians, p95, the ratio and the agreement.
Not a timed test (wall and CPU time on the shared VM vary 3–10×; the ratio in one run
is the meaningful number).

``--lmpc`` also sets ``vehicles.*.mpc.shadow_solver = "ipopt"``: every vehicle's L-MPC step is solved
by its solver (the scenario's, the RTI by default; ``--set 'vehicles.*.mpc.solver="fatrop"'`` for fatrop;
applied) and by warm IPOPT (shadow) in the same run (``solve_ms``, ``shadow_solve_ms``,
``shadow_du`` the largest difference of the first control), so both targets (MHE ≤ 1 ms, L-MPC
≤ 0.7 ms median) come from one fleet run.

Usage: ``python -m bench.bench_mhe_fleet [--scenario 5] [--duration S] [--out DIR] [--lmpc] [--mhe-solver NAME]
[--set KEY=VALUE ...] [--reuse]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def read_timing(run: Path, vid: str = "auv2") -> dict[str, np.ndarray]:
    out: dict[str, list[float]] = {"mhe_ms": [], "mhe_shadow_ms": [], "shadow_mhe_dx": [], "shadow_mhe_ok": []}
    with (run / "timing.csv").open() as f:
        for r in csv.DictReader(f):
            if r["vehicle"] == vid and r["key"] in out and float(r["t"]) > 1.0:  # after the growing window
                out[r["key"]].append(float(r["value"]))
    return {k: np.asarray(v) for k, v in out.items()}


def summary(t: dict[str, np.ndarray]) -> dict[str, float]:
    a, b = t["mhe_ms"], t["mhe_shadow_ms"]
    return {"samples": float(a.size), "applied_median_ms": float(np.median(a)),
            "applied_p95_ms": float(np.percentile(a, 95)),
            "ipopt_median_ms": float(np.median(b)), "ipopt_p95_ms": float(np.percentile(b, 95)),
            "ratio_median": float(np.median(b) / np.median(a)),
            "ipopt_failures": float(np.sum(t["shadow_mhe_ok"] < 0.5)),
            "max_state_difference": float(np.max(t["shadow_mhe_dx"])) if t["shadow_mhe_dx"].size else float("nan")}


def read_lmpc(run: Path) -> dict[str, float]:
    """Every vehicle's L-MPC steps: fatrop (applied) against warm IPOPT (shadow), CPU ms per solve."""
    steps: dict[tuple[str, str], dict[str, float]] = {}
    with (run / "timing.csv").open() as f:
        for r in csv.DictReader(f):
            if r["key"] in ("solve_ms", "shadow_solve_ms", "shadow_status", "shadow_du"):
                steps.setdefault((r["k"], r["vehicle"]), {})[r["key"]] = float(r["value"])
    rows = [v for v in steps.values() if "solve_ms" in v and "shadow_solve_ms" in v]
    fast = np.array([v["solve_ms"] for v in rows])
    ipopt = np.array([v["shadow_solve_ms"] for v in rows])
    both = [v for v in rows if v.get("shadow_status", 1.0) == 0.0]
    return {"lmpc_steps": float(fast.size), "lmpc_applied_median_ms": float(np.median(fast)),
            "lmpc_applied_p95_ms": float(np.percentile(fast, 95)), "lmpc_ipopt_median_ms": float(np.median(ipopt)),
            "lmpc_ipopt_p95_ms": float(np.percentile(ipopt, 95)),
            "lmpc_ratio_median": float(np.median(ipopt) / np.median(fast)),
            "lmpc_ipopt_failures": float(len(rows) - len(both)),
            "lmpc_max_first_control_diff": max((v.get("shadow_du", 0.0) for v in both), default=float("nan"))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="5")
    ap.add_argument("--duration", type=float)
    ap.add_argument("--out", type=Path, default=Path("runs/bench-mhe-fleet"))
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--lmpc", action="store_true", help="also shadow every L-MPC step with warm IPOPT")
    ap.add_argument("--mhe-solver", help="AUV2's applied MHE solver (default: the scenario's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="more scenario overrides for the run, e.g. 'vehicles.*.mpc.solver=\"rti\"'")
    args = ap.parse_args(argv)
    if not args.reuse:
        cmd = [sys.executable, "-m", "fleet.cli", "run", args.scenario, "--no-rrd", "--out", str(args.out),
               "--set", 'vehicles.auv2.mhe.shadow_solver="ipopt"']
        if args.lmpc:
            cmd += ["--set", 'vehicles.*.mpc.shadow_solver="ipopt"']
        if args.mhe_solver:
            cmd += ["--set", f'vehicles.auv2.mhe.solver="{args.mhe_solver}"']
        for kv in args.set:
            cmd += ["--set", kv]
        if args.duration:
            cmd += ["--duration", str(args.duration)]
        subprocess.run(cmd, check=True)
    s = summary(read_timing(args.out))
    metrics = json.loads((args.out / "metrics.json").read_text())["vehicles"]["auv2"]
    s["applied_failures"] = float(metrics.get("mhe_failures", float("nan")))
    if args.lmpc:
        s.update(read_lmpc(args.out))
    for k, v in s.items():
        print(f"{k:>22}: {v:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
