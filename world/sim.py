"""The world's pure core: all true plants, the current, the sensors and the obstacles of a run.

Where it sits: ``world/node.py`` (the world process) drives it once per bus tick k — :meth:`World.truth` and
:meth:`World.measure` are published, the vehicles' thrust commands come back, and
:meth:`World.step` integrates every plant over [t_k, t_{k+1}) with τ held (zero-order hold), or
:meth:`World.step_vehicle` one plant as soon as its command is in. The world owns the integer tick;
t = k·tick_s is never accumulated. No I/O here.

A lost vehicle (its process died, its liveliness is gone or its scheduled crash came: the lockstep in
``world/node.py`` decides) is in :attr:`World.lost`: its plant is held at zero thrust — it drifts
with the current and keeps its momentum — and its truth rows carry ``lost = True``.
"""

from __future__ import annotations

import math

import numpy as np

from fleet.bus.messages import Meas, Truth, VehicleTruth
from fleet.model.angles import wrap_to_pi
from fleet.scenario.config import Scenario, VehicleConfig
from world.plant import ActuatorLimits, Plant
from world.sensors import SensorNoise, Sensors, rng_for


def _limits(v: VehicleConfig) -> ActuatorLimits:
    a = v.actuator
    return ActuatorLimits(
        tau_u_min_n=a.tau_u_min_n, tau_u_max_n=a.tau_u_max_n, tau_r_max_nm=a.tau_r_max_nm,
        tau_u_rate_n_per_s=a.tau_u_rate_n_per_s, tau_r_rate_nm_per_s=a.tau_r_rate_nm_per_s,
    )  # fmt: skip


def _noise(v: VehicleConfig) -> SensorNoise:
    s = v.sensors
    return SensorNoise(
        sigma2_x_m2=s.sigma2_x_m2, sigma2_y_m2=s.sigma2_y_m2, sigma2_psi_rad2=s.sigma2_psi_rad2,
        sigma2_u_m2ps2=s.sigma2_u_m2ps2, sigma2_r_rad2ps2=s.sigma2_r_rad2ps2,
    )  # fmt: skip


class World:
    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.k = 0
        self.tick_s = sc.time.tick_s
        self.obstacles = [(o.center[0], o.center[1], o.radius) for o in sc.obstacles]
        self.plants: dict[str, Plant] = {}
        self.sensors: dict[str, Sensors] = {}
        for v in sc.vehicles:
            params = v.model.params.with_overrides(**v.plant_overrides)
            self.plants[v.id] = Plant(
                params, eta0=v.start, nu_r0=(v.start_speed_mps, 0.0, 0.0), limits=_limits(v),
                current_xy=sc.current.velocity_mps, step_s=sc.time.plant_step_s,
                sway_kinematics=sc.plant.sway_kinematics,
            )  # fmt: skip
            self.sensors[v.id] = Sensors(_noise(v), rng_for(sc.scenario.seed, "sensors", v.id))
        self.lost: set[str] = set()  # vehicles held at zero thrust (no command from them)
        self.min_clearance = {vid: math.inf for vid in self.plants}
        self.penetration_ticks = {vid: 0 for vid in self.plants}
        for vid in self.plants:
            self._record_clearance(vid)

    @property
    def t(self) -> float:
        return self.k * self.tick_s

    def clearance(self, vid: str) -> float:
        """Distance from the vehicle's position to the nearest obstacle boundary [m] (< 0 inside)."""
        x, y = self.plants[vid].eta[:2]
        return min((math.hypot(x - cx, y - cy) - r for cx, cy, r in self.obstacles), default=math.inf)

    def _record_clearance(self, vid: str) -> None:
        c = self.clearance(vid)
        self.min_clearance[vid] = min(self.min_clearance[vid], c)
        if c < 0:
            self.penetration_ticks[vid] += 1

    def truth(self) -> Truth:
        rows = []
        for vid, p in self.plants.items():
            eta, nu = p.eta, p.nu
            tau_u, tau_r = p.tau_applied
            rows.append(VehicleTruth(
                vid=vid, x_m=float(eta[0]), y_m=float(eta[1]), psi_rad=float(eta[2]),
                u_mps=float(nu[0]), v_mps=float(nu[1]), r_radps=float(nu[2]),
                tau_u_n=float(tau_u), tau_r_nm=float(tau_r), clearance_m=self.clearance(vid),
                lost=vid in self.lost,
            ))  # fmt: skip
        return Truth(k=self.k, vehicles=tuple(rows))

    def measure(self, vid: str, k: int | None = None) -> Meas:
        """Meas(k) of one vehicle from its plant as it is now: ``k`` is the world's tick, or the
        next one for a plant already stepped ahead of the others (:meth:`step_vehicle`)."""
        p = self.plants[vid]
        z_eta, z_nu = self.sensors[vid].measure(p.eta, p.nu_r)
        return Meas(
            k=self.k if k is None else k, vid=vid, x_m=float(z_eta[0]), y_m=float(z_eta[1]),
            psi_rad=wrap_to_pi(z_eta[2]),  # a compass reads (−π, π]
            u_mps=float(z_nu[0]), r_radps=float(z_nu[1]),
        )  # fmt: skip

    def step(self, cmds: dict[str, tuple[float, float]], done: frozenset[str] | set[str] = frozenset()) -> None:
        """Integrate every plant over one tick with its held command (zero thrust for a lost
        vehicle, whatever ``cmds`` holds for it); k → k+1. ``done``: plants already stepped over
        this tick by :meth:`step_vehicle` (the plants are independent: the same states, whichever
        the order)."""
        for vid in self.plants:
            if vid not in done:
                self.step_vehicle(vid, cmds[vid])
        self.k += 1

    def step_vehicle(self, vid: str, cmd: tuple[float, float]) -> None:
        """One plant over tick k with its held command (zero thrust if lost), its clearance kept;
        the world's tick moves on in :meth:`step`, once every plant is at k+1."""
        tau_u, tau_r = (0.0, 0.0) if vid in self.lost else cmd
        self.plants[vid].step(tau_u, tau_r, self.tick_s)
        self._record_clearance(vid)

    def non_finite(self) -> tuple[str, str] | None:
        """The first vehicle (scenario order) whose true state η, ν_r holds a NaN or inf, and the
        bad components (``x=nan, u_r=inf``); None when every state is finite."""
        for vid in self.plants:
            bad = self.non_finite_state(vid)
            if bad is not None:
                return vid, bad
        return None

    def non_finite_state(self, vid: str) -> str | None:
        """The bad components of one vehicle's true state (``x=nan, u_r=inf``), None if finite."""
        p = self.plants[vid]
        state = dict(zip(("x", "y", "psi", "u_r", "v_r", "r"), (*p.eta, *p.nu_r), strict=True))
        bad = {k: float(v) for k, v in state.items() if not math.isfinite(v)}
        return ", ".join(f"{k}={v}" for k, v in bad.items()) if bad else None

    def positions(self) -> dict[str, np.ndarray]:
        return {vid: p.eta[:2].copy() for vid, p in self.plants.items()}
