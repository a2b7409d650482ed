"""A study tool, not the product and not a benchmark: the pure cores of a whole fleet in one process
(no Zenoh, no recorder), World + every VehicleCore in lockstep.

For quick estimator studies only: the channel is ideal (a packet is delivered at the next tick,
where the real channel delivers at the first tick after the acoustic delay — the same tick at
these ranges), so results are close to, not byte-identical with, ``fleet run``. Prints, per
vehicle, the mean cross-track distance over the last 10 % of the outer-loop steps, the largest
over the last 20 %, the current-estimate error |ĉ − c| and the sway-estimate error |v̂_r − v_r|
averaged over the last 20 %.

``--oracle`` replaces estimates by the truth before the outer loop: ``v`` the sway v_r, ``c`` the
current, ``e`` the pose (any combination, e.g. ``vc``) — to tell estimation from control.

Usage: ``python scripts/inprocess_fleet.py SCENARIO [--seed N] [--oracle vc] [--set KEY=VALUE]…``
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from fleet.bus.messages import Delivered
from fleet.scenario.config import load_scenario, parse_value
from vehicle.core import VehicleCore
from world.sim import World


def run(scenario: str, sets: list[tuple[str, str]] = (), seed: int | None = None, oracle: str = "") -> dict:
    sc = load_scenario(scenario, overrides=tuple((k, parse_value(v)) for k, v in sets), seed=seed)
    world = World(sc)
    cores = {v.id: VehicleCore(sc, v.id) for v in sc.vehicles}
    if oracle:
        for core in cores.values():
            nav = core._navigate

            def navigate(k, meas, core=core, nav=nav):
                eta, tel = nav(k, meas)
                p = world.plants[core.vid]
                if "v" in oracle:
                    core.v_hat = float(p.nu_r[1])
                if "c" in oracle:
                    core.current_hat = tuple(sc.current.velocity_mps)
                return (p.eta.copy() if "e" in oracle else eta), tel

            core._navigate = navigate
    inbox: dict[str, list[Delivered]] = {vid: [] for vid in cores}
    rows: dict[str, list[tuple[float, ...]]] = {vid: [] for vid in cores}
    c = sc.current.velocity_mps
    for k in range(sc.ticks):
        cmds, nxt = {}, {vid: [] for vid in cores}
        for vid, core in cores.items():
            res = core.step(k, world.measure(vid), tuple(inbox[vid]))
            cmds[vid] = res.tau
            for pk in res.packets:
                for d in pk.dsts:
                    nxt[d].append(Delivered(packet=pk, t_arrival_s=(k + 1) * sc.time.tick_s))
            if res.telemetry is not None:
                plant = world.plants[vid]
                xt = float(core.path.distance(plant.eta[:2], core.gamma))  # as the recorder's cross_track
                te = res.telemetry
                rows[vid].append((xt, math.hypot(te["cx_hat"] - c[0], te["cy_hat"] - c[1]),
                                  abs(te.get("v_hat", 0.0) - float(plant.nu_r[1]))))
        inbox = nxt
        world.step(cmds)
    out = {}
    for vid, r in rows.items():
        a = np.array(r)
        n10, n20 = max(1, math.ceil(len(a) * 0.1)), max(1, math.ceil(len(a) * 0.2))
        out[vid] = {"xt_mean_10": float(a[-n10:, 0].mean()), "xt_max_20": float(a[-n20:, 0].max()),
                    "current_err_20": float(a[-n20:, 1].mean()), "sway_err_20": float(a[-n20:, 2].mean())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--oracle", default="")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    out = run(args.scenario, [tuple(s.split("=", 1)) for s in args.set], seed=args.seed, oracle=args.oracle)
    for vid, m in out.items():
        print(vid, " ".join(f"{k}={v:.4f}" for k, v in m.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
