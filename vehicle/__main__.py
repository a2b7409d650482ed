"""Vehicle process: one vehicle's estimators, path-following and cooperative controllers.

``python -m vehicle --id asc1 --run-id ID --scenario FILE [--connect tcp/HOST:7447] [--rejoin]``

The command line becomes a :class:`vehicle.node.VehicleConf`; :class:`vehicle.node.VehicleNode`
is the process (a lockstep follower of the world: docs/architecture.md §One tick).
"""

from __future__ import annotations

import argparse
import sys

from fleet.bus.node import load_scenario_of
from fleet.bus.options import SessionOptions, add_session_arguments
from fleet.bus.session import die
from vehicle.node import VehicleConf, VehicleNode


def parse_args(argv: list[str] | None = None) -> VehicleConf:
    ap = argparse.ArgumentParser(prog="python -m vehicle", description=__doc__.splitlines()[0])
    ap.add_argument("--id", required=True, help="vehicle id (as in the scenario's [[vehicles]] table)")
    add_session_arguments(ap)
    ap.add_argument("--start-timeout", type=float, default=60.0)
    ap.add_argument("--rejoin", action="store_true",
                    help="a restarted vehicle: join the running lockstep at the first tick the world sends")
    args = ap.parse_args(argv)
    return VehicleConf(session=SessionOptions.from_args(args), vid=args.id, start_timeout_s=args.start_timeout,
                       rejoin=args.rejoin)


def main(conf: VehicleConf) -> int:
    sc = load_scenario_of(conf.session)
    if conf.vid not in sc.vehicle_ids:
        die(f"{conf.session.scenario}: vehicles: no vehicle {conf.vid!r} (vehicles: {', '.join(sc.vehicle_ids)})")
    return VehicleNode(conf, sc).run()


if __name__ == "__main__":
    sys.exit(main(parse_args()))
