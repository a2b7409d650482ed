"""A study tool (not the product): AUV2's kinematic MHE + current observer replayed open loop on the
per-tick log of a closed-loop run of ``scripts/auv2_study.py`` (its measurements, the commands it was
given, the truth), with other estimator settings — to tell, for one closed-loop trajectory, what each
estimator choice does to the current and pose estimates.

The estimators are the product's: a :class:`vehicle.core.VehicleCore` built from the scenario with the
overrides given, whose ``_navigate`` is called every tick with the logged measurement and the logged
command in force (``u_d``, ``r_d``), exactly as in the closed loop; only the trajectory is the logged
one (the estimate no longer steers it). With the closed loop's own settings the replay reproduces its
current estimate to round-off (checked by ``--check``).

Truth substitutions (``--knobs``): ``u_true`` (the observer's u_r is the true u_r), ``psi_true`` (its ψ
is the true heading), ``p_true`` (its p is the true position), ``nu_true`` (the MHE's u_M is the true
(u_r, r)); ``ud_lead`` feeds the command of the interval that starts at the sample instead of the one that
ends there (a deliberately wrong time index, to test the right one).

Usage: ``python scripts/estimator_replay.py 4b RUN_DIR [--seeds 1-10] [--preset NAME] [--knobs …] [--set K=V …]``
"""

from __future__ import annotations

import argparse
import math
import pathlib

import numpy as np

from fleet.bus.messages import Meas
from fleet.scenario.config import load_scenario, parse_value
from vehicle.core import VehicleCore


def replay(scenario: str, ticks: np.ndarray, cols: list[str], sets, seed: int, knobs: set[str],
           vid: str = "auv2", *, preset: str | None = None) -> dict[str, float]:
    over = [(k, parse_value(v)) for k, v in sets]
    over += [(f"vehicles.{vid}.controller", "flc"), ("cooperation.enabled", False)]
    sc = load_scenario(scenario, preset=preset, overrides=tuple(over), seed=seed)
    core = VehicleCore(sc, vid)
    T = {c: ticks[:, i] for i, c in enumerate(cols)}
    c_true = np.asarray(sc.current.velocity_mps, float)
    n = len(ticks)
    state = {"k": 0}
    if core.observer is not None and knobs & {"u_true", "psi_true", "p_true"}:
        ostep = core.observer.step

        def obs_step(p, psi, u_r, dt):
            k = state["k"]
            if "p_true" in knobs:
                p = np.array([T["x"][k], T["y"][k]])
            if "psi_true" in knobs:
                psi = float(T["psi"][k])
            if "u_true" in knobs:
                u_r = float(T["u"][k])
            return ostep(p, psi, u_r, dt)

        core.observer.step = obs_step
    if core.mhe is not None and "nu_true" in knobs:
        mstep = core.mhe.step

        def mhe_step(z, u_m, c):
            k = state["k"]
            return mstep(z, np.array([T["u"][k], T["r"][k]]), c)

        core.mhe.step = mhe_step
    cerr, perr, herr, cx = [], [], [], []
    for k in range(n):
        state["k"] = k
        j = min(k + 1, n - 1) if "ud_lead" in knobs else k  # ud_lead: the command of the next interval (a wrong index)
        core.u_d, core.r_d = float(T["u_d"][j]), float(T["r_d"][j])
        meas = Meas(k=k, vid=vid, x_m=float(T["zx"][k]), y_m=float(T["zy"][k]), psi_rad=float(T["zpsi"][k]),
                    u_mps=float(T["zu"][k]), r_radps=float(T["zr"][k]))
        eta_hat, _ = core._navigate(k, meas)
        if k % sc.time.ticks_per_control == 0:
            cerr.append(float(np.hypot(*(np.asarray(core.current_hat) - c_true))))
            cx.append(core.current_hat)
            perr.append(math.hypot(eta_hat[0] - T["x"][k], eta_hat[1] - T["y"][k]))
            herr.append(math.remainder(eta_hat[2] - T["psi"][k], 2 * math.pi))
    m = len(cerr)
    n20 = max(1, math.ceil(m * 0.2))
    e = np.asarray(cx)[-n20:] - c_true
    return {"cerr20": float(np.mean(cerr[-n20:])), "bias20": float(np.hypot(*e.mean(axis=0))),
            "std20": float(np.sqrt(np.mean(e.var(axis=0)))),
            "pos_rmse20": float(np.sqrt(np.mean(np.square(perr[-n20:])))),
            "psi_rmse20": float(np.sqrt(np.mean(np.square(herr[-n20:])))), "psi_mean20": float(np.mean(herr[-n20:])),
            "cx": np.asarray(cx)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--knobs", default="")
    ap.add_argument("--preset", default=None, metavar="NAME", help="a preset (fleet run --preset), before --set")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--check", action="store_true", help="compare with the closed loop's own current estimate")
    args = ap.parse_args(argv)
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    knobs = {k for k in args.knobs.split(",") if k}
    sets = [tuple(s.split("=", 1)) for s in args.set]
    rows = []
    for seed in seeds:
        f = args.run_dir / f"s{seed}.npz"
        if not f.is_file():
            continue
        z = np.load(f)
        if "ticks" not in z:
            continue
        r = replay(args.scenario, z["ticks"], list(z["tick_cols"]), sets, seed, knobs, preset=args.preset)
        line = (f"seed {seed:2d}: cerr20 {r['cerr20']:.4f} (bias {r['bias20']:.4f}, std/axis {r['std20']:.4f}) "
                f"pos RMSE {r['pos_rmse20']:.3f} m, ψ RMSE {r['psi_rmse20']:.4f} (mean {r['psi_mean20']:+.4f}) rad")
        if args.check:
            cols = list(z["cols"])
            s = z["series"]
            closed = s[:, [cols.index("cx_hat"), cols.index("cy_hat")]]
            line += f" | max |replay − closed loop| {np.max(np.abs(r['cx'] - closed)):.2e}"
        print(line, flush=True)
        rows.append(r)
    if rows:
        c = [r["cerr20"] for r in rows]
        ok = sum(x < 0.02 for x in c)
        print(f"cerr20 {min(c):.4f}–{max(c):.4f} (mean {np.mean(c):.4f}); < 0.02 on {ok}/{len(c)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
