"""Tests of the MPC / L-MPC outer loop (vehicle/control/mpc.py) against independent answers: a numpy
Euler model, the closed-form V̇ and bounds of vehicle/control/flc.py, an independent closed-loop
simulation of scenario 2a with its obstacle, the saturated FLC law on forced failures, and the
reference solver IPOPT on the same problems."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fleet.model.paths import Circle, Line, Sinusoid, SpeedProfile
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import FieldError, ScenarioError, build
from vehicle.control.flc import FLCGains, InputSet, OuterInput, PathPoint, reference_law, vdot, vdot_ref
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolveStatus

U = InputSet()
GAINS = FLCGains(delta=-0.2)
TS = 0.2
LINE = Line(origin=(30.0, 30.0), direction=(0.7, 0.7))  # scenarios 1a, 2a
CIRCLE = Circle(center=(0.0, 0.0), radius=30.0)  # scenario 1b
ONE_MPS = SpeedProfile(unit="mps", base=1.0)
OBSTACLE_2A = (72.0, 72.0, 2.5)  # ⌀ 5 m on the 2a line at γ = 60 (the bench's choice)


def make(
    variant: Controller = Controller.LMPC,
    *,
    path=CIRCLE,
    speed=ONE_MPS,
    obstacles=(),
    shadow: str | None = None,
    **cfg,
) -> MPC:
    return MPC(path=path, speed=speed, gains=GAINS, inputs=U, cfg=MPCConfig(**cfg), obstacles=obstacles,
               control_step_s=TS, variant=variant, shadow_solver=shadow)  # fmt: skip


def inp(eta, gamma, current=(0.0, 0.0), v_r=0.0) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=v_r, current=current, gamma=gamma, u_c=0.0)


def point(path, speed, gamma) -> PathPoint:
    """The undetoured path point, computed here from fleet.model.paths alone."""
    px, py = path.p(gamma)
    dx, dy = path.dp(gamma)
    return PathPoint(p_ref=(float(px), float(py)), dp=(float(dx), float(dy)),
                     gamma_dot=float(speed.gamma_dot(path, gamma)))  # fmt: skip


# ---- prediction model (4.24) ---------------------------------------------------------------------


def _euler_numpy(path, speed, z, w, vc, uc, vt):
    x, y, psi, g = z
    gd = float(speed.gamma_dot(path, g)) + uc
    if vt:
        gd += w[2] / float(path.tangent_norm(g))
    return np.array([
        x + TS * (w[0] * math.cos(psi) + vc[0]),
        y + TS * (w[0] * math.sin(psi) + vc[1]),
        psi + TS * w[1],
        g + TS * gd,
    ])  # fmt: skip


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC_VT])
@pytest.mark.parametrize(
    "path,speed",
    [(CIRCLE, ONE_MPS), (Sinusoid(amplitude=10.0, wavenumber=0.1), SpeedProfile("mps", 1.0, 0.5, 0.1))],
    ids=["circle", "sinusoid"],
)
def test_prediction_model_matches_numpy_euler(variant, path, speed):
    mpc = make(variant, path=path, speed=speed)
    rng = np.random.default_rng(7)
    vt = variant is Controller.LMPC_VT
    for _ in range(50):
        z = rng.uniform([-50, -50, -7, -10], [50, 50, 7, 10])
        w = rng.uniform([0, -0.5, -1], [1.5, 0.5, 1])[: 3 if vt else 2]
        vc = rng.uniform(-0.3, 0.3, 2)
        uc = float(rng.uniform(-0.05, 0.05))
        got = np.asarray(mpc.ocp.model(z, w, vc, uc, 0.3)).ravel()  # v̂_r is ignored by the kinematic model
        np.testing.assert_allclose(got, _euler_numpy(path, speed, z, w, vc, uc, vt), rtol=1e-12, atol=1e-12)


# ---- stage cost: wrapped heading -----------------------------------------------------------------


def test_heading_error_is_wrapped():
    mpc = make(Controller.MPC, path=LINE, q=(2.0, 2.0, 0.1))
    g = 5.0
    px, py = LINE.p(g)
    psi_ref = LINE.heading(g)
    sigma = np.zeros(0)

    def cost(psi):
        return float(mpc.ocp.state_cost([px, py, psi, g], sigma))

    for eps in (1e-3, 0.05, 0.3):
        c_eps = cost(psi_ref + eps)
        assert cost(psi_ref + 2 * math.pi - eps) == pytest.approx(c_eps, rel=1e-9)
        assert cost(psi_ref - 4 * math.pi + eps) == pytest.approx(c_eps, rel=1e-9)
        assert c_eps == pytest.approx(0.1 * eps**2, rel=eps**2)  # 2(1 − cos ε) = ε² − ε⁴/12 + …
    assert cost(psi_ref) == pytest.approx(0.0, abs=1e-15)


# ---- the contractive constraint (4.31) -----------------------------------------------------------


def test_lmpc_meets_4_21_where_the_reference_law_is_inside_U():
    mpc = make(Controller.LMPC)
    checked = 0
    rng = np.random.default_rng(3)
    for _ in range(200):
        g = float(rng.uniform(0, 2 * math.pi))
        dr, dalong, dpsi = rng.uniform([-0.6, -0.6, -0.05], [0.6, 0.6, 0.05])
        px, py = CIRCLE.p(g + dalong / 30.0)
        eta = np.array([px * (1 + dr / 30), py * (1 + dr / 30), CIRCLE.heading(g) + dpsi])
        pt = point(CIRCLE, ONE_MPS, g)
        if not U.contains(*reference_law(eta, 0.0, (0.0, 0.0), pt, GAINS)):
            continue  # only states where the reference law is inside U
        mpc.reset()
        out = mpc.step(inp(eta, g))
        t = out.telemetry
        assert t["solver_status"] == SolveStatus.SUCCESS and t["fallback"] == 0.0
        assert t["slack"] <= 1e-7
        bound = vdot_ref(eta, pt, GAINS)  # (4.21), independent of the MPC
        assert t["vdot_bound"] == pytest.approx(bound, abs=1e-12)
        assert vdot(eta, out.u_d, out.r_d, 0.0, (0.0, 0.0), pt, GAINS) <= bound + 1e-6
        checked += 1
        if checked == 6:
            break
    assert checked == 6, "too few states with the reference law inside U"


def test_lmpc_meets_the_saturated_reference_bound_elsewhere():
    mpc = make(Controller.LMPC)
    for eta, g in [((35.0, 35.0, 0.0), 0.0), ((10.0, -5.0, 2.0), 0.5), ((45.0, 0.0, math.pi), 0.2)]:
        eta = np.array(eta)
        pt = point(CIRCLE, ONE_MPS, g)
        u_bar = reference_law(eta, 0.0, (0.0, 0.0), pt, GAINS)
        assert not U.contains(*u_bar), "the test state must saturate the reference law"
        mpc.reset()
        out = mpc.step(inp(eta, g))
        t = out.telemetry
        assert t["solver_status"] == SolveStatus.SUCCESS
        assert t["slack"] <= 1e-7
        bound = vdot(eta, *U.saturate(*u_bar), 0.0, (0.0, 0.0), pt, GAINS)
        assert t["vdot_bound"] == pytest.approx(bound, abs=1e-12)
        assert vdot(eta, out.u_d, out.r_d, 0.0, (0.0, 0.0), pt, GAINS) <= bound + 1e-6
        assert U.contains(out.u_d, out.r_d)


def test_mpc_and_lmpc_agree_where_the_contractive_constraint_is_inactive():
    found = 0
    for g, dr, dpsi in [(1.0, 2.0, 0.6), (1.0, -2.0, -0.6), (2.0, 1.0, -0.8), (3.0, -3.0, 0.9), (0.5, 0.0, 0.2)]:
        px, py = CIRCLE.p(g)
        eta = np.array([px * (1 + dr / 30), py * (1 + dr / 30), CIRCLE.heading(g) + dpsi])
        out_mpc = make(Controller.MPC).step(inp(eta, g))
        bound = out_mpc.telemetry["vdot_bound"]
        pt = point(CIRCLE, ONE_MPS, g)
        if vdot(eta, out_mpc.u_d, out_mpc.r_d, 0.0, (0.0, 0.0), pt, GAINS) > bound - 1e-3:
            continue  # MPC's control violates (or touches) the bound here: not a test state
        out_l = make(Controller.LMPC).step(inp(eta, g))
        assert out_l.telemetry["contractive_active"] == 0.0
        assert out_l.u_d == pytest.approx(out_mpc.u_d, abs=1e-4)
        assert out_l.r_d == pytest.approx(out_mpc.r_d, abs=1e-4)
        found += 1
    assert found >= 2, "too few states with an inactive contractive constraint"


# ---- obstacles, closed loop of scenario 2a -------------------------------------------------------


def _unicycle(eta, u, r, h):
    def f(e):
        return np.array([u * math.cos(e[2]), u * math.sin(e[2]), r])

    k1 = f(eta)
    k2 = f(eta + 0.5 * h * k1)
    k3 = f(eta + 0.5 * h * k2)
    k4 = f(eta + h * k3)
    return eta + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.full
@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC])
def test_2a_closed_loop_never_enters_the_obstacle(variant):
    mpc = make(variant, path=LINE, obstacles=(OBSTACLE_2A,))
    cx, cy, r_obs = OBSTACLE_2A
    keep_out = r_obs + mpc.cfg.vehicle_radius_m
    eta, g = np.array([10.0, 55.0, -math.pi]), 0.0
    min_actual = min_plan = math.inf
    for _ in range(round(90.0 / TS)):
        out = mpc.step(inp(eta, g))
        min_plan = min(min_plan, float(np.min(np.hypot(out.plan[:, 0] - cx, out.plan[:, 1] - cy))))
        for _ in range(20):
            eta = _unicycle(eta, out.u_d, out.r_d, TS / 20)
            min_actual = min(min_actual, math.hypot(eta[0] - cx, eta[1] - cy))
        g += TS * out.telemetry["gamma_dot"]
    assert mpc.fallbacks == 0
    assert min_plan > keep_out
    assert min_actual > keep_out
    # and it went past the obstacle (a vehicle parked in front of it would also pass the above)
    px, py = LINE.p(g)
    assert g > 80 and math.hypot(eta[0] - px, eta[1] - py) < 0.5


def test_detour_reference_clears_the_inflated_obstacle_and_leaves_the_path_elsewhere():
    mpc = make(Controller.MPC, path=LINE, obstacles=(OBSTACLE_2A,))
    cx, cy, r_obs = OBSTACLE_2A
    r_c = r_obs + mpc.cfg.vehicle_radius_m + mpc.cfg.obstacle_margin_m
    for sigma in (-1.0, 1.0):
        for g in np.linspace(40.0, 80.0, 401):
            p_mod = np.asarray(mpc.ocp.reference(g, [sigma])[0]).ravel()
            assert math.hypot(p_mod[0] - cx, p_mod[1] - cy) >= r_c
            if abs(g - 60.0) > 25.0:
                np.testing.assert_allclose(p_mod, LINE.p(g), atol=1e-12)


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC, Controller.LMPC_VT])
@pytest.mark.parametrize("solver", [None, "fatrop"])
def test_a_position_inside_the_margin_relaxes_the_obstacle_and_leads_out(variant, solver):
    """From inside the obstacle's margin, facing its centre: the plan keeps the distance it has and leads
    out. By default (the RTI) its first QP fails there and fatrop, its backup, solves the step; the RTI
    then goes on from that solution."""
    cx, cy, r_obs = OBSTACLE_2A
    mpc = make(variant, path=LINE, obstacles=(OBSTACLE_2A,), solver=solver)
    assert mpc.solver_name == (solver or "rti")
    d0 = r_obs + mpc.cfg.vehicle_radius_m + 0.2  # inside the 0.5 m margin
    eta = np.array([cx - d0 / math.sqrt(2), cy - d0 / math.sqrt(2), math.pi / 4])  # facing the centre
    g = (eta[0] - 30.0) / 0.7 + 2.0
    out = mpc.step(inp(eta, g))
    assert out.telemetry["solver_status"] == SolveStatus.SUCCESS and out.telemetry["fallback"] == 0.0
    assert out.telemetry["obstacle_relaxed"] == 1.0
    dist = np.hypot(out.plan[:, 0] - cx, out.plan[:, 1] - cy)
    assert np.all(dist >= d0 - 1e-5)
    assert mpc.backup_solves == (1 if solver is None else 0)
    for _ in range(5):  # a few steps along the plan: the primary solver (the RTI by default) takes over
        eta, g = [*out.plan[1].tolist(), float(eta[2]) + TS * out.r_d], g + TS * out.telemetry["gamma_dot"]
        out = mpc.step(inp(np.array(eta), g))
        assert out.telemetry["solver_status"] == SolveStatus.SUCCESS
    assert mpc.backup_solves == (1 if solver is None else 0) and mpc.fallbacks == 0


# ---- failures --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cfg,status",
    [({"max_iter": 1}, SolveStatus.MAX_ITER), ({"budget_ms": 1e-9}, SolveStatus.OVER_BUDGET)],
    ids=["max_iter", "budget"],
)
@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_forced_failure_applies_the_saturated_flc_law(cfg, status, solver):
    mpc = make(Controller.LMPC, solver=solver, **cfg)
    for k, (eta, g) in enumerate([((35.0, 35.0, 0.0), 0.0), ((34.0, 36.0, 0.3), 0.1)], start=1):
        eta = np.array(eta)
        out = mpc.step(inp(eta, g))
        expected = U.saturate(*reference_law(eta, 0.0, (0.0, 0.0), point(CIRCLE, ONE_MPS, g), GAINS))
        assert out.telemetry["solver_status"] == status
        assert out.telemetry["fallback"] == 1.0
        assert (out.u_d, out.r_d) == pytest.approx(expected, abs=1e-12)
        assert mpc.fallbacks == k and out.telemetry["fallbacks"] == k


# ---- solvers ---------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC, Controller.LMPC_VT])
def test_fatrop_and_ipopt_agree(variant):
    states = [
        (CIRCLE, (), (28.0, 5.0, 1.7), 0.1),
        (CIRCLE, (), (0.0, 33.0, math.pi), 1.5),
        (LINE, (OBSTACLE_2A,), (66.0, 66.5, 0.8), 51.0),  # approaching the obstacle, detour active
        (LINE, (OBSTACLE_2A,), (40.0, 42.0, 0.5), 15.0),
    ]
    for path, obstacles, eta, g in states:
        mpc = make(variant, path=path, obstacles=obstacles, solver="fatrop", shadow="ipopt")
        t = mpc.step(inp(eta, g)).telemetry
        assert t["solver_status"] == SolveStatus.SUCCESS and t["shadow_status"] == SolveStatus.SUCCESS
        assert t["shadow_du"] <= 1e-3, (eta, g)
        assert abs(t["shadow_dcost"]) <= 1e-4 * max(1.0, abs(t["cost"]))


def test_sqpmethod_is_selectable():
    t = make(Controller.LMPC, solver="sqpmethod").step(inp((28.0, 5.0, 1.7), 0.1)).telemetry
    assert t["solver_status"] in {int(s) for s in SolveStatus}


def test_lmpc_vt_keeps_the_target_speed_change_bounded():
    mpc = make(Controller.LMPC_VT, vt_max_mps=0.5)
    out = mpc.step(inp((35.0, 35.0, 0.0), 0.0))
    t = out.telemetry
    assert abs(t["v_target_mps"]) <= 0.5 + 1e-9
    assert t["v_gamma"] == pytest.approx(t["v_target_mps"] / 30.0, rel=1e-12)  # γ-units/s on R = 30 m
    assert t["gamma_dot"] == pytest.approx((1.0 + t["v_target_mps"]) / 30.0, rel=1e-9)
    assert t["variant"] == 3.0


def test_a_heading_on_another_branch_gives_the_same_control():
    mpc = make(Controller.LMPC)
    eta, g = np.array([29.0, 3.0, 1.6]), 0.1
    first = mpc.step(inp(eta, g))
    again = mpc.step(inp(eta + np.array([0.0, 0.0, 2 * math.pi]), g))  # warm start from a plan 2π away
    assert again.telemetry["solver_status"] == SolveStatus.SUCCESS
    assert again.telemetry["iterations"] <= first.telemetry["iterations"]
    assert (again.u_d, again.r_d) == pytest.approx((first.u_d, first.r_d), abs=1e-5)


def test_telemetry_keys_and_plan():
    out = make(Controller.LMPC, shadow="ipopt").step(inp((35.0, 35.0, 0.0), 0.0))
    keys = {"vdot", "vdot_bound", "vdot_ref", "slack", "solver_status", "iterations", "solve_ms", "fallback",
            "saturated", "lyapunov", "variant", "shadow_solve_ms", "shadow_status", "shadow_du"}  # fmt: skip
    assert keys <= set(out.telemetry)
    assert all(isinstance(v, float) for v in out.telemetry.values())
    assert out.plan.shape == (11, 2)
    np.testing.assert_allclose(out.plan[0], [35.0, 35.0], atol=1e-9)


# ---- configuration errors ----------------------------------------------------------------------


def test_unknown_solver_is_a_clear_error():
    with pytest.raises(FieldError, match=r"unknown solver 'snopt' \(choose from fatrop, ipopt, sqpmethod, rti\)"):
        MPCConfig(solver="snopt").validate()
    with pytest.raises(FieldError, match="unknown solver 'snopt'"):
        make(solver="snopt")
    with pytest.raises(FieldError, match="shadow_solver: unknown solver 'qp'"):
        make(shadow="qp")
    with pytest.raises(ScenarioError, match=r"mpc\.solver: unknown solver 'snopt'"):
        build(MPCConfig, {"solver": "snopt"}, key="mpc", file="x.toml")


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"horizon": 0}, "horizon: must be at least 1"),
        ({"budget_ms": 0.0}, "budget_ms: must be a positive"),
        ({"slack_weight": 0.0}, "slack_weight: must be positive"),
        ({"max_iter": 0}, "max_iter: must be at least 1"),
        ({"vehicle_radius_m": -1.0}, "vehicle_radius_m: cannot be negative"),
    ],
)
def test_bad_config_values_are_rejected(kwargs, match):
    with pytest.raises(FieldError, match=match):
        MPCConfig(**kwargs).validate()


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="variant must be mpc, lmpc or lmpc-vt"):
        make(Controller.FLC)
    mpc = make(Controller.LMPC)
    with pytest.raises(ValueError, match="u_c_stages needs 10 values"):
        mpc.step(inp((35.0, 35.0, 0.0), 0.0), u_c_stages=[0.0] * 3)


# ---- the path's offset is a parameter: one NLP for every vehicle on a path of the same shape -----------

@pytest.mark.parametrize("path, moved", [
    (LINE, Line(origin=(-40.0, 15.0), direction=LINE.direction)),
    (CIRCLE, Circle(center=(25.0, -60.0), radius=CIRCLE.radius)),
])
def test_a_translated_path_has_the_same_nlp_and_the_translated_solution(path, moved):
    """The NLP of a path moved by d is the same CasADi function (so one compiled library serves both,
    vehicle/solvers/cache.py), its p ends with the path's own offset, its numeric reference is the moved
    path, and the same state moved by d gets the same controls (the problem is translation-invariant)."""
    a, b = make(path=path), make(path=moved)
    fa, fb = (ca.Function("nlp", [m.ocp.nlp["x"], m.ocp.nlp["p"]], [m.ocp.nlp["f"], m.ocp.nlp["g"]]) for m in (a, b))
    assert fa.serialize() == fb.serialize()
    off_a = np.asarray(getattr(path, "origin", getattr(path, "center", None)), float)
    off_b = np.asarray(getattr(moved, "origin", getattr(moved, "center", None)), float)
    d = off_b - off_a
    g = 1.3
    assert np.allclose(np.asarray(b.ocp.reference(g, [])[0]).ravel(), np.asarray(moved.p(g)), atol=1e-12)
    px, py = path.p(g)
    eta = np.array([px + 1.5, py - 2.0, path.heading(g) + 0.4])
    out_a = a.step(inp(eta, g))
    out_b = b.step(inp(eta + np.array([d[0], d[1], 0.0]), g))
    assert a.problem(inp(eta, g)).p[-2:] == pytest.approx(off_a)
    assert out_a.u_d == pytest.approx(out_b.u_d, abs=1e-6)
    assert out_a.r_d == pytest.approx(out_b.r_d, abs=1e-6)
