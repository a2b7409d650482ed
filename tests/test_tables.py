"""One table writer for every table (fleet/analysis/tables.py): Markdown tables parse back with
the cells they were given, whatever the cells hold; the compare and sweep tables use it."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import pytest

from fleet.analysis import compare, tables
from fleet.analysis.experiments import markdown_table as sweep_markdown_table


def parse_markdown_table(text: str) -> list[list[str]]:
    """GitHub's reading of a table: split each line at the pipes that are not escaped, drop the
    outer ones, unescape ``\\|``; the separator line is checked and left out."""
    rows = []
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    for i, ln in enumerate(lines):
        assert ln.endswith("|") and not ln.endswith("\\|"), ln
        cells = re.split(r"(?<!\\)\|", ln[1:-1])
        cells = [c.strip().replace("\\|", "|").replace("\\\\", "\\") for c in cells]
        if i == 1:
            assert all(re.fullmatch(r"-{3,}", c) for c in cells), ln
            continue
        rows.append(cells)
    return rows


def test_pipes_in_header_and_cells_survive_escaped() -> None:
    head = ["case", "|p − p_ref| final [m]", "note"]
    rows = [["a|b", 0.5, "x\ny"], ["c", None, "back\\slash"], ["d", math.inf, True]]
    text = tables.markdown_table(head, rows)
    parsed = parse_markdown_table(text)
    assert {len(r) for r in parsed} == {3}
    assert parsed[0] == head
    assert parsed[1] == ["a|b", "0.5", "x y"]
    assert parsed[2] == ["c", "–", "back\\slash"]
    assert parsed[3] == ["d", "–", "yes"]
    assert "\\|p − p_ref\\| final [m]" in text.splitlines()[0]


def test_rows_of_another_length_are_refused() -> None:
    with pytest.raises(ValueError, match="row 0 has 2 cells, the header 3"):
        tables.markdown_table(["a", "b", "c"], [[1, 2]])


def test_compare_table_is_valid_markdown() -> None:
    """The header of compare.md has a |p − p_ref| column: every row has as many cells as it."""
    rows = [{"vehicle": v, "controller": c, "reach_time_s": 3.0, "position_error_final_m": 0.1}
            for v in ("auv1", "auv2") for c in ("flc", "lmpc")]
    parsed = parse_markdown_table(compare.markdown(rows))
    n = len(compare.COLUMNS) + 1  # + vehicle
    assert [len(r) for r in parsed] == [n] * (1 + len(rows))
    assert parsed[0][0] == "vehicle" and "|p − p_ref| final [m]" in parsed[0]
    col = parsed[0].index("|p − p_ref| final [m]")
    assert [r[col] for r in parsed[1:]] == ["0.1"] * 4


def test_sweep_table_escapes_grid_values() -> None:
    text = sweep_markdown_table(["channel.links", "completed"], [['{"a|b" = 1}', "1/1"]])
    assert parse_markdown_table(text) == [["channel.links", "completed"], ['{"a|b" = 1}', "1/1"]]


def test_csv_keeps_values_whole(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    tables.write_csv(p, ["a", "b|c", "d"], [[0.1 + 0.2, None, 'q"uote,comma'], [math.nan, True, -math.inf]])
    with open(p, newline="") as f:
        got = list(csv.reader(f))
    assert got == [["a", "b|c", "d"], [repr(0.1 + 0.2), "", 'q"uote,comma'], ["nan", "true", "-inf"]]
    assert float(got[1][0]) == 0.1 + 0.2
