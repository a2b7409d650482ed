"""``fleet reproduce thesis`` (fleet/analysis/reproduce.py): the plan, the measures against hand-computed
values, the claim table against runs whose outcome is known, and a real (short) reproduction that
resumes."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from fleet.analysis.experiments import BatchOptions, RunOutcome
from fleet.analysis.reproduce import PRESETS, SCENARIOS, ReproduceOptions, plan, report, tail_stats


def test_the_plan_runs_every_scenario_in_every_preset():
    quick = plan(ReproduceOptions("thesis", BatchOptions(), quick=True))
    full = plan(ReproduceOptions("thesis", BatchOptions()))
    assert len(quick) == (len(SCENARIOS) - 2) * 3 + 2 * 3 * 2 and len(full) == (len(SCENARIOS) - 2) * 3 + 2 * 3 * 10
    for spec in full:
        argv = list(spec.argv)
        assert argv[0] == spec.columns["scenario"] and argv[argv.index("--preset") + 1] == spec.columns["preset"]
        assert argv[argv.index("--seed") + 1] == str(spec.columns["seed"])
    assert {(s.columns["scenario"], s.columns["preset"]) for s in quick} == {(s, p) for s in SCENARIOS for p in PRESETS}
    assert len({s.name for s in full}) == len(full)  # one folder each


def _run_folder(path, rows, current=(-0.2, 0.0)):
    """A run folder with a trace.csv of ``rows`` (vehicle, cross_track, e_pos, cx_hat, cy_hat)."""
    path.mkdir(parents=True)
    (path / "scenario.toml").write_text(f"[current]\nvelocity_mps = [{current[0]}, {current[1]}]\n")
    lines = ["vehicle,cross_track,e_pos,cx_hat,cy_hat"] + [",".join(str(x) for x in r) for r in rows]
    (path / "trace.csv").write_text("\n".join(lines) + "\n")
    return path


def test_tail_statistics_are_the_last_10_and_20_percent(tmp_path):
    # 20 rows: the last 10 % are rows 18, 19, the last 20 % rows 16–19
    rows = [("auv2", k / 10, 2 * k / 10, -0.2 + (0.03 if k >= 16 else 0.0), 0.04 if k >= 16 else 0.0)
            for k in range(20)] + [("auv1", 0.01, 0.02, "", "")]
    s = tail_stats(_run_folder(tmp_path / "r", rows))
    assert s["auv2"]["xt10"] == pytest.approx((1.8 + 1.9) / 2)
    assert s["auv2"]["max20"] == pytest.approx(1.9)
    assert s["auv2"]["epos10"] == pytest.approx((3.6 + 3.8) / 2)
    assert s["auv2"]["cerr20"] == pytest.approx(0.05)  # |(0.03, 0.04)|
    assert s["auv1"]["cerr20"] != s["auv1"]["cerr20"]  # NaN: no current estimate


def test_the_claim_table_passes_and_fails_as_the_runs_say(tmp_path):
    opts = ReproduceOptions("thesis", BatchOptions(), quick=True, only=("4b",))
    specs = plan(opts)
    outcomes = []
    for spec in specs:
        bad = spec.columns["preset"] == "thesis"  # AUV2 1.5 m off in the literal preset
        e = 1.5 if bad else 0.2
        rows = [("auv2", 0.1, e, -0.2 + 0.01, 0.0)] * 10 + [("auv1", 0.05, 0.1, "", "")] * 10
        d = _run_folder(tmp_path / spec.name, rows)
        outcomes.append(RunOutcome(spec, 0, "completed", "", {"vehicles": {}}, d))
    text = report(opts, specs, outcomes)
    line = next(ln for ln in text.splitlines() if "AUV2's steady error" in ln)
    default, thesis, t41 = line.split(" | ")[-3:]
    assert default.startswith("**pass** 2/2 (0.200 m, 0.200 m)") and t41.startswith("**pass** 2/2")
    assert thesis.startswith("**FAIL** 0/2 (1.500 m")
    current = next(ln for ln in text.splitlines() if "current is compensated" in ln)
    assert current.count("**pass** 2/2 (0.0100 m/s") == 3
    assert text.count("| completed | `fleet run 4b --preset ") == 6
    claims = [ln for ln in text.splitlines() if ln.startswith("| §")]
    assert claims and all(len(re.split(r"(?<!\\)\|", ln)) == 2 + 3 + len(PRESETS) for ln in claims)  # no stray |
    # a run that did not complete: the cell is not a pass
    text = report(opts, specs, [*outcomes[:-1], RunOutcome(specs[-1], 1, "failed", "world died", {}, tmp_path)])
    line = next(ln for ln in text.splitlines() if "AUV2's steady error" in ln)
    assert line.split(" | ")[-1].startswith("incomplete 1/1") and "| failed (world died) |" in text


@pytest.mark.slow
def test_a_short_real_reproduction_writes_its_report_and_resumes(tmp_path):
    out = tmp_path / "rep"
    cmd = [sys.executable, "-m", "fleet.cli", "reproduce", "thesis", "--only", "1a", "--duration", "2", "--jobs", "1",
           "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    text = (out / "report.md").read_text()
    assert "## Runs (3 of 3 completed)" in text and "shortened to 2 s" in text
    assert all(f"runs/1a-{p}-s1" in text for p in PRESETS)
    plan_json = json.loads((out / "reproduce.json").read_text())
    assert [r["fleet_run"][1:4] for r in plan_json["runs"]] == [["1a", "--preset", p] for p in PRESETS]
    again = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "resumed: 3 completed run(s) kept" in again.stdout
    assert (out / "report.md").read_text() == text


def test_bad_input_is_one_line_and_starts_nothing(tmp_path):
    out = tmp_path / "rep"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "reproduce", "thesis", "--only", "9z", "--out", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "--only: 9z: not a scenario" in res.stderr
    assert not out.exists()
