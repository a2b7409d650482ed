"""One writer for every table the analysis layer writes: Markdown (``compare.md``, ``summary.md``)
and CSV (``compare.csv``, ``summary.csv``).

Where it sits: below ``compare.py`` and ``experiments.py``, which build rows of metrics and hand
them here. A Markdown cell is escaped (``|`` → ``\\|``, line breaks → spaces), so a title such as
``|p − p_ref| final [m]`` stays one cell of a valid GitHub-flavoured table; every row is checked
to have as many cells as the header. Numbers are printed to three significant figures, a missing
or non-finite value as "–". A CSV cell keeps the full value (``repr`` of a float, ``nan``/``inf``
spelled out, booleans as ``true``/``false``, a missing value empty), which the csv module quotes.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

MISSING = "–"


def md_escape(text: str) -> str:
    """A string as the content of one Markdown table cell."""
    text = str(text).replace("\\", "\\\\").replace("|", "\\|")
    return " ".join(text.splitlines()) if ("\n" in text or "\r" in text) else text


def md_value(v: Any) -> str:
    """A value as a Markdown cell: three significant figures, integers whole, "–" when missing."""
    if v is None:
        return MISSING
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return MISSING
        return f"{v:.0f}" if v == int(v) and abs(v) >= 1 else f"{v:.3g}"
    return md_escape(str(v))


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table: header, separator, one line per row (cells escaped)."""
    n = len(head)
    if n == 0:
        raise ValueError("a table needs at least one column")
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ValueError(f"row {i} has {len(r)} cells, the header {n}")
    lines = ["| " + " | ".join(md_escape(h) for h in head) + " |", "|" + "---|" * n]
    lines += ["| " + " | ".join(md_value(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def csv_value(v: Any) -> str:
    """A value as a CSV cell, without loss (floats by ``repr``)."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    return str(v)


def write_csv(path: Path, head: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A CSV file: the header, then one line per row (every row as long as the header)."""
    n = len(head)
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ValueError(f"row {i} has {len(r)} cells, the header {n}")
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(list(head))
        for r in rows:
            w.writerow([csv_value(v) for v in r])


def header_of(rows: Sequence[dict[str, Any]], first: Sequence[str]) -> list[str]:
    """``first``, then every other key of the rows in order of first appearance, the keys of the
    run before the per-vehicle ``<vid>.<key>`` ones."""
    header = list(first)
    seen = set(header)
    rest_run: list[str] = []
    rest_vehicle: list[str] = []
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                (rest_vehicle if "." in k else rest_run).append(k)
    return header + rest_run + rest_vehicle


def write_dict_csv(path: Path, rows: Sequence[dict[str, Any]], first: Sequence[str]) -> list[str]:
    """Rows of dicts as CSV (columns by :func:`header_of`; a key a row lacks is an empty cell).
    Returns the header."""
    header = header_of(rows, first)
    write_csv(path, header, [[r.get(k) for k in header] for r in rows])
    return header
