"""Seed checks of scenarios 4b and 5: real fleet runs, one table.

For every seed (default 1–10) of each scenario it runs ``fleet sweep SCENARIO --seeds K`` (real
processes over Zenoh, ``--jobs`` at a time), then reads each run's ``trace.csv`` and prints, per
run: every vehicle's mean cross-track distance over the last 10 % of its rows and its largest over
the last 20 %, AUV2's mean position error ‖p − p_ref(γ)‖ over the last 10 % (the thesis's measure,
§6.2.4–6.2.5: "< 0.5 m") and its current-estimate error |ĉ − c| averaged over the last 20 %; then
whether the acceptance thresholds hold (< 0.3 m, < 0.5 m, < 0.5 m, < 0.02 m/s).

Variants: ``--estimator kinematic`` runs the thesis's MHE + observer on AUV2 (no arrival cost,
tol 1e-8, as before the sway-aware MHE), ``--plant thesis`` sets ``plant.sway_kinematics = false``,
``--set KEY=VALUE`` adds any scenario override (with ``--tag NAME`` naming the variant's folders),
``--preset NAME`` runs every fleet in a preset (``fleet run --preset``; the folders are named by it).

Usage::

    python -m bench.seed_checks [--scenarios 4b 5] [--seeds 10] [--jobs 1] [--estimator dynamic]
                                [--plant realistic] [--preset NAME] [--set KEY=VALUE …] [--tag NAME] [--out DIR]
                                [--reuse | --resume]

``--reuse`` reads the sweep folders already under ``--out`` instead of running them again;
``--resume`` completes them (``fleet sweep --resume``: the finished runs kept, the others run).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import tomllib

XT_MEAN_10 = 0.3  # m, mean cross-track over the last 10 %
XT_MAX_20 = 0.5  # m, largest cross-track over the last 20 %
CURRENT_ERR_20 = 0.02  # m/s, AUV2's |ĉ − c| mean over the last 20 % (4b)
E_POS_10 = 0.5  # m, AUV2's ‖p − p_ref(γ)‖ mean over the last 10 % (thesis §6.2.4, §6.2.5)

KINEMATIC = ("vehicles.auv2.mhe.model=\"kinematic\"", "vehicles.auv2.mhe.arrival_cost=false",
             "vehicles.auv2.mhe.tol=1e-8")


def variant_sets(estimator: str, plant: str) -> list[str]:
    sets = list(KINEMATIC) if estimator == "kinematic" else []
    if plant == "thesis":
        sets.append("plant.sway_kinematics=false")
    return sets


def tail(values: list[float], fraction: float) -> list[float]:
    n = max(1, math.ceil(len(values) * fraction))
    return values[-n:]


def run_metrics(run_dir: Path) -> dict[str, dict[str, float]]:
    """Per vehicle: xt_mean_10, xt_max_20, e_pos_10, current_err_20 (NaN without a current estimate)."""
    sc = tomllib.loads((run_dir / "scenario.toml").read_text())
    c = sc.get("current", {}).get("velocity_mps", [0.0, 0.0])
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    with (run_dir / "trace.csv").open() as f:
        for r in csv.DictReader(f):
            rows[r["vehicle"]].append(r)
    out = {}
    for vid, rs in rows.items():
        xt = [float(r["cross_track"]) for r in rs]
        e_pos = [float(r["e_pos"]) for r in rs]
        cerr = [math.hypot(float(r["cx_hat"]) - c[0], float(r["cy_hat"]) - c[1]) for r in rs
                if r.get("cx_hat") not in (None, "")]
        out[vid] = {"xt_mean_10": sum(tail(xt, 0.1)) / len(tail(xt, 0.1)), "xt_max_20": max(tail(xt, 0.2)),
                    "e_pos_10": sum(tail(e_pos, 0.1)) / len(tail(e_pos, 0.1)),
                    "current_err_20": (sum(tail(cerr, 0.2)) / len(tail(cerr, 0.2))) if cerr else math.nan}
    return out


def run_sweep(scenario: str, seeds: int, jobs: int, sets: list[str], out: Path, *, resume: bool = False,
              preset: str | None = None) -> None:
    cmd = [sys.executable, "-m", "fleet.cli", "sweep", scenario, "--seeds", str(seeds), "--jobs", str(jobs),
           "--out", str(out)] + (["--resume"] if resume and out.exists() else [])
    if preset:
        cmd += ["--preset", preset]
    for s in sets:
        cmd += ["--set", s]
    subprocess.run(cmd, check=False)


def check(scenario: str, metrics: dict[str, dict[str, float]]) -> list[str]:
    """The thresholds a run misses (empty: all hold)."""
    bad = []
    for vid, m in metrics.items():
        if not m["xt_mean_10"] < XT_MEAN_10:
            bad.append(f"{vid} xt10 {m['xt_mean_10']:.3f}")
        if not m["xt_max_20"] < XT_MAX_20:
            bad.append(f"{vid} xt20max {m['xt_max_20']:.3f}")
    if "auv2" in metrics and not metrics["auv2"]["e_pos_10"] < E_POS_10:
        bad.append(f"auv2 e_pos10 {metrics['auv2']['e_pos_10']:.3f}")
    if scenario == "4b" and "auv2" in metrics and not metrics["auv2"]["current_err_20"] < CURRENT_ERR_20:
        bad.append(f"auv2 current {metrics['auv2']['current_err_20']:.4f}")
    return bad


def collect(folder: Path) -> list[tuple[int, dict[str, dict[str, float]]]]:
    """(seed, metrics) of every finished run of the sweep. A run without ``metrics.json`` never
    finished (a batch stopped mid-run): its ``trace.csv`` is streamed, so it would read as a short
    run; it is left out, with a note on stderr."""
    sweep = json.loads((folder / "sweep.json").read_text())
    out = []
    for run in sweep["runs"]:
        d = folder / run["folder"]
        if (d / "trace.csv").is_file() and not (d / "metrics.json").is_file():
            print(f"seed_checks: {d}: unfinished (no metrics.json), left out", file=sys.stderr)
            continue
        if (d / "trace.csv").is_file():
            seed = tomllib.loads((d / "scenario.toml").read_text())["scenario"]["seed"]
            out.append((int(seed), run_metrics(d)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["4b", "5"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--estimator", choices=("dynamic", "kinematic"), default="dynamic")
    ap.add_argument("--plant", choices=("realistic", "thesis"), default="realistic")
    ap.add_argument("--preset", default=None, metavar="NAME", help="the fleets' preset (fleet run --preset)")
    ap.add_argument("--out", type=Path, default=Path("runs/seed-checks"))
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--tag", help="the variant's name in the folder names (with --set)")
    again = ap.add_mutually_exclusive_group()
    again.add_argument("--reuse", action="store_true")
    again.add_argument("--resume", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.sets and not args.tag:
        ap.error("--set needs --tag NAME (the variant's folders must not mix with the bundled ones)")
    sets = variant_sets(args.estimator, args.plant) + args.sets
    variant = f"{args.estimator}-{args.plant}"
    if args.preset:  # the preset names the folders; --estimator/--plant only when they add keys
        variant = args.preset + (f"-{variant}" if variant_sets(args.estimator, args.plant) else "")
    tag = variant + (f"-{args.tag}" if args.tag else "")
    head = f"preset {args.preset}" if args.preset and variant == args.preset else \
        f"estimator={args.estimator}, plant={args.plant}" + (f", preset {args.preset}" if args.preset else "")
    print(f"# seed checks: {head} ({' '.join(sets) or 'no --set'})")
    print("| scenario | seed | auv1 xt10 / max20 [m] | auv2 xt10 / max20 [m] | auv3 xt10 / max20 [m] | "
          "auv2 ‖p − p_ref‖, last 10 % [m] | auv2 current error, last 20 % [m/s] | misses |")
    print("|---|---|---|---|---|---|---|---|")
    result: dict = {}
    failures = 0
    for scen in args.scenarios:
        folder = args.out / f"{scen}-{tag}"
        if not args.reuse:
            run_sweep(scen, args.seeds, args.jobs, sets, folder, resume=args.resume, preset=args.preset)
        for seed, m in collect(folder):
            bad = check(scen, m)
            failures += bool(bad)
            result[f"{scen}-s{seed}"] = {"metrics": m, "misses": bad}
            cells = [f"{m[v]['xt_mean_10']:.3f} / {m[v]['xt_max_20']:.3f}" if v in m else "–"
                     for v in ("auv1", "auv2", "auv3")]
            cur = m.get("auv2", {}).get("current_err_20", math.nan)
            ep = m.get("auv2", {}).get("e_pos_10", math.nan)
            print(f"| {scen} | {seed} | {' | '.join(cells)} | {ep:.3f} | {cur:.4f} | {', '.join(bad) or '–'} |")
    print(f"\n{len(result) - failures}/{len(result)} runs meet every threshold "
          f"(xt10 < {XT_MEAN_10} m, max20 < {XT_MAX_20} m, AUV2 e_pos10 < {E_POS_10} m; "
          f"4b: AUV2 current < {CURRENT_ERR_20} m/s)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
