"""Scenarios that extend another (fleet/scenario/extends.py) and ``fleet new`` (fleet/scenario/template.py).

Each merge rule is checked against a hand-written single file that says the same (a second route
to the same scenario); chains, cycles and every bad ``extends`` / ``remove`` end in one line with
the file and the key; ``fleet show`` of an extending file loads back to itself; the bundled files
that extend repeat nothing of their base (dropping any key they set changes the scenario); the file
``fleet new`` writes loads as its base, also with every commented key uncommented.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest
from procs import fleet_cmd

from fleet import cli
from fleet.scenario.config import bundled_names, dump_scenario, load_scenario
from fleet.scenario.schema import ScenarioError
from fleet.scenario.template import write_new

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

BASE = """
[scenario]
name = "base"
duration_s = 20.0
seed = 3

[time]
control_step_s = 0.1

[cooperation]
enabled = true
epsilon = 0.02

[[cooperation.formation]]
from_gamma = 0.0
offsets = { a = 0.0, b = 0.1 }

[[obstacles]]
center = [10.0, 10.0]
radius = 1.0

[[obstacles]]
center = [-10.0, 10.0]
radius = 2.0

[defaults.vehicle]
model = "mares"
path = { type = "circle", center = [0.0, 0.0] }
speed = { gamma_rate = [0.03] }
mpc = { horizon = 8, tol = 1e-5 }

[[vehicles]]
id = "a"
start = [30.0, 0.0, 1.5707963267948966]
path = { radius = 30.0 }
sensors = { sigma2_x_m2 = 0.1, sigma2_y_m2 = 0.1 }

[[vehicles]]
id = "b"
start = [35.0, 0.0, 1.5707963267948966]
path = { radius = 35.0 }
"""


def write(folder: Path, name: str, text: str) -> str:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return str(path)


def same(extending: str, flat: str) -> None:
    """The extending file and the flat one resolve to the same bytes (and the same scenario)."""
    a, b = load_scenario(extending), load_scenario(flat)
    assert dump_scenario(a) == dump_scenario(b)
    assert a == b


def error(spec: str, **kwargs) -> ScenarioError:
    with pytest.raises(ScenarioError) as exc:
        load_scenario(spec, **kwargs)
    assert "\n" not in str(exc.value)
    return exc.value


# -- the merge rules, each against the single file that says the same ----------------------------
def test_tables_merge_key_by_key_and_arrays_replace(tmp_path):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "base.toml"
name = "ext"
[time]
tick_s = 0.02              # control_step_s = 0.1 stays the base's
[cooperation]
k_xi = 0.4                 # epsilon = 0.02 and the formation stay
[[obstacles]]              # replaces both of the base's
center = [0.0, 50.0]
radius = 3.0
""")
    flat = BASE.replace('name = "base"', 'name = "ext"').replace(
        "control_step_s = 0.1", "control_step_s = 0.1\ntick_s = 0.02").replace(
        "epsilon = 0.02", "epsilon = 0.02\nk_xi = 0.4")
    flat = re.sub(r"\[\[obstacles\]\].*?radius = 2.0\n", "[[obstacles]]\ncenter = [0.0, 50.0]\nradius = 3.0\n",
                  flat, flags=re.S)
    same(ext, write(tmp_path, "flat.toml", flat))
    sc = load_scenario(ext)
    assert (sc.time.tick_s, sc.time.control_step_s) == (0.02, 0.1)
    assert (sc.cooperation.k_xi, sc.cooperation.epsilon) == (0.4, 0.02)
    assert [o.radius for o in sc.obstacles] == [3.0]


def test_vehicles_are_matched_by_id_and_a_new_id_adds_one(tmp_path):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "base.toml"
[[vehicles]]
id = "b"
controller = "mpc"
sensors = { sigma2_psi_rad2 = 0.01 }
[[vehicles]]
id = "c"                   # a third vehicle, from the base's [defaults.vehicle]
start = [40.0, 0.0, 1.5707963267948966]
path = { radius = 40.0 }
[[vehicles]]
id = "a"
sensors = { sigma2_x_m2 = 0.2 }   # sigma2_y_m2 = 0.1 stays
[[cooperation.formation]]
from_gamma = 0.0
offsets = { a = 0.0, b = 0.1, c = 0.2 }
""")
    flat = BASE.replace("sensors = { sigma2_x_m2 = 0.1, sigma2_y_m2 = 0.1 }",
                        "sensors = { sigma2_x_m2 = 0.2, sigma2_y_m2 = 0.1 }").replace(
        "offsets = { a = 0.0, b = 0.1 }", "offsets = { a = 0.0, b = 0.1, c = 0.2 }") + """
controller = "mpc"
sensors = { sigma2_psi_rad2 = 0.01 }
[[vehicles]]
id = "c"
start = [40.0, 0.0, 1.5707963267948966]
path = { radius = 40.0 }
"""
    same(ext, write(tmp_path, "flat.toml", flat))
    sc = load_scenario(ext)
    assert sc.vehicle_ids == ("a", "b", "c")  # the base's order, then the new ones
    assert sc.vehicle("c").model.value == "mares" and sc.vehicle("c").mpc.horizon == 8


def test_a_path_of_another_type_and_a_speed_in_the_other_unit_replace_whole(tmp_path):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "base.toml"
[cooperation]
enabled = false
[[vehicles]]
id = "a"
path = { type = "line", origin = [0.0, 0.0], direction = [1.0, 0.0] }   # no centre, no radius left
speed = { mps = 1.0 }                                                   # no gamma_rate left
[defaults.vehicle]
mpc = { horizon = 6 }      # tol = 1e-5 stays
""")
    sc = load_scenario(ext)
    a = sc.vehicle("a")
    assert (a.path.type.value, a.path.center, a.path.radius, a.path.origin) == ("line", None, None, (0.0, 0.0))
    assert (a.speed.mps, a.speed.gamma_rate) == (1.0, None)
    assert sc.vehicle("b").path.radius == 35.0 and sc.vehicle("b").speed.gamma_rate == (0.03,)
    assert (a.mpc.horizon, a.mpc.tol) == (6, 1e-5)


def test_vehicle_groups_are_matched_by_their_id_pattern(tmp_path):
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "scale-64"
name = "scale-5"
[[vehicle_groups]]
id = "m{i:02d}"
count = 5
vehicle = { mpc = { horizon = 6 } }
""")
    sc = load_scenario(ext)
    assert sc.vehicle_ids == ("m01", "m02", "m03", "m04", "m05")
    assert [e for e in sc.cooperation.edges] == [("m01", "m02"), ("m02", "m03"), ("m03", "m04"), ("m04", "m05"),
                                                 ("m05", "m01")]
    assert {v.mpc.horizon for v in sc.vehicles} == {6} and sc.vehicle("m05").path.origin == (0.0, 40.0)
    scale64 = load_scenario("scale-64")
    assert sc.vehicle("m03").start == scale64.vehicle("m03").start  # the layout's other keys are scale-64's


def test_a_group_of_another_layout_replaces_the_base_group_whole(tmp_path):
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "scale-64"
[[vehicle_groups]]
id = "m{i:02d}"
count = 3
layout = "circles"           # no origin, direction or start_across_m of scale-64's lines left
center = [0.0, 0.0]
radius_m = 30.0
spacing_m = 5.0
""")
    sc = load_scenario(ext)
    assert [v.path.radius for v in sc.vehicles] == [30.0, 35.0, 40.0]
    assert [v.start[:2] for v in sc.vehicles] == [(30.0, 0.0), (35.0, 0.0), (40.0, 0.0)]  # on the circles
    assert sc.cooperation.edges == ()  # the group's edges = "ring" went with it: the complete graph


def test_remove_takes_keys_vehicles_and_tables_out_of_the_base(tmp_path):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", """
[scenario]
extends = "base.toml"
remove = ["obstacles", "cooperation", "vehicles.b", "vehicles.a.sensors", "time.control_step_s"]
""")
    flat = re.sub(r"\[cooperation\].*?offsets = \{ a = 0.0, b = 0.1 \}\n", "", BASE, flags=re.S)
    flat = re.sub(r"\[\[obstacles\]\].*?radius = 2.0\n", "", flat, flags=re.S)
    flat = flat.replace("sensors = { sigma2_x_m2 = 0.1, sigma2_y_m2 = 0.1 }\n", "").replace(
        "control_step_s = 0.1\n", "")
    flat = flat[:flat.index('[[vehicles]]\nid = "b"')]
    same(ext, write(tmp_path, "flat.toml", flat))
    sc = load_scenario(ext)
    assert sc.vehicle_ids == ("a",) and not sc.cooperation.enabled and sc.obstacles == ()
    assert sc.time.control_step_s == 0.2 and sc.vehicle("a").sensors.sigma2_x_m2 == 0.0  # the schema's defaults


def test_a_chain_of_files_in_folders_resolves_paths_from_each_file(tmp_path):
    write(tmp_path, "lib/base.toml", BASE)
    write(tmp_path, "lib/mid.toml", '[scenario]\nextends = "base.toml"\nduration_s = 30.0\n')
    top = write(tmp_path, "runs/top.toml", '[scenario]\nextends = "../lib/mid.toml"\nname = "top"\n')
    sc = load_scenario(top)
    assert (sc.scenario.name, sc.scenario.duration_s, sc.scenario.seed) == ("top", 30.0, 3)
    absolute = write(tmp_path, "abs.toml", f'[scenario]\nextends = "{tmp_path / "lib" / "mid.toml"}"\nname = "top"\n')
    assert load_scenario(absolute) == sc


def test_show_prints_the_resolved_scenario_which_loads_back_to_itself(tmp_path, capsys):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", '[scenario]\nextends = "base.toml"\nremove = ["vehicles.b", "cooperation"]\n'
                '[cooperation]\nenabled = false\n[[vehicles]]\nid = "a"\ncontroller = "flc"\n')
    assert cli.main(["show", ext]) == 0
    out = capsys.readouterr().out
    shown = tomllib.loads(out)
    assert "extends" not in shown["scenario"] and "remove" not in shown["scenario"]
    assert "defaults" not in shown and [v["id"] for v in shown["vehicles"]] == ["a"]
    back = write(tmp_path, "back.toml", out)
    assert load_scenario(back) == load_scenario(ext)
    assert dump_scenario(load_scenario(back)) == out


def test_overrides_apply_to_the_merged_scenario(tmp_path):
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", '[scenario]\nextends = "base.toml"\n')
    sc = load_scenario(ext, overrides=(("vehicles.b.flc.delta_m", -0.3),), seed=9, controller="flc")
    assert sc.vehicle("b").flc.delta_m == -0.3 and sc.scenario.seed == 9
    assert {v.controller.value for v in sc.vehicles} == {"flc"}


# -- bad input: one line naming the file and the key ------------------------------------------
@pytest.mark.parametrize(("scenario", "key", "reason"), [
    ("extends = 5", "scenario.extends", "expected a bundled scenario name or a .toml file, got 5"),
    ('extends = ["1a"]', "scenario.extends", "expected a bundled scenario name or a .toml file, got ['1a']"),
    ('extends = "7"', "scenario.extends", "'7' is not a bundled scenario (bundled: 1a, "),
    ('extends = "../1a"', "scenario.extends", "'../1a' is not a bundled scenario"),
    ('extends = "nothere.toml"', "scenario.extends", "no such scenario file"),
    ('remove = ["obstacles"]', "scenario.remove", "only in a file that extends another (scenario.extends)"),
    ('extends = "1a"\nremove = "obstacles"', "scenario.remove", "expected an array of dotted keys of the base"),
    ('extends = "1a"\nremove = ["obstacles"]', "scenario.remove[0]", "'obstacles' is not set in scenarios/1a.toml"),
    ('extends = "1a"\nremove = ["vehicles.asc2"]', "scenario.remove[0]",
     "no vehicle 'asc2' in scenarios/1a.toml (vehicles there: asc1)"),
    ('extends = "3a"\nremove = ["cooperation.formation.0"]', "scenario.remove[0]",
     "'formation' is an array: remove it whole or replace it"),
    ('extends = "1a"\nremove = ["vehicles..flc"]', "scenario.remove[0]", "malformed key 'vehicles..flc'"),
])
def test_bad_extends_and_remove_name_the_file_and_key(tmp_path, scenario, key, reason):
    spec = write(tmp_path, "bad.toml", f"[scenario]\n{scenario}\n")
    exc = error(spec)
    assert (exc.file, exc.key) == (spec, key) and reason in exc.reason


def test_a_vehicle_of_an_extending_file_needs_its_id(tmp_path):
    spec = write(tmp_path, "bad.toml", '[scenario]\nextends = "1a"\n[[vehicles]]\ncontroller = "flc"\n')
    exc = error(spec)
    assert (exc.key, exc.reason.split(" (")[0]) == ("vehicles[0].id", "needed in a file that extends another")


def test_a_cycle_is_an_error_naming_the_files(tmp_path):
    a = write(tmp_path, "a.toml", '[scenario]\nextends = "sub/b.toml"\nname = "a"\n')
    write(tmp_path, "sub/b.toml", '[scenario]\nextends = "../a.toml"\n')
    exc = error(a)
    b = str(tmp_path / "sub" / "b.toml")
    assert exc.file == b and exc.key == "scenario.extends"
    assert exc.reason == f"extends itself through a cycle: {a} -> {b} -> {a}"
    me = write(tmp_path, "me.toml", '[scenario]\nextends = "me.toml"\n')
    assert error(me).reason == f"extends itself through a cycle: {me} -> {me}"


def test_an_error_is_reported_on_the_file_that_makes_it(tmp_path):
    write(tmp_path, "base.toml", BASE.replace("horizon = 8", "horizon = 0"))  # wrong in the base already
    ext = write(tmp_path, "ext.toml", '[scenario]\nextends = "base.toml"\nname = "ext"\n')
    exc = error(ext)
    assert (exc.file, exc.key) == (str(tmp_path / "base.toml"), "vehicles[0].mpc.horizon")
    write(tmp_path, "base.toml", BASE)
    ext = write(tmp_path, "ext.toml", '[scenario]\nextends = "base.toml"\n[[vehicles]]\nid = "c"\n'
                'start = [0.0, 0.0, 0.0]\npath = { radius = 20.0 }\n')
    exc = error(ext)  # the base is fine; the vehicle added has no formation offset
    assert (exc.file, exc.key, exc.reason) == (ext, "cooperation.formation[0].offsets", "no offset for c (give every "
                                               "vehicle one)")
    exc = error(write(tmp_path, "ok.toml", '[scenario]\nextends = "base.toml"\n'),
                overrides=(("vehicles.a.mpc.horizon", 0),))  # a --set on the file that was loaded
    assert exc.file == str(tmp_path / "ok.toml")


def test_bad_extends_through_the_cli_is_one_line_and_exit_2(tmp_path):
    spec = write(tmp_path, "bad.toml", '[scenario]\nextends = "nosuch"\nname = "x"\n')
    res = subprocess.run(fleet_cmd("show", spec), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr == (f"fleet: error: {spec}: scenario.extends: 'nosuch' is not a bundled scenario (bundled: "
                          f"{', '.join(bundled_names())}) nor a .toml file\n")


# -- the bundled files -------------------------------------------------------------------------
EXTENDING = [n for n in bundled_names() if "extends" in tomllib.loads(
    (Path(__file__).parents[1] / "scenarios" / f"{n}.toml").read_text(encoding="utf-8"))["scenario"]]


def _leaves(table: dict, prefix: tuple = ()) -> list[tuple]:
    """The key paths an extending file sets: leaves of its tables, a [[vehicles]] entry's keys
    (by index), every other array whole."""
    out = []
    for key, value in table.items():
        if isinstance(value, dict):
            out += _leaves(value, (*prefix, key))
        elif key in ("vehicles", "vehicle_groups") and not prefix:
            for i, entry in enumerate(value):
                out += [(key, i, *p) for p in _leaves(entry) if p != ("id",)]
        elif (*prefix, key) != ("scenario", "extends"):
            out.append((*prefix, key))
    return out


def _without(raw: dict, path: tuple) -> dict:
    out = copy.deepcopy(raw)
    table = out
    for part in path[:-1]:
        table = table[part]
    del table[path[-1]]
    return out


def test_several_bundled_scenarios_extend_another():
    assert {"2a", "3a-cw", "3a-modem", "4-current", "4a-ii", "5", "5-lost", "6c", "scale-16"} <= set(EXTENDING)


@pytest.mark.parametrize("name", EXTENDING)
def test_a_bundled_extension_repeats_nothing_of_its_base(tmp_path, name):
    """Every key a bundled extending file sets matters: without it the scenario is another (or invalid)."""
    import tomli_w

    own = tomllib.loads((Path(__file__).parents[1] / "scenarios" / f"{name}.toml").read_text(encoding="utf-8"))
    base = own["scenario"]["extends"]
    assert not base.endswith(".toml")  # bundled files extend bundled names
    resolved = dump_scenario(load_scenario(name))
    paths = _leaves(own)
    assert paths
    for path in paths:
        spec = write(tmp_path, f"{name}.toml", tomli_w.dumps(_without(own, path)))
        try:
            other = dump_scenario(load_scenario(spec))
        except ScenarioError:
            continue
        assert other != resolved, f"{name}: {'.'.join(map(str, path))} repeats {base}'s value"


def test_5_lost_is_5_with_the_fault_and_its_cooperation_keys():
    own = tomllib.loads((Path(__file__).parents[1] / "scenarios" / "5-lost.toml").read_text(encoding="utf-8"))
    assert own["scenario"]["extends"] == "5"
    assert set(own) == {"scenario", "faults", "cooperation", "defaults"}
    lost, five = load_scenario("5-lost"), load_scenario("5")
    assert lost.faults.events[0].vehicle == "auv3" and five.faults.events == ()
    assert (lost.cooperation.max_silence_s, lost.cooperation.neighbour_timeout_s) == (5.0, 15.0)
    assert lost.obstacles == five.obstacles and lost.cooperation.formation == five.cooperation.formation
    assert [v.mhe for v in lost.vehicles] == [v.mhe for v in five.vehicles]


def test_list_shows_the_description_of_every_bundled_file(capsys):
    assert cli.main(["list"]) == 0
    rows = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    assert rows["5-lost"] == "as 5, AUV3 crashes at 120 s: the other two keep their formation to the end"
    assert all(rows[n] == load_scenario(n).scenario.description for n in bundled_names())


# -- fleet new ---------------------------------------------------------------------------------
SETTING = re.compile(r"^# (\[\[?[a-z_.]+\]\]?(\s|$)|[a-z_0-9]+ = )")


def _uncommented(text: str) -> str:
    """The file with every commented setting (``# key = value``, ``# [table]``) uncommented."""
    return "\n".join(line[2:] if SETTING.match(line) else line for line in text.splitlines()) + "\n"


def _as_base(spec: str, base: str) -> None:
    """``spec`` resolves as ``base`` but for its name and description."""
    sc, b = load_scenario(spec), load_scenario(base)
    assert sc.scenario.name != b.scenario.name and sc.scenario.description != b.scenario.description
    renamed = dataclasses.replace(sc.scenario, name=b.scenario.name, description=b.scenario.description)
    assert dataclasses.replace(sc, scenario=renamed) == b


@pytest.mark.parametrize("base", bundled_names())
def test_new_writes_a_commented_file_that_loads_as_its_base(tmp_path, monkeypatch, base):
    monkeypatch.chdir(tmp_path)
    path = write_new("mine", base=base)
    assert path == Path("mine.toml")
    text = path.read_text(encoding="utf-8")
    assert len(text.splitlines()) < 80
    raw = tomllib.loads(text)
    assert raw == {"scenario": {"extends": base, "name": "mine", "description": f"{base}, changed"}}
    _as_base("mine.toml", base)
    settings = [line for line in text.splitlines() if SETTING.match(line)]
    assert len(settings) > 15 and all("# " in line[2:] or line.startswith("# [") or "id = " in line
                                      for line in settings)  # each key with its meaning
    write(tmp_path, "all.toml", _uncommented(text))  # every key shown is the base's value
    _as_base("all.toml", base)


def test_new_changes_a_value_where_the_file_says(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = write_new("fast", base="3a").read_text(encoding="utf-8")
    text = _uncommented(text).replace("horizon = 10", "horizon = 7").replace("duration_s = 270.0", "duration_s = 9.0")
    sc = load_scenario(write(tmp_path, "fast.toml", text))
    assert sc.scenario.duration_s == 9.0 and sc.vehicle("auv1").mpc.horizon == 7
    assert load_scenario("fast.toml").vehicle("asc1").mpc.horizon == 10  # only the vehicle shown changed


def test_new_from_a_file_extends_it_by_its_relative_path(tmp_path, monkeypatch):
    write(tmp_path, "lib/base.toml", BASE)
    (tmp_path / "work" / "sub").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "work")
    path = write_new("sub/mine.toml", base="../lib/base.toml")
    assert tomllib.loads(path.read_text())["scenario"]["extends"] == "../../lib/base.toml"
    _as_base("sub/mine.toml", "../lib/base.toml")


def test_new_refuses_to_overwrite_and_bad_names(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text("keep me\n")
    assert cli.main(["new", "mine", "--from", "3a"]) == 2
    err = capsys.readouterr().err
    assert err == "fleet: error: mine.toml: exists: not overwritten (choose another name, or remove the file)\n"
    assert (tmp_path / "mine.toml").read_text() == "keep me\n"
    assert cli.main(["new", "my file", "--from", "3a"]) == 2
    assert capsys.readouterr().err.startswith("fleet: error: my file.toml: scenario.name: must be a non-empty name")
    assert cli.main(["new", "other", "--from", "nosuch"]) == 2
    assert capsys.readouterr().err.startswith("fleet: error: nosuch: not a bundled scenario")
    assert not (tmp_path / "other.toml").exists() and not (tmp_path / "my file.toml").exists()


def test_new_through_the_cli_writes_a_file_fleet_show_loads(tmp_path):
    res = subprocess.run(fleet_cmd("new", "survey", "--from", "3a"), cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0 and res.stderr == "" and "survey.toml" in res.stdout
    show = subprocess.run(fleet_cmd("show", "survey.toml"), cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert show.returncode == 0 and tomllib.loads(show.stdout)["scenario"]["name"] == "survey"
    again = subprocess.run(fleet_cmd("new", "survey", "--from", "1a"), cwd=tmp_path, capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and len(again.stderr.splitlines()) == 1 and "Traceback" not in again.stderr
    assert tomllib.loads((tmp_path / "survey.toml").read_text())["scenario"]["extends"] == "3a"
