"""[defaults.vehicle] and [[vehicle_groups]] (fleet/scenario/groups.py): placement geometry,
merging, one-line errors, and the rewritten bundled scenarios resolving byte for byte as the flat
files they replaced (tests/data/flat-scenarios: main's files before the rewrite)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.scenario.config import dump_scenario, load_scenario
from fleet.scenario.coop import connected_components, neighbour_sets
from fleet.scenario.schema import ScenarioError

FLAT = Path(__file__).parent / "data" / "flat-scenarios"

HEAD = """
[scenario]
name = "groups"
duration_s = 10.0
[cooperation]
enabled = true
"""

DEFAULTS = """
[defaults.vehicle]
model = "mares"
controller = "mpc"
speed = { mps = 1.0 }
[defaults.vehicle.mpc]
horizon = 7
"""


def write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "s.toml"
    p.write_text(HEAD + text, encoding="utf-8")
    return str(p)


@pytest.mark.parametrize("name", sorted(p.stem for p in FLAT.glob("*.toml")))
def test_rewritten_bundled_scenarios_resolve_as_the_flat_files(name):
    assert dump_scenario(load_scenario(name)) == dump_scenario(load_scenario(str(FLAT / f"{name}.toml")))


def test_lines_layout_places_parallel_paths_and_a_ring(tmp_path):
    sc = load_scenario(write(tmp_path, DEFAULTS + """
[[vehicle_groups]]
count = 5
id = "v{i}"
layout = "lines"
origin = [1.0, 2.0]
direction = [0.0, 2.0]      # along +y: the paths step towards −x
spacing_m = 4.0
start_along_m = 3.0
start_across_m = -1.0
edges = "ring"
"""))
    assert sc.vehicle_ids == ("v1", "v2", "v3", "v4", "v5")
    for j, v in enumerate(sc.vehicles):
        assert v.path.origin == pytest.approx((1.0 - 4.0 * j, 2.0)) and v.path.direction == (0.0, 2.0)
        # 3 m along the path, 1 m to its right (+x), heading along it
        assert v.start == pytest.approx((1.0 - 4.0 * j + 1.0, 5.0, math.pi / 2))
        assert v.mpc.horizon == 7 and v.controller.value == "mpc"
    nbrs = neighbour_sets(sc.vehicle_ids, sc.cooperation.edges)
    assert all(len(n) == 2 for n in nbrs.values())  # a ring: every vertex has degree 2 …
    assert len(connected_components(sc.vehicle_ids, sc.cooperation.edges)) == 1  # … and it is one cycle
    assert len(sc.cooperation.edges) == 5


def test_circles_layout_starts_on_concentric_circles(tmp_path):
    sc = load_scenario(write(tmp_path, DEFAULTS + """
[[vehicle_groups]]
count = 3
id = "c{i:02d}"
first = 0
layout = "circles"
center = [5.0, -5.0]
radius_m = 30.0
spacing_m = 5.0
start_angle_rad = 1.0
start_across_m = 2.0
edges = "line"
[vehicle_groups.vehicle]
controller = "lmpc"
mpc = { shadow_solver = "ipopt" }
"""))
    assert sc.vehicle_ids == ("c00", "c01", "c02")
    for j, v in enumerate(sc.vehicles):
        r = 30.0 + 5.0 * j
        assert v.path.center == (5.0, -5.0) and v.path.radius == r
        x, y, psi = v.start
        assert math.hypot(x - 5.0, y + 5.0) == pytest.approx(r + 2.0)  # 2 m outside its circle
        assert math.atan2(y + 5.0, x - 5.0) == pytest.approx(1.0)
        assert psi == pytest.approx(1.0 + math.pi / 2)  # counter-clockwise tangent
        assert v.controller.value == "lmpc" and v.mpc.horizon == 7  # group over defaults, merged
    assert sc.cooperation.edges == (("c00", "c01"), ("c01", "c02"))


def test_defaults_merge_tables_and_vehicles_override(tmp_path):
    sc = load_scenario(write(tmp_path, DEFAULTS.replace("[defaults.vehicle.mpc]", """\
path = { type = "circle", center = [0.0, 0.0], radius = 10.0 }
[defaults.vehicle.mpc]""") + """
[[vehicles]]
id = "a"
start = [0.0, 0.0, 0.0]
path = { radius = 20.0 }            # same type: merged (centre kept)
mpc = { shadow_solver = "ipopt" }   # merged: the default horizon stays
[[vehicles]]
id = "b"
start = [0.0, 0.0, 0.0]
controller = "flc"
path = { type = "line", origin = [0.0, 0.0], direction = [1.0, 0.0] }   # another type: replaced
speed = { gamma_rate = [0.1] }      # the other unit: replaced
"""))
    a, b = sc.vehicles
    assert (a.path.type.value, a.path.center, a.path.radius) == ("circle", (0.0, 0.0), 20.0)
    assert a.mpc.horizon == 7 and a.mpc.shadow_solver == "ipopt" and a.speed.mps == 1.0
    assert b.path.type.value == "line" and b.path.radius is None
    assert b.speed.mps is None and b.speed.gamma_rate == (0.1,) and b.controller.value == "flc"


def test_groups_come_after_listed_vehicles_and_take_overrides(tmp_path):
    spec = write(tmp_path, DEFAULTS + """
[[vehicles]]
id = "lead"
start = [0.0, 0.0, 0.0]
path = { type = "line", origin = [0.0, 0.0], direction = [1.0, 0.0] }
[[vehicle_groups]]
count = 2
id = "f{i}"
layout = "lines"
origin = [0.0, 10.0]
direction = [1.0, 0.0]
spacing_m = 10.0
""")
    sc = load_scenario(spec, overrides=(("vehicles.f2.controller", "flc"),))
    assert sc.vehicle_ids == ("lead", "f1", "f2")
    assert [v.controller.value for v in sc.vehicles] == ["mpc", "mpc", "flc"]
    # the resolved file has plain vehicles only, and resolves to itself
    text = dump_scenario(sc)
    assert "[[vehicle_groups]]" not in text and "[defaults" not in text
    again = tmp_path / "resolved.toml"
    again.write_text(text, encoding="utf-8")
    assert dump_scenario(load_scenario(str(again))) == text


@pytest.mark.parametrize("text, key, reason", [
    ("[defaults.vehicle]\nmodle = 'mares'\n", "defaults.vehicle.modle", "unknown vehicle key"),
    ("[defaults.vehicle]\nid = 'x'\n", "defaults.vehicle.id", "own id"),
    ("[defaults.other]\n", "defaults.other", "unknown key"),
    ("[[vehicle_groups]]\ncount = 0\nid = 'v{i}'\n", "vehicle_groups[0].count", "positive integer"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v'\nlayout = 'lines'\n", "vehicle_groups[0].id", "same id twice"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{j}'\n", "vehicle_groups[0].id", "bad id pattern"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{i}'\nlayout = 'grid'\n", "vehicle_groups[0].layout", "one of"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{i}'\nlayout = 'lines'\nradius_m = 3.0\n",
     "vehicle_groups[0].radius_m", "not a key of the lines layout"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{i}'\nlayout = 'lines'\nspacing_m = 1.0\norigin = [0.0, 0.0]\n",
     "vehicle_groups[0].direction", "required"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{i}'\nlayout = 'circles'\ncenter = [0.0, 0.0]\nradius_m = 1.0\n"
     "spacing_m = -2.0\n", "vehicle_groups[0].radius_m", "radius -1 m"),
    ("[[vehicle_groups]]\ncount = 2\nid = 'v{i}'\nlayout = 'lines'\ncolour = 1\n", "vehicle_groups[0].colour",
     "unknown key"),
    ("[[vehicle_groups]]\ncount = 1\nid = 'v{i}'\nlayout = 'lines'\nspacing_m = 1.0\norigin = [0.0, 0.0]\n"
     "direction = [1.0, 0.0]\nvehicle = { path = { type = 'line' } }\n", "vehicle_groups[0].vehicle.path",
     "set by the group's layout"),
])
def test_bad_defaults_and_groups_are_one_line_errors(tmp_path, text, key, reason):
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text))
    assert err.value.key == key and reason in err.value.reason, str(err.value)


def test_fleet_show_resolves_a_group_and_a_bad_one_exits_2(tmp_path):
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "show", "scale-16"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("[[vehicles]]") == 16 and 'id = "m16"' in res.stdout
    bad = write(tmp_path, "[[vehicle_groups]]\ncount = -1\n")
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "show", bad], capture_output=True, text=True)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "vehicle_groups[0].count" in res.stderr
