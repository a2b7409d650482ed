"""Inner loop: speed and yaw-rate tracking by feedback linearisation (thesis (4.38)–(4.43)).

Runs every bus tick in the vehicle process, between the outer loop (which sets u_d = (u_d, r_d)
and holds it between its steps) and the world's actuators. On the decoupled (u, r) design model
M_2 u̇ + D(u) u = τ, with M_2 = diag(m − X_u̇, I_z − N_ṙ) and
D(u) = diag(−X_u − X_|u|u |u|, −N_r − N_|r|r |r|), the law

    τ = K_d (u_d − u) + D(u) u_d                                                 (4.43)

gives M_2 ẽ̇ = −(K_d + D(u)) ẽ for ẽ = u − u_d with u_d constant, stable for K_d > 0. Table B1
prints K_d = diag(−50, −50) in a sign convention where that is stable; here the magnitudes are
used with the stable sign (SPEC §2.3). Thrust saturation and slew limits belong to the world's
actuators, not to this law.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleet.model.vehicles import HydroParams


@dataclass(frozen=True)
class InnerLoop:
    params: HydroParams  # the nominal model (never the sampled true plant)
    kd: tuple[float, float] = (50.0, 50.0)

    def damping(self, u: float, r: float) -> tuple[float, float]:
        """Diagonal of D(u) of the decoupled design model [kg/s, kg m^2/s]."""
        p = self.params
        return -p.Xu - p.Xuu * abs(u), -p.Nr - p.Nrr * abs(r)

    def step(self, u_d: float, r_d: float, u: float, r: float) -> tuple[float, float]:
        """(τ_u [N], τ_r [N m]) from the commanded and the measured (u, r)."""
        du, dr = self.damping(u, r)
        return self.kd[0] * (u_d - u) + du * u_d, self.kd[1] * (r_d - r) + dr * r_d
