"""A study tool for the thesis-literal AUV2 question (not the product): the pure cores of a fleet in
one process, as ``scripts/inprocess_fleet.py``, with *knobs* that replace one input of one stage by
the truth (or by a realisable alternative), and a time series of AUV2 saved for inspection.

Knobs (comma-separated, ``--knobs a,b``):

- ``inner_v_true``   the inner loop's (4.41) coupling terms get the true relative sway v_r
- ``inner_v_model``  … get v̂ of the nominal sway row driven by the measured (u, r) (vehicle/estimation/sway.py),
                     only there (observer and outer loop keep v̂ = 0)
- ``obs_u_true``     the observer's u_r is the true u_r (not u_d)
- ``obs_psi_true``   the observer's ψ is the true heading (not the MHE's ψ̂)
- ``obs_p_true``     the observer's p is the true position (not the raw fix)
- ``mhe_nu_true``    the MHE's u_M is the true (u_r, r) (not u_d)
- ``mhe_c_true``     the MHE's current parameter is the true current
- ``outer_c_true``   the outer loop gets the true current (estimators unchanged)
- ``outer_eta_true`` the outer loop gets the true pose
- ``outer_v_true``   the outer loop gets the true v_r as its sway input

Usage: ``python scripts/auv2_study.py SCENARIO --seeds 1-10 [--preset NAME] [--knobs …] [--set K=V …] [--save DIR]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time

import numpy as np

from fleet.bus.messages import Delivered
from fleet.scenario.config import load_scenario, parse_value
from vehicle.core import VehicleCore
from vehicle.estimation.sway import SwayModel
from world.sim import World

KNOBS = {"inner_v_true", "inner_v_model", "obs_u_true", "obs_psi_true", "obs_p_true", "mhe_nu_true",
         "mhe_c_true", "outer_c_true", "outer_eta_true", "outer_v_true"}


class _Inner:
    """Wraps an InnerLoop; replaces the sway it is given."""

    def __init__(self, inner, sway_fn):
        self._inner, self._sway_fn = inner, sway_fn

    def step(self, u_d, r_d, u, r, v=0.0):
        return self._inner.step(u_d, r_d, u, r, self._sway_fn(u, r, v))


def run(scenario: str, sets, seed: int, knobs: set[str], track: str = "auv2", *, preset: str | None = None) -> dict:
    sc = load_scenario(scenario, preset=preset, overrides=tuple((k, parse_value(v)) for k, v in sets), seed=seed)
    world = World(sc)
    cores = {v.id: VehicleCore(sc, v.id) for v in sc.vehicles}
    c_true = tuple(float(c) for c in sc.current.velocity_mps)
    for vid, core in cores.items():
        plant = world.plants[vid]
        if vid != track:
            continue
        if "inner_v_true" in knobs:
            core.inner = _Inner(core.inner, lambda u, r, v, plant=plant: float(plant.nu_r[1]))
        if "inner_v_model" in knobs:
            sm = SwayModel(core.cfg.model.params)

            def fn(u, r, v, sm=sm, dt=sc.time.tick_s):
                return sm.step(u, r, dt)

            core.inner = _Inner(core.inner, fn)
        if core.observer is not None and knobs & {"obs_u_true", "obs_psi_true", "obs_p_true"}:
            ostep = core.observer.step

            def obs_step(p, psi, u_r, dt, ostep=ostep, plant=plant):
                if "obs_p_true" in knobs:
                    p = plant.eta[:2].copy()
                if "obs_psi_true" in knobs:
                    psi = float(plant.eta[2])
                if "obs_u_true" in knobs:
                    u_r = float(plant.nu_r[0])
                return ostep(p, psi, u_r, dt)

            core.observer.step = obs_step
        if core.mhe is not None and knobs & {"mhe_nu_true", "mhe_c_true"}:
            mstep = core.mhe.step

            def mhe_step(z, u_m, c, mstep=mstep, plant=plant):
                if "mhe_nu_true" in knobs:
                    u_m = np.array([plant.nu_r[0], plant.nu_r[2]])
                if "mhe_c_true" in knobs:
                    c = c_true
                return mstep(z, u_m, c)

            core.mhe.step = mhe_step
        if knobs & {"outer_c_true", "outer_eta_true", "outer_v_true"}:
            ostep_outer = core.outer.step

            def outer_step(x, *a, ostep_outer=ostep_outer, plant=plant):
                ch = {}
                if "outer_c_true" in knobs:
                    ch["current"] = c_true
                if "outer_eta_true" in knobs:
                    ch["eta"] = plant.eta.copy()
                if "outer_v_true" in knobs:
                    ch["v_r"] = float(plant.nu_r[1])
                return ostep_outer(dataclasses.replace(x, **ch), *a)

            core.outer.step = outer_step
    inbox = {vid: [] for vid in cores}
    rows = {vid: [] for vid in cores}
    series, ticks = [], []
    for k in range(sc.ticks):
        cmds, nxt = {}, {vid: [] for vid in cores}
        for vid, core in cores.items():
            plant = world.plants[vid]
            meas = world.measure(vid)
            if vid == track:  # per tick: what AUV2's estimators are given, and the truth (for replays)
                eta, nu = plant.eta, plant.nu_r
                ticks.append((k * sc.time.tick_s, meas.x_m, meas.y_m, meas.psi_rad, meas.u_mps, meas.r_radps,
                              eta[0], eta[1], eta[2], nu[0], nu[1], nu[2], core.u_d, core.r_d))
            res = core.step(k, meas, tuple(inbox[vid]))
            cmds[vid] = res.tau
            for pk in res.packets:
                for d in pk.dsts:
                    nxt[d].append(Delivered(packet=pk, t_arrival_s=(k + 1) * sc.time.tick_s))
            if res.telemetry is not None:
                te = res.telemetry
                xt = float(core.path.distance(plant.eta[:2], core.gamma))
                e_pos = math.hypot(plant.eta[0] - te["x_ref"], plant.eta[1] - te["y_ref"])
                cerr = math.hypot(te["cx_hat"] - c_true[0], te["cy_hat"] - c_true[1])
                rows[vid].append((xt, e_pos, cerr))
                if vid == track:
                    eta, nu = plant.eta, plant.nu_r
                    oc = core.observer.c_hat if core.observer is not None else (math.nan, math.nan)
                    series.append((k * sc.time.tick_s, xt, e_pos, te["gamma"], te["u_d"], te["r_d"], nu[0], nu[1],
                                   nu[2], eta[0], eta[1], eta[2], te["x_hat"], te["y_hat"], te["psi_hat"],
                                   te["cx_hat"], te["cy_hat"], oc[0], oc[1], te.get("u_c", 0.0), te["tau_u"],
                                   te["tau_r"], plant.tau_applied[0], plant.tau_applied[1], te.get("v_hat", 0.0)))
        inbox = nxt
        world.step(cmds)
    out = {}
    for vid, r in rows.items():
        a = np.array(r)
        n10, n20 = max(1, math.ceil(len(a) * 0.1)), max(1, math.ceil(len(a) * 0.2))
        out[vid] = {"xt10": float(a[-n10:, 0].mean()), "max20": float(a[-n20:, 0].max()),
                    "epos10": float(a[-n10:, 1].mean()), "cerr20": float(a[-n20:, 2].mean())}
    return {"metrics": out, "series": np.array(series), "ticks": np.array(ticks)}


SERIES_COLS = ("t", "xt", "e_pos", "gamma", "u_d", "r_d", "u", "v", "r", "x", "y", "psi", "x_hat", "y_hat",
               "psi_hat", "cx_hat", "cy_hat", "obs_cx", "obs_cy", "u_c", "tau_u_cmd", "tau_r_cmd", "tau_u",
               "tau_r", "v_hat")


TICK_COLS = ("t", "zx", "zy", "zpsi", "zu", "zr", "x", "y", "psi", "u", "v", "r", "u_d", "r_d")  # u_d, r_d: in force
# over the tick that ends at t (the command the estimators are given at t)


def seeds_of(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--knobs", default="")
    ap.add_argument("--preset", default=None, metavar="NAME", help="a preset (fleet run --preset), before --set")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--save", help="directory: one npz of AUV2's series per seed, and metrics.json")
    ap.add_argument("--label", default="")
    args = ap.parse_args(argv)
    knobs = {k for k in args.knobs.split(",") if k}
    if knobs - KNOBS:
        ap.error(f"unknown knobs {sorted(knobs - KNOBS)}")
    sets = [tuple(s.split("=", 1)) for s in args.set]
    allm = {}
    print(f"# {args.label} {args.scenario} preset={args.preset} knobs={sorted(knobs)} sets={args.set}", flush=True)
    for seed in seeds_of(args.seeds):
        t0 = time.time()
        res = run(args.scenario, sets, seed, knobs, preset=args.preset)
        m = res["metrics"]
        allm[seed] = m
        line = " | ".join(f"{v} {m[v]['xt10']:.3f}/{m[v]['max20']:.3f}" for v in m)
        a2 = m["auv2"]
        print(f"seed {seed:2d}: {line} | auv2 epos10 {a2['epos10']:.3f} cerr20 {a2['cerr20']:.4f} "
              f"({time.time() - t0:.0f} s)", flush=True)
        if args.save:
            import pathlib

            d = pathlib.Path(args.save)
            d.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(d / f"s{seed}.npz", series=res["series"], cols=np.array(SERIES_COLS),
                                ticks=res["ticks"], tick_cols=np.array(TICK_COLS))
            (d / "metrics.json").write_text(json.dumps({"knobs": sorted(knobs), "sets": args.set, "metrics": allm},
                                                       indent=1))
    keys = ("xt10", "max20", "epos10", "cerr20")
    for v in next(iter(allm.values())):
        arr = {k: [allm[s][v][k] for s in allm] for k in keys}
        print(f"{v}: " + "  ".join(f"{k} {min(arr[k]):.3f}–{max(arr[k]):.3f} (mean {np.mean(arr[k]):.3f})"
                                    for k in keys))
    a2 = [allm[s]["auv2"] for s in allm]
    ok = sum(all(allm[s][v]["xt10"] < 0.3 and allm[s][v]["max20"] < 0.5 for v in allm[s])
             and allm[s]["auv2"]["epos10"] < 0.5 and (args.scenario != "4b" or allm[s]["auv2"]["cerr20"] < 0.02)
             for s in allm)
    print(f"pass (all xt10<0.3, max20<0.5, auv2 epos10<0.5{', cerr<0.02' if args.scenario == '4b' else ''}): "
          f"{ok}/{len(a2)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
