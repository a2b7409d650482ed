"""fleet.api (runs and run folders as pandas DataFrames) and the example notebook docs/api-notebook.ipynb.

~60 s: two 5 s runs of 1b (the API and the command line), two 3 s ones (the verdict), a run that
is refused, then the notebook's two 60 s runs (the L-MPC and the FLC reach the path)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

pd = pytest.importorskip("pandas")

from fleet import api  # noqa: E402
from fleet.scenario.schema import ScenarioError  # noqa: E402

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[api.Run, Path]:
    """The same case through fleet.api.run and through `fleet run` (seed 2, 5 s)."""
    tmp = tmp_path_factory.mktemp("api")
    r = api.run("1b", duration_s=5, seed=2, out=tmp / "api", vehicles__asc1__flc__delta_m=-0.3)
    cli = tmp / "cli"
    res = subprocess.run([sys.executable, "-m", "fleet", "run", "1b", "--duration", "5", "--seed", "2",
                          "--set", "vehicles.asc1.flc.delta_m=-0.3", "--out", str(cli)],
                         capture_output=True, text=True, timeout=150)
    assert res.returncode == 0, res.stdout + res.stderr
    return r, cli


def test_run_is_the_command_lines_run(runs: tuple[api.Run, Path]) -> None:
    r, cli = runs
    assert r.ok and r.exit_code == 0 and r.status == "completed"
    assert (r.dir / "trace.csv").read_bytes() == (cli / "trace.csv").read_bytes()  # same launcher, same trace
    assert (r.dir / "events.csv").read_bytes() == (cli / "events.csv").read_bytes()
    sc = tomllib.loads((r.dir / "scenario.toml").read_text())
    assert sc["vehicles"][0]["flc"]["delta_m"] == -0.3 and sc["scenario"]["seed"] == 2


def test_tables_are_the_files(runs: tuple[api.Run, Path]) -> None:
    r, _ = runs
    with open(r.dir / "trace.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(r.trace.columns) == list(rows[0])
    assert len(r.trace) == len(rows) == 25  # 5 s at t_s = 0.2 s
    assert r.trace["x"].tolist() == [float(x["x"]) for x in rows]  # floats read back exactly
    assert r.trace["vehicle"].tolist() == [x["vehicle"] for x in rows]
    assert r.trace["u_hat"].isna().all()  # an empty column (no MHE in 1b) is NaN
    assert r.metrics == json.loads((r.dir / "metrics.json").read_text())
    with open(r.dir / "timing.csv", newline="") as f:
        timing = list(csv.DictReader(f))
    assert list(r.timing.columns) == ["t", "k", "vehicle", "key", "value"] and len(r.timing) == len(timing)
    assert list(r.events.columns)[:4] == ["t_sent", "t_delivered", "src", "dst"] and r.events.empty  # one vehicle
    assert r.vehicle("asc1").equals(r.trace.reset_index(drop=True))
    with pytest.raises(KeyError, match="no vehicle 'auv9'"):
        r.vehicle("auv9")


def test_load_run_reads_a_command_line_folder(runs: tuple[api.Run, Path]) -> None:
    r, cli = runs
    again = api.load_run(cli)
    pd.testing.assert_frame_equal(again.trace, r.trace)
    assert again.scenario is not None and again.scenario.vehicle_ids == ("asc1",)
    assert again.exit_code == 0 and again.ok
    with pytest.raises(FileNotFoundError, match=r"no trace\.csv"):
        api.load_run(cli / "logs")


def test_report(runs: tuple[api.Run, Path], tmp_path: Path) -> None:
    r, _ = runs
    written = r.report(tmp_path / "fig")
    assert {p.name for p in written} >= {"paths.png", "error.png", "controls.png"}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in written)


def test_bad_input_starts_nothing(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"channel\.nope: unknown key"):
        api.run("1b", duration_s=5, out=tmp_path / "x", channel__nope=1)
    with pytest.raises(ScenarioError, match="unknown controller"):
        api.run("1b", controller="pid", out=tmp_path / "x")
    with pytest.raises(ScenarioError, match="unknown preset 'thesis-42'"):
        api.run("4b", preset="thesis-42", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_a_preset_is_the_command_lines_preset() -> None:
    """``preset=`` resolves as ``--preset`` does (a second path: load_scenario), the keywords after it."""
    from fleet.scenario.config import load_scenario

    got = api.resolve("4b", preset="thesis", overrides={"channel__loss_probability": 0.1})
    want = load_scenario("4b", preset="thesis", overrides=(("channel.loss_probability", 0.1),))
    assert got == want and got != api.resolve("4b", overrides={"channel__loss_probability": 0.1})
    assert got.plant.sway_kinematics is False and got.channel.loss_probability == 0.1


def test_a_mistyped_keyword_names_the_keywords_of_run(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'duraton_s'; did you mean duration_s\?") as exc:
        api.run("1b", duraton_s=30, out=tmp_path / "x")
    assert all(k in str(exc.value) for k in ("out", "seed", "duration_s", "controller", "check", "quiet"))
    assert "known here" not in str(exc.value)  # not the scenario's tables
    with pytest.raises(TypeError, match="did you mean duration_s"):
        api.run("1b", duration=30, out=tmp_path / "x")  # the command line's spelling
    assert not (tmp_path / "x").exists()


def test_run_prints_its_verdict_and_raises_on_request(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """3 s of 1b: too short for its 120 s mission to judge the path, so it passes and says so; the
    same 3 s as the whole mission (scenario.mission_s) fails — printed, or raised with check=True."""
    short = api.run("1b", duration_s=3, out=tmp_path / "short")
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line == short.verdict_line and short.passed
    assert line.startswith("verdict: ok (stopped at 3 s of a 120 s mission: progress judged against 3 s")
    with pytest.raises(api.MissionError) as exc:
        api.run("1b", duration_s=3, scenario__mission_s=3, check=True, quiet=True, out=tmp_path / "whole")
    r = exc.value.run
    assert not r.passed and r.ok  # the run completed; its mission did not
    assert str(exc.value) == f"{r.dir}: {r.verdict_line}" and "asc1: not on its path" in str(exc.value)
    assert capsys.readouterr().out == ""  # quiet
    assert r.verdict == json.loads((r.dir / "metrics.json").read_text())["verdict"]


@pytest.mark.full
def test_the_example_notebook_runs(tmp_path: Path) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "docs" / "api-notebook.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=180, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "L-MPC: status completed" in text and "FLC: status completed" in text
    assert text.count("verdict: ok") == 2  # each run printed its verdict
    assert "True" in text  # load_run reads back the same trace
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the plot
    # it runs long enough to show convergence: both vehicles end on their path, from the traces
    folders = [Path(line.rpartition(" in ")[2]) for line in text.splitlines() if ": status completed" in line]
    assert len(folders) == 2
    for folder in folders:
        with open(folder / "trace.csv", newline="") as f:
            cross = [abs(float(r["cross_track"])) for r in csv.DictReader(f)]
        tail = cross[-max(1, len(cross) // 10):]  # the last 10 % of the rows
        assert sum(tail) / len(tail) < 0.5 and max(tail) < 0.5, (folder, tail[-3:])
