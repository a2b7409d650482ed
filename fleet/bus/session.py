"""The thin transport shell every process shares: Zenoh session, publishers, a lockstep mailbox.

Each process's ``__main__`` opens one session with :func:`open_session` (peer mode, multicast
scouting off, explicit endpoints: loopback by default, any hosts with ``--connect``/``--listen``),
declares its liveliness token, and subscribes through a :class:`Mailbox`: Zenoh callbacks only
decode and file messages by (kind, key); the main thread waits on a condition with a deadline
(DESIGN §Messages). Malformed payloads are counted and dropped. Publishers are reliable with
congestion control BLOCK, so nothing a run records is dropped (FIELD-NOTES: DROP lost ~25% of a
burst).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from fleet.bus.keys import Keys
from fleet.bus.messages import Message, MessageError, decode

log = logging.getLogger("fleet.bus")


def zenoh_config(*, listen: list[str], connect: list[str], config_file: str | None = None,
                 lease_s: float | None = None) -> zenoh.Config:
    """Peer mode, no multicast scouting, the given endpoints (JSON5 values, FIELD-NOTES).

    ``lease_s``: the transport lease (``transport/link/tx/lease``, ms in Zenoh; its default 10 s):
    how long a silent peer stays alive. Zenoh sends ``keep_alive`` (4) keep-alives per lease, a
    ratio, so it needs no adjustment (the scenario's ``faults.lease_s``)."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    if lease_s is not None:
        cfg.insert_json5("transport/link/tx/lease", str(round(lease_s * 1000.0)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if not listen and connect and all(_is_loopback(e) for e in connect):
        listen = ["tcp/127.0.0.1:0"]  # stay on loopback (Zenoh's default peer listens on every interface)
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0]
    return host.startswith("127.") or host in ("localhost", "[::1]")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every process kind shares (so a fleet can span hosts: docs/multi-host.md)."""
    parser.add_argument("--run-id", required=True, help="run id: every key lives under cpf/<run-id>/")
    parser.add_argument("--scenario", required=True, help="resolved scenario .toml (the run folder's scenario.toml)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file to start from")
    parser.add_argument("--log-level", default="WARNING", help="Python log level (DEBUG, INFO, WARNING …)")


@contextlib.contextmanager
def open_session(args: argparse.Namespace, lease_s: float | None = None) -> Iterator[zenoh.Session]:
    cfg = zenoh_config(listen=args.listen, connect=args.connect, config_file=args.zenoh_config, lease_s=lease_s)
    with zenoh.open(cfg) as session:
        yield session


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
        express=True,  # lockstep messages are on the critical path: no batching delay
    )


class Mailbox:
    """Messages filed by (kind, key) for the main thread; liveliness of the run's processes.

    ``file`` turns a message into a slot key (or None to ignore it); ``wait(pred, timeout)``
    blocks until ``pred()`` holds, the deadline passes or :meth:`stop` is called.
    """

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.slots: dict[Any, Message] = {}
        self.malformed = 0
        self.present: set[tuple[str, str]] = set()
        self.lost: list[tuple[str, str]] = []
        self.stopped = False
        self.stop_reason = ""
        self.control: Message | None = None
        self._subs: list[Any] = []  # keep subscriber objects referenced

    # -- callbacks (Zenoh threads): decode, file, notify; nothing else ------------------------------
    def subscribe(
        self, session: zenoh.Session, key: str, file: Callable[[Message], Any], expect: type[Message]
    ) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), expect)
            except MessageError as exc:
                with self.cond:
                    self.malformed += 1
                log.warning("dropped malformed message on %s: %s", sample.key_expr, exc)
                return
            slot = file(msg)
            with self.cond:
                if slot is None:  # not for this process, or too late for its tick
                    return
                self.slots[slot] = msg
                self.cond.notify_all()

        self._subs.append(session.declare_subscriber(key, on_sample))

    def subscribe_stream(self, session: zenoh.Session, key: str, expect: type[Message] | None,
                         sink: Callable[[Message], None]) -> None:
        """Deliver every valid message to ``sink`` (called on Zenoh's thread: keep it trivial)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), expect)
            except MessageError as exc:
                with self.cond:
                    self.malformed += 1
                log.warning("dropped malformed message on %s: %s", sample.key_expr, exc)
                return
            with self.cond:
                sink(msg)
                self.cond.notify_all()

        self._subs.append(session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, session: zenoh.Session, keys: Keys) -> None:
        def on_token(sample: zenoh.Sample) -> None:
            who = keys.parse_alive(str(sample.key_expr))
            if who is None:
                return
            with self.cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.present.add(who)
                else:
                    self.present.discard(who)
                    self.lost.append(who)
                self.cond.notify_all()

        self._subs.append(session.liveliness().declare_subscriber(keys.alive_all, on_token, history=True))

    def watch_control(self, session: zenoh.Session, keys: Keys) -> None:
        def on_control(msg: Message) -> None:
            self.control = msg

        self.subscribe_stream(session, keys.control, None, on_control)

    # -- main thread -------------------------------------------------------------------------------
    def stop(self, reason: str) -> None:
        with self.cond:
            if not self.stopped:
                self.stopped, self.stop_reason = True, reason
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout_s: float | None) -> bool:
        """True when ``pred()`` holds (checked under the lock); False on timeout or stop."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                if self.stopped:
                    return False
                remaining = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
            return True

    def pop(self, slot: Any) -> Message | None:
        with self.cond:
            return self.slots.pop(slot, None)


def install_stop_handlers(mailbox: Mailbox) -> None:
    """SIGINT/SIGTERM end the process's loop cleanly (no traceback), whatever it is waiting on."""

    def handler(signum: int, _frame: Any) -> None:
        mailbox.stop(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def read_scenario_arg(path: str):
    """Load the ``--scenario`` file of a process; a bad one is a one-line error and exit 2."""
    from fleet.scenario.config import load_scenario  # local: keeps bus importable without the schema
    from fleet.scenario.schema import ScenarioError

    try:
        return load_scenario(str(Path(path)))
    except ScenarioError as exc:
        die(str(exc))


def die(message: str, code: int = 2) -> None:
    """One line on stderr and a non-zero exit: how every process reports bad input."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


def linger_until_gone(mailbox: Mailbox, who: tuple[str, str], timeout_s: float = 30.0) -> None:
    """Keep the session open until ``who`` (normally the recorder) has left, so that everything
    this process published reaches it before the session closes."""
    deadline = time.monotonic() + timeout_s
    with mailbox.cond:
        while who in mailbox.present and time.monotonic() < deadline:
            mailbox.cond.wait(0.1)


def wait_matching(publishers: list[zenoh.Publisher], mailbox: Mailbox, timeout_s: float) -> bool:
    """Wait until every publisher has a matching subscriber (its peer's subscription has reached
    this session), so that the first message of the run cannot be published into the void. Every
    process declares its subscribers first, then waits here, then declares its liveliness token."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not mailbox.stopped:
        if all(p.matching_status.matching for p in publishers):
            return True
        time.sleep(0.005)
    return all(p.matching_status.matching for p in publishers)
