"""Moving horizon estimator (vehicle/estimation/mhe.py, thesis (4.44)–(4.51), docs/model.md#moving-horizon-estimator).

Independent answers: trajectories generated here (exact Euler model or an exact circle), seeded
noise, RMSE against the raw measurement, and IPOPT as the reference for the fast solvers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fleet.model.angles import wrap_to_pi
from fleet.scenario.estimation import MHEConfig, MHESolver, VelocityInput
from fleet.scenario.schema import FieldError, ScenarioError, build
from vehicle.estimation.mhe import MHE, euler_step, mhe_weights, select_velocity

SIGMA2_ETA = (0.1, 0.1, 0.01)  # scenario 4 (docs/model.md#plant) [m², m², rad²]


def circle_truth(n: int, dt: float, *, radius: float = 30.0, speed: float = 1.0, psi0: float = math.pi / 2):
    """Exact unicycle on a circle (counter-clockwise) at ``speed``: (η (n, 3), ν (n, 2))."""
    r = speed / radius
    t = np.arange(n) * dt
    ang = psi0 - math.pi / 2 + r * t
    eta = np.stack([radius * np.cos(ang), radius * np.sin(ang), psi0 + r * t], axis=1)
    nu = np.tile([speed, r], (n, 1))
    return eta, nu


def euler_truth(n: int, dt: float, c: np.ndarray, eta0=(30.0, 0.0, math.pi / 2)):
    """A trajectory of the MHE's own model (4.49) with time-varying speeds."""
    eta = np.array(eta0, dtype=float)
    etas, nus = [eta], []
    for k in range(n - 1):
        nu = np.array([1.0 + 0.3 * math.sin(0.1 * k), 0.3 * math.cos(0.07 * k)])
        eta = euler_step(eta, nu, c, dt)
        etas.append(eta)
        nus.append(nu)
    nus.append(nus[-1])
    return np.array(etas), np.array(nus)


def run(mhe: MHE, z: np.ndarray, u: np.ndarray, c=(0.0, 0.0)) -> np.ndarray:
    """Feed sample k with z[k] and the velocity over the interval that ended at k (u[k−1])."""
    out = []
    for k in range(len(z)):
        out.append(mhe.step(z[k], u[k - 1] if k > 0 else u[0], c))
    return np.array(out)


def rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


@pytest.fixture(scope="module")
def noisy_circle():
    dt, n = 0.1, 600
    eta, nu = circle_truth(n, dt)
    rng = np.random.default_rng(20261207)
    z = eta + rng.standard_normal((n, 3)) * np.sqrt(SIGMA2_ETA)
    return dt, eta, nu, z


# -- accuracy ------------------------------------------------------------------------------------


def test_exact_without_noise_trivial_and_from_positions_only():
    dt, c = 0.1, np.array([-0.2, 0.1])
    eta, nu = euler_truth(80, dt, c)
    # (a) consistent data: every estimate is the truth.
    m = MHE(MHEConfig(step_s=dt, window=10), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    est = run(m, eta, nu, c)
    assert np.max(np.abs(est[:, :3] - eta)) < 1e-6
    assert np.max(np.abs(est[1:, 3:] - nu[:-1])) < 1e-6
    # (b) speeds carry no information (u_M = 0 with a huge variance): the MHE must recover the
    # speeds from the noise-free poses alone.
    cfg = MHEConfig(step_s=dt, window=10, velocity_input=VelocityInput.MEASUREMENT)
    m = MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(1e8, 1e8))
    est = run(m, eta, np.zeros_like(nu), c)
    assert m.failures == 0
    assert np.max(np.abs(est[:, :3] - eta)) < 1e-6
    assert np.max(np.abs(est[2:, 3:] - nu[1:-1])) < 1e-5


@pytest.mark.parametrize("window", [5, 10])
def test_noisy_circle_beats_raw(noisy_circle, window):
    dt, eta, nu, z = noisy_circle
    m = MHE(
        MHEConfig(step_s=dt, window=window, velocity_input=VelocityInput.COMMAND),
        sigma2_eta=SIGMA2_ETA,
        sigma2_nu=(0.0, 0.0),
    )
    est = run(m, z, nu)
    s = slice(window, None)
    ratio = rmse(est[s, :3], eta[s]) / rmse(z[s], eta[s])
    # measured: N=5 (0.42, 0.40, 0.42), N=10 (0.33, 0.31, 0.31)
    assert m.failures == 0
    assert np.all(ratio < 0.6), ratio
    sigma_xy = math.sqrt(SIGMA2_ETA[0])
    assert np.all(rmse(est[s, :2], eta[s, :2]) < 0.5 * sigma_xy)  # the aim: below half of σ


def test_arrival_cost_improves_synthetic_rmse(noisy_circle):
    dt, eta, nu, z = noisy_circle
    base = MHEConfig(step_s=dt, window=10, velocity_input=VelocityInput.COMMAND)
    out = {}
    for ac in (False, True):
        m = MHE(dataclasses.replace(base, arrival_cost=ac), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
        est = run(m, z, nu)
        out[ac] = rmse(est[20:, :3], eta[20:])
        if ac:
            prior = m.arrival_prior
            assert prior is not None and np.all(np.linalg.eigvalsh(prior[1]) > 0)
    # measured: (0.090, 0.098, 0.035) -> (0.058, 0.068, 0.035)
    assert np.all(out[True][:2] < 0.8 * out[False][:2]), out
    assert out[True][2] < 1.02 * out[False][2], out


# -- growing window, heading branch --------------------------------------------------------------


def test_growing_window_first_samples():
    dt, n_max = 0.1, 10
    eta, nu = circle_truth(15, dt)
    rng = np.random.default_rng(3)
    z = eta + rng.standard_normal((15, 3)) * np.sqrt(SIGMA2_ETA)
    m = MHE(MHEConfig(step_s=dt, window=n_max), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    assert m.estimate is None
    first = m.step(z[0], nu[0], (0.0, 0.0))  # one sample: the measurement itself
    assert first.shape == (5,)
    np.testing.assert_allclose(first[:3], z[0])
    np.testing.assert_allclose(first[3:], nu[0])
    assert m.window_len == 0 and m.last_status == "first-sample"
    for k in range(1, 15):
        est = m.step(z[k], nu[k - 1], (0.0, 0.0))
        assert m.window_len == min(k, n_max)
        assert m.last_ok and np.all(np.isfinite(est))
        assert np.linalg.norm(est[:2] - eta[k, :2]) < 1.5  # within ~3σ of the truth from the start
        assert abs(wrap_to_pi(est[2] - eta[k, 2])) < 0.4
    assert m.failures == 0


def test_window_of_one():
    dt = 0.2
    eta, nu = circle_truth(30, dt)
    m = MHE(MHEConfig(step_s=dt, window=1), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    est = run(m, eta, nu)
    assert m.failures == 0
    assert np.max(np.abs(est[:, :2] - eta[:, :2])) < 0.05  # Euler vs exact circle over one step


def test_heading_crossing_pi_has_no_jumps():
    dt, n = 0.1, 400
    # clockwise circle whose heading passes through ±π several times
    eta, nu = circle_truth(n, dt, radius=10.0, psi0=math.pi - 1.0)
    rng = np.random.default_rng(11)
    z = eta + rng.standard_normal((n, 3)) * np.sqrt(SIGMA2_ETA)
    z[:, 2] = [wrap_to_pi(a) for a in z[:, 2]]  # a sensor that wraps to (−π, π]
    assert np.max(np.abs(np.diff(z[:, 2]))) > 5.0  # the measurement does jump
    m = MHE(MHEConfig(step_s=dt, window=10), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    est = run(m, z, nu)
    assert m.failures == 0
    assert np.max(np.abs(np.diff(est[:, 2]))) < 0.3  # continuous estimate, |r| t_s = 0.01 plus noise
    err = np.array([wrap_to_pi(a) for a in est[:, 2] - eta[:, 2]])
    raw = np.array([wrap_to_pi(a) for a in z[:, 2] - eta[:, 2]])
    assert rmse(err[10:], 0.0) < 0.6 * rmse(raw[10:], 0.0)
    # noise-free wrapped measurement: the continuous truth, exactly
    m = MHE(MHEConfig(step_s=dt, window=10), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    zw = eta.copy()
    zw[:, 2] = [wrap_to_pi(a) for a in zw[:, 2]]
    est = run(m, zw, nu)
    assert np.max(np.abs(est[:, 2] - eta[:, 2])) < 0.01  # Euler vs exact circle only


# -- solvers -------------------------------------------------------------------------------------


@pytest.mark.parametrize("fast", [MHESolver.FATROP, MHESolver.SQP_QRQP])
def test_fast_solver_agrees_with_ipopt(noisy_circle, fast):
    dt, _eta, nu, z = noisy_circle
    z, nu = z[:150], nu[:150]
    for ac in (False, True):
        cfg = MHEConfig(step_s=dt, window=10, velocity_input=VelocityInput.COMMAND, arrival_cost=ac)
        ref = run(MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0), solver=MHESolver.IPOPT), z, nu)
        m = MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0), solver=fast)
        est = run(m, z, nu)
        assert m.failures == 0
        assert np.max(np.abs(est - ref)) < 1e-5


def test_failure_returns_newest_measurement_and_counts():
    dt = 0.1
    eta, nu = circle_truth(6, dt)
    rng = np.random.default_rng(5)
    z = eta + rng.standard_normal((6, 3)) * 0.5
    z[3, 2] += 2 * math.pi  # the fallback is on the estimate's branch
    m = MHE(MHEConfig(step_s=dt, window=10, max_iter=1), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0))
    m.step(z[0], nu[0], (0, 0))
    for k in range(1, 6):
        est = m.step(z[k], nu[k - 1] + [5.0, 0.0], (0, 0))  # u_M outside U: saturated
        assert not m.last_ok
        assert m.failures == k
        np.testing.assert_allclose(est[:2], z[k, :2])
        assert abs(wrap_to_pi(est[2] - z[k, 2])) < 1e-12  # the measured heading ...
        assert abs(est[2] - eta[k, 2]) < 2.5  # ... on the estimate's branch (z[3] was 2π off)
        assert est[3] == pytest.approx(1.5)  # saturated to U
    assert m.solves == 5


def test_timing_telemetry(noisy_circle):
    dt, _eta, nu, z = noisy_circle
    m = MHE(MHEConfig(step_s=dt, window=10), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0))
    run(m, z[:30], nu[:30])
    assert 0.0 < m.last_solve_ms < 100.0
    assert m.last_ok and m.solves == 29


# -- weights, wiring, inputs ---------------------------------------------------------------------


def test_weights_zero_variance_and_command_channel():
    cfg = MHEConfig(velocity_input=VelocityInput.MEASUREMENT, min_sigma2=1e-6)
    w_eta, w_nu = mhe_weights(cfg, (0.1, 0.0, 0.01), (0.0, 0.01))
    np.testing.assert_allclose(w_eta, [10.0, 1e6, 100.0])
    np.testing.assert_allclose(w_nu, [1e6, 100.0])
    cmd = dataclasses.replace(cfg, velocity_input=VelocityInput.COMMAND, command_sigma2_nu=(0.01, 0.1))
    _, w_nu = mhe_weights(cmd, (0.1, 0.1, 0.01), (0.0, 0.0))  # sensor variances ignored
    np.testing.assert_allclose(w_nu, [100.0, 10.0])


def test_zero_speed_variance_trusts_the_speed_measurement(noisy_circle):
    """σ_u² = σ_r² = 0 with ``velocity_input = "measurement"``: ν̂ = u_M (weight 1e6), poses filtered."""
    dt, eta, nu, z = noisy_circle
    cfg = MHEConfig(step_s=dt, window=10, velocity_input=VelocityInput.MEASUREMENT)
    m = MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0))
    est = run(m, z, nu)
    assert m.failures == 0
    assert np.max(np.abs(est[1:, 3:] - nu[:-1])) < 1e-3
    assert np.all(rmse(est[10:, :3], eta[10:]) < 0.6 * rmse(z[10:], eta[10:]))


def test_zero_pose_variance_trusts_the_pose_measurement():
    """σ² = 0 for x, y, ψ and exact poses, noisy speeds: η̂ = z_η (weight 1e6)."""
    dt, c = 0.1, np.array([0.0, 0.0])
    eta, nu = euler_truth(60, dt, c)
    rng = np.random.default_rng(8)
    nu_noisy = nu + rng.standard_normal(nu.shape) * [0.1, 0.05]
    cfg = MHEConfig(step_s=dt, window=10, velocity_input=VelocityInput.MEASUREMENT)
    m = MHE(cfg, sigma2_eta=(0.0, 0.0, 0.0), sigma2_nu=(0.01, 0.0025))
    est = run(m, eta, nu_noisy)
    assert m.failures == 0
    # residual ≈ (competing weight / 1e6) × disagreement: measured 4.7e-4 (rad)
    assert np.max(np.abs(est[:, :3] - eta)) < 1e-3
    assert np.max(np.abs(est[2:, 3:] - nu[1:-1])) < 0.02  # speeds from the poses (5e-4 rad / t_s)


def test_select_velocity():
    z_nu, u_d = np.array([0.9, 0.01]), np.array([1.0, 0.0])
    np.testing.assert_array_equal(select_velocity(VelocityInput.MEASUREMENT, z_nu=z_nu, u_d=u_d), z_nu)
    np.testing.assert_array_equal(select_velocity(VelocityInput.COMMAND, z_nu=z_nu, u_d=u_d), u_d)


def test_bad_inputs_raise():
    m = MHE(MHEConfig(window=2), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0))
    with pytest.raises(ValueError, match="z_eta must be 3 finite"):
        m.step(np.array([0.0, 0.0]), np.zeros(2))
    with pytest.raises(ValueError, match="z_eta must be 3 finite"):
        m.step(np.array([0.0, math.nan, 0.0]), np.zeros(2))
    with pytest.raises(ValueError, match="u_M must be 2 finite"):
        m.step(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="current_xy must be 2 finite"):
        m.step(np.zeros(3), np.zeros(2), (0.0,))
    with pytest.raises(ValueError, match="sigma2_eta must be 3 finite"):
        MHE(MHEConfig(window=2), sigma2_eta=(0.1, -1.0, 0.0), sigma2_nu=(0, 0))
    with pytest.raises(ValueError, match="sigma2_nu must be 2 finite"):
        MHE(MHEConfig(window=2, velocity_input=VelocityInput.MEASUREMENT), sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.1,))


@pytest.mark.parametrize(
    ("table", "key", "reason"),
    [
        ({"window": 0}, "window", "at least 1"),
        ({"step_s": 0.0}, "step_s", "positive"),
        ({"command_sigma2_nu": [0.0, 0.1]}, "command_sigma2_nu", "positive"),
        ({"min_sigma2": 0.0}, "min_sigma2", "positive"),
        ({"max_iter": 0}, "max_iter", "at least 1"),
        ({"arrival_process_sigma2": [0.0, -1.0, 0.0]}, "arrival_process_sigma2", ">= 0"),
        ({"position_box_m": [1.0, 0.0, 0.0, 1.0]}, "position_box_m", "x_min < x_max"),
        ({"solver": "cplex"}, "solver", "one of 'fatrop'"),
        ({"velocity_input": "guess"}, "velocity_input", "one of"),
    ],
)
def test_config_errors(table, key, reason):
    with pytest.raises(ScenarioError, match=reason) as info:
        build(MHEConfig, table, key="vehicles[0].mhe", file="s.toml")
    assert info.value.key == f"vehicles[0].mhe.{key}"


def test_config_validate_raises_field_error():
    with pytest.raises(FieldError, match="window: must be at least 1"):
        MHEConfig(window=0).validate()
    cfg = build(MHEConfig, {"solver": "sqp-qrqp", "velocity_input": "command", "position_box_m": [-1, 1, -1, 1]})
    assert cfg.solver is MHESolver.SQP_QRQP and cfg.velocity_input is VelocityInput.COMMAND


def test_position_box_is_enforced():
    dt = 0.1
    eta, nu = circle_truth(80, dt)  # y reaches 7.9 m
    cfg = MHEConfig(step_s=dt, window=5, position_box_m=(-100.0, 100.0, -100.0, 5.0))
    m = MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0, 0))
    est = run(m, eta, nu)
    assert m.failures == 0
    assert np.all(est[1:, 1] <= 5.0 + 1e-6)
    assert np.max(est[:, 1]) > 4.9
