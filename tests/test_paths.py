"""Paths against finite differences and closed forms; numpy and CasADi evaluate the same expressions."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from fleet.model.paths import Circle, Line, Sinusoid, SpeedProfile, UTurn

PATHS = [
    Line((30.0, 30.0), (0.7, 0.7)),
    Circle((0.0, 0.0), 30.0),
    Sinusoid(10.0, 0.1),
    UTurn((15.0, 0.0), 20.0, 15.0, 40.0),
]


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.kind)
def test_derivatives_match_finite_differences(path):
    h = 1e-6
    for g in np.linspace(-5.0, 120.0, 53):
        if isinstance(path, UTurn) and min(abs(g - path.s1), abs(g - path.s2)) < 1e-3:
            continue  # the U's curvature jumps at its joints
        p1, p0 = np.array(path.p(g + h), float), np.array(path.p(g - h), float)
        d1, d0 = np.array(path.dp(g + h), float), np.array(path.dp(g - h), float)
        assert (p1 - p0) / (2 * h) == pytest.approx(np.array(path.dp(g), float), abs=1e-6)
        assert (d1 - d0) / (2 * h) == pytest.approx(np.array(path.ddp(g), float), abs=1e-5)


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.kind)
def test_casadi_and_numpy_agree(path):
    g = ca.SX.sym("g")
    f = ca.Function("f", [g], [ca.vertcat(*path.p(g, ca), *path.dp(g, ca), path.heading(g, ca))])
    for gv in (-3.0, 10.0, 45.0, 70.0, 100.0):
        want = [*path.p(gv), *path.dp(gv), path.heading(gv)]
        assert np.array(f(gv)).ravel() == pytest.approx(np.array(want, float), abs=1e-12)


def test_u_turn_is_continuous_and_concentric():
    inner, mid = UTurn((15.0, 0.0), 10.0, 15.0, 40.0), UTurn((15.0, 0.0), 15.0, 15.0, 40.0)
    for s in (mid.s1, mid.s2):
        a, b = np.array(mid.p(s - 1e-9), float), np.array(mid.p(s + 1e-9), float)
        assert a == pytest.approx(b, abs=1e-6)
    # the same γ puts concentric paths on the same ray from the centre (or the same height on a leg)
    for g in (10.0, 60.0, 75.0, 100.0):
        pi, pm = np.array(inner.p(g), float), np.array(mid.p(g), float)
        if mid.s1 <= g < mid.s2:
            assert math.atan2(pi[1], pi[0] - 15) == pytest.approx(math.atan2(pm[1], pm[0] - 15))
        else:
            assert pi[1] == pytest.approx(pm[1])
    # γ is the arc length of the reference path: |∂p/∂γ| = 1 on the middle path everywhere
    assert all(float(mid.tangent_norm(g)) == pytest.approx(1.0) for g in np.linspace(0, 120, 25))


def test_closest_gamma_and_distance():
    c = Circle((0.0, 0.0), 30.0)
    assert c.distance(np.array([35.0, 0.0]), 0.0) == pytest.approx(5.0)
    assert c.closest_gamma(np.array([0.0, 40.0]), 2 * math.pi + 1.0) == pytest.approx(2 * math.pi + math.pi / 2)
    s = Sinusoid(10.0, 0.1)
    g = s.closest_gamma(np.array([20.0, 12.0]), 18.0)
    px, py = s.p(g)
    dx, dy = s.dp(g)
    assert (20.0 - px) * dx + (12.0 - py) * dy == pytest.approx(0.0, abs=1e-9)  # orthogonality


def test_speed_profiles():
    line = Line((0.0, 0.0), (0.7, 0.7))
    sp = SpeedProfile(unit="mps", base=1.0)
    assert float(sp.gamma_dot(line, 3.0)) * math.hypot(0.7, 0.7) == pytest.approx(1.0)
    pw = SpeedProfile(unit="gamma_rate", breakpoints=(math.pi,), values=(0.02, 0.033))
    assert float(pw.gamma_dot(line, 1.0)) == pytest.approx(0.02)
    assert float(pw.gamma_dot(line, 4.0)) == pytest.approx(0.033)


def test_a_piecewise_rate_at_a_number_is_the_array_evaluation_bit_for_bit():
    """The scalar branch of SpeedProfile._piecewise (plain floats) against its array branch (numpy)."""
    line = Line((0.0, 0.0), (1.0, 0.0))
    pw = SpeedProfile(unit="gamma_rate", breakpoints=(-1.0, math.pi, 5.0), values=(0.1, -0.03, 0.033, 2))
    rng = np.random.default_rng(7)
    gammas = [*rng.uniform(-3.0, 8.0, 200), -1.0, math.pi, 5.0, np.nextafter(math.pi, 0.0), math.inf,
              -math.inf, math.nan, 0, np.float64(4.0)]
    with np.errstate(invalid="ignore"):  # 0·inf in the array branch, as in the scalar one
        arrays = np.asarray(pw.gamma_dot(line, np.array(gammas, float)))
    for g, want in zip(gammas, arrays, strict=True):
        got = pw.gamma_dot(line, g)
        assert (math.isnan(got) and math.isnan(want)) or got == want, g
        assert np.float64(got).tobytes() == np.float64(want).tobytes() or math.isnan(want)
