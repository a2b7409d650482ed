"""Scenario section ``[faults]``: what a run does when a vehicle is lost, and scheduled faults.

Read by every process of a run (so each applies the same schedule on its own, tick-exactly: the
world holds a crashed vehicle's plant, the channel stops delivering to and from it, the vehicle
executes its own faults); validated by the launcher with the rest of the scenario.
``docs/scenarios.md`` documents each key, ``docs/decisions.md`` ("Losing a vehicle") the choices.

- ``on_vehicle_loss``: ``"continue"`` (default): a vehicle whose process dies or whose liveliness is
  lost is held at zero thrust by the world and the others go on; ``"abort"``: the run ends with
  exit 1 (the behaviour before faults were survivable).
- ``lease_s``: the Zenoh transport lease [s] of every process (``transport/link/tx/lease``): how
  long a silent peer (a hung process, a cut link) stays alive for the others. Zenoh's own default,
  10 s; a killed process is noticed at once anyway (its TCP links close).
- ``min_vehicles``: the fewest vehicles that must be left (not lost) at the end for the mission
  verdict to pass (default 1: a fleet with no vehicle left fails, however the losses came).
- ``[[faults.events]]``: ``at_s`` (on the tick grid), ``vehicle``, ``kind`` and, except for a crash,
  ``duration_s``. A fault acts on the ticks k with at_s ≤ k·tick_s < at_s + duration_s.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from fleet.scenario.schema import FieldError

CRASH_EXIT_CODE = 3  # the exit code of a vehicle process that executes a scheduled crash
ABORTED_EXIT_CODE = 4  # a vehicle process's exit code after the world aborted the run (not a loss)


class OnVehicleLoss(enum.Enum):
    CONTINUE = "continue"
    ABORT = "abort"


class FaultKind(enum.Enum):
    CRASH = "crash"  # the vehicle process exits at at_s (no command, no packet, no goodbye)
    MODEM_SILENT = "modem_silent"  # it sends and hears no γ packet for duration_s
    FREEZE = "freeze"  # its thrust command stays the last one before at_s for duration_s
    SENSOR_DROPOUT = "sensor_dropout"  # no position fix (x, y) for duration_s: dead reckoning


def _on_grid(t_s: float, tick_s: float) -> bool:
    n = t_s / tick_s
    return abs(n - round(n)) < 1e-6


@dataclass(frozen=True)
class FaultEvent:
    at_s: float
    vehicle: str
    kind: FaultKind
    duration_s: float | None = None

    def validate(self) -> None:
        if not self.at_s >= 0:
            raise FieldError("at_s", "cannot be negative")
        if self.kind is FaultKind.CRASH:
            if self.duration_s is not None:
                raise FieldError("duration_s", "a crash has no duration (the process exits; see --restart-lost)")
            if not self.at_s > 0:
                raise FieldError("at_s", "a crash must come after the start (at_s > 0)")
        elif self.duration_s is None or not self.duration_s > 0:
            raise FieldError("duration_s", f"required for a {self.kind.value!r} fault and positive [s]")

    def ticks(self, tick_s: float) -> range:
        """The ticks k the fault acts on (a crash: its tick onwards, as a one-tick range)."""
        k0 = round(self.at_s / tick_s)
        if self.duration_s is None:
            return range(k0, k0 + 1)
        return range(k0, k0 + round(self.duration_s / tick_s))


@dataclass(frozen=True)
class FaultsConfig:
    on_vehicle_loss: OnVehicleLoss = OnVehicleLoss.CONTINUE
    lease_s: float = 10.0
    min_vehicles: int = 1
    events: tuple[FaultEvent, ...] = ()

    def validate(self) -> None:
        if not (self.lease_s >= 0.5 and math.isfinite(self.lease_s)):
            raise FieldError("lease_s", "must be at least 0.5 s (Zenoh sends keep-alives every lease/4)")
        if self.min_vehicles < 0:
            raise FieldError("min_vehicles", "cannot be negative")

    def check(self, ids: list[str], tick_s: float, duration_s: float) -> None:
        """Checks that need the vehicles and the time grid (keys relative to the scenario root)."""
        if self.min_vehicles > len(ids):
            raise FieldError("faults.min_vehicles", f"{self.min_vehicles} is more than the run's {len(ids)} "
                             "vehicle(s)")
        crashed: dict[str, float] = {}
        for i, e in enumerate(self.events):
            key = f"faults.events[{i}]"
            if e.vehicle not in ids:
                raise FieldError(f"{key}.vehicle", f"unknown vehicle id {e.vehicle!r} (vehicles: {', '.join(ids)})")
            for name in ("at_s", "duration_s"):
                v = getattr(e, name)
                if v is not None and not _on_grid(v, tick_s):
                    raise FieldError(f"{key}.{name}", f"{v:g} s is not a multiple of time.tick_s ({tick_s:g} s)")
            if not e.at_s < duration_s:
                raise FieldError(f"{key}.at_s", f"{e.at_s:g} s is not before the end of the run ({duration_s:g} s)")
            if e.vehicle in crashed and e.at_s >= crashed[e.vehicle]:
                raise FieldError(f"{key}.at_s", f"{e.vehicle} has crashed at {crashed[e.vehicle]:g} s already")
            if e.kind is FaultKind.CRASH:
                if any(f.vehicle == e.vehicle and f.at_s >= e.at_s for f in self.events[:i]):
                    raise FieldError(f"{key}.at_s", f"{e.vehicle} has a fault after its crash")
                crashed[e.vehicle] = e.at_s

    # -- what each process asks ----------------------------------------------------------------
    def crash_tick(self, vid: str, tick_s: float) -> int | None:
        """The tick at which ``vid``'s process exits (None: no scheduled crash)."""
        for e in self.events:
            if e.vehicle == vid and e.kind is FaultKind.CRASH:
                return e.ticks(tick_s).start
        return None

    def active(self, vid: str, kind: FaultKind, k: int, tick_s: float) -> bool:
        """Does a fault of ``kind`` act on ``vid`` at tick k?"""
        return any(e.vehicle == vid and e.kind is kind and k in e.ticks(tick_s) for e in self.events)

    @property
    def abort_on_loss(self) -> bool:
        return self.on_vehicle_loss is OnVehicleLoss.ABORT
