"""The pipelined tick (``python -m world --pipelined``): each plant steps as soon as its command is
in and its next measurement goes out at once. Checked against the barrier it replaces: the pure
world stepped plant by plant in any order against ``World.step``, and real fleets (OS processes over
Zenoh) run both ways with faults, byte for byte."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fleet.scenario.config import load_scenario
from world.sim import World


def _cmds(sc, k: int) -> dict[str, tuple[float, float]]:
    """A different command per vehicle and tick (deterministic)."""
    return {v.id: (10.0 + 5.0 * i + 0.1 * k, (-1.0) ** (i + k) * 0.5) for i, v in enumerate(sc.vehicles)}


def test_stepping_plant_by_plant_in_any_order_is_the_barrier_step():
    sc = load_scenario("6d")  # four vehicles, sensor noise, obstacles' clearance kept per vehicle
    barrier, ahead = World(sc), World(sc)
    ahead.lost.add(sc.vehicles[1].id)  # a lost plant: zero thrust, whoever steps it
    barrier.lost.add(sc.vehicles[1].id)
    ids = [v.id for v in sc.vehicles]
    for k in range(60):
        cmds = _cmds(sc, k)
        barrier.step(cmds)
        meas_b = {vid: barrier.measure(vid) for vid in ids}
        # the commands come back in a changing order; one plant is left for the end of the tick
        order = ids[k % len(ids):] + ids[:k % len(ids)]
        early = order[:-1]
        meas_a = {}
        for vid in early:
            ahead.step_vehicle(vid, cmds[vid])
            meas_a[vid] = ahead.measure(vid, k + 1)
        ahead.step(cmds, done=set(early))
        meas_a[order[-1]] = ahead.measure(order[-1])
        for vid in ids:
            np.testing.assert_array_equal(ahead.plants[vid].eta, barrier.plants[vid].eta)
            np.testing.assert_array_equal(ahead.plants[vid].nu_r, barrier.plants[vid].nu_r)
            assert meas_a[vid] == meas_b[vid]  # same tick, same noise draw
        assert ahead.truth() == barrier.truth()
    assert ahead.min_clearance == barrier.min_clearance and ahead.penetration_ticks == barrier.penetration_ticks


def test_a_non_finite_plant_is_named_the_same_way():
    sc = load_scenario("3a")
    w = World(sc)
    vid = sc.vehicles[2].id
    w.plants[vid]._s = (float("nan"), *w.plants[vid]._s[1:])
    assert w.non_finite_state(vid) == "x=nan"
    assert w.non_finite() == (vid, "x=nan")
    assert all(w.non_finite_state(v.id) is None for v in sc.vehicles if v.id != vid)


FAULTS = ('faults.events=[{at_s=6.0, vehicle="auv2", kind="crash"}, '
          '{at_s=3.0, vehicle="asc1", kind="freeze", duration_s=2.0}, '
          '{at_s=4.0, vehicle="auv1", kind="sensor_dropout", duration_s=1.5}]')


def _run(out: Path, pipelined: bool) -> dict:
    env = dict(os.environ)
    env["CPF_WORLD_PIPELINED"] = "1" if pipelined else "0"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "run", "3a", "--out", str(out), "--duration", "12",
                          "--no-rrd", "--set", 'vehicles.*.controller="flc"', "--set", FAULTS],
                         capture_output=True, text=True, timeout=240, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.full
@pytest.mark.timeout(300)
def test_the_pipelined_tick_writes_the_barriers_trace(tmp_path):
    """3a (three vehicles, consensus over the channel) with a scheduled crash, a freeze and a
    sensor dropout: the pipelined world's run is the barrier's byte for byte, and no command was
    taken for forged (a vehicle answering its early Meas before the world's tick moved on)."""
    a = _run(tmp_path / "pipelined", True)
    b = _run(tmp_path / "barrier", False)
    for name in ("trace.csv", "events.csv"):
        assert (tmp_path / "pipelined" / name).read_bytes() == (tmp_path / "barrier" / name).read_bytes(), name
    assert a["status"] == b["status"] == "completed"
    assert a["forged_messages"] == 0 and a["malformed_messages"] == 0
    assert a["degraded"] == ["auv2"] and a["vehicles"]["auv2"]["lost_at_s"] == 6.0
    # the pipelined world did step ahead: most plants of most ticks (all but the last of each tick
    # can; 3 vehicles, 240 ticks, 2 after the crash), the barrier's never
    assert a["plants_stepped_ahead"] > 240 and "plants_stepped_ahead" not in b
