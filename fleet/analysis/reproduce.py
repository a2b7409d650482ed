"""``fleet reproduce thesis``: chapter 6's scenarios on the default and on the presets, claim by claim.

Where it sits: a batch beside ``fleet sweep`` and ``fleet sensitivity`` (fleet/analysis/experiments.py,
whose runner it uses: every run a real ``fleet run`` with its own processes, ``--jobs`` at a time or
on a cluster, ``--resume`` keeping the runs that completed). It plans one run per scenario × preset ×
seed (:func:`plan`), runs them, reads each run folder's ``metrics.json`` and ``trace.csv`` and writes
``DIR/report.md``: for each claim of the thesis (its section, in its words) the measured value on
the default (the bundled scenarios) and on each preset (fleet/scenario/presets.py), pass/fail, and
the ``fleet run`` command of every run.

What it covers: the scenarios 1a–5 of §6.1–§6.2. What it does not (each has its own command,
docs/experiments.md): the controller ranking (``fleet compare``), ETC against periodic broadcasting,
the 30 sampled plants of §6.3 (``fleet sensitivity 5``), the figures.
"""

from __future__ import annotations

import csv
import math
import shlex
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.analysis.experiments import (
    BatchOptions,
    RunOutcome,
    RunSpec,
    batch_cluster,
    batch_folder,
    batch_jobs,
    run_batch,
    write_plan,
)
from fleet.scenario.schema import ScenarioError

TARGETS = ("thesis",)
PRESETS = ("default", "thesis", "thesis-41")  # the bundled scenarios, then fleet/scenario/presets.py's
SCENARIOS = ("1a", "1b", "2a", "2b", "3a", "3b", "4a-i", "4a-ii", "4b", "5")
NOISY = ("4b", "5")  # noisy sensors: several seeds (the others are deterministic but for the channel)
SEEDS_FULL, SEEDS_QUICK = 10, 2

XT_MEAN_10_M, XT_MAX_20_M, E_POS_10_M, CURRENT_ERR_20_MPS = 0.3, 0.5, 0.5, 0.02  # as bench/seed_checks.py


@dataclass(frozen=True)
class ReproduceOptions:
    """``fleet reproduce TARGET``: ``quick`` (fewer seeds), ``duration_s`` (every run shortened: a
    smoke test of the pipeline, not a reproduction), ``only`` (a subset of the scenarios), and how
    the batch runs."""

    target: str
    batch: BatchOptions
    quick: bool = False
    duration_s: float | None = None
    only: tuple[str, ...] = ()  # these scenarios only (default: every one of SCENARIOS)


def seeds_of(scenario: str, quick: bool) -> list[int]:
    n = (SEEDS_QUICK if quick else SEEDS_FULL) if scenario in NOISY else 1
    return list(range(1, n + 1))


def plan(opts: ReproduceOptions) -> list[RunSpec]:
    """One ``fleet run`` per scenario × preset × seed."""
    specs = []
    for scenario in opts.only or SCENARIOS:
        for preset in PRESETS:
            for seed in seeds_of(scenario, opts.quick):
                argv = [scenario, "--preset", preset, "--seed", str(seed)]
                if opts.duration_s is not None:
                    argv += ["--duration", repr(opts.duration_s)]
                argv += ["--log-level", opts.batch.log_level or "WARNING"]
                if not opts.batch.rrd:
                    argv.append("--no-rrd")
                specs.append(RunSpec(len(specs), f"{scenario}-{preset}-s{seed}", tuple(argv),
                                     {"scenario": scenario, "preset": preset, "seed": seed}))
    return specs


# -- what a run shows -----------------------------------------------------------------------------
def tail_stats(run_dir: Path) -> dict[str, dict[str, float]]:
    """Per vehicle, from trace.csv: mean cross-track over the last 10 % of its rows (xt10), largest
    over the last 20 % (max20), mean ‖p − p_ref(γ)‖ over the last 10 % (epos10), mean |ĉ − c| over
    the last 20 % (cerr20; NaN without a current estimate) — the measures of bench/seed_checks.py."""
    import tomllib

    sc = tomllib.loads((run_dir / "scenario.toml").read_text(encoding="utf-8"))
    c = sc.get("current", {}).get("velocity_mps", [0.0, 0.0])
    rows: dict[str, list[dict[str, str]]] = defaultdict(list)
    with (run_dir / "trace.csv").open(encoding="utf-8") as f:
        for r in csv.DictReader(f):
            rows[r["vehicle"]].append(r)

    def tail(values: list[float], fraction: float) -> list[float]:
        return values[-max(1, math.ceil(len(values) * fraction)):] if values else [math.nan]

    out = {}
    for vid, rs in rows.items():
        xt = [float(r["cross_track"]) for r in rs]
        ep = [float(r["e_pos"]) for r in rs]
        ce = [math.hypot(float(r["cx_hat"]) - c[0], float(r["cy_hat"]) - c[1]) for r in rs if r.get("cx_hat")]
        out[vid] = {"xt10": _mean(tail(xt, 0.1)), "max20": max(tail(xt, 0.2)), "epos10": _mean(tail(ep, 0.1)),
                    "cerr20": _mean(tail(ce, 0.2)) if ce else math.nan}
    return out


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else math.nan


@dataclass(frozen=True)
class Run:
    """A completed run: its metrics.json and its trace's tail statistics."""

    scenario: str
    preset: str
    seed: int
    metrics: dict[str, Any]
    stats: dict[str, dict[str, float]]

    def vehicles(self) -> dict[str, dict[str, Any]]:
        return self.metrics.get("vehicles", {})


# A claim's check: the completed runs of one scenario in one preset → (value text, passed) per run
Check = Callable[[Run], tuple[str, bool]]


@dataclass(frozen=True)
class Claim:
    section: str
    text: str  # the thesis's claim, in its words where it has them
    scenarios: tuple[str, ...]
    check: Check
    measure: str  # how it is measured here


def _final_xt(r: Run) -> tuple[str, bool]:
    worst = max(v["cross_track_error_final_m"] for v in r.vehicles().values())
    return f"{worst:.3f} m", worst < 0.1


def _surge(r: Run) -> tuple[str, bool]:
    v = next(iter(r.vehicles().values()))
    return (f"max {v['u_d_max_mps']:.2f}, final {v['u_d_final_mps']:.2f} m/s",
            v["u_d_max_mps"] >= 1.49 and abs(v["u_d_final_mps"] - 1.0) < 0.05)


def _vdot(r: Run) -> tuple[str, bool]:
    n = sum(v.get("vdot_above_bound_steps", 0) for v in r.vehicles().values())
    return f"{n:g} steps above", n == 0


def _avoid(r: Run) -> tuple[str, bool]:
    n = sum(v.get("penetration_ticks", 0) for v in r.vehicles().values())
    worst = max(v["cross_track_error_final_m"] for v in r.vehicles().values())
    return f"{n:g} ticks inside, final {worst:.3f} m", n == 0 and worst < 0.1


def _verdict(r: Run) -> tuple[str, bool]:
    worst = max(v["cross_track_max_last_10pct_m"] for v in r.vehicles().values())
    ok = bool(r.metrics.get("verdict", {}).get("ok"))
    return f"verdict {'ok' if ok else 'FAIL'}, last 10 % ≤ {worst:.3f} m", ok


def _auv2_steady(r: Run) -> tuple[str, bool]:
    e = r.stats.get("auv2", {}).get("epos10", math.nan)
    return f"{e:.3f} m", e < E_POS_10_M


def _all_converge(r: Run) -> tuple[str, bool]:
    xt = max(s["xt10"] for s in r.stats.values())
    mx = max(s["max20"] for s in r.stats.values())
    return f"{xt:.3f} / {mx:.3f} m", xt < XT_MEAN_10_M and mx < XT_MAX_20_M


def _current(r: Run) -> tuple[str, bool]:
    e = r.stats.get("auv2", {}).get("cerr20", math.nan)
    return f"{e:.4f} m/s", e < CURRENT_ERR_20_MPS


CLAIMS: tuple[Claim, ...] = (
    Claim("§6.2.1", "the L-MPC converges to the path", ("1a", "1b"), _final_xt,
          "final cross-track < 0.1 m"),
    Claim("§6.2.1", "the surge saturates at 1.5 m/s while approaching, then settles at the assigned 1.0 m/s",
          ("1a", "1b"), _surge, "u_d max ≥ 1.49 m/s, final within 0.05 of 1.0 m/s"),
    Claim("§6.2.1", "along the L-MPC, V̇ stays at or below the FLC's bound", ("1a", "1b"), _vdot,
          "steps with V̇ above the bound: 0"),
    Claim("§6.2.2", "both avoid the obstacle and reach the path", ("2a", "2b"), _avoid,
          "no tick inside the obstacle, final cross-track < 0.1 m"),
    Claim("§6.2.3", "the paths converge and the γ agree; the formation patterns switch as commanded",
          ("3a", "3b"), _verdict, "the mission verdict (paths over the last 10 %, agreement, progress)"),
    Claim("§6.2.4", "all three AUVs converge", ("4b", "5"), _all_converge,
          f"every vehicle: mean cross-track over the last 10 % < {XT_MEAN_10_M} m, largest over the last 20 % "
          f"< {XT_MAX_20_M} m"),
    Claim("§6.2.4–§6.2.5", "AUV2's steady error stays below 0.5 m", ("4b", "5"), _auv2_steady,
          "AUV2's mean ‖p − p_ref(γ)‖ over the last 10 % < 0.5 m"),
    Claim("§6.2.4", "the current is compensated", ("4b",), _current,
          f"AUV2's mean |ĉ − c| over the last 20 % < {CURRENT_ERR_20_MPS} m/s"),
)


def _mhe_filtering(runs: dict[tuple[str, str], list[Run]], preset: str) -> tuple[str, bool] | None:
    """§6.2.4: 4a-ii (t_s = 0.1 s, N = 10) filters better than 4a-i (t_s = 0.2 s, N = 5)."""
    a, b = runs.get(("4a-i", preset)), runs.get(("4a-ii", preset))
    if not a or not b:
        return None
    ea = a[0].vehicles()["auv1"]["estimate_rmse_xy_m"]
    eb = b[0].vehicles()["auv1"]["estimate_rmse_xy_m"]
    return f"{eb:.3f} < {ea:.3f} m", eb < ea


# -- the report -----------------------------------------------------------------------------------
def _cell(results: list[tuple[str, bool]], expected: int) -> str:
    if not results:
        return "not run"
    ok = sum(p for _, p in results)
    verdict = "**pass**" if ok == len(results) == expected else ("**FAIL**" if ok < len(results) else "incomplete")
    values = ", ".join(v for v, _ in results[:3]) + (", …" if len(results) > 3 else "")
    return _md(f"{verdict} {ok}/{len(results)} ({values})")


def _md(text: str) -> str:
    """``text`` in a cell of a markdown table (a ``|`` of its own would end the cell)."""
    return text.replace("|", "\\|")


def report(opts: ReproduceOptions, specs: Sequence[RunSpec], outcomes: Sequence[RunOutcome]) -> str:
    """DIR/report.md's text."""
    runs: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for o in outcomes:
        if o.ok:
            col = o.spec.columns
            runs[(col["scenario"], col["preset"])].append(
                Run(col["scenario"], col["preset"], col["seed"], o.metrics, tail_stats(o.run_dir)))
    expected = {(s.columns["scenario"], s.columns["preset"]): 0 for s in specs}
    for s in specs:
        expected[(s.columns["scenario"], s.columns["preset"])] += 1
    head = " | ".join(f"`{p}`" for p in PRESETS)
    lines = [f"# fleet reproduce {opts.target}: chapter 6 on the default and the presets", "",
             "Each claim of the thesis (its section, its words) measured on every run of its scenarios, per "
             "preset (`default`: the bundled scenarios; `thesis`: every choice as the thesis writes it; "
             "`thesis-41`: the same with (4.41), K_c = 0.1 on AUV2 and the dead zone — fleet/scenario/presets.py). "
             "A cell: pass/FAIL, the runs that meet the measure, the first values. Real fleets (`fleet run`), "
             f"seeds 1–{max(seeds_of('4b', opts.quick))} on 4b and 5, seed 1 elsewhere.", ""]
    if opts.duration_s is not None:
        lines += [f"**Every run was shortened to {opts.duration_s:g} s (`--duration`): a test of the pipeline, "
                  "not a reproduction.**", ""]
    lines += [f"| claim | scenario | measure | {head} |", "|---|---|---|" + "---|" * len(PRESETS)]
    for claim in CLAIMS:
        for scenario in claim.scenarios:
            cells = [_cell([claim.check(r) for r in sorted(runs.get((scenario, p), []), key=lambda r: r.seed)],
                           expected.get((scenario, p), 0)) for p in PRESETS]
            lines.append(f"| {claim.section} {claim.text} | {scenario} | {_md(claim.measure)} | {' | '.join(cells)} |")
    mhe = [_mhe_filtering(runs, p) for p in PRESETS]
    lines.append("| §6.2.4 4a-ii filters better than 4a-i | 4a-i, 4a-ii | AUV1's estimate RMSE (x, y), 4a-ii < 4a-i | "
                 + " | ".join(_cell([m], 1) if m else "not run" for m in mhe) + " |")
    failed = [o for o in outcomes if not o.ok]
    lines += ["", "Not covered here (their own commands, docs/experiments.md): the controller ranking (`fleet compare "
              "1a|1b|2a|2b`), ETC against periodic broadcasting, the 30 sampled plants of §6.3 (`fleet sensitivity "
              "5 [--preset …]`), the figures.", "",
              f"## Runs ({len(outcomes) - len(failed)} of {len(outcomes)} completed)", "",
              "| run | status | command |", "|---|---|---|"]
    for o in outcomes:
        cmd = shlex.join(["fleet", "run", *o.spec.argv, "--out", f"runs/{o.spec.name}"])
        lines.append(f"| [{o.spec.name}](runs/{o.spec.name}) | {o.status}"
                     + (f" ({o.reason})" if o.reason and not o.ok else "") + f" | `{cmd}` |")
    return "\n".join(lines) + "\n"


def cmd_reproduce(opts: ReproduceOptions) -> int:
    """``fleet reproduce thesis``: plan, run, write DIR/report.md; the exit code (0: every run completed)."""
    if opts.target not in TARGETS:
        raise ScenarioError("fleet reproduce", opts.target, f"unknown target (choose from {', '.join(TARGETS)})")
    if opts.duration_s is not None and not opts.duration_s > 0:
        raise ScenarioError("--duration", repr(opts.duration_s), "must be positive")
    unknown = [s for s in opts.only if s not in SCENARIOS]
    if unknown:
        raise ScenarioError("--only", unknown[0], f"not a scenario of this reproduction ({', '.join(SCENARIOS)})")
    batch = opts.batch
    specs = plan(opts)
    out = batch_folder(batch, "reproduce", opts.target)
    cluster = batch_cluster(batch)
    jobs = batch_jobs(batch, cluster)
    write_plan(out, "reproduce.json", {
        "target": opts.target, "quick": opts.quick, "duration_s": opts.duration_s, "only": list(opts.only),
        "runs": [{"run": s.index, "folder": f"runs/{s.name}", "fleet_run": ["run", *s.argv]} for s in specs],
    }, resume=batch.resume)
    outcomes, interrupted = run_batch(
        out, specs, batch, jobs=jobs, cluster=cluster, label="fleet reproduce",
        head=f"fleet reproduce {opts.target}: {len(specs)} run(s) ({len(opts.only or SCENARIOS)} scenario(s) × "
             f"{len(PRESETS)} presets{', quick' if opts.quick else ''})")
    (out / "report.md").write_text(report(opts, specs, outcomes), encoding="utf-8")
    done = sum(o.ok for o in outcomes)
    print(f"  report: {out / 'report.md'} ({done}/{len(outcomes)} runs completed"
          + ("; interrupted: rerun with --resume --out to complete it" if interrupted else "") + ")",
          file=sys.stdout, flush=True)
    return 0 if done == len(outcomes) and not interrupted else 1
