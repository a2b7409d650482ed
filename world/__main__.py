"""World process: owns the tick, the true plants, the current, the sensors and the obstacles.

``python -m world --run-id ID --scenario FILE [--listen tcp/0.0.0.0:7447] [--connect …]``

Lockstep (DESIGN §Time): wait until every expected process holds its liveliness token; then per
tick k publish Truth(k) and each vehicle's Meas(k), wait for every vehicle's Cmd(k), integrate to
k+1. After the last tick publish the final Truth and Control(done). A lost token of the channel or
the recorder, a stall or a signal ends the run with Control(abort, reason).

A lost vehicle (``faults``, docs/decisions.md "Losing a vehicle"): with ``on_vehicle_loss =
"abort"`` it ends the run as above. By default the world holds its plant at zero thrust and goes on
with the others: from the tick of its scheduled crash (the world applies the scenario's schedule,
whatever the timing of the process exit: deterministic), or from the tick after the one during
which its liveliness token vanished (an unscheduled loss: consistent, not reproducible). A
vehicle whose token appears again (``python -m vehicle --rejoin``) is waited for again from the
next tick: it gets Meas(k) and the world waits for its Cmd(k).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import zenoh

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Finished, Message
from fleet.bus.session import (
    FORGED,
    TICK_MARK,
    TRACE,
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
STEADY_FROM_TICK = 10  # bench/bench_scale.py: steady wall per tick from this tick to the last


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
    faults = sc.faults
    crash_tick = {vid: faults.crash_tick(vid, sc.time.tick_s) for vid in ids}
    tokens = {vid: [0, 0] for vid in ids}  # liveliness PUTs and DELETEs seen per vehicle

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

    def on_vehicle_token(sample) -> None:  # counts a vehicle's process lives (a rejoin is a new PUT)
        who = keys.parse_alive(str(sample.key_expr))
        if who is None or who[0] != "vehicle" or who[1] not in tokens:
            return
        with mb.cond:
            tokens[who[1]][0 if sample.kind == zenoh.SampleKind.PUT else 1] += 1
            mb.cond.notify_all()

    with open_session(args, "world", ids, lease_s=faults.lease_s) as session:
        mb.watch_liveliness(session, keys, expected | {("world", "world")})
        lives_sub = session.liveliness().declare_subscriber(keys.alive_all, on_vehicle_token, history=True)  # noqa: F841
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

        # (and the vehicles' tokens as counted here: that subscriber may hear them later)
        started = mb.wait(lambda: expected <= mb.present and all(a > d for a, d in tokens.values()),
                          args.start_timeout)
        if not started:
            missing = sorted(f"{r}/{i}" for r, i in expected - mb.present)
            return abort(mb.stop_reason or f"processes never appeared: {', '.join(missing)}", 0)

        held = {vid: (0.0, 0.0) for vid in ids}
        active = set(ids)  # vehicles the lockstep waits for at this tick
        lives_at_loss: dict[str, int] = {}  # a lost vehicle's PUT count when it was lost
        pending: set[str] = set()  # noticed lost during this tick: held from the next one
        pace = args.realtime > 0
        wall0 = time.monotonic()
        period = sc.time.tick_s / args.realtime if pace else 0.0
        t_start = time.perf_counter()

        def mark(k: int) -> None:  # metrics.json's startup_s (tick 0), bench_scale.py's steady window
            print(f"{TICK_MARK.format(k=k)}{time.time():.6f}", file=sys.stderr, flush=True)

        def alive(vid: str) -> bool:
            return tokens[vid][0] > tokens[vid][1]

        def lose(vid: str, k: int, why: str) -> None:
            active.discard(vid)
            world.lost.add(vid)
            lives_at_loss[vid] = tokens[vid][0]
            stats[f"lost_at_tick.{vid}"] = float(k)
            log.warning("%s lost from tick %d (%s): its plant is held at zero thrust", vid, k, why)

        def other_lost() -> list[tuple[str, str]]:
            return [w for w in mb.lost if w[0] != "vehicle" or faults.abort_on_loss]

        for k in range(n_ticks):
            current["k"] = k
            if k in (0, STEADY_FROM_TICK):
                mark(k)
            for vid in sorted(pending):
                lose(vid, k, "its liveliness token vanished")
            pending.clear()
            for vid in ids:
                if vid in active and crash_tick[vid] == k:
                    if faults.abort_on_loss:
                        return abort(f"vehicle {vid} crashed (scheduled fault at tick {k})", k)
                    lose(vid, k, "scheduled crash")
                elif vid not in active:
                    with mb.cond:
                        back = alive(vid) and tokens[vid][0] > lives_at_loss[vid]
                    if back:
                        active.add(vid)
                        world.lost.discard(vid)
                        stats[f"rejoined_at_tick.{vid}"] = float(k)
                        log.warning("%s rejoins at tick %d", vid, k)
            if pace:
                delay = wall0 + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            TRACE.mark("world_top", k)
            for vid in ids:  # the vehicles wait for these; the channel needs Truth(k) only at k + 1
                if vid in active:
                    body = world.measure(vid).encode()
                    TRACE.mark("meas_put", k)
                    pub_meas[vid].put(body)
                    TRACE.mark("meas_put_done", k)
            pub_truth.put(world.truth().encode())

            def waited(k: int = k) -> list[str]:
                return [vid for vid in ids if vid in active and vid not in pending and ("cmd", k, vid) not in mb.slots]

            def ready() -> bool:
                return not waited() or bool(other_lost()) or any(
                    not alive(vid) for vid in active if vid not in pending)

            deadline = wall0 + (k + 1) * period if pace else time.monotonic() + args.stall_timeout
            while True:
                ok = mb.wait(ready, max(0.0, deadline - time.monotonic()))
                with mb.cond:
                    gone = [vid for vid in ids if vid in active and vid not in pending and not alive(vid)]
                if other_lost():
                    role, pid = other_lost()[0]
                    return abort(f"{role} {pid} disappeared (process lost)", k)
                if mb.stopped:
                    return abort(f"interrupted ({mb.stop_reason})", k)
                if not gone:
                    break
                pending.update(gone)  # held from k + 1; its Cmd(k), if it came, is still applied
                if not waited():
                    break
            TRACE.mark("world_woke", k)
            if not ok and not pace and waited():
                return abort(f"stalled: no command for tick {k} from {', '.join(waited())}", k)
            for vid in ids:
                msg = mb.pop(("cmd", k, vid))
                if vid not in active:
                    held[vid] = (0.0, 0.0)
                elif msg is None:
                    if vid in pending:
                        held[vid] = (0.0, 0.0)
                    else:
                        misses[vid] += 1  # realtime deadline missed: the previous command is held
                else:
                    held[vid] = (msg.tau_u_n, msg.tau_r_nm)
            world.step(held)
            blown = world.non_finite()  # a NaN/inf plant state ends the run, naming vehicle and tick
            if blown is not None:
                vid, what = blown
                return abort(f"non-finite plant state of vehicle {vid} at tick {k + 1} ({what}; τ = "
                             f"{held[vid][0]:.4g} N, {held[vid][1]:.4g} N m held over tick {k})", k + 1)
        current["k"] = n_ticks
        TRACE.mark("world_top", n_ticks)
        TRACE.save("world")
        mark(n_ticks)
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
