"""Right of way, deadlocks and the avoiding fallback, the pure cores (vehicle/cooperation/collision.py,
vehicle/control/mpc.py), against independent answers: the COLREGs sectors worked by hand for the
textbook encounters, invariance under rotations and translations, the swap of sides under a reflection,
the complementarity of the two views of a pair (exact on equal information, never both standing on when
the information differs by less than the doubt band), the geometry of the shaped discs, the lag of a
stalled cluster, the fallback's control against the previous plan and the brake law; and 6d's four
vehicles at one point with the fleet's pure cores in lockstep in one process (the roles worked by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.model.paths import Line, SpeedProfile
from fleet.scenario.collision import CollisionConfig
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC, FallbackKind
from vehicle.cooperation.collision import (
    DOUBT_RAD,
    Encounters,
    NeighbourPlans,
    Role,
    Track,
    classify,
    id_rank,
    pair_roles,
    relative_bearing,
    shaped_slot,
)

CFG = CollisionConfig(enabled=True)
RISK_M = CFG.min_separation_m + CFG.margin_m + CFG.side_offset_m


def track(x: float, y: float, course: float, speed: float = 1.0) -> Track:
    vel = speed * np.array([math.cos(course), math.sin(course)])
    return Track(xy=np.array([x, y], float), vel=vel, course=course, slow=speed < 0.1)


def roles(a: Track, b: Track) -> tuple[Role, Role]:
    return classify(a, b, risk_m=RISK_M)


# ---- the rules, worked by hand -------------------------------------------------------------------


def test_textbook_encounters():
    east, north, west = 0.0, math.pi / 2, math.pi
    # rule 14: reciprocal courses on one line
    assert roles(track(-10, 0, east), track(10, 0, west)) == (Role.HEAD_ON, Role.HEAD_ON)
    # rule 15: b comes from a's starboard side (south, heading north), a has it at 45° to starboard
    assert roles(track(-10, 0, east), track(0, -10, north)) == (Role.GIVE_WAY, Role.STAND_ON)
    assert roles(track(0, -10, north), track(-10, 0, east)) == (Role.STAND_ON, Role.GIVE_WAY)
    # rule 13: a faster vehicle 8 m astern on the same course overtakes
    assert roles(track(-8, 0, east, 1.2), track(0, 0, east, 0.5)) == (Role.OVERTAKING, Role.STAND_ON)
    # no risk of collision: side by side 5 m apart at the same speed, and a pair past each other
    assert roles(track(0, 0, east), track(0, 5, east)) == (Role.NONE, Role.NONE)
    assert roles(track(5, 0, east), track(-5, 0.5, west)) == (Role.NONE, Role.NONE)
    # a vehicle not under way is kept clear of by the other
    assert roles(track(-10, 0, east), track(0, 0, north, 0.0)) == (Role.GIVE_WAY, Role.STAND_ON)


def test_the_sectors_of_the_bearings():
    a = track(0, 0, 0.0)
    assert relative_bearing(a, track(0, -5, 0.0)) == pytest.approx(math.pi / 2)  # starboard beam: +90°
    assert relative_bearing(a, track(0, 5, 0.0)) == pytest.approx(-math.pi / 2)
    assert abs(relative_bearing(a, track(-5, 0, 0.0))) == pytest.approx(math.pi)  # dead astern: ±180°


def random_pairs(n: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        xy = rng.uniform(-12, 12, 2)
        yield (track(0.0, 0.0, rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 1.5)),
               track(xy[0], xy[1], rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 1.5)))


def transform(t: Track, rot: float, shift: np.ndarray, mirror: bool = False) -> Track:
    c, s = math.cos(rot), math.sin(rot)
    m = np.array([[c, -s], [s, c]]) @ (np.diag([1.0, -1.0]) if mirror else np.eye(2))
    course = (-t.course if mirror else t.course) + rot
    return Track(xy=m @ t.xy + shift, vel=m @ t.vel, course=course, slow=t.slow)


def test_the_rules_do_not_depend_on_the_frame_and_swap_sides_in_a_mirror():
    swap = {Role.GIVE_WAY: Role.STAND_ON, Role.STAND_ON: Role.GIVE_WAY}
    mirrored_pairs = 0
    for a, b in random_pairs(400):
        want = roles(a, b)
        shift = np.array([3.0, -7.0])
        assert roles(transform(a, 1.1, shift), transform(b, 1.1, shift)) == want
        ma, mb = roles(transform(a, 0.3, shift, mirror=True), transform(b, 0.3, shift, mirror=True))
        if want[0] in (Role.GIVE_WAY, Role.STAND_ON) and want[1] in (Role.GIVE_WAY, Role.STAND_ON):
            # a crossing seen in a mirror: the other is on the other side, the roles change hands, unless the
            # mirrored bearings fall in the doubt band (they do not move: the band is symmetric)
            assert (ma, mb) == (swap[want[0]], swap[want[1]])
            mirrored_pairs += 1
    assert mirrored_pairs > 20


def test_both_views_of_a_pair_are_complementary():
    """Equal information: the two vehicles evaluate the same expression (canonical order by id_rank), so
    each role is the other's counterpart; and two vehicles never both stand on, also when each sees the
    pair with bearings and positions off by less than the doubt band."""
    rng = np.random.default_rng(11)
    counterpart = {Role.GIVE_WAY: {Role.STAND_ON}, Role.STAND_ON: {Role.GIVE_WAY, Role.OVERTAKING},
                   Role.OVERTAKING: {Role.STAND_ON}, Role.HEAD_ON: {Role.HEAD_ON}, Role.DOUBT: {Role.DOUBT},
                   Role.NONE: {Role.NONE}}
    for a, b in random_pairs(600):
        ra, rb = pair_roles("asc1", a, "asc7", b, risk_m=RISK_M)
        rb2, ra2 = pair_roles("asc7", b, "asc1", a, risk_m=RISK_M)
        assert (ra, rb) == (ra2, rb2) and rb in counterpart[ra]
        # b's view: a's track off by up to 0.3 m and a course off by up to the band
        jitter = 0.95 * DOUBT_RAD * rng.uniform(-1, 1)
        a2 = Track(xy=a.xy + rng.uniform(-0.05, 0.05, 2), vel=a.vel, course=a.course + jitter, slow=a.slow)
        rb_view = pair_roles("asc7", b, "asc1", a2, risk_m=RISK_M)[0]
        assert not (ra.stands_on and rb_view.stands_on), (a, b)


def test_id_rank_is_the_same_in_every_process():
    """Not Python's hash (salted per process): another interpreter with another hash seed agrees."""
    import os
    import subprocess
    import sys

    code = "from vehicle.cooperation.collision import id_rank; print(id_rank('asc1'), id_rank('auv2'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONHASHSEED": "12345"}).stdout.split()
    assert [int(v) for v in out] == [id_rank("asc1"), id_rank("auv2")] and id_rank("asc1") != id_rank("asc2")


# ---- the shaped discs ------------------------------------------------------------------------------


def clearance_needed(centres, radius, direction, true_centre):
    """How far from the true centre, along ``direction``, the shaped disc reaches."""
    c, r = centres[0], radius[0]
    d = np.asarray(direction, float)
    # the s > 0 with |true + s d − c| = r
    w = true_centre - c
    b, cc = float(w @ d), float(w @ w) - r * r
    return -b + math.sqrt(b * b - cc)


def test_the_discs_of_each_role():
    R = CFG.radius_m(0.0)
    c = np.zeros((1, 2))
    r = np.full(1, R)
    port = np.array([0.0, 1.0])  # the own port side: +y
    ahead = np.array([1.0, 0.0])  # the stand-on's velocity: +x
    cs, rs = shaped_slot(Role.HEAD_ON, c, r, port, ahead, CFG)
    # with the neighbour on the own port side (the own vehicle at −y of it) the disc reaches R, the other way R + 2δ
    assert clearance_needed(cs, rs, (0, -1), c[0]) == pytest.approx(R)
    assert clearance_needed(cs, rs, (0, 1), c[0]) == pytest.approx(R + 2 * CFG.side_offset_m)
    cs, rs = shaped_slot(Role.GIVE_WAY, c, r, port, ahead, CFG)  # astern of the stand-on R, ahead R + 2a
    assert clearance_needed(cs, rs, (-1, 0), c[0]) == pytest.approx(R)
    assert clearance_needed(cs, rs, (1, 0), c[0]) == pytest.approx(R + 2 * CFG.give_way_ahead_m)
    cs, rs = shaped_slot(Role.STAND_ON, c, r, port, ahead, CFG)
    assert np.allclose(cs, c) and rs[0] == pytest.approx(R - 0.5 * CFG.margin_m)
    cs, rs = shaped_slot(Role.YIELD, c, r, port, ahead, CFG)
    assert clearance_needed(cs, rs, (0, -1), c[0]) == pytest.approx(R + CFG.margin_m)
    cs, rs = shaped_slot(Role.NONE, c, r, port, ahead, CFG)
    assert np.allclose(cs, c) and rs[0] == R
    # every shaped disc holds the true one (a vehicle keeping clear keeps at least R from the true centre)
    for role in Role:
        cs, rs = shaped_slot(role, c, r, port, ahead, CFG)
        for ang in np.linspace(0, 2 * math.pi, 36, endpoint=False):
            reach = clearance_needed(cs, rs, (math.cos(ang), math.sin(ang)), c[0])
            assert reach >= (R - 0.5 * CFG.margin_m if role.stands_on else R) - 1e-9


# ---- latching, the starboard offset, deadlocks ---------------------------------------------------------

LINE_E = (Line(origin=(-50.0, 0.0), direction=(1.0, 0.0)), SpeedProfile(unit="mps", base=1.0))
LINE_W = (Line(origin=(50.0, 0.0), direction=(-1.0, 0.0)), SpeedProfile(unit="mps", base=1.0))
LINE_N = (Line(origin=(0.0, -50.0), direction=(0.0, 1.0)), SpeedProfile(unit="mps", base=1.0))
LINE_S = (Line(origin=(0.0, 50.0), direction=(0.0, -1.0)), SpeedProfile(unit="mps", base=1.0))


def test_a_role_is_latched_through_the_manoeuvre_and_released_once_past():
    enc = Encounters(CFG, vid="a", profiles={"a": LINE_E, "b": LINE_N})
    a, b = track(-10, 0, 0.0), track(0, -10, math.pi / 2)
    assert enc.update(0.0, a, {"b": b}) == {"b": Role.GIVE_WAY}
    # a slows and turns to starboard to pass astern: the bearings leave the crossing sectors, the role stays
    a_turned, b_on = track(-4, -1.5, -0.8, 0.3), track(0, -4, math.pi / 2)
    assert enc.update(6.0, a_turned, {"b": b_on}) == {"b": Role.GIVE_WAY}
    # b has crossed ahead and the range opens beyond R + side_offset_m + 2 m: released, no role
    assert enc.update(12.0, track(-1, -2, 0.0), {"b": track(0, 6, math.pi / 2)}) == {"b": Role.NONE}
    assert enc.latched == {}


def test_the_starboard_offset_ramps_in_with_the_time_to_the_closest_approach():
    enc = Encounters(CFG, vid="a", profiles={"a": LINE_E, "b": LINE_W})
    for gap, want in ((24.0, 0.0), (14.0, -0.5 * CFG.pass_offset_m), (6.0, -CFG.pass_offset_m)):
        a, b = track(-gap / 2, 0, 0.0), track(gap / 2, 0, math.pi)  # closing at 2 m/s: t_cpa = gap / 2
        rs = enc.update(0.0, a, {"b": b})
        assert rs == {"b": Role.HEAD_ON} or gap > CFG.trigger_range_m
        assert enc.lateral_offset_m(a, {"b": b}, {"b": Role.HEAD_ON}) == pytest.approx(want)
    # overtaking: beside the overtaken by R + side_offset_m, on the side of the own path away from it
    enc = Encounters(CFG, vid="a", profiles={"a": LINE_E, "b": LINE_E})
    a, b = track(-2, 0, 0.0, 1.2), track(0, 1.0, 0.0, 0.5)  # b 1 m to port of a's path: pass it to starboard
    assert enc.lateral_offset_m(a, {"b": b}, {"b": Role.OVERTAKING}) == pytest.approx(-(RISK_M - 1.0))
    # the side is kept for the encounter: b drifting across a's path does not make a change sides
    drifted = track(0, -1.5, 0.0, 0.5)
    assert enc.lateral_offset_m(a, {"b": drifted}, {"b": Role.OVERTAKING}) == pytest.approx(-RISK_M)
    enc = Encounters(CFG, vid="a", profiles={"a": LINE_E, "b": LINE_E})  # a new encounter, b to starboard
    b = track(0, -1.5, 0.0, 0.5)
    assert enc.lateral_offset_m(a, {"b": b}, {"b": Role.OVERTAKING}) == pytest.approx(RISK_M - 1.5)
    assert enc.lateral_offset_m(a, {"b": b}, {"b": Role.GIVE_WAY}) == 0.0


def four_way(d: float = 3.0) -> dict[str, Track]:
    """Four vehicles stopped d from a point, facing it (from W, S, E, N)."""
    return {"w": track(-d, 0, 0.0, 0.02), "s": track(0, -d, math.pi / 2, 0.02), "e": track(d, 0, math.pi, 0.02),
            "n": track(0, d, -math.pi / 2, 0.02)}


def test_a_stalled_cluster_is_broken_in_one_order_by_every_member():
    profiles = {"w": LINE_E, "s": LINE_N, "e": LINE_W, "n": LINE_S}
    tracks = four_way()
    books = {v: Encounters(CFG, vid=v, profiles=profiles) for v in tracks}
    t, step = 0.0, 0.2
    broke = {}
    while t <= CFG.stall_time_s + 1.0:
        for v, book in books.items():
            book.update(t, tracks[v], {o: tr for o, tr in tracks.items() if o != v})
            if book.broke_now:
                broke.setdefault(v, t)
        t += step
    # every member broke it at the same step, stall_time_s after the stall began, and in the same order
    assert set(broke) == set(tracks) and len(set(broke.values())) == 1
    assert next(iter(broke.values())) == pytest.approx(CFG.stall_time_s, abs=step / 2)
    orders = {book.deadlock.order for book in books.values()}
    assert len(orders) == 1
    order = orders.pop()
    # symmetric arrivals: the rules rank all alike, so the id rank decides
    assert list(order) == sorted(tracks, key=lambda v: (id_rank(v), v))
    first = order[0]
    assert all(r is Role.PRIORITY for r in books[first].overrides.values())
    for v in order[1:]:
        assert books[v].overrides[first] is Role.YIELD
    # each yielding vehicle turns its heading reference to 120° starboard of the nearest one it yields to
    for i, v in enumerate(order[1:], start=1):
        others = {o: tr for o, tr in tracks.items() if o != v}
        phi = books[v].escape_heading_rad(tracks[v], others, books[v].overrides)
        nearest = min(order[:i], key=lambda o: (float(np.hypot(*(tracks[o].xy - tracks[v].xy))), o))
        d = tracks[nearest].xy - tracks[v].xy
        if np.hypot(*d) >= CFG.min_separation_m + 2 * CFG.margin_m + CFG.side_offset_m:  # out of its reach
            assert phi == 0.0
            continue
        want = math.atan2(d[1], d[0]) - 2 * math.pi / 3 - books[v].path_course(v, tracks[v].xy)
        assert math.cos(phi - want) == pytest.approx(1.0)


def test_a_vehicle_under_way_is_no_part_of_a_stall():
    """The stalled cluster is made of the vehicles not making progress: one stopped vehicle among three
    that pass it at their targets' speed is no deadlock, however long it waits."""
    profiles = {"w": LINE_E, "s": LINE_N, "e": LINE_W, "n": LINE_S}
    tracks = {v: track(*t.xy, t.course, 0.6) for v, t in four_way().items()}  # 0.6 of the targets' 1 m/s
    tracks["w"] = four_way()["w"]
    book = Encounters(CFG, vid="w", profiles=profiles)
    for k in range(60):
        book.update(0.2 * k, tracks["w"], {o: tr for o, tr in tracks.items() if o != "w"})
    assert book.cluster(tracks["w"], {o: tr for o, tr in tracks.items() if o != "w"}) == {"w"}
    assert book.breaks == 0 and not book.overrides


def test_the_own_track_is_the_own_last_packet():
    store = NeighbourPlans(CFG, vid="a", control_step_s=0.2, horizon=10, priors={"a": (0.0, 0.0, 0.0, 1.0)},
                           profiles={"a": LINE_E})
    own, _ = store.tracks(1.0, (5.0, 5.0))  # the prior (the scenario's start, straight at 1 m/s), not own_xy
    assert np.allclose(own.xy, (1.0, 0.0)) and np.allclose(own.vel, (1.0, 0.0))


# ---- the fallback inside an encounter -----------------------------------------------------------------


def make_mpc(**cfg) -> MPC:
    return MPC(path=LINE_E[0], speed=LINE_E[1], gains=FLCGains(delta=-0.2), inputs=InputSet(), cfg=MPCConfig(**cfg),
               control_step_s=0.2, variant=Controller.LMPC, separation=CFG)


def neighbour_at(xy, radius: float, n_sep: int = 2):
    centres = np.zeros((n_sep, 10, 2))
    radii = np.zeros((n_sep, 10))
    centres[0] = xy
    radii[0] = radius
    return centres, radii


def inp(eta, gamma: float) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=0.0, current=(0.0, 0.0), gamma=gamma, u_c=0.0)


def test_a_failed_solve_beside_a_neighbour_keeps_avoiding():
    mpc = make_mpc()
    mpc.set_neighbours(*neighbour_at((-40.0, 8.0), 3.0), near=True)
    good = mpc.step(inp((-50.0, 0.0, 0.0), 0.0))
    assert good.telemetry["fallback_kind"] == FallbackKind.NONE
    plan_good = mpc._good[mpc.ocp.xy_index]
    _force_failures(mpc)  # every later solve fails
    out = mpc.step(inp([*plan_good[1].tolist(), 0.0], 0.2))
    # the last plan, one stage on: its control w_1, and the plan from p_1
    assert out.telemetry["fallback_kind"] == FallbackKind.PLAN
    assert out.u_d == pytest.approx(float(mpc._good[mpc.ocp.idx_w[1]][0]))
    assert np.allclose(out.plan, plan_good[1:])
    # a neighbour now on that plan: the slow-down with a starboard turn
    mpc.set_neighbours(*neighbour_at(plan_good[4], 3.0), near=True)
    u_before = mpc._u_last
    out = mpc.step(inp([*plan_good[2].tolist(), 0.0], 0.4))
    assert out.telemetry["fallback_kind"] == FallbackKind.BRAKE
    assert out.u_d == pytest.approx(max(0.0, u_before - 0.5 * 0.2)) and out.r_d == pytest.approx(-0.25)
    # no neighbour within trigger_range_m: the FLC law, as in the thesis's failure policy
    mpc.set_neighbours(*neighbour_at((0.0, 0.0), 0.0), near=False)
    out = mpc.step(inp([*plan_good[3].tolist(), 0.0], 0.6))
    assert out.telemetry["fallback_kind"] == FallbackKind.FLC
    assert (out.u_d, out.r_d) == pytest.approx(mpc.last_problem.fallback)
    assert mpc.fallback_counts == {FallbackKind.FLC: 1, FallbackKind.PLAN: 1, FallbackKind.BRAKE: 1}


def _force_failures(mpc: MPC) -> None:
    """Every solve of ``mpc`` reports a failure (the solver's own result, its status replaced)."""
    from vehicle.control.runner import SolveStatus

    solve = mpc.solver.solve

    def failing(*args, **kw):
        res = solve(*args, **kw)
        res.status = SolveStatus.MAX_ITER
        return res

    mpc.solver.solve = failing


# ---- the encounter's reference shaping in the OCP, with every solver -----------------------------------


def test_the_reference_moves_along_the_left_normal_of_travel():
    """p_ref(γ, σ, (λ, cos φ, sin φ)) is the path point moved λ along the left normal of the direction of
    travel (a line: exactly (x, y + λ) heading east; a circle run clockwise: outwards by λ)."""
    from fleet.model.paths import Circle

    mpc = make_mpc()
    for g, lam in ((0.0, -3.0), (7.5, 2.0)):
        p, dp = mpc.ocp.reference_np(g, [], [lam, 1.0, 0.0])
        assert np.allclose(p, (-50.0 + g, lam)) and np.allclose(dp, (1.0, 0.0))
    cw = MPC(path=Circle(center=(0.0, 0.0), radius=10.0), speed=SpeedProfile(unit="mps", base=-1.0),
             gains=FLCGains(delta=-0.2), inputs=InputSet(), cfg=MPCConfig(), control_step_s=0.2,
             variant=Controller.LMPC, separation=CFG)
    p, _ = cw.ocp.reference_np(0.3, [], [1.5, 1.0, 0.0])  # left of clockwise travel is outwards
    assert np.allclose(p, 11.5 * np.array([math.cos(0.3), math.sin(0.3)]))


def shaped_problem(solver: str, shadow: str | None = None) -> MPC:
    """The L-MPC on the east line at (−50, 0), a neighbour 4 m ahead crossing, the reference 3 m to
    starboard and turned by −0.6 rad."""
    mpc = MPC(path=LINE_E[0], speed=LINE_E[1], gains=FLCGains(delta=-0.2), inputs=InputSet(),
              cfg=MPCConfig(solver=solver, solve_cap_ms=0.0), control_step_s=0.2, variant=Controller.LMPC,
              separation=CFG, shadow_solver=shadow)
    k = 0.2 * np.arange(1, 11)
    centres = np.zeros((2, 10, 2))
    radii = np.zeros((2, 10))
    centres[0] = np.c_[np.full(10, -46.0), -2.0 + 0.5 * k]
    radii[0] = 3.0
    mpc.set_neighbours(centres, radii, near=True, lateral_m=-3.0, heading_rad=-0.6, encounter=True)
    return mpc


def test_fatrop_and_ipopt_agree_on_the_shaped_ocp():
    mpc = shaped_problem("fatrop", shadow="ipopt")
    out = mpc.step(inp((-50.0, 0.0, 0.0), 0.0))
    t = out.telemetry
    assert t["solver_status"] == 0 and t["shadow_status"] == 0
    assert t["shadow_du"] <= 1e-3 and abs(t["shadow_dcost"]) <= 1e-4 * max(1.0, abs(t["cost"]))
    assert out.r_d < 0.0 and out.plan[-1][1] < -0.2  # the starboard offset and heading turn: to starboard


def test_the_rti_iterated_on_the_shaped_ocp_reaches_fatrop():
    from vehicle.control.mpc import make_runner
    from vehicle.control.runner import SolveStatus

    mpc = shaped_problem("fatrop")
    x = inp((-50.0, 0.0, 0.0), 0.0)
    prob = mpc.problem(x)
    guess = mpc.cold_guess(prob, x.current)
    ref = mpc.solver.solve(prob.p, guess)
    assert ref.status is SolveStatus.SUCCESS
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    rti.prev = ref
    xk = guess
    for _ in range(300):
        res = rti.solve(prob.p, xk)
        assert res.status is SolveStatus.SUCCESS, res.detail
        step = float(np.max(np.abs(res.x - xk)))
        xk = xk + 0.5 * (res.x - xk)
        if step < 1e-8:
            break
    w = mpc.ocp.idx_w[0]
    assert step < 1e-6 and np.max(np.abs(res.x[w] - ref.x[w])) < 1e-3


def test_a_disc_that_holds_the_own_position_shrinks_to_the_present_distance():
    """Already within a neighbour's disc (a bunched start, a neighbour that cut in): the slot's radius is
    the present distance to its shaped centre, so a plan may move away or along but not deeper."""
    store = NeighbourPlans(CFG, vid="a", control_step_s=0.2, horizon=10, profiles={"a": LINE_E, "b": LINE_N},
                           priors={"a": (0.0, 0.0, 0.0, 0.0), "b": (1.5, 0.0, math.pi / 2, 0.0)})
    centres, radii, used = store.slots(0.0, (0.0, 0.0))
    assert used == ["b"] and store.relaxed == 1
    assert radii[0] == pytest.approx(np.full(10, np.hypot(*centres[0][0])))  # the neighbour at rest: c_k = c_0
    assert radii[0][0] < CFG.radius_m(0.0)


# ---- four vehicles at one point, the pure cores in lockstep ----------------------------------------


def _pure_fleet(sc) -> tuple[float, dict, dict, dict]:
    """World + every VehicleCore of ``sc`` in one process, in lockstep (no processes, no bus: the fleet's
    pure cores). Packets, γ and trajectory alike, are delivered at the next tick to every destination, as
    the ideal channel delivers them at these ranges (an acoustic delay of < 30 ms, under one tick).
    Returns the smallest true distance of any pair over the ticks, the roles each vehicle held towards
    each other one, its FLC fallbacks while holding a role, and its true final position."""
    from fleet.bus.messages import Delivered, DeliveredTrajectory
    from vehicle.core import VehicleCore
    from world.sim import World

    world = World(sc)
    ids = sc.vehicle_ids
    cores = {vid: VehicleCore(sc, vid) for vid in ids}
    inbox: dict[str, list] = {vid: [] for vid in ids}
    traj: dict[str, list] = {vid: [] for vid in ids}
    held = {vid: {w: set() for w in ids if w != vid} for vid in ids}
    blind = dict.fromkeys(ids, 0)
    closest = math.inf
    for k in range(sc.ticks):
        cmds, nxt, nxt_traj = {}, {vid: [] for vid in ids}, {vid: [] for vid in ids}
        t_next = (k + 1) * sc.time.tick_s
        for vid, core in cores.items():
            res = core.step(k, world.measure(vid), tuple(inbox[vid]), tuple(traj[vid]))
            cmds[vid] = res.tau
            for pk in res.packets:
                for d in pk.dsts:
                    nxt[d].append(Delivered(packet=pk, t_arrival_s=t_next))
            for pk in res.trajectories:
                for d in pk.dsts:
                    nxt_traj[d].append(DeliveredTrajectory(packet=pk, t_arrival_s=t_next))
            tel = res.telemetry
            if tel is not None and sc.collision.enabled:
                now = {w: int(tel[f"role_{w}"]) for w in held[vid]}
                for w, r in now.items():
                    held[vid][w].add(r)
                blind[vid] += int(tel.get("fallback_kind", 0) == int(FallbackKind.FLC) and any(now.values()))
        inbox, traj = nxt, nxt_traj
        world.step(cmds)
        pos = [world.plants[vid].eta[:2] for vid in ids]
        closest = min(closest, min(math.dist(a, b) for i, a in enumerate(pos) for b in pos[i + 1:]))
    return closest, held, blind, {vid: world.plants[vid].eta.copy() for vid in ids}


def test_6d_four_vehicles_at_one_point_pass_round_it_pure_cores():
    """6d (W, S, E, N at 1 m/s, all targets at (0, 0) at t = 20 s), 40 s: each gives way to the vehicle on
    its starboard side, stands on for the one on its port side and meets the opposite one head-on (the
    sectors of docs/model.md "Right of way", worked by hand for this geometry); all four pass the point,
    none closer than min_separation_m − 0.1 m, all back on their lines, no FLC fallback in the encounter.
    Without the module the same cores drive through the point together (closer than 1 m)."""
    from fleet.scenario.config import load_scenario

    sc = load_scenario("6d", duration_s=40.0)
    closest, held, blind, final = _pure_fleet(sc)
    starboard = {"asc1": "asc2", "asc2": "asc3", "asc3": "asc4", "asc4": "asc1"}  # asc1 from W, asc2 from S, …
    opposite = {"asc1": "asc3", "asc2": "asc4", "asc3": "asc1", "asc4": "asc2"}
    for vid in sc.vehicle_ids:
        port = next(w for w, s in starboard.items() if s == vid)
        assert Role.GIVE_WAY in held[vid][starboard[vid]], (vid, held[vid])
        assert Role.STAND_ON in held[vid][port] and Role.HEAD_ON in held[vid][opposite[vid]], (vid, held[vid])
        assert blind[vid] == 0
        v = sc.vehicle(vid)
        direction = np.asarray(v.path.direction, float)
        assert float(np.dot(final[vid][:2], direction)) > 15.0  # through the point and on beyond it
        assert float(v.path.build().distance(final[vid][:2], 0.0)) < 0.5  # back on its line
    assert closest >= sc.collision.min_separation_m - 0.1
    closest_off, *_ = _pure_fleet(load_scenario("6d", duration_s=25.0, overrides=(("collision.enabled", False),)))
    assert closest_off < 1.0
