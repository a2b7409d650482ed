"""World process: owns the tick, the true plants, the current, the sensors and the obstacles.

``python -m world --run-id ID --scenario FILE [--listen tcp/0.0.0.0:7447] [--connect …]``

Lockstep (DESIGN §Time): wait until every expected process holds its liveliness token; then per
tick k publish Truth(k) and each vehicle's Meas(k), wait for every vehicle's Cmd(k), integrate to
k+1. After the last tick publish the final Truth and Control(done). A lost token (a crashed
process), a stall or a signal ends the run with Control(abort, reason).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Finished, Message
from fleet.bus.session import (
    FORGED,
    Mailbox,
    add_bus_arguments,
    install_stop_handlers,
    linger_until_gone,
    open_session,
    publisher,
    read_scenario_arg,
    setup_logging,
    wait_matching,
)
from world.sim import World

log = logging.getLogger("world")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m world", description=__doc__.splitlines()[0])
    add_bus_arguments(ap)
    ap.add_argument("--realtime", type=float, default=0.0, metavar="F",
                    help="pace ticks to F × wall clock (0: as fast as lockstep allows)")
    ap.add_argument("--start-timeout", type=float, default=60.0, help="seconds to wait for all processes")
    ap.add_argument("--stall-timeout", type=float, default=300.0, help="seconds without progress before aborting")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    sc = read_scenario_arg(args.scenario)
    keys = Keys(args.run_id)
    world = World(sc)
    ids = list(sc.vehicle_ids)
    n_ticks = sc.ticks
    current = {"k": 0}
    misses = {vid: 0 for vid in ids}
    stats: dict[str, float] = {}

    mb = Mailbox(keys)
    install_stop_handlers(mb)
    expected = {("channel", "channel"), ("recorder", "recorder")} | {("vehicle", vid) for vid in ids}

    def file_cmd(m: Message) -> object:
        assert isinstance(m, Cmd)
        if m.vid not in misses:
            return FORGED  # no vehicle of this run
        if m.k < current["k"] and args.realtime > 0:
            return None  # a command that missed its realtime deadline (counted as a miss)
        if m.k != current["k"] or ("cmd", m.k, m.vid) in mb.slots:
            return FORGED  # lockstep: one Cmd(k) per vehicle, only after Meas(k) (docs/keys.md §Trust)
        return ("cmd", m.k, m.vid)

    with open_session(args, "world", ids) as session:
        mb.watch_liveliness(session, keys, expected | {("world", "world")})
        mb.subscribe(session, keys.cmd_all, file_cmd, Cmd)
        pub_truth = publisher(session, keys.truth)
        pub_meas = {vid: publisher(session, keys.meas(vid)) for vid in ids}
        pub_control = publisher(session, keys.control)
        pub_finished = publisher(session, keys.finished("world", "world"))
        wait_matching([pub_truth, *pub_meas.values()], mb, args.start_timeout)
        token = session.liveliness().declare_token(keys.alive("world", "world"))

        def collect(ticks: int, wall: float) -> None:
            stats.update({f"deadline_misses.{vid}": float(n) for vid, n in misses.items()})
            stats.update({f"min_clearance_m.{vid}": c for vid, c in world.min_clearance.items()})
            stats.update({f"penetration_ticks.{vid}": float(n) for vid, n in world.penetration_ticks.items()})
            stats.update({"malformed": float(mb.malformed), "forged": float(mb.forged), "ticks": float(ticks),
                          "lockstep_wall_s": wall})

        t_start = time.perf_counter()

        def abort(reason: str, k: int) -> int:
            log.error("aborting run: %s", reason)
            collect(k, time.perf_counter() - t_start)
            pub_control.put(Control(kind="abort", k=k, reason=reason, stats=stats).encode())
            pub_finished.put(Finished(role="world", pid="world", stats=stats).encode())
            print(f"world: run aborted at tick {k}: {reason}", file=sys.stderr)
            linger_until_gone(mb, ("recorder", "recorder"), timeout_s=5.0)
            return 1

        if not mb.wait(lambda: expected <= mb.present, args.start_timeout):
            missing = sorted(f"{r}/{i}" for r, i in expected - mb.present)
            return abort(mb.stop_reason or f"processes never appeared: {', '.join(missing)}", 0)

        held = {vid: (0.0, 0.0) for vid in ids}
        pace = args.realtime > 0
        wall0 = time.monotonic()
        period = sc.time.tick_s / args.realtime if pace else 0.0
        t_start = time.perf_counter()
        for k in range(n_ticks):
            current["k"] = k
            if pace:
                delay = wall0 + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            for vid in ids:  # the vehicles wait for these; the channel needs Truth(k) only at k + 1
                pub_meas[vid].put(world.measure(vid).encode())
            pub_truth.put(world.truth().encode())

            def ready(k: int = k) -> bool:
                return all(("cmd", k, vid) in mb.slots for vid in ids) or bool(mb.lost)

            timeout = max(0.0, wall0 + (k + 1) * period - time.monotonic()) if pace else args.stall_timeout
            ok = mb.wait(ready, timeout)
            if mb.lost:
                role, pid = mb.lost[0]
                return abort(f"{role} {pid} disappeared (process lost)", k)
            if mb.stopped:
                return abort(f"interrupted ({mb.stop_reason})", k)
            if not ok and not pace:
                waiting = [vid for vid in ids if ("cmd", k, vid) not in mb.slots]
                return abort(f"stalled: no command for tick {k} from {', '.join(waiting)}", k)
            for vid in ids:
                msg = mb.pop(("cmd", k, vid))
                if msg is None:
                    misses[vid] += 1  # realtime deadline missed: the previous command is held
                else:
                    held[vid] = (msg.tau_u_n, msg.tau_r_nm)
            world.step(held)
        current["k"] = n_ticks
        pub_truth.put(world.truth().encode())
        wall = time.perf_counter() - t_start
        collect(n_ticks, wall)
        pub_control.put(Control(kind="done", k=n_ticks, stats=stats).encode())
        pub_finished.put(Finished(role="world", pid="world", stats=stats).encode())
        linger_until_gone(mb, ("recorder", "recorder"))
        token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
