"""A vehicle's step in the fleet against the same step in one process, measured in the same invocation.

    python bench/bench_step.py [--scenario 5] [--duration 60] [--repeats 3] [--set KEY=VALUE]… [--compile] [--parts]

For each repeat: a whole ``fleet run`` (real processes over Zenoh, ``--no-rrd``), whose timing.csv
gives every vehicle's ``step_ms`` (CPU of ``VehicleCore.step``, all its threads, summed over the ticks
since its last telemetry) and ``solve_ms`` (the L-MPC solve's thread CPU); then the same scenario's
World and VehicleCore objects stepped in one loop without a bus, timed by the same definitions
(tests/-style, bench/bench_lockstep.py's baseline). Reports the medians and their ratio fleet ÷
in process: what running as one OS process per vehicle beside the others costs the same arithmetic,
also per vehicle. ``--parts``: in process, each vehicle's CPU per control step in each part of its
step (estimators, cooperation, the outer loop with its solve, inner loop, actuator model, γ, and the
rest: telemetry and the step's own Python), medians over the control steps.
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

# the parts of VehicleCore.step timed by --parts: (label, owner attribute path or "" for the core, method)
PARTS = (("estimators", "", "_navigate"), ("cooperation", "coop", "step"), ("horizon_u_c", "coop", "horizon_u_c"),
         ("outer_loop", "outer", "step"), ("inner_loop", "inner", "step"), ("actuator_model", "actuator", "apply"),
         ("gamma", "", "_advance_gamma"),
         # inside the outer loop (not summed again): its NLP parameters and V̇ numbers, and the solve
         ("outer_loop/problem", "outer", "problem"), ("outer_loop/solve", "outer", "run_solver"))


def _timed(acc: dict[str, float], label: str, fn):
    def wrapper(*a, **kw):
        c0 = time.process_time()
        try:
            return fn(*a, **kw)
        finally:
            acc[label] += time.process_time() - c0
    return wrapper


def instrument(core: VehicleCore) -> dict[str, float]:
    """Wrap the parts of one core's step in CPU timers (in process only); returns their accumulators."""
    acc: dict[str, float] = defaultdict(float)
    for label, owner, method in PARTS:
        obj = getattr(core, owner, None) if owner else core
        if obj is not None and hasattr(obj, method):
            object.__setattr__(obj, method, _timed(acc, label, getattr(obj, method)))  # frozen dataclasses too
    return acc


def in_process(sc, parts: bool = False) -> tuple[dict[str, list[float]], dict[str, dict[str, float]]]:
    """step_ms and solve_ms of every control step of every vehicle, the fleet's definitions; with
    ``parts`` also each vehicle's CPU per control step in each part of its step: the median over the
    control steps of each part, and ``rest`` = the step's median minus theirs (telemetry, the step's
    own Python)."""
    world = World(sc)
    cores = {v.id: VehicleCore(sc, v.id) for v in sc.vehicles}
    part_acc = {vid: instrument(core) for vid, core in cores.items()} if parts else {}
    acc = dict.fromkeys(cores, 0.0)
    part_steps: dict[str, dict[str, list[float]]] = {vid: defaultdict(list) for vid in part_acc}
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
                out[f"step_ms/{vid}"].append(1e3 * acc[vid])
                acc[vid] = 0.0
                if vid in part_acc:
                    for label, _, _ in PARTS:
                        part_steps[vid][label].append(1e3 * part_acc[vid].pop(label, 0.0))
                if "solve_ms" in res.telemetry:
                    out["solve_ms"].append(float(res.telemetry["solve_ms"]))
        world.step(cmds)
    med = statistics.median
    per_part = {}
    for vid, rows in part_steps.items():
        row = {label: med(v) for label, v in rows.items() if any(v)}
        row["rest"] = med(out[f"step_ms/{vid}"]) - sum(v for label, v in row.items() if "/" not in label)
        row["step"] = med(out[f"step_ms/{vid}"])
        per_part[vid] = row
    return out, per_part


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
            if row["key"] == "step_ms":
                vals[f"step_ms/{row['vehicle']}"].append(float(row["value"]))
    return vals, json.loads((out / "metrics.json").read_text())["wall_per_tick_ms"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="5")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--compile", action="store_true", help="compiled solvers, in the fleet and in process")
    ap.add_argument("--parts", action="store_true",
                    help="in process, each vehicle's CPU per control step in each part of its step")
    ap.add_argument("--output", default="step.json")
    args = ap.parse_args()
    sc = ScenarioOptions(args.scenario, set=tuple(args.set), duration_s=args.duration).load()
    med = statistics.median
    rows = defaultdict(list)
    parts: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    with tempfile.TemporaryDirectory() as tmp:
        if args.compile:
            os.environ.setdefault("CPF_SOLVER_CACHE", str(Path(tmp) / "cache"))
        for i in range(args.repeats):
            load0 = os.getloadavg()[0]
            f, wall = fleet(args, Path(tmp) / f"r{i}")
            p, pp = in_process(sc, parts=args.parts)
            for vid, row in pp.items():
                for label, ms in row.items():
                    parts[vid][label].append(ms)
            rows["load"].append(load0)
            rows["fleet_wall_per_tick_ms"].append(wall)
            for key in ("step_ms", "solve_ms"):
                if f.get(key) and p.get(key):
                    rows[f"fleet_{key}"].append(med(f[key]))
                    rows[f"in_process_{key}"].append(med(p[key]))
            for key in p:
                if key.startswith("step_ms/"):
                    rows[f"in_process_{key}"].append(med(p[key]))
                    if f.get(key):
                        rows[f"fleet_{key}"].append(med(f[key]))
    result = {"scenario": args.scenario, "duration_s": args.duration, "set": args.set, "compile": args.compile,
              "repeats": args.repeats, **{f"{k}_median": med(v) for k, v in rows.items()}}
    for key in ("step_ms", "solve_ms"):
        if rows.get(f"fleet_{key}"):
            result[f"{key}_fleet_over_in_process"] = med(
                a / b for a, b in zip(rows[f"fleet_{key}"], rows[f"in_process_{key}"], strict=True))
    if parts:
        result["parts_ms_per_control_step"] = {vid: {label: med(v) for label, v in row.items()}
                                               for vid, row in parts.items()}
    for k, v in result.items():
        if k != "parts_ms_per_control_step":
            print(f"{k:36s} {v if not isinstance(v, float) else round(v, 4)}")
    for vid, row in result.get("parts_ms_per_control_step", {}).items():
        print(f"{vid:8s} " + "  ".join(f"{label} {ms:.3f}" for label, ms in row.items()))
    dest = Path(__file__).parent / "results" / args.output
    dest.parent.mkdir(exist_ok=True)
    dest.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
