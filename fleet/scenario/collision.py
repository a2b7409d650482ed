"""Scenario section ``[collision]``: inter-vehicle collision avoidance (thesis §1.4.2, §7.2).

Read by the vehicle processes (``vehicle/cooperation/collision.py``: the neighbour-plan store and the send
trigger; ``vehicle/control/separation.py``: the separation constraints of the OCP) and validated by the launcher with
the rest of the scenario. Off by default: the thesis's scenarios do not have it.
``docs/scenarios.md`` documents each key, ``docs/decisions.md`` ("Collision avoidance") the choices.

Each receding-horizon vehicle broadcasts its predicted positions through the acoustic channel
(:class:`fleet.bus.messages.TrajectoryPacket`) and keeps, for up to ``max_neighbours`` neighbours whose
plan it holds, the constraint |p_k − c_j,k| ≥ R_j,k at every predicted position p_1 … p_N, soft:
|p − c| + s ≥ R, s ≥ 0, cost ρ s + s². c_j,k is the neighbour's plan extrapolated to the stage's time;
R_j,k = ``min_separation_m`` + ``margin_m`` + ``disc_growth_mps``·max(age − ``max_age_s``, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.scenario.schema import FieldError


@dataclass(frozen=True)
class CollisionConfig:
    enabled: bool = False
    min_separation_m: float = 2.0  # the distance between two vehicles' centres that must be kept [m]
    margin_m: float = 1.0  # added to min_separation_m in the OCP (tracking and quantisation error) [m]
    max_age_s: float = 0.5  # a neighbour plan older than this gets a growing uncertainty disc [s]
    disc_growth_mps: float = 1.0  # … whose radius grows at this rate past max_age_s [m/s]
    forget_s: float = 30.0  # a neighbour plan older than this is dropped [s]
    trigger_threshold_m: float = 0.5  # send when the plan is this far from the extrapolated last one [m]
    trigger_range_m: float = 15.0  # … or when a neighbour is within this range (then every refresh_s) [m]
    refresh_s: float = 1.0  # the longest interval between two packets while a neighbour is in range [s]
    slack_weight: float = 1e6  # ρ of the separation slack (per metre), plus s²; above the contractive ρ (1e5)
    max_neighbours: int = 2  # neighbour slots in the OCP (built once; unused slots off by parameter)

    def validate(self) -> None:
        for name in ("min_separation_m", "max_age_s", "trigger_threshold_m", "trigger_range_m", "refresh_s",
                     "slack_weight"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise FieldError(name, "must be positive and finite")
        for name in ("margin_m", "disc_growth_mps"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise FieldError(name, "must be non-negative and finite")
        if not (self.forget_s > self.max_age_s and math.isfinite(self.forget_s)):
            raise FieldError("forget_s", f"must be finite and exceed max_age_s ({self.max_age_s:g} s)")
        if not 1 <= self.max_neighbours <= 16:
            raise FieldError("max_neighbours", "must be 1 … 16 (one set of constraints per slot)")

    def radius_m(self, age_s: float) -> float:
        """R(age): the separation the OCP keeps from a neighbour plan of that age [m]."""
        return self.min_separation_m + self.margin_m + self.disc_growth_mps * max(age_s - self.max_age_s, 0.0)
