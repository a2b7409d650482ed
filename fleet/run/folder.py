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
that ended mid-write, or to a file that does not parse, is decided in one place, for every reader
(docs/outputs.md "Reading a run folder"):

- a CSV file that does not end with a newline has a torn last row (a run folder written before the
  recorder wrote whole rows only, or a file cut afterwards): the row is left out, with a
  :class:`RunFolderWarning` naming the file;
- a CSV file with fewer rows than metrics.json says the recorder wrote (``files``), or, for an
  older folder, a completed run's trace that stops short of its last outer-loop step: read as it
  is, with a :class:`RunFolderWarning` (what is there is right, it is not all of it);
- a row in the middle with the wrong number of cells, a file that is not UTF-8 text or not CSV,
  metrics.json that is not a JSON object: :class:`RunFileError`, naming the file (and the line).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import warnings
from collections.abc import Iterator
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


class RunFolderWarning(UserWarning):
    """A file of a run folder that is cut short (a torn last row, fewer rows than metrics.json
    says): what it holds is read, and this says what is missing (the message names the file)."""


def _warn(message: str) -> None:
    warnings.warn(RunFolderWarning(message), stacklevel=3)


def _complete_bytes(path: Path) -> tuple[int, bool]:
    """(bytes up to the end of the last complete line, whether a torn line follows them)."""
    size = path.stat().st_size
    if size == 0:
        return 0, False
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return size, False
        pos = size
        while pos > 0:  # back to the last newline, a block at a time
            step = min(pos, 1 << 16)
            f.seek(pos - step)
            block = f.read(step)
            i = block.rfind(b"\n")
            if i >= 0:
                return pos - step + i + 1, True
            pos -= step
    return 0, True


class _Upto(io.RawIOBase):
    """The first ``limit`` bytes of a file, as a file (what a reader of its complete rows opens)."""

    def __init__(self, path: Path, limit: int) -> None:
        self._f = open(path, "rb")  # noqa: SIM115  (closed with this object)
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:  # type: ignore[no-untyped-def]
        n = self._f.readinto(memoryview(buffer)[:max(0, min(len(buffer), self._left))])
        self._left -= n
        return n

    def close(self) -> None:
        self._f.close()
        super().close()


def open_rows(path: Path) -> io.TextIOWrapper:
    """A CSV file of a run folder opened for reading its complete rows only: a torn last row (no
    newline after it) is left out, with a :class:`RunFolderWarning`. Raises ``OSError``."""
    limit, torn = _complete_bytes(path)
    if torn:
        _warn(f"{path}: its last row is cut short (no newline after it): left out")
    return io.TextIOWrapper(io.BufferedReader(_Upto(path, limit)), encoding="utf-8", newline="")


def iter_rows(path: Path) -> Iterator[tuple[list[str], list[str]]]:
    """(header, row) for every complete row of a CSV file of a run folder, in file order; a row
    with another number of cells than the header, or a file that is not UTF-8 CSV, is a
    :class:`RunFileError` naming the file and line. Nothing (not even a header) for an empty file."""
    with open_rows(path) as f:
        reader = csv.reader(f, strict=True)  # an open quote or stray text after one: an error
        try:
            header = next(reader, None)
            if header is None:
                return
            for rec in reader:
                if len(rec) != len(header):
                    raise RunFileError(f"{path}: line {reader.line_num}: {len(rec)} cells, the header has "
                                       f"{len(header)}")
                yield header, rec
        except (csv.Error, UnicodeDecodeError) as exc:
            raise RunFileError(f"{path}: line {reader.line_num}: not CSV text ({exc})") from None


def check_rows(path: Path, rows: int, metrics: dict[str, Any]) -> None:
    """Warn (:class:`RunFolderWarning`) when ``path`` holds fewer rows than metrics.json's
    ``files`` says the recorder wrote into it."""
    wrote = ((metrics.get("files") or {}).get(path.name) or {}).get("rows") if isinstance(metrics, dict) else None
    if isinstance(wrote, int) and rows < wrote:
        _warn(f"{path}: {rows} rows, the recorder wrote {wrote} (metrics.json): the file was cut short; "
              "read as it is")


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


def read_trace(path: Path, metrics: dict[str, Any] | None = None) -> Trace:
    """trace.csv → :class:`Trace` (the rules of the module docstring: a torn last row left out,
    a file shorter than ``metrics`` says warned of, a malformed row an error)."""
    rows: dict[str, list[list[str]]] = {}
    header: list[str] | None = None
    n, vi = 0, -1
    try:
        for header, rec in iter_rows(path):
            if n == 0:
                if "vehicle" not in header or "t" not in header:
                    break
                vi = header.index("vehicle")
            rows.setdefault(rec[vi], []).append(rec)
            n += 1
        if header is None:
            with open_rows(path) as f:
                header = next(csv.reader(f), None)
    except OSError as exc:
        raise RunFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not header or "vehicle" not in header or "t" not in header:
        raise RunFileError(f"{path}: not a trace.csv (no header with t and vehicle)")
    vi = header.index("vehicle")
    series: dict[str, dict[str, np.ndarray]] = {}
    for vid, recs in rows.items():
        cols = list(zip(*recs, strict=True))
        series[vid] = {name: np.array([_float(c) for c in cols[j]]) for j, name in enumerate(header) if j != vi}
    if metrics:
        check_rows(path, n, metrics)
        if "files" not in metrics:  # an older folder: a completed run's trace reaches its last step
            _check_reach(path, series, metrics)
    return Trace(tuple(rows), series)


def _check_reach(path: Path, series: dict[str, dict[str, np.ndarray]], metrics: dict[str, Any]) -> None:
    """Warn when a completed run's trace stops more than two outer-loop steps before its end
    (metrics.json ``sim_time_s``; the step read from the trace's own times)."""
    end = metrics.get("sim_time_s")
    if metrics.get("status") != "completed" or not isinstance(end, int | float):
        return
    last, steps = -math.inf, []
    for s in series.values():
        t = s.get("t")
        if t is not None and t.size:
            last = max(last, float(np.nanmax(t)))
            if t.size > 1:
                steps.append(float(np.nanmedian(np.diff(t))))
    step = max(steps) if steps else 0.0
    if last < end - 2 * step - 1e-9:
        _warn(f"{path}: the rows end at t = {last:g} s, the run completed {end:g} s (metrics.json): the file "
              "was cut short; read as it is")


ENCOUNTER_KINDS = frozenset({"deadlock_break"})  # events.csv rows that are no packet's fate (docs/outputs.md)


def read_events(path: Path, metrics: dict[str, Any] | None = None, *, encounters: bool = False
                ) -> list[dict[str, str]]:
    """events.csv → its packet rows that name their link (``src`` and ``dst``), or with ``encounters``
    its encounter rows (``kind`` in ENCOUNTER_KINDS: a deadlock broken); [] without the file."""
    if not path.is_file():
        return []
    out = []
    try:
        for header, rec in iter_rows(path):
            row = dict(zip(header, rec, strict=True))
            out.append(row)
    except OSError as exc:
        raise RunFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if metrics:
        check_rows(path, len(out), metrics)
    if encounters:
        return [r for r in out if r.get("kind") in ENCOUNTER_KINDS]
    return [r for r in out if r.get("src") and r.get("dst") and r.get("kind") not in ENCOUNTER_KINDS]


def read_metrics(path: Path) -> dict[str, Any]:
    """metrics.json → a dict; {} without the file (a run that has not ended, or never started)."""
    if not path.is_file():
        return {}
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:  # (a UnicodeDecodeError too)
        raise RunFileError(f"{path}: not JSON ({exc})") from None
    except OSError as exc:
        raise RunFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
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
        return read_trace(self.file(TRACE), self._metrics_or_none())

    def events(self) -> list[dict[str, str]]:
        return read_events(self.file(EVENTS), self._metrics_or_none())

    def rows(self, name: str) -> Iterator[dict[str, str]]:
        """The complete rows of one CSV file of the folder as dicts of text, in file order, by the
        module's rules (read as it goes: a long trace is not held in memory)."""
        path = self.file(name)
        n = 0
        try:
            for header, rec in iter_rows(path):
                n += 1
                yield dict(zip(header, rec, strict=True))
        except OSError as exc:
            raise RunFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
        check_rows(path, n, self._metrics_or_none() or {})

    def header(self, name: str) -> list[str] | None:
        """The header of one CSV file of the folder (None: an empty file)."""
        try:
            with open_rows(self.file(name)) as f:
                return next(csv.reader(f), None)
        except (OSError, csv.Error, UnicodeDecodeError) as exc:
            raise RunFileError(f"{self.file(name)}: cannot read its header ({exc})") from None

    def _metrics_or_none(self) -> dict[str, Any] | None:
        """metrics.json for the readers' row check; None when it cannot be read (they read on)."""
        try:
            return self.metrics()
        except RunFileError:
            return None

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
        one), the :data:`TEXT_COLUMNS` as strings, by the module's rules (its rows are checked as
        :func:`iter_rows` checks them, then parsed by pandas). Needs pandas (the optional extra ``api``)."""
        import pandas as pd

        path = self.file(name)
        if not path.is_file() or path.stat().st_size == 0:
            return pd.DataFrame()
        with warnings.catch_warnings(record=True) as caught:  # the torn last row: said once, below
            warnings.simplefilter("always")
            n = sum(1 for _ in iter_rows(path))  # the cells of every row checked as the other routes check them
        for w in caught:
            _warn(str(w.message))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RunFolderWarning)
                with open_rows(path) as f:
                    frame = pd.read_csv(f, dtype=TEXT_COLUMNS)
        except pd.errors.EmptyDataError:
            return pd.DataFrame()
        except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as exc:
            raise RunFileError(f"{path}: not a CSV file of a run ({str(exc).strip()})") from None
        check_rows(path, n, self._metrics_or_none() or {})
        return frame

    def listing(self) -> list[str]:
        """The names in the folder, sorted, each sub-folder with a trailing ``/`` ([] when the
        folder does not exist)."""
        if not self.path.is_dir():
            return []
        return sorted(p.name + ("/" if p.is_dir() else "") for p in self.path.iterdir())
