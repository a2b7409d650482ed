"""The true plant: 3-DOF (surge, sway, yaw) vehicle dynamics with an ocean current (docs/model.md#plant).

Where it sits: the world process owns one :class:`Plant` per vehicle. Between two control
commands it holds τ constant (zero-order hold) and integrates the plant with classical RK4 at a
fixed step ``step_s`` (default 0.01 s), passing τ through the actuator model (slew-rate limit, then
saturation) at every substep. The world then samples :attr:`Plant.eta` / :attr:`Plant.nu_r` for the
sensors (``world.sensors``) and the logs. Pure numpy/float code: no I/O, no randomness.

Thesis equations (3.18)–(3.26), written in velocities relative to the water ν_r = ν − ν_c:

- kinematics (3.26): η̇ = J(ψ) ν_r + (v_cx, v_cy, 0), J(ψ) = [[c, −s, 0], [s, c, 0], [0, 0, 1]];
  with ``sway_kinematics = False`` (scenario key ``plant.sway_kinematics``, docs/model.md#kinematics-and-sway)
  (3.26) is read as the thesis prints it, "0 + v_c": η̇ = J(ψ) (u_r, 0, r) + (v_cx, v_cy, 0) — the
  sway v_r still evolves in the dynamics (and couples into surge and yaw) but moves nothing;
- kinetics (3.18)–(3.23): M ν̇_r + C(ν_r) ν_r + D(ν_r) ν_r = τ, τ = (τ_u, 0, τ_r)
  (underactuated: no sway force). M, C and D are given by :func:`mass_matrix`, :func:`coriolis`
  and :func:`damping`.

State vector x = (x, y, ψ, u_r, v_r, r) [m, m, rad, m/s, m/s, rad/s]. ψ is integrated as a
continuous angle (never wrapped); :attr:`Plant.psi_wrapped` gives it in (−π, π].

The matrix functions are the readable reference; the integrator uses the same equations with the
products written out by hand on Python floats (:func:`derivatives` is checked against the matrix
form in ``tests/test_plant.py``), because it runs 4·100 times per simulated second per vehicle.

Actuator decision (docs/model.md#actuators): the slew limiter works like Simulink's rate-limiter
block, evaluated once per plant substep h: τ_k = τ_{k−1} + clip(τ_cmd − τ_{k−1}, −R h, R h), then
saturation. The limiter's memory is the *applied* (saturated) τ, i.e. the physical thrust, so there
is no wind-up when the command sits beyond a saturation limit (for an in-range memory this equals
saturating first and rate-limiting second). Numbers for the rate limits belong to the scenario file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from fleet.model.angles import wrap_to_pi
from fleet.model.vehicles import HydroParams

_State = tuple[float, float, float, float, float, float]

# Tolerance for duration_s / step_s being an integer (Plant.step).
_INTEGER_STEPS_TOL = 1e-9


# --------------------------------------------------------------------------------------------
# Matrix form (reference, readable)
# --------------------------------------------------------------------------------------------


def mass_matrix(p: HydroParams) -> np.ndarray:
    """Rigid-body plus added mass M (3.19) [kg, kg m, kg m^2]."""
    return np.array(
        [
            [p.m - p.Xu_dot, 0.0, 0.0],
            [0.0, p.m - p.Yv_dot, -p.Yr_dot],
            [0.0, -p.Nv_dot, p.Iz - p.Nr_dot],
        ]
    )


def coriolis(p: HydroParams, nu_r: Sequence[float] | np.ndarray) -> np.ndarray:
    """Coriolis and centripetal matrix C(ν) (3.20); skew-symmetric, so νᵀCν = 0."""
    u, v, _r = (float(c) for c in nu_r)
    a = (p.m - p.Yv_dot) * v
    b = (p.m - p.Xu_dot) * u
    return np.array([[0.0, 0.0, -a], [0.0, 0.0, b], [a, -b, 0.0]])


def damping(p: HydroParams, nu_r: Sequence[float] | np.ndarray) -> np.ndarray:
    """Linear plus quadratic hydrodynamic damping D(ν) (3.21)–(3.23)."""
    u, v, r = (abs(float(c)) for c in nu_r)
    linear = np.array([[p.Xu, 0.0, 0.0], [0.0, p.Yv, p.Yr], [0.0, p.Nv, p.Nr]])
    quadratic = np.array(
        [
            [p.Xuu * u, 0.0, 0.0],
            [0.0, p.Yvv * v, p.Yrr * r],
            [0.0, p.Nvv * v, p.Nrr * r],
        ]
    )
    return -linear - quadratic


def kinetic_energy(p: HydroParams, nu_r: Sequence[float] | np.ndarray) -> float:
    """Kinetic energy relative to the water ½ ν_rᵀ M ν_r [J]."""
    nu = np.asarray(nu_r, dtype=float)
    return 0.5 * float(nu @ mass_matrix(p) @ nu)


# --------------------------------------------------------------------------------------------
# Fast scalar form (hot path)
# --------------------------------------------------------------------------------------------


class _Coefs(NamedTuple):
    """Plain-float coefficients of (3.18)–(3.26), with M⁻¹ precomputed."""

    a: float  # m − Y_v̇ [kg]
    b: float  # m − X_u̇ [kg]
    Xu: float
    Xuu: float
    Yv: float
    Yvv: float
    Yr: float
    Yrr: float
    Nv: float
    Nvv: float
    Nr: float
    Nrr: float
    inv00: float  # M⁻¹ entries; M⁻¹ is block-diagonal (surge | sway-yaw)
    inv11: float
    inv12: float
    inv21: float
    inv22: float
    kv: float = 1.0  # 1: relative sway in the kinematics (3.26) (default); 0: the thesis's "0 + v_c"


def _coefs_from(p: HydroParams, m_inv: np.ndarray) -> _Coefs:
    mi = np.asarray(m_inv, dtype=float)
    if mi.shape != (3, 3):
        raise ValueError(f"m_inv must be 3x3, got shape {mi.shape}")
    return _Coefs(
        a=p.m - p.Yv_dot, b=p.m - p.Xu_dot,
        Xu=p.Xu, Xuu=p.Xuu, Yv=p.Yv, Yvv=p.Yvv, Yr=p.Yr, Yrr=p.Yrr,
        Nv=p.Nv, Nvv=p.Nvv, Nr=p.Nr, Nrr=p.Nrr,
        inv00=float(mi[0, 0]), inv11=float(mi[1, 1]), inv12=float(mi[1, 2]),
        inv21=float(mi[2, 1]), inv22=float(mi[2, 2]),
    )  # fmt: skip


@lru_cache(maxsize=64)
def _coefs(p: HydroParams) -> _Coefs:
    M = mass_matrix(p)
    if abs(np.linalg.det(M)) < 1e-12:
        raise ValueError(f"singular mass matrix for {p}")
    return _coefs_from(p, np.linalg.inv(M))


def _coefs_for(p: HydroParams, m_inv: np.ndarray | None, sway_kinematics: bool = True) -> _Coefs:
    k = _coefs(p) if m_inv is None else _coefs_from(p, m_inv)
    return k if sway_kinematics else k._replace(kv=0.0)


def _f(k: _Coefs, s: _State, tau_u: float, tau_r: float, vcx: float, vcy: float) -> _State:
    """ẋ for x = (x, y, ψ, u_r, v_r, r); the matrix products of (3.18)–(3.26) written out."""
    _, _, psi, u, v, r = s
    c = math.cos(psi)
    sn = math.sin(psi)
    # η̇ = J(ψ) ν_r + v_c (3.26)
    vk = k.kv * v  # the sway that moves the vehicle: v_r, or 0 with plant.sway_kinematics = false
    xd = c * u - sn * vk + vcx
    yd = sn * u + c * vk + vcy
    # f = τ − C(ν_r)ν_r − D(ν_r)ν_r (3.18), τ = (τ_u, 0, τ_r)
    au = abs(u)
    av = abs(v)
    ar = abs(r)
    f0 = tau_u + k.a * v * r + (k.Xu + k.Xuu * au) * u
    f1 = -k.b * u * r + (k.Yv + k.Yvv * av) * v + (k.Yr + k.Yrr * ar) * r
    f2 = tau_r - (k.a - k.b) * u * v + (k.Nv + k.Nvv * av) * v + (k.Nr + k.Nrr * ar) * r
    # ν̇_r = M⁻¹ f (M block-diagonal: surge decoupled from sway-yaw)
    return (
        xd,
        yd,
        r,
        k.inv00 * f0,
        k.inv11 * f1 + k.inv12 * f2,
        k.inv21 * f1 + k.inv22 * f2,
    )


def _rk4(k: _Coefs, s: _State, tau_u: float, tau_r: float, vcx: float, vcy: float, h: float) -> _State:
    """One classical RK4 step, τ and v_c constant over the step (written out: no temporaries)."""
    x0, x1, x2, x3, x4, x5 = s
    hh = 0.5 * h
    a0, a1, a2, a3, a4, a5 = _f(k, s, tau_u, tau_r, vcx, vcy)
    b0, b1, b2, b3, b4, b5 = _f(
        k, (x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, x5 + hh * a5),
        tau_u, tau_r, vcx, vcy,
    )  # fmt: skip
    c0, c1, c2, c3, c4, c5 = _f(
        k, (x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, x5 + hh * b5),
        tau_u, tau_r, vcx, vcy,
    )  # fmt: skip
    d0, d1, d2, d3, d4, d5 = _f(
        k, (x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4, x5 + h * c5),
        tau_u, tau_r, vcx, vcy,
    )  # fmt: skip
    h6 = h / 6.0
    return (
        x0 + h6 * (a0 + 2.0 * (b0 + c0) + d0),
        x1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
        x2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
        x3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
        x4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
        x5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
    )


def _as_state(x: Sequence[float] | np.ndarray) -> _State:
    arr = np.asarray(x, dtype=float)
    if arr.shape != (6,):
        raise ValueError(f"state must have shape (6,) = (x, y, psi, u_r, v_r, r), got {arr.shape}")
    x0, x1, x2, x3, x4, x5 = (float(c) for c in arr)
    return (x0, x1, x2, x3, x4, x5)


def _pair(name: str, value: Sequence[float] | np.ndarray) -> tuple[float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {arr.shape}")
    return float(arr[0]), float(arr[1])


def derivatives(
    p: HydroParams,
    x: Sequence[float] | np.ndarray,
    tau_u: float,
    tau_r: float,
    current_xy: Sequence[float] | np.ndarray = (0.0, 0.0),
    *,
    m_inv: np.ndarray | None = None,
    sway_kinematics: bool = True,
) -> np.ndarray:
    """ẋ of the plant (3.18)–(3.26) at state x = (x, y, ψ, u_r, v_r, r).

    ``tau_u`` [N], ``tau_r`` [N m]; ``current_xy`` = (v_cx, v_cy) [m/s] in {I}. ``m_inv`` overrides
    the (cached) inverse of :func:`mass_matrix`. ``sway_kinematics = False``: (3.26) without v_r.
    """
    vcx, vcy = _pair("current_xy", current_xy)
    k = _coefs_for(p, m_inv, sway_kinematics)
    return np.array(_f(k, _as_state(x), float(tau_u), float(tau_r), vcx, vcy))


def rk4_step(
    p: HydroParams,
    x: Sequence[float] | np.ndarray,
    tau: Sequence[float] | np.ndarray,
    current: Sequence[float] | np.ndarray,
    h: float,
    *,
    m_inv: np.ndarray | None = None,
    sway_kinematics: bool = True,
) -> np.ndarray:
    """One classical RK4 step of length ``h`` [s] with τ = (τ_u, τ_r) held (zero-order hold)."""
    tau_u, tau_r = _pair("tau", tau)
    vcx, vcy = _pair("current", current)
    k = _coefs_for(p, m_inv, sway_kinematics)
    return np.array(_rk4(k, _as_state(x), tau_u, tau_r, vcx, vcy, float(h)))


# --------------------------------------------------------------------------------------------
# Actuator and plant object
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActuatorLimits:
    """Saturation and optional slew-rate limits on τ (docs/model.md#actuators).

    ``tau_u_min_n ≤ τ_u ≤ tau_u_max_n`` [N], ``|τ_r| ≤ tau_r_max_nm`` [N m]; the rates are
    |dτ_u/dt| ≤ ``tau_u_rate_n_per_s`` [N/s] and |dτ_r/dt| ≤ ``tau_r_rate_nm_per_s`` [N m/s],
    ``None`` meaning no rate limit. Infinite bounds are allowed (no saturation).
    """

    tau_u_min_n: float
    tau_u_max_n: float
    tau_r_max_nm: float
    tau_u_rate_n_per_s: float | None = None
    tau_r_rate_nm_per_s: float | None = None

    def __post_init__(self) -> None:
        if math.isnan(self.tau_u_min_n) or math.isnan(self.tau_u_max_n) or self.tau_u_min_n > self.tau_u_max_n:
            raise ValueError(f"need tau_u_min_n <= tau_u_max_n, got {self.tau_u_min_n} > {self.tau_u_max_n}")
        if not self.tau_r_max_nm >= 0.0:
            raise ValueError(f"tau_r_max_nm must be >= 0, got {self.tau_r_max_nm}")
        for name in ("tau_u_rate_n_per_s", "tau_r_rate_nm_per_s"):
            rate = getattr(self, name)
            if rate is not None and not rate > 0.0:
                raise ValueError(f"{name} must be > 0 or None, got {rate}")

    @classmethod
    def unlimited(cls) -> ActuatorLimits:
        """No saturation and no rate limit (τ applied as commanded)."""
        return cls(tau_u_min_n=-math.inf, tau_u_max_n=math.inf, tau_r_max_nm=math.inf)

    def apply(self, tau_prev_u: float, tau_prev_r: float, cmd_u: float, cmd_r: float, h: float) -> tuple[float, float]:
        """τ applied over the next substep of length ``h`` [s]: slew limit, then saturation."""
        tu = _slew(tau_prev_u, cmd_u, self.tau_u_rate_n_per_s, h)
        tr = _slew(tau_prev_r, cmd_r, self.tau_r_rate_nm_per_s, h)
        tu = min(max(tu, self.tau_u_min_n), self.tau_u_max_n)
        tr = min(max(tr, -self.tau_r_max_nm), self.tau_r_max_nm)
        return tu, tr


def _slew(prev: float, cmd: float, rate: float | None, h: float) -> float:
    """Simulink-style rate limiter over one sample of length h."""
    if rate is None:
        return cmd
    dmax = rate * h
    return prev + min(max(cmd - prev, -dmax), dmax)


class Plant:
    """One vehicle's true dynamics, integrated with RK4 at a fixed step (docs/model.md#plant).

    Deterministic. Time is kept as an integer number of substeps (:attr:`substeps`).
    ``sway_kinematics = False`` integrates (3.26) as the thesis prints it (no v_r in η̇; module
    docstring); the default keeps the relative sway (docs/model.md#plant, #kinematics-and-sway).
    """

    def __init__(
        self,
        params: HydroParams,
        *,
        eta0: Sequence[float] | np.ndarray,
        nu_r0: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        limits: ActuatorLimits,
        current_xy: Sequence[float] | np.ndarray = (0.0, 0.0),
        step_s: float = 0.01,
        tau0: Sequence[float] | np.ndarray = (0.0, 0.0),
        sway_kinematics: bool = True,
    ) -> None:
        eta = np.asarray(eta0, dtype=float)
        nu = np.asarray(nu_r0, dtype=float)
        if eta.shape != (3,):
            raise ValueError(f"eta0 must have shape (3,) = (x, y, psi), got {eta.shape}")
        if nu.shape != (3,):
            raise ValueError(f"nu_r0 must have shape (3,) = (u_r, v_r, r), got {nu.shape}")
        if not (math.isfinite(step_s) and step_s > 0.0):
            raise ValueError(f"step_s must be a positive finite number, got {step_s}")
        state = _as_state(np.concatenate([eta, nu]))
        if not all(math.isfinite(c) for c in state):
            raise ValueError(f"initial state must be finite, got {state}")
        self._params = params
        self._coefs = _coefs_for(params, None, sway_kinematics)  # M⁻¹ cached once
        self._sway_kinematics = bool(sway_kinematics)
        self._limits = limits
        self._current = _pair("current_xy", current_xy)
        self._h = float(step_s)
        self._s: _State = state
        tu0, tr0 = _pair("tau0", tau0)
        # Saturate the initial actuator state (no rate limit: it is the state, not a command).
        self._tau = (
            min(max(tu0, limits.tau_u_min_n), limits.tau_u_max_n),
            min(max(tr0, -limits.tau_r_max_nm), limits.tau_r_max_nm),
        )
        self._n = 0

    def step(self, tau_cmd_u: float, tau_cmd_r: float, duration_s: float) -> None:
        """Hold the command (τ_u [N], τ_r [N m]) for ``duration_s`` = n·step_s and integrate.

        Per substep: actuator (slew limit, then saturation), then one RK4 step.
        """
        tau_cmd_u = float(tau_cmd_u)
        tau_cmd_r = float(tau_cmd_r)
        if not (math.isfinite(tau_cmd_u) and math.isfinite(tau_cmd_r)):
            raise ValueError(f"tau command must be finite, got ({tau_cmd_u}, {tau_cmd_r})")
        ratio = float(duration_s) / self._h
        n = round(ratio) if math.isfinite(ratio) else 0
        if not math.isfinite(ratio) or abs(ratio - n) > _INTEGER_STEPS_TOL:
            raise ValueError(f"duration_s={duration_s} is not an integer multiple of step_s={self._h}")
        if n < 1:
            raise ValueError(f"duration_s must be positive, got {duration_s}")
        k = self._coefs
        h = self._h
        vcx, vcy = self._current
        lim = self._limits
        s = self._s
        tu, tr = self._tau
        for _ in range(n):
            tu, tr = lim.apply(tu, tr, tau_cmd_u, tau_cmd_r, h)
            s = _rk4(k, s, tu, tr, vcx, vcy, h)
        self._s = s
        self._tau = (tu, tr)
        self._n += n

    # ---- read-only views -------------------------------------------------------------------

    @property
    def params(self) -> HydroParams:
        return self._params

    @property
    def sway_kinematics(self) -> bool:
        """True: η̇ = J(ψ) ν_r + v_c (3.26) with the sway; False: the thesis's "0 + v_c"."""
        return self._sway_kinematics

    @property
    def limits(self) -> ActuatorLimits:
        return self._limits

    @property
    def step_s(self) -> float:
        return self._h

    @property
    def substeps(self) -> int:
        """Number of plant substeps integrated so far."""
        return self._n

    @property
    def time_s(self) -> float:
        """Simulated time since construction [s] (= substeps · step_s, not accumulated)."""
        return self._n * self._h

    @property
    def current_xy(self) -> tuple[float, float]:
        """Ocean current (v_cx, v_cy) in {I} [m/s]."""
        return self._current

    @property
    def eta(self) -> np.ndarray:
        """Pose (x [m], y [m], ψ [rad]) in {I}; ψ continuous (not wrapped)."""
        return np.array(self._s[0:3])

    @property
    def psi_wrapped(self) -> float:
        """Heading wrapped to (−π, π] [rad]."""
        return wrap_to_pi(self._s[2])

    @property
    def nu_r(self) -> np.ndarray:
        """Velocity relative to the water (u_r [m/s], v_r [m/s], r [rad/s]) in {B}."""
        return np.array(self._s[3:6])

    @property
    def nu(self) -> np.ndarray:
        """Ground velocity in {B}: ν = ν_r + ν_c, ν_c = J(ψ)ᵀ (v_cx, v_cy, 0) (3.26)."""
        psi, u, v, r = self._s[2:6]
        c = math.cos(psi)
        sn = math.sin(psi)
        vcx, vcy = self._current
        return np.array([u + c * vcx + sn * vcy, v - sn * vcx + c * vcy, r])

    @property
    def tau_applied(self) -> tuple[float, float]:
        """(τ_u [N], τ_r [N m]) after the actuator, as applied over the last substep."""
        return self._tau

    @property
    def state(self) -> np.ndarray:
        """Copy of x = (x, y, ψ, u_r, v_r, r)."""
        return np.array(self._s)
