"""Tests of the real-time iteration ``mpc.solver = "rti"`` (vehicle/control/rti.py) against a second code path:
the converged solver fatrop on the same step problems, the NLP's own cost for the least-squares
residuals, a numpy check of the violations, the fallback policy (docs/model.md#fallback) on real QP failures and NaN
input, and a short fleet run over real processes repeated byte for byte."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from fleet.model.paths import Circle, Line, SpeedProfile
from fleet.scenario.collision import CollisionConfig
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC, make_runner
from vehicle.control.ocp import separation_slack_guess
from vehicle.control.rti import RTIRunner, violations
from vehicle.control.runner import SolveStatus

TS = 0.2
CIRCLE = Circle(center=(0.0, 0.0), radius=30.0)  # 1b
LINE = Line(origin=(30.0, 30.0), direction=(0.7, 0.7))  # 2a
OBSTACLE_2A = (72.0, 72.0, 2.5)


def make(variant=Controller.LMPC, *, path=CIRCLE, obstacles=(), separation=None, **cfg) -> MPC:
    cfg.setdefault("solve_cap_ms", 0.0)
    return MPC(path=path, speed=SpeedProfile(unit="mps", base=1.0), gains=FLCGains(delta=-0.2), inputs=InputSet(),
               cfg=MPCConfig(**cfg), obstacles=obstacles, control_step_s=TS, variant=variant,
               separation=separation)  # fmt: skip


def inp(eta, gamma) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=0.0, current=(0.05, -0.02), gamma=gamma, u_c=0.0)


# step problems: (variant, path, obstacles, pose, γ, steps of fatrop's closed loop before the problem)
CASES = {
    "1b-lmpc-start": (Controller.LMPC, CIRCLE, (), (28.0, 5.0, 1.7), 0.1, 0),
    "1b-lmpc-tracking": (Controller.LMPC, CIRCLE, (), (28.0, 5.0, 1.7), 0.1, 40),
    "1b-lmpc-vt": (Controller.LMPC_VT, CIRCLE, (), (31.0, -2.0, 1.5), 0.0, 10),
    "2a-lmpc-obstacle": (Controller.LMPC, LINE, (OBSTACLE_2A,), (62.0, 66.0, 0.9), 40.0, 0),
    "1b-mpc": (Controller.MPC, CIRCLE, (), (25.0, 3.0, 2.0), 0.2, 5),
}


def step_problem(name):
    """The fatrop MPC after ``steps`` of its own closed loop (Euler plant) and the next step's problem."""
    variant, path, obstacles, eta, g, steps = CASES[name]
    mpc = make(variant, path=path, obstacles=obstacles, guess="warm", solver="fatrop")
    eta = np.array(eta, float)
    for _ in range(steps):
        out = mpc.step(inp(eta, g))
        c, s = math.cos(eta[2]), math.sin(eta[2])
        eta = eta + TS * np.array([out.u_d * c + 0.05, out.u_d * s - 0.02, out.r_d])
        g += TS * out.telemetry["gamma_dot"]
    x = inp(eta, g)
    prob = mpc.problem(x)
    return mpc, prob, x


def test_rti_is_a_solver_name_and_a_bad_name_is_refused():
    MPCConfig(solver="rti").validate()
    with pytest.raises(FieldError, match="solver"):
        MPCConfig(solver="rtii").validate()
    with pytest.raises(FieldError, match="shadow_solver"):
        MPCConfig(shadow_solver="rti ").validate()


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC, Controller.LMPC_VT])
def test_least_squares_residuals_are_the_cost(variant):
    """f(x, p) = |r(x, p)|² + ℓ(x) at random points: the residuals Gauss-Newton uses are the OCP's cost."""
    mpc = make(variant, path=LINE, obstacles=(OBSTACLE_2A,))
    ocp = mpc.ocp
    x, p = ocp.nlp["x"], ocp.nlp["p"]
    fn = ca.Function("f", [x, p], [ocp.nlp["f"], ca.sumsqr(ocp.lsq_residual) + ocp.lsq_linear])
    rng = np.random.default_rng(3)
    prob = mpc.problem(inp((60.0, 64.0, 0.8), 40.0))
    for _ in range(20):
        xv = mpc.cold_guess(prob, (0.05, -0.02)) + rng.normal(0.0, 3.0, ocp.n_var)
        xv[ocp.idx_s] = np.abs(xv[ocp.idx_s])
        f, lsq = (float(v) for v in fn(xv, prob.p))
        assert lsq == pytest.approx(f, rel=1e-10, abs=1e-9)


@pytest.mark.parametrize("name", list(CASES))
def test_rti_iterated_at_a_fixed_parameter_reaches_the_fatrop_solution(name):
    mpc, prob, x = step_problem(name)
    ref = mpc.solver.solve(prob.p, mpc.cold_guess(prob, x.current))
    assert ref.status is SolveStatus.SUCCESS
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    assert isinstance(rti, RTIRunner)
    rti.prev = ref  # a warm runner: each call is one real-time iteration (a cold one would converge by itself)
    xk = mpc.cold_guess(prob, x.current)
    for _ in range(60):
        res = rti.solve(prob.p, xk)
        assert res.status is SolveStatus.SUCCESS, res.detail
        step = np.max(np.abs(res.x - xk))
        xk = res.x
        if step < 1e-9:
            break
    assert step < 1e-7  # a fixed point …
    w = mpc.ocp.idx_w[0]
    assert np.max(np.abs(xk[w] - ref.x[w])) < 1e-4  # … with fatrop's first control …
    assert np.max(np.abs(xk - ref.x)) < 1e-3  # … and plan (fatrop stops at tol 1e-6)
    # the cost at fatrop's point with its slacks clipped into s ≥ 0 (it stops ~1e-8 outside, and ρ = 1e5)
    ocp = mpc.ocp
    x_ref = ref.x.copy()
    slacks = np.concatenate([ocp.idx_s, *ocp.idx_s_sep]).astype(int)
    x_ref[slacks] = np.maximum(x_ref[slacks], 0.0)
    f_ref = float(ca.Function("f", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["f"]])(x_ref, prob.p))
    assert res.f == pytest.approx(f_ref, rel=1e-6, abs=1e-8)
    # the violations the RTI reports are those of a numpy check of the same point
    lin = np.array([not ca.depends_on(ca.jacobian(mpc.ocp.nlp["g"][i], mpc.ocp.nlp["x"]), mpc.ocp.nlp["x"])
                    for i in range(mpc.ocp.lbg.size)])  # fmt: skip
    assert max(violations(mpc.ocp, res.x, res.g, lin)) < 1e-6


@pytest.mark.parametrize("name", ["1b-lmpc-tracking", "2a-lmpc-obstacle", "1b-lmpc-vt"])
def test_one_rti_step_from_the_converged_solution_stays_there(name):
    mpc, prob, x = step_problem(name)
    ref = mpc.solver.solve(prob.p, mpc.cold_guess(prob, x.current))
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    rti.prev = ref  # warm: one QP
    res = rti.solve(prob.p, ref.x)
    assert res.status is SolveStatus.SUCCESS and res.iterations == 1
    assert np.max(np.abs(res.x - ref.x)) < 1e-4  # fatrop's point is optimal to ~1e-6


def test_rti_drives_the_closed_loop_like_fatrop():
    """1b L-MPC, 30 s of an Euler closed loop: the RTI's loop ends where fatrop's does (its first control
    deviates only in the transient), with no fallback, and keeps the contractive bound as often."""
    runs = {}
    for solver in ("fatrop", "rti"):
        mpc = make(solver=solver)
        eta, g, above = np.array([28.0, 5.0, 1.7]), 0.1, 0
        for _ in range(150):
            out = mpc.step(inp(eta, g))
            tel = out.telemetry
            above += tel["vdot"] > tel["vdot_bound"] + tel["slack"] + 1e-6
            c, s = math.cos(eta[2]), math.sin(eta[2])
            eta = eta + TS * np.array([out.u_d * c + 0.05, out.u_d * s - 0.02, out.r_d])
            g += TS * tel["gamma_dot"]
        p = np.array([float(v) for v in CIRCLE.p(g)])
        runs[solver] = (float(np.hypot(*(eta[:2] - p))), mpc.fallbacks, above)
    (e_f, fb_f, ab_f), (e_r, fb_r, ab_r) = runs["fatrop"], runs["rti"]
    assert fb_r == fb_f == 0
    assert ab_r == ab_f == 0
    assert e_r == pytest.approx(e_f, rel=0.05)


def test_a_cold_start_converges_and_takes_the_better_basin():
    """The 1b start (35, 35, 0), ψ = 0, the circle 19.5 m away: the FLC guess turns left (a local minimum of
    cost ≈ 23380), the right turn costs ≈ 23020; the cold RTI, converged from both the FLC and the pursuit
    guess, returns fatrop's right turn."""
    CASES["1b-start-far"] = (Controller.LMPC, CIRCLE, (), (35.0, 35.0, 0.0), 0.0, 0)
    mpc, prob, x = step_problem("1b-start-far")
    ref = mpc.solver.solve(prob.p, mpc.cold_guess(prob, x.current))
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    res = mpc.run_solver(rti, prob, x.current)
    assert res.status is SolveStatus.SUCCESS and res.iterations > 1
    w = mpc.ocp.idx_w[0]
    assert np.max(np.abs(res.x[w] - ref.x[w])) < 1e-4
    assert res.f == pytest.approx(ref.f, rel=1e-6)
    single = rti.solve(prob.p, mpc.cold_guess(prob, x.current))  # warm now: one iteration from the FLC guess
    assert single.iterations <= 4


# ---- with the separation rows of two neighbours ([collision]) ---------------------------------

ALONG_X = Line(origin=(0.0, 0.0), direction=(1.0, 0.0))
N_SEP = 10  # the default horizon


def two_neighbour_mpc(centres, radii) -> MPC:
    """The L-MPC on the x axis at (0, 0, 0) with two neighbour slots set (centres (2, N, 2), radii (2, N))."""
    mpc = MPC(path=ALONG_X, speed=SpeedProfile(unit="mps", base=1.0), gains=FLCGains(delta=-0.2), inputs=InputSet(),
              cfg=MPCConfig(solve_cap_ms=0.0), control_step_s=TS, variant=Controller.LMPC,
              separation=CollisionConfig(enabled=True))  # fmt: skip
    mpc.set_neighbours(centres, radii)
    return mpc


def neighbour_distances(mpc: MPC, x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """|p_{k+1} − c_j,k| (2, N) of a decision vector's plan."""
    p = np.stack([x[mpc.ocp.idx_z[k + 1][:2]] for k in range(mpc.ocp.n_stages)])
    return np.stack([np.hypot(*(p - c).T) for c in centres])


def test_rti_iterated_with_two_neighbours_reaches_fatrop_solution_and_separation():
    """Two neighbour slots on: one crossing the path 3 m ahead (R = 3 m, its row binding at the optimum), one
    parked off the path (R = 2.5 m). The RTI iterated at the fixed parameters from the cold guess (which runs
    through the crossing neighbour: slack ≈ 10 m), with the runner's own damping of repeated QPs, reaches
    fatrop's point: the same first control, plan, cost and closest approach to each neighbour."""
    k = TS * np.arange(1, N_SEP + 1)
    centres = np.stack([np.c_[3.0 + 0 * k, -2.5 + k], np.c_[5.0 + 0 * k, 2.6 + 0 * k]])
    radii = np.stack([np.full(N_SEP, 3.0), np.full(N_SEP, 2.5)])
    mpc = two_neighbour_mpc(centres, radii)
    x = OuterInput(eta=np.zeros(3), v_r=0.0, current=(0.0, 0.0), gamma=0.5, u_c=0.0)
    prob = mpc.problem(x)
    guess = mpc.cold_guess(prob, x.current)
    slacks = np.concatenate(mpc.ocp.idx_s_sep)
    assert guess[slacks].sum() > 5.0  # the guess drives through the crossing neighbour
    ref = mpc.solver.solve(prob.p, guess)
    assert ref.status is SolveStatus.SUCCESS
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    rti.prev = ref  # warm: each call is one real-time iteration (more QPs only on its own transient rule)
    xk = guess
    for _ in range(200):
        res = rti.solve(prob.p, xk)
        assert res.status is SolveStatus.SUCCESS, res.detail
        step = np.max(np.abs(res.x - xk))
        xk = xk + 0.5 * (res.x - xk)  # damped, as the runner damps its repeated QPs (full steps can 2-cycle)
        if step < 1e-8:
            break
    assert step < 1e-7
    w = mpc.ocp.idx_w[0]
    assert np.max(np.abs(res.x[w] - ref.x[w])) < 1e-3
    assert np.max(np.abs(res.x - ref.x)) < 1e-3
    ocp = mpc.ocp  # fatrop's cost with its slacks clipped into s ≥ 0 (it stops ~1e-8 outside, ρ = 1e6 per metre)
    x_ref = ref.x.copy()
    x_ref[slacks] = np.maximum(x_ref[slacks], 0.0)
    x_ref[ocp.idx_s] = np.maximum(x_ref[ocp.idx_s], 0.0)
    f_ref = float(ca.Function("f", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["f"]])(x_ref, prob.p))
    assert res.f == pytest.approx(f_ref, rel=1e-6)
    d_rti, d_ref = neighbour_distances(mpc, res.x, centres), neighbour_distances(mpc, ref.x, centres)
    assert np.max(np.abs(d_rti.min(axis=1) - d_ref.min(axis=1))) < 1e-3
    assert d_ref[0].min() == pytest.approx(3.0, abs=1e-3)  # the crossing neighbour's row is active …
    assert np.max(np.abs(res.x[slacks])) < 1e-6  # … and met without slack


@pytest.mark.parametrize("at", [(2.0, 0.3), (2.5, 0.05), (3.0, -0.2)])
def test_each_separation_slack_the_rti_returns_is_the_least_its_row_needs(at):
    """A neighbour appears on the plan (parked 2–3 m ahead, R = 3 m) after a step without one: one warm RTI
    solve from that plan. The QP sets the slacks against the linearised distance, which under-estimates the
    convex |p − c|; at the returned point every slack is the least its row needs (s = 0 or the row d + s − R
    active, read from the returned g: min(s, g − lbg) = 0) and the returned cost is the NLP's there."""
    centres, radii = np.zeros((2, N_SEP, 2)), np.zeros((2, N_SEP))
    mpc = two_neighbour_mpc(centres, radii)
    x = OuterInput(eta=np.zeros(3), v_r=0.0, current=(0.0, 0.0), gamma=0.5, u_c=0.0)
    prob = mpc.problem(x)
    free = mpc.solver.solve(prob.p, mpc.cold_guess(prob, x.current))  # no neighbour yet
    centres[0], radii[0] = np.asarray(at, float), 3.0
    mpc.set_neighbours(centres, radii)
    prob = mpc.problem(x)
    rti = make_runner("rti", mpc.ocp, mpc.cfg)
    rti.prev = free
    res = rti.solve(prob.p, separation_slack_guess(mpc.ocp, free.x.copy(), prob.p[mpc.ocp.p_sep]))
    assert res.status is SolveStatus.SUCCESS
    ocp = mpc.ocp
    s = res.x[np.concatenate(ocp.idx_s_sep)]
    row = res.g[np.concatenate(ocp.idx_sep)] - ocp.lbg[np.concatenate(ocp.idx_sep)]
    assert np.max(np.minimum(s, row)) < 1e-9
    assert np.min(s) >= 0.0 and np.min(row) > -1e-4
    f = ca.Function("f", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["f"]])
    assert res.f == pytest.approx(float(f(res.x, prob.p)), rel=1e-12)


def test_a_failed_qp_falls_back_to_the_flc_law_and_is_counted():
    """A QP back-end that cannot finish (qrqp capped at one iteration): status not SUCCESS, the saturated
    FLC law applied, the fallback counted; the runner counts its QP failures."""
    mpc = make(solver="rti", retry_cold=False)
    mpc.solver = RTIRunner(mpc.ocp, mpc.cfg, qp="qrqp", qp_options={"max_iter": 1})
    x = inp((28.0, 5.0, 1.7), 0.1)
    out = mpc.step(x)
    tel = out.telemetry
    assert tel["solver_status"] in (float(SolveStatus.MAX_ITER), float(SolveStatus.SOLVER_ERROR))
    assert tel["fallback"] == 1.0 and mpc.fallbacks == 1 and mpc.solver.qp_failures >= 1
    prob = mpc.last_problem
    assert (out.u_d, out.r_d) == pytest.approx(prob.fallback)
    # with the cold retry on, a failed QP is tried once more (counted again) before the fallback
    mpc2 = make(solver="rti")
    mpc2.solver = RTIRunner(mpc2.ocp, mpc2.cfg, qp="qrqp", qp_options={"max_iter": 1})
    mpc2.step(x)
    mpc2.step(x)
    assert mpc2.fallbacks == 2


def test_non_finite_input_never_reaches_the_qp_and_is_counted():
    mpc = make(solver="rti")
    out = mpc.step(inp((28.0, float("nan"), 1.7), 0.1))
    assert out.telemetry["solver_status"] == float(SolveStatus.BAD_INPUT)
    assert mpc.fallbacks == 1 and mpc.solver.qp_failures == 0
    prob = mpc.problem(inp((28.0, 5.0, 1.7), 0.1))
    bad = prob.p.copy()
    bad[0] = np.inf
    res = mpc.solver.solve(bad, mpc.cold_guess(prob, (0.05, -0.02)))
    assert res.status is SolveStatus.BAD_INPUT
    assert mpc.solver.qp_failures == 0


def test_short_fleet_run_with_rti_completes_and_repeats_byte_for_byte(tmp_path):
    procs = {name: subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", "1b", "--controller", "lmpc", "--set",
                                     'vehicles.*.mpc.solver="rti"', "--duration", "5", "--out", str(tmp_path / name),
                                     "--no-rrd", "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in ("a", "b")}  # both at once: the same trace whatever the other one does to the load
    traces = []
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=150)
        assert proc.returncode == 0, err  # a failed verdict exits 0 (5 s is too short to reach the path)
        m = json.loads((tmp_path / name / "metrics.json").read_text())
        assert m["status"] == "completed"
        v = m["vehicles"]["asc1"]
        assert v["samples"] == 25 and v["fallbacks"] == 0
        assert v["backup_solves"] == 0  # reported (the backup's steps are no fallbacks: tests/test_mpc.py)
        traces.append((tmp_path / name / "trace.csv").read_bytes())
    assert traces[0] == traces[1]


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC, Controller.LMPC_VT])
def test_the_default_solver_is_the_rti_where_it_was_validated_and_fatrop_elsewhere(variant):
    """``mpc.solver`` unset: the RTI for the MPC, the L-MPC and the L-MPC-VT with the kinematic prediction
    model (validated against fatrop closed loop, docs/benchmarks.md "SQP-RTI"), fatrop for the sway
    prediction models and an OCP with collision avoidance's separation rows; a solver given always wins."""
    assert make(variant).solver_name == "rti"
    assert make(variant, model="sway").solver_name == "fatrop"
    sep = CollisionConfig(enabled=True)
    assert make(variant, separation=sep).solver_name == "fatrop"
    assert make(variant, solver="ipopt").solver_name == "ipopt"
    assert make(variant, separation=sep, solver="rti").solver_name == "rti"
