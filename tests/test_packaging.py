"""Packaging and command-line conventions: ``python -m fleet``, ``--version``, log levels with
choices and ``-v``/``-q``, safe ASCII ids and names, and the resolved scenario as valid TOML that
reads back to the same scenario for every bundled one."""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import replace
from importlib.metadata import version
from pathlib import Path

import pytest

from fleet.cli import LOG_LEVELS, build_parser, resolve_log_level
from fleet.scenario.config import bundled_names, dump_scenario, load_scenario

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def fleet_module(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet", *args], capture_output=True, text=True, timeout=timeout)


def one_error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_python_m_fleet_and_version() -> None:
    res = fleet_module("--version")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"fleet (cpf-fleet) {version('cpf-fleet')}"
    res = fleet_module("list")
    assert res.returncode == 0 and set(bundled_names()) <= {ln.split()[0] for ln in res.stdout.splitlines()}


@pytest.mark.parametrize("level", ["foo", "basic_format", "warn"])
def test_log_level_outside_the_choices_is_bad_input(level: str) -> None:
    line = one_error_line(fleet_module("--log-level", level, "list"))
    assert "--log-level: invalid choice" in line
    line = one_error_line(fleet_module("run", "1b", "--log-level", level))
    assert line.startswith("fleet run: error: argument --log-level: invalid choice")


def test_verbosity_maps_to_log_levels() -> None:
    p = build_parser()

    def level(*argv: str) -> str:
        return resolve_log_level(p.parse_args(list(argv)))

    w = LOG_LEVELS.index("WARNING")
    for n in range(4):  # each -v one level down, each -q one up, clamped at the ends
        assert level(*["-v"] * n, "list") == LOG_LEVELS[max(0, w - n)]
        assert level("list", *["-q"] * n) == LOG_LEVELS[min(len(LOG_LEVELS) - 1, w + n)]
    assert level("-v", "run", "1b", "-v") == "DEBUG"  # before and after the command add up
    assert level("-v", "-q", "run", "1b") == "WARNING"
    assert level("--log-level", "info", "run", "1b") == "INFO"  # case-insensitive
    assert level("-q", "run", "1b", "--log-level", "debug") == "DEBUG"  # an explicit level wins
    # what a batch hands to each `fleet run`
    from fleet.analysis.experiments import _run_argv
    from fleet.cli import options_of

    opts = options_of(["-vv", "sweep", "1b", "--grid", "channel.extra_delay_s=0"])
    argv = _run_argv(opts.scenario, opts.batch, (), seed=1)
    assert argv[argv.index("--log-level") + 1] == "DEBUG"


def test_non_ascii_vehicle_id_is_refused_in_one_line(tmp_path: Path) -> None:
    line = one_error_line(fleet_module("show", "1b", "--set", 'vehicles.asc1.id="asc1é"'))
    assert line == ("fleet: error: scenarios/1b.toml: vehicles[0].id: must be a non-empty name of ASCII letters, "
                    "digits, '-' and '_', got 'asc1é' ('é' not allowed)")
    text = (ROOT / "scenarios" / "1b.toml").read_text().replace('id = "asc1"', 'id = "asc 1"')
    (tmp_path / "bad.toml").write_text(text)
    line = one_error_line(fleet_module("run", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "out")))
    assert f"{tmp_path / 'bad.toml'}: vehicles[0].id:" in line and "(' ' not allowed)" in line
    assert not (tmp_path / "out").exists()
    line = one_error_line(fleet_module("show", "1b", "--set", 'scenario.name="1b/x"'))
    assert "scenario.name: must be a non-empty name" in line and "('/' not allowed)" in line


@pytest.mark.parametrize("name", bundled_names())
def test_resolved_scenario_round_trips(name: str, tmp_path: Path) -> None:
    sc = load_scenario(name)
    text = dump_scenario(sc)
    tomllib.loads(text)  # valid TOML
    (tmp_path / "s.toml").write_text(text, encoding="utf-8")
    assert load_scenario(str(tmp_path / "s.toml")) == sc


def test_awkward_strings_and_link_keys_round_trip(tmp_path: Path) -> None:
    """Quotes, backslashes, newlines and non-ASCII text in a description; per-link keys with
    '->' and '*' (not bare TOML keys): the writer quotes and escapes them."""
    sc = load_scenario("3a", overrides=(("channel.links", {"auv1->asc1": {"loss_probability": 0.5},
                                                           "*->auv2": {"extra_delay_s": 1.0}}),))
    sc = replace(sc, scenario=replace(sc.scenario, description='say "γ" \\ then\nnewline\ttab ü'))
    text = dump_scenario(sc)
    assert re.search(r'^\[channel\.links\."auv1->asc1"\]$', text, re.M), text
    (tmp_path / "s.toml").write_text(text, encoding="utf-8")
    back = load_scenario(str(tmp_path / "s.toml"))
    assert back == sc and back.scenario.description == sc.scenario.description


def test_license_and_build_requirements() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "cpf-fleet contributors" in text
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT" and meta["project"]["license-files"] == ["LICENSE"]
    # PEP 639 license expressions need setuptools >= 77
    req = next(r for r in meta["build-system"]["requires"] if r.startswith("setuptools"))
    m = re.fullmatch(r"setuptools>=(\d+)(\.\d+)*", req)
    assert m and int(m[1]) >= 77, req
    assert any(d.startswith("tomli-w") for d in meta["project"]["dependencies"])
