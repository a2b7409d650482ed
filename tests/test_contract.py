"""The failure contracts: failures name their cause, no orphan ever, bounded recorder memory, the
bad-input contract (docs/reliability.md holds the table of every case; ``contract_cases.py`` is
the one list both the table and these tests come from).

Independent answers: the bad-input contract is checked on what the process did (exit code, lines
on stderr, files and processes left), not on the message wording beyond the names it must carry;
the recorder's spilled metrics against the metric functions applied to plain rows read back from
the files it wrote; the failure reasons against the fault the test itself injected.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import multiprocessing
import os
import random
import re
import signal
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from contract_cases import BAD_INPUTS, FAULTS, GOOD, BadInput, render_table
from procs import alive, catches_sigterm, fleet_cmd, processes_mentioning, wait_for

from fleet import cli
from fleet.bus.messages import ChannelEvents, Control, Finished, PacketFate, Telemetry, Truth, VehicleTruth
from fleet.run import launcher
from fleet.run.launcher import Fleet, RunFolderError, claim_run_folder
from fleet.run.metrics import (
    estimation_metrics,
    formation_metrics,
    mission_verdict,
    percentile,
    vehicle_metrics,
)
from fleet.run.recorder import RunRecorder, link_metrics
from fleet.scenario.config import load_scenario

pytestmark = pytest.mark.timeout(300)
ROOT = Path(__file__).resolve().parents[1]


# ---- the bad-input contract ---------------------------------------------------------------------


def _prepare(case: BadInput, root: Path) -> list[str]:
    for name, data in case.files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)
    for d in case.dirs:
        (root / d).mkdir()
    for name, target in case.links.items():
        (root / name).symlink_to(target)
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c.id for c in BAD_INPUTS])
def test_bad_input_exits_2_with_one_line_and_nothing_written(case, tmp_path, monkeypatch, capsys):
    before = _prepare(case, tmp_path)
    monkeypatch.chdir(tmp_path)
    try:
        rc = cli.main(list(case.args))
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for text in case.where:
        assert text in lines[0], (text, lines[0])
    assert out == ""  # not even "running"
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before  # nothing written
    assert not processes_mentioning(str(tmp_path))  # nothing started


REAL_CLI = ("file-not-utf8", "opt-web-port", "opt-out-under-file", "plant-singular")


@pytest.mark.parametrize("case_id", REAL_CLI)
def test_bad_input_through_the_real_cli(case_id, tmp_path):
    case = next(c for c in BAD_INPUTS if c.id == case_id)
    before = _prepare(case, tmp_path)
    res = subprocess.run(fleet_cmd(*case.args), cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert all(t in res.stderr for t in case.where)
    assert res.stdout == ""
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before


def test_the_reliability_table_is_the_list_the_tests_run():
    doc = (ROOT / "docs" / "reliability.md").read_text(encoding="utf-8")
    assert render_table() in doc, "docs/reliability.md: paste the output of `python tests/contract_cases.py`"
    ids = [c.id for c in BAD_INPUTS] + [f.id for f in FAULTS]
    assert len(ids) == len(set(ids))
    for f in FAULTS:  # every fault row names a test that exists
        file, name = f.test.split("::")
        assert re.search(rf"^def {re.escape(name)}\(", (ROOT / "tests" / file).read_text(), re.M), f.test


def test_every_bundled_scenario_passes_the_new_checks():
    from fleet.scenario.config import bundled_names

    for name in bundled_names():
        load_scenario(name)


def test_the_physical_check_agrees_with_the_mass_matrix():
    """Whatever the overrides, a plant that passes has an invertible M (3.19) with a positive
    diagonal, and the world can build it (an independent answer: numpy's determinant)."""
    import numpy as np

    from fleet.model.vehicles import MARES, MEDUSA
    from fleet.scenario.config import check_physical
    from fleet.scenario.schema import FieldError
    from world.plant import mass_matrix

    rng = random.Random(12)
    for _ in range(400):
        base = rng.choice([MEDUSA, MARES])
        over = {k: rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(-2, 2) for k in
                rng.sample(["m", "Iz", "Xu_dot", "Yv_dot", "Nr_dot", "Nv_dot", "Yr_dot"], 3)}
        p = base.with_overrides(**over)
        m = mass_matrix(p)
        try:
            check_physical(p, given=set(over))
        except FieldError:
            continue
        assert min(np.diag(m)) > 0 and np.linalg.det(m) > 0


# ---- run folders: atomic --------------------------------------------------------------------------


def _claim(path: str, barrier, results) -> None:
    barrier.wait()
    try:
        claim_run_folder(Path(path))
        results.put("ok")
    except RunFolderError as exc:
        results.put(str(exc))


def test_of_many_claims_of_one_folder_at_once_exactly_one_wins(tmp_path):
    ctx = multiprocessing.get_context("fork")
    for i in range(5):
        path = tmp_path / f"run{i}"
        barrier, results = ctx.Barrier(6), ctx.Queue()
        procs = [ctx.Process(target=_claim, args=(str(path), barrier, results)) for _ in range(6)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(30)
        got = [results.get(timeout=5) for _ in procs]
        assert got.count("ok") == 1, got


def test_two_runs_into_one_folder_one_fails_with_exit_2(tmp_path):
    (tmp_path / "sc.toml").write_text(GOOD.replace("duration_s = 2.0", "duration_s = 6.0"))
    out = tmp_path / "run"
    first = subprocess.Popen(fleet_cmd("run", "sc.toml", "--out", str(out), "--no-rrd", "-q"), cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "scenario.toml").exists(), 60, "the first run's folder")
        second = subprocess.run(fleet_cmd("run", "sc.toml", "--out", str(out), "--no-rrd", "-q"), cwd=tmp_path,
                                capture_output=True, text=True, timeout=60)
        _, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert second.returncode == 2 and len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert "--out" in second.stderr and str(out) in second.stderr and second.stdout == ""
    assert first.returncode == 0, err
    assert json.loads((out / "metrics.json").read_text())["status"] == "completed"


def test_default_folders_of_runs_in_one_second_differ(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sc.toml").write_text(GOOD)
    sc = load_scenario("sc.toml")

    fixed = cli.datetime.datetime(2026, 1, 2, 3, 4, 5)

    class Frozen:  # both "runs" start in the same second
        @staticmethod
        def now():
            return fixed

    monkeypatch.setattr(cli.datetime, "datetime", Frozen)
    a, made_a = cli.claim_out(None, sc)  # no --out: the default folder
    b, made_b = cli.claim_out(None, sc)
    assert made_a and made_b and a != b
    assert b.name == a.name + "-2" and a.parent == b.parent == Path("runs")


# ---- the recorder: bounded memory, the same metrics -------------------------------------------------


def _synthetic_run(tmp_path: Path, seed: int = 5) -> tuple[RunRecorder, dict]:
    """Scenario 3a's three vehicles, fed random (seeded) messages in a shuffled order: telemetry
    with every metric key (NaN now and then, keys missing now and then), timers, packet fates."""
    sc = load_scenario("3a", duration_s=15.0)
    rng = random.Random(seed)
    rec = RunRecorder(sc, tmp_path / "run", run_id="r1", rrd=False)
    ids = list(sc.vehicle_ids)
    tpc = sc.time.ticks_per_control
    msgs = []
    for k in range(sc.ticks + 1):
        msgs.append(Truth(k=k, vehicles=tuple(VehicleTruth(
            vid=v, x_m=rng.gauss(30, 5), y_m=rng.gauss(0, 5), psi_rad=rng.uniform(-3, 3), u_mps=rng.random(),
            v_mps=0.01, r_radps=0.1, tau_u_n=1.0, tau_r_nm=0.0,
            clearance_m=rng.choice([math.inf, rng.uniform(-1, 5)])) for v in ids)))  # fmt: skip
    seq = 0
    for k in range(0, sc.ticks, tpc):
        for v in ids:
            vals = {key: rng.gauss(0, 1) for key in ("x_ref", "y_ref", "gamma", "u_d", "r_d", "x_hat", "y_hat",
                                                     "psi_hat", "x_meas", "y_meas", "psi_meas", "cx_hat", "cy_hat",
                                                     "vdot", "vdot_bound", "vdot_ref", "slack", "saturated", "xi",
                                                     "broadcast", "gamma_offset")}  # fmt: skip
            vals.update({f"info_age_{j}": rng.choice([rng.random(), math.inf]) for j in ids if j != v})
            for key in rng.sample(sorted(vals), 3):  # a NaN now and then
                if key not in ("x_ref", "y_ref"):
                    vals[key] = math.nan
            for key in rng.sample(["saturated", "slack", "vdot", "vdot_bound", "vdot_ref", "gamma_offset",
                                   "broadcast", "xi"], 2):  # keys a vehicle may leave out
                del vals[key]
            vals.update({"mpc_ms": rng.expovariate(0.1), "inner_ms": rng.random(), "shadow_du": rng.random(),
                         "shadow_status": float(rng.randint(0, 1))})
            msgs.append(Telemetry(k=k, vid=v, values=vals))
            for dst in ids:
                if dst != v:
                    fate = rng.choice(["delivered", "lost", "collision", "in_flight"])
                    msgs.append(ChannelEvents(k=k, fates=(PacketFate(
                        src=v, dst=dst, seq=seq, fate=fate, t_sent_s=k * sc.time.tick_s,
                        t_delivered_s=k * sc.time.tick_s + 0.3 if fate == "delivered" else math.nan,
                        delay_s=0.3 if fate == "delivered" else math.nan, detail=""),)))  # fmt: skip
            seq += 1
    tail = msgs[-40:]
    rng.shuffle(tail)  # late messages overtake each other
    for m in msgs[:-40] + tail:
        rec.handle(m)
    rec.handle(Control(kind="done", k=sc.ticks))
    for role, pid in [("world", "world"), ("channel", "channel"), *(("vehicle", v) for v in ids)]:
        rec.handle(Finished(role=role, pid=pid))
    return rec, rec.finalize(status="completed", reason="", wall_time_s=1.0)


def _plain_rows(path: Path) -> dict[str, list[dict]]:
    """trace.csv back as the recorder's old in-memory rows: per vehicle, the numeric cells of every
    row that has both the truth and the telemetry (e_pos is written exactly then)."""
    out: dict[str, list[dict]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            if r["e_pos"] == "":
                continue
            row = {k: (int(v) if k == "k" else float(v)) for k, v in r.items() if k != "vehicle" and v != ""}
            out.setdefault(r["vehicle"], []).append(row)
    return out


def _same(a, b) -> bool:
    """Equal, NaN equal to NaN (and to the None metrics.json writes for it)."""
    def nan(v):
        return v is None or (isinstance(v, float) and math.isnan(v))

    return a == b or (nan(a) and nan(b))


def test_spilled_metrics_equal_the_metrics_of_the_rows_read_back(tmp_path):
    rec, m = _synthetic_run(tmp_path)
    sc = rec.sc
    rows = _plain_rows(rec.out / "trace.csv")
    for v in sc.vehicles:
        vm, want = m["vehicles"][v.id], vehicle_metrics(rows[v.id])
        want.update(estimation_metrics(rows[v.id], sc.current.velocity_mps))
        ages = [r[k] for r in rows[v.id] for k in r if k.startswith("info_age_") and math.isfinite(r[k])]
        want["info_age_mean_s"] = float(np.mean(ages))
        for key, x in want.items():
            got = vm.get(key)
            assert _same(got, x), (v.id, key, got, x)
    with open(rec.out / "timing.csv", newline="") as f:
        timing = list(csv.DictReader(f))
    mpc = [float(r["value"]) for r in timing if r["vehicle"] == "auv1" and r["key"] == "mpc_ms"]
    auv1 = m["vehicles"]["auv1"]
    assert auv1["mpc_ms_p95"] == percentile(mpc, 95) and auv1["mpc_ms_max"] == max(mpc)
    with open(rec.out / "events.csv", newline="") as f:
        fates = [(r["src"], r["dst"], r["fate"], float(r["t_sent"]), int(r["seq"])) for r in csv.DictReader(f)]
    assert m["links"] == json.loads(json.dumps(link_metrics(fates)))
    assert m["messages_delivered"] == sum(1 for f in fates if f[2] == "delivered")
    verdict = mission_verdict(rows, gamma0={v.id: v.gamma0 for v in sc.vehicles},
                              assigned={vid: vm["assigned_progress_gamma"] for vid, vm in m["vehicles"].items()},
                              epsilon=sc.cooperation.epsilon, status="completed",
                              penetration_ticks={}, duration_s=sc.ticks * sc.time.tick_s,
                              control_step_s=sc.time.control_step_s, mission_s=sc.scenario.mission_s)
    assert m["verdict"] == verdict
    by_k: dict[int, dict[str, dict]] = {}
    for vid, vr in rows.items():
        for r in vr:
            by_k.setdefault(r["k"], {})[vid] = r
    ticks = []
    for k, per in sorted(by_k.items()):
        theta = [per[v]["gamma"] - (per[v].get("gamma_offset") or 0.0) for v in sc.vehicle_ids if "gamma" in per[v]]
        pos = [(per[v]["x"], per[v]["y"]) for v in sc.vehicle_ids]
        ticks.append((k * sc.time.tick_s, max(theta) - min(theta) if len(theta) == 3 else math.nan,
                      min(math.dist(a, b) for i, a in enumerate(pos) for b in pos[i + 1:]),
                      sum(per[v].get("broadcast") or 0.0 for v in sc.vehicle_ids)))
    for key, x in formation_metrics(ticks, m["sim_time_s"]).items():
        assert _same(m[key], x), key


def test_recorder_memory_does_not_hold_rows(tmp_path, monkeypatch):
    """What the recorder keeps per row in memory: nothing (the spill is on disk). tracemalloc's
    net allocation over a second, longer feed stays at the first one's (a dict per row was ~3.6 KB).
    The rows not yet flushed are bounded by ``FLUSH_BYTES`` (or a second); set small here so that the
    feeds, which take well under a second, flush by size and the bound is what is measured."""
    import tracemalloc

    monkeypatch.setattr("fleet.run.recorder.FLUSH_BYTES", 16 * 1024)

    def feed(n_ticks: int) -> int:
        sc = load_scenario("1a", duration_s=n_ticks * 0.05)
        rec = RunRecorder(sc, tmp_path / f"run{n_ticks}", run_id="r", rrd=False)
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        for k in range(n_ticks + 1):
            rec.handle(Truth(k=k, vehicles=(VehicleTruth(vid="asc1", x_m=0.1 * k, y_m=1.0, psi_rad=0.0, u_mps=1.0,
                                                         v_mps=0.0, r_radps=0.0, tau_u_n=0.0, tau_r_nm=0.0,
                                                         clearance_m=math.inf),)))  # fmt: skip
            if k % sc.time.ticks_per_control == 0 and k < n_ticks:
                rec.handle(Telemetry(k=k, vid="asc1", values={**{c: 0.5 for c in rec.names[9:45]},
                                                              "x_ref": 0.1 * k, "y_ref": 0.0, "mpc_ms": 1.0}))
        grown = tracemalloc.get_traced_memory()[0] - base
        tracemalloc.stop()
        rec.finalize(status="completed", reason="", wall_time_s=1.0)
        return grown

    small, large = feed(400), feed(4000)  # 100 and 1000 trace rows
    assert large - small < 100 * 900, (small, large)  # < 0.1 KB per extra row (lists of dicts: ~3.6 KB)


# ---- failures name their cause ------------------------------------------------------------------------


def _marker(role: str) -> bytes:
    return {"recorder": b"\0fleet.run.recorder\0", "channel": b"\0-m\0channel\0", "world": b"\0-m\0world\0"}.get(
        role, b"\0--id\0" + role.encode() + b"\0")


def _pid_of(out: Path, role: str) -> int:
    return wait_for(lambda: [p for p in processes_mentioning(str(out))
                             if _marker(role) in Path(f"/proc/{p}/cmdline").read_bytes()], 60, role)[0]


def _run_and_inject(tmp_path: Path, role: str, sig: int, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_cmd("run", *args, "--out", str(out), "--no-rrd", "-q"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        pid = _pid_of(out, role)
        wait_for(lambda: (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 2000, 90,
                 "the run to be under way")
        os.kill(pid, sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        with contextlib.suppress(ProcessLookupError, NameError):
            os.kill(pid, signal.SIGKILL)
    assert wait_for(lambda: not processes_mentioning(str(out)), 15, "no orphans") is True
    metrics = json.loads((out / "metrics.json").read_text())
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), metrics


def test_killed_recorder_is_the_reason(tmp_path):
    res, m = _run_and_inject(tmp_path, "recorder", signal.SIGKILL, "1b", "--controller", "flc", "--duration", "60")
    reason = m["launcher"]["reason"]
    assert res.returncode == 1
    assert reason.startswith("recorder was killed by SIGKILL"), reason
    assert "the world aborted at tick" in reason and f"fleet: run failed: {reason}" in res.stderr
    # how far the run got is the world's count (the recorder wrote no metrics): its abort's tick
    k = int(re.search(r"the world aborted at tick (\d+)", reason).group(1))
    assert k > 0 and m["ticks"] == k and m["sim_time_s"] == pytest.approx(k * 0.05)


@pytest.mark.full
def test_killed_channel_is_the_reason(tmp_path):
    res, m = _run_and_inject(tmp_path, "channel", signal.SIGKILL, "1b", "--controller", "flc", "--duration", "60")
    assert res.returncode == 1
    assert m["launcher"]["reason"].startswith("channel was killed by SIGKILL"), m["launcher"]["reason"]
    assert m["status"] == "aborted"


@pytest.mark.slow  # the world declares a paused process lost after Zenoh's lease (10 s): ~30 s in all
def test_paused_vehicle_is_the_reason(tmp_path):
    # in abort mode (the default "continue" holds the paused vehicle's plant and goes on)
    res, m = _run_and_inject(tmp_path, "auv2", signal.SIGSTOP, "3a", "--controller", "flc", "--duration", "120",
                             "--set", 'faults.on_vehicle_loss="abort"')
    reason = m["launcher"]["reason"]
    assert res.returncode == 1
    assert reason.startswith("vehicle-auv2 stopped responding: the world lost it at tick"), reason
    assert "stopped (SIGSTOP)" in reason


def test_nan_plant_names_vehicle_and_tick(tmp_path):
    """X_|u|u = −10⁷ is physical (dissipative) but RK4 at 10 ms is unstable for it: the state blows
    up to NaN within a few ticks. The world names the vehicle and the first tick with a bad state."""
    out = tmp_path / "run"
    res = subprocess.run(fleet_cmd("run", "1b", "--duration", "5", "--no-rrd", "-q", "--out",
                                   str(out), "--set", "vehicles.asc1.plant_overrides={Xuu=-1e7}"),
                         capture_output=True, text=True, timeout=120)
    m = json.loads((out / "metrics.json").read_text())
    reason = m["launcher"]["reason"]
    assert res.returncode == 1
    got = re.match(r"world at tick (\d+): non-finite plant state of vehicle asc1 at tick (\d+) \(", reason)
    assert got and got.group(1) == got.group(2), reason
    k = int(got.group(1))
    # independent: the states the world published before tick K are finite, and the trace (control
    # ticks with the truth and the telemetry) ends at the last control tick before K
    with open(out / "trace.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    sc = load_scenario(str(out / "scenario.toml"))
    tpc = sc.time.ticks_per_control
    assert rows and all(math.isfinite(float(r["x"])) and math.isfinite(float(r["u"])) for r in rows)
    assert int(rows[-1]["k"]) == (k - 1) // tpc * tpc


class _FakeChild(Fleet):
    """A fleet whose ``role`` process is a real process that exits with code 3 at once."""

    def __init__(self, *a, role: str, **kw) -> None:
        super().__init__(*a, **kw)
        self.role = role

    def _spawn(self, name, args):
        if name == self.role:
            args = ["-c", "import sys; print('error: injected start-up failure', file=sys.stderr); sys.exit(3)"]
        return super()._spawn(name, args)


def test_world_dying_at_start_up_is_reported_at_once(tmp_path):
    (tmp_path / "sc.toml").write_text(GOOD)
    res = _FakeChild(load_scenario(str(tmp_path / "sc.toml")), tmp_path / "run", role="world").run()
    assert res.exit_code == 1
    assert res.reason.startswith("world exited with code 3 during start-up: error: injected start-up failure")


@pytest.mark.full
def test_vehicle_dying_at_start_up_is_reported_at_once(tmp_path):
    (tmp_path / "sc.toml").write_text(GOOD)
    res = _FakeChild(load_scenario(str(tmp_path / "sc.toml")), tmp_path / "run", role="vehicle-asc1",
                     rrd=False).run()
    assert res.exit_code == 1
    # at once: the launcher stopped the world before its start timeout ran out
    assert "never appeared" not in (tmp_path / "run" / "logs" / "world.log").read_text(), res.reason
    assert res.reason.startswith("vehicle-asc1 exited with code 3: error: injected start-up failure"), res.reason
    assert not processes_mentioning(str(tmp_path / "run"))


def test_first_failure_prefers_a_cause_to_its_consequences(tmp_path):
    """The rules of first_failure on recorded exits (no processes): a channel exit 1 after the
    world's abort is a consequence; the recorder's SIGKILL before it is the cause."""

    class P:
        def __init__(self, rc):
            self.returncode, self.pid = rc, 0

    def child(name, rc, t, log=""):
        path = tmp_path / f"{name}.log"
        path.write_text(log)
        return launcher.Child(name, P(rc), path, exit_t=t)

    world = child("world", 1, 5.0, "world: run aborted at tick 41: recorder recorder disappeared (process lost)\n")
    kids = [world, child("channel", 1, 1.0), child("recorder", -9, 2.0), child("vehicle-a", 1, 1.5)]
    reason = launcher.first_failure(kids, world)
    assert reason.startswith("recorder was killed by SIGKILL") and "tick 41" in reason
    tb = child("vehicle-b", 1, 3.0, "Traceback (most recent call last):\nValueError: boom\n")
    assert launcher.first_failure([*kids[:2], tb, world], world).startswith("vehicle-b exited with code 1: ValueError")
    # Ctrl-C before any of it: the user's stop is the reason; the exits it caused are consequences
    stopped = launcher.first_failure(kids, world, signalled={c.name: 0.5 for c in kids}, stop_t=0.5,
                                     stop_reason="interrupted (SIGINT)")
    assert stopped == "interrupted (SIGINT)"


def test_first_failure_tells_an_ending_process_from_a_stalled_one(tmp_path):
    """Recorded exits and snapshots (no processes): a recorder the world lost while it was still
    writing metrics.json after a full disk (alive then, exit 5 later) is named by its own words;
    the same recorder exiting 1 after the launcher's SIGTERM stopped responding. A vehicle that
    lost the world after the world's abort line says nothing of the world; before it, it does."""

    class P:
        def __init__(self, rc):
            self.returncode, self.pid = rc, 0

    def child(name, rc, t, log=""):
        path = tmp_path / f"{name}-{rc}.log"  # the recorder twice: a log each
        path.write_text(log)
        return launcher.Child(name, P(rc), path, exit_t=t)

    world = child("world", 1, 5.0, "world: run aborted at tick 630: recorder recorder disappeared (process lost)\n")
    full = child("recorder", 5, 7.0, "recorder: No space left on device (RUN/trace.csv)\n")
    vehicle = child("vehicle-a", 4, 6.0)
    at_abort = launcher.Snapshot(4.9, "world-abort", "world", {"recorder": "alive but silent", "vehicle-a": "alive"})
    reason = launcher.first_failure([world, full, vehicle], world, snapshots=[at_abort])
    assert reason.startswith("recorder: No space left on device (RUN/trace.csv)"), reason
    assert reason.endswith("the world aborted at tick 630: recorder recorder disappeared (process lost)")
    paused = child("recorder", 1, 7.0)  # continued and ended by the launcher: a consequence of its stall
    reason = launcher.first_failure([world, paused, vehicle], world, snapshots=[at_abort],
                                    signalled={"recorder": 6.5})
    assert reason.startswith("recorder stopped responding: the world lost it at tick 630 (alive but silent;"), reason
    lost_after = launcher.Snapshot(5.0, "world-lost", "vehicle-a", {"world": "alive but silent"})
    reason = launcher.first_failure([world, full, vehicle], world, snapshots=[at_abort, lost_after])
    assert reason.startswith("recorder: No space left on device"), reason
    lost_before = launcher.Snapshot(4.0, "world-lost", "vehicle-a", {"world": "stopped (SIGSTOP)"})
    reason = launcher.first_failure([world, full, vehicle], world, snapshots=[lost_before, at_abort])
    assert reason.startswith("world stopped responding: vehicle-a lost it (stopped (SIGSTOP);"), reason


def test_the_pump_drains_another_pipe_before_a_watch_judges(tmp_path):
    """Two pipes written in causal order (A, then B) but B's line handled first: the watch on B's
    line that drains A's pipe first sees A's line, whatever order the selector gives."""
    from fleet.run.logtail import LogPump, LogTail

    seen: list[str] = []
    a = LogTail(tmp_path / "a.log", watch={"A aborted": lambda line: seen.append(line)})
    pump = LogPump()
    holder: dict[str, LogTail] = {}

    def on_b(line: str) -> None:
        pump.drain(holder["a"])
        seen.append(line)

    b = LogTail(tmp_path / "b.log", watch={"lost A": on_b})
    holder["a"] = a
    wa, wb = pump.pipe(a), pump.pipe(b)
    try:
        wait_for(lambda: len(pump._sel.get_map()) == 3, 10, "both pipes registered")
        with pump._lock:  # hold the pump between the two writes: both pipes readable in one select
            os.write(wa, b"A aborted\n")
            os.write(wb, b"B lost A\n")
        wait_for(lambda: len(seen) == 2, 10, "both lines")
    finally:
        os.close(wa)
        os.close(wb)
        pump.close()
    assert seen == ["A aborted", "B lost A"]


# ---- no orphan, ever ------------------------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.full
def test_no_orphan_when_the_launcher_is_killed_mid_solve(tmp_path):
    """A vehicle far off its path with no solve cap and the plain quadratic cost stays in its first
    fatrop solve (tests/test_solve_bounds.py); the launcher is then killed with SIGKILL: every
    child must go with it (PR_SET_PDEATHSIG = SIGKILL), not burn CPU under PID 1."""
    out = tmp_path / "stuck"
    proc = subprocess.Popen(fleet_cmd("run", "1b", "--duration", "60", "--out", str(out), "--no-rrd",
                                      "--set", "vehicles.asc1.start=[1e4, 35.0, 0.0]",
                                      "--set", "vehicles.asc1.mpc.error_bound_m=0",
                                      "--set", "vehicles.asc1.mpc.solve_cap_ms=0", "--solver", "fatrop"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        pid = _pid_of(out, "asc1")
        children = processes_mentioning(str(out))
        assert len(children) >= 4  # world, recorder, channel, vehicle

        def stuck() -> bool:  # as tests/test_solve_bounds.py: the trace stops, the vehicle burns CPU
            size = lambda: (out / "trace.csv").stat().st_size if (out / "trace.csv").exists() else -1  # noqa: E731
            n0, c0 = size(), _cpu_s(pid)
            time.sleep(1.0)
            n1, c1 = size(), _cpu_s(pid)
            return n1 == n0 and c1 - c0 > 0.2 and (n1 > 0 or c1 > 12.0)

        wait_for(stuck, 120, "the vehicle to be stuck in a solve")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert wait_for(lambda: not any(alive(p) for p in children), 5, "every child to die") is True
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in processes_mentioning(str(out)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)


def test_streamed_disagreement_equals_the_dict_of_every_tick():
    """metrics.disagreement merges rows in tick order; a dict of every tick (its fallback, the old
    code) is the independent answer, on random rows with gaps, offsets and duplicate ticks."""
    from fleet.run import metrics

    def by_dict(rows):
        by_k, t_of = {}, {}
        for vrows in rows.values():
            for r in vrows:
                if "gamma" in r:
                    by_k.setdefault(int(r["k"]), []).append(r["gamma"] - (r.get("gamma_offset") or 0.0))
                    t_of[int(r["k"])] = r["t"]
        return [(t_of[k], max(th) - min(th)) for k, th in sorted(by_k.items()) if len(th) == len(rows)]

    rng = random.Random(3)
    for trial in range(200):
        rows = {}
        for v in range(rng.randint(1, 4)):
            ks = sorted(rng.sample(range(60), rng.randint(0, 50)) + ([7, 7] if trial % 7 == 0 else []))
            if trial % 5 == 0:
                rng.shuffle(ks)  # out of order: the fallback
            rows[f"v{v}"] = [{"k": k, "t": k * 0.1, **({"gamma": rng.random()} if rng.random() > 0.1 else {}),
                              **({"gamma_offset": rng.random()} if rng.random() > 0.5 else {})} for k in ks]
        assert metrics.disagreement(rows) == by_dict(rows)


# ---- the fork server: supervised like every child -------------------------------------------------------


@pytest.mark.full
def test_killed_fork_server_is_the_reason(tmp_path):
    """kill -9 of the vehicles' parent: every vehicle dies with it (PDEATHSIG); its death is the
    run's failure, named with its status, and the verdict fails on the empty fleet."""
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "60", "--out", str(out),
                                      "--no-rrd", "-q"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        server = wait_for(lambda: [p for p in processes_mentioning(str(out))
                                   if b"\0fleet.run.forkserver\0" in Path(f"/proc/{p}/cmdline").read_bytes()], 60,
                          "the fork server")[0]
        wait_for(lambda: (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 4000, 90,
                 "the run to be under way")
        os.kill(server, signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    m = json.loads((out / "metrics.json").read_text())
    assert proc.returncode == 1, err
    assert m["launcher"]["reason"].startswith("forkserver was killed by SIGKILL"), m["launcher"]["reason"]
    assert m["launcher"]["processes"]["forkserver"] == -9
    assert not m["verdict"]["ok"]
    assert wait_for(lambda: not processes_mentioning(str(out)), 15, "no orphans") is True


# ---- a full disk: named, nothing torn (a real tmpfs as root; tests/test_storage.py: the wrapper) ---------


@contextlib.contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of ``size`` mounted at ``path`` (root only: CI runs as root; tests/test_storage.py
    checks the same contract through a fault-injecting wrapper for any user)."""
    if os.geteuid() != 0:
        pytest.skip("a tmpfs needs root (tests/test_storage.py covers this contract through a wrapper)")
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _whole_rows(out: Path, metrics: dict) -> None:
    """Every CSV ends with a complete row, each row has the header's cells, and there are as many
    as metrics.json says the recorder wrote (when it could write metrics.json)."""
    for name in ("trace.csv", "timing.csv", "events.csv"):
        data = (out / name).read_bytes()
        assert data.endswith(b"\n"), name
        rows = list(csv.reader(io.StringIO(data.decode())))
        assert rows and all(len(r) == len(rows[0]) for r in rows), name
        if "files" in metrics:
            assert len(rows) - 1 == metrics["files"][name]["rows"], name


@pytest.fixture(scope="module")
def full_disk(tmp_path_factory):
    """``fleet run 3a --duration 60`` into a 500 KiB tmpfs: the recorder runs out of room mid-run."""
    disk = tmp_path_factory.mktemp("full") / "disk"
    with small_disk(disk, "500k"):
        out = disk / "run"
        res = subprocess.run(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "60", "--out", str(out),
                                       "--no-rrd"), capture_output=True, text=True, timeout=300)
        yield out, res


def test_a_full_disk_is_named_and_tears_no_row(full_disk):
    out, res = full_disk
    m = json.loads((out / "metrics.json").read_text())
    reason = m["launcher"]["reason"]
    assert res.returncode == 1, res.stderr
    assert re.match(rf"recorder: No space left on device \({re.escape(str(out))}/(trace|timing|events)\.csv\)",
                    reason), reason
    assert m["status"] == "failed" and m["reason"].startswith("recorder: No space left on device (")
    assert f"fleet: run failed: {reason}" in res.stderr and "Traceback" not in res.stderr + res.stdout
    assert "recorder: No space left on device" in (out / "logs" / "recorder.log").read_text()
    _whole_rows(out, m)
    assert 0 < m["files"]["trace.csv"]["rows"] < 3 * 300  # part of the run, every row it has whole


@pytest.mark.full
def test_report_on_a_full_disk_is_one_line(full_disk):
    out, _ = full_disk
    res = subprocess.run(fleet_cmd("report", str(out)), capture_output=True, text=True, timeout=300)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "No space left on device" in lines[0] and str(out) in lines[0], res.stderr
    from fleet import api

    with warnings.catch_warnings():  # the folder itself reads whole: every row metrics.json counts, no warning
        warnings.simplefilter("error")
        run = api.load_run(out)
    assert len(run.trace) == json.loads((out / "metrics.json").read_text())["files"]["trace.csv"]["rows"] > 0


@pytest.mark.full
def test_a_disk_too_full_to_start_is_named_at_once(tmp_path):
    with small_disk(tmp_path / "disk", "120k") as disk:
        out = disk / "run"
        t0 = time.monotonic()
        res = subprocess.run(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "60", "--out", str(out),
                                       "--no-rrd", "-q"), capture_output=True, text=True, timeout=120)
        reason = res.stderr.strip().splitlines()[0]
        assert res.returncode == 1 and time.monotonic() - t0 < 60, res.stderr
        assert reason.startswith(f"fleet: run failed: recorder: No space left on device ({out}): "), reason
        for name in ("trace.csv", "timing.csv", "events.csv"):  # the headers all the same
            assert len((out / name).read_text().splitlines()) == 1


def test_a_disk_filled_under_the_run_still_names_the_recorder(tmp_path):
    """Something else fills the device while the run records (the recorder's room for the end
    gone, its log file refused): the reason still comes from the recorder's own words, which the
    launcher kept in memory, and every complete row stays."""
    with small_disk(tmp_path / "disk", "3m") as disk:
        out = disk / "run"
        proc = subprocess.Popen(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "120", "--out", str(out),
                                          "--no-rrd", "-q"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 20000, 120,
                     "the run to be under way")
            filler = disk / "filler"  # every byte the device has left
            with open(filler, "wb", buffering=0) as f, contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * 65536)
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        (disk / "filler").unlink()
        assert proc.returncode == 1, err
        line = err.strip().splitlines()[0]
        assert re.match(rf"fleet: run failed: recorder: No space left on device \({re.escape(str(out))}/\w+\.csv\)",
                        line), err
        assert "Traceback" not in err
        log = (out / "logs" / "recorder.log").read_text()
        # the log file kept the recorder's words, or the reason says it could not (the tail in memory had them)
        assert "recorder: No space left on device" in log or "incomplete: No space left on device" in line, (log, line)
        _whole_rows(out, {})


# ---- stalls: within the lease they cost nothing, beyond it the stalled process is named -------------------


def _stall_run(tmp_path: Path, name: str, role: str, pause_s: float | None, *extra: str):
    """``fleet run 3a`` (FLC, 30 s) with ``role`` paused (SIGSTOP) once rows flow, for ``pause_s``
    (None: until the launcher continues it); (result, metrics, trace bytes)."""
    out = tmp_path / name
    proc = subprocess.Popen(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "30", "--out", str(out),
                                      "--no-rrd", "-q", *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    pid = None
    try:
        if role:
            pid = _pid_of(out, role)
            wait_for(lambda: (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 20000, 90,
                     "the run to be under way")
            os.kill(pid, signal.SIGSTOP)
            if pause_s is not None:
                time.sleep(pause_s)  # the fault itself: a pause of this length (not a synchronisation)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        if pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    assert wait_for(lambda: not processes_mentioning(str(out)), 20, "no orphans") is True
    m = json.loads((out / "metrics.json").read_text())
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), m, (out / "trace.csv").read_bytes()


@pytest.mark.slow  # two 30 s runs of 3a, one with a 3 s pause
def test_a_recorder_paused_within_the_lease_costs_nothing(tmp_path):
    """3 s of SIGSTOP with a 5 s lease: the world waits for the recorder's acknowledgement (a window
    of ticks), nothing is lost, the run completes with the trace of an unpaused run, byte for byte."""
    lease = ("--set", "faults.lease_s=5.0")
    _, _, clean = _stall_run(tmp_path, "clean", "", None, *lease)
    res, m, paused = _stall_run(tmp_path, "paused", "recorder", 3.0, *lease)
    assert res.returncode == 0, res.stderr
    assert m["status"] == "completed" and m["reason"] == "" and m["files"]["trace.csv"]["rows"] == 3 * 150
    assert paused == clean


@pytest.mark.slow  # the lease, then the launcher's grace for the recorder (8 s) and the reap, each
@pytest.mark.parametrize("role", ["recorder", "channel", "world"])
def test_a_paused_process_beyond_the_lease_is_the_reason(tmp_path, role):
    """Paused (SIGSTOP) for longer than a 2 s lease: the reason names it with its state, whatever it
    does after the launcher continues it (a vehicle: tests test_paused_vehicle_is_the_reason)."""
    res, m, _ = _stall_run(tmp_path, role, role, None, "--set", "faults.lease_s=2.0")
    reason = m["launcher"]["reason"]
    assert res.returncode == 1, res.stderr
    if role == "world":
        assert re.match(r"world stopped responding: (vehicle-\w+|channel|recorder) lost it \(stopped \(SIGSTOP\)",
                        reason), reason
    else:
        assert reason.startswith(f"{role} stopped responding: the world lost it at tick "), reason
        assert "(stopped (SIGSTOP);" in reason, reason


# ---- Ctrl-C at any moment ------------------------------------------------------------------------------------

HEADERS = {"trace.csv": "t,k,vehicle,", "timing.csv": "t,k,vehicle,key,value", "events.csv": "t_sent,"}


def _interrupt(tmp_path: Path, when, sig: int = signal.SIGINT) -> tuple[subprocess.CompletedProcess, float, Path]:
    """``fleet run 3a`` interrupted by ``sig`` once ``when(out)`` holds (or ``when`` seconds after
    fleet's first line: before it, the interpreter's own start is no code of the project's);
    (its result, seconds from the signal to its exit, its folder)."""
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_cmd("run", "3a", "--controller", "flc", "--duration", "60", "--out", str(out),
                                      "--no-rrd", "-q"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if isinstance(when, float):
            wait_for(lambda: catches_sigterm(proc.pid), 60, "fleet's first line (its signal handlers)")
            time.sleep(when)  # the moment of the interrupt itself (not a synchronisation)
        else:
            wait_for(lambda: when(out), 120, "the moment")
        t0 = time.monotonic()
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), took, out


MOMENTS = {
    "at once": 0.0, "0.1 s": 0.1, "0.4 s": 0.4, "1 s": 1.0, "2 s": 2.0, "3 s": 3.0,
    "the folder claimed (before the world's port is open)": lambda out: (out / "scenario.toml").exists(),
    "the world started": lambda out: (out / "logs" / "world.log").exists(),
    "the recorder's headers": lambda out: (out / "trace.csv").exists(),
    "mid-run": lambda out: (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 20000,
}


@pytest.mark.parametrize("moment", list(MOMENTS))
def test_ctrl_c_at_any_moment_exits_130_within_3_s(tmp_path, moment):
    res, took, out = _interrupt(tmp_path, MOMENTS[moment])
    assert res.returncode == 130, res.stderr
    assert took < 3.0, took
    logs = "".join(p.read_text(errors="replace") for p in (out / "logs").glob("*.log")) if out.exists() else ""
    assert "Traceback" not in res.stderr + res.stdout + logs
    assert res.stderr.strip().splitlines()[-1].startswith("fleet: interrupted (SIGINT)"), res.stderr
    if not (out / "scenario.toml").exists():  # before anything: nothing written, and it says so
        assert "nothing was written" in res.stderr and not out.exists()
        return
    for name, head in HEADERS.items():  # at least the header of every CSV
        assert (out / name).read_text().startswith(head), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and m["reason"] == m["launcher"]["reason"] == "interrupted (SIGINT)", m
    assert m["launcher"]["exit_code"] == 130 and isinstance(m["ticks"], int)
    assert f"stopped at tick {m['ticks']} of 1200" in res.stderr or m["ticks"] == 0
    assert not processes_mentioning(str(out))


def test_sigterm_exits_143_and_says_so(tmp_path):
    res, took, out = _interrupt(tmp_path, MOMENTS["mid-run"], signal.SIGTERM)
    m = json.loads((out / "metrics.json").read_text())
    assert res.returncode == 143 and took < 3.0, (res.stderr, took)
    assert m["status"] == "interrupted" and m["reason"] == m["launcher"]["reason"] == "interrupted (SIGTERM)"
    assert m["verdict"]["failures"][0] == "run interrupted: interrupted (SIGTERM)"
    assert 0 < m["ticks"] < 1200 and res.stderr.startswith("fleet: interrupted (SIGTERM): stopped at tick")
    _whole_rows(out, m)


# ---- readers say what is missing -----------------------------------------------------------------------------


@pytest.mark.full
def test_readers_say_a_folder_is_cut_short(tmp_path):
    """A real run's folder, cut: the torn last row of trace.csv and a trace cut in half are said (and
    read as far as they are whole) by fleet report and load_run; a broken metrics.json is named."""
    from fleet import api
    from fleet.run.folder import RunFileError, RunFolderWarning

    out = tmp_path / "run"
    subprocess.run(fleet_cmd("run", "1b", "--controller", "flc", "--duration", "10", "--out", str(out), "--no-rrd",
                             "-q"), check=True, capture_output=True, timeout=120)
    trace = (out / "trace.csv").read_bytes()
    lines = trace.splitlines(keepends=True)
    (out / "trace.csv").write_bytes(b"".join(lines[:-1]) + lines[-1][:len(lines[-1]) // 2])  # torn last row
    with pytest.warns(RunFolderWarning, match=r"trace\.csv: its last row is cut short"):
        run = api.load_run(out)
    assert len(run.trace) == len(lines) - 2
    res = subprocess.run(fleet_cmd("report", str(out)), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "fleet: warning: " in res.stderr and "cut short" in res.stderr, res.stderr
    (out / "trace.csv").write_bytes(b"".join(lines[:len(lines) // 2]))  # cut in half, on a row
    with pytest.warns(RunFolderWarning, match=rf"{len(lines) // 2 - 1} rows, the recorder wrote {len(lines) - 1}"):
        half = api.load_run(out)  # (fleet report prints this warning as the one above: the same reader)
    assert len(half.trace) == len(lines) // 2 - 1
    (out / "metrics.json").write_text('{"status": "compl')
    with pytest.raises(RunFileError, match=r"metrics\.json: not JSON"):
        api.load_run(out)
