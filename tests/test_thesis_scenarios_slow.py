"""The thesis's scenarios 1a–2b end to end, and its controller ranking (§6.2.1, §6.2.2), from real
fleets (marked slow: one ``fleet compare`` of FLC, MPC and L-MPC per scenario, shared by every test of
the scenario; ~3 min on 2 cores).

The shape the thesis reports (docs/model.md#what-the-thesis-reports) is checked on the metrics of the run
folders (compare.csv); the ranking from each run's trace.csv alone (recomputed here): the cross-track
settle time (the time after which the distance to the path stays below 0.5 m), the approach time (the
first time below 0.5 m), and the longest stretch in which the outer loop commands u_d < 0.05 m/s and
|r_d| < r_max/2 while the vehicle is more than 2 m from its path and no obstacle is within 10 m
(waiting for the target instead of heading for the path; turning in place at speed is allowed).
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

ON_PATH_M = 0.5  # docs/outputs.md: a vehicle counts as on the path below this cross-track distance
R_MAX = 0.5  # Table 6-2 (the bundled scenarios keep it)
CONTROLLERS = ("flc", "mpc", "lmpc")


def _f(v: str | None) -> float:
    return float(v) if v not in ("", None) else math.nan


def times(trace: Path) -> dict[str, float]:
    with open(trace) as f:
        rows = list(csv.DictReader(f))
    t = [_f(r["t"]) for r in rows]
    ct = [_f(r["cross_track"]) for r in rows]
    above = [i for i, e in enumerate(ct) if not e < ON_PATH_M]
    settle = t[0] if not above else (t[above[-1] + 1] if above[-1] + 1 < len(t) else math.inf)
    approach = next((ti for ti, e in zip(t, ct, strict=True) if e < ON_PATH_M), math.inf)
    idle, t0 = 0.0, None
    for r in rows:
        clear = _f(r["clearance"])
        waiting = (_f(r["u_d"]) < 0.05 and abs(_f(r["r_d"])) < R_MAX / 2 and _f(r["cross_track"]) > 2.0
                   and not clear < 10.0)  # fmt: skip
        t0 = (t0 if t0 is not None else _f(r["t"])) if waiting else None
        if t0 is not None:
            idle = max(idle, _f(r["t"]) - t0)
    clear = [_f(r["clearance"]) for r in rows]
    t_obstacle = min(zip(clear, t, strict=True))[1] if not all(math.isnan(c) for c in clear) else math.inf
    return {"settle": settle, "approach": approach, "idle": idle, "t_obstacle": t_obstacle}


_RUNS: dict[str, Path] = {}


def compare_folder(tmp_path_factory: pytest.TempPathFactory, scenario: str) -> Path:
    """``fleet compare SCENARIO --controllers flc,mpc,lmpc``, run once per test session."""
    if scenario not in _RUNS:
        out = tmp_path_factory.mktemp("compare") / scenario
        res = subprocess.run([sys.executable, "-m", "fleet.cli", "compare", scenario, "--controllers",
                              ",".join(CONTROLLERS), "--out", str(out)], capture_output=True, text=True, timeout=800)
        assert res.returncode == 0, res.stderr + res.stdout
        _RUNS[scenario] = out
    return _RUNS[scenario]


def compare_times(tmp_path_factory: pytest.TempPathFactory, scenario: str) -> dict[str, dict[str, float]]:
    out = compare_folder(tmp_path_factory, scenario)
    return {c: times(out / c / "trace.csv") for c in CONTROLLERS}


def compare_metrics(tmp_path_factory: pytest.TempPathFactory, scenario: str) -> dict[str, dict]:
    with open(compare_folder(tmp_path_factory, scenario) / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    return {r["controller"]: {k: (float(v) if v not in ("", None) else None) if k not in ("vehicle", "status",
                                                                                          "controller") else v
                              for k, v in r.items()} for r in rows}


@pytest.mark.parametrize("scenario", ["1a", "1b"])
def test_scenario_1_mpc_no_slower_than_lmpc_which_beats_flc(tmp_path_factory, scenario):
    m = compare_times(tmp_path_factory, scenario)
    assert m["mpc"]["settle"] <= m["lmpc"]["settle"] + 1.0, m
    assert m["lmpc"]["settle"] < m["flc"]["settle"], m
    assert m["mpc"]["idle"] <= 3.0, m


@pytest.mark.parametrize("scenario", ["2a", "2b"])
def test_scenario_2_mpc_approaches_no_slower_than_lmpc(tmp_path_factory, scenario):
    m = compare_times(tmp_path_factory, scenario)
    assert m["mpc"]["approach"] <= m["lmpc"]["approach"] + 1.0, m
    assert m["mpc"]["approach"] < m["mpc"]["t_obstacle"], m  # the approach, not the return behind it
    assert m["mpc"]["idle"] <= 3.0, m


@pytest.mark.parametrize("scenario", ["1a", "1b"])
def test_scenario_1_receding_horizon_beats_flc(tmp_path_factory, scenario):
    m = compare_metrics(tmp_path_factory, scenario)
    assert all(r["status"] == "completed" for r in m.values())
    # MPC and L-MPC reach and keep the path sooner than the FLC (thesis §6.2.1)
    assert m["mpc"]["converge_time_s"] < m["flc"]["converge_time_s"]
    assert m["lmpc"]["converge_time_s"] < m["flc"]["converge_time_s"]
    for c in ("flc", "mpc", "lmpc"):
        # u saturates at 1.5 m/s while approaching, then settles at the assigned 1 m/s
        assert m[c]["u_d_max_mps"] == pytest.approx(1.5)
        assert m[c]["u_d_final_mps"] == pytest.approx(1.0, abs=0.02)
        assert m[c]["cross_track_error_final_m"] < 0.1
    # along the L-MPC, V̇ never exceeds the enforced bound where the slack is zero, and the solver
    # never needed the fallback
    assert m["lmpc"]["vdot_above_bound_steps"] == 0
    assert m["lmpc"]["fallbacks"] == 0
    # the L-MPC ends about |δ| = 0.2 m behind its target, the MPC on it (docs/model.md#contractive-constraint)
    assert m["lmpc"]["position_error_final_m"] == pytest.approx(0.2, abs=0.05)
    assert m["mpc"]["position_error_final_m"] < 0.05


@pytest.mark.parametrize("scenario", ["2a", "2b"])
def test_scenario_2_obstacle_avoided_and_alike_after(tmp_path_factory, scenario):
    m = compare_metrics(tmp_path_factory, scenario)
    for c in ("mpc", "lmpc"):
        assert m[c]["status"] == "completed"
        # the hull (radius 0.5 m) never touches the obstacle
        assert m[c]["min_obstacle_clearance_m"] > 0.5
        assert m[c]["fallbacks"] == 0
        assert m[c]["cross_track_error_final_m"] < 0.15
    # and both are back on the path at about the same time
    assert abs(m["mpc"]["converge_time_s"] - m["lmpc"]["converge_time_s"]) < 5.0
    assert m["lmpc"]["vdot_above_bound_steps"] == 0
