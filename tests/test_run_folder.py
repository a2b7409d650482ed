"""The run-folder reader (fleet/run/folder.py) on folders written here: each file against the values
written, the pandas route against the csv route, and a growing trace read in pieces against the
whole file. No processes: the readers' callers (report, API, batches, fleet run) are tested on real
runs in their own tests."""

from __future__ import annotations

import csv
import io
import json
import math
import random
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fleet.run.folder import RunFileError, RunFolder, TraceTail
from fleet.scenario.config import dump_scenario, load_scenario

TRACE = ("t,k,vehicle,x,u_hat\n"
         "0.0,0,asc1,1.5,\n"
         "0.0,0,asc2,-2.25,nan\n"
         "0.2,1,asc1,1.75,0.5\n"
         "0.2,1,asc2,-2.0,0.25\n"
         "0.4,2,asc1,2.0")  # the run ended mid-write: a short last row


def folder_with(tmp_path: Path, **files: str) -> RunFolder:
    for name, text in files.items():
        (tmp_path / name.replace("_", ".")).write_text(text, encoding="utf-8")
    return RunFolder(tmp_path)


def test_trace_by_vehicle_in_order_of_appearance(tmp_path: Path) -> None:
    trace = folder_with(tmp_path, trace_csv=TRACE).trace()
    assert trace.ids == ("asc1", "asc2")
    a, b = trace.series["asc1"], trace.series["asc2"]
    assert set(a) == {"t", "k", "x", "u_hat"}  # the vehicle column is the key
    assert a["t"].tolist() == [0.0, 0.2] and a["x"].tolist() == [1.5, 1.75]  # the short row left out
    assert b["x"].tolist() == [-2.25, -2.0] and b["u_hat"][1] == 0.25
    assert math.isnan(a["u_hat"][0]) and math.isnan(b["u_hat"][0])  # an empty cell and "nan" alike


def test_trace_frame_agrees_with_the_arrays(tmp_path: Path) -> None:
    folder = folder_with(tmp_path, trace_csv=TRACE.rsplit("\n", 1)[0] + "\n")  # complete rows only
    frame, trace = folder.frame("trace.csv"), folder.trace()
    assert frame["vehicle"].tolist() == ["asc1", "asc2", "asc1", "asc2"]
    for vid in trace.ids:
        rows = frame[frame["vehicle"] == vid]
        for col, values in trace.series[vid].items():
            np.testing.assert_array_equal(rows[col].to_numpy(dtype=float), values)


def test_trace_without_its_header_names_the_file(tmp_path: Path) -> None:
    folder = folder_with(tmp_path, trace_csv="a,b\n1,2\n")
    with pytest.raises(RunFileError, match=r"trace\.csv: not a trace\.csv \(no header with t and vehicle\)"):
        folder.trace()


def test_metrics(tmp_path: Path) -> None:
    folder = RunFolder(tmp_path)
    assert folder.metrics() == {}  # not written yet
    m = {"status": "completed", "vehicles": {"asc1": {"reach_time_s": 1.25}}, "ticks": 10}
    (tmp_path / "metrics.json").write_text(json.dumps(m))
    assert folder.metrics() == m
    for text in ("[1, 2]", "{not json"):
        (tmp_path / "metrics.json").write_text(text)
        with pytest.raises(RunFileError, match=r"metrics\.json: "):
            folder.metrics()


def test_events_keep_the_rows_that_name_their_link(tmp_path: Path) -> None:
    assert RunFolder(tmp_path).events() == []
    folder = folder_with(tmp_path, events_csv="t_sent,src,dst,fate\n0.5,asc1,asc2,lost\n0.7,asc2\n")
    assert folder.events() == [{"t_sent": "0.5", "src": "asc1", "dst": "asc2", "fate": "lost"}]
    assert folder.frame("events.csv")["src"].tolist() == ["asc1", "asc2"]  # the frame is the file as it is


def test_scenario_is_the_resolved_one(tmp_path: Path) -> None:
    folder = RunFolder(tmp_path)
    assert folder.scenario() is None
    sc = load_scenario("3a", seed=7, duration_s=12.0)
    (tmp_path / "scenario.toml").write_text(dump_scenario(sc))
    assert folder.scenario() == sc


def test_frame_of_an_absent_or_empty_file_is_empty(tmp_path: Path) -> None:
    (tmp_path / "timing.csv").write_text("")
    assert RunFolder(tmp_path).frame("timing.csv").empty and RunFolder(tmp_path).frame("trace.csv").empty
    assert isinstance(RunFolder(tmp_path).frame("trace.csv"), pd.DataFrame)


def test_listing(tmp_path: Path) -> None:
    assert RunFolder(tmp_path / "nowhere").listing() == []
    (tmp_path / "logs").mkdir()
    (tmp_path / "trace.csv").write_text(TRACE)
    (tmp_path / "bus.json").write_text("{}")
    assert RunFolder(tmp_path).listing() == ["bus.json", "logs/", "trace.csv"]
    assert RunFolder(tmp_path).has_trace and not RunFolder(tmp_path / "logs").has_trace


def test_a_growing_trace_read_in_pieces_is_the_whole_file(tmp_path: Path) -> None:
    text = "t,k,vehicle,note\n" + "".join(f'{0.2 * k!r},{k},asc{k % 3},"a, b"\n' for k in range(200))
    path = tmp_path / "trace.csv"
    tail = TraceTail(path)
    assert tail.read() == [] and tail.header is None  # no file yet
    rng = random.Random(11)
    cuts = sorted(rng.sample(range(1, len(text)), 40))
    got = []
    with open(path, "w", encoding="utf-8", newline="") as f:
        for a, b in zip([0, *cuts], [*cuts, len(text)], strict=True):
            f.write(text[a:b])
            f.flush()
            got += tail.read()
    whole = list(csv.reader(io.StringIO(text)))
    assert tail.header == whole[0] and got == whole[1:]
    assert tail.read() == []
