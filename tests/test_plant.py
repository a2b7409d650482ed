"""Tests of the true plant (world/plant.py) and the sensors (world/sensors.py) against independent
answers: analytic steady states and decays, an independent matrix implementation of (3.18)–(3.26),
RK4's convergence order, exact current drift, actuator ramps, noise statistics."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fleet.model.vehicles import MARES, MEDUSA, HydroParams
from world.plant import (
    ActuatorLimits,
    Plant,
    coriolis,
    damping,
    derivatives,
    kinetic_energy,
    mass_matrix,
    rk4_step,
)
from world.sensors import SensorNoise, Sensors, rng_for

VEHICLES = pytest.mark.parametrize("p", [MEDUSA, MARES], ids=["medusa", "mares"])
FREE = ActuatorLimits.unlimited()


# ---- independent matrix implementation, written from docs/model.md#dynamics -----------------------------------


def _J(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _matrices(p: HydroParams, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v, r = nu
    M = np.array([[p.m - p.Xu_dot, 0, 0], [0, p.m - p.Yv_dot, -p.Yr_dot], [0, -p.Nv_dot, p.Iz - p.Nr_dot]], float)
    C = np.array(
        [
            [0, 0, -(p.m - p.Yv_dot) * v],
            [0, 0, (p.m - p.Xu_dot) * u],
            [(p.m - p.Yv_dot) * v, -(p.m - p.Xu_dot) * u, 0],
        ],
        float,
    )
    D = -np.array([[p.Xu, 0, 0], [0, p.Yv, p.Yr], [0, p.Nv, p.Nr]], float) - np.array(
        [
            [p.Xuu * abs(u), 0, 0],
            [0, p.Yvv * abs(v), p.Yrr * abs(r)],
            [0, p.Nvv * abs(v), p.Nrr * abs(r)],
        ],
        float,
    )
    return M, C, D


def _xdot_matrix(p: HydroParams, x: np.ndarray, tau_u: float, tau_r: float, vc: np.ndarray) -> np.ndarray:
    nu = x[3:]
    M, C, D = _matrices(p, nu)
    eta_dot = _J(x[2]) @ nu + np.array([vc[0], vc[1], 0.0])
    nu_dot = np.linalg.solve(M, np.array([tau_u, 0.0, tau_r]) - C @ nu - D @ nu)
    return np.concatenate([eta_dot, nu_dot])


@VEHICLES
def test_matrix_functions_match_spec(p: HydroParams) -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        nu = rng.uniform(-2, 2, 3)
        M, C, D = _matrices(p, nu)
        np.testing.assert_array_equal(mass_matrix(p), M)
        np.testing.assert_allclose(coriolis(p, nu), C, rtol=0, atol=1e-14)
        np.testing.assert_allclose(damping(p, nu), D, rtol=0, atol=1e-14)
        assert nu @ C @ nu == pytest.approx(0.0, abs=1e-12)  # skew-symmetric
        assert kinetic_energy(p, nu) == pytest.approx(0.5 * nu @ M @ nu, rel=1e-14)


@VEHICLES
def test_derivatives_match_matrix_implementation(p: HydroParams) -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        x = rng.uniform([-50, -50, -10, -2, -1, -1.5], [50, 50, 10, 2, 1, 1.5])
        tau_u, tau_r = rng.uniform(-30, 30), rng.uniform(-5, 5)
        vc = rng.uniform(-0.5, 0.5, 2)
        expected = _xdot_matrix(p, x, tau_u, tau_r, vc)
        got = derivatives(p, x, tau_u, tau_r, vc)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
        got_minv = derivatives(p, x, tau_u, tau_r, vc, m_inv=np.linalg.inv(mass_matrix(p)))
        np.testing.assert_allclose(got_minv, expected, rtol=1e-12, atol=1e-12)


# ---- steady state, decay, energy -----------------------------------------------------------------


@VEHICLES
@pytest.mark.parametrize("tau_u", [5.0, 25.0])
def test_steady_surge_speed_is_root_of_damping(p: HydroParams, tau_u: float) -> None:
    # τ_u = −X_u u − X_|u|u u², u > 0
    u_ss = (p.Xu + math.sqrt(p.Xu**2 - 4.0 * p.Xuu * tau_u)) / (-2.0 * p.Xuu)
    plant = Plant(p, eta0=(0.0, 0.0, 0.0), limits=FREE)
    plant.step(tau_u, 0.0, 200.0)
    u, v, r = plant.nu_r
    assert u == pytest.approx(u_ss, abs=1e-6)
    assert v == 0.0
    assert r == 0.0
    assert plant.eta[2] == 0.0


@VEHICLES
def test_sway_and_yaw_decay_without_input(p: HydroParams) -> None:
    nu0 = (0.3, 0.4, -0.5)
    plant = Plant(p, eta0=(0.0, 0.0, 0.0), nu_r0=nu0, limits=FREE)
    energy = [kinetic_energy(p, plant.nu_r)]
    for _ in range(600):  # 300 s
        plant.step(0.0, 0.0, 0.5)
        energy.append(kinetic_energy(p, plant.nu_r))
    _, v, r = plant.nu_r
    # Mares has quadratic damping only, so the decay is algebraic (~1/t), not exponential.
    assert abs(v) < 0.1 * abs(nu0[1])
    assert abs(r) < 0.1 * abs(nu0[2])
    assert np.all(np.diff(energy) <= 1e-12 * energy[0])
    assert energy[-1] < 0.01 * energy[0]


def test_pure_yaw_decay_matches_closed_form() -> None:
    # Medusa: M diagonal, Y_r = Y_|r|r = 0 ⇒ with u = v = 0 the yaw rate obeys
    # (I_z − N_ṙ) ṙ = N_r r + N_|r|r |r| r, i.e. ṙ = −α r − β r², r > 0, solved in closed form.
    p = MEDUSA
    alpha = -p.Nr / (p.Iz - p.Nr_dot)
    beta = -p.Nrr / (p.Iz - p.Nr_dot)
    r0 = 0.8
    plant = Plant(p, eta0=(0.0, 0.0, 0.0), nu_r0=(0.0, 0.0, r0), limits=FREE)
    for t in (1.0, 2.0, 5.0, 10.0):
        plant.step(0.0, 0.0, t - plant.time_s)
        e = math.exp(-alpha * t)
        r_exact = alpha * r0 * e / (alpha + beta * r0 * (1.0 - e))
        psi_exact = math.log((alpha + beta * r0 * (1.0 - e)) / alpha) / beta
        assert plant.nu_r == pytest.approx([0.0, 0.0, r_exact], abs=1e-10)
        assert plant.eta[2] == pytest.approx(psi_exact, abs=1e-10)


@VEHICLES
def test_kinetic_energy_never_grows_without_input(p: HydroParams) -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        nu0 = rng.uniform([-1.5, -0.6, -1.0], [1.5, 0.6, 1.0])
        plant = Plant(p, eta0=rng.uniform(-10, 10, 3), nu_r0=nu0, limits=FREE)
        e_prev = kinetic_energy(p, plant.nu_r)
        for _ in range(1000):  # every substep of 10 s
            plant.step(0.0, 0.0, 0.01)
            e = kinetic_energy(p, plant.nu_r)
            assert e <= e_prev * (1.0 + 1e-12)
            e_prev = e


# ---- integrator --------------------------------------------------------------------------------


@VEHICLES
def test_rk4_converges_at_fourth_order(p: HydroParams) -> None:
    # u, r > 0 and v < 0 throughout, so the |·|· terms stay smooth along the trajectory.
    x0 = np.array([1.0, -2.0, 0.3, 0.2, -0.05, 0.1])
    tau = (20.0, 2.0) if p is MEDUSA else (5.0, 1.0)
    current = (-0.2, 0.1)
    horizon = 4.0

    def run(h: float) -> np.ndarray:
        x = x0.copy()
        for _ in range(round(horizon / h)):
            x = rk4_step(p, x, tau, current, h)
        return x

    ref = run(0.4 / 256)
    errors = [np.max(np.abs(run(h) - ref)) for h in (0.4, 0.2, 0.1)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(12.0 < q < 20.0 for q in ratios), ratios


@VEHICLES
def test_plant_step_equals_repeated_rk4(p: HydroParams) -> None:
    x0 = np.array([3.0, 4.0, -1.0, 0.5, 0.1, -0.2])
    current = (-0.2, 0.05)
    plant = Plant(p, eta0=x0[:3], nu_r0=x0[3:], limits=FREE, current_xy=current, step_s=0.01)
    plant.step(10.0, -1.0, 1.0)
    x = x0
    for _ in range(100):
        x = rk4_step(p, x, (10.0, -1.0), current, 0.01)
    np.testing.assert_array_equal(plant.state, x)
    assert plant.substeps == 100
    assert plant.time_s == pytest.approx(1.0, abs=1e-15)


@VEHICLES
def test_drifts_exactly_with_current(p: HydroParams) -> None:
    vc = np.array([-0.2, 0.07])
    eta0 = np.array([5.0, -3.0, 2.5])
    plant = Plant(p, eta0=eta0, limits=FREE, current_xy=vc)
    for k in range(1, 11):
        plant.step(0.0, 0.0, 1.0)
        expected = eta0 + np.array([vc[0], vc[1], 0.0]) * k
        np.testing.assert_allclose(plant.eta, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(plant.nu_r, [0.0, 0.0, 0.0])
        np.testing.assert_allclose(plant.nu, _J(eta0[2]).T @ np.array([vc[0], vc[1], 0.0]), atol=1e-15)


def test_heading_is_continuous_and_wrapped_view() -> None:
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 3.0), nu_r0=(0.0, 0.0, 0.5), limits=FREE)
    plant.step(0.0, 1.0, 20.0)
    psi = plant.eta[2]
    assert psi > 2.0 * math.pi
    assert -math.pi < plant.psi_wrapped <= math.pi
    assert math.cos(plant.psi_wrapped) == pytest.approx(math.cos(psi), abs=1e-12)
    assert math.sin(plant.psi_wrapped) == pytest.approx(math.sin(psi), abs=1e-12)


def test_state_is_a_copy() -> None:
    plant = Plant(MEDUSA, eta0=(1.0, 2.0, 0.0), limits=FREE)
    s = plant.state
    s[:] = 99.0
    assert plant.state[0] == 1.0
    assert plant.state.shape == (6,)


# ---- actuator ------------------------------------------------------------------------------------


def test_saturation_clips() -> None:
    limits = ActuatorLimits(tau_u_min_n=-2.0, tau_u_max_n=8.0, tau_r_max_nm=1.5)
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=limits)
    plant.step(100.0, -7.0, 0.01)
    assert plant.tau_applied == (8.0, -1.5)
    plant.step(-100.0, 7.0, 0.01)
    assert plant.tau_applied == (-2.0, 1.5)
    plant.step(3.0, 0.25, 0.01)
    assert plant.tau_applied == (3.0, 0.25)


def test_rate_limiter_ramps_at_slew_rate() -> None:
    limits = ActuatorLimits(
        tau_u_min_n=-50.0, tau_u_max_n=50.0, tau_r_max_nm=5.0, tau_u_rate_n_per_s=4.0, tau_r_rate_nm_per_s=0.5
    )
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=limits, step_s=0.01)
    for k in range(1, 301):  # step command 10 N, 1 N m at t = 0
        plant.step(10.0, 1.0, 0.01)
        t = 0.01 * k
        tu, tr = plant.tau_applied
        assert tu == pytest.approx(min(10.0, 4.0 * t), abs=1e-12)
        assert tr == pytest.approx(min(1.0, 0.5 * t), abs=1e-12)
    # and down again, at the same rate
    plant.step(0.0, -1.0, 0.5)
    assert plant.tau_applied == pytest.approx((8.0, 0.75), abs=1e-12)


def test_rate_limit_has_no_windup_beyond_saturation() -> None:
    limits = ActuatorLimits(tau_u_min_n=0.0, tau_u_max_n=5.0, tau_r_max_nm=1.0, tau_u_rate_n_per_s=10.0)
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=limits)
    plant.step(100.0, 0.0, 5.0)  # sits at the limit, command far beyond it
    assert plant.tau_applied[0] == 5.0
    plant.step(0.0, 0.0, 0.01)  # reversal: leaves the limit at once
    assert plant.tau_applied[0] == pytest.approx(4.9, abs=1e-12)


def test_no_rate_limit_is_immediate() -> None:
    limits = ActuatorLimits(tau_u_min_n=-50.0, tau_u_max_n=50.0, tau_r_max_nm=5.0)
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=limits)
    plant.step(37.0, -4.0, 0.01)
    assert plant.tau_applied == (37.0, -4.0)


@VEHICLES
def test_plant_integrates_the_limited_tau(p: HydroParams) -> None:
    limits = ActuatorLimits(
        tau_u_min_n=0.0, tau_u_max_n=6.0, tau_r_max_nm=0.8, tau_u_rate_n_per_s=3.0, tau_r_rate_nm_per_s=1.0
    )
    plant = Plant(p, eta0=(0.0, 0.0, 0.0), limits=limits, current_xy=(-0.2, 0.0), step_s=0.01)
    plant.step(20.0, 2.0, 3.0)
    x = np.zeros(6)
    for k in range(1, 301):  # τ at substep k: ramp then saturation, held over the substep
        tau = (min(3.0 * 0.01 * k, 6.0), min(1.0 * 0.01 * k, 0.8))
        x = rk4_step(p, x, tau, (-0.2, 0.0), 0.01)
    np.testing.assert_allclose(plant.state, x, rtol=1e-12, atol=1e-14)


# ---- bad input -------------------------------------------------------------------------------------


def test_step_duration_must_be_multiple_of_step() -> None:
    plant = Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=FREE, step_s=0.01)
    with pytest.raises(ValueError, match="not an integer multiple of step_s"):
        plant.step(1.0, 0.0, 0.015)
    with pytest.raises(ValueError, match="must be positive"):
        plant.step(1.0, 0.0, -0.01)
    with pytest.raises(ValueError, match="must be finite"):
        plant.step(math.nan, 0.0, 0.01)
    assert plant.substeps == 0
    plant.step(1.0, 0.0, 0.1 + 0.2)  # 30 substeps despite 0.30000000000000004
    assert plant.substeps == 30


def test_bad_construction_is_rejected() -> None:
    with pytest.raises(ValueError, match="tau_u_min_n <= tau_u_max_n"):
        ActuatorLimits(tau_u_min_n=1.0, tau_u_max_n=0.0, tau_r_max_nm=1.0)
    with pytest.raises(ValueError, match="tau_r_max_nm must be >= 0"):
        ActuatorLimits(tau_u_min_n=0.0, tau_u_max_n=1.0, tau_r_max_nm=-1.0)
    with pytest.raises(ValueError, match="tau_u_rate_n_per_s must be > 0"):
        ActuatorLimits(tau_u_min_n=0.0, tau_u_max_n=1.0, tau_r_max_nm=1.0, tau_u_rate_n_per_s=0.0)
    with pytest.raises(ValueError, match="eta0 must have shape"):
        Plant(MEDUSA, eta0=(0.0, 0.0), limits=FREE)
    with pytest.raises(ValueError, match="step_s must be a positive"):
        Plant(MEDUSA, eta0=(0.0, 0.0, 0.0), limits=FREE, step_s=0.0)
    with pytest.raises(ValueError, match=r"state must have shape \(6,\)"):
        derivatives(MEDUSA, np.zeros(5), 0.0, 0.0)


# ---- sensors -----------------------------------------------------------------------------------------


def test_zero_variance_is_exact() -> None:
    sensors = Sensors(SensorNoise(), rng_for(7, "sensors"))
    eta, nu_r = np.array([1.0, -2.0, 7.5]), np.array([0.9, 0.1, -0.3])
    z_eta, z_nu = sensors.measure(eta, nu_r)
    np.testing.assert_array_equal(z_eta, eta)
    np.testing.assert_array_equal(z_nu, [0.9, -0.3])  # u_r and r


def test_sample_variance_matches() -> None:
    noise = SensorNoise(
        sigma2_x_m2=0.1, sigma2_y_m2=0.1, sigma2_psi_rad2=0.01, sigma2_u_m2ps2=0.1, sigma2_r_rad2ps2=0.01
    )
    sensors = Sensors(noise, rng_for(11, "sensors", "auv2"))
    eta, nu_r = np.array([3.0, 4.0, 0.5]), np.array([1.0, 0.2, 0.05])
    n = 20000
    samples = np.empty((n, 5))
    for i in range(n):
        z_eta, z_nu = sensors.measure(eta, nu_r)
        samples[i, :3] = z_eta - eta
        samples[i, 3:] = z_nu - nu_r[[0, 2]]
    var = np.array([0.1, 0.1, 0.01, 0.1, 0.01])
    # std of the sample variance ≈ σ² √(2/n) ≈ 1 %; of the mean ≈ σ/√n
    np.testing.assert_allclose(samples.var(axis=0, ddof=1), var, rtol=0.05)
    assert np.all(np.abs(samples.mean(axis=0)) < 5.0 * np.sqrt(var / n))
    corr = np.corrcoef(samples.T)
    assert np.all(np.abs(corr - np.eye(5)) < 0.05)  # independent per axis


def test_same_seed_same_stream_and_independent_of_noisy_channels() -> None:
    eta, nu_r = np.zeros(3), np.zeros(3)
    only_x = Sensors(SensorNoise(sigma2_x_m2=0.1), rng_for(5, "s"))
    all_on = Sensors(SensorNoise(0.1, 0.2, 0.3, 0.4, 0.5), rng_for(5, "s"))
    again = Sensors(SensorNoise(0.1, 0.2, 0.3, 0.4, 0.5), rng_for(5, "s"))
    for _ in range(50):
        a, b, c = only_x.measure(eta, nu_r), all_on.measure(eta, nu_r), again.measure(eta, nu_r)
        assert a[0][0] == b[0][0]  # x noise unchanged by switching on the other channels
        np.testing.assert_array_equal(a[0][1:], 0.0)
        np.testing.assert_array_equal(b[0], c[0])
        np.testing.assert_array_equal(b[1], c[1])


def test_rng_for_streams() -> None:
    def draw(*args: object) -> np.ndarray:
        return rng_for(*args).standard_normal(8)  # type: ignore[arg-type]

    np.testing.assert_array_equal(draw(1, "sensors", "auv1"), draw(1, "sensors", "auv1"))
    assert not np.array_equal(draw(1, "sensors", "auv1"), draw(1, "sensors", "auv2"))
    assert not np.array_equal(draw(1, "sensors", "auv1"), draw(2, "sensors", "auv1"))
    assert not np.array_equal(draw(1, "a", "b"), draw(1, "b", "a"))
    assert not np.array_equal(draw(1, "ab"), draw(1, "a", "b"))
    np.testing.assert_array_equal(draw(9), np.random.default_rng(9).standard_normal(8))
    # stable across processes: not Python's salted hash()
    code = "from world.sensors import rng_for; print(rng_for(4, 'sensors', 'auv2').integers(2**62))"
    outs = {
        subprocess.run(
            [sys.executable, "-c", code],
            env={**os.environ, "PYTHONHASHSEED": salt},
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
        for salt in ("1", "2")
    }  # fmt: skip
    assert outs == {str(rng_for(4, "sensors", "auv2").integers(2**62))}
    with pytest.raises(ValueError, match="non-negative integer"):
        rng_for(-1, "x")
    with pytest.raises(TypeError, match="names must be str"):
        rng_for(1, 3)  # type: ignore[arg-type]


def test_negative_variance_is_rejected() -> None:
    with pytest.raises(ValueError, match="sigma2_psi_rad2 must be a finite variance"):
        SensorNoise(sigma2_psi_rad2=-0.1)


# ---- plant.sway_kinematics (docs/model.md#kinematics-and-sway) ------------------------------------------------


@VEHICLES
def test_thesis_kinematics_drop_the_sway_only(p):
    """sway_kinematics = False is (3.26) as printed: η̇ = J(ψ)(u_r, 0, r) + v_c; ν̇ unchanged."""
    x = np.array([3.0, -2.0, 0.7, 1.1, -0.3, 0.2])
    c = (-0.2, 0.1)
    real = derivatives(p, x, 10.0, 1.0, c)
    thesis = derivatives(p, x, 10.0, 1.0, c, sway_kinematics=False)
    np.testing.assert_allclose(thesis[:3], _J(x[2]) @ np.array([x[3], 0.0, x[5]]) + np.array([*c, 0.0]))
    np.testing.assert_allclose(real[:3], _J(x[2]) @ x[3:] + np.array([*c, 0.0]))
    np.testing.assert_array_equal(thesis[3:], real[3:])


def test_thesis_plant_moves_along_its_heading_while_turning():
    """In still water a turning Mares slips sideways by v_r (realistic plant) or not at all (thesis's)."""
    for sway_kinematics in (True, False):
        plant = Plant(MARES, eta0=(0.0, 0.0, 0.0), nu_r0=(1.0, 0.0, 0.0), limits=FREE,
                      sway_kinematics=sway_kinematics)
        assert plant.sway_kinematics is sway_kinematics
        slips = []
        for _ in range(300):  # 15 s of a hard turn
            p0, psi0, v0 = plant.eta[:2], plant.eta[2], plant.nu_r[1]
            plant.step(5.0, 3.0, 0.05)
            psi_mid = 0.5 * (psi0 + plant.eta[2])
            d = plant.eta[:2] - p0
            slips.append(math.cos(psi_mid) * d[1] - math.sin(psi_mid) * d[0])  # displacement across the heading
            v_r = 0.5 * (v0 + plant.nu_r[1])  # mean sway over the tick
        assert abs(v_r) > 0.05  # the vehicle does develop sway in the dynamics
        if sway_kinematics:
            assert slips[-1] == pytest.approx(0.05 * v_r, rel=0.01)
        else:
            assert max(abs(s) for s in slips) < 1e-4  # only the chord of the turn, O((r h)² h u)
