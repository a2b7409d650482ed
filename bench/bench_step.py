"""A vehicle's step in the fleet against the same step in one process, measured in the same invocation.

    python bench/bench_step.py [--scenario 5] [--duration 60] [--repeats 3] [--set KEY=VALUE]… [--compile]

For each repeat: a whole ``fleet run`` (real processes over Zenoh, ``--no-rrd``), whose timing.csv
gives every vehicle's ``step_ms`` (CPU of ``VehicleCore.step``, all its threads, summed over the ticks
since its last telemetry) and ``solve_ms`` (the L-MPC solve's thread CPU); then the same scenario's
World and VehicleCore objects stepped in one loop without a bus, timed by the same definitions
(tests/-style, bench/bench_lockstep.py's baseline). Reports the medians and their ratio fleet ÷
in process: what running as one OS process per vehicle beside the others costs the same arithmetic.
Writes bench/results/step.json (or ``--output``).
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
import time
from collections import defaultdict
from pathlib import Path

from fleet.run.options import ScenarioOptions
from vehicle.core import VehicleCore
from world.sim import World


def in_process(sc) -> dict[str, list[float]]:
    """step_ms and solve_ms of every control step of every vehicle, the fleet's definitions."""
    world = World(sc)
    cores = {v.id: VehicleCore(sc, v.id) for v in sc.vehicles}
    acc = dict.fromkeys(cores, 0.0)
    out: dict[str, list[float]] = defaultdict(list)
    for k in range(sc.ticks):
        world.truth()
        cmds = {}
        for vid, core in cores.items():
            meas = world.measure(vid)
            c0 = time.process_time()
            res = core.step(k, meas, ())
            acc[vid] += time.process_time() - c0
            cmds[vid] = res.tau
            if res.telemetry is not None:
                out["step_ms"].append(1e3 * acc[vid])
                acc[vid] = 0.0
                if "solve_ms" in res.telemetry:
                    out["solve_ms"].append(float(res.telemetry["solve_ms"]))
        world.step(cmds)
    return out


def fleet(args: argparse.Namespace, out: Path) -> tuple[dict[str, list[float]], float]:
    cmd = [sys.executable, "-m", "fleet.cli", "run", args.scenario, "--no-rrd", "--out", str(out),
           "--duration", str(args.duration)]
    for s in args.set:
        cmd += ["--set", s]
    if args.compile:
        cmd.append("--compile")
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"fleet run failed: {res.stderr.strip()}")
    vals: dict[str, list[float]] = defaultdict(list)
    with open(out / "timing.csv", newline="") as f:
        for row in csv.DictReader(f):
            vals[row["key"]].append(float(row["value"]))
    return vals, json.loads((out / "metrics.json").read_text())["wall_per_tick_ms"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="5")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--compile", action="store_true", help="compiled solvers, in the fleet and in process")
    ap.add_argument("--output", default="step.json")
    args = ap.parse_args()
    sc = ScenarioOptions(args.scenario, set=tuple(args.set), duration_s=args.duration).load()
    med = statistics.median
    rows = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        if args.compile:
            os.environ.setdefault("CPF_SOLVER_CACHE", str(Path(tmp) / "cache"))
        for i in range(args.repeats):
            load0 = os.getloadavg()[0]
            f, wall = fleet(args, Path(tmp) / f"r{i}")
            p = in_process(sc)
            rows["load"].append(load0)
            rows["fleet_wall_per_tick_ms"].append(wall)
            for key in ("step_ms", "solve_ms"):
                if f.get(key) and p.get(key):
                    rows[f"fleet_{key}"].append(med(f[key]))
                    rows[f"in_process_{key}"].append(med(p[key]))
    result = {"scenario": args.scenario, "duration_s": args.duration, "set": args.set, "compile": args.compile,
              "repeats": args.repeats, **{f"{k}_median": med(v) for k, v in rows.items()}}
    for key in ("step_ms", "solve_ms"):
        if rows.get(f"fleet_{key}"):
            result[f"{key}_fleet_over_in_process"] = med(
                a / b for a, b in zip(rows[f"fleet_{key}"], rows[f"in_process_{key}"], strict=True))
    for k, v in result.items():
        print(f"{k:36s} {v if not isinstance(v, float) else round(v, 4)}")
    dest = Path(__file__).parent / "results" / args.output
    dest.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
