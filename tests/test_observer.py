"""Ocean-current observer (vehicle/estimation/observer.py, thesis (4.52)–(4.58),
docs/model.md#current-observer), and the MHE + observer chain fed by commands or by speed measurements.

Independent answers: the closed-form e^{At} of the 2×2 error system (4.57)–(4.58) (Sylvester's
formula, not the observer's series), its H2 norm for the noise level, and trajectories made here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fleet.scenario.estimation import MHEConfig, ObserverConfig, VelocityInput
from fleet.scenario.schema import ScenarioError, build
from vehicle.estimation.mhe import MHE, select_velocity
from vehicle.estimation.observer import CurrentObserver, transition


def expm_2x2(a: np.ndarray, t: float) -> np.ndarray:
    """e^{A t} for a 2×2 A with distinct eigenvalues (Sylvester): independent of ``_expm``."""
    lam = np.linalg.eigvals(a).astype(complex)
    l1, l2 = lam
    e1, e2 = np.exp(l1 * t), np.exp(l2 * t)
    out = (l1 * e2 - l2 * e1) / (l1 - l2) * np.eye(2) + (e1 - e2) / (l1 - l2) * a
    return out.real


def unicycle(n: int, dt: float, *, u: float, r: float, psi0: float, c: np.ndarray, p0=(0.0, 0.0)):
    """Ground track of a unicycle moving at u relative to the water plus the current c: exact."""
    t = np.arange(n + 1) * dt
    psi = psi0 + r * t
    if r == 0.0:
        rel = np.stack([u * t * math.cos(psi0), u * t * math.sin(psi0)], axis=1)
    else:
        rel = np.stack([u / r * (np.sin(psi) - math.sin(psi0)), -u / r * (np.cos(psi) - math.cos(psi0))], axis=1)
    return np.asarray(p0) + rel + np.outer(t, c), psi


@pytest.mark.parametrize(("kp", "kc"), [(1.0, 1.0), (2.0, 0.5), (0.7, 3.0)])
def test_discrete_error_is_the_sampled_linear_system(kp, kc):
    """Straight line, constant current: e(t_k) = e^{A t_k} e(0) of (4.57)–(4.58), to round-off."""
    dt, n = 0.1, 120
    c = np.array([-0.2, 0.05])
    p, psi = unicycle(n, dt, u=1.0, r=0.0, psi0=0.4, c=c)
    cfg = ObserverConfig(kp=(kp, kp), kc=(kc, kc), c0_mps=(0.1, -0.1))
    obs = CurrentObserver(cfg, p0=p[0], dt_s=dt, p_hat0=p[0] + [0.5, -0.3])  # position error too
    e0 = np.array([[p[0, j] - obs.p_hat[j], c[j] - obs.c_hat[j]] for j in range(2)])
    a = np.array([[-kp, 1.0], [-kc, 0.0]])
    for k in range(1, n + 1):
        obs.step(p[k], psi[k], 1.0, dt)
        if k in (1, 5, 20, 60, 120):
            for j in range(2):
                expected = expm_2x2(a, k * dt) @ e0[j]
                got = np.array([p[k, j] - obs.p_hat[j], c[j] - obs.c_hat[j]])
                np.testing.assert_allclose(got, expected, atol=1e-10)


def test_exact_for_any_step_length():
    """The same motion sampled at 0.05 s and 0.2 s gives the same estimate at t = 4 s."""
    c = np.array([0.15, -0.1])
    out = []
    for dt in (0.05, 0.2):
        n = round(4.0 / dt)
        p, psi = unicycle(n, dt, u=0.8, r=0.0, psi0=-2.0, c=c)
        obs = CurrentObserver(ObserverConfig(), p0=p[0], dt_s=dt)
        for k in range(1, n + 1):
            obs.step(p[k], psi[k], 0.8, dt)
        out.append(obs.c_hat.copy())
    np.testing.assert_allclose(out[0], out[1], atol=1e-10)


def test_transition_matches_closed_form():
    phi, gam0, _gam1 = transition(1.0, 1.0, 0.3)
    a = np.array([[-1.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_allclose(phi, expm_2x2(a, 0.3), atol=1e-14)
    np.testing.assert_allclose(gam0, np.linalg.solve(a, expm_2x2(a, 0.3) - np.eye(2)), atol=1e-14)


def test_constant_current_converges_on_a_circle():
    """0.2 m/s current towards −x, turning vehicle, v̂_c(0) = 0: |ṽ_c| < 10 % within 4.8 s."""
    dt, n = 0.1, 300
    c = np.array([-0.2, 0.0])
    p, psi = unicycle(n, dt, u=1.0, r=1.0 / 35.0, psi0=math.pi / 2, c=c, p0=(35.0, 0.0))
    obs = CurrentObserver(ObserverConfig(), p0=p[0], dt_s=dt)
    err = []
    for k in range(1, n + 1):
        obs.step(p[k], psi[k], 1.0, dt)
        err.append(np.linalg.norm(c - obs.c_hat))
    err = np.array(err)
    above = np.nonzero(err >= 0.02)[0]
    t_conv = (above[-1] + 2) * dt  # first sample after the last one at or above 10 %
    # analytic: |ṽ_c(t)| = 0.2 e^{−t/2} |cos ωt + sin ωt / (2ω)|, ω = √3/2 -> last above 0.02 at 4.71 s
    assert t_conv == pytest.approx(4.8, abs=1e-9)
    assert err[-1] < 1e-4  # the turning chord error is O((r t_s)²)


def test_noise_level_matches_h2_norm():
    """White position noise σ² at step T: var(v̂_c) ≈ σ² T k_c² / (2 k_p) (H2 norm of k_c s/(s² + k_p s + k_c))."""
    dt, n, sigma2 = 0.1, 40000, 0.1
    rng = np.random.default_rng(42)
    obs = CurrentObserver(ObserverConfig(), p0=(0.0, 0.0), dt_s=dt)
    est = np.empty((n, 2))
    for k in range(n):
        z = rng.standard_normal(2) * math.sqrt(sigma2)
        est[k] = obs.step(z, 0.0, 0.0, dt)
    var = est[1000:].var(axis=0)
    predicted = sigma2 * dt * 1.0 / 2.0  # 0.005 (m/s)², σ ≈ 0.071 m/s
    np.testing.assert_allclose(var, predicted, rtol=0.2)


def test_heading_branch_does_not_matter():
    dt, n = 0.1, 80
    c = np.array([-0.2, 0.0])
    p, psi = unicycle(n, dt, u=1.0, r=0.2, psi0=math.pi - 0.5, c=c)
    a = CurrentObserver(ObserverConfig(), p0=p[0], dt_s=dt)
    b = CurrentObserver(ObserverConfig(), p0=p[0], dt_s=dt)
    for k in range(1, n + 1):
        a.step(p[k], psi[k], 1.0, dt)
        b.step(p[k], math.remainder(psi[k], 2 * math.pi), 1.0, dt)  # wrapped: jumps at ±π
    np.testing.assert_allclose(a.c_hat, b.c_hat, atol=1e-12)


def test_observer_bad_inputs_and_config():
    obs = CurrentObserver(ObserverConfig(), p0=(0.0, 0.0), dt_s=0.1)
    with pytest.raises(ValueError, match="dt_s must be a positive"):
        obs.step((0.0, 0.0), 0.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="p_xy must be 2 finite"):
        obs.step((0.0, math.inf), 0.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="psi and u_r must be finite"):
        obs.step((0.0, 0.0), math.nan, 1.0, 0.1)
    with pytest.raises(ValueError, match="p0 must be 2 finite"):
        CurrentObserver(ObserverConfig(), p0=(0.0,), dt_s=0.1)
    with pytest.raises(ScenarioError, match="observer gains must be positive") as info:
        build(ObserverConfig, {"kc": [1.0, 0.0]}, key="vehicles[1].observer", file="s.toml")
    assert info.value.key == "vehicles[1].observer.kc"
    with pytest.raises(ScenarioError, match="one of 'measurement', 'mhe'"):
        build(ObserverConfig, {"position_input": "gps"})


# -- the chain: MHE + observer, fed by commands or by measurements -----------------------------------


def run_chain(
    mcfg: MHEConfig, *, z_eta: np.ndarray, z_nu: np.ndarray, u_d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The vehicle-process wiring of ``vehicle/estimation/mhe.py`` (observer fed by z_η and the MHE's ψ̂)."""
    mhe = MHE(mcfg, sigma2_eta=(0.1, 0.1, 0.01), sigma2_nu=(0.0, 0.0))
    obs = CurrentObserver(ObserverConfig(enabled=True), p0=z_eta[0, :2], dt_s=mcfg.step_s)
    c_hat = (0.0, 0.0)
    est, cur = [], []
    for k in range(len(z_eta)):
        j = max(k - 1, 0)  # the velocity over the interval that ended at sample k
        u_m = select_velocity(mcfg.velocity_input, z_nu=z_nu[j], u_d=u_d[j])
        e = mhe.step(z_eta[k], u_m, c_hat)
        if k > 0:
            c_hat = obs.step(z_eta[k, :2], e[2], float(u_m[0]), mcfg.step_s)
        est.append(e)
        cur.append(c_hat)
    assert mhe.failures == 0
    return np.array(est), np.array(cur)


@pytest.fixture(scope="module")
def chain_data():
    dt, n = 0.1, 400
    c = np.array([-0.2, 0.0])
    r = 1.0 / 35.0
    p, psi = unicycle(n - 1, dt, u=1.0, r=r, psi0=math.pi / 2, c=c, p0=(35.0, 0.0))
    eta = np.column_stack([p, psi])
    rng = np.random.default_rng(7)
    z = eta + rng.standard_normal(eta.shape) * np.sqrt([0.1, 0.1, 0.01])
    nu = np.tile([1.0, r], (n, 1))  # the speeds follow the commands exactly, noise-free sensors
    return dt, eta, z, nu, c


def test_chain_command_and_measurement_fed_agree(chain_data):
    dt, eta, z, nu, c = chain_data
    base = MHEConfig(step_s=dt, window=10)
    cmd = dataclasses.replace(base, velocity_input=VelocityInput.COMMAND)
    meas = dataclasses.replace(base, velocity_input=VelocityInput.MEASUREMENT)
    e_meas, c_meas = run_chain(meas, z_eta=z, z_nu=nu, u_d=nu)
    # (a) wiring: a command channel as trusted as the noise-free sensors gives the same numbers
    cmd_exact = dataclasses.replace(cmd, command_sigma2_nu=(base.min_sigma2, base.min_sigma2))
    e_cmd, c_cmd = run_chain(cmd_exact, z_eta=z, z_nu=nu + 9.0, u_d=nu)  # z_ν garbage: must be unused
    np.testing.assert_allclose(e_cmd, e_meas, atol=1e-8)
    np.testing.assert_allclose(c_cmd, c_meas, atol=1e-8)
    # (b) the default command weights (100, 10) against the sensors' 1e6: close, not identical
    e_cmd, c_cmd = run_chain(cmd, z_eta=z, z_nu=nu - 9.0, u_d=nu)
    s = slice(50, None)
    assert np.sqrt(np.mean(np.sum((e_cmd[s, :2] - e_meas[s, :2]) ** 2, axis=1))) < 0.05  # measured 0.005 m
    assert np.max(np.abs(c_cmd[s] - c_meas[s])) < 0.02  # m/s, measured 0.010
    # both filter: position RMSE well below the raw one, current estimate near the truth
    for e, cur in ((e_cmd, c_cmd), (e_meas, c_meas)):
        raw = np.sqrt(np.mean((z[s, :2] - eta[s, :2]) ** 2))
        assert np.sqrt(np.mean((e[s, :2] - eta[s, :2]) ** 2)) < 0.6 * raw
        assert np.sqrt(np.mean((cur[s] - c) ** 2)) < 0.1
