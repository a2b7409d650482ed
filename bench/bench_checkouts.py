"""One checkout against another on the same machine in the same sitting: the lockstep and scale
benchmarks run from both, interleaved (base, head, base, head, …), and their medians compared.

    python bench/bench_checkouts.py --base ../base-checkout [--head .] [--rounds 3] [--scale-n 16]
        [--fleet 5 [--fleet-duration 60]] [--head-env NAME=VALUE]…

Each checkout runs its own code with its own venv (``<checkout>/.venv/bin/python``); a refactor
claims "no slower" when every ratio head ÷ base is within the rounds' spread of 1. Per round and
checkout: ``bench/bench_lockstep.py --repeats 1`` (scenario 1b, FLC: the world's wall per tick and
the overhead over the same computation in one process), ``bench/bench_scale.py --n N``
(N Mares with the L-MPC, wall per tick) and, with ``--fleet``, one ``fleet run SCENARIO --no-rrd``
as installed (metrics.json's wall per tick). ``--head-env``: environment variables of the head's
runs only, so that a lever that is a setting (``ZENOH_RUNTIME``, say) is A/B'd with ``--base .``
on one checkout. Writes bench/results/checkouts.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(tree: Path, args: list[str], env: dict[str, str]) -> None:
    proc = subprocess.run([str(tree / ".venv/bin/python"), *args], cwd=tree, capture_output=True, text=True,
                          env=os.environ | env)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"bench_checkouts: {' '.join(args)} in {tree} exited {proc.returncode}: {tail}")


def lockstep(tree: Path, env: dict[str, str]) -> dict[str, float]:
    _run(tree, ["bench/bench_lockstep.py", "--repeats", "1"], env)
    res = json.loads((tree / "bench/results/lockstep.json").read_text())
    return {"lockstep_fleet_ms": res["fleet_wall_per_tick_ms_median"],
            "lockstep_overhead_ms": res["overhead_per_tick_ms_median"]}


def scale(tree: Path, n: int, env: dict[str, str]) -> dict[str, float]:
    out = "checkouts-scale.json"
    _run(tree, ["bench/bench_scale.py", "--n", str(n), "--output", out], env)
    row = json.loads((tree / "bench/results" / out).read_text())[0]
    return {f"scale{n}_wall_ms": row["wall_ms"], f"scale{n}_startup_s": row["startup_s"]}


def fleet_run(tree: Path, scenario: str, duration_s: float, env: dict[str, str]) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="cpf-checkouts-") as tmp:
        _run(tree, ["-m", "fleet", "-q", "run", scenario, "--no-rrd", "--duration", str(duration_s),
                    "--out", str(Path(tmp) / "run")], env)
        m = json.loads((Path(tmp) / "run" / "metrics.json").read_text())
    return {f"fleet{scenario}_wall_ms": m["wall_per_tick_ms"]}


def env_pairs(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"bench_checkouts: --head-env {item!r}: expected NAME=VALUE")
        out[name] = value
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the checkout to compare against (with its .venv)")
    ap.add_argument("--head", type=Path, default=ROOT, help="the checkout measured (default: this one)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scale-n", type=int, default=16, help="fleet size of the scale run (0: none)")
    ap.add_argument("--fleet", metavar="SCENARIO", help="also one fleet run of SCENARIO per round (wall per tick)")
    ap.add_argument("--fleet-duration", type=float, default=60.0, help="its duration [s]")
    ap.add_argument("--head-env", action="append", default=[], metavar="NAME=VALUE",
                    help="an environment variable of the head's runs only (repeatable)")
    args = ap.parse_args()
    trees = {"base": args.base.resolve(), "head": args.head.resolve()}
    envs = {"base": {}, "head": env_pairs(args.head_env)}
    for name, tree in trees.items():
        if not (tree / ".venv/bin/python").exists() or not (tree / "bench/bench_lockstep.py").exists():
            print(f"bench_checkouts: {tree}: not a checkout with its .venv ({name})", file=sys.stderr)
            return 2
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in trees}
    for r in range(args.rounds):
        for name, tree in trees.items():
            env = envs[name]
            got = lockstep(tree, env) | (scale(tree, args.scale_n, env) if args.scale_n else {})
            if args.fleet:
                got |= fleet_run(tree, args.fleet, args.fleet_duration, env)
            for key, value in got.items():
                samples[name].setdefault(key, []).append(value)
            print(f"round {r + 1} {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in got.items()), flush=True)
    med = {name: {k: statistics.median(v) for k, v in s.items()} for name, s in samples.items()}
    ratio = {k: med["head"][k] / med["base"][k] for k in med["head"] if med["base"].get(k)}
    for key, value in ratio.items():
        print(f"{key:24s} base {med['base'][key]:8.2f}  head {med['head'][key]:8.2f}  head/base {value:.3f}")
    res = ROOT / "bench" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "checkouts.json").write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()}, "envs": envs,
                                                    "samples": samples, "medians": med, "ratio": ratio},
                                                   indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
