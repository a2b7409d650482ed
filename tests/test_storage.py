"""The recorder's files on a device that refuses them (fleet/run/storage.py, fleet/run/recorder.py),
through a fault-injecting wrapper around ``os.write`` and ``statvfs``: what the disk-full tests of
tests/test_contract.py check on a real tmpfs (as root), here for any user.

Independent answers: the rows read back with the csv module against the rows handed in (their
prefix, whole), the byte count the wrapper let through, the errno it raised.
"""

from __future__ import annotations

import csv
import errno
import json
import math
import os
from pathlib import Path

import pytest

from fleet.bus.messages import Control, Finished, Telemetry, Truth, VehicleTruth
from fleet.run import recorder, storage
from fleet.run.folder import RunFolder
from fleet.run.recorder import RunRecorder
from fleet.run.storage import RowFile, StorageError, write_whole
from fleet.scenario.config import load_scenario


class Device:
    """The storage module's ``os`` with ``write`` through a budget of bytes: past it a write takes
    what is left and the next raises ``code`` (ENOSPC by default), as a device that fills does;
    ``free``: what ``statvfs`` says is left."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, budget: int, code: int = errno.ENOSPC,
                 free: int = 1 << 40) -> None:
        self.budget, self.code, self.free = budget, code, free
        monkeypatch.setattr(storage, "os", self)
        monkeypatch.setattr(storage, "free_bytes", lambda _folder: self.free)
        monkeypatch.setattr(recorder, "free_bytes", lambda _folder: self.free)

    def __getattr__(self, name: str):
        return getattr(os, name)

    def write(self, fd: int, data) -> int:
        if self.budget <= 0:
            raise OSError(self.code, os.strerror(self.code))
        n = os.write(fd, bytes(data[:self.budget]))
        self.budget -= n
        return n


def rows_of(path: Path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO, errno.EDQUOT])
@pytest.mark.parametrize("budget", [40, 333, 1000, 4096])
def test_a_refused_write_keeps_whole_rows_and_names_the_file(tmp_path, monkeypatch, budget, code):
    header = ["t", "k", "vehicle", "x"]
    rows = [[f"{0.2 * k:.1f}", str(k), "asc1", repr(1.0 / (k + 3))] for k in range(300)]
    Device(monkeypatch, budget, code)
    f = RowFile(tmp_path / "trace.csv", header)
    with pytest.raises(StorageError) as caught:
        for i in range(0, len(rows), 7):
            for r in rows[i:i + 7]:
                f.writerow(r)
            f.flush()
    exc = caught.value
    assert exc.errno == code and str(exc).startswith(f"{os.strerror(code)} ({tmp_path / 'trace.csv'})")
    text = (tmp_path / "trace.csv").read_bytes()
    assert text.endswith(b"\n") or text == b""  # never a torn row
    back = rows_of(tmp_path / "trace.csv")
    if back:
        assert back[0] == header and back[1:] == rows[:len(back) - 1]  # a prefix of the rows, each whole
        assert f.rows == len(back) - 1
    assert len(text) <= budget  # nothing past what the device took
    f.writerow(rows[0])  # after a failure nothing more is written (and it says so again)
    with pytest.raises(StorageError):
        f.flush()
    assert (tmp_path / "trace.csv").read_bytes() == text
    f.close()


def test_a_flush_that_would_eat_the_reserve_writes_nothing(tmp_path, monkeypatch):
    Device(monkeypatch, 1 << 30, free=10_000)
    f = RowFile(tmp_path / "events.csv", ["a", "b"], reserve=8_000)
    for k in range(100):
        f.writerow([k, "x" * 30])
    with pytest.raises(StorageError, match=r"No space left on device \(.*events\.csv\): 9 KiB free"):
        f.flush()
    assert rows_of(tmp_path / "events.csv") == [["a", "b"]]  # the header only: the rows never went in


def test_rows_are_the_bytes_a_csv_writer_writes(tmp_path):
    """Byte-identical to the csv.writer on the file the recorder used before (trace hashes)."""
    rows = [["a,b", 'q"q', "1.5", ""], ["é", "\n", "nan", "-0.0"]]
    f = RowFile(tmp_path / "x.csv", ["h1", "h2", "h3", "h4"])
    for r in rows:
        f.writerow(r)
    f.close()
    with open(tmp_path / "y.csv", "w", newline="", encoding="utf-8") as g:
        w = csv.writer(g, lineterminator="\n")
        w.writerow(["h1", "h2", "h3", "h4"])
        w.writerows(rows)
    assert (tmp_path / "x.csv").read_bytes() == (tmp_path / "y.csv").read_bytes()


def test_write_whole_leaves_the_old_file_or_the_new_one(tmp_path, monkeypatch):
    path = tmp_path / "metrics.json"
    path.write_text('{"old": true}\n')
    Device(monkeypatch, 10)
    with pytest.raises(StorageError, match=r"No space left on device \(.*metrics\.json\)"):
        write_whole(path, json.dumps({"new": list(range(100))}))
    assert path.read_text() == '{"old": true}\n' and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def _feed(rec: RunRecorder, ticks: int) -> None:
    for k in range(ticks + 1):
        rec.handle(Truth(k=k, vehicles=(VehicleTruth(vid="asc1", x_m=0.1 * k, y_m=1.0, psi_rad=0.0, u_mps=1.0,
                                                     v_mps=0.0, r_radps=0.0, tau_u_n=0.0, tau_r_nm=0.0,
                                                     clearance_m=math.inf),)))  # fmt: skip
        if k % rec.tpc == 0 and k < ticks:
            rec.handle(Telemetry(k=k, vid="asc1", values={"x_ref": 0.1 * k, "y_ref": 0.0, "gamma": 0.01 * k,
                                                          "mpc_ms": 1.0}))


def test_a_recorder_on_a_full_device_fails_the_run_naming_the_file_and_keeps_its_rows(tmp_path, monkeypatch):
    """The recorder's whole path on a device that fills mid-run: its flush raises, the run is
    ``failed`` with ``recorder: No space left on device (RUN/…)``, metrics.json (room was kept for
    it) counts the rows each file holds, and the files hold exactly those rows, whole."""
    sc = load_scenario("1a", duration_s=60.0)
    device = Device(monkeypatch, 1 << 40)
    rec = RunRecorder(sc, tmp_path / "run", run_id="r", rrd=False)
    device.budget = 20_000  # the device fills now
    with pytest.raises(StorageError) as caught:
        _feed(rec, sc.ticks)
        rec.flush()
    assert caught.value.path.parent == tmp_path / "run"
    device.budget = 1 << 40  # metrics.json fits: the room the recorder kept
    rec.handle(Control(kind="done", k=sc.ticks))
    rec.handle(Finished(role="world", pid="world"))
    m = rec.finalize(status="completed", reason="", wall_time_s=1.0)
    assert m["status"] == "failed" and m["reason"] == f"recorder: {caught.value}"
    assert m["verdict"]["ok"] is False and m["verdict"]["failures"][0] == f"run failed: {m['reason']}"
    on_disk = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for name in ("trace.csv", "timing.csv", "events.csv"):
        path = tmp_path / "run" / name
        assert path.read_bytes().endswith(b"\n")
        assert len(rows_of(path)) - 1 == on_disk["files"][name]["rows"]
    assert 0 < on_disk["files"]["trace.csv"]["rows"] < sc.ticks // sc.time.ticks_per_control
    RunFolder(tmp_path / "run").trace()  # the reader finds it whole: no warning, no error


def test_a_recorder_refuses_to_start_on_a_full_device(tmp_path, monkeypatch):
    Device(monkeypatch, 1 << 40, free=50_000)
    with pytest.raises(StorageError, match=r"No space left on device \(.*run\): 48 KiB free, at least \d+ KiB needed"):
        RunRecorder(load_scenario("1a"), tmp_path / "run", run_id="r", rrd=False)
    for name in ("trace.csv", "timing.csv", "events.csv"):  # the headers are there all the same
        assert len(rows_of(tmp_path / "run" / name)) == 1
