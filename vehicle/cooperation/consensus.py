"""Cooperative layer of one vehicle: consensus on the path parameters γ with event-triggered
communication (thesis ch. 5; docs/model.md §cooperation). A pure core: no Zenoh, no processes.

Where it sits: in the vehicle process, between the γ packets the channel delivers (``rx(k)``, the
channel's deliveries of tick k; docs/model.md §channel) and the outer loop's virtual-target dynamics
γ̇_i = ū_r(γ_i) + ũ_c^i (5.6).
``VehicleCore`` calls :meth:`Cooperation.step` at every outer-loop step t with its γ_i and the
packets delivered since the previous step; it gets back the correction speed ũ_c^i to hold until
the next step, and maybe a broadcast C_i = (t_k, γ_i(t_k), ũ_c^i(t_k)) (+ seq) for its modem.

Per step, in order (Table 5-1, read as the decisions below say):

1. file the received packets C_j into the neighbour estimates (``discard_stale``: drop a packet
   whose seq is not newer than the last one from that sender);
2. advance every estimate by (5.8), γ̂_j(t) = γ_j(t_k) + ∫ [ū_r^j(γ̂_j) + ũ_c^j(t_k)] dτ — exactly
   for a piecewise-constant γ-rate profile (event-driven, from the packet's anchor), otherwise by
   RK4 substeps ≤ ``rk4_step_s``; the *plain* receiver (thesis: no delay) anchors the integral at
   the packet's arrival, ``compensate_delay`` at its time stamp t_k;
3. ũ_c^i = −K_ξ tanh(ξ̂_i), ξ̂_i = (γ_i − s_i) − mean_{j∈N_i}(γ̂_j − s_j) (5.4), (5.10) — the
   continuous law (5.7) is the same row of −K_ξ tanh(L_D (γ − s)) with the latest values —
   (optionally through a dead zone of half-width ``deadband`` on ξ̂_i), then bounded so that
   min_speed_ratio·|ū_r| ≤ σγ̇_i ≤ u_max / |∂p_i/∂γ|, σ = sign(ū_r(γ_i)) (K_ξ acts in
   γ-units/s: on a circle parametrised by angle that is far beyond a vehicle's speed, so the target is
   kept reachable; a path run in decreasing γ, ū_r < 0, is bounded as its mirror image);
4. advance the self-estimate γ̂_i by (5.8); broadcast when |γ_i − γ̂_i| ≥ ε (5.9) (``event``),
   every step (``continuous``), every ``period_s`` (``periodic``), at the first step, or after
   ``max_silence_s`` without a broadcast; on a broadcast the self-estimate restarts from
   (t, γ_i, ũ_c^i(t)).

Decisions (see also ``fleet/scenario/coop.py``):

- ũ_c^i is recomputed at every step from the neighbour estimates (Table 5-1 taken literally, with
  its "≤" where a trigger needs "≥", would hold it between events and never reach consensus); what a packet carries, and
  what every estimate of i holds until the next packet, is ũ_c^i at the broadcast.
- ``deadband`` (default 0: the law above as it stands): with that law the ETC settles where each vehicle's
  γ_i runs ahead of (or behind) what its neighbours believe by up to ε, so ξ̂_i ≠ 0 and every
  target keeps a common speed bias of up to K_ξ·tanh(ε) (3a, ε = 0.02: the lap takes 13% longer),
  and small differences of the ũ_c^j(t_k) held in the estimates make the gaps creep, so events
  recur at ever longer intervals. A dead zone on ξ̂_i of about ε/2 ends both: ũ_c^i = 0 exactly
  once |ξ̂_i| ≤ deadband, and no message is sent after consensus (``bench/coop_targets.py``).
- The mean in ξ̂_i runs over the neighbours heard from at least once; before any packet, ξ̂_i = 0
  and ũ_c^i = 0 (Table 5-1, line 2).
- Formation offsets are evaluated on each vehicle's own γ (s_j(γ̂_j) for a neighbour).
- The speed bound keeps the target reachable and never running backwards — "backwards" is
  against the sign of ū_r(γ_i), so ū_r < 0 (clockwise circles) works as its mirror image; if
  the lower magnitude exceeds the upper one (ū_r itself unreachable), the speed limit wins;
  where ū_r = 0 there is no direction to keep and only |γ̇_i| ≤ u_max/|∂p_i/∂γ| holds. The bound acts on the
  vehicle's own ũ_c^i only; a neighbour's ũ_c^j(t_k) is used as transmitted.
- ū_r^j of a neighbour (5.15): the (path, speed profile) of vehicle j when given in ``profiles``,
  else the vehicle's own (the thesis's common profile ū_r(γ)).
- Packets from a vehicle that is not a neighbour (or itself), or with non-finite numbers, are
  ignored and counted; a packet time-stamped after t is anchored at t.
- Determinism: no randomness; packets are filed in (arrival time, sender, seq) order, neighbours
  are iterated in sorted order.
- Losing a neighbour (``neighbour_timeout_s``, docs/decisions.md "Losing a vehicle"): a neighbour
  not heard from (no accepted packet arriving) for longer than the timeout, in simulated time, is
  dropped: its estimate is forgotten, the mean in ξ̂_i runs over the others (with none left,
  ũ_c^i = 0: the target runs at ū_r alone). Its next packet brings it back. The graph itself is
  the scenario's: no edge is added, so a lost cut vertex splits the fleet into components that
  each agree among themselves (the recorder reports the split).
- Rejoining (a restarted vehicle): :meth:`Cooperation.restart_seq` starts its sequence numbers
  above any it sent before (one broadcast per step at most, so the tick of the rejoin is above
  them); :meth:`neighbour_gamma` is the γ_i its neighbours' estimates agree on, which
  ``VehicleCore`` adopts at its first packets.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

from fleet.model.paths import NominalFlow, Path, SpeedProfile
from fleet.scenario.coop import CooperationConfig, CoopMode

_TIME_TOL_S = 1e-9  # float slack on "period / silence elapsed" comparisons


class PacketLike(Protocol):
    """What the layer reads from a packet (``fleet.bus.messages.Packet`` is one)."""

    @property
    def src(self) -> str: ...
    @property
    def seq(self) -> int: ...
    @property
    def t_s(self) -> float: ...
    @property
    def gamma(self) -> float: ...
    @property
    def u_c(self) -> float: ...


class DeliveredLike(Protocol):
    """A packet with its arrival time (``fleet.bus.messages.Delivered`` is one)."""

    @property
    def packet(self) -> PacketLike: ...
    @property
    def t_arrival_s(self) -> float: ...


def gamma_rate_bounds(u_r: float, tangent_norm: float, u_max_mps: float, min_speed_ratio: float) -> tuple[float, float]:
    """[lo, hi] of ũ_c such that min_speed_ratio·|ū_r| ≤ σ(ū_r + ũ_c) ≤ u_max/|∂p/∂γ|, σ = sign(ū_r).

    Mirror-symmetric: the bounds for −ū_r are the negated, swapped bounds for ū_r. When the
    lower magnitude exceeds the upper one (ū_r itself unreachable) the speed limit wins."""
    v_max = u_max_mps / tangent_norm if tangent_norm > 1e-12 else math.inf  # |γ̇| limit [γ-units/s]
    if u_r > 0.0:
        fast = v_max
        slow = min(min_speed_ratio * u_r, fast)
        return slow - u_r, fast - u_r
    if u_r < 0.0:
        fast = -v_max
        slow = max(min_speed_ratio * u_r, fast)
        return fast - u_r, slow - u_r
    return -v_max, v_max


@dataclass
class _Estimate:
    """γ̂ of one vehicle from its last information pack (5.8): anchor and current value."""

    t_k: float  # time stamp of the information [s]
    t_anchor: float  # where the integral starts: t_k (compensated) or the arrival (plain) [s]
    gamma_k: float  # γ(t_k)
    u_c_k: float  # ũ_c(t_k), held
    t: float  # time of ``value`` [s]
    value: float  # γ̂(t)

    @classmethod
    def start(cls, *, t_k: float, t_anchor: float, gamma_k: float, u_c_k: float) -> _Estimate:
        return cls(t_k=t_k, t_anchor=t_anchor, gamma_k=gamma_k, u_c_k=u_c_k, t=t_anchor, value=gamma_k)

    def advance(self, flow: NominalFlow, t: float) -> float:
        if t > self.t:
            if flow.exact:  # from the anchor: exact, and identical wherever it is computed
                self.value = flow.advance(self.gamma_k, self.u_c_k, t - self.t_anchor)
            else:
                self.value = flow.advance(self.value, self.u_c_k, t - self.t)
            self.t = t
        return self.value


@dataclass(frozen=True)
class CoopOutput:
    """What one step of the cooperative layer returns (angles/γ in γ-units, rates per s)."""

    u_c: float  # ũ_c^i to hold until the next step, bounded [γ-units/s]
    u_c_unbounded: float  # −K_ξ tanh(ξ̂_i) before the speed bound
    xi: float  # ξ̂_i = (γ_i − s_i) − mean_j(γ̂_j − s_j) (5.4) with the estimates
    offset: float  # s_i(γ_i)
    gamma_hat_self: float  # self-estimate γ̂_i(t) (5.8) before any reset
    gap: float  # |γ_i − γ̂_i(t)|, the ETC error of (5.9)
    broadcast: dict[str, float | int] | None  # {t_s, gamma, u_c, seq} to send, or None
    reason: str  # why it broadcasts: start | event | periodic | continuous | silence | ""
    estimates: dict[str, float]  # γ̂_j(t) per neighbour (NaN before its first packet)
    ages: dict[str, float]  # t − t_k of the information behind γ̂_j [s] (NaN before any)
    broadcasts: int  # broadcasts so far (including this one)
    received: int  # packets handed in so far
    discarded: int  # of which dropped as stale (discard_stale)
    ignored: int  # of which ignored: not from a neighbour, or non-finite numbers

    def telemetry(self) -> dict[str, float]:
        """Flat named scalars for the vehicle's telemetry (keys prefixed ``coop_``)."""
        out = {
            "coop_u_c": self.u_c,
            "coop_u_c_unbounded": self.u_c_unbounded,
            "coop_xi": self.xi,
            "coop_offset": self.offset,
            "coop_gamma_hat_self": self.gamma_hat_self,
            "coop_gap": self.gap,
            "coop_broadcast": 1.0 if self.broadcast is not None else 0.0,
            "coop_broadcasts": float(self.broadcasts),
            "coop_received": float(self.received),
            "coop_discarded": float(self.discarded),
            "coop_ignored": float(self.ignored),
        }
        for j in sorted(self.estimates):
            out[f"coop_gamma_hat_{j}"] = self.estimates[j]
            out[f"coop_age_{j}"] = self.ages[j]
        return out


class Cooperation:
    """Consensus + ETC of vehicle ``vid`` (thesis §5.2); one :meth:`step` per outer step.

    ``ids`` are all the scenario's vehicles (the graph is over them); ``path``/``speed`` are this
    vehicle's p_i(γ) and ū_r; ``u_max_mps`` its surge limit (the speed bound's u_max unless
    ``cfg.target_speed_max_mps`` is set). ``profiles`` optionally gives every vehicle's (path,
    speed) so a neighbour's estimate uses its own ū_r^j (5.15); by default all share this one's.
    """

    def __init__(
        self,
        cfg: CooperationConfig,
        *,
        vid: str,
        ids: Sequence[str],
        path: Path,
        speed: SpeedProfile,
        u_max_mps: float,
        profiles: Mapping[str, tuple[Path, SpeedProfile]] | None = None,
        rk4_step_s: float = 0.05,
    ) -> None:
        if vid not in ids:
            raise ValueError(f"vehicle {vid!r} is not among the ids {list(ids)}")
        cfg.validate()  # a config built in code skips the scenario's validation
        cfg.check_ids(list(ids))
        self.cfg, self.vid, self.path = cfg, vid, path
        self.neighbours: tuple[str, ...] = cfg.neighbours(list(ids))[vid]
        self.u_max_mps = cfg.target_speed_max_mps if cfg.target_speed_max_mps is not None else u_max_mps
        own = NominalFlow(path, speed, rk4_step_s=rk4_step_s)
        self._flows: dict[str, NominalFlow] = {vid: own}
        for j in self.neighbours:
            if profiles is not None and j in profiles:
                self._flows[j] = NominalFlow(*profiles[j], rk4_step_s=rk4_step_s)
            else:
                self._flows[j] = own
        self._est: dict[str, _Estimate | None] = dict.fromkeys(self.neighbours)
        self._last_seq: dict[str, int] = {}
        self._self: _Estimate | None = None
        self._t_last_tx: float | None = None
        self._next_seq = 0
        self._heard: dict[str, float] = {}  # arrival time of the last packet accepted from each neighbour [s]
        self.broadcasts = self.received = self.discarded = self.ignored = 0
        self.dropped = 0  # neighbours dropped after neighbour_timeout_s of silence (counted per drop)

    # -- the law ---------------------------------------------------------------------------------
    def u_c_bounds(self, gamma: float) -> tuple[float, float]:
        """[lo, hi] of ũ_c^i at γ_i, for a speed assignment ū_r of either sign σ = sign(ū_r):
        min_speed_ratio·|ū_r| ≤ σ(ū_r + ũ_c) ≤ u_max / |∂p_i/∂γ| — the target never reverses and
        never outruns u_max; if ū_r itself is unreachable the speed limit wins. ū_r = 0 gives no
        direction to keep: |ū_r + ũ_c| ≤ u_max / |∂p_i/∂γ|."""
        return gamma_rate_bounds(self._flows[self.vid].u_r(gamma), float(self.path.tangent_norm(gamma)),
                                 self.u_max_mps, self.cfg.min_speed_ratio)

    def _law(self, gamma: float) -> tuple[float, float, float]:
        """(ξ̂_i, unbounded ũ_c, bounded ũ_c) from the current estimates (5.4), (5.10)."""
        theta_i = gamma - self.cfg.offset(self.vid, gamma)
        thetas = [e.value - self.cfg.offset(j, e.value) for j, e in self._known()]
        if not thetas:
            return 0.0, 0.0, 0.0
        xi = theta_i - math.fsum(thetas) / len(thetas)
        raw = -self.cfg.k_xi * math.tanh(math.copysign(max(abs(xi) - self.cfg.deadband, 0.0), xi))
        lo, hi = self.u_c_bounds(gamma)
        return xi, raw, min(max(raw, lo), hi)

    def _known(self) -> list[tuple[str, _Estimate]]:
        return [(j, e) for j in self.neighbours if (e := self._est[j]) is not None]

    # -- packets ---------------------------------------------------------------------------------
    def _file(self, t: float, received: Sequence[DeliveredLike]) -> None:
        order = sorted(received, key=lambda d: (d.t_arrival_s, d.packet.src, d.packet.seq))
        for d in order:
            p = d.packet
            self.received += 1
            numbers = (p.t_s, p.gamma, p.u_c, d.t_arrival_s)
            if p.src not in self._est or not all(math.isfinite(x) for x in numbers):
                self.ignored += 1
                continue
            last = self._last_seq.get(p.src)
            if self.cfg.discard_stale and last is not None and p.seq <= last:
                self.discarded += 1
                continue
            self._last_seq[p.src] = p.seq if last is None else max(last, p.seq)
            self._heard[p.src] = max(self._heard.get(p.src, -math.inf), min(d.t_arrival_s, t))
            t_anchor = p.t_s if self.cfg.compensate_delay else d.t_arrival_s
            self._est[p.src] = _Estimate.start(
                t_k=min(p.t_s, t), t_anchor=min(t_anchor, t), gamma_k=p.gamma, u_c_k=p.u_c
            )

    def _drop_silent(self, t: float) -> None:
        """Forget a neighbour silent for longer than ``neighbour_timeout_s`` (simulated time)."""
        timeout = self.cfg.neighbour_timeout_s
        if timeout is None:
            return
        for j, _ in self._known():
            if t - self._heard[j] > timeout + _TIME_TOL_S:
                self._est[j] = None
                self.dropped += 1

    # -- rejoining -----------------------------------------------------------------------------
    def restart_seq(self, seq0: int) -> None:
        """A restarted vehicle numbers its packets from ``seq0`` (above all it sent before)."""
        self._next_seq = max(self._next_seq, int(seq0))

    def listen(self, t_s: float, received: Sequence[DeliveredLike]) -> None:
        """File packets without stepping the law (a rejoining vehicle before it has a γ)."""
        self._file(float(t_s), received)

    def neighbour_gamma(self, t_s: float) -> float | None:
        """γ_i such that γ_i − s_i = mean_j (γ̂_j(t) − s_j) over the neighbours heard (None if none):
        where consensus (5.4) puts this vehicle, s_i evaluated at that mean."""
        t = float(t_s)
        known = self._known()
        if not known:
            return None
        theta = math.fsum(e.advance(self._flows[j], t) - self.cfg.offset(j, e.value) for j, e in known) / len(known)
        return theta + self.cfg.offset(self.vid, theta)

    @property
    def heard(self) -> tuple[str, ...]:
        """The neighbours in the consensus now (heard from, not dropped), sorted."""
        return tuple(j for j, _ in self._known())

    # -- one step ------------------------------------------------------------------------------
    def step(self, t_s: float, gamma: float, received: Sequence[DeliveredLike] = ()) -> CoopOutput:
        """One outer-loop step at simulation time ``t_s`` with this vehicle's γ_i (see module doc)."""
        t = float(t_s)
        self._file(t, received)  # 1.
        self._drop_silent(t)
        for j, e in self._known():  # 2. (5.8)
            e.advance(self._flows[j], t)
        own = self._flows[self.vid]
        gamma_hat = gamma if self._self is None else self._self.advance(own, t)  # (5.8)
        xi, raw, u_c = self._law(gamma)  # 3. (5.10) and the speed bound
        reason = "start" if self._self is None else self._trigger(t, abs(gamma - gamma_hat))  # 4. (5.9)
        gap = abs(gamma - gamma_hat)
        broadcast = None
        if reason:
            broadcast = {"t_s": t, "gamma": gamma, "u_c": u_c, "seq": self._next_seq}
            self._next_seq += 1
            self.broadcasts += 1
            self._t_last_tx = t
            self._self = _Estimate.start(t_k=t, t_anchor=t, gamma_k=gamma, u_c_k=u_c)
        estimates = {j: math.nan for j in self.neighbours}
        ages = dict(estimates)
        for j, e in self._known():
            estimates[j], ages[j] = e.value, t - e.t_k
        return CoopOutput(
            u_c=u_c,
            u_c_unbounded=raw,
            xi=xi,
            offset=self.cfg.offset(self.vid, gamma),
            gamma_hat_self=gamma_hat,
            gap=gap,
            broadcast=broadcast,
            reason=reason,
            estimates=estimates,
            ages=ages,
            broadcasts=self.broadcasts,
            received=self.received,
            discarded=self.discarded,
            ignored=self.ignored,
        )

    def horizon_u_c(self, gamma: float, u_c0: float, n: int, dt_s: float) -> list[float]:
        """ũ_c^i at the n stages of an OCP horizon (5.11)–(5.15): γ_i propagated with ū_r + ũ_c, the
        neighbours' γ̂_j forecast by (5.8) from their last packets; stage 0 is this step's ũ_c."""
        fc = self.forecast([k * dt_s for k in range(n)])
        out = [u_c0]
        g = gamma
        for k in range(1, n):
            g = self._flows[self.vid].advance(g, out[-1], dt_s)
            thetas = [fc[j][k] - self.cfg.offset(j, fc[j][k]) for j in sorted(fc)]
            if not thetas:
                out.append(0.0)
                continue
            xi = g - self.cfg.offset(self.vid, g) - math.fsum(thetas) / len(thetas)
            raw = -self.cfg.k_xi * math.tanh(math.copysign(max(abs(xi) - self.cfg.deadband, 0.0), xi))
            lo, hi = self.u_c_bounds(g)
            out.append(min(max(raw, lo), hi))
        return out

    def forecast(self, dt_s: Sequence[float]) -> dict[str, tuple[float, ...]]:
        """γ̂_j(t + dt) for every neighbour heard from, by (5.8)/(5.15) from the last step's t
        (for a cooperative OCP that propagates its neighbours over the horizon); state untouched."""
        out = {}
        for j, e in self._known():
            flow = self._flows[j]
            if flow.exact:
                out[j] = tuple(flow.advance(e.gamma_k, e.u_c_k, e.t - e.t_anchor + dt) for dt in dt_s)
            else:
                out[j] = tuple(flow.advance(e.value, e.u_c_k, dt) for dt in dt_s)
        return out

    def _trigger(self, t: float, gap: float) -> str:
        """Why to broadcast now ("" for not): the mode's rule, then the silence guard."""
        cfg = self.cfg
        since = t - self._t_last_tx if self._t_last_tx is not None else math.inf
        if cfg.mode is CoopMode.CONTINUOUS:
            return "continuous"
        if cfg.mode is CoopMode.EVENT:
            if gap >= cfg.epsilon:  # (5.9) as a trigger: "≥ ε" (the thesis writes ε²), one configurable number
                return "event"
        elif cfg.mode is CoopMode.PERIODIC:
            if since >= cfg.period_s - _TIME_TOL_S:
                return "periodic"
        else:  # pragma: no cover - a new CoopMode without a rule here
            raise ValueError(f"no broadcast rule for mode {cfg.mode!r}")
        if cfg.max_silence_s is not None and since >= cfg.max_silence_s - _TIME_TOL_S:
            return "silence"
        return ""
