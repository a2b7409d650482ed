"""One vehicle's guidance, navigation and control chain as a pure object (no Zenoh).

Where it sits: ``vehicle/__main__.py`` calls :meth:`VehicleCore.step` once per bus tick k with the
vehicle's sensor readings and the γ packets the channel delivered; it returns the thrust command
to hold over [t_k, t_{k+1}), the packets to hand the modem, and (at outer-loop steps) telemetry.
Per tick, in order (thesis Fig. 4-2):

    measurements ─▶ estimator (MHE (4.44)–(4.51)) ─▶ current observer ((4.52)–(4.58)) ─▶ outer loop
    (FLC / MPC / L-MPC, every t_s) ─▶ inner loop (every tick, (4.43)) ─▶ τ;   γ̇ = u_ref(γ) + ũ_c (4.28)

The stages live by role: the estimators in ``vehicle/estimation/`` (``mhe.py``, ``observer.py``,
``sway.py``), the outer and inner loops in ``vehicle/control/`` (``flc.py``, ``mpc.py`` with its OCP
and solver instances, ``inner.py``), what the vehicle shares with its neighbours in
``vehicle/cooperation/`` (``consensus.py``: ũ_c and the γ packets; ``collision.py``: the shared
plans). With ``mhe.model = "dynamic"`` the first two stages are one: the sway-aware MHE
(``vehicle/estimation/mhe_nav.py``) estimates η, ν_r and the current from the measurements and the τ
this core applied (through its own actuator model), and no observer runs.

Each stage is an object with one ``step`` method, built once here from the scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleet.bus.messages import Delivered, DeliveredTrajectory, EncounterEvent, Meas, Packet, TrajectoryPacket
from fleet.scenario.config import Controller, InnerSway, Scenario
from fleet.scenario.estimation import MHEModel, PositionInput, SwayEstimate, VelocityInput
from vehicle.control.flc import FLC, FLCGains, InputSet, OuterInput
from vehicle.control.inner import InnerLoop
from vehicle.cooperation.consensus import Cooperation


def build_outer_loop(sc: Scenario, vid: str):
    """The outer loop the scenario names for this vehicle (``controller`` key)."""
    v = sc.vehicle(vid)
    path, speed = v.path.build(), v.speed.build()
    gains = FLCGains(delta=v.flc.delta_m, kk=v.flc.kk)
    inputs = InputSet(u_min=v.inputs.u_min_mps, u_max=v.inputs.u_max_mps, r_max=v.inputs.r_max_radps)
    if v.controller is Controller.FLC:
        return FLC(path=path, speed=speed, gains=gains, inputs=inputs)
    from vehicle.control.mpc import MPC  # CasADi is loaded only by vehicles that need it

    obstacles = [(o.center[0], o.center[1], o.radius) for o in sc.obstacles]
    return MPC(path=path, speed=speed, gains=gains, inputs=inputs, cfg=v.mpc, obstacles=obstacles,
                     control_step_s=sc.time.control_step_s, variant=v.controller,
                     shadow_solver=v.mpc.shadow_solver, hydro=v.model.params, separation=sc.collision)


@dataclass
class StepResult:
    tau: tuple[float, float]
    packets: list[Packet] = field(default_factory=list)
    telemetry: dict[str, float] | None = None
    plan: np.ndarray | None = None
    trajectories: list[TrajectoryPacket] = field(default_factory=list)  # collision avoidance: the own plan
    neighbour_plans: dict[str, np.ndarray] = field(default_factory=dict)  # … the neighbours' plans used
    events: list[EncounterEvent] = field(default_factory=list)  # … and a deadlock broken at this step


class VehicleCore:
    def __init__(self, sc: Scenario, vid: str) -> None:
        self.sc, self.vid = sc, vid
        v = sc.vehicle(vid)
        self.cfg = v
        self.tick_s = sc.time.tick_s
        self.ticks_per_control = sc.time.ticks_per_control
        self.path, self.speed = v.path.build(), v.speed.build()
        self.outer = build_outer_loop(sc, vid)
        self.inner = InnerLoop(params=v.model.params, kd=v.inner.kd,  # nominal model, never the plant's
                               coupling=v.inner.coupling)
        self.inner_sway = None  # inner.sway = "model": (4.41)'s own v̂, seen by the inner loop only
        if v.inner.coupling and v.inner.sway is InnerSway.MODEL:
            from vehicle.estimation.sway import SwayModel

            self.inner_sway = SwayModel(v.model.params)
        self.gamma = v.gamma0
        self.u_c = 0.0  # cooperative correction ũ_c (0 for a vehicle alone)
        self.v_gamma = 0.0  # L-MPC-VT: the optimised change of the target's speed, held over t_s
        self.u_d, self.r_d = 0.0, 0.0
        self.current_hat = (0.0, 0.0)
        self._build_estimators(sc, v)
        self.coop: Cooperation | None = None
        self.inbox: list[Delivered] = []  # γ packets delivered since the last outer-loop step
        self.coop_out = None
        if sc.cooperation.enabled:
            self.coop = Cooperation(sc.cooperation, vid=vid, ids=sc.vehicle_ids, path=self.path, speed=self.speed,
                                    u_max_mps=v.inputs.u_max_mps,
                                    profiles={w.id: (w.path.build(), w.speed.build()) for w in sc.vehicles})
        self._is_mpc = v.controller is not Controller.FLC
        self.eta_hat: np.ndarray | None = None  # the pose estimate of the last step (dead reckoning)
        self._adopt_until_s: float | None = None  # rejoining: take γ from the neighbours until then
        self.neighbour_plans = self.plan_trigger = None  # collision avoidance (vehicle/cooperation/collision.py)
        if sc.collision.enabled and self._is_mpc:
            from vehicle.cooperation.collision import NeighbourPlans, PlanTrigger

            ts = sc.time.control_step_s
            self.neighbour_plans = NeighbourPlans(
                sc.collision, vid=vid, control_step_s=ts, horizon=v.mpc.horizon, ids=sc.vehicle_ids,
                priors={w.id: (*w.start, w.start_speed_mps) for w in sc.vehicles if w.controller is not Controller.FLC},
                profiles={w.id: (w.path.build(), w.speed.build()) for w in sc.vehicles},
                gamma0={w.id: w.gamma0 for w in sc.vehicles})
            self.plan_trigger = PlanTrigger(sc.collision, control_step_s=ts)

    def rejoin(self, k: int, meas: Meas) -> None:
        """A restarted vehicle joining at tick k (``python -m vehicle --rejoin``): the estimators start
        from this measurement (the MHE initialises itself from its first sample, the current observer
        is rebuilt at the measured position), γ from the path point nearest to it; with cooperation,
        γ is then taken from the neighbours' first packets (:meth:`Cooperation.neighbour_gamma`)
        heard within ``neighbour_timeout_s`` (else ``max_silence_s``; else never) and the packets
        are numbered from k, above every one sent before."""
        p = (meas.x_m, meas.y_m)
        self.gamma = float(self.path.closest_gamma(p, self.cfg.gamma0))
        if self.observer is not None:
            from vehicle.estimation.observer import CurrentObserver

            self.observer = CurrentObserver(self.cfg.observer, p0=p, dt_s=self.tick_s)
        if self.coop is not None:
            self.coop.restart_seq(k)
            c = self.sc.cooperation
            window = c.neighbour_timeout_s if c.neighbour_timeout_s is not None else c.max_silence_s
            if window is not None:
                self._adopt_until_s = k * self.tick_s + window

    # -- navigation: MHE and current observer (vehicle/estimation) ------------------------------------
    def _build_estimators(self, sc: Scenario, v) -> None:
        self.mhe = None
        self.mhe_ticks = 0
        self.mhe_times_ms: list[float] = []
        self.nu_hat: np.ndarray | None = None
        self.eta_mhe: np.ndarray | None = None  # the newest MHE estimate and the tick it belongs to
        self.k_mhe = 0
        self.nav = None  # the sway-aware MHE (mhe.model = "dynamic")
        self.nav_shadow = None
        self._shadow_tel: dict[str, float] = {}
        self._tau_applied: list[np.ndarray] = []  # mean τ of each tick since the last MHE sample
        if v.mhe.enabled and v.mhe.model is MHEModel.DYNAMIC:
            from vehicle.estimation.mhe_nav import ActuatorModel, NavMHE

            s = v.sensors
            kw = dict(params=v.model.params, sigma2_eta=(s.sigma2_x_m2, s.sigma2_y_m2, s.sigma2_psi_rad2),
                      sigma2_nu=(s.sigma2_u_m2ps2, s.sigma2_r_rad2ps2), sway_kinematics=sc.plant.sway_kinematics,
                      nu0=(v.start_speed_mps, 0.0, 0.0), c0=v.observer.c0_mps)
            self.nav = NavMHE(v.mhe, **kw)
            if v.mhe.shadow_solver is not None:
                self.nav_shadow = NavMHE(v.mhe, solver=v.mhe.shadow_solver, **kw)
            a = v.actuator
            self.actuator = ActuatorModel(tau_u_min_n=a.tau_u_min_n, tau_u_max_n=a.tau_u_max_n,
                                          tau_r_max_nm=a.tau_r_max_nm, tau_u_rate_n_per_s=a.tau_u_rate_n_per_s,
                                          tau_r_rate_nm_per_s=a.tau_r_rate_nm_per_s,
                                          substep_s=sc.time.plant_step_s)
            self.mhe_ticks = round(v.mhe.step_s / sc.time.tick_s)
            self.current_hat = tuple(float(c) for c in v.observer.c0_mps)
            self.sway = self.observer = None
            self.v_hat = 0.0
            return
        if v.mhe.enabled:
            from vehicle.estimation.mhe import MHE  # CasADi only where it is needed

            s = v.sensors
            self.mhe = MHE(v.mhe, sigma2_eta=(s.sigma2_x_m2, s.sigma2_y_m2, s.sigma2_psi_rad2),
                           sigma2_nu=(s.sigma2_u_m2ps2, s.sigma2_r_rad2ps2),
                           inputs=InputSet(u_min=v.inputs.u_min_mps, u_max=v.inputs.u_max_mps,
                                           r_max=v.inputs.r_max_radps))
            self.mhe_ticks = round(v.mhe.step_s / sc.time.tick_s)
        self.sway = None
        self.v_hat = 0.0  # sway estimate (0 where none exists: the FLC's (0, v_r) term is then 0)
        if v.observer.enabled and v.observer.sway is SwayEstimate.MODEL:
            from vehicle.estimation.sway import SwayModel

            self.sway = SwayModel(v.model.params)
        self.observer = None
        if v.observer.enabled:
            from vehicle.estimation.observer import CurrentObserver

            self.observer = CurrentObserver(v.observer, p0=v.start[:2], dt_s=sc.time.tick_s)
            self.current_hat = tuple(float(c) for c in v.observer.c0_mps)

    def _navigate(self, k: int, meas: Meas) -> tuple[np.ndarray, dict[str, float]]:
        """The pose estimate the outer loop uses, and navigation telemetry."""
        z_eta = np.array([meas.x_m, meas.y_m, meas.psi_rad])
        z_nu = np.array([meas.u_mps, meas.r_radps])
        u_cmd = np.array([self.u_d, self.r_d])  # the command in force over the interval now ending
        tel: dict[str, float] = {}
        if self.nav is not None:
            return self._navigate_dynamic(k, z_eta, z_nu, u_cmd, tel)
        if self.mhe is not None:
            if k % self.mhe_ticks == 0:
                u_m = z_nu if self.cfg.mhe.velocity_input is VelocityInput.MEASUREMENT else u_cmd
                est = self.mhe.step(z_eta, u_m, self.current_hat)
                self.eta_mhe, self.nu_hat, self.k_mhe = est[:3].copy(), est[3:].copy(), k
                self.mhe_times_ms.append(float(self.mhe.last_solve_ms))
            tel["mhe_ms"] = self.mhe_times_ms[-1]
            tel["mhe_failed"] = float(not self.mhe.last_ok)
            eta_hat = self._propagate(self.eta_mhe, self.nu_hat, (k - self.k_mhe) * self.tick_s)
        else:
            eta_hat = z_eta
        if self.observer is not None:
            oc = self.cfg.observer
            p = z_eta[:2] if oc.position_input is PositionInput.MEASUREMENT else eta_hat[:2]
            u_r = z_nu[0] if oc.velocity_input is VelocityInput.MEASUREMENT else self.u_d
            psi = float(eta_hat[2])
            if self.sway is not None:
                # R(ψ)(u_r, v̂) = |(u_r, v̂)| (cos(ψ + β), sin(ψ + β)), β = atan2(v̂, u_r): the observer's
                # (4.52) with the sway included
                self.v_hat = self.sway.step(float(z_nu[0]), float(z_nu[1]), self.tick_s)
                psi, u_r = psi + math.atan2(self.v_hat, u_r), math.hypot(u_r, self.v_hat)
            self.current_hat = tuple(float(c) for c in self.observer.step(p, psi, float(u_r), self.tick_s))
        return eta_hat, tel

    def _navigate_dynamic(self, k: int, z_eta: np.ndarray, z_nu: np.ndarray, u_cmd: np.ndarray,
                          tel: dict[str, float]) -> tuple[np.ndarray, dict[str, float]]:
        """The sway-aware MHE: η̂, v̂_r and ĉ for the outer loop (no observer)."""
        nav = self.nav
        if k % self.mhe_ticks == 0:
            u_m = z_nu if self.cfg.mhe.velocity_input is VelocityInput.MEASUREMENT else u_cmd
            tau = np.mean(self._tau_applied, axis=0) if self._tau_applied else np.zeros(2)
            self._tau_applied = []
            est = nav.step(z_eta, u_m, tau)
            self.eta_mhe, self.k_mhe = est.eta.copy(), k
            self.nu_hat = np.array([est.nu_r[0], est.nu_r[2]])
            self.v_hat = float(est.nu_r[1])
            self.current_hat = (float(est.current[0]), float(est.current[1]))
            self.mhe_times_ms.append(float(nav.last_solve_ms))
            if self.nav_shadow is not None:
                sh = self.nav_shadow.step(z_eta, u_m, tau)
                self._shadow_tel = {"mhe_shadow_ms": float(self.nav_shadow.last_solve_ms),
                                    "shadow_mhe_ok": float(self.nav_shadow.last_ok),
                                    "shadow_mhe_dx": float(np.max(np.abs(sh.state - est.state)))}
        tel["mhe_ms"] = self.mhe_times_ms[-1]
        tel["mhe_failed"] = float(not nav.last_ok)
        if self.nav_shadow is not None:
            tel.update(self._shadow_tel)
        dt = (k - self.k_mhe) * self.tick_s
        eta = self.eta_mhe
        if dt > 0:  # carried forward by (3.26) with the estimated sway and current
            c, s = math.cos(eta[2]), math.sin(eta[2])
            u, r, v = self.nu_hat[0], self.nu_hat[1], self.v_hat * (1.0 if self.sc.plant.sway_kinematics else 0.0)
            eta = eta + dt * np.array([u * c - v * s + self.current_hat[0], u * s + v * c + self.current_hat[1], r])
        return eta.copy(), tel

    def _propagate(self, eta: np.ndarray, nu: np.ndarray, dt: float) -> np.ndarray:
        """The MHE estimate carried forward by the kinematics between its samples (4.49)."""
        if dt <= 0:
            return eta.copy()
        c, s = math.cos(eta[2]), math.sin(eta[2])
        return eta + dt * np.array([nu[0] * c + self.current_hat[0], nu[0] * s + self.current_hat[1], nu[1]])

    def gamma_dot(self, gamma: float) -> float:
        """γ̇ = u_ref(γ) + ũ_c (4.28)/(5.6) (+ v_γ for lmpc-vt: the optimised change of the target's speed)."""
        return float(self.speed.gamma_dot(self.path, gamma)) + self.u_c + self.v_gamma

    def _advance_gamma(self) -> None:
        """γ over one tick by RK4 on γ̇ = u_ref(γ) + ũ_c (4.28)/(5.6), ũ_c held."""
        h, g = self.tick_s, self.gamma
        k1 = self.gamma_dot(g)
        k2 = self.gamma_dot(g + 0.5 * h * k1)
        k3 = self.gamma_dot(g + 0.5 * h * k2)
        k4 = self.gamma_dot(g + h * k3)
        self.gamma = g + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def _avoid(self, t_s: float, eta_hat: np.ndarray) -> dict[str, np.ndarray]:
        """Collision avoidance before the solve: the neighbour plans held, extrapolated over the horizon,
        into the OCP's separation slots; returns the plans used (for the viewer)."""
        store = self.neighbour_plans
        centres, radii, used = store.slots(t_s, eta_hat[:2])
        near = store.nearest_m(t_s, eta_hat[:2]) <= self.sc.collision.trigger_range_m
        self.outer.set_neighbours(centres, radii, near=near, lateral_m=store.lateral_m, heading_rad=store.heading_rad,
                                  encounter=store.in_encounter)
        return {src: centres[j] for j, src in enumerate(used)}

    def _encounter_telemetry(self) -> dict[str, float]:
        """Collision avoidance: the role towards every other vehicle (``Role`` codes; 0 where none or no
        plan is held) and the deadlock breaker's state (docs/outputs.md)."""
        store = self.neighbour_plans
        enc = store.encounters
        tel = {f"role_{w}": float(int(store.roles.get(w, 0))) for w in self.sc.vehicle_ids if w != self.vid}
        tel["lateral_offset"] = store.lateral_m
        tel["heading_turn"] = store.heading_rad
        tel["deadlock"] = float(bool(enc.overrides))
        tel["deadlock_break"] = float(enc.broke_now)
        tel["deadlock_breaks"] = float(enc.breaks)
        return tel

    def _encounter_events(self, t_s: float) -> list[EncounterEvent]:
        """A deadlock broken at this step (docs/outputs.md events.csv): who, when, the members, the order."""
        enc = self.neighbour_plans.encounters
        if not enc.broke_now or enc.deadlock is None:
            return []
        order = enc.deadlock.order
        return [EncounterEvent(vid=self.vid, t_s=t_s, kind="deadlock_break", members=tuple(sorted(order)),
                               order=order, count=enc.breaks)]

    def _share_plan(self, t_s: float, eta_hat: np.ndarray, plan: np.ndarray | None) -> list[TrajectoryPacket]:
        """Collision avoidance after the solve: the own plan as a trajectory packet if the trigger says so."""
        if plan is None:
            return []
        near = self.neighbour_plans.nearest_m(t_s, eta_hat[:2])
        if not self.plan_trigger.due(t_s, plan, near):
            return []
        ids = self.sc.vehicle_ids
        dsts = tuple(d for d in ids if d != self.vid)
        pkt = self.plan_trigger.make(self.vid, t_s, plan, dsts, ids.index(self.vid))
        self.neighbour_plans.sent(pkt)
        return [pkt]

    def step(self, k: int, meas: Meas, rx: tuple[Delivered, ...] = (),
             rx_trajectories: tuple[DeliveredTrajectory, ...] = ()) -> StepResult:
        eta_hat, nav_tel = self._navigate(k, meas)
        self.eta_hat = eta_hat
        u_meas, r_meas = meas.u_mps, meas.r_radps
        telemetry = None
        plan = None
        packets: list[Packet] = []
        trajectories: list[TrajectoryPacket] = []
        held: dict[str, np.ndarray] = {}
        events: list[EncounterEvent] = []
        self.inbox.extend(rx)
        if self.neighbour_plans is not None:
            self.neighbour_plans.receive(k * self.tick_s, rx_trajectories)
        if k % self.ticks_per_control == 0:
            u_c_stages = None
            if self.coop is not None and self._adopt_until_s is not None:
                self.coop.listen(k * self.tick_s, self.inbox)  # rejoining: γ from the neighbours
                self.inbox = []
                g = self.coop.neighbour_gamma(k * self.tick_s)
                if g is not None or k * self.tick_s >= self._adopt_until_s:
                    self.gamma = self.gamma if g is None else g
                    self._adopt_until_s = None
            if self.coop is not None and self._adopt_until_s is None:
                co = self.coop.step(k * self.tick_s, self.gamma, self.inbox)
                self.inbox = []
                self.coop_out = co
                self.u_c = co.u_c
                if co.broadcast is not None:
                    b = co.broadcast
                    packets.append(Packet(src=self.vid, seq=b["seq"], t_s=b["t_s"], gamma=b["gamma"], u_c=b["u_c"],
                                          dsts=tuple(self.coop.neighbours)))
                if self._is_mpc:
                    n = self.cfg.mpc.horizon
                    u_c_stages = self.coop.horizon_u_c(self.gamma, self.u_c, n, self.sc.time.control_step_s)
            x = OuterInput(eta=eta_hat, v_r=self.v_hat, current=self.current_hat, gamma=self.gamma, u_c=self.u_c)
            if self.neighbour_plans is not None:
                held = self._avoid(k * self.tick_s, eta_hat)
                events = self._encounter_events(k * self.tick_s)
            out = self.outer.step(x, u_c_stages) if u_c_stages is not None else self.outer.step(x)
            self.u_d, self.r_d = out.u_d, out.r_d
            self.v_gamma = float(out.telemetry.get("v_gamma", 0.0))
            plan = out.plan
            if self.plan_trigger is not None:
                trajectories = self._share_plan(k * self.tick_s, eta_hat, plan)
            px, py = self.path.p(self.gamma)
            telemetry = {
                "gamma": self.gamma,
                "x_ref": float(px),
                "y_ref": float(py),
                "u_d": self.u_d,
                "r_d": self.r_d,
                "x_hat": float(eta_hat[0]),
                "y_hat": float(eta_hat[1]),
                "psi_hat": float(eta_hat[2]),
                "x_meas": meas.x_m,
                "y_meas": meas.y_m,
                "psi_meas": meas.psi_rad,
                "u_meas": u_meas,
                "r_meas": r_meas,
                "u_c": self.u_c,
            }
            telemetry.update(out.telemetry)
            telemetry.update(nav_tel)
            if self.neighbour_plans is not None:
                telemetry.update(self._encounter_telemetry())
            telemetry["cx_hat"], telemetry["cy_hat"] = self.current_hat
            if self.nu_hat is not None:
                telemetry["u_hat"], telemetry["r_hat"] = float(self.nu_hat[0]), float(self.nu_hat[1])
            if self.nav is not None or self.sway is not None:
                telemetry["v_hat"] = self.v_hat
            telemetry["gamma_dot"] = self.gamma_dot(self.gamma)
            if self.coop_out is not None:
                co = self.coop_out
                telemetry["gamma_offset"] = co.offset
                telemetry["xi"] = co.xi
                telemetry["broadcast"] = float(co.broadcast is not None)
                for j, g in co.estimates.items():
                    telemetry[f"gamma_hat_{j}"] = g
                    telemetry[f"info_age_{j}"] = co.ages[j]
        if self.nav is not None and self.cfg.mhe.inner_loop_estimate and self.nu_hat is not None:
            u_meas, r_meas = float(self.nu_hat[0]), float(self.nu_hat[1])  # the MHE's speeds (estimator wiring)
        v_inner = self.v_hat if self.inner_sway is None else self.inner_sway.step(meas.u_mps, meas.r_radps, self.tick_s)
        tau = self.inner.step(self.u_d, self.r_d, u_meas, r_meas, v_inner)
        if self.nav is not None:  # what the actuators will apply over this tick, for the MHE's model
            self._tau_applied.append(self.actuator.apply(tau[0], tau[1], self.tick_s))
        if telemetry is not None:
            telemetry["tau_u"], telemetry["tau_r"] = tau
        self._advance_gamma()
        return StepResult(tau=tau, packets=packets, telemetry=telemetry, plan=plan, trajectories=trajectories,
                          neighbour_plans=held, events=events)

    def stats(self) -> dict[str, float]:
        """Counters for the vehicle's Finished message (fallbacks of a receding-horizon loop …)."""
        out = {}
        for name in ("fallbacks", "slack_steps", "failures", "backup_solves"):
            if hasattr(self.outer, name):
                out[name] = float(getattr(self.outer, name))
        if self.coop is not None:
            out.update(messages_sent=float(self.coop.broadcasts), packets_received=float(self.coop.received),
                       packets_discarded=float(self.coop.discarded))
        if self.plan_trigger is not None:
            out.update(trajectory_packets_sent=float(self.plan_trigger.sent),
                       trajectory_bytes_sent=float(self.plan_trigger.bytes_sent),
                       trajectory_packets_received=float(self.neighbour_plans.received))
        est = self.mhe if self.mhe is not None else self.nav
        if est is not None and self.mhe_times_ms:
            t = np.asarray(self.mhe_times_ms)
            out.update(mhe_ms_p50=float(np.percentile(t, 50)), mhe_ms_p95=float(np.percentile(t, 95)),
                       mhe_ms_max=float(t.max()), mhe_solves=float(t.size), mhe_failures=float(est.failures))
        return out
