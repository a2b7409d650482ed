"""``fleet sweep`` and ``fleet sensitivity`` (fleet/analysis/experiments.py) on real fleets of processes.

Whole file: ~25 s on 2 cores (the session's sweep of two 1b runs of 3 s, tests/conftest.py, which the resume
test completes on a copy; three 4-current runs of 5 s, one interrupted run).
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from procs import SWEEP_1B, assert_batch_interrupted, decoy_folder, installed_fleet, interrupt_when

from fleet.analysis import experiments
from fleet.analysis.experiments import flatten_metrics, parse_grid, read_samples, split_values
from fleet.model.vehicles import MARES, SAMPLE_COLUMNS
from fleet.scenario.schema import ScenarioError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

pytestmark = pytest.mark.timeout(120)

HAVE_MPL = experiments.matplotlib_missing() is None


def fleet(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def positions(run_dir: Path) -> list[tuple[float, float]]:
    _, rows = read_csv(run_dir / "trace.csv")
    return [(float(r["x"]), float(r["y"])) for r in rows]


# -- pure helpers ---------------------------------------------------------------------------------
def test_split_values_keeps_arrays_and_strings_whole() -> None:
    assert split_values("0, 0.5,1") == ["0", "0.5", "1"]
    assert split_values("[0,0],[0.1, 0]") == ["[0,0]", "[0.1, 0]"]
    assert split_values('"a,b",{m = 1, Iz = 2}') == ['"a,b"', "{m = 1, Iz = 2}"]
    g = parse_grid("channel.loss_probability=0,0.3")
    assert g.key == "channel.loss_probability" and [s.value for s in g.values] == [0, 0.3]
    for bad in ("channel.loss_probability", "=1,2", "channel.loss_probability=0,,1"):
        with pytest.raises(ScenarioError, match="expected KEY=V1,V2"):
            parse_grid(bad)


def test_bundled_samples_are_table_6_6() -> None:
    label, mapping, samples = read_samples(None)  # package data, through importlib.resources
    assert label.endswith("mares_plant_samples.csv")
    assert mapping == SAMPLE_COLUMNS
    assert len(samples) == 30
    assert samples[0]["m"] == 17.943 and samples[0]["Xu_dot"] == -1.6466  # first row of Table 6-6
    assert all(set(s) == set(SAMPLE_COLUMNS.values()) for s in samples)
    # the samples really are other plants than the nominal one (Table B3)
    assert all(s["m"] != MARES.m and s["Yvv"] != MARES.Yvv for s in samples)


def test_samples_file_errors(tmp_path: Path) -> None:
    cases = {"Iz,Bogus\n1,2\n": "Bogus: unknown column", "Iz,m\n1,abc\n": "line 2, m: expected a number",
             "Iz,m\n": "no samples", "Xup,Xu_dot\n1,2\n": "two columns name the same parameter"}
    for i, (text, message) in enumerate(cases.items()):
        p = tmp_path / f"s{i}.csv"
        p.write_text(text)
        with pytest.raises(ScenarioError, match=message):
            read_samples(p)
    with pytest.raises(ScenarioError, match="cannot read"):
        read_samples(tmp_path / "missing.csv")


def test_flatten_metrics() -> None:
    m = {"status": "completed", "reason": "", "seed": 3, "ticks": 100, "links": {"a->b": {}},
         "launcher": {"exit_code": 0}, "vehicles": {"auv1": {"samples": 5.0, "converge_time_s": None}}}
    assert flatten_metrics(m) == {"ticks": 100, "auv1.converge_time_s": None, "auv1.samples": 5.0}


# -- fleet sweep ----------------------------------------------------------------------------------
def test_sweep_1b_two_delays_in_parallel(sweep_1b) -> None:
    out, res = sweep_1b  # fleet sweep 1b --duration 3 --grid channel.extra_delay_s=0,1 --jobs 2 (tests/conftest.py)
    assert res.returncode == 0, res.stdout + res.stderr
    assert re.search(r"\[2/2\] done, 0 running, eta \w+", res.stderr), res.stderr
    assert "| channel.extra_delay_s | completed | γ error final |" in res.stdout
    header, rows = read_csv(out / "summary.csv")
    assert header[:6] == ["run", "channel.extra_delay_s", "seed", "exit_code", "status", "reason"]
    assert "asc1.cross_track_error_final_m" in header and "ticks" in header
    assert [r["channel.extra_delay_s"] for r in rows] == ["0", "1"]
    assert [r["status"] for r in rows] == ["completed", "completed"]
    assert [r["exit_code"] for r in rows] == ["0", "0"]
    assert {r["seed"] for r in rows} == {"1"}  # 1b's seed + 0 (--seeds 1, the default)
    assert all(r["ticks"] == "60" for r in rows)  # 3 s at tick_s = 0.05 s
    assert rows[0]["run_id"] != rows[1]["run_id"]  # isolated runs
    for r, delay in zip(rows, (0.0, 1.0), strict=True):
        run_dir = out / r["folder"]
        assert run_dir.name.startswith(f"00{r['run']}-channel.extra_delay_s=")
        sc = tomllib.loads((run_dir / "scenario.toml").read_text())
        assert sc["channel"]["extra_delay_s"] == delay
        assert not (run_dir / "run.rrd").exists()  # batches default to --no-rrd
    assert (out / "sweep.json").is_file() and (out / "summary.md").is_file()
    assert (out / "sweep.png").is_file() == HAVE_MPL


@pytest.mark.full
def test_a_batch_runs_the_installed_code_whatever_folder_it_starts_from(tmp_path: Path) -> None:
    """Each run of a batch is started without the current folder on its module path: from a folder
    of decoy world/, vehicle/, channel/ and fleet/ packages, a sweep's run completes."""
    decoys = decoy_folder(tmp_path / "decoys")
    out = tmp_path / "sweep"
    res = subprocess.run([*installed_fleet(), "-q", "sweep", "1b", "--duration", "2", "--grid",
                          "channel.extra_delay_s=0", "--jobs", "1", "--out", str(out)],
                         cwd=decoys, capture_output=True, text=True, timeout=150)
    logs = "".join(p.read_text(errors="replace") for p in sorted(out.rglob("*.log")))
    assert "DECOY" not in res.stderr + logs, res.stderr + logs
    assert res.returncode == 0, res.stderr
    (run,) = (out / "runs").iterdir()
    assert json.loads((run / "metrics.json").read_text())["status"] == "completed"


@pytest.mark.full
def test_sweep_bad_input_starts_nothing(tmp_path: Path) -> None:
    out = tmp_path / "never"
    cases = {("--grid", "channel.nope=0,1"): "channel.nope",
             ("--grid", "channel.extra_delay_s=0,-1"): "channel.extra_delay_s: cannot be negative",
             ("--grid", "channel.extra_delay_s"): "--grid",
             ("--grid", "scenario.seed=1,2"): "--seeds",
             ("--grid", "channel.extra_delay_s=0", "--seeds", "0"): "--seeds"}
    for args, message in cases.items():
        res = fleet("sweep", "1b", "--duration", "5", *args, "--out", str(out), timeout=60)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and lines[0].startswith("fleet: error: "), res.stderr
        assert not out.exists()
    out.mkdir()
    (out / "x").write_text("")
    res = fleet("sweep", "1b", "--grid", "channel.extra_delay_s=0", "--out", str(out), timeout=60)
    assert res.returncode == 2 and "not empty" in res.stderr


@pytest.mark.full
def test_sweep_ctrl_c_stops_cleanly(tmp_path: Path) -> None:
    """Started as a background job of a shell without job control (SIGINT inherited as ignored, so
    Python installs no KeyboardInterrupt of its own), Ctrl-C still stops the batch in its first run."""
    out = tmp_path / "sweep"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "sweep", "1b", "--duration", "300", "--jobs", "1",
                             "--grid", "channel.extra_delay_s=0,1", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))

    def ticking() -> bool:  # rows, not just the header (the recorder writes that before the world's tick 0)
        return any(len(p.read_text().splitlines()) > 2 for p in out.glob("runs/000-*/trace.csv"))

    stdout, stderr = interrupt_when(proc, ticking, 90, "the first run to tick", wait_s=60)
    _, rows = read_csv(out / "summary.csv")
    assert_batch_interrupted(proc, stdout, stderr, rows)
    assert rows[1]["exit_code"] == ""
    assert not (out / rows[1]["folder"]).exists()
    # every process of the interrupted fleet was reaped by its launcher
    launcher = json.loads((out / rows[0]["folder"] / "metrics.json").read_text())["launcher"]
    assert launcher["processes"] and all(rc is not None for rc in launcher["processes"].values())
    ticks = int(rows[0]["ticks"])
    assert 0 < ticks < 6000


# -- fleet sensitivity ----------------------------------------------------------------------------
@pytest.mark.full
def test_sensitivity_two_plants_reach_the_world(tmp_path: Path) -> None:
    samples = tmp_path / "samples.csv"
    # two plants far from Mares' nominal one (Table B3: m 32, Iz 4.73, Xuu −4.05, Yvv −113, Nrr −1.57)
    plants = [{"m": 16.0, "Iz": 2.5, "Xuu": -8.0, "Yvv": -60.0, "Nrr": -3.0},
              {"m": 48.0, "Iz": 7.0, "Xuu": -2.0, "Yvv": -170.0, "Nrr": -1.0}]
    samples.write_text("m,Iz,Xuu,Yvv,Nrr\n" + "".join(",".join(repr(p[c]) for c in p) + "\n" for p in plants))
    out = tmp_path / "sens"
    # 5 s: the three trajectories are apart by 0.31–0.68 m by then (as much as in 10 s)
    res = fleet("sensitivity", "4-current", "--duration", "5", "--samples", str(samples), "--jobs", "2",
                "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    header, rows = read_csv(out / "summary.csv")
    assert [r["sample"] for r in rows] == ["nominal", "1", "2"]
    assert header[:5] == ["sample", "converged", "exit_code", "status", "reason"]
    for col in ("auv1.cross_track_error_final_m", "auv1.cross_track_error_rms_m", "gamma_error_final", "m", "Xuu"):
        assert col in header
    assert all(r["status"] == "completed" for r in rows)
    for r in rows:
        final = float(r["auv1.cross_track_error_final_m"])
        assert r["converged"] == ("1" if final < 0.5 else "0")
        assert math.isfinite(float(r["auv1.cross_track_error_rms_m"]))
    assert float(rows[0]["m"]) == MARES.m and float(rows[1]["m"]) == 16.0 and float(rows[2]["Xuu"]) == -2.0

    # the overrides reached the world: in each run's resolved scenario, and in the trajectories
    def scenario(row: dict[str, str]) -> dict:
        return tomllib.loads((out / row["folder"] / "scenario.toml").read_text())

    assert not scenario(rows[0])["vehicles"][0].get("plant_overrides")
    for row, plant in zip(rows[1:], plants, strict=True):
        assert scenario(row)["vehicles"][0]["plant_overrides"] == {SAMPLE_COLUMNS[c]: v for c, v in plant.items()}
    nominal, a, b = (positions(out / r["folder"]) for r in rows)
    assert len(nominal) == len(a) == len(b) == 25  # 5 s at t_s = 0.2 s
    assert nominal[0] == a[0] == b[0]  # same start, same seed …
    assert max(math.dist(p, q) for p, q in zip(nominal, a, strict=True)) > 0.05  # … another plant
    assert max(math.dist(p, q) for p, q in zip(nominal, b, strict=True)) > 0.05
    assert max(math.dist(p, q) for p, q in zip(a, b, strict=True)) > 0.05
    assert (out / "sensitivity.png").is_file() == HAVE_MPL


def test_sensitivity_needs_a_mares(tmp_path: Path) -> None:
    res = fleet("sensitivity", "1b", "--out", str(tmp_path / "s"), timeout=60)
    assert res.returncode == 2 and "no Mares vehicle" in res.stderr
    assert not (tmp_path / "s").exists()


# -- resuming a batch, and a subset of the plants -------------------------------------------------
@pytest.mark.full
def test_sweep_resume_keeps_completed_runs_and_redoes_the_rest(sweep_1b, tmp_path: Path) -> None:
    # the session's batch (tests/conftest.py), copied: the same folder as after `fleet(*args)`
    out = Path(shutil.copytree(sweep_1b[0], tmp_path / "sweep", symlinks=True))
    args = (*SWEEP_1B, "--jobs", "2", "--out", str(out))
    _, rows = read_csv(out / "summary.csv")
    kept, redo = (out / r["folder"] for r in rows)
    # the second run did not finish (as after a crash or Ctrl-C); the first did
    m = json.loads((redo / "metrics.json").read_text())
    (redo / "metrics.json").write_text(json.dumps({**m, "status": "aborted"}))
    (kept / "marker").write_text("kept")
    kept_trace = (kept / "trace.csv").read_bytes()
    again = fleet(*args)  # without --resume: the folder is not empty
    assert again.returncode == 2 and "--resume" in again.stderr, again.stderr
    res = fleet(*args, "--resume")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "(resumed: 1 completed run(s) kept)" in res.stdout
    assert (kept / "marker").is_file() and (kept / "trace.csv").read_bytes() == kept_trace  # not run again
    assert json.loads((redo / "metrics.json").read_text())["status"] == "completed"  # run again, in full
    assert not (redo / "marker").exists()
    _, rows2 = read_csv(out / "summary.csv")
    assert [r["status"] for r in rows2] == ["completed", "completed"]
    assert rows2[0]["run_id"] == rows[0]["run_id"] and rows2[1]["run_id"] != rows[1]["run_id"]
    # another batch in the same folder is refused, nothing started
    res = fleet("sweep", "1b", "--duration", "4", "--grid", "channel.extra_delay_s=0,1", "--out", str(out),
                "--resume", timeout=60)
    assert res.returncode == 2 and "holds another batch" in res.stderr, res.stderr
    res = fleet("sweep", "1b", "--grid", "channel.extra_delay_s=0", "--resume", timeout=60)
    assert res.returncode == 2 and "--resume: needs --out DIR" in res.stderr


def test_parse_sample_list() -> None:
    assert experiments.parse_sample_list("1-5,19", 30) == {1, 2, 3, 4, 5, 19}
    assert experiments.parse_sample_list(" 7 , 7-8 ", 30) == {7, 8}
    for bad, message in (("0", "outside the samples 1 … 30"), ("29-31", "outside"), ("a", "expected numbers"),
                         ("5-3", "empty range"), ("1,,2", "expected numbers")):
        with pytest.raises(ScenarioError, match=message):
            experiments.parse_sample_list(bad, 30)


@pytest.mark.full
def test_sensitivity_samples_only_runs_those_bundled_plants(tmp_path: Path) -> None:
    out = tmp_path / "sens"
    res = fleet("sensitivity", "4-current", "--duration", "2", "--samples-only", "2,4-5", "--jobs", "2",
                "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "the nominal plant and 3 sampled plant(s)" in res.stdout
    _, rows = read_csv(out / "summary.csv")
    assert [r["sample"] for r in rows] == ["nominal", "2", "4", "5"]
    assert [Path(r["folder"]).name for r in rows] == ["nominal", "sample-02", "sample-04", "sample-05"]
    _, _, samples = read_samples(None)
    for r in rows[1:]:
        sc = tomllib.loads((out / r["folder"] / "scenario.toml").read_text())
        assert sc["vehicles"][0]["plant_overrides"] == samples[int(r["sample"]) - 1]
    plan = json.loads((out / "sensitivity.json").read_text())
    assert plan["samples_only"] == "2,4-5" and [r["sample"] for r in plan["runs"]] == ["nominal", 2, 4, 5]
    res = fleet("sensitivity", "4-current", "--samples-only", "31", "--out", str(tmp_path / "x"), timeout=60)
    assert res.returncode == 2 and "'31' is outside the samples 1 … 30" in res.stderr, res.stderr
    assert not (tmp_path / "x").exists()


def test_fleet_view_of_a_batch_without_recordings_hints_at_rrd(tmp_path: Path) -> None:
    (tmp_path / "runs" / "000-a").mkdir(parents=True)
    (tmp_path / "runs" / "000-a" / "trace.csv").write_text("t,k,vehicle\n")
    res = fleet("view", str(tmp_path), timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"fleet: error: {tmp_path}: no run.rrd in its runs (a batch records "
                                               "them only with --rrd: run it again with --rrd)"]
    assert "--no-rrd" not in res.stderr
