"""Solver instances of the receding-horizon OCP: one NLP solver with its own warm start, its status codes.

Where it sits: between the MPC outer loop (``vehicle/control/mpc.py``, which builds one instance per
solver name: the primary ``mpc.solver`` and the optional ``mpc.shadow_solver``) and CasADi. An instance
solves the OCP of ``vehicle/control/ocp.py`` at one step's parameters from a guess, times the call in
thread CPU time (``vehicle/solvers/capped.py``: in a worker thread under the CPU cap
``mpc.solve_cap_ms`` when it is > 0), classifies the outcome (:class:`SolveStatus`) and keeps the last
good solution as the next warm start (``prev``). :class:`SolverRunner` is a converged NLP solver
(fatrop, IPOPT, sqpmethod; compiled by ``vehicle/solvers/cache.py`` when that is on); the real-time
iteration (``vehicle/control/rti.py``) is the other kind, on the same :class:`OCPRunner` base. The
failure policy itself (retry cold, fall back to the FLC law) is the outer loop's.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from fleet.scenario.mpc import SOLVER_NAMES, MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.ocp import OCP
from vehicle.solvers import cache as solver_cache
from vehicle.solvers.capped import CappedCall
from vehicle.solvers.options import PLUGINS, nlpsol_options

FEAS_TOL = 1e-4  # largest constraint violation accepted from a "successful" solve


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



def _solver_options(name: str, ocp: OCP, cfg: MPCConfig) -> dict[str, Any]:
    """The NLP solver ``name``'s options for the OCP (``vehicle/solvers/options.py``): IPOPT warm-started
    in primal and dual variables, fatrop on the OCP's stage-wise rows."""
    if name not in PLUGINS:
        raise FieldError("solver", f"unknown solver {name!r} (choose from {', '.join(SOLVER_NAMES)})")
    return nlpsol_options(name, tol=cfg.tol, max_iter=cfg.max_iter, equality=ocp.equality, ipopt_warm_start=True)


# solvers whose multipliers are worth passing back as a warm start
_WARM_DUALS = {"ipopt": True, "fatrop": False, "sqpmethod": True}


class OCPRunner:
    """What every solver instance of an :class:`OCP` shares (:class:`SolverRunner`,
    ``vehicle.control.rti.RTIRunner``): the failed result, the refusal of a retired instance and of
    non-finite input, and the timed call (``vehicle/solvers/capped.py``: in a worker thread under the
    CPU cap when ``cfg.solve_cap_ms`` > 0). Subclasses set ``ocp``, ``cfg``, ``dead`` and ``call``
    (a :class:`~vehicle.solvers.capped.CappedCall`)."""

    ocp: OCP
    cfg: MPCConfig
    dead: bool  # a solve overran the cap: the instance is never called again
    call: CappedCall
    prev: SolveResult | None  # the last good solution, the next warm start (kept by the outer loop)
    warm_duals: bool  # the instance takes multipliers as a warm start

    def solve(self, p: np.ndarray, x_guess: np.ndarray, lam_x: np.ndarray | None = None,
              lam_g: np.ndarray | None = None) -> SolveResult:
        """Solve at parameters ``p`` from ``x_guess`` (and multipliers, where ``warm_duals``)."""
        raise NotImplementedError

    def failed(self, status: SolveStatus, ms: float, detail: str) -> SolveResult:
        """A result that carries no point (NaN everywhere): a failure of ``status``."""
        ocp = self.ocp
        nan, ng = np.full(ocp.n_var, np.nan), np.full(ocp.lbg.size, np.nan)
        return SolveResult(nan, nan.copy(), ng, ng.copy(), math.nan, status, 0, ms, detail)

    def refusal(self, p: np.ndarray, x_guess: np.ndarray) -> SolveResult | None:
        """A result without solving: the instance is retired, or the input is not finite (NaN/inf never
        reach the solver); None when the solve may go on."""
        if self.dead:
            return self.failed(SolveStatus.CAPPED, 0.0, "solver retired after a capped solve")
        if not (np.isfinite(p).all() and np.isfinite(x_guess).all()):
            return self.failed(SolveStatus.BAD_INPUT, 0.0, "non-finite parameters or guess")
        return None

    def timed(self, fn: Any) -> tuple[Any, float] | SolveResult:
        """(fn() — or the RuntimeError it raised, CasADi's evaluation errors —, its thread CPU time in
        ms); past the cap a ``CAPPED`` result, and the instance is retired."""
        try:
            return self.call(fn)
        except TimeoutError:
            self.dead = True
            return self.failed(SolveStatus.CAPPED, self.cfg.solve_cap_ms, "solve abandoned at the CPU cap")


class SolverRunner(OCPRunner):
    """A CasADi ``nlpsol`` over an :class:`OCP` with its own warm start (shifted previous solution).

    With ``cfg.solve_cap_ms`` > 0 every solve runs in a worker thread (``vehicle/solvers/capped.py``); a
    solve past the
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
        self.call = CappedCall(cfg.solve_cap_ms)  # the capped worker thread when solve_cap_ms > 0

    def solve(
        self,
        p: np.ndarray,
        x_guess: np.ndarray,
        lam_x: np.ndarray | None = None,
        lam_g: np.ndarray | None = None,
    ) -> SolveResult:
        """Solve with parameters ``p`` from ``x_guess``; time it in thread CPU time; classify."""
        ocp = self.ocp
        refused = self.refusal(p, x_guess)
        if refused is not None:
            return refused
        args: dict[str, Any] = {"x0": ca.DM(x_guess), "p": ca.DM(p), **self._bounds}
        if self.warm_duals and lam_x is not None and lam_g is not None:
            args["lam_x0"], args["lam_g0"] = ca.DM(lam_x), ca.DM(lam_g)

        timed = self.timed(lambda: self.solver(**args))
        if isinstance(timed, SolveResult):
            return timed
        sol, ms = timed
        if isinstance(sol, RuntimeError):
            return self.failed(SolveStatus.SOLVER_ERROR, ms, str(sol).splitlines()[0])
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
            elif _violation(x, g, ocp) > FEAS_TOL:
                res.status = SolveStatus.VIOLATION
        return res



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

