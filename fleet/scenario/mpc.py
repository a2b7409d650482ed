"""Scenario section ``[vehicles.mpc]``: the receding-horizon outer loop (docs/model.md#mpc-and-l-mpc, Tables B1, 6-3).

Read by the vehicle process's MPC/L-MPC builder (``vehicle/control/mpc.py``); validated by the launcher.
The control step t_s is not here: it is ``time.control_step_s`` of the scenario (Table 6-3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.scenario.schema import FieldError

# NLP solvers the builder knows (``vehicle.control.mpc.make_runner`` maps them to CasADi plugins and options);
# "rti" is the real-time iteration of vehicle/control/rti.py (one Gauss-Newton QP per step, not converged)
SOLVER_NAMES: tuple[str, ...] = ("fatrop", "ipopt", "sqpmethod", "rti")
# the outer loops (``controller``) whose OCP the real-time iteration is the default solver of, with the
# kinematic prediction model and without separation rows; fatrop everywhere else: those that passed every
# check against fatrop (docs/decisions.md, "The outer loop's default solver")
RTI_CONTROLLERS: tuple[str, ...] = ("mpc", "lmpc", "lmpc-vt")
# the CPU cap of one NLP solve when ``solve_cap_ms`` is unset [ms] (the RTI's default: none, see cap_ms)
NLP_SOLVE_CAP_MS = 2000.0
# prediction models: the thesis's (4.24) without sway, with the estimated sway v̂_r held, or with v
# a fifth state from v̂_r, propagated by the nominal sway row of the 3-DOF model
MODEL_NAMES: tuple[str, ...] = ("kinematic", "sway", "sway-model")
# sizes beyond which a run would never progress (docs/reliability.md): N = 200 is 40 s of look-ahead
# at t_s = 0.2 s, 20× Table 6-3's; an iteration cap beyond 10 000 is no cap
MAX_HORIZON = 200
MAX_ITER = 10_000
# initial guesses: "warm" the shifted previous solution only (the cold guess on the first step);
# "multistart" also a pursuit rollout, the lower-cost solution wins; "auto" multistart for plain MPC
GUESS_NAMES: tuple[str, ...] = ("auto", "warm", "multistart")


@dataclass(frozen=True)
class MPCConfig:
    """Weights, constraints and numerics of the MPC / L-MPC OCP (4.30)–(4.37).

    Defaults: Table B1 for Q, R; Table 6-3 for N. Choices where the thesis is silent:
    ``vehicle_radius_m`` 0.5 m (half a Medusa hull length of ~1 m) and ``obstacle_margin_m``
    0.5 m (absorbs the sway and the Euler error of the prediction model against the 3-DOF plant);
    a predicted position must keep (x − c_x)² + (y − c_y)² ≥ (radius + vehicle_radius_m +
    obstacle_margin_m)². ``slack_weight`` ρ = 1e5 of the exact penalty ρ·s + s² on the
    contractive constraint (docs/model.md#mpc-and-l-mpc).
    """

    horizon: int = 10  # N (Table 6-3)
    q: tuple[float, float, float] = (2.0, 2.0, 0.1)  # Q on (x, y, ψ) (Table B1)
    r: tuple[float, float] = (1.0, 0.5)  # R on (u, r) (Table B1)
    solver: str | None = None  # one of SOLVER_NAMES ("ipopt" is the thesis's reference); unset: resolved_solver
    obstacle_margin_m: float = 0.5  # extra clearance beyond the vehicle radius [m]
    vehicle_radius_m: float = 0.5  # radius of the circle enclosing the hull [m]
    slack_weight: float = 1e5  # ρ of the contractive constraint's slack penalty ρ·s + s²
    # CPU-time budget of one solve [ms]; an overrun falls back to the FLC. Off by default: a budget
    # in time makes the run depend on the machine's speed and load (the trace would no longer be
    # reproducible); max_iter is the deterministic budget. Set it for real-time experiments.
    budget_ms: float | None = None
    tol: float = 1e-6  # NLP tolerance, the same for every solver (fatrop fails at 1e-8)
    max_iter: int = 100  # iteration cap of the NLP solver (tiny values force failures in tests)
    retry_cold: bool = True  # a failed warm-started solve is repeated once from the cold guess (in budget)
    vt_max_mps: float = 1.0  # L-MPC-VT: |v_γ|·|∂p/∂γ| ≤ this: the target's speed may change by ±1 m/s
    vt_weight: float = 1.0  # L-MPC-VT: penalty on (|∂p/∂γ| v_γ)² [s²/m²]
    detour: bool = True  # push the reference path around obstacles (see vehicle.mpc.detour_reference)
    shadow_solver: str | None = None  # benchmarking: also solve every step with this solver (not applied)
    detour_clearance_m: float = 0.5  # the detour keeps this much beyond the inflated obstacle [m]
    # prediction model: "kinematic" (4.24), or "sway": the estimated relative sway v̂_r (OuterInput.v_r)
    # rotated into {I} and added to the kinematics, held over the horizon; "sway-model": propagated over
    # the horizon by the nominal sway row (v a fifth state)
    model: str = "kinematic"
    # initial guess of each solve (docs/decisions.md, "MPC ranking"): the plain MPC's 2 s horizon has
    # a second, idle basin (wait for the target) that the shifted warm start never leaves
    guess: str = "auto"
    # the position cost q|e|² becomes the pseudo-Huber 2qD²(√(1 + |e|²/D²) − 1) with D this [m]:
    # equal to q|e|² within 0.4 % for |e| < D/8, linear beyond D, so that the NLP's conditioning does not
    # grow with the distance to the target (fatrop never returns at ~1e4 m otherwise); 0 = (4.32) as is
    error_bound_m: float = 250.0
    # hard cap on one solve's CPU time [ms]: the solve runs in a worker thread and is abandoned beyond
    # it (the FLC law is applied, the solver instance is not used again); 0 = no cap, solve in the caller;
    # unset: cap_ms (2000 for the NLP solvers, none for the RTI)
    solve_cap_ms: float | None = None

    def resolved_solver(self, controller: str, *, separation: bool = False) -> str:
        """``solver``, or when unset: ``"rti"`` for the outer loops of :data:`RTI_CONTROLLERS` with the
        kinematic prediction model and no separation rows (``separation``: collision avoidance's rows are
        in the OCP), where the real-time iteration was validated against fatrop; ``"fatrop"`` otherwise
        (the sway prediction models, collision avoidance: docs/decisions.md)."""
        if self.solver is not None:
            return self.solver
        if controller in RTI_CONTROLLERS and self.model == "kinematic" and not separation:
            return "rti"
        return "fatrop"

    def cap_ms(self, solver: str) -> float:
        """The CPU cap of one solve by ``solver`` [ms] (0: none, the solve runs in the caller's thread):
        ``solve_cap_ms``, or when unset 2000 for an NLP solver (nothing bounds fatrop's iterations in time:
        docs/decisions.md "A cap outside the solver") and none for the RTI, whose work per step is bounded
        (at most ``RTI_COLD_QPS`` QPs, each within daqp's iteration limit) and whose worker thread cost
        ~0.5 ms of CPU per step in wake-ups on a loaded machine (docs/benchmarks.md)."""
        if self.solve_cap_ms is not None:
            return self.solve_cap_ms
        return 0.0 if solver == "rti" else NLP_SOLVE_CAP_MS

    def validate(self) -> None:
        if self.horizon < 1:
            raise FieldError("horizon", "must be at least 1")
        if self.horizon > MAX_HORIZON:
            raise FieldError("horizon", f"must be at most {MAX_HORIZON} steps (the NLP grows with N: a larger one "
                             "would never finish building)")
        if len(self.q) != 3 or min(self.q) < 0:
            raise FieldError("q", "Q = diag(q_x, q_y, q_ψ) needs three non-negative weights")
        if len(self.r) != 2 or min(self.r) < 0:
            raise FieldError("r", "R = diag(r_u, r_r) needs two non-negative weights")
        if self.solver is not None and self.solver not in SOLVER_NAMES:
            raise FieldError("solver", f"unknown solver {self.solver!r} (choose from {', '.join(SOLVER_NAMES)})")
        for name in ("obstacle_margin_m", "vehicle_radius_m"):
            if getattr(self, name) < 0:
                raise FieldError(name, "cannot be negative")
        if not self.slack_weight > 0:
            raise FieldError("slack_weight", "must be positive (an exact penalty needs a large ρ)")
        if self.budget_ms is not None and not (self.budget_ms > 0 and math.isfinite(self.budget_ms)):
            raise FieldError("budget_ms", "must be a positive number of milliseconds")
        if not 0 < self.tol < 1:
            raise FieldError("tol", "must be in (0, 1)")
        if self.max_iter < 1:
            raise FieldError("max_iter", "must be at least 1")
        if self.max_iter > MAX_ITER:
            raise FieldError("max_iter", f"must be at most {MAX_ITER}")
        if self.vt_max_mps < 0:
            raise FieldError("vt_max_mps", "cannot be negative")
        if self.vt_weight < 0:
            raise FieldError("vt_weight", "cannot be negative")
        if self.shadow_solver is not None and self.shadow_solver not in SOLVER_NAMES:
            raise FieldError("shadow_solver", f"unknown solver {self.shadow_solver!r} (choose from "
                             f"{', '.join(SOLVER_NAMES)})")
        if self.detour_clearance_m < 0:
            raise FieldError("detour_clearance_m", "cannot be negative")
        if self.model not in MODEL_NAMES:
            raise FieldError("model", f"unknown prediction model {self.model!r} (choose from {', '.join(MODEL_NAMES)})")
        if self.guess not in GUESS_NAMES:
            raise FieldError("guess", f"unknown initial guess {self.guess!r} (choose from {', '.join(GUESS_NAMES)})")
        if not (self.error_bound_m >= 0 and math.isfinite(self.error_bound_m)):
            raise FieldError("error_bound_m", "must be a length ≥ 0 [m] (0: the plain quadratic cost)")
        if self.solve_cap_ms is not None and not (self.solve_cap_ms >= 0 and math.isfinite(self.solve_cap_ms)):
            raise FieldError("solve_cap_ms", "must be a number of milliseconds ≥ 0 (0: no cap)")
