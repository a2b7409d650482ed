"""Lockstep overhead per tick: whole fleet runs (real processes over Zenoh) against the same
computation in one process without a bus, measured in the same invocation.

    python bench/bench_lockstep.py [--scenario 1b] [--repeats 5] [--duration S] [--decompose]

For each repeat it runs ``fleet run`` (FLC, recorder on, run.rrd written) and reads the world's
lockstep wall time per tick from metrics.json; the baseline steps the same World and VehicleCore
objects directly (pure cores, no messages). Overhead per tick = fleet − baseline. Reports medians
(and the CPU time of the baseline), writes bench/results/lockstep.json.

``--decompose`` runs one more fleet with ``CPF_TICK_TRACE`` (fleet/bus/session.py ``TickTrace``)
and splits the tick into its segments — the world's work, each message's put and transit (put →
the receiver's callback), the callback, the receiver's wake-up, the vehicle's step — as medians
over ticks 100 … K−5 (CLOCK_MONOTONIC, shared by the processes). With several vehicles: the first
vehicle's messages, and the world's first Meas put and first Cmd in of each tick (so the world's
wait includes the other vehicles'); with modems also how much later than Meas(k) the vehicle's
RxBatch(k) is filed.
"""

from __future__ import annotations

import argparse
import json
import os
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


# (segment, from event, to event, tick offset of the "to" event): they chain around one tick
SEGMENTS = [
    ("world: measure + encode Meas", "world_top", "meas_put", 0),
    ("world: Meas put()", "meas_put", "meas_put_done", 0),
    ("Meas transit (put -> vehicle's callback)", "meas_put", "meas_in", 0),
    ("vehicle's callback: decode + file", "meas_in", "meas_filed", 0),
    ("vehicle: its RxBatch (with modems), its wake-up", "meas_filed", "vehicle_woke", 0),
    ("vehicle: step + encode Cmd", "vehicle_woke", "cmd_put", 0),
    ("vehicle: Cmd put()", "cmd_put", "cmd_put_done", 0),
    ("Cmd transit (put -> world's callback)", "cmd_put", "cmd_in", 0),
    ("world's callback: decode + file", "cmd_in", "cmd_filed", 0),
    ("world: the other vehicles' Cmd, its wake-up", "cmd_filed", "world_woke", 0),
    ("world: pop, plant step, Truth, next tick", "world_woke", "world_top", 1),
]


def read_trace(path: Path) -> dict[tuple[str, int], float]:
    out: dict[tuple[str, int], float] = {}
    with open(path, encoding="utf-8") as f:
        next(f)
        for line in f:
            event, k, t = line.rstrip("\n").split(",")
            out.setdefault((event, int(k)), float(t))  # the first of an event at a tick (one vehicle)
    return out


def decompose(scenario: str, duration: float | None, out: Path) -> dict[str, float]:
    """Median ms of each segment of :data:`SEGMENTS` and of the whole tick, from a traced fleet run."""
    trace_dir = out / "tick-trace"
    trace_dir.mkdir(parents=True)
    os.environ["CPF_TICK_TRACE"] = str(trace_dir)
    try:
        fleet_run(scenario, duration, out / "run")
    finally:
        del os.environ["CPF_TICK_TRACE"]
    world = read_trace(trace_dir / "world.csv")
    vehicle = read_trace(sorted(trace_dir.glob("vehicle-*.csv"))[0])
    ev = {**world, **vehicle}
    last = max(k for (e, k) in world if e == "world_top")
    ticks = range(min(100, last // 4), last - 5)  # past the start-up transient, before the shutdown
    if len(ticks) < 10:
        raise SystemExit(f"--decompose needs a run of at least ~40 ticks (this one had {last + 1})")
    res = {}
    for name, a, b, dk in SEGMENTS:
        d = [ev[(b, k + dk)] - ev[(a, k)] for k in ticks if (a, k) in ev and (b, k + dk) in ev]
        res[name] = 1e3 * statistics.median(d)
    rx = [vehicle[("rx_filed", k)] - vehicle[("meas_filed", k)] for k in ticks
          if ("rx_filed", k) in vehicle and ("meas_filed", k) in vehicle]
    if rx:  # a run with modems: the vehicle waits for RxBatch(k) too (> 0: the channel's path is the later)
        res["RxBatch filed after Meas (vehicle)"] = 1e3 * statistics.median(rx)
    res["tick (world_top -> world_top)"] = 1e3 * statistics.median(
        ev[("world_top", k + 1)] - ev[("world_top", k)] for k in ticks)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="1b")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--decompose", action="store_true", help="one more run, its tick split into segments")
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
    if args.decompose:
        with tempfile.TemporaryDirectory() as tmp:
            result["decomposed_ms_median"] = decompose(args.scenario, args.duration, Path(tmp))
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "lockstep.json").write_text(json.dumps(result, indent=2) + "\n")
    for key, value in result.items():
        if isinstance(value, dict):
            for name, ms in value.items():
                print(f"  {name:44s} {ms:.3f} ms")
        elif not isinstance(value, list):
            print(f"{key:36s} {value:.4g}" if isinstance(value, float) else f"{key:36s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
