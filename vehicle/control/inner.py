"""Inner loop: speed and yaw-rate tracking by feedback linearisation (thesis (4.38)–(4.43)).

Runs every bus tick in the vehicle process, between the outer loop (which sets u_d = (u_d, r_d)
and holds it between its steps) and the world's actuators. On the decoupled (u, r) design model
M_2 u̇ + D(u) u = τ, with M_2 = diag(m − X_u̇, I_z − N_ṙ) and
D(u) = diag(−X_u − X_|u|u |u|, −N_r − N_|r|r |r|), the law

    τ = K_d (u_d − u) + D(u) u_d                                                 (4.42)

gives M_2 ẽ̇ = −(K_d + D(u)) ẽ (4.43) for ẽ = u − u_d with u_d constant, stable for K_d > 0. Table B1
prints K_d = diag(−50, −50) in a sign convention where that is stable; here the magnitudes are
used with the stable sign (docs/model.md §inner loop). Thrust saturation and slew limits belong to the world's
actuators, not to this law.

``coupling = True`` keeps the term (4.42) drops from the thesis's full law (4.41),
τ = −K_d ũ + M u̇_d + C(ν)ν + D(ν)u_d, on the surge and yaw rows of the 3-DOF model (3.18) with the
sway estimate v̂ (u̇_d = 0 between outer-loop steps, as in (4.42)):

    τ_u += −(m − Y_v̇) v̂ r                       (the sway–yaw centripetal force)
    τ_r += (Y_v̇ − X_u̇) u v̂ − (N_v + N_|v|v |v̂|) v̂   (the Munk moment and the sway-yaw damping)

so that the yaw row stays feedback-linearised when the vehicle slips (Mares: ~20 N m in a turn at
1.4 m/s, which the decoupled law (4.42) only answers after r has left r_d).
"""

from __future__ import annotations

from dataclasses import dataclass

from fleet.model.vehicles import HydroParams


@dataclass(frozen=True)
class InnerLoop:
    params: HydroParams  # the nominal model (never the sampled true plant)
    kd: tuple[float, float] = (50.0, 50.0)
    coupling: bool = False  # (4.41)'s C(ν)ν and sway-yaw damping with v̂ (else the thesis's (4.42))

    def damping(self, u: float, r: float) -> tuple[float, float]:
        """Diagonal of D(u) of the decoupled design model [kg/s, kg m^2/s]."""
        p = self.params
        return -p.Xu - p.Xuu * abs(u), -p.Nr - p.Nrr * abs(r)

    def coupling_terms(self, u: float, v: float, r: float) -> tuple[float, float]:
        """(τ_u, τ_r) that cancel the sway's terms of the surge and yaw rows of (3.18) [N, N m]."""
        p = self.params
        a, b = p.m - p.Yv_dot, p.m - p.Xu_dot
        return -a * v * r, (a - b) * u * v - (p.Nv + p.Nvv * abs(v)) * v

    def step(self, u_d: float, r_d: float, u: float, r: float, v: float = 0.0) -> tuple[float, float]:
        """(τ_u [N], τ_r [N m]) from the commanded and the measured (u, r) (and the sway estimate v̂)."""
        du, dr = self.damping(u, r)
        tau_u, tau_r = self.kd[0] * (u_d - u) + du * u_d, self.kd[1] * (r_d - r) + dr * r_d
        if self.coupling:
            cu, cr = self.coupling_terms(u, v, r)
            tau_u, tau_r = tau_u + cu, tau_r + cr
        return tau_u, tau_r
