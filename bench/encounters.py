"""Random encounters, measured: N = 2 … 6 vehicles (Medusa and Mares mixed) on straight or circular paths
through a common disc, each a complete fleet run (docs/experiments.md "Random encounters").

    python bench/encounters.py generate --out DIR [--sizes 2-6] [--count 50]
    python bench/encounters.py run --out DIR [--sizes 2-6] [--count 50] [--jobs 1] [--channels ideal,lossy]
                                  [--variants on,off] [--compile] [--set KEY=VALUE]…
    python bench/encounters.py table --out DIR [--sizes 2-6] [--count 50]
    python bench/encounters.py figure RUN_DIR --png FILE [--until T] [--title TEXT]

``generate`` writes the scenario files ``DIR/scenarios/n<N>-<i>-<variant>-<channel>.toml``; ``run`` runs
each as ``fleet run FILE --out DIR/runs/<name>`` (real processes over Zenoh, one fleet per run,
``--jobs`` at a time, resumable: a run whose metrics.json says completed is kept — the batch runner of
``fleet sweep --resume``); ``table`` checks every run against the requirements and writes
``DIR/summary.json`` and the Markdown table (stdout, ``DIR/table.md``); ``figure`` draws a run's tracks
with the role each vehicle held (docs/experiments.md "Encounters by kind").

A geometry (:func:`geometry`, seeded by (N, i) alone): every vehicle's target passes its passage point q
(uniform in the disc of diameter ``DISC_M`` around the origin) at t_p = ``ARRIVAL_S`` ± 3 s (uniform),
heading θ (uniform), at a speed U(0.5, 1.2) m/s; its path is the line through q along θ or (half the
vehicles, at random) the circle of radius U(15, 40) m tangent to it at q, turning either way. Each
vehicle starts on its target, heading along its path at the target's speed; starts closer than
``START_GAP_M`` to another vehicle's are redrawn (the next draw of the same stream). The run lasts
until the last target's passage + ``AFTER_S``. Variants: ``on`` ([collision] enabled,
``max_neighbours = min(N − 1, 3)``) and ``off`` (without it: the vehicles are then independent — no
packet goes through the channel — so one ``off`` run per geometry is every vehicle alone, the baseline
of the time lost); channels: ``ideal`` (the default channel) and ``lossy`` (20 % Bernoulli loss and
1 s of extra delay).

Required of every ``on`` run (:func:`check`): every pair at least ``min_separation_m`` − 0.1 m apart at
every control tick of trace.csv; every vehicle through the encounter (its closest path point past q)
and back within 0.5 m of its path no later than its target's passage + 40 s, staying there to the end;
no FLC fallback while a neighbour was within ``trigger_range_m`` (``fallback_kind`` 1 with a role held
or a neighbour near is a failure). Time lost: the time a vehicle's closest path point reaches
q + ``EXIT_M`` along its path, less the same in the ``off`` run.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DISC_M = 20.0  # the common disc's diameter [m]
ARRIVAL_S = 15.0  # the targets pass their passage points at ARRIVAL_S ± ARRIVAL_SPREAD_S [s]
ARRIVAL_SPREAD_S = 3.0
SPEED_MPS = (0.5, 1.2)  # the targets' speeds [m/s]
RADIUS_M = (15.0, 40.0)  # the circles' radii [m]
START_GAP_M = 6.0  # starts closer than this are redrawn [m]
AFTER_S = 40.0  # the run ends this long after the last target's passage [s]
BACK_WITHIN_S = 40.0  # every vehicle on its path again (< 0.5 m) within this of its target's passage [s]
ON_PATH_M = 0.5
EXIT_M = 15.0  # the time lost is measured where the path is this far past q [m]
SEPARATION_TOL_M = 0.1  # every pair ≥ min_separation_m − this
MIN_SEPARATION_M = 2.0
LOSSY = (("channel.loss_probability", "0.2"), ("channel.extra_delay_s", "1.0"))
CHANNELS = ("ideal", "lossy")
VARIANTS = ("on", "off")


@dataclass(frozen=True)
class Leg:
    """One vehicle of a geometry: its target passes ``q`` at ``t_pass_s`` heading ``theta`` at ``speed_mps``."""

    vid: str
    model: str
    kind: str  # "line" | "circle"
    q: tuple[float, float]
    theta: float
    t_pass_s: float
    speed_mps: float
    radius_m: float = 0.0  # circle only
    turn: int = 1  # circle only: +1 counter-clockwise, −1 clockwise

    def path_table(self) -> dict[str, object]:
        """The ``[vehicles.path]`` and ``[vehicles.speed]`` keys, with γ0 and the start pose."""
        qx, qy = self.q
        c, s = math.cos(self.theta), math.sin(self.theta)
        back = self.speed_mps * self.t_pass_s  # the arc from the start to q
        if self.kind == "line":
            g0 = -back
            start = (qx + c * g0, qy + s * g0, self.theta)
            return {"path": {"type": "line", "origin": [qx, qy], "direction": [c, s]},
                    "speed": {"mps": self.speed_mps}, "gamma0": g0, "start": start}
        # the circle tangent to θ at q, its centre to the left (counter-clockwise) or right (clockwise)
        cx, cy = qx - self.turn * self.radius_m * s, qy + self.turn * self.radius_m * c
        g_q = math.atan2(qy - cy, qx - cx)
        g0 = g_q - self.turn * back / self.radius_m  # γ runs with the turn: γ̇ = turn·v/R
        sx, sy = cx + self.radius_m * math.cos(g0), cy + self.radius_m * math.sin(g0)
        heading = g0 + self.turn * math.pi / 2
        return {"path": {"type": "circle", "center": [cx, cy], "radius": self.radius_m},
                "speed": {"mps": self.turn * self.speed_mps}, "gamma0": g0, "start": (sx, sy, heading)}


def geometry(n: int, index: int) -> list[Leg]:
    """Geometry ``index`` of ``n`` vehicles (seeded by (n, index) alone: the same on every machine)."""
    rng = np.random.default_rng(np.random.SeedSequence([n, index]))
    while True:
        legs = []
        for j in range(n):
            r = 0.5 * DISC_M * math.sqrt(rng.uniform())
            phi = rng.uniform(0.0, 2 * math.pi)
            kind = "circle" if rng.uniform() < 0.5 else "line"
            legs.append(Leg(vid=f"v{j + 1}", model="mares" if rng.uniform() < 0.5 else "medusa", kind=kind,
                            q=(r * math.cos(phi), r * math.sin(phi)), theta=rng.uniform(-math.pi, math.pi),
                            t_pass_s=ARRIVAL_S + rng.uniform(-ARRIVAL_SPREAD_S, ARRIVAL_SPREAD_S),
                            speed_mps=rng.uniform(*SPEED_MPS), radius_m=rng.uniform(*RADIUS_M),
                            turn=1 if rng.uniform() < 0.5 else -1))
        starts = [leg.path_table()["start"] for leg in legs]
        if all(math.dist(a[:2], b[:2]) >= START_GAP_M for i, a in enumerate(starts) for b in starts[i + 1:]):
            return legs


def run_name(n: int, index: int, variant: str, channel: str) -> str:
    return f"n{n}-{index:02d}-{variant}-{channel}"


def duration_s(legs: list[Leg]) -> float:
    """The run's duration: the last target's passage + AFTER_S, on the 0.2 s control grid."""
    return math.ceil((max(leg.t_pass_s for leg in legs) + AFTER_S) / 0.2) * 0.2


def _num(v: float) -> str:
    return repr(float(v))


def scenario_text(n: int, index: int, variant: str, channel: str) -> str:
    """The scenario file of one run (TOML)."""
    legs = geometry(n, index)
    name = run_name(n, index, variant, channel)
    lines = [f"# {name}: random encounter {index} of {n} vehicles (bench/encounters.py), [collision] {variant}, "
             f"{channel} channel", "", "[scenario]", f'name = "{name}"',
             f'description = "random encounter {index} of {n} vehicles"', f"duration_s = {_num(duration_s(legs))}",
             f"seed = {1000 * n + index}", ""]
    if variant == "on":
        lines += ["[collision]", "enabled = true", f"min_separation_m = {_num(MIN_SEPARATION_M)}",
                  f"max_neighbours = {min(n - 1, 3)}", ""]
    if channel == "lossy":
        lines += ["[channel]"] + [f"{k.split('.', 1)[1]} = {v}" for k, v in LOSSY] + [""]
    for leg in legs:
        t = leg.path_table()
        p = t["path"]
        x, y, psi = t["start"]
        lines += ["[[vehicles]]", f'id = "{leg.vid}"', f'model = "{leg.model}"', 'controller = "lmpc"',
                  f"start = [{_num(x)}, {_num(y)}, {_num(psi)}]", f"start_speed_mps = {_num(leg.speed_mps)}",
                  f"gamma0 = {_num(t['gamma0'])}", "[vehicles.path]", f'type = "{p["type"]}"']
        if p["type"] == "line":
            lines += [f"origin = [{_num(p['origin'][0])}, {_num(p['origin'][1])}]",
                      f"direction = [{_num(p['direction'][0])}, {_num(p['direction'][1])}]"]
        else:
            lines += [f"center = [{_num(p['center'][0])}, {_num(p['center'][1])}]", f"radius = {_num(p['radius'])}"]
        # the inner law (4.42) for both models: these vehicles estimate no sway (no observer, no MHE), and
        # the measured table (docs/experiments.md "Random encounters") was run so
        lines += ["[vehicles.speed]", f"mps = {_num(t['speed']['mps'])}", "[vehicles.flc]", "delta_m = -0.2"]
        lines.append("")
    return "\n".join(lines)


def plan(sizes: list[int], count: int, variants: tuple[str, ...], channels: tuple[str, ...]
         ) -> list[tuple[int, int, str, str]]:
    """(n, index, variant, channel) of every run; ``off`` once per geometry (its channel carries nothing)."""
    out = []
    for n in sizes:
        for i in range(count):
            for variant in variants:
                for channel in channels if variant == "on" else channels[:1]:
                    out.append((n, i, variant, channel))
    return out


def write_scenarios(out: Path, runs: list[tuple[int, int, str, str]]) -> list[Path]:
    d = out / "scenarios"
    d.mkdir(parents=True, exist_ok=True)
    files = []
    for n, i, variant, channel in runs:
        f = d / f"{run_name(n, i, variant, channel)}.toml"
        text = scenario_text(n, i, variant, channel)
        if not f.is_file() or f.read_text() != text:
            f.write_text(text)
        files.append(f)
    return files


# -- the checks ------------------------------------------------------------------------------------
def read_trace(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """trace.csv as columns per vehicle (floats; empty cells NaN)."""
    cols: dict[str, dict[str, list[float]]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            v = cols.setdefault(row["vehicle"], {})
            for k, val in row.items():
                if k != "vehicle":
                    v.setdefault(k, []).append(float(val) if val not in ("", None) else math.nan)
    return {vid: {k: np.asarray(v) for k, v in c.items()} for vid, c in cols.items()}


def _arc_position(leg: Leg, xy: np.ndarray) -> np.ndarray:
    """Signed arc length along the leg's path, from q in the direction of travel, of the closest path point."""
    qx, qy = leg.q
    c, s = math.cos(leg.theta), math.sin(leg.theta)
    if leg.kind == "line":
        return (xy[:, 0] - qx) * c + (xy[:, 1] - qy) * s
    cx, cy = qx - leg.turn * leg.radius_m * s, qy + leg.turn * leg.radius_m * c
    ang = np.arctan2(xy[:, 1] - cy, xy[:, 0] - cx)
    a_q = math.atan2(qy - cy, qx - cx)
    return leg.turn * leg.radius_m * np.unwrap(ang - a_q)


def exit_times(legs: list[Leg], trace: dict[str, dict[str, np.ndarray]]) -> dict[str, float]:
    """When each vehicle's closest path point passes q + EXIT_M (NaN: never)."""
    out = {}
    for leg in legs:
        tr = trace[leg.vid]
        s = _arc_position(leg, np.c_[tr["x"], tr["y"]])
        past = np.flatnonzero(s >= EXIT_M)
        out[leg.vid] = float(tr["t"][past[0]]) if past.size else math.nan
    return out


def check(n: int, index: int, run_dir: Path) -> dict[str, object]:
    """The requirements on one run, from its trace.csv (and metrics.json): the closest pair, who was not
    back on its path in time, FLC fallbacks beside a neighbour, exit times."""
    legs = geometry(n, index)
    trace = read_trace(run_dir / "trace.csv")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    ids = [leg.vid for leg in legs]
    t = trace[ids[0]]["t"]
    worst = (math.inf, math.nan, "", "")
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            d = np.hypot(trace[a]["x"] - trace[b]["x"], trace[a]["y"] - trace[b]["y"])
            j = int(np.argmin(d))
            if d[j] < worst[0]:
                worst = (float(d[j]), float(t[j]), a, b)
    late, blind = [], 0
    for leg in legs:
        tr = trace[leg.vid]
        s = _arc_position(leg, np.c_[tr["x"], tr["y"]])
        off = np.flatnonzero(~(tr["cross_track"] < ON_PATH_M))
        back_s = float(tr["t"][off[-1] + 1]) if off.size and off[-1] + 1 < tr["t"].size else (
            math.nan if off.size else float(tr["t"][0]))
        through = bool(np.any(s > 0.0))
        if not (through and back_s <= leg.t_pass_s + BACK_WITHIN_S + 1e-9):
            late.append({"vehicle": leg.vid, "back_s": back_s, "passage_s": leg.t_pass_s, "through": through})
        if "fallback_kind" in tr:
            roles = [tr[k] for k in tr if k.startswith("role_")]
            held = np.any(np.stack(roles) > 0, axis=0) if roles else np.zeros(t.size, bool)
            blind += int(np.count_nonzero((tr["fallback_kind"] == 1) & held))
    return {"n": n, "index": index, "status": metrics.get("status"), "verdict_ok": metrics.get("verdict", {}).get("ok"),
            "min_separation_m": worst[0], "min_separation_t_s": worst[1], "min_separation_pair": [worst[2], worst[3]],
            "late": late, "flc_beside_neighbour": blind, "exit_s": exit_times(legs, trace),
            "deadlock_breaks": metrics.get("deadlock_breaks", 0),
            "fallbacks": {k: metrics.get(k, 0) for k in ("fallbacks_plan", "fallbacks_brake", "fallbacks_flc")},
            "wall_time_s": metrics.get("wall_time_s")}


# -- the commands ------------------------------------------------------------------------------------
def _sizes(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def run_argv(scenario: Path, variant: str, *, compile: bool = False, sets: list[str] = ()) -> tuple[str, ...]:
    """``fleet run``'s arguments for one scenario file: ``sets`` (``KEY=VALUE``) only where the module
    is on, so that the runs without it stay the baseline of the same folder."""
    return (str(scenario.resolve()), "--no-rrd", "--log-level", "WARNING", *(["--compile"] if compile else []),
            *([x for kv in sets for x in ("--set", kv)] if variant == "on" else []))


def cmd_run(a: argparse.Namespace) -> int:
    from fleet.analysis.experiments import BatchRunner, RunSpec

    out = Path(a.out)
    runs = plan(_sizes(a.sizes), a.count, tuple(a.variants.split(",")), tuple(a.channels.split(",")))
    files = write_scenarios(out, runs)
    specs = []
    for k, ((n, i, variant, channel), f) in enumerate(zip(runs, files, strict=True)):
        specs.append(RunSpec(index=k, name=run_name(n, i, variant, channel),
                             argv=run_argv(f, variant, compile=a.compile, sets=a.set)))
    outcomes, interrupted = BatchRunner(out, jobs=a.jobs, label="encounters", resume=True,
                                        run_timeout_s=a.run_timeout).run(specs)
    failed = [o.spec.name for o in outcomes if not o.ok]
    print(f"{len(outcomes) - len(failed)} of {len(outcomes)} runs completed" + (f"; not: {failed}" if failed else ""))
    return 1 if interrupted or failed else 0


def _row_stats(checks: list[dict], offs: dict[tuple[int, int], dict]) -> dict[str, object]:
    lost = []
    for c in checks:
        base = offs.get((c["n"], c["index"]))
        if base is None:
            continue
        for vid, t in c["exit_s"].items():
            t0 = base["exit_s"].get(vid, math.nan)
            lost.append(t - t0 if math.isfinite(t) and math.isfinite(t0) else math.inf)
    seps = [c["min_separation_m"] for c in checks]
    fails = [c for c in checks if c["min_separation_m"] < MIN_SEPARATION_M - SEPARATION_TOL_M or c["late"]
             or c["flc_beside_neighbour"] or c["status"] != "completed"]
    return {"runs": len(checks), "failed": len(fails), "failures": [f"n{c['n']}-{c['index']:02d}" for c in fails],
            "worst_separation_m": min(seps) if seps else math.nan,
            "time_lost_median_s": statistics.median(lost) if lost else math.nan,
            "time_lost_worst_s": max(lost) if lost else math.nan,
            "deadlocks_broken": sum(float(c["deadlock_breaks"] or 0) for c in checks),
            "runs_with_a_break": sum(1 for c in checks if (c["deadlock_breaks"] or 0) > 0),
            "fallbacks_plan": sum(float(c["fallbacks"]["fallbacks_plan"] or 0) for c in checks),
            "fallbacks_brake": sum(float(c["fallbacks"]["fallbacks_brake"] or 0) for c in checks),
            "contacts": sum(1 for c in checks if c["min_separation_m"] < 2 * 0.5)}


def cmd_table(a: argparse.Namespace) -> int:
    from fleet.analysis.tables import markdown_table

    out = Path(a.out)
    runs = plan(_sizes(a.sizes), a.count, VARIANTS, CHANNELS)
    checks: dict[tuple[int, int, str, str], dict] = {}
    missing = []
    for n, i, variant, channel in runs:
        d = out / "runs" / run_name(n, i, variant, channel)
        if (d / "metrics.json").is_file() and (d / "trace.csv").is_file():
            checks[(n, i, variant, channel)] = check(n, i, d)
        else:
            missing.append(run_name(n, i, variant, channel))
    offs = {(n, i): c for (n, i, v, _), c in checks.items() if v == "off"}
    rows, summary = [], {}
    for n in _sizes(a.sizes):
        for variant, channel in (("on", "ideal"), ("on", "lossy"), ("off", "ideal")):
            sel = [c for (nn, _, v, ch), c in checks.items() if nn == n and v == variant and ch == channel]
            st = _row_stats(sel, offs) if variant == "on" else _row_stats(sel, {})
            summary[f"n{n}-{variant}-{channel}"] = st
            label = f"{channel}" if variant == "on" else "without [collision]"
            rows.append([n, label, f"{st['runs'] - st['failed']}/{st['runs']}" if variant == "on" else "–",
                         st["worst_separation_m"],
                         st["time_lost_median_s"] if variant == "on" else None,
                         st["time_lost_worst_s"] if variant == "on" else None,
                         st["deadlocks_broken"] if variant == "on" else None,
                         st["fallbacks_plan"] + st["fallbacks_brake"] if variant == "on" else None,
                         sum(1 for c in sel if c["min_separation_m"] < MIN_SEPARATION_M - SEPARATION_TOL_M),
                         st["contacts"]])
    head = ["N", "channel", "geometries that met every requirement", "worst separation [m]",
            "time lost, median [s]", "time lost, worst [s]", "deadlocks broken", "avoiding fallbacks",
            "runs closer than 1.9 m", "contacts (< 1 m)"]
    table = markdown_table(head, rows)
    (out / "table.md").write_text(table + "\n")
    (out / "summary.json").write_text(json.dumps({"rows": summary, "missing": missing,
                                                  "checks": [dict(c, key=list(k)) for k, c in checks.items()]},
                                                 indent=1, default=str) + "\n")
    print(table)
    if missing:
        print(f"{len(missing)} runs missing (e.g. {missing[0]})", file=sys.stderr)
    return 0


ROLE_GROUPS = {  # role codes (vehicle/cooperation/collision.py Role) → how the figure draws them
    "keeping clear": ((1, 3, 4, 5, 6, 8), "#d62728"), "standing on": ((2, 7), "#2ca02c")}
TRACK_COLOURS = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f")  # no red or green


def cmd_figure(a: argparse.Namespace) -> int:
    """A run's true tracks (trace.csv) with the paths (scenario.toml, dotted), each outer-loop step marked
    by the vehicle's role (red: keeping clear of some neighbour, green: only standing on or going first,
    none: no role), a dot and the time every 5 s, the closest approach joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleet.scenario.config import load_scenario

    run = Path(a.run)
    sc = load_scenario(str(run / "scenario.toml"))
    trace = read_trace(run / "trace.csv")
    metrics = json.loads((run / "metrics.json").read_text())
    fig, ax = plt.subplots(figsize=(7.0, 6.0))
    colours = TRACK_COLOURS
    ids = list(sc.vehicle_ids)
    for i, vid in enumerate(ids):
        tr = trace[vid]
        keep = tr["t"] <= a.until
        c = colours[i % len(colours)]
        v = sc.vehicle(vid)
        path = v.path.build()
        g = np.linspace(v.gamma0, float(path.closest_gamma((tr["x"][keep][-1], tr["y"][keep][-1]), v.gamma0)) + 3, 300)
        pts = np.array([np.ravel(path.p(x)) for x in g])
        ax.plot(pts[:, 0], pts[:, 1], ":", color=c, lw=0.8)
        ax.plot(tr["x"][keep], tr["y"][keep], "-", color=c, lw=1.4, label=f"{vid} ({v.model.value})")
        roles = np.stack([tr[f"role_{w}"] for w in ids if w != vid and f"role_{w}" in tr])
        for name, (codes, rc) in ROLE_GROUPS.items():
            held = np.isin(roles, codes)
            sel = keep & (held.any(axis=0) if name == "keeping clear" else
                          held.any(axis=0) & ~np.isin(roles, ROLE_GROUPS["keeping clear"][0]).any(axis=0))
            ax.plot(tr["x"][sel], tr["y"][sel], "o", ms=2.2, color=rc, label=name if i == 0 else None)
        for t5 in np.arange(0.0, min(a.until, tr["t"][-1]) + 1e-9, 5.0):
            j = int(np.argmin(np.abs(tr["t"] - t5)))
            ax.plot(tr["x"][j], tr["y"][j], "o", ms=4, color=c, mec="k", mew=0.4)
            ax.annotate(f"{t5:.0f}", (tr["x"][j], tr["y"][j]), fontsize=6, color=c, xytext=(3, 3),
                        textcoords="offset points")
    pairs = metrics.get("pair_separations") or []
    if pairs:
        p = min(pairs, key=lambda q: q["min_m"])
        a_, b_ = p["pair"]
        ja = int(np.argmin(np.abs(trace[a_]["t"] - p["t_s"])))
        jb = int(np.argmin(np.abs(trace[b_]["t"] - p["t_s"])))
        ax.plot([trace[a_]["x"][ja], trace[b_]["x"][jb]], [trace[a_]["y"][ja], trace[b_]["y"][jb]], "k-", lw=0.8)
        ax.annotate(f"closest {p['min_m']:.2f} m at {p['t_s']:.1f} s", (trace[a_]["x"][ja], trace[a_]["y"][ja]),
                    fontsize=7, xytext=(6, -10), textcoords="offset points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(a.title or f"{sc.scenario.name}: tracks, roles (dots every step), time every 5 s", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)
    print(a.png)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("figure")
    f.add_argument("run", help="a run folder of a [collision] run")
    f.add_argument("--png", required=True)
    f.add_argument("--until", type=float, default=math.inf, help="draw up to this time [s]")
    f.add_argument("--title", default=None)
    for name in ("generate", "run", "table"):
        p = sub.add_parser(name)
        p.add_argument("--out", required=True)
        p.add_argument("--sizes", default="2-6")
        p.add_argument("--count", type=int, default=50)
        if name == "run":
            p.add_argument("--jobs", type=int, default=1)
            p.add_argument("--channels", default=",".join(CHANNELS))
            p.add_argument("--variants", default=",".join(VARIANTS))
            p.add_argument("--compile", action="store_true", help="fleet run --compile (the solver cache)")
            p.add_argument("--run-timeout", type=float, default=1800.0)
            p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                           help="fleet run --set for the runs with the module (repeatable): a setting measured")
    a = ap.parse_args(argv)
    if a.cmd == "figure":
        return cmd_figure(a)
    if a.cmd == "generate":
        runs = plan(_sizes(a.sizes), a.count, VARIANTS, CHANNELS)
        print(f"{len(write_scenarios(Path(a.out), runs))} scenario files in {a.out}/scenarios")
        return 0
    return cmd_run(a) if a.cmd == "run" else cmd_table(a)


if __name__ == "__main__":
    sys.exit(main())
