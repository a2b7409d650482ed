"""The rerun recording and viewers of a run (fleet/run/rrlog.py, fleet/run/viewer.py).

Real runs (``fleet run 4b`` for a few seconds: three vehicles, consensus, an MHE, an obstacle) are
read back with rerun's own API (``rerun.chunk.RrdReader``) and checked against the run's own
files (trace.csv, events.csv, metrics.json, bus.json): documented entity paths, samples per
vehicle, the two timelines, γ − s, colours. The live web viewer of ``fleet run --view web`` and
the replay of ``fleet view DIR --view web`` must answer on their port, bound to 127.0.0.1, deliver the
whole run to a client, keep analytics off and leave no process behind.
"""

from __future__ import annotations

import collections
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from procs import alive, fleet_cmd, processes_mentioning, wait_for

from fleet.run.rrlog import PALETTE
from fleet.run.viewer import free_port, rerun_binary

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]
SCENARIO, DURATION = "4b", "4"
PER_VEHICLE = ("world/paths", "world/truth", "world/estimate", "world/trail", "world/plan", "world/target",
               "plots/gamma", "plots/u_c", "plots/error", "plots/cross_track", "plots/vdot", "plots/vdot_bound")


# -- helpers ----------------------------------------------------------------------------------------
def rows_per_entity(rrd: Path) -> tuple[dict[str, int], set[str]]:
    """(temporal rows per entity path, entity paths with static data) of a recording."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = collections.Counter()
    static: set[str] = set()
    for ch in RrdReader(rrd).store().stream():
        path = ch.entity_path.lstrip("/")
        if ch.is_static:
            static.add(path)
        else:
            rows[path] += ch.num_rows
    return dict(rows), static


def columns(rrd: Path, entity: str, *names: str, static: bool = False) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = {n: [] for n in names}
    for ch in RrdReader(rrd).store().stream():
        if ch.entity_path.lstrip("/") != entity or ch.is_static != static:
            continue
        batch = ch.to_record_batch()
        for n in names:
            out[n] += batch.column(n).to_pylist()
    return out


def listeners(port: int) -> list[str]:
    """Local addresses listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.split(":")
                if int(p, 16) == port and state == "0A":  # LISTEN
                    found.append(addr)
    return found


def rerun_pids_with(text: str) -> list[int]:
    return processes_mentioning(rerun_binary()[0], text)


def trace_rows(run: Path) -> list[dict[str, str]]:
    with open(run / "trace.csv", newline="") as f:
        return list(csv.DictReader(f))


def clean_env(tmp: Path) -> dict[str, str]:
    """A HOME of its own (nothing may land in ~/.config/rerun), no display."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["HOME"] = str(tmp / "home")
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env.pop(var, None)
    (tmp / "home").mkdir(exist_ok=True)
    return env


# -- runs --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plain_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("plain") / "run"
    res = subprocess.run(fleet_cmd("run", SCENARIO, "--duration", DURATION, "--out", str(out)), cwd=ROOT,
                         capture_output=True, text=True, timeout=200)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="module")
def web_run(tmp_path_factory) -> dict:
    """``fleet run --view web`` with a headless client (``rerun --connect … --save``) on the viewer's
    proxy and the page fetched while the fleet runs."""
    tmp = tmp_path_factory.mktemp("web")
    out, port = tmp / "run", free_port()
    env = clean_env(tmp)
    proc = subprocess.Popen(fleet_cmd("run", SCENARIO, "--duration", DURATION, "--out", str(out), "--view", "web",
                                      "--web-port", str(port), "--realtime", "2", "--close-viewer"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    found: dict = {"out": out, "port": port, "home": tmp / "home"}
    saver = None
    try:
        wait_for(lambda: (out / "viewer.json").is_file() or proc.poll() is not None, 120, "viewer.json")
        info = json.loads((out / "viewer.json").read_text())
        found["info"] = info
        found["listeners"] = listeners(port) + listeners(int(info["grpc_url"].rsplit(":", 1)[1].split("/")[0]))
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            found["status"], found["page"] = r.status, r.read().decode(errors="replace")
        found["viewer_alive_during_run"] = alive(info["pid"])
        saver_env = dict(env, XDG_CONFIG_HOME=str(tmp / "saver"), XDG_DATA_HOME=str(tmp / "saver"))
        subprocess.run([rerun_binary()[0], "analytics", "disable"], env=saver_env, capture_output=True, timeout=30)
        saver = subprocess.Popen([rerun_binary()[0], "--bind", "127.0.0.1", "--port", str(free_port()), "--connect",
                                  info["grpc_url"], "--save", str(tmp / "live.rrd")], env=saver_env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        found["stdout"], found["stderr"] = proc.communicate(timeout=200)
        found["code"] = proc.returncode
        wait_for(lambda: saver.poll() is not None, 30, "the live client to see the end of the stream")
        found["live"] = tmp / "live.rrd"
    finally:
        for p in (proc, saver):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    return found


# -- the recording -------------------------------------------------------------------------------------
def test_rrd_has_the_documented_entity_paths_and_samples(plain_run: Path) -> None:
    from fleet.scenario.config import load_scenario

    sc = load_scenario(str(plain_run / "scenario.toml"))
    metrics = json.loads((plain_run / "metrics.json").read_text())
    rows, static = rows_per_entity(plain_run / "run.rrd")
    ids = list(sc.vehicle_ids)
    tpc = sc.time.ticks_per_control
    steps = metrics["ticks"] // tpc  # outer-loop steps k = 0, tpc, …, ticks − tpc
    per_vehicle = collections.Counter(r["vehicle"] for r in trace_rows(plain_run))
    assert "world/obstacles" in static
    for vid in ids:
        assert f"world/paths/{vid}" in static
        assert per_vehicle[vid] == steps
        assert rows[f"world/truth/{vid}"] == steps + 1  # and the world's final state at k = ticks
        for kind in ("world/target", "world/plan", "plots/gamma", "plots/u_c", "plots/error", "plots/cross_track",
                     "plots/vdot", "plots/vdot_bound"):
            assert rows.get(f"{kind}/{vid}") == steps, (kind, vid)
        assert 1 <= rows[f"world/trail/{vid}"] <= steps + 1
    # truth and estimate are siblings under world/ (every vehicle reports x̂, ŷ; AUV2 from its MHE)
    for vid in ids:
        assert rows.get(f"world/estimate/{vid}") == steps
    assert not any(p.startswith("world/truth/") and p.count("/") > 2 for p in rows)
    # one comms sample per packet fate, per link; the links light up on the map
    with open(plain_run / "events.csv", newline="") as f:
        events = collections.Counter((e["src"], e["dst"]) for e in csv.DictReader(f))
    assert events, "4b broadcasts from the first step"
    for (src, dst), n in events.items():
        assert rows[f"comms/{src}/{dst}"] == n
        assert rows.get(f"world/links/{src}/{dst}", 0) >= 1


def test_rrd_recording_id_timelines_blueprint_and_colours(plain_run: Path) -> None:
    from rerun.chunk import RrdReader

    from fleet.scenario.config import load_scenario

    sc = load_scenario(str(plain_run / "scenario.toml"))
    reader = RrdReader(plain_run / "run.rrd")
    (rec,) = reader.recordings()
    assert rec.application_id == "cpf_fleet"
    assert rec.recording_id == json.loads((plain_run / "bus.json").read_text())["run_id"]
    assert reader.blueprints(), "the default blueprint travels with the recording"
    schema = str(reader.store().schema())
    assert "Index(timeline:tick)" in schema and "Index(timeline:sim_time)" in schema
    assert "log_time" not in schema  # the run's own clocks only
    for vid in sc.vehicle_ids:
        cols = columns(plain_run / "run.rrd", f"plots/gamma/{vid}", "tick", "sim_time")
        assert cols["tick"] == sorted(cols["tick"])
        for k, t in zip(cols["tick"], cols["sim_time"], strict=True):
            assert t.total_seconds() == pytest.approx(k * sc.time.tick_s, abs=1e-9)
    for i, vid in enumerate(sc.vehicle_ids):  # a stable colour per vehicle: PALETTE by scenario order
        r, g, b = PALETTE[i]
        want = (r << 24) | (g << 16) | (b << 8) | 0xFF
        assert columns(plain_run / "run.rrd", f"world/truth/{vid}", "Points2D:colors", static=True)[
            "Points2D:colors"] == [[want]]
        assert columns(plain_run / "run.rrd", f"plots/gamma/{vid}", "SeriesLines:colors", static=True)[
            "SeriesLines:colors"] == [[want]]


def test_gamma_plot_is_gamma_minus_formation_offset(plain_run: Path) -> None:
    trace = trace_rows(plain_run)
    for vid in {r["vehicle"] for r in trace}:
        want = {int(r["k"]): float(r["gamma"]) - float(r["gamma_offset"] or 0.0) for r in trace if r["vehicle"] == vid}
        cols = columns(plain_run / "run.rrd", f"plots/gamma/{vid}", "tick", "Scalars:scalars")
        got = {k: v[0] for k, v in zip(cols["tick"], cols["Scalars:scalars"], strict=True)}
        assert got.keys() == want.keys()
        for k, v in want.items():
            assert got[k] == pytest.approx(v, abs=1e-6 * max(1.0, abs(v)))
        offsets = {float(r["gamma_offset"] or 0.0) for r in trace if r["vehicle"] == vid}
        assert offsets  # 4b has formation offsets: γ − s is not γ for every vehicle
    assert any(float(r["gamma_offset"] or 0.0) != 0.0 for r in trace)


# -- the live viewer -----------------------------------------------------------------------------------
def test_live_web_viewer_answers_on_its_port_bound_to_localhost(web_run: dict) -> None:
    assert web_run["code"] == 0, web_run["stderr"]
    info, port = web_run["info"], web_run["port"]
    assert info["kind"] == "web" and info["web_port"] == port
    assert info["url"].startswith(f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
    assert web_run["status"] == 200 and "<html" in web_run["page"].lower()
    assert web_run["viewer_alive_during_run"]
    assert web_run["listeners"] and set(web_run["listeners"]) == {"0100007F"}, web_run["listeners"]  # 127.0.0.1
    assert f"fleet: live viewer (open in a browser): {info['url']}\n" in web_run["stdout"]
    assert (web_run["out"] / "logs" / "viewer.log").is_file()


def test_live_web_viewer_streams_the_whole_run_and_leaves_nothing_behind(web_run: dict) -> None:
    out = web_run["out"]
    live_rows, _ = rows_per_entity(web_run["live"])
    file_rows, _ = rows_per_entity(out / "run.rrd")
    assert live_rows == file_rows  # the viewer got every sample the file got
    assert not alive(web_run["info"]["pid"])
    assert not rerun_pids_with(f"--web-viewer-port {web_run['port']}")
    assert not listeners(web_run["port"])  # nothing listens on the port any more
    assert not (web_run["home"] / ".config" / "rerun").exists()  # analytics: nothing in the user's config
    assert not (web_run["home"] / ".local" / "share" / "rerun").exists()


def test_native_viewer_without_display_is_refused_before_anything_starts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = subprocess.run(fleet_cmd("run", SCENARIO, "--duration", DURATION, "--out", str(out), "--view", "native"),
                         env=clean_env(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.splitlines() == ["fleet: error: --view: native: the native viewer needs a display "
                                       "(DISPLAY/WAYLAND_DISPLAY unset): use --view web"]
    assert "Traceback" not in res.stdout + res.stderr
    assert not out.exists()  # nothing started, nothing written


def test_the_viewer_stays_open_after_the_run_until_ctrl_c(tmp_path: Path) -> None:
    out, port = tmp_path / "run", free_port()
    proc = subprocess.Popen(fleet_cmd("run", SCENARIO, "--duration", "2", "--out", str(out), "--view", "web",
                                      "--web-port", str(port)),
                            cwd=ROOT, env=clean_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        lines = []
        while not lines or "the viewer stays open" not in lines[-1]:
            line = proc.stdout.readline()
            assert line, (lines, proc.stderr.read())
            lines.append(line)
        assert (out / "metrics.json").is_file()  # the run is over …
        info = json.loads((out / "viewer.json").read_text())
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:  # … the viewer is not
            assert r.status == 200
        assert alive(info["pid"])
        proc.send_signal(signal.SIGINT)  # handled from the line above on: an exit, not an interrupt
        assert proc.wait(timeout=30) == 0, proc.stderr.read()  # the run's own exit code
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wait_for(lambda: not alive(info["pid"]), 10, "the viewer to stop")
    assert not listeners(port)
    assert "Traceback" not in proc.stderr.read()


def test_a_viewer_that_dies_mid_run_costs_the_run_nothing(plain_run: Path, tmp_path: Path) -> None:
    """Killed at the run's first rows, the viewer costs the run nothing: its trace is the plain run's.

    The run is in lockstep, not paced: under ``--realtime`` a command that misses its tick's
    deadline is replaced by the previous one (docs/outputs.md), so a paced run is not reproducible
    on a loaded machine (this test once failed so, with ``--realtime 1``: one deadline miss of auv2
    at t = 0.9 s, reproduced in 1 of 2 plain ``fleet run 4b --realtime 1`` runs). A lockstep run of
    twice the plain run's duration lasts long enough to outlive the viewer, and its rows up to the
    plain run's last one are the plain run's (a scenario's duration changes nothing before its end)."""
    out = tmp_path / "run"
    duration = str(2 * float(DURATION))
    proc = subprocess.Popen(fleet_cmd("run", SCENARIO, "--duration", duration, "--out", str(out), "--view", "web",
                                      "--web-port", str(free_port())),
                            cwd=ROOT, env=clean_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        wait_for(lambda: (out / "viewer.json").is_file() or proc.poll() is not None, 120, "viewer.json")
        pid = json.loads((out / "viewer.json").read_text())["pid"]
        wait_for(lambda: len(trace_rows(out)) > 0 if (out / "trace.csv").is_file() else False, 60, "the run to go")
        os.kill(pid, signal.SIGKILL)  # as a user closing the viewer, or a viewer crash
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "the viewer went away during the run" in stdout and "stays open" not in stdout
    plain = trace_rows(plain_run)
    t_end = max(float(r["t"]) for r in plain)
    rows = trace_rows(out)
    assert [r for r in rows if float(r["t"]) <= t_end] == plain  # the same run as without a viewer
    assert json.loads((out / "metrics.json").read_text())["status"] == "completed"
    per_vehicle = collections.Counter(r["vehicle"] for r in rows)
    recorded, _ = rows_per_entity(out / "run.rrd")  # the file is whole: one sample per trace row
    for vid, n in per_vehicle.items():
        for entity in ("plots/gamma", "plots/error", "plots/vdot", "world/estimate"):
            assert recorded.get(f"{entity}/{vid}") == n, (entity, vid)


def test_recorder_refuses_a_malformed_viewer_url(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "fleet.run.recorder", "--run-id", "r1", "--scenario", SCENARIO,
                          "--connect", "tcp/127.0.0.1:1", "--out", str(tmp_path / "run"), "--viewer-url",
                          "http://127.0.0.1:9876"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.splitlines() == ["error: --viewer-url: http://127.0.0.1:9876: expected "
                                       "rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://)"]
    assert not (tmp_path / "run").exists()


def test_web_viewer_takes_a_free_port_when_its_own_is_taken(tmp_path: Path) -> None:
    from fleet.run.viewer import start_viewer

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        v = start_viewer("web", web_port=taken)
        try:
            assert v.web_port != taken
            cfg = json.loads((v.home / "config" / "rerun" / "analytics.json").read_text())
            assert cfg["analytics_enabled"] is False
            with urllib.request.urlopen(f"http://127.0.0.1:{v.web_port}/", timeout=10) as r:
                assert r.status == 200
        finally:
            v.stop()
    assert not alive(v.proc.pid)
    assert not v.home.exists()


# -- replay ---------------------------------------------------------------------------------------------
def test_fleet_view_web_replays_a_run_on_its_port(plain_run: Path, tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(fleet_cmd("view", str(plain_run), "--view", "web", "--web-port", str(port)), cwd=ROOT,
                            env=clean_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert f"open http://127.0.0.1:{port}/?url=" in line, (line, proc.stderr.read() if proc.poll() else "")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
        assert set(listeners(port)) == {"0100007F"}
        assert rerun_pids_with(f"--web-viewer-port {port}")
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    wait_for(lambda: not rerun_pids_with(f"--web-viewer-port {port}"), 10, "the viewer to stop")
    assert not (tmp_path / "home" / ".config" / "rerun").exists()


def test_fleet_view_rejects_a_folder_without_a_recording(tmp_path: Path) -> None:
    res = subprocess.run(fleet_cmd("view", str(tmp_path), "--view", "web"), cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert "no run.rrd here" in res.stderr


# -- pieces ----------------------------------------------------------------------------------------------
def test_blueprint_lays_out_map_and_plots(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from fleet.run.viewer import blueprint_for, scenario_bounds
    from fleet.scenario.config import load_scenario

    sc = load_scenario("4b")
    x0, x1, y0, y1 = scenario_bounds(sc)
    assert x0 < -40 and x1 > 40 and y0 < -40 and y1 > 40  # three circles up to R = 40 m
    bp = blueprint_for(sc)
    bp.save("cpf_fleet", tmp_path / "fleet.rbl")
    (entry,) = RrdReader(tmp_path / "fleet.rbl").blueprints()
    assert entry.application_id == "cpf_fleet"
    text = (tmp_path / "fleet.rbl").read_bytes()
    for name in ("map (x right, y up) [m]", "γ − s", "correction speed ũ_c", "error norms", "dV/dt and its bound",
                 "messages, coloured by sender"):
        assert name.encode() in text, name


def test_links_light_up_and_go_dark(tmp_path: Path) -> None:
    from fleet.bus.messages import PacketFate, Truth, VehicleTruth
    from fleet.run.rrlog import LINK_HOLD_S, RunLog
    from fleet.scenario.config import load_scenario

    sc = load_scenario("4b")
    log = RunLog(sc, run_id="links", path=tmp_path / "run.rrd")
    tick = sc.time.tick_s

    def truth(k: int) -> Truth:
        return Truth(k=k, vehicles=tuple(VehicleTruth(vid=v, x_m=float(i), y_m=0.0, psi_rad=0.0, u_mps=0.0,
                                                      v_mps=0.0, r_radps=0.0, tau_u_n=0.0, tau_r_nm=0.0,
                                                      clearance_m=math.inf)
                                         for i, v in enumerate(sc.vehicle_ids)))

    log.truth(truth(0), tick)
    log.fate(PacketFate(src="auv1", dst="auv2", seq=0, t_sent_s=0.0, fate="lost", t_delivered_s=math.nan,
                        delay_s=math.nan))
    last = round(2 * LINK_HOLD_S / tick)
    for k in range(1, last + 1):
        log.truth(truth(k), tick)
    log.close()
    lit, dark = sorted(columns(tmp_path / "run.rrd", "world/links/auv1/auv2", "tick")["tick"])  # lit, cleared once
    assert lit == 0
    assert dark * tick == pytest.approx(LINK_HOLD_S, abs=tick)
    cols = columns(tmp_path / "run.rrd", "comms/auv1/auv2", "tick", "Scalars:scalars")
    assert cols == {"tick": [0], "Scalars:scalars": [[0.0]]}


def test_rrd_chunks_go_with_the_data_not_with_the_wall_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """rerun's FileSink keeps an index entry per chunk until the end (docs/decisions.md "Bounded
    memory"): a slow run (here a wall clock that jumps 1000 s at every look, and real pauses longer
    than rerun's default 200 ms batcher tick between packet links) must not cut run.rrd into more
    chunks than a fast one. Every entity's samples here are far below CHUNK_BYTES: one chunk each."""
    import time as real_time

    from rerun.chunk import RrdReader

    from fleet.bus.messages import PacketFate, Truth, VehicleTruth
    from fleet.run import rrlog
    from fleet.scenario.config import load_scenario

    class SlowWall:
        now = 0.0

        @classmethod
        def monotonic(cls) -> float:
            cls.now += 1000.0
            return cls.now

    monkeypatch.setattr(rrlog, "time", SlowWall)
    sc = load_scenario("4b")
    log = rrlog.RunLog(sc, run_id="slow", path=tmp_path / "run.rrd")
    tick = sc.time.tick_s
    for k in range(200):
        log.truth(Truth(k=k, vehicles=tuple(VehicleTruth(vid=v, x_m=0.1 * k, y_m=float(i), psi_rad=0.0, u_mps=1.0,
                                                         v_mps=0.0, r_radps=0.0, tau_u_n=0.0, tau_r_nm=0.0,
                                                         clearance_m=math.inf)
                                            for i, v in enumerate(sc.vehicle_ids))), tick)
        if k % 40 == 0:  # a packet link lit (and cleared LINK_HOLD_S later), 0.25 s of wall apart
            log.fate(PacketFate(src="auv1", dst="auv2", seq=k, t_sent_s=k * tick, fate="delivered",
                                t_delivered_s=k * tick + 0.1, delay_s=0.1))
            real_time.sleep(0.25)
    log.close()
    chunks: dict[str, int] = collections.Counter()
    for ch in RrdReader(tmp_path / "run.rrd").store().stream():
        if not ch.is_static:
            chunks[ch.entity_path.lstrip("/")] += 1
    assert chunks["world/truth/auv1"] == 1
    assert chunks["world/links/auv1/auv2"] <= 2  # the lit strips and the clears (two component sets)
    assert max(chunks.values()) <= 2, chunks


def test_a_line_path_is_drawn_ahead_in_the_targets_direction_of_travel() -> None:
    import numpy as np

    from fleet.run.viewer import path_polyline
    from fleet.scenario.config import load_scenario

    for mps, ahead_sign in ((1.0, 1.0), (-1.0, -1.0)):
        sc = load_scenario("1a", overrides=(("vehicles.asc1.speed.mps", mps),))
        v = sc.vehicles[0]
        path = v.path.build()
        pts = path_polyline(sc, v)
        p0 = np.asarray(path.p(v.gamma0), float)
        # the far end lies ahead along the travel direction σ·∂p/∂γ, the near end 10 m of γ behind it
        far = pts[-1] if ahead_sign > 0 else pts[0]
        assert float(np.dot(far - p0, ahead_sign * np.asarray(path.dp(v.gamma0), float))) > 50.0
