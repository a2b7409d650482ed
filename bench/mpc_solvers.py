"""In-process solver comparison for the MPC / L-MPC outer loop (``vehicle/control/mpc.py``).

Not the official benchmark (that one runs through the fleet's processes); this is the comparison
logic it can import, plus a small closed-loop driver for development:

- :func:`resolve` re-solves the problem an :class:`~vehicle.control.mpc.MPC` object solved last, with
  another solver (warm-started its own way, from its own previous solution, or cold), on exactly
  the same inputs; :func:`compare_last` puts the two side by side;
- :func:`closed_loop` runs one vehicle on scenario 1b or 2a with either the kinematic model
  (unicycle, u and r applied directly) or the 3-DOF plant of ``world/plant.py`` behind the inner
  loop of ``vehicle/control/inner.py``, with a shadow solver solving every step's problem as well;
- :func:`summarise` gives median / p95 / max CPU ms, failures and the agreement of the two solvers.

``python -m bench.mpc_solvers`` (from the project root) prints the table for 1b and 2a.
Times are thread CPU time of the solver call (``time.thread_time``), as in the MPC's telemetry.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fleet.model.paths import Circle, Line, Path, SpeedProfile
from fleet.model.vehicles import MEDUSA
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolveResult, SolverRunner, SolveStatus

# -- re-solving one step with another solver ---------------------------------------------------

_RUNNERS: weakref.WeakKeyDictionary[MPC, dict[str, SolverRunner]] = weakref.WeakKeyDictionary()


def runner_for(mpc: MPC, solver: str) -> SolverRunner:
    """A solver instance over ``mpc``'s OCP, built once per (mpc, solver) and kept for warm starts."""
    runners = _RUNNERS.setdefault(mpc, {})
    if solver not in runners:
        runners[solver] = SolverRunner(solver, mpc.ocp, mpc.cfg)
    return runners[solver]


def resolve(mpc: MPC, solver: str, *, cold: bool = False) -> SolveResult:
    """Solve ``mpc``'s last step problem again with ``solver`` (same parameters and bounds).

    Warm start: the runner's own previous solution shifted (as the MPC does), or — with ``cold``
    or on its first call — the saturated reference law propagated over the horizon.
    """
    prob = mpc.last_problem
    if prob is None:
        raise RuntimeError("the MPC has not solved a step yet")
    runner = runner_for(mpc, solver)
    nz = len(prob.z0)  # p = [ẑ_0, v̂_c, …] (ẑ_0 has 5 entries with the sway state)
    current = (float(prob.p[nz]), float(prob.p[nz + 1]))
    if cold:
        runner.prev = None
    return mpc.run_solver(runner, prob, current)


def compare_last(mpc: MPC, solver: str, *, cold: bool = False) -> dict[str, float]:
    """The last step solved by ``mpc``'s own solver against ``solver`` on the same inputs."""
    mine = mpc.last_result
    if mine is None:
        raise RuntimeError("the MPC has not solved a step yet")
    other = resolve(mpc, solver, cold=cold)
    both = mine.status is SolveStatus.SUCCESS and other.status is SolveStatus.SUCCESS
    du = float(np.max(np.abs(mpc.first_control(mine)[:2] - mpc.first_control(other)[:2]))) if both else math.nan
    return {
        "ms": mine.solve_ms,
        "other_ms": other.solve_ms,
        "status": float(mine.status),
        "other_status": float(other.status),
        "du": du,
    }


# -- scenarios 1b and 2a -----------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    name: str
    path: Path
    speed: SpeedProfile
    start: tuple[float, float, float]  # (x, y, ψ) [m, m, rad]
    gamma0: float
    obstacles: tuple[tuple[float, float, float], ...]
    duration_s: float
    current: tuple[float, float] = (0.0, 0.0)


CASES: dict[str, Case] = {
    # 1b: Medusa from (35, 35, 0) onto the R = 30 circle at 1 m/s; γ0 = 0 (the target at (30, 0)).
    "1b": Case("1b", Circle(center=(0.0, 0.0), radius=30.0), SpeedProfile(unit="mps", base=1.0),
               (35.0, 35.0, 0.0), 0.0, (), 120.0),
    # 2a: from (10, 55, −π) onto the line (30 + 0.7γ, 30 + 0.7γ); the ⌀ 5 m obstacle centred ON the
    # path at γ = 60, i.e. (72, 72) (the thesis gives no centre). With γ0 = 0 the vehicle joins the
    # path near γ ≈ 45, so it meets the obstacle head-on while following the path; an obstacle at
    # γ = 20, (44, 44), is never approached closer than ~2 m (the vehicle cuts the corner above it).
    "2a": Case("2a", Line(origin=(30.0, 30.0), direction=(0.7, 0.7)), SpeedProfile(unit="mps", base=1.0),
               (10.0, 55.0, -math.pi), 0.0, ((72.0, 72.0, 2.5),), 90.0),
}  # fmt: skip


@dataclass
class RunLog:
    """Per-step signals of a closed-loop run."""

    case: str
    variant: str
    solver: str
    shadow: str | None
    plant: str
    t_s: list[float] = field(default_factory=list)
    eta: list[np.ndarray] = field(default_factory=list)
    gamma: list[float] = field(default_factory=list)
    u_d: list[float] = field(default_factory=list)
    r_d: list[float] = field(default_factory=list)
    telemetry: list[dict[str, float]] = field(default_factory=list)
    min_plan_clearance_m: float = math.inf  # predicted positions to the obstacle edge + vehicle radius
    min_clearance_m: float = math.inf  # actual positions (every plant substep) to the same
    fallbacks: int = 0

    def series(self, key: str) -> np.ndarray:
        return np.array([t.get(key, math.nan) for t in self.telemetry])


def make_mpc(
    case: Case, variant: Controller, *, solver: str = "fatrop", shadow: str | None = "ipopt",
    delta_m: float = -0.2, cfg: MPCConfig | None = None, control_step_s: float = 0.2,
) -> MPC:  # fmt: skip
    cfg = MPCConfig(solver=solver) if cfg is None else cfg
    return MPC(
        path=case.path, speed=case.speed, gains=FLCGains(delta=delta_m), inputs=InputSet(), cfg=cfg,
        obstacles=case.obstacles, control_step_s=control_step_s, variant=variant, shadow_solver=shadow,
    )  # fmt: skip


def _clearance(points: np.ndarray, obstacles: Sequence[tuple[float, float, float]], radius_m: float) -> float:
    out = math.inf
    for cx, cy, r in obstacles:
        d = np.hypot(points[:, 0] - cx, points[:, 1] - cy) - (r + radius_m)
        out = min(out, float(d.min()))
    return out


def closed_loop(
    case: Case, mpc: MPC, *, plant: str = "kinematic", duration_s: float | None = None, tick_s: float = 0.05,
) -> RunLog:  # fmt: skip
    """Run ``mpc`` on ``case``. ``plant``: "kinematic" (u, r applied exactly, RK4 at 0.01 s) or
    "plant" (``world.plant.Plant`` of the Medusa with the inner loop every ``tick_s``)."""
    ts = mpc.control_step_s
    steps = round((case.duration_s if duration_s is None else duration_s) / ts)
    log = RunLog(case.name, mpc.variant.value, mpc.cfg.solver, mpc.shadow.name if mpc.shadow else None, plant)
    radius = mpc.cfg.vehicle_radius_m
    gamma = case.gamma0
    h = 0.01
    sub = round(ts / h)
    if plant == "kinematic":
        eta = np.array(case.start, float)
        nu = np.zeros(3)
    elif plant == "plant":
        from vehicle.control.inner import InnerLoop
        from world.plant import ActuatorLimits, Plant

        pl = Plant(MEDUSA, eta0=case.start, limits=ActuatorLimits(-20.0, 100.0, 20.0), current_xy=case.current,
                   step_s=h)  # fmt: skip
        inner = InnerLoop(MEDUSA)
        eta = pl.eta
        nu = pl.nu_r
    else:
        raise ValueError(f"plant must be 'kinematic' or 'plant', got {plant!r}")
    for k in range(steps):
        out = mpc.step(OuterInput(eta=eta.copy(), v_r=float(nu[1]), current=case.current, gamma=gamma, u_c=0.0))
        log.t_s.append(k * ts)
        log.eta.append(eta.copy())
        log.gamma.append(gamma)
        log.u_d.append(out.u_d)
        log.r_d.append(out.r_d)
        log.telemetry.append(out.telemetry)
        if out.plan is not None and case.obstacles:
            log.min_plan_clearance_m = min(log.min_plan_clearance_m, _clearance(out.plan[1:], case.obstacles, radius))
        traj = []
        if plant == "kinematic":
            u, r = out.u_d, out.r_d
            for _ in range(sub):  # RK4 of the unicycle with the current
                eta = _rk4_unicycle(eta, u, r, case.current, h)
                traj.append(eta[:2].copy())
        else:
            for _ in range(round(ts / tick_s)):
                nu = pl.nu_r
                tau_u, tau_r = inner.step(out.u_d, out.r_d, float(nu[0]), float(nu[2]))
                for _ in range(round(tick_s / h)):
                    pl.step(tau_u, tau_r, h)
                    traj.append(pl.eta[:2].copy())
            eta, nu = pl.eta, pl.nu_r
        if case.obstacles:
            log.min_clearance_m = min(log.min_clearance_m, _clearance(np.array(traj), case.obstacles, radius))
        gamma += ts * out.telemetry["gamma_dot"]  # the virtual target (4.28), Euler as in the model
    log.fallbacks = mpc.fallbacks
    return log


def _rk4_unicycle(eta: np.ndarray, u: float, r: float, vc: tuple[float, float], h: float) -> np.ndarray:
    def f(e: np.ndarray) -> np.ndarray:
        return np.array([u * math.cos(e[2]) + vc[0], u * math.sin(e[2]) + vc[1], r])

    k1 = f(eta)
    k2 = f(eta + 0.5 * h * k1)
    k3 = f(eta + 0.5 * h * k2)
    k4 = f(eta + h * k3)
    return eta + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def summarise(log: RunLog) -> dict[str, float]:
    """Solve-time statistics of the primary and the shadow solver, failures and agreement."""
    ms = log.series("solve_ms")
    st = log.series("solver_status")
    out: dict[str, float] = {
        "steps": float(ms.size),
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
        "failures": float(np.sum(st != 0)),
        "fallbacks": float(log.fallbacks),
        "slack_steps": float(np.sum(log.series("slack") > 1e-6)),
        "slack_max": float(np.max(log.series("slack"))),
        "active_frac": float(np.mean(log.series("contractive_active"))),
        "vdot_excess_max": float(np.max(log.series("vdot") - log.series("vdot_bound") - log.series("slack"))),
        "min_plan_clearance_m": log.min_plan_clearance_m,
        "min_clearance_m": log.min_clearance_m,
    }
    if log.shadow:
        sms = log.series("shadow_solve_ms")
        sst = log.series("shadow_status")
        du = log.series("shadow_du")
        out |= {
            "shadow_median_ms": float(np.median(sms)),
            "shadow_p95_ms": float(np.percentile(sms, 95)),
            "shadow_max_ms": float(sms.max()),
            "shadow_failures": float(np.sum(sst != 0)),
            "speedup_median": float(np.median(sms) / np.median(ms)),
            "du_max": float(np.nanmax(du)),
            "du_p99": float(np.nanpercentile(du, 99)),
            "du_median": float(np.nanmedian(du)),
            # steps where the two solvers ended in different local minima of the non-convex OCP, and
            # the most the shadow's cost undercut the primary's there (< 0: the shadow found lower)
            "du_gt_1e-3": float(np.sum(du > 1e-3)),
            "dcost_min_there": float(np.min(log.series("shadow_dcost")[du > 1e-3], initial=0.0)),
            "step_median_ms": float(np.median(log.series("step_ms"))),
        }
    # tracking: final position error to the target and cross-track distance
    eta = np.array(log.eta)
    case = CASES[log.case]
    px, py = case.path.p(np.array(log.gamma))
    err = np.hypot(eta[:, 0] - px, eta[:, 1] - py)
    out["final_pos_err_m"] = float(err[-1])
    out["final_cross_track_m"] = case.path.distance(eta[-1], log.gamma[-1])
    return out


def ab_bounded_capped(case_name: str = "1b", variant: str = "lmpc", duration_s: float | None = None) -> dict:
    """The default L-MPC (bounded position cost, every solve in the capped worker thread) against the
    formulation on main (plain quadratic (4.32), solve in the caller's thread) on the same step
    problems, alternately in one process (so machine load hits both alike): solver CPU ms (thread time
    of the thread that solves) and wall ms of the whole ``runner.solve`` call (the hand-over to the
    worker and back included). The closed loop is driven by the default; each side warm-starts from
    its own previous solution."""
    import time

    case = CASES[case_name]
    mpc = make_mpc(case, Controller(variant), solver="fatrop", shadow=None, delta_m=-0.2)
    plain_cfg = dataclasses.replace(mpc.cfg, error_bound_m=0.0, solve_cap_ms=0.0)
    plain = MPC(path=mpc.path, speed=mpc.speed, gains=mpc.gains, inputs=mpc.inputs, cfg=plain_cfg,
                obstacles=mpc.obstacles, control_step_s=mpc.control_step_s, variant=mpc.variant)  # fmt: skip
    cpu = {"default": [], "main": []}
    wall = {"default": [], "main": []}
    orig = {"default": mpc.solver.solve, "main": plain.solver.solve}

    def timed(name):
        def f(*a, **k):
            t0 = time.perf_counter()
            res = orig[name](*a, **k)
            wall[name].append(1e3 * (time.perf_counter() - t0))
            cpu[name].append(res.solve_ms)
            return res
        return f

    mpc.solver.solve, plain.solver.solve = timed("default"), timed("main")

    class Twin:  # drives the closed loop with the default and re-solves every step's input with main's
        def __getattr__(self, name):
            return getattr(mpc, name)

        def step(self, x, *a, **k):
            out = mpc.step(x, *a, **k)
            plain.step(x, *a, **k)
            return out

    closed_loop(case, Twin(), plant="kinematic", duration_s=duration_s)  # type: ignore[arg-type]
    med = {k: float(np.median(v)) for k, v in cpu.items()}
    medw = {k: float(np.median(v)) for k, v in wall.items()}
    return {"solves": len(cpu["default"]), "cpu_p50_ms": med, "wall_p50_ms": medw,
            "cpu_ratio": med["default"] / med["main"], "wall_overhead_ms": medw["default"] - medw["main"]}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ab", action="store_true", help="only: the bounded, capped L-MPC against main's (see "
                    "ab_bounded_capped)")
    ap.add_argument("--cases", nargs="+", default=["1b", "2a"], choices=sorted(CASES))
    ap.add_argument("--variants", nargs="+", default=["lmpc", "mpc"], choices=[c.value for c in Controller][1:])
    ap.add_argument("--plants", nargs="+", default=["kinematic", "plant"], choices=["kinematic", "plant"])
    ap.add_argument("--solver", default="fatrop")
    ap.add_argument("--shadow", default="ipopt")
    ap.add_argument("--delta", type=float, default=-0.2, help="δ [m] of the reference law")
    ap.add_argument("--duration", type=float, default=None, help="override the case's duration [s]")
    ap.add_argument("--obstacle-gamma", type=float, default=None, help="2a: put the obstacle at p(γ) instead")
    args = ap.parse_args(argv)
    if args.ab:
        for case_name in args.cases:
            for variant in args.variants:
                print(case_name, variant, ab_bounded_capped(case_name, variant, args.duration), flush=True)
        return
    keys = ["steps", "median_ms", "p95_ms", "max_ms", "failures", "shadow_median_ms", "shadow_p95_ms",
            "shadow_max_ms", "shadow_failures", "speedup_median", "du_max", "du_p99", "du_gt_1e-3",
            "dcost_min_there", "slack_steps",
            "active_frac", "vdot_excess_max", "min_plan_clearance_m", "min_clearance_m", "final_cross_track_m",
            "final_pos_err_m"]  # fmt: skip
    print("| case | variant | plant | " + " | ".join(keys) + " |")
    print("|" + "---|" * (len(keys) + 3))
    for case_name in args.cases:
        for variant in args.variants:
            for plant in args.plants:
                case = CASES[case_name]
                if args.obstacle_gamma is not None and case.obstacles:
                    cx, cy = (float(v) for v in case.path.p(args.obstacle_gamma))
                    case = dataclasses.replace(case, obstacles=((cx, cy, case.obstacles[0][2]),))
                mpc = make_mpc(case, Controller(variant), solver=args.solver, shadow=args.shadow, delta_m=args.delta)
                s = summarise(closed_loop(case, mpc, plant=plant, duration_s=args.duration))
                row = " | ".join(f"{s.get(k, math.nan):.4g}" for k in keys)
                print(f"| {case_name} | {variant} | {plant} | {row} |", flush=True)


if __name__ == "__main__":
    main()
