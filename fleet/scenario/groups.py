"""Many vehicles without copy-paste: ``[defaults.vehicle]`` and ``[[vehicle_groups]]``.

Sits between the TOML file and the schema: :func:`expand` rewrites the raw tables of a scenario
into plain ``[[vehicles]]`` before the CLI overrides and :func:`fleet.scenario.schema.build` see
them, so every process, ``fleet show`` and the run folder's ``scenario.toml`` only ever know plain
vehicles (a resolved scenario has neither table).

- ``[defaults.vehicle]``: any vehicle key; every vehicle (listed or generated) starts from it.
  Tables merge key by key (a vehicle's ``[vehicles.mpc] horizon = 5`` keeps the default's other
  ``mpc`` keys; ``path = { radius = 35.0 }`` keeps the default path's type and centre), except
  that a ``path`` of another ``type`` or a ``speed`` in the other unit (``mps`` / ``gamma_rate``)
  replaces the default's table whole (their keys depend on the type and the unit).
- ``[[vehicle_groups]]``: ``count`` vehicles named by ``id`` (a Python format string of ``i``,
  ``i = first … first + count − 1``, e.g. ``"m{i:02d}"``), placed by ``layout``:
  ``"lines"`` — parallel straight paths, the j-th (j = 0 … count − 1) through
  ``origin + j·spacing_m·n`` along ``direction`` (n: ``direction`` turned +90°); ``"circles"`` —
  concentric circles about ``center`` of radius ``radius_m + j·spacing_m``, counter-clockwise.
  Each vehicle starts on its own path at arc position ``start_along_m`` (lines; circles:
  ``start_angle_rad``), ``start_across_m`` to the left of it (circles: outwards), heading along the
  path + ``start_heading_rad``. ``edges = "ring" | "line"`` appends the group's ring (or chain) in
  id order to ``cooperation.edges``; the group's own ``[vehicle_groups.vehicle]`` table holds
  vehicle keys over the defaults (not ``id``, ``path`` or ``start``, which the layout sets).

Listed ``[[vehicles]]`` come first, then the groups in order. Errors are one line naming the key.
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import Any

from fleet.scenario.schema import ScenarioError

SPEED_UNITS = ("mps", "gamma_rate")
LAYOUTS = ("lines", "circles")
GROUP_KEYS = {
    "count", "id", "first", "layout", "spacing_m", "origin", "direction", "center", "radius_m",
    "start_along_m", "start_angle_rad", "start_across_m", "start_heading_rad", "edges", "vehicle",
}
LAYOUT_KEYS = {"lines": {"origin", "direction", "start_along_m"}, "circles": {"center", "radius_m", "start_angle_rad"}}
SET_BY_LAYOUT = ("id", "path", "start")


def _replaces(key: str, base: dict[str, Any], over: dict[str, Any]) -> bool:
    """Does a vehicle's ``path`` or ``speed`` table replace the default's instead of merging with
    it? A path of another ``type``, a speed in the other unit (``mps`` vs ``gamma_rate``) does."""
    if key == "path":
        return "type" in over and over["type"] != base.get("type")
    if key == "speed":
        return any(u in over for u in SPEED_UNITS) and not any(u in over and u in base for u in SPEED_UNITS)
    return False


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """The vehicle table ``over`` on top of ``base`` (copies): tables merge key by key (a ``path``
    of another type and a ``speed`` in the other unit replace the default's whole); values and
    arrays are replaced."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and not _replaces(key, out[key], value):
            out[key] = _merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _number(group: dict[str, Any], key: str, where: str, label: str, default: float | None = None) -> float:
    value = group.get(key, default)
    if value is None:
        raise ScenarioError(label, f"{where}.{key}", "required for this layout")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(label, f"{where}.{key}", f"expected a finite number, got {value!r}")
    return float(value)


def _pair(group: dict[str, Any], key: str, where: str, label: str, default: tuple[float, float] | None = None
          ) -> tuple[float, float]:
    value = group.get(key, default)
    if value is None:
        raise ScenarioError(label, f"{where}.{key}", "required for this layout")
    if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ScenarioError(label, f"{where}.{key}", f"expected two finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


def group_vehicles(group: Any, where: str, label: str) -> tuple[list[dict[str, Any]], list[list[str]]]:
    """The raw vehicle tables a group places (without the defaults) and the edges it adds."""
    if not isinstance(group, dict):
        raise ScenarioError(label, where, "expected a table")
    unknown = sorted(set(group) - GROUP_KEYS)
    if unknown:
        raise ScenarioError(label, f"{where}.{unknown[0]}",
                            f"unknown key (a group takes {', '.join(sorted(GROUP_KEYS))})")
    count = group.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ScenarioError(label, f"{where}.count", f"expected a positive integer, got {count!r}")
    first = group.get("first", 1)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ScenarioError(label, f"{where}.first", f"expected a non-negative integer, got {first!r}")
    pattern = group.get("id")
    if not isinstance(pattern, str):
        raise ScenarioError(label, f"{where}.id", "expected an id pattern such as \"m{i:02d}\"")
    try:
        ids = [pattern.format(i=i) for i in range(first, first + count)]
    except (KeyError, IndexError, ValueError) as exc:
        raise ScenarioError(label, f"{where}.id", f"bad id pattern {pattern!r} (a format of i): {exc}") from None
    if len(set(ids)) != len(ids):
        raise ScenarioError(label, f"{where}.id", f"pattern {pattern!r} gives the same id twice (use {{i}})")
    layout = group.get("layout")
    if layout not in LAYOUTS:
        raise ScenarioError(label, f"{where}.layout", f"expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    other = next((k for lay, keys in LAYOUT_KEYS.items() if lay != layout for k in sorted(keys) if k in group), None)
    if other is not None:
        raise ScenarioError(label, f"{where}.{other}", f"not a key of the {layout} layout")
    spacing = _number(group, "spacing_m", where, label)
    if count > 1 and spacing == 0.0:
        raise ScenarioError(label, f"{where}.spacing_m", "must be non-zero (the paths would coincide)")
    across = _number(group, "start_across_m", where, label, 0.0)
    dpsi = _number(group, "start_heading_rad", where, label, 0.0)
    own = group.get("vehicle", {})
    if not isinstance(own, dict):
        raise ScenarioError(label, f"{where}.vehicle", "expected a table of vehicle keys")
    for key in SET_BY_LAYOUT:
        if key in own:
            raise ScenarioError(label, f"{where}.vehicle.{key}", "set by the group's layout")
    edges_kind = group.get("edges")
    if edges_kind not in (None, "ring", "line"):
        raise ScenarioError(label, f"{where}.edges", f"expected \"ring\" or \"line\", got {edges_kind!r}")

    vehicles = []
    if layout == "lines":
        ox, oy = _pair(group, "origin", where, label)
        dx, dy = _pair(group, "direction", where, label)
        norm = math.hypot(dx, dy)
        if norm == 0.0:
            raise ScenarioError(label, f"{where}.direction", "must be non-zero")
        tx, ty = dx / norm, dy / norm
        nx, ny = -ty, tx
        along = _number(group, "start_along_m", where, label, 0.0)
        psi = math.atan2(ty, tx) + dpsi
        for j, vid in enumerate(ids):
            px, py = ox + j * spacing * nx, oy + j * spacing * ny
            path = {"type": "line", "origin": [px, py], "direction": [dx, dy]}
            start = [px + along * tx + across * nx, py + along * ty + across * ny, psi]
            vehicles.append({"id": vid, **copy.deepcopy(own), "path": path, "start": start})
    else:
        cx, cy = _pair(group, "center", where, label)
        r0 = _number(group, "radius_m", where, label)
        angle = _number(group, "start_angle_rad", where, label, 0.0)
        for j, vid in enumerate(ids):
            r = r0 + j * spacing
            if r <= 0.0:
                raise ScenarioError(label, f"{where}.radius_m", f"circle {j} ({vid}) has radius {r:g} m")
            path = {"type": "circle", "center": [cx, cy], "radius": r}
            rs = r + across
            start = [cx + rs * math.cos(angle), cy + rs * math.sin(angle), angle + math.pi / 2 + dpsi]
            vehicles.append({"id": vid, **copy.deepcopy(own), "path": path, "start": start})
    edges: list[list[str]] = []
    if edges_kind is not None and count > 1:
        edges = [[a, b] for a, b in itertools.pairwise(ids)]
        if edges_kind == "ring" and count > 2:
            edges.append([ids[-1], ids[0]])
    return vehicles, edges


def expand(raw: dict[str, Any], label: str, *, vehicle_keys: frozenset[str]) -> dict[str, Any]:
    """``raw`` with ``defaults`` and ``vehicle_groups`` resolved into ``vehicles`` (in place)."""
    defaults = raw.pop("defaults", None)
    groups = raw.pop("vehicle_groups", None)
    if defaults is None and groups is None:
        return raw
    base: dict[str, Any] = {}
    if defaults is not None:
        if not isinstance(defaults, dict):
            raise ScenarioError(label, "defaults", "expected a table")
        unknown = sorted(set(defaults) - {"vehicle"})
        if unknown:
            raise ScenarioError(label, f"defaults.{unknown[0]}", "unknown key (defaults takes vehicle)")
        base = defaults.get("vehicle", {})
        if not isinstance(base, dict):
            raise ScenarioError(label, "defaults.vehicle", "expected a table of vehicle keys")
        if "id" in base:
            raise ScenarioError(label, "defaults.vehicle.id", "every vehicle needs its own id")
        bad = sorted(set(base) - vehicle_keys)
        if bad:
            raise ScenarioError(label, f"defaults.vehicle.{bad[0]}", "unknown vehicle key")
    listed = raw.get("vehicles", [])
    if not isinstance(listed, list):
        raise ScenarioError(label, "vehicles", "expected an array of tables ([[vehicles]])")
    vehicles = [merge(base, v) if isinstance(v, dict) else v for v in listed]
    if groups is not None:
        if not isinstance(groups, list):
            raise ScenarioError(label, "vehicle_groups", "expected an array of tables ([[vehicle_groups]])")
        added_edges: list[list[str]] = []
        for g, group in enumerate(groups):
            placed, edges = group_vehicles(group, f"vehicle_groups[{g}]", label)
            vehicles += [merge(base, v) for v in placed]
            added_edges += edges
        if added_edges:
            coop = raw.setdefault("cooperation", {})
            if not isinstance(coop, dict):
                raise ScenarioError(label, "cooperation", "expected a table")
            coop["edges"] = [*coop.get("edges", []), *added_edges]
    raw["vehicles"] = vehicles
    return raw
