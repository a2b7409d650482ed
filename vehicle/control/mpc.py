"""Receding-horizon outer loop: MPC and Lyapunov-based MPC (thesis (4.23)–(4.37); docs/model.md §MPC).

Where it sits: in the vehicle process, in place of the FLC of ``vehicle/control/flc.py``. Every control
step t_s it takes the estimated pose η̂, sway v̂_r, current v̂_c, the virtual target's γ and the
cooperative correction ũ_c (an :class:`~vehicle.control.flc.OuterInput`) and returns the commanded
speeds u_d = (u, r) for the inner loop (``vehicle/control/inner.py``), the telemetry and the predicted
positions (an :class:`~vehicle.control.flc.OuterOutput`). The optimal control problem is built once
(``vehicle/control/ocp.py``); a step fills in its parameters (the contractive row's coefficients
from the FLC formulas, the obstacles' radii, the detour sides, the neighbours' plans), warm-starts,
solves, checks and applies the first control. No I/O; the solves are timed by the CPU clock of the
thread that runs them, and with ``solve_cap_ms`` > 0 they run in one worker thread per solver
instance (``vehicle/solvers/capped.py``).

Solvers (``MPCConfig.solver``, instances of ``vehicle/control/runner.py``; unset:
:meth:`~fleet.scenario.mpc.MPCConfig.resolved_solver`, the default of the outer loop): ``"fatrop"``
(structure-exploiting interior point on the OCP's stage-wise layout), ``"ipopt"`` (the thesis's
reference, MUMPS, warm-started in primal and dual variables), ``"sqpmethod"`` (SQP with qrqp and
eigen-clip convexification; listed for comparison, it fails more often) and ``"rti"`` (not an NLP
solver: one Gauss-Newton QP per step from the shifted previous solution, the real-time iteration of
``vehicle/control/rti.py``; its solution is converged only over several steps, except on a cold
start, which it converges and also starts from :meth:`MPC.pursuit_guess`, keeping the lower cost:
Gauss-Newton SQP stays in the basin of its guess). Every solve is warm-started from the shifted
previous solution. **Second start** (``MPCConfig.guess``, ``"auto"``: plain MPC only): the plain MPC's
OCP at a start far ahead of the target has an idle basin (turn slowly toward the path's heading and
wait for the target) that the shifted warm start, and the cold guess (the FLC law, which idles there
too), never leave; each step is also solved from :meth:`MPC.pursuit_guess` (a rollout of a saturated
pursuit law of the target point) and the lower-cost solution is applied (docs/decisions.md, "MPC
ranking").

Failure policy (docs/model.md §MPC): a solve that does not return success, that returns a non-finite
or infeasible point, that overruns ``budget_ms`` of thread CPU time, or that the hard cap
``solve_cap_ms`` abandons (the instance is then retired), and a step whose inputs hold NaN or inf
(never given to the solver) are not applied; the FLC law ū_d saturated to U is applied instead (it
meets the L-MPC's enforced bound with equality) and counted (``fallback`` = 1, attribute
``fallbacks``). Before that, a failed warm-started solve is repeated once from the cold guess if the
budget allows (``retry_cold``; telemetry ``retried``), and where the RTI is the solver by default
(``mpc.solver`` unset) a step it fails is solved to convergence by fatrop (``backup``, counted in
``backup_solves``; ``retried`` = 1), from which the RTI goes on. Status codes are
:class:`~vehicle.control.runner.SolveStatus`. ``MPCConfig.max_iter = 1`` or a tiny ``budget_ms``
forces the fallback (used by the tests).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from fleet.model.paths import Path, SpeedProfile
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
    error_terms,
    lyapunov_at,
    reference_law_at,
    vdot_at,
    vdot_ref_at,
)
from vehicle.control.ocp import OCP, build_ocp, encounter_params, separation_slack_guess, sway_rate
from vehicle.control.rti import RTIRunner
from vehicle.control.runner import OCPRunner, SolveResult, SolverRunner, SolveStatus
from vehicle.control.separation import separation_params

_TWO_PI = 2.0 * math.pi

CONTRACTION_OFF = 1e9  # the contractive row's bound while an encounter lasts: never active [m²/s]
FALLBACK_DECEL_MPS2 = 0.5  # the avoiding fallback's slow-down [m/s²] (a Medusa stops from 1 m/s in ~3 s)


class FallbackKind(IntEnum):
    """What a step applied instead of its OCP's solution (telemetry ``fallback_kind`` with ``[collision]``)."""

    NONE = 0  # the solution
    FLC = 1  # the saturated FLC law (no neighbour within collision.trigger_range_m, or no [collision])
    PLAN = 2  # the last successful plan, shifted (it still keeps the neighbours' separation)
    BRAKE = 3  # a bounded slow-down with a starboard turn


VARIANT_CODE: dict[Controller, float] = {
    Controller.FLC: 0.0,
    Controller.MPC: 1.0,
    Controller.LMPC: 2.0,
    Controller.LMPC_VT: 3.0,
}


def make_runner(name: str, ocp: OCP, cfg: MPCConfig) -> OCPRunner:
    """The solver instance of ``name``: a :class:`SolverRunner` (an NLP solver, converged) or, for
    ``"rti"``, a :class:`~vehicle.control.rti.RTIRunner` (one Gauss-Newton QP per step, the same
    contract)."""
    if name == "rti":
        return RTIRunner(ocp, cfg)
    return SolverRunner(name, ocp, cfg)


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
        self.sep_cfg = separation if self.ocp.n_sep else None
        self.sep_near = False  # a neighbour within collision.trigger_range_m: no FLC fallback (it ignores them)
        self.lateral_m = 0.0  # λ: the reference moved to port (> 0) or starboard (< 0) of travel in an encounter
        self.encounter = False  # a role held towards a neighbour: the contractive row (4.31) is switched off
        self.heading_rad = 0.0  # φ: ψ_ref turned by φ in the heading cost (a yielding vehicle's escape heading)
        self._good: np.ndarray | None = None  # the last successful solution (the avoiding fallback's plan) …
        self._good_age = 0  # … and the steps since it
        self._u_last = 0.0  # the surge command applied at the last step [m/s]
        self.fallback_counts = {kind: 0 for kind in FallbackKind if kind is not FallbackKind.NONE}
        self.hydro = hydro
        # the primary solver: the scenario's, or the validated default of this outer loop (MPCConfig.resolved_solver)
        self.solver_name = cfg.resolved_solver(variant.value, separation=self.ocp.n_sep > 0)
        self.solver = make_runner(self.solver_name, self.ocp, cfg)
        # the default RTI's backup: where its QP fails, the step is solved to convergence by fatrop (built on
        # first use) before any fallback, and the RTI goes on from that solution (docs/decisions.md)
        self._backup_name = "fatrop" if self.solver_name == "rti" and cfg.solver is None else None
        self.backup: OCPRunner | None = None
        self.backup_solves = 0  # steps solved by the backup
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
        enc = (encounter_params(self.lateral_m, self.heading_rad),) if self.ocp.n_sep else ()
        p_mod, dp_mod = self.ocp.reference_np(gamma, sig, *enc)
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
        terms = error_terms(eta, x.v_r, x.current, pt, self.gains)  # ε and the drift, once for the laws below
        u_bar = reference_law_at(terms, self.gains)  # (4.15)
        sat = self.inputs.saturate(*u_bar)

        def vd(u: float, r: float) -> float:
            return vdot_at(terms, u, r, self.gains)

        c = vd(0.0, 0.0)  # V̇ is affine in (u, r): V̇ = a u + b r + c
        a, b = vd(1.0, 0.0) - c, vd(0.0, 1.0) - c
        v_ref = vdot_ref_at(terms, self.gains)  # (4.21)
        if self.variant is Controller.LMPC_VT:
            tn = float(self.path.tangent_norm(g0))
            dirn = self._direction(g0)
            pt_v = PathPoint(p_ref=pt.p_ref, dp=pt.dp, gamma_dot=float(gd0 + dirn / tn))  # the same point, γ̇ + 1 m/s
            d = vdot_at(error_terms(eta, x.v_r, x.current, pt_v, self.gains), 0.0, 0.0, self.gains) - c  # ∂V̇/∂v
            bound = v_ref  # L-MPC-VT: the unsaturated (4.21)
            contr = np.array([a, b, d, bound - c])
            coefs = np.array([a, b, d, c])
        else:
            bound = vd(*sat)  # L-MPC: V̇ at sat_U(ū_d), reachable within U
            contr = np.array([a, b, bound - c]) if self.variant is Controller.LMPC else np.zeros(0)
            coefs = np.array([a, b, c])
        v_lyap = lyapunov_at(terms)
        # the row's coefficients grow like |ε|: beyond the error bound D it is divided by |ε|/D (the same
        # constraint; its slack is then in units of (D/|ε|)·V̇), so the NLP stays as well scaled as at D
        eps_norm = math.sqrt(2.0 * v_lyap)
        if 0 < self.cfg.error_bound_m < eps_norm:
            contr = contr * (self.cfg.error_bound_m / eps_norm)
        if self.encounter and contr.size:  # separation first: the contractive row off while an encounter lasts
            contr = contr.copy()
            contr[-1] = CONTRACTION_OFF
        # obstacles: relax a circle the vehicle is already inside to the current distance
        r_obs = self._r_obs.copy()
        relaxed = 0
        for j, (cx, cy, _) in enumerate(self.obstacles):
            d0 = math.hypot(eta[0] - cx, eta[1] - cy)
            if d0 < r_obs[j]:
                r_obs[j] = d0
                relaxed += 1
        z0 = np.array([eta[0], eta[1], eta[2], g0] + ([float(x.v_r)] if self.cfg.model == "sway-model" else []))
        p = self.ocp.params(z0, x.current, u_c, contr, r_obs**2, sigma, x.v_r, self.sep_params, self.lateral_m,
                            self.heading_rad)
        return StepProblem(
            p=p, z0=z0, u_c=u_c, fallback=sat, u_bar=u_bar, contr=coefs, vdot_bound=bound, vdot_ref=v_ref,
            lyapunov=v_lyap, relaxed=relaxed, v_r=float(x.v_r),
        )  # fmt: skip

    def set_neighbours(self, centres: np.ndarray, radii: np.ndarray, *, near: bool = False,
                       lateral_m: float = 0.0, heading_rad: float = 0.0, encounter: bool = False) -> None:
        """The separation parameters of the next steps (``vehicle/cooperation/collision.py``): centres (n_sep, N, 2) of
        the neighbours' plans at t + k t_s, k = 1 … N, and radii (n_sep, N) [m] (0: slot off); ``near``: a
        neighbour is within ``collision.trigger_range_m`` (a failed solve then falls back to a law that avoids,
        :meth:`avoiding_fallback`, not to the FLC law); ``lateral_m`` λ: the reference p_ref(γ) moved along the
        left normal of travel (< 0: to starboard, the encounter's keep-clear side), in the cost, V and the
        contractive row alike; ``heading_rad`` φ: ψ_ref turned by φ in the heading cost (a yielding vehicle's
        escape heading, so that a vehicle at a standstill turns away before a 2 s horizon shows it any gain
        in moving); ``encounter``: a role is held towards a neighbour (a risk of collision), and
        the L-MPC's contractive row is off (its bound ``CONTRACTION_OFF``) until it ends — far behind its
        target the row holds the first control at the saturated FLC law, whose V̇ grows with |ε| and
        outweighs any separation slack (docs/decisions.md "Separation before contraction")."""
        if not self.ocp.n_sep:
            raise ValueError("this OCP has no separation constraints (collision.enabled = false)")
        self.sep_params = separation_params(centres, radii)
        if self.sep_params.size != 3 * self.ocp.n_sep * self.cfg.horizon:
            raise ValueError(f"need {self.ocp.n_sep} slots × {self.cfg.horizon} stages")
        self.sep_near = bool(near)
        self.lateral_m = float(lateral_m)
        self.heading_rad = float(heading_rad)
        self.encounter = bool(encounter)

    def _plan_clearance_m(self, plan: np.ndarray, sep: np.ndarray) -> float:
        """min over the slots in use and the stages k = 1 … of |p_k − c_j,k| − R_j,k for a plan p_0, p_1, …
        (at most N + 1 points, p_0 now) against the separation parameters (inf: no slot in use)."""
        par = sep.reshape(self.ocp.n_stages, self.ocp.n_sep, 3)
        n = min(plan.shape[0] - 1, self.ocp.n_stages)
        d = np.hypot(plan[1:n + 1, None, 0] - par[:n, :, 0], plan[1:n + 1, None, 1] - par[:n, :, 1]) - par[:n, :, 2]
        used = par[:n, :, 2] > 0
        return float(np.min(d[used])) if used.any() else math.inf

    def avoiding_fallback(self, prob: StepProblem, vc: tuple[float, float]
                          ) -> tuple[np.ndarray, np.ndarray, FallbackKind]:
        """The fallback inside an encounter (a neighbour within ``trigger_range_m``): the last successful
        plan, shifted by the steps since (its control of this stage), while it still keeps every slot's
        R − ``margin_m`` from the neighbours' plans as they are now; else a bounded slow-down (by
        ``FALLBACK_DECEL_MPS2`` per second from the last command, not below u_min) with a starboard turn
        (−r_max/2), the standard action of a vessel in doubt. Returns (w_0, the plan, the kind)."""
        ocp, n = self.ocp, self.ocp.n_stages
        tol = self.sep_cfg.margin_m if self.sep_cfg is not None else 0.0
        m = self._good_age
        if self._good is not None and m < n:
            plan = self._good[ocp.xy_index][m:]
            if self._plan_clearance_m(plan, self._sep_of(prob)) >= -tol:
                w0 = self._good[ocp.idx_w[m]].copy()
                w0[0] = min(max(w0[0], self.inputs.u_min), self.inputs.u_max)
                w0[1] = min(max(w0[1], -self.inputs.r_max), self.inputs.r_max)
                return w0, plan, FallbackKind.PLAN
        u = max(self.inputs.u_min, min(self.inputs.u_max, self._u_last - FALLBACK_DECEL_MPS2 * self.control_step_s))
        w0 = np.array([u, -0.5 * self.inputs.r_max] + ([0.0] if ocp.nu == 3 else []))
        return w0, self.plan(self.rollout(prob, vc, w0)), FallbackKind.BRAKE

    def rollout(self, prob: StepProblem, vc: tuple[float, float], w: np.ndarray) -> np.ndarray:
        """A decision vector of the model (4.24) under the control ``w`` held over the horizon."""
        ocp = self.ocp
        xg = np.zeros(ocp.n_var)
        zk = prob.z0.copy()
        xg[ocp.idx_z[0]] = zk
        for k in range(ocp.n_stages):
            xg[ocp.idx_w[k]] = w
            zk = ocp.model_np(zk, w, vc, prob.u_c[k], prob.v_r)
            xg[ocp.idx_z[k + 1]] = zk
        return xg

    def _sep_of(self, prob: StepProblem) -> np.ndarray:
        return prob.p[self.ocp.p_sep]

    # -- warm start ----------------------------------------------------------------------------
    def cold_guess(self, prob: StepProblem, vc: tuple[float, float]) -> np.ndarray:
        """States propagated by the model under the saturated reference law held over the horizon."""
        w = np.array(list(prob.fallback) + ([0.0] if self.ocp.nu == 3 else []))
        return separation_slack_guess(self.ocp, self.rollout(prob, vc, w), self._sep_of(prob))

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

    def run_solver(self, runner: OCPRunner, prob: StepProblem, vc: tuple[float, float]) -> SolveResult:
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

    def _solve_by_backup(self, prob: StepProblem, vc: tuple[float, float], failed: SolveResult) -> SolveResult:
        """The step the RTI failed, solved to convergence by the backup (from its cold and, for the plain MPC,
        pursuit guesses); on success the RTI's next step starts from that solution."""
        if self.backup is None:
            self.backup = make_runner(self._backup_name, self.ocp, self.cfg)
        self.backup.prev = None  # the backup's last solution is stale: solve this step cold
        res = self.run_solver(self.backup, prob, vc)
        res.solve_ms += failed.solve_ms
        res.retried = True
        if res.status is SolveStatus.SUCCESS:
            self.backup_solves += 1
            self.solver.prev = res
            return res
        return failed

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
        if res.status is not SolveStatus.SUCCESS and self._backup_name is not None:
            res = self._solve_by_backup(prob, x.current, res)
        self.last_result = res
        self.steps += 1
        ok = res.status is SolveStatus.SUCCESS
        vt = self.ocp.nu == 3
        if not ok:
            self.failures += 1
        kind = FallbackKind.NONE
        if ok:
            w0 = self.first_control(res)
            slack = max(float(res.x[self.ocp.idx_s][0]), 0.0) if self.ocp.has_slack else 0.0
            plan = self.plan(res.x)
            if self.ocp.n_sep:
                self._good, self._good_age = res.x.copy(), 0
        elif self.ocp.n_sep and self.sep_near:  # inside an encounter: a fallback that keeps avoiding
            self.fallbacks += 1
            self._good_age += 1
            w0, plan, kind = self.avoiding_fallback(prob, x.current)
            slack = 0.0
        else:  # the failure policy: the FLC law saturated to U; the plan shown is that law held
            self.fallbacks += 1
            self._good_age += 1
            w0 = np.array([*prob.fallback, *([0.0] if vt else [])])
            slack = 0.0
            plan = self.plan(self.cold_guess(prob, x.current))
            kind = FallbackKind.FLC
        if kind is not FallbackKind.NONE:
            self.fallback_counts[kind] += 1
        self._u_last = float(w0[0])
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
            tel["fallback_kind"] = float(int(kind))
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

