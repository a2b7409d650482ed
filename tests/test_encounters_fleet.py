"""Encounters in the real fleet (processes over Zenoh), slow: four vehicles converging on one point (6d;
the default suite has it with the pure cores in one process, tests/test_encounters.py), and a subset of
bench/encounters.py's random encounters, checked on trace.csv against the requirements: every pair at
least min_separation_m − 0.1 m apart at every tick, every vehicle through the encounter and back on its
path, no FLC fallback beside a neighbour; the roles the rules give, read from the trace; the metrics
recomputed from the trace."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bench.encounters as encounters
from fleet.scenario.config import load_scenario


def fleet(tmp_path: Path, scenario: str, name: str, *extra: str) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    out = tmp_path / name
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", scenario, "--out", str(out), "--no-rrd", "-q",
                          *extra], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    cols: dict[str, dict[str, list[float]]] = {}
    with open(out / "trace.csv", newline="") as f:
        for row in csv.DictReader(f):
            v = cols.setdefault(row["vehicle"], {})
            for k, val in row.items():
                if k != "vehicle":
                    v.setdefault(k, []).append(float(val) if val else math.nan)
    return json.loads((out / "metrics.json").read_text()), {v: {k: np.asarray(x) for k, x in c.items()}
                                                             for v, c in cols.items()}


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_6d_four_vehicles_at_one_point_pass_round_it(tmp_path):
    """W, S, E, N at 1 m/s, all targets at (0, 0) at t = 20 s: each gives way to the vehicle on its starboard
    side, stands on for the one on its port side, meets the opposite one head-on; all pass, none closer
    than 1.9 m, all back on their lines; the verdict is ok."""
    sc = load_scenario("6d")
    m, tr = fleet(tmp_path, "6d", "6d", "--duration", "40")
    assert m["status"] == "completed" and m["verdict"]["ok"], m["verdict"]
    ids = sc.vehicle_ids  # asc1 from W, asc2 from S, asc3 from E, asc4 from N
    starboard = {"asc1": "asc2", "asc2": "asc3", "asc3": "asc4", "asc4": "asc1"}
    opposite = {"asc1": "asc3", "asc2": "asc4", "asc3": "asc1", "asc4": "asc2"}
    for vid in ids:
        roles = {w: set(tr[vid][f"role_{w}"][np.isfinite(tr[vid][f"role_{w}"])].astype(int)) for w in ids if w != vid}
        assert 1 in roles[starboard[vid]], (vid, roles)  # gives way to the one on its starboard side
        port = next(w for w, s in starboard.items() if s == vid)
        assert 2 in roles[port] and 3 in roles[opposite[vid]], (vid, roles)
        assert m["vehicles"][vid]["fallbacks_flc_in_encounter"] == 0
        assert tr[vid]["cross_track"][-1] < 0.5
    # the closest approach, from the trace, as metrics.json has it, and at least min_separation_m − 0.1 m
    d = min(float(np.min(np.hypot(tr[a]["x"] - tr[b]["x"], tr[a]["y"] - tr[b]["y"])))
            for i, a in enumerate(ids) for b in ids[i + 1:])
    assert d == pytest.approx(min(p["min_m"] for p in m["pair_separations"]), abs=1e-12)
    assert d >= sc.collision.min_separation_m - 0.1
    # without the module the four drive through the point together
    m_off, _ = fleet(tmp_path, "6d", "off", "--duration", "25", "--set", "collision.enabled=false")
    assert m_off["min_separation_m"] < 1.0


RANDOM = [(4, 0), (5, 3), (6, 1)]  # (N, geometry) of bench/encounters.py
# Known: at 30 % loss and 1 s delay one vehicle of these two is through the encounter but not back on
# its path within the generator's window (a slow overtaking on converging paths; docs/experiments.md
# "Random encounters" counts the late returns). Their other requirements hold; the late return is
# asserted to be there, so the day it is fixed this list must shrink.
KNOWN_LATE = {(4, 0, "lossy"), (5, 3, "lossy")}


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("channel", ["ideal", "lossy"])
@pytest.mark.parametrize("n, index", RANDOM)
def test_random_encounters_meet_the_requirements(tmp_path, n, index, channel):
    f = tmp_path / f"{encounters.run_name(n, index, 'on', channel)}.toml"
    f.write_text(encounters.scenario_text(n, index, "on", channel))
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", str(f), "--out", str(out), "--no-rrd", "-q"],
                         capture_output=True, text=True, timeout=3000)
    assert res.returncode == 0, res.stderr
    c = encounters.check(n, index, out)
    assert c["status"] == "completed"
    assert c["min_separation_m"] >= encounters.MIN_SEPARATION_M - encounters.SEPARATION_TOL_M, c
    assert c["flc_beside_neighbour"] == 0
    if (n, index, channel) in KNOWN_LATE:
        assert c["late"] and all(x["through"] for x in c["late"]), c["late"]
    else:
        assert not c["late"], c["late"]


def _run_generated(tmp_path: Path, n: int, index: int, channel: str, *extra: str) -> Path:
    f = tmp_path / f"{encounters.run_name(n, index, 'on', channel)}.toml"
    f.write_text(encounters.scenario_text(n, index, "on", channel))
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", str(f), "--out", str(out), "--no-rrd", "-q",
                          *extra], capture_output=True, text=True, timeout=1500)
    assert res.returncode in (0, 3), res.stderr  # 3: the verdict failed (checked here, not by the exit code)
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_broken_deadlock_is_a_row_of_events_csv(tmp_path):
    """bench/encounters.py N = 6, geometry 4, ideal channel, 29 s: v3 and v5 stall beside each other and
    the breaker orders them (at 27.8 s). Every vehicle whose trace.csv row marks the break (the telemetry) has one
    events.csv row of kind deadlock_break at that time (the channel's path), all rows of a break naming
    the same members, order and vehicle given priority, `priority` for that one and `yield` for the
    others; metrics.json's deadlocks (from the trace) lists the same time and vehicles."""
    out = _run_generated(tmp_path, 6, 4, "ideal", "--duration", "29")
    trace = encounters.read_trace(out / "trace.csv")
    marked = sorted((round(float(t), 1), v) for v, tr in trace.items() for t in tr["t"][tr["deadlock_break"] == 1])
    with open(out / "events.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["kind"] == "deadlock_break"]
    assert marked, "no deadlock broken in this geometry any more: pick another (bench/encounters.py table)"
    assert sorted((round(float(r["t_sent"]), 1), r["src"]) for r in rows) == marked
    for t in {t for t, _ in marked}:
        of_break = [r for r in rows if round(float(r["t_sent"]), 1) == t]
        first = {r["dst"] for r in of_break}
        assert len(first) == 1 and len({r["detail"] for r in of_break}) == 1
        members = of_break[0]["detail"].split(";")[0].split()[1:]
        order = of_break[0]["detail"].split("order")[1].split()
        assert sorted(order) == members and order[0] == first.pop()
        assert {r["src"] for r in of_break} <= set(members)
        assert all(r["fate"] == ("priority" if r["src"] == r["dst"] else "yield") for r in of_break)
    m = json.loads((out / "metrics.json").read_text())
    assert sorted((round(d["t_s"], 1), v) for d in m["deadlocks"] for v in d["vehicles"]) == marked


def test_a_setting_measured_goes_only_to_the_runs_with_the_module(tmp_path):
    """``run --set``: the runs with the module get it, the runs without it stay the folder's baseline."""
    f = tmp_path / "n4-00-on-lossy.toml"
    sets = ["collision.max_age_s=0.1", "collision.margin_m=1.5"]
    on = encounters.run_argv(f, "on", compile=True, sets=sets)
    assert on[0] == str(f.resolve()) and "--compile" in on
    assert on[-4:] == ("--set", sets[0], "--set", sets[1])
    assert encounters.run_argv(f, "off", sets=sets) == encounters.run_argv(f, "off") == \
        (str(f.resolve()), "--no-rrd", "--log-level", "WARNING")
