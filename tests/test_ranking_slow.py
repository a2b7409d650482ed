"""The thesis's controller ranking (§6.2.1, §6.2.2) from the traces of real fleets (marked slow: four
``fleet compare`` runs, ~3 min on 2 cores).

From each run's trace.csv alone (recomputed here, not read from compare.csv): the cross-track settle
time (the time after which the distance to the path stays below 0.5 m), the approach time (the first
time below 0.5 m), and the longest stretch in which the outer loop commands u_d < 0.05 m/s and
|r_d| < r_max/2 while the vehicle is more than 2 m from its path and no obstacle is within 10 m (waiting
for the target instead of heading for the path; turning in place at speed is allowed).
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


def compare(tmp_path: Path, scenario: str) -> dict[str, dict[str, float]]:
    out = tmp_path / scenario
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "compare", scenario, "--controllers", "flc,mpc,lmpc",
                          "--out", str(out)], capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr + res.stdout
    return {c: times(out / c / "trace.csv") for c in ("flc", "mpc", "lmpc")}


@pytest.mark.parametrize("scenario", ["1a", "1b"])
def test_scenario_1_mpc_no_slower_than_lmpc_which_beats_flc(tmp_path, scenario):
    m = compare(tmp_path, scenario)
    assert m["mpc"]["settle"] <= m["lmpc"]["settle"] + 1.0, m
    assert m["lmpc"]["settle"] < m["flc"]["settle"], m
    assert m["mpc"]["idle"] <= 3.0, m


@pytest.mark.parametrize("scenario", ["2a", "2b"])
def test_scenario_2_mpc_approaches_no_slower_than_lmpc(tmp_path, scenario):
    m = compare(tmp_path, scenario)
    assert m["mpc"]["approach"] <= m["lmpc"]["approach"] + 1.0, m
    assert m["mpc"]["approach"] < m["mpc"]["t_obstacle"], m  # the approach, not the return behind it
    assert m["mpc"]["idle"] <= 3.0, m
