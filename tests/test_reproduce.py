"""``fleet reproduce thesis`` (fleet/analysis/reproduce.py): the plan, the measures against hand-computed
values, the claim table against runs whose outcome is known, and a real (short) reproduction that
resumes."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from collections import Counter

import pytest

from fleet.analysis.experiments import BatchOptions, RunOutcome, read_samples
from fleet.analysis.reproduce import PRESETS, SCENARIOS, ReproduceOptions, plan, report, tail_stats


def test_the_plan_runs_every_part_in_every_preset():
    _, _, samples = read_samples(None)
    for quick, seeds, n_samples in ((True, 2, 6), (False, 10, 30)):
        specs = plan(ReproduceOptions("thesis", BatchOptions(), quick=quick))
        variants = Counter(s.columns["variant"].split("-")[0] for s in specs)
        assert variants == {"": (8 + 2 * seeds) * 3, "flc": 2 * 3, "mpc": 4 * 3, "periodic": 2 * 3,
                            "sample": n_samples * 3}
        assert len({s.name for s in specs}) == len(specs)  # one folder each
        for spec in specs:
            argv, col = list(spec.argv), spec.columns
            assert argv[0] == col["scenario"] and argv[argv.index("--preset") + 1] == col["preset"]
            assert argv[argv.index("--seed") + 1] == str(col["seed"])
            if col["variant"] in ("flc", "mpc"):
                assert argv[argv.index("--controller") + 1] == col["variant"]
            if col["variant"] == "periodic":
                assert 'cooperation.mode="continuous"' in argv
            if col["variant"].startswith("sample-"):  # every Mares of scenario 5 gets row `sample` of the table
                sets = [a for i, a in enumerate(argv) if argv[i - 1] == "--set"]
                row = samples[col["sample"] - 1]
                assert len(sets) == 3 and all(f"Iz = {row['Iz']!r}" in a and f"m = {row['m']!r}" in a for a in sets)
    assert {s.columns["sample"] for s in plan(ReproduceOptions("thesis", BatchOptions(), quick=True))
            if "sample" in s.columns} == {1, 2, 3, 4, 5, 19}
    only = plan(ReproduceOptions("thesis", BatchOptions(), only=("1a", "4b"), parts=("scenarios", "ranking")))
    assert Counter(s.columns["scenario"] for s in only) == {"1a": 3 + 2 * 3, "4b": 10 * 3}
    assert {(s.columns["scenario"], s.columns["preset"]) for s in specs} == {(s, p) for s in SCENARIOS for p in PRESETS}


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
    rows += [("auv3", "", "", "", ""), ("auv3", 0.4, 0.5, "", "")]
    s = tail_stats(_run_folder(tmp_path / "r", rows))
    assert s["auv2"]["xt10"] == pytest.approx((1.8 + 1.9) / 2)
    assert s["auv2"]["max20"] == pytest.approx(1.9)
    assert s["auv2"]["epos10"] == pytest.approx((3.6 + 3.8) / 2)
    assert s["auv2"]["cerr20"] == pytest.approx(0.05)  # |(0.03, 0.04)|
    assert s["auv1"]["cerr20"] != s["auv1"]["cerr20"]  # NaN: no current estimate
    assert s["auv3"]["xt10"] == s["auv3"]["max20"] == pytest.approx(0.4)  # a tick without a value is skipped


def test_the_claim_table_passes_and_fails_as_the_runs_say(tmp_path):
    opts = ReproduceOptions("thesis", BatchOptions(), quick=True, only=("4b",), parts=("scenarios",))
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


def test_the_comparisons_pass_and_fail_as_the_runs_say(tmp_path):
    """The claims that compare runs of several parts: the ranking (§6.2.1), ETC against periodic
    broadcasting and the sampled plants (§6.3), each made to fail in one preset."""
    opts = ReproduceOptions("thesis", BatchOptions(), quick=True, only=("1a", "3a", "5"),
                            parts=("scenarios", "ranking", "etc", "sensitivity"))
    specs = [s for s in plan(opts) if not (s.columns["scenario"] == "5" and s.columns["seed"] == 2)]
    converge = {"": 37.8, "mpc": 35.6, "flc": 46.8}
    outcomes = []
    for spec in specs:
        col = spec.columns
        sc, preset, variant = col["scenario"], col["preset"], col["variant"]
        vm = {"converge_time_s": converge.get(variant, 0.0) + (5.0 if (preset, variant) == ("thesis", "mpc") else 0),
              "cross_track_error_final_m": 0.7 if (preset, col.get("sample")) == ("thesis", 19) else 0.05}
        m = {"vehicles": {"v": vm}, "messages_sent": 4050 if variant == "periodic" else 29,
             "formation_error_rms": 0.04 if (sc, preset, variant) == ("3a", "thesis-41", "") else 0.0268}
        d = _run_folder(tmp_path / spec.name, [("v", 0.05, 0.1, "", "")] * 10)
        outcomes.append(RunOutcome(spec, 0, "completed", "", m, d))
    text = report(opts, specs, outcomes)

    def cells(claim: str, scenario: str) -> list[str]:
        line = next(ln for ln in text.splitlines() if claim in ln and f"| {scenario} |" in ln)
        return line.split(" | ")[-3:]

    d, t, t41 = cells("the L-MPC presents intermediate", "1a")
    assert d.startswith("**pass** (MPC 35.6 ≤ L-MPC 37.8 < FLC 46.8 s)") and t.startswith("**FAIL** (MPC 40.6")
    d, t, t41 = cells("event-triggered communication", "3a")
    assert d.startswith("**pass** (29 vs 4050 broadcasts (0.7 %)") and t41.startswith("**FAIL**")
    d, t, t41 = cells("30 sampled plants", "5")
    assert d.startswith("**pass** (6/6 sampled plants, nominal converged") and t.startswith("**FAIL** (5/6")
    # a sampled plant that did not complete: incomplete, not a pass
    gone = next(i for i, o in enumerate(outcomes) if o.spec.name == "5-default-sample-03")
    outcomes[gone] = RunOutcome(outcomes[gone].spec, 1, "failed", "world died", {}, tmp_path)
    text = report(opts, specs, outcomes)
    assert cells("30 sampled plants", "5")[0].startswith("incomplete (5 of 6 sampled plants run)")


@pytest.mark.slow
def test_a_short_real_reproduction_writes_its_report_and_figures_and_resumes(tmp_path):
    out = tmp_path / "rep"
    cmd = [sys.executable, "-m", "fleet.cli", "reproduce", "thesis", "--only", "1a", "--parts", "scenarios,ranking",
           "--duration", "2", "--jobs", "1", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    text = (out / "report.md").read_text()
    assert "## Runs (9 of 9 completed)" in text and "shortened to 2 s" in text
    assert all(f"runs/1a-{p}-{v}s1" in text for p in PRESETS for v in ("", "flc-", "mpc-"))
    plan_json = json.loads((out / "reproduce.json").read_text())
    assert [r["fleet_run"][1:4] for r in plan_json["runs"][:3]] == [["1a", "--preset", p] for p in PRESETS]
    # the figures under the thesis's numbers: the three outer loops on one (6-3, 6-5), the L-MPC's V̇ (6-6)
    for p in PRESETS:
        for name in (f"fig-6-03_6-05-1a-{p}.png", f"fig-6-04-1a-{p}.png", f"fig-6-06-1a-{p}.png"):
            assert (out / "figures" / name).stat().st_size > 10_000 and f"(figures/{name})" in text
    again = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "resumed: 9 completed run(s) kept" in again.stdout
    assert (out / "report.md").read_text() == text
    # fleet report DIR: the same report and figures from the folder, nothing run
    shutil.rmtree(out / "figures")
    (out / "report.md").unlink()
    redo = subprocess.run([sys.executable, "-m", "fleet.cli", "report", str(out)], capture_output=True, text=True,
                          timeout=300)
    assert redo.returncode == 0, redo.stderr
    assert (out / "report.md").read_text() == text and len(list((out / "figures").glob("*.png"))) == 3 * 3
    assert str(out / "report.md") in redo.stdout.splitlines()


def test_bad_input_is_one_line_and_starts_nothing(tmp_path):
    out = tmp_path / "rep"
    for args, message in ((["--only", "9z"], "--only: 9z: not a scenario"),
                          (["--parts", "figures"], "--parts: figures: not a part"),
                          (["--only", "1a", "--parts", "etc"], "--only: 1a: no run of the parts etc")):
        res = subprocess.run([sys.executable, "-m", "fleet.cli", "reproduce", "thesis", *args, "--out", str(out)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and res.stderr.count("\n") == 1 and message in res.stderr, res.stderr
        assert not out.exists()
