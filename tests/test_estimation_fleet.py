"""Estimation in the real fleet: noisy sensors in the world, MHE and observer in the vehicle process."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(180)


def run(tmp_path, scenario: str, *extra: str) -> dict:
    out = tmp_path / scenario
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", scenario, "--out", str(out), "--no-rrd", *extra],
                         capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stderr
    return json.loads((out / "metrics.json").read_text())["vehicles"]["auv1"]


def test_mhe_filters_the_noisy_pose(tmp_path):
    v = run(tmp_path, "4a-ii", "--duration", "30")
    # σ_xy of the raw measurement is √0.2 ≈ 0.45 m; the MHE's estimate is well under half of it
    assert v["measurement_rmse_xy_m"] == pytest.approx(0.447, rel=0.2)
    assert v["estimate_rmse_xy_m"] < 0.5 * v["measurement_rmse_xy_m"]
    assert v["estimate_rmse_psi_rad"] < v["measurement_rmse_psi_rad"]
    assert v["mhe_failures"] == 0 and v["mhe_solves"] == 300  # every 0.1 s for 30 s
    assert v["cross_track_error_final_m"] < 0.5


def test_current_observer_converges(tmp_path):
    v = run(tmp_path, "4-current", "--duration", "30")
    assert v["current_error_final_mps"] < 0.02  # < 10 % of the 0.2 m/s current
    assert v["current_converge_time_s"] < 15.0
    assert v["cross_track_error_final_m"] < 0.3


@pytest.mark.full
def test_sway_aware_mhe_in_the_fleet(tmp_path):
    """4b's AUV2 runs the sway-aware MHE (mhe.model = "dynamic"): it filters the pose and finds the
    0.2 m/s current by itself (no observer), every window solved."""
    out = tmp_path / "4b"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", "4b", "--out", str(out), "--no-rrd",
                          "--duration", "40"], capture_output=True, text=True, timeout=170)
    assert res.returncode == 0, res.stderr
    v = json.loads((out / "metrics.json").read_text())["vehicles"]["auv2"]
    assert v["mhe_failures"] == 0 and v["mhe_solves"] == 400
    assert v["estimate_rmse_xy_m"] < 0.5 * v["measurement_rmse_xy_m"]
    assert v["current_error_final_mps"] < 0.05  # 40 s in, including the approach
    assert v["cross_track_error_final_m"] < 0.3
