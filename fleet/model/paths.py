"""Reference paths p_ref(γ) and speed assignments u_ref(γ) (thesis §4.1;
docs/model.md#paths-and-virtual-targets, #scenarios).

Used by the vehicles (guidance: FLC, MPC, cooperative layer), by the world (nothing but the
obstacles) and by the recorder (cross-track error metrics), so it lives in ``fleet``.

Every path gives p(γ), ∂p/∂γ and ∂²p/∂γ² as tuples of two scalars, written once against an
array namespace ``xp`` so that the same expressions serve numpy (floats and arrays) and CasADi
(SX symbols inside the MPC's prediction model). The speed assignment is a *path* speed in m/s or
a γ-rate in γ-units/s, of either sign (negative: the path is run in decreasing γ); both give the
virtual target's nominal dynamics γ̇ = u_ref(γ) (4.28), integrated by :class:`NominalFlow`.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

Scalar = Any  # float, numpy array or casadi SX/MX


class Path:
    """A planar path parametrised by γ. Subclasses implement ``_p``, ``_dp``, ``_ddp``."""

    kind: str = "path"

    def p(self, gamma: Scalar, xp: ModuleType = np) -> tuple[Scalar, Scalar]:
        return self._p(gamma, xp)

    def dp(self, gamma: Scalar, xp: ModuleType = np) -> tuple[Scalar, Scalar]:
        return self._dp(gamma, xp)

    def ddp(self, gamma: Scalar, xp: ModuleType = np) -> tuple[Scalar, Scalar]:
        return self._ddp(gamma, xp)

    # -- derived geometry ------------------------------------------------------------------
    def tangent_norm(self, gamma: Scalar, xp: ModuleType = np) -> Scalar:
        """|∂p/∂γ| [m per γ-unit]."""
        dx, dy = self._dp(gamma, xp)
        return xp.sqrt(dx * dx + dy * dy)

    def heading(self, gamma: Scalar, xp: ModuleType = np) -> Scalar:
        """Tangent heading ψ_ref(γ) = atan2(∂y/∂γ, ∂x/∂γ) [rad]."""
        dx, dy = self._dp(gamma, xp)
        return xp.arctan2(dy, dx) if xp is np else xp.atan2(dy, dx)

    def curvature_per_gamma(self, gamma: Scalar, xp: ModuleType = np) -> Scalar:
        """dψ_ref/dγ = (x' y'' − y' x'') / |p'|² [rad per γ-unit]."""
        dx, dy = self._dp(gamma, xp)
        ddx, ddy = self._ddp(gamma, xp)
        return (dx * ddy - dy * ddx) / (dx * dx + dy * dy)

    def closest_gamma(self, point: np.ndarray, gamma_guess: float, window: float | None = None) -> float:
        """γ of the point of the path nearest to ``point``, searched around ``gamma_guess``.

        The generic version samples a window and refines by Newton steps on
        d/dγ ½|p(γ) − point|²; subclasses with closed forms override it.
        """
        w = self.default_window() if window is None else window
        grid = np.linspace(gamma_guess - w, gamma_guess + w, 401)
        px, py = self._p(grid, np)
        d2 = (px - point[0]) ** 2 + (py - point[1]) ** 2
        g = float(grid[int(np.argmin(d2))])
        for _ in range(20):
            px, py = self._p(g, np)
            dx, dy = self._dp(g, np)
            ddx, ddy = self._ddp(g, np)
            ex, ey = px - point[0], py - point[1]
            grad = ex * dx + ey * dy
            hess = dx * dx + dy * dy + ex * ddx + ey * ddy
            if hess <= 1e-12:
                break
            step = grad / hess
            g -= float(np.clip(step, -w / 10, w / 10))
            if abs(step) < 1e-12:
                break
        return g

    def distance(self, point: np.ndarray, gamma_guess: float) -> float:
        """Cross-track distance [m] from ``point`` to the path curve near ``gamma_guess``."""
        g = self.closest_gamma(point, gamma_guess)
        px, py = self._p(g, np)
        return float(math.hypot(point[0] - px, point[1] - py))

    def default_window(self) -> float:
        return 50.0

    def polyline(self, gamma_from: float, gamma_to: float, n: int = 400) -> np.ndarray:
        """Points of the path for drawing, shape (n, 2)."""
        g = np.linspace(gamma_from, gamma_to, n)
        px, py = self._p(g, np)
        return np.column_stack([np.broadcast_to(px, g.shape), np.broadcast_to(py, g.shape)])

    def _p(self, gamma: Scalar, xp: ModuleType) -> tuple[Scalar, Scalar]:
        raise NotImplementedError

    def _dp(self, gamma: Scalar, xp: ModuleType) -> tuple[Scalar, Scalar]:
        raise NotImplementedError

    def _ddp(self, gamma: Scalar, xp: ModuleType) -> tuple[Scalar, Scalar]:
        raise NotImplementedError


@dataclass(frozen=True)
class Line(Path):
    """p(γ) = origin + direction·γ (scenarios 1a, 2a: origin (30, 30), direction (0.7, 0.7))."""

    origin: tuple[float, float]
    direction: tuple[float, float]
    kind = "line"

    def _p(self, gamma, xp):
        return self.origin[0] + self.direction[0] * gamma, self.origin[1] + self.direction[1] * gamma

    def _dp(self, gamma, xp):
        zero = 0.0 * gamma
        return self.direction[0] + zero, self.direction[1] + zero

    def _ddp(self, gamma, xp):
        zero = 0.0 * gamma
        return zero, zero

    def closest_gamma(self, point, gamma_guess, window=None):
        d = np.asarray(self.direction, float)
        return float(np.dot(np.asarray(point[:2], float) - np.asarray(self.origin, float), d) / np.dot(d, d))


@dataclass(frozen=True)
class Circle(Path):
    """p(γ) = centre + R (cos γ, sin γ), γ in radians, counter-clockwise (scenarios 1b, 3a, 4, 5)."""

    center: tuple[float, float]
    radius: float
    kind = "circle"

    def _p(self, gamma, xp):
        return self.center[0] + self.radius * xp.cos(gamma), self.center[1] + self.radius * xp.sin(gamma)

    def _dp(self, gamma, xp):
        return -self.radius * xp.sin(gamma), self.radius * xp.cos(gamma)

    def _ddp(self, gamma, xp):
        return -self.radius * xp.cos(gamma), -self.radius * xp.sin(gamma)

    def closest_gamma(self, point, gamma_guess, window=None):
        ang = math.atan2(point[1] - self.center[1], point[0] - self.center[0])
        # the branch of the angle nearest to the guess, so γ stays continuous over laps
        return ang + 2.0 * math.pi * round((gamma_guess - ang) / (2.0 * math.pi))

    def default_window(self) -> float:
        return math.pi


@dataclass(frozen=True)
class Sinusoid(Path):
    """p(γ) = (γ, A sin(ω γ)) (scenario 2b: A = 10 m, ω = 0.1 per m)."""

    amplitude: float
    wavenumber: float
    kind = "sinusoid"

    def _p(self, gamma, xp):
        return gamma, self.amplitude * xp.sin(self.wavenumber * gamma)

    def _dp(self, gamma, xp):
        return 1.0 + 0.0 * gamma, self.amplitude * self.wavenumber * xp.cos(self.wavenumber * gamma)

    def _ddp(self, gamma, xp):
        return 0.0 * gamma, -self.amplitude * self.wavenumber**2 * xp.sin(self.wavenumber * gamma)

    def default_window(self) -> float:
        return 20.0


def _select(xp: ModuleType, cond: Scalar, a: Scalar, b: Scalar) -> Scalar:
    """``a`` where ``cond`` else ``b``, for numpy and CasADi alike."""
    return np.where(cond, a, b) if xp is np else xp.if_else(cond, a, b)


@dataclass(frozen=True)
class UTurn(Path):
    """One "U" of a lawn-mower survey (scenario 3b): up a straight leg, a semicircle, down a leg.

    Concentric U's share the centre ``center`` of their semicircles; ``radius`` is this path's,
    ``ref_radius`` the one whose arc length γ measures (the middle vehicle's in 3b, so that
    "1 m/s on AUV2's path" is γ̇ = 1). With s₁ = L (``leg_length``) and s₂ = L + π·R_ref:

        γ < s₁:        p = (c_x + R, c_y − L + γ)                    (up)
        s₁ ≤ γ < s₂:   p = c + R (cos θ, sin θ),  θ = (γ − s₁)/R_ref   (counter-clockwise)
        γ ≥ s₂:        p = (c_x − R, c_y − (γ − s₂))                  (down)

    Every vehicle is at the same θ (or the same height on its leg) for the same γ, so γ-consensus
    aligns them; the legs extend beyond both ends.
    """

    center: tuple[float, float]
    radius: float
    ref_radius: float
    leg_length: float
    kind = "u_turn"

    @property
    def s1(self) -> float:
        return self.leg_length

    @property
    def s2(self) -> float:
        return self.leg_length + math.pi * self.ref_radius

    def _theta(self, gamma, xp):
        g = _select(xp, gamma < self.s1, self.s1, _select(xp, gamma > self.s2, self.s2, gamma))
        return (g - self.s1) / self.ref_radius

    def _p(self, gamma, xp):
        cx, cy, R = self.center[0], self.center[1], self.radius
        th = self._theta(gamma, xp)
        x = _select(xp, gamma < self.s1, cx + R, _select(xp, gamma >= self.s2, cx - R, cx + R * xp.cos(th)))
        y = _select(xp, gamma < self.s1, cy - self.leg_length + gamma,
                    _select(xp, gamma >= self.s2, cy - (gamma - self.s2), cy + R * xp.sin(th)))
        return x, y

    def _dp(self, gamma, xp):
        th, k = self._theta(gamma, xp), self.radius / self.ref_radius
        dx = _select(xp, gamma < self.s1, 0.0, _select(xp, gamma >= self.s2, 0.0, -k * xp.sin(th)))
        dy = _select(xp, gamma < self.s1, 1.0, _select(xp, gamma >= self.s2, -1.0, k * xp.cos(th)))
        return dx + 0.0 * gamma, dy + 0.0 * gamma

    def _ddp(self, gamma, xp):
        th, k = self._theta(gamma, xp), self.radius / self.ref_radius**2
        on_arc = (gamma >= self.s1) * (gamma < self.s2) if xp is np else xp.logic_and(gamma >= self.s1,
                                                                                       gamma < self.s2)
        return _select(xp, on_arc, -k * xp.cos(th), 0.0), _select(xp, on_arc, -k * xp.sin(th), 0.0)

    def default_window(self) -> float:
        return 10.0


@dataclass(frozen=True)
class SpeedProfile:
    """Speed assignment u_ref(γ) of the virtual target (4.28).

    ``unit`` is ``"mps"`` (a speed along the path, v(γ) = base + amplitude·sin(wavenumber·γ),
    converted to γ̇ = v/|∂p/∂γ|) or ``"gamma_rate"`` (γ̇ directly, piecewise constant in γ with
    ``breakpoints`` γ_0 < γ_1 < … and ``values`` for [−∞, γ_1), [γ_1, γ_2), …).
    """

    unit: str
    base: float = 0.0
    amplitude: float = 0.0
    wavenumber: float = 0.0
    breakpoints: tuple[float, ...] = ()
    values: tuple[float, ...] = ()

    def speed_mps(self, path: Path, gamma: Scalar, xp: ModuleType = np) -> Scalar:
        """Speed of the virtual target along the path [m/s] at nominal γ̇."""
        if self.unit == "mps":
            return self.base + self.amplitude * xp.sin(self.wavenumber * gamma)
        return self.gamma_dot(path, gamma, xp) * path.tangent_norm(gamma, xp)

    def gamma_dot(self, path: Path, gamma: Scalar, xp: ModuleType = np) -> Scalar:
        """γ̇ = u_ref(γ) [γ-units/s]."""
        if self.unit == "mps":
            return self.speed_mps(path, gamma, xp) / path.tangent_norm(gamma, xp)
        return self._piecewise(gamma, xp)

    def _piecewise(self, gamma: Scalar, xp: ModuleType) -> Scalar:
        if xp is np and isinstance(gamma, (float, int, np.floating, np.integer)):
            # a number (every call of a step): the same IEEE sums as the array branch, without numpy's
            # ~20 µs of np.where per call
            acc = self.values[0] + 0.0 * float(gamma)
            for g_k, v_prev, v_k in zip(self.breakpoints, self.values[:-1], self.values[1:], strict=True):
                acc = acc + ((v_k - v_prev) if gamma >= g_k else 0.0)
            return acc
        out = self.values[0] + 0.0 * gamma
        for g_k, v_prev, v_k in zip(self.breakpoints, self.values[:-1], self.values[1:], strict=True):
            if xp is np:
                out = out + np.where(np.asarray(gamma) >= g_k, v_k - v_prev, 0.0)
            else:
                out = out + xp.if_else(gamma >= g_k, v_k - v_prev, 0.0)
        return out


# -- the nominal flow γ̇ = ū_r(γ) + c, c constant -------------------------------------------------
class NominalFlow:
    """Flow of γ̇ = ū_r(γ) + c with c held constant: the cooperative layer's estimates (5.8)
    (``vehicle/cooperation/consensus.py``) and, with c = 0, the assigned progress of a virtual target that the
    recorder's mission verdict measures against (``fleet/run/metrics.py``).

    Exact for a piecewise-constant γ-rate profile (``SpeedProfile.unit == "gamma_rate"``): the
    motion is piecewise linear between breakpoints; a breakpoint where the rate changes sign is
    an equilibrium (Filippov sliding). Exact too for a constant speed along a line or a circle, where
    |∂p/∂γ| and so ū_r are constant: γ + (ū_r + c) dt. Otherwise classical RK4 with equal substeps
    ≤ ``rk4_step_s``.
    """

    def __init__(self, path: Path, speed: SpeedProfile, *, rk4_step_s: float = 0.05) -> None:
        if not rk4_step_s > 0:
            raise ValueError("rk4_step_s must be positive")
        self.path, self.speed, self.rk4_step_s = path, speed, rk4_step_s
        self.exact = speed.unit == "gamma_rate"
        self._bps = tuple(float(b) for b in speed.breakpoints)
        self._vals = tuple(float(v) for v in speed.values)
        # ū_r when it does not depend on γ (a constant speed on a line or a circle), else None
        constant = not self.exact and speed.amplitude == 0.0 and path.kind in ("line", "circle")
        self._rate = float(speed.gamma_dot(path, 0.0)) if constant else None

    def u_r(self, gamma: float) -> float:
        """ū_r(γ) [γ-units/s]."""
        if self._rate is not None:
            return self._rate
        if self.exact:
            return self._vals[bisect_right(self._bps, gamma)]
        return float(self.speed.gamma_dot(self.path, gamma))

    def advance(self, gamma: float, c: float, dt: float) -> float:
        """γ(t + dt) from γ(t) under γ̇ = ū_r(γ) + c; dt ≤ 0 returns γ unchanged."""
        if not dt > 0:
            return gamma
        if self._rate is not None:
            return gamma + (self._rate + c) * dt
        if self.exact:
            return self._advance_exact(gamma, c, dt)
        n = max(1, math.ceil(dt / self.rk4_step_s - 1e-9))
        h = dt / n
        g = gamma
        for _ in range(n):
            k1 = self.u_r(g) + c
            k2 = self.u_r(g + 0.5 * h * k1) + c
            k3 = self.u_r(g + 0.5 * h * k2) + c
            k4 = self.u_r(g + h * k3) + c
            g = g + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return g

    def _advance_exact(self, gamma: float, c: float, dt: float) -> float:
        bps, vals = self._bps, self._vals
        r = bisect_right(bps, gamma)  # region r: bps[r-1] ≤ γ < bps[r] (as SpeedProfile: γ ≥ b)
        g, t_left = gamma, dt
        for _ in range(2 * len(bps) + 2):  # each pass crosses one breakpoint or ends
            rate = vals[r] + c
            if rate > 0.0 and r < len(bps):
                tau = (bps[r] - g) / rate
                if tau > t_left:
                    return g + rate * t_left
                g, t_left, r = bps[r], t_left - tau, r + 1
                if vals[r] + c <= 0.0:
                    return g  # the rate above points back: γ stays on the breakpoint
            elif rate < 0.0 and r > 0:
                tau = (g - bps[r - 1]) / -rate
                if tau > t_left:
                    return g + rate * t_left
                g, t_left, r = bps[r - 1], t_left - tau, r - 1
                if vals[r] + c >= 0.0:
                    return g
            else:
                return g + rate * t_left
        return g
