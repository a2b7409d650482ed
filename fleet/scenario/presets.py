"""Presets: named sets of scenario key overrides, each key with the reason it differs from the default.

Where it sits: in the loading of a scenario (fleet/scenario/config.py ``_build``), after the file's
``extends``, ``[defaults.vehicle]`` and ``[[vehicle_groups]]`` are resolved and before the ``--set``
overrides, so ``--set`` (and ``--controller``, ``--solver``, ``--seed``) still win. A preset is chosen
by ``fleet run|show|… --preset NAME`` or by ``preset = "NAME"`` in a file's ``[scenario]`` (the
command line's replaces the file's); ``fleet show --preset NAME SCENARIO`` lists what it changes.

The bundled scenarios are the *default*: the thesis's experiments with the choices that make its
claims hold on the plant (3.18) (docs/decisions.md). The presets undo them:

- ``thesis`` — every choice as the thesis writes it: the plant (3.26) without relative sway in the
  kinematics, the kinematic MHE (4.44)–(4.51) without arrival cost, the observer (4.52)–(4.58) with
  Table B1's gains fed by the MHE's estimate, the inner law (4.42), ETC (5.8)–(5.10) without a dead
  zone, the L-MPC as the outer loop, its OCP solved to convergence (fatrop).
- ``thesis-41`` — ``thesis`` with only the assumptions that measurably fail on Mares changed
  (docs/experiments.md "Why AUV2 does not settle in the literal preset"): the inner law (4.41) with a
  sway of its own instead of (4.42), a lower observer gain on the vehicle with noisy fixes, the
  scenario's dead zone on ξ̂ and the scenario's outer loop (on 5 the L-MPC with a variable target).

A key of a preset applies to the scenario's top-level tables, to every vehicle (``vehicles.*.KEY``)
or only to the vehicles that run an MHE (``mhe.enabled = true``, the vehicles with noisy fixes in
the thesis's scenarios): a scenario without such a vehicle is not given keys it has no use for.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fleet.scenario.schema import ScenarioError

PRESET_KEY = "preset"  # in a file's [scenario]
DEFAULT = "default"  # the scenario as written: no override (also undoes a file's preset)


class Vehicles(enum.Enum):
    """Which vehicles a ``vehicles.*`` key of a preset is given to."""

    ALL = "all"
    MHE = "mhe"  # those with mhe.enabled = true


@dataclass(frozen=True)
class PresetKey:
    """One override: ``key`` as in ``--set`` (``vehicles.*.KEY`` for vehicles, see ``vehicles``),
    its ``value``, and ``why`` — one line, why it differs from the default."""

    key: str
    value: Any
    why: str
    vehicles: Vehicles = Vehicles.ALL


@dataclass(frozen=True)
class Preset:
    name: str
    summary: str
    keys: tuple[PresetKey, ...]


_THESIS = (
    PresetKey("plant.sway_kinematics", False,
              "(3.26) as printed: η̇ = J(ψ)(u_r + u_c, v_c, r), no relative sway in the kinematics"),
    PresetKey("vehicles.*.mhe.model", "kinematic",
              "the MHE (4.44)–(4.51) and the separate current observer (4.52)–(4.58), not the sway-aware MHE",
              Vehicles.MHE),
    PresetKey("vehicles.*.mhe.arrival_cost", False, "(4.48) has no arrival cost", Vehicles.MHE),
    PresetKey("vehicles.*.mhe.tol", 1e-8,
              "the key's default, the kinematic MHE's (fatrop) tolerance; the bundled 1e-6 is the Gauss-Newton one",
              Vehicles.MHE),
    PresetKey("vehicles.*.observer.sway", "none", "(4.52) with v_r = (u_r, 0): no sway sensor, no sway estimate"),
    PresetKey("vehicles.*.observer.kc", [1.0, 1.0], "Table B1: K_c = I (K_p = I is the default)"),
    PresetKey("vehicles.*.observer.position_input", "mhe", "(4.49): the observer is fed the MHE's estimate",
              Vehicles.MHE),
    PresetKey("vehicles.*.inner.coupling", False,
              "(4.42): C(ν)ν and u̇_d neglected as input perturbations (§4.2)"),
    PresetKey("vehicles.*.inner.sway", "estimate", "(4.42) has no sway term: no sway model of the inner loop's own"),
    PresetKey("cooperation.deadband", 0.0, "ETC (5.8)–(5.10) as written: no dead zone on ξ̂"),
    PresetKey("vehicles.*.controller", "lmpc", "the thesis's L-MPC (scenario 5 bundles the variable-target one)"),
    PresetKey("vehicles.*.mpc.solver", "fatrop",
              "the OCP solved to convergence at every step, as the thesis's IPOPT does (fatrop reaches its "
              "solutions within tolerance), not the default's one Gauss-Newton QP per step"),
)

# thesis, with only the assumptions that measurably fail on Mares changed (docs/experiments.md)
_THESIS_41_CHANGED = (
    PresetKey("vehicles.*.inner.coupling", True,
              "(4.41): on Mares the dropped Munk moment destabilises yaw–sway under (4.42)"),
    PresetKey("vehicles.*.inner.sway", "model",
              "(4.41)'s v̂ from the nominal sway row on the measured (u, r), seen by the inner loop only"),
    PresetKey("vehicles.*.observer.kc", [0.1, 0.1],
              "Table B1's K_c = I with σ² = 0.1 m² fixes: a current-estimate noise floor of 0.05 m/s per axis",
              Vehicles.MHE),
)
# the scenario's own: ε/2 (ETC without it freezes a common ũ_c); the scenario's outer loop (5: the thesis's
# variable-target variant, without which AUV3 cannot follow the speed step on some sampled plants of §6.3)
_THESIS_41_DROPPED = ("cooperation.deadband", "vehicles.*.controller")


def _thesis_41() -> tuple[PresetKey, ...]:
    keys = [k for k in _THESIS if k.key not in _THESIS_41_DROPPED
            and k.key not in ("vehicles.*.inner.coupling", "vehicles.*.inner.sway")]
    return (*keys, *_THESIS_41_CHANGED)


PRESETS: dict[str, Preset] = {
    "thesis": Preset("thesis", "every choice as the thesis writes it", _THESIS),
    "thesis-41": Preset("thesis-41", "thesis with (4.41) for (4.42), K_c = 0.1 I on the vehicles with an MHE, "
                        "the scenario's dead zone on ξ̂ and the scenario's outer loop", _thesis_41()),
}
PRESET_NAMES = (DEFAULT, *PRESETS)


def get_preset(name: Any, *, file: str, key: str) -> Preset | None:
    """The preset ``name`` (None for ``"default"``); an unknown one: ScenarioError on ``file``/``key``."""
    if name == DEFAULT:
        return None
    if not isinstance(name, str) or name not in PRESETS:
        known = ", ".join(PRESET_NAMES)
        raise ScenarioError(file, key, f"unknown preset {name!r} (choose from {known})")
    return PRESETS[name]


def _with_mhe(vehicle: Mapping[str, Any]) -> bool:
    mhe = vehicle.get("mhe")
    return isinstance(mhe, Mapping) and mhe.get("enabled") is True


def overrides(preset: Preset, raw: Mapping[str, Any]) -> list[tuple[PresetKey, str]]:
    """The preset's keys on the resolved raw tables ``raw`` (vehicles expanded), each with the
    dotted key it is applied as (``vehicles.<id>.…`` for the keys of some vehicles only)."""
    out: list[tuple[PresetKey, str]] = []
    vehicles = [v for v in raw.get("vehicles", []) if isinstance(v, Mapping)]
    for pk in preset.keys:
        if not pk.key.startswith("vehicles.*."):
            out.append((pk, pk.key))
            continue
        rest = pk.key[len("vehicles.*."):]
        for v in vehicles:
            if pk.vehicles is Vehicles.ALL or _with_mhe(v):
                out.append((pk, f"vehicles.{v.get('id')}.{rest}"))
    return out


def _value_at(plain: Mapping[str, Any], dotted: str) -> Any:
    """The value of ``dotted`` (``vehicles.<id>.…`` or a top-level table's key) in a scenario as plain tables."""
    parts = dotted.split(".")
    node: Any = plain
    if parts[0] == "vehicles":
        node = next((v for v in plain.get("vehicles", []) if v.get("id") == parts[1]), {})
        parts = parts[2:]
    for p in parts:
        if not isinstance(node, Mapping) or p not in node:
            return None
        node = node[p]
    return node


@dataclass(frozen=True)
class Change:
    """One key a preset changes in a scenario: the value without the preset and with it, and why."""

    key: str
    old: Any
    new: Any
    why: str


def changes(preset: Preset, raw: Mapping[str, Any], before: Mapping[str, Any],
            after: Mapping[str, Any]) -> list[Change]:
    """The keys of ``preset`` whose value differs between the scenario without it (``before``) and with
    it (``after``), both as plain tables (``to_plain``); keys the scenario already has are left out."""
    last = dict((dotted, pk) for pk, dotted in overrides(preset, raw))  # a later key on the same target wins
    out = []
    for dotted, pk in last.items():
        old, new = _value_at(before, dotted), _value_at(after, dotted)
        if old != new:
            out.append(Change(dotted, old, new, pk.why))
    return out
