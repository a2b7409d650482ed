"""One checkout against another on the same machine in the same sitting: the lockstep and scale
benchmarks run from both, interleaved (base, head, base, head, …), and their medians compared.

    python bench/bench_checkouts.py --base ../base-checkout [--head .] [--rounds 3] [--scale-n 16]

Each checkout runs its own code with its own venv (``<checkout>/.venv/bin/python``); a refactor
claims "no slower" when every ratio head ÷ base is within the rounds' spread of 1. Per round and
checkout: ``bench/bench_lockstep.py --repeats 1`` (scenario 1b, FLC: the world's wall per tick and
the overhead over the same computation in one process) and ``bench/bench_scale.py --n N``
(N Mares with the L-MPC, wall per tick). Writes bench/results/checkouts.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lockstep(tree: Path) -> dict[str, float]:
    subprocess.run([str(tree / ".venv/bin/python"), "bench/bench_lockstep.py", "--repeats", "1"], cwd=tree,
                   check=True, capture_output=True, text=True)
    res = json.loads((tree / "bench/results/lockstep.json").read_text())
    return {"lockstep_fleet_ms": res["fleet_wall_per_tick_ms_median"],
            "lockstep_overhead_ms": res["overhead_per_tick_ms_median"]}


def scale(tree: Path, n: int) -> dict[str, float]:
    out = "checkouts-scale.json"
    subprocess.run([str(tree / ".venv/bin/python"), "bench/bench_scale.py", "--n", str(n), "--output", out],
                   cwd=tree, check=True, capture_output=True, text=True)
    row = json.loads((tree / "bench/results" / out).read_text())[0]
    return {f"scale{n}_wall_ms": row["wall_ms"], f"scale{n}_startup_s": row["startup_s"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the checkout to compare against (with its .venv)")
    ap.add_argument("--head", type=Path, default=ROOT, help="the checkout measured (default: this one)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scale-n", type=int, default=16, help="fleet size of the scale run (0: none)")
    args = ap.parse_args()
    trees = {"base": args.base.resolve(), "head": args.head.resolve()}
    for name, tree in trees.items():
        if not (tree / ".venv/bin/python").exists() or not (tree / "bench/bench_lockstep.py").exists():
            print(f"bench_checkouts: {tree}: not a checkout with its .venv ({name})", file=sys.stderr)
            return 2
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in trees}
    for r in range(args.rounds):
        for name, tree in trees.items():
            got = lockstep(tree) | (scale(tree, args.scale_n) if args.scale_n else {})
            for key, value in got.items():
                samples[name].setdefault(key, []).append(value)
            print(f"round {r + 1} {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in got.items()), flush=True)
    med = {name: {k: statistics.median(v) for k, v in s.items()} for name, s in samples.items()}
    ratio = {k: med["head"][k] / med["base"][k] for k in med["head"] if med["base"].get(k)}
    for key, value in ratio.items():
        print(f"{key:24s} base {med['base'][key]:8.2f}  head {med['head'][key]:8.2f}  head/base {value:.3f}")
    res = ROOT / "bench" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / "checkouts.json").write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()},
                                                    "samples": samples, "medians": med, "ratio": ratio},
                                                   indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
