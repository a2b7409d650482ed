"""Cooperation in the real fleet: three vehicle processes agree on γ through the channel process."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(300)

# 3a shortened: one constant common speed (0.03 rad/s: ≤ 1.2 m/s on every circle), FLC, one minute
FAST = ("--duration", "60", "--set", "vehicles.*.speed.gamma_rate=[0.03, 0.03]",
        "--set", "vehicles.*.controller=\"flc\"")


def run(tmp_path, name: str, *extra: str) -> tuple[dict, list[dict]]:
    out = tmp_path / name
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", "3a", "--out", str(out), "--no-rrd", *FAST,
                          *extra], capture_output=True, text=True, timeout=250)
    assert res.returncode == 0, res.stderr
    with open(out / "events.csv") as f:
        events = list(csv.DictReader(f))
    return json.loads((out / "metrics.json").read_text()), events


# the minute is the mission of these runs: the verdict judges its end (on the paths, agreement), as
# it would the scenario's 270 s (a shorter run is otherwise judged on what it can show)
MINUTE = ("--duration", "60", "--set", "scenario.mission_s=60")


def run_3a_flc(out, *extra: str) -> subprocess.CompletedProcess:
    """3a as it is (ū_r 0.020 rad/s until γ = π) with FLC for a minute."""
    return subprocess.run([sys.executable, "-m", "fleet.cli", "run", "3a", "--out", str(out), *MINUTE,
                           "--controller", "flc", "--no-rrd", *extra], capture_output=True, text=True, timeout=250)


@pytest.fixture(scope="module")
def flc_3a(tmp_path_factory):
    """One minute of 3a with FLC, event-triggered (the scenario's mode): the ETC run of
    test_event_triggered_… and the counter-clockwise run test_clockwise_… mirrors."""
    out = tmp_path_factory.mktemp("3a") / "3a"
    res = run_3a_flc(out)
    assert res.returncode == 0, res.stderr
    with open(out / "events.csv") as f:
        events = list(csv.DictReader(f))
    return out, res, json.loads((out / "metrics.json").read_text()), events


def test_event_triggered_agreement_with_fewer_messages_than_periodic(flc_3a, tmp_path):
    _, _, etc, events = flc_3a
    res = run_3a_flc(tmp_path / "periodic", "--set", 'cooperation.mode="continuous"')
    assert res.returncode == 0, res.stderr
    per = json.loads((tmp_path / "periodic" / "metrics.json").read_text())
    for m in (etc, per):
        assert m["status"] == "completed"
        assert m["gamma_error_final"] < 0.02  # agreement on γ − s [rad]
    # every packet crossed the channel: one fate per packet per receiver (complete graph: 2 each)
    assert len(events) == 2 * etc["messages_sent"]
    assert all(e["fate"] == "delivered" for e in events)
    assert etc["messages_delivered"] == len(events)
    # the thesis's point: far fewer messages for the same agreement
    assert etc["messages_sent"] < 0.1 * per["messages_sent"]
    # and the broadcasts fade once γ agree
    assert etc["message_rate_last_20pct_hz"] <= 0.1 * etc["message_rate_first_20pct_hz"]


# 30 % loss and 0.3 s of jitter, heartbeats every 5 s of silence: 30 s (the γ agree within ~20 s at this loss)
LOSSY = ("--set", "channel.loss_probability=0.3", "--set", "channel.jitter_s=0.3",
         "--set", "cooperation.max_silence_s=5.0", "--duration", "30")


@pytest.fixture(scope="module")
def lossy_pair(tmp_path_factory):
    """The same lossy, jittery run twice (same seed): what the lossy-channel test and the
    reproducibility test both look at."""
    tmp = tmp_path_factory.mktemp("lossy")
    return tmp, [run(tmp, name, *LOSSY) for name in ("a", "b")]


def test_lossy_channel_is_recorded_and_tolerated(lossy_pair):
    m, events = lossy_pair[1][0]
    assert m["status"] == "completed"
    fates = {e["fate"] for e in events}
    assert fates <= {"delivered", "lost", "in_flight"} and "lost" in fates
    assert m["gamma_error_final"] < 0.05


def test_cooperative_run_is_reproducible(lossy_pair):
    """Three vehicles, a lossy jittery channel: same seed ⇒ byte-identical trace and events."""
    tmp = lossy_pair[0]
    outs = [((tmp / name / "trace.csv").read_bytes(), (tmp / name / "events.csv").read_bytes()) for name in ("a", "b")]
    assert outs[0] == outs[1]


def test_clockwise_3a_agrees_follows_its_paths_and_mirrors_3a(flc_3a, tmp_path):
    """3a-cw (3a mirrored about the x axis: every target runs in decreasing γ, ū_r < 0) with FLC for
    a minute: the fleet agrees on γ, follows its paths, passes its verdict, and its trace is the
    mirror image of 3a's — (x, y, ψ, γ) → (x, −y, −ψ, −γ), the same broadcasts at the same times."""
    traces = {}
    for name in ("3a", "3a-cw"):
        if name == "3a":
            out, res = flc_3a[0], flc_3a[1]
        else:
            out = tmp_path / name
            res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", name, "--out", str(out), *MINUTE,
                                  "--controller", "flc", "--no-rrd"], capture_output=True, text=True,
                                 timeout=250)  # fmt: skip
            assert res.returncode == 0, res.stderr
        m = json.loads((out / "metrics.json").read_text())
        assert m["status"] == "completed"
        assert m["verdict"] == {"ok": True, "failures": []}, m["verdict"]
        assert res.stdout.splitlines()[-1] == "verdict: ok"
        assert m["gamma_error_final"] < 2 * 0.01  # agreement on γ − s within 2ε [rad]
        for vid, vm in m["vehicles"].items():
            assert vm["cross_track_max_last_10pct_m"] < 0.5, vid  # on its path
            assert vm["progress_ratio"] > 0.8, vid  # the targets move (on main they froze: −14 %, 0 %)
        with open(out / "trace.csv") as f:
            traces[name] = list(csv.DictReader(f))
        traces[name + " events"] = (out / "events.csv").read_text()
    ccw, cw = traces["3a"], traces["3a-cw"]
    assert len(cw) == len(ccw) == 3 * 300  # t = 0 … 59.8 s
    assert all(float(r["gamma"]) < -0.5 for r in cw[-3:])  # decreasing γ: a quarter-lap clockwise
    for a, b in zip(ccw, cw, strict=True):
        assert (a["k"], a["vehicle"], a["broadcast"]) == (b["k"], b["vehicle"], b["broadcast"])
        for key, sign in (("x", 1), ("y", -1), ("psi", -1), ("gamma", -1), ("u_c", -1), ("u_d", 1), ("r_d", -1)):
            assert float(b[key]) == pytest.approx(sign * float(a[key]), abs=1e-9), (key, a["t"], a["vehicle"])
    assert traces["3a events"] == traces["3a-cw events"]  # the same packets, delays and fates
