"""The options every process of a run shares: how it joins the run's bus (its session options).

Where it sits: each process's entry point (``python -m world|vehicle|channel``,
``python -m fleet.run.recorder``) parses its command line into a frozen :class:`SessionOptions`
(:func:`add_session_arguments`, :meth:`SessionOptions.from_args`) and the domain takes only that:
:func:`fleet.bus.session.open_session` opens the session from it, :class:`fleet.bus.node.Node`
reads the run id and the scenario file from it. The launcher goes the other way: it builds a
process's options and writes them onto its command line (:meth:`SessionOptions.argv`), so what a
child parses is what the launcher meant (tests/test_fleet.py checks the round trip).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass


@dataclass(frozen=True)
class SessionOptions:
    """How one process joins the run's bus (docs/multi-host.md, docs/keys.md §Trust).

    ``run_id``: every key lives under ``cpf/<run_id>/``; ``scenario``: the resolved scenario file
    (the run folder's ``scenario.toml``); ``connect``/``listen``: Zenoh endpoints
    (``tcp/10.0.0.5:7447``); ``zenoh_config``: a Zenoh JSON5 file to start from; ``credentials``:
    this process's credential file (none: an unauthenticated bus); ``peer``: the local bus's direct
    links (the vehicles and the channel are Zenoh peers, the channel listens for the vehicles, the
    world brokers nothing between peers: docs/keys.md §Trust); ``log_level``: Python's;
    ``lease_s``: the transport lease (the scenario's ``faults.lease_s``; None: Zenoh's 10 s), set by
    the node from the scenario, never on a command line."""

    run_id: str
    scenario: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    credentials: str | None = None
    peer: bool = False
    log_level: str = "WARNING"
    lease_s: float | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SessionOptions:
        """The options :func:`add_session_arguments` parsed."""
        return cls(run_id=args.run_id, scenario=args.scenario, connect=tuple(args.connect),
                   listen=tuple(args.listen), zenoh_config=args.zenoh_config, credentials=args.credentials,
                   peer=args.peer, log_level=args.log_level)

    def argv(self) -> list[str]:
        """These options as the command line :func:`add_session_arguments` parses (``lease_s``
        apart: it comes from the scenario)."""
        out = ["--run-id", self.run_id, "--scenario", self.scenario, "--log-level", self.log_level]
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.zenoh_config is not None:
            out += ["--zenoh-config", self.zenoh_config]
        if self.credentials is not None:
            out += ["--credentials", self.credentials]
        if self.peer:
            out.append("--peer")
        return out


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line options of :class:`SessionOptions` (every process kind has them, so a fleet
    can span hosts: docs/multi-host.md)."""
    parser.add_argument("--run-id", required=True, help="run id: every key lives under cpf/<run-id>/")
    parser.add_argument("--scenario", required=True, help="resolved scenario .toml (the run folder's scenario.toml)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file to start from")
    parser.add_argument("--credentials", default=None, metavar="FILE",
                        help="this process's bus credentials (0600 JSON written by fleet run: docs/keys.md §Trust); "
                             "without it the bus is unauthenticated")
    parser.add_argument("--peer", action="store_true",
                        help="direct links: the vehicles and the channel are Zenoh peers, the channel listens for "
                             "the vehicles (the world: broker nothing between peers; docs/keys.md §Trust)")
    parser.add_argument("--log-level", default="WARNING", help="Python log level (DEBUG, INFO, WARNING …)")
