"""A solve never hangs (vehicle/control/mpc.py, docs/decisions.md "MPC ranking"): bad numbers never reach
the solver, the cost's position error is bounded so that a far-off vehicle is as well conditioned as
one at the bound, a solve past its CPU cap is abandoned (the FLC law is applied and counted), and a
vehicle process in a solve still dies on SIGTERM.

Pure-core tests first; then real fleets of processes (``fleet run``) far from the path. Independent
answers: the quadratic (4.32) the bounded cost must equal near the path, the pseudo-Huber's linear
asymptote, the trace's own fallback flags against the Finished counters."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from procs import alive, processes_mentioning, wait_for

from fleet.model.paths import Circle, SpeedProfile
from fleet.scenario.config import Controller
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.schema import FieldError
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC
from vehicle.control.runner import SolveStatus

pytestmark = pytest.mark.timeout(300)

U = InputSet()
GAINS = FLCGains(delta=-0.2)
TS = 0.2
CIRCLE = Circle(center=(0.0, 0.0), radius=30.0)
ONE_MPS = SpeedProfile(unit="mps", base=1.0)


def make(variant=Controller.LMPC, **cfg) -> MPC:
    return MPC(path=CIRCLE, speed=ONE_MPS, gains=GAINS, inputs=U, cfg=MPCConfig(**cfg), control_step_s=TS,
               variant=variant)  # fmt: skip


def inp(eta, gamma=0.0, v_r=0.0, current=(0.0, 0.0), u_c=0.0) -> OuterInput:
    return OuterInput(eta=np.asarray(eta, float), v_r=v_r, current=current, gamma=gamma, u_c=u_c)


# ---- pure core ------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [
    dict(eta=(math.nan, 35.0, 0.0)), dict(eta=(35.0, math.inf, 0.0)), dict(eta=(35.0, 35.0, 0.0), v_r=math.nan),
    dict(eta=(35.0, 35.0, 0.0), current=(0.0, -math.inf)), dict(eta=(35.0, 35.0, 0.0), gamma=math.nan),
    dict(eta=(35.0, 35.0, 0.0), u_c=math.inf),
], ids=["x", "y", "v_r", "current", "gamma", "u_c"])  # fmt: skip
def test_non_finite_inputs_never_reach_the_solver(bad):
    mpc = make()
    mpc.step(inp((35.0, 35.0, 0.0)))  # a good step first: a warm start exists
    calls = []
    solve = mpc.solver.solve
    mpc.solver.solve = lambda *a, **k: calls.append(1) or solve(*a, **k)
    out = mpc.step(inp(**bad))
    assert calls == []
    assert out.telemetry["solver_status"] == SolveStatus.BAD_INPUT and out.telemetry["fallback"] == 1.0
    assert mpc.fallbacks == 1
    assert (out.u_d, out.r_d) == (U.u_min, 0.0)  # stop: finite, inside U
    assert mpc.step(inp((35.0, 35.0, 0.0))).telemetry["solver_status"] == SolveStatus.SUCCESS  # and on it goes


def test_bounded_position_cost_is_the_quadratic_near_the_path_and_linear_far_off():
    D = 250.0
    mpc = make(error_bound_m=D)
    quad = make(error_bound_m=0.0)
    px, py = (float(v) for v in CIRCLE.p(0.0))
    psi_ref = math.pi / 2  # the tangent at γ = 0: the heading term is 0
    sigma = np.zeros(0)

    def cost(m, e):
        return float(m.ocp.state_cost([px + e, py, psi_ref, 0.0], sigma))

    for e in (0.1, 5.0, 30.0, D / 8):
        assert cost(quad, e) == pytest.approx(2.0 * e * e, rel=1e-12)  # q_x e², (4.32)
        assert cost(mpc, e) == pytest.approx(cost(quad, e), rel=0.004)
    for e in (1e4, 1e6, 1e9):  # 2 q D² (√(1 + e²/D²) − 1) → 2 q D e: the slope of the quadratic at e = D
        assert cost(mpc, e) / e == pytest.approx(2.0 * 2.0 * D, rel=0.03)


@pytest.mark.parametrize("variant", [Controller.MPC, Controller.LMPC])
@pytest.mark.parametrize("far", [1e4, 1e6])
def test_far_off_vehicle_gets_finite_commands_every_step(variant, far):
    mpc = make(variant)
    z, g = np.array([far, 35.0, 0.0]), 0.0
    statuses = []
    for _ in range(80):  # 16 s: about 6 s to turn round at r_max, then home at u_max
        out = mpc.step(inp(z, g))
        statuses.append(out.telemetry["solver_status"])
        assert math.isfinite(out.u_d) and math.isfinite(out.r_d) and U.contains(out.u_d, out.r_d)
        z = z + TS * np.array([out.u_d * math.cos(z[2]), out.u_d * math.sin(z[2]), out.r_d])
        g += TS / 30.0
    assert SolveStatus.CAPPED not in statuses  # the bounded cost is what keeps the solver returning
    assert statuses.count(SolveStatus.SUCCESS) >= 75
    assert math.hypot(*z[:2]) < math.hypot(far, 35.0) - 10.0  # it heads home


def test_bad_bounds_are_rejected():
    for kwargs, key in ((dict(error_bound_m=-1.0), "error_bound_m"), (dict(error_bound_m=math.nan), "error_bound_m"),
                        (dict(solve_cap_ms=-1.0), "solve_cap_ms"), (dict(solve_cap_ms=math.inf), "solve_cap_ms")):
        with pytest.raises(FieldError) as exc:
            MPCConfig(**kwargs).validate()
        assert exc.value.key == key


# ---- real fleets ----------------------------------------------------------------------------------


def fleet_run(out: Path, *sets: str, duration: float = 5.0, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """1b solved by fatrop (these runs are about an NLP solve that does not return; the RTI's is bounded)."""
    args = [sys.executable, "-m", "fleet.cli", "run", "1b", "--duration", str(duration), "--out", str(out),
            "--no-rrd", "--solver", "fatrop"]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout)


def trace_fallbacks(out: Path) -> tuple[int, list[float]]:
    with open(out / "trace.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["fallback"] not in ("", None)]
    return sum(1 for r in rows if float(r["fallback"]) > 0.5), [float(r["solver_status"]) for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("far", ["1e4", "1e6"])
def test_far_off_fleet_run_completes_with_its_fallbacks_counted(tmp_path, far):
    out = tmp_path / f"far-{far}"
    res = fleet_run(out, f"vehicles.asc1.start=[{far}, 35.0, 0.0]")
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed"
    v = m["vehicles"]["asc1"]
    n_fb, statuses = trace_fallbacks(out)
    assert v["fallbacks"] == n_fb  # the counter is the trace's own count of FLC-law steps
    assert SolveStatus.CAPPED not in statuses


@pytest.mark.slow
def test_capped_solve_falls_back_and_the_run_goes_on(tmp_path):
    # the thesis's unbounded quadratic cost at 1e4 m: fatrop does not return
    # (docs/decisions.md#a-bounded-position-cost); the cap ends it
    out = tmp_path / "capped"
    res = fleet_run(out, "vehicles.asc1.start=[1e4, 35.0, 0.0]", "vehicles.asc1.mpc.error_bound_m=0",
                    "vehicles.asc1.mpc.solve_cap_ms=300")
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed"
    n_fb, statuses = trace_fallbacks(out)
    assert m["vehicles"]["asc1"]["fallbacks"] == n_fb > 0
    assert SolveStatus.CAPPED in statuses


def vehicle_cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.full
def test_vehicle_in_a_never_ending_solve_dies_on_sigterm(tmp_path):
    out = tmp_path / "stuck"
    args = [sys.executable, "-m", "fleet.cli", "run", "1b", "--duration", "60", "--out", str(out), "--no-rrd",
            "--set", "vehicles.asc1.start=[1e4, 35.0, 0.0]", "--set", "vehicles.asc1.mpc.error_bound_m=0",
            "--set", "vehicles.asc1.mpc.solve_cap_ms=0", "--solver", "fatrop",
            "--set", 'faults.on_vehicle_loss="abort"']  # fmt: skip (the default "continue" would hold it and go on)
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        marker = b"\0-m\0vehicle\0"
        pid = wait_for(lambda: [p for p in processes_mentioning(str(out))
                                if marker in Path(f"/proc/{p}/cmdline").read_bytes()], 60, "the vehicle")[0]

        def stuck() -> bool:  # the trace stops growing while the vehicle burns CPU: it is in the solve
            # (past its start-up, ~3 s of CPU: the trace may still be empty if the very first solve hangs)
            n0, c0 = (out / "trace.csv").stat().st_size if (out / "trace.csv").exists() else -1, vehicle_cpu_s(pid)
            time.sleep(1.0)
            n1 = (out / "trace.csv").stat().st_size if (out / "trace.csv").exists() else -1
            c1 = vehicle_cpu_s(pid)
            return n1 == n0 and c1 - c0 > 0.2 and (n1 > 0 or c1 > 12.0)

        wait_for(stuck, 90, "the vehicle to be stuck in a solve")
        t0 = time.monotonic()
        os.kill(pid, signal.SIGTERM)
        wait_for(lambda: not alive(pid), 5, "the vehicle to die")
        assert time.monotonic() - t0 < 2.0
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1  # the launcher reports the lost vehicle and ends the run
    assert wait_for(lambda: not processes_mentioning(str(out)), 10, "no orphans") is True
