"""The outer loops with a virtual target running in decreasing γ (γ̇ < 0, e.g. clockwise circles).

Mirror symmetry is the independent answer: (x, y, ψ) → (x, −y, −ψ) maps a circle's p(γ) onto p(−γ),
so the vehicle at the mirrored pose, following the mirrored target (γ' = −γ, ū_r' = −ū_r), must be
commanded the same surge u and the opposite yaw rate r. The FLC (4.15) meets it exactly. The MPC,
L-MPC and L-MPC-VT of ``vehicle/control/mpc.py`` met it only after their stage cost (4.32) took the target's
direction of travel σ = sign ū_r into account: the speed reference σ|∂p/∂γ|γ̇ (it was |∂p/∂γ|γ̇,
negative for γ̇ < 0, pulling the surge to u_min) and the heading reference the tangent of travel (it
was the tangent of increasing γ, pointing backwards). Before that, on the circle at the target
(30, 0, π/2), 1 m/s, the MPC commanded u = 1.00 m/s anticlockwise and 0.78 m/s clockwise, the
L-MPC-VT 0.80 and 0.08 m/s. L-MPC-VT's v_k [m/s] now changes the target's speed along its travel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.model.paths import Circle, SpeedProfile
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from vehicle.control.flc import FLC, FLCGains, InputSet, OuterInput

CIRCLE = Circle((0.0, 0.0), 30.0)
GAINS = FLCGains(delta=-0.2)
POSES = [((31.0, 1.0, math.pi / 2 + 0.1), 0.03), ((29.0, 3.0, math.pi / 2), 0.1), ((30.0, 0.0, math.pi / 2), 0.0)]


def outer(kind: str, speed: SpeedProfile):
    if kind == "flc":
        return FLC(path=CIRCLE, speed=speed, gains=GAINS, inputs=InputSet())
    from vehicle.control.mpc import MPC

    return MPC(path=CIRCLE, speed=speed, gains=GAINS, inputs=InputSet(), cfg=MPCConfig(), obstacles=(),
               control_step_s=0.2, variant=Controller(kind))  # fmt: skip


def mirrored_commands(kind: str) -> list[tuple[float, float, float, float]]:
    """(u, r) anticlockwise and (u', −r') clockwise at mirrored poses, every pose of POSES."""
    ccw, cw = outer(kind, SpeedProfile(unit="mps", base=1.0)), outer(kind, SpeedProfile(unit="mps", base=-1.0))
    out = []
    for (x, y, psi), g in POSES:
        a = ccw.step(OuterInput(eta=np.array([x, y, psi]), v_r=0.0, current=(0.0, 0.0), gamma=g, u_c=0.0))
        b = cw.step(OuterInput(eta=np.array([x, -y, -psi]), v_r=0.0, current=(0.0, 0.0), gamma=-g, u_c=0.0))
        out.append((a.u_d, a.r_d, b.u_d, -b.r_d))
    return out


def test_flc_commands_mirror_for_a_target_in_decreasing_gamma():
    for u, r, u_m, r_m in mirrored_commands("flc"):
        assert (u_m, r_m) == pytest.approx((u, r), abs=1e-12)


@pytest.mark.parametrize("kind", ["mpc", "lmpc", "lmpc-vt"])
def test_mpc_commands_mirror_for_a_target_in_decreasing_gamma(kind):
    for u, r, u_m, r_m in mirrored_commands(kind):
        assert (u_m, r_m) == pytest.approx((u, r), abs=1e-4)


def test_lmpc_vt_target_speed_change_is_along_travel():
    """v_target_mps > 0 speeds the target up in its own direction, whichever sign γ̇ has."""
    ccw = outer("lmpc-vt", SpeedProfile(unit="mps", base=1.0))
    cw = outer("lmpc-vt", SpeedProfile(unit="mps", base=-1.0))
    (x, y, psi), g = POSES[0]
    a = ccw.step(OuterInput(eta=np.array([x, y, psi]), v_r=0.0, current=(0.0, 0.0), gamma=g, u_c=0.0))
    b = cw.step(OuterInput(eta=np.array([x, -y, -psi]), v_r=0.0, current=(0.0, 0.0), gamma=-g, u_c=0.0))
    va, vb = a.telemetry["v_target_mps"], b.telemetry["v_target_mps"]
    assert vb == pytest.approx(va, abs=1e-4)
    assert b.telemetry["gamma_dot"] == pytest.approx(-a.telemetry["gamma_dot"], abs=1e-4)
