"""The native viewer, live and in replay, on a real X display (Xvfb, rendered by Mesa's lavapipe).

``fleet run 4b --view`` with DISPLAY set starts the desktop viewer (the CLI owns it); rerun's own
viewer-control API (``rerun.experimental.ViewerClient`` on the viewer's gRPC port) then says what
the viewer holds and shows: the run's recording, the range of each timeline, where the time
cursor stands, the blueprint's views and whatever a view failed to draw; ``take_screenshot``
returns the viewer's own rendered frame. Checked against the run's files (bus.json, trace.csv)
and the scenario's colours.

Needs ``Xvfb`` and a Vulkan driver (Debian: xvfb, mesa-vulkan-drivers); .ci/run installs them and
sets CPF_REQUIRE_DISPLAY_TESTS=1, which turns a missing one into a failure instead of a skip.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import io
import json
import os
import select
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from procs import alive, fleet_cmd, wait_for

from fleet.run.rrlog import PALETTE

pytestmark = [pytest.mark.full, pytest.mark.timeout(300)]
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "4b"
VIEWS = {"map (x right, y up) [m]", "γ − s: path parameter less formation offset", "correction speed ũ_c",
         "error norms |p − p_ref(γ)|, cross-track [m]", "dV/dt and its bound (lighter)",
         "messages, coloured by sender: 1 delivered, 0 lost"}


class Lines:
    """A process's stdout, line by line, read on a thread (so the test can poll the viewer meanwhile)."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def has(self, text: str) -> bool:
        return any(text in line for line in self.lines)


@pytest.fixture(scope="module")
def display() -> str:
    xvfb = shutil.which("Xvfb")
    vulkan = glob.glob("/usr/share/vulkan/icd.d/*.json") + glob.glob("/etc/vulkan/icd.d/*.json")
    if xvfb is None or not vulkan:
        missing = "Xvfb" if xvfb is None else "a Vulkan driver"
        if os.environ.get("CPF_REQUIRE_DISPLAY_TESTS") == "1":
            pytest.fail(f"{missing} is missing (apt-get install xvfb mesa-vulkan-drivers)")
        pytest.skip(f"{missing} is missing (apt-get install xvfb mesa-vulkan-drivers)")
    r, w = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(w)
    number = b""
    deadline = time.monotonic() + 20.0
    while not number.endswith(b"\n") and time.monotonic() < deadline:  # Xvfb writes its display number
        if select.select([r], [], [], 0.5)[0]:
            chunk = os.read(r, 16)
            if not chunk:
                break
            number += chunk
    os.close(r)
    if not number.strip():
        proc.kill()
        pytest.fail("Xvfb did not start")
    yield f":{number.decode().strip()}"
    proc.terminate()
    proc.wait(timeout=10)


def env_with(display: str, tmp: Path) -> dict[str, str]:
    env = dict(os.environ, DISPLAY=display, HOME=str(tmp / "home"))
    env.pop("WAYLAND_DISPLAY", None)
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env.pop(var, None)
    (tmp / "home").mkdir(exist_ok=True)
    return env


def state_of(client, tries: int = 10):
    """The viewer's state; a viewer rendering on the CPU (lavapipe) under load can miss the
    control call's deadline, which is asked again, up to ``tries`` times."""
    for i in range(tries):
        try:
            return client.get_state()
        except TimeoutError:
            if i == tries - 1:
                raise
            time.sleep(0.5)
    raise AssertionError("unreachable")


def recording_of(state, run_id: str):
    wanted = f"Recording:cpf_fleet:{run_id}"
    return next((r for r in state.recordings if r.store_id == wanted), None)


def timeline_end(rec, name: str) -> int | None:
    return next((t.end for t in rec.timelines if t.name == name), None)


def last_tick(run: Path) -> int:
    """The world's last tick: the final state (metrics.json ``ticks``), two ticks after the last
    control step of 4b in trace.csv."""
    ticks = json.loads((run / "metrics.json").read_text())["ticks"]
    with open(run / "trace.csv", newline="") as f:
        assert max(int(row["k"]) for row in csv.DictReader(f)) == ticks - 2
    return ticks


def colour_pixels(png: bytes, box: tuple[float, float, float, float]) -> dict[tuple[int, int, int], int]:
    """How many pixels of each vehicle colour (within ±12 per channel) lie in ``box`` (fractions of
    the image: x0, y0, x1, y1)."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    h, w, _ = img.shape
    part = img[int(box[1] * h):int(box[3] * h), int(box[0] * w):int(box[2] * w)]
    return {c: int((np.abs(part - np.asarray(c, dtype=np.int16)).max(axis=2) <= 12).sum()) for c in PALETTE[:3]}


@pytest.fixture(scope="module")
def native_run(display: str, tmp_path_factory) -> dict:
    """``fleet run 4b --view`` (auto → native, a display is there) at half real time, the viewer
    polled while the fleet runs, looked at once more when the run is over, then Ctrl-C. Half real
    time: 16 s of wall for the polls (one ``get_state`` took seconds on a loaded machine, and at
    real time only two polls fell inside the run)."""
    from rerun.experimental import ViewerClient

    tmp = tmp_path_factory.mktemp("native")
    out = tmp / "run"
    proc = subprocess.Popen(fleet_cmd("run", SCENARIO, "--duration", "8", "--realtime", "0.5", "--out", str(out),
                                      "--view"),
                            cwd=ROOT, env=env_with(display, tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    found: dict = {"out": out}
    try:
        lines = Lines(proc.stdout)
        wait_for(lambda: (out / "viewer.json").is_file() or proc.poll() is not None, 120, "viewer.json")
        assert proc.poll() is None, proc.stderr.read()
        info = found["info"] = json.loads((out / "viewer.json").read_text())
        run_id = json.loads((out / "bus.json").read_text())["run_id"] if (out / "bus.json").is_file() else None
        client = ViewerClient.connect(info["grpc_url"])
        during: list[int] = []  # the viewer's newest sim_time while the run was still going
        while not lines.has("the viewer stays open"):
            assert proc.poll() is None, proc.stderr.read()
            if run_id is None and (out / "bus.json").is_file():
                run_id = json.loads((out / "bus.json").read_text())["run_id"]
            rec = recording_of(state_of(client), run_id) if run_id else None
            end = timeline_end(rec, "sim_time") if rec is not None else None
            if end is not None and not (out / "metrics.json").is_file():
                during.append(end)
            time.sleep(0.5)
        found["during"], found["run_id"] = during, run_id
        found["state"] = state_of(client)
        found["png"] = client.take_screenshot()
        found["viewer_alive_after_run"] = alive(info["pid"])
        found["stdout"] = "".join(lines.lines)
        proc.send_signal(signal.SIGINT)  # as Ctrl-C in the terminal
        found["code"] = proc.wait(timeout=30)
        found["stderr"] = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return found


def test_native_viewer_receives_the_run_while_it_runs(native_run: dict) -> None:
    during = native_run["during"]
    final = timeline_end(recording_of(native_run["state"], native_run["run_id"]), "sim_time")
    assert len(set(during)) >= 3, during  # new data arrived at least three times while the fleet ran
    assert during == sorted(during) and during[0] < final


def test_native_viewer_holds_the_whole_run_with_the_cursor_at_its_end(native_run: dict) -> None:
    state, out = native_run["state"], native_run["out"]
    rec = recording_of(state, native_run["run_id"])
    assert rec is not None, [r.store_id for r in state.recordings]
    assert state.active_recording == rec.store_id
    assert [r.store_id for r in state.recordings if r.store_id.startswith("Recording:")] == [rec.store_id]
    k_last = last_tick(out)
    assert timeline_end(rec, "tick") == k_last
    assert timeline_end(rec, "sim_time") == round(k_last * 0.05 * 1e9)  # 4b: tick_s = 0.05
    assert rec.current_timeline == "sim_time" and rec.current_time == timeline_end(rec, "sim_time")  # following


def test_native_viewer_shows_the_default_blueprint_without_errors(native_run: dict) -> None:
    views = native_run["state"].views
    assert {v.name for v in views} == VIEWS
    assert all(v.visible for v in views)
    assert [(v.name, r.summary) for v in views for r in v.reports] == []


def test_native_viewer_draws_every_vehicle_on_the_map_and_in_the_plots(native_run: dict) -> None:
    png = native_run["png"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    on_map = colour_pixels(png, (0.0, 0.05, 0.58, 0.95))  # the map: left 3/5 of the window
    in_plots = colour_pixels(png, (0.62, 0.05, 1.0, 0.95))
    assert min(on_map.values()) > 300, on_map  # each vehicle's path, pose and trail in its colour
    assert min(in_plots.values()) > 100, in_plots  # each vehicle's series


def test_native_viewer_stays_open_after_the_run_and_stops_on_ctrl_c(native_run: dict) -> None:
    assert native_run["viewer_alive_after_run"]
    assert native_run["code"] == 0, native_run["stderr"]
    assert "fleet: live viewer (native viewer fed at): rerun+http://127.0.0.1:" in native_run["stdout"]
    assert "close its window or press Ctrl-C" in native_run["stdout"]
    wait_for(lambda: not alive(native_run["info"]["pid"]), 10, "the viewer to stop")
    assert "Traceback" not in native_run["stderr"]


@contextlib.contextmanager
def replaying(target: Path, display: str, tmp: Path):
    """``fleet view TARGET`` in the native viewer: (its first line, a ViewerClient on it); on the
    way out SIGTERM, which must end it with exit 0."""
    from rerun.experimental import ViewerClient

    proc = subprocess.Popen(fleet_cmd("view", str(target)), cwd=ROOT, env=env_with(display, tmp),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert " in the native viewer at rerun+http://127.0.0.1:" in line, (
            line, proc.stderr.read() if proc.poll() is not None else "")
        yield line, ViewerClient.connect(line.split(" at ", 1)[1].split()[0])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_fleet_view_replays_a_run_in_the_native_viewer(native_run: dict, display: str, tmp_path: Path) -> None:
    out = native_run["out"]
    k_last = last_tick(out)
    with replaying(out, display, tmp_path) as (_, client):

        def whole() -> bool:
            rec = recording_of(state_of(client), native_run["run_id"])
            return rec is not None and timeline_end(rec, "tick") == k_last

        wait_for(whole, 60, "the replayed recording to arrive whole")
        views = state_of(client).views
        assert {v.name for v in views} == VIEWS
        assert [(v.name, r.summary) for v in views for r in v.reports] == []


def test_fleet_view_opens_every_run_of_a_compare_folder(native_run: dict, display: str, tmp_path: Path) -> None:
    other = tmp_path / "cmp" / "flc"  # a folder of runs, as fleet compare writes it
    res = subprocess.run(fleet_cmd("run", SCENARIO, "--duration", "2", "--controller", "flc", "--out", str(other)),
                         cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert res.returncode == 0, res.stderr
    (tmp_path / "cmp" / "lmpc").symlink_to(native_run["out"])
    ids = {json.loads((d / "bus.json").read_text())["run_id"] for d in (other, native_run["out"])}
    with replaying(tmp_path / "cmp", display, tmp_path) as (line, client):
        assert "replaying 2 runs of" in line

        def shown() -> set[str]:
            return {r.store_id.rsplit(":", 1)[1] for r in state_of(client).recordings
                    if r.store_id.startswith("Recording:cpf_fleet:") and r.timelines}

        wait_for(lambda: shown() == ids, 60, "both runs in the viewer")
