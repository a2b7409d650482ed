"""Model-based sway estimate: the sway row of the nominal 3-DOF model driven by measured (u, r).

Where it sits: in the vehicle process beside the current observer (``vehicle/estimation/observer.py``), when
``observer.sway = "model"``. The sensors measure (u_r, r) only; the observer (4.52) assumes
v_r = (u_r, 0), so any sideslip of the vehicle is read as current. From the second row of
M ν̇_r + C(ν_r) ν_r + D(ν_r) ν_r = τ with τ_v = 0 (no sway thrust; the small M coupling Y_ṙ ṙ is
neglected):

    (m − Y_v̇) v̇ = −(m − X_u̇) u r − (−Y_v − Y_|v|v |v|) v − (−Y_r − Y_|r|r |r|) r

integrated open loop (it is exponentially stable wherever −Y_v − Y_|v|v|v| > 0) with RK4 over each
tick. At steady turning it gives the sideslip exactly for the nominal plant.
"""

from __future__ import annotations

from fleet.model.vehicles import HydroParams


class SwayModel:
    def __init__(self, params: HydroParams, v0: float = 0.0) -> None:
        self.p = params
        self.v = v0

    def _vdot(self, v: float, u: float, r: float) -> float:
        p = self.p
        return (-(p.m - p.Xu_dot) * u * r - (-p.Yv - p.Yvv * abs(v)) * v - (-p.Yr - p.Yrr * abs(r)) * r) / (
            p.m - p.Yv_dot
        )

    def step(self, u: float, r: float, dt_s: float) -> float:
        """Advance v̂ over dt_s with (u, r) held; return it [m/s]."""
        v, h = self.v, dt_s
        k1 = self._vdot(v, u, r)
        k2 = self._vdot(v + 0.5 * h * k1, u, r)
        k3 = self._vdot(v + 0.5 * h * k2, u, r)
        k4 = self._vdot(v + h * k3, u, r)
        self.v = v + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return self.v
