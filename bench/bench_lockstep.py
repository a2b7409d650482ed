"""Lockstep overhead per tick: whole fleet runs (real processes over Zenoh) against the same
computation in one process without a bus, measured in the same invocation.

    python bench/bench_lockstep.py [--scenario 1b] [--repeats 5] [--duration S]

For each repeat it runs ``fleet run`` (FLC, recorder on, run.rrd written) and reads the world's
lockstep wall time per tick from metrics.json; the baseline steps the same World and VehicleCore
objects directly (pure cores, no messages). Overhead per tick = fleet − baseline. Reports medians
(and the CPU time of the baseline), writes bench/results/lockstep.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fleet.bus.messages import RxBatch
from fleet.scenario.config import load_scenario
from vehicle.core import VehicleCore
from world.sim import World


def in_process(sc) -> tuple[float, float]:
    """Wall and CPU seconds per tick of the pure cores stepped in one loop."""
    world = World(sc)
    cores = {v.id: VehicleCore(sc, v.id) for v in sc.vehicles}
    empty = {vid: RxBatch(k=0, vid=vid) for vid in cores}
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(sc.ticks):
        world.truth()
        cmds = {}
        for vid, core in cores.items():
            res = core.step(k, world.measure(vid), empty[vid].packets)
            cmds[vid] = res.tau
        world.step(cmds)
    return (time.perf_counter() - t0) / sc.ticks, (time.process_time() - c0) / sc.ticks


def fleet_run(scenario: str, duration: float | None, out: Path) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "run", scenario, "--controller", "flc", "--out", str(out)]
    if duration:
        cmd += ["--duration", str(duration)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"fleet run failed: {res.stderr.strip()}")
    return json.loads((out / "metrics.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="1b")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None)
    args = ap.parse_args()
    sc = load_scenario(args.scenario, duration_s=args.duration, controller="flc")
    fleet_ms, base_ms, base_cpu_ms, rtf = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            m = fleet_run(args.scenario, args.duration, Path(tmp) / f"r{i}")
            fleet_ms.append(m["wall_per_tick_ms"])
            rtf.append(m["realtime_factor"])
            w, c = in_process(sc)
            base_ms.append(1e3 * w)
            base_cpu_ms.append(1e3 * c)
    med = statistics.median
    result = {
        "scenario": args.scenario,
        "ticks": sc.ticks,
        "repeats": args.repeats,
        "fleet_wall_per_tick_ms_median": med(fleet_ms),
        "baseline_wall_per_tick_ms_median": med(base_ms),
        "baseline_cpu_per_tick_ms_median": med(base_cpu_ms),
        "overhead_per_tick_ms_median": med(f - b for f, b in zip(fleet_ms, base_ms, strict=True)),
        "ratio_fleet_to_baseline": med(fleet_ms) / med(base_ms),
        "realtime_factor_median": med(rtf),
        "fleet_wall_per_tick_ms": fleet_ms,
        "baseline_wall_per_tick_ms": base_ms,
    }
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "lockstep.json").write_text(json.dumps(result, indent=2) + "\n")
    for key, value in result.items():
        if not isinstance(value, list):
            print(f"{key:36s} {value:.4g}" if isinstance(value, float) else f"{key:36s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
