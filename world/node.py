"""The world process on the bus: it owns the tick, the true plants, the current, the sensors and the obstacles.

Where it sits: ``world/__main__.py`` parses the command line into a :class:`WorldConf` and runs a
:class:`WorldNode` (a :class:`fleet.bus.node.Node`: session, mailbox, loop, end); the physics is
:class:`world.sim.World`, which knows nothing of the bus.

Lockstep (docs/architecture.md §One tick): wait until every expected process holds its liveliness
token; then per tick k publish each vehicle's Meas(k) and Truth(k), wait for every vehicle's
Cmd(k), integrate to k+1 (``--pipelined``: each plant as soon as its Cmd(k) is in, its Meas(k+1)
at once; the same trace). After the last tick publish the final Truth and Control(done). A lost
token of the channel or the recorder, a stall or a signal ends the run with Control(abort, reason).
Tick k opens only once the recorder has acknowledged Truth(k − W) (``Ack``, W =
:func:`fleet.bus.node.ack_window`): a recorder that falls behind, or is paused for less than the
lease, holds the lockstep back instead of losing what was sent to it.

A lost vehicle (``faults``, docs/decisions.md "Losing a vehicle"): with ``on_vehicle_loss =
"abort"`` it ends the run as above. By default the world holds its plant at zero thrust and goes on
with the others: from the tick of its scheduled crash (the world applies the scenario's schedule,
whatever the timing of the process exit: deterministic), or from the tick after the one during
which its liveliness token vanished (an unscheduled loss: consistent, not reproducible). A
vehicle whose token appears again (``python -m vehicle --rejoin``) is waited for again from the
next tick: it gets Meas(k) and the world waits for its Cmd(k).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass

import zenoh

from fleet.bus.messages import Ack, Cmd, Control, Message
from fleet.bus.node import WORLD, End, Node, ack_window, run_processes
from fleet.bus.options import SessionOptions
from fleet.bus.session import FORGED, TICK_MARK, TRACE
from fleet.scenario.config import Scenario
from world.sim import World

log = logging.getLogger("world")
STEADY_FROM_TICK = 10  # bench/bench_scale.py: steady wall per tick from this tick to the last
ABORT_LINGER_S = 5.0  # after an abort, how long the world stays for the recorder at most

Thrust = tuple[float, float]  # (τ_u N, τ_r N m) held over one tick


@dataclass(frozen=True)
class WorldConf:
    """The world process's options: its session; ``realtime``: pace ticks to this factor of the
    wall clock (0: as fast as the lockstep allows; a command late for its tick's deadline is a
    miss and the previous one is held); ``start_timeout_s``: how long to wait for every process;
    ``stall_timeout_s``: how long a tick may wait for its commands before the run is aborted;
    ``pipelined``: step each plant as soon as its command is in and send its next Meas at once,
    instead of once every command of the tick is in (the same trace; never in a paced run)."""

    session: SessionOptions
    realtime: float = 0.0
    start_timeout_s: float = 60.0
    stall_timeout_s: float = 300.0
    pipelined: bool = False


class WorldNode(Node[dict[str, Thrust], None]):
    """The tick's owner: opens each tick by publishing, waits for every active vehicle's Cmd(k),
    steps the plants; decides which vehicles are lost, held and readmitted."""

    role = "world"
    knows_run = True  # a lost channel or recorder (or vehicle, in abort mode) ends the run
    keeps_token_while_lingering = True  # its token's loss tells the others the run is over
    trace_name = "world"

    def __init__(self, conf: WorldConf, sc: Scenario) -> None:
        super().__init__(conf.session, sc, "world", start_timeout_s=conf.start_timeout_s)
        self.conf = conf
        self.ids = list(sc.vehicle_ids)
        self.n_ticks = sc.ticks
        self.faults = sc.faults
        self.crash_tick = {vid: self.faults.crash_tick(vid, sc.time.tick_s) for vid in self.ids}
        self.expected = run_processes(sc) - {WORLD}  # what tick 0 waits for
        self.tokens = {vid: [0, 0] for vid in self.ids}  # liveliness PUTs and DELETEs seen per vehicle
        self.misses = {vid: 0 for vid in self.ids}  # realtime deadline misses
        self.counters: dict[str, float] = {}  # Control's and Finished's stats
        self.held: dict[str, Thrust] = {vid: (0.0, 0.0) for vid in self.ids}
        self.active = set(self.ids)  # vehicles the lockstep waits for at this tick
        self.lives_at_loss: dict[str, int] = {}  # a lost vehicle's PUT count when it was lost
        self.pending: set[str] = set()  # noticed lost during this tick: held from the next one
        self.pace = conf.realtime > 0
        self.period_s = sc.time.tick_s / conf.realtime if self.pace else 0.0
        self.window = ack_window(sc)  # ticks the world may run ahead of the recorder's Ack
        self.acked = 0  # the newest tick whose Truth the recorder has acknowledged
        self.wall0 = 0.0  # time.monotonic() of tick 0 (the realtime schedule)
        self.t_start = 0.0  # time.perf_counter() from which lockstep_wall_s counts
        # pipelined: a plant steps as soon as its Cmd(k) is in and its Meas(k+1) goes out at once
        # (not paced: a paced tick opens on the clock)
        self.early = conf.pipelined and not self.pace
        self.arrivals: dict[int, dict[str, None]] = {}  # per tick, whose Cmd was filed, in order (under the lock)
        self.seen = 0  # how many of tick k's arrivals step_ahead has looked at
        self.stepped: set[str] = set()  # plants already at k+1 during tick k
        self.sent_ahead: set[str] = set()  # vehicles whose Meas(k+1) went out during tick k (under the lock)

    def build(self) -> None:
        self.world = World(self.sc)

    # -- bus ----------------------------------------------------------------------------------------
    def declare(self) -> None:
        assert self.session is not None
        self._lives = self.session.liveliness().declare_subscriber(self.keys.alive_all, self._on_token, history=True)
        self.inbox(self.keys.cmd_all, Cmd, self._file_cmd)
        self.pub_truth = self.output(self.keys.truth)
        self.pub_meas = {vid: self.output(self.keys.meas(vid)) for vid in self.ids}
        self.pub_control = self.output(self.keys.control, matched=False)
        self.stream(self.keys.recorder_ack, Ack, self._on_ack)

    def _on_ack(self, m: Message) -> None:
        assert isinstance(m, Ack)
        self.acked = max(self.acked, m.k)

    def _file_cmd(self, m: Message) -> object:
        assert isinstance(m, Cmd)
        if m.vid not in self.misses:
            return FORGED  # no vehicle of this run
        if m.k < self.k and self.pace:
            return None  # a command that missed its realtime deadline (counted as a miss)
        ahead = m.k == self.k + 1 and m.vid in self.sent_ahead  # its Meas(k+1) went out before tick k+1 opened
        if (m.k != self.k and not ahead) or m.vid in self.arrivals.get(m.k, ()):
            return FORGED  # lockstep: one Cmd(k) per vehicle, only after Meas(k) (docs/keys.md §Trust)
        self.arrivals.setdefault(m.k, {})[m.vid] = None
        return ("cmd", m.k, m.vid)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Counts each vehicle's process lives (a rejoin is a new PUT)."""
        who = self.keys.parse_alive(str(sample.key_expr))
        if who is None or who[0] != "vehicle" or who[1] not in self.tokens:
            return
        with self.mb.cond:
            self.tokens[who[1]][0 if sample.kind == zenoh.SampleKind.PUT else 1] += 1
            self.mb.cond.notify_all()

    # -- who takes part -------------------------------------------------------------------------------
    def alive(self, vid: str) -> bool:
        return self.tokens[vid][0] > self.tokens[vid][1]

    def lose(self, vid: str, k: int, why: str) -> None:
        self.active.discard(vid)
        self.world.lost.add(vid)
        self.lives_at_loss[vid] = self.tokens[vid][0]
        self.counters[f"lost_at_tick.{vid}"] = float(k)
        log.warning("%s lost from tick %d (%s): its plant is held at zero thrust", vid, k, why)

    def other_lost(self) -> list[tuple[str, str]]:
        """Lost processes that end the run: the channel, the recorder, a vehicle in abort mode."""
        return [w for w in self.mb.lost if w[0] != "vehicle" or self.faults.abort_on_loss]

    def waited(self, k: int) -> list[str]:
        """The vehicles whose Cmd(k) the tick still waits for."""
        return [vid for vid in self.ids if vid in self.active and vid not in self.pending
                and vid not in self.stepped and ("cmd", k, vid) not in self.mb.slots]

    # -- the lockstep ---------------------------------------------------------------------------------
    def start(self) -> End | None:
        self.t_start = time.perf_counter()
        # (and the vehicles' tokens as counted here: that subscriber may hear them later)
        started = self.mb.wait(lambda: self.expected <= self.mb.present and all(a > d for a, d in self.tokens.values()),
                               self.start_timeout_s)
        if not started:
            missing = sorted(f"{r}/{i}" for r, i in self.expected - self.mb.present)
            if self.mb.stopped:
                return self.abort(f"interrupted ({self.mb.stop_reason})", 0)
            return self.abort(f"processes never appeared: {', '.join(missing)}", 0)
        self.wall0 = time.monotonic()
        self.t_start = time.perf_counter()
        return None

    def open_tick(self, k: int) -> End | None:
        if k == self.n_ticks:
            TRACE.mark("world_top", k)
            return End(0, k=k)
        if k - self.acked > self.window:
            end = self.wait_for_recorder(k)
            if end is not None:
                return end
        if k in (0, STEADY_FROM_TICK):
            self.mark(k)
        for vid in sorted(self.pending):
            self.lose(vid, k, "its liveliness token vanished")
        self.pending.clear()
        for vid in self.ids:
            if vid in self.active and self.crash_tick[vid] == k:
                if self.faults.abort_on_loss:
                    return self.abort(f"vehicle {vid} crashed (scheduled fault at tick {k})", k)
                self.lose(vid, k, "scheduled crash")
            elif vid not in self.active:
                with self.mb.cond:
                    back = self.alive(vid) and self.tokens[vid][0] > self.lives_at_loss[vid]
                if back:
                    self.active.add(vid)
                    self.world.lost.discard(vid)
                    self.counters[f"rejoined_at_tick.{vid}"] = float(k)
                    log.warning("%s rejoins at tick %d", vid, k)
        if self.pace:
            delay = self.wall0 + k * self.period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        TRACE.mark("world_top", k)
        for vid in self.ids:  # the vehicles wait for these; the channel needs Truth(k) only at k + 1
            if vid in self.active and vid not in self.sent_ahead:
                body = self.world.measure(vid).encode()
                TRACE.mark("meas_put", k)
                self.pub_meas[vid].put(body)
                TRACE.mark("meas_put_done", k)
        with self.mb.cond:
            self.sent_ahead.clear()
        self.pub_truth.put(self.world.truth().encode())
        return None

    def wait_for_recorder(self, k: int) -> End | None:
        """Back-pressure: hold tick k until the recorder has acknowledged Truth(k − W) — or it is
        lost, a signal comes, or ``stall_timeout_s`` passes (an abort each)."""
        t0 = time.perf_counter()
        ok = self.mb.wait(lambda: k - self.acked <= self.window or bool(self.other_lost()), self.conf.stall_timeout_s)
        self.counters["recorder_waits"] = self.counters.get("recorder_waits", 0.0) + 1.0
        self.counters["recorder_wait_s"] = self.counters.get("recorder_wait_s", 0.0) + time.perf_counter() - t0
        if self.other_lost():
            role, pid = self.other_lost()[0]
            return self.abort(f"{role} {pid} disappeared (process lost)", k)
        if self.mb.stopped:
            return self.abort(f"interrupted ({self.mb.stop_reason})", k)
        if not ok:
            return self.abort(f"stalled: the recorder has not acknowledged tick {k - self.window} "
                              f"in {self.conf.stall_timeout_s:g} s", k)
        return None

    def ready(self, k: int) -> bool:
        if self.early and len(self.arrivals.get(k, ())) > self.seen:
            return True  # a command to step ahead with
        return not self.waited(k) or bool(self.other_lost()) or any(
            not self.alive(vid) for vid in self.active if vid not in self.pending)

    def deadline(self, k: int) -> float:
        return self.wall0 + (k + 1) * self.period_s if self.pace else time.monotonic() + self.conf.stall_timeout_s

    def woken(self, k: int, ok: bool) -> End | bool:
        with self.mb.cond:
            gone = [vid for vid in self.ids if vid in self.active and vid not in self.pending and not self.alive(vid)]
        if self.other_lost():
            role, pid = self.other_lost()[0]
            return self.abort(f"{role} {pid} disappeared (process lost)", k)
        if self.mb.stopped:
            return self.abort(f"interrupted ({self.mb.stop_reason})", k)
        if gone:
            self.pending.update(gone)  # held from k + 1; its Cmd(k), if it came, is still applied
            if self.waited(k):
                return False  # the others' commands
        if self.early:
            self.step_ahead(k)
            if ok and self.waited(k):
                return False  # a command came, not the last: wait for the others
        if not ok and not self.pace and self.waited(k):
            return self.abort(f"stalled: no command for tick {k} from {', '.join(self.waited(k))}", k)
        return True

    def step_ahead(self, k: int) -> None:
        """Every plant whose Cmd(k) is in steps to k+1 now, and its Meas(k+1) goes out at once
        when tick k+1 will open for it (not the last tick, the recorder within its window, no
        crash scheduled at k+1, no loss pending, a finite state); the rest of the tick waits for
        the others. The plants are independent and each vehicle's sensor noise its own stream, so
        the trace is the barrier's (docs/decisions.md "A tick that waits only for what it needs")."""
        with self.mb.cond:
            fresh = list(self.arrivals.get(k, ()))[self.seen:]
            self.seen += len(fresh)
        for vid in fresh:
            if vid not in self.active:
                continue  # take() holds its plant at zero thrust
            msg = self.mb.pop(("cmd", k, vid))
            assert isinstance(msg, Cmd)
            self.held[vid] = (msg.tau_u_n, msg.tau_r_nm)
            self.world.step_vehicle(vid, self.held[vid])
            self.stepped.add(vid)
            self.counters["stepped_ahead"] = self.counters.get("stepped_ahead", 0.0) + 1.0
            if (k + 1 < self.n_ticks and k + 1 - self.acked <= self.window and self.crash_tick[vid] != k + 1
                    and vid not in self.pending and self.world.non_finite_state(vid) is None):
                body = self.world.measure(vid, k + 1).encode()
                with self.mb.cond:  # before the put: its Cmd(k+1) may be back before the put returns
                    self.sent_ahead.add(vid)
                TRACE.mark("meas_put", k + 1)
                self.pub_meas[vid].put(body)
                TRACE.mark("meas_put_done", k + 1)

    def take(self, k: int) -> dict[str, Thrust]:
        for vid in self.ids:
            if vid in self.stepped:
                continue  # stepped ahead with its Cmd(k)
            msg = self.mb.pop(("cmd", k, vid))
            if vid not in self.active:
                self.held[vid] = (0.0, 0.0)
            elif msg is None:
                if vid in self.pending:
                    self.held[vid] = (0.0, 0.0)
                else:
                    self.misses[vid] += 1  # realtime deadline missed: the previous command is held
            else:
                self.held[vid] = (msg.tau_u_n, msg.tau_r_nm)
        return self.held

    def step(self, k: int, inputs: dict[str, Thrust]) -> End | None:
        self.world.step(inputs, done=self.stepped)
        with self.mb.cond:  # tick k is over: the next tick's arrivals count from here
            self.stepped.clear()
            self.arrivals.pop(k, None)
            self.seen = 0
        blown = self.world.non_finite()  # a NaN/inf plant state ends the run, naming vehicle and tick
        if blown is not None:
            vid, what = blown
            return self.abort(f"non-finite plant state of vehicle {vid} at tick {k + 1} ({what}; τ = "
                              f"{inputs[vid][0]:.4g} N, {inputs[vid][1]:.4g} N m held over tick {k})", k + 1)
        return None

    # -- the end ------------------------------------------------------------------------------------
    def abort(self, reason: str, k: int) -> End:
        return End(1, reason, k=k, linger_s=ABORT_LINGER_S)

    def saves_trace(self, end: End) -> bool:
        return end.code == 0

    def goodbye(self, end: End) -> None:
        k = self.k if end.k is None else end.k
        if end.code == 0:
            self.mark(k)
            self.pub_truth.put(self.world.truth().encode())
            self.collect(k, time.perf_counter() - self.t_start)
            self.pub_control.put(Control(kind="done", k=k, stats=self.counters).encode())
            return
        log.error("aborting run: %s", end.reason)
        self.collect(k, time.perf_counter() - self.t_start)
        self.pub_control.put(Control(kind="abort", k=k, reason=end.reason, stats=self.counters).encode())

    def last_words(self, end: End) -> str | None:
        """``world: run aborted at tick K: REASON`` (the launcher's ``first_failure`` reads it)."""
        if end.code == 0:
            return None
        return f"world: run aborted at tick {self.k if end.k is None else end.k}: {end.reason}"

    def stats(self, end: End) -> dict[str, float]:
        return self.counters

    def collect(self, ticks: int, wall_s: float) -> None:
        c = self.counters
        c.update({f"deadline_misses.{vid}": float(n) for vid, n in self.misses.items()})
        c.update({f"min_clearance_m.{vid}": x for vid, x in self.world.min_clearance.items()})
        c.update({f"penetration_ticks.{vid}": float(n) for vid, n in self.world.penetration_ticks.items()})
        c.update({"malformed": float(self.mb.malformed), "forged": float(self.mb.forged), "ticks": float(ticks),
                  "lockstep_wall_s": wall_s})

    @staticmethod
    def mark(k: int) -> None:
        """metrics.json's startup_s (tick 0), bench_scale.py's steady window: the tick's unix time."""
        print(f"{TICK_MARK.format(k=k)}{time.time():.6f}", file=sys.stderr, flush=True)
