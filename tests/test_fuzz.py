"""Property-based fuzzing of the bad-input contract (docs/reliability.md).

Scenario files (bundled scenarios with keys set to arbitrary values, deleted or invented, and raw
byte mutations of their text) and ``--set`` values go through ``fleet show`` in process: every
case must end with exit 0 (and then the printed scenario loads back to itself) or exit 2 with one
line naming the file or option, never a traceback. A few cases go through the real CLI, and a
``slow`` test runs the fuzzed scenarios that validate as short fleets (exit 0/1/2 in bounded
time, no traceback in any output). Deterministic: ``derandomize=True``, fixed example counts.
"""

from __future__ import annotations

import contextlib
import copy
import io
import subprocess
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from procs import fleet_cmd, processes_mentioning

from fleet import cli
from fleet.scenario.config import dump_scenario, load_scenario, read_raw

pytestmark = pytest.mark.timeout(600)
NAMES = ("1b", "2a", "3a", "4a-i", "5")
RAW = {n: read_raw(n)[0] for n in NAMES}
FUZZ_DIR = Path(__file__).parent / ".fuzz"  # not tmp_path: a @given test runs many cases per test call


def _paths(table: object, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a raw scenario (tables, leaves, array elements)."""
    out = []
    if isinstance(table, dict):
        for k, v in table.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(table, list):
        for i, v in enumerate(table[:3]):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


PATHS = {n: _paths(raw) for n, raw in RAW.items()}
SAFE_TEXT = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
NUMBERS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 1e-300, 1e300, 1e-7, 1e5, -0.0, 100000, 2**63]),
)
SCALARS = st.one_of(NUMBERS, SAFE_TEXT, st.booleans())
VALUES = st.one_of(
    SCALARS,
    st.lists(st.one_of(NUMBERS, SAFE_TEXT), max_size=5),
    st.dictionaries(SAFE_TEXT, SCALARS, max_size=3),
)


@st.composite
def mutated(draw) -> tuple[str, dict]:
    """A bundled scenario's raw tables with 1–4 keys set, deleted or invented."""
    name = draw(st.sampled_from(NAMES))
    raw = copy.deepcopy(RAW[name])
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(PATHS[name]))
        parent = raw
        try:
            for p in path[:-1]:
                parent = parent[p]
        except (KeyError, IndexError, TypeError):
            continue
        op = draw(st.sampled_from(["set", "set", "set", "delete", "invent"]))
        with contextlib.suppress(KeyError, IndexError, TypeError):
            if op == "set":
                parent[path[-1]] = draw(VALUES)
            elif op == "delete":
                del parent[path[-1]]
            elif isinstance(parent, dict):
                parent[draw(SAFE_TEXT)] = draw(VALUES)
    return name, raw


def _show(args: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli.main(args)
        except SystemExit as exc:  # argparse
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


def _check(rc: int, out: str, err: str, names: tuple[str, ...]) -> None:
    assert "Traceback" not in err
    if rc == 0:
        assert err == ""
        again = load_scenario_text(out)
        assert dump_scenario(again) == out  # the printed scenario is what it loads to
    else:
        assert rc == 2, (rc, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fleet: error: "), err
        assert any(n in lines[0] for n in names), (names, lines[0])


def load_scenario_text(text: str):
    FUZZ_DIR.mkdir(exist_ok=True)
    path = FUZZ_DIR / "shown.toml"
    path.write_text(text, encoding="utf-8")
    return load_scenario(str(path))


def _write(raw: dict, name: str = "case.toml") -> Path | None:
    import tomli_w

    try:
        text = tomli_w.dumps(raw)
    except (TypeError, ValueError):  # a value TOML cannot hold (None, an int beyond 64 bits)
        return None
    FUZZ_DIR.mkdir(exist_ok=True)
    path = FUZZ_DIR / name
    path.write_text(text, encoding="utf-8")
    return path


FUZZ = settings(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@settings(FUZZ, max_examples=220)
@given(mutated())
def test_fuzzed_scenarios_validate_or_fail_in_one_line(case):
    _name, raw = case
    path = _write(raw)
    if path is None:
        return
    rc, out, err = _show(["show", str(path)])
    _check(rc, out, err, (str(path),))


@settings(FUZZ, max_examples=120)
@given(st.sampled_from(NAMES), st.data())
def test_fuzzed_set_values_validate_or_fail_in_one_line(name, data):
    path = data.draw(st.sampled_from(PATHS[name]))
    vids = [v["id"] for v in RAW[name]["vehicles"]]
    if path[0] == "vehicles" and len(path) > 2:  # vehicles.<id>.<key…>, or vehicles.*.<key…>
        key = ".".join(["vehicles", data.draw(st.sampled_from([*vids, "*", "nope"])), *map(str, path[2:])])
    else:
        key = ".".join(map(str, path))
    key = data.draw(st.sampled_from([key, key + ".x", key.upper(), key + "."]))
    value = data.draw(st.one_of(SAFE_TEXT, st.sampled_from(["nan", "inf", "-inf", "1e400", "[1, 2]", "{a = 1}",
                                                             '"x"', "true", "0", "-1", "1e-9", "[[1]]", ""])))
    rc, out, err = _show(["show", name, "--set", f"{key}={value}"])
    _check(rc, out, err, (f"scenarios/{name}.toml", "--set"))


@settings(FUZZ, max_examples=80)
@given(st.sampled_from(NAMES), st.data())
def test_fuzzed_bytes_validate_or_fail_in_one_line(name, data):
    """Raw byte edits of a bundled file: cut, insert, overwrite (non-UTF-8 bytes included)."""
    text = (Path(cli.__file__).parents[1] / "scenarios" / f"{name}.toml").read_bytes()
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        junk = data.draw(st.binary(min_size=0, max_size=6))
        cut = data.draw(st.integers(0, 8))
        text = text[:i] + junk + text[i + cut:]
    FUZZ_DIR.mkdir(exist_ok=True)
    path = FUZZ_DIR / "bytes.toml"
    path.write_bytes(text)
    rc, out, err = _show(["show", str(path)])
    _check(rc, out, err, (str(path),))


def test_a_few_fuzzed_files_through_the_real_cli(tmp_path):
    """The same contract with the process boundary: exit codes and stderr of ``fleet show``."""
    cases = [
        b"[scenario]\nname = 5\n",
        RAW_TEXT("1b").replace(b"radius = 30.0", b"radius = -inf"),
        RAW_TEXT("5").replace(b"[scenario]", b"[scenario]\n\xff\xfe"),
        RAW_TEXT("3a").replace(b'id = "auv2"', b'id = "auv1"'),
    ]
    for i, data in enumerate(cases):
        path = tmp_path / f"c{i}.toml"
        path.write_bytes(data)
        res = subprocess.run(fleet_cmd("show", str(path)), capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert str(path) in res.stderr and "Traceback" not in res.stderr


def RAW_TEXT(name: str) -> bytes:
    return (Path(cli.__file__).parents[1] / "scenarios" / f"{name}.toml").read_bytes()


@pytest.mark.slow
@settings(FUZZ, max_examples=12)
@given(mutated())
def test_fuzzed_scenarios_that_validate_run_as_short_fleets(case):
    """Every fuzzed scenario that validates runs 1 s as a real fleet: exit 0 or 1 (or 2) within
    180 s, no traceback in the CLI's output nor in any process's log, no process left."""
    _name, raw = case
    path = _write(raw, "run.toml")
    if path is None:
        return
    rc, _out, _err = _show(["show", str(path)])
    if rc != 0:
        return
    out = FUZZ_DIR / "run"
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    res = subprocess.run(fleet_cmd("run", str(path), "--duration", "1", "--no-rrd", "-q", "--out", str(out)),
                         capture_output=True, text=True, timeout=180)
    assert res.returncode in (0, 1, 2), (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    for log in (out / "logs").glob("*.log") if (out / "logs").is_dir() else ():
        assert "Traceback" not in log.read_text(errors="replace"), log
    assert not processes_mentioning(str(out))
