"""Real-time iteration (SQP-RTI, Gauss-Newton) for the MPC / L-MPC OCP: ``mpc.solver = "rti"``.

Where it sits: a solver instance of the MPC outer loop (``vehicle/control/mpc.py``) beside the converged
NLP solvers (fatrop, ipopt, sqpmethod) of ``vehicle/control/runner.py``, on the same
:class:`~vehicle.control.runner.OCPRunner` base (``solve(p, x_guess)`` →
:class:`~vehicle.control.runner.SolveResult`, ``prev`` the warm start, ``dead`` after a capped solve),
so that :meth:`vehicle.control.mpc.MPC.run_solver` warm-starts it from its own shifted previous
solution, retries cold once and falls back to the FLC law exactly as for the others, and the shadow
machinery (``mpc.shadow_solver``) times it against warm IPOPT on identical inputs.

One step (Diehl's real-time iteration): the NLP (4.30)–(4.37) of :func:`vehicle.control.ocp.build_ocp` is
linearised ONCE at the guess x̄ (the shifted previous solution, z_0 already set to the measured state)
and the quadratic programme

    min_Δ  ½ Δᵀ H Δ + ∇f(x̄)ᵀ Δ
    s.t.   lbg − g(x̄) ≤ ∂g/∂x(x̄) Δ ≤ ubg − g(x̄),   lbx − x̄ ≤ Δ ≤ ubx − x̄

is solved once (only in a transient, when the full step leaves a nonlinear row violated, or a separation
slack above what its row needs at the new point (the QP sets it against the linearised distance; it is
returned at the least value), by more than ``RTI_NONLINEAR_TOL``, up to ``RTI_MAX_QPS`` QPs, each linearised
at a half step: full Gauss-Newton steps 2-cycled from the 2a start); x̄ + Δ is the step's solution.
H = 2 J_rᵀ J_r + εI is the Gauss-Newton Hessian of the
least-squares cost f = |r(x, p)|² + ℓ(x) (``OCP.lsq_residual``: the position and heading residuals
of (4.32), 2(1 − cos(ψ − ψ_ref)) = |(cos ψ, sin ψ) − t̂|², the control residuals, and the slacks of
the exact penalties ρ s + s², whose linear parts ℓ enter through the exact gradient), ε = 1e-8 a
proximal term that makes H positive definite without moving any fixed point. Because the gradient and
the constraint Jacobian are exact, a fixed point of the iteration (Δ = 0) is a KKT point of the NLP:
iterated at a fixed parameter it converges to the converged solvers' solution (tests/test_rti.py).
The contractive row (4.31) and the input bounds are linear in the decision variables, so the applied
first control satisfies them to the QP's tolerance; the obstacle rows |p − c|² ≥ R² are convex, so
their linearisation is conservative wherever the gap rows are met; the first stage's gap row is exact
(z_0 is fixed at the guess), so the first predicted position clears the inflated obstacles.

Everything one step needs from CasADi is ONE call from Python (``RTIRunner.iteration`` through a
``FunctionBuffer`` over numpy arrays, an MX
Function of one vector [x̄; p]): the condensed QP data (an SX Function, expanded, common
subexpressions eliminated: H, q, A and the bounds at x̄, the states eliminated by the linearised gap
rows, :func:`qp_functions`), the ``ca.conic`` QP (``RTI_QP``, chosen by measurement, docs/decisions.md
"SQP-RTI") and the point x̄ + Δ with g, f and the violations there; its ``stats()`` are the QP's.
Checks (the MPC's failure policy, docs/model.md §MPC): non-finite parameters or guess → ``BAD_INPUT`` (never given to
CasADi); a QP that does not report success → ``SOLVER_ERROR`` (``INFEASIBLE`` if the QP says so,
``MAX_ITER`` at its iteration cap); a non-finite result → ``NOT_FINITE``; a result whose bounds or
strict rows (the linear ones: initial state, contractive row; and the first stage's: gap, obstacles at
z_1, separation at p_1, on which the applied control depends) are violated by more than 1e-4, or
whose tail rows (the later stages' gaps, obstacles, separation: met only to first order by one
iteration, refined by the next) by more than ``RTI_TAIL_TOL``, → ``VIOLATION``. Every one of them is
a fallback, counted by the caller.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from fleet.scenario.mpc import MPCConfig
from vehicle.control.ocp import OCP
from vehicle.control.runner import FEAS_TOL, OCPRunner, SolveResult, SolveStatus
from vehicle.solvers import cache as solver_cache
from vehicle.solvers.capped import CappedCall

# the QP back-end and its options (docs/decisions.md "SQP-RTI": measured on the 1b/2a/5 step problems)
RTI_QP = "daqp"
_QP_OPTIONS: dict[str, dict[str, Any]] = {
    "qpoases": {"printLevel": "none", "sparse": False, "error_on_fail": False, "nWSR": 200},
    "daqp": {"error_on_fail": False},
    "qrqp": {"print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 200},
    "osqp": {"error_on_fail": False, "osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7}},
    "hpipm": {"error_on_fail": False},
}
_PROX = 1e-8  # εI added to the Gauss-Newton Hessian (positive definite for every back-end)
# a violation of a tail row (gap [m, rad], obstacle [m²], separation [m] of the stages after the first) beyond
# this after a QP triggers another (damped) QP in the same step: the linearisation error of a step is
# second order in its size, so a large one means a transient
RTI_NONLINEAR_TOL = 0.05
# the largest tail violation accepted (the applied control does not depend on it, the next steps refine the
# tail); beyond it the step left the region where the linearisation holds and the FLC fallback is safer
RTI_TAIL_TOL = 0.5
# QPs one step may take when the first leaves a nonlinear row violated beyond RTI_NONLINEAR_TOL (never more
# than MPCConfig.max_iter): the real-time iteration's transients (cold start) need 2–4, steady state 1
RTI_MAX_QPS = 4
# the first problem of a run (and the first after a fallback: no previous solution to shift) is iterated
# until the full step is below RTI_COLD_STEP_TOL, at most RTI_COLD_QPS QPs: the real-time iteration's
# initialisation (a plan from a single QP at the cold guess misleads the neighbours that receive it, 6b)
RTI_COLD_QPS = 30
RTI_COLD_STEP_TOL = 1e-6
# the extra QPs' linearisation point moves by this fraction of the step: full Gauss-Newton steps 2-cycled
# on the 2a start (the curvature of the gap rows' multipliers is not in H); half steps converge to fatrop's point
RTI_DAMPING = 0.5


def qp_functions(ocp: OCP) -> tuple[ca.Function, ca.Function, np.ndarray, np.ndarray, np.ndarray]:
    """The condensed Gauss-Newton QP of the OCP at a guess (two SX Functions) and its index sets.

    The states are eliminated by the linearised gap rows (dense condensing, exact for the QP):
    Δz_0 = ẑ_0 − z̄_0 (the initial-state rows), Δz_{k+1} = −(g_gap,k(x̄) + ∂g_gap,k/∂(z_k, w_k) Δ(z_k, w_k)),
    so Δ = M Δu + m with Δu the controls and slacks (``idx_u``) and the QP is over Δu alone:

        min ½ Δuᵀ (2 (J_r M)ᵀ J_r M + εI) Δu + (2 (J_r M)ᵀ J_r m + Mᵀ ∇f)ᵀ Δu
        s.t. lbg − g − J m ≤ J M Δu ≤ ubg − g − J m  (the rows ``idx_rows``: contractive, obstacles,
             separation),  lbx − x̄ ≤ Δu ≤ ubx − x̄  (on ``idx_u``).

    Returns (qp_data: x̄, p → (H, q, A, lba, uba, lbu, ubu); expand: x̄, p, Δu → (x̄ + MΔu + m, g and f there,
    the violations (bounds, strict rows, tail rows) and the separation slacks' excess there: the separation
    slacks are returned at the least value their rows need), idx_u, idx_rows, the mask of the strict rows)."""
    x, p = ocp.nlp["x"], ocp.nlp["p"]
    f, g = ocp.nlp["f"], ocp.nlp["g"]
    n = x.numel()
    idx_zs = np.concatenate(ocp.idx_z)
    if np.any(np.isfinite(ocp.lbx[idx_zs])) or np.any(np.isfinite(ocp.ubx[idx_zs])):
        raise ValueError("the RTI's condensing needs the states free of bounds")
    idx_u = np.setdiff1d(np.arange(n), idx_zs)
    idx_rows = np.setdiff1d(np.arange(g.numel()), np.concatenate([ocp.idx_init, *ocp.idx_gap]))
    du = ca.SX.sym("du", idx_u.size)
    jg = ca.jacobian(g, x)
    d = [ca.SX(0)] * n
    for j, i in enumerate(idx_u):
        d[int(i)] = du[j]
    for j, i in enumerate(ocp.idx_z[0]):  # rows z_0 − ẑ_0 = 0 (unit Jacobian)
        d[int(i)] = -g[int(ocp.idx_init[j])]
    for k, rows in enumerate(ocp.idx_gap):  # rows z_{k+1} − F(z_k, w_k) = 0 (unit Jacobian on z_{k+1})
        dvec = ca.vertcat(*d)  # Δz_{k+1} still 0 here
        dz = -(g[rows.tolist()] + ca.mtimes(jg[rows.tolist(), :], dvec))
        for j, i in enumerate(ocp.idx_z[k + 1]):
            d[int(i)] = dz[j]
    delta = ca.vertcat(*d)
    M = ca.jacobian(delta, du)
    m = ca.substitute(delta, du, ca.DM.zeros(idx_u.size))
    jr = ca.jacobian(ocp.lsq_residual, x)
    jrm = ca.mtimes(jr, M)
    h = 2.0 * ca.mtimes(jrm.T, jrm) + _PROX * ca.SX.eye(idx_u.size)
    q = 2.0 * ca.mtimes(jrm.T, ca.mtimes(jr, m)) + ca.mtimes(M.T, ca.gradient(f, x))
    jo = jg[idx_rows.tolist(), :]
    a = ca.mtimes(jo, M)
    off = g[idx_rows.tolist()] + ca.mtimes(jo, m)
    lbg, ubg = ocp.lbg[idx_rows], ocp.ubg[idx_rows]
    xu = x[idx_u.tolist()]
    qp_data = ca.Function("rti_qp_data", [x, p], [ca.densify(h), q, ca.densify(a), lbg - off, ubg - off,
                          ocp.lbx[idx_u] - xu, ocp.ubx[idx_u] - xu],
                          ["x", "p"], ["h", "q", "a", "lba", "uba", "lbx", "ubx"], {"cse": True})  # fmt: skip
    nlp_eval = ca.Function("rti_nlp", [x, p], [g, f])
    xn = x + delta
    # the separation slacks at their least value at the new point (s_j,k ← max(R − d, 0) = max(s − g_sep, 0): the
    # row is d + s − R, linear in s with slope 1): the QP set them against the LINEARISED distance, which
    # under-estimates the convex |p − c|, so after a large step they overstate what the point needs (by up to
    # metres, each costing ρ = 1e6 per metre) and hide the row's linearisation error from the violation check;
    # the excess is returned as that error (more than RTI_NONLINEAR_TOL triggers another QP, as a violation does)
    excess = ca.SX(0)
    if ocp.n_sep:
        s_idx = np.concatenate(ocp.idx_s_sep).astype(int).tolist()
        r_idx = np.concatenate(ocp.idx_sep).astype(int).tolist()
        g_sep = nlp_eval(xn, p)[0][r_idx]
        s_new = ca.fmax(xn[s_idx] - g_sep, 0.0)
        excess = ca.mmax(xn[s_idx] - s_new)
        xn = ca.SX(xn)
        xn[s_idx] = s_new
    gn, fn = nlp_eval(xn, p)
    # the checks' numbers at the point (computed here: numpy on small arrays costs more than the QP)
    # strict rows: the linear ones (exact in the QP) and those of the first stage (gap row 0, obstacles at z_1,
    # separation at p_1: exact or conservatively linearised, z_0 being fixed); the rest, the predicted tail,
    # is met to first order and refined by the next iterations
    strict = _linear_rows(ocp)
    first = [ocp.idx_gap[0], ocp.idx_obs[0] if ocp.idx_obs else [], ocp.idx_sep[0] if ocp.idx_sep else []]
    strict[np.concatenate(first).astype(int)] = True
    rows = ca.fmax(ca.DM(ocp.lbg) - gn, gn - ca.DM(ocp.ubg))
    fin = np.isfinite(ocp.lbx) | np.isfinite(ocp.ubx)  # bounded variables (the others cannot be violated)
    vx = ca.mmax(ca.fmax(ca.DM(ocp.lbx[fin]) - xn[np.flatnonzero(fin).tolist()],
                         xn[np.flatnonzero(fin).tolist()] - ca.DM(ocp.ubx[fin])))  # fmt: skip
    v_lin = ca.mmax(rows[np.flatnonzero(strict).tolist()]) if strict.any() else ca.SX(0)
    v_nl = ca.mmax(rows[np.flatnonzero(~strict).tolist()]) if (~strict).any() else ca.SX(0)
    viol = ca.fmax(ca.vertcat(vx, v_lin, v_nl, excess), 0.0)
    expand = ca.Function("rti_expand", [x, p, du], [xn, gn, fn, viol], ["x", "p", "du"], ["x_next", "g", "f", "viol"],
                         {"cse": True})  # fmt: skip
    return qp_data, expand, idx_u, idx_rows, strict


def _linear_rows(ocp: OCP) -> np.ndarray:
    """Boolean mask of the constraint rows that are linear in x (their QP row is exact)."""
    x, g = ocp.nlp["x"], ocp.nlp["g"]
    return np.array([not ca.depends_on(ca.jacobian(g[i], x), x) for i in range(g.numel())], bool)


class RTIRunner(OCPRunner):
    """One Gauss-Newton SQP-RTI step per solve, the :class:`~vehicle.control.runner.OCPRunner` contract."""

    name = "rti"
    warm_duals = False  # the QP needs no dual warm start
    cold_multistart = True  # MPC.run_solver: a cold start is also solved from the pursuit guess, lower cost wins

    def __init__(self, ocp: OCP, cfg: MPCConfig, qp: str | None = None, qp_options: dict | None = None) -> None:
        """``qp``/``qp_options``: another ``ca.conic`` back-end or options (benchmarks and tests)."""
        qp = RTI_QP if qp is None else qp
        self.ocp, self.cfg, self.qp_name = ocp, cfg, qp
        self.qp_data, self.expand, self.idx_u, self.idx_rows, self.strict_rows = qp_functions(ocp)
        # compiled C from the cache when it is on (CPF_SOLVER_CACHE / --compile), else these SX Functions
        self.qp_data, self.expand = solver_cache.compiled(self.qp_data), solver_cache.compiled(self.expand)
        opts = dict(_QP_OPTIONS.get(qp, {"error_on_fail": False})) | (qp_options or {})
        h_sp = self.qp_data.sparsity_out("h")
        a_sp = self.qp_data.sparsity_out("a")
        self.qp = ca.conic(f"lmpc_rti_{qp}", qp, {"h": h_sp, "a": a_sp}, opts)
        # the whole iteration as ONE call from Python (each call costs tens of µs): QP data → QP → point;
        # its stats() are those of the QP inside (CasADi forwards them), so the QP's status is still read
        # and one vector in and out: [x̄; p] → [x̄ + Δ; g; f; violations (bounds, linear, nonlinear, slack excess);
        # λ_u; λ_rows]
        n, ng = ocp.n_var, ocp.lbg.size
        xp = ca.MX.sym("xp", n + ocp.nlp["p"].numel())
        xs, ps = xp[:n], xp[n:]
        h, q, a, lba, uba, lbu, ubu = self.qp_data(xs, ps)
        sol = self.qp(h=h, g=q, a=a, lba=lba, uba=uba, lbx=lbu, ubx=ubu)
        xn, gn, fn, viol = self.expand(xs, ps, sol["x"])
        self.iteration = ca.Function("lmpc_rti_step", [xp], [ca.vertcat(xn, gn, fn, viol, sol["lam_x"], sol["lam_a"])])
        ends = np.cumsum([n, ng, 1, 4, self.idx_u.size, self.idx_rows.size])
        self._slices = [slice(int(a), int(b)) for a, b in zip([0, *ends[:-1]], ends, strict=True)]
        # evaluated through a FunctionBuffer into numpy arrays: no DM conversion in or out (that cost as
        # much as the QP itself, docs/decisions.md "SQP-RTI"); its stats() are the call's
        self._xp, self._out = np.zeros(xp.numel()), np.zeros(int(ends[-1]))
        self._buf, self._eval = self.iteration.buffer()
        self._buf.set_arg(0, memoryview(self._xp))
        self._buf.set_res(0, memoryview(self._out))
        self.prev: SolveResult | None = None
        self.dead = False
        self.worst_tail_violation = 0.0  # the largest tail-row violation of an accepted step
        self.qp_failures = 0  # QPs that did not report success (each one a fallback or a cold retry)
        self.call = CappedCall(cfg.solve_cap_ms)  # the capped worker thread when solve_cap_ms > 0

    def _qp_step(self, p: np.ndarray, xbar: np.ndarray) -> tuple[Any, ...]:
        """The condensed QP at x̄: (x̄ + Δ, g and f there, violations (bounds, linear, nonlinear rows), λ_u,
        λ_rows, the QP's stats)."""
        n = xbar.size
        self._xp[:n] = xbar
        self._xp[n:] = p
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"lmpc_rti_step returned {self._buf.ret()}")
        out = self._out.copy()
        finite = math.isfinite(float(out.sum()))  # one test for NaN/inf anywhere in the point, g, f, the checks
        x, g, f, viol, lam_u, lam_rows = (out[s] for s in self._slices)
        return x, g, float(f[0]), viol, lam_u, lam_rows, finite, self._buf.stats()

    def _iterate(self, p: np.ndarray, xbar: np.ndarray) -> tuple[Any, ...]:
        """One QP; while its full step violates a nonlinear row by more than ``RTI_NONLINEAR_TOL`` (a
        transient: a jump of the reference) and the QP succeeded, another QP linearised at x̄ +
        ``RTI_DAMPING``·Δ, at most ``RTI_MAX_QPS`` in all (so the step's cost stays bounded); without a
        previous solution (cold start) until the step is below ``RTI_COLD_STEP_TOL``, at most
        ``RTI_COLD_QPS``. Returns the last QP's numbers (its full step, with g and f there) and the count."""
        xd = xbar
        cold = self.prev is None  # no previous solution: iterate this first problem to convergence
        n_qp = max(1, min(RTI_COLD_QPS if cold else RTI_MAX_QPS, self.cfg.max_iter))
        for i in range(n_qp):
            out = self._qp_step(p, xd)
            x, viol, finite, stats = out[0], out[3], out[-2], out[-1]
            if not stats.get("success", False) or i == n_qp - 1 or not finite:
                break
            nonlinear = max(viol[2], viol[3])  # a tail row's violation, or the separation slacks' excess
            if (cold and np.max(np.abs(x - xd)) > RTI_COLD_STEP_TOL) or (not cold and nonlinear > RTI_NONLINEAR_TOL):
                xd = xd + RTI_DAMPING * (x - xd)  # the next QP at a damped step (a full one can 2-cycle)
            else:
                break
        return (*out, i + 1)

    def solve(
        self,
        p: np.ndarray,
        x_guess: np.ndarray,
        lam_x: np.ndarray | None = None,
        lam_g: np.ndarray | None = None,
    ) -> SolveResult:
        """One RTI step from ``x_guess`` at parameters ``p``; thread CPU time; classified like an NLP solve."""
        del lam_x, lam_g  # the QP needs no dual warm start
        refused = self.refusal(p, x_guess)
        if refused is not None:
            return refused
        timed = self.timed(lambda: self._iterate(p, x_guess))
        if isinstance(timed, SolveResult):
            return timed
        out, ms = timed
        if isinstance(out, RuntimeError):
            self.qp_failures += 1
            return self.failed(SolveStatus.SOLVER_ERROR, ms, str(out).splitlines()[0])
        x, g, f, viol, lx, la, finite, stats, n_qp = out
        detail = str(stats.get("unified_return_status", stats.get("return_status", "")))
        lam_x = np.zeros(self.ocp.n_var)
        lam_x[self.idx_u] = lx
        lam_g = np.zeros(self.ocp.lbg.size)
        lam_g[self.idx_rows] = la
        res = SolveResult(x=x, lam_x=lam_x, lam_g=lam_g, g=g, f=f, status=SolveStatus.SUCCESS,
                          iterations=n_qp, solve_ms=ms, detail=detail)  # fmt: skip
        if not stats.get("success", False):
            self.qp_failures += 1
            low = detail.lower()
            res.status = (SolveStatus.INFEASIBLE if "infeas" in low
                          else SolveStatus.MAX_ITER if "iter" in low or "limit" in low
                          else SolveStatus.SOLVER_ERROR)  # fmt: skip
        elif not finite:
            res.status = SolveStatus.NOT_FINITE
        elif max(viol[0], viol[1]) > FEAS_TOL or viol[2] > RTI_TAIL_TOL:
            res.status = SolveStatus.VIOLATION
        if res.status is SolveStatus.SUCCESS:
            self.worst_tail_violation = max(self.worst_tail_violation, float(viol[2]))
        return res


def violations(ocp: OCP, x: np.ndarray, g: np.ndarray, linear: np.ndarray) -> tuple[float, float, float]:
    """(bounds, linear rows, nonlinear rows): the largest violation of each at a point."""
    vx = max(float(np.max(ocp.lbx - x, initial=0.0)), float(np.max(x - ocp.ubx, initial=0.0)))
    viol = np.maximum(ocp.lbg - g, g - ocp.ubg)
    vlin = float(np.max(viol[linear], initial=0.0))
    vnl = float(np.max(viol[~linear], initial=0.0))
    return vx, max(vlin, 0.0), max(vnl, 0.0)
