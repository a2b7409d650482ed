"""Collision avoidance in the real fleet (processes over Zenoh): the trajectory packets cross the
channel process, and the separation the vehicles keep is measured on the world's true positions.

Slow (each run is a fleet of 2–3 L-MPC vehicles): 6a once with and once without the module, 6b twice
with a lossy, delayed channel for determinism."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from fleet.scenario.config import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def run(tmp_path, scenario: str, name: str, *extra: str) -> tuple[dict, list[dict]]:
    out = tmp_path / name
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", scenario, "--out", str(out), "--no-rrd", *extra],
                         capture_output=True, text=True, timeout=500)
    assert res.returncode == 0, res.stderr
    with open(out / "events.csv") as f:
        events = list(csv.DictReader(f))
    return json.loads((out / "metrics.json").read_text()), events


def test_6a_crossing_keeps_the_separation_only_with_the_module(tmp_path):
    d_min = load_scenario("6a").collision.min_separation_m
    on, events = run(tmp_path, "6a", "on", "--duration", "24")  # the targets meet at t = 20 s
    off, _ = run(tmp_path, "6a", "off", "--duration", "24", "--set", "collision.enabled=false")
    assert on["status"] == off["status"] == "completed"
    assert on["min_separation_m"] >= d_min - 0.1 and on["min_separation_pair"] == ["asc1", "asc2"]
    assert off["min_separation_m"] < 1.0 and 18.0 <= off["min_separation_t_s"] <= 22.0
    # the trajectory packets went through the channel: one fate per packet and receiver, counted
    traj = [e for e in events if e["kind"] == "trajectory"]
    assert len(traj) == on["trajectory_packets_sent"] > 0
    assert on["trajectory_bytes_sent"] == (16 + 2 * 10) * on["trajectory_packets_sent"]
    assert "trajectory_packets_sent" not in off and all(e["kind"] == "gamma" for e in events if e not in traj)
    for vid in ("asc1", "asc2"):
        assert on["vehicles"][vid]["trajectory_packets_received"] > 0
        assert on["vehicles"][vid]["progress_ratio"] == pytest.approx(1.0, abs=0.05)


def test_6b_over_a_lossy_delayed_channel_is_reproducible_and_separated(tmp_path):
    """Bunched start (pairwise 2.5 m) at 30 % loss and 1 s delay: same seed ⇒ byte-identical trace.csv
    and events.csv, both packet kinds with losses, and the separation kept (the closest approaches
    of 6b come in its first seconds)."""
    lossy = ("--duration", "10", "--set", "channel.loss_probability=0.3", "--set", "channel.extra_delay_s=1.0")
    outs, metrics = [], []
    for name in ("a", "b"):
        m, events = run(tmp_path, "6b", name, *lossy)
        metrics.append(m)
        outs.append(((tmp_path / name / "trace.csv").read_bytes(), (tmp_path / name / "events.csv").read_bytes()))
    assert outs[0] == outs[1]
    kinds = {(e["kind"], e["fate"]) for e in events}
    assert {("trajectory", "lost"), ("trajectory", "delivered"), ("gamma", "delivered")} <= kinds
    assert metrics[0]["min_separation_m"] >= load_scenario("6b").collision.min_separation_m - 0.1
