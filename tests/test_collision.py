"""Collision avoidance, the pure core (vehicle/cooperation/collision.py, vehicle/control/separation.py,
fleet/scenario/collision.py) against independent answers: straight-line kinematics for the
extrapolation, the R(age) formula, the OCP without separation rows (slots switched off by
parameter must change nothing), a parked neighbour's distance on the returned plan, and IPOPT on the
same problems as fatrop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.bus.messages import DeliveredTrajectory, TrajectoryPacket
from fleet.model.paths import Line, SpeedProfile
from fleet.scenario.collision import CollisionConfig
from fleet.scenario.config import Controller, load_scenario
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import ScenarioError
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolveStatus
from vehicle.cooperation.collision import NeighbourPlans, PlanTrigger, Role, extrapolate, shaped_slot

TS = 0.2
N = 10
LINE = Line(origin=(0.0, 0.0), direction=(1.0, 0.0))
ONE_MPS = SpeedProfile(unit="mps", base=1.0)
CFG = CollisionConfig(enabled=True)


def straight(t0: float, p0=(0.0, 0.0), v=(1.0, 0.5), n: int = N) -> np.ndarray:
    return np.array([(p0[0] + v[0] * (i * TS), p0[1] + v[1] * (i * TS)) for i in range(n + 1)])


def delivered(src: str, seq: int, t0: float, plan) -> DeliveredTrajectory:
    return DeliveredTrajectory(packet=TrajectoryPacket.from_plan(src, seq, t0, plan), t_arrival_s=t0 + 0.1)


# ---- the neighbour-plan store ------------------------------------------------------------------


def test_extrapolation_is_the_straight_line_for_a_constant_velocity_plan():
    plan = straight(0.0)
    times = np.array([0.0, 0.1, 1.0, 1.99, 2.0, 3.5, 10.0])
    want = np.array([(t, 0.5 * t) for t in times])  # p0 + v t, also past the plan's end (2 s)
    assert np.allclose(extrapolate(plan, 0.0, TS, times), want)
    assert np.allclose(extrapolate(plan, 5.0, TS, np.array([4.0])), [plan[0]])  # before t_0: the first point


def test_slots_the_nearest_neighbours_with_the_growing_disc():
    cfg = CollisionConfig(enabled=True, max_neighbours=2, max_age_s=2.0, disc_growth_mps=0.5, forget_s=10.0)
    store = NeighbourPlans(cfg, vid="a", control_step_s=TS, horizon=N)
    store.receive(0.0, [delivered("far", 1, 0.0, straight(0.0, (50.0, 0.0))),
                        delivered("b", 1, 0.0, straight(0.0, (2.0, 0.0))),
                        delivered("c", 1, 0.0, straight(0.0, (-10.0, 0.0))),
                        delivered("a", 1, 0.0, straight(0.0))])  # its own echo is ignored
    t = 3.0
    centres, radii, used = store.slots(t, (0.0, 0.0))
    assert used == ["b", "c"]  # the two nearest, nearest first
    times = t + TS * np.arange(1, N + 1)
    assert np.allclose(centres[0], np.c_[2.0 + times, 0.5 * times], atol=0.006)  # quantised to 1 cm
    # R(age) = min_separation + margin + growth·(age − max_age) at age 3 s (no risk of collision with any: b
    # and c pass a, at rest, at 5.2 m and 8.9 m, so no role shapes them)
    assert store.roles == {"b": Role.NONE, "c": Role.NONE, "far": Role.NONE}
    assert np.allclose(radii, cfg.min_separation_m + cfg.margin_m + 0.5 * (3.0 - 2.0))
    # an older packet does not replace a newer plan; a plan past forget_s is dropped
    store.receive(3.0, [delivered("b", 2, -1.0, straight(-1.0, (100.0, 0.0)))])
    assert store.stale == 1 and store.plans["b"].plan_xy[0][0] == pytest.approx(2.0)
    centres, radii, used = store.slots(10.5, (0.0, 0.0))
    assert used == [] and not radii.any()  # all switched off


def test_a_neighbour_is_at_its_start_pose_until_its_first_packet():
    """The prior from the scenario (start pose, straight at the start speed, time-stamped 0): slotted
    like a plan, replaced by the first packet even one stamped 0, and its disc grows past max_age_s."""
    store = NeighbourPlans(CFG, vid="a", control_step_s=TS, horizon=N,
                           priors={"a": (0.0, 0.0, 0.0, 1.0), "b": (6.0, 0.0, math.pi / 2, 0.5)})
    assert list(store.plans) == ["b"]
    centres, radii, used = store.slots(0.0, (0.0, 0.0))
    times = TS * np.arange(1, N + 1)
    assert used == ["b"] and np.allclose(store.positions_at("b", times), np.c_[np.full(N, 6.0), 0.5 * times])
    centres, radii, _ = store.slots(3.0, (0.0, 0.0))
    own, others = store.tracks(3.0, (0.0, 0.0))
    want_c, want_r = shaped_slot(store.roles["b"], store.positions_at("b", 3.0 + times), np.full(N, CFG.radius_m(3.0)),
                                 store.port_normal(own), others["b"].vel / others["b"].speed, CFG)
    assert np.allclose(radii[0], want_r) and np.allclose(centres[0], want_c)
    store.receive(0.0, [delivered("b", 1, 0.0, straight(0.0, (9.0, 9.0)))])
    assert not store.plans["b"].prior and store.plans["b"].plan_xy[0] == pytest.approx((9.0, 9.0))


def test_the_trigger_sends_the_first_plan_a_deviating_plan_and_refreshes_in_range():
    cfg = CollisionConfig(enabled=True, trigger_threshold_m=0.5, trigger_range_m=15.0, refresh_s=1.0)
    trig = PlanTrigger(cfg, control_step_s=TS)
    plan0 = straight(0.0)
    assert trig.due(0.0, plan0, math.inf)
    trig.make("a", 0.0, plan0, ("b",), 0)
    # the same straight motion 0.4 s later: what the neighbours extrapolate, nothing to send
    t = 0.4
    same = straight(t, (1.0 * t, 0.5 * t))
    assert trig.deviation_m(t, same) < 0.01 and not trig.due(t, same, math.inf)
    # a turn: the plan leaves the extrapolation by more than the threshold
    turn = same.copy()
    turn[:, 1] += np.linspace(0.0, 1.0, N + 1)
    assert trig.due(t, turn, math.inf)
    # a neighbour in range: refreshed once the last packet is refresh_s old
    assert not trig.due(0.8, straight(0.8, (0.8, 0.4)), 10.0)
    assert trig.due(1.0, straight(1.0, (1.0, 0.5)), 10.0)
    assert not trig.due(1.0, straight(1.0, (1.0, 0.5)), 20.0)
    assert trig.sent == 1 and trig.bytes_sent == 16 + 2 * N


# ---- the separation constraints of the OCP --------------------------------------------------------


def make(variant=Controller.LMPC, sep: CollisionConfig | None = CFG, shadow: str | None = None, **cfg) -> MPC:
    return MPC(path=LINE, speed=ONE_MPS, gains=FLCGains(delta=-0.2), inputs=InputSet(), cfg=MPCConfig(**cfg),
               control_step_s=TS, variant=variant, separation=sep, shadow_solver=shadow)


def inp(eta, gamma) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=0.0, current=(0.0, 0.0), gamma=gamma, u_c=0.0)


def parked(at, radius, n_sep=2):
    centres = np.zeros((n_sep, N, 2))
    radii = np.zeros((n_sep, N))
    centres[0] = at
    radii[0] = radius
    return centres, radii


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC])
def test_switched_off_slots_give_the_ocp_without_separation(variant):
    # at fatrop's tol 1e-9: at 1e-6 the unused slots' slacks (held at ~−1e-8 by the interior point, their
    # bound multipliers ρ = 1e6) move the controls by up to 3e-3 (measured), within that tolerance's reach
    plain, with_slots = make(variant, sep=None, tol=1e-9, solver="fatrop"), make(variant, tol=1e-9, solver="fatrop")
    assert with_slots.ocp.n_sep == CFG.max_neighbours and plain.ocp.n_sep == 0
    for eta, g in (((0.0, 1.0, 0.2), 0.5), ((3.0, -2.0, 0.8), 1.0)):
        a, b = plain.step(inp(eta, g)), with_slots.step(inp(eta, g))
        assert b.telemetry["solver_status"] == SolveStatus.SUCCESS
        assert abs(a.u_d - b.u_d) < 1e-4 and abs(a.r_d - b.r_d) < 1e-4
        assert np.max(np.abs(a.plan - b.plan)) < 1e-3


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC])
def test_a_parked_neighbour_on_the_path_is_kept_clear_of(variant):
    mpc = make(variant)
    R = 2.5
    mpc.set_neighbours(*parked((3.0, 0.1), R))
    out = mpc.step(inp((0.0, 0.0, 0.0), 0.5))
    t = out.telemetry
    assert t["solver_status"] == SolveStatus.SUCCESS and t["sep_slots"] == 1
    d = np.hypot(out.plan[1:, 0] - 3.0, out.plan[1:, 1] - 0.1)
    assert np.min(d) >= R - t["sep_slack"] - 1e-3
    assert t["sep_slack"] < 1e-3  # clearable (3 m away, 1 m/s): met, not relaxed
    if variant is Controller.LMPC:  # the contractive row is still there, on w_0 only
        assert mpc.ocp.idx_contr.size == 1


def test_fatrop_and_ipopt_agree_with_separation_rows():
    for eta, g, at in (((0.0, 0.0, 0.0), 0.5, (2.2, 0.3)), ((0.0, 0.5, 0.1), 0.0, (3.0, -0.5))):
        mpc = make(Controller.LMPC, solver="fatrop", shadow="ipopt")
        mpc.set_neighbours(*parked(at, 2.5))
        t = mpc.step(inp(eta, g)).telemetry
        assert t["solver_status"] == SolveStatus.SUCCESS and t["shadow_status"] == SolveStatus.SUCCESS
        assert t["shadow_du"] <= 1e-3, (eta, g)
        assert abs(t["shadow_dcost"]) <= 1e-4 * max(1.0, abs(t["cost"]))


def test_a_neighbour_too_close_to_clear_is_a_penalised_slack_not_a_failure():
    mpc = make(Controller.LMPC)
    mpc.set_neighbours(*parked((0.3, 0.0), 2.5))  # already inside the disc: infeasible as a hard row
    t = mpc.step(inp((0.0, 0.0, 0.0), 0.5)).telemetry
    assert t["solver_status"] == SolveStatus.SUCCESS and t["sep_slack"] > 0.1


# ---- the scenario section ---------------------------------------------------------------------------


@pytest.mark.parametrize("key, value, reason", [
    ("collision.min_separation_m", -1.0, "must be positive"),
    ("collision.forget_s", 0.4, "exceed max_age_s"),
    ("collision.max_neighbours", 0, "1 … 16"),
    ("collision.bogus", 1, "unknown key"),
])  # fmt: skip
def test_bad_collision_keys_name_file_key_and_reason(key, value, reason):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("6a", overrides=((key, value),))
    msg = str(exc.value)
    assert msg.startswith("scenarios/6a.toml: ") and key.split(".", 1)[1] in msg and reason in msg
    assert "\n" not in msg


def test_collision_is_off_by_default_and_on_in_6abcde():
    assert load_scenario("5").collision.enabled is False
    assert all(load_scenario(n).collision.enabled for n in ("6a", "6b", "6c", "6d", "6e"))
