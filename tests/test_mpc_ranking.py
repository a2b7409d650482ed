"""The plain MPC's idle basin and the pursuit-rollout initial guess that leaves it (vehicle/control/mpc.py,
docs/decisions.md "MPC ranking"), and the "sway" prediction model — pure core, no processes.

Independent answers: the same OCP solved by IPOPT, the NLP's own constraint function evaluated at the
guess, a numpy Euler model with the sway, and a kinematic closed loop against the FLC."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fleet.model.paths import Circle, Line, SpeedProfile
from fleet.model.vehicles import MEDUSA
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.flc import FLC, FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolveStatus

U = InputSet()
GAINS = FLCGains(delta=-0.2)
TS = 0.2
CIRCLE = Circle(center=(0.0, 0.0), radius=30.0)  # scenario 1b
LINE = Line(origin=(30.0, 30.0), direction=(0.7, 0.7))  # scenario 1a
ONE_MPS = SpeedProfile(unit="mps", base=1.0)
START_1B = (35.0, 35.0, 0.0)


def make(variant=Controller.MPC, path=CIRCLE, hydro=None, **cfg) -> MPC:
    return MPC(path=path, speed=ONE_MPS, gains=GAINS, inputs=U, cfg=MPCConfig(**cfg), control_step_s=TS,
               variant=variant, hydro=hydro)  # fmt: skip


def inp(eta, gamma=0.0, v_r=0.0, current=(0.0, 0.0)) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=v_r, current=current, gamma=gamma, u_c=0.0)


def controls(mpc: MPC, x: np.ndarray) -> np.ndarray:
    return np.array([x[i] for i in mpc.ocp.idx_w])


# ---- the idle basin at the 1b start --------------------------------------------------------------


def test_1b_start_the_ocp_does_not_return_u_zero_and_its_cost_is_lower_than_idling():
    default, literal = make(solver="fatrop"), make(guess="warm", solver="fatrop")  # the NLP's basins
    x = inp(START_1B)
    default.step(x)
    literal.step(x)
    w_def, w_lit = controls(default, default.last_result.x), controls(literal, literal.last_result.x)
    # the shifted-warm-start search (the cold guess holds the FLC law, which idles here) idles …
    assert np.max(w_lit[:, 0]) < 0.05
    # … while the default's plan drives at u_max within the horizon, at a lower cost of the same OCP
    assert np.max(w_def[:, 0]) > 1.4
    assert default.last_result.f < literal.last_result.f - 100.0
    # IPOPT started from the pursuit guess reaches the same point: it is a basin of the OCP, not a
    # solver artefact
    ip = make(solver="ipopt")
    prob = ip.problem(x)
    res = ip.solver.solve(prob.p, ip.pursuit_guess(prob, x.current))
    assert res.status is SolveStatus.SUCCESS
    assert res.f == pytest.approx(default.last_result.f, rel=1e-5)


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC, Controller.LMPC_VT])
@pytest.mark.parametrize("model,v_r", [("kinematic", 0.0), ("sway", 0.2), ("sway-model", 0.2)])
def test_pursuit_guess_is_feasible_for_the_dynamics_and_the_input_set(variant, model, v_r):
    mpc = make(variant, model=model, hydro=MEDUSA)
    ocp = mpc.ocp
    g_fun = ca.Function("g", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["g"]])
    rng = np.random.default_rng(3)
    for _ in range(20):
        eta = rng.uniform([-80, -80, -7], [80, 80, 7])
        x = inp(eta, gamma=float(rng.uniform(-3, 3)), v_r=v_r, current=tuple(rng.uniform(-0.3, 0.3, 2)))
        prob = mpc.problem(x)
        xg = mpc.pursuit_guess(prob, x.current)
        g = np.asarray(g_fun(xg, prob.p)).ravel()
        for rows in [*ocp.idx_gap, ocp.idx_init]:  # z_{k+1} − F(z_k, w_k) = 0 and z_0 = ẑ_0
            np.testing.assert_allclose(g[rows], 0.0, atol=1e-9)
        assert np.all(xg >= ocp.lbx - 1e-12) and np.all(xg <= ocp.ubx + 1e-12)


# ---- closed loop on the kinematic model: the thesis's ranking --------------------------------------


def closed_loop(ctrl, path, start, duration_s=70.0):
    """(settle time, longest idle stretch far from the path) of an Euler-simulated kinematic vehicle."""
    z, g = np.array(start, float), 0.0
    settle, idle, idle_max = None, 0.0, 0.0
    for k in range(int(duration_s / TS)):
        out = ctrl.step(inp(z, g))
        u, r = out.u_d, out.r_d
        for _ in range(4):
            z = z + TS / 4 * np.array([u * math.cos(z[2]), u * math.sin(z[2]), r])
            g += TS / 4 * float(ONE_MPS.gamma_dot(path, g))
        p = np.array([float(v) for v in path.p(path.closest_gamma(z[:2], g))])
        ct = float(np.linalg.norm(z[:2] - p))
        settle = None if ct >= 0.5 else (settle if settle is not None else (k + 1) * TS)
        idle = idle + TS if (u < 0.05 and abs(r) < U.r_max / 2 and ct > 2.0) else 0.0
        idle_max = max(idle_max, idle)
    return settle, idle_max


@pytest.mark.full
@pytest.mark.parametrize("path,start", [(CIRCLE, START_1B), (LINE, (55.0, 10.0, -math.pi / 2))], ids=["1b", "1a"])
def test_closed_loop_mpc_is_no_slower_than_lmpc_which_beats_flc(path, start):
    t_flc, _ = closed_loop(FLC(path=path, speed=ONE_MPS, gains=GAINS, inputs=U), path, start)
    t_lmpc, _ = closed_loop(make(Controller.LMPC, path=path), path, start)
    t_mpc, idle = closed_loop(make(path=path), path, start)
    assert t_mpc <= t_lmpc + 1.0
    assert t_lmpc < t_flc
    assert idle <= 3.0


# ---- the "sway" prediction model ------------------------------------------------------------------


def test_sway_model_with_zero_sway_gives_the_kinematic_solution():
    x = inp((40.0, -5.0, 2.0), gamma=0.1, v_r=0.0, current=(0.1, -0.05))
    for variant in (Controller.MPC, Controller.LMPC):
        a, b = make(variant, model="kinematic", solver="fatrop"), make(variant, model="sway")  # both converged
        a.step(x)
        b.step(x)
        np.testing.assert_allclose(b.last_result.x, a.last_result.x, atol=1e-8)


def test_sway_model_adds_the_integrated_sway_to_the_predicted_positions():
    kin, sway = make(model="kinematic"), make(model="sway")
    v_r, vc = 0.3, (0.1, -0.2)
    rng = np.random.default_rng(5)
    z_k = z_s = np.array([10.0, 20.0, 0.4, 0.2])
    drift = np.zeros(2)
    for _ in range(10):
        w = rng.uniform([0.0, -0.5], [1.5, 0.5])
        psi = float(z_k[2])
        drift += TS * v_r * np.array([-math.sin(psi), math.cos(psi)])  # R(ψ)(0, v_r)
        z_k = np.asarray(kin.ocp.model(z_k, w, vc, 0.0, v_r)).ravel()
        z_s = np.asarray(sway.ocp.model(z_s, w, vc, 0.0, v_r)).ravel()
        np.testing.assert_allclose(z_s[:2] - z_k[:2], drift, atol=1e-12)
        np.testing.assert_allclose(z_s[2:], z_k[2:], atol=1e-12)
    # and the solver sees it: with v̂_r ≠ 0 the two plans differ
    x = inp((40.0, -5.0, 2.0), gamma=0.1, v_r=v_r)
    kin.step(x)
    sway.step(x)
    assert np.max(np.abs(sway.plan(sway.last_result.x) - kin.plan(kin.last_result.x))) > 0.05


def test_unknown_model_and_guess_are_rejected():
    with pytest.raises(FieldError, match="unknown prediction model"):
        MPCConfig(model="dynamic").validate()
    with pytest.raises(FieldError, match="unknown initial guess"):
        MPCConfig(guess="random").validate()


def test_sway_model_propagates_the_nominal_sway_row():
    from vehicle.control.ocp import sway_rate

    mpc = MPC(path=CIRCLE, speed=ONE_MPS, gains=GAINS, inputs=U, cfg=MPCConfig(model="sway-model"),
              control_step_s=TS, variant=Controller.LMPC, hydro=MEDUSA)  # fmt: skip
    rng = np.random.default_rng(9)
    for _ in range(20):
        z = rng.uniform([-50, -50, -7, -3, -0.5], [50, 50, 7, 3, 0.5])
        w = rng.uniform([0.0, -0.5], [1.5, 0.5])
        got = np.asarray(mpc.ocp.model(z, w, (0.1, 0.0), 0.0, 0.7)).ravel()  # v̂_r param unused: v is z[4]
        x, y, psi, _, v = z
        assert got[0] == pytest.approx(x + TS * (w[0] * math.cos(psi) - v * math.sin(psi) + 0.1), abs=1e-12)
        assert got[1] == pytest.approx(y + TS * (w[0] * math.sin(psi) + v * math.cos(psi)), abs=1e-12)
        # the sway row of vehicle/estimation/sway.py (|·| unsmoothed) over one Euler step, to the smoothing's 1e-3
        p = MEDUSA
        vdot = (-(p.m - p.Xu_dot) * w[0] * w[1] - (-p.Yv - p.Yvv * abs(v)) * v - (-p.Yr - p.Yrr * abs(w[1])) * w[1]) \
            / (p.m - p.Yv_dot)  # fmt: skip
        assert got[4] == pytest.approx(v + TS * vdot, abs=1e-3 * TS)
        assert got[4] == pytest.approx(v + TS * sway_rate(p, v, w[0], w[1]), abs=1e-12)
    out = mpc.step(inp((40.0, -5.0, 2.0), gamma=0.1, v_r=0.2))
    assert out.telemetry["solver_status"] == SolveStatus.SUCCESS
    with pytest.raises(FieldError, match="hydrodynamic"):
        make(model="sway-model")
