"""Scenario section ``[cooperation]``: the consensus layer on the path parameters γ (docs/model.md#cooperation).

Read by every vehicle process (its pure core is ``vehicle/cooperation/consensus.py``) and by the recorder/report
(the formation pattern s_i(γ) to draw); validated by the launcher with the rest of the scenario.
``docs/scenarios.md`` documents each key.

The defaults are the thesis's variant (thesis §5.2, Table 5-1; docs/model.md#cooperation): event-
triggered communication with ε = 0.01, K_ξ = 0.5, a complete graph, no formation offsets, and
every robust-exchange switch off. Cooperation itself is off unless ``enabled``.

Decisions recorded here (also in ``vehicle/cooperation/consensus.py``):

- ``edges`` is the undirected communication graph G (thesis §5.1, App. A2); empty means the
  complete graph over the scenario's vehicles (Tables 6-4, 6-5). It must be connected, or no
  consensus (5.1) is possible.
- ``[[cooperation.formation]]`` lists the formation patterns s(γ) (piecewise constant, thesis
  §6.1.3): pattern k holds on ``from_gamma_k ≤ γ < from_gamma_{k+1}``; the first pattern also
  holds below its ``from_gamma``. The pattern of vehicle i is evaluated on **its own** γ_i (by
  itself on γ_i, by its neighbours on their estimate γ̂_i): memoryless, so every vehicle computes
  the same s_j from the same γ̂_j with no extra state and no extra packet field; with the speed
  bound σγ̇_i ≥ 0 below it cannot chatter at a switch. Offsets must name every vehicle.
- Speed bound (docs/model.md#cooperation): ũ_c is clipped so that the virtual target stays
  reachable and never runs backwards, ``min_speed_ratio``·|ū_r(γ_i)| ≤ σγ̇_i ≤ u_max / |∂p_i/∂γ|
  with σ = sign(ū_r(γ_i)) (a speed assignment may have either sign: ū_r < 0 runs the path in
  decreasing γ, e.g. a circle clockwise), u_max = ``target_speed_max_mps`` or, when absent, the
  vehicle's ``inputs.u_max_mps``.
"""

from __future__ import annotations

import enum
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

from fleet.scenario.schema import FieldError


class CoopMode(enum.Enum):
    """When vehicle i broadcasts its information pack C_i = (t_k, γ_i(t_k), ũ_c^i(t_k))."""

    CONTINUOUS = "continuous"  # every control step: (5.7) realised through the channel
    EVENT = "event"  # event-triggered (5.8)–(5.10): when |γ_i − γ̂_i| ≥ ε
    PERIODIC = "periodic"  # every period_s (a time-triggered baseline)


@dataclass(frozen=True)
class FormationPattern:
    """One formation pattern: offsets s_i [γ-units] active for γ_i ≥ ``from_gamma`` [γ-units]."""

    from_gamma: float
    offsets: dict[str, float]

    def validate(self) -> None:
        if not self.offsets:
            raise FieldError("offsets", "needs one offset per vehicle, e.g. { auv1 = 0.0, auv2 = 0.2 }")


def _pair_key(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a <= b else (b, a)


def neighbour_sets(ids: Sequence[str], edges: Sequence[tuple[str, str]]) -> dict[str, tuple[str, ...]]:
    """N_i for every vehicle of the undirected graph ``edges`` (empty: complete graph), ids sorted."""
    if not edges:
        return {i: tuple(sorted(j for j in ids if j != i)) for i in ids}
    out: dict[str, set[str]] = {i: set() for i in ids}
    for a, b in edges:
        out[a].add(b)
        out[b].add(a)
    return {i: tuple(sorted(n)) for i, n in out.items()}


def connected_components(ids: Sequence[str], edges: Sequence[tuple[str, str]]) -> list[list[str]]:
    """Connected components of the undirected graph (each sorted, listed by their first id)."""
    nbrs = neighbour_sets(ids, edges)
    seen: set[str] = set()
    comps: list[list[str]] = []
    for root in sorted(ids):
        if root in seen:
            continue
        comp, stack = [], [root]
        seen.add(root)
        while stack:
            v = stack.pop()
            comp.append(v)
            for w in nbrs[v]:
                if w not in seen:
                    seen.add(w)
                    stack.append(w)
        comps.append(sorted(comp))
    return comps


@dataclass(frozen=True)
class CooperationConfig:
    """The cooperative controller (thesis ch. 5, docs/model.md#cooperation). Off unless ``enabled``.

    ``k_xi`` is K_ξ [γ-units/s] of (5.7)/(5.10); ``epsilon`` the ETC threshold on |γ_i − γ̂_i|
    [γ-units] of (5.9) (the thesis writes ε²; one number here); ``deadband`` [γ-units] an optional
    dead zone on ξ̂_i in the law (0: the thesis's law; ≈ ε/2 removes the ETC's residual speed bias
    and its late events, see ``vehicle/cooperation/consensus.py``); ``period_s`` the broadcast period
    of the ``periodic`` mode (required there, ignored by the other modes so ``--set
    cooperation.mode=…`` can switch). Robust-exchange switches (default off = the thesis's plain
    receiver, which takes a packet as fresh at its arrival): ``compensate_delay`` integrates a
    neighbour's estimate from the packet's time stamp t_k instead; ``discard_stale`` drops a
    packet whose sequence number is not newer than the last one from that sender;
    ``max_silence_s`` re-broadcasts after that long without a broadcast (absent: never).
    ``neighbour_timeout_s`` drops a neighbour from the consensus after that long (simulated time)
    without a packet from it (absent: never; a lost vehicle then stays in the mean with its
    open-loop estimate (5.8)); it re-enters with its next packet. Silence is normal under ETC
    after consensus, so it needs a heartbeat: in ``event`` mode ``max_silence_s`` must be set and
    shorter, in ``periodic`` mode ``period_s`` shorter (docs/decisions.md "Losing a vehicle").
    """

    enabled: bool = False
    mode: CoopMode = CoopMode.EVENT
    period_s: float | None = None
    k_xi: float = 0.5
    epsilon: float = 0.01
    edges: tuple[tuple[str, str], ...] = ()
    formation: tuple[FormationPattern, ...] = ()
    target_speed_max_mps: float | None = None
    min_speed_ratio: float = 0.0
    deadband: float = 0.0
    compensate_delay: bool = False
    discard_stale: bool = False
    max_silence_s: float | None = None
    neighbour_timeout_s: float | None = None

    def validate(self) -> None:
        """Checks that need no vehicle ids (those are in :meth:`check_ids`)."""
        if not self.k_xi > 0:
            raise FieldError("k_xi", "must be positive")
        if not self.epsilon > 0:
            raise FieldError("epsilon", "must be positive (the ETC threshold on |γ_i − γ̂_i|)")
        if self.period_s is not None and not self.period_s > 0:
            raise FieldError("period_s", "must be positive")
        if self.mode is CoopMode.PERIODIC and self.period_s is None:
            raise FieldError("period_s", 'required for mode = "periodic" (the broadcast period [s])')
        if self.max_silence_s is not None and not self.max_silence_s > 0:
            raise FieldError("max_silence_s", "must be positive (omit it for no re-broadcast)")
        if self.neighbour_timeout_s is not None:
            t = self.neighbour_timeout_s
            if not t > 0:
                raise FieldError("neighbour_timeout_s", "must be positive (omit it to never drop a neighbour)")
            beat = {CoopMode.EVENT: ("max_silence_s", self.max_silence_s),
                    CoopMode.PERIODIC: ("period_s", self.period_s)}.get(self.mode)
            if beat is not None and beat[1] is None:
                raise FieldError("neighbour_timeout_s", f"needs {beat[0]} in {self.mode.value!r} mode (a heartbeat: "
                                 "under ETC a healthy neighbour may be silent for ever)")
            if beat is not None and not t > beat[1]:
                raise FieldError("neighbour_timeout_s", f"must exceed {beat[0]} ({beat[1]:g} s)")
        if self.target_speed_max_mps is not None and not self.target_speed_max_mps > 0:
            raise FieldError("target_speed_max_mps", "must be positive (omit it to use the vehicle's u_max_mps)")
        if not self.deadband >= 0:
            raise FieldError("deadband", "cannot be negative (0 = the thesis's law, no dead zone)")
        if not 0.0 <= self.min_speed_ratio <= 1.0:
            raise FieldError("min_speed_ratio", "must be within [0, 1] (σγ̇_i ≥ ratio·|ū_r(γ_i)|)")
        seen: dict[tuple[str, str], int] = {}
        for k, (a, b) in enumerate(self.edges):
            if a == b:
                raise FieldError(f"edges[{k}]", f"self-loop {a!r}–{b!r}: an edge joins two different vehicles")
            key = _pair_key(a, b)
            if key in seen:
                raise FieldError(
                    f"edges[{k}]", f"duplicate edge {a!r}–{b!r} (same as edges[{seen[key]}]; edges are undirected)"
                )
            seen[key] = k
        for k in range(1, len(self.formation)):
            if not self.formation[k].from_gamma > self.formation[k - 1].from_gamma:
                raise FieldError(f"formation[{k}].from_gamma", "must exceed the previous pattern's from_gamma")

    def check_ids(self, ids: list[str]) -> None:
        """Check the vehicle names in ``edges`` and ``formation`` and the graph's connectivity.

        Called by the scenario's ``validate()`` once the vehicles are known, so the key of the
        raised :class:`FieldError` is relative to the scenario root (``cooperation.…``).
        """
        known = ", ".join(ids)
        if self.enabled and len(ids) < 2:
            raise FieldError("cooperation.enabled", "cooperation needs at least two vehicles")
        for k, edge in enumerate(self.edges):
            for end in edge:
                if end not in ids:
                    raise FieldError(f"cooperation.edges[{k}]", f"unknown vehicle id {end!r} (vehicles: {known})")
        if self.edges and len(ids) > 1:
            comps = connected_components(ids, self.edges)
            if len(comps) > 1:
                parts = " | ".join(", ".join(c) for c in comps)
                raise FieldError("cooperation.edges", f"the graph is not connected (components: {parts})")
        for k, pattern in enumerate(self.formation):
            for vid in pattern.offsets:
                if vid not in ids:
                    raise FieldError(
                        f"cooperation.formation[{k}].offsets.{vid}", f"unknown vehicle id {vid!r} (vehicles: {known})"
                    )
            missing = [vid for vid in ids if vid not in pattern.offsets]
            if missing:
                reason = f"no offset for {', '.join(missing)} (give every vehicle one)"
                raise FieldError(f"cooperation.formation[{k}].offsets", reason)

    # -- conveniences (used by vehicle/cooperation/consensus.py and the report) -------------------------------
    def neighbours(self, ids: Sequence[str]) -> dict[str, tuple[str, ...]]:
        """N_i for every vehicle (sorted ids); the complete graph when ``edges`` is empty."""
        return neighbour_sets(ids, self.edges)

    def pattern_index(self, gamma: float) -> int:
        """Index of the formation pattern active at γ (the first one also below its from_gamma)."""
        if not self.formation:
            return -1
        return max(0, bisect_right([p.from_gamma for p in self.formation], gamma) - 1)

    def offset(self, vid: str, gamma: float) -> float:
        """Formation offset s_i(γ) [γ-units] of vehicle ``vid`` at its γ (0 without patterns)."""
        if not self.formation:
            return 0.0
        return float(self.formation[self.pattern_index(gamma)].offsets.get(vid, 0.0))
