"""The mission verdict (fleet/run/metrics.py ``mission_verdict``) from synthetic trace rows, the
assigned progress against closed forms, the run summary of ``fleet run`` (fleet/cli.py) and its
progress reader — all pure, no processes.

The rows are made here from the definitions (a vehicle on a circle, its target at the nominal
speed), each failure reason is triggered alone, and the frozen-target bug of the cooperative
layer (the speed bound of a negative ū_r, since fixed) is replayed with the old bound to show that
the verdict catches it.
"""

from __future__ import annotations

import io
import math

import pytest

from fleet.cli import RunProgress, run_ending, vehicle_summary
from fleet.model.paths import Circle, Line, SpeedProfile
from fleet.run.metrics import (
    assigned_progress,
    disagreement,
    excursions,
    mission_verdict,
    vehicle_metrics,
    verdict_line,
)
from fleet.scenario.coop import CooperationConfig, CoopMode, FormationPattern
from vehicle.cooperation.consensus import Cooperation, NominalFlow

IDS = ["auv1", "asc1"]
RATE = -0.02  # rad/s, decreasing γ (clockwise)
T = 100.0
STEP = 0.2
EPS = 0.01


def rows_for(vid: str, *, rate: float = RATE, progress: float = 1.0, cross: float = 0.05, clearance=None,
             gamma0: float = 0.0, offset: float = 0.0) -> list[dict[str, float]]:
    """Rows of a vehicle whose target moves at ``progress`` × the nominal rate, ``cross`` m off its path."""
    n = round(T / STEP)
    out = []
    for k in range(n + 1):
        t = k * STEP
        r = {"t": t, "k": float(4 * k), "gamma": gamma0 + progress * rate * t, "cross_track": cross,
             "e_pos": cross, "gamma_offset": offset}
        if clearance is not None:
            r["clearance"] = clearance(t)
        out.append(r)
    return out


def verdict(rows, *, epsilon=EPS, **kw):
    return mission_verdict(rows, gamma0=dict.fromkeys(rows, 0.0), assigned=dict.fromkeys(rows, RATE * T),
                           epsilon=epsilon, **kw)


def good() -> dict[str, list[dict[str, float]]]:
    return {v: rows_for(v) for v in IDS}


def test_a_good_run_passes():
    assert verdict(good()) == {"ok": True, "failures": []}
    assert verdict(good(), epsilon=None)["ok"]  # alone: no agreement criterion


def _late_off_path(rows):
    rows["asc1"] = [dict(x, cross_track=0.7 if x["t"] > 0.95 * T else 0.05) for x in rows["asc1"]]
    return rows


def _frozen(rows):  # both targets at 10 % of their progress: they agree, only progress fails
    return {v: rows_for(v, progress=0.1) for v in IDS}


def _reversed(rows):  # both targets the wrong way: the magnitude is right, the sign is not
    return {v: rows_for(v, progress=-1.0) for v in IDS}


def _obstacle(rows):
    rows["asc1"] = rows_for("asc1", clearance=lambda t: -0.1 if 40 < t < 41 else 3.0)
    return rows


def _lead(rows):  # a constant lead of 3ε, everything else fine (its γ0 is the lead too)
    rows["asc1"] = rows_for("asc1", gamma0=3 * EPS)
    return rows


@pytest.mark.parametrize(
    ("spoil", "expect", "gamma0_asc1"),
    [
        (_late_off_path, ["asc1: not on its path"], 0.0),  # the last 10 % only: the start may be anywhere
        (_frozen, ["auv1: virtual target advanced 10 %", "asc1: virtual target advanced 10 %"], 0.0),
        (_reversed, ["auv1: virtual target advanced -100 %", "asc1: virtual target advanced -100 %"], 0.0),
        (_obstacle, ["asc1: entered an obstacle (0.1 m deep)"], 0.0),
        (_lead, ["no agreement: final γ disagreement 0.03 > 2ε = 0.02"], 3 * EPS),
    ],
)
def test_each_failure_reason_alone(spoil, expect, gamma0_asc1):
    rows = spoil(good())
    v = mission_verdict(rows, gamma0={"auv1": 0.0, "asc1": gamma0_asc1}, assigned=dict.fromkeys(rows, RATE * T),
                        epsilon=EPS)
    assert not v["ok"]
    assert len(v["failures"]) == len(expect), v["failures"]
    for got, want in zip(v["failures"], expect, strict=True):
        assert got.startswith(want), v["failures"]


def test_thresholds_are_the_documented_ones():
    assert verdict({v: rows_for(v, progress=0.81) for v in IDS})["ok"]  # ≥ 80 %
    assert not verdict({v: rows_for(v, progress=0.79) for v in IDS})["ok"]
    rows = good()
    rows["asc1"] = rows_for("asc1", cross=0.49)
    assert verdict(rows)["ok"]  # < 0.5 m
    rows["asc1"] = rows_for("asc1", gamma0=1.9 * EPS)  # a disagreement of 1.9ε is within 2ε (γ0 stays the same)
    assert mission_verdict(rows, gamma0={"auv1": 0.0, "asc1": 1.9 * EPS}, assigned=dict.fromkeys(rows, RATE * T),
                           epsilon=EPS)["ok"]
    # the formation offsets are taken out: a lead of 0.2 that is the pattern's is agreement
    rows["asc1"] = rows_for("asc1", gamma0=-0.2, offset=-0.2)
    assert mission_verdict(rows, gamma0={"auv1": 0.0, "asc1": -0.2}, assigned=dict.fromkeys(rows, RATE * T),
                           epsilon=EPS)["ok"]


def test_other_reasons_world_ticks_inside_an_obstacle_and_an_aborted_run():
    v = verdict(good(), penetration_ticks={"auv1": 3.0, "asc1": 0.0})
    assert v["failures"] == ["auv1: entered an obstacle (3 world ticks inside)"]
    v = verdict(good(), status="aborted", reason="vehicle-asc1 exited with code 1")
    assert v["failures"] == ["run aborted: vehicle-asc1 exited with code 1"]
    assert verdict({"auv1": rows_for("auv1"), "asc1": []})["failures"][0] == "asc1: no trace rows"
    rows = good()
    rows["asc1"] = rows["asc1"][: len(rows["asc1"]) // 2]  # its telemetry stops half-way
    t_end = rows["asc1"][-1]["t"]
    v = mission_verdict(rows, gamma0=dict.fromkeys(rows, 0.0), assigned={"auv1": RATE * T, "asc1": RATE * t_end},
                        duration_s=T, control_step_s=STEP)
    assert v["failures"] == [f"asc1: trace ends at {t_end:.4g} s of a 100 s run"]
    assert verdict(good(), duration_s=T + STEP, control_step_s=STEP)["ok"]  # one control step short is the end


def test_disagreement_is_the_recorders_gamma_error():
    rows = good()
    rows["asc1"] = rows_for("asc1", gamma0=0.05, offset=0.02)
    d = disagreement(rows)
    assert len(d) == len(rows["auv1"]) and all(e == pytest.approx(0.03) for _, e in d)


def test_assigned_progress_is_the_integral_of_the_nominal_speed():
    """Closed forms: 3a's steps (0.020 up to π, 0.033 after), its mirror, and a path speed on a circle."""
    steps = SpeedProfile(unit="gamma_rate", breakpoints=(math.pi,), values=(0.020, 0.033))
    circle = Circle((0.0, 0.0), 35.0)
    t_pi = math.pi / 0.020
    assert assigned_progress(circle, steps, 0.0, 270.0) == pytest.approx(math.pi + 0.033 * (270.0 - t_pi))
    mirrored = SpeedProfile(unit="gamma_rate", breakpoints=(-math.pi,), values=(-0.033, -0.020))
    assert assigned_progress(circle, mirrored, 0.0, 270.0) == pytest.approx(-(math.pi + 0.033 * (270.0 - t_pi)))
    assert assigned_progress(circle, SpeedProfile(unit="mps", base=-1.0), 1.0, 70.0) == pytest.approx(-2.0, rel=1e-9)
    line = Line((0.0, 0.0), (0.6, 0.8))
    assert assigned_progress(line, SpeedProfile(unit="mps", base=0.5), 2.0, 10.0) == pytest.approx(5.0)


def _freezing_bounds(self, gamma):
    """The speed bound before it was made sign-aware: min_speed_ratio·ū_r ≤ γ̇ ≤ u_max/|∂p/∂γ| taken
    literally, so for ū_r < 0 it forces γ̇ ≥ 0."""
    u_r = self._flows[self.vid].u_r(gamma)
    norm = float(self.path.tangent_norm(gamma))
    hi = self.u_max_mps / norm - u_r
    return min(self.cfg.min_speed_ratio * u_r - u_r, hi), hi


def targets_rows(monkeypatch=None) -> dict[str, list[dict[str, float]]]:
    """Two cooperating virtual targets on clockwise circles (ū_r = −0.02 rad/s, a formation lead),
    stepped as the vehicles do, written as trace rows (the vehicles exactly on their paths)."""
    if monkeypatch is not None:
        monkeypatch.setattr(Cooperation, "u_c_bounds", _freezing_bounds)
    speed = SpeedProfile(unit="gamma_rate", values=(RATE,))
    cfg = CooperationConfig(enabled=True, mode=CoopMode.EVENT, epsilon=EPS, deadband=EPS / 2,
                            formation=(FormationPattern(0.0, {"auv1": 0.0, "asc1": -0.1}),))
    paths = {"auv1": Circle((0.0, 0.0), 30.0), "asc1": Circle((0.0, 0.0), 35.0)}
    coops = {v: Cooperation(cfg, vid=v, ids=IDS, path=paths[v], speed=speed, u_max_mps=1.5) for v in IDS}
    flow = NominalFlow(paths["auv1"], speed)
    gamma = dict.fromkeys(IDS, 0.0)
    inbox: dict[str, list] = {v: [] for v in IDS}
    rows: dict[str, list[dict[str, float]]] = {v: [] for v in IDS}
    from fleet.bus.messages import Delivered, Packet

    for k in range(round(T / STEP) + 1):
        t = k * STEP
        outs = {v: coops[v].step(t, gamma[v], inbox[v]) for v in IDS}
        inbox = {v: [] for v in IDS}
        for v in IDS:
            rows[v].append({"t": t, "k": float(k), "gamma": gamma[v], "gamma_offset": outs[v].offset,
                            "cross_track": 0.0})
            b = outs[v].broadcast
            if b is not None:
                other = "asc1" if v == "auv1" else "auv1"
                inbox[other].append(Delivered(Packet(src=v, seq=int(b["seq"]), t_s=t, gamma=b["gamma"],
                                                     u_c=b["u_c"]), t_arrival_s=t))
        for v in IDS:
            gamma[v] = flow.advance(gamma[v], outs[v].u_c, STEP)
    return rows


def test_frozen_targets_fail_the_verdict_on_progress(monkeypatch):
    """Catches the frozen-target bug: with the old bound the targets of a clockwise run freeze and
    the verdict fails on the progress criterion; with the sign-aware bound the same run passes."""
    fixed = targets_rows()
    assert verdict(fixed)["ok"], verdict(fixed)
    frozen = targets_rows(monkeypatch)
    v = verdict(frozen)
    assert not v["ok"]
    progress = [f for f in v["failures"] if "of its assigned progress" in f]
    assert {f.split(":")[0] for f in progress} == set(IDS), v["failures"]


def test_excursions_explain_a_late_converge_time():
    t = [0.1 * k for k in range(100)]
    err = [5.0] * 10 + [0.1] * 30 + [0.9] * 5 + [0.1] * 40 + [0.51] + [0.1] * 14
    ex = excursions(t, err)
    assert ex == {"path_excursions": 2.0, "last_excursion_start_s": pytest.approx(8.5), "path_excursion_max_m": 0.9}
    vm = vehicle_metrics([{"t": ti, "e_pos": e, "cross_track": e} for ti, e in zip(t, err, strict=True)])
    assert vm["reach_time_s"] == pytest.approx(1.0) and vm["converge_time_s"] == pytest.approx(8.6)
    line = vehicle_summary("auv2", {**vm, "controller": "lmpc"}, 10.0)
    assert "on its path (cross-track < 0.5 m) from 1 s, left it 2× (up to 0.9 m), the last from 8.5 s; " \
           "stays on it from 8.6 s" in line


def test_summaries_never_print_none():
    nan = float("nan")
    m = {"status": "completed", "ticks": 10, "sim_time_s": 0.5, "realtime_factor": None, "wall_per_tick_ms": None,
         "gamma_error_final": None, "messages_sent": 0.0,
         "vehicles": {"asc1": {"controller": "flc", "reach_time_s": None, "converge_time_s": None,
                               "cross_track_error_final_m": 3.0, "position_error_final_m": None,
                               "progress_ratio": nan, "path_excursions": 0.0}},
         "verdict": {"ok": False, "failures": ["asc1: not on its path"]}}
    import pathlib
    text = "\n".join(run_ending(pathlib.Path("/nonexistent-run"), m, verbose=True)) + verdict_line(m)
    assert "None" not in text and "nan" not in text.replace("nan=", "")
    assert "never reached its path" in text
    assert verdict_line(m) == "verdict: FAIL — asc1: not on its path"
    assert verdict_line({**m, "status": "failed", "reason": "world lost", "verdict": {"ok": True, "failures": []}}) \
        == "verdict: FAIL — run failed: world lost"


def test_progress_reads_the_growing_trace_and_prints_every_10_percent():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        stream = io.StringIO()
        p = RunProgress(out, 10.0, mode="pipe", stream=stream)
        p.poll()  # no file yet
        with open(out / "trace.csv", "w") as f:
            f.write("t,k,vehicle,broadcast\n0,0,a,1\n0,0,b,1\n2.5,50,a,0\n2.5,50,b,")
            f.flush()
            p.poll()
            p._pipe_lines()
            assert (p.t_sim, p.messages) == (2.5, 2)  # the incomplete last line waits
            f.write("1\n5.2,104,a,1\n")
            f.flush()
            p.poll()
            p._pipe_lines()
        assert (p.t_sim, p.messages) == (5.2, 4)
        p.stop(sim_time_s=10.0)
        lines = stream.getvalue().splitlines()
        assert [ln.split("%")[0].strip() for ln in lines] == [str(10 * k) for k in range(1, 11)]
        assert lines[-1].strip().startswith("100 % 10/10 s simulated")
        assert all("messages" in ln for ln in lines)


# -- a run shorter than its mission -----------------------------------------------------------------
def _first(rows: dict[str, list[dict[str, float]]], until_s: float) -> dict[str, list[dict[str, float]]]:
    """The rows of a run stopped at ``until_s`` (the same trajectory, cut)."""
    return {v: [r for r in vr if r["t"] <= until_s + 1e-9] for v, vr in rows.items()}


def short_verdict(rows, until_s: float, *, mission_s: float | None = T, epsilon=EPS, **kw):
    """The verdict of the first ``until_s`` of ``rows`` (their target's assigned progress over that
    time), as the first part of a ``mission_s`` mission."""
    cut = _first(rows, until_s)
    return mission_verdict(cut, gamma0=dict.fromkeys(cut, 0.0), assigned=dict.fromkeys(cut, RATE * until_s),
                           epsilon=epsilon, duration_s=until_s, control_step_s=STEP, mission_s=mission_s, **kw)


def test_a_short_cooperative_run_is_judged_on_what_it_can_show(monkeypatch):
    """The cooperating targets' first 10 s: auv1's target waits for asc1's (the formation puts asc1
    0.1 rad behind it, the consensus meets half-way), so it has 77 % of the progress assigned over
    10 s. Judged as a 10 s mission that fails; as the first 10 s of the 100 s mission it passes
    and says what it was judged on."""
    rows = targets_rows()
    alone = short_verdict(rows, 10.0, mission_s=None)
    assert [f.split(":")[0] for f in alone["failures"]] == ["auv1"], alone
    assert "advanced 77 % of its assigned progress" in alone["failures"][0]
    v = short_verdict(rows, 10.0)
    assert v == {"ok": True, "failures": [], "short_run": (
        "stopped at 10 s of a 100 s mission: progress judged against 10 s, every target advancing (80 % from "
        "90 s on); the paths and the γ agreement not judged: the mission expects them over its last 10 %, from 90 s")}
    assert verdict_line({"status": "completed", "verdict": v}) == f"verdict: ok ({v['short_run']})"
    # the old bound: auv1's target runs backwards, asc1's freezes after a first step (2 % in 10 s);
    # a short run shows the first, not the second (a target may wait that long for the others):
    # the whole mission fails both (test_frozen_targets_fail_the_verdict_on_progress)
    old = _first(targets_rows(monkeypatch), 10.0)
    frozen = short_verdict(old, 10.0)
    done = old["auv1"][-1]["gamma"]
    assert done > 0 > RATE  # backwards
    pct = 100 * done / (RATE * 10)
    assert frozen["failures"] == [f"auv1: virtual target did not advance in its direction ({pct:.0f} % of its "
                                  f"assigned progress over 10 s: Δγ {done:.4g} of {RATE * 10:.4g})"], frozen


def test_a_short_run_is_judged_where_it_reaches_the_mission_s_last_10_percent():
    rows = good()
    rows["asc1"] = [dict(x, cross_track=3.0 if x["t"] < 60.0 else 0.05) for x in rows["asc1"]]  # a late approach
    assert short_verdict(rows, 50.0)["ok"]  # stopped before 90 s: its path is not judged
    assert not short_verdict(rows, 50.0, mission_s=None)["ok"]  # a 50 s mission: it is
    late = good()
    late["asc1"] = [dict(x, cross_track=0.7 if 88.0 < x["t"] < 91.0 else 0.05) for x in late["asc1"]]
    v = short_verdict(late, 95.0)
    assert v["failures"] == ["asc1: not on its path (cross-track up to 0.7 m over 90–95 s, the mission's last 10 % "
                             "as far as the run went, limit 0.5 m)"]
    assert v["short_run"].endswith("the paths and the γ agreement over 90–95 s, the mission's last 10 % as far as "
                                   "the run went")
    early = good()
    early["asc1"] = [dict(x, cross_track=0.7 if x["t"] < 89.0 else 0.05) for x in early["asc1"]]
    assert short_verdict(early, 95.0)["ok"]  # the run's own last 10 % (85.5–95 s) would have failed it
    slow = {v: rows_for(v, progress=0.79) for v in IDS}
    assert [f.split(":")[0] for f in short_verdict(slow, 95.0)["failures"]] == IDS  # from 0.9·T_m: 80 %
    assert short_verdict(slow, 50.0)["ok"]  # before: only in its direction
    ahead = good()
    ahead["asc1"] = [dict(x, gamma=x["gamma"] + (3 * EPS if x["t"] < 89.0 else 0.0)) for x in ahead["asc1"]]
    assert short_verdict(ahead, 95.0)["ok"]  # a disagreement before 90 s is not the mission's
    ahead["asc1"] = [dict(x, gamma=x["gamma"] + 3 * EPS) for x in good()["asc1"]]
    assert short_verdict(ahead, 95.0)["failures"] == ["no agreement: γ disagreement over 90–95 s 0.03 > 2ε = 0.02"]


def test_a_run_as_long_as_its_mission_is_judged_as_before():
    spoilt = _late_off_path(good())
    for rows in (good(), spoilt, _frozen(good()), _lead(good())):
        assert short_verdict(rows, T, mission_s=T) == short_verdict(rows, T, mission_s=None)
        assert short_verdict(rows, T, mission_s=T / 2) == short_verdict(rows, T, mission_s=None)  # longer: too
    assert "short_run" not in short_verdict(good(), T, mission_s=T)


def test_duration_changes_the_run_and_keeps_the_mission():
    from fleet.scenario.config import load_scenario

    assert load_scenario("4b").scenario.mission_s is None  # the mission is the duration itself
    short = load_scenario("4b", duration_s=20.0).scenario
    assert (short.duration_s, short.mission_s) == (20.0, 270.0)
    by_set = load_scenario("4b", overrides=(("scenario.duration_s", 20.0),)).scenario
    assert (by_set.duration_s, by_set.mission_s) == (20.0, None)  # the file's key changed: the mission with it
    kept = load_scenario("4b", overrides=(("scenario.mission_s", 100.0),), duration_s=20.0).scenario
    assert kept.mission_s == 100.0
