"""Presets (fleet/scenario/presets.py): named sets of key overrides applied before ``--set``.

Checked against the thesis's text (the literal preset's keys, written out here from §4.2, (3.26),
(4.44)–(4.58), Table B1, (5.8)–(5.10)), against the scenario files themselves (what a preset must
leave alone), and on a real fleet (the processes get the preset's keys).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import tomllib
from procs import fleet_cmd

from fleet import cli
from fleet.scenario.config import dump_scenario, load_scenario, preset_changes, read_raw
from fleet.scenario.presets import PRESETS
from fleet.scenario.schema import ScenarioError, to_plain

# every bundled scenario of the thesis's chapter 6 (1a–5 and the variants of 3a and 4)
THESIS_SCENARIOS = ("1a", "1b", "2a", "2b", "3a", "3a-cw", "3a-modem", "3b", "4-current", "4a-i", "4a-ii", "4b",
                    "5")


def _with_mhe(v) -> bool:
    return v.mhe.enabled


def read_scenario_controller(name, vid):
    """The outer loop of vehicle ``vid`` as the bundled file has it (no preset)."""
    return load_scenario(name).vehicle(vid).controller


@pytest.mark.parametrize("name", THESIS_SCENARIOS)
def test_every_thesis_scenario_loads_in_the_literal_preset_as_the_thesis_writes_it(name):
    sc = load_scenario(name, preset="thesis")
    assert sc.plant.sway_kinematics is False  # (3.26) as printed
    assert sc.cooperation.deadband == 0.0  # (5.8)–(5.10), no dead zone
    for v in sc.vehicles:
        assert v.controller.value == "lmpc"
        assert v.inner.coupling is False  # (4.42)
        assert v.observer.sway.value == "none" and v.observer.kc == (1.0, 1.0)  # (4.52), Table B1
        if _with_mhe(v):
            assert v.mhe.model.value == "kinematic" and v.mhe.arrival_cost is False
            assert v.observer.position_input.value == "mhe"  # (4.49)
        else:  # a vehicle without an MHE is not given its keys
            assert v.observer.position_input.value == "measurement"


@pytest.mark.parametrize("name", THESIS_SCENARIOS)
def test_every_thesis_scenario_loads_in_thesis_41_with_only_its_changes(name):
    literal, sc = load_scenario(name, preset="thesis"), load_scenario(name, preset="thesis-41")
    bundled = read_raw(name)[0].get("cooperation", {}).get("deadband", 0.0)
    assert sc.cooperation.deadband == bundled  # the file's own dead zone
    for lv, v in zip(literal.vehicles, sc.vehicles, strict=True):
        assert v.inner.coupling is True and v.inner.sway.value == "model"  # (4.41) with its own v̂
        assert v.observer.kc == ((0.1, 0.1) if _with_mhe(v) else (1.0, 1.0))
        assert v.controller == read_scenario_controller(name, v.id)  # the scenario's own outer loop
        # everything else as the literal preset
        same = {k: x for k, x in to_plain(v).items() if k not in ("inner", "observer", "controller")}
        assert same == {k: x for k, x in to_plain(lv).items() if k not in ("inner", "observer", "controller")}
        assert dict(to_plain(v.observer), kc=None) == dict(to_plain(lv.observer), kc=None)


def test_set_wins_over_the_preset_and_the_preset_over_the_file():
    sc = load_scenario("4b", preset="thesis", overrides=(("vehicles.auv2.inner.coupling", True),
                                                         ("vehicles.auv2.inner.sway", "model"),
                                                         ("cooperation.deadband", 0.002)))
    assert [v.inner.coupling for v in sc.vehicles] == [False, True, False]
    assert sc.cooperation.deadband == 0.002
    assert load_scenario("1b", preset="thesis", controller="flc").vehicles[0].controller.value == "flc"


def test_a_preset_in_the_file_is_the_same_as_on_the_command_line(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('[scenario]\nextends = "4b"\npreset = "thesis"\nname = "4b"\n', encoding="utf-8")
    assert dump_scenario(load_scenario(str(f))) == dump_scenario(load_scenario("4b", preset="thesis"))
    # --preset replaces the file's; "default" undoes it
    assert dump_scenario(load_scenario(str(f), preset="default")) == dump_scenario(load_scenario("4b"))
    assert dump_scenario(load_scenario(str(f), preset="thesis-41")) == dump_scenario(
        load_scenario("4b", preset="thesis-41"))
    # the resolved scenario carries the keys, not the name: it loads back to itself
    resolved = tmp_path / "resolved.toml"
    resolved.write_text(dump_scenario(load_scenario(str(f), overrides=(("cooperation.deadband", 0.001),))))
    assert "preset" not in tomllib.loads(resolved.read_text())["scenario"]
    assert load_scenario(str(resolved)).cooperation.deadband == 0.001


def test_an_unknown_preset_is_one_line_naming_the_file_and_key(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text('[scenario]\nextends = "4b"\npreset = "thesys"\n', encoding="utf-8")
    with pytest.raises(ScenarioError) as e:
        load_scenario(str(f))
    assert (e.value.file, e.value.key) == (str(f), "scenario.preset") and "'thesys'" in e.value.reason
    assert cli.main(["show", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "scenario.preset: unknown preset 'thesys' (choose from default, thesis, " in err
    res = subprocess.run(fleet_cmd("run", "4b", "--preset", "nope", "--out", str(tmp_path / "run")),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "--preset: unknown preset 'nope'" in res.stderr
    assert not (tmp_path / "run").exists()  # nothing started


# the literal preset on 4b, key by key, as the thesis writes it (docs/experiments.md, docs/decisions.md)
LITERAL_4B = {
    "plant.sway_kinematics": (True, False),
    "vehicles.auv2.mhe.model": ("dynamic", "kinematic"),
    "vehicles.auv2.mhe.arrival_cost": (True, False),
    "vehicles.auv2.mhe.tol": (1e-6, 1e-8),
    "vehicles.auv2.observer.kc": ([0.25, 0.25], [1.0, 1.0]),
    "vehicles.auv2.observer.position_input": ("measurement", "mhe"),
    "cooperation.deadband": (0.005, 0.0),
    **{f"vehicles.{v}.observer.sway": ("model", "none") for v in ("auv1", "auv2", "auv3")},
    **{f"vehicles.{v}.inner.coupling": (True, False) for v in ("auv1", "auv2", "auv3")},
    **{f"vehicles.{v}.mpc.solver": (None, "fatrop") for v in ("auv1", "auv2", "auv3")},  # converged, as IPOPT
}


def test_show_lists_each_key_the_preset_changes_old_new_and_why(capsys):
    preset, changes = preset_changes("4b", preset="thesis")
    assert preset is PRESETS["thesis"]
    assert {c.key: (c.old, c.new) for c in changes} == LITERAL_4B
    assert cli.main(["show", "--preset", "thesis", "4b"]) == 0
    out = capsys.readouterr().out
    assert "#   plant.sway_kinematics: true → false  ((3.26) as printed" in out
    assert '#   vehicles.auv2.observer.kc: [0.25, 0.25] → [1.0, 1.0]  (Table B1' in out
    assert tomllib.loads(out) == tomllib.loads(dump_scenario(load_scenario("4b", preset="thesis")))
    # on 5 the literal preset also puts back the L-MPC; thesis-41 keeps 5's variable target, 4b's coupling and
    # the dead zone
    assert "vehicles.auv2.controller" in {c.key for c in preset_changes("5", preset="thesis")[1]}
    _, c5 = preset_changes("5", preset="thesis-41")
    keys = {c.key for c in c5}
    assert "vehicles.auv2.controller" not in keys and "cooperation.deadband" not in keys
    assert not any(k.endswith("inner.coupling") for k in keys)
    assert {c.key: c.new for c in c5 if c.key.endswith("observer.kc")} == {"vehicles.auv2.observer.kc": [0.1, 0.1]}
    # every key has its reason, and no preset key is left without one
    assert all(pk.why.strip() for p in PRESETS.values() for pk in p.keys)


@pytest.mark.timeout(120)
def test_a_real_fleet_runs_in_the_literal_preset(tmp_path):
    """The processes get the preset's keys: the run's scenario.toml is `fleet show --preset`'s, and
    AUV2 runs the kinematic MHE with the observer (a current estimate), not the sway-aware MHE."""
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "-q", "run", "4b", "--preset", "thesis", "--duration",
                          "5", "--out", str(out), "--no-rrd"], capture_output=True, text=True, timeout=110)
    assert res.returncode == 0, res.stderr
    ran = tomllib.loads((out / "scenario.toml").read_text())
    assert ran == tomllib.loads(dump_scenario(load_scenario("4b", preset="thesis", duration_s=5.0)))
    auv2 = json.loads((out / "metrics.json").read_text())["vehicles"]["auv2"]
    assert auv2["mhe_solves"] == 50 and auv2["mhe_failures"] == 0  # every 0.1 s for 5 s
    assert "current_error_final_mps" in auv2
