"""The thesis's scenarios 1a–2b end to end (marked slow: .ci/run runs them; ~2 min on 2 cores).

Each runs ``fleet compare`` — real fleets of processes over Zenoh — and checks the shape the thesis
reports (SPEC §5) on the metrics of the run folders.
"""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def compare(tmp_path: Path, scenario: str, controllers: str) -> dict[str, dict]:
    out = tmp_path / scenario
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "compare", scenario, "--controllers", controllers,
                          "--out", str(out)], capture_output=True, text=True, timeout=550)
    assert res.returncode == 0, res.stderr + res.stdout
    with open(out / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    return {r["controller"]: {k: (float(v) if v not in ("", None) else None) if k not in ("vehicle", "status",
                                                                                          "controller") else v
                              for k, v in r.items()} for r in rows}


@pytest.mark.parametrize("scenario", ["1a", "1b"])
def test_scenario_1_receding_horizon_beats_flc(tmp_path, scenario):
    m = compare(tmp_path, scenario, "flc,mpc,lmpc")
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
    # the L-MPC ends about |δ| = 0.2 m behind its target, the MPC on it (SPEC §2.2)
    assert m["lmpc"]["position_error_final_m"] == pytest.approx(0.2, abs=0.05)
    assert m["mpc"]["position_error_final_m"] < 0.05


@pytest.mark.parametrize("scenario", ["2a", "2b"])
def test_scenario_2_obstacle_avoided_and_alike_after(tmp_path, scenario):
    m = compare(tmp_path, scenario, "mpc,lmpc")
    for c in ("mpc", "lmpc"):
        assert m[c]["status"] == "completed"
        # the hull (radius 0.5 m) never touches the obstacle
        assert m[c]["min_obstacle_clearance_m"] > 0.5
        assert m[c]["fallbacks"] == 0
        assert m[c]["cross_track_error_final_m"] < 0.15
    # and both are back on the path at about the same time
    assert abs(m["mpc"]["converge_time_s"] - m["lmpc"]["converge_time_s"]) < 5.0
    assert m["lmpc"]["vdot_above_bound_steps"] == 0
