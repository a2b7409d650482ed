"""``fleet reproduce thesis``: chapter 6 on the default and on the presets, claim by claim.

Where it sits: a batch beside ``fleet sweep`` and ``fleet sensitivity`` (fleet/analysis/experiments.py,
whose runner it uses: every run a real ``fleet run`` with its own processes, ``--jobs`` at a time or
on a cluster, ``--resume`` keeping the runs that completed). It plans (:func:`plan`), per preset, the
runs of four parts (:data:`PARTS`): the scenarios 1a–5 of §6.2, the outer loops they are ranked
against (§6.2.1–§6.2.2), periodic broadcasting against ETC (§6.2.3), the sampled plants of §6.3. It
runs them, reads each run folder's ``metrics.json`` and ``trace.csv`` and writes ``DIR/report.md``:
for each claim of the thesis (its section, in its words) the measured value on the default (the
bundled scenarios) and on each preset (fleet/scenario/presets.py), pass/fail, the figures under
their thesis numbers (``DIR/figures/``, with matplotlib) and the ``fleet run`` command of every run.
"""

from __future__ import annotations

import csv
import json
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
    SensitivityOptions,
    batch_cluster,
    batch_folder,
    batch_jobs,
    converged,
    matplotlib_missing,
    plan_sensitivity,
    run_batch,
    write_plan,
)
from fleet.scenario.schema import ScenarioError

TARGETS = ("thesis",)
PRESETS = ("default", "thesis", "thesis-41")  # the bundled scenarios, then fleet/scenario/presets.py's
SCENARIOS = ("1a", "1b", "2a", "2b", "3a", "3b", "4a-i", "4a-ii", "4b", "5")
NOISY = ("4b", "5")  # noisy sensors: several seeds (the others are deterministic but for the channel)
SEEDS_FULL, SEEDS_QUICK = 10, 2

# the parts of a reproduction: the scenarios themselves, then the runs that compare them with something
PARTS = ("scenarios", "ranking", "etc", "sensitivity")
RIVALS = {"1a": ("flc", "mpc"), "1b": ("flc", "mpc"), "2a": ("mpc",), "2b": ("mpc",)}  # §6.2.1, §6.2.2
PERIODIC = ("3a", "4b")  # ETC against a broadcast at every control step
PERIODIC_SET = 'cooperation.mode="continuous"'
SENSITIVITY = "5"  # §6.3: the scenario of the 30 sampled plants
SAMPLES_QUICK = "1-5,19"

XT_MEAN_10_M, XT_MAX_20_M, E_POS_10_M, CURRENT_ERR_20_MPS = 0.3, 0.5, 0.5, 0.02  # as bench/seed_checks.py
QUIET_RATIO = 0.1  # "the communication events vanish": the last 20 %'s broadcast rate ≤ this × the first 20 %'s
ETC_MESSAGES_RATIO, ETC_AGREEMENT_RATIO = 0.1, 1.1  # ETC: ≤ 10 % of the broadcasts, formation error ≤ 1.1×


@dataclass(frozen=True)
class ReproduceOptions:
    """``fleet reproduce TARGET``: ``quick`` (fewer seeds and sampled plants), ``duration_s`` (every
    run shortened: a smoke test of the pipeline, not a reproduction), ``only`` (a subset of the
    scenarios: each brings the runs of every part that compare it), ``parts`` (a subset of
    :data:`PARTS`), ``presets`` (a subset of :data:`PRESETS`), and how the batch runs."""

    target: str
    batch: BatchOptions
    quick: bool = False
    duration_s: float | None = None
    only: tuple[str, ...] = ()  # these scenarios only (default: every one of SCENARIOS)
    parts: tuple[str, ...] = ()  # these parts only (default: every one of PARTS)
    presets: tuple[str, ...] = ()  # these presets only (default: every one of PRESETS)


def seeds_of(scenario: str, quick: bool) -> list[int]:
    n = (SEEDS_QUICK if quick else SEEDS_FULL) if scenario in NOISY else 1
    return list(range(1, n + 1))


def _tail_argv(opts: ReproduceOptions) -> list[str]:
    argv = ["--duration", repr(opts.duration_s)] if opts.duration_s is not None else []
    argv += ["--log-level", opts.batch.log_level or "WARNING"]
    return argv + ([] if opts.batch.rrd else ["--no-rrd"])


def _spec(specs: list[RunSpec], name: str, argv: list[str], columns: dict[str, Any]) -> None:
    specs.append(RunSpec(len(specs), name, tuple(argv), {"variant": "", "seed": 1, **columns}))


def plan(opts: ReproduceOptions) -> list[RunSpec]:
    """The runs of every part, part by part, per scenario and preset: one ``fleet run`` each.

    - scenarios: every scenario × preset × seed (:func:`seeds_of`), as bundled (``variant`` "");
    - ranking: 1a–2b with each outer loop of :data:`RIVALS` (``variant`` the controller), seed 1;
    - etc: 3a and 4b broadcasting at every control step (``variant`` "periodic"), seed 1;
    - sensitivity: scenario 5 with each sampled plant of §6.3 (``variant`` "sample-NN", ``--quick``:
      :data:`SAMPLES_QUICK`), seed 1 — whose nominal plant is the scenarios part's seed-1 run.
    """
    specs: list[RunSpec] = []
    parts = opts.parts or PARTS
    tail = _tail_argv(opts)
    scenarios = opts.only or SCENARIOS
    presets = [p for p in PRESETS if p in (opts.presets or PRESETS)]
    cases = [(s, p) for s in scenarios for p in presets]
    if "scenarios" in parts:
        for scenario, preset in cases:
            for seed in seeds_of(scenario, opts.quick):
                _spec(specs, f"{scenario}-{preset}-s{seed}", [scenario, "--preset", preset, "--seed", str(seed), *tail],
                      {"scenario": scenario, "preset": preset, "seed": seed})
    if "ranking" in parts:
        for scenario, preset in cases:
            for controller in RIVALS.get(scenario, ()):
                _spec(specs, f"{scenario}-{preset}-{controller}-s1",
                      [scenario, "--preset", preset, "--seed", "1", "--controller", controller, *tail],
                      {"scenario": scenario, "preset": preset, "variant": controller})
    if "etc" in parts:
        for scenario, preset in cases:
            if scenario in PERIODIC:
                _spec(specs, f"{scenario}-{preset}-periodic-s1",
                      [scenario, "--preset", preset, "--seed", "1", "--set", PERIODIC_SET, *tail],
                      {"scenario": scenario, "preset": preset, "variant": "periodic"})
    if "sensitivity" in parts and SENSITIVITY in scenarios:
        for preset in presets:
            for name, i, settings in _samples(preset, opts):
                _spec(specs, f"{SENSITIVITY}-{preset}-{name}",
                      [SENSITIVITY, "--preset", preset, "--seed", "1", *settings, *tail],
                      {"scenario": SENSITIVITY, "preset": preset, "variant": name, "sample": i})
    return specs


def _samples(preset: str, opts: ReproduceOptions) -> list[tuple[str, int, list[str]]]:
    """(variant, sample number, ``--set`` arguments) of each sampled plant of §6.3 on scenario 5 in
    ``preset``: the plans of ``fleet sensitivity 5 --preset PRESET`` (its nominal run left out)."""
    from fleet.run.options import ScenarioOptions

    sens = SensitivityOptions(ScenarioOptions(SENSITIVITY, preset=preset, seed=1), opts.batch,
                              samples_only=SAMPLES_QUICK if opts.quick else None)
    out = []
    for spec in plan_sensitivity(sens)[2][1:]:
        argv = list(spec.argv)
        settings = [a for i, a in enumerate(argv) if a == "--set" or (i and argv[i - 1] == "--set")]
        n = int(spec.columns["sample"])
        out.append((f"sample-{n:02d}", n, settings))
    return out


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
        xt = [float(r["cross_track"]) for r in rs if r.get("cross_track")]  # empty: no value that tick
        ep = [float(r["e_pos"]) for r in rs if r.get("e_pos")]
        ce = [math.hypot(float(r["cx_hat"]) - c[0], float(r["cy_hat"]) - c[1]) for r in rs if r.get("cx_hat")]
        out[vid] = {"xt10": _mean(tail(xt, 0.1)), "max20": max(tail(xt, 0.2)), "epos10": _mean(tail(ep, 0.1)),
                    "cerr20": _mean(tail(ce, 0.2)) if ce else math.nan}
    return out


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else math.nan


@dataclass(frozen=True)
class Run:
    """A completed run: its part's ``variant`` ("" for the scenario as bundled), metrics.json and its
    trace's tail statistics."""

    scenario: str
    preset: str
    variant: str
    seed: int
    outcome: RunOutcome
    stats: dict[str, dict[str, float]]

    @property
    def metrics(self) -> dict[str, Any]:
        return self.outcome.metrics

    def vehicles(self) -> dict[str, dict[str, Any]]:
        return self.metrics.get("vehicles", {})


Runs = dict[tuple[str, str, str], list[Run]]  # (scenario, preset, variant) → its completed runs, by seed
Result = tuple[str, "bool | None"]  # the measured value's text, and passed (None: a run it needs is missing)
# A claim's check of one run of the scenarios part, or a comparison of the runs of several parts
Check = Callable[[Run], tuple[str, bool]]
Planned = dict[tuple[str, str, str], int]  # (scenario, preset, variant) → the runs the batch planned
Compare = Callable[[Runs, str, str, Planned], Result]  # (runs, scenario, preset, planned) → one result


@dataclass(frozen=True)
class Claim:
    section: str
    text: str  # the thesis's claim, in its words where it has them
    scenarios: tuple[str, ...]
    measure: str  # how it is measured here
    check: Check | None = None  # per run of the scenarios part ...
    compare: Compare | None = None  # ... or once per scenario and preset, from the runs of several parts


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


def _inside(r: Run) -> float:
    return sum(v.get("penetration_ticks", 0) for v in r.vehicles().values())


def _avoid(r: Run) -> tuple[str, bool]:
    worst = max(v["cross_track_error_final_m"] for v in r.vehicles().values())
    return f"{_inside(r):g} ticks inside, final {worst:.3f} m", _inside(r) == 0 and worst < 0.1


def _clear(r: Run) -> tuple[str, bool]:
    return f"{_inside(r):g} ticks inside", _inside(r) == 0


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


def _quiet(r: Run) -> tuple[str, bool]:
    first, last = (float(r.metrics.get(k) or 0.0) for k in ("message_rate_first_20pct_hz",
                                                             "message_rate_last_20pct_hz"))
    return f"{first:.3f} → {last:.3f} Hz", last <= QUIET_RATIO * first


def _first(runs: Runs, scenario: str, preset: str, variant: str = "") -> Run | None:
    got = runs.get((scenario, preset, variant))
    return got[0] if got else None


def _time(r: Run, key: str) -> float:
    """The vehicle's ``key`` (reach_time_s, converge_time_s); ∞ when it never got there."""
    v = next(iter(r.vehicles().values()), {}).get(key)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else math.inf


def _ranking(key: str, rivals: tuple[str, ...]) -> Compare:
    """MPC ≤ L-MPC (< FLC, when it is ranked): the times ``key`` of the seed-1 runs of each outer loop."""

    def compare(runs: Runs, scenario: str, preset: str, planned: Planned) -> Result:
        lmpc = _first(runs, scenario, preset)
        others = {c: _first(runs, scenario, preset, c) for c in rivals}
        if lmpc is None or any(r is None for r in others.values()):
            return "a run is missing", None
        t = {"lmpc": _time(lmpc, key), **{c: _time(r, key) for c, r in others.items() if r is not None}}
        ok = t["mpc"] <= t["lmpc"] and ("flc" not in t or t["lmpc"] < t["flc"])
        text = f"MPC {t['mpc']:.1f} ≤ L-MPC {t['lmpc']:.1f}" + (f" < FLC {t['flc']:.1f}" if "flc" in t else "") + " s"
        if "flc" not in t:  # §6.2.2: and the MPC, too, keeps out of the obstacle
            mpc = others["mpc"]
            assert mpc is not None
            text += f"; MPC {_inside(mpc):g} ticks inside"
            ok = ok and _inside(mpc) == 0
        return text, ok

    return compare


def _etc_vs_periodic(runs: Runs, scenario: str, preset: str, planned: Planned) -> Result:
    etc, per = _first(runs, scenario, preset), _first(runs, scenario, preset, "periodic")
    if etc is None or per is None:
        return "a run is missing", None
    n_etc, n_per = (float(r.metrics.get("messages_sent") or 0.0) for r in (etc, per))
    e_etc, e_per = (float(r.metrics.get("formation_error_rms") or math.nan) for r in (etc, per))
    ok = n_etc <= ETC_MESSAGES_RATIO * n_per and e_etc <= ETC_AGREEMENT_RATIO * e_per
    return (f"{n_etc:g} vs {n_per:g} broadcasts ({100 * n_etc / max(n_per, 1):.1f} %), formation error RMS "
            f"{e_etc:.4f} vs {e_per:.4f}", ok)


def _mhe_filtering(runs: Runs, scenario: str, preset: str, planned: Planned) -> Result:
    """§6.2.4: 4a-ii (t_s = 0.1 s, N = 10) filters better than 4a-i (t_s = 0.2 s, N = 5)."""
    a, b = _first(runs, "4a-i", preset), _first(runs, "4a-ii", preset)
    if a is None or b is None:
        return "a run is missing", None
    ea = a.vehicles()["auv1"]["estimate_rmse_xy_m"]
    eb = b.vehicles()["auv1"]["estimate_rmse_xy_m"]
    return f"{eb:.3f} < {ea:.3f} m", eb < ea


def _sampled(runs: Runs, scenario: str, preset: str) -> list[Run]:
    """The completed runs of the sensitivity part (variant ``sample-NN``) of ``scenario`` in ``preset``, by sample."""
    return sorted((r for (s, p, v), rs in runs.items() if s == scenario and p == preset and v.startswith("sample-")
                   for r in rs), key=lambda r: r.variant)


def _sensitivity(runs: Runs, scenario: str, preset: str, planned: Planned) -> Result:
    """§6.3: the nominal plant and every sampled one converge (``fleet sensitivity``'s verdict)."""
    nominal = _first(runs, scenario, preset)
    samples = _sampled(runs, scenario, preset)
    ok = sum(converged(r.outcome, list(r.vehicles())) for r in samples)
    n_planned = sum(n for (s, p, v), n in planned.items() if s == scenario and p == preset and v.startswith("sample-"))
    if nominal is None or len(samples) < n_planned:
        return f"{len(samples)} of {n_planned} sampled plants run" + ("" if nominal else ", no nominal"), None
    nom = converged(nominal.outcome, list(nominal.vehicles()))
    worst = max((max(v["cross_track_error_final_m"] for v in r.vehicles().values()) for r in samples), default=math.nan)
    return (f"{ok}/{len(samples)} sampled plants, nominal {'converged' if nom else 'not converged'}, final cross-track "
            f"≤ {worst:.3f} m", ok == len(samples) and nom)


CLAIMS: tuple[Claim, ...] = (
    Claim("§6.2.1", "the L-MPC converges to the path", ("1a", "1b"), "final cross-track < 0.1 m", _final_xt),
    Claim("§6.2.1", "the MPC converges faster to the reference path than the FLC; the L-MPC presents intermediate "
          "performance", ("1a", "1b"), "time after which the cross-track distance stays below 0.5 m: "
          "MPC ≤ L-MPC < FLC", compare=_ranking("converge_time_s", ("flc", "mpc"))),
    Claim("§6.2.1", "the surge saturates at 1.5 m/s while approaching, then settles at the assigned 1.0 m/s",
          ("1a", "1b"), "u_d max ≥ 1.49 m/s, final within 0.05 of 1.0 m/s", _surge),
    Claim("§6.2.1", "along the L-MPC, V̇ stays at or below the FLC's bound", ("1a", "1b"),
          "steps with V̇ above the bound: 0", _vdot),
    Claim("§6.2.2", "both avoid the obstacle and reach the path", ("2a", "2b"),
          "no tick inside the obstacle, final cross-track < 0.1 m", _avoid),
    Claim("§6.2.2", "the MPC converges slightly faster to the path than the L-MPC; after reaching it, both perform "
          "practically the same, even while avoiding the obstacle", ("2a", "2b"),
          "first time within 0.5 m of the path: MPC ≤ L-MPC; the MPC too never inside the obstacle",
          compare=_ranking("reach_time_s", ("mpc",))),
    Claim("§6.2.3", "the paths converge and the γ agree; the formation patterns switch as commanded",
          ("3a", "3b"), "the mission verdict (paths over the last 10 %, agreement, progress)", _verdict),
    Claim("§6.2.3–§6.2.5", "the communication events vanish once the γ agree", ("3a", "3b", "4b", "5"),
          f"broadcast rate over the last 20 % ≤ {QUIET_RATIO:g} × the first 20 %'s", _quiet),
    Claim("§5.3, §6.2.3", "event-triggered communication reduces the messages without degrading the agreement",
          PERIODIC, f"against a broadcast at every control step: ≤ {ETC_MESSAGES_RATIO:.0%} of the broadcasts, "
          f"formation error RMS ≤ {ETC_AGREEMENT_RATIO:g}×", compare=_etc_vs_periodic),
    Claim("§6.2.4", "4a-ii filters better than 4a-i", ("4a-ii",), "AUV1's estimate RMSE (x, y), 4a-ii < 4a-i",
          compare=_mhe_filtering),
    Claim("§6.2.4", "all three AUVs converge", NOISY,
          f"every vehicle: mean cross-track over the last 10 % < {XT_MEAN_10_M} m, largest over the last 20 % "
          f"< {XT_MAX_20_M} m", _all_converge),
    Claim("§6.2.4–§6.2.5", "AUV2's steady error stays below 0.5 m", NOISY,
          "AUV2's mean ‖p − p_ref(γ)‖ over the last 10 % < 0.5 m", _auv2_steady),
    Claim("§6.2.4–§6.2.5", "the obstacle is avoided", NOISY, "no tick inside the obstacle", _clear),
    Claim("§6.2.4", "the current is compensated", ("4b",),
          f"AUV2's mean |ĉ − c| over the last 20 % < {CURRENT_ERR_20_MPS} m/s", _current),
    Claim("§6.3", "the system is stable and convergent for all 30 sampled plants", (SENSITIVITY,),
          "every vehicle's final cross-track < 0.5 m (`fleet sensitivity`'s verdict), nominal and each sample",
          compare=_sensitivity),
)


# -- the figures ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ThesisFigure:
    """A figure of chapter 6 drawn from the runs: its numbers in the thesis, what it shows, the
    scenario, and how: a name of fleet/analysis/report.py's ``RUN_FIGURES`` (of the seed-1 run),
    ``compare`` (the outer loops of the ranking on one figure), ``compare-4a`` (4a-i and 4a-ii) or
    ``sensitivity`` (the nominal and every sampled plant)."""

    numbers: tuple[str, ...]
    caption: str
    scenario: str
    kind: str

    def file(self, preset: str) -> str:
        """``fig-6-03_6-05-1a-default.png``: the numbers zero-padded, so that a listing is in the thesis's order."""
        numbers = "_".join(f"{a}-{int(b):02d}" for a, b in (n.split("-") for n in self.numbers))
        return f"fig-{numbers}-{self.scenario}-{preset}.png"


def _cooperative(first: int, scenario: str, case: str) -> tuple[ThesisFigure, ...]:
    n = [f"6-{first + i}" for i in range(7)]
    return (ThesisFigure((n[0], n[1]), f"Scenario 3 ({case}): cooperative L-MPC paths", scenario, "paths"),
            ThesisFigure((n[2],), f"Scenario 3 ({case}): outer loop control signals", scenario, "controls"),
            ThesisFigure((n[3],), f"Scenario 3 ({case}): position error norms", scenario, "error"),
            ThesisFigure((n[4],), f"Scenario 3 ({case}): correction speeds", scenario, "u_c"),
            ThesisFigure((n[5],), f"Scenario 3 ({case}): synchronisation parameter γ", scenario, "gamma"),
            ThesisFigure((n[6],), f"Scenario 3 ({case}): communication events", scenario, "comms"))


FIGURES: tuple[ThesisFigure, ...] = (
    ThesisFigure(("6-3", "6-5"), "Scenario 1 (Case A): FLC/MPC/L-MPC paths and position error norms", "1a", "compare"),
    ThesisFigure(("6-4",), "Scenario 1 (Case A): L-MPC control signals (outer loop, with the actual speeds)", "1a",
                 "controls"),
    ThesisFigure(("6-6",), "Scenario 1 (Case A): contractive constraint", "1a", "vdot"),
    ThesisFigure(("6-7", "6-9"), "Scenario 1 (Case B): FLC/MPC/L-MPC paths and position error norms", "1b", "compare"),
    ThesisFigure(("6-8",), "Scenario 1 (Case B): L-MPC control signals (outer loop, with the actual speeds)", "1b",
                 "controls"),
    ThesisFigure(("6-10",), "Scenario 1 (Case B): contractive constraint", "1b", "vdot"),
    ThesisFigure(("6-11", "6-12", "6-15"), "Scenario 2 (Case A): MPC/L-MPC paths and position error norms", "2a",
                 "compare"),
    ThesisFigure(("6-13", "6-14"), "Scenario 2 (Case A): L-MPC control signals, outer and inner loop", "2a",
                 "controls"),
    ThesisFigure(("6-16",), "Scenario 2 (Case A): contractive constraint", "2a", "vdot"),
    ThesisFigure(("6-17", "6-18", "6-21"), "Scenario 2 (Case B): MPC/L-MPC paths and position error norms", "2b",
                 "compare"),
    ThesisFigure(("6-19", "6-20"), "Scenario 2 (Case B): L-MPC control signals, outer and inner loop", "2b",
                 "controls"),
    ThesisFigure(("6-22",), "Scenario 2 (Case B): contractive constraint", "2b", "vdot"),
    *_cooperative(23, "3a", "Case A"),
    *_cooperative(30, "3b", "Case B"),
    ThesisFigure(("6-37", "6-38"), "Scenario 4 (Cases A-i and A-ii): paths", "4a-ii", "compare-4a"),
    ThesisFigure(("6-39", "6-40"), "Scenario 4 (Case A-i): MHE filtering", "4a-i", "estimates"),
    ThesisFigure(("6-39", "6-40"), "Scenario 4 (Case A-ii): MHE filtering", "4a-ii", "estimates"),
    ThesisFigure(("6-41",), "Scenario 4 (Case A-ii): outer loop control signals", "4a-ii", "controls"),
    ThesisFigure(("6-42",), "Scenario 4 (Case B): paths", "4b", "paths"),
    ThesisFigure(("6-43", "6-45", "6-46"), "Scenario 4 (Case B): speed assignments, outer and inner loop", "4b",
                 "controls"),
    ThesisFigure(("6-44",), "Scenario 4 (Case B): AUV error norms", "4b", "error"),
    ThesisFigure(("6-47",), "Scenario 4 (Case B): effect of the contractive constraint", "4b", "vdot"),
    ThesisFigure(("6-48",), "Scenario 4 (Case B): MHE filtering performance", "4b", "estimates"),
    ThesisFigure(("6-49",), "Scenario 4 (Case B): correction speeds", "4b", "u_c"),
    ThesisFigure(("6-50",), "Scenario 4 (Case B): synchronisation parameter γ", "4b", "gamma"),
    ThesisFigure(("6-51",), "Scenario 4 (Case B): communication events", "4b", "comms"),
    ThesisFigure(("6-52",), "Scenario 5: paths", "5", "paths"),
    ThesisFigure(("6-53", "6-56", "6-57"), "Scenario 5: speed assignments, outer and inner loop", "5", "controls"),
    ThesisFigure(("6-54", "6-59"), "Scenario 5: ocean current observer and MHE filtering", "5", "estimates"),
    ThesisFigure(("6-55",), "Scenario 5: AUV error norms", "5", "error"),
    ThesisFigure(("6-58",), "Scenario 5: effect of the contractive constraint", "5", "vdot"),
    ThesisFigure(("6-60",), "Scenario 5: correction speeds", "5", "u_c"),
    ThesisFigure(("6-61",), "Scenario 5: synchronisation parameter γ", "5", "gamma"),
    ThesisFigure(("6-62",), "Scenario 5: communication events", "5", "comms"),
    ThesisFigure(("6-65",), "§6.3: path following error (cross-track) of the nominal and the sampled plants", "5",
                 "sensitivity"),
)
NOT_DRAWN = "6-1 and 6-2 (control schemes), 6-63 (the distribution of the plant samples) and 6-64 (a cost function)"


def draw_figures(out: Path, runs: Runs) -> dict[tuple[int, str], str]:
    """Every figure of :data:`FIGURES` that its runs allow, per preset, under ``out/figures/``:
    (index in FIGURES, preset) → the file's path relative to ``out``."""
    from fleet.analysis import report as rep
    from fleet.run.metrics import CONVERGE_THRESHOLD_M

    cache: dict[Path, Any] = {}

    def data(r: Run) -> Any:
        if r.outcome.run_dir not in cache:
            cache[r.outcome.run_dir] = rep.load_run(r.outcome.run_dir)
        return cache[r.outcome.run_dir]

    drawn: dict[tuple[int, str], str] = {}
    for i, f in enumerate(FIGURES):
        for preset in PRESETS:
            main = _first(runs, f.scenario, preset)
            if main is None:
                continue
            path = out / "figures" / f.file(preset)
            if f.kind == "compare":
                rivals = [(c, _first(runs, f.scenario, preset, c)) for c in RIVALS.get(f.scenario, ())]
                if any(r is None for _, r in rivals):
                    continue
                labelled = [(c.upper(), data(r)) for c, r in rivals if r is not None] + [("L-MPC", data(main))]
                got = rep.compare_figure(labelled, path, title=f"{f.scenario} (--preset {preset}): "
                                         + ", ".join(n for n, _ in labelled) + " compared")
            elif f.kind == "compare-4a":
                other = _first(runs, "4a-i", preset)
                got = rep.compare_figure([("4a-i", data(other)), ("4a-ii", data(main))], path,
                                         title=f"4a-i and 4a-ii (--preset {preset})") if other else None
            elif f.kind == "sensitivity":
                samples = _sampled(runs, f.scenario, preset)
                if not samples:
                    continue
                sens = [rep.SensitivityRun("nominal", main.outcome.run_dir,
                                           converged(main.outcome, list(main.vehicles())))]
                sens += [rep.SensitivityRun(r.variant.removeprefix("sample-").lstrip("0"), r.outcome.run_dir,
                                            converged(r.outcome, list(r.vehicles()))) for r in samples]
                ok = sum(s.converged for s in sens[1:])
                got = rep.sensitivity_figure(sens, list(main.vehicles()), path, threshold_m=CONVERGE_THRESHOLD_M,
                                             title=f"{f.scenario} (--preset {preset}): nominal plant and "
                                                   f"{len(samples)} sampled plants ({ok}/{len(samples)} converged)")
            else:
                got = rep.run_figure(data(main), f.kind, path)
            if got is not None:
                drawn[(i, preset)] = str(got.relative_to(out))
    return drawn


# -- the report -----------------------------------------------------------------------------------
def _cell(results: list[tuple[str, bool]], expected: int) -> str:
    if not results:
        return "not run"
    ok = sum(p for _, p in results)
    verdict = "**pass**" if ok == len(results) == expected else ("**FAIL**" if ok < len(results) else "incomplete")
    values = ", ".join(v for v, _ in results[:3]) + (", …" if len(results) > 3 else "")
    return _md(f"{verdict} {ok}/{len(results)} ({values})")


def _compare_cell(result: Result, planned: bool) -> str:
    if not planned:
        return "not run"
    text, ok = result
    return _md(("incomplete" if ok is None else "**pass**" if ok else "**FAIL**") + f" ({text})")


def _measured(measure: Callable[..., Any], *args: Any) -> Any:
    """A claim's measure of runs; a metrics.json without a value it reads (another version's) fails it."""
    try:
        return measure(*args)
    except (KeyError, TypeError, ValueError, StopIteration) as exc:
        return f"no value ({type(exc).__name__}: {exc})", False


def _md(text: str) -> str:
    """``text`` in a cell of a markdown table (a ``|`` of its own would end the cell)."""
    return text.replace("|", "\\|")


def completed_runs(outcomes: Sequence[RunOutcome]) -> Runs:
    """The completed runs of a batch by (scenario, preset, variant), each list in the order of the seeds."""
    runs: Runs = defaultdict(list)
    for o in outcomes:
        if o.ok:
            col = o.spec.columns
            runs[(col["scenario"], col["preset"], col.get("variant", ""))].append(
                Run(col["scenario"], col["preset"], col.get("variant", ""), col["seed"], o, tail_stats(o.run_dir)))
    for rs in runs.values():
        rs.sort(key=lambda r: r.seed)
    return runs


def report(opts: ReproduceOptions, specs: Sequence[RunSpec], outcomes: Sequence[RunOutcome], *,
           runs: Runs | None = None, figures: dict[tuple[int, str], str] | None = None,
           figures_note: str = "") -> str:
    """DIR/report.md's text; ``figures`` as :func:`draw_figures` returns them (``figures_note``: why none)."""
    runs = completed_runs(outcomes) if runs is None else runs
    planned: Planned = defaultdict(int)
    for s in specs:
        planned[(s.columns["scenario"], s.columns["preset"], s.columns.get("variant", ""))] += 1
    head = " | ".join(f"`{p}`" for p in PRESETS)
    seeds = max(seeds_of("4b", opts.quick))
    lines = [f"# fleet reproduce {opts.target}: chapter 6 on the default and the presets", "",
             "Each claim of the thesis (its section, its words) measured on the runs of its scenarios, per "
             "preset (`default`: the bundled scenarios; `thesis`: every choice as the thesis writes it; "
             "`thesis-41`: the same with (4.41), K_c = 0.1 on AUV2, the dead zone and the scenario's outer loop — "
             "fleet/scenario/presets.py). "
             "A cell: pass/FAIL, the runs that meet the measure, the first values. Real fleets (`fleet run`), "
             f"seeds 1–{seeds} on 4b and 5, seed 1 elsewhere"
             + (f"; the sampled plants {SAMPLES_QUICK} of §6.3 (`--quick`)" if opts.quick else "") + ".", ""]
    if opts.duration_s is not None:
        lines += [f"**Every run was shortened to {opts.duration_s:g} s (`--duration`): a test of the pipeline, "
                  "not a reproduction.**", ""]
    lines += [f"| claim | scenario | measure | {head} |", "|---|---|---|" + "---|" * len(PRESETS)]
    for claim in CLAIMS:
        for scenario in claim.scenarios:
            cells = []
            for p in PRESETS:
                if claim.check is not None:
                    results = [_measured(claim.check, r) for r in runs.get((scenario, p, ""), [])]
                    cells.append(_cell(results, planned.get((scenario, p, ""), 0)))
                else:
                    assert claim.compare is not None
                    cells.append(_compare_cell(_measured(claim.compare, runs, scenario, p, planned),
                                               any(k[0] == scenario and k[1] == p for k in planned)))
            lines.append(f"| {claim.section} {claim.text} | {scenario} | {_md(claim.measure)} | {' | '.join(cells)} |")
    lines += ["", "## Figures", ""]
    if figures:
        lines += [f"Under the thesis's numbers, drawn from the seed-1 runs (`figures/`). Not drawn: {NOT_DRAWN}.", "",
                  f"| thesis figure | what | scenario | {head} |", "|---|---|---|" + "---|" * len(PRESETS)]
        for i, f in enumerate(FIGURES):
            cells = [f"[{Path(figures[(i, p)]).name}]({figures[(i, p)]})" if (i, p) in figures else "–"
                     for p in PRESETS]
            if any(c != "–" for c in cells):
                lines.append(f"| {', '.join(f.numbers)} | {_md(f.caption)} | {f.scenario} | {' | '.join(cells)} |")
    else:
        lines.append(f"No figures: {figures_note or 'none of their runs completed'}.")
    failed = [o for o in outcomes if not o.ok]
    lines += ["", f"## Runs ({len(outcomes) - len(failed)} of {len(outcomes)} completed)", "",
              "| run | status | command |", "|---|---|---|"]
    for o in outcomes:
        cmd = shlex.join(["fleet", "run", *o.spec.argv, "--out", f"runs/{o.spec.name}"])
        lines.append(f"| [{o.spec.name}](runs/{o.spec.name}) | {o.status}"
                     + (f" ({o.reason})" if o.reason and not o.ok else "") + f" | `{_md(cmd)}` |")
    return "\n".join(lines) + "\n"


def _check(opts: ReproduceOptions) -> None:
    if opts.target not in TARGETS:
        raise ScenarioError("fleet reproduce", opts.target, f"unknown target (choose from {', '.join(TARGETS)})")
    if opts.duration_s is not None and not opts.duration_s > 0:
        raise ScenarioError("--duration", repr(opts.duration_s), "must be positive")
    for flag, given, known in (("--only", opts.only, SCENARIOS), ("--parts", opts.parts, PARTS),
                               ("--presets", opts.presets, PRESETS)):
        bad = [x for x in given if x not in known]
        if bad:
            what = {"--only": "scenario", "--parts": "part", "--presets": "preset"}[flag]
            raise ScenarioError(flag, bad[0], f"not a {what} of this reproduction ({', '.join(known)})")


def write_report(out: Path, opts: ReproduceOptions, specs: Sequence[RunSpec],
                 outcomes: Sequence[RunOutcome]) -> list[Path]:
    """``out/report.md`` and, with matplotlib, ``out/figures/``: the files written, the report first."""
    runs = completed_runs(outcomes)
    missing = matplotlib_missing()
    figures = {} if missing else draw_figures(out, runs)
    path = out / "report.md"
    path.write_text(report(opts, specs, outcomes, runs=runs, figures=figures, figures_note=missing or ""),
                    encoding="utf-8")
    return [path, *(out / f for f in figures.values())]


def rewrite_report(batch_dir: Path) -> list[Path]:
    """``fleet report DIR`` on a reproduction's folder: report.md and the figures again from the runs
    there, nothing run (a batch stopped early, or its runs completed on a cluster). Returns the
    files written; ValueError when ``DIR/reproduce.json`` is not a reproduction's plan."""
    from fleet.analysis.experiments import BatchRunner

    try:
        recorded = json.loads((batch_dir / "reproduce.json").read_text(encoding="utf-8"))
        opts = ReproduceOptions(str(recorded["target"]), BatchOptions(), quick=bool(recorded.get("quick")),
                                duration_s=recorded.get("duration_s"), only=tuple(recorded.get("only") or ()),
                                parts=tuple(recorded.get("parts") or ()), presets=tuple(recorded.get("presets") or ()))
        argv = {Path(r["folder"]).name: tuple(r["fleet_run"][1:]) for r in recorded["runs"]}
        _check(opts)
    except (OSError, ValueError, KeyError, TypeError, ScenarioError) as exc:
        raise ValueError(f"{batch_dir / 'reproduce.json'}: not the plan of a reproduction ({exc})") from None
    specs = [RunSpec(s.index, s.name, argv.get(s.name, s.argv), s.columns) for s in plan(opts) if s.name in argv]
    runner = BatchRunner(batch_dir, jobs=1, resume=True, label="fleet report")
    outcomes = []
    for spec in specs:
        kept = runner.completed(spec)
        run_dir = batch_dir / "runs" / spec.name
        if kept is None:
            try:
                metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                metrics = {}
            kept = RunOutcome(spec, None if not metrics else 1, str(metrics.get("status") or "not_started"),
                              str(metrics.get("reason") or ""), metrics if isinstance(metrics, dict) else {}, run_dir)
        outcomes.append(kept)
    return write_report(batch_dir, opts, specs, outcomes)


def cmd_reproduce(opts: ReproduceOptions) -> int:
    """``fleet reproduce thesis``: plan, run, write DIR/report.md and the figures; the exit code (0: every run
    completed)."""
    _check(opts)
    batch = opts.batch
    specs = plan(opts)
    if not specs:
        raise ScenarioError("--only", ",".join(opts.only),
                            f"no run of the parts {', '.join(opts.parts)} on these scenarios")
    out = batch_folder(batch, "reproduce", opts.target)
    cluster = batch_cluster(batch)
    jobs = batch_jobs(batch, cluster)
    write_plan(out, "reproduce.json", {
        "target": opts.target, "quick": opts.quick, "duration_s": opts.duration_s, "only": list(opts.only),
        "parts": list(opts.parts or PARTS), "presets": list(opts.presets or PRESETS),
        "runs": [{"run": s.index, "folder": f"runs/{s.name}", "fleet_run": ["run", *s.argv]} for s in specs],
    }, resume=batch.resume)
    presets = [p for p in PRESETS if p in (opts.presets or PRESETS)]
    outcomes, interrupted = run_batch(
        out, specs, batch, jobs=jobs, cluster=cluster, label="fleet reproduce",
        head=f"fleet reproduce {opts.target}: {len(specs)} run(s) ({len(opts.only or SCENARIOS)} scenario(s) × "
             f"{len(presets)} preset(s), parts {', '.join(opts.parts or PARTS)}{', quick' if opts.quick else ''})")
    path, *figures = write_report(out, opts, specs, outcomes)
    done = sum(o.ok for o in outcomes)
    print(f"  report: {path} ({done}/{len(outcomes)} runs completed, {len(figures)} figures"
          + ("; interrupted: rerun with --resume --out to complete it" if interrupted else "") + ")",
          file=sys.stdout, flush=True)
    return 0 if done == len(outcomes) and not interrupted else 1
