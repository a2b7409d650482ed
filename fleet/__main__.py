"""``python -m fleet``: the same command line as ``fleet`` (fleet/cli.py)."""

import sys

from fleet.cli import main

if __name__ == "__main__":
    sys.exit(main())
