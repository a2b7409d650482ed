"""Inter-vehicle collision avoidance, the pure core (thesis §1.4.2, §7.2; docs/model.md §MPC): numpy only.

Where it sits: in the vehicle process, beside the consensus on γ (``vehicle/cooperation/consensus.py``).
Every tick :meth:`NeighbourPlans.receive` files the trajectory packets the channel delivered
(:class:`fleet.bus.messages.TrajectoryPacket`); at every outer-loop step ``vehicle/core.py`` asks
:meth:`NeighbourPlans.slots` for the OCP's separation parameters (``vehicle/control/separation.py``,
set by :meth:`vehicle.control.mpc.MPC.set_neighbours`) and, after the solve, :meth:`PlanTrigger.due`
whether the new plan must be broadcast.

- A plan p_0 … p_N of a neighbour, time-stamped t_0 on the control grid t_s, is read at time t as
  c(t) = the plan interpolated linearly at (t − t_0)/t_s, extrapolated past p_N with the last step's
  velocity (:func:`extrapolate`).
- Its uncertainty: age a = t_now − t_0; the separation kept is
  R(a) = min_separation_m + margin_m + disc_growth_mps·max(a − max_age_s, 0) (a disc that grows once the
  plan is older than ``max_age_s``); a plan older than ``forget_s`` is dropped. Right of way by scenario
  order: a vehicle keeps R(a) from those listed before it and R(a) − margin_m/2 from those after it.
  Before a neighbour's first packet its plan is its scenario start pose moving straight at its start
  speed, time-stamped 0 (``priors``).
- The send trigger (event-triggered, as the γ packets (5.8)–(5.10)): a vehicle sends its plan when it
  differs from what its neighbours extrapolate from its last packet (the same :func:`extrapolate`) by
  more than ``trigger_threshold_m`` at any stage, or when a neighbour it holds a plan of is within
  ``trigger_range_m`` and its last packet is ``refresh_s`` old; the first plan always goes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from fleet.bus.messages import DeliveredTrajectory, TrajectoryPacket
from fleet.scenario.collision import CollisionConfig


def extrapolate(plan_xy: np.ndarray, t0_s: float, ts_s: float, times_s: np.ndarray) -> np.ndarray:
    """Positions (len(times), 2) of a plan p_0 … p_N (rows, at t0 + i·ts) at ``times_s``: linear between
    its points, the first point before t0, the last step's velocity after t0 + N·ts."""
    plan = np.asarray(plan_xy, float).reshape(-1, 2)
    f = (np.asarray(times_s, float) - t0_s) / ts_s
    n = plan.shape[0] - 1
    if n == 0:
        return np.repeat(plan, f.size, axis=0)
    f = np.maximum(f, 0.0)
    i = np.minimum(np.floor(f).astype(int), n - 1)
    w = (f - i)[:, None]  # > 1 past the end: the last segment continued
    return plan[i] + w * (plan[i + 1] - plan[i])


@dataclass
class HeldPlan:
    src: str
    t0_s: float
    plan_xy: np.ndarray  # (N+1, 2)
    received_s: float
    prior: bool = False  # from the scenario's start pose, not a packet: any packet replaces it


class NeighbourPlans:
    """The neighbour plans a vehicle holds (the newest per neighbour, by t_0) and the OCP's slots."""

    def __init__(self, cfg: CollisionConfig, *, vid: str, control_step_s: float, horizon: int,
                 ids: Sequence[str] = (), priors: dict[str, tuple[float, float, float, float]] | None = None) -> None:
        self.cfg, self.vid = cfg, vid
        self.ids = tuple(ids)  # scenario order: the right of way (earlier stands on, later gives way)
        self.ts = float(control_step_s)
        self.horizon = int(horizon)
        self.plans: dict[str, HeldPlan] = {}
        # before its first packet, a neighbour is where the scenario starts it, (x, y, ψ, u) at t = 0,
        # moving straight at its start speed: every process reads the scenario (mission knowledge, no
        # message), and at a bunched start the first packets come one delay late, or not at all
        for src, (x, y, psi, u) in sorted((priors or {}).items()):
            if src != vid:
                k = self.ts * np.arange(self.horizon + 1)
                plan = np.c_[x + u * math.cos(psi) * k, y + u * math.sin(psi) * k]
                self.plans[src] = HeldPlan(src, 0.0, plan, 0.0, prior=True)
        self.received = 0
        self.stale = 0  # packets older than the plan held (reordered or duplicated)

    def receive(self, t_s: float, delivered: Iterable[DeliveredTrajectory]) -> None:
        for d in delivered:
            p: TrajectoryPacket = d.packet
            if p.src == self.vid:
                continue
            self.received += 1
            held = self.plans.get(p.src)
            if held is not None and held.t0_s >= p.t_s and not held.prior:
                self.stale += 1
                continue
            self.plans[p.src] = HeldPlan(p.src, float(p.t_s), np.array(p.positions(), float), float(t_s))

    def forget_old(self, t_s: float) -> None:
        for src in [s for s, h in self.plans.items() if t_s - h.t0_s > self.cfg.forget_s]:
            del self.plans[src]

    def positions_at(self, src: str, times_s: np.ndarray) -> np.ndarray:
        h = self.plans[src]
        return extrapolate(h.plan_xy, h.t0_s, self.ts, times_s)

    def slots(self, t_s: float, own_xy: Sequence[float]) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """The OCP's separation parameters at t_s: centres (M, N, 2) c_j,k at t_s + k·t_s (k = 1 … N) and
        radii (M, N) R_j (0: slot off), the nearest ``max_neighbours`` neighbours (to ``own_xy`` now)
        first, ties by id; and the ids in the slots."""
        self.forget_old(t_s)
        m, n = self.cfg.max_neighbours, self.horizon
        centres = np.zeros((m, n, 2))
        radii = np.zeros((m, n))
        times = t_s + self.ts * np.arange(1, n + 1)
        now = np.asarray(own_xy, float)[:2]
        ranked = []
        for src in sorted(self.plans):
            c_now = self.positions_at(src, np.array([t_s]))[0]
            ranked.append((float(np.hypot(*(c_now - now))), src))
        ranked.sort()
        used = [src for _, src in ranked[:m]]
        for j, src in enumerate(used):
            centres[j] = self.positions_at(src, times)
            radii[j] = self.radius_m(src, t_s - self.plans[src].t0_s)
        return centres, radii, used

    def gives_way_to(self, src: str) -> bool:
        """Right of way by scenario order: a vehicle gives way to those listed before it (and to any
        vehicle not in the list)."""
        if self.vid not in self.ids or src not in self.ids:
            return True
        return self.ids.index(src) < self.ids.index(self.vid)

    def radius_m(self, src: str, age_s: float) -> float:
        """R kept from ``src``'s plan of that age: R(age) when giving way, half the margin less when
        standing on. Both keep more than min_separation_m; the asymmetry breaks the symmetric deadlock of
        two identical vehicles meeting (each braking for the other, neither passing: docs/decisions.md)."""
        r = self.cfg.radius_m(age_s)
        return r if self.gives_way_to(src) else r - 0.5 * self.cfg.margin_m

    def nearest_m(self, t_s: float, own_xy: Sequence[float]) -> float:
        """Distance to the nearest neighbour as its held plan puts it now (inf: none held)."""
        now = np.asarray(own_xy, float)[:2]
        return min((float(np.hypot(*(self.positions_at(s, np.array([t_s]))[0] - now))) for s in self.plans),
                   default=math.inf)


class PlanTrigger:
    """When to broadcast the own plan (module docstring); counts what was sent."""

    def __init__(self, cfg: CollisionConfig, *, control_step_s: float) -> None:
        self.cfg = cfg
        self.ts = float(control_step_s)
        self.last: TrajectoryPacket | None = None
        self.last_plan: np.ndarray | None = None  # the last packet as the neighbours decode it
        self.sent = 0
        self.bytes_sent = 0
        self.seq = 0

    def deviation_m(self, t_s: float, plan_xy: np.ndarray) -> float:
        """max_k |p_k − ĉ(t_s + k t_s)|, ĉ the extrapolation of the last packet (inf before the first)."""
        if self.last is None:
            return math.inf
        plan = np.asarray(plan_xy, float).reshape(-1, 2)
        times = t_s + self.ts * np.arange(plan.shape[0])
        guess = extrapolate(self.last_plan, self.last.t_s, self.ts, times)
        return float(np.max(np.hypot(*(plan - guess).T)))

    def due(self, t_s: float, plan_xy: np.ndarray, nearest_m: float) -> bool:
        if self.deviation_m(t_s, plan_xy) > self.cfg.trigger_threshold_m:
            return True
        return nearest_m <= self.cfg.trigger_range_m and t_s - self.last.t_s >= self.cfg.refresh_s - 1e-9

    def make(self, vid: str, t_s: float, plan_xy: np.ndarray, dsts: tuple[str, ...], sender_index: int
             ) -> TrajectoryPacket:
        """The packet of this plan (counted as sent)."""
        self.seq += 1
        pkt = TrajectoryPacket.from_plan(vid, self.seq, t_s, plan_xy, dsts)
        self.last, self.last_plan = pkt, np.array(pkt.positions(), float)
        self.sent += 1
        self.bytes_sent += len(pkt.frame(sender_index))
        return pkt
