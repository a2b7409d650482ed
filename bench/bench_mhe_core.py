"""In-process benchmark of the MHE core (vehicle/estimation/mhe.py): per-solve CPU time, fast solvers vs IPOPT.

Not the official fleet benchmark (that one runs the estimator inside the vehicle processes); this
one times :meth:`vehicle.estimation.mhe.MHE.step`'s solver call alone, in one process, with every solver on
the same data in the same run, so the ratios are meaningful on a noisy shared VM. CPU time is
``time.thread_time`` (the solvers are single-threaded; the whole step's ``process_time`` is
reported too, as a check that no solver hides work in other threads and to show the Python
overhead around the solve).

Workload: a unicycle on a circle (R = 30 m, 1 m/s), scenario-4 noise (σ² = 0.1, 0.1 m², 0.01 rad²),
commands as u_M, ``repeats`` independent runs of ``samples`` MHE samples each (the growing-window
start is excluded from the statistics). Reported per (solver, N): the median over the runs of the
per-run median and p95, the failures, and the largest difference to IPOPT's estimate.

Optionally (``--accuracy``) a closed-loop check on the true plant: a Mares AUV (``world.plant``)
on a R = 35 m circle with the FLC and the inner loop fed by the estimates, 0.2 m/s current,
MHE + current observer, with and without the arrival cost, commands or noisy speed measurements,
Table B1's observer gains and a slower K_c; and a sweep of the command channel's yaw-rate weight.

Usage: ``python -m bench.bench_mhe_core [--repeats 5] [--samples 400] [--accuracy] [--json FILE]``.
Importable: :func:`time_solvers` and :func:`closed_loop_accuracy` return plain dicts.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from fleet.model.paths import Circle, SpeedProfile
from fleet.model.vehicles import MARES
from fleet.scenario.estimation import MHEConfig, MHESolver, ObserverConfig, VelocityInput
from vehicle.control.flc import FLC, FLCGains, InputSet, OuterInput
from vehicle.control.inner import InnerLoop
from vehicle.estimation.mhe import MHE, select_velocity
from vehicle.estimation.observer import CurrentObserver
from world.plant import ActuatorLimits, Plant
from world.sensors import SensorNoise, Sensors, rng_for

SIGMA2_ETA = (0.1, 0.1, 0.01)  # scenario 4 [m², m², rad²]
SIGMA2_NU_5 = (0.1, 0.01)  # scenario 5 speed noise [(m/s)², (rad/s)²]


def circle_data(samples: int, dt_s: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(truth (n, 3), noisy z_η (n, 3), commands (n, 2)) of a unicycle on a R = 30 m circle."""
    radius, speed = 30.0, 1.0
    r = speed / radius
    t = np.arange(samples) * dt_s
    truth = np.stack([radius * np.cos(r * t), radius * np.sin(r * t), math.pi / 2 + r * t], axis=1)
    rng = np.random.default_rng(seed)
    z = truth + rng.standard_normal(truth.shape) * np.sqrt(SIGMA2_ETA)
    return truth, z, np.tile([speed, r], (samples, 1))


def _one_run(cfg: MHEConfig, kind: MHESolver, z: np.ndarray, u: np.ndarray) -> dict[str, Any]:
    mhe = MHE(cfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=(0.0, 0.0), solver=kind)
    solve_ms, step_ms, est = [], [], []
    for k in range(len(z)):
        t0 = time.process_time()
        est.append(mhe.step(z[k], u[max(k - 1, 0)], (0.0, 0.0)))
        t1 = time.process_time()
        if k > cfg.window:  # full window only
            solve_ms.append(mhe.last_solve_ms)
            step_ms.append((t1 - t0) * 1e3)
    return {"solve_ms": np.array(solve_ms), "step_ms": np.array(step_ms), "est": np.array(est), "fail": mhe.failures}


def time_solvers(
    *,
    windows: Sequence[int] = (5, 10),
    kinds: Sequence[MHESolver] = (MHESolver.FATROP, MHESolver.SQP_QRQP, MHESolver.IPOPT),
    samples: int = 400,
    repeats: int = 5,
    step_s: float = 0.1,
    arrival_cost: bool = False,
    seed: int = 1,
) -> list[dict[str, Any]]:
    """Per-solve CPU time of every solver kind for every window length; solvers interleaved."""
    rows: list[dict[str, Any]] = []
    for window in windows:
        cfg = MHEConfig(
            enabled=True, step_s=step_s, window=window, velocity_input=VelocityInput.COMMAND, arrival_cost=arrival_cost
        )
        per: dict[MHESolver, list[dict[str, Any]]] = {k: [] for k in kinds}
        for rep in range(repeats):
            truth, z, u = circle_data(samples, step_s, seed + rep)
            runs = {k: _one_run(cfg, k, z, u) for k in kinds}
            ref = runs.get(MHESolver.IPOPT)
            for k, res in runs.items():
                s = slice(window + 1, None)
                res["max_diff_to_ipopt"] = float(np.max(np.abs(res["est"] - ref["est"]))) if ref else math.nan
                res["rmse"] = np.sqrt(np.mean((res["est"][s, :3] - truth[s]) ** 2, axis=0))
                res["rmse_raw"] = np.sqrt(np.mean((z[s] - truth[s]) ** 2, axis=0))
                per[k].append(res)
        for k, runs in per.items():
            rows.append(
                {
                    "solver": k.value,
                    "window": window,
                    "arrival_cost": arrival_cost,
                    "solves": int(sum(len(r["solve_ms"]) for r in runs)),
                    "median_ms": float(np.median([np.median(r["solve_ms"]) for r in runs])),
                    "p95_ms": float(np.median([np.percentile(r["solve_ms"], 95) for r in runs])),
                    "step_median_ms": float(np.median([np.median(r["step_ms"]) for r in runs])),
                    "failures": int(sum(r["fail"] for r in runs)),
                    "max_diff_to_ipopt": float(max(r["max_diff_to_ipopt"] for r in runs)),
                    "rmse_xyz": np.mean([r["rmse"] for r in runs], axis=0).round(4).tolist(),
                    "rmse_raw_xyz": np.mean([r["rmse_raw"] for r in runs], axis=0).round(4).tolist(),
                }
            )
    return rows


# -- closed loop on the true plant ---------------------------------------------------------------


def closed_loop_run(
    mcfg: MHEConfig,
    *,
    current_xy: tuple[float, float] = (-0.2, 0.0),
    duration_s: float = 100.0,
    settle_s: float = 30.0,
    seed: int = 1,
    speed_noise: bool = False,
    observer_gains: tuple[float, float] | None = (1.0, 1.0),
    controller_input: str = "estimate",
) -> dict[str, Any]:
    """One Mares run: FLC + inner loop; RMSE of the MHE and of v̂_c after ``settle_s``.

    ``observer_gains`` = (k_p, k_c) on both axes (Table B1: (1, 1)); None: no observer, v̂_c = 0.

    ``controller_input``: the FLC is fed with the estimates (``"estimate"``: the real closed loop),
    the raw measurements and v̂_c (``"measurement"``), or the true state and current (``"truth"``:
    the estimator runs open loop on a realistic trajectory). Also returned: the RMS distance
    between the vehicle and its virtual target (path-following quality) and the RMS sway speed.
    """
    if controller_input not in ("estimate", "measurement", "truth"):
        raise ValueError(f"controller_input must be estimate, measurement or truth, got {controller_input!r}")
    path, speed = Circle(center=(0.0, 0.0), radius=35.0), SpeedProfile(unit="mps", base=1.0)
    flc = FLC(path=path, speed=speed, gains=FLCGains(delta=-0.5), inputs=InputSet())
    limits = ActuatorLimits(tau_u_min_n=-20.0, tau_u_max_n=100.0, tau_r_max_nm=20.0)
    plant = Plant(MARES, eta0=(45.0, 0.0, math.pi / 2), limits=limits, current_xy=current_xy)
    sigma2_nu = SIGMA2_NU_5 if speed_noise else (0.0, 0.0)
    sensors = Sensors(SensorNoise(*SIGMA2_ETA, *sigma2_nu), rng_for(seed, "bench", "sensors"))
    inner = InnerLoop(MARES)
    dt, tick = mcfg.step_s, 0.05
    ticks = round(dt / tick)
    mhe = MHE(mcfg, sigma2_eta=SIGMA2_ETA, sigma2_nu=sigma2_nu)
    obs: CurrentObserver | None = None
    gamma, u_d, c_hat = 0.0, np.zeros(2), np.zeros(2)
    z_nu_prev = np.zeros(2)
    est_l, z_l, true_l, c_l, dist_l, sway_l = [], [], [], [], [], []
    for _ in range(round(duration_s / dt)):
        z_eta, z_nu = sensors.measure(plant.eta, plant.nu_r)
        u_m = select_velocity(mcfg.velocity_input, z_nu=z_nu_prev, u_d=u_d)  # over the last interval
        est = mhe.step(z_eta, u_m, c_hat)
        if observer_gains is not None:
            if obs is None:
                kp, kc = observer_gains
                ocfg = ObserverConfig(enabled=True, kp=(kp, kp), kc=(kc, kc))
                obs = CurrentObserver(ocfg, p0=z_eta[:2], dt_s=dt)
            else:
                c_hat = np.array(obs.step(z_eta[:2], float(est[2]), float(u_m[0]), dt))
        est_l.append(est)
        z_l.append(z_eta)
        true_l.append(plant.eta)
        c_l.append(c_hat.copy())
        px, py = path.p(gamma)
        dist_l.append(math.hypot(plant.eta[0] - px, plant.eta[1] - py))
        sway_l.append(plant.nu_r[1])
        if controller_input == "truth":
            eta_c, cur_c = plant.eta, current_xy
        else:
            eta_c = est[:3] if controller_input == "estimate" else z_eta
            cur_c = (float(c_hat[0]), float(c_hat[1]))
        out = flc.step(OuterInput(eta=eta_c, v_r=0.0, current=cur_c, gamma=gamma, u_c=0.0))
        u_d = np.array([out.u_d, out.r_d])
        z_nu_prev = z_nu
        for _ in range(ticks):
            _, z_in = sensors.measure(plant.eta, plant.nu_r) if speed_noise else (None, plant.nu_r[[0, 2]])
            tau_u, tau_r = inner.step(float(u_d[0]), float(u_d[1]), float(z_in[0]), float(z_in[1]))
            plant.step(tau_u, tau_r, tick)
            gamma += tick * float(speed.gamma_dot(path, gamma))
    est_a, z_a, true_a, c_a = (np.array(v) for v in (est_l, z_l, true_l, c_l))
    s = slice(round(settle_s / dt), None)
    rmse = np.sqrt(np.mean((est_a[s, :3] - true_a[s]) ** 2, axis=0))
    raw = np.sqrt(np.mean((z_a[s] - true_a[s]) ** 2, axis=0))
    return {
        "rmse": rmse,
        "raw": raw,
        "current_rmse": float(np.sqrt(np.mean(np.sum((c_a[s] - np.array(current_xy)) ** 2, axis=1)))),
        "failures": mhe.failures,
        "target_distance_rms_m": float(np.sqrt(np.mean(np.array(dist_l)[s] ** 2))),
        "sway_rms_mps": float(np.sqrt(np.mean(np.array(sway_l)[s] ** 2))),
    }


def closed_loop_accuracy(
    *,
    seeds: Sequence[int] = (1, 2, 3, 4),
    duration_s: float = 100.0,
    observer_gains: Sequence[tuple[float, float]] = ((1.0, 1.0), (1.0, 0.25)),
) -> list[dict[str, Any]]:
    """MHE RMSE / raw RMSE on the closed loop for (t_s, N) of 4a-i and 4a-ii, arrival cost off/on,
    commands or noisy speed measurements, and the observer gains given (Table B1's and a slower
    K_c). ``lost`` counts the runs whose RMS distance to the virtual target exceeds 2 m."""
    rows = []
    for gains in observer_gains:
        for source, speed_noise in ((VelocityInput.COMMAND, False), (VelocityInput.MEASUREMENT, True)):
            for step_s, window in ((0.2, 5), (0.1, 10)):
                for arrival in (False, True):
                    cfg = MHEConfig(
                        enabled=True, step_s=step_s, window=window, velocity_input=source, arrival_cost=arrival
                    )
                    runs = [
                        closed_loop_run(
                            cfg, seed=s, duration_s=duration_s, speed_noise=speed_noise, observer_gains=gains
                        )
                        for s in seeds
                    ]
                    rows.append(
                        {
                            "observer_kp_kc": gains,
                            "velocity_input": source.value,
                            "step_s": step_s,
                            "window": window,
                            "arrival_cost": arrival,
                            "rmse_xyz": np.median([r["rmse"] for r in runs], axis=0).round(4).tolist(),
                            "ratio_xyz": np.median([r["rmse"] / r["raw"] for r in runs], axis=0).round(3).tolist(),
                            "current_rmse_mps": round(float(np.median([r["current_rmse"] for r in runs])), 4),
                            "lost": int(sum(r["target_distance_rms_m"] > 2.0 for r in runs)),
                            "failures": int(sum(r["failures"] for r in runs)),
                        }
                    )
    return rows


def command_weight_sweep(
    *, sigma2_r: Sequence[float] = (2.5e-4, 0.01, 0.1, 1.0), seeds: Sequence[int] = (1, 2, 3, 4)
) -> list[dict[str, Any]]:
    """Heading/position RMSE ratio vs the assumed yaw-rate command variance (σ_u,cmd² = 0.01),
    4a-ii timing, observer (1, 0.25), FLC on the estimates."""
    rows = []
    for s2 in sigma2_r:
        cfg = MHEConfig(
            enabled=True, step_s=0.1, window=10, velocity_input=VelocityInput.COMMAND, command_sigma2_nu=(0.01, s2)
        )
        runs = [closed_loop_run(cfg, seed=s, observer_gains=(1.0, 0.25)) for s in seeds]
        rows.append(
            {
                "command_sigma2_nu": (0.01, s2),
                "ratio_xyz": np.median([r["rmse"] / r["raw"] for r in runs], axis=0).round(3).tolist(),
                "lost": int(sum(r["target_distance_rms_m"] > 2.0 for r in runs)),
            }
        )
    return rows


def _print_rows(rows: list[dict[str, Any]]) -> None:
    for row in rows:
        print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--accuracy", action="store_true", help="also run the closed-loop accuracy checks (~6 min)")
    ap.add_argument("--json", default="", help="write the results to this file")
    args = ap.parse_args(argv)
    result: dict[str, Any] = {}
    for arrival in (False, True):
        rows = time_solvers(samples=args.samples, repeats=args.repeats, arrival_cost=arrival)
        _print_rows(rows)
        result[f"timing_arrival_{arrival}"] = rows
    if args.accuracy:
        rows = closed_loop_accuracy()
        _print_rows(rows)
        result["closed_loop"] = rows
        rows = command_weight_sweep()
        _print_rows(rows)
        result["command_weight_sweep"] = rows
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
