"""The FLC reference law against its closed-form Lyapunov derivative (4.21) and the inner loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.model.paths import Circle, Line, SpeedProfile
from fleet.model.vehicles import MARES, MEDUSA
from vehicle.control.flc import FLC, FLCGains, InputSet, OuterInput, PathPoint, lyapunov, reference_law, vdot, vdot_ref
from vehicle.control.inner import InnerLoop

GAINS = FLCGains(delta=-0.5, kk=(1.0, 0.6))


def kinematics(eta, u, r, v_r, current):
    """Independent of vehicle.control.flc: η̇ = R(ψ)(u, v_r) + v_c, ψ̇ = r."""
    c, s = math.cos(eta[2]), math.sin(eta[2])
    return np.array([c * u - s * v_r + current[0], s * u + c * v_r + current[1], r])


def test_vdot_formula_matches_finite_difference_of_v():
    """V̇(u, r) of vdot() against d/dt V along the kinematics, at random states and controls."""
    rng = np.random.default_rng(7)
    path, speed = Circle((0.0, 0.0), 30.0), SpeedProfile(unit="mps", base=1.0)
    for _ in range(50):
        eta = np.array([*rng.uniform(-40, 40, 2), rng.uniform(-math.pi, math.pi)])
        gamma, u, r, v_r = rng.uniform(0, 6), rng.uniform(0, 1.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2)
        current = tuple(rng.uniform(-0.3, 0.3, 2))
        gd = float(speed.gamma_dot(path, gamma))

        def V(eta_, g_):
            pt = PathPoint(p_ref=tuple(float(c) for c in path.p(g_)), dp=(0.0, 0.0), gamma_dot=0.0)
            return lyapunov(eta_, pt, GAINS)

        h = 1e-6
        eta_dot = kinematics(eta, u, r, v_r, current)
        fd = (V(eta + h * eta_dot, gamma + h * gd) - V(eta - h * eta_dot, gamma - h * gd)) / (2 * h)
        pt = PathPoint(p_ref=tuple(float(c) for c in path.p(gamma)), dp=tuple(float(c) for c in path.dp(gamma)),
                       gamma_dot=gd)
        assert vdot(eta, u, r, v_r, current, pt, GAINS) == pytest.approx(fd, abs=1e-6)


def test_reference_law_gives_4_21_exactly():
    rng = np.random.default_rng(3)
    path = Line((30.0, 30.0), (0.7, 0.7))
    for _ in range(100):
        eta = np.array([*rng.uniform(0, 60, 2), rng.uniform(-math.pi, math.pi)])
        g = rng.uniform(0, 40)
        pt = PathPoint(p_ref=tuple(float(c) for c in path.p(g)), dp=(0.7, 0.7), gamma_dot=1 / math.hypot(0.7, 0.7))
        current = tuple(rng.uniform(-0.2, 0.2, 2))
        u, r = reference_law(eta, 0.0, current, pt, GAINS)
        assert vdot(eta, u, r, 0.0, current, pt, GAINS) == pytest.approx(vdot_ref(eta, pt, GAINS), abs=1e-9)


def test_unsaturated_closed_loop_follows_4_21_and_converges():
    """Integrate the closed loop (RK4, kinematic model) from near the path: the reference law stays
    inside U, V decays exactly as ∫ −εᵀK tanh ε dt, and e → δ_vec."""
    path, speed = Circle((0.0, 0.0), 30.0), SpeedProfile(unit="mps", base=1.0)
    flc = FLC(path=path, speed=speed, gains=GAINS, inputs=InputSet(u_max=10.0, r_max=10.0))
    eta, gamma, h = np.array([30.8, 0.4, math.pi / 2 + 0.1]), 0.0, 0.01
    v0 = None
    integral = 0.0

    def f(state):
        e, g = state[:3], state[3]
        out = flc.step(OuterInput(eta=e, v_r=0.0, current=(0.0, 0.0), gamma=g, u_c=0.0))
        assert out.telemetry["saturated"] == 0.0
        return np.array([*kinematics(e, out.u_d, out.r_d, 0.0, (0.0, 0.0)), speed.gamma_dot(path, g)]), out

    state = np.array([*eta, gamma])
    for _ in range(3000):
        k1, out = f(state)
        if v0 is None:
            v0 = out.telemetry["lyapunov"]
        k2, o2 = f(state + 0.5 * h * k1)
        k3, o3 = f(state + 0.5 * h * k2)
        k4, o4 = f(state + h * k3)
        integral += h / 6 * (out.telemetry["vdot_ref"] + 2 * o2.telemetry["vdot_ref"]
                             + 2 * o3.telemetry["vdot_ref"] + o4.telemetry["vdot_ref"])
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    _, out = f(state)
    assert out.telemetry["lyapunov"] == pytest.approx(v0 + integral, abs=1e-6)
    assert out.telemetry["lyapunov"] < 1e-6  # e → δ_vec


def test_saturation_is_reported_and_applied():
    path, speed = Line((30.0, 30.0), (0.7, 0.7)), SpeedProfile(unit="mps", base=1.0)
    flc = FLC(path=path, speed=speed, gains=GAINS, inputs=InputSet())
    out = flc.step(OuterInput(eta=np.array([55.0, 10.0, -math.pi / 2]), v_r=0.0, current=(0.0, 0.0), gamma=0.0,
                              u_c=0.0))
    assert out.telemetry["saturated"] == 1.0
    assert 0.0 <= out.u_d <= 1.5 and abs(out.r_d) <= 0.5
    assert out.telemetry["vdot"] == out.telemetry["vdot_bound"]


@pytest.mark.parametrize("params", [MEDUSA, MARES], ids=["medusa", "mares"])
def test_inner_loop_holds_steady_speed(params):
    """At u = u_d the law supplies exactly the damping force of the design model."""
    inner = InnerLoop(params=params)
    tau_u, tau_r = inner.step(1.0, 0.1, 1.0, 0.1)
    assert tau_u == pytest.approx(-params.Xu * 1.0 - params.Xuu * 1.0)
    assert tau_r == pytest.approx(-params.Nr * 0.1 - params.Nrr * 0.01)
    tau_u2, _ = inner.step(1.0, 0.0, 0.8, 0.0)
    assert tau_u2 > tau_u - 1e-9  # below the commanded speed it pushes harder
