"""Vehicle process: one vehicle's estimators, path-following and cooperative controllers.

``python -m vehicle --id asc1 --run-id ID --scenario FILE [--connect tcp/HOST:7447]``

Per tick k it waits for its Meas(k) from the world and its RxBatch(k) from the channel, runs
:class:`vehicle.core.VehicleCore`, and publishes TxBatch(k) (possibly empty), Telemetry (at
outer-loop steps) and Cmd(k). It never reads the true state and never hears another vehicle
except through the channel.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Finished, Meas, Message, RxBatch, Telemetry, TxBatch
from fleet.bus.session import (
    FORGED,
    Mailbox,
    add_bus_arguments,
    die,
    install_stop_handlers,
    linger_until_gone,
    open_session,
    publisher,
    read_scenario_arg,
    setup_logging,
    wait_matching,
)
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vehicle", description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="vehicle id (as in the scenario's [[vehicles]] table)")
    add_bus_arguments(ap)
    ap.add_argument("--start-timeout", type=float, default=60.0)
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

    with open_session(args, "vehicle") as session:
        mb.watch_liveliness(session, keys)
        mb.watch_control(session, keys)
        mb.subscribe(session, keys.meas(vid), file_meas, Meas)
        mb.subscribe(session, keys.rx(vid), file_rx, RxBatch)
        pub_cmd = publisher(session, keys.cmd(vid))
        pub_tx = publisher(session, keys.tx(vid))
        pub_tel = publisher(session, keys.telemetry(vid))
        pub_fin = publisher(session, keys.finished("vehicle", vid))
        wait_matching([pub_cmd, pub_tx, pub_tel], mb, args.start_timeout)
        token = session.liveliness().declare_token(keys.alive("vehicle", vid))

        status = 0
        k = 0
        while True:
            def ready(k: int = k) -> bool:
                return (("meas", k) in mb.slots and ("rx", k) in mb.slots) or mb.control is not None \
                    or ("world", "world") in mb.lost

            if not mb.wait(ready, None):
                status = 1  # interrupted by a signal
                break
            if ("meas", k) in mb.slots and ("rx", k) in mb.slots:
                meas = mb.pop(("meas", k))
                rx = mb.pop(("rx", k))
                res = solving(core.step, k, meas, rx.packets)
                tau_u, tau_r = res.tau
                if not (math.isfinite(tau_u) and math.isfinite(tau_r)):
                    log.error("non-finite thrust at tick %d; holding zero thrust", k)
                    tau_u, tau_r = 0.0, 0.0
                # the two messages the next tick waits for first, the recorder's after them
                pub_cmd.put(Cmd(k=k, vid=vid, tau_u_n=tau_u, tau_r_nm=tau_r).encode())
                pub_tx.put(TxBatch(k=k, vid=vid, packets=tuple(res.packets)).encode())
                sent["packets"] += len(res.packets)
                if res.telemetry is not None:
                    plan = () if res.plan is None else tuple((float(a), float(b)) for a, b in res.plan)
                    pub_tel.put(Telemetry(k=k, vid=vid, values=res.telemetry, plan_xy=plan).encode())
                    sent["telemetry"] += 1
                k += 1
                current["k"] = k
                continue
            ctl = mb.control
            if isinstance(ctl, Control) and ctl.kind == "done":
                break
            status = 1  # aborted or the world vanished
            break
        stats = {"telemetry_sent": float(sent["telemetry"]), "packets_sent": float(sent["packets"]),
                 "malformed": float(mb.malformed), "forged": float(mb.forged), "ticks": float(k)}
        stats.update(core.stats())
        pub_fin.put(Finished(role="vehicle", pid=vid, stats=stats).encode())
        token.undeclare()
        linger_until_gone(mb, ("recorder", "recorder"))
    return status


if __name__ == "__main__":
    sys.exit(main())
