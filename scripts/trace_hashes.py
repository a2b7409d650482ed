"""Behaviour-unchanged check: every bundled scenario as a real fleet run at a short duration, the
SHA-256 of its ``trace.csv`` and ``events.csv``.

A refactoring keeps behaviour when these hashes equal the ones taken on the commit before it, on
the same machine (floating-point results depend on the CPU and the libraries, so the hashes are
compared between commits on one machine, not against a number stored for every machine).

Usage::

    python scripts/trace_hashes.py --record hashes.json [--jobs 2] [--only 1b,5]
    python scripts/trace_hashes.py --check hashes.json [--jobs 2]

``--check`` exits 1 and names every case whose hash changed. Each case is one ``fleet run`` with a
fixed seed (``CASES``: the bundled scenarios, plus the other controllers and the RTI on 1b).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

# (case name, fleet run arguments): a short duration that still shows what the scenario is for
CASES: dict[str, list[str]] = {
    **{name: [name, "--duration", "30"] for name in (
        "1a", "1b", "2a", "2b", "3a", "3a-cw", "3a-modem", "3b", "4-current", "4a-i", "4a-ii", "4b", "5",
        "6a", "6b", "6c", "6d", "6e")},
    "5-lost": ["5-lost", "--duration", "125"],  # AUV3's scheduled crash at 120 s
    "scale-16": ["scale-16", "--duration", "10"],
    "scale-64": ["scale-64", "--duration", "3"],
    "1b-flc": ["1b", "--duration", "30", "--controller", "flc"],
    "1b-mpc": ["1b", "--duration", "30", "--controller", "mpc"],
    "1b-lmpc-vt": ["1b", "--duration", "30", "--controller", "lmpc-vt"],
    "1b-rti": ["1b", "--duration", "30", "--solver", "rti"],
    "2a-ipopt": ["2a", "--duration", "20", "--solver", "ipopt"],
    "3a-lossy": ["3a", "--duration", "30", "--set", "channel.loss_probability=0.3", "--seed", "7"],
}
SEED = "1"


def fleet_command() -> list[str]:
    """The ``fleet`` of this interpreter's environment."""
    return [sys.executable, "-m", "fleet"]


def run_case(name: str, args: list[str], root: Path) -> dict[str, str]:
    out = root / name
    cmd = [*fleet_command(), "-q", "run", *args, "--out", str(out), "--no-rrd"]
    if "--seed" not in args:
        cmd += ["--seed", SEED]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode not in (0, 3):
        return {"error": f"exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}"}
    return {f: hashlib.sha256((out / f).read_bytes()).hexdigest() for f in ("trace.csv", "events.csv")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--record", metavar="FILE", help="write the hashes to FILE")
    mode.add_argument("--check", metavar="FILE", help="compare against FILE; exit 1 on any difference")
    ap.add_argument("--jobs", type=int, default=2, help="fleets at a time (lockstep: load does not change a trace)")
    ap.add_argument("--only", default="", help="comma-separated case names (default: every case)")
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    with tempfile.TemporaryDirectory(prefix="cpf-hashes-") as tmp, \
            concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {n: pool.submit(run_case, n, CASES[n], Path(tmp)) for n in names}
        got = {n: f.result() for n, f in futures.items()}
    if args.record:
        Path(args.record).write_text(json.dumps(got, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        errors = [n for n, h in got.items() if "error" in h]
        for n in errors:
            print(f"{n}: {got[n]['error']}", file=sys.stderr)
        print(f"recorded {len(got) - len(errors)} case(s) to {args.record}")
        return 1 if errors else 0
    want = json.loads(Path(args.check).read_text(encoding="utf-8"))
    bad = []
    for n in names:
        if n not in want:
            print(f"{n}: not in {args.check}")
            bad.append(n)
        elif got[n] != want[n]:
            diff = [f for f in ("trace.csv", "events.csv", "error") if got[n].get(f) != want[n].get(f)]
            print(f"{n}: CHANGED ({', '.join(diff)}){' ' + got[n]['error'] if 'error' in got[n] else ''}")
            bad.append(n)
        else:
            print(f"{n}: identical")
    print(f"{len(names) - len(bad)}/{len(names)} identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
