"""Scenario validation: every bad input is rejected with file, key and reason."""

from __future__ import annotations

import pytest

from fleet.scenario.config import Controller, apply_override, bundled_names, dump_scenario, load_scenario, parse_value
from fleet.scenario.schema import ScenarioError

GOOD = """
[scenario]
name = "t"
duration_s = 10.0

[[vehicles]]
id = "asc1"
model = "medusa"
start = [0.0, 0.0, 0.0]
[vehicles.path]
type = "circle"
center = [0.0, 0.0]
radius = 30.0
[vehicles.speed]
mps = 1.0
"""


def write(tmp_path, text: str):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return str(p)


def test_bundled_scenarios_load():
    names = bundled_names()
    assert {"1a", "1b"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.scenario.name == name
    acoustic = {name for name in names if load_scenario(name).acoustic}  # a modem: γ or trajectory packets
    assert {"1a", "1b", "2a", "2b"}.isdisjoint(acoustic)  # one vehicle alone on its path
    assert {"3a", "4b", "5", "scale-16"} <= acoustic


def test_good_file_and_defaults(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.vehicle("asc1").controller is Controller.LMPC  # the thesis's controller is the default
    assert sc.time.ticks_per_control == 4 and sc.time.substeps == 5
    assert sc.ticks == 200


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        (("duration_s = 10.0", "duration_s = 10.0\ncolour = 3"), r"s\.toml: scenario\.colour: unknown key"),
        (("duration_s = 10.0", 'duration_s = "long"'), r"scenario\.duration_s: expected a number"),
        (("duration_s = 10.0", "duration_s = -1.0"), r"scenario\.duration_s: must be positive"),
        (('model = "medusa"', 'model = "nautilus"'), r"vehicles\[0\]\.model: expected one of 'medusa', 'mares'"),
        (("start = [0.0, 0.0, 0.0]", "start = [0.0, 0.0]"), r"vehicles\[0\]\.start: expected an array of 3 values"),
        (("radius = 30.0", "radius = -3.0"), r"vehicles\[0\]\.path\.radius: must be positive"),
        (("radius = 30.0", "radius = 30.0\norigin = [1.0, 2.0]"), r"path\.origin: not a key of a circle path"),
        (("mps = 1.0", "mps = 1.0\ngamma_rate = [0.1]"), r"vehicles\[0\]\.speed\.mps: give exactly one"),
        (('id = "asc1"', 'id = "a/b"'), r"vehicles\[0\]\.id: must be a non-empty name"),
        (("[scenario]", "[scenario]\n[time]\ntick_s = 0.03\n[scenario2]"), r"unknown key"),
        # (4.41) asked for with nothing to estimate v̂ from: it would silently be (4.42)
        (('id = "asc1"', 'id = "asc1"\ninner = { coupling = true }'),
         r"vehicles\[0\]\.inner\.coupling: true needs a sway estimate"),
    ],
)
def test_bad_values_are_rejected_with_file_key_reason(tmp_path, patch, match):
    """(One more rule, checked where its three alternatives pass: test_sway_sources_of_the_coupled_law.)"""
    old, new = patch
    with pytest.raises(ScenarioError, match=match):
        load_scenario(write(tmp_path, GOOD.replace(old, new, 1)))


def test_tick_multiples(tmp_path):
    text = GOOD + "\n[time]\ntick_s = 0.05\ncontrol_step_s = 0.12\n"
    with pytest.raises(ScenarioError, match=r"time\.control_step_s: must be an integer multiple of tick_s"):
        load_scenario(write(tmp_path, text))


def test_missing_required_key(tmp_path):
    with pytest.raises(ScenarioError, match=r"vehicles\[0\]\.speed: missing required key"):
        load_scenario(write(tmp_path, GOOD.replace("[vehicles.speed]\nmps = 1.0\n", "")))


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"invalid TOML"):
        load_scenario(write(tmp_path, "[scenario\n"))
    with pytest.raises(ScenarioError, match=r"no such scenario file"):
        load_scenario(str(tmp_path / "nope.toml"))
    with pytest.raises(ScenarioError, match=r"not a bundled scenario"):
        load_scenario("9z")


def test_overrides(tmp_path):
    path = write(tmp_path, GOOD)
    sc = load_scenario(path, overrides=(("channel.loss_probability", 0.3), ("vehicles.asc1.flc.delta_m", -0.2)))
    assert sc.channel.loss_probability == 0.3
    assert sc.vehicle("asc1").flc.delta_m == -0.2
    with pytest.raises(ScenarioError, match=r"channel\.loss_probability: must be within \[0, 1\]"):
        load_scenario(path, overrides=(("channel.loss_probability", 1.5),))
    with pytest.raises(ScenarioError, match=r"no vehicle 'auv9'"):
        load_scenario(path, overrides=(("vehicles.auv9.flc.delta_m", -0.2),))
    with pytest.raises(ScenarioError, match=r"channel\.los_probability: unknown key"):
        load_scenario(path, overrides=(("channel.los_probability", 0.1),))
    with pytest.raises(ScenarioError, match=r"--controller: unknown controller 'pid'"):
        load_scenario(path, controller="pid")
    assert load_scenario(path, controller="lmpc").vehicle("asc1").controller is Controller.LMPC


def test_parse_value():
    assert parse_value("0.3") == 0.3
    assert parse_value("[1, 2]") == [1, 2]
    assert parse_value("true") is True
    assert parse_value("fatrop") == "fatrop"
    raw = {"vehicles": [{"id": "a"}, {"id": "b"}]}
    apply_override(raw, "vehicles.*.controller", "mpc", "x")
    assert [v["controller"] for v in raw["vehicles"]] == ["mpc", "mpc"]


def test_resolved_scenario_round_trips(tmp_path):
    for name in bundled_names():
        sc = load_scenario(name)
        p = tmp_path / f"{name}.toml"
        p.write_text(dump_scenario(sc))
        assert load_scenario(str(p)) == sc


@pytest.mark.parametrize(("duration", "reason"), [
    (0.0, "scenario.duration_s: must be positive"),
    (0.02, "scenario.duration_s: 0.02 s is shorter than one tick (time.tick_s = 0.05 s): the run would have no step"),
])
def test_a_run_of_no_tick_is_refused(tmp_path, duration, reason):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, GOOD), duration_s=duration)
    assert str(exc.value).endswith(reason) and "\n" not in str(exc.value)
    assert load_scenario(write(tmp_path, GOOD), duration_s=0.05).ticks == 1  # one tick is a run


def test_a_folder_named_like_a_bundled_scenario_does_not_hide_it(tmp_path, monkeypatch):
    (tmp_path / "1b").mkdir()  # e.g. a run folder called 1b/ in the working directory
    monkeypatch.chdir(tmp_path)
    assert load_scenario("1b").scenario.name == "1b"
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(str(tmp_path / "nothing.toml"))


@pytest.mark.parametrize("source", ['inner = { coupling = true, sway = "model" }',
                                    'inner = { coupling = true }\nobserver = { enabled = true, sway = "model" }'])
def test_sway_sources_of_the_coupled_law(tmp_path, source):
    """(4.41) with a v̂ to use: the inner loop's own sway model, or the observer's (the sway-aware MHE: 4b)."""
    sc = load_scenario(write(tmp_path, GOOD.replace('id = "asc1"', f'id = "asc1"\n{source}', 1)))
    v = sc.vehicle("asc1")
    assert v.inner.coupling and (v.has_sway_estimate or v.inner.sway.value == "model")
    assert load_scenario("4b").vehicle("auv2").has_sway_estimate  # the sway-aware MHE
