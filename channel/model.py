"""Acoustic-channel emulator, pure core (docs/model.md#acoustic-channel, #time): numpy only, no Zenoh.

Where it sits: vehicles publish ``tx(k)`` batches of γ packets → the channel process
(``channel/node.py``) hands each packet to :meth:`ChannelModel.transmit`, then at tick k+1
calls :meth:`ChannelModel.step` with the true positions at t_{k+1} → ``rx(k+1)`` batches
(:class:`Delivery`) to the receivers and :class:`Fate` events to the recorder. At the end of a
run :meth:`ChannelModel.flush` gives the fates of whatever is still in flight.

Time is the world's integer tick k, t_k = k·tick_s (never accumulated). A delivery is handed out
at the first tick at or after its arrival time, never at the tick it was sent (tx(k) → rx(≥k+1)).

Physics of one packet, handed to ``src``'s modem at t_sent:

1. Frame = payload + ``header_bytes``; over ``max_frame_bytes`` it is refused ("too_large").
2. The modem is a FIFO: transmission starts at t_start = max(t_sent, end of the previous frame);
   at most ``tx_queue_max`` frames wait, an overflow drops the oldest waiting frame ("lost",
   detail ``tx_queue_overflow``: for consensus the freshest γ matters). A modem does not defer
   its transmission for a reception in progress (it cuts it: half-duplex).
3. Airtime T_air = ``preamble_s`` + 8·frame / ``bitrate_bps`` (0 without a bit rate).
4. The first bit leaves p_src(t_start) and reaches a node n at the t_a solving
   |p_n(t_a) − p_src(t_start)| = c·(t_a − t_start) with the receiver's position *at arrival*:
   t_a is found at the first tick k with c·(t_k − t_start) ≥ |p_n(t_k) − p_src(t_start)|, then
   solved exactly (a quadratic) with p_n linear between ticks k−1 and k. This is exact for
   receivers moving in a straight line at constant speed between ticks (a receiver receding at v
   from d0 gets d0 / (c − v)); for a curved track the error is ≤ a_max·tick_s² / (8 (c − v))
   seconds (a_max the receiver's acceleration: 2·10⁻⁷ s for 1 m/s² at tick_s = 0.05 s).
   The reception occupies [t_a, t_a + T_air] at n (no Doppler stretch).
5. Fate per addressed receiver, first match wins: path c·(t_a − t_start) > ``max_range_m`` →
   "out_of_range" (the signal is not heard at all); reception overlapping an outage window →
   "outage" (not heard either); ``half_duplex`` and n transmitting during the reception →
   "half_duplex"; ``collisions`` and another heard signal (addressed to n or not, but from a
   different source — a modem's own frames are serialised) overlapping it → "collision";
   Bernoulli, Gilbert–Elliott or link-budget loss → "lost"; else "delivered" at
   t_a + T_air + ``processing_latency_s`` + ``extra_delay_s`` + jitter, where jitter ∈ [0,
   ``jitter_s``] and, with ``preserve_order``, a delivery never precedes the previous delivery
   on its link (FIFO, so jitter never reorders). Zero-length receptions (no airtime) never
   overlap, so half-duplex and collisions only act with airtime.

Randomness: one numpy Generator per directed link, from SeedSequence(seed, spawn_key = sha256
of ("channel", src, dst)); exactly :data:`DRAWS_PER_PACKET` uniforms are drawn per packet
offered on the link (at ``transmit``, whatever its fate), so a packet's fate never depends on
other links' traffic nor on the order of ``transmit`` calls across sources. The Gilbert–Elliott
state advances once per packet offered on the link, before the packet sees it.

Reporting: a fate is returned by the ``step`` at which it is decided — losses when the last bit
is due, "delivered" at the tick it is handed out (with the exact arrival time and delay),
"too_large" and queue overflows at the step after ``transmit``. ``flush`` returns "in_flight"
for every (packet, receiver) not yet handed out or lost, so every pair gets exactly one fate.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

from fleet.scenario.channel import (
    WILDCARD,
    ChannelConfig,
    GilbertElliottConfig,
    JitterDistribution,
    LinkBudgetConfig,
    LinkOverride,
    Modulation,
    OutageConfig,
)

# -- fates ------------------------------------------------------------------------------------
DELIVERED = "delivered"
LOST = "lost"
COLLISION = "collision"
HALF_DUPLEX = "half_duplex"
OUT_OF_RANGE = "out_of_range"
OUTAGE = "outage"
TOO_LARGE = "too_large"
IN_FLIGHT = "in_flight"  # only from flush(): still queued, propagating, being received or decoded
FATES: tuple[str, ...] = (DELIVERED, LOST, COLLISION, HALF_DUPLEX, OUT_OF_RANGE, OUTAGE, TOO_LARGE, IN_FLIGHT)

# Uniforms drawn per packet and link, in this order (fixed count, whichever models are on).
_U_GE_STATE, _U_GE_LOSS, _U_BERNOULLI, _U_PER, _U_JITTER = range(5)
DRAWS_PER_PACKET = 5

_TIME_EPS_S = 1e-9  # an arrival within 1 ns of a tick counts as at the tick (float rounding)
_DIST_EPS_M = 1e-6  # slack of the wavefront test c·(t − t_start) ≥ distance
_NORMAL = NormalDist()
_PHI_MINUS_2 = _NORMAL.cdf(-2.0)


@dataclass(frozen=True)
class Delivery:
    """A packet handed to ``dst`` at the tick of ``step``; ``t_arrival`` is the exact time [s]."""

    dst: str
    src: str
    seq: int
    payload: bytes
    t_sent: float
    t_arrival: float


@dataclass(frozen=True)
class Fate:
    """What became of one (packet, receiver) pair; one per pair over a run (see module doc).

    ``t_arrival``: the delivery time for "delivered"; the time the last bit reached the receiver
    for "lost", "collision", "half_duplex" and "outage"; None for "too_large", "out_of_range" and
    "in_flight". ``delay_s`` = t_arrival − t_sent for "delivered" only, else None.
    """

    src: str
    dst: str
    seq: int
    t_sent: float
    fate: str
    t_arrival: float | None
    delay_s: float | None
    detail: str


# -- link budget (pure functions) ---------------------------------------------------------------
def thorp_absorption_db_per_km(frequency_khz: float) -> float:
    """Thorp's absorption α(f) [dB/km], f in kHz (Thorp 1967, as used by Stojanovic 2007): ≈ 6.1 at 25 kHz."""
    f2 = frequency_khz * frequency_khz
    return 0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003


def transmission_loss_db(distance_m: float, *, spreading_k: float, frequency_khz: float) -> float:
    """TL = k·10·log10(d / 1 m) + α(f)·d / 1 km [dB]; d is clamped to ≥ 1 m (the reference)."""
    d = max(distance_m, 1.0)
    return spreading_k * 10.0 * math.log10(d) + thorp_absorption_db_per_km(frequency_khz) * d / 1000.0


def snr_db(distance_m: float, lb: LinkBudgetConfig) -> float:
    """SNR = SL − TL(d) − (NL + 10·log10 B) [dB] (passive sonar equation, in-band noise)."""
    tl = transmission_loss_db(distance_m, spreading_k=lb.spreading_k, frequency_khz=lb.frequency_khz)
    return lb.source_level_db - tl - (lb.noise_level_db + 10.0 * math.log10(lb.bandwidth_hz))


def bit_error_rate(ebn0: float, modulation: Modulation) -> float:
    """BER at a linear Eb/N0: BPSK ½·erfc(√(Eb/N0)), non-coherent BFSK ½·exp(−Eb/(2N0))."""
    if modulation is Modulation.BPSK:
        return 0.5 * math.erfc(math.sqrt(ebn0))
    if modulation is Modulation.FSK:
        return 0.5 * math.exp(-0.5 * ebn0)
    raise ValueError(f"unknown modulation {modulation!r}")


def packet_error_rate(distance_m: float, frame_bytes: int, lb: LinkBudgetConfig, bitrate_bps: float | None) -> float:
    """PER = 1 − (1 − BER)^(8·frame_bytes) with Eb/N0 = SNR·B / R (R = bit rate, or B without one)."""
    snr = 10.0 ** (snr_db(distance_m, lb) / 10.0)
    rate = bitrate_bps if bitrate_bps else lb.bandwidth_hz
    ber = bit_error_rate(snr * lb.bandwidth_hz / rate, lb.modulation)
    if ber >= 1.0:
        return 1.0
    return -math.expm1(8 * frame_bytes * math.log1p(-ber))


# -- per-link parameters and state ------------------------------------------------------------
@dataclass(frozen=True)
class LinkParams:
    """The values in force on one directed link after the per-link overrides (None = off)."""

    loss_probability: float
    gilbert_elliott: GilbertElliottConfig | None
    link_budget: LinkBudgetConfig | None
    max_range_m: float | None
    extra_delay_s: float
    jitter_s: float
    outages: tuple[OutageConfig, ...]


def resolve_link(cfg: ChannelConfig, src: str, dst: str) -> LinkParams:
    """Apply ``cfg.links`` to src → dst: per key the most specific link key that sets it wins."""
    order = (f"{src}->{dst}", f"{src}->{WILDCARD}", f"{WILDCARD}->{dst}", f"{WILDCARD}->{WILDCARD}")
    overrides: list[LinkOverride] = [cfg.links[key] for key in order if key in cfg.links]

    def pick(name: str) -> Any:
        for o in overrides:
            v = getattr(o, name)
            if v is not None:
                return v
        return getattr(cfg, name)

    ge = pick("gilbert_elliott")
    lb = pick("link_budget")
    return LinkParams(
        loss_probability=pick("loss_probability"),
        gilbert_elliott=ge if ge is not None and ge.enabled else None,
        link_budget=lb if lb is not None and lb.enabled else None,
        max_range_m=pick("max_range_m"),
        extra_delay_s=pick("extra_delay_s"),
        jitter_s=pick("jitter_s"),
        outages=tuple(o for o in cfg.outages if o.applies(src, dst)),
    )


def _stream_key(name: str) -> int:
    """Stable 64-bit key of a name (hashlib, not the salted built-in hash())."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")


def link_rng(seed: int, src: str, dst: str) -> np.random.Generator:
    """The random stream of the directed link src → dst for a run seed."""
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(_stream_key("channel"), _stream_key(src), _stream_key(dst)))
    return np.random.default_rng(ss)


@dataclass(eq=False)
class _Link:
    params: LinkParams
    rng: np.random.Generator
    ge_bad: bool | None = None  # Gilbert–Elliott state before the next packet (None: no packet yet)
    last_delivery_s: float = -math.inf  # for preserve_order

    def advance_ge(self, u: float) -> bool:
        """Advance the Gilbert–Elliott chain by one packet; True if that packet sees the bad state."""
        ge = self.params.gilbert_elliott
        if ge is None:
            return False
        if self.ge_bad is None:
            self.ge_bad = u < ge.bad_state_probability
        elif self.ge_bad:
            self.ge_bad = not (u < ge.p_bg)
        else:
            self.ge_bad = u < ge.p_gb
        return self.ge_bad


@dataclass(eq=False)
class _Tx:
    """One frame handed to a modem."""

    src: str
    seq: int
    payload: bytes
    dsts: tuple[str, ...]
    t_sent: float
    frame_bytes: int
    airtime_s: float
    draws: dict[str, list[float]] = field(default_factory=dict)
    ge_bad: dict[str, bool] = field(default_factory=dict)
    t_start: float = math.nan
    p_src: tuple[float, float] = (math.nan, math.nan)


@dataclass(eq=False)
class _Signal:
    """The wavefront of one transmission at one node (a reception if the node is addressed)."""

    tx: _Tx
    node: str
    addressed: bool
    t_first: float = math.nan
    t_last: float = math.nan
    path_m: float = math.nan
    outage: OutageConfig | None = None


@dataclass(eq=False)
class _Scheduled:
    sig: _Signal
    t_delivery: float


def _overlap(a0: float, a1: float, b0: float, b1: float) -> bool:
    """Open-interval overlap (touching intervals and zero-length ones do not overlap)."""
    return a0 < b1 - _TIME_EPS_S and b0 < a1 - _TIME_EPS_S


def _fate_key(f: Fate) -> tuple[float, str, int, str]:
    return (f.t_sent, f.src, f.seq, f.dst)


class ChannelModel:
    """The acoustic channel between ``nodes``, advanced in lockstep with the world's tick.

    Per tick k: ``step(k, positions at t_k)`` (returns deliveries and fates), then
    ``transmit(k, ...)`` for each packet the vehicles sent at tick k, then ``step(k+1, ...)``.
    """

    def __init__(self, cfg: ChannelConfig, *, seed: int, nodes: Sequence[str], tick_s: float) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not (tick_s > 0 and math.isfinite(tick_s)):
            raise ValueError(f"tick_s must be positive, got {tick_s!r}")
        names = list(nodes)
        if len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"nodes must be distinct non-empty names, got {names!r}")
        cfg.validate()
        cfg.check_ids(names)
        self.cfg = cfg
        self.tick_s = float(tick_s)
        self.nodes: tuple[str, ...] = tuple(names)
        self._c = cfg.sound_speed_mps
        self._links = {
            (s, d): _Link(resolve_link(cfg, s, d), link_rng(int(seed), s, d)) for s in names for d in names if s != d
        }
        self._queue: dict[str, deque[_Tx]] = {n: deque() for n in names}
        self._busy_until: dict[str, float] = dict.fromkeys(names, -math.inf)
        self._last_seq: dict[str, int] = {}
        self._tx_on_air: dict[str, list[tuple[float, float, _Tx]]] = {n: [] for n in names}  # half-duplex
        self._heard: dict[str, list[_Signal]] = {n: [] for n in names}  # collisions
        self._propagating: list[_Signal] = []
        self._receiving: list[_Signal] = []
        self._scheduled: list[_Scheduled] = []
        self._pending: list[Fate] = []  # decided in transmit(), reported by the next step()
        self._k: int | None = None
        self._pos: dict[str, tuple[float, float]] = {}
        self._pos_prev: dict[str, tuple[float, float]] | None = None
        self._closed = False

    # -- public helpers --------------------------------------------------------------------
    def airtime_s(self, frame_bytes: int) -> float:
        """Time a frame of ``frame_bytes`` (payload + header) occupies the medium [s]."""
        bits_s = 8.0 * frame_bytes / self.cfg.bitrate_bps if self.cfg.bitrate_bps else 0.0
        return self.cfg.preamble_s + bits_s

    def link_params(self, src: str, dst: str) -> LinkParams:
        """The parameters in force on src → dst (after per-link overrides)."""
        return self._links[(src, dst)].params

    @property
    def k(self) -> int | None:
        """The last tick passed to :meth:`step` (None before the first)."""
        return self._k

    # -- the lockstep interface --------------------------------------------------------------
    def transmit(self, k: int, src: str, seq: int, payload: bytes, dsts: Sequence[str]) -> None:
        """Hand a packet to ``src``'s modem at t_k, addressed to ``dsts``.

        Call after ``step(k)`` and before ``step(k+1)``. ``seq`` must increase per source; the
        order of one source's packets at one tick is its FIFO order. Raises ValueError on misuse.
        """
        self._check_open()
        if self._k is None or k != self._k:
            raise ValueError(f"transmit(k={k}) must follow step({k}) and precede step({k + 1}) (last step: {self._k})")
        if src not in self._queue:
            raise ValueError(f"unknown source {src!r} (nodes: {', '.join(self.nodes)})")
        last = self._last_seq.get(src)
        if isinstance(seq, bool) or not isinstance(seq, int) or (last is not None and seq <= last):
            raise ValueError(f"seq of {src} must be an integer increasing per source, got {seq!r} after {last}")
        dst_t = tuple(dsts)
        for d in dst_t:
            if d not in self._queue or d == src:
                raise ValueError(f"bad destination {d!r} for source {src!r} (nodes: {', '.join(self.nodes)})")
        if len(set(dst_t)) != len(dst_t):
            raise ValueError(f"duplicate destinations {dst_t!r}")
        data = bytes(payload)
        frame = len(data) + self.cfg.header_bytes
        tx = _Tx(src, seq, data, dst_t, k * self.tick_s, frame, self.airtime_s(frame))
        for d in dst_t:
            link = self._links[(src, d)]
            u = link.rng.random(DRAWS_PER_PACKET).tolist()  # Python floats: cheap to compare
            tx.draws[d] = u
            tx.ge_bad[d] = link.advance_ge(u[_U_GE_STATE])
        self._last_seq[src] = seq
        limit = self.cfg.max_frame_bytes
        if limit is not None and frame > limit:
            for d in dst_t:
                self._pending.append(self._fate(tx, d, TOO_LARGE, None, f"{frame} B > max_frame_bytes {limit}"))
            return
        queue = self._queue[src]
        queue.append(tx)
        self._start_src(src, tx.t_sent)  # on air at once if the modem is idle
        if self.cfg.tx_queue_max is not None:
            while len(queue) > self.cfg.tx_queue_max:  # every frame still queued is waiting
                old = queue.popleft()
                detail = f"tx_queue_overflow (max {self.cfg.tx_queue_max})"
                self._pending.extend(self._fate(old, d, LOST, None, detail) for d in old.dsts)

    def step(self, k: int, positions: Mapping[str, tuple[float, float]]) -> tuple[list[Delivery], list[Fate]]:
        """Advance to tick k with the true positions at t_k [m] in {I}.

        Returns the deliveries to hand out at tick k, sorted by (t_arrival, src, seq, dst), and the
        fates decided now, sorted by (t_sent, src, seq, dst). Ticks must be consecutive.
        """
        self._check_open()
        if self._k is not None and k != self._k + 1:
            raise ValueError(f"step(k={k}) after step({self._k}): ticks must be consecutive")
        pos = self._read_positions(positions)
        if self._k is not None:
            for n in self.nodes:
                (x0, y0), (x1, y1) = self._pos[n], pos[n]
                if math.hypot(x1 - x0, y1 - y0) >= self._c * self.tick_s:
                    raise ValueError(f"node {n} moved faster than sound between ticks {self._k} and {k}")
            self._pos_prev = self._pos
        self._k, self._pos = k, pos
        t_k = k * self.tick_s
        fates, self._pending = self._pending, []
        self._start_transmissions(t_k)
        self._propagate(t_k, fates)
        self._decide(t_k, fates)
        deliveries = self._hand_out(t_k, fates)
        self._prune(t_k)
        deliveries.sort(key=lambda d: (d.t_arrival, d.src, d.seq, d.dst))
        fates.sort(key=_fate_key)
        return deliveries, fates

    def flush(self) -> list[Fate]:
        """End of run: fates of all pairs still without one ("in_flight", detail says where).

        Includes "too_large"/overflow fates of the last ``transmit`` calls. The model is closed
        afterwards (``step``/``transmit`` raise RuntimeError).
        """
        self._check_open()
        fates, self._pending = self._pending, []
        for src in self.nodes:
            for tx in self._queue[src]:
                fates.extend(self._fate(tx, d, IN_FLIGHT, None, "queued at the source modem") for d in tx.dsts)
        for sig in self._propagating:
            if sig.addressed:
                fates.append(self._fate(sig.tx, sig.node, IN_FLIGHT, None, "propagating"))
        for sig in self._receiving:
            fates.append(self._fate(sig.tx, sig.node, IN_FLIGHT, None, f"receiving until t={sig.t_last:.6f} s"))
        for s in self._scheduled:
            fates.append(self._fate(s.sig.tx, s.sig.node, IN_FLIGHT, None, f"decoded, due at t={s.t_delivery:.6f} s"))
        self._closed = True
        fates.sort(key=_fate_key)
        return fates

    # -- internals -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the channel model was flushed; make a new one for a new run")

    def _read_positions(self, positions: Mapping[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        out = {}
        for n in self.nodes:
            if n not in positions:
                raise ValueError(f"no position for node {n!r}")
            x, y = (float(v) for v in positions[n])
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"position of {n!r} is not finite: {(x, y)!r}")
            out[n] = (x, y)
        return out

    def _pos_at(self, node: str, t: float) -> tuple[float, float]:
        """Position of ``node`` at t ∈ [t_{k−1}, t_k], linear between the two ticks."""
        x1, y1 = self._pos[node]
        w = (t - (self._k - 1) * self.tick_s) / self.tick_s
        if self._pos_prev is None or w >= 1.0 - 1e-12:
            return x1, y1
        x0, y0 = self._pos_prev[node]
        if w <= 1e-12:
            return x0, y0
        return x0 + w * (x1 - x0), y0 + w * (y1 - y0)

    def _start_transmissions(self, t_k: float) -> None:
        """Put on air every queued frame whose start time has come (FIFO per modem)."""
        for src in self.nodes:
            self._start_src(src, t_k)

    def _start_src(self, src: str, t_k: float) -> None:
        queue = self._queue[src]
        while queue:
            tx = queue[0]
            start = self._slot_start(src, max(tx.t_sent, self._busy_until[src]))
            if start > t_k + _TIME_EPS_S:
                return
            queue.popleft()
            tx.t_start, tx.p_src = start, self._pos_at(src, start)
            self._busy_until[src] = start + tx.airtime_s
            if self.cfg.half_duplex and tx.airtime_s > 0:
                self._tx_on_air[src].append((start, start + tx.airtime_s, tx))
            for n in self.nodes:
                addressed = n in tx.dsts
                if n != src and (addressed or self.cfg.collisions):
                    self._propagating.append(_Signal(tx, n, addressed))

    def _slot_start(self, src: str, t: float) -> float:
        """TDMA (``tdma_slot_s``): node i may start only at i·slot + m·n·slot, the first such time
        ≥ t. Without TDMA a frame starts as soon as the modem is free."""
        slot = self.cfg.tdma_slot_s
        if not slot:
            return t
        period = slot * len(self.nodes)
        offset = self.nodes.index(src) * slot
        m = math.ceil((t - offset) / period - 1e-9)
        return offset + max(m, 0) * period

    def _arrival_time(self, sig: _Signal, t_k: float) -> float:
        """Exact first-bit arrival in [max(t_{k−1}, t_start), t_k], receiver linear between ticks.

        Solves |w + v·u| = D0 + c·u for u ≥ 0: (|v|² − c²) u² + 2 (w·v − c D0) u + |w|² − D0² = 0.
        """
        tx, c = sig.tx, self._c
        t_prev = (self._k - 1) * self.tick_s
        t_lo = max(t_prev, tx.t_start)
        (x0, y0), (x1, y1) = self._pos_prev[sig.node], self._pos[sig.node]
        vx, vy = (x1 - x0) / self.tick_s, (y1 - y0) / self.tick_s
        plx, ply = self._pos_at(sig.node, t_lo)
        wx, wy = plx - tx.p_src[0], ply - tx.p_src[1]
        d0 = c * (t_lo - tx.t_start)
        a = vx * vx + vy * vy - c * c  # < 0: receivers are slower than sound (checked in step)
        b = 2.0 * (wx * vx + wy * vy - c * d0)
        cc = wx * wx + wy * wy - d0 * d0
        if cc <= 0.0:
            return t_lo
        sq = math.sqrt(max(b * b - 4.0 * a * cc, 0.0))
        u = (-b - sq) / (2.0 * a) if b >= 0.0 else 2.0 * cc / (-b + sq)  # the non-negative root, stably
        return min(max(t_lo + u, t_lo), t_k)

    def _propagate(self, t_k: float, fates: list[Fate]) -> None:
        """Find the wavefronts that reached their node by t_k; decide range cut-offs."""
        waiting = []
        for sig in self._propagating:
            tx = sig.tx
            link = self._links[(tx.src, sig.node)].params
            radius_m = self._c * (t_k - tx.t_start)
            xn, yn = self._pos[sig.node]
            dist_m = math.hypot(xn - tx.p_src[0], yn - tx.p_src[1])
            if radius_m + _DIST_EPS_M >= dist_m:
                t_a = self._arrival_time(sig, t_k)
                path_m = self._c * (t_a - tx.t_start)
                if link.max_range_m is not None and path_m > link.max_range_m:
                    if sig.addressed:
                        detail = f"path {path_m:.1f} m (max_range_m {link.max_range_m:g})"
                        fates.append(self._fate(tx, sig.node, OUT_OF_RANGE, None, detail))
                    continue
                sig.t_first, sig.t_last, sig.path_m = t_a, t_a + tx.airtime_s, path_m
                sig.outage = next((o for o in link.outages if sig.t_first < o.end_s and sig.t_last >= o.start_s), None)
                if sig.outage is None and self.cfg.collisions:
                    self._heard[sig.node].append(sig)
                if sig.addressed:
                    self._receiving.append(sig)
            elif link.max_range_m is not None and radius_m > link.max_range_m:
                if sig.addressed:  # it would arrive beyond the range: decided now, not kept forever
                    detail = f"path > {radius_m:.1f} m (max_range_m {link.max_range_m:g})"
                    fates.append(self._fate(tx, sig.node, OUT_OF_RANGE, None, detail))
            else:
                waiting.append(sig)
        self._propagating = waiting

    def _judge(self, sig: _Signal) -> tuple[str, str]:
        """Fate and detail of a reception whose last bit has arrived (all interferers are known)."""
        tx, node = sig.tx, sig.node
        if sig.outage is not None:
            return OUTAGE, f"window [{sig.outage.start_s:g}, {sig.outage.end_s:g}) s"
        if self.cfg.half_duplex:
            for start, end, own in self._tx_on_air[node]:
                if _overlap(sig.t_first, sig.t_last, start, end):
                    return HALF_DUPLEX, f"{node} transmitting {node}#{own.seq} [{start:.6f}, {end:.6f}] s"
        if self.cfg.collisions:
            for other in self._heard[node]:
                if (
                    other is not sig
                    and other.tx.src != tx.src
                    and _overlap(sig.t_first, sig.t_last, other.t_first, other.t_last)
                ):
                    return COLLISION, f"with {other.tx.src}#{other.tx.seq} [{other.t_first:.6f}, {other.t_last:.6f}] s"
        link = self._links[(tx.src, node)].params
        u = tx.draws[node]
        if u[_U_BERNOULLI] < link.loss_probability:
            return LOST, f"bernoulli p={link.loss_probability:g}"
        ge = link.gilbert_elliott
        if ge is not None:
            bad = tx.ge_bad[node]
            if u[_U_GE_LOSS] < (ge.loss_bad if bad else ge.loss_good):
                return LOST, f"gilbert_elliott state={'bad' if bad else 'good'}"
        lb = link.link_budget
        if lb is not None:
            per = packet_error_rate(sig.path_m, tx.frame_bytes, lb, self.cfg.bitrate_bps)
            if u[_U_PER] < per:
                return LOST, f"link_budget snr_db={snr_db(sig.path_m, lb):.1f} per={per:.3g}"
        return DELIVERED, ""

    def _jitter_s(self, link: LinkParams, u: float) -> float:
        j = link.jitter_s
        if j <= 0.0:
            return 0.0
        dist = self.cfg.jitter_distribution
        if dist is JitterDistribution.UNIFORM:
            return j * u
        if dist is JitterDistribution.NORMAL:
            z = _NORMAL.inv_cdf(_PHI_MINUS_2 + u * (1.0 - 2.0 * _PHI_MINUS_2))
            return min(max(0.5 * j + 0.25 * j * z, 0.0), j)
        raise ValueError(f"unknown jitter distribution {dist!r}")

    def _decide(self, t_k: float, fates: list[Fate]) -> None:
        """Judge every reception whose last bit arrived by t_k; schedule the delivered ones."""
        ready = [s for s in self._receiving if s.t_last <= t_k + _TIME_EPS_S]
        if not ready:
            return
        self._receiving = [s for s in self._receiving if s.t_last > t_k + _TIME_EPS_S]
        ready.sort(key=lambda s: (s.t_last, s.tx.src, s.tx.seq, s.node))
        for sig in ready:
            fate, detail = self._judge(sig)
            if fate != DELIVERED:
                fates.append(self._fate(sig.tx, sig.node, fate, sig.t_last, detail))
                continue
            link = self._links[(sig.tx.src, sig.node)]
            t_d = sig.t_last + self.cfg.processing_latency_s + link.params.extra_delay_s
            t_d += self._jitter_s(link.params, sig.tx.draws[sig.node][_U_JITTER])
            if self.cfg.preserve_order:
                t_d = max(t_d, link.last_delivery_s)
                link.last_delivery_s = t_d
            self._scheduled.append(_Scheduled(sig, t_d))

    def _hand_out(self, t_k: float, fates: list[Fate]) -> list[Delivery]:
        due = [s for s in self._scheduled if s.t_delivery <= t_k + _TIME_EPS_S]
        if due:
            self._scheduled = [s for s in self._scheduled if s.t_delivery > t_k + _TIME_EPS_S]
        out = []
        for s in due:
            tx, node = s.sig.tx, s.sig.node
            out.append(Delivery(node, tx.src, tx.seq, tx.payload, tx.t_sent, s.t_delivery))
            detail = f"path_m={s.sig.path_m:.3f} queue_s={tx.t_start - tx.t_sent:.6f} air_s={tx.airtime_s:.6f}"
            fates.append(self._fate(tx, node, DELIVERED, s.t_delivery, detail))
        return out

    def _prune(self, t_k: float) -> None:
        """Forget signals and own transmissions that can no longer overlap an undecided reception."""
        if not (self.cfg.collisions or self.cfg.half_duplex):
            return
        horizon = dict.fromkeys(self.nodes, t_k)
        for s in self._receiving:
            horizon[s.node] = min(horizon[s.node], s.t_first)
        for n in self.nodes:
            h = horizon[n] - 1e-6
            if self._heard[n]:
                self._heard[n] = [s for s in self._heard[n] if s.t_last > h]
            if self._tx_on_air[n]:
                self._tx_on_air[n] = [iv for iv in self._tx_on_air[n] if iv[1] > h]

    @staticmethod
    def _fate(tx: _Tx, dst: str, fate: str, t_arrival: float | None, detail: str) -> Fate:
        delay = t_arrival - tx.t_sent if fate == DELIVERED and t_arrival is not None else None
        return Fate(tx.src, dst, tx.seq, tx.t_sent, fate, t_arrival, delay, detail)
