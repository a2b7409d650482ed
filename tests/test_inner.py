"""The inner loop's full law (4.41) (``coupling = True``) against the 3-DOF model written in matrix form.

Independent references: ``world.plant.coriolis`` / ``damping`` (the matrix form of (3.18)–(3.23))
and the plant integrator itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.model.vehicles import MARES, MEDUSA
from vehicle.control.inner import InnerLoop
from vehicle.estimation.sway import SwayModel
from world.plant import ActuatorLimits, Plant, coriolis, damping


@pytest.mark.parametrize("params", [MEDUSA, MARES], ids=["medusa", "mares"])
@pytest.mark.parametrize("nu", [(1.4, -0.3, 0.5), (0.6, 0.2, -0.3), (1.0, 0.0, 0.0), (0.2, -0.45, -0.5)])
def test_coupled_law_linearises_surge_and_yaw_rows(params, nu):
    """With v̂ = v, τ − C(ν)ν − D(ν)ν on the surge and yaw rows equals −(K_d + D_ii)(ν_i − ν_d,i): the
    error dynamics (4.43) hold on the full model, not only on the decoupled one."""
    u, v, r = nu
    u_d, r_d = 1.2, 0.1
    inner = InnerLoop(params=params, coupling=True)
    tau_u, tau_r = inner.step(u_d, r_d, u, r, v)
    f = np.array([tau_u, 0.0, tau_r]) - coriolis(params, nu) @ nu - damping(params, nu) @ nu
    du, dr = inner.damping(u, r)
    assert f[0] == pytest.approx(-(inner.kd[0] + du) * (u - u_d), abs=1e-9)
    assert f[2] == pytest.approx(-(inner.kd[1] + dr) * (r - r_d), abs=1e-9)


def test_without_sway_the_two_laws_agree():
    """v̂ = 0: (4.41)'s extra terms vanish and the law is the thesis's (4.42)."""
    a, b = InnerLoop(MARES), InnerLoop(MARES, coupling=True)
    for u_d, r_d, u, r in [(1.0, 0.2, 0.8, -0.1), (1.5, -0.5, 1.4, 0.3)]:
        assert b.step(u_d, r_d, u, r, 0.0) == pytest.approx(a.step(u_d, r_d, u, r))


def yaw_overshoot(coupling: bool) -> float:
    """A Mares at 1.4 m/s, r_d switching ±r_max every 3 s, the scenario-5 slew limits; the largest |r|
    [rad/s] over the run (r_max = 0.5)."""
    lim = ActuatorLimits(tau_u_min_n=-100.0, tau_u_max_n=100.0, tau_r_max_nm=100.0,
                         tau_u_rate_n_per_s=200.0, tau_r_rate_nm_per_s=100.0)
    plant = Plant(MARES, eta0=(0.0, 0.0, 0.0), nu_r0=(1.4, 0.0, 0.0), limits=lim, tau0=(8.0, 0.0))
    inner = InnerLoop(MARES, coupling=coupling)
    peak = 0.0
    for k in range(round(30.0 / 0.05)):
        r_d = 0.5 if (k * 0.05) % 6.0 < 3.0 else -0.5
        u, v, r = plant.nu_r
        plant.step(*inner.step(1.4, r_d, u, r, v), 0.05)
        if k * 0.05 > 3.0:
            peak = max(peak, abs(float(plant.nu_r[2])))
    return peak


def test_coupled_law_holds_the_yaw_rate_through_sway_reversals():
    """The Munk moment of the sway left by the previous turn drives r past r_d with (4.42); (4.41) with
    the true sway keeps the overshoot far smaller."""
    plain, coupled = yaw_overshoot(False), yaw_overshoot(True)
    assert coupled < 0.5 + 0.5 * (plain - 0.5)
    assert math.isfinite(plain) and plain > 0.5


def steady_yaw_rate(inner_sway: str | None, r_d: float = 0.033, u_d: float = 1.16) -> tuple[float, float]:
    """A Mares on (3.26) as printed (no sway in the kinematics) with a *fixed* command (u_d, r_d) — AUV2's
    circle in the second half of scenario 4b — for 80 s; the mean (r, v) of the last 10 s.
    ``inner_sway``: None for (4.42); "model" for (4.41) with the nominal sway row on the measured (u, r)."""
    lim = ActuatorLimits(tau_u_min_n=-100.0, tau_u_max_n=100.0, tau_r_max_nm=100.0)
    plant = Plant(MARES, eta0=(0.0, 0.0, 0.0), nu_r0=(u_d, 0.0, 0.0), limits=lim, sway_kinematics=False)
    inner = InnerLoop(MARES, coupling=inner_sway is not None)
    sway = SwayModel(MARES)
    tail = []
    for k in range(round(80.0 / 0.05)):
        u, _, r = plant.nu_r
        v_hat = sway.step(u, r, 0.05) if inner_sway == "model" else 0.0
        plant.step(*inner.step(u_d, r_d, u, r, v_hat), 0.05)
        if k * 0.05 >= 70.0:
            tail.append((float(plant.nu_r[2]), float(plant.nu_r[1])))
    r_mean, v_mean = np.mean(tail, axis=0)
    return float(r_mean), float(v_mean)


def test_the_decoupled_law_cannot_hold_a_slow_turn_on_mares():
    """(4.42) drops the Munk moment (Y_v̇ − X_u̇) u v = −41 u v N m, which beats K_d = 50 on the yaw
    rate: a fixed r_d = 0.033 rad/s (R = 35 m at 1.16 m/s) ends in a turn about eight times as fast.
    (4.41) with the nominal sway row on the measured (u, r) — no sway sensor — tracks it; that sway
    model is exact for the nominal plant, so v̂ ends at the plant's v."""
    r_plain, _ = steady_yaw_rate(None)
    r_coupled, v_coupled = steady_yaw_rate("model")
    assert r_plain > 5 * 0.033
    assert r_coupled == pytest.approx(0.033, abs=1e-4)
    sway = SwayModel(MARES)
    for _ in range(2000):
        sway.step(1.16, 0.033, 0.05)
    assert v_coupled == pytest.approx(sway.v, abs=1e-4)


def test_inner_sway_model_reaches_the_inner_loop_only():
    """``inner.sway = "model"`` on a vehicle whose observer has no sway (``observer.sway = "none"``): the
    inner loop's τ is (4.41) with v̂ from the nominal sway row run on the measured (u, r) — checked
    against a second SwayModel and InnerLoop fed the same samples — while the sway the observer and the
    outer loop see stays 0."""
    from fleet.bus.messages import Meas
    from fleet.scenario.config import load_scenario
    from vehicle.core import VehicleCore

    sc = load_scenario("4-current", overrides=(("vehicles.auv1.controller", "flc"),
                                               ("vehicles.auv1.observer.sway", "none"),
                                               ("vehicles.auv1.inner.sway", "model")))
    core = VehicleCore(sc, "auv1")
    ref_sway, ref_inner = SwayModel(MARES), InnerLoop(MARES, coupling=True)
    rng = np.random.default_rng(3)
    for k in range(40):
        u, r = 1.0 + 0.1 * rng.standard_normal(), 0.2 * rng.standard_normal()
        meas = Meas(k=k, vid="auv1", x_m=25.0 + 0.05 * k, y_m=0.05 * k, psi_rad=1.5, u_mps=u, r_radps=r)
        res = core.step(k, meas)
        v_ref = ref_sway.step(u, r, sc.time.tick_s)
        assert res.tau == pytest.approx(ref_inner.step(core.u_d, core.r_d, u, r, v_ref), abs=1e-12)
        assert core.v_hat == 0.0
    assert abs(v_ref) > 1e-3  # the sway really entered τ
