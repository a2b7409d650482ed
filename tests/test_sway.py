"""The model-based sway estimate against the true plant (an independent implementation)."""

from __future__ import annotations

import pytest

from fleet.model.vehicles import MARES, MEDUSA
from vehicle.estimation.sway import SwayModel
from world.plant import ActuatorLimits, Plant


@pytest.mark.parametrize("params", [MARES, MEDUSA], ids=["mares", "medusa"])
def test_steady_turn_sideslip_matches_plant(params):
    """Drive the plant in a steady turn, feed its (u, r) to the sway model: same v at steady state."""
    plant = Plant(params, eta0=(0.0, 0.0, 0.0), nu_r0=(1.0, 0.0, 0.0), limits=ActuatorLimits.unlimited())
    sway = SwayModel(params)
    # τ for u ≈ 1 m/s and a gentle turn; hold it until the plant settles
    tau_u = -params.Xu * 1.0 - params.Xuu * 1.0
    tau_r = 0.5
    for _ in range(6000):  # 60 s at 0.01 s
        plant.step(tau_u, tau_r, 0.01)
        u, _, r = plant.nu_r
        sway.step(float(u), float(r), 0.01)
    u, v, r = plant.nu_r
    assert abs(r) > 0.01  # really turning
    assert sway.v == pytest.approx(float(v), abs=2e-3 * max(1.0, abs(float(v))) + 1e-4)


def test_decays_without_motion():
    sway = SwayModel(MARES, v0=0.3)
    for _ in range(5000):
        sway.step(0.0, 0.0, 0.05)
    assert abs(sway.v) < 0.01
