"""Channel process: the acoustic link between the vehicles' γ publishers and subscribers.

``python -m channel --run-id ID --scenario FILE [--connect tcp/HOST:7447]``

The command line becomes a :class:`channel.node.ChannelConf`; :class:`channel.node.ChannelNode`
is the process (a lockstep follower one tick behind the world: docs/architecture.md §One tick).
"""

from __future__ import annotations

import argparse
import sys

from channel.node import ChannelConf, ChannelNode
from fleet.bus.node import load_scenario_of
from fleet.bus.options import SessionOptions, add_session_arguments


def parse_args(argv: list[str] | None = None) -> ChannelConf:
    ap = argparse.ArgumentParser(prog="python -m channel", description=__doc__.splitlines()[0])
    add_session_arguments(ap)
    return ChannelConf(session=SessionOptions.from_args(ap.parse_args(argv)))


def main(conf: ChannelConf) -> int:
    sc = load_scenario_of(conf.session)
    return ChannelNode(conf, sc).run()


if __name__ == "__main__":
    sys.exit(main(parse_args()))
