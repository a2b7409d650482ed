"""The real-time iteration against fatrop, closed loop, on every bundled scenario and outer loop the RTI is the
default solver for: tracking, clearance and the contractive bound within 5 %.

    python -m bench.rti_validation [--cases 1b,5,1b-mpc] [--seeds 5] [--out DIR] [--jobs 1] [--reuse] [--set K=V]

Each case is real fleet runs of the same scenario and seeds, compiled (``--compile``), with ``--solver rti``
and with ``--solver fatrop`` (the converged solver the RTI replaces): seed 1, and for the scenarios with
noisy sensors (``NOISY``: the estimators' scenarios) seeds 1 … ``--seeds`` (default 5), whose median per
metric (the sum for the step counts) is compared, since one noise-driven excursion past the settle
threshold moves a settle time by seconds. Per vehicle it compares, from metrics.json and trace.csv
(``bench/bench_solvers.py``'s ``tracking``):

- tracking: the settle time (``converge_time_s``), the final and the RMS cross-track error and the largest
  cross-track error over the last 10 % of the run;
- clearance: the smallest distance to an obstacle (scenarios with obstacles);
- the contractive bound (4.31): the solved steps with V̇ above bound + slack (judged for the L-MPC and the
  L-MPC-VT, whose OCP has the row; listed for the plain MPC), and the steps that needed a slack
  (``slack_steps``);
- fallbacks (the FLC law applied) and the mission verdict.

A quantity passes when the RTI is better, or worse by at most ``REL_TOL`` = 5 % of fatrop's value or by at
most the quantity's resolution (``FLOORS``: one control step for times, 5 mm for lengths, 5 steps for step
counts; the position sensors of 4b and 5 have σ = 0.32 m), whichever is larger. Bounds and fallbacks admit no
floor: the RTI may not exceed the bound at more steps, nor fall back more often, than fatrop. The table lists
every quantity of every vehicle, and the case fails if one fails. Solve times (``solve_ms_p50``, CPU) are
listed beside, not judged. Writes ``OUT/validation.json`` (default ``bench/results/rti-validation``);
``--reuse`` judges the run folders already there. Exit 1 when a case fails.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from bench.bench_solvers import tracking

# case → fleet run arguments (the scenario's own outer loop unless --controller is given)
LMPC_SCENARIOS = ("1a", "1b", "2a", "2b", "3a", "3a-cw", "3a-modem", "3b", "4-current", "4a-i", "4a-ii", "4b",
                  "5", "5-lost", "scale-16", "scale-64")
CASES: dict[str, list[str]] = {
    **{name: [name] for name in LMPC_SCENARIOS},
    "5-lmpc": ["5", "--controller", "lmpc"],  # 5's own text offers the plain L-MPC
    "1b-lmpc-vt": ["1b", "--controller", "lmpc-vt"],
    **{f"{name}-mpc": [name, "--controller", "mpc"] for name in ("1a", "1b", "2a", "2b")},  # fleet compare's MPC
}
NOISY = frozenset({"4a-i", "4a-ii", "4b", "5", "5-lost", "5-lmpc"})  # cases with noisy sensors: several seeds
COUNTS = frozenset({"vdot_above_bound_steps", "fallbacks"})  # summed over the seeds (the others: median)
# the contractive bound (4.31) is a row of the L-MPC's OCP only: for the plain MPC, V̇ above the FLC's bound
# is how far its control strays from the FLC's decrease, not a violation — listed, not judged
CONTRACTIVE = frozenset({"lmpc", "lmpc-vt"})
UNBOUNDED = frozenset({"vdot_above_bound_steps"})  # judged only for the outer loops of CONTRACTIVE
REL_TOL = 0.05
# (metric, lower is better?, absolute resolution): a difference within max(REL_TOL·|fatrop|, resolution) passes
CONTROL_STEP = "control step"
FLOORS: dict[str, tuple[bool, float | str]] = {
    "settle_s": (True, CONTROL_STEP),
    "cross_track_final_m": (True, 0.005),
    "cross_track_rms_m": (True, 0.005),
    "cross_track_max_last_10pct_m": (True, 0.005),
    "min_clearance_m": (False, 0.005),
    "slack_steps": (True, 5.0),
    "vdot_above_bound_steps": (True, 0.0),
    "fallbacks": (True, 0.0),
}


def run(args: list[str], solver: str, seed: int, out: Path, sets: list[str] = ()) -> None:
    cmd = [sys.executable, "-m", "fleet", "-q", "run", *args, *(a for kv in sets for a in ("--set", kv)),
           "--solver", solver, "--compile", "--no-rrd", "--seed", str(seed), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {res.returncode}: {res.stderr.strip()[-400:]}")


def completed(out: Path) -> bool:
    """A run folder of a completed run (an interrupted or failed one is run again, from an empty folder)."""
    try:
        if json.loads((out / "metrics.json").read_text())["status"] == "completed":
            return True
    except (OSError, ValueError, KeyError):
        pass
    shutil.rmtree(out, ignore_errors=True)
    return False


def per_vehicle(out: Path) -> dict[str, dict[str, float | None]]:
    m = json.loads((out / "metrics.json").read_text())
    tr = tracking(out)
    for vid, row in tr.items():
        vm = m["vehicles"][vid]
        row["cross_track_max_last_10pct_m"] = vm.get("cross_track_max_last_10pct_m")
        row["solve_ms_p50"] = vm.get("solve_ms_p50")
        row["controller"] = vm.get("controller")
    return tr


def over_seeds(runs: list[dict[str, dict]]) -> dict[str, dict]:
    """Per vehicle, each metric's median over the seeds' runs (the step counts summed)."""
    out: dict[str, dict] = {}
    for vid in runs[0]:
        row: dict = {"controller": runs[0][vid].get("controller")}
        for key in (*FLOORS, "solve_ms_p50"):
            vals = [r[vid].get(key) for r in runs if r[vid].get(key) is not None]
            row[key] = None if not vals else float(sum(vals)) if key in COUNTS else float(statistics.median(vals))
        out[vid] = row
    return out


def judge(rti: float | None, fatrop: float | None, lower_better: bool, floor: float) -> tuple[bool, float | None]:
    """(passes, RTI's excess over fatrop in the metric's worse direction)."""
    if rti is None or fatrop is None or (isinstance(fatrop, float) and math.isnan(fatrop)):
        return rti is None and fatrop is None, None
    worse = (rti - fatrop) if lower_better else (fatrop - rti)
    return worse <= max(REL_TOL * abs(fatrop), floor) + 1e-12, worse


def compare(case_dir: Path, seeds: list[int], control_step_s: float) -> dict:
    got = {s: over_seeds([per_vehicle(case_dir / s / f"s{k}") for k in seeds]) for s in ("rti", "fatrop")}
    verdicts = {s: all(json.loads((case_dir / s / f"s{k}" / "metrics.json").read_text())["verdict"]["ok"]
                       for k in seeds) for s in got}
    rows, ok = {}, True
    for vid, f_row in got["fatrop"].items():
        r_row = got["rti"][vid]
        checks = {}
        for key, (lower, floor) in FLOORS.items():
            fl = control_step_s if floor == CONTROL_STEP else float(floor)
            passed, worse = judge(r_row.get(key), f_row.get(key), lower, fl)
            judged = key not in UNBOUNDED or f_row.get("controller") in CONTRACTIVE
            checks[key] = {"rti": r_row.get(key), "fatrop": f_row.get(key), "worse_by": worse,
                           "pass": passed or not judged, "judged": judged}
            ok &= passed or not judged
        checks["solve_ms_p50"] = {"rti": r_row.get("solve_ms_p50"), "fatrop": f_row.get("solve_ms_p50")}
        rows[vid] = {"controller": f_row.get("controller"), "checks": checks}
    verdict_ok = verdicts["rti"] or not verdicts["fatrop"]
    return {"seeds": seeds, "vehicles": rows, "verdict": verdicts, "pass": ok and verdict_ok}


def control_step_of(args: list[str]) -> float:
    from fleet.scenario.config import load_scenario

    return load_scenario(args[0]).time.control_step_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="", help=f"comma-separated (default all: {', '.join(CASES)})")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "rti-validation"))
    ap.add_argument("--jobs", type=int, default=1, help="fleet runs at a time")
    ap.add_argument("--seeds", type=int, default=5, help="seeds 1 … N of the cases with noisy sensors (NOISY)")
    ap.add_argument("--reuse", action="store_true", help="judge the run folders already under --out")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override of "
                    "every run (both solvers), e.g. vehicles.auv2.mhe.solver=\"rti\"")
    a = ap.parse_args(argv)
    names = [n for n in a.cases.split(",") if n] or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    root = Path(a.out)
    seeds = {n: list(range(1, a.seeds + 1)) if n in NOISY else [1] for n in names}
    if not a.reuse:
        root.mkdir(parents=True, exist_ok=True)
        jobs = [(n, s, k) for n in names for k in seeds[n] for s in ("rti", "fatrop")
                if not completed(root / n / s / f"s{k}")]
        with concurrent.futures.ThreadPoolExecutor(max_workers=a.jobs) as pool:
            futures = [pool.submit(run, CASES[n], s, k, root / n / s / f"s{k}", a.set) for n, s, k in jobs]
        failed = [str(f.exception()) for f in futures if f.exception() is not None]
        if failed:
            print("\n".join(failed), file=sys.stderr)
            return 1
    result = {n: compare(root / n, seeds[n], control_step_of(CASES[n])) for n in names}
    (root / "validation.json").write_text(json.dumps(result, indent=1) + "\n")
    for n, res in result.items():
        print(f"{n}: {'pass' if res['pass'] else 'FAIL'} (seeds {','.join(map(str, res['seeds']))}; verdict rti "
              f"{res['verdict']['rti']}, fatrop {res['verdict']['fatrop']})")
        for vid, row in res["vehicles"].items():
            cells = []
            for key, c in row["checks"].items():
                if key == "solve_ms_p50":
                    cells.append(f"solve p50 {c['rti']:.3g}/{c['fatrop']:.3g} ms" if c["rti"] is not None else "")
                elif c["fatrop"] is not None or c["rti"] is not None:
                    mark = "" if c["pass"] else " FAIL"
                    mark += "" if c.get("judged", True) else " (not judged)"
                    cells.append(f"{key} {c['rti']:.4g}/{c['fatrop']:.4g}{mark}" if c["rti"] is not None
                                 else f"{key} –/{c['fatrop']}{mark}")
            print(f"  {vid} ({row['controller']}): " + "; ".join(x for x in cells if x))
    return 0 if all(r["pass"] for r in result.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
