"""Vehicle process: one vehicle's estimators, path-following and cooperative controllers.

``python -m vehicle --id asc1 --run-id ID --scenario FILE [--connect tcp/HOST:7447]``

Per tick k it waits for its Meas(k) from the world and its RxBatch(k) from the channel, runs
:class:`vehicle.core.VehicleCore`, and publishes TxBatch(k) (possibly empty), Telemetry (at
outer-loop steps) and Cmd(k). It never reads the true state and never hears another vehicle
except through the channel.

Scheduled faults of this vehicle (``[[faults.events]]``, fleet/scenario/faults.py), executed at
their ticks: ``crash`` — at its tick the process leaves (no Cmd, no goodbye; exit code 3) once
what it sent before has gone out (after a Control(abort) it exits with code 4); ``modem_silent`` —
empty TxBatch and no packet handed to the cooperation (the channel drops deliveries to it too);
``freeze`` — Cmd(k) repeats the last command before the window; ``sensor_dropout`` — no position
fix: (x, y) of Meas(k) are replaced by dead reckoning from the last estimate (:func:`dead_reckon`)
and the trace's x_meas, y_meas are NaN.

``--rejoin`` (a restarted vehicle, by hand or ``fleet run --restart-lost``): it starts at the first
Meas the world sends it, re-initialising its estimators from it (``VehicleCore.rejoin``); the
same happens to a vehicle that finds the world ahead of it (it was dropped and re-admitted).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import time
from typing import Any

import numpy as np

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Finished, Meas, Message, RxBatch, Telemetry, TxBatch
from fleet.bus.options import SessionOptions, add_session_arguments
from fleet.bus.session import (
    FORGED,
    TRACE,
    Mailbox,
    die,
    install_stop_handlers,
    linger_until_gone,
    open_session,
    publisher,
    read_scenario_arg,
    setup_logging,
    wait_matching,
)
from fleet.scenario.faults import ABORTED_EXIT_CODE, CRASH_EXIT_CODE, FaultKind
from vehicle.core import VehicleCore

log = logging.getLogger("vehicle")


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def solving(fn, *args):
    """``fn(*args)`` with SIGINT/SIGTERM at their default action (terminate the process).

    A step runs the MHE and MPC solvers in C code; a Python signal handler runs only when the
    interpreter gets the thread back, so a solve that never returns would make the process deaf to
    SIGTERM. During the step the kernel acts on the signal at once instead; outside it (waiting for
    messages) the clean stop handlers of ``install_stop_handlers`` are in force, and a normal end still
    publishes Finished."""
    old = [signal.signal(s, signal.SIG_DFL) for s in _STOP_SIGNALS]
    try:
        return fn(*args)
    finally:
        for s, h in zip(_STOP_SIGNALS, old, strict=True):
            signal.signal(s, h)


def dead_reckon(eta_hat, psi_meas: float, u_mps: float, v_mps: float, current: tuple[float, float],
                dt_s: float) -> tuple[float, float]:
    """The position one tick on without a fix: p + dt·(R(ψ)(u, v) + v̂_c) (3.26) from the last
    estimate, the measured heading ψ and surge u, the estimated sway v and current v̂_c."""
    c, s = math.cos(psi_meas), math.sin(psi_meas)
    return (float(eta_hat[0]) + dt_s * (c * u_mps - s * v_mps + current[0]),
            float(eta_hat[1]) + dt_s * (s * u_mps + c * v_mps + current[1]))


def _xy_pairs(points: Any) -> tuple[tuple[float, float], ...]:
    """An (n, 2) array of positions as the Telemetry field's pairs of Python floats (the same values)."""
    return tuple((a, b) for a, b in np.asarray(points, dtype=float).tolist())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vehicle", description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="vehicle id (as in the scenario's [[vehicles]] table)")
    add_session_arguments(ap)
    ap.add_argument("--start-timeout", type=float, default=60.0)
    ap.add_argument("--rejoin", action="store_true",
                    help="a restarted vehicle: join the running lockstep at the first tick the world sends")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    sc = read_scenario_arg(args.scenario)
    if args.id not in sc.vehicle_ids:
        die(f"{args.scenario}: vehicles: no vehicle {args.id!r} (vehicles: {', '.join(sc.vehicle_ids)})")
    vid = args.id
    keys = Keys(args.run_id)
    core = VehicleCore(sc, vid)  # builds every solver once, before the run starts
    mb = Mailbox(keys)
    install_stop_handlers(mb)
    sent = {"telemetry": 0, "packets": 0}

    current = {"k": 0}  # the tick the loop below is at

    def expected_tick(kind: str, m: Message, lead: int | None) -> object:
        # not a past tick, at most ``lead`` ahead of this loop, once each (docs/keys.md §Trust)
        if m.k < current["k"] or (lead is not None and m.k > current["k"] + lead) or (kind, m.k) in mb.slots:
            return FORGED
        return (kind, m.k)

    def file_meas(m: Message) -> object:
        # under --realtime the world does not wait for a late vehicle: no bound ahead
        return expected_tick("meas", m, None) if isinstance(m, Meas) and m.vid == vid else FORGED

    def file_rx(m: Message) -> object:
        # the channel needs this vehicle's TxBatch(k) for RxBatch(k+1): never further ahead
        return expected_tick("rx", m, 1) if isinstance(m, RxBatch) and m.vid == vid else FORGED

    faults, tick_s = sc.faults, sc.time.tick_s
    crash_k = faults.crash_tick(vid, tick_s)

    def fault(kind: FaultKind, k: int) -> bool:
        return faults.active(vid, kind, k, tick_s)

    opts = dataclasses.replace(SessionOptions.from_args(args), lease_s=faults.lease_s)
    with open_session(opts, "vehicle") as session:
        mb.watch_liveliness(session, keys)
        mb.watch_control(session, keys)
        mb.subscribe(session, keys.meas(vid), file_meas, Meas)
        acoustic = sc.acoustic  # no modem in the run: no TxBatch to send, no RxBatch to wait for
        if acoustic:
            mb.subscribe(session, keys.rx(vid), file_rx, RxBatch)
        pub_cmd = publisher(session, keys.cmd(vid))
        pub_tx = publisher(session, keys.tx(vid)) if acoustic else None
        pub_tel = publisher(session, keys.telemetry(vid))
        pub_fin = publisher(session, keys.finished("vehicle", vid))
        wait_matching([p for p in (pub_cmd, pub_tx, pub_tel) if p is not None], mb, args.start_timeout)
        token = session.liveliness().declare_token(keys.alive("vehicle", vid))

        status = 0
        k = 0
        joining = args.rejoin  # start at the first Meas the world sends
        last_tau = (0.0, 0.0)
        held_tau: tuple[float, float] | None = None
        step_cpu_s = 0.0  # CPU time of core.step (its solver threads included) since the last telemetry
        while True:
            if crash_k is not None and k == crash_k and not joining:
                log.warning("scheduled crash at tick %d: the process exits", k)
                time.sleep(0.2)  # what was sent before the crash goes out first (the trace needs it)
                return CRASH_EXIT_CODE

            def ahead(k: int = k) -> list[int]:
                return sorted(key[1] for key in list(mb.slots) if key[0] == "meas" and key[1] > k)

            def inputs_in(k: int = k) -> bool:  # this tick's Meas, and its RxBatch in a run with modems
                return ("meas", k) in mb.slots and (("rx", k) in mb.slots or not acoustic)

            def ready(k: int = k, joining: bool = joining) -> bool:
                if joining:
                    return bool(ahead(-1)) or mb.control is not None or ("world", "world") in mb.lost
                return inputs_in(k) or mb.control is not None \
                    or ("world", "world") in mb.lost or (("meas", k) not in mb.slots and bool(ahead()))

            if not mb.wait(ready, None):
                status = 1  # interrupted by a signal
                break
            TRACE.mark("vehicle_woke", k)
            if not joining and ("meas", k) not in mb.slots and ahead():  # Meas come in order: k was skipped
                joining = True  # dropped and re-admitted: the world is ahead of this process
                log.warning("the world is at tick %d, this vehicle at %d: rejoining", ahead()[0], k)
            if joining and ahead(-1):
                k = ahead(-1)[0]
                meas = mb.pop(("meas", k))
                with mb.cond:
                    for key in [key for key in mb.slots if key[0] in ("meas", "rx") and key[1] < k]:
                        del mb.slots[key]
                core.rejoin(k, meas)
                current["k"] = k
                rx_packets: tuple = ()  # the channel adds this vehicle to its roster from the next tick
                rx_traj: tuple = ()
                joining = False
            elif inputs_in():
                meas = mb.pop(("meas", k))
                rx = mb.pop(("rx", k))
                rx_packets, rx_traj = (rx.packets, rx.trajectories) if rx is not None else ((), ())
            else:
                ctl = mb.control
                if isinstance(ctl, Control) and ctl.kind == "abort":
                    status = ABORTED_EXIT_CODE  # the world ended the run: not this vehicle's failure
                elif not (isinstance(ctl, Control) and ctl.kind == "done"):
                    status = 1  # the world vanished
                break
            if fault(FaultKind.MODEM_SILENT, k):
                rx_packets = rx_traj = ()
            dropout = fault(FaultKind.SENSOR_DROPOUT, k) and core.eta_hat is not None
            if dropout:
                nu_u = float(core.nu_hat[0]) if core.nu_hat is not None else meas.u_mps
                x, y = dead_reckon(core.eta_hat, meas.psi_rad, nu_u, core.v_hat, core.current_hat, tick_s)
                meas = dataclasses.replace(meas, x_m=x, y_m=y)
            c0 = time.process_time()  # every thread: the solves run in the MPC's capped worker thread
            res = solving(core.step, k, meas, rx_packets, rx_traj)
            step_cpu_s += time.process_time() - c0
            tau_u, tau_r = res.tau
            if not (math.isfinite(tau_u) and math.isfinite(tau_r)):
                log.error("non-finite thrust at tick %d; holding zero thrust", k)
                tau_u, tau_r = 0.0, 0.0
            if fault(FaultKind.FREEZE, k):
                held_tau = last_tau if held_tau is None else held_tau
                tau_u, tau_r = held_tau
            else:
                held_tau = None
            last_tau = (tau_u, tau_r)
            packets = () if fault(FaultKind.MODEM_SILENT, k) else tuple(res.packets)
            trajectories = () if fault(FaultKind.MODEM_SILENT, k) else tuple(res.trajectories)
            # the two messages the next tick waits for first, the recorder's after them
            body = Cmd(k=k, vid=vid, tau_u_n=tau_u, tau_r_nm=tau_r).encode()
            TRACE.mark("cmd_put", k)
            pub_cmd.put(body)
            TRACE.mark("cmd_put_done", k)
            if pub_tx is not None:
                pub_tx.put(TxBatch(k=k, vid=vid, packets=packets, trajectories=trajectories).encode())
            sent["packets"] += len(packets)
            if res.telemetry is not None:
                tel = dict(res.telemetry)
                tel["tau_u"], tel["tau_r"] = tau_u, tau_r  # what was sent (a frozen command shows)
                tel["step_ms"], step_cpu_s = step_cpu_s * 1e3, 0.0  # CPU of the steps since the last one (timing.csv)
                if dropout:
                    tel["x_meas"] = tel["y_meas"] = math.nan  # no fix
                plan = () if res.plan is None else _xy_pairs(res.plan)
                held = {src: _xy_pairs(c) for src, c in res.neighbour_plans.items()}
                pub_tel.put(Telemetry(k=k, vid=vid, values=tel, plan_xy=plan, neighbour_plans=held).encode())
                sent["telemetry"] += 1
            k += 1
            current["k"] = k
        TRACE.save(f"vehicle-{vid}")
        stats = {"telemetry_sent": float(sent["telemetry"]), "packets_sent": float(sent["packets"]),
                 "malformed": float(mb.malformed), "forged": float(mb.forged), "ticks": float(k)}
        stats.update(core.stats())
        pub_fin.put(Finished(role="vehicle", pid=vid, stats=stats).encode())
        token.undeclare()
        linger_until_gone(mb, ("recorder", "recorder"))
    return status


if __name__ == "__main__":
    sys.exit(main())
