"""The seams of the command line (fleet/cli.py), without running a fleet: every option has help;
an option a command cannot honour is refused (exit 2, one line, nothing written); the web viewer
is spelt alike in ``fleet run`` and ``fleet view``; ``fleet compare``'s printed table fits a
100-column terminal; the ``next:`` commands of a run point at what the folder holds."""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import pytest

from fleet import cli
from fleet.analysis.compare import COLUMNS, markdown, terminal_table
from fleet.run import hints
from fleet.run.viewer import ViewOptions


def parsers(p: argparse.ArgumentParser, prog: str = "fleet"):
    """``p`` and every parser below it, with its command line."""
    yield prog, p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from parsers(sub, f"{prog} {name}")


def test_every_option_and_command_has_help() -> None:
    missing = []
    for prog, p in parsers(cli.build_parser()):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                helped = {a.dest for a in action._choices_actions if a.help}
                missing += [f"{prog} {name}" for name in action.choices if name not in helped]
            elif not action.help or action.help == argparse.SUPPRESS:
                missing.append(f"{prog} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, f"without help: {missing}"
    assert len(list(parsers(cli.build_parser()))) == 1 + len(cli.COMMANDS)  # every command was walked


REFUSED = [
    (["compare", "1b", "--controller", "flc"], "--controller"),  # compare runs each of --controllers
    (["run", "1b", "--web-port", "9000"], "--web-port"),  # no viewer, no port
    (["run", "1b", "--view", "native", "--web-port", "9000"], "--web-port"),
    (["run", "1b", "--close-viewer"], "--close-viewer"),
    (["view", "somewhere", "--view", "native", "--web-port", "9000"], "--web-port"),
    (["sweep", "1b", "--grid", "seed=1,2", "--cluster-tls", "certs"], "--cluster-tls"),  # local runs: no TLS
    (["sensitivity", "5", "--cluster-tls", "certs"], "--cluster-tls"),
]


@pytest.mark.parametrize(("argv", "option"), REFUSED, ids=[" ".join(a) for a, _ in REFUSED])
def test_an_option_a_command_cannot_honour_is_refused(argv, option, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and err.startswith(f"fleet: error: {option}: "), err
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


def test_the_options_that_go_together_are_accepted() -> None:
    assert cli.options_of(["run", "1b", "--view", "web", "--web-port", "9000", "--close-viewer"]).web_port == 9000
    assert cli.options_of(["run", "1b", "--view", "--web-port", "0"]).web_port == 0  # auto: web without a display
    assert cli.options_of(["compare", "1b", "--controllers", "flc", "--solver", "rti"]).scenario.solver == "rti"
    assert cli.options_of(["view", "d", "--web-port", "9001"]) == ViewOptions("d", view="auto", web_port=9001)


def test_the_web_viewer_is_spelt_alike_in_run_and_view(capsys) -> None:
    assert cli.options_of(["run", "1b", "--view", "web"]).view == "web"
    assert cli.options_of(["view", "d", "--view", "web"]) == ViewOptions("d", view="web")
    assert cli.options_of(["view", "d", "--view"]) == ViewOptions("d", view="auto")
    assert cli.options_of(["view", "d", "--view", "native"]).view == "native"
    capsys.readouterr()
    assert cli.options_of(["view", "d", "--web"]) == ViewOptions("d", view="web")  # the old spelling still works
    assert capsys.readouterr().err == "fleet view: --web is deprecated, use --view web\n"


def _rows(vehicles: int, controllers: tuple[str, ...]) -> list[dict]:
    """Rows of a compare with the widest values its cells can hold (long ids, three-figure numbers,
    missing values)."""
    values = itertools.cycle([123456.789, 0.000123456, None, float("nan"), 1e-12, 98765.4321])
    rows = []
    for c in controllers:
        for i in range(vehicles):
            rows.append({"vehicle": f"vehicle-{i:02d}-long", "controller": c, "status": "completed",
                         **{k: next(values) for k, _ in COLUMNS if k != "controller"}})
    return rows


@pytest.mark.parametrize("vehicles", [1, 3, 16])
def test_compare_prints_a_table_that_fits_100_columns(vehicles: int) -> None:
    rows = _rows(vehicles, ("flc", "mpc", "lmpc", "lmpc-vt"))
    printed = terminal_table(rows).splitlines()
    assert max(len(line) for line in printed) <= 100, printed
    assert len(printed) == 1 + len(rows) + 1  # header, a row each, what the finals are
    assert printed[-1].endswith("every column: compare.md")
    wide = markdown(rows).splitlines()  # compare.md's: every column
    assert all(title.replace("|", "\\|") in wide[0] for _, title in COLUMNS)
    assert max(len(line) for line in wide) > 100  # why the printed one is not it


def _folder(path: Path, *, rows: bool, rrd: bool, logs: tuple[str, ...] = ()) -> Path:
    path.mkdir()
    (path / "trace.csv").write_text("t,k,vehicle\n" + ("0.0,0,asc1\n" if rows else ""))
    if rrd:
        (path / "run.rrd").write_bytes(b"RRF2")
    if logs:
        (path / "logs").mkdir()
        for name in logs:
            (path / "logs" / name).write_text("a line\n")
    (path / "metrics.json").write_text(json.dumps({"status": "completed"}))
    return path


def test_next_steps_point_at_what_the_folder_holds(tmp_path: Path) -> None:
    fleet = hints.fleet_command()  # how the running fleet is typed from here (tests/test_hints.py)
    done = _folder(tmp_path / "done", rows=True, rrd=True)
    assert cli.next_steps(done) == [f"{fleet} report {done}", f"{fleet} view {done}"]
    assert cli.next_steps(_folder(tmp_path / "no-rrd", rows=True, rrd=False)) == [
        f"{fleet} report {tmp_path / 'no-rrd'}"]
    # a run that failed at start-up: its log, and no report of a trace without rows
    failed = _folder(tmp_path / "failed", rows=False, rrd=False, logs=("world.log", "vehicle-asc1.log"))
    log = failed / "logs" / "vehicle-asc1.log"
    reason = f"vehicle-asc1 exited with code 3: ValueError: boom (log: {log})"
    assert cli.next_steps(failed, failed=True, reason=reason) == [f"tail -n 40 {log}"]
    assert cli.next_steps(failed, failed=True, reason="world process lost") == [f"tail -n 40 {failed}/logs/*.log"]
    # a run that failed mid-way: its log first, then what its rows can show
    mid = _folder(tmp_path / "mid", rows=True, rrd=True, logs=("world.log",))
    assert cli.next_steps(mid, failed=True, reason=f"(see {mid / 'logs' / 'world.log'})") == [
        f"tail -n 40 {mid / 'logs' / 'world.log'}", f"{fleet} report {mid}", f"{fleet} view {mid}"]
