"""``python -m fleet`` and the ``fleet`` command: the same command line (fleet/cli.py).

The entry point takes Ctrl-C and SIGTERM over first (fleet/run/interrupt.py), then imports the
command line: a signal during that second of imports is an interrupt like any other, not a
``KeyboardInterrupt`` traceback.
"""

import sys


def main() -> int:
    from fleet.run import interrupt

    interrupt.defer()
    from fleet.cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
