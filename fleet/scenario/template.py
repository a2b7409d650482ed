"""``fleet new NAME --from BASE``: a short, commented scenario file to start from.

The file extends BASE (a bundled scenario or a ``.toml`` file, ``fleet.scenario.extends``) and
sets only its own name, so as written it is BASE under another name. Below, commented out, are
the keys a user most often changes, each with BASE's resolved value, its meaning and its unit:
uncommenting a line as it stands changes nothing, editing its value changes that key
(``tests/test_extends.py`` uncomments every one and checks that). ``docs/scenarios.md`` "Starting
a scenario: fleet new" shows one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import tomli_w

from fleet.scenario.config import Scenario, VehicleConfig, bundled_names, load_scenario, read_raw
from fleet.scenario.schema import FieldError, ScenarioError, check_safe_name, to_plain

COLUMN = 32  # where the comments on the keys start

# the keys shown, with their meaning [unit]; the values are the base's
SCENARIO_KEYS = {"duration_s": "simulated mission length [s]", "seed": "sensor noise and channel randomness"}
TIME_KEYS = {"control_step_s": "outer-loop step t_s [s], a multiple of time.tick_s"}
CURRENT_KEYS = {"velocity_mps": "constant ocean current (v_x, v_y) in {I} [m/s]"}
CHANNEL_KEYS = {"loss_probability": "probability that a packet is lost, per packet and receiver",
                "extra_delay_s": "delay added to every delivery [s]"}
COOPERATION_KEYS = {"enabled": "consensus on γ between the vehicles",
                    "mode": 'broadcasts: "event" (when |γ_i − γ̂_i| ≥ epsilon), "periodic", "continuous"',
                    "period_s": 'broadcast period of mode = "periodic" [s]',
                    "epsilon": "event threshold on |γ_i − γ̂_i| [γ-units]",
                    "k_xi": "consensus gain K_ξ [γ-units/s]"}
OBSTACLE_KEYS = {"center": "[m] in {I}", "radius": "[m]"}
VEHICLE_KEYS = {"controller": 'outer loop: "flc", "mpc", "lmpc", "lmpc-vt"',
                "start": "initial pose: x [m], y [m], ψ [rad]",
                "gamma0": "initial path parameter γ of the virtual target [γ-units]"}
PATH_KEYS = {"type": '"line", "circle", "sinusoid", "u_turn"', "origin": "a point of the line [m]",
             "direction": "its direction", "center": "[m]", "radius": "[m]", "amplitude": "[m]",
             "wavenumber": "[rad/γ-unit]", "ref_radius": "the radius γ is measured on [m]",
             "leg_length": "[m]"}
SPEED_KEYS = {"mps": "speed of the virtual target along the path [m/s]",
              "amplitude_mps": "… plus amplitude_mps · sin(wavenumber · γ) [m/s]", "wavenumber": "[rad/γ-unit]",
              "gamma_rate": "γ̇ of the virtual target [γ-units/s], piecewise constant",
              "gamma_breakpoints": "the γ where gamma_rate steps"}
FLC_KEYS = {"delta_m": "δ < 0 of the reference law [m]"}
MPC_KEYS = {"horizon": "prediction horizon N [steps of control_step_s]"}
SENSOR_KEYS = {"sigma2_x_m2": "position noise variance [m²]", "sigma2_y_m2": "[m²]",
               "sigma2_psi_rad2": "heading noise variance [rad²]"}
GROUP_KEYS = {"count": "vehicles in the group", "spacing_m": "distance between neighbouring paths [m]"}


def _toml(value: Any) -> str:
    """``value`` as a TOML value on one line (tomli_w writes long arrays over several)."""
    if isinstance(value, list):
        return f"[{', '.join(_toml(v) for v in value)}]"
    return tomli_w.dumps({"v": value})[len("v = "):].strip()


def _line(key: str, value: Any, meaning: str) -> str:
    setting = f"{key} = {_toml(value)}"
    if not meaning:
        return f"# {setting}"
    return f"# {setting:<{COLUMN - 2}}# {meaning}" if len(setting) < COLUMN - 3 else f"# {setting}   # {meaning}"


def _block(header: str, table: dict[str, Any], keys: dict[str, str], note: str = "") -> list[str]:
    lines = [f"# {header:<{COLUMN - 2}}# {note}" if note else f"# {header}"]
    return lines + [_line(k, table[k], meaning) for k, meaning in keys.items() if k in table]


def _vehicle(v: VehicleConfig) -> list[str]:
    plain = to_plain(v)
    speed = {k: x for k, x in plain["speed"].items() if not (k in ("amplitude_mps", "wavenumber") and x == 0.0)}
    if not v.speed.gamma_breakpoints:
        speed.pop("gamma_breakpoints", None)
    return [
        *_block("[[vehicles]]", plain, {"id": "", **VEHICLE_KEYS}),
        *_block("[vehicles.path]", plain["path"], PATH_KEYS),
        *_block("[vehicles.speed]", speed, SPEED_KEYS),
        *_block("[vehicles.flc]", plain["flc"], FLC_KEYS),
        *_block("[vehicles.mpc]", plain["mpc"], MPC_KEYS),
        *_block("[vehicles.sensors]", plain["sensors"], SENSOR_KEYS),
    ]


def template_text(path: Path, *, extends: str, base: Scenario, raw: dict[str, Any]) -> str:
    """The commented file ``path`` that extends ``extends``, whose resolved scenario is ``base``
    (``raw``: its raw tables, for the vehicles and groups it lists)."""
    name = path.name[:-len(".toml")]
    title = base.scenario.name
    plain = to_plain(base)
    lines = [
        f"# {name}: a scenario that starts from {title} and changes what this file sets; as written, it is",
        f"# {title} under another name. Uncomment a line to change its key (the values shown are {title}'s).",
        f"#   fleet show {path}    the resolved scenario: every key, {title}'s and this file's merged",
        f"#   fleet run {path}     run it",
        "# Tables merge key by key; a [[vehicles]] entry changes the vehicle of its id (a new id adds one);",
        f"# other arrays ([[obstacles]], formation patterns) replace {title}'s whole. Every key, its unit and",
        "# the merge rules: docs/scenarios.md.",
        "",
        "[scenario]",
        f"extends = {_toml(extends)}",
        f'name = "{name}"',
        f"description = {_toml(f'{title}, changed')}",
        *(_line(k, plain["scenario"][k], meaning) for k, meaning in SCENARIO_KEYS.items()),
        f"# To take something of {title} out, list its keys: e.g. remove = "
        f'["obstacles", "vehicles.{base.vehicle_ids[0]}"].',
        "",
        *_block("[time]", plain["time"], TIME_KEYS, f"tick_s = {base.time.tick_s:g} s"), "",
        *_block("[current]", plain["current"], CURRENT_KEYS), "",
        *_block("[channel]", plain["channel"], CHANNEL_KEYS), "",
        *_block("[cooperation]", plain["cooperation"], COOPERATION_KEYS), "",
    ]
    if base.obstacles:
        lines.append(f"# Circles the vehicles avoid; [[obstacles]] here replace all of {title}'s:")
        for obstacle in plain["obstacles"]:
            lines += _block("[[obstacles]]", obstacle, OBSTACLE_KEYS)
    else:
        lines.append("# Obstacles: [[obstacles]] tables of center = [x, y] [m] and radius [m].")
    listed = [v["id"] for v in raw.get("vehicles", []) if isinstance(v, dict) and "id" in v]
    ids = base.vehicle_ids
    shown = ", ".join(ids) if len(ids) <= 8 else f"{', '.join(ids[:3])}, …, {ids[-1]} ({len(ids)})"
    lines += ["", f"# The vehicles of {title}: {shown}."]
    if listed:
        lines += [f"# One of them, changed by its id (the keys not written stay {title}'s):",
                  *_vehicle(base.vehicle(listed[0]))]
    for group in raw.get("vehicle_groups", []):
        lines += [f"# The vehicles placed by the group {group['id']} are changed through it:",
                  *_block("[[vehicle_groups]]", group, {"id": "", **GROUP_KEYS})]
    return "\n".join(line.rstrip() for line in lines) + "\n"


def write_new(target: str, *, base: str) -> Path:
    """Write the file ``target`` (``NAME`` or ``NAME.toml``, also in a folder) extending ``base``;
    refuses to overwrite. Raises :class:`ScenarioError` (one line) for a bad name, base or file."""
    path = Path(target if target.endswith(".toml") else f"{target}.toml")
    name = path.name[:-len(".toml")]
    try:
        check_safe_name("name", name)
    except FieldError as exc:
        raise ScenarioError(str(path), "scenario.name", exc.reason) from None
    sc = load_scenario(base)
    raw = read_raw(base)[0]
    if base in bundled_names() and not Path(base).is_file():
        extends = base
    elif base.endswith(".toml"):
        extends = os.path.relpath(Path(base).resolve(), path.parent.resolve())
    else:
        raise ScenarioError("--from", base, "a base file must end in .toml (extends tells a file from a bundled "
                            "scenario's name by it)")
    text = template_text(path, extends=extends, base=sc, raw=raw)
    try:
        with path.open("x", encoding="utf-8") as f:
            f.write(text)
    except FileExistsError:
        reason = "exists: not overwritten (choose another name, or remove the file)"
        raise ScenarioError(str(path), "", reason) from None
    except OSError as exc:
        raise ScenarioError(str(path), "", f"cannot write the file ({exc.strerror or exc})") from None
    return path
