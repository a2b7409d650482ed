"""Scenarios that extend another: ``[scenario] extends`` and ``remove``, the rules of the merge.

Sits between the TOML files and the rest of the loading: ``fleet.scenario.config.read_raw`` reads
a file, and when its ``[scenario]`` has ``extends`` it reads the base (recursively), applies the
file's ``remove`` to the base and merges the file onto it with :func:`merge_scenario`. What comes
out is one set of raw tables, as if written in one file: ``[defaults.vehicle]``,
``[[vehicle_groups]]``, the ``--set`` overrides and validation then treat it like any file, and
``fleet show`` prints it resolved (no ``extends`` left). ``docs/scenarios.md`` "Extending a
scenario" states the rules for the user:

- tables merge key by key, at every depth; any other value of the file (a number, a string, an
  array, also an array of tables such as ``[[obstacles]]``) replaces the base's;
- ``[[vehicles]]`` are matched by ``id``: a vehicle of the base is merged with the vehicle rules
  of ``[defaults.vehicle]`` (a ``path`` of another ``type``, a ``speed`` in the other unit replace
  the base's whole), an id the base lacks adds a vehicle after the base's; ``[defaults.vehicle]``
  merges with the same vehicle rules;
- ``[[vehicle_groups]]`` are matched by their ``id`` pattern, key by key (a group of another
  ``layout`` replaces the base's whole), a new pattern adds a group;
- ``remove`` lists dotted keys of the base taken out before the merge (``"obstacles"``,
  ``"cooperation"``, ``"vehicles.auv3"``, ``"vehicles.auv2.sensors"``); a vehicle or a group is
  named by its id, as in ``--set``.
"""

from __future__ import annotations

import copy
from typing import Any

from fleet.scenario.groups import merge as merge_vehicle
from fleet.scenario.schema import ScenarioError

EXTENDS = "extends"
REMOVE = "remove"
BY_ID = ("vehicles", "vehicle_groups")  # arrays of tables matched by id, by merge and by remove


def merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on ``base`` (copies): tables merge key by key at every depth, other values replace."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _merge_group(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """A ``[[vehicle_groups]]`` entry on the base's of the same id: key by key, its ``vehicle``
    table with the vehicle rules; a group of another ``layout`` replaces the base's whole."""
    if "layout" in over and over["layout"] != base.get("layout"):
        return copy.deepcopy(over)
    out = {**copy.deepcopy(base), **{k: copy.deepcopy(v) for k, v in over.items() if k != "vehicle"}}
    if "vehicle" in over:
        own = base.get("vehicle")
        both = isinstance(own, dict) and isinstance(over["vehicle"], dict)
        out["vehicle"] = merge_vehicle(own, over["vehicle"]) if both else copy.deepcopy(over["vehicle"])
    return out


def _merge_by_id(base: Any, over: Any, key: str, label: str) -> list[Any]:
    """The array of tables ``key`` (vehicles or groups) of the extending file on the base's."""
    if not isinstance(over, list) or not all(isinstance(e, dict) for e in over):
        raise ScenarioError(label, key, f"expected an array of tables ([[{key}]])")
    out = copy.deepcopy(base) if isinstance(base, list) else []
    where = {e.get("id"): i for i, e in enumerate(out) if isinstance(e, dict) and isinstance(e.get("id"), str)}
    entry = merge_vehicle if key == "vehicles" else _merge_group
    for i, table in enumerate(over):
        vid = table.get("id")
        if not isinstance(vid, str):
            raise ScenarioError(label, f"{key}[{i}].id", f"needed in a file that extends another (its [[{key}]] "
                                "are matched to the base's by id)")
        if vid in where:
            out[where[vid]] = entry(out[where[vid]], table)
        else:
            where[vid] = len(out)
            out.append(copy.deepcopy(table))
    return out


def merge_scenario(base: dict[str, Any], over: dict[str, Any], label: str) -> dict[str, Any]:
    """The raw tables of an extending file (without ``extends`` and ``remove``) on its base's."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if key in BY_ID:
            out[key] = _merge_by_id(out.get(key), value, key, label)
        elif key == "defaults" and isinstance(value, dict) and isinstance(out.get(key), dict):
            own, new = out[key].get("vehicle"), value.get("vehicle")
            out[key] = merge_tables(out[key], {k: v for k, v in value.items() if k != "vehicle"})
            if isinstance(own, dict) and isinstance(new, dict):
                out[key]["vehicle"] = merge_vehicle(own, new)
            elif "vehicle" in value:
                out[key]["vehicle"] = copy.deepcopy(new)
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def remove_keys(base: dict[str, Any], keys: Any, *, label: str, base_label: str) -> None:
    """Take the dotted ``keys`` (the extending file's ``scenario.remove``) out of ``base``, in place."""
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise ScenarioError(label, f"scenario.{REMOVE}", "expected an array of dotted keys of the base, "
                            f'e.g. ["obstacles", "vehicles.auv3"], got {keys!r}')
    for n, dotted in enumerate(keys):
        _remove_one(base, dotted, where=f"scenario.{REMOVE}[{n}]", label=label, base_label=base_label)


def _remove_one(base: dict[str, Any], dotted: str, *, where: str, label: str, base_label: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise ScenarioError(label, where, f"malformed key {dotted!r}")
    table: Any = base
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(table, list):  # [[vehicles]] or [[vehicle_groups]]: the entry of that id
            index = next((i for i, e in enumerate(table) if isinstance(e, dict) and e.get("id") == part), None)
            if index is None:
                known = ", ".join(str(e.get("id")) for e in table if isinstance(e, dict))
                what = "vehicle" if parts[0] == "vehicles" else "vehicle group"
                raise ScenarioError(label, where, f"no {what} {part!r} in {base_label} "
                                    f"({what.replace('vehicle', 'vehicles')} there: {known or 'none'})")
        else:
            if not isinstance(table, dict) or part not in table:
                raise ScenarioError(label, where, f"{dotted!r} is not set in {base_label} (remove takes the keys "
                                    "the base writes; to change a default, set the key)")
            index = part
            if not last and isinstance(table[part], list) and not (depth == 0 and part in BY_ID):
                raise ScenarioError(label, where, f"{part!r} is an array: remove it whole or replace it")
        if last:
            del table[index]
            return
        table = table[index]
