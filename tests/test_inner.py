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
