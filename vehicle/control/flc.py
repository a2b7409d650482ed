"""Feedback-linearising reference law of the outer loop (thesis (4.3)–(4.22); docs/model.md §FLC).

In the vehicle process the outer loop (this FLC, or the MPC/L-MPC of ``vehicle/control/mpc.py``) turns
the estimated pose, the current estimate and the virtual target γ into the commanded speeds
u_d = (u, r); the inner loop (``vehicle/control/inner.py``) turns those into thrust.

Path error in the body frame (4.5): e = R(ψ)ᵀ (p − p_ref(γ)), with the offset δ_vec = (δ, 0),
δ < 0, and Δ = [[1, 0], [0, −δ]]. With ε = e − δ_vec its dynamics along any control (u, r) are

    ė = −S(r) e + (u, v_r) + R(ψ)ᵀ v_c − R(ψ)ᵀ ∂p_ref/∂γ γ̇
    V = ½|ε|²,  V̇ = εᵀ [Δ (u, r) + (0, v_r) + R(ψ)ᵀ v_c − R(ψ)ᵀ ∂p_ref/∂γ γ̇]    (εᵀ S(r) ε = 0)

and the reference law (4.15)

    ū_d = Δ⁻¹ [−K_k tanh(ε) − (0, v_r) − R(ψ)ᵀ v_c + R(ψ)ᵀ ∂p_ref/∂γ γ̇]

gives V̇ = −εᵀ K_k tanh(ε) (4.21). The applied FLC command is ū_d saturated to the input set U
(the thesis's FLC runs are saturated too), and the saturation is reported. v_r is the estimated sway
where one exists, else 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InputSet:
    """U of Table 6-2: u_min ≤ u ≤ u_max [m/s], |r| ≤ r_max [rad/s]."""

    u_min: float = 0.0
    u_max: float = 1.5
    r_max: float = 0.5

    def saturate(self, u: float, r: float) -> tuple[float, float]:
        return min(max(u, self.u_min), self.u_max), min(max(r, -self.r_max), self.r_max)

    def contains(self, u: float, r: float, tol: float = 1e-9) -> bool:
        return self.u_min - tol <= u <= self.u_max + tol and abs(r) <= self.r_max + tol


@dataclass(frozen=True)
class FLCGains:
    delta: float = -0.5  # δ [m], < 0
    kk: tuple[float, float] = (1.0, 0.6)  # diag K_k (Table B1)


@dataclass(frozen=True)
class PathPoint:
    """What the outer loop needs of the path at the current γ: p_ref [m], ∂p_ref/∂γ [m/γ-unit],
    and γ̇ [γ-units/s] (u_ref(γ) plus any cooperative correction ũ_c)."""

    p_ref: tuple[float, float]
    dp: tuple[float, float]
    gamma_dot: float


def rot_t(psi: float, vx: float, vy: float) -> tuple[float, float]:
    """R(ψ)ᵀ (vx, vy): a vector of {I} expressed in {B}."""
    c, s = math.cos(psi), math.sin(psi)
    return c * vx + s * vy, -s * vx + c * vy


def path_error(eta: np.ndarray, p_ref: tuple[float, float]) -> tuple[float, float]:
    """e = R(ψ)ᵀ (p − p_ref) (4.5)."""
    return rot_t(float(eta[2]), float(eta[0]) - p_ref[0], float(eta[1]) - p_ref[1])


def _drift(psi: float, v_r: float, current: tuple[float, float], pt: PathPoint) -> tuple[float, float]:
    """(0, v_r) + R(ψ)ᵀ v_c − R(ψ)ᵀ ∂p_ref/∂γ γ̇: the part of ė that the controls do not set."""
    cx, cy = rot_t(psi, current[0], current[1])
    tx, ty = rot_t(psi, pt.dp[0] * pt.gamma_dot, pt.dp[1] * pt.gamma_dot)
    return cx - tx, v_r + cy - ty


def error_terms(
    eta: np.ndarray, v_r: float, current: tuple[float, float], pt: PathPoint, gains: FLCGains
) -> tuple[float, float, float, float]:
    """(ε₁, ε₂, d₁, d₂): ε = e − δ_vec (4.5) and the drift d of :func:`_drift`, everything the laws
    below need of the state, computed once per step by :class:`FLC` and the MPC (``vehicle/control/mpc.py``)."""
    e1, e2 = path_error(eta, pt.p_ref)
    d1, d2 = _drift(float(eta[2]), v_r, current, pt)
    return e1 - gains.delta, e2, d1, d2


def reference_law_at(terms: tuple[float, float, float, float], gains: FLCGains) -> tuple[float, float]:
    """Unsaturated ū_d = (u, r) of (4.15) from :func:`error_terms`."""
    eps1, eps2, d1, d2 = terms
    a1 = -gains.kk[0] * math.tanh(eps1) - d1
    a2 = -gains.kk[1] * math.tanh(eps2) - d2
    return a1, a2 / (-gains.delta)  # Δ⁻¹ = diag(1, −1/δ)


def vdot_at(terms: tuple[float, float, float, float], u: float, r: float, gains: FLCGains) -> float:
    """V̇ along the control (u, r) from :func:`error_terms`: the left side of (4.31)."""
    eps1, eps2, d1, d2 = terms
    return eps1 * (u + d1) + eps2 * (-gains.delta * r + d2)


def vdot_ref_at(terms: tuple[float, float, float, float], gains: FLCGains) -> float:
    """The FLC bound −εᵀ K_k tanh(ε) (4.21) from :func:`error_terms`."""
    eps1, eps2 = terms[0], terms[1]
    return -(eps1 * gains.kk[0] * math.tanh(eps1) + eps2 * gains.kk[1] * math.tanh(eps2))


def lyapunov_at(terms: tuple[float, float, float, float]) -> float:
    """V = ½|ε|² from :func:`error_terms`."""
    return 0.5 * (terms[0] ** 2 + terms[1] ** 2)


def reference_law(
    eta: np.ndarray, v_r: float, current: tuple[float, float], pt: PathPoint, gains: FLCGains
) -> tuple[float, float]:
    """Unsaturated ū_d = (u, r) of (4.15)."""
    return reference_law_at(error_terms(eta, v_r, current, pt, gains), gains)


def vdot(
    eta: np.ndarray, u: float, r: float, v_r: float, current: tuple[float, float], pt: PathPoint, gains: FLCGains
) -> float:
    """V̇ along the control (u, r): the left side of the contractive constraint (4.31)."""
    return vdot_at(error_terms(eta, v_r, current, pt, gains), u, r, gains)


def vdot_ref(eta: np.ndarray, pt: PathPoint, gains: FLCGains) -> float:
    """The FLC bound −εᵀ K_k tanh(ε) (4.21)."""
    e1, e2 = path_error(eta, pt.p_ref)
    return vdot_ref_at((e1 - gains.delta, e2, 0.0, 0.0), gains)


def lyapunov(eta: np.ndarray, pt: PathPoint, gains: FLCGains) -> float:
    """V = ½|e − δ_vec|²."""
    e1, e2 = path_error(eta, pt.p_ref)
    return lyapunov_at((e1 - gains.delta, e2, 0.0, 0.0))


@dataclass(frozen=True)
class OuterInput:
    """One outer-loop step's inputs, all estimates (the vehicle never reads the true state)."""

    eta: np.ndarray  # (x, y, ψ) [m, m, rad]
    v_r: float  # sway estimate [m/s] (0 where none exists)
    current: tuple[float, float]  # v̂_c in {I} [m/s]
    gamma: float  # virtual target γ
    u_c: float  # cooperative correction ũ_c [γ-units/s] (0 alone)


@dataclass
class OuterOutput:
    """The command u_d and the telemetry of the step (the trace columns of docs/model.md §MPC)."""

    u_d: float
    r_d: float
    telemetry: dict[str, float]
    plan: np.ndarray | None = None  # predicted positions (N+1, 2), receding-horizon laws only


class FLC:
    """Saturated reference law as an outer loop: ``step(OuterInput) -> OuterOutput``."""

    def __init__(self, *, path, speed, gains: FLCGains, inputs: InputSet) -> None:
        self.path, self.speed, self.gains, self.inputs = path, speed, gains, inputs

    def path_point(self, gamma: float, u_c: float) -> PathPoint:
        px, py = self.path.p(gamma)
        dx, dy = self.path.dp(gamma)
        gd = float(self.speed.gamma_dot(self.path, gamma)) + u_c
        return PathPoint(p_ref=(float(px), float(py)), dp=(float(dx), float(dy)), gamma_dot=gd)

    def step(self, x: OuterInput) -> OuterOutput:
        pt = self.path_point(x.gamma, x.u_c)
        terms = error_terms(x.eta, x.v_r, x.current, pt, self.gains)  # ε and the drift, once per step
        u_bar, r_bar = reference_law_at(terms, self.gains)
        u_d, r_d = self.inputs.saturate(u_bar, r_bar)
        vd = vdot_at(terms, u_d, r_d, self.gains)
        tel = {
            "vdot": vd,
            "vdot_bound": vd,  # the saturated reference meets the enforced bound with equality
            "vdot_ref": vdot_ref_at(terms, self.gains),
            "lyapunov": lyapunov_at(terms),
            "saturated": float(not self.inputs.contains(u_bar, r_bar)),
            "u_bar": u_bar,
            "r_bar": r_bar,
        }
        return OuterOutput(u_d=u_d, r_d=r_d, telemetry=tel)
