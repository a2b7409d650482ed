"""The scenario: every number a run depends on, loaded from TOML into frozen, validated sections.

The launcher loads the scenario (a bundled name or a file, with the bases it ``extends`` merged
in: ``fleet/scenario/extends.py``), applies the CLI overrides (``--seed``, ``--duration``,
``--controller``, ``--set KEY=VALUE``), validates it, writes the resolved file to the run folder
and hands *that* file to every process, so all processes of a run, on any host, read the same
numbers. ``docs/scenarios.md`` documents every key.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import importlib.resources
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any, ClassVar

from fleet.model.paths import Circle, Line, Path, Sinusoid, SpeedProfile, UTurn
from fleet.model.vehicles import VehicleModel
from fleet.scenario.channel import ChannelConfig
from fleet.scenario.collision import CollisionConfig
from fleet.scenario.coop import CooperationConfig
from fleet.scenario.estimation import MHEConfig, MHEModel, ObserverConfig, SwayEstimate
from fleet.scenario.extends import EXTENDS, REMOVE, merge_scenario, remove_keys
from fleet.scenario.faults import FaultsConfig
from fleet.scenario.groups import expand
from fleet.scenario.mpc import MPCConfig
from fleet.scenario.presets import DEFAULT as DEFAULT_PRESET
from fleet.scenario.presets import PRESET_KEY, Change, Preset, get_preset
from fleet.scenario.presets import changes as preset_key_changes
from fleet.scenario.presets import overrides as preset_overrides
from fleet.scenario.schema import (
    MAX_FILE_BYTES,
    MAX_NESTING,
    FieldError,
    ScenarioError,
    build,
    check_safe_name,
    dumps_toml,
    nesting_depth,
    to_plain,
)

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class Controller(enum.Enum):
    """Outer-loop path-following law (docs/model.md#reference-law-flc, #mpc)."""

    FLC = "flc"  # feedback-linearising reference law (4.15), saturated to U
    MPC = "mpc"  # receding horizon, no contractive constraint
    LMPC = "lmpc"  # with the contractive constraint against the saturated reference law
    LMPC_VT = "lmpc-vt"  # L-MPC with a bounded virtual-target speed (docs/model.md#mpc-and-l-mpc)


@dataclass(frozen=True)
class ScenarioMeta:
    name: str
    duration_s: float
    description: str = ""
    seed: int = 0
    # the mission's length, which the verdict judges the end against (docs/outputs.md, "Mission
    # verdict"); None: duration_s. --duration changes duration_s and keeps the file's here.
    mission_s: float | None = None

    def validate(self) -> None:
        check_safe_name("name", self.name)  # run folders are named after it
        if self.duration_s <= 0:
            raise FieldError("duration_s", "must be positive")
        if self.mission_s is not None and not (math.isfinite(self.mission_s) and self.mission_s > 0):
            raise FieldError("mission_s", "must be a finite positive number of seconds")
        if self.seed < 0:
            raise FieldError("seed", "must be a non-negative integer")


@dataclass(frozen=True)
class TimeConfig:
    """Time grids (docs/scenarios.md "[time]"). All rates are integer multiples of ``tick_s``."""

    tick_s: float = 0.05  # bus tick: one lockstep exchange; the inner loop runs every tick
    plant_step_s: float = 0.01  # RK4 step of the world (docs/model.md#plant)
    control_step_s: float = 0.2  # outer loop t_s (Table 6-3)

    def validate(self) -> None:
        for name in ("tick_s", "plant_step_s", "control_step_s"):
            if getattr(self, name) <= 0:
                raise FieldError(name, "must be positive")
        if self.tick_s < MIN_TICK_S:
            raise FieldError("tick_s", f"{self.tick_s:g} s is below {MIN_TICK_S:g} s: every tick is a bus "
                             "round trip of ~1 ms, the run would never progress")
        if not _is_multiple(self.tick_s, self.plant_step_s):
            raise FieldError("tick_s", f"must be an integer multiple of plant_step_s ({self.plant_step_s})")
        if self.tick_s / self.plant_step_s > MAX_RATIO * (1 + 1e-9):
            raise FieldError("plant_step_s", f"{self.plant_step_s:g} s makes {self.tick_s / self.plant_step_s:.3g} "
                             f"RK4 steps per tick (at most {MAX_RATIO}): the run would never progress")
        if not _is_multiple(self.control_step_s, self.tick_s):
            raise FieldError("control_step_s", f"must be an integer multiple of tick_s ({self.tick_s})")
        if self.control_step_s / self.tick_s > MAX_RATIO * (1 + 1e-9):
            raise FieldError("control_step_s", f"at most {MAX_RATIO} ticks per control step")

    @property
    def substeps(self) -> int:
        return round(self.tick_s / self.plant_step_s)

    @property
    def ticks_per_control(self) -> int:
        return round(self.control_step_s / self.tick_s)


# limits on sizes that would never progress (docs/reliability.md): a bus tick is a Zenoh round trip
# of ~1 ms, so a tick below 1 ms or a million RK4 steps per tick would hang the run, not fail it
MIN_TICK_S = 1e-3
MAX_RATIO = 1000  # plant steps per tick, ticks per control step
MAX_TICKS = 10_000_000  # ticks of a run (~3 h of wall clock at the fastest lockstep)


def _is_multiple(a: float, b: float) -> bool:
    n = a / b
    return round(n) >= 1 and abs(n - round(n)) < 1e-9


@dataclass(frozen=True)
class CurrentConfig:
    """Constant irrotational ocean current in {I} (docs/model.md#plant)."""

    velocity_mps: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class PlantConfig:
    """The true plant's model options (docs/model.md#plant); read by the world (``world/plant.py``)
    and by the vehicles' model-based estimator (``vehicle/estimation/mhe_nav.py``), which models its own physics.

    ``sway_kinematics``: true (default, realistic) keeps the relative sway in the kinematics,
    η̇ = J(ψ) ν_r + v_c; false reads the thesis's (3.26) literally, η̇ = J(ψ)(u_r, 0, r) + v_c ("0 + v_c";
    the dynamics, sway included, unchanged)."""

    sway_kinematics: bool = True


@dataclass(frozen=True)
class ObstacleConfig:
    center: tuple[float, float]  # [m] in {I}
    radius: float  # [m]

    def validate(self) -> None:
        if self.radius <= 0:
            raise FieldError("radius", "must be positive")


class PathType(enum.Enum):
    LINE = "line"
    CIRCLE = "circle"
    SINUSOID = "sinusoid"
    U_TURN = "u_turn"


@dataclass(frozen=True)
class PathConfig:
    """p_ref(γ): ``line`` (origin, direction), ``circle`` (center, radius), ``sinusoid``
    (amplitude, wavenumber: p = (γ, A sin(ω γ))), ``u_turn`` (center, radius, ref_radius, leg_length:
    one U of a lawn-mower survey, fleet.model.paths.UTurn)."""

    type: PathType
    origin: tuple[float, float] | None = None
    direction: tuple[float, float] | None = None
    center: tuple[float, float] | None = None
    radius: float | None = None
    amplitude: float | None = None
    wavenumber: float | None = None
    ref_radius: float | None = None
    leg_length: float | None = None

    _NEEDS: ClassVar[dict[PathType, tuple[str, ...]]] = {
        PathType.LINE: ("origin", "direction"),
        PathType.CIRCLE: ("center", "radius"),
        PathType.SINUSOID: ("amplitude", "wavenumber"),
        PathType.U_TURN: ("center", "radius", "ref_radius", "leg_length"),
    }

    def validate(self) -> None:
        needs = self._NEEDS[self.type]
        for name in ("origin", "direction", "center", "radius", "amplitude", "wavenumber", "ref_radius", "leg_length"):
            given = getattr(self, name) is not None
            if name in needs and not given:
                raise FieldError(name, f"required for a {self.type.value} path")
            if name not in needs and given:
                raise FieldError(name, f"not a key of a {self.type.value} path (it takes {', '.join(needs)})")
        if self.type in (PathType.CIRCLE, PathType.U_TURN) and self.radius <= 0:
            raise FieldError("radius", "must be positive")
        if self.type is PathType.U_TURN and (self.ref_radius <= 0 or self.leg_length <= 0):
            raise FieldError("ref_radius" if self.ref_radius <= 0 else "leg_length", "must be positive")
        if self.type is PathType.LINE and math.hypot(*self.direction) == 0:
            raise FieldError("direction", "must be non-zero")

    def build(self) -> Path:
        if self.type is PathType.LINE:
            return Line(origin=self.origin, direction=self.direction)
        if self.type is PathType.CIRCLE:
            return Circle(center=self.center, radius=self.radius)
        if self.type is PathType.U_TURN:
            return UTurn(center=self.center, radius=self.radius, ref_radius=self.ref_radius,
                         leg_length=self.leg_length)
        return Sinusoid(amplitude=self.amplitude, wavenumber=self.wavenumber)


@dataclass(frozen=True)
class SpeedConfig:
    """Speed assignment u_ref(γ): either a path speed ``mps`` (+ ``amplitude_mps``·sin(``wavenumber``·γ))
    or a γ-rate ``gamma_rate`` [γ-units/s], piecewise constant with ``gamma_breakpoints``."""

    mps: float | None = None
    amplitude_mps: float = 0.0
    wavenumber: float = 0.0
    gamma_rate: tuple[float, ...] | None = None
    gamma_breakpoints: tuple[float, ...] = ()

    def validate(self) -> None:
        if (self.mps is None) == (self.gamma_rate is None):
            raise FieldError("mps", "give exactly one of mps and gamma_rate")
        if self.gamma_rate is not None:
            if len(self.gamma_rate) != len(self.gamma_breakpoints) + 1:
                raise FieldError("gamma_breakpoints", "needs one value fewer than gamma_rate")
            if list(self.gamma_breakpoints) != sorted(self.gamma_breakpoints):
                raise FieldError("gamma_breakpoints", "must be increasing")

    def build(self) -> SpeedProfile:
        if self.mps is not None:
            return SpeedProfile(unit="mps", base=self.mps, amplitude=self.amplitude_mps, wavenumber=self.wavenumber)
        return SpeedProfile(unit="gamma_rate", breakpoints=self.gamma_breakpoints, values=self.gamma_rate)


@dataclass(frozen=True)
class InputSetConfig:
    """Input set U of the outer loop (Table 6-2)."""

    u_min_mps: float = 0.0
    u_max_mps: float = 1.5
    r_max_radps: float = 0.5

    def validate(self) -> None:
        if not self.u_min_mps < self.u_max_mps:
            raise FieldError("u_max_mps", "must exceed u_min_mps")
        if self.r_max_radps <= 0:
            raise FieldError("r_max_radps", "must be positive")


@dataclass(frozen=True)
class FLCConfig:
    """Reference law (4.15): δ < 0 and K_k (Table B1)."""

    delta_m: float = -0.5
    kk: tuple[float, float] = (1.0, 0.6)

    def validate(self) -> None:
        if self.delta_m >= 0:
            raise FieldError("delta_m", "must be negative (δ < 0, thesis §4.2)")
        if min(self.kk) <= 0:
            raise FieldError("kk", "gains must be positive")


class InnerSway(enum.Enum):
    """Where the sway v̂ of the inner loop's (4.41) coupling terms comes from (``inner.coupling = true``)."""

    ESTIMATE = "estimate"  # the vehicle's sway estimate (observer.sway = "model", the sway-aware MHE); 0 where none
    # the inner loop's own: the nominal sway row on the measured (u, r) (vehicle/estimation/sway.py), seen by the
    # inner loop only — the observer and the outer loop keep their kinematics (e.g. v_r = 0 on (3.26) as printed)
    MODEL = "model"


@dataclass(frozen=True)
class InnerLoopConfig:
    """Inner loop (4.38)–(4.43): τ = K_d (u_d − u) + D(u) u_d, gain magnitudes (docs/model.md#inner-loop)."""

    kd: tuple[float, float] = (50.0, 50.0)
    # true: keep (4.41)'s C(ν)ν and sway–yaw damping terms with the sway estimate v̂ (vehicle/control/inner.py)
    coupling: bool = False
    sway: InnerSway = InnerSway.ESTIMATE

    def validate(self) -> None:
        if min(self.kd) <= 0:
            raise FieldError("kd", "gain magnitudes must be positive (the stable sign is applied)")
        if self.sway is InnerSway.MODEL and not self.coupling:
            raise FieldError("sway", '"model" needs coupling = true (the sway enters only (4.41)\'s coupling terms)')


@dataclass(frozen=True)
class ActuatorConfig:
    """Thrust saturation and optional slew limits of the world's actuators (docs/model.md#plant).

    The thesis gives no thrust limits. The defaults are wide enough that neither vehicle saturates in
    steady motion (Mares' Munk moment (m − Y_v̇ − m + X_u̇)·u·v reaches ~20 N m in a tight turn, so a
    20 N m limit lets its yaw run away) and bind only in hard transients; docs/decisions.md."""

    tau_u_min_n: float = -100.0
    tau_u_max_n: float = 100.0
    tau_r_max_nm: float = 100.0
    tau_u_rate_n_per_s: float | None = None
    tau_r_rate_nm_per_s: float | None = None

    def validate(self) -> None:
        if not self.tau_u_min_n < self.tau_u_max_n:
            raise FieldError("tau_u_max_n", "must exceed tau_u_min_n")
        if self.tau_r_max_nm <= 0:
            raise FieldError("tau_r_max_nm", "must be positive")
        for name in ("tau_u_rate_n_per_s", "tau_r_rate_nm_per_s"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise FieldError(name, "must be positive (omit it for no rate limit)")


@dataclass(frozen=True)
class SensorConfig:
    """Measurement noise variances (docs/model.md#plant); zero means exact."""

    sigma2_x_m2: float = 0.0
    sigma2_y_m2: float = 0.0
    sigma2_psi_rad2: float = 0.0
    sigma2_u_m2ps2: float = 0.0
    sigma2_r_rad2ps2: float = 0.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            if getattr(self, f.name) < 0:
                raise FieldError(f.name, "a variance cannot be negative")


@dataclass(frozen=True)
class VehicleConfig:
    id: str
    model: VehicleModel
    start: tuple[float, float, float]  # (x [m], y [m], ψ [rad])
    path: PathConfig
    speed: SpeedConfig
    gamma0: float = 0.0
    start_speed_mps: float = 0.0  # initial surge speed relative to water
    controller: Controller = Controller.LMPC
    inputs: InputSetConfig = field(default_factory=InputSetConfig)
    flc: FLCConfig = field(default_factory=FLCConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    inner: InnerLoopConfig = field(default_factory=InnerLoopConfig)
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    mhe: MHEConfig = field(default_factory=MHEConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    plant_overrides: dict[str, float] = field(default_factory=dict)  # true-plant coefficients (§6.3)

    @property
    def has_sway_estimate(self) -> bool:
        """Does the vehicle estimate its sway v̂ (vehicle/core.py): the sway-aware MHE, or the observer
        with its sway model?"""
        return (self.mhe.enabled and self.mhe.model is MHEModel.DYNAMIC) or (
            self.observer.enabled and self.observer.sway is SwayEstimate.MODEL)

    def validate(self) -> None:
        check_safe_name("id", self.id)  # a Zenoh key chunk, a TOML key, a file name: ASCII only
        try:
            params = self.model.params.with_overrides(**self.plant_overrides)
        except KeyError as exc:
            raise FieldError("plant_overrides", str(exc.args[0])) from None
        check_physical(params, given=set(self.plant_overrides))


def check_physical(p: Any, *, given: set[str] = frozenset(), key: str = "plant_overrides") -> None:
    """A plant the world can integrate (3.19)–(3.21): m > 0, I_z > 0, the mass matrix M with added
    mass positive definite (m − X_u̇ > 0, m − Y_v̇ > 0, I_z − N_ṙ > 0 and the sway–yaw block's
    determinant (m − Y_v̇)(I_z − N_ṙ) − Y_ṙ N_v̇ > 0), and dissipative self-damping: X_u, Y_v, N_r,
    X_|u|u, Y_|v|v, N_|r|r ≤ 0 (Fossen's sign convention, D(ν) = −diag(…) ⪰ 0). Cross terms (Y_r,
    N_v, Y_|r|r, N_|v|v) may take any sign. Raises :class:`FieldError` naming the coefficient."""
    def name(*coefs: str) -> str:  # the key to blame: an overridden one where there is one
        picked = next((c for c in coefs if c in given), coefs[0])
        return f"{key}.{picked}"

    if not p.m > 0:
        raise FieldError(name("m"), f"mass m = {p.m:g} kg must be positive")
    if not p.Iz > 0:
        raise FieldError(name("Iz"), f"inertia I_z = {p.Iz:g} kg m² must be positive")
    for coefs, what in ((("Xu_dot", "m"), p.m - p.Xu_dot), (("Yv_dot", "m"), p.m - p.Yv_dot),
                        (("Nr_dot", "Iz"), p.Iz - p.Nr_dot)):
        if not what > 0:
            label = "m − X_u̇" if coefs[0] == "Xu_dot" else "m − Y_v̇" if coefs[0] == "Yv_dot" else "I_z − N_ṙ"
            raise FieldError(name(*coefs), f"{label} = {what:g} must be positive (mass with added mass, (3.19))")
    det = (p.m - p.Yv_dot) * (p.Iz - p.Nr_dot) - p.Yr_dot * p.Nv_dot
    if not det > 0:
        raise FieldError(name("Yr_dot", "Nv_dot"), f"the mass matrix is singular or indefinite: "
                         f"(m − Y_v̇)(I_z − N_ṙ) − Y_ṙ N_v̇ = {det:g} must be positive")
    for coef in ("Xu", "Yv", "Nr", "Xuu", "Yvv", "Nrr"):
        if getattr(p, coef) > 0:
            raise FieldError(name(coef), f"{coef} = {getattr(p, coef):g} would feed energy in: self-damping "
                             "coefficients must be ≤ 0 (D(ν) = −diag(X_u, Y_v, N_r) − … ⪰ 0)")


@dataclass(frozen=True)
class Scenario:
    scenario: ScenarioMeta
    vehicles: tuple[VehicleConfig, ...]
    time: TimeConfig = field(default_factory=TimeConfig)
    current: CurrentConfig = field(default_factory=CurrentConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    cooperation: CooperationConfig = field(default_factory=CooperationConfig)
    obstacles: tuple[ObstacleConfig, ...] = ()
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)

    def validate(self) -> None:
        if not self.vehicles:
            raise FieldError("vehicles", "at least one vehicle is needed")
        ids = [v.id for v in self.vehicles]
        for i, vid in enumerate(ids):
            if vid in ids[:i]:
                raise FieldError(f"vehicles[{i}].id", f"duplicate vehicle id {vid!r}")
        for i, v in enumerate(self.vehicles):
            ratio = v.mhe.step_s / self.time.tick_s
            if v.mhe.enabled and (round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9):
                raise FieldError(f"vehicles[{i}].mhe.step_s", "must be an integer multiple of time.tick_s")
            if v.inner.coupling and v.inner.sway is InnerSway.ESTIMATE and not v.has_sway_estimate:
                raise FieldError(f"vehicles[{i}].inner.coupling",
                                 'true needs a sway estimate v̂ (observer.sway = "model" with the observer on, or '
                                 'mhe.model = "dynamic") or inner.sway = "model"; without one v̂ = 0 and the law '
                                 "is (4.42)")
        self.channel.check_ids(ids)
        self.cooperation.check_ids(ids)
        timeout = self.cooperation.neighbour_timeout_s
        if timeout is not None and not timeout > self.time.control_step_s:
            raise FieldError("cooperation.neighbour_timeout_s",
                             f"must exceed time.control_step_s ({self.time.control_step_s:g} s)")
        self.faults.check(ids, self.time.tick_s, self.scenario.duration_s)
        self._check_collision()
        if self.scenario.duration_s < self.time.tick_s * (1.0 - 1e-9):  # a 0-tick run: nothing would happen
            raise FieldError("scenario.duration_s", f"{self.scenario.duration_s:g} s is shorter than one tick "
                             f"(time.tick_s = {self.time.tick_s:g} s): the run would have no step")
        if self.scenario.duration_s / self.time.tick_s > MAX_TICKS:
            raise FieldError("scenario.duration_s", f"{self.scenario.duration_s:g} s is more than {MAX_TICKS:.0e} "
                             f"ticks of {self.time.tick_s:g} s")
        for i, v in enumerate(self.vehicles):
            if v.mhe.enabled and v.mhe.step_s / self.time.tick_s > MAX_RATIO * (1 + 1e-9):
                raise FieldError(f"vehicles[{i}].mhe.step_s", f"at most {MAX_RATIO} ticks per MHE step")

    def _check_collision(self) -> None:
        """``[collision]`` needs a receding-horizon controller (the constraints live in its OCP)."""
        if self.collision.enabled and not any(v.controller is not Controller.FLC for v in self.vehicles):
            raise FieldError("collision.enabled", "needs a vehicle with controller mpc, lmpc or lmpc-vt")

    # -- conveniences ------------------------------------------------------------------------
    @property
    def ticks(self) -> int:
        """Number of bus ticks of the mission (t = k·tick_s, k = 0 … ticks)."""
        return round(self.scenario.duration_s / self.time.tick_s)

    def vehicle(self, vid: str) -> VehicleConfig:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        return tuple(v.id for v in self.vehicles)

    @property
    def acoustic(self) -> bool:
        """Whether a modem can send anything in this run: γ packets (cooperation) or trajectory packets
        (collision avoidance). Without, the vehicles send no TxBatch and wait for no RxBatch and the
        channel steps on the world's Truth alone (docs/keys.md)."""
        return self.cooperation.enabled or self.collision.enabled


# -- loading --------------------------------------------------------------------------------------
def bundled_names() -> list[str]:
    root = importlib.resources.files("scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def bundled_description(name: str) -> str:
    meta = read_raw(name)[0].get("scenario", {})
    return str(meta.get("description", "")) if isinstance(meta, dict) else ""


def _bundled_dir() -> Traversable:
    return importlib.resources.files("scenarios")


def _read_toml(file: Traversable | FsPath, label: str) -> dict[str, Any]:
    """One scenario file's tables: its size (at most :data:`MAX_FILE_BYTES`, checked before
    reading), its text (UTF-8), its nesting (at most :data:`MAX_NESTING`, checked before
    parsing: the TOML parser recurses), then the parse; any failure one :class:`ScenarioError`."""
    try:
        if isinstance(file, FsPath) and file.stat().st_size > MAX_FILE_BYTES:
            raise ScenarioError(label, "", f"{file.stat().st_size} bytes: a scenario file holds at most "
                                f"{MAX_FILE_BYTES} bytes (1 MiB)")
        with file.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)  # a file growing after the stat, or a bundled one
    except OSError as exc:
        raise ScenarioError(label, "", f"cannot read the file ({exc.strerror or exc})") from None
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError(label, "", f"more than {MAX_FILE_BYTES} bytes: a scenario file holds at most "
                            f"{MAX_FILE_BYTES} bytes (1 MiB)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad = exc.object[exc.start:exc.start + 1]
        raise ScenarioError(label, "", f"not UTF-8 text (byte {exc.start}: {bad!r})") from None
    return _parse_toml(text, label, "")


_TOML_OPAQUE = re.compile(r'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*', re.S)
_TOML_BRACKET = re.compile(r"[\[\]{}]")


def toml_nesting(text: str) -> int:
    """How deep the arrays and inline tables of TOML ``text`` are nested (brackets outside strings
    and comments), without parsing it: ``[[[1]]]`` is 3. A table header ``[a]`` counts 1."""
    depth = deepest = 0
    for m in _TOML_BRACKET.finditer(_TOML_OPAQUE.sub("", text)):
        depth += 1 if m.group() in "[{" else -1
        if depth > deepest:
            deepest = depth
            if deepest > MAX_NESTING:
                break
    return deepest


_TOML_NOT_KEY = re.compile(r"[^\w \t.\-]+")  # what ends a (dotted) key: '=', brackets, commas, newlines, …


def toml_dots(text: str) -> int:
    """The most dots of one dotted key (or header) of TOML ``text``, outside strings and comments,
    without parsing it: ``a.b.c = 1`` is 2. A number has at most one (``1.5``). Linear in the text:
    the parser takes time quadratic in a key's dots (10 000 of them: most of a minute)."""
    return max((piece.count(".") for piece in _TOML_NOT_KEY.split(_TOML_OPAQUE.sub("", text))), default=0)


def _parse_toml(text: str, label: str, key: str, *, prefix: str = "") -> dict[str, Any]:
    """``text`` parsed (``prefix`` + text for a ``--set`` value), its nesting checked before (brackets,
    and the dots of one key: dotted keys nest without brackets) and after (headers and dotted keys
    together); errors name ``label`` and ``key``."""
    if toml_nesting(text) > MAX_NESTING:
        raise ScenarioError(label, key, f"arrays or tables nested more than {MAX_NESTING} deep")
    if toml_dots(text) >= MAX_NESTING:
        raise ScenarioError(label, key, f"tables nested more than {MAX_NESTING} deep (dotted keys or headers)")
    try:
        data = tomllib.loads(prefix + text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(label, key, f"invalid TOML: {exc}") from None
    except RecursionError:  # (the check above makes this unreachable for any file it measured)
        raise ScenarioError(label, key, f"arrays or tables nested more than {MAX_NESTING} deep") from None
    if nesting_depth(data) > MAX_NESTING:
        raise ScenarioError(label, key, f"tables nested more than {MAX_NESTING} deep (dotted keys or headers)")
    return data


@dataclass(frozen=True)
class _Source:
    """One scenario file: ``label`` names it in errors, ``folder`` is where the paths in its
    ``extends`` start, ``identity`` tells two routes to one file apart from two files (cycles)."""

    label: str
    folder: Traversable | FsPath
    identity: str


def _open_spec(spec: str) -> tuple[dict[str, Any], _Source]:
    """The raw tables of a bundled scenario name or a file path as given on the command line."""
    p = FsPath(spec)
    # a file path; a folder that happens to share a bundled scenario's name (a run folder "1b/") is not one
    if "\0" in spec:
        raise ScenarioError(repr(spec), "", "a scenario name or file cannot contain a NUL byte")
    if spec.endswith(".toml") or p.is_file() or (p.exists() and not (p.is_dir() and spec in bundled_names())):
        if not p.is_file():
            raise ScenarioError(spec, "", "no such scenario file")
        return _read_toml(p, str(p)), _Source(str(p), p.parent, os.path.realpath(p))
    if spec not in bundled_names():
        names = ", ".join(bundled_names())
        raise ScenarioError(spec, "", f"not a bundled scenario (bundled: {names}) nor a .toml file")
    return _open_bundled(f"{spec}.toml")


def _open_bundled(file_name: str) -> tuple[dict[str, Any], _Source]:
    label = f"scenarios/{file_name}"
    return _read_toml(_bundled_dir().joinpath(file_name), label), _Source(label, _bundled_dir(), label)


def _open_base(value: Any, source: _Source) -> tuple[dict[str, Any], _Source]:
    """The file named by ``scenario.extends = value`` of ``source``: a path ending in ``.toml``
    (relative to ``source``'s folder, or absolute), else a bundled scenario's name."""
    key = f"scenario.{EXTENDS}"
    if not isinstance(value, str) or not value or "\0" in value:
        raise ScenarioError(source.label, key, f"expected a bundled scenario name or a .toml file, got {value!r}")
    if not value.endswith(".toml"):
        if value not in bundled_names():
            names = ", ".join(bundled_names())
            raise ScenarioError(source.label, key, f"{value!r} is not a bundled scenario (bundled: {names}) "
                                "nor a .toml file")
        return _open_bundled(f"{value}.toml")
    if isinstance(source.folder, FsPath):
        path = FsPath(os.path.normpath(source.folder / value))  # an absolute value stays absolute
        if not path.is_file():
            raise ScenarioError(source.label, key, f"no such scenario file {str(path)!r}")
        return _read_toml(path, str(path)), _Source(str(path), path.parent, os.path.realpath(path))
    if "/" in value or not source.folder.joinpath(value).is_file():  # a bundled file: a sibling only
        raise ScenarioError(source.label, key, f"no bundled scenario file {value!r}")
    return _open_bundled(value)


def _resolve(raw: dict[str, Any], source: _Source, chain: tuple[_Source, ...]) -> list[tuple[dict[str, Any], str]]:
    """``raw`` with its ``extends`` resolved: [(tables, label)] of this file and of each base
    below it (each merged as far as that file), this file first."""
    meta = raw.get("scenario")
    if not isinstance(meta, dict) or (EXTENDS not in meta and REMOVE not in meta):
        return [(raw, source.label)]
    if EXTENDS not in meta:
        raise ScenarioError(source.label, f"scenario.{REMOVE}", f"only in a file that extends another "
                            f"(scenario.{EXTENDS})")
    base_raw, base = _open_base(meta.pop(EXTENDS), source)
    removals = meta.pop(REMOVE, [])
    chain = (*chain, source)
    seen = [s.identity for s in chain]
    if base.identity in seen:
        files = " -> ".join([s.label for s in chain[seen.index(base.identity):]] + [base.label])
        raise ScenarioError(source.label, f"scenario.{EXTENDS}", f"extends itself through a cycle: {files}")
    below = _resolve(base_raw, base, chain)
    merged = copy.deepcopy(below[0][0])
    remove_keys(merged, removals, label=source.label, base_label=base.label)
    return [(merge_scenario(merged, raw, source.label), source.label), *below]


def read_chain(spec: str) -> list[tuple[dict[str, Any], str]]:
    """The raw tables of a bundled scenario name or a file path with ``extends`` resolved, and a
    name for errors; then the same for each base it extends (docs/scenarios.md "Extending a scenario")."""
    raw, source = _open_spec(spec)
    return _resolve(raw, source, ())


def read_raw(spec: str) -> tuple[dict[str, Any], str]:
    """The raw TOML tables of a bundled scenario name or a file path (``extends`` resolved), and a
    name for errors."""
    return read_chain(spec)[0]


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (numbers, booleans, arrays, quoted strings), else a bare string.
    Nested deeper than :data:`MAX_NESTING`: a :class:`ScenarioError` (of ``--set``)."""
    try:
        return _parse_toml(text, "--set", "", prefix="v = ")["v"]
    except ScenarioError as exc:
        if "nested" in exc.reason:
            raise
        return text


def apply_override(raw: dict[str, Any], dotted: str, value: Any, label: str) -> None:
    """Set ``dotted`` (e.g. ``channel.loss_probability`` or ``vehicles.asc1.flc.delta_m``; the
    form ``vehicles.*.KEY`` sets every vehicle) in the raw tables. Keys are checked when built."""
    parts = dotted.split(".")
    if not all(parts):
        raise ScenarioError(label, dotted, "malformed key in --set")
    if parts[0] == "vehicles":
        if len(parts) < 3:
            raise ScenarioError(label, dotted, "use vehicles.<id>.<key> (or vehicles.*.<key>)")
        vehicles = raw.get("vehicles", [])
        targets = [v for v in vehicles if parts[1] in ("*", v.get("id"))]
        if not targets:
            known = ", ".join(str(v.get("id")) for v in vehicles)
            raise ScenarioError(label, dotted, f"no vehicle {parts[1]!r} (vehicles: {known})")
        for v in targets:
            _set_in(v, parts[2:], value, label, dotted)
        return
    _set_in(raw, parts, value, label, dotted)


def _set_in(table: dict[str, Any], parts: list[str], value: Any, label: str, dotted: str) -> None:
    for p in parts[:-1]:
        nxt = table.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(label, dotted, f"{p!r} is not a table")
        table = nxt
    table[parts[-1]] = value


def load_scenario(
    spec: str,
    *,
    preset: str | None = None,
    overrides: tuple[tuple[str, Any], ...] = (),
    seed: int | None = None,
    duration_s: float | None = None,
    controller: str | None = None,
) -> Scenario:
    """Load, override and validate. Raises :class:`ScenarioError` with file, key and reason.

    ``preset``: a preset's name (fleet/scenario/presets.py) in place of the file's ``[scenario]
    preset`` (``"default"``: none); its keys are applied before ``overrides``, which win."""
    chain = read_chain(spec)
    raw, label = chain[0]
    try:
        return _build(raw, label, preset=preset, overrides=overrides, seed=seed, duration_s=duration_s,
                      controller=controller)
    except ScenarioError as exc:
        raise _blame(exc, chain) from None


def _chosen_preset(raw: dict[str, Any], label: str, preset: str | None) -> Preset | None:
    """The preset of a run: ``--preset`` if given, else the file's ``[scenario] preset`` (taken out
    of the tables: the resolved scenario has its keys applied, not its name)."""
    meta = raw.get("scenario")
    in_file = meta.pop(PRESET_KEY, None) if isinstance(meta, dict) else None
    if preset is not None:
        return get_preset(preset, file="--preset", key="")
    if in_file is not None:
        return get_preset(in_file, file=label, key=f"scenario.{PRESET_KEY}")
    return None


def preset_changes(spec: str, *, preset: str | None = None, overrides: tuple[tuple[str, Any], ...] = (),
                   **load: Any) -> tuple[Preset | None, list[Change]]:
    """The preset a load of ``spec`` applies (as :func:`load_scenario` chooses it) and each key it
    changes there: the value without the preset and with it (``overrides`` and ``load`` in both)."""
    raw, label = read_chain(spec)[0]
    raw = copy.deepcopy(raw)
    expand(raw, label, vehicle_keys=frozenset(f.name for f in dataclasses.fields(VehicleConfig)))
    chosen = _chosen_preset(raw, label, preset)
    if chosen is None:
        return None, []
    before = to_plain(load_scenario(spec, preset=DEFAULT_PRESET, overrides=overrides, **load))
    after = to_plain(load_scenario(spec, preset=chosen.name, overrides=overrides, **load))
    return chosen, preset_key_changes(chosen, raw, before, after)


def _blame(exc: ScenarioError, chain: list[tuple[dict[str, Any], str]]) -> ScenarioError:
    """An error of a file that extends others, on the deepest file of its chain that has it alone:
    a key a base gets wrong is reported on that base, one the extension makes wrong on the extension."""
    if exc.file != chain[0][1]:  # an error of an option (--controller), not of the file
        return exc
    for raw, label in reversed(chain[1:]):
        try:
            _build(raw, label)
        except ScenarioError as alone:
            if (alone.key, alone.reason) == (exc.key, exc.reason):
                return alone
    return exc


def _build(
    raw: dict[str, Any],
    label: str,
    *,
    preset: str | None = None,
    overrides: tuple[tuple[str, Any], ...] = (),
    seed: int | None = None,
    duration_s: float | None = None,
    controller: str | None = None,
) -> Scenario:
    """The raw tables of one resolved file (changed in place) with the preset and the overrides, as a Scenario."""
    # [defaults.vehicle] and [[vehicle_groups]] into plain [[vehicles]]
    expand(raw, label, vehicle_keys=frozenset(f.name for f in dataclasses.fields(VehicleConfig)))
    chosen = _chosen_preset(raw, label, preset)
    if chosen is not None:  # before --set: the command line's keys win
        for pk, dotted in preset_overrides(chosen, raw):
            apply_override(raw, dotted, copy.deepcopy(pk.value), label)
    for key, value in overrides:
        apply_override(raw, key, value, label)
    meta = raw.setdefault("scenario", {})
    if not isinstance(meta, dict):
        raise ScenarioError(label, "scenario", "expected a table")
    if seed is not None:
        meta["seed"] = seed
    if duration_s is not None:
        file_s = meta.get("duration_s")
        if "mission_s" not in meta and isinstance(file_s, int | float) and not isinstance(file_s, bool):
            meta["mission_s"] = float(file_s)  # the run changes length, the mission does not
        meta["duration_s"] = duration_s
    if controller is not None:
        valid = [c.value for c in Controller]
        if controller not in valid:
            reason = f"unknown controller {controller!r} (choose from {', '.join(valid)})"
            raise ScenarioError("--controller", "", reason)
        for v in raw.get("vehicles", []):
            if isinstance(v, dict):
                v["controller"] = controller
    return build(Scenario, raw, file=label)


def dump_scenario(sc: Scenario) -> str:
    """The resolved scenario as TOML (what every process of the run loads)."""
    head = "# Resolved scenario: defaults filled in, CLI overrides applied; every process reads this.\n"
    return head + dumps_toml(to_plain(sc))
