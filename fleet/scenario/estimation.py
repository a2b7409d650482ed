"""Scenario sections ``[vehicles.mhe]`` and ``[vehicles.observer]`` (docs/model.md#moving-horizon-estimator, #observer).

Read by the vehicle process's estimators (``vehicle/estimation/mhe.py``, ``vehicle/estimation/observer.py``); validated
by the launcher with the rest of the scenario. The measurement variances themselves are not here:
they are the scenario's ``[vehicles.sensors]`` (the same numbers the world uses to make the noise,
so the MHE's Q*, R* (4.45), (4.47) are the true covariances, as in the thesis).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from fleet.scenario.schema import FieldError

MAX_WINDOW = 200  # N_MHE beyond which the NLP would never finish building (docs/reliability.md)
MAX_ITER = 10_000  # an iteration cap beyond this is no cap


class VelocityInput(enum.Enum):
    """Where an estimator takes the vehicle's speeds u_M = (u_r, r) from
    (docs/model.md#moving-horizon-estimator, #current-observer)."""

    MEASUREMENT = "measurement"  # the speed sensors z_ν (scenario 5)
    COMMAND = "command"  # the outer loop's command u_d, "speed sensors suppressed" (scenario 4, Fig. 6-1)


class PositionInput(enum.Enum):
    """Which position the current observer is fed with (docs/model.md#current-observer)."""

    MEASUREMENT = "measurement"  # the raw z_η (default)
    MHE = "mhe"  # the MHE's estimate, as in the thesis (the measurement where the MHE is off)


class SwayEstimate(enum.Enum):
    NONE = "none"  # v_r = (u_r, 0), as in the thesis
    MODEL = "model"  # v̂ from the nominal model's sway equation driven by the measured (u, r)


class MHEModel(enum.Enum):
    """Which MHE a vehicle runs (``vehicles.<id>.mhe.model``; docs/decisions.md "A sway-aware MHE")."""

    KINEMATIC = "kinematic"  # the thesis's MHE (4.44)–(4.51) + the separate observer (4.52)–(4.58)
    DYNAMIC = "dynamic"  # η, ν_r and the current in one MHE on the 3-DOF model (vehicle/estimation/mhe_nav.py)


class MHESolver(enum.Enum):
    """NLP solver of the MHE, built once at construction (CasADi plug-ins, or our Gauss-Newton)."""

    FATROP = "fatrop"  # structure-exploiting interior point (default of the kinematic MHE; ~0.3 ms for N = 10)
    SQP_QRQP = "sqp-qrqp"  # sqpmethod, exact Hessian clipped to PD ('eigen-clip'), qrqp QPs
    IPOPT = "ipopt"  # the thesis's reference/baseline (MUMPS)
    GAUSS_NEWTON = "gauss-newton"  # model = "dynamic" + arrival cost: condensed GN, Riccati steps, iterated to tol
    RTI = "rti"  # model = "dynamic" + arrival cost: ONE Gauss-Newton step per sample (the real-time iteration)


def _positive(value: float) -> bool:
    return math.isfinite(value) and value > 0.0


@dataclass(frozen=True)
class MHEConfig:
    """Moving horizon estimator (4.44)–(4.51). Off unless ``enabled``.

    ``window`` is N_MHE of (4.48): the window holds the N_MHE + 1 newest position/heading samples
    z_M(k − N_MHE … k) and the N_MHE velocity samples u_M(k − N_MHE … k − 1) between them.
    ``command_sigma2_nu`` is the *assumed* variance of (u − u_d, r − r_d) [(m/s)², (rad/s)²] used as
    R* when ``velocity_input = "command"`` (the commands are not measurements, their error is the
    inner loop's tracking error; see ``vehicle/estimation/mhe.py``). ``min_sigma2`` floors every
    variance, so a zero variance ("trusted exactly", docs/model.md#moving-horizon-estimator) becomes
    the large finite weight 1/min_sigma2.
    ``arrival_cost`` adds an EKF-propagated prior on the first state of a full window;
    ``arrival_process_sigma2`` [m², m², rad²] per MHE step is the model-error covariance added in
    that propagation (sway, inner-loop lag, current error, Euler). ``position_box_m`` =
    (x_min, x_max, y_min, y_max) is an optional state set X (4.50); none by default.

    ``model = "dynamic"`` (``vehicle/estimation/mhe_nav.py``) estimates η, ν_r = (u_r, v_r, r) and the current
    on the nominal 3-DOF model with τ as input, and replaces the observer (``[vehicles.observer]``
    is then not used). Its own keys: ``process_sigma2_nu`` [(m/s)², (m/s)², (rad/s)²] per MHE step,
    the variance of the model error on (u_r, v_r, r); ``current_sigma2`` [(m/s)²] per step, the
    current's random walk; the arrival cost is ``arrival_cost`` as above (an EKF on all 8 states).
    ``shadow_solver`` (benchmarks): also solve every window with this solver, not applied, its CPU
    time in ``mhe_shadow_ms`` (timing.csv). ``inner_loop_estimate`` (dynamic model only): the inner
    loop (4.43) uses the MHE's (û_r, r̂) (the newest sample's, held until the next) instead of the
    speed sensors — with scenario 5's σ_u = 0.32 m/s sensors the raw feedback K_d (u_d − z_u) puts
    ~16 N of noise on τ_u.
    """

    enabled: bool = False
    model: MHEModel = MHEModel.KINEMATIC
    step_s: float = 0.1  # MHE sampling time (Table 6-3)
    window: int = 10  # N_MHE (Table 6-3)
    velocity_input: VelocityInput = VelocityInput.MEASUREMENT
    command_sigma2_nu: tuple[float, float] = (0.01, 0.1)  # σ_u,cmd = 0.1 m/s, σ_r,cmd ≈ 0.32 rad/s
    min_sigma2: float = 1e-6  # variance floor: weight ≤ 1e6
    solver: MHESolver | None = None  # unset: resolved_solver (rti where it applies, else fatrop)
    tol: float = 1e-8  # NLP tolerance, the same for every solver
    max_iter: int = 100
    arrival_cost: bool = False
    arrival_process_sigma2: tuple[float, float, float] = (1e-3, 1e-3, 1e-4)
    position_box_m: tuple[float, float, float, float] | None = None
    process_sigma2_nu: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)  # dynamic model: w on (u_r, v_r, r)
    current_sigma2: tuple[float, float] = (1e-7, 1e-7)  # dynamic model: random walk of (v_cx, v_cy)
    shadow_solver: MHESolver | None = None
    inner_loop_estimate: bool = False  # dynamic model: the inner loop tracks on (û_r, r̂) instead of z_ν

    @property
    def resolved_solver(self) -> MHESolver:
        """``solver``, or when unset: for the sway-aware MHE with its arrival cost (an unconstrained
        least-squares window, ``vehicle/estimation/mhe_nav.py``) the real-time iteration, one Gauss-Newton
        step per sample (validated in closed loop against the converged Gauss-Newton: docs/decisions.md
        "The sway-aware MHE's default"), fatrop otherwise."""
        if self.solver is not None:
            return self.solver
        if self.model is MHEModel.DYNAMIC and self.arrival_cost:
            return MHESolver.RTI
        return MHESolver.FATROP

    def validate(self) -> None:
        for name in ("solver", "shadow_solver"):
            kind = getattr(self, name)
            if kind in (MHESolver.GAUSS_NEWTON, MHESolver.RTI):
                if self.model is not MHEModel.DYNAMIC:
                    raise FieldError(name, f'"{kind.value}" needs model = "dynamic" (the kinematic MHE has bounds)')
                if not self.arrival_cost:
                    raise FieldError(name, f'"{kind.value}" needs arrival_cost = true (without it the window '
                                           'does not observe the current well enough for Gauss-Newton)')
        if not all(_positive(v) for v in self.process_sigma2_nu):
            raise FieldError("process_sigma2_nu", "variances must be positive")
        if not all(_positive(v) for v in self.current_sigma2):
            raise FieldError("current_sigma2", "variances must be positive")
        if self.window < 1:
            raise FieldError("window", "must be at least 1")
        if self.window > MAX_WINDOW:
            raise FieldError("window", f"must be at most {MAX_WINDOW} samples (the NLP grows with N_MHE)")
        if not _positive(self.step_s):
            raise FieldError("step_s", "must be positive")
        if not all(_positive(v) for v in self.command_sigma2_nu):
            raise FieldError("command_sigma2_nu", "variances must be positive")
        if not _positive(self.min_sigma2):
            raise FieldError("min_sigma2", "must be positive")
        if not _positive(self.tol):
            raise FieldError("tol", "must be positive")
        if self.max_iter < 1:
            raise FieldError("max_iter", "must be at least 1")
        if self.max_iter > MAX_ITER:
            raise FieldError("max_iter", f"must be at most {MAX_ITER}")
        if not all(math.isfinite(v) and v >= 0.0 for v in self.arrival_process_sigma2):
            raise FieldError("arrival_process_sigma2", "variances must be finite and >= 0")
        if self.position_box_m is not None:
            x_min, x_max, y_min, y_max = self.position_box_m
            if not (x_min < x_max and y_min < y_max):
                raise FieldError("position_box_m", "needs x_min < x_max and y_min < y_max")


@dataclass(frozen=True)
class ObserverConfig:
    """Ocean-current state observer (4.52)–(4.58). Off unless ``enabled``.

    ``kp``, ``kc`` are the diagonals of K_p_obs, K_c_obs (Table B1: identity) [1/s, 1/s²].
    ``position_input`` chooses p: the raw measurement (default) or the MHE's estimate. The thesis
    feeds the MHE's estimate, but that estimate was computed with v̂_c in its model, which closes a
    loop MHE → observer → MHE that hides the current from the observer's innovation and, with a
    long effective window (e.g. the arrival cost), is unstable (``vehicle/estimation/observer.py``).
    ``velocity_input`` chooses u_r as for the MHE.
    ``sway``: the thesis's observer uses v_r = (u_r, 0); the unmeasured sway then shows up as a
    current (for Mares on R = 30 m at 1 m/s, |v| ≈ 0.1 m/s: half of a 0.2 m/s current). ``"model"``
    adds a sway estimate v̂ integrated from the sway row of the nominal model with the measured
    (u, r) (``vehicle/estimation/sway.py``), used by the observer and as (0, v_r) in the outer loop.
    """

    enabled: bool = False
    kp: tuple[float, float] = (1.0, 1.0)
    kc: tuple[float, float] = (1.0, 1.0)
    velocity_input: VelocityInput = VelocityInput.MEASUREMENT
    position_input: PositionInput = PositionInput.MEASUREMENT
    c0_mps: tuple[float, float] = (0.0, 0.0)  # initial current estimate v̂_c(0) in {I}
    sway: SwayEstimate = SwayEstimate.NONE

    def validate(self) -> None:
        for name in ("kp", "kc"):
            if not all(_positive(v) for v in getattr(self, name)):
                raise FieldError(name, "observer gains must be positive (K_p, K_c > 0 for convergence)")
