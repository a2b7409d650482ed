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
    (:func:`separation_rows`); None: none (the thesis's OCP)."""
    if variant not in (Controller.MPC, Controller.LMPC, Controller.LMPC_VT):
        raise ValueError(f"variant must be mpc, lmpc or lmpc-vt, got {variant.value!r}")
    N = cfg.horizon
    ts = float(control_step_s)
    vt = variant is Controller.LMPC_VT
    contractive = variant is not Controller.MPC
    nu = 3 if vt else 2
    n_obs = len(obstacles)
    qx, qy, qpsi = cfg.q
    ru, rr = cfg.r

    # -- symbols -------------------------------------------------------------------------------
    sway_model = cfg.model == "sway-model"
    if sway_model and hydro is None:
        raise FieldError("model", '"sway-model" needs the vehicle\'s hydrodynamic parameters')
    nx = NX + 1 if sway_model else NX
    z = ca.SX.sym("z", nx)
    w = ca.SX.sym("w", nu)
    vc = ca.SX.sym("vc", 2)
    uc = ca.SX.sym("uc")
    vr = ca.SX.sym("vr")  # v̂_r [m/s], the estimated relative sway (used by model = "sway" only)
    x_, y_, psi, gam = z[0], z[1], z[2], z[3]
    u_, r_ = w[0], w[1]
    tn = path.tangent_norm(gam, ca)  # |∂p/∂γ|
    u_bar_r = speed.gamma_dot(path, gam, ca)
    dirn = ca.sign(u_bar_r)  # the direction of travel along the path: +1 for increasing γ, −1 decreasing
    gamma_dot = u_bar_r + uc  # (4.28) (+ ũ_c, (5.6))
    if vt:
        gamma_dot = gamma_dot + dirn * w[2] / tn  # L-MPC-VT: the target's speed changes by v [m/s]
    # (4.24) Euler kinematics, current estimate added; γ by (4.28). model = "sway": R(ψ)(u, v̂_r) in
    # place of R(ψ)(u, 0), v̂_r held over the horizon; "sway-model": v a state from v̂_r, propagated by
    # the nominal sway row (vehicle/estimation/sway.py, |·| smoothed)
    v_sway = vr if cfg.model == "sway" else (z[4] if sway_model else 0.0)
    rows = [
        x_ + ts * (u_ * ca.cos(psi) - v_sway * ca.sin(psi) + vc[0]),
        y_ + ts * (u_ * ca.sin(psi) + v_sway * ca.cos(psi) + vc[1]),
        psi + ts * r_,
        gam + ts * gamma_dot,
    ]
    if sway_model:
        rows.append(z[4] + ts * sway_rate(hydro, z[4], u_, r_, ca))
    z_next = ca.vertcat(*rows)
    model = ca.Function("F", [z, w, vc, uc, vr], [z_next], ["z", "w", "vc", "uc", "vr"], ["z_next"])

    # (4.32) state part at the state's own γ; heading wrapped as 2(1 − cos(ψ − ψ_ref))
    sigma = ca.SX.sym("sigma", n_obs)
    detours = [(cx, cy, r + cfg.vehicle_radius_m + cfg.obstacle_margin_m + cfg.detour_clearance_m)
               for cx, cy, r in obstacles] if cfg.detour else []  # fmt: skip
    # the offset of the path is a parameter of the NLP (P_off, the last of p): the NLP is the same for every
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
    state_cost_p = ca.Function("l_eta", [z, sigma, P_off], [l_eta])
    state_cost = ca.Function("l_eta", [z, sigma], [at_offset(l_eta)], ["z", "sigma"], ["l"])
    # the same ℓ_η as a sum of squares |r_η|² (Gauss-Newton, vehicle/control/rti.py): the pseudo-Huber h(e_q) =
    # e_q·2/(1 + √(1 + e_q/s)), so the position residual is Q^½(p − p_ref)·√(2/(1 + √(1 + e_q/s))) (a smooth,
    # positive factor), and 2(1 − cos(ψ − ψ_ref)) = |(cos ψ, sin ψ) − t̂|², t̂ the unit tangent of travel
    e_plain = qx * (x_ - px) ** 2 + qy * (y_ - py) ** 2
    huber = ca.sqrt(2.0 / (1.0 + ca.sqrt(1.0 + e_plain / s_q))) if s_q > 0 else 1.0
    r_eta = ca.vertcat(math.sqrt(qx) * (x_ - px) * huber, math.sqrt(qy) * (y_ - py) * huber,
                       math.sqrt(qpsi) * (ca.cos(psi) - dirn * dx / tn),
                       math.sqrt(qpsi) * (ca.sin(psi) - dirn * dy / tn))  # fmt: skip
    state_res_p = ca.Function("r_eta", [z, sigma, P_off], [r_eta])
    p_mod = ca.vertcat(px, py)
    reference = ca.Function("p_ref", [gam, sigma], [at_offset(p_mod), at_offset(ca.jacobian(p_mod, gam))],
                            ["gamma", "sigma"], ["p", "dp"])  # fmt: skip
    # (4.32) control part against u_ref = (speed along the path, path yaw rate) of the target
    u_ref = dirn * tn * gamma_dot  # the target's speed in its direction of travel
    r_ref = path.curvature_per_gamma(gam, ca) * gamma_dot
    l_w = ru * (u_ - u_ref) ** 2 + rr * (r_ - r_ref) ** 2
    if vt:
        l_w = l_w + cfg.vt_weight * w[2] ** 2
    control_cost = ca.Function("l_w", [z, w, uc], [l_w])
    r_w = [math.sqrt(ru) * (u_ - u_ref), math.sqrt(rr) * (r_ - r_ref)]
    if vt:
        r_w.append(math.sqrt(cfg.vt_weight) * w[2])
    control_res = ca.Function("r_w", [z, w, uc], [ca.vertcat(*r_w)])  # l_w = |r_w|²

    # -- parameters ------------------------------------------------------------------------------
    n_contr = (4 if vt else 3) if contractive else 0  # (a, b, [d], rhs)
    P_z0 = ca.SX.sym("z0hat", nx)
    P_vc = ca.SX.sym("vc", 2)
    P_vr = ca.SX.sym("vr", 1)
    P_uc = ca.SX.sym("uc", N)
    P_contr = ca.SX.sym("contr", n_contr)
    P_r2 = ca.SX.sym("r2", n_obs)
    P_sigma = ca.SX.sym("sigma", n_obs)
    n_sep, rho_sep = separation if separation is not None else (0, 0.0)
    P_sep = ca.SX.sym("sep", 3 * n_sep * N)  # stage k, slot j: (c_x, c_y, R) at 3 (k n_sep + j)
    p = ca.vertcat(P_z0, P_vc, P_vr, P_uc, P_contr, P_r2, P_sigma, P_sep, P_off)

    # -- decision variables, stage-wise: [z0, w0, (s), z1, w1, …, z_N] --------------------------
    Z = [ca.SX.sym(f"z_{k}", nx) for k in range(N + 1)]
    W = [ca.SX.sym(f"w_{k}", nu) for k in range(N)]
    S = ca.SX.sym("s", 1 if contractive else 0)
    xs: list[ca.SX] = []
    lbx: list[float] = []
    ubx: list[float] = []
    w_lb = [inputs.u_min, -inputs.r_max] + ([-cfg.vt_max_mps] if vt else [])
    w_ub = [inputs.u_max, inputs.r_max] + ([cfg.vt_max_mps] if vt else [])
    ocp = OCP(
        n_stages=N, nu=nu, has_slack=contractive, n_obs=n_obs, nlp={}, lbx=np.zeros(0), ubx=np.zeros(0),
        lbg=np.zeros(0), ubg=np.zeros(0), equality=[], model=model, state_cost=state_cost, reference=reference,
        nx_stage=[nx] * (N + 1), nu_stage=[], ng_stage=[], n_contr_coef=n_contr, n_sep=n_sep, path_offset=offset,
    )  # fmt: skip
    S_sep = [ca.SX.sym(f"s_sep_{k}", n_sep) for k in range(N)]
    nvar = 0

    def add_var(sym: ca.SX, lb: list[float], ub: list[float]) -> np.ndarray:
        nonlocal nvar
        xs.append(sym)
        lbx.extend(lb)
        ubx.extend(ub)
        idx = np.arange(nvar, nvar + sym.numel())
        nvar += sym.numel()
        return idx

    # -- constraints, stage-wise: gap-closing rows first, then the stage's path constraints ------
    gs: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    eq: list[bool] = []
    nrow = 0

    def add_con(expr: ca.SX, lb: list[float], ub: list[float], is_eq: bool) -> np.ndarray:
        nonlocal nrow
        gs.append(expr)
        lbg.extend(lb)
        ubg.extend(ub)
        eq.extend([is_eq] * expr.numel())
        idx = np.arange(nrow, nrow + expr.numel())
        nrow += expr.numel()
        return idx

    inf = math.inf
    cost = 0
    lsq: list[ca.SX] = []  # the cost as |r(x, p)|² + (linear slack penalties): Gauss-Newton's view of it
    lsq_lin: Any = 0
    obs_rows: list[np.ndarray] = []
    for k in range(N + 1):
        ocp.idx_z.append(add_var(Z[k], [-inf] * nx, [inf] * nx))
        if k < N:
            ocp.idx_w.append(add_var(W[k], w_lb, w_ub))
            nu_k = nu
            if k == 0 and contractive:
                ocp.idx_s = add_var(S, [0.0], [inf])
                nu_k += 1
            if n_sep:  # the separation slacks are controls of stage k (fatrop's stage-wise layout)
                ocp.idx_s_sep.append(add_var(S_sep[k], [0.0] * n_sep, [inf] * n_sep))
                nu_k += n_sep
            ocp.nu_stage.append(nu_k)
            ocp.idx_gap.append(add_con(Z[k + 1] - model(Z[k], W[k], P_vc, P_uc[k], P_vr), [0.0] * nx, [0.0] * nx, True))
            cost = cost + control_cost(Z[k], W[k], P_uc[k]) + state_cost_p(Z[k + 1], P_sigma, P_off)
            lsq.extend([control_res(Z[k], W[k], P_uc[k]), state_res_p(Z[k + 1], P_sigma, P_off)])
        else:
            ocp.nu_stage.append(0)
        row0 = nrow
        if k == 0:
            ocp.idx_init = add_con(Z[0] - P_z0, [0.0] * nx, [0.0] * nx, True)
            if contractive:
                # (4.31) linearised exactly at the current state: a u0 + b r0 (+ d v0) − s ≤ bound − c
                vdot_w = P_contr[0] * W[0][0] + P_contr[1] * W[0][1]
                if vt:
                    vdot_w = vdot_w + P_contr[2] * W[0][2]
                ocp.idx_contr = add_con(vdot_w - S[0] - P_contr[n_contr - 1], [-inf], [0.0], False)
                cost = cost + cfg.slack_weight * S[0] + S[0] ** 2  # exact penalty ρ s + s²
                lsq.append(S[0])
                lsq_lin = lsq_lin + cfg.slack_weight * S[0]
        elif n_obs:
            d2 = ca.vertcat(*[(Z[k][0] - cx) ** 2 + (Z[k][1] - cy) ** 2 for cx, cy, _ in obstacles])
            obs_rows.append(add_con(d2 - P_r2, [0.0] * n_obs, [inf] * n_obs, False))
        else:
            obs_rows.append(np.zeros(0, int))
        if k < N and n_sep:
            p_next = model(Z[k], W[k], P_vc, P_uc[k], P_vr)[:2]  # p_{k+1} as a function of stage k's (z_k, w_k)
            g_sep, pen = separation_rows(p_next, S_sep[k], P_sep[3 * n_sep * k:3 * n_sep * (k + 1)], rho_sep)
            ocp.idx_sep.append(add_con(g_sep, [0.0] * n_sep, [inf] * n_sep, False))
            cost = cost + pen
            lsq.append(S_sep[k])
            lsq_lin = lsq_lin + rho_sep * ca.sum1(S_sep[k])
        ocp.ng_stage.append(nrow - row0)  # path constraints of stage k (gap rows not counted)
    ocp.idx_obs = obs_rows
    ocp.nlp = {"x": ca.vertcat(*xs), "f": cost, "g": ca.vertcat(*gs), "p": p}
    ocp.lbx, ocp.ubx = np.array(lbx), np.array(ubx)
    ocp.lbg, ocp.ubg = np.array(lbg), np.array(ubg)
    ocp.equality = eq
    ocp.lsq_residual = ca.vertcat(*lsq)
    ocp.lsq_linear = ca.SX(lsq_lin)
    return ocp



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

