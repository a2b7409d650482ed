"""Sway-aware moving horizon estimator: pose, relative velocities and the current in one MHE.

Where it sits: in the vehicle process, in place of the thesis's MHE (``vehicle/estimation/mhe.py``) *and* its
current observer (``vehicle/estimation/observer.py``) when ``vehicles.<id>.mhe.model = "dynamic"``. Every
``step_s`` it takes the noisy pose z_η, the velocity sample u_M = (u, r) (speed sensors, or the outer
loop's command when the speed sensors are suppressed) and the thrust τ = (τ_u, τ_r) the vehicle's own
inner loop applied over the interval that just ended, and returns η̂, ν̂_r = (û_r, v̂_r, r̂) and
ĉ = (v̂_cx, v̂_cy), which the core hands to the outer loop (``OuterInput.eta``, ``.v_r``, ``.current``).
This is the thesis's future work (§7.2: "an ocean current state observer fully integrated in the
MHE framework", "arrival cost approximations in the MHE"): the thesis's kinematic MHE and separate
observer read Mares' sideslip as current (docs/model.md §MHE). Pure CasADi/numpy: no I/O.

State and model (nominal Table B2/B3 parameters; the plant's (3.18)–(3.26))::

    x = (x, y, ψ, u_r, v_r, r, v_cx, v_cy) ∈ R⁸
    η̇ = J(ψ) (u_r, κ v_r, r) + (v_cx, v_cy, 0)         (3.26); κ = 1, or 0 with plant.sway_kinematics = false
    M ν̇_r + C(ν_r) ν_r + D(ν_r) ν_r = (τ_u, 0, τ_r)     (3.18)–(3.23)
    v̇_c = 0                                            constant current, driven by a random walk

discretised by one explicit Euler step per MHE interval (as the thesis's (4.49); RK4 is an option of
:func:`discrete_model`, measured no more accurate at t_s = 0.1 s and 1.7× the solve time) with τ held
at its interval mean (F below), plus an additive process noise w = (w_u, w_v, w_r, w_cx, w_cy) on
the velocities and the current::

    x(i+1) = F(x(i), τ(i)) + G w(i),   G = [0₃ₓ₅; I₅]

Problem over the window i = k−n … k (n = min(k, N_MHE)), direct multiple shooting::

    min |x(k−n) − x̄|²_{P⁻¹} + Σ_i |z(i) − h(x(i))|²_{R⁻¹} + Σ_i |w(i)|²_{Q_w⁻¹}
    s.t. x(i+1) = F(x(i), τ(i)) + G w(i),    h(x) = (x, y, ψ, u_r, r),  z = (z_η, u_M)

Decisions (docs/decisions.md, "A sway-aware MHE"):

- **Inputs.** τ is known exactly to the vehicle: its inner loop computes it. Where the scenario
  gives the actuator slew/saturation limits the core passes τ through the same limiter before
  averaging it (the vehicle's own actuator, not the true plant's coefficients). With τ the 3-DOF
  model predicts (u_r, v_r, r); no sway measurement exists, so v_r comes from the sway row of the
  dynamics (driven by the predicted u_r and r) corrected by the positions, through w_v. Measured
  speeds (``velocity_input = "measurement"``, scenario 5) are measurements of (u_r, r) with the
  sensors' variances (floored). With ``velocity_input = "command"`` (scenario 4, speed sensors
  suppressed) the commands are **not** used: τ = K_d (u_d − u) + D(u) u_d already carries the
  command into the model, and u_d is a biased "measurement" of the speed — the Munk moment
  (m − Y_v̇ − m + X_u̇) u v of a turning Mares (~4 N m) holds r about 0.07 rad/s off r_d against the
  inner loop's K_d = 50. Measured on the simulated circle of ``tests/test_mhe_nav.py`` (after a hard
  turn, current walk 1e-6 per step): mean current error 0.023 m/s with the commands weighted as in
  ``vehicle/estimation/mhe.py``, 0.010 without; sway bias 0.018 against 0.002 m/s.
- **Current in the state**, a random walk with a small ``current_sigma2`` per step: the current
  changes only slowly, so a transient sideslip (an approach turn at r = 0.5 rad/s) goes to v_r
  (fast, through w_v), not to ĉ — the mechanism that made the thesis's observer lose AUV2.
- **Arrival cost** (``arrival_cost = true``): an extended Kalman filter running N_MHE samples
  behind the window keeps (x̄, P) of the window's first state: measurement update with the sample
  that leaves the window, prediction through F with its τ, P ← A P Aᵀ + G Q_w Gᵀ. Before the window
  is full the prior is the initial one (pose from the first measurement, speeds from the start, the
  current from ``observer.c0_mps``) with wide variances. Without the arrival cost the current rests
  on one window of data (1 s): ``tests/test_mhe_nav.py`` shows the difference.
- **Heading branch**, **variance floor** (of the measurement variances; the process variances are
  used as given) and the timing of u_M are those of ``vehicle/estimation/mhe.py``.
- **Solver**: Gauss-Newton on the condensed window, one step per sample (:class:`RTIWindows`, the
  default with the arrival cost) or iterated to convergence (:class:`GaussNewtonWindow`), or fatrop on
  the structure above (gap rows first); IPOPT as the reference.
  Status checked at every solve; on failure the output is the model's one-step prediction of the
  previous estimate, corrected by nothing (counted in :attr:`failures`), and the next warm start
  restarts from that prediction.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from fleet.model.angles import unwrap_near
from fleet.model.vehicles import HydroParams
from fleet.scenario.estimation import MHEConfig, MHESolver, VelocityInput
from vehicle.solvers import cache as solver_cache
from vehicle.solvers.buffered import Buffered
from vehicle.solvers.options import mhe_plugin, nlpsol_options

NX = 8  # (x, y, ψ, u_r, v_r, r, v_cx, v_cy)
NW = 5  # process noise on (u_r, v_r, r, v_cx, v_cy)
NZ = 5  # measured (x, y, ψ, u_r, r)
NT = 2  # τ = (τ_u, τ_r)
_H_ROWS = (0, 1, 2, 3, 5)  # h(x) = (x, y, ψ, u_r, r)


# --------------------------------------------------------------------------------------------
# The nominal model in CasADi
# --------------------------------------------------------------------------------------------


def model_rhs(params: HydroParams, *, sway_kinematics: bool = True) -> ca.Function:
    """ẋ = f(x, τ) of the 8-state model (module docstring): (3.18)–(3.26) and v̇_c = 0."""
    p = params
    x = ca.SX.sym("x", NX)
    tau = ca.SX.sym("tau", NT)
    psi, u, v, r = x[2], x[3], x[4], x[5]
    kv = 1.0 if sway_kinematics else 0.0
    c, s = ca.cos(psi), ca.sin(psi)
    a, b = p.m - p.Yv_dot, p.m - p.Xu_dot
    # f = τ − C(ν_r) ν_r − D(ν_r) ν_r (3.18), τ = (τ_u, 0, τ_r)
    f0 = tau[0] + a * v * r + (p.Xu + p.Xuu * ca.fabs(u)) * u
    f1 = -b * u * r + (p.Yv + p.Yvv * ca.fabs(v)) * v + (p.Yr + p.Yrr * ca.fabs(r)) * r
    f2 = tau[1] - (a - b) * u * v + (p.Nv + p.Nvv * ca.fabs(v)) * v + (p.Nr + p.Nrr * ca.fabs(r)) * r
    m_mat = np.array([[p.m - p.Xu_dot, 0.0, 0.0], [0.0, p.m - p.Yv_dot, -p.Yr_dot], [0.0, -p.Nv_dot, p.Iz - p.Nr_dot]])
    nu_dot = ca.mtimes(ca.DM(np.linalg.inv(m_mat)), ca.vertcat(f0, f1, f2))
    xdot = ca.vertcat(
        c * u - s * kv * v + x[6],  # η̇ = J(ψ)(u_r, κ v_r, r) + v_c (3.26)
        s * u + c * kv * v + x[7],
        r,
        nu_dot,
        0.0,
        0.0,
    )
    return ca.Function("f_nav", [x, tau], [xdot])


def discrete_model(params: HydroParams, step_s: float, *, sway_kinematics: bool = True,
                   method: str = "euler") -> ca.Function:
    """F(x, τ): one RK4 (or explicit Euler) step of :func:`model_rhs` over ``step_s`` with τ held."""
    f = model_rhs(params, sway_kinematics=sway_kinematics)
    x = ca.SX.sym("x", NX)
    tau = ca.SX.sym("tau", NT)
    h = step_s
    if method == "euler":
        return ca.Function("F_nav", [x, tau], [x + h * f(x, tau)])
    if method == "rk2":
        k1 = f(x, tau)
        return ca.Function("F_nav", [x, tau], [x + h * f(x + 0.5 * h * k1, tau)])
    k1 = f(x, tau)
    k2 = f(x + 0.5 * h * k1, tau)
    k3 = f(x + 0.5 * h * k2, tau)
    k4 = f(x + h * k3, tau)
    return ca.Function("F_nav", [x, tau], [x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])


class ActuatorModel:
    """The vehicle's own model of its actuators: the slew limit then saturation of ``world/plant.py``
    (docs/model.md §plant), per plant substep, from the scenario's ``[vehicles.actuator]``. Gives the mean τ
    applied over a tick, the τ the MHE's model is driven by. (A copy of the world's limiter: the
    vehicle may not import the world; ``tests/test_mhe_nav.py`` checks the two agree.)"""

    def __init__(self, *, tau_u_min_n: float, tau_u_max_n: float, tau_r_max_nm: float,
                 tau_u_rate_n_per_s: float | None, tau_r_rate_nm_per_s: float | None, substep_s: float) -> None:
        self.lo_u, self.hi_u, self.hi_r = tau_u_min_n, tau_u_max_n, tau_r_max_nm
        self.rate_u, self.rate_r, self.h = tau_u_rate_n_per_s, tau_r_rate_nm_per_s, substep_s
        self.tau = (0.0, 0.0)

    @staticmethod
    def _slew(prev: float, cmd: float, rate: float | None, h: float) -> float:
        if rate is None:
            return cmd
        d = rate * h
        return prev + min(max(cmd - prev, -d), d)

    def apply(self, tau_u: float, tau_r: float, duration_s: float) -> np.ndarray:
        """Hold the command for ``duration_s``; the mean applied (τ_u, τ_r) over it."""
        n = max(1, round(duration_s / self.h))
        tu, tr = self.tau
        su = sr = 0.0
        for _ in range(n):
            tu = min(max(self._slew(tu, tau_u, self.rate_u, self.h), self.lo_u), self.hi_u)
            tr = min(max(self._slew(tr, tau_r, self.rate_r, self.h), -self.hi_r), self.hi_r)
            su += tu
            sr += tr
        self.tau = (tu, tr)
        return np.array([su / n, sr / n])


# --------------------------------------------------------------------------------------------
# Window solvers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Window:
    n: int
    solver: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray


def build_window(n: int, f_disc: ca.Function, *, w_z: np.ndarray, w_w: np.ndarray, kind: MHESolver, tol: float,
                 max_iter: int) -> _Window:
    """The NLP for n ≥ 1 intervals. x = [x_0, w_0, x_1, w_1, …, x_n]; p = [z (5×(n+1)), τ (2×n), x̄, P⁻¹]."""
    xs = [ca.SX.sym(f"x_{i}", NX) for i in range(n + 1)]
    ws = [ca.SX.sym(f"w_{i}", NW) for i in range(n)]
    z = ca.SX.sym("z", NZ, n + 1)
    tau = ca.SX.sym("tau", NT, n)
    x_bar = ca.SX.sym("x_bar", NX)
    p_inv = ca.SX.sym("P_inv", NX, NX)
    g_mat = ca.DM(np.vstack([np.zeros((3, NW)), np.eye(NW)]))
    e0 = xs[0] - x_bar
    cost = ca.dot(e0, ca.mtimes(p_inv, e0))  # arrival cost
    dec, gap = [], []
    for i in range(n + 1):
        dec.append(xs[i])
        h = ca.vertcat(*[xs[i][j] for j in _H_ROWS])
        cost += ca.sum1(ca.DM(w_z) * (z[:, i] - h) ** 2)
        if i < n:
            dec.append(ws[i])
            cost += ca.sum1(ca.DM(w_w) * ws[i] ** 2)
            gap.append(xs[i + 1] - f_disc(xs[i], tau[:, i]) - ca.mtimes(g_mat, ws[i]))
    nlp = {"x": ca.vertcat(*dec), "p": ca.vertcat(ca.vec(z), ca.vec(tau), x_bar, ca.vec(p_inv)),
           "f": cost, "g": ca.vertcat(*gap)}
    plugin = mhe_plugin(kind)
    # no inequalities: the barrier is idle, and a small initial μ saves fatrop ~35 % (measured)
    opts = nlpsol_options(plugin, tol=tol, max_iter=max_iter, equality=[True] * (NX * n), fatrop_mu_init=1e-6)
    solver = solver_cache.nlpsol(f"mhe_nav_{kind.name.lower()}_{n}", plugin, nlp, opts)  # compiled C, cached
    zeros = np.zeros(NX * n)
    return _Window(n=n, solver=solver, lbg=zeros, ubg=zeros)


def gauss_newton_step(n: int, f_disc: ca.Function, *, w_z: np.ndarray, w_w: np.ndarray) -> ca.Function:
    """(θ, z, τ, x̄, P⁻¹) ↦ (V(θ), d, λ²): one Gauss-Newton step of the condensed window (see
    :class:`GaussNewtonWindow`), solved as the linear-quadratic smoothing problem it is, by a
    backward Riccati recursion over the stages and a forward pass (8×8 and 5×5 blocks, O(n) work):

        δx(i+1) = A(i) δx(i) + G δw(i),   A(i) = ∂F/∂x at the rollout,
        min |x̃(0) + δx(0) − x̄|²_{P⁻¹} + Σ_i |S δx(i) − ρ(i)|²_{W_z} + Σ_i |w̃(i) + δw(i)|²_{Q_w⁻¹}

    with ρ(i) = z(i) − h(x̃(i)) and S the measured rows. Cost-to-go δxᵀ P(i) δx + 2 q(i)ᵀ δx:
    P(n) = SᵀW_zS, q(n) = −SᵀW_zρ(n); R = Q_w⁻¹ + GᵀP(i+1)G, M = GᵀP(i+1)A(i), b = Gᵀq(i+1) + Q_w⁻¹w̃(i),
    P(i) = SᵀW_zS + AᵀP(i+1)A − MᵀR⁻¹M, q(i) = −SᵀW_zρ(i) + Aᵀq(i+1) − MᵀR⁻¹b, δw(i) = −R⁻¹(M δx(i) + b);
    at the first stage the arrival cost adds P⁻¹ and P⁻¹(x̃(0) − x̄), and δx(0) = −P(0)⁻¹q(0).
    λ² = Σ_i bᵀR⁻¹b + q(0)ᵀP(0)⁻¹q(0), the predicted decrease. MX over small SX functions, so the
    block algebra runs in CasADi's C kernels. The same step as the dense −(JᵀJ + D)⁻¹ g
    (``tests/test_mhe_nav.py`` checks it against that)."""
    nth = NX + NW * n
    rows = [j for j in range(NZ) if w_z[j] > 0]
    sel = np.eye(NX)[[_H_ROWS[j] for j in rows]]  # S
    wz = np.asarray(w_z, float)[rows]
    ww = np.asarray(w_w, float)
    sws = ca.DM(sel.T @ np.diag(wz) @ sel)
    sw = ca.DM(sel.T @ np.diag(wz))  # SᵀW_z
    x, t = ca.SX.sym("x", NX), ca.SX.sym("tau", NT)
    fx = f_disc(x, t)
    f_and_a = ca.Function("F_A", [x, t], [fx, ca.jacobian(fx, x)])
    th, z, tau = ca.MX.sym("theta", nth), ca.MX.sym("z", NZ, n + 1), ca.MX.sym("tau", NT, n)
    x_bar, p_inv = ca.MX.sym("x_bar", NX), ca.MX.sym("P_inv", NX, NX)
    xs, a_mats, ws = [th[:NX]], [], [th[NX + NW * i:NX + NW * (i + 1)] for i in range(n)]
    for i in range(n):
        x_next, a_i = f_and_a(xs[i], tau[:, i])
        xs.append(x_next + ca.vertcat(ca.MX(3, 1), ws[i]))
        a_mats.append(a_i)
    rhos = [z[rows, i] - ca.mtimes(ca.DM(sel), xs[i]) for i in range(n + 1)]
    e0 = xs[0] - x_bar
    pe = ca.mtimes(p_inv, e0)
    v = ca.dot(e0, pe) + sum(ca.dot(wz * r, r) for r in rhos) + sum(ca.dot(ww * w, w) for w in ws)
    p_mat, q = sws, -ca.mtimes(sw, rhos[n])
    gains, lam2 = [None] * n, 0
    for i in range(n - 1, -1, -1):
        pa = ca.mtimes(p_mat, a_mats[i])
        m_i = pa[3:, :]
        r_i = p_mat[3:, 3:] + ca.DM(np.diag(ww))
        b_i = q[3:] + ww * ws[i]
        kk = ca.solve(r_i, ca.horzcat(m_i, b_i), "ldl")  # R⁻¹[M b]
        gains[i] = kk
        lam2 = lam2 + ca.dot(b_i, kk[:, NX])
        p_mat = sws + ca.mtimes(a_mats[i].T, pa) - ca.mtimes(m_i.T, kk[:, :NX])
        p_mat = 0.5 * (p_mat + p_mat.T)
        q = -ca.mtimes(sw, rhos[i]) + ca.mtimes(a_mats[i].T, q) - ca.mtimes(m_i.T, kk[:, NX])
    # (1 + 1e-9) on P(0)'s diagonal (Levenberg-Marquardt's scaling): a near-singular window gets a
    # bounded step, not a failed factorisation; the stationary point (g = 0) is unchanged
    p_mat, q = p_mat + p_inv, q + pe
    p_mat = p_mat + 1e-9 * ca.diag(ca.diag(p_mat))
    dx = -ca.solve(p_mat, q, "ldl")
    lam2 = lam2 - ca.dot(q, dx)
    d, dws = [dx], []
    for i in range(n):
        dw = -(ca.mtimes(gains[i][:, :NX], dx) + gains[i][:, NX])
        dws.append(dw)
        dx = ca.mtimes(a_mats[i], dx) + ca.vertcat(ca.MX(3, 1), dw)
    return ca.Function(f"mhe_nav_gn_{n}", [th, z, tau, x_bar, p_inv], [v, ca.vertcat(d[0], *dws), lam2])


class GaussNewtonWindow:
    """The window's NLP solved by Gauss-Newton on its condensed form (``solver = "gauss-newton"``).

    The NLP above has no inequalities and a least-squares cost, so eliminating the states by the
    rollout x(i+1) = F(x(i), τ(i)) + G w(i) leaves an unconstrained problem in θ = (x_0, w_0 … w_{n−1})
    (8 + 5n unknowns) with the same minimiser:

        min_θ V(θ) = |r(θ)|² + |x_0 − x̄|²_{P⁻¹} + Σ_i |w(i)|²_{Q_w⁻¹},   r = W_z^½ (z(i) − h(x(i; θ)))

    One CasADi function (:func:`gauss_newton_step`, a Riccati recursion) evaluates V, the
    Gauss-Newton step d = −(JᵀJ + blkdiag(P⁻¹, Q_w⁻¹))⁻¹ g (J the rollout's Jacobian, g = ½ ∇V) and the
    Newton decrement λ² = −gᵀd (the model's predicted decrease of V, in the cost's χ² units; λ is the
    step's length in posterior standard deviations: tol = 1e-6 is λ ≤ 1e-3 σ), through a
    ``FunctionBuffer`` into numpy arrays. Converged when λ² ≤ ``tol`` (the step is then taken);
    otherwise a backtracking (Armijo) line search on V takes the step. A warm-started window needs
    two or three evaluations. ``max_iter`` bounds the steps.
    A stationary point of V is a KKT point of the multiple-shooting NLP (same cost, the equalities
    hold by construction), so the estimate is fatrop's/IPOPT's to their tolerances
    (``tests/test_mhe_nav.py``). Status: ``Solve_Succeeded``, ``Maximum_Iterations_Exceeded``,
    ``Not_Descent`` (a singular or indefinite system: the window does not observe the state),
    ``Line_Search_Failed``.
    """

    def __init__(self, n: int, f_disc: ca.Function, *, w_z: np.ndarray, w_w: np.ndarray, tol: float,
                 max_iter: int) -> None:
        self.n, self.tol, self.max_iter = n, tol, max_iter
        nth = NX + NW * n
        th = ca.SX.sym("theta", nth)
        tau = ca.SX.sym("tau", NT, n)
        g_mat = ca.DM(np.vstack([np.zeros((3, NW)), np.eye(NW)]))
        xs = [th[:NX]]
        for i in range(n):
            xs.append(f_disc(xs[i], tau[:, i]) + ca.mtimes(g_mat, th[NX + NW * i:NX + NW * (i + 1)]))
        step = solver_cache.compiled(gauss_newton_step(n, f_disc, w_z=w_z, w_w=w_w))
        rollout = solver_cache.compiled(ca.Function(f"mhe_nav_gn_x_{n}", [th, tau], [ca.horzcat(*xs)]))
        # numpy buffers CasADi reads and writes in place (column-major: the (n + 1, 8) C-order array
        # receives the 8 × (n + 1) states, one per row)
        self._th, self._z, self._tau = np.zeros(nth), np.zeros(NZ * (n + 1)), np.zeros(NT * n)
        self._x_bar, self._p_inv = np.zeros(NX), np.zeros(NX * NX)
        self._v, self._d, self._lam2, self._xs = np.zeros(1), np.zeros(nth), np.zeros(1), np.zeros((n + 1, NX))
        self._step, self._step_eval = step.buffer()
        for i, arr in enumerate((self._th, self._z, self._tau, self._x_bar, self._p_inv)):
            self._step.set_arg(i, memoryview(arr))
        for i, arr in enumerate((self._v, self._d, self._lam2)):
            self._step.set_res(i, memoryview(arr))
        self._roll, self._roll_eval = rollout.buffer()
        self._roll.set_arg(0, memoryview(self._th))
        self._roll.set_arg(1, memoryview(self._tau))
        self._roll.set_res(0, memoryview(self._xs))
        self.iterations = 0

    def _at(self, theta: np.ndarray) -> tuple[float, np.ndarray, float]:
        """V, d and λ² at θ (V = NaN if CasADi reports an error: the caller's non-finite check)."""
        self._th[:] = theta
        self._step_eval()
        if self._step.ret() != 0:
            return math.nan, self._d.copy(), math.nan
        return float(self._v[0]), self._d.copy(), float(self._lam2[0])

    def solve(self, x0: np.ndarray, params: np.ndarray) -> tuple[bool, str, np.ndarray]:
        """Same arguments and result layout as the nlpsol windows: x0 and the result are
        [x_0, w_0, x_1, …, x_n]; ``params`` = [vec z, vec τ, x̄, vec P⁻¹]."""
        nz, nt = NZ * (self.n + 1), NT * self.n
        self._z[:] = params[:nz]
        self._tau[:] = params[nz:nz + nt]
        self._x_bar[:] = params[nz + nt:nz + nt + NX]
        self._p_inv[:] = params[nz + nt + NX:]
        states, noises = _unpack(x0, self.n)
        theta = np.concatenate([states[0], noises.reshape(-1)])
        ok, status, steps = False, "Maximum_Iterations_Exceeded", 0
        v, d, lam2 = self._at(theta)
        while True:
            if not (math.isfinite(v) and math.isfinite(lam2) and lam2 >= 0.0):
                status = "Not_Descent"
                break
            if lam2 <= self.tol:
                theta, ok, status = theta + d, True, "Solve_Succeeded"
                break
            if steps >= self.max_iter:
                break
            t = 1.0
            for _ in range(34):  # t = 1, 1/2, …, 2⁻³³ ≈ 1e-10
                v_new, d_new, lam2_new = self._at(theta + t * d)
                if v_new <= v - 1e-4 * t * lam2:
                    break
                t *= 0.5
            else:
                status = "Line_Search_Failed"
                break
            theta, v, d, lam2, steps = theta + t * d, v_new, d_new, lam2_new, steps + 1
        self.iterations = steps
        self._th[:] = theta
        self._roll_eval()
        out = _pack(self._xs, theta[NX:].reshape(self.n, NW))
        return ok and bool(np.all(np.isfinite(out))), status, out


def rti_window(n: int, f_disc: ca.Function, *, w_z: np.ndarray, w_w: np.ndarray, absorb: bool) -> ca.Function:
    """One sample of the real-time iteration of the window (``solver = "rti"``) as ONE CasADi function:
    with ``absorb`` (the window full and sliding) the arrival cost's EKF first takes the leaving sample
    into the prior (x̄, P) of the window's first state (the measurement update with z_old, the prediction
    through F with τ_old: :meth:`NavMHE._absorb`'s arithmetic), then ONE Gauss-Newton step of the
    condensed window (:func:`gauss_newton_step`) is taken in full from the warm start θ and the states
    are rolled out at θ + d::

        absorb:  (θ, z, τ, x̄, P, z_old, τ_old) ↦ (θ + d, X(θ + d), x̄', P', (λ², Σ))
        else:    (θ, z, τ, x̄, P)               ↦ (θ + d, X(θ + d), x̄,  P,  (λ², Σ))

    X is NX × (n + 1) (the states of the window), λ² the Newton decrement at θ (the decrease the step
    predicts, χ² units), Σ the sum of every output number (not finite if one of them is not). P⁻¹ and the
    EKF's gain are LDLᵀ solves (P and S are symmetric positive definite)."""
    nth = NX + NW * n
    rows = [j for j in range(NZ) if w_z[j] > 0]
    hsel = np.eye(NX)[[_H_ROWS[j] for j in rows]]
    r_cov = ca.DM(np.diag(1.0 / np.asarray(w_z, float)[rows]))
    g_q_g = ca.DM(np.vstack([np.zeros((3, NW)), np.eye(NW)]) @ np.diag(1.0 / np.asarray(w_w, float))
                  @ np.vstack([np.zeros((3, NW)), np.eye(NW)]).T)
    step = gauss_newton_step(n, f_disc, w_z=w_z, w_w=w_w)
    x, t = ca.SX.sym("x", NX), ca.SX.sym("tau", NT)
    fx = f_disc(x, t)
    f_and_a = ca.Function("F_A_ekf", [x, t], [fx, ca.jacobian(fx, x)])
    th, z, tau = ca.MX.sym("theta", nth), ca.MX.sym("z", NZ, n + 1), ca.MX.sym("tau", NT, n)
    x_bar, p_cov = ca.MX.sym("x_bar", NX), ca.MX.sym("P", NX, NX)
    ins = [th, z, tau, x_bar, p_cov]
    if absorb:
        z_old, tau_old = ca.MX.sym("z_old", NZ), ca.MX.sym("tau_old", NT)
        ins += [z_old, tau_old]
        h = ca.DM(hsel)
        hp = ca.mtimes(h, p_cov)
        k_gain = ca.solve(ca.mtimes(hp, h.T) + r_cov, hp, "ldl").T
        m = x_bar + ca.mtimes(k_gain, z_old[rows] - ca.mtimes(h, x_bar))
        p_upd = p_cov - ca.mtimes(k_gain, hp)
        m_next, a_mat = f_and_a(m, tau_old)
        p_next = ca.mtimes(ca.mtimes(a_mat, p_upd), a_mat.T) + g_q_g
        x_bar, p_cov = m_next, 0.5 * (p_next + p_next.T)
    p_inv = ca.solve(p_cov, ca.DM.eye(NX), "ldl")
    _, d, lam2 = step(th, z, tau, x_bar, p_inv)
    th_new = th + d
    g_mat = ca.DM(np.vstack([np.zeros((3, NW)), np.eye(NW)]))
    xs = [th_new[:NX]]
    for i in range(n):
        xs.append(f_disc(xs[i], tau[:, i]) + ca.mtimes(g_mat, th_new[NX + NW * i:NX + NW * (i + 1)]))
    x_mat = ca.horzcat(*xs)
    # one number that is NaN or inf when any output is: the caller's finiteness test in one comparison
    check = lam2 + ca.sum1(th_new) + ca.sum1(ca.vec(x_mat)) + ca.sum1(x_bar) + ca.sum1(ca.vec(p_cov))
    name = f"mhe_nav_rti_{n}" + ("_sliding" if absorb else "")
    return ca.Function(name, ins, [th_new, x_mat, x_bar, p_cov, ca.vertcat(lam2, check)])


class RTIWindows:
    """The real-time iteration of the sway-aware window (``solver = "rti"``): per sample ONE call of
    :func:`rti_window` through a ``FunctionBuffer`` on numpy arrays — the arrival cost's EKF, one full
    Gauss-Newton step from the shifted previous solution, the states at the new point — where
    ``"gauss-newton"`` iterates the step with a line search until λ² ≤ ``tol`` (two or three calls and a
    rollout per sample) and runs the EKF in numpy. The function of the full, sliding window (every sample
    after the first N) is compiled (``vehicle/solvers/cache.py``); those of the growing window (the first
    N samples, one each) are built when first needed and evaluated by CasADi's virtual machine.

    A warm-started window is already near its minimiser: Gauss-Newton contracts the remaining error by
    ~10⁻³ per step on this problem (docs/decisions.md "Gauss-Newton with Riccati steps"), and the next
    sample's step continues from this one's point (the iteration runs over the samples, as the L-MPC's
    real-time iteration runs over its steps). Validated against the converged Gauss-Newton in closed
    loop over 4b and 5 (docs/decisions.md "The sway-aware MHE's default"). A step fails (the estimator's fallback)
    when its numbers are not finite or λ² < 0 (no descent: the window does not observe the state)."""

    def __init__(self, n_max: int, f_disc: ca.Function, *, w_z: np.ndarray, w_w: np.ndarray) -> None:
        self.n_max, self.f, self.w_z, self.w_w = n_max, f_disc, w_z, w_w
        self._calls: dict[tuple[int, bool], tuple[Any, ...]] = {}
        self._call(n_max, True)  # the steady state's function, compiled (built at construction: precompiled)

    def _call(self, n: int, absorb: bool) -> tuple[Any, ...]:
        key = (n, absorb)
        if key not in self._calls:
            fn = rti_window(n, self.f, w_z=self.w_z, w_w=self.w_w, absorb=absorb)
            if key == (self.n_max, True):
                fn = solver_cache.compiled(fn)
            nth = NX + NW * n
            ins = [np.zeros(nth), np.zeros(NZ * (n + 1)), np.zeros(NT * n), np.zeros(NX), np.zeros(NX * NX)]
            if absorb:
                ins += [np.zeros(NZ), np.zeros(NT)]
            outs = [np.zeros(nth), np.zeros((n + 1, NX)), np.zeros(NX), np.zeros((NX, NX)), np.zeros(2)]
            buf, ev = fn.buffer()
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            for i, r in enumerate(outs):
                buf.set_res(i, memoryview(r))  # (n + 1, 8) C-order receives the 8 × (n + 1) column-major states
            self._calls[key] = (buf, ev, ins, outs)
        return self._calls[key]

    def step(self, theta: np.ndarray, z: np.ndarray, tau: np.ndarray, x_bar: np.ndarray, p_cov: np.ndarray,
             z_old: np.ndarray | None = None, tau_old: np.ndarray | None = None) -> tuple[Any, ...]:
        """One sample: ``z`` (n + 1, NZ) and ``tau`` (n, NT) the window's samples (rows in time order),
        (x̄, P) the prior before the leaving sample (``z_old``, ``tau_old``; None while the window grows).
        Returns (ok: every number finite and λ² ≥ 0, θ + d, states (n + 1, NX), x̄', P') — new arrays."""
        buf, ev, ins, outs = self._call(tau.shape[0], z_old is not None)
        ins[0][:] = theta
        ins[1].reshape(z.shape)[:] = z  # (n + 1, NZ) C-order = NZ × (n + 1) column-major
        ins[2].reshape(tau.shape)[:] = tau
        ins[3][:] = x_bar
        ins[4].reshape(p_cov.shape)[:] = p_cov  # symmetric: either order
        if z_old is not None:
            ins[5][:] = z_old
            ins[6][:] = tau_old
        ev()
        th, xs, xb, pc, (lam2, check) = outs
        ok = lam2 >= 0.0 and math.isfinite(check) and buf.ret() == 0
        return ok, th.copy(), xs.copy(), xb.copy(), pc.copy()


def _pack(states: np.ndarray, noises: np.ndarray) -> np.ndarray:
    n = noises.shape[0]
    body = np.hstack([states[:n], noises]).reshape(-1)
    return np.concatenate([body, states[n]])


def _unpack(xv: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    stride = NX + NW
    body = xv[: stride * n].reshape(n, stride)
    return np.vstack([body[:, :NX], xv[stride * n:][None, :]]), body[:, NX:].copy()


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavEstimate:
    """One output: η̂ = (x, y, ψ) [m, m, rad], ν̂_r = (u_r, v_r, r) [m/s, m/s, rad/s], ĉ [m/s] in {I}."""

    eta: np.ndarray
    nu_r: np.ndarray
    current: np.ndarray

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.eta, self.nu_r, self.current])


def nav_weights(cfg: MHEConfig, sigma2_eta, sigma2_nu) -> tuple[np.ndarray, np.ndarray]:
    """(weights of z = (x, y, ψ, u, r), weights of w = (u, v, r, c_x, c_y)), every variance floored;
    the speed rows weigh 0 when u_M is the command."""
    s_z = np.concatenate([np.asarray(sigma2_eta, float), np.asarray(sigma2_nu, float)])
    if s_z.shape != (NZ,) or not np.all(np.isfinite(s_z)) or np.any(s_z < 0):
        raise ValueError(f"measurement variances must be 5 finite numbers >= 0, got {s_z!r}")
    s_w = np.concatenate([np.asarray(cfg.process_sigma2_nu, float), np.asarray(cfg.current_sigma2, float)])
    w_z = 1.0 / np.maximum(s_z, cfg.min_sigma2)
    if cfg.velocity_input is VelocityInput.COMMAND:
        w_z[3:] = 0.0  # commands are not speed measurements here (module docstring)
    return w_z, 1.0 / s_w  # process variances are validated positive, not floored


class NavMHE:
    """``step(z_η, u_M, τ) -> NavEstimate``: the sway-aware MHE of the module docstring.

    Args:
        cfg: the vehicle's ``[vehicles.mhe]`` (``model = "dynamic"``).
        params: the *nominal* hydrodynamic parameters (never the sampled true plant's).
        sigma2_eta, sigma2_nu: sensor variances as for :class:`vehicle.estimation.mhe.MHE`.
        sway_kinematics: the plant key ``plant.sway_kinematics`` (the vehicle models its own physics).
        nu0: (u_r, v_r, r) at the start [m/s, m/s, rad/s]; c0: the prior current [m/s].
        solver: overrides ``cfg.resolved_solver`` (e.g. IPOPT as a shadow in a benchmark).
    Telemetry: :attr:`last_solve_ms` (thread CPU time), :attr:`last_ok`, :attr:`last_status`,
    :attr:`failures`, :attr:`solves`.
    """

    def __init__(self, cfg: MHEConfig, *, params: HydroParams, sigma2_eta, sigma2_nu, sway_kinematics: bool = True,
                 nu0=(0.0, 0.0, 0.0), c0=(0.0, 0.0), solver: MHESolver | None = None,
                 method: str = "euler") -> None:
        cfg.validate()
        self.cfg = cfg
        self.dt_s = cfg.step_s
        self.n_max = cfg.window
        self.kind = solver if solver is not None else cfg.resolved_solver
        self.w_z, self.w_w = nav_weights(cfg, sigma2_eta, sigma2_nu)
        rows = np.flatnonzero(self.w_z > 0)  # the measured rows of h (the EKF's update)
        self._r = np.diag(1.0 / self.w_z[rows])
        self._q = np.diag(1.0 / self.w_w)
        self._g = np.vstack([np.zeros((3, NW)), np.eye(NW)])
        self._rows = rows
        self._hsel = np.eye(NX)[list(_H_ROWS)][rows]
        self.F = discrete_model(params, self.dt_s, sway_kinematics=sway_kinematics, method=method)
        xs, ts = ca.SX.sym("x", NX), ca.SX.sym("t", NT)
        self._jac = ca.Function("A_nav", [xs, ts], [ca.jacobian(self.F(xs, ts), xs)])
        self._F_np, self._jac_np = Buffered(self.F), Buffered(self._jac)  # the same on numpy buffers
        self._rti: RTIWindows | None = None
        if self.kind is MHESolver.RTI:
            self._rti = RTIWindows(self.n_max, self.F, w_z=self.w_z, w_w=self.w_w)
            self._windows: dict[int, Any] = {}
        elif self.kind is MHESolver.GAUSS_NEWTON:
            self._windows = {
                n: GaussNewtonWindow(n, self.F, w_z=self.w_z, w_w=self.w_w, tol=cfg.tol, max_iter=cfg.max_iter)
                for n in range(1, self.n_max + 1)}
        else:
            self._windows = {n: build_window(n, self.F, w_z=self.w_z, w_w=self.w_w, kind=self.kind, tol=cfg.tol,
                                             max_iter=cfg.max_iter) for n in range(1, self.n_max + 1)}
        self._nu0 = np.asarray(nu0, float).reshape(3)
        self._c0 = np.asarray(c0, float).reshape(2)
        self.failures = 0
        self.solves = 0
        self.reset()

    def reset(self) -> None:
        self._z: deque[np.ndarray] = deque(maxlen=self.n_max + 1)
        self._tau: deque[np.ndarray] = deque(maxlen=self.n_max)
        self._guess_x: np.ndarray | None = None
        self._guess_w: np.ndarray | None = None
        self._estimate: np.ndarray | None = None
        self._prior_mean: np.ndarray | None = None
        self._prior_cov: np.ndarray | None = None
        self.last_solve_ms, self.last_status, self.last_ok = 0.0, "", True

    @property
    def estimate(self) -> NavEstimate | None:
        e = self._estimate
        return None if e is None else NavEstimate(e[0:3].copy(), e[3:6].copy(), e[6:8].copy())

    @property
    def arrival_prior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(x̄, P) on the window's first state."""
        if self._prior_mean is None or self._prior_cov is None:
            return None
        return self._prior_mean.copy(), self._prior_cov.copy()

    def predict(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """F(x, τ) in numpy."""
        return self._F_np(x, tau)

    # -- arrival cost -------------------------------------------------------------------------
    def _initial_prior(self, z: np.ndarray) -> None:
        mean = np.concatenate([z[:3], self._nu0, self._c0])
        # pose: from z_0 itself, which also enters the cost (wide, so it is not counted twice);
        # speeds known at the start to ~0.1; the current unknown (0.3 m/s)
        var = np.array([100.0, 100.0, 10.0, 0.01, 0.01, 0.01, 0.09, 0.09])
        self._prior_mean, self._prior_cov = mean, np.diag(var)

    def _absorb(self, z_old: np.ndarray, tau_old: np.ndarray) -> None:
        """EKF: update the prior of the leaving state with its z, predict it to the new first state."""
        assert self._prior_mean is not None and self._prior_cov is not None
        m, p = self._prior_mean, self._prior_cov
        h = self._hsel
        s = h @ p @ h.T + self._r
        k = np.linalg.solve(s, h @ p).T
        innov = z_old[self._rows] - h @ m
        m = m + k @ innov
        p = (np.eye(NX) - k @ h) @ p
        a = self._jac_np(m, tau_old).reshape((NX, NX), order="F")
        m = self.predict(m, tau_old)
        p = a @ p @ a.T + self._g @ self._q @ self._g.T
        self._prior_mean, self._prior_cov = m, 0.5 * (p + p.T)

    # -- one sample ---------------------------------------------------------------------------
    def step(self, z_eta, u_M, tau) -> NavEstimate:
        """One sample: z_η = (x, y, ψ) now, u_M = (u, r) (see ``vehicle/estimation/mhe.py`` for its timing), τ =
        (τ_u [N], τ_r [N m]) applied over the interval that ended now (its mean)."""
        z_eta = np.asarray(z_eta, float).reshape(-1)
        u_m = np.asarray(u_M, float).reshape(-1)
        tau = np.asarray(tau, float).reshape(-1)
        if z_eta.shape != (3,) or u_m.shape != (2,) or tau.shape != (NT,):
            raise ValueError(f"need z_eta (3,), u_M (2,), tau (2,); got {z_eta.shape}, {u_m.shape}, {tau.shape}")
        z = np.concatenate([z_eta, u_m])
        if not (np.isfinite(z).all() and np.isfinite(tau).all()):
            raise ValueError("z_eta, u_M and tau must be finite")
        if self._estimate is None:
            self._initial_prior(z)
            self._z.append(z)
            self._estimate = self._prior_mean.copy()
            self._estimate[3], self._estimate[5] = u_m[0], u_m[1]
            self._guess_x, self._guess_w = self._estimate[None, :].copy(), np.zeros((0, NW))
            self.last_solve_ms, self.last_status, self.last_ok = 0.0, "first-sample", True
            return self.estimate  # type: ignore[return-value]

        x_pred = self.predict(self._estimate, tau)
        z[2] = unwrap_near(z[2], x_pred[2])  # heading branch nearest the prediction
        if self._rti is not None:
            return self._step_rti(z, tau, x_pred)
        if len(self._z) == self.n_max + 1:
            if self.cfg.arrival_cost:
                self._absorb(self._z[0], self._tau[0])
            else:
                self._prior_cov = None  # no prior once the window slides (the thesis's MHE has none)
        self._z.append(z)
        self._tau.append(tau)
        n = len(self._tau)

        assert self._guess_x is not None and self._guess_w is not None
        states = np.vstack([self._guess_x, self.predict(self._guess_x[-1], tau)[None, :]])[-(n + 1):]
        noises = np.vstack([self._guess_w, np.zeros((1, NW))])[-n:]
        if self._prior_cov is not None:
            x_bar, p_inv = self._prior_mean, np.linalg.inv(self._prior_cov)
        else:
            x_bar, p_inv = np.zeros(NX), np.zeros((NX, NX))
        params = np.concatenate([np.concatenate(self._z), np.concatenate(self._tau), x_bar,
                                 p_inv.reshape(-1, order="F")])
        ok, status, xv = self._solve(self._windows[n], _pack(states, noises), params)
        self.solves += 1
        if ok:
            s_opt, w_opt = _unpack(xv, n)
            self._guess_x, self._guess_w = s_opt, w_opt
            self._estimate = s_opt[-1].copy()
        else:  # documented fallback: the model's prediction, and a warm start from it
            self.failures += 1
            self._estimate = x_pred
            self._guess_x = np.vstack([states[:-1], x_pred[None, :]])
            self._guess_w = np.zeros((n, NW))
        self.last_ok, self.last_status = ok, status
        return self.estimate  # type: ignore[return-value]

    def _step_rti(self, z: np.ndarray, tau: np.ndarray, x_pred: np.ndarray) -> NavEstimate:
        """One sample by the real-time iteration (:class:`RTIWindows`): the warm start θ is the previous
        solution's first state and noises, shifted by one sample when the window slides, with a zero
        noise for the new interval; the EKF of the arrival cost and the step are one call."""
        assert self._rti is not None and self._guess_x is not None and self._guess_w is not None
        assert self._prior_mean is not None and self._prior_cov is not None  # "rti" needs the arrival cost
        sliding = len(self._z) == self.n_max + 1
        z_old, tau_old = (self._z[0], self._tau[0]) if sliding else (None, None)
        self._z.append(z)
        self._tau.append(tau)
        n = len(self._tau)
        first = 1 if sliding else 0
        theta = np.concatenate([self._guess_x[first], self._guess_w[first:].reshape(-1), np.zeros(NW)])
        t0 = time.thread_time()
        ok, th, xs, x_bar, p_cov = self._rti.step(theta, np.asarray(self._z), np.asarray(self._tau),
                                                  self._prior_mean, self._prior_cov, z_old, tau_old)
        self.last_solve_ms = (time.thread_time() - t0) * 1e3
        self.solves += 1
        if ok or (np.isfinite(p_cov).all() and np.isfinite(x_bar).all()):  # the prior has taken the sample
            self._prior_mean, self._prior_cov = x_bar, p_cov
        if ok:
            self._guess_x, self._guess_w = xs, th[NX:].reshape(n, NW)
            self._estimate = xs[-1].copy()
        else:  # documented fallback: the model's prediction, and a warm start from it
            self.failures += 1
            self._estimate = x_pred
            self._guess_x = np.vstack([self._guess_x, x_pred[None, :]])[-(n + 1):]
            self._guess_w = np.zeros((n, NW))
        self.last_ok, self.last_status = ok, "RTI_Step" if ok else "Not_Descent"
        return self.estimate  # type: ignore[return-value]

    def _solve(self, w: _Window | GaussNewtonWindow, x0: np.ndarray,
               params: np.ndarray) -> tuple[bool, str, np.ndarray]:
        t0 = time.thread_time()
        if isinstance(w, GaussNewtonWindow):
            ok, status, xv = w.solve(x0, params)
            self.last_solve_ms = (time.thread_time() - t0) * 1e3
            return ok, status, xv
        try:
            sol = w.solver(x0=x0, p=params, lbg=w.lbg, ubg=w.ubg)
        except RuntimeError as exc:
            self.last_solve_ms = (time.thread_time() - t0) * 1e3
            return False, f"error: {exc}", x0
        self.last_solve_ms = (time.thread_time() - t0) * 1e3
        st = w.solver.stats()
        xv = np.asarray(sol["x"], dtype=float).reshape(-1)
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(xv)))
        return ok, str(st.get("return_status", "")), xv
