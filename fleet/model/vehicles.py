"""Hydrodynamic parameters of the two vehicle classes of the thesis (Tables B2 and B3).

Shared by the world (the true plant, docs/model.md#plant) and the vehicles (the nominal model of the inner
loop, docs/model.md#inner-loop), so it lives in ``fleet``. Symbols follow Fossen / the thesis: ``Xu_dot`` is
X_u̇ [kg], ``Xuu`` is X_|u|u [kg/m], ``Nrr`` is N_|r|r [kg·m²], and so on. Table B2 supersedes the
typo'd Table 3-4 (docs/model.md#plant). Y_r = N_v = 0 for both vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from enum import Enum


@dataclass(frozen=True)
class HydroParams:
    """3-DOF (surge, sway, yaw) rigid-body, added-mass and damping coefficients."""

    m: float  # mass [kg]
    Iz: float  # yaw moment of inertia [kg m^2]
    Xu_dot: float  # added mass in surge [kg]
    Yv_dot: float  # added mass in sway [kg]
    Nr_dot: float  # added inertia in yaw [kg m^2]
    Nv_dot: float  # sway-yaw added mass [kg m]
    Yr_dot: float  # yaw-sway added mass [kg m]
    Xu: float  # linear surge damping [kg/s]
    Yv: float  # linear sway damping [kg/s]
    Nr: float  # linear yaw damping [kg m^2/s]
    Xuu: float  # quadratic surge damping X_|u|u [kg/m]
    Yvv: float  # quadratic sway damping Y_|v|v [kg/m]
    Nrr: float  # quadratic yaw damping N_|r|r [kg m^2]
    Nvv: float  # cross quadratic damping N_|v|v [kg]
    Yrr: float  # cross quadratic damping Y_|r|r [kg m]
    Yr: float = 0.0  # linear cross damping [kg m/s]
    Nv: float = 0.0  # linear cross damping [kg m/s]

    def with_overrides(self, **values: float) -> HydroParams:
        """A copy with some coefficients replaced (e.g. a sampled plant of §6.3)."""
        known = {f.name for f in fields(self)}
        unknown = set(values) - known
        if unknown:
            raise KeyError(f"unknown hydrodynamic parameter(s): {', '.join(sorted(unknown))}")
        return replace(self, **values)


# Table B2: Medusa ASC at the surface.
MEDUSA = HydroParams(
    m=17.0, Iz=1.0,
    Xu_dot=-20.0, Yv_dot=-30.0, Nr_dot=-8.69, Nv_dot=0.0, Yr_dot=0.0,
    Xu=-0.2, Yv=-50.0, Nr=-4.14,
    Xuu=-25.0, Yvv=-0.01, Nrr=-6.23, Nvv=0.0, Yrr=0.0,
)  # fmt: skip

# Table B3: Mares AUV.
MARES = HydroParams(
    m=32.0, Iz=4.73,
    Xu_dot=-1.74, Yv_dot=-42.8, Nr_dot=-6.32, Nv_dot=0.0289, Yr_dot=0.0289,
    Xu=0.0, Yv=0.0, Nr=0.0,
    Xuu=-4.05, Yvv=-113.0, Nrr=-1.57, Nvv=2.38, Yrr=1.88,
)  # fmt: skip


class VehicleModel(Enum):
    """Vehicle classes known to the fleet; a scenario names one per vehicle."""

    MEDUSA = "medusa"
    MARES = "mares"

    @property
    def params(self) -> HydroParams:
        return _PARAMS[self]


_PARAMS = {VehicleModel.MEDUSA: MEDUSA, VehicleModel.MARES: MARES}

# Columns of the thesis's sampled Mares plants (Table 6-6, data/mares_plant_samples.csv).
SAMPLE_COLUMNS = {
    "Iz": "Iz", "Nrp": "Nr_dot", "Nrr": "Nrr", "Nvp": "Nv_dot", "Nvv": "Nvv", "Xup": "Xu_dot",
    "Xuu": "Xuu", "Yrp": "Yr_dot", "Yrr": "Yrr", "Yvp": "Yv_dot", "Yvv": "Yvv", "m": "m",
}  # fmt: skip
