"""The optimal control problem of the receding-horizon outer loop (thesis (4.23)–(4.37); docs/model.md §MPC).

Where it sits: built once per vehicle by the MPC outer loop (``vehicle/control/mpc.py``) and solved there
every control step by its solver instances (``vehicle/control/runner.py``, ``vehicle/control/rti.py``)
with new parameters. Pure CasADi/numpy: symbols and numbers, no solver, no I/O.

The NLP (CasADi SX, expanded, direct multiple shooting: every state and control of the horizon is a
decision variable, the model an equality constraint (4.35)–(4.37)):

- state z_k = (x, y, ψ, γ) — the pose and the virtual target; control w_k = (u, r) [m/s, rad/s]
  (+ v_k [m/s], the target's speed change, in the L-MPC-VT variant);
- prediction model (4.24), Euler, no sway, current estimate v̂_c a parameter:
  x⁺ = x + t_s (u cos ψ + v̂_cx), y⁺ = y + t_s (u sin ψ + v̂_cy), ψ⁺ = ψ + t_s r
  (``MPCConfig.model = "sway"``: R(ψ)(u, v̂_r) in place of R(ψ)(u, 0), the estimated sway v̂_r of
  ``OuterInput.v_r`` held over the horizon),
  γ⁺ = γ + t_s γ̇_k with γ̇_k = u_ref(γ_k) + ũ_c,k (+ v_k/|∂p/∂γ(γ_k)| for L-MPC-VT) (4.28), ũ_c,k a
  parameter per stage (constant over the horizon unless the caller passes ``u_c_stages``);
- stage cost (4.32): |η_{k+1} − η_ref(γ_{k+1})|²_Q + |w_k − u_ref,k|²_R, Q = diag(2, 2, 0.1),
  R = diag(1, 0.5) (Table B1), k = 0 … N−1. Each control is paired with the state it produces (η_0
  is fixed and cannot be costed); η_ref = (p_ref(γ), ψ_ref(γ)) with ψ_ref the path tangent heading;
  u_ref,k = (|∂p/∂γ| γ̇_k, κ_γ(γ_k) γ̇_k), the target's speed along the path and the path yaw rate
  (κ_γ = dψ_ref/dγ). No terminal cost, no terminal set (thesis);
- **bounded position error** (``MPCConfig.error_bound_m`` D = 250 m; 0 for (4.32) as is): the
  position term e_q = |p − p_ref|²_Q enters as the pseudo-Huber 2s(√(1 + e_q/s) − 1), s = max(q)·D²,
  equal to e_q within 0.4 % for |e| < D/8 and linear beyond D, and for |ε| > D the contractive row
  is divided by |ε|/D; so the NLP of a vehicle 1e4 or 1e6 m off is conditioned like one at D
  (fatrop never returns from the plain quadratic at ~1e4 m; shifting the coordinates does not
  matter, measured: the same run offset by 1e6 m gives the same iterates);
- **heading wrap** (the heading error must not jump at ±π): the heading term is q_ψ·2(1 − cos(ψ − ψ_ref)), written as
  q_ψ·2(1 − (cos ψ, sin ψ)·t̂(γ)) with t̂ the unit tangent — smooth, 2π-periodic, equal to
  q_ψ (ψ − ψ_ref)² to fourth order, and free of the atan2 branch cut;
- input set U (Table 6-2) as bounds: u_min ≤ u ≤ u_max, |r| ≤ r_max;
- state set X: every predicted position z_1 … z_N outside every obstacle inflated by
  ``vehicle_radius_m + obstacle_margin_m`` (defaults 0.5 m + 0.5 m). Obstacles are fixed at build
  time. If the current position is already inside an inflated circle (the plant drifted into the
  margin), that obstacle's radius is relaxed to the current distance for this solve, so that the
  OCP stays feasible (u = 0 keeps the distance) and the plan does not go deeper (telemetry
  ``obstacle_relaxed``);
- **separation from the neighbours** (``[collision]``; thesis §1.4.2, §7.2): with ``separation``
  given, every predicted position p_1 … p_N keeps R_j from each of ``max_neighbours`` neighbour slots
  (their shared plans at the stage's time, parameters set by
  :meth:`~vehicle.control.mpc.MPC.set_neighbours`; R = 0 switches a slot off), soft with an exact
  penalty (``vehicle/control/separation.py``); without it the OCP has none of these variables, rows
  or parameters;
- **detour reference** (the thesis is silent; ``MPCConfig.detour``, on by default): with the
  thesis's 2 s horizon and the target's point p_ref(γ) passing *through* an obstacle on the path,
  the MPC parks in front of the obstacle (a local minimum: measured on 2a, for N up to 30) and the
  L-MPC's contractive constraint pins it there. So p_ref(γ) is replaced near each obstacle by a
  smooth sideways detour that clears the inflated circle by ``detour_clearance_m``
  (:func:`detour_reference`; identical to the path farther than 2.5·R_d along it), on a side chosen
  once per obstacle (:meth:`~vehicle.control.mpc.MPC.detour_sides`). The position cost, V = ½|e − δ_vec|², ū_d, (4.21)
  and the fallback law all use this detoured reference; away from obstacles they are the thesis's;
- contractive constraint (4.31), L-MPC only, on the FIRST control: V̇(w_0) ≤ V̇_bound + s, s ≥ 0,
  cost ρ s + s² (an exact penalty: s = 0 wherever the hard row is feasible). V̇ at the current state is
  affine in w_0, V̇ = a u_0 + b r_0 (+ d v_0) + c, with a, b, c, d computed in numpy from
  :func:`vehicle.control.flc.vdot` before the solve, so the constraint is linear and exact. The bound
  is V̇ at the saturated reference law sat_U(ū_d) for L-MPC (the literal (4.21) is out of reach of U
  in most states away from the path; at sat_U(ū_d) the row holds with equality, so the OCP is
  feasible by construction) and (4.21) itself for L-MPC-VT (whose target speed change v makes it
  reachable); later stages are not constrained (docs/model.md §MPC).

Layout: the variables stage-wise [z_0, w_0, s, z_1, w_1, …, z_N] and each stage's constraints starting
with its gap-closing rows, as fatrop's ``structure_detection='auto'`` needs (:class:`OCP` keeps the
index sets).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from fleet.model.paths import Circle, Line, Path, SpeedProfile
from fleet.model.vehicles import HydroParams
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.flc import FLCGains, InputSet
from vehicle.control.separation import separation_rows
from vehicle.solvers.buffered import Buffered

NX = 4  # z = (x, y, ψ, γ); model = "sway-model" appends the sway v (nx = 5)


@dataclass
class OCP:
    """The NLP of one variant and its layout: what every solver instance is built from.

    Attributes used from outside: ``nlp`` (the CasADi dict x, f, g, p), ``lbx``/``ubx``
    (parameter-free bounds), ``lbg``/``ubg``, ``equality``, ``model`` (F(z, w, v_c, ũ_c) -> z⁺, the
    prediction model (4.24)), ``state_cost`` (ℓ_η(z, σ) of (4.32) against the reference at z's own γ)
    and ``reference`` ((γ, σ) -> detoured p_ref and ∂p_ref/∂γ, :func:`detour_reference`).
    """

    n_stages: int
    nu: int
    has_slack: bool
    n_obs: int
    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    equality: list[bool]
    model: ca.Function
    state_cost: ca.Function
    reference: ca.Function
    nx_stage: list[int]
    nu_stage: list[int]
    ng_stage: list[int]
    idx_z: list[np.ndarray] = field(default_factory=list)  # variable indices of z_k, k = 0 … N
    idx_w: list[np.ndarray] = field(default_factory=list)  # … of w_k, k = 0 … N−1
    idx_s: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    idx_gap: list[np.ndarray] = field(default_factory=list)  # constraint rows z_{k+1} − F(z_k, w_k)
    idx_obs: list[np.ndarray] = field(default_factory=list)  # rows of the obstacles at z_k, k = 1 … N
    idx_init: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    idx_contr: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    # parameter vector p = [ẑ_0 (4; 5 with the sway state), v̂_c (2), v̂_r (1), ũ_c (N), contractive
    # (a, b, [d], rhs), R_j² (n_obs), σ_j (n_obs), separation (3·n_sep·N: c_x, c_y, R per stage and slot),
    # the path's offset (2 for a line or a circle, else 0: ``path_offset``)]
    n_contr_coef: int = 0
    n_sep: int = 0  # neighbour slots of the separation constraints (collision avoidance; 0: none)
    idx_s_sep: list[np.ndarray] = field(default_factory=list)  # slack variables s_j,k, k = 0 … N−1
    idx_sep: list[np.ndarray] = field(default_factory=list)  # rows of the separation at p_{k+1}, k = 0 … N−1
    # the cost (4.30) as a least-squares sum, f = |r(x, p)|² + ℓ(x), ℓ the linear parts ρ s of the exact slack
    # penalties (SX in nlp["x"], nlp["p"]; equal to f wherever ū_r(γ) ≠ 0); used by the Gauss-Newton RTI
    lsq_residual: ca.SX = field(default_factory=lambda: ca.SX(0, 1))
    lsq_linear: ca.SX = field(default_factory=lambda: ca.SX(0))
    # the path's offset (a line's origin, a circle's centre), the last entries of p: the NLP is then the
    # same for every vehicle on a path of the same shape (one compiled library for all, solver_cache)
    path_offset: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_var(self) -> int:
        return int(self.lbx.size)

    @functools.cached_property
    def p_sep(self) -> slice:
        """The separation parameters' place in p (just before the path's offset)."""
        end = int(self.nlp["p"].numel()) - self.path_offset.size
        return slice(end - 3 * self.n_sep * self.n_stages, end)

    @functools.cached_property
    def shift_index(self) -> np.ndarray:
        """Gather index of the one-stage shift of a decision vector: z_k ← z_{k+1} (k < N), w_k ←
        w_{k+1} (k < N − 1), every other variable (z_N, w_{N−1}, slacks) kept: ``x[shift_index]``."""
        idx = np.arange(self.n_var)
        for k in range(self.n_stages):
            idx[self.idx_z[k]] = self.idx_z[k + 1]
        for k in range(self.n_stages - 1):
            idx[self.idx_w[k]] = self.idx_w[k + 1]
        return idx

    @functools.cached_property
    def xy_index(self) -> np.ndarray:
        """(N + 1, 2) indices of the predicted positions (x_k, y_k) in a decision vector."""
        return np.stack([i[:2] for i in self.idx_z])

    @functools.cached_property
    def model_np(self) -> Buffered:
        """``model`` on numbers (flat arrays in and out, no DM: vehicle/solvers/buffered.py)."""
        return Buffered(self.model)

    @functools.cached_property
    def reference_np(self) -> Buffered:
        """``reference`` on numbers: (γ, σ) → (p_ref, ∂p_ref/∂γ) as flat arrays."""
        return Buffered(self.reference)

    def params(
        self,
        z0: np.ndarray,
        current: tuple[float, float],
        u_c: np.ndarray,
        contr: np.ndarray,
        r2_obs: np.ndarray,
        sigma: np.ndarray,
        v_r: float = 0.0,
        sep: np.ndarray | None = None,
    ) -> np.ndarray:
        sep = np.zeros(3 * self.n_sep * self.n_stages) if sep is None else np.asarray(sep, float)
        return np.concatenate([z0, np.asarray(current, float), [float(v_r)], u_c, contr, r2_obs, sigma, sep,
                               self.path_offset])


def sway_rate(p: HydroParams, v: Any, u: Any, r: Any, lib: Any = math) -> Any:
    """v̇ of the nominal sway row (vehicle/estimation/sway.py), |·| smoothed as √(·² + 1e-4) (CasADi or math)."""
    av, ar = lib.sqrt(v * v + 1e-4), lib.sqrt(r * r + 1e-4)
    return (-(p.m - p.Xu_dot) * u * r - (-p.Yv - p.Yvv * av) * v - (-p.Yr - p.Yrr * ar) * r) / (p.m - p.Yv_dot)


def _bump(x: ca.SX) -> ca.SX:
    """C² bump (1 − x²)³ on |x| < 1, 0 outside."""
    return ca.if_else(x * x < 1.0, (1.0 - x * x) ** 3, 0.0)


def _smooth_pos(a: ca.SX, eps: float = 0.1) -> ca.SX:
    """Smooth max(a, 0) [m], within eps/2 of it."""
    return 0.5 * (a + ca.sqrt(a * a + eps * eps))


def detour_reference(
    path: Path, gam: ca.SX, sigma: ca.SX, detours: Sequence[tuple[float, float, float]]
) -> tuple[ca.SX, ca.SX]:
    """p_ref(γ) with the path pushed sideways around every obstacle it passes within R_d of.

    For an obstacle (c, R_d) and the path point p = p(γ) with unit tangent t̂ and left normal n̂,
    s = (p − c)·t̂, l = (p − c)·n̂; the point moves by σ·β(s/2.5R_d)·β(l/3R_d)·max(R_d − σl, 0) along
    n̂ (β the C² bump (1 − x²)³, the max smoothed). So the detour reaches l = σR_d abeam the
    centre, joins the path smoothly 2.5R_d before and after it, and leaves the path alone
    elsewhere (also far parts of a closed path). σ = ±1 is the side (a parameter, latched per
    obstacle by :class:`MPC`).
    """
    px, py = path.p(gam, ca)
    dx, dy = path.dp(gam, ca)
    tn = ca.sqrt(dx * dx + dy * dy)
    tx, ty = dx / tn, dy / tn
    nx_, ny_ = -ty, tx
    ox, oy = 0.0, 0.0
    for j, (cx, cy, r_d) in enumerate(detours):
        ex, ey = px - cx, py - cy
        s_ = ex * tx + ey * ty
        l_ = ex * nx_ + ey * ny_
        push = sigma[j] * _bump(s_ / (2.5 * r_d)) * _bump(l_ / (3.0 * r_d)) * _smooth_pos(r_d - sigma[j] * l_)
        ox, oy = ox + nx_ * push, oy + ny_ * push
    return px + ox, py + oy


def symbolic_offset(path: Path) -> tuple[Path, ca.SX, np.ndarray]:
    """(the path with its offset — a line's origin, a circle's centre — as SX symbols, the symbols, the
    offset's values); a path of another kind unchanged, with no symbols."""
    name = {Line: "origin", Circle: "center"}.get(type(path))
    if name is None:
        return path, ca.SX.sym("path_offset", 0), np.zeros(0)
    sym = ca.SX.sym("path_offset", 2)
    return replace(path, **{name: (sym[0], sym[1])}), sym, np.asarray(getattr(path, name), float)


# --------------------------------------------------------------------------------------------
# The pieces of the NLP: one stage's symbols, the prediction model, the stage cost, the parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Stage:
    """One stage's symbols — state z, control w, v̂_c, ũ_c, v̂_r — and the path's quantities at z's γ,
    shared by the prediction model and the stage cost."""

    z: ca.SX
    w: ca.SX
    vc: ca.SX
    uc: ca.SX
    vr: ca.SX  # v̂_r [m/s], the estimated relative sway (used by model = "sway" only)
    tn: ca.SX  # |∂p/∂γ|
    dirn: ca.SX  # the direction of travel along the path: +1 for increasing γ, −1 decreasing
    gamma_dot: ca.SX  # γ̇ of (4.28) (+ ũ_c, (5.6); + the target's speed change v for L-MPC-VT)


def _stage_symbols(path: Path, speed: SpeedProfile, *, nx: int, nu: int, vt: bool) -> _Stage:
    z = ca.SX.sym("z", nx)
    w = ca.SX.sym("w", nu)
    vc = ca.SX.sym("vc", 2)
    uc = ca.SX.sym("uc")
    vr = ca.SX.sym("vr")
    gam = z[3]
    tn = path.tangent_norm(gam, ca)
    u_bar_r = speed.gamma_dot(path, gam, ca)
    dirn = ca.sign(u_bar_r)
    gamma_dot = u_bar_r + uc  # (4.28) (+ ũ_c, (5.6))
    if vt:
        gamma_dot = gamma_dot + dirn * w[2] / tn  # L-MPC-VT: the target's speed changes by v [m/s]
    return _Stage(z=z, w=w, vc=vc, uc=uc, vr=vr, tn=tn, dirn=dirn, gamma_dot=gamma_dot)


def _prediction_model(st: _Stage, cfg: MPCConfig, ts: float, hydro: HydroParams | None) -> ca.Function:
    """F(z, w, v̂_c, ũ_c, v̂_r) → z⁺: the Euler kinematics (4.24) with the current estimate added, γ by
    (4.28). model = "sway": R(ψ)(u, v̂_r) in place of R(ψ)(u, 0), v̂_r held over the horizon;
    "sway-model": v a state from v̂_r, propagated by the nominal sway row (vehicle/estimation/sway.py,
    |·| smoothed)."""
    z, w = st.z, st.w
    x_, y_, psi, gam = z[0], z[1], z[2], z[3]
    u_, r_ = w[0], w[1]
    sway_model = cfg.model == "sway-model"
    v_sway = st.vr if cfg.model == "sway" else (z[4] if sway_model else 0.0)
    rows = [
        x_ + ts * (u_ * ca.cos(psi) - v_sway * ca.sin(psi) + st.vc[0]),
        y_ + ts * (u_ * ca.sin(psi) + v_sway * ca.cos(psi) + st.vc[1]),
        psi + ts * r_,
        gam + ts * st.gamma_dot,
    ]
    if sway_model:
        rows.append(z[4] + ts * sway_rate(hydro, z[4], u_, r_, ca))
    z_next = ca.vertcat(*rows)
    return ca.Function("F", [z, w, st.vc, st.uc, st.vr], [z_next], ["z", "w", "vc", "uc", "vr"], ["z_next"])


@dataclass(frozen=True)
class _StateCost:
    """ℓ_η of (4.32) at a state's own γ, against the detoured reference, and what is built with it."""

    sigma: ca.SX  # the detour sides σ_j, one per obstacle
    offset_sym: ca.SX  # the path's offset as symbols (a parameter of the NLP; 0 entries: none)
    offset: np.ndarray  # … and its value
    cost_p: ca.Function  # ℓ_η(z, σ, offset)
    cost: ca.Function  # ℓ_η(z, σ) at the path's own offset (on numbers, outside the NLP)
    residual_p: ca.Function  # r_η(z, σ, offset) with ℓ_η = |r_η|² (Gauss-Newton, vehicle/control/rti.py)
    reference: ca.Function  # (γ, σ) → detoured p_ref, ∂p_ref/∂γ at the path's own offset


def _state_cost(st: _Stage, path: Path, cfg: MPCConfig, *, n_obs: int,
                detours: list[tuple[float, float, float]]) -> _StateCost:
    """ℓ_η = e_q + q_ψ·2(1 − cos(ψ − ψ_ref)), e_q = |p − p_ref|²_Q through the pseudo-Huber of the error
    bound (module docstring), and the same as a sum of squares."""
    qx, qy, qpsi = cfg.q
    z, gam, tn, dirn = st.z, st.z[3], st.tn, st.dirn
    x_, y_, psi = z[0], z[1], z[2]
    sigma = ca.SX.sym("sigma", n_obs)
    # the offset of the path is a parameter of the NLP (the last of p): the NLP is the same for every
    # vehicle on a path of the same shape; the Functions used on numbers outside it get its value back
    path_p, P_off, offset = symbolic_offset(path)

    def at_offset(ex: ca.SX) -> ca.SX:  # the path's own offset in place of its symbols
        return ca.substitute(ex, P_off, ca.SX(ca.DM(offset))) if offset.size else ex

    px, py = detour_reference(path_p, gam, sigma, detours)
    dx, dy = path.dp(gam, ca)
    # cos(ψ − ψ_ref), ψ_ref the heading of travel: atan2(dy, dx) for increasing γ, opposite for decreasing
    cos_err = dirn * (ca.cos(psi) * dx + ca.sin(psi) * dy) / tn
    e_q = qx * (x_ - px) ** 2 + qy * (y_ - py) ** 2  # |p − p_ref|²_Q
    s_q = max(qx, qy) * cfg.error_bound_m**2
    if s_q > 0:  # pseudo-Huber: = e_q for e_q ≪ s_q, grows like √e_q beyond
        e_q = 2.0 * s_q * (ca.sqrt(1.0 + e_q / s_q) - 1.0)
    l_eta = e_q + qpsi * 2.0 * (1.0 - cos_err)
    cost_p = ca.Function("l_eta", [z, sigma, P_off], [l_eta])
    cost = ca.Function("l_eta", [z, sigma], [at_offset(l_eta)], ["z", "sigma"], ["l"])
    # the same ℓ_η as a sum of squares |r_η|²: the pseudo-Huber h(e_q) = e_q·2/(1 + √(1 + e_q/s)), so the
    # position residual is Q^½(p − p_ref)·√(2/(1 + √(1 + e_q/s))) (a smooth, positive factor), and
    # 2(1 − cos(ψ − ψ_ref)) = |(cos ψ, sin ψ) − t̂|², t̂ the unit tangent of travel
    e_plain = qx * (x_ - px) ** 2 + qy * (y_ - py) ** 2
    huber = ca.sqrt(2.0 / (1.0 + ca.sqrt(1.0 + e_plain / s_q))) if s_q > 0 else 1.0
    r_eta = ca.vertcat(math.sqrt(qx) * (x_ - px) * huber, math.sqrt(qy) * (y_ - py) * huber,
                       math.sqrt(qpsi) * (ca.cos(psi) - dirn * dx / tn),
                       math.sqrt(qpsi) * (ca.sin(psi) - dirn * dy / tn))  # fmt: skip
    residual_p = ca.Function("r_eta", [z, sigma, P_off], [r_eta])
    p_mod = ca.vertcat(px, py)
    reference = ca.Function("p_ref", [gam, sigma], [at_offset(p_mod), at_offset(ca.jacobian(p_mod, gam))],
                            ["gamma", "sigma"], ["p", "dp"])  # fmt: skip
    return _StateCost(sigma=sigma, offset_sym=P_off, offset=offset, cost_p=cost_p, cost=cost,
                      residual_p=residual_p, reference=reference)


def _control_cost(st: _Stage, path: Path, cfg: MPCConfig, *, vt: bool) -> tuple[ca.Function, ca.Function]:
    """ℓ_w(z, w, ũ_c) of (4.32) against u_ref = (the target's speed in its direction of travel, the path
    yaw rate) (+ the penalty on v for L-MPC-VT), and r_w(z, w, ũ_c) with ℓ_w = |r_w|²."""
    ru, rr = cfg.r
    z, w = st.z, st.w
    u_, r_ = w[0], w[1]
    u_ref = st.dirn * st.tn * st.gamma_dot  # the target's speed in its direction of travel
    r_ref = path.curvature_per_gamma(z[3], ca) * st.gamma_dot
    l_w = ru * (u_ - u_ref) ** 2 + rr * (r_ - r_ref) ** 2
    if vt:
        l_w = l_w + cfg.vt_weight * w[2] ** 2
    control_cost = ca.Function("l_w", [z, w, st.uc], [l_w])
    r_w = [math.sqrt(ru) * (u_ - u_ref), math.sqrt(rr) * (r_ - r_ref)]
    if vt:
        r_w.append(math.sqrt(cfg.vt_weight) * w[2])
    return control_cost, ca.Function("r_w", [z, w, st.uc], [ca.vertcat(*r_w)])


@dataclass(frozen=True)
class _Params:
    """The parameter symbols of the NLP, in the order of p (:meth:`OCP.params`)."""

    z0: ca.SX  # ẑ_0 (4; 5 with the sway state)
    vc: ca.SX  # v̂_c (2)
    vr: ca.SX  # v̂_r (1)
    uc: ca.SX  # ũ_c per stage (N)
    contr: ca.SX  # the contractive row's (a, b, [d], rhs)
    r2: ca.SX  # R_j² of the inflated obstacles
    sigma: ca.SX  # σ_j, the detour sides
    sep: ca.SX  # the separation slots: (c_x, c_y, R) at 3 (k n_sep + j), stage k, slot j
    offset: ca.SX  # the path's offset (2 for a line or a circle, else 0)

    @property
    def vector(self) -> ca.SX:
        return ca.vertcat(self.z0, self.vc, self.vr, self.uc, self.contr, self.r2, self.sigma, self.sep,
                          self.offset)  # fmt: skip


def _parameters(*, nx: int, horizon: int, n_contr: int, n_obs: int, n_sep: int, offset: ca.SX) -> _Params:
    return _Params(z0=ca.SX.sym("z0hat", nx), vc=ca.SX.sym("vc", 2), vr=ca.SX.sym("vr", 1),
                   uc=ca.SX.sym("uc", horizon), contr=ca.SX.sym("contr", n_contr), r2=ca.SX.sym("r2", n_obs),
                   sigma=ca.SX.sym("sigma", n_obs), sep=ca.SX.sym("sep", 3 * n_sep * horizon),
                   offset=offset)  # fmt: skip


class _NLPBuilder:
    """The NLP as it is written, stage by stage: the decision variables with their bounds, the constraint
    rows with theirs, the cost (4.30) and its least-squares form |r(x, p)|² + ℓ(x) (ℓ the linear parts ρ s
    of the exact slack penalties: Gauss-Newton's view of the cost, vehicle/control/rti.py). ``var`` and
    ``con`` return the indices they took."""

    def __init__(self) -> None:
        self.xs: list[ca.SX] = []
        self.lbx: list[float] = []
        self.ubx: list[float] = []
        self.gs: list[ca.SX] = []
        self.lbg: list[float] = []
        self.ubg: list[float] = []
        self.eq: list[bool] = []
        self.cost: Any = 0
        self.lsq: list[ca.SX] = []
        self.lsq_lin: Any = 0
        self.nvar = 0
        self.nrow = 0

    def var(self, sym: ca.SX, lb: list[float], ub: list[float]) -> np.ndarray:
        self.xs.append(sym)
        self.lbx.extend(lb)
        self.ubx.extend(ub)
        idx = np.arange(self.nvar, self.nvar + sym.numel())
        self.nvar += sym.numel()
        return idx

    def con(self, expr: ca.SX, lb: list[float], ub: list[float], is_eq: bool) -> np.ndarray:
        self.gs.append(expr)
        self.lbg.extend(lb)
        self.ubg.extend(ub)
        self.eq.extend([is_eq] * expr.numel())
        idx = np.arange(self.nrow, self.nrow + expr.numel())
        self.nrow += expr.numel()
        return idx


# --------------------------------------------------------------------------------------------
# The NLP
# --------------------------------------------------------------------------------------------


def build_ocp(
    *,
    path: Path,
    speed: SpeedProfile,
    gains: FLCGains,
    inputs: InputSet,
    cfg: MPCConfig,
    obstacles: Sequence[tuple[float, float, float]],
    control_step_s: float,
    variant: Controller,
    hydro: HydroParams | None = None,
    separation: tuple[int, float] | None = None,
) -> OCP:
    """Construct the multiple-shooting NLP (4.30)–(4.37) of ``variant`` once (CasADi SX).

    ``hydro``: the nominal 3-DOF coefficients, needed by ``cfg.model = "sway-model"`` only.
    ``separation``: (neighbour slots, slack weight ρ) of the collision-avoidance constraints
    (:func:`~vehicle.control.separation.separation_rows`); None: none (the thesis's OCP)."""
    del gains  # the contractive row's coefficients are parameters, computed per step by the outer loop
    if variant not in (Controller.MPC, Controller.LMPC, Controller.LMPC_VT):
        raise ValueError(f"variant must be mpc, lmpc or lmpc-vt, got {variant.value!r}")
    N = cfg.horizon
    vt = variant is Controller.LMPC_VT
    contractive = variant is not Controller.MPC
    nu = 3 if vt else 2
    n_obs = len(obstacles)
    sway_model = cfg.model == "sway-model"
    if sway_model and hydro is None:
        raise FieldError("model", '"sway-model" needs the vehicle\'s hydrodynamic parameters')
    nx = NX + 1 if sway_model else NX

    st = _stage_symbols(path, speed, nx=nx, nu=nu, vt=vt)
    model = _prediction_model(st, cfg, float(control_step_s), hydro)
    detours = [(cx, cy, r + cfg.vehicle_radius_m + cfg.obstacle_margin_m + cfg.detour_clearance_m)
               for cx, cy, r in obstacles] if cfg.detour else []  # fmt: skip
    ell_eta = _state_cost(st, path, cfg, n_obs=n_obs, detours=detours)
    control_cost, control_res = _control_cost(st, path, cfg, vt=vt)
    n_contr = (4 if vt else 3) if contractive else 0  # (a, b, [d], rhs)
    n_sep, rho_sep = separation if separation is not None else (0, 0.0)
    par = _parameters(nx=nx, horizon=N, n_contr=n_contr, n_obs=n_obs, n_sep=n_sep, offset=ell_eta.offset_sym)

    # decision variables, stage-wise: [z0, w0, (s), (s_sep,0), z1, w1, (s_sep,1), …, z_N]
    Z = [ca.SX.sym(f"z_{k}", nx) for k in range(N + 1)]
    W = [ca.SX.sym(f"w_{k}", nu) for k in range(N)]
    S = ca.SX.sym("s", 1 if contractive else 0)
    w_lb = [inputs.u_min, -inputs.r_max] + ([-cfg.vt_max_mps] if vt else [])
    w_ub = [inputs.u_max, inputs.r_max] + ([cfg.vt_max_mps] if vt else [])
    ocp = OCP(
        n_stages=N, nu=nu, has_slack=contractive, n_obs=n_obs, nlp={}, lbx=np.zeros(0), ubx=np.zeros(0),
        lbg=np.zeros(0), ubg=np.zeros(0), equality=[], model=model, state_cost=ell_eta.cost,
        reference=ell_eta.reference, nx_stage=[nx] * (N + 1), nu_stage=[], ng_stage=[], n_contr_coef=n_contr,
        n_sep=n_sep, path_offset=ell_eta.offset,
    )  # fmt: skip
    S_sep = [ca.SX.sym(f"s_sep_{k}", n_sep) for k in range(N)]

    # constraints, stage-wise: gap-closing rows first, then the stage's path constraints
    nlp = _NLPBuilder()
    inf = math.inf
    for k in range(N + 1):
        ocp.idx_z.append(nlp.var(Z[k], [-inf] * nx, [inf] * nx))
        if k < N:  # the stage's controls and slacks, its gap row, its cost (w_k paired with z_{k+1})
            ocp.idx_w.append(nlp.var(W[k], w_lb, w_ub))
            nu_k = nu
            if k == 0 and contractive:
                ocp.idx_s = nlp.var(S, [0.0], [inf])
                nu_k += 1
            if n_sep:  # the separation slacks are controls of stage k (fatrop's stage-wise layout)
                ocp.idx_s_sep.append(nlp.var(S_sep[k], [0.0] * n_sep, [inf] * n_sep))
                nu_k += n_sep
            ocp.nu_stage.append(nu_k)
            gap = Z[k + 1] - model(Z[k], W[k], par.vc, par.uc[k], par.vr)
            ocp.idx_gap.append(nlp.con(gap, [0.0] * nx, [0.0] * nx, True))
            nlp.cost = nlp.cost + control_cost(Z[k], W[k], par.uc[k]) + ell_eta.cost_p(Z[k + 1], par.sigma, par.offset)
            nlp.lsq.extend([control_res(Z[k], W[k], par.uc[k]), ell_eta.residual_p(Z[k + 1], par.sigma, par.offset)])
        else:
            ocp.nu_stage.append(0)
        row0 = nlp.nrow
        if k == 0:
            _initial_rows(ocp, nlp, Z[0], W[0], S, par, slack_weight=cfg.slack_weight, vt=vt)
        elif n_obs:  # the state set X: z_k outside every inflated obstacle
            d2 = ca.vertcat(*[(Z[k][0] - cx) ** 2 + (Z[k][1] - cy) ** 2 for cx, cy, _ in obstacles])
            ocp.idx_obs.append(nlp.con(d2 - par.r2, [0.0] * n_obs, [inf] * n_obs, False))
        else:
            ocp.idx_obs.append(np.zeros(0, int))
        if k < N and n_sep:
            p_next = model(Z[k], W[k], par.vc, par.uc[k], par.vr)[:2]  # p_{k+1} as a function of stage k's (z_k, w_k)
            g_sep, pen = separation_rows(p_next, S_sep[k], par.sep[3 * n_sep * k:3 * n_sep * (k + 1)], rho_sep)
            ocp.idx_sep.append(nlp.con(g_sep, [0.0] * n_sep, [inf] * n_sep, False))
            nlp.cost = nlp.cost + pen
            nlp.lsq.append(S_sep[k])
            nlp.lsq_lin = nlp.lsq_lin + rho_sep * ca.sum1(S_sep[k])
        ocp.ng_stage.append(nlp.nrow - row0)  # path constraints of stage k (gap rows not counted)
    ocp.nlp = {"x": ca.vertcat(*nlp.xs), "f": nlp.cost, "g": ca.vertcat(*nlp.gs), "p": par.vector}
    ocp.lbx, ocp.ubx = np.array(nlp.lbx), np.array(nlp.ubx)
    ocp.lbg, ocp.ubg = np.array(nlp.lbg), np.array(nlp.ubg)
    ocp.equality = nlp.eq
    ocp.lsq_residual = ca.vertcat(*nlp.lsq)
    ocp.lsq_linear = ca.SX(nlp.lsq_lin)
    return ocp


def _initial_rows(ocp: OCP, nlp: _NLPBuilder, z0: ca.SX, w0: ca.SX, s: ca.SX, par: _Params, *, slack_weight: float,
                  vt: bool) -> None:
    """Stage 0's path constraints: z_0 = ẑ_0 and, for the L-MPCs, the contractive row (4.31) linearised
    exactly at the current state, a u_0 + b r_0 (+ d v_0) − s ≤ bound − c, with its exact penalty ρ s + s²."""
    inf = math.inf
    nx = z0.numel()
    ocp.idx_init = nlp.con(z0 - par.z0, [0.0] * nx, [0.0] * nx, True)
    if not ocp.has_slack:
        return
    n_contr = ocp.n_contr_coef
    vdot_w = par.contr[0] * w0[0] + par.contr[1] * w0[1]
    if vt:
        vdot_w = vdot_w + par.contr[2] * w0[2]
    ocp.idx_contr = nlp.con(vdot_w - s[0] - par.contr[n_contr - 1], [-inf], [0.0], False)
    nlp.cost = nlp.cost + slack_weight * s[0] + s[0] ** 2  # exact penalty ρ s + s²
    nlp.lsq.append(s[0])
    nlp.lsq_lin = nlp.lsq_lin + slack_weight * s[0]


def separation_slack_guess(ocp: OCP, xg: np.ndarray, sep: np.ndarray) -> np.ndarray:
    """``xg`` with every separation slack set to the least value its row needs at the guess."""
    if not ocp.n_sep:
        return xg
    par = sep.reshape(ocp.n_stages, ocp.n_sep, 3)
    for k in range(ocp.n_stages):
        p = xg[ocp.idx_z[k + 1][:2]]
        d = np.sqrt(np.sum((p - par[k, :, :2]) ** 2, axis=1) + 1e-4)
        xg[ocp.idx_s_sep[k]] = np.maximum(par[k, :, 2] - d, 0.0)
    return xg

