"""World process: owns the tick, the true plants, the current, the sensors and the obstacles.

``python -m world --run-id ID --scenario FILE [--listen tcp/0.0.0.0:7447] [--connect …]``

The command line becomes a :class:`world.node.WorldConf`; :class:`world.node.WorldNode` is the
process (the lockstep's owner: docs/architecture.md §One tick).
"""

from __future__ import annotations

import argparse
import sys

from fleet.bus.node import load_scenario_of
from fleet.bus.options import SessionOptions, add_session_arguments
from world.node import WorldConf, WorldNode


def parse_args(argv: list[str] | None = None) -> WorldConf:
    ap = argparse.ArgumentParser(prog="python -m world", description=__doc__.splitlines()[0])
    add_session_arguments(ap)
    ap.add_argument("--realtime", type=float, default=0.0, metavar="F",
                    help="pace ticks to F × wall clock (0: as fast as lockstep allows)")
    ap.add_argument("--start-timeout", type=float, default=60.0, help="seconds to wait for all processes")
    ap.add_argument("--stall-timeout", type=float, default=300.0, help="seconds without progress before aborting")
    ap.add_argument("--pipelined", action="store_true",
                    help="step each plant as soon as its command is in and send its next measurement at once "
                         "(the same trace as the barrier's; docs/decisions.md)")
    args = ap.parse_args(argv)
    return WorldConf(session=SessionOptions.from_args(args), realtime=args.realtime,
                     start_timeout_s=args.start_timeout, stall_timeout_s=args.stall_timeout, pipelined=args.pipelined)


def main(conf: WorldConf) -> int:
    sc = load_scenario_of(conf.session)
    return WorldNode(conf, sc).run()


if __name__ == "__main__":
    sys.exit(main(parse_args()))
