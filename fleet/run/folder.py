"""A run folder read back: the files ``fleet run`` wrote, as typed data (docs/outputs.md lists them).

Where it sits: in the run layer, beside the launcher and the recorder that write the folder.
Whatever reads a run folder afterwards reads it here: ``fleet report`` (fleet/analysis/report.py),
the batches' rows and figures (fleet/analysis/experiments.py), ``fleet view`` (fleet/run/viewer.py),
``fleet.api.load_run`` and ``fleet run``'s progress line and closing summary (fleet/cli.py).

    folder = RunFolder(path)
    folder.trace()        trace.csv: the vehicle ids in order of appearance, each vehicle's columns as
                          float arrays (:class:`Trace`)
    folder.events()       events.csv: one dict of strings per packet fate
    folder.metrics()      metrics.json as a dict ({} while the run has not written it)
    folder.scenario()     scenario.toml, the resolved scenario the run ran (None when there is none)
    folder.frame(name)    trace.csv, events.csv or timing.csv as a pandas DataFrame (fleet.api)
    folder.listing()      the names in the folder, sub-folders with a trailing ``/``
    TraceTail(path)       the rows appended to a growing trace.csv since the last read

Each file is opened and parsed in one function here, so what happens to a row cut short by a run
that ended mid-write, or to a file that does not parse, is decided in one place
(:class:`RunFileError` names the file).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from fleet.scenario.config import Scenario

TRACE = "trace.csv"
EVENTS = "events.csv"
TIMING = "timing.csv"
METRICS = "metrics.json"
SCENARIO = "scenario.toml"
RECORDING = "run.rrd"

# columns of the CSV files that hold names, not numbers (kept as strings in a DataFrame)
TEXT_COLUMNS = {"vehicle": str, "src": str, "dst": str, "key": str, "fate": str}


class RunFileError(ValueError):
    """A file of a run folder that does not hold what it should (the message names the file)."""


@dataclass(frozen=True)
class Trace:
    """trace.csv by vehicle: ``ids`` in order of appearance, ``series[vid][column]`` a float array
    (NaN where a cell is empty or not a number; the ``vehicle`` column itself is the key)."""

    ids: tuple[str, ...]
    series: dict[str, dict[str, np.ndarray]]


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_trace(path: Path) -> Trace:
    """trace.csv → :class:`Trace`. A row with fewer or more cells than the header (a run cut
    mid-write may leave a short last line) is left out."""
    rows: dict[str, list[list[str]]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header or "vehicle" not in header or "t" not in header:
            raise RunFileError(f"{path}: not a trace.csv (no header with t and vehicle)")
        vi = header.index("vehicle")
        for rec in reader:
            if len(rec) == len(header):
                rows.setdefault(rec[vi], []).append(rec)
    series: dict[str, dict[str, np.ndarray]] = {}
    for vid, recs in rows.items():
        cols = list(zip(*recs, strict=True))
        series[vid] = {name: np.array([_float(c) for c in cols[j]]) for j, name in enumerate(header) if j != vi}
    return Trace(tuple(rows), series)


def read_events(path: Path) -> list[dict[str, str]]:
    """events.csv → its rows that name their link (``src`` and ``dst``); [] without the file."""
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [r for r in csv.DictReader(f) if r.get("src") and r.get("dst")]


def read_metrics(path: Path) -> dict[str, Any]:
    """metrics.json → a dict; {} without the file (a run that has not ended, or never started)."""
    if not path.is_file():
        return {}
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise RunFileError(f"{path}: {exc}") from None
    if not isinstance(metrics, dict):
        raise RunFileError(f"{path}: not a JSON object")
    return metrics


class TraceTail:
    """The rows appended to a growing trace.csv (the recorder flushes it every second) since the
    last :meth:`read`; an incomplete last line waits for the next one. ``header`` once it has
    been read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: list[str] | None = None
        self._offset = 0
        self._partial = ""

    def read(self) -> list[list[str]]:
        """The complete rows appended since the last call, without the header ([] while the file
        does not exist)."""
        try:
            with open(self.path, encoding="utf-8", newline="") as f:
                f.seek(self._offset)
                chunk = f.read()
                self._offset = f.tell()
        except OSError:
            return []
        lines = (self._partial + chunk).split("\n")
        self._partial = lines.pop()
        rows = list(csv.reader(io.StringIO("\n".join(lines)))) if lines else []
        if rows and self.header is None:
            self.header = rows.pop(0)
        return rows


@dataclass(frozen=True)
class RunFolder:
    """One run folder (``fleet run --out DIR``); each method reads one of its files when called."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def has_trace(self) -> bool:
        """Whether the folder holds a trace.csv (what makes it a run folder to read)."""
        return self.file(TRACE).is_file()

    def trace(self) -> Trace:
        return read_trace(self.file(TRACE))

    def events(self) -> list[dict[str, str]]:
        return read_events(self.file(EVENTS))

    def metrics(self) -> dict[str, Any]:
        return read_metrics(self.file(METRICS))

    def scenario(self) -> Scenario | None:
        """scenario.toml as the schema reads it; None without the file. Raises what
        :func:`fleet.scenario.config.load_scenario` raises for a file the schema does not read
        (e.g. an older folder): what to do then is the caller's choice."""
        path = self.file(SCENARIO)
        if not path.is_file():
            return None
        from fleet.scenario.config import load_scenario

        return load_scenario(str(path))

    def frame(self, name: str) -> Any:
        """One CSV file of the folder as a pandas DataFrame (an absent or empty file: an empty
        one), the :data:`TEXT_COLUMNS` as strings. Needs pandas (the optional extra ``api``)."""
        import pandas as pd

        path = self.file(name)
        if not path.is_file() or path.stat().st_size == 0:
            return pd.DataFrame()
        return pd.read_csv(path, dtype=TEXT_COLUMNS)

    def listing(self) -> list[str]:
        """The names in the folder, sorted, each sub-folder with a trailing ``/`` ([] when the
        folder does not exist)."""
        if not self.path.is_dir():
            return []
        return sorted(p.name + ("/" if p.is_dir() else "") for p in self.path.iterdir())
