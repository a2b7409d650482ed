"""Faults, pure cores: the ``[faults]`` schema, the consensus without a silent neighbour, a held
plant, dead reckoning and the verdict of a degraded fleet (no processes but ``fleet show``)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from fleet.bus.messages import Delivered, Packet
from fleet.run.metrics import mission_verdict, surviving_components
from fleet.scenario.config import load_scenario
from fleet.scenario.coop import CooperationConfig, CoopMode, connected_components
from fleet.scenario.faults import FaultKind
from fleet.scenario.schema import ScenarioError
from vehicle.cooperation.consensus import Cooperation
from vehicle.node import dead_reckon
from world.plant import Plant
from world.sim import World, _limits


def show(*sets: str) -> subprocess.CompletedProcess:
    args = [a for s in sets for a in ("--set", s)]
    return subprocess.run([sys.executable, "-m", "fleet.cli", "show", "3a", *args], capture_output=True, text=True,
                          timeout=60)


def ev(**kw) -> str:
    body = ", ".join(f"{k}={v!r}".replace("'", '"') for k, v in kw.items())
    return "faults.events=[{" + body + "}]"


@pytest.mark.parametrize(("sets", "key"), [
    ((ev(at_s=10.0, vehicle="auv9", kind="crash"),), "faults.events[0].vehicle"),
    ((ev(at_s=10.0, vehicle="auv1", kind="crash", duration_s=5.0),), "faults.events[0].duration_s"),
    ((ev(at_s=10.0, vehicle="auv1", kind="freeze"),), "faults.events[0].duration_s"),
    ((ev(at_s=10.0, vehicle="auv1", kind="melt", duration_s=1.0),), "faults.events[0].kind"),
    ((ev(at_s=10.01, vehicle="auv1", kind="crash"),), "faults.events[0].at_s"),
    ((ev(at_s=10.0, vehicle="auv1", kind="freeze", duration_s=0.07),), "faults.events[0].duration_s"),
    ((ev(at_s=900.0, vehicle="auv1", kind="crash"),), "faults.events[0].at_s"),
    ((ev(at_s=0.0, vehicle="auv1", kind="crash"),), "faults.events[0].at_s"),
    (('faults.on_vehicle_loss="pause"',), "faults.on_vehicle_loss"),
    (("faults.lease_s=0.1",), "faults.lease_s"),
    (("faults.wobble=1",), "faults.wobble"),
    (("cooperation.neighbour_timeout_s=10.0",), "cooperation.neighbour_timeout_s"),  # no heartbeat
    (("cooperation.neighbour_timeout_s=2.0", "cooperation.max_silence_s=3.0"), "cooperation.neighbour_timeout_s"),
    (("cooperation.neighbour_timeout_s=0.1", "cooperation.mode=\"continuous\""), "cooperation.neighbour_timeout_s"),
])
def test_bad_faults_are_one_line_errors(sets, key):
    from fleet.scenario.config import parse_value

    overrides = tuple((k, parse_value(v)) for k, v in (s.split("=", 1) for s in sets))
    with pytest.raises(ScenarioError) as exc:
        load_scenario("3a", overrides=overrides)
    assert exc.value.key == key and "\n" not in str(exc.value) and str(exc.value).startswith("scenarios/3a.toml: ")


def test_fleet_show_refuses_a_bad_fault_with_exit_2_and_one_line():
    raw = ('faults.events=[{at_s=10.0, vehicle="auv1", kind="crash"}, '
           '{at_s=12.0, vehicle="auv1", kind="freeze", duration_s=1.0}]')
    res = show(raw)
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "scenarios/3a.toml: faults.events[1].at_s: " in lines[0] and "crashed" in lines[0]


def test_fault_windows_are_the_ticks_of_the_interval():
    """A fault acts on the ticks k with at_s ≤ k·tick_s < at_s + duration_s (checked tick by tick)."""
    sc = load_scenario("3a", overrides=(("faults.events", [
        {"at_s": 2.0, "vehicle": "auv1", "kind": "freeze", "duration_s": 1.5},
        {"at_s": 7.5, "vehicle": "asc1", "kind": "crash"}]),))
    f, tick = sc.faults, sc.time.tick_s
    for k in range(0, 200):
        t = k * tick
        assert f.active("auv1", FaultKind.FREEZE, k, tick) == (2.0 - 1e-9 <= t < 3.5 - 1e-9)
        assert not f.active("asc1", FaultKind.FREEZE, k, tick)
    assert f.crash_tick("asc1", tick) == 150 and f.crash_tick("auv1", tick) is None
    assert not f.abort_on_loss and f.lease_s == 10.0  # the defaults: continue, Zenoh's lease


def test_defaults_keep_every_bundled_scenario_as_it_was():
    sc = load_scenario("5")
    assert sc.faults.events == () and sc.cooperation.neighbour_timeout_s is None
    lost = load_scenario("5-lost")
    assert lost.faults.crash_tick("auv3", lost.time.tick_s) == round(120.0 / lost.time.tick_s)


# -- the consensus without a silent neighbour ----------------------------------------------------
def _coop(vid: str, ids: list[str], **kw) -> Cooperation:
    v = load_scenario("3a").vehicles[0]
    cfg = CooperationConfig(enabled=True, mode=CoopMode.EVENT, max_silence_s=2.0, **kw)
    return Cooperation(cfg, vid=vid, ids=ids, path=v.path.build(), speed=v.speed.build(), u_max_mps=1.5)


def _pkt(src: str, seq: int, t: float, gamma: float, arrival: float) -> Delivered:
    return Delivered(packet=Packet(src=src, seq=seq, t_s=t, gamma=gamma, u_c=0.0), t_arrival_s=arrival)


def test_a_silent_neighbour_is_dropped_after_the_timeout_and_comes_back():
    ids = ["a", "b", "c"]
    co = _coop("a", ids, neighbour_timeout_s=5.0)
    alone = _coop("a", ["a", "b"])  # a second code path: the consensus with b only
    co.step(0.0, 0.0, [_pkt("b", 0, 0.0, 0.30, 0.0), _pkt("c", 0, 0.0, 0.10, 0.0)])
    alone.step(0.0, 0.0, [_pkt("b", 0, 0.0, 0.30, 0.0)])
    t, gb = 0.0, 0.30
    for n in range(1, 60):  # b keeps its heartbeat every second, c is silent from t = 0
        t = 0.2 * n
        rx = [_pkt("b", n, t, gb + 0.0 * t, t)] if n % 5 == 0 else []
        out, ref = co.step(t, 0.05, rx), alone.step(t, 0.05, rx)
        if t <= 5.0 + 1e-9:
            assert math.isfinite(out.estimates["c"])  # still in the mean: its open-loop estimate (5.8)
        else:
            assert math.isnan(out.estimates["c"]) and co.heard == ("b",)
            assert out.xi == pytest.approx(ref.xi, abs=1e-12) and out.u_c == pytest.approx(ref.u_c, abs=1e-12)
    assert co.dropped == 1
    back = co.step(t + 0.2, 0.05, [_pkt("c", 1, t + 0.2, 0.5, t + 0.2)])
    assert back.estimates["c"] == pytest.approx(0.5) and co.heard == ("b", "c")


def test_without_a_timeout_a_neighbour_is_never_dropped():
    co = _coop("a", ["a", "b"])
    co.step(0.0, 0.0, [_pkt("b", 0, 0.0, 0.3, 0.0)])
    out = co.step(500.0, 0.0)
    assert math.isfinite(out.estimates["b"]) and co.dropped == 0


def test_neighbour_gamma_is_where_consensus_puts_the_vehicle():
    """γ_i − s_i = mean_j (γ̂_j − s_j): with offsets s = (a 0.2, b 0, c 0.1) and γ̂ = (b 1.0, c 1.4)."""
    from fleet.scenario.coop import FormationPattern

    pattern = FormationPattern(from_gamma=0.0, offsets={"a": 0.2, "b": 0.0, "c": 0.1})
    co = _coop("a", ["a", "b", "c"], formation=(pattern,))
    assert co.neighbour_gamma(0.0) is None
    co.listen(0.0, [_pkt("b", 0, 0.0, 1.0, 0.0), _pkt("c", 0, 0.0, 1.4, 0.0)])
    assert co.neighbour_gamma(0.0) == pytest.approx(((1.0 - 0.0) + (1.4 - 0.1)) / 2 + 0.2)
    co.restart_seq(400)
    assert co.step(0.0, 1.35).broadcast["seq"] == 400  # numbered above every packet sent before


def test_graph_left_after_a_loss():
    """Ring of 3 minus one: still connected; a line minus its middle vertex: two components."""
    ids = ["a", "b", "c"]
    ring = [("a", "b"), ("b", "c"), ("c", "a")]
    assert surviving_components(ids, ring, ["b"]) == [["a", "c"]]
    assert surviving_components(ids, [], ["b"]) == [["a", "c"]]  # the complete graph
    line = [("a", "b"), ("b", "c")]
    assert surviving_components(ids, line, ["b"]) == [["a"], ["c"]]
    assert surviving_components(ids, line, ["c"]) == [["a", "b"]]
    # the same answer as the scenario's own connectivity check where both apply (edges left)
    star = [("a", "b"), ("a", "c"), ("a", "d")]
    assert surviving_components([*ids, "d"], star, ["d"]) == connected_components(ids, star[:2])


# -- the world and the vehicle's own faults --------------------------------------------------------
def test_a_lost_plant_is_held_at_zero_thrust_and_flagged():
    sc = load_scenario("4b")
    world = World(sc)
    v = sc.vehicles[0]
    ref = Plant(v.model.params.with_overrides(**v.plant_overrides), eta0=v.start, nu_r0=(v.start_speed_mps, 0, 0),
                limits=_limits(v), current_xy=sc.current.velocity_mps, step_s=sc.time.plant_step_s,
                sway_kinematics=sc.plant.sway_kinematics)
    world.lost.add(v.id)
    cmds = {w.id: (40.0, 5.0) for w in sc.vehicles}
    for _ in range(40):
        world.step(cmds)
        ref.step(0.0, 0.0, sc.time.tick_s)
    np.testing.assert_array_equal(world.plants[v.id].eta, ref.eta)
    truth = {t.vid: t for t in world.truth().vehicles}
    assert truth[v.id].lost and not any(t.lost for vid, t in truth.items() if vid != v.id)
    # it drifts with the current (towards −x in 4b)
    assert world.plants[v.id].eta[0] < v.start[0]


def test_dead_reckoning_on_a_straight_line():
    """Heading 30°, surge 1 m/s, no sway, current (−0.2, 0.1): 10 ticks of 0.05 s → 0.5 s of motion."""
    p = np.array([1.0, 2.0, 0.0])
    psi = math.radians(30)
    for _ in range(10):
        p[:2] = dead_reckon(p, psi, 1.0, 0.0, (-0.2, 0.1), 0.05)
    assert p[0] == pytest.approx(1.0 + 0.5 * (math.cos(psi) - 0.2))
    assert p[1] == pytest.approx(2.0 + 0.5 * (math.sin(psi) + 0.1))


# -- the verdict of a degraded fleet -------------------------------------------------------------
def _rows(gamma: float, n: int = 50, xt: float = 0.1) -> list[dict[str, float]]:
    return [{"t": 0.2 * i, "k": 4 * i, "gamma": gamma + 0.01 * i, "cross_track": xt} for i in range(n)]


def test_verdict_names_the_lost_and_judges_the_rest():
    rows = {"a": _rows(0.0), "b": _rows(0.001), "c": _rows(0.5, n=10, xt=3.0)}
    kw = dict(gamma0={"a": 0.0, "b": 0.0, "c": 0.5}, assigned={"a": 0.49, "b": 0.49, "c": 0.49}, epsilon=0.01,
              duration_s=9.8, control_step_s=0.2)
    assert not mission_verdict(rows, **kw)["ok"]  # c's trace ends early, off its path, far from agreement
    v = mission_verdict(rows, **kw, lost={"c": 2.0}, lost_at_end=["c"], groups=[["a", "b"]])
    assert v["ok"] and v["lost"] == ["c"] and "c lost at 2 s" in v["notes"][0]
    # a cut vertex: two components, each judged on its own agreement (a and b disagree by 0.3)
    rows["b"] = _rows(0.3)
    v = mission_verdict(rows, **kw, lost={"c": 2.0}, lost_at_end=["c"], groups=[["a"], ["b"]])
    assert v["ok"] and "disconnected" in v["notes"][-1]
    v = mission_verdict(rows, **kw, lost={"c": 2.0}, lost_at_end=["c"], groups=[["a", "b"]])
    assert not v["ok"] and "among a, b" in v["failures"][0]


def test_scenario_error_for_faults_names_file_key_reason():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("3a", overrides=(("faults.events", [{"at_s": 1.0, "vehicle": "auv1", "kind": "crash"},
                                                          {"at_s": 1.0, "vehicle": "auv1", "kind": "crash"}]),))
    assert exc.value.key == "faults.events[1].at_s"
