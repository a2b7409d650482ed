"""``fleet compare``: the same case with each outer loop, as the thesis's comparison (§6.2.1, 6.2.2).

Runs the scenario once per controller (each a full fleet of processes, one after the other so they
do not compete for the two cores), then writes a table of the metrics that carry the thesis's
claims — time to reach and to stay on the path, final errors, the speed command, V̇ against its
bound, the obstacle clearance and the solver's cost — as compare.md and compare.csv, and prints
the columns that fit a 100-column terminal (:data:`TERMINAL_COLUMNS`), aligned.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from fleet.analysis.tables import markdown_table, md_value, write_csv
from fleet.run.launcher import Fleet
from fleet.scenario.config import Controller, Scenario

COLUMNS = (
    ("controller", "controller"),
    ("reach_time_s", "reach [s]"),
    ("converge_time_s", "converge [s]"),
    ("cross_track_error_final_m", "cross-track final [m]"),
    ("position_error_final_m", "|p − p_ref| final [m]"),
    ("cross_track_error_rms_m", "cross-track RMS [m]"),
    ("u_d_max_mps", "u_d max [m/s]"),
    ("u_d_final_mps", "u_d final [m/s]"),
    ("vdot_above_bound_steps", "V̇ > bound, slack 0 [steps]"),
    ("vdot_above_ref_steps", "V̇ > (4.21) [steps]"),
    ("slack_steps", "slack > 0 [steps]"),
    ("fallbacks", "fallbacks"),
    ("min_obstacle_clearance_m", "min clearance [m]"),
    ("solve_ms_p50", "solve p50 [ms]"),
    ("solve_ms_p95", "solve p95 [ms]"),
)


# the printed table (every line ≤ TERMINAL_WIDTH characters): the times and final errors, the solver
TERMINAL_COLUMNS = (
    ("controller", "controller"),
    ("reach_time_s", "reach [s]"),
    ("converge_time_s", "converge [s]"),
    ("cross_track_error_final_m", "cross-track [m]"),
    ("position_error_final_m", "|p − p_ref| [m]"),
    ("solve_ms_p95", "solve p95 [ms]"),
)
TERMINAL_WIDTH = 100
TERMINAL_CELL = 13  # the widest a cell may print: the titles and separators take the other 87 columns


def with_controller(sc: Scenario, controller: Controller) -> Scenario:
    return replace(sc, vehicles=tuple(replace(v, controller=controller) for v in sc.vehicles))


def compare(sc: Scenario, controllers: list[Controller], out: Path, *, log_level: str = "WARNING",
            echo=print) -> list[dict]:
    rows = []
    for c in controllers:
        run_dir = out / c.value
        echo(f"fleet compare: {sc.scenario.name} with {c.value} → {run_dir}")
        res = Fleet(with_controller(sc, c), run_dir, log_level=log_level).run()
        status = res.metrics.get("status") if res.exit_code == 0 else "failed"
        if res.exit_code != 0:
            echo(f"fleet compare: the {c.value} run failed: {res.reason}")
        vehicles = res.metrics.get("vehicles") or {v.id: {} for v in sc.vehicles}
        for vid, vm in vehicles.items():
            rows.append({"vehicle": vid, **vm, "status": status, "controller": c.value})
    write_csv(out / "compare.csv", ["vehicle", "status", *(k for k, _ in COLUMNS)],
              [[r["vehicle"], r["status"], *(r.get(k) for k, _ in COLUMNS)] for r in rows])
    table = markdown(rows)
    (out / "compare.md").write_text(f"# {sc.scenario.name}: {sc.scenario.description}\n\n{table}\n")
    echo(terminal_table(rows))
    return rows


def terminal_table(rows: list[dict]) -> str:
    """The compare table for a terminal, at most :data:`TERMINAL_WIDTH` wide: :data:`TERMINAL_COLUMNS`
    (a vehicle column when there is more than one vehicle; an id longer than :data:`TERMINAL_CELL`
    cut), right-aligned numbers, and a line saying what the finals are."""
    multi = len({r["vehicle"] for r in rows}) > 1
    cols = ([("vehicle", "vehicle")] if multi else []) + list(TERMINAL_COLUMNS)
    cells = [[title for _, title in cols]] + [[_cut(md_value(r.get(k))) for k, _ in cols] for r in rows]
    widths = [max(len(c[j]) for c in cells) for j in range(len(cols))]
    text = []
    left = len(cols) - len(TERMINAL_COLUMNS) + 1  # the names, left-aligned; the numbers right
    for line in cells:
        parts = [c.ljust(w) if j < left else c.rjust(w)
                 for j, (c, w) in enumerate(zip(line, widths, strict=True))]
        text.append("  ".join(parts).rstrip())
    text.append("cross-track, |p − p_ref|: means over the last 10 % of the run; every column: compare.md")
    return "\n".join(text)


def _cut(text: str, width: int = TERMINAL_CELL) -> str:
    """A cell of the printed table: a longer name (a vehicle id) ends in "…" (compare.md has it whole)."""
    return text if len(text) <= width else text[: width - 1] + "…"


def markdown(rows: list[dict]) -> str:
    """The compare table (a vehicle column when there is more than one vehicle), cells escaped."""
    multi = len({r["vehicle"] for r in rows}) > 1
    head = (["vehicle"] if multi else []) + [title for _, title in COLUMNS]
    return markdown_table(head, [([r["vehicle"]] if multi else []) + [r.get(k) for k, _ in COLUMNS] for r in rows])
