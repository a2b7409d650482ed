"""One vehicle's guidance, navigation and control chain as a pure object (no Zenoh).

Where it sits: ``vehicle/__main__.py`` calls :meth:`VehicleCore.step` once per bus tick k with the
vehicle's sensor readings and the γ packets the channel delivered; it returns the thrust command
to hold over [t_k, t_{k+1}), the packets to hand the modem, and (at outer-loop steps) telemetry.
Per tick, in order (thesis Fig. 4-2):

    measurements ─▶ estimator (MHE, §2.4) ─▶ current observer (§2.5) ─▶ outer loop (FLC / MPC /
    L-MPC, every t_s) ─▶ inner loop (every tick, (4.43)) ─▶ τ;      γ̇ = u_ref(γ) + ũ_c (4.28)

Each stage is an object with one ``step`` method, built once here from the scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleet.config import Controller, Scenario
from fleet.messages import Delivered, Meas, Packet
from vehicle.flc import FLC, FLCGains, InputSet, OuterInput, OuterOutput
from vehicle.inner import InnerLoop


def wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def build_outer_loop(sc: Scenario, vid: str):
    """The outer loop the scenario names for this vehicle (``controller`` key)."""
    v = sc.vehicle(vid)
    path, speed = v.path.build(), v.speed.build()
    gains = FLCGains(delta=v.flc.delta_m, kk=v.flc.kk)
    inputs = InputSet(u_min=v.inputs.u_min_mps, u_max=v.inputs.u_max_mps, r_max=v.inputs.r_max_radps)
    if v.controller is Controller.FLC:
        return FLC(path=path, speed=speed, gains=gains, inputs=inputs)
    from vehicle.mpc import build_mpc  # CasADi is loaded only by vehicles that need it

    obstacles = [(o.center[0], o.center[1], o.radius) for o in sc.obstacles]
    return build_mpc(path=path, speed=speed, gains=gains, inputs=inputs, cfg=v.mpc, obstacles=obstacles,
                     control_step_s=sc.time.control_step_s, variant=v.controller,
                     shadow_solver=v.mpc.shadow_solver)


@dataclass
class StepResult:
    tau: tuple[float, float]
    packets: list[Packet] = field(default_factory=list)
    telemetry: dict[str, float] | None = None
    plan: np.ndarray | None = None


class VehicleCore:
    def __init__(self, sc: Scenario, vid: str) -> None:
        self.sc, self.vid = sc, vid
        v = sc.vehicle(vid)
        self.cfg = v
        self.tick_s = sc.time.tick_s
        self.ticks_per_control = sc.time.ticks_per_control
        self.path, self.speed = v.path.build(), v.speed.build()
        self.outer = build_outer_loop(sc, vid)
        self.inner = InnerLoop(params=v.model.params, kd=v.inner.kd)  # nominal model, never the plant's
        self.gamma = v.gamma0
        self.u_c = 0.0  # cooperative correction ũ_c (0 for a vehicle alone)
        self.v_gamma = 0.0  # L-MPC-VT: the optimised change of the target's speed, held over t_s
        self.u_d, self.r_d = 0.0, 0.0
        self.current_hat = (0.0, 0.0)
        self.last_out: OuterOutput | None = None

    def gamma_dot(self, gamma: float) -> float:
        """γ̇ = u_ref(γ) + ũ_c (4.28)/(5.6) (+ v_γ for lmpc-vt, SPEC §2.2 decision (3))."""
        return float(self.speed.gamma_dot(self.path, gamma)) + self.u_c + self.v_gamma

    def _advance_gamma(self) -> None:
        """γ over one tick by RK4 on γ̇ = u_ref(γ) + ũ_c (4.28)/(5.6), ũ_c held."""
        h, g = self.tick_s, self.gamma
        k1 = self.gamma_dot(g)
        k2 = self.gamma_dot(g + 0.5 * h * k1)
        k3 = self.gamma_dot(g + 0.5 * h * k2)
        k4 = self.gamma_dot(g + h * k3)
        self.gamma = g + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def step(self, k: int, meas: Meas, rx: tuple[Delivered, ...] = ()) -> StepResult:
        eta_hat = np.array([meas.x_m, meas.y_m, meas.psi_rad])
        u_meas, r_meas = meas.u_mps, meas.r_radps
        telemetry = None
        plan = None
        if k % self.ticks_per_control == 0:
            x = OuterInput(eta=eta_hat, v_r=0.0, current=self.current_hat, gamma=self.gamma, u_c=self.u_c)
            out = self.outer.step(x)
            self.u_d, self.r_d = out.u_d, out.r_d
            self.v_gamma = float(out.telemetry.get("v_gamma", 0.0))
            self.last_out = out
            plan = out.plan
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
            telemetry["gamma_dot"] = self.gamma_dot(self.gamma)
        tau = self.inner.step(self.u_d, self.r_d, u_meas, r_meas)
        if telemetry is not None:
            telemetry["tau_u"], telemetry["tau_r"] = tau
        self._advance_gamma()
        return StepResult(tau=tau, telemetry=telemetry, plan=plan)

    def stats(self) -> dict[str, float]:
        """Counters for the vehicle's Finished message (fallbacks of a receding-horizon loop …)."""
        out = {}
        for name in ("fallbacks", "slack_steps", "failures"):
            if hasattr(self.outer, name):
                out[name] = float(getattr(self.outer, name))
        return out
