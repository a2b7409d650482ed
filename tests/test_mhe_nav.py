"""Tests of the sway-aware MHE (vehicle/estimation/mhe_nav.py) on a simulated 3-DOF plant, no processes.

Independent references: the world's plant (world/plant.py) for the model and the actuator
limiter, the simulated truth (seeded noise) for the estimates, IPOPT for fatrop's solutions."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fleet.model.vehicles import MARES, MEDUSA
from fleet.scenario.config import load_scenario
from fleet.scenario.estimation import MHEConfig, MHEModel, MHESolver, VelocityInput
from fleet.scenario.schema import ScenarioError
from vehicle.control.inner import InnerLoop
from vehicle.estimation.mhe_nav import (
    ActuatorModel,
    NavMHE,
    discrete_model,
    gauss_newton_step,
    model_rhs,
    rti_window,
)
from world.plant import ActuatorLimits, Plant, derivatives

SIGMA2_ETA = (0.1, 0.1, 0.01)  # scenario 4 [m², m², rad²]
CURRENT = (-0.2, 0.05)  # known current [m/s]


# ---- the model against the plant ---------------------------------------------------------------


@pytest.mark.parametrize("sway_kinematics", [True, False])
@pytest.mark.parametrize("p", [MEDUSA, MARES], ids=["medusa", "mares"])
def test_model_matches_the_plant(p, sway_kinematics):
    f = model_rhs(p, sway_kinematics=sway_kinematics)
    rng = np.random.default_rng(3)
    for _ in range(20):
        eta = rng.uniform([-50, -50, -4], [50, 50, 4])
        nu = rng.uniform([-0.5, -0.5, -0.6], [1.5, 0.5, 0.6])
        c = rng.uniform(-0.3, 0.3, 2)
        tau = rng.uniform([-20, -5], [40, 5])
        ours = np.asarray(f(np.concatenate([eta, nu, c]), tau)).ravel()
        ref = derivatives(p, np.concatenate([eta, nu]), tau[0], tau[1], c, sway_kinematics=sway_kinematics)
        np.testing.assert_allclose(ours[:6], ref, rtol=1e-10, atol=1e-12)
        assert ours[6] == ours[7] == 0.0  # constant current


def test_actuator_model_matches_the_world_limiter():
    lim = dict(tau_u_min_n=-30.0, tau_u_max_n=60.0, tau_r_max_nm=8.0, tau_u_rate_n_per_s=200.0,
               tau_r_rate_nm_per_s=100.0)
    ours = ActuatorModel(**lim, substep_s=0.01)
    plant = Plant(MARES, eta0=(0, 0, 0), limits=ActuatorLimits(**lim), step_s=0.01)
    rng = np.random.default_rng(0)
    for _ in range(200):
        cmd = rng.uniform([-50, -15], [90, 15])
        ours.apply(cmd[0], cmd[1], 0.05)
        plant.step(cmd[0], cmd[1], 0.05)
        assert ours.tau == pytest.approx(plant.tau_applied, abs=1e-12)


# ---- closed-loop simulation: a Mares on a circle, τ from the inner loop ----------------------------


def simulate(cfg: MHEConfig, *, seconds: float = 120.0, seed: int = 1, sway_kinematics: bool = True,
             extra: tuple[MHESolver, ...] = (), sigma2_nu=(0.0, 0.0), turn_s: float = 30.0) -> dict:
    """Inner loop tracks u_d = 1 m/s and a turn r_d (R = 35 m, plus a hard 0.5 rad/s turn for 6 s from
    ``turn_s``);
    the MHE sees noisy poses every 0.1 s, the commands (or noisy speeds) and the applied τ."""
    mhes = {None: NavMHE(cfg, params=MARES, sigma2_eta=SIGMA2_ETA, sigma2_nu=sigma2_nu,
                         sway_kinematics=sway_kinematics)}
    for kind in extra:
        mhes[kind] = NavMHE(cfg, params=MARES, sigma2_eta=SIGMA2_ETA, sigma2_nu=sigma2_nu,
                            sway_kinematics=sway_kinematics, solver=kind)
    plant = Plant(MARES, eta0=(35.0, 0.0, math.pi / 2), limits=ActuatorLimits.unlimited(), current_xy=CURRENT,
                  sway_kinematics=sway_kinematics)
    inner = InnerLoop(MARES)
    rng = np.random.default_rng(seed)
    tick, taus = 0.05, []
    rows: dict = {k: [] for k in mhes}
    truth, meas = [], []
    for k in range(round(seconds / tick)):
        t = k * tick
        u_d, r_d = 1.0, (0.5 if turn_s <= t < turn_s + 6.0 else 1.0 / 35.0)
        nu = plant.nu_r
        if k % 2 == 0:
            z = plant.eta + rng.standard_normal(3) * np.sqrt(SIGMA2_ETA)
            z[2] = math.atan2(math.sin(z[2]), math.cos(z[2]))  # a compass reads (−π, π]
            z_nu = nu[[0, 2]] + rng.standard_normal(2) * np.sqrt(sigma2_nu)
            u_m = z_nu if cfg.velocity_input is VelocityInput.MEASUREMENT else (u_d, r_d)
            tau = np.mean(taus, axis=0) if taus else np.zeros(2)
            taus = []
            for key, m in mhes.items():
                rows[key].append(m.step(z, u_m, tau).state)
            truth.append(np.concatenate([plant.eta, nu, CURRENT]))
            meas.append(z)
        tau_k = inner.step(u_d, r_d, nu[0], nu[2])
        taus.append(tau_k)
        plant.step(*tau_k, tick)
    return {"t": np.arange(len(truth)) * 0.1, "truth": np.array(truth), "meas": np.array(meas),
            "est": {k: np.array(v) for k, v in rows.items()}, "mhe": mhes}


def dyn_cfg(**kw) -> MHEConfig:
    base = dict(enabled=True, model=MHEModel.DYNAMIC, velocity_input=VelocityInput.COMMAND, arrival_cost=True,
                tol=1e-6)
    return MHEConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def with_arrival():
    return simulate(dyn_cfg(), seconds=80.0)


@pytest.fixture(scope="module")
def without_arrival():
    return simulate(dyn_cfg(arrival_cost=False), seconds=80.0)


def errors(run, key=None, after_s=45.0):
    sel = run["t"] >= after_s
    e, x = run["est"][key][sel], run["truth"][sel]
    return {
        "current": np.hypot(e[:, 6] - x[:, 6], e[:, 7] - x[:, 7]),
        "sway": e[:, 4] - x[:, 4],
        "pos": np.hypot(e[:, 0] - x[:, 0], e[:, 1] - x[:, 1]),
        "pos_raw": np.hypot(run["meas"][sel, 0] - x[:, 0], run["meas"][sel, 1] - x[:, 1]),
    }


def test_current_and_sway_converge(with_arrival):
    e = errors(with_arrival)
    assert with_arrival["mhe"][None].failures == 0
    assert np.mean(e["current"]) < 0.02  # 10 % of the 0.2 m/s current, 9–44 s after the hard turn
    assert abs(np.mean(e["sway"])) < 0.01  # true sway ≈ −0.09 m/s on this circle
    assert np.sqrt(np.mean(e["sway"] ** 2)) < 0.03
    assert np.sqrt(np.mean(e["pos"] ** 2)) < 0.5 * np.sqrt(np.mean(e["pos_raw"] ** 2))


def test_the_hard_turn_goes_to_sway_not_current(with_arrival):
    """The thesis's observer reads a sideslip as current; here the slip of a 0.5 rad/s turn
    (|v_r| up to ~0.24 m/s) must stay in v̂_r."""
    run = with_arrival
    sel = (run["t"] >= 30.0) & (run["t"] < 40.0)
    x, e = run["truth"][sel], run["est"][None][sel]
    assert np.max(np.abs(x[:, 4])) > 0.2
    assert np.max(np.hypot(e[:, 6] - x[:, 6], e[:, 7] - x[:, 7])) < 0.05
    assert np.max(np.abs(e[:, 4] - x[:, 4])) < 0.06


@pytest.mark.full
def test_the_arrival_cost_matters(with_arrival, without_arrival):
    on, off = errors(with_arrival), errors(without_arrival)
    # one second of noisy positions cannot tell a 0.2 m/s current from noise
    assert np.mean(off["current"]) > 5 * np.mean(on["current"])
    assert np.sqrt(np.mean(off["pos"] ** 2)) > np.sqrt(np.mean(on["pos"] ** 2))


@pytest.mark.full
@pytest.mark.parametrize("kind", [MHESolver.GAUSS_NEWTON, MHESolver.FATROP])
def test_solver_matches_ipopt(kind):
    run = simulate(dyn_cfg(solver=kind), seconds=12.0, extra=(MHESolver.IPOPT,))
    a, b = run["est"][None], run["est"][MHESolver.IPOPT]
    assert run["mhe"][None].kind is kind
    assert run["mhe"][MHESolver.IPOPT].failures == 0 and run["mhe"][None].failures == 0
    np.testing.assert_allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("n", [1, 4, 10])
@pytest.mark.parametrize("speeds_measured", [True, False])
def test_riccati_step_is_the_dense_gauss_newton_step(n, speeds_measured):
    """The Riccati recursion's step against −(JᵀJ + D)⁻¹ g built in numpy from the rollout's Jacobian
    (CasADi AD of the single-shooting residual: a second code path), V and λ² = −gᵀd too."""
    f = discrete_model(MARES, 0.1)
    w_z = np.array([10.0, 10.0, 100.0, 10.0, 100.0]) if speeds_measured else np.array([10.0, 10.0, 100.0, 0.0, 0.0])
    w_w = 1.0 / np.array([1e-4, 1e-4, 1e-4, 1e-7, 1e-7])
    step = gauss_newton_step(n, f, w_z=w_z, w_w=w_w)
    nth = 8 + 5 * n
    th = ca.SX.sym("th", nth)
    z, tau = ca.SX.sym("z", 5, n + 1), ca.SX.sym("tau", 2, n)
    xs = [th[:8]]
    for i in range(n):
        xs.append(f(xs[i], tau[:, i]) + ca.vertcat(ca.SX(3, 1), th[8 + 5 * i:13 + 5 * i]))
    rows = np.flatnonzero(w_z > 0)
    h_rows = np.array([0, 1, 2, 3, 5])[rows]
    r = ca.vertcat(*[np.sqrt(w_z[rows]) * (z[list(rows), i] - xs[i][list(h_rows)]) for i in range(n + 1)])
    res_jac = ca.Function("rj", [th, z, tau], [r, ca.jacobian(r, th)])
    rng = np.random.default_rng(n)
    for _ in range(3):
        thv = rng.normal(size=nth) * 0.05
        thv[3] = 1.0
        zv, tv = rng.normal(size=(5, n + 1)), rng.normal(size=(2, n)) * 5.0
        x_bar = rng.normal(size=8)
        a = rng.normal(size=(8, 8))
        p_inv = a @ a.T + np.eye(8)
        rv, jac = (np.asarray(m) for m in res_jac(thv, zv, tv))
        rv = rv.ravel()
        e0, ww = thv[:8] - x_bar, np.tile(w_w, n)
        hess = jac.T @ jac + np.diag(np.concatenate([np.zeros(8), ww]))
        hess[:8, :8] += p_inv
        grad = jac.T @ rv + np.concatenate([p_inv @ e0, ww * thv[8:]])
        d_ref = -np.linalg.solve(hess, grad)
        v, d, lam2 = (np.asarray(m).ravel() for m in step(thv, zv, tv, x_bar, p_inv))
        assert v[0] == pytest.approx(rv @ rv + e0 @ p_inv @ e0 + ww @ thv[8:] ** 2, rel=1e-12)
        np.testing.assert_allclose(d, d_ref, rtol=1e-7, atol=1e-9 * np.max(np.abs(d_ref)))
        assert lam2[0] == pytest.approx(-grad @ d_ref, rel=1e-7)


def test_the_real_time_iteration_follows_the_converged_window():
    """One Gauss-Newton step per sample (solver = "rti") against the window iterated to λ² ≤ 1e-6 on the
    same samples: the estimates within a few mm (mm/s), their errors against the truth the same to 1 %."""
    run = simulate(dyn_cfg(solver=MHESolver.RTI), seconds=80.0, extra=(MHESolver.GAUSS_NEWTON,))
    rti, gn = run["est"][None], run["est"][MHESolver.GAUSS_NEWTON]
    assert run["mhe"][None].kind is MHESolver.RTI and run["mhe"][None].failures == 0
    assert np.max(np.abs(rti - gn)) < 5e-3  # m, rad, m/s; the position noise is σ = 0.32 m
    e_rti, e_gn = errors(run), errors(run, MHESolver.GAUSS_NEWTON)
    for key in ("current", "sway", "pos"):
        rms = [np.sqrt(np.mean(e[key] ** 2)) for e in (e_rti, e_gn)]
        assert rms[0] == pytest.approx(rms[1], rel=0.01), key


@pytest.mark.parametrize("absorb", [False, True])
def test_the_real_time_iteration_is_the_ekf_and_one_gauss_newton_step(absorb):
    """The one function of a sample against a second code path: the arrival cost's EKF in numpy (as
    NavMHE._absorb computes it), the Riccati step of gauss_newton_step, the rollout by F."""
    n, f = 4, discrete_model(MARES, 0.1)
    w_z = np.array([10.0, 10.0, 100.0, 0.0, 0.0])  # speeds not measured (4b)
    w_w = 1.0 / np.array([1e-4, 1e-4, 1e-4, 1e-7, 1e-7])
    fn = rti_window(n, f, w_z=w_z, w_w=w_w, absorb=absorb)
    step = gauss_newton_step(n, f, w_z=w_z, w_w=w_w)
    xs, ts = ca.SX.sym("x", 8), ca.SX.sym("t", 2)
    jac = ca.Function("A", [xs, ts], [ca.jacobian(f(xs, ts), xs)])
    rng = np.random.default_rng(5)
    th = rng.normal(size=8 + 5 * n) * 0.05
    th[3] = 1.0
    z, tau = rng.normal(size=(5, n + 1)), rng.normal(size=(2, n)) * 5.0
    m = rng.normal(size=8)
    a = rng.normal(size=(8, 8))
    p = a @ a.T + np.eye(8)
    z_old, tau_old = rng.normal(size=5), rng.normal(size=2)
    args = [th, z, tau, m, p] + ([z_old, tau_old] if absorb else [])
    th_new, x_new, m_new, p_new, lam2 = (np.asarray(v) for v in fn(*args))
    if absorb:  # the EKF: update with the leaving sample, predict through F with its τ
        h = np.eye(8)[[0, 1, 2]]
        r = np.diag(1.0 / w_z[:3])
        k = np.linalg.solve(h @ p @ h.T + r, h @ p).T
        mu = m + k @ (z_old[:3] - h @ m)
        pu = (np.eye(8) - k @ h) @ p
        aa = np.asarray(jac(mu, tau_old))
        g = np.vstack([np.zeros((3, 5)), np.eye(5)])
        m, p = np.asarray(f(mu, tau_old)).ravel(), aa @ pu @ aa.T + g @ np.diag(1.0 / w_w) @ g.T
        p = 0.5 * (p + p.T)
    np.testing.assert_allclose(m_new.ravel(), m, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p_new, p, rtol=1e-9, atol=1e-12)
    _, d, lam2_ref = (np.asarray(v).ravel() for v in step(th, z, tau, m, np.linalg.inv(p)))
    np.testing.assert_allclose(th_new.ravel(), th + d, rtol=1e-9, atol=1e-12)
    assert lam2[0, 0] == pytest.approx(lam2_ref[0], rel=1e-9)
    x = th_new.ravel()[:8]
    for i in range(n + 1):  # the states rolled out at the new point
        np.testing.assert_allclose(x_new[:, i], x, rtol=1e-9, atol=1e-12)
        if i < n:
            w = th_new.ravel()[8 + 5 * i:13 + 5 * i]
            x = np.asarray(f(x, tau[:, i])).ravel() + np.concatenate([np.zeros(3), w])


def test_the_real_time_iteration_is_the_default_where_it_applies():
    assert dyn_cfg().resolved_solver is MHESolver.RTI
    assert dyn_cfg(arrival_cost=False).resolved_solver is MHESolver.FATROP
    assert MHEConfig(enabled=True).resolved_solver is MHESolver.FATROP  # the thesis's kinematic MHE
    assert dyn_cfg(solver=MHESolver.IPOPT).resolved_solver is MHESolver.IPOPT
    with pytest.raises(ScenarioError, match=r"gauss-newton.*dynamic"):
        load_scenario("4b", overrides=(("vehicles.auv2.mhe.model", "kinematic"),
                                       ("vehicles.auv2.mhe.solver", "gauss-newton")))
    with pytest.raises(ScenarioError, match=r"gauss-newton.*arrival_cost"):
        load_scenario("5", overrides=(("vehicles.auv2.mhe.arrival_cost", False),
                                      ("vehicles.auv2.mhe.shadow_solver", "gauss-newton")))
    # the thesis's estimator by the bundled files' own recipe still loads (fatrop, resolved)
    sc = load_scenario("5", overrides=(("vehicles.auv2.mhe.model", "kinematic"),
                                       ("vehicles.auv2.mhe.arrival_cost", False)))
    assert sc.vehicle("auv2").mhe.resolved_solver is MHESolver.FATROP


def test_heading_is_continuous_through_the_wrap(with_arrival):
    psi = with_arrival["est"][None][:, 2]
    assert np.max(np.abs(np.diff(psi))) < 0.2  # ψ passes ±π several times, the estimate never jumps
    assert psi[-1] - psi[0] > 2 * math.pi


def test_noisy_speed_measurements():
    run = simulate(dyn_cfg(velocity_input=VelocityInput.MEASUREMENT), sigma2_nu=(0.1, 0.01), seconds=60.0,
                   turn_s=100.0)
    e = errors(run, after_s=30.0)
    assert np.mean(e["current"]) < 0.03
    u_err = run["est"][None][run["t"] >= 30, 3] - run["truth"][run["t"] >= 30, 3]
    assert np.sqrt(np.mean(u_err**2)) < 0.1 * math.sqrt(0.1)  # 10× better than the 0.32 m/s sensor


def test_thesis_plant_with_its_own_kinematics():
    """plant.sway_kinematics = false: the estimator models it too and still finds the current."""
    run = simulate(dyn_cfg(), sway_kinematics=False, seconds=60.0, turn_s=100.0)
    assert np.mean(errors(run, after_s=30.0)["current"]) < 0.02


def test_the_consistent_linear_case_is_a_kalman_filter():
    """With no noise, an exact model and a prior at the truth, the MHE reproduces the truth."""
    cfg = dyn_cfg(process_sigma2_nu=(1e-8, 1e-8, 1e-8), current_sigma2=(1e-10, 1e-10))
    f = discrete_model(MARES, 0.1)
    m = NavMHE(cfg, params=MARES, sigma2_eta=(1e-4, 1e-4, 1e-5), sigma2_nu=(0.0, 0.0), nu0=(0.8, 0.0, 0.0),
               c0=CURRENT)
    x = np.array([0.0, 0.0, 0.3, 0.8, 0.0, 0.0, *CURRENT])
    tau = np.array([6.0, 0.4])
    m.step(x[:3], (0.8, 0.0), (0.0, 0.0))
    for _ in range(30):
        x = np.asarray(f(x, tau)).ravel()
        est = m.step(x[:3], (x[3], x[5]), tau)
    np.testing.assert_allclose(est.state, x, atol=2e-3)


@pytest.mark.parametrize("kind", [MHESolver.GAUSS_NEWTON, MHESolver.FATROP])
def test_failed_solves_fall_back_to_the_prediction(kind):
    cfg = dyn_cfg(max_iter=1, tol=1e-12, solver=kind)
    m = NavMHE(cfg, params=MARES, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0), nu0=(1.0, 0.0, 0.0))
    m.step((0.0, 0.0, 0.0), (1.0, 0.0), (0.0, 0.0))
    prev = m.estimate.state
    est = m.step((5.0, 5.0, 1.0), (1.0, 0.0), (4.0, 0.0))
    assert m.failures == 1 and not m.last_ok
    np.testing.assert_allclose(est.state, m.predict(prev, np.array([4.0, 0.0])))


def test_bad_inputs():
    m = NavMHE(dyn_cfg(window=2), params=MARES, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        m.step((0.0, math.nan, 0.0), (1.0, 0.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="tau"):
        m.step((0.0, 0.0, 0.0), (1.0, 0.0), (0.0,))


def test_scenario_keys():
    sc = load_scenario("4b", overrides=(("plant.sway_kinematics", False), ("vehicles.auv2.mhe.model", "kinematic")))
    assert sc.plant.sway_kinematics is False and sc.vehicle("auv2").mhe.model is MHEModel.KINEMATIC
    with pytest.raises(ScenarioError, match="model"):
        load_scenario("4b", overrides=(("vehicles.auv2.mhe.model", "kalman"),))
    with pytest.raises(ScenarioError, match="sway_kinematics"):
        load_scenario("4b", overrides=(("plant.sway_kinematics", "no"),))
    with pytest.raises(ScenarioError, match="current_sigma2"):
        load_scenario("4b", overrides=(("vehicles.auv2.mhe.current_sigma2", [0.0, 1e-6]),))
