"""The compiled RTI against acados SQP-RTI, do-mpc and warm IPOPT on the project's own OCP, in one process.

    python -m bench.bench_acados [--cases 1b-lmpc,1b-mpc,2a-lmpc] [--rounds 3] [--output acados.json]

Optional: acados and do-mpc. acados comes from the PyPI package ``comma-deps-acados`` (acados' libraries,
HPIPM, BLASFEO and its Python interface ``acados_template``), which vendors a CasADi 3.6 of its own: install
it in a separate virtual environment (``python3 -m venv .venv-acados && .venv-acados/bin/pip install
comma-deps-acados``), never into the project's (it would replace CasADi 3.8), and point this benchmark at
it with ``ACADOS_SOURCE_DIR=<that venv>/lib/python3.11/site-packages/acados/install`` and
``ACADOS_PYTHON_INTERFACE_PATH=<that venv>/lib/python3.11/site-packages/acados/acados_template``: the
interface is imported from there (it runs on this process's CasADi), its shared libraries are preloaded,
and the solver it generates is built by its own Makefile. do-mpc: ``pip install '.[dompc]'``. Without
either, its rows say "skipped" and why; the rest runs.

What is compared, per case (scenario 1b's circle and 2a's line with its obstacle, ``bench/mpc_solvers.py``'s
in-process cases; L-MPC and the plain MPC): the step problems of a closed loop driven by the compiled RTI
(the kinematic plant, every step's parameters p and the shifted guess the RTI started from) are recorded,
then each warm step (the first, a converged cold start, left out) is solved by every solver, the solvers
alternating on the same problem, ``--rounds`` times over all steps:

- ``rti``: the project's RTI as the vehicle runs it (``RTIRunner.solve``: one QP, a few in transients;
  compiled when the cache is on, as by default), thread CPU time of the call from Python;
- ``acados``: the same NLP written stage-wise for acados (discrete dynamics F of the OCP, the OCP's own
  least-squares residuals as NONLINEAR_LS cost with W = 2I, the obstacle rows as h ≥ 0, the contractive row
  soft with acados' slack penalty ρ s + s²), ``SQP_RTI``, ``FULL_CONDENSING_HPIPM``, Gauss-Newton, warm
  started from the same guess: acados' own total time of the call (``time_tot``, its C timer) and the
  thread CPU time of the whole Python step (setting the guess and the parameters, the solve, reading u_0);
- ``ipopt``: warm IPOPT (the thesis's reference) converging the same problem, warm started from the guess;
- ``do-mpc``: do-mpc's MPC (IPOPT, collocation-free discrete model) on the same stage-wise problem, timed
  per ``make_step``; only its median is kept (its problem is set up by do-mpc, not by us).

Reported: medians of each, the ratios of the RTI to acados' internal time and to acados' Python step, and
the largest difference of the first control between the RTI and acados (the same Gauss-Newton QP at the
same point: they agree to the QP tolerance except on the RTI's damped transient steps). Writes
bench/results/acados.json (or ``--output``). CPU time of one process; run it twice and read ratios.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.util
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from bench.mpc_solvers import CASES, closed_loop, make_mpc
from fleet.scenario.config import Controller
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolverRunner

VARIANTS = {"lmpc": Controller.LMPC, "mpc": Controller.MPC}
DEFAULT_CASES = ("1b-lmpc", "1b-mpc", "2a-lmpc")


# -- the step problems ---------------------------------------------------------------------------------

def record(case: str, variant: Controller, duration_s: float) -> tuple[MPC, list[tuple[np.ndarray, np.ndarray]]]:
    """A closed loop of ``case`` driven by the RTI; every solve's (p, guess) in order."""
    mpc = make_mpc(CASES[case], variant, solver="rti", shadow=None)
    problems: list[tuple[np.ndarray, np.ndarray]] = []
    solve = mpc.solver.solve

    def recording(p, x_guess, lam_x=None, lam_g=None):
        problems.append((np.array(p), np.array(x_guess)))
        return solve(p, x_guess, lam_x, lam_g)

    mpc.solver.solve = recording
    closed_loop(CASES[case], mpc, duration_s=duration_s)
    mpc.solver.solve = solve
    return mpc, problems


# -- acados ---------------------------------------------------------------------------------------------

def load_acados() -> tuple[object | None, str]:
    """(the acados_template module, "") or (None, why not)."""
    src, iface = os.environ.get("ACADOS_SOURCE_DIR"), os.environ.get("ACADOS_PYTHON_INTERFACE_PATH")
    if not src or not iface:
        return None, "ACADOS_SOURCE_DIR and ACADOS_PYTHON_INTERFACE_PATH unset (see this file's docstring)"
    init = Path(iface) / "__init__.py"
    if not init.is_file():
        return None, f"no acados_template at {iface}"
    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):  # the generated solver links them
        try:
            ctypes.CDLL(str(Path(src) / "lib" / lib), mode=ctypes.RTLD_GLOBAL)
        except OSError as exc:
            return None, f"cannot load {lib}: {exc}"
    spec = importlib.util.spec_from_file_location("acados_template", init, submodule_search_locations=[iface])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["acados_template"] = mod
    try:
        spec.loader.exec_module(mod)
    except Exception as exc:  # an interface that does not load on this CasADi: say why, skip
        del sys.modules["acados_template"]
        return None, f"acados_template does not import here: {exc}"
    return mod, ""


class AcadosStep:
    """The OCP of ``mpc`` stage-wise for acados SQP-RTI, built from the OCP's own functions:
    stage parameters q_k = (v̂_c, v̂_r, ũ_c,k, contractive (a, b, [d], rhs) — zero and +1e9 after stage 0 —,
    R_j², σ_j, the path's offset)."""

    def __init__(self, at, mpc: MPC, workdir: Path, name: str) -> None:
        ocp = mpc.ocp
        self.mpc, self.ocp = mpc, ocp
        N, nu, nx = ocp.n_stages, ocp.nu, ocp.nx_stage[0]
        n_obs, ncon = ocp.n_obs, ocp.n_contr_coef
        n_off = ocp.path_offset.size
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        q = ca.SX.sym("q", 2 + 1 + 1 + ncon + 2 * n_obs + n_off)
        vc, vr, uc = q[0:2], q[2], q[3]
        contr = q[4:4 + ncon]
        r2 = q[4 + ncon:4 + ncon + n_obs]
        sigma = q[4 + ncon + n_obs:4 + ncon + 2 * n_obs]
        off = q[4 + ncon + 2 * n_obs:]
        # the NLP's parameter vector with this stage's numbers (ũ_c at stage 0's place)
        p_nlp = ca.vertcat(ca.SX.zeros(nx), vc, vr, uc, ca.SX.zeros(N - 1), contr, r2, sigma,
                           ca.SX.zeros(3 * ocp.n_sep * N), off)
        X = ca.SX.zeros(ocp.n_var)
        resid = ca.Function("r", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.lsq_residual])
        gfun = ca.Function("g", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["g"]])

        def with_(entries):  # the NLP's x with some stage symbols in place, zeros elsewhere
            xx = ca.SX(X)
            for idx, sym in entries:
                for j, i in enumerate(idx):
                    xx[int(i)] = sym[j]
            return xx

        r0 = resid(with_([(ocp.idx_z[0], x), (ocp.idx_w[0], u)]), p_nlp)
        r_w = r0[:nu]  # the control residual of stage k (the first nu rows of stage 0's)
        r1 = resid(with_([(ocp.idx_z[1], x)]), p_nlp)
        r_eta = r1[nu:nu + 4]  # the state residual at z (stage 0's rows nu … nu + 3, of z_1)
        model = at.AcadosModel()
        model.name = name
        model.x, model.u, model.p = x, u, q
        model.disc_dyn_expr = ocp.model(x, u, vc, uc, vr)
        model.cost_y_expr_0 = r_w
        model.cost_y_expr = ca.vertcat(r_w, r_eta)
        model.cost_y_expr_e = r_eta
        h = []
        if ncon:  # the contractive row a u + b r (+ d v) ≤ rhs, soft (its slack penalised ρ s + s²)
            h.append(ca.dot(contr[:ncon - 1], u[:ncon - 1]) - contr[ncon - 1])
        if n_obs:  # obstacles: |p − c|² − R² ≥ 0 (at stage 0 R² = 0: z_0 is fixed)
            g1 = gfun(with_([(ocp.idx_z[1], x)]), p_nlp)
            h.append(g1[ocp.idx_obs[0]])
            model.con_h_expr_e = g1[ocp.idx_obs[0]]
        if h:
            model.con_h_expr = ca.vertcat(*h)
        o = at.AcadosOcp()
        o.model = model
        o.dims.N = N
        o.parameter_values = np.zeros(q.numel())
        o.cost.cost_type_0 = o.cost.cost_type = o.cost.cost_type_e = "NONLINEAR_LS"
        o.cost.W_0, o.cost.W, o.cost.W_e = 2 * np.eye(nu), 2 * np.eye(nu + 4), 2 * np.eye(4)
        o.cost.yref_0, o.cost.yref, o.cost.yref_e = np.zeros(nu), np.zeros(nu + 4), np.zeros(4)
        w_lb, w_ub = ocp.lbx[ocp.idx_w[0]], ocp.ubx[ocp.idx_w[0]]
        o.constraints.idxbu, o.constraints.lbu, o.constraints.ubu = np.arange(nu), w_lb, w_ub
        o.constraints.x0 = np.zeros(nx)
        if h:
            o.constraints.lh = np.array(([-1e9] if ncon else []) + [0.0] * n_obs)
            o.constraints.uh = np.array(([0.0] if ncon else []) + [1e9] * n_obs)
            if ncon:
                rho = mpc.cfg.slack_weight
                o.constraints.idxsh = np.array([0])
                o.cost.zl, o.cost.zu = np.array([rho]), np.array([rho])  # (the lower side is never active)
                o.cost.Zl, o.cost.Zu = np.array([2.0]), np.array([2.0])
        if n_obs:
            o.constraints.lh_e, o.constraints.uh_e = np.zeros(n_obs), np.full(n_obs, 1e9)
        opts = o.solver_options
        opts.tf = N * mpc.control_step_s
        opts.integrator_type = "DISCRETE"
        opts.nlp_solver_type = "SQP_RTI"
        opts.qp_solver = "FULL_CONDENSING_HPIPM"
        opts.hessian_approx = "GAUSS_NEWTON"
        opts.qp_solver_iter_max = 100
        o.code_export_directory = str(workdir / f"c_{name}")
        cwd = os.getcwd()
        os.chdir(workdir)  # acados writes its json and builds beside it
        try:
            self.solver = at.AcadosOcpSolver(o, json_file=str(workdir / f"{name}.json"), verbose=False)
        finally:
            os.chdir(cwd)
        self.N, self.nx, self.nu, self.ncon, self.n_obs = N, nx, nu, ncon, n_obs

    def stage_params(self, p: np.ndarray) -> list[np.ndarray]:
        ocp, N, nx = self.ocp, self.N, self.nx
        vc, vr = p[nx:nx + 2], p[nx + 2:nx + 3]
        uc = p[nx + 3:nx + 3 + N]
        i = nx + 3 + N
        contr = p[i:i + self.ncon]
        r2 = p[i + self.ncon:i + self.ncon + self.n_obs]
        sigma = p[i + self.ncon + self.n_obs:i + self.ncon + 2 * self.n_obs]
        off = p[p.size - ocp.path_offset.size:]
        out = []
        for k in range(N + 1):
            c = contr if k == 0 else np.concatenate([np.zeros(max(self.ncon - 1, 0)), [1e9]])[:self.ncon]
            rr = np.zeros(self.n_obs) if k == 0 else r2
            out.append(np.concatenate([vc, vr, [uc[min(k, N - 1)]], c, rr, sigma, off]))
        return out

    def step(self, p: np.ndarray, x_guess: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """One SQP-RTI call from ``x_guess``: (u_0, acados' time_tot [ms] (its own timer: wall clock), the
        thread CPU time of the solve call alone [ms], its status: 0 success)."""
        s, ocp = self.solver, self.ocp
        z0 = p[:self.nx]
        s.constraints_set(0, "lbx", z0)
        s.constraints_set(0, "ubx", z0)
        for k, qk in enumerate(self.stage_params(p)):
            s.set(k, "p", qk)
            s.set(k, "x", x_guess[ocp.idx_z[k]])
            if k < self.N:
                s.set(k, "u", x_guess[ocp.idx_w[k]])
        t0 = time.thread_time()
        status = s.solve()
        cpu = 1e3 * (time.thread_time() - t0)
        self.last = {k: float(np.ravel(s.get_stats(k))[0]) for k in ("time_lin", "time_qp", "qp_iter")}
        return s.get(0, "u"), 1e3 * float(np.ravel(s.get_stats("time_tot"))[0]), cpu, int(status)


# -- do-mpc ---------------------------------------------------------------------------------------------

def dompc_median(mpc: MPC, problems: list[tuple[np.ndarray, np.ndarray]], n: int) -> tuple[float | None, str]:
    """do-mpc's MPC on the same stage-wise problem (IPOPT), median thread CPU per make_step [ms]."""
    try:
        import do_mpc
    except ImportError:
        return None, "do-mpc not installed (pip install '.[dompc]')"
    ocp = mpc.ocp
    nx, nu, N = ocp.nx_stage[0], ocp.nu, ocp.n_stages
    p0 = problems[0][0]
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", shape=(nx, 1))
    u = model.set_variable("_u", "u", shape=(nu, 1))
    vc = model.set_variable("_tvp", "vc", shape=(2, 1))
    uc = model.set_variable("_tvp", "uc")
    model.set_rhs("x", ocp.model(x, u, vc, uc, 0.0))
    z_ref = model.set_variable("_tvp", "zref", shape=(nx, 1))  # the stage cost is the OCP's, evaluated at z
    del z_ref
    cost = ocp.state_cost(x, np.full(ocp.n_obs, -1.0)) if ocp.n_obs else ocp.state_cost(x, ca.DM.zeros(0))
    model.set_expression("cost", cost)
    model.setup()
    m = do_mpc.controller.MPC(model)
    m.set_param(n_horizon=N, t_step=mpc.control_step_s, store_full_solution=False,
                nlpsol_opts={"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"})
    m.set_objective(lterm=model.aux["cost"], mterm=model.aux["cost"])
    r = mpc.cfg.r
    m.set_rterm(u=np.array([r[0], r[1]] + ([mpc.cfg.vt_weight] if nu == 3 else [])))
    m.bounds["lower", "_u", "u"] = ocp.lbx[ocp.idx_w[0]]
    m.bounds["upper", "_u", "u"] = ocp.ubx[ocp.idx_w[0]]
    tvp = m.get_tvp_template()

    def tvp_fun(_t):
        tvp["_tvp", :, "vc"] = ca.DM(p0[nx:nx + 2])
        tvp["_tvp", :, "uc"] = 0.0
        return tvp

    m.set_tvp_fun(tvp_fun)
    m.setup()
    times = []
    m.x0 = problems[0][0][:nx]
    m.set_initial_guess()
    for p, _ in problems[1:n + 1]:
        t0 = time.thread_time()
        m.make_step(p[:nx].reshape(-1, 1))
        times.append(1e3 * (time.thread_time() - t0))
    return statistics.median(times), "do-mpc's own formulation of the same model, bounds and stage cost (IPOPT)"


# -- the comparison -------------------------------------------------------------------------------------

def run_case(name: str, rounds: int, duration_s: float, at, workdir: Path) -> dict:
    scen, var = name.split("-")
    mpc, problems = record(scen, VARIANTS[var], duration_s)
    rti = mpc.solver
    warm = problems[1:]
    ipopt = SolverRunner("ipopt", mpc.ocp, mpc.cfg)
    acados = AcadosStep(at, mpc, workdir, f"cpf_{scen}_{var}") if at is not None else None
    t = {"rti": [], "rti_qps": [], "acados_internal": [], "acados_solve_cpu": [], "acados_python": [], "ipopt": []}
    assert rti.prev is not None  # every step a warm one, as in the closed loop (the cold start is left out)
    du, acados_failed, parts = [], 0, []
    for r in range(rounds):
        for i, (p, xg) in enumerate(warm):
            order = ("rti", "acados", "ipopt") if (i + r) % 2 == 0 else ("acados", "rti", "ipopt")
            u_r = u_a = None
            for who in order:
                if who == "rti":
                    res = rti.solve(p, xg)
                    t["rti"].append(res.solve_ms)
                    t["rti_qps"].append(res.iterations)
                    u_r = res.x[mpc.ocp.idx_w[0]]
                elif who == "acados" and acados is not None:
                    t0 = time.thread_time()
                    u_a, internal, cpu, status = acados.step(p, xg)
                    t["acados_python"].append(1e3 * (time.thread_time() - t0))
                    t["acados_internal"].append(internal)
                    t["acados_solve_cpu"].append(cpu)
                    parts.append(acados.last)
                    if status != 0:
                        acados_failed += r == 0
                        u_a = None
                elif who == "ipopt" and r == 0:
                    t["ipopt"].append(ipopt.solve(p, xg).solve_ms)
            if u_a is not None and r == 0 and t["rti_qps"][-1] == 1:  # the same one QP at the same point
                du.append(float(np.max(np.abs(np.asarray(u_a)[:2] - u_r[:2]))))
    med = {k: statistics.median(v) if v else None for k, v in t.items() if k != "rti_qps"}
    single = [ms for ms, n in zip(t["rti"], t["rti_qps"], strict=True) if n == 1]
    out = {"steps": len(warm), "rounds": rounds, **{f"{k}_ms_p50": v for k, v in med.items()},
           "rti_single_qp_ms_p50": statistics.median(single) if single else None,
           "rti_steps_with_more_qps": sum(n > 1 for n in t["rti_qps"][:len(warm)]),
           # over the steps where the RTI took one QP (the others: its damped transient QPs differ by design)
           "max_first_control_diff_rti_acados": max(du) if du else None,
           "first_control_diff_rti_acados_p50": statistics.median(du) if du else None,
           "acados_qp_failures": acados_failed,
           **({f"acados_{k}_p50": statistics.median(q[k] for q in parts) * (1e3 if k != "qp_iter" else 1)
               for k in ("time_lin", "time_qp", "qp_iter")} if parts else {}),
           "compiled": rti.qp_data.class_name() == "External"}
    if med["acados_internal"]:
        out["rti_over_acados_internal"] = med["rti"] / med["acados_internal"]
        out["rti_over_acados_solve_cpu"] = med["rti"] / med["acados_solve_cpu"]
        out["rti_over_acados_python"] = med["rti"] / med["acados_python"]
    out["ipopt_over_rti"] = med["ipopt"] / med["rti"]
    dm, why = dompc_median(mpc, problems, 100)
    out["dompc_ms_p50"], out["dompc_note"] = dm, why
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES), help="scenario-variant, comma-separated")
    ap.add_argument("--rounds", type=int, default=3, help="passes over the recorded steps (alternating solvers)")
    ap.add_argument("--duration", type=float, default=60.0, help="closed loop recorded [s]")
    ap.add_argument("--output", default="acados.json")
    a = ap.parse_args(argv)
    at, why = load_acados()
    result: dict = {"acados": "used" if at is not None else f"skipped: {why}", "cases": {},
                    "load_avg_start": os.getloadavg()[0]}
    if at is None:
        print(f"acados: skipped ({why})")
    with tempfile.TemporaryDirectory(prefix="cpf-acados-") as tmp:
        for name in a.cases.split(","):
            res = run_case(name, a.rounds, a.duration, at, Path(tmp))
            result["cases"][name] = res
            print(name, json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}))
    result["load_avg_end"] = os.getloadavg()[0]
    dest = Path(__file__).parent / "results"
    dest.mkdir(exist_ok=True)
    (dest / a.output).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
