"""Receding-horizon outer loop: MPC and Lyapunov-based MPC (thesis (4.23)–(4.37), SPEC §2.2).

Where it sits: in the vehicle process, in place of the FLC of ``vehicle/control/flc.py``. Every control
step t_s it takes the estimated pose η̂, sway v̂_r, current v̂_c, the virtual target's γ and the
cooperative correction ũ_c (an :class:`~vehicle.control.flc.OuterInput`) and returns the commanded speeds
u_d = (u, r) for the inner loop (``vehicle/control/inner.py``), the telemetry and the predicted positions
(an :class:`~vehicle.control.flc.OuterOutput`). Pure CasADi/numpy: no I/O, no threads, no clocks but the
thread CPU clock that times the solve.

The optimal control problem is built ONCE (CasADi SX, expanded, direct multiple shooting: every
state and control of the horizon is a decision variable, the model an equality constraint
(4.35)–(4.37)) and then solved every step with new parameters:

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
- **heading wrap** (SPEC decision): the heading term is q_ψ·2(1 − cos(ψ − ψ_ref)), written as
  q_ψ·2(1 − (cos ψ, sin ψ)·t̂(γ)) with t̂ the unit tangent — smooth, 2π-periodic, equal to
  q_ψ (ψ − ψ_ref)² to fourth order, and free of the atan2 branch cut;
- input set U (Table 6-2) as bounds: u_min ≤ u ≤ u_max, |r| ≤ r_max;
- state set X: every predicted position z_1 … z_N outside every obstacle inflated by
  ``vehicle_radius_m + obstacle_margin_m`` (defaults 0.5 m + 0.5 m). Obstacles are fixed at build
  time. If the current position is already inside an inflated circle (the plant drifted into the
  margin), that obstacle's radius is relaxed to the current distance for this solve, so that the
  OCP stays feasible (u = 0 keeps the distance) and the plan does not go deeper (telemetry
  ``obstacle_relaxed``);
- **separation from the neighbours** (``[collision]``, issue 15; thesis §7.2): with
  ``separation`` given, every predicted position p_1 … p_N keeps R_j from each of ``max_neighbours``
  neighbour slots (their shared plans at the stage's time, parameters set by :meth:`MPC.set_neighbours`;
  R = 0 switches a slot off), soft with an exact penalty (:func:`separation_rows`); without it the OCP
  has none of these variables, rows or parameters;
- **detour reference** (the thesis is silent; ``MPCConfig.detour``, on by default): with the
  thesis's 2 s horizon and the target's point p_ref(γ) passing *through* an obstacle on the path,
  the MPC parks in front of the obstacle (a local minimum: measured on 2a, for N up to 30) and the
  L-MPC's contractive constraint pins it there. So p_ref(γ) is replaced near each obstacle by a
  smooth sideways detour that clears the inflated circle by ``detour_clearance_m``
  (:func:`detour_reference`; identical to the path farther than 2.5·R_d along it), on a side chosen
  once per obstacle (:meth:`MPC.detour_sides`). The position cost, V = ½|e − δ_vec|², ū_d, (4.21)
  and the fallback law all use this detoured reference; away from obstacles they are the thesis's;
- contractive constraint (4.31), L-MPC only, on the FIRST control:
  V̇(w_0) ≤ V̇_bound + s, s ≥ 0, cost ρ s + s² (SPEC decisions (1), (2)). V̇ at the current state is
  affine in w_0, V̇ = a u_0 + b r_0 (+ d v_0) + c, with a, b, c, d computed in numpy from
  :func:`vehicle.control.flc.vdot` before the solve, so the constraint is linear and exact. The bound is
  V̇ at the saturated reference law sat_U(ū_d) for L-MPC (decision (1)) and (4.21) itself for
  L-MPC-VT (decision (3)); later stages are not constrained.

Solvers (``MPCConfig.solver``): ``"fatrop"`` (default: structure-exploiting interior point, the
variables laid out stage-wise [z_0, w_0, s, z_1, w_1, …, z_N] and each stage's constraints
starting with its gap-closing rows, as its ``structure_detection='auto'`` needs), ``"ipopt"``
(the thesis's reference, MUMPS, warm-started in primal and dual variables) and ``"sqpmethod"``
(SQP with qrqp and eigen-clip convexification; listed for comparison, it fails more often) and
``"rti"`` (not an NLP solver: one Gauss-Newton QP per step from the shifted previous solution, the
real-time iteration of ``vehicle/control/rti.py``; its solution is converged only over several steps, except
on a cold start, which it converges and also starts from :meth:`MPC.pursuit_guess`, keeping the lower
cost: Gauss-Newton SQP stays in the basin of its guess).
Every solve is warm-started from the shifted previous solution. **Second start** (``MPCConfig.guess``,
``"auto"``: plain MPC only): the plain MPC's OCP at a start far ahead of the target has an idle basin
(turn slowly toward the path's heading and wait for the target) that the shifted warm start, and the
cold guess (the FLC law, which idles there too), never leave; each step is also solved from
:meth:`MPC.pursuit_guess` (a rollout of a saturated pursuit law of the target point) and the lower-cost
solution is applied (docs/decisions.md, "MPC ranking").

Failure policy (SPEC decision): a solve that does not return success, that returns a non-finite
or infeasible point, that overruns ``budget_ms`` of thread CPU time, or that the hard cap
``solve_cap_ms`` abandons (the solve runs in a worker thread whose CPU clock the caller watches;
the instance is retired), and a step whose inputs hold NaN or inf (never given to the solver) are
not applied; the FLC
law ū_d saturated to U is applied instead and counted (``fallback`` = 1, attribute
``fallbacks``). Before that, a failed warm-started solve is repeated once from the cold guess if
the budget allows (``retry_cold``; telemetry ``retried``). Status codes are :class:`SolveStatus`.
``MPCConfig.max_iter = 1`` or a tiny ``budget_ms`` forces the fallback (used by the tests).
"""

from __future__ import annotations

import contextlib
import enum
import functools
import math
import os
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from fleet.model.paths import Circle, Line, Path, SpeedProfile
from fleet.model.vehicles import HydroParams
from fleet.scenario.collision import CollisionConfig
from fleet.scenario.config import Controller
from fleet.scenario.mpc import SOLVER_NAMES, MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.flc import (
    FLCGains,
    InputSet,
    OuterInput,
    OuterOutput,
    PathPoint,
    lyapunov,
    reference_law,
    vdot,
    vdot_ref,
)
from vehicle.solvers import cache as solver_cache
from vehicle.solvers.buffered import Buffered

NX = 4  # z = (x, y, ψ, γ); model = "sway-model" appends the sway v (nx = 5)
_FEAS_TOL = 1e-4  # largest constraint violation accepted from a "successful" solve
_TWO_PI = 2.0 * math.pi

VARIANT_CODE: dict[Controller, float] = {
    Controller.FLC: 0.0,
    Controller.MPC: 1.0,
    Controller.LMPC: 2.0,
    Controller.LMPC_VT: 3.0,
}


class SolveStatus(enum.IntEnum):
    """``solver_status`` telemetry codes. Anything but SUCCESS triggers the FLC fallback."""

    SUCCESS = 0  # converged to tolerance and the point checks out
    MAX_ITER = 1  # iteration limit reached (``MPCConfig.max_iter``)
    INFEASIBLE = 2  # the solver reports a (locally) infeasible problem
    SOLVER_ERROR = 3  # any other solver failure (restoration failed, exception, …)
    NOT_FINITE = 4  # NaN or inf in the returned point
    OVER_BUDGET = 5  # converged, but the solve took longer than ``budget_ms`` of CPU time
    VIOLATION = 6  # "success", but the returned point violates bounds/constraints by > 1e-4
    BAD_INPUT = 7  # NaN or inf in the step's numbers: not given to the solver
    CAPPED = 8  # the solve ran past ``solve_cap_ms`` of CPU time and was abandoned (solver retired)


# --------------------------------------------------------------------------------------------
# The OCP (built once)
# --------------------------------------------------------------------------------------------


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
        gamma_dot = gamma_dot + dirn * w[2] / tn  # decision (3): the target's speed changes by v [m/s]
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


# --------------------------------------------------------------------------------------------
# Separation from the neighbours (collision avoidance, issue 15; vehicle/cooperation/collision.py)
# --------------------------------------------------------------------------------------------


def separation_rows(p_next: ca.SX, s: ca.SX, par: ca.SX, rho: float) -> tuple[ca.SX, ca.SX]:
    """The soft separation of one predicted position p = p_{k+1} from the neighbour slots of its stage.

    Per slot j, with the parameters (c_x, c_y, R) = ``par[3j:3j+3]`` (the neighbour's plan at the stage's
    time and the separation to keep, R = 0 for an unused slot) and the slack s_j ≥ 0 (a control of stage
    k, so the rows stay stage-wise for fatrop): the row √(|p − c|² + 10⁻⁴) + s_j − R ≥ 0 [m] and the exact
    penalty ρ s_j + s_j² (the contractive slack's form, SPEC decision (2)), so the OCP stays feasible
    when the neighbour cannot be cleared. p_{k+1} is taken as F(z_k, w_k), which the gap row makes equal.
    Returns (rows, penalty)."""
    rows, pen = [], 0
    for j in range(s.numel()):
        cx, cy, r = par[3 * j], par[3 * j + 1], par[3 * j + 2]
        d = ca.sqrt((p_next[0] - cx) ** 2 + (p_next[1] - cy) ** 2 + 1e-4)
        rows.append(d + s[j] - r)
        pen = pen + rho * s[j] + s[j] ** 2
    return ca.vertcat(*rows), pen


def separation_params(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """The OCP's separation parameters from centres (n_sep, N, 2) and radii (n_sep, N): stage-major."""
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    return np.concatenate([c, r[..., None]], axis=2).transpose(1, 0, 2).ravel()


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


# --------------------------------------------------------------------------------------------
# Solver instances (one per solver name; each keeps its own warm start)
# --------------------------------------------------------------------------------------------


def _solver_options(name: str, ocp: OCP, cfg: MPCConfig) -> dict[str, Any]:
    common: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
    if name == "ipopt":
        return common | {
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "linear_solver": "mumps",
                "tol": cfg.tol,
                "max_iter": cfg.max_iter,
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_slack_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "mu_init": 1e-3,
            }
        }
    if name == "fatrop":
        return common | {
            "structure_detection": "auto",
            "equality": ocp.equality,
            "fatrop": {"print_level": 0, "tol": cfg.tol, "max_iter": cfg.max_iter},
        }
    if name == "sqpmethod":
        return common | {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "convexify_strategy": "eigen-clip",
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "max_iter": cfg.max_iter,
            "tol_pr": cfg.tol,
            "tol_du": cfg.tol,
        }
    raise FieldError("solver", f"unknown solver {name!r} (choose from {', '.join(SOLVER_NAMES)})")


# solvers whose multipliers are worth passing back as a warm start
_WARM_DUALS = {"ipopt": True, "fatrop": False, "sqpmethod": True}


@dataclass
class SolveResult:
    """One NLP solve: the point, its multipliers, the status and the CPU time."""

    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    g: np.ndarray
    f: float  # objective (4.30) at x
    status: SolveStatus
    iterations: int
    solve_ms: float  # thread CPU time of the solver call(s) [ms]
    detail: str  # the solver's own return status
    retried: bool = False  # a failed warm-started solve was repeated from the cold guess


class _CappedWorker:
    """One daemon thread that runs solver calls for the caller, who waits for the result and abandons a
    call once the worker thread has burnt more than ``cap_ms`` of CPU time (its own CPU clock, so a
    loaded machine does not trip it). Nothing inside fatrop can be trusted to stop a solve (measured:
    it loops in its search-direction computation at ~1e4 m from the target, ``max_iter`` notwithstanding),
    so the cap is outside it. An abandoned call keeps its thread; the caller must not use the solver
    instance again (:attr:`SolverRunner.dead`). The thread is lowered to nice 19 so that its spinning
    takes only idle CPU."""

    _POLL_S = 0.02

    def __init__(self, cap_ms: float) -> None:
        self.cap_s = cap_ms / 1e3
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="mpc-solve", daemon=True)
        self._thread.start()
        self._clock = time.pthread_getcpuclockid(self._thread.ident)

    def _loop(self) -> None:
        while True:
            fn, box, done = self._jobs.get()
            try:
                box.append((True, fn()))
            except BaseException as exc:  # handed to the caller
                box.append((False, exc))
            done.set()

    def call(self, fn: Any) -> tuple[bool, Any]:
        """(True, fn()) or (False, exception); raises TimeoutError past the cap."""
        box: list[tuple[bool, Any]] = []
        done = threading.Event()
        c0 = time.clock_gettime(self._clock)
        self._jobs.put((fn, box, done))
        while not done.wait(self._POLL_S):
            if time.clock_gettime(self._clock) - c0 > self.cap_s:
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, self._thread.native_id, 19)
                raise TimeoutError
        return box[0]


class CappedRunner:
    """What every solver runner of an :class:`OCP` shares (``SolverRunner``, ``vehicle.control.rti.RTIRunner``):
    the failed result, the refusal of a retired instance and of non-finite input, and the timed call,
    in the :class:`_CappedWorker` when ``cfg.solve_cap_ms`` > 0. Subclasses set ``ocp``, ``cfg``,
    ``dead`` and ``_worker``."""

    ocp: OCP
    cfg: MPCConfig
    dead: bool
    _worker: _CappedWorker | None

    def _failed(self, status: SolveStatus, ms: float, detail: str) -> SolveResult:
        ocp = self.ocp
        nan, ng = np.full(ocp.n_var, np.nan), np.full(ocp.lbg.size, np.nan)
        return SolveResult(nan, nan.copy(), ng, ng.copy(), math.nan, status, 0, ms, detail)

    def _refused(self, p: np.ndarray, x_guess: np.ndarray) -> SolveResult | None:
        """A result without solving: the instance is retired, or the input is not finite (NaN/inf never
        reach the solver); None when the solve may go on."""
        if self.dead:
            return self._failed(SolveStatus.CAPPED, 0.0, "solver retired after a capped solve")
        if not (np.isfinite(p).all() and np.isfinite(x_guess).all()):
            return self._failed(SolveStatus.BAD_INPUT, 0.0, "non-finite parameters or guess")
        return None

    def _timed(self, fn: Any) -> tuple[Any, float] | SolveResult:
        """(fn() — or the RuntimeError it raised, CasADi's evaluation errors —, its thread CPU time in
        ms), run in the capped worker when there is one; past the cap a ``CAPPED`` result, and the
        instance is retired."""

        def timed() -> tuple[Any, float]:  # runs in the thread that solves
            t0 = time.thread_time()
            try:
                out = fn()
            except RuntimeError as exc:
                out = exc
            return out, 1e3 * (time.thread_time() - t0)

        if self._worker is None:
            return timed()
        try:
            ok, val = self._worker.call(timed)
        except TimeoutError:
            self.dead = True
            return self._failed(SolveStatus.CAPPED, self.cfg.solve_cap_ms, "solve abandoned at the CPU cap")
        if not ok:
            raise val
        return val


class SolverRunner(CappedRunner):
    """A CasADi ``nlpsol`` over an :class:`OCP` with its own warm start (shifted previous solution).

    With ``cfg.solve_cap_ms`` > 0 every solve runs in a :class:`_CappedWorker`; a solve past the
    cap returns ``CAPPED`` and retires the instance (``dead``: every later call returns ``CAPPED``
    at once, the outer loop falls back to the FLC law)."""

    def __init__(self, name: str, ocp: OCP, cfg: MPCConfig) -> None:
        opts = _solver_options(name, ocp, cfg)
        self.name, self.ocp, self.cfg = name, ocp, cfg
        self.solver = solver_cache.nlpsol(f"lmpc_{name}", name, ocp.nlp, opts)  # compiled C, cached
        self.warm_duals = _WARM_DUALS[name]
        # constant bounds converted once (a numpy -> DM conversion costs ~15 µs per argument)
        self._bounds = {
            k: ca.DM(v) for k, v in (("lbx", ocp.lbx), ("ubx", ocp.ubx), ("lbg", ocp.lbg), ("ubg", ocp.ubg))
        }
        self.prev: SolveResult | None = None  # last successful result (the warm start source)
        self.dead = False  # a solve overran the cap: this instance is never called again
        self._worker = _CappedWorker(cfg.solve_cap_ms) if cfg.solve_cap_ms > 0 else None

    def solve(
        self,
        p: np.ndarray,
        x_guess: np.ndarray,
        lam_x: np.ndarray | None = None,
        lam_g: np.ndarray | None = None,
    ) -> SolveResult:
        """Solve with parameters ``p`` from ``x_guess``; time it in thread CPU time; classify."""
        ocp = self.ocp
        refused = self._refused(p, x_guess)
        if refused is not None:
            return refused
        args: dict[str, Any] = {"x0": ca.DM(x_guess), "p": ca.DM(p), **self._bounds}
        if self.warm_duals and lam_x is not None and lam_g is not None:
            args["lam_x0"], args["lam_g0"] = ca.DM(lam_x), ca.DM(lam_g)

        timed = self._timed(lambda: self.solver(**args))
        if isinstance(timed, SolveResult):
            return timed
        sol, ms = timed
        if isinstance(sol, RuntimeError):
            return self._failed(SolveStatus.SOLVER_ERROR, ms, str(sol).splitlines()[0])
        stats = self.solver.stats()  # the call is over: its worker is idle
        x = np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        res = SolveResult(
            x=x,
            lam_x=np.asarray(sol["lam_x"]).ravel(),
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            g=g,
            f=float(sol["f"]),
            status=_classify(stats, self.cfg.max_iter),
            iterations=int(stats.get("iter_count", 0)),
            solve_ms=ms,
            detail=str(stats.get("unified_return_status", stats.get("return_status", ""))),
        )
        if res.status is SolveStatus.SUCCESS:
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(g))):
                res.status = SolveStatus.NOT_FINITE
            elif _violation(x, g, ocp) > _FEAS_TOL:
                res.status = SolveStatus.VIOLATION
        return res


def make_runner(name: str, ocp: OCP, cfg: MPCConfig) -> Any:
    """The solver instance of ``name``: a :class:`SolverRunner` (an NLP solver, converged) or, for
    ``"rti"``, a :class:`vehicle.control.rti.RTIRunner` (one Gauss-Newton QP per step, the same contract)."""
    if name == "rti":
        from vehicle.control.rti import RTIRunner  # vehicle/control/rti.py builds on this module

        return RTIRunner(ocp, cfg)
    return SolverRunner(name, ocp, cfg)


def _classify(stats: dict[str, Any], max_iter: int) -> SolveStatus:
    """SolveStatus from a CasADi ``stats()`` dict (fatrop reports only an integer flag, 1 for both an
    iteration limit and an infeasible problem, hence the iteration count test)."""
    if stats.get("success", False):
        return SolveStatus.SUCCESS
    unified = str(stats.get("unified_return_status", ""))
    detail = str(stats.get("return_status", ""))
    if unified == "SOLVER_RET_LIMITED" or "Maximum_Iterations" in detail or stats.get("iter_count", 0) >= max_iter:
        return SolveStatus.MAX_ITER
    if unified == "SOLVER_RET_INFEASIBLE" or "nfeasib" in detail:
        return SolveStatus.INFEASIBLE
    if unified == "SOLVER_RET_NAN":
        return SolveStatus.NOT_FINITE
    return SolveStatus.SOLVER_ERROR


def _violation(x: np.ndarray, g: np.ndarray, ocp: OCP) -> float:
    """Largest violation of the bounds and constraints at a returned point."""
    vx = max(float(np.max(ocp.lbx - x, initial=0.0)), float(np.max(x - ocp.ubx, initial=0.0)))
    vg = max(float(np.max(ocp.lbg - g, initial=0.0)), float(np.max(g - ocp.ubg, initial=0.0)))
    return max(vx, vg)


# --------------------------------------------------------------------------------------------
# The outer loop
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepProblem:
    """The numbers one step's NLP is solved with (kept so that another solver can re-solve it)."""

    p: np.ndarray  # NLP parameter vector
    z0: np.ndarray  # (x, y, ψ, γ) now
    u_c: np.ndarray  # ũ_c per stage [γ-units/s]
    fallback: tuple[float, float]  # sat_U(ū_d)
    u_bar: tuple[float, float]  # ū_d (4.15), unsaturated
    contr: np.ndarray  # (a, b, [d], c): V̇(w_0) = a u + b r (+ d v) + c
    vdot_bound: float  # the enforced bound (plain MPC: reported only, V̇ at sat_U(ū_d))
    vdot_ref: float  # (4.21)
    lyapunov: float
    relaxed: int  # obstacles whose radius was relaxed to the current distance
    v_r: float = 0.0  # v̂_r [m/s] (the "sway" prediction model holds it over the horizon)


class MPC:
    """MPC / L-MPC / L-MPC-VT outer loop with the FLC interface ``step(OuterInput) -> OuterOutput``.

    The OCP and the solver(s) are built in the constructor; ``step`` only fills in parameters,
    warm-starts, solves and checks. Cumulative counters: ``steps``, ``fallbacks``, ``failures``,
    ``slack_steps``. For L-MPC-VT the caller must move its virtual target with the telemetry's
    ``gamma_dot`` (it includes the optimised v_γ) over the step, or the prediction is not met.
    """

    def __init__(
        self,
        *,
        path: Path,
        speed: SpeedProfile,
        gains: FLCGains,
        inputs: InputSet,
        cfg: MPCConfig,
        obstacles: Sequence[tuple[float, float, float]] = (),
        control_step_s: float,
        variant: Controller = Controller.LMPC,
        shadow_solver: str | None = None,
        hydro: HydroParams | None = None,
        separation: CollisionConfig | None = None,
    ) -> None:
        cfg.validate()
        if not control_step_s > 0:
            raise ValueError(f"control_step_s must be positive, got {control_step_s}")
        if shadow_solver is not None and shadow_solver not in SOLVER_NAMES:
            raise FieldError(
                "shadow_solver", f"unknown solver {shadow_solver!r} (choose from {', '.join(SOLVER_NAMES)})"
            )
        self.path, self.speed, self.gains, self.inputs, self.cfg = path, speed, gains, inputs, cfg
        self.variant = variant
        self.control_step_s = float(control_step_s)
        self.obstacles = tuple((float(cx), float(cy), float(r)) for cx, cy, r in obstacles)
        inflate = cfg.vehicle_radius_m + cfg.obstacle_margin_m
        self._r_obs = np.array([r + inflate for _, _, r in self.obstacles])
        self.ocp = build_ocp(
            path=path, speed=speed, gains=gains, inputs=inputs, cfg=cfg, obstacles=self.obstacles,
            control_step_s=control_step_s, variant=variant, hydro=hydro,
            separation=(separation.max_neighbours, separation.slack_weight)
            if separation is not None and separation.enabled else None,
        )  # fmt: skip
        # collision avoidance: the neighbour slots' parameters of the next step (all off until set_neighbours)
        self.sep_params = np.zeros(3 * self.ocp.n_sep * cfg.horizon)
        self.hydro = hydro
        self.solver = make_runner(cfg.solver, self.ocp, cfg)
        self.multistart = cfg.guess == "multistart" or (cfg.guess == "auto" and variant is Controller.MPC)
        self.shadow = make_runner(shadow_solver, self.ocp, cfg) if shadow_solver else None
        self._sigma = np.full(len(self.obstacles), np.nan)  # detour side per obstacle, latched when near
        self._sigma_last = np.full(len(self.obstacles), -1.0)
        self._latch_m = np.array(
            [rd * (1.0 + 2.5) + cfg.horizon * control_step_s * inputs.u_max
             for rd in self._r_obs + cfg.detour_clearance_m]
        )  # fmt: skip
        self.fallbacks = 0  # steps that applied the FLC law (a failed or late solve)
        self.failures = 0  # failed solves of the primary solver (= fallbacks)
        self.slack_steps = 0  # steps with a positive contractive slack s > 1e-6
        self.steps = 0
        self.last_problem: StepProblem | None = None
        self.last_result: SolveResult | None = None

    # -- numbers of one step (numpy) ---------------------------------------------------------------
    def _direction(self, gamma: float) -> float:
        """sign ū_r(γ): +1 where the target runs in increasing γ, −1 in decreasing (1 where ū_r = 0)."""
        return -1.0 if float(self.speed.gamma_dot(self.path, gamma)) < 0 else 1.0

    def path_point(self, gamma: float, gamma_dot: float, sigma: np.ndarray | None = None) -> PathPoint:
        """The (detoured) reference at γ: p_ref, ∂p_ref/∂γ and γ̇, as the FLC formulas take it.

        ``sigma``: the detour sides (default: those of the last step, starboard before any step).
        """
        sig = self._sigma_last if sigma is None else sigma
        p_mod, dp_mod = self.ocp.reference_np(gamma, sig)
        return PathPoint(p_ref=(float(p_mod[0]), float(p_mod[1])), dp=(float(dp_mod[0]), float(dp_mod[1])),
                         gamma_dot=float(gamma_dot))  # fmt: skip

    def _side(self, j: int, eta: np.ndarray, gamma: float) -> float:
        """The side rule for obstacle j: the side of the path where it passes the centre; for a path
        through the centre (|l| < 1 cm) the side the vehicle is on; failing that, starboard (−1)."""
        cx, cy, _ = self.obstacles[j]
        g_c = self.path.closest_gamma(np.array([cx, cy]), gamma)
        px, py = (float(v) for v in self.path.p(g_c))
        dx, dy = (float(v) for v in self.path.dp(g_c))
        tn = math.hypot(dx, dy)
        nx_, ny_ = -dy / tn, dx / tn
        l_path = (px - cx) * nx_ + (py - cy) * ny_
        l_veh = (eta[0] - cx) * nx_ + (eta[1] - cy) * ny_
        if abs(l_path) > 0.01:
            return math.copysign(1.0, l_path)
        if abs(l_veh) > 0.01:
            return math.copysign(1.0, l_veh)
        return -1.0

    def detour_sides(self, eta: np.ndarray, gamma: float) -> np.ndarray:
        """σ_j: the side (+1 left, −1 right of the direction of travel) the reference passes obstacle j.

        Recomputed every step by :meth:`_side` until the vehicle comes within reach of the obstacle
        (3.5 R_d + N t_s u_max), then latched, so the vehicle never dithers between sides.
        """
        sig = np.empty(len(self.obstacles))
        for j, (cx, cy, _) in enumerate(self.obstacles):
            if not np.isnan(self._sigma[j]):
                sig[j] = self._sigma[j]
                continue
            sig[j] = self._side(j, eta, gamma)
            if math.hypot(eta[0] - cx, eta[1] - cy) <= self._latch_m[j]:
                self._sigma[j] = sig[j]
        self._sigma_last = sig
        return sig

    def problem(self, x: OuterInput, u_c_stages: Sequence[float] | None = None) -> StepProblem:
        """The parameters of the NLP at input ``x`` (also: the fallback law and the V̇ numbers)."""
        N = self.cfg.horizon
        u_c = np.full(N, float(x.u_c)) if u_c_stages is None else np.asarray(u_c_stages, float)
        if u_c.shape != (N,):
            raise ValueError(f"u_c_stages needs {N} values, got {u_c.shape}")
        eta = np.asarray(x.eta, float)
        g0 = float(x.gamma)
        sigma = self.detour_sides(eta, g0)
        gd0 = float(self.speed.gamma_dot(self.path, g0)) + float(u_c[0])
        pt = self.path_point(g0, gd0, sigma)
        u_bar = reference_law(eta, x.v_r, x.current, pt, self.gains)  # (4.15)
        sat = self.inputs.saturate(*u_bar)

        def vd(u: float, r: float, point: PathPoint = pt) -> float:
            return vdot(eta, u, r, x.v_r, x.current, point, self.gains)

        c = vd(0.0, 0.0)  # V̇ is affine in (u, r): V̇ = a u + b r + c
        a, b = vd(1.0, 0.0) - c, vd(0.0, 1.0) - c
        v_ref = vdot_ref(eta, pt, self.gains)  # (4.21)
        if self.variant is Controller.LMPC_VT:
            tn = float(self.path.tangent_norm(g0))
            dirn = self._direction(g0)
            d = vd(0.0, 0.0, self.path_point(g0, gd0 + dirn / tn, sigma)) - c  # ∂V̇/∂v, v in m/s along travel
            bound = v_ref  # decision (3): the unsaturated (4.21)
            contr = np.array([a, b, d, bound - c])
            coefs = np.array([a, b, d, c])
        else:
            bound = vd(*sat)  # decision (1): V̇ at sat_U(ū_d)
            contr = np.array([a, b, bound - c]) if self.variant is Controller.LMPC else np.zeros(0)
            coefs = np.array([a, b, c])
        # the row's coefficients grow like |ε|: beyond the error bound D it is divided by |ε|/D (the same
        # constraint; its slack is then in units of (D/|ε|)·V̇), so the NLP stays as well scaled as at D
        eps_norm = math.sqrt(2.0 * lyapunov(eta, pt, self.gains))
        if 0 < self.cfg.error_bound_m < eps_norm:
            contr = contr * (self.cfg.error_bound_m / eps_norm)
        # obstacles: relax a circle the vehicle is already inside to the current distance
        r_obs = self._r_obs.copy()
        relaxed = 0
        for j, (cx, cy, _) in enumerate(self.obstacles):
            d0 = math.hypot(eta[0] - cx, eta[1] - cy)
            if d0 < r_obs[j]:
                r_obs[j] = d0
                relaxed += 1
        z0 = np.array([eta[0], eta[1], eta[2], g0] + ([float(x.v_r)] if self.cfg.model == "sway-model" else []))
        p = self.ocp.params(z0, x.current, u_c, contr, r_obs**2, sigma, x.v_r, self.sep_params)
        return StepProblem(
            p=p, z0=z0, u_c=u_c, fallback=sat, u_bar=u_bar, contr=coefs, vdot_bound=bound, vdot_ref=v_ref,
            lyapunov=lyapunov(eta, pt, self.gains), relaxed=relaxed, v_r=float(x.v_r),
        )  # fmt: skip

    def set_neighbours(self, centres: np.ndarray, radii: np.ndarray) -> None:
        """The separation parameters of the next steps (``vehicle/cooperation/collision.py``): centres (n_sep, N, 2) of
        the neighbours' plans at t + k t_s, k = 1 … N, and radii (n_sep, N) [m] (0: slot off)."""
        if not self.ocp.n_sep:
            raise ValueError("this OCP has no separation constraints (collision.enabled = false)")
        self.sep_params = separation_params(centres, radii)
        if self.sep_params.size != 3 * self.ocp.n_sep * self.cfg.horizon:
            raise ValueError(f"need {self.ocp.n_sep} slots × {self.cfg.horizon} stages")

    def _sep_of(self, prob: StepProblem) -> np.ndarray:
        return prob.p[self.ocp.p_sep]

    # -- warm start ----------------------------------------------------------------------------
    def cold_guess(self, prob: StepProblem, vc: tuple[float, float]) -> np.ndarray:
        """States propagated by the model under the saturated reference law held over the horizon."""
        ocp = self.ocp
        xg = np.zeros(ocp.n_var)
        w = np.array(list(prob.fallback) + ([0.0] if ocp.nu == 3 else []))
        zk = prob.z0.copy()
        xg[ocp.idx_z[0]] = zk
        for k in range(ocp.n_stages):
            xg[ocp.idx_w[k]] = w
            zk = ocp.model_np(zk, w, vc, prob.u_c[k], prob.v_r)
            xg[ocp.idx_z[k + 1]] = zk
        return separation_slack_guess(ocp, xg, self._sep_of(prob))

    def pursuit_guess(self, prob: StepProblem, vc: tuple[float, float]) -> np.ndarray:
        """A second initial guess from the other basin of the plain MPC's OCP: the model (4.24) rolled
        out under a saturated pursuit law of the target's point, re-evaluated at every predicted state:
        r = sat(2 (β − ψ)), u = sat(cos(β − ψ)·(|∂p/∂γ| γ̇ + k₁ d)), β the bearing and d the distance to
        p(γ_k) (k₁ = K_k[0]). Inside U and exactly on the prediction model, so the guess is feasible for
        the dynamics and the bounds (obstacles may be violated: the solver restores them)."""
        ocp, inp, ts = self.ocp, self.inputs, self.control_step_s
        xg = np.zeros(ocp.n_var)
        zk = prob.z0.copy()
        xg[ocp.idx_z[0]] = zk
        sway = self.cfg.model in ("sway", "sway-model")
        v = prob.v_r if sway else 0.0
        for k in range(ocp.n_stages):
            x, y, psi, g = (float(c) for c in zk[:4])
            px, py = (float(v) for v in self.path.p(g))
            gd = float(self.speed.gamma_dot(self.path, g)) + float(prob.u_c[k])
            err = math.remainder(math.atan2(py - y, px - x) - psi, _TWO_PI)
            u_along = float(self.path.tangent_norm(g)) * abs(gd) + self.gains.kk[0] * math.hypot(px - x, py - y)
            u, r = inp.saturate(math.cos(err) * u_along, 2.0 * err)
            w = [u, r] + ([0.0] if ocp.nu == 3 else [])
            xg[ocp.idx_w[k]] = w
            c, s_ = math.cos(psi), math.sin(psi)  # (4.24), the same Euler step as ocp.model
            zk = np.array([x + ts * (u * c - v * s_ + vc[0]), y + ts * (u * s_ + v * c + vc[1]), psi + ts * r,
                           g + ts * gd])  # fmt: skip
            if self.cfg.model == "sway-model":
                v = v + ts * sway_rate(self.hydro, v, u, r)
                zk = np.append(zk, v)
            xg[ocp.idx_z[k + 1]] = zk
        return separation_slack_guess(ocp, xg, self._sep_of(prob))

    def shifted_guess(
        self, prev: SolveResult, prob: StepProblem, vc: tuple[float, float], warm_duals: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The previous solution shifted by one stage (last control repeated); ψ re-branched."""
        ocp = self.ocp
        N = ocp.n_stages
        xs = prev.x
        xg = xs[ocp.shift_index]
        w_last = xs[ocp.idx_w[N - 1]]
        xg[ocp.idx_z[N]] = ocp.model_np(xs[ocp.idx_z[N]], w_last, vc, prob.u_c[N - 1], prob.v_r)
        # keep the predicted headings on the branch of the measured one (ψ may be wrapped outside)
        turn = _TWO_PI * round((prob.z0[2] - xg[ocp.idx_z[0][2]]) / _TWO_PI)
        if turn:
            xg[[int(i[2]) for i in ocp.idx_z]] += turn
        xg[ocp.idx_z[0]] = prob.z0
        if ocp.has_slack:
            xg[ocp.idx_s] = 0.0
        xg = separation_slack_guess(ocp, xg, self._sep_of(prob))
        if not warm_duals:
            return xg, None, None
        lg = prev.lam_g
        shifted_lx = prev.lam_x[ocp.shift_index]  # a gather: a new array
        shifted_lg = lg.copy()
        for k in range(N - 1):
            shifted_lg[ocp.idx_gap[k]] = lg[ocp.idx_gap[k + 1]]
        for k in range(len(ocp.idx_obs) - 1):
            shifted_lg[ocp.idx_obs[k]] = lg[ocp.idx_obs[k + 1]]
        return xg, shifted_lx, shifted_lg

    def run_solver(self, runner: SolverRunner, prob: StepProblem, vc: tuple[float, float]) -> SolveResult:
        """Solve ``prob`` with ``runner`` warm-started from its own last solution (shifted), retry cold
        once on failure, check the budget, and keep the result as the runner's next warm start."""
        if runner.prev is not None:
            xg, lx, lg = self.shifted_guess(runner.prev, prob, vc, runner.warm_duals)
        else:
            xg, lx, lg = self.cold_guess(prob, vc), None, None
        res = runner.solve(prob.p, xg, lx, lg)
        if res.status is not SolveStatus.SUCCESS and runner.prev is not None and self.cfg.retry_cold \
                and not runner.dead:
            # a warm start can lead an interior-point method astray: once more from the cold guess
            spent = res.solve_ms
            if self.cfg.budget_ms is None or spent < self.cfg.budget_ms:
                res = runner.solve(prob.p, self.cold_guess(prob, vc))
                res.solve_ms += spent
                res.retried = True
        cold_rti = runner.prev is None and getattr(runner, "cold_multistart", False)
        if (self.multistart or cold_rti) and not runner.dead:
            # the plain MPC's idle basin (docs/decisions.md "MPC ranking"): also solve from the pursuit
            # rollout and keep the lower cost (the thesis's OCP either way; only the search differs). The RTI
            # does so on its cold starts (it converges those): it does not leave the basin of its first guess
            # (docs/decisions.md "SQP-RTI": from the 1b start the FLC guess's left turn costs 23380, the right 23020)
            alt = runner.solve(prob.p, self.pursuit_guess(prob, vc))
            spent = res.solve_ms + alt.solve_ms
            if alt.status is SolveStatus.SUCCESS and (res.status is not SolveStatus.SUCCESS or alt.f < res.f - 1e-9):
                alt.retried, res = res.retried, alt
            res.solve_ms = spent
        if res.status is SolveStatus.SUCCESS and self.cfg.budget_ms is not None and res.solve_ms > self.cfg.budget_ms:
            res.status = SolveStatus.OVER_BUDGET
        # warm start of the next step: the last good solution (a converged but late one is good)
        runner.prev = res if res.status in (SolveStatus.SUCCESS, SolveStatus.OVER_BUDGET) else None
        return res

    def first_control(self, res: SolveResult) -> np.ndarray:
        """w_0 of a solution, clipped into U (it is inside to the solver's tolerance)."""
        w0 = res.x[self.ocp.idx_w[0]].copy()
        w0[0] = min(max(w0[0], self.inputs.u_min), self.inputs.u_max)
        w0[1] = min(max(w0[1], -self.inputs.r_max), self.inputs.r_max)
        if self.ocp.nu == 3:
            w0[2] = min(max(w0[2], -self.cfg.vt_max_mps), self.cfg.vt_max_mps)
        return w0

    def plan(self, xvec: np.ndarray) -> np.ndarray:
        """Predicted positions (N+1, 2) of a decision vector."""
        return xvec[self.ocp.xy_index]

    def _vdot_of(self, prob: StepProblem, w: np.ndarray) -> float:
        c = prob.contr
        v = c[0] * w[0] + c[1] * w[1] + c[-1]
        if self.ocp.nu == 3:
            v += c[2] * w[2]
        return float(v)

    # -- the step ------------------------------------------------------------------------------
    def step(self, x: OuterInput, u_c_stages: Sequence[float] | None = None) -> OuterOutput:
        """One outer-loop step: solve the OCP and apply its first control, or fall back to the FLC.

        ``u_c_stages`` (optional, N values) replaces the constant ũ_c = ``x.u_c`` over the horizon.
        """
        t_step = time.thread_time()
        numbers = [*np.ravel(x.eta), x.v_r, *x.current, x.gamma, x.u_c, *(u_c_stages or ())]
        if not all(math.isfinite(float(v)) for v in numbers):
            return self._bad_input_step(t_step)
        prob = self.problem(x, u_c_stages)
        self.last_problem = prob
        res = self.run_solver(self.solver, prob, x.current)
        self.last_result = res
        self.steps += 1
        ok = res.status is SolveStatus.SUCCESS
        vt = self.ocp.nu == 3
        if not ok:
            self.failures += 1
        if ok:
            w0 = self.first_control(res)
            slack = max(float(res.x[self.ocp.idx_s][0]), 0.0) if self.ocp.has_slack else 0.0
            plan = self.plan(res.x)
        else:  # SPEC decision: the FLC law saturated to U; the plan shown is that law held
            self.fallbacks += 1
            w0 = np.array([*prob.fallback, *([0.0] if vt else [])])
            slack = 0.0
            plan = self.plan(self.cold_guess(prob, x.current))
        v_mps = float(w0[2]) if vt else 0.0
        if slack > 1e-6:
            self.slack_steps += 1
        tn = float(self.path.tangent_norm(prob.z0[3])) / self._direction(prob.z0[3])  # signed: v is along travel
        gd_nominal = float(self.speed.gamma_dot(self.path, prob.z0[3])) + float(prob.u_c[0])
        vd = self._vdot_of(prob, w0)
        contractive = self.variant is not Controller.MPC
        tel: dict[str, float] = {
            "vdot": vd,  # V̇ of the applied first control
            "vdot_bound": prob.vdot_bound,  # the enforced bound (MPC: what L-MPC would enforce)
            "vdot_ref": prob.vdot_ref,  # (4.21)
            "slack": slack,
            "contractive_active": float(contractive and ok and vd >= prob.vdot_bound + slack - 1e-6),
            "solver_status": float(int(res.status)),
            "iterations": float(res.iterations),
            "solve_ms": res.solve_ms,
            "retried": float(res.retried),
            "fallback": 0.0 if ok else 1.0,
            "fallbacks": float(self.fallbacks),
            "saturated": float(not self.inputs.contains(*prob.u_bar)),  # the reference law ū_d leaves U
            "u_bar": prob.u_bar[0],
            "r_bar": prob.u_bar[1],
            "lyapunov": prob.lyapunov,
            "variant": VARIANT_CODE[self.variant],
            "obstacle_relaxed": float(prob.relaxed),
            "v_gamma": v_mps / tn,  # L-MPC-VT: v_γ [γ-units/s], the change of γ̇ over this step
            "v_target_mps": v_mps,  # … the same as a change of the target's speed along the path [m/s]
            "gamma_dot": gd_nominal + v_mps / tn,  # γ̇ the virtual target moves with over this step
            "cost": res.f if ok else math.nan,
        }
        if self.ocp.n_sep:  # collision avoidance: the largest separation slack [m] and the slots in use
            tel["sep_slack"] = max(float(np.max(res.x[np.concatenate(self.ocp.idx_s_sep)])), 0.0) if ok else 0.0
            tel["sep_slots"] = float(np.count_nonzero(self.sep_params[2::3][: self.ocp.n_sep] > 0))
        if self.shadow is not None:
            sh = self.run_solver(self.shadow, prob, x.current)
            both = ok and sh.status is SolveStatus.SUCCESS
            tel["shadow_solve_ms"] = sh.solve_ms
            tel["shadow_status"] = float(int(sh.status))
            tel["shadow_iterations"] = float(sh.iterations)
            tel["shadow_du"] = float(np.max(np.abs(self.first_control(sh)[:2] - w0[:2]))) if both else math.nan
            tel["shadow_dcost"] = sh.f - res.f if both else math.nan  # > 0: the primary found the lower cost
        tel["step_ms"] = 1e3 * (time.thread_time() - t_step)
        return OuterOutput(u_d=float(w0[0]), r_d=float(w0[1]), telemetry=tel, plan=plan)

    def _bad_input_step(self, t_step: float) -> OuterOutput:
        """A step whose inputs hold NaN or inf: nothing reaches the solver or the FLC formulas; the
        command is u = u_min, r = 0 (stop, for the inner loop's sake), counted as a fallback."""
        self.steps += 1
        self.failures += 1
        self.fallbacks += 1
        self.last_problem, self.last_result = None, None
        nan = math.nan
        tel = {k: nan for k in ("vdot", "vdot_bound", "vdot_ref", "slack", "u_bar", "r_bar", "lyapunov", "cost")}
        tel.update(contractive_active=0.0, solver_status=float(int(SolveStatus.BAD_INPUT)), iterations=0.0,
                   solve_ms=0.0, retried=0.0, fallback=1.0, fallbacks=float(self.fallbacks), saturated=0.0,
                   variant=VARIANT_CODE[self.variant], obstacle_relaxed=0.0, v_gamma=0.0, v_target_mps=0.0,
                   gamma_dot=nan, step_ms=1e3 * (time.thread_time() - t_step))  # fmt: skip
        return OuterOutput(u_d=self.inputs.u_min, r_d=0.0, telemetry=tel, plan=None)

    def reset(self) -> None:
        """Forget the warm starts (e.g. after a jump of the estimate); the detour sides are kept."""
        self.solver.prev = None
        if self.shadow is not None:
            self.shadow.prev = None

