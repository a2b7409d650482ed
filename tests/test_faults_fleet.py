"""Faults in the real fleet (world, channel, vehicles, recorder as processes over Zenoh): a scheduled
crash, each other scheduled fault, kill -9 of a vehicle, abort mode, --restart-lost, and 5-lost."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from procs import processes_mentioning, wait_for

pytestmark = pytest.mark.timeout(300)

EPS = 0.01  # 3a's ETC threshold ε
# 3a shortened (as tests/test_coop_fleet.py): one common speed, FLC; heartbeats and a neighbour timeout
FAST = ("--no-rrd", "--set", "vehicles.*.speed.gamma_rate=[0.03, 0.03]", "--set", 'vehicles.*.controller="flc"',
        "--set", "cooperation.max_silence_s=3.0", "--set", "cooperation.neighbour_timeout_s=8.0")


def events_arg(*events: dict) -> tuple[str, str]:
    body = ", ".join("{" + ", ".join(f"{k}={json.dumps(v)}" for k, v in e.items()) + "}" for e in events)
    return "--set", f"faults.events=[{body}]"


def run(out: Path, duration: float, *extra: str, timeout: float = 250) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", "run", "3a", "--out", str(out), "--duration",
                           str(duration), "-q", *FAST, *extra], capture_output=True, text=True, timeout=timeout)


def load(out: Path) -> tuple[dict, list[dict], list[dict]]:
    with open(out / "trace.csv") as f:
        trace = list(csv.DictReader(f))
    with open(out / "events.csv") as f:
        events = list(csv.DictReader(f))
    return json.loads((out / "metrics.json").read_text()), trace, events


def of(trace: list[dict], vid: str) -> list[dict]:
    return [r for r in trace if r["vehicle"] == vid]


def disagreement(trace: list[dict], vids: list[str]) -> list[float]:
    """max − min of γ_i − s_i over ``vids`` at every row tick (from the trace, not from metrics.json)."""
    by_k: dict[str, list[float]] = {}
    for r in trace:
        if r["vehicle"] in vids and r["gamma"]:
            by_k.setdefault(r["k"], []).append(float(r["gamma"]) - float(r["gamma_offset"] or 0.0))
    return [max(th) - min(th) for _, th in sorted(by_k.items(), key=lambda kv: int(kv[0])) if len(th) == len(vids)]


# -- a scheduled crash ------------------------------------------------------------------------------
@pytest.mark.full
def test_scheduled_crash_is_reproducible_flagged_and_the_others_keep_formation(tmp_path):
    crash = events_arg({"at_s": 15.0, "vehicle": "auv2", "kind": "crash"})
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        res = run(out, 40, *crash)
        assert res.returncode == 0, res.stderr
    assert (outs[0] / "trace.csv").read_bytes() == (outs[1] / "trace.csv").read_bytes()
    assert (outs[0] / "events.csv").read_bytes() == (outs[1] / "events.csv").read_bytes()
    m, trace, events = load(outs[0])
    assert m["status"] == "completed" and m["degraded"] == ["auv2"] and m["components"] == [["asc1", "auv1"]]
    assert m["vehicles"]["auv2"]["lost_at_s"] == 15.0 and "auv2" in m["verdict"]["lost"]
    assert m["launcher"]["processes"]["vehicle-auv2"] == 3  # the scheduled crash's exit code
    # the lost plant stays in the trace, flagged from the crash tick: true state only, no command
    a2 = of(trace, "auv2")
    assert [r["lost"] for r in a2] == ["1" if float(r["t"]) >= 15.0 - 1e-9 else "0" for r in a2]
    held = [r for r in a2 if r["lost"] == "1"]
    assert held and all(r["x"] and r["y"] and not r["gamma"] and not r["tau_u"] for r in held)
    assert held[-1]["t"] == of(trace, "auv1")[-1]["t"]  # to the end of the run
    # it coasts to a stop: zero thrust, the surge speed decays (no current in 3a)
    assert float(held[-1]["u"]) < 0.5 * float(held[0]["u"])
    # the channel delivers nothing to or from it from the crash tick on
    late = [e for e in events if "auv2" in (e["src"], e["dst"]) and e["fate"] == "delivered"
            and float(e["t_delivered"]) >= 15.0 - 1e-9]
    assert late == []
    assert any(e["detail"] == "receiver auv2 lost" for e in events)
    # the others drop it after the timeout (8 s after its last packet reached them) and agree
    for vid in ("auv1", "asc1"):
        rows = of(trace, vid)
        gone = [float(r["t"]) for r in rows if r["gamma_hat_auv2"] == "nan" and float(r["t"]) > 15.0]
        assert gone and 15.0 < gone[0] <= 15.0 + 8.0 + 0.2
    err = disagreement(trace, ["auv1", "asc1"])
    tail = err[-len(err) // 10:]
    assert max(tail) <= 2 * EPS
    assert m["verdict"]["ok"], m["verdict"]


# -- every vehicle lost: an empty fleet never passes ------------------------------------------------------
@pytest.mark.slow  # three fleets (tests/test_verdict.py: the rule on its own, every case)
def test_losing_every_vehicle_fails_the_verdict_whatever_the_timing(tmp_path):
    """Every vehicle's scheduled crash at 3 s of 6: the run completes (the world goes on with the held
    plants), the verdict fails naming the empty fleet (--strict: exit 3), twice the same bytes and
    the same outcome, and no row at t = duration (Truth(K), the final state, is no outer-loop step)."""
    crash = events_arg(*({"at_s": 3.0, "vehicle": v, "kind": "crash"} for v in ("asc1", "auv1", "auv2")))
    outs = [tmp_path / "a", tmp_path / "b"]
    results = [run(out, 6, *crash, "--strict") for out in outs]
    assert [r.returncode for r in results] == [3, 3], [r.stderr for r in results]
    assert (outs[0] / "trace.csv").read_bytes() == (outs[1] / "trace.csv").read_bytes()
    m, trace, _ = load(outs[0])
    assert m["status"] == "completed" and m["degraded"] == ["asc1", "auv1", "auv2"]
    assert m["verdict"]["ok"] is False
    assert "no vehicle left: auv1, asc1, auv2 lost (at least 1 needed: faults.min_vehicles)" in m["verdict"]["failures"]
    assert max(int(r["k"]) for r in trace) < m["ticks"] == 120
    assert {v: m["launcher"]["processes"][f"vehicle-{v}"] for v in ("asc1", "auv1", "auv2")} == dict.fromkeys(
        ("asc1", "auv1", "auv2"), 3)
    # fewer than faults.min_vehicles left fails too: one of three lost, all three required
    out = tmp_path / "min"
    res = run(out, 6, *events_arg({"at_s": 3.0, "vehicle": "auv2", "kind": "crash"}), "--set", "faults.min_vehicles=3")
    m, _, _ = load(out)
    assert res.returncode == 0 and m["verdict"]["ok"] is False  # without --strict a failed verdict exits 0
    want = "2 of 3 vehicles left (auv1, asc1; auv2 lost), fewer than faults.min_vehicles = 3"
    assert want in m["verdict"]["failures"]


# -- the other scheduled faults, in one run (one vehicle each) ------------------------------------
@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "run"
    res = run(out, 40, *events_arg(
        {"at_s": 10.0, "vehicle": "auv1", "kind": "modem_silent", "duration_s": 10.0},
        {"at_s": 12.0, "vehicle": "asc1", "kind": "freeze", "duration_s": 2.0},
        {"at_s": 10.0, "vehicle": "auv2", "kind": "sensor_dropout", "duration_s": 6.0}))
    assert res.returncode == 0, res.stderr
    return load(out)


@pytest.mark.full
def test_modem_silent_sends_and_hears_nothing_in_its_window(faulty):
    m, _, events = faulty
    sent = sorted({float(e["t_sent"]) for e in events if e["src"] == "auv1"})
    assert not [t for t in sent if 10.0 - 1e-9 <= t < 20.0 - 1e-9]
    assert [t for t in sent if t < 10.0] and [t for t in sent if t >= 20.0]  # before and after it talks
    heard = [e for e in events if e["dst"] == "auv1" and e["fate"] == "delivered"
             and 10.0 - 1e-9 <= float(e["t_delivered"]) < 20.0 - 1e-9]
    assert heard == []
    assert any(e["detail"] == "receiver auv1 modem silent" for e in events)
    assert m["status"] == "completed" and "degraded" not in m


def test_freeze_holds_the_last_command(faulty):
    _, trace, _ = faulty
    rows = of(trace, "asc1")
    window = [r for r in rows if 12.0 - 1e-9 <= float(r["t"]) < 14.0 - 1e-9]
    assert len(window) == 10
    taus = {(r["tau_u"], r["tau_r"]) for r in window}
    assert len(taus) == 1  # one command, held
    tau_u, tau_r = (float(x) for x in taus.pop())
    # the actuators apply it (3a: no slew limit; saturation at ±100): the rows after the first
    for r in window[1:]:
        assert float(r["tau_u_applied"]) == pytest.approx(max(-100.0, min(100.0, tau_u)), abs=1e-9)
        assert float(r["tau_r_applied"]) == pytest.approx(max(-100.0, min(100.0, tau_r)), abs=1e-9)
    after = [r for r in rows if 14.0 - 1e-9 <= float(r["t"]) < 16.0]
    assert len({(r["tau_u"], r["tau_r"]) for r in after}) > 1  # the controller acts again


def test_sensor_dropout_dead_reckons_then_recovers(faulty):
    m, trace, _ = faulty
    rows = of(trace, "auv2")

    def err(r: dict) -> float:
        return math.hypot(float(r["x_hat"]) - float(r["x"]), float(r["y_hat"]) - float(r["y"]))

    before = [r for r in rows if float(r["t"]) < 10.0 - 1e-9]
    window = [r for r in rows if 10.0 - 1e-9 <= float(r["t"]) < 16.0 - 1e-9]
    after = [r for r in rows if float(r["t"]) >= 16.0 - 1e-9]
    assert all(r["x_meas"] == "nan" and r["y_meas"] == "nan" for r in window)
    assert all(r["x_meas"] != "nan" for r in before + after)
    assert max(err(r) for r in before) == 0.0  # 3a: exact fixes, no MHE: the estimate is the fix
    assert err(window[-1]) > 1e-3 and err(window[-1]) > err(window[1])  # it drifts (the sway is unseen)
    assert max(err(r) for r in after) == 0.0  # the first fix ends it
    assert m["vehicles"]["auv2"]["cross_track_max_last_10pct_m"] < 0.5


# -- losses that are not scheduled, abort mode, a restart -----------------------------------------
@pytest.mark.full
def test_kill_9_of_a_vehicle_is_survived(tmp_path):
    out = tmp_path / "kill"
    duration = 20.0  # at --realtime 2: 10 s of wall; the kill comes ~4 s of simulated time in (60 rows)
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", "3a", "--out", str(out), "--duration",
                             str(duration), "-q", *FAST, "--realtime", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "trace.csv").is_file() and len((out / "trace.csv").read_text().splitlines()) > 60,
                 90, "the run to start")
        marker = b"\0--id\0auv2\0"
        pid = wait_for(lambda: [p for p in processes_mentioning(str(out))
                                if marker in Path(f"/proc/{p}/cmdline").read_bytes()], 10, "auv2")[0]
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    m, trace, _ = load(out)
    assert m["status"] == "completed" and m["degraded"] == ["auv2"]
    lost_at = m["vehicles"]["auv2"]["lost_at_s"]
    assert 0.0 < lost_at < duration and m["launcher"]["processes"]["vehicle-auv2"] == -9
    # consistent: flagged from the tick the world noticed, to the end
    a2 = of(trace, "auv2")
    assert [r["lost"] for r in a2] == ["1" if float(r["t"]) >= lost_at - 1e-9 else "0" for r in a2]
    assert of(trace, "auv1")[-1]["t"] == a2[-1]["t"]
    assert wait_for(lambda: not processes_mentioning(str(out)), 10, "no orphans") is True


def test_abort_mode_ends_the_run_at_the_loss(tmp_path):
    out = tmp_path / "abort"
    res = run(out, 30, *events_arg({"at_s": 5.0, "vehicle": "auv2", "kind": "crash"}),
              "--set", 'faults.on_vehicle_loss="abort"')
    assert res.returncode == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted" and "auv2" in m["reason"] and m["ticks"] == 100
    assert not processes_mentioning(str(out))


@pytest.mark.full
def test_restart_lost_brings_the_vehicle_back_to_its_path(tmp_path):
    out = tmp_path / "restart"
    # the restart takes wall time (a new process), so the rejoin tick depends on the machine's load;
    # the rejoined target takes γ from its neighbours, far ahead: the vehicle chases it across the circle
    res = run(out, 150, *events_arg({"at_s": 8.0, "vehicle": "auv2", "kind": "crash"}), "--restart-lost")
    assert res.returncode == 0, res.stderr
    m, trace, _ = load(out)
    v = m["vehicles"]["auv2"]
    assert v["lost_at_s"] == 8.0 and 8.0 < v["rejoined_at_s"] < 80.0
    assert m["launcher"]["processes"]["vehicle-auv2"] == 3 and m["launcher"]["processes"]["vehicle-auv2-rejoin"] == 0
    a2 = of(trace, "auv2")
    back = [r for r in a2 if float(r["t"]) >= v["rejoined_at_s"] - 1e-9]
    assert back and all(r["lost"] == "0" and r["gamma"] for r in back)
    assert all(r["lost"] == "1" for r in a2 if 8.0 - 1e-9 <= float(r["t"]) < v["rejoined_at_s"] - 1e-9)
    # its γ from its neighbours' packets, at the first it hears (a heartbeat comes within max_silence_s):
    # there θ_i = γ_i − s_i is the others' mean θ̄ (their γ̂ by (5.8), each within ε of the truth by ETC)
    first = next(r for r in back if r["gamma_offset"])  # the consensus runs again
    assert float(first["t"]) - v["rejoined_at_s"] <= 3.0 + 1.0
    others = [r for r in trace if r["k"] == first["k"] and r["vehicle"] != "auv2"]
    theta = [float(r["gamma"]) - float(r["gamma_offset"]) for r in others]
    assert abs(float(first["gamma"]) - float(first["gamma_offset"]) - sum(theta) / 2) < 2 * EPS
    xt = [float(r["cross_track"]) for r in back]
    assert max(xt[-len(xt) // 10:]) < 0.5  # on its path again
    assert not [f for f in m["verdict"]["failures"] if "auv2: not on its path" in f]
    assert "then rejoined" in m["verdict"]["notes"][0]


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_5_lost_the_other_two_keep_their_formation_to_the_end(tmp_path):
    out = tmp_path / "5-lost"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", "5-lost", "--out", str(out), "--no-rrd", "-q"],
                         capture_output=True, text=True, timeout=1700)
    assert res.returncode == 0, res.stderr
    m, trace, _ = load(out)
    assert m["degraded"] == ["auv3"] and m["vehicles"]["auv3"]["lost_at_s"] == 120.0
    err = disagreement(trace, ["auv1", "auv2"])
    assert sum(err[-len(err) // 10:]) / len(err[-len(err) // 10:]) <= 2 * EPS
    for vid in ("auv1", "auv2"):
        xt = [float(r["cross_track"]) for r in of(trace, vid)]
        assert max(xt[-len(xt) // 10:]) < 0.5
    assert m["verdict"]["ok"], m["verdict"]
