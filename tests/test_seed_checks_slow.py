"""The issue-11 thresholds on seed 1 of 4b and of 5 (real fleet runs; bench/seed_checks.py runs seeds 1–10,
docs/experiments.md has their table).

Every vehicle's mean cross-track distance over the last 10 % of the run < 0.3 m and its largest over
the last 20 % < 0.5 m; in 4b AUV2's current estimate within 0.02 m/s of the truth over the last 20 %."""

from __future__ import annotations

import pytest

from bench.seed_checks import check, collect, run_sweep

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


@pytest.mark.parametrize("scenario", ["4b", "5"])
def test_thresholds_hold_on_seed_1(tmp_path, scenario):
    run_sweep(scenario, 1, 1, [], tmp_path / scenario)
    runs = collect(tmp_path / scenario)
    assert [seed for seed, _ in runs] == [1]
    for seed, metrics in runs:
        assert set(metrics) == {"auv1", "auv2", "auv3"}
        assert check(scenario, metrics) == [], f"seed {seed}"
