"""Moving horizon estimator of pose and speeds (thesis §4.3, (4.44)–(4.51); docs/model.md §MHE).

Where it sits: in the vehicle process, between the sensors and the rest of the vehicle. Every
``step_s`` the world's noisy z_η = (x, y, ψ) arrives; :meth:`MHE.step` turns it, together with the
velocity sample u_M = (u_r, r) (the speed sensors z_ν, or the outer loop's command u_d when the speed
sensors are suppressed, thesis Fig. 6-1) and the current estimate v̂_c of the ocean current observer
(``vehicle/estimation/observer.py``), into the estimate (x̂, ŷ, ψ̂, û, r̂) at the newest sample. That estimate
feeds the current observer and the outer loop (FLC / L-MPC). Pure CasADi/numpy: no I/O, no clock
other than the CPU-time telemetry.

The optimisation problem (4.48)–(4.51), solved at every sample k over the window i = k−n … k with
n = min(k, N_MHE) (a growing window until N_MHE + 1 samples have arrived)::

    min  Σ_{i=k−n}^{k} |z_M(i) − η(i)|²_{Q*⁻¹} + Σ_{i=k−n}^{k−1} |u_M(i) − ν(i)|²_{R*⁻¹}  [+ arrival cost]
    s.t. η(i+1) = η(i) + t_s (u cos ψ + v̂_cx, u sin ψ + v̂_cy, r)(i)     (4.49), Euler, no sway (4.24)
         η(i) ∈ X (4.50): R² × R, or the box ``position_box_m``;  ν(i) = (u, r) ∈ U (4.51)

with Q* = diag(σ_x², σ_y², σ_ψ²) (4.45) and R* = diag(σ_u², σ_r²) (4.47). Decision variables are
η(k−n … k) and ν(k−n … k−1) (direct multiple shooting, dynamics as equality constraints). The
current v̂_c is a parameter: the observer's newest estimate, used for the whole window.

Conventions and decisions:

- **Timing of u_M.** The ``u_M`` handed to :meth:`MHE.step` together with z_η(k) is the velocity
  over the interval that *ended* at this sample, i.e. ν_M(k−1) of (4.48), paired with the Euler
  step from k−1 to k. For commands that is exactly the u_d held since the previous sample (pass the
  command in force *before* the outer loop updates it at this instant). For speed measurements, pass
  the newest sample (a backward rectangle, error O(u̇ t_s)) or the previous one. The u_M given with
  the very first sample is only used for the first output's speeds.
- **Output.** η̂(k) and ν̂(k−1) (the estimate of the speeds over the last interval; the window has
  no ν(k)). With one sample only: z_η(k) itself and u_M saturated to U. ψ̂ is continuous (never
  wrapped); wrap it where a wrapped angle is needed.
- **Heading branch.** A measured ψ may be wrapped to (−π, π] while the estimate is continuous. Each
  new z_ψ is moved by a multiple of 2π to the branch nearest the predicted heading ψ̂(k−1) + t_s r_M
  (:func:`fleet.model.angles.unwrap_near`), so the window never sees a 2π jump and the cost is the
  plain quadratic.
- **Zero variances** (a zero variance means the channel is trusted exactly). Every variance is floored
  at ``min_sigma2`` (default 1e-6), i.e. a zero-variance channel gets the large finite weight
  1/min_sigma2 = 1e6 instead of being fixed. A finite weight keeps the NLP well posed when a "trusted"
  sample lies outside U or X (e.g. a speed measurement 1.5 + ε) or disagrees with the no-sway model,
  and keeps one solver structure for every channel set-up. The price is a residual of about (competing
  weight / 1e6) × disagreement: e.g. 5e-4 rad on exact poses fed with speeds of 0.1 m/s noise.
- **Command channel weight.** Table B1 prints R* = 0. Read like its Q* (whose diag(100, 100, 1000)
  are the weights Q*⁻¹ of σ² = 0.01, 0.01, 0.001), that is a *zero weight*: the speeds would be free
  in U and the commands unused;
  read as a covariance it is an *infinite* weight, and the MHE would integrate the commands open loop
  (only the window's first pose would be estimated), blind to the inner loop's lag and to any
  current-estimate error. Neither is sensible. A command is not a measurement of the speed; its
  "noise" is the inner loop's tracking error ν − u_d. The surge command is smooth and tracked with a
  time constant (m − X_u̇)/K_d ≈ 0.67 s (Mares, K_d = 50): σ_u,cmd = 0.1 m/s. The yaw-rate command
  of a loop fed by noisy estimates jumps at every step (the FLC's ∂r_d/∂e₂ = k₂/|δ| ≈ 1.2 rad/s per
  metre), saturates at ±0.5 rad/s and is tracked with (I_z − N_ṙ)/K_d ≈ 0.22 s: σ_r,cmd = 0.32 rad/s.
  So ``command_sigma2_nu`` = (0.01 (m/s)², 0.1 (rad/s)²), i.e. weights (100, 10), whatever the
  sensor variances say. Measured on a closed-loop Mares circle (FLC on the estimates, 0.2 m/s
  current, t_s = 0.1 s, N = 10, ``bench/bench_mhe_core.py --accuracy``): the position RMSE is
  insensitive to σ_u,cmd between 0.03 and 0.3 m/s; the heading RMSE is 0.48×, 0.46×, 0.43×, 0.59×
  the raw one for σ_r,cmd = 0.016, 0.1, 0.32, 1 rad/s. With ``velocity_input = "measurement"`` R*
  is the speed sensors' variance from the scenario (floored as above).
- **Arrival cost** (optional, ``arrival_cost = true``; the thesis has none). Once the window is
  full, the information of the samples that leave it is kept in a prior |η(k−N) − η̄|²_{P⁻¹} on the
  window's first state, with (η̄, P) from an extended Kalman filter that runs N_MHE samples behind
  (update with the leaving z_M, prediction with the leaving u_M through (4.49), model-error
  covariance ``arrival_process_sigma2`` added per step). The same z is therefore never counted
  twice; for a linear model this makes the MHE the full-information (Kalman) estimate.
  Measured (same closed loop, observer K_c = 0.25): position RMSE −15 … −30 % (e.g. 0.28 → 0.22×
  raw with commands, 0.34 → 0.28× with noisy speed measurements, t_s = 0.1 s, N = 10), heading
  −3 … −19 %; up to +0.15 ms per solve. Off by default (the thesis has none).
- **Failures.** The solver's status is checked at every solve. On failure (or a non-finite result,
  or a CasADi error) the step returns the newest measurement (z_η(k) on the unwrapped branch, u_M
  saturated to U), counts it in :attr:`MHE.failures`, and restarts the next warm start from the
  data. Never a garbage iterate.
- **Wiring** in the vehicle process, once per MHE sample::

      u_M = select_velocity(cfg.velocity_input, z_nu=z_nu, u_d=u_d_held)   # (u_r, r)
      est = mhe.step(z_eta, u_M, c_hat)                                      # (x, y, ψ, u, r)
      c_hat = observer.step(z_eta[:2], est[2], u_M[0], cfg.step_s)           # v̂_c for the next one

  The observer takes the *measured* position by default: feeding it the MHE's output, which was
  computed with v̂_c, closes an unstable estimator loop (``vehicle/estimation/observer.py``).

- **Solvers.** One solver per window length 1 … N_MHE, all built at construction (nothing is built
  in the loop), SX-expanded. ``fatrop`` (default) or ``sqpmethod`` + ``qrqp``; IPOPT as the
  reference. Warm start: the previous solution shifted by one sample, the new sample's pose
  predicted by (4.49) (primal only; fatrop cannot warm-start multipliers).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import casadi as ca
import numpy as np

from fleet.model.angles import unwrap_near
from fleet.scenario.estimation import MHEConfig, MHESolver, VelocityInput
from vehicle.control.flc import InputSet
from vehicle.solvers import cache as solver_cache
from vehicle.solvers.options import mhe_plugin, nlpsol_options

_NX = 3  # η = (x, y, ψ)
_NU = 2  # ν = (u, r)


# --------------------------------------------------------------------------------------------
# Weights, model
# --------------------------------------------------------------------------------------------


def mhe_weights(
    cfg: MHEConfig, sigma2_eta: tuple[float, float, float], sigma2_nu: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Diagonals of Q*⁻¹ (4.45) and R*⁻¹ (4.47) after the decisions of the module docstring.

    ``sigma2_eta`` [m², m², rad²] are the position/heading sensor variances; ``sigma2_nu``
    [(m/s)², (rad/s)²] the speed sensors'. The command channel ignores ``sigma2_nu`` and uses
    ``cfg.command_sigma2_nu``. Every variance is floored at ``cfg.min_sigma2``.
    """
    s_eta = np.asarray(sigma2_eta, dtype=float)
    if s_eta.shape != (3,) or not np.all(np.isfinite(s_eta)) or np.any(s_eta < 0):
        raise ValueError(f"sigma2_eta must be 3 finite variances >= 0, got {sigma2_eta!r}")
    if cfg.velocity_input is VelocityInput.COMMAND:
        s_nu = np.asarray(cfg.command_sigma2_nu, dtype=float)
    elif cfg.velocity_input is VelocityInput.MEASUREMENT:
        s_nu = np.asarray(sigma2_nu, dtype=float)
    else:  # pragma: no cover - an Enum member without a rule is a bug here
        raise ValueError(f"no weight rule for velocity_input {cfg.velocity_input!r}")
    if s_nu.shape != (2,) or not np.all(np.isfinite(s_nu)) or np.any(s_nu < 0):
        raise ValueError(f"sigma2_nu must be 2 finite variances >= 0, got {sigma2_nu!r}")
    return 1.0 / np.maximum(s_eta, cfg.min_sigma2), 1.0 / np.maximum(s_nu, cfg.min_sigma2)


def select_velocity(source: VelocityInput, *, z_nu: np.ndarray, u_d: np.ndarray) -> np.ndarray:
    """u_M = (u_r [m/s], r [rad/s]) from the speed sensors or the held command (scenario 4 suppresses the
    speed sensors: the outer loop's command u_d stands in)."""
    if source is VelocityInput.MEASUREMENT:
        return np.array(z_nu, dtype=float).reshape(2)
    if source is VelocityInput.COMMAND:
        return np.array(u_d, dtype=float).reshape(2)
    raise ValueError(f"unknown velocity input {source!r}")  # pragma: no cover


def euler_step(eta: np.ndarray, nu: np.ndarray, current_xy: np.ndarray, dt_s: float) -> np.ndarray:
    """(4.49) in numpy: η⁺ = η + t_s (u cos ψ + v̂_cx, u sin ψ + v̂_cy, r)."""
    c, s = math.cos(eta[2]), math.sin(eta[2])
    return eta + dt_s * np.array([nu[0] * c + current_xy[0], nu[0] * s + current_xy[1], nu[1]])


def _euler_jacobians(eta: np.ndarray, nu: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂η⁺/∂η, B = ∂η⁺/∂ν of (4.49)."""
    c, s = math.cos(eta[2]), math.sin(eta[2])
    a = np.eye(3)
    a[0, 2] = -dt_s * nu[0] * s
    a[1, 2] = dt_s * nu[0] * c
    b = dt_s * np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])
    return a, b


# --------------------------------------------------------------------------------------------
# One window length: the NLP and its solver
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _WindowSolver:
    """The NLP for a window of n intervals (n + 1 poses), built once.

    Layout (fatrop's multiple-shooting order): x = [η_0, ν_0, η_1, ν_1, …, ν_{n−1}, η_n];
    p = [z_0 … z_n, u_M,0 … u_M,n−1, v̂_c, η̄, vec(P⁻¹)].
    """

    n: int
    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


def build_window_solver(
    n: int,
    *,
    step_s: float,
    w_eta: np.ndarray,
    w_nu: np.ndarray,
    inputs: InputSet,
    kind: MHESolver,
    tol: float,
    max_iter: int,
    position_box_m: tuple[float, float, float, float] | None = None,
) -> _WindowSolver:
    """The OCP (4.48)–(4.51) for n ≥ 1 intervals as a CasADi nlpsol (see :class:`_WindowSolver`)."""
    if n < 1:
        raise ValueError(f"a window solver needs n >= 1 intervals, got {n}")
    eta_k = ca.SX.sym("eta", _NX)
    nu_k = ca.SX.sym("nu", _NU)
    c_sym = ca.SX.sym("c", 2)
    psi = eta_k[2]
    f_euler = ca.Function(  # (4.49): Euler, no sway, current added (4.24)
        "f_euler",
        [eta_k, nu_k, c_sym],
        [eta_k + step_s * ca.vertcat(nu_k[0] * ca.cos(psi) + c_sym[0], nu_k[0] * ca.sin(psi) + c_sym[1], nu_k[1])],
    )

    etas = [ca.SX.sym(f"eta_{i}", _NX) for i in range(n + 1)]
    nus = [ca.SX.sym(f"nu_{i}", _NU) for i in range(n)]
    z = ca.SX.sym("z", _NX, n + 1)
    u_m = ca.SX.sym("u_M", _NU, n)
    c = ca.SX.sym("c_hat", 2)
    eta_bar = ca.SX.sym("eta_bar", _NX)
    p_inv = ca.SX.sym("P_inv", _NX, _NX)
    q_w = ca.DM(w_eta)
    r_w = ca.DM(w_nu)

    dec: list[ca.SX] = []
    gap: list[ca.SX] = []
    e0 = etas[0] - eta_bar
    cost = ca.dot(e0, ca.mtimes(p_inv, e0))  # arrival cost (P⁻¹ = 0 when off)
    for i in range(n + 1):
        dec.append(etas[i])
        ez = z[:, i] - etas[i]
        cost += ca.sum1(q_w * ez**2)  # |z_M(i) − η(i)|²_{Q*⁻¹} (4.48)
        if i < n:
            dec.append(nus[i])
            eu = u_m[:, i] - nus[i]
            cost += ca.sum1(r_w * eu**2)  # |u_M(i) − ν(i)|²_{R*⁻¹} (4.48)
            gap.append(etas[i + 1] - f_euler(etas[i], nus[i], c))  # (4.49), gap-closing row first
    nlp = {
        "x": ca.vertcat(*dec),
        "p": ca.vertcat(ca.vec(z), ca.vec(u_m), c, eta_bar, ca.vec(p_inv)),
        "f": cost,
        "g": ca.vertcat(*gap),
    }
    plugin = mhe_plugin(kind)
    opts = nlpsol_options(plugin, tol=tol, max_iter=max_iter, equality=[True] * (_NX * n))
    solver = solver_cache.nlpsol(f"mhe_{kind.name.lower()}_{n}", plugin, nlp, opts)  # compiled C, cached

    if position_box_m is None:
        eta_lo = [-math.inf, -math.inf, -math.inf]
        eta_hi = [math.inf, math.inf, math.inf]
    else:
        x_min, x_max, y_min, y_max = position_box_m
        eta_lo, eta_hi = [x_min, y_min, -math.inf], [x_max, y_max, math.inf]
    nu_lo = [inputs.u_min, -inputs.r_max]  # U (4.51), Table 6-2
    nu_hi = [inputs.u_max, inputs.r_max]
    lbx = np.array(eta_lo + (nu_lo + eta_lo) * n)
    ubx = np.array(eta_hi + (nu_hi + eta_hi) * n)
    zeros = np.zeros(_NX * n)
    return _WindowSolver(n=n, solver=solver, lbx=lbx, ubx=ubx, lbg=zeros, ubg=zeros)


def _pack(states: np.ndarray, nus: np.ndarray) -> np.ndarray:
    """[η_0, ν_0, …, η_n] from states (n+1, 3) and speeds (n, 2)."""
    n = nus.shape[0]
    stride = _NX + _NU
    out = np.empty(stride * n + _NX)
    for i in range(n):
        out[stride * i : stride * i + _NX] = states[i]
        out[stride * i + _NX : stride * (i + 1)] = nus[i]
    out[stride * n :] = states[n]
    return out


def _unpack(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`_pack`."""
    stride = _NX + _NU
    body = x[: stride * n].reshape(n, stride)
    states = np.vstack([body[:, :_NX], x[stride * n :][None, :]])
    return states, body[:, _NX:].copy()


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------


class MHE:
    """Moving horizon estimator (4.48)–(4.51): ``step(z_η, u_M, v̂_c) -> (x̂, ŷ, ψ̂, û, r̂)``.

    Build once per vehicle (all solvers are built here); call :meth:`step` once per MHE sample
    (every ``cfg.step_s``). Telemetry after each step: :attr:`last_solve_ms` (CPU time of the
    solver call, ``time.thread_time``), :attr:`last_status` (the solver's return status, or
    ``"first-sample"``), :attr:`last_ok`, :attr:`failures`, :attr:`solves`, :attr:`window_len` (n).

    Args:
        cfg: the scenario's ``[vehicles.mhe]`` section.
        sigma2_eta: (σ_x² [m²], σ_y² [m²], σ_ψ² [rad²]) of the position/heading sensor (4.45).
        sigma2_nu: (σ_u² [(m/s)²], σ_r² [(rad/s)²]) of the speed sensors (4.47); unused when
            ``cfg.velocity_input`` is ``"command"`` (see the module docstring).
        inputs: the input set U (4.51), Table 6-2.
        solver: overrides ``cfg.resolved_solver`` (e.g. IPOPT as the reference in a comparison).
    """

    def __init__(
        self,
        cfg: MHEConfig,
        *,
        sigma2_eta: tuple[float, float, float],
        sigma2_nu: tuple[float, float],
        inputs: InputSet | None = None,
        solver: MHESolver | None = None,
    ) -> None:
        cfg.validate()
        self.cfg = cfg
        self.inputs = inputs if inputs is not None else InputSet()
        self.kind = solver if solver is not None else cfg.resolved_solver
        self.n_max = cfg.window
        self.dt_s = cfg.step_s
        self.w_eta, self.w_nu = mhe_weights(cfg, sigma2_eta, sigma2_nu)
        self._r_star = np.diag(1.0 / self.w_nu)  # R* after the floor / command rule
        self._q_star = np.diag(1.0 / self.w_eta)  # Q* after the floor
        self._q_proc = np.diag(np.asarray(cfg.arrival_process_sigma2, dtype=float))
        self._solvers = {
            n: build_window_solver(
                n,
                step_s=self.dt_s,
                w_eta=self.w_eta,
                w_nu=self.w_nu,
                inputs=self.inputs,
                kind=self.kind,
                tol=cfg.tol,
                max_iter=cfg.max_iter,
                position_box_m=cfg.position_box_m,
            )
            for n in range(1, self.n_max + 1)
        }
        self.failures = 0
        self.solves = 0
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all samples (the solvers are kept); counters are kept too."""
        self._z: deque[np.ndarray] = deque(maxlen=self.n_max + 1)  # z_M(k−n … k), ψ unwrapped
        self._u: deque[np.ndarray] = deque(maxlen=self.n_max)  # u_M(k−n … k−1)
        self._guess_states: np.ndarray | None = None  # previous solution (n+1, 3)
        self._guess_nus: np.ndarray | None = None  # (n, 2)
        self._estimate: np.ndarray | None = None
        self._ekf_mean: np.ndarray | None = None  # arrival-cost prior on the window's first η
        self._ekf_cov: np.ndarray | None = None
        self.last_solve_ms = 0.0
        self.last_status = ""
        self.last_ok = True
        self.window_len = 0

    @property
    def estimate(self) -> np.ndarray | None:
        """The newest output (x̂, ŷ, ψ̂, û, r̂), or None before the first step."""
        return None if self._estimate is None else self._estimate.copy()

    @property
    def arrival_prior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(η̄, P) of the arrival cost in use, or None (off, or window not yet shifted)."""
        if self._ekf_mean is None or self._ekf_cov is None:
            return None
        return self._ekf_mean.copy(), self._ekf_cov.copy()

    def _saturate(self, nu: np.ndarray) -> np.ndarray:
        """u_M saturated to U (4.51)."""
        return np.array(self.inputs.saturate(float(nu[0]), float(nu[1])))

    # -- arrival cost: the lagged EKF ---------------------------------------------------------
    def _ekf_absorb(self, z_old: np.ndarray, u_old: np.ndarray, current: np.ndarray) -> None:
        """Fold the sample leaving the window (z_M(k−N−1), u_M(k−N−1)) into the prior on η(k−N)."""
        if self._ekf_mean is None or self._ekf_cov is None:
            mean, cov = z_old.copy(), self._q_star.copy()  # no prior before the first sample
        else:
            cov_prior = self._ekf_cov
            gain = cov_prior @ np.linalg.inv(cov_prior + self._q_star)  # measurement update
            mean = self._ekf_mean + gain @ (z_old - self._ekf_mean)
            cov = (np.eye(_NX) - gain) @ cov_prior
        nu = self._saturate(u_old)
        a, b = _euler_jacobians(mean, nu, self.dt_s)  # prediction through (4.49)
        self._ekf_mean = euler_step(mean, nu, current, self.dt_s)
        cov = a @ cov @ a.T + b @ self._r_star @ b.T + self._q_proc
        self._ekf_cov = 0.5 * (cov + cov.T)

    # -- one sample ---------------------------------------------------------------------------
    def step(
        self,
        z_eta: np.ndarray,
        u_M: np.ndarray,
        current_xy: tuple[float, float] | np.ndarray = (0.0, 0.0),
    ) -> np.ndarray:
        """One MHE sample: the estimate (x̂ [m], ŷ [m], ψ̂ [rad], û [m/s], r̂ [rad/s]) at this sample.

        ``z_eta`` = (x, y, ψ) measured now (ψ on any branch); ``u_M`` = (u_r, r) over the interval
        that ended now (see the module docstring); ``current_xy`` = v̂_c [m/s] in {I}.
        """
        z = np.array(z_eta, dtype=float).reshape(-1)
        u_m = np.array(u_M, dtype=float).reshape(-1)
        c = np.array(current_xy, dtype=float).reshape(-1)
        if z.shape != (3,) or not np.all(np.isfinite(z)):
            raise ValueError(f"z_eta must be 3 finite numbers (x, y, psi), got {z_eta!r}")
        if u_m.shape != (2,) or not np.all(np.isfinite(u_m)):
            raise ValueError(f"u_M must be 2 finite numbers (u, r), got {u_M!r}")
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"current_xy must be 2 finite numbers, got {current_xy!r}")

        if self._estimate is None:  # first sample: nothing to filter yet
            self._z.append(z)
            self._guess_states = z[None, :].copy()
            self._guess_nus = np.zeros((0, _NU))
            self._estimate = np.concatenate([z, self._saturate(u_m)])
            self.last_solve_ms, self.last_status, self.last_ok, self.window_len = 0.0, "first-sample", True, 0
            return self._estimate.copy()

        # Heading branch: nearest to the predicted ψ̂(k−1) + t_s r_M.
        z[2] = unwrap_near(z[2], float(self._estimate[2]) + self.dt_s * float(u_m[1]))
        full = len(self._z) == self.n_max + 1
        if full and self.cfg.arrival_cost:
            self._ekf_absorb(self._z[0], self._u[0], c)
        self._z.append(z)
        self._u.append(u_m)
        n = len(self._u)
        self.window_len = n

        # Warm start: the previous solution shifted, the new pose predicted by (4.49).
        prev_states, prev_nus = self._guess_states, self._guess_nus
        assert prev_states is not None and prev_nus is not None
        nu_new = self._saturate(u_m)
        eta_new = euler_step(prev_states[-1], nu_new, c, self.dt_s)
        states = np.vstack([prev_states, eta_new[None, :]])[-(n + 1) :]
        nus = np.vstack([prev_nus, nu_new[None, :]])[-n:]
        x0 = _pack(states, nus)

        use_arrival = self.cfg.arrival_cost and self._ekf_mean is not None and n == self.n_max
        if use_arrival:
            assert self._ekf_mean is not None and self._ekf_cov is not None
            eta_bar, p_inv = self._ekf_mean, np.linalg.inv(self._ekf_cov)
        else:
            eta_bar, p_inv = np.zeros(3), np.zeros((3, 3))
        params = np.concatenate(
            [np.concatenate(self._z), np.concatenate(self._u), c, eta_bar, p_inv.reshape(-1, order="F")]
        )

        ws = self._solvers[n]
        ok, status, x_opt = self._solve(ws, x0, params)
        self.solves += 1
        if ok:
            s_opt, u_opt = _unpack(x_opt, n)
            self._guess_states, self._guess_nus = s_opt, u_opt
            self._estimate = np.concatenate([s_opt[-1], u_opt[-1]])
        else:  # documented fallback: the newest measurement, and restart the warm start from data
            self.failures += 1
            self._guess_states = np.vstack(list(self._z))
            self._guess_nus = np.vstack([self._saturate(u) for u in self._u])
            self._estimate = np.concatenate([z, nu_new])
        self.last_ok, self.last_status = ok, status
        return self._estimate.copy()

    def _solve(self, ws: _WindowSolver, x0: np.ndarray, params: np.ndarray) -> tuple[bool, str, np.ndarray]:
        """Call the solver; (success, return status, x*). CPU time goes to :attr:`last_solve_ms`."""
        t0 = time.thread_time()
        try:
            sol = ws.solver(x0=x0, p=params, lbx=ws.lbx, ubx=ws.ubx, lbg=ws.lbg, ubg=ws.ubg)
        except RuntimeError as exc:  # CasADi raises on evaluation errors
            self.last_solve_ms = (time.thread_time() - t0) * 1e3
            return False, f"error: {exc}", x0
        self.last_solve_ms = (time.thread_time() - t0) * 1e3
        stats = ws.solver.stats()
        x_opt = np.asarray(sol["x"], dtype=float).reshape(-1)
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(x_opt)))
        return ok, str(stats.get("return_status", "")), x_opt
