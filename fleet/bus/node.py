"""One process of a run on the bus: the lockstep node every process kind is built on.

Where it sits: between a process's entry point (``world/__main__.py``, ``vehicle/__main__.py``,
``channel/__main__.py``, ``fleet/run/recorder.py``: the command line parsed into a frozen conf,
then ``main(conf)``) and its pure core (``World``, ``VehicleCore``, ``ChannelModel``,
``RunRecorder``: no Zenoh). A process kind is a subclass of :class:`Node` (``world/node.py``,
``vehicle/node.py``, ``channel/node.py``, ``fleet.run.recorder.RecorderNode``) that says what it
hears, what it says and what one tick is; the node runs it, always in this order
(:meth:`Node.run`):

1. :meth:`Node.build`: the kind's pure core, built from the scenario (solvers and all: the slow
   part of a start-up);
2. SIGINT/SIGTERM handlers (they end the loop at its next wait, without a traceback), then the
   session: authenticated, with the scenario's lease (:func:`fleet.bus.session.open_session`);
3. the declarations: the liveliness watch (of the run's own processes only, for a kind that acts
   on any process's loss: :attr:`Node.knows_run`), ``Control`` (:attr:`Node.hears_control`), the
   kind's inputs and outputs (:meth:`Node.declare`: :meth:`inbox`, :meth:`stream`,
   :meth:`output`) and its goodbye publisher;
4. a wait until every output has a matching subscriber (the first message of the run is never
   published into the void), then the liveliness token: the others see this process only once
   it can hear them;
5. :meth:`Node.start` (the world waits there for every process's token);
6. ticks, each :meth:`Node.tick`, until one returns an :class:`End`: open the tick
   (:meth:`open_tick`), wait until its inputs are complete or something ends it (:meth:`ready`,
   with :meth:`deadline`, judged by :meth:`woken`; then the tick trace's ``<role>_woke``), take
   them out of the mailbox (:meth:`take`), the kind's pure step (:meth:`step`), publish what it
   gave (:meth:`publish`), then k + 1;
7. the end (:meth:`Node.finish`): the tick trace (``CPF_TICK_TRACE``), the kind's last words
   (:meth:`goodbye`), ``Finished`` with its counters (:meth:`stats`), the token undeclared and a
   stay until the recorder has left (what was published reaches it before the session closes).

The mailbox (:class:`fleet.bus.session.Mailbox`) is the only state the Zenoh callbacks touch: a
filing callback (:meth:`inbox`) may read :attr:`Node.k`, the tick the loop is at, to refuse a
message for a tick it cannot be at (docs/keys.md §Trust).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

import zenoh

from fleet.bus.keys import Keys
from fleet.bus.messages import Control, Finished, Message
from fleet.bus.options import SessionOptions
from fleet.bus.session import (
    TRACE,
    Mailbox,
    install_stop_handlers,
    linger_until_gone,
    open_session,
    publisher,
    read_scenario_arg,
    setup_logging,
    wait_matching,
)

if TYPE_CHECKING:
    from fleet.scenario.config import Scenario

In = TypeVar("In")  # what :meth:`Node.take` gives :meth:`Node.step`: one tick's inputs
Out = TypeVar("Out")  # what :meth:`Node.step` gives :meth:`Node.publish`: one tick's outputs

RECORDER = ("recorder", "recorder")
WORLD = ("world", "world")


@dataclass(frozen=True)
class End:
    """How a node's loop ended. ``code``: the process's exit code; ``reason``: why (the world's
    abort reason, the recorder's status reason); ``k``: the tick it names (None: the tick the
    loop is at); ``goodbye``: False leaves at once, without ``Finished`` or a stay (a scheduled
    crash); ``linger_s``: how long to stay for the recorder at most."""

    code: int
    reason: str = ""
    k: int | None = None
    goodbye: bool = True
    linger_s: float = 30.0


def load_scenario_of(session: SessionOptions) -> Scenario:
    """What every entry point does first: logging at the process's level, then the run's scenario
    (a bad file: one line on stderr, exit 2)."""
    setup_logging(session.log_level)
    return read_scenario_arg(session.scenario)


def run_processes(sc: Scenario) -> set[tuple[str, str]]:
    """Every (role, id) of a run: the world, the channel, the recorder and each vehicle."""
    return {WORLD, ("channel", "channel"), RECORDER} | {("vehicle", vid) for vid in sc.vehicle_ids}


class Node(Generic[In, Out]):
    """A process of the run: its session, mailbox, liveliness, lockstep loop and end.

    A kind sets the class attributes and overrides the hooks it needs; the defaults are those of
    a plain lockstep follower (a vehicle, the channel): no opening, wait without a deadline, a
    stop signal ends the run with exit code 1.

    Class attributes: :attr:`role`; :attr:`hears_control` (subscribe to the world's ``Control``:
    :attr:`Mailbox.control`); :attr:`knows_run` (liveliness of the run's processes only, any other
    token counted as forged: a kind that acts on the loss of any process); :attr:`says_goodbye`
    (publish ``Finished``); :attr:`lingers` (stay until the recorder has left);
    :attr:`keeps_token_while_lingering` (the world: its token's loss tells the others the run is
    over); :attr:`trace_name` (the ``CPF_TICK_TRACE`` file, None: none; may be set per instance).
    """

    role: ClassVar[str]
    hears_control: ClassVar[bool] = False
    knows_run: ClassVar[bool] = False
    says_goodbye: ClassVar[bool] = True
    lingers: ClassVar[bool] = True
    keeps_token_while_lingering: ClassVar[bool] = False
    trace_name: str | None = None

    def __init__(self, session: SessionOptions, sc: Scenario, pid: str, *, start_timeout_s: float = 60.0) -> None:
        self.sc = sc
        self.pid = pid
        self.options = dataclasses.replace(session, lease_s=sc.faults.lease_s)
        self.keys = Keys(session.run_id)
        self.mb = Mailbox(self.keys)
        self.start_timeout_s = start_timeout_s
        self.k = 0  # the tick the loop is at (filing callbacks read it)
        self._woke = f"{self.role}_woke"  # the tick trace's event when a tick's wait is over
        self.session: zenoh.Session | None = None
        self._matched: list[zenoh.Publisher] = []
        self._finished: zenoh.Publisher | None = None
        self._token: Any = None

    # -- what a kind declares (in :meth:`declare`) ------------------------------------------------
    def inbox(self, key: str, kind: type[Message], file: Callable[[Message], Any]) -> None:
        """Hear ``kind`` on ``key``: ``file(msg)`` (on Zenoh's thread, under the mailbox's lock)
        returns its slot, None to ignore it or ``FORGED`` to drop and count it (:class:`Mailbox`)."""
        assert self.session is not None
        self.mb.subscribe(self.session, key, file, kind)

    def stream(self, key: str, kind: type[Message] | None, sink: Callable[[Message], None]) -> None:
        """Hear every valid message on ``key``: ``sink(msg)`` on Zenoh's thread (keep it trivial)."""
        assert self.session is not None
        self.mb.subscribe_stream(self.session, key, kind, sink)

    def output(self, key: str, *, matched: bool = True) -> zenoh.Publisher:
        """A reliable publisher on ``key``; ``matched``: wait for its subscriber before the token."""
        assert self.session is not None
        pub = publisher(self.session, key)
        if matched:
            self._matched.append(pub)
        return pub

    # -- hooks ------------------------------------------------------------------------------------
    def build(self) -> None:
        """Build the kind's pure core from :attr:`sc` (before the session: nothing is on the bus yet)."""

    def declare(self) -> None:
        """Subscribe to the kind's inputs and declare its outputs (:meth:`inbox`, :meth:`output`)."""

    def start(self) -> End | None:
        """After the token: anything before tick 0 (the world waits for every process). An End
        ends the run before it began."""
        return None

    def open_tick(self, k: int) -> End | None:
        """The start of tick ``k``, before its wait (the world publishes the tick's measurements;
        a vehicle leaves at its scheduled crash)."""
        return None

    def ready(self, k: int) -> bool:
        """Are tick ``k``'s inputs complete, or is there something that ends the wait (checked
        under the mailbox's lock, on every message)?"""
        raise NotImplementedError

    def deadline(self, k: int) -> float | None:
        """The ``time.monotonic()`` by which the wait of tick ``k`` gives up (None: never)."""
        return None

    def woken(self, k: int, ok: bool) -> End | bool:
        """After a wait (``ok``: :meth:`ready` held; False: a stop signal or the deadline): True
        takes the inputs, False waits again, an End ends the run."""
        return True if ok else End(1, f"interrupted ({self.mb.stop_reason})")

    def take(self, k: int) -> In | End:
        """Tick ``k``'s inputs out of the mailbox, or the End when they will not come. A kind may
        move :attr:`k` here (a rejoining vehicle starts at the world's tick)."""
        raise NotImplementedError

    def step(self, k: int, inputs: In) -> Out | End:
        """The kind's pure step on one tick's inputs: what to publish, or an End."""
        raise NotImplementedError

    def publish(self, k: int, outputs: Out) -> None:
        """Put what :meth:`step` gave on the bus."""

    def goodbye(self, end: End) -> None:
        """The kind's last words, before ``Finished`` (the world's final Truth and Control)."""

    def stats(self, end: End) -> dict[str, float]:
        """The counters of ``Finished`` (the recorder checks what they count has arrived)."""
        return {"malformed": float(self.mb.malformed), "forged": float(self.mb.forged)}

    def saves_trace(self, end: End) -> bool:
        """Does this end write the tick trace (``CPF_TICK_TRACE``)?"""
        return True

    # -- what the kinds share ---------------------------------------------------------------------
    def told_to_end(self) -> bool:
        """The world said done or abort, or is gone: this tick's inputs may never come."""
        return self.mb.control is not None or WORLD in self.mb.lost

    def control_end(self, *, aborted_code: int = 1) -> End:
        """The end of a follower whose inputs will not come: 0 after ``Control(done)``,
        ``aborted_code`` after ``Control(abort)`` (the world's doing, not this process's), 1 when
        the world vanished."""
        ctl = self.mb.control
        if isinstance(ctl, Control) and ctl.kind == "abort":
            return End(aborted_code, ctl.reason)
        if isinstance(ctl, Control) and ctl.kind == "done":
            return End(0)
        return End(1, "the world vanished")

    # -- the one loop ------------------------------------------------------------------------------
    def run(self) -> int:
        """The process, from its core to its end; its exit code."""
        self.build()
        install_stop_handlers(self.mb)
        with open_session(self.options, self.role, self.sc.vehicle_ids) as session:
            self.session = session
            self.mb.watch_liveliness(session, self.keys, run_processes(self.sc) if self.knows_run else None)
            if self.hears_control:
                self.mb.watch_control(session, self.keys)
            self.declare()
            if self.says_goodbye:
                self._finished = self.output(self.keys.finished(self.role, self.pid), matched=False)
            wait_matching(self._matched, self.mb, self.start_timeout_s)
            self._token = session.liveliness().declare_token(self.keys.alive(self.role, self.pid))
            end = self.start()
            while end is None:
                end = self.tick()
            self.finish(end)
        return end.code

    def tick(self) -> End | None:
        """One tick: open it, wait for its inputs, take them, step, publish, k + 1."""
        k = self.k
        end = self.open_tick(k)
        if end is not None:
            return end
        deadline = self.deadline(k)
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            ok = self.mb.wait(lambda: self.ready(k), left)
            verdict = self.woken(k, ok)
            if isinstance(verdict, End):
                return verdict
            if verdict:
                break
        TRACE.mark(self._woke, k)
        inputs = self.take(k)
        if isinstance(inputs, End):
            return inputs
        k = self.k  # take may have moved it (a rejoin)
        outputs = self.step(k, inputs)
        if isinstance(outputs, End):
            return outputs
        self.publish(k, outputs)
        self.k = k + 1
        return None

    def finish(self, end: End) -> None:
        """The end: trace, last words, Finished, token and the stay for the recorder."""
        if not end.goodbye:
            return
        if self.trace_name is not None and self.saves_trace(end):
            TRACE.save(self.trace_name)
        self.goodbye(end)
        if self._finished is not None:
            self._finished.put(Finished(role=self.role, pid=self.pid, stats=self.stats(end)).encode())
        if not self.keeps_token_while_lingering:
            self._token.undeclare()
        if self.lingers:
            linger_until_gone(self.mb, RECORDER, timeout_s=end.linger_s)
        if self.keeps_token_while_lingering:
            self._token.undeclare()

