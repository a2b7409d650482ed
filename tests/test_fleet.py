"""Integration: the real fleet — world, channel, vehicle(s), recorder — as OS processes over Zenoh."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from procs import decoy_folder, entry_point, installed_fleet, processes_mentioning, wait_for

from fleet.bus.session import zenoh_config
from fleet.run import hints

pytestmark = pytest.mark.timeout(180)

NEAR_CIRCLE = """
[scenario]
name = "near-circle"
description = "test: a Medusa starting close to a circle"
duration_s = {duration}
seed = {seed}

[[vehicles]]
id = "asc1"
model = "medusa"
start = [33.0, -2.0, 1.4]
start_speed_mps = 0.5
[vehicles.path]
type = "circle"
center = [0.0, 0.0]
radius = 30.0
[vehicles.speed]
mps = 1.0
[vehicles.flc]
delta_m = -0.2
[vehicles.sensors]
sigma2_x_m2 = {noise}
sigma2_y_m2 = {noise}
"""


# two vehicles in consensus: every process then subscribes to its keys, the channel's TxBatch and the
# vehicles' RxBatch included (a run without modems has neither: Scenario.acoustic)
TWO_ON_CIRCLES = """
[scenario]
name = "two-near-circles"
description = "test: two Medusas close to concentric circles, consensus on γ"
duration_s = {duration}
seed = 1

[cooperation]
enabled = true

[defaults.vehicle]
model = "medusa"
start_speed_mps = 0.5
flc = {{ delta_m = -0.2 }}
speed = {{ mps = 1.0 }}

[[vehicles]]
id = "asc1"
start = [33.0, -2.0, 1.4]
path = {{ type = "circle", center = [0.0, 0.0], radius = 30.0 }}

[[vehicles]]
id = "asc2"
start = [43.0, -2.0, 1.4]
path = {{ type = "circle", center = [0.0, 0.0], radius = 40.0 }}
"""


def fleet(*args: str, timeout: float = 150.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def scenario(tmp_path: Path, *, duration: float = 20.0, seed: int = 1, noise: float = 0.0) -> str:
    p = tmp_path / f"near-{duration}-{seed}-{noise}.toml"
    p.write_text(NEAR_CIRCLE.format(duration=duration, seed=seed, noise=noise))
    return str(p)


@pytest.mark.parametrize("controller", ["flc", "lmpc"])
def test_short_run_converges_and_writes_every_file(tmp_path, controller):
    out = tmp_path / "run"
    res = fleet("run", scenario(tmp_path), "--out", str(out), "--controller", controller)
    assert res.returncode == 0, res.stderr
    for name in ("scenario.toml", "trace.csv", "events.csv", "metrics.json", "run.rrd", "timing.csv"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed"
    assert m["ticks"] == 400 and m["sim_time_s"] == pytest.approx(20.0)
    # launch → tick 0: within the run, before the 400 ticks that followed it
    assert 0.0 < m["startup_s"] == m["launcher"]["startup_s"] < m["launcher"]["wall_time_s"] - m["lockstep_wall_s"]
    v = m["vehicles"]["asc1"]
    assert v["controller"] == controller
    assert v["samples"] == 100  # one row per outer-loop step (20 s / 0.2 s)
    assert v["cross_track_error_final_m"] < 0.2
    assert v["converge_time_s"] < 15.0
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) == 101 and rows[0].startswith("t,k,vehicle,x,y,psi,u,v,r,gamma,x_ref,y_ref,u_d,r_d,tau_u,tau_r")
    assert m["malformed_messages"] == 0
    assert not processes_mentioning(str(out))
    # the mission verdict: on its path, its target at full speed, nothing to agree on alone
    assert m["verdict"] == {"ok": True, "failures": []}
    assert v["progress_ratio"] == pytest.approx(1.0, abs=1e-9)  # alone, the target runs at ū_r exactly
    # through a pipe: a progress line every 10 %, then the ending, the verdict on the last line
    lines = res.stdout.splitlines()
    marks = [ln.split("%")[0].strip() for ln in lines if re.match(r"^ +\d+ % [\d.]+/20 s simulated, ", ln)]
    assert marks == [str(10 * k) for k in range(1, 11)], res.stdout
    assert "\r" not in res.stdout
    assert any(ln.startswith("  asc1 (") and "on its path (cross-track < 0.5 m) from" in ln for ln in lines)
    files = next(ln for ln in lines if ln.startswith("  files: "))
    assert all(name in files for name in ("trace.csv", "metrics.json", "events.csv", "run.rrd", "logs/"))
    fleet_cmd = hints.fleet_command()  # the fleet this interpreter runs, as typed from here (test_hints.py)
    assert f"  next: {fleet_cmd} report {out}   {fleet_cmd} view {out}" in lines
    assert lines[-1] == "verdict: ok"
    assert "None" not in res.stdout


def test_determinism_same_seed_same_bytes(tmp_path):
    """Two runs with the same scenario and seed: byte-identical trace; another seed differs."""
    sc = scenario(tmp_path, duration=8.0, noise=0.1)
    traces = []
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        res = fleet("run", sc, "--seed", seed, "--out", str(tmp_path / name), "--no-rrd")
        assert res.returncode == 0, res.stderr
        traces.append((tmp_path / name / "trace.csv").read_bytes())
    assert traces[0] == traces[1]
    assert traces[0] != traces[2]


def test_bad_input_exits_2_with_one_line_and_starts_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(NEAR_CIRCLE.format(duration=10.0, seed=1, noise=0.0).replace('model = "medusa"', 'model = "x"'))
    out = tmp_path / "never"
    res = fleet("run", str(bad), "--out", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml: vehicles[0].model: expected one of" in lines[0]
    assert "Traceback" not in res.stderr and not out.exists()
    res = fleet("run", scenario(tmp_path), "--set", "channel.loss_probability=2", "--out", str(out))
    assert res.returncode == 2 and "channel.loss_probability: must be within [0, 1]" in res.stderr
    res = fleet("run", "no-such-scenario")
    assert res.returncode == 2 and "not a bundled scenario" in res.stderr
    for duration in ("0", "0.02"):  # a run of no tick (tick_s = 0.05 s) is bad input
        res = fleet("run", scenario(tmp_path), "--duration", duration, "--out", str(out))
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert "scenario.duration_s: " in res.stderr and not out.exists() and res.stdout == ""


@pytest.mark.full
def test_killed_vehicle_ends_run_with_reason_and_no_orphans(tmp_path):
    """With faults.on_vehicle_loss = "abort" (the default "continue" survives it: tests/test_faults_fleet.py)."""
    out = tmp_path / "crash"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", scenario(tmp_path, duration=600.0),
                             "--out", str(out), "--realtime", "5", "--set", 'faults.on_vehicle_loss="abort"'],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "trace.csv").is_file() and len((out / "trace.csv").read_text().splitlines()) > 5,
                 60, "the run to start")
        marker = b"\0-m\0vehicle\0"
        vehicle = wait_for(lambda: [p for p in processes_mentioning(str(out))
                                    if marker in Path(f"/proc/{p}/cmdline").read_bytes()], 10, "the vehicle")
        os.kill(vehicle[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)  # the run is 120 s of wall: it must end on the kill
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    assert "vehicle" in err and "asc1" in err
    assert len([ln for ln in err.splitlines() if ln.startswith("fleet: run failed")]) == 1
    assert wait_for(lambda: not processes_mentioning(str(out)), 5, "no orphans") is True
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] in ("aborted", "failed") and m["launcher"]["exit_code"] == 1
    assert len((out / "trace.csv").read_text().splitlines()) > 5  # what was recorded is kept


def test_sigint_stops_the_fleet_cleanly(tmp_path):
    out = tmp_path / "int"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", scenario(tmp_path, duration=600.0),
                             "--out", str(out), "--realtime", "5"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "trace.csv").is_file() and len((out / "trace.csv").read_text().splitlines()) > 5,
                 60, "the run to start")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)  # the run is 120 s of wall: it must end on the signal
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in err and "SIGINT" in err  # 128 + SIGINT, named
    assert wait_for(lambda: not processes_mentioning(str(out)), 5, "no orphans") is True
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted"
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) > 5 and all(r.count(",") == rows[0].count(",") for r in rows)  # complete lines only


@pytest.mark.full
def test_malformed_messages_are_counted_and_dropped(tmp_path):
    out = tmp_path / "garbage"
    sc = tmp_path / "two.toml"
    sc.write_text(TWO_ON_CIRCLES.format(duration=10.0))
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", str(sc),
                             "--out", str(out), "--realtime", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        bus = wait_for(lambda: (out / "bus.json").is_file() and json.loads((out / "bus.json").read_text()),
                       30, "bus.json")
        wait_for(lambda: (out / "trace.csv").is_file() and len((out / "trace.csv").read_text().splitlines()) > 2,
                 60, "the run to start")
        base = f"cpf/{bus['run_id']}"
        # each role may put only on its own keys (docs/keys.md §Trust): garbage as asc1 and as the channel
        for role, keys in (("vehicle-asc1", ("vehicle/asc1/cmd", "vehicle/asc1/tx", "vehicle/asc1/telemetry")),
                           ("channel-channel", ("channel/rx/asc1",))):
            creds = json.loads((out / "credentials" / f"{role}.json").read_text())
            with zenoh.open(zenoh_config(listen=[], connect=[bus["endpoint"]], credentials=creds)) as s:
                time.sleep(0.3)  # the router's subscriptions reach this session
                for key in keys:
                    for payload in (b"\x00garbage", b"\x93\x01\x02\x03"):
                        s.put(f"{base}/{key}", payload)
                time.sleep(0.5)  # let the puts leave this short-lived session
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed"
    assert m["malformed_messages"] == 8  # world (cmd), channel (tx), recorder (telemetry), vehicle (rx): 2 each


@pytest.mark.full
def test_verdict_exit_codes_quiet_and_a_terminal(tmp_path):
    """Too short for the vehicle to reach its path (it starts 3 m off): the verdict fails. Without
    --strict the run exits 0 and says so on its last line; with --strict it exits 3; -q prints only
    the run folder and the verdict; on a terminal the progress is one line redrawn in place."""
    short = scenario(tmp_path, duration=3.0)
    res = fleet("run", short, "--out", str(tmp_path / "plain"), "--no-rrd")
    assert res.returncode == 0, res.stderr
    last = res.stdout.splitlines()[-1]
    assert last.startswith("verdict: FAIL — asc1: not on its path (cross-track up to "), res.stdout
    m = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    assert m["verdict"]["ok"] is False and m["verdict"]["failures"][0] in last
    assert "run.rrd" not in res.stdout and "fleet view" not in res.stdout  # --no-rrd: nothing to view

    res = fleet("run", short, "--out", str(tmp_path / "strict"), "--no-rrd", "--strict", "-q")
    assert res.returncode == 3, res.stderr
    assert res.stdout.splitlines() == [f"fleet: {tmp_path / 'strict'}", last]  # the essentials only
    assert res.stderr == ""

    import pty

    master, slave = pty.openpty()
    out = tmp_path / "tty"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", scenario(tmp_path, duration=20.0),
                             "--out", str(out), "--no-rrd", "--strict"], stdout=slave, stderr=subprocess.PIPE)
    os.close(slave)
    seen = b""
    try:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            seen += chunk
        proc.wait(timeout=120)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    text = seen.decode(errors="replace")
    assert proc.returncode == 0, proc.stderr.read()
    assert "\r  " in text and "s simulated," in text  # redrawn in place …
    assert "\n   10 %" not in text.replace("\r\n", "\n")  # … not a line every 10 %
    assert text.replace("\r\n", "\n").rstrip("\n").splitlines()[-1] == "verdict: ok"


def test_a_closed_pipe_ends_fleet_list_without_a_traceback():
    # `fleet list | head -1`: the reader has gone before fleet writes (its end of the pipe closed first)
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([sys.executable, "-m", "fleet.cli", "list"], stdout=w, stderr=subprocess.PIPE, text=True,
                           timeout=60)
    finally:
        os.close(w)
    assert p.returncode == 1 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr



def test_every_child_parses_back_what_the_local_placement_meant(tmp_path, monkeypatch):
    """The launch plan placed on this host, without starting it: each child's own parser (its
    entry point's ``parse_args``, not the launcher's rendering) gives back the session options the
    placement built — endpoints, its own credential file, the scenario — and the plan's options."""
    from fleet.run.launcher import Fleet, LocalPlacement, launch_plan
    from fleet.scenario.config import load_scenario

    monkeypatch.setenv("FLEET_FORKSERVER", "0")  # no fork server to start: nothing runs
    sc = load_scenario("3a")
    out = tmp_path / "run"
    out.mkdir()
    url = "rerun+http://127.0.0.1:9876/proxy"
    fleet = Fleet(sc, out, log_level="INFO", realtime=2.0, rrd=False, viewer_url=url, start_timeout_s=12.0)
    place = LocalPlacement(fleet, out / "scenario.toml")
    place.prepare()
    try:
        plan = launch_plan(sc, recorder_out=place.recorder_out, realtime=2.0, start_timeout_s=12.0, rrd=False,
                           viewer_url=url)
        assert [s.name for s in plan] == ["world", "recorder", "channel", *(f"vehicle-{v}" for v in sc.vehicle_ids)]
        confs = {}
        for spec in plan:
            opts = place.session(spec)
            conf = entry_point(spec.module).parse_args([*spec.args, *opts.argv()])
            assert conf.session == opts, spec.name
            assert (conf.session.run_id, conf.session.scenario, conf.session.log_level) == \
                (fleet.run_id, str(out / "scenario.toml"), "INFO")
            own = json.loads(Path(conf.session.credentials).read_text())  # its own file, none other
            assert own == {"dictionary_file": str(out / "credentials" / "users")} if spec.role == "world" \
                else own["user"] == f"{spec.role}/{spec.pid}"
            if spec.role == "channel":  # the listener's dictionary: of the roles that link to it
                assert own["dictionary_file"] == str(out / "credentials" / "channel-users")
            # direct links (the default): the world, the channel's listener, the recorder a client
            world, chan = f"tcp/127.0.0.1:{place.port}", place.listeners["channel"]
            assert conf.session.peer == (spec.role != "recorder"), spec.name
            assert (conf.session.listen, conf.session.connect) == {
                "world": ((world,), ()), "recorder": ((), (world,)), "channel": ((chan,), (world,)),
            }.get(spec.role, ((), (world, chan))), spec.name
            confs[spec.name] = conf
        w, r = confs["world"], confs["recorder"]
        assert (w.realtime, w.start_timeout_s) == (2.0, 12.0)
        assert (r.out, r.rrd, r.viewer_url) == (str(out), False, url)
        for vid in sc.vehicle_ids:
            v = confs[f"vehicle-{vid}"]
            assert (v.vid, v.rejoin) == (vid, False)
            again = next(s for s in plan if s.name == f"vehicle-{vid}").rejoining()
            conf = entry_point(again.module).parse_args([*again.args, *place.session(again).argv()])
            assert (again.name, conf.vid, conf.rejoin) == (f"vehicle-{vid}-rejoin", vid, True)
    finally:
        place.close()
    assert not (out / "credentials").exists()  # the run's secret goes with the placement


@pytest.mark.full
@pytest.mark.parametrize("forks", ["1", "0"], ids=["forked-vehicles", "exec-vehicles"])
def test_a_run_runs_the_installed_code_whatever_folder_it_starts_from(tmp_path, forks):
    """Started from a folder holding decoy world/, vehicle/, channel/ and fleet/ packages, a run
    completes with the fleet's own code: no child (fork server included) has the current folder
    on its module path."""
    decoys = decoy_folder(tmp_path / "decoys")
    out = tmp_path / "run"
    res = subprocess.run([*installed_fleet(), "run", "1b", "--duration", "2", "--out", str(out), "--no-rrd", "-q"],
                         cwd=decoys, env={**os.environ, "FLEET_FORKSERVER": forks}, capture_output=True, text=True,
                         timeout=150)
    logs = "".join(p.read_text(errors="replace") for p in sorted((out / "logs").glob("*.log")))
    assert "DECOY" not in res.stderr + logs, res.stderr + logs
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed" and m["ticks"] == 40, m.get("reason")
    forkserver = {"forkserver"} if forks == "1" else set()  # supervised like every child when it exists
    assert set(m["launcher"]["processes"]) == {"world", "recorder", "channel", "vehicle-asc1"} | forkserver
