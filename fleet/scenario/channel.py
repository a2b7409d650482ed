"""Scenario section ``[channel]``: the acoustic-channel emulator's configuration (docs/model.md#acoustic-channel).

Read by the channel process (``channel/``, whose pure core is ``channel/model.py``); validated by
the launcher with the rest of the scenario. ``docs/scenarios.md`` documents each key.

The defaults are the thesis's ideal link: every impairment is off and only the propagation delay
distance / ``sound_speed_mps`` remains (no airtime, no loss, no range limit). Each model is
switched on by its key or sub-table:

- airtime and framing: ``bitrate_bps``, ``preamble_s``, ``header_bytes``, ``max_frame_bytes``,
  ``processing_latency_s``, ``tx_queue_max``; modem behaviour: ``half_duplex``, ``collisions``;
- losses: ``loss_probability`` (Bernoulli), ``[channel.gilbert_elliott]`` (bursts),
  ``max_range_m`` (cut-off), ``[channel.link_budget]`` (SNR → BER → PER);
- delays: ``extra_delay_s``, ``jitter_s`` (+ ``jitter_distribution``, ``preserve_order``);
- ``[[channel.outages]]`` scheduled outages, ``[channel.links."SRC->DST"]`` per-link overrides
  (``*`` is a wildcard for either end, e.g. ``--set 'channel.links.auv1->auv2.loss_probability=0.5'``).

The keys that experiments script against keep their names: ``loss_probability``,
``extra_delay_s``, ``sound_speed_mps``, ``bitrate_bps``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields

from fleet.scenario.schema import FieldError

WILDCARD = "*"  # matches any node at either end of a link key


class JitterDistribution(enum.Enum):
    """Law of the random extra delay added to each delivery (``jitter_s`` = J)."""

    UNIFORM = "uniform"  # U[0, J]
    NORMAL = "normal"  # N(J/2, (J/4)²) truncated to [0, J] (±2σ), by inverse CDF


class Modulation(enum.Enum):
    """Bit-error-rate law of the link budget (Proakis, Digital Communications)."""

    BPSK = "bpsk"  # coherent BPSK: BER = ½·erfc(√(Eb/N0))
    FSK = "fsk"  # non-coherent binary FSK: BER = ½·exp(−Eb/(2 N0))


def _check_probability(name: str, value: float, *, allow_zero: bool = True) -> None:
    low_ok = value >= 0.0 if allow_zero else value > 0.0
    if not (low_ok and value <= 1.0):
        raise FieldError(name, "must be within [0, 1]" if allow_zero else "must be within (0, 1]")


def _nested(prefix: str, exc: FieldError) -> FieldError:
    return FieldError(f"{prefix}.{exc.key}", exc.reason)


@dataclass(frozen=True)
class GilbertElliottConfig:
    """Two-state Markov (Gilbert–Elliott) burst loss, one chain per directed link.

    The state advances once per packet offered on that link (before the packet sees it); the
    first packet draws its state from the stationary law, P(bad) = p_gb / (p_gb + p_bg). A
    packet in state s is lost with probability ``loss_good`` / ``loss_bad``. With loss_good = 0
    and loss_bad = 1 the loss bursts are the bad runs: mean length 1 / p_bg packets.
    """

    enabled: bool = True  # false switches the model off (e.g. on one link, via [channel.links])
    p_gb: float = 0.05  # P(good → bad) per packet
    p_bg: float = 0.25  # P(bad → good) per packet (mean bad run 1 / p_bg)
    loss_good: float = 0.0  # loss probability in the good state
    loss_bad: float = 1.0  # loss probability in the bad state

    def validate(self) -> None:
        _check_probability("p_gb", self.p_gb)
        _check_probability("p_bg", self.p_bg, allow_zero=False)
        _check_probability("loss_good", self.loss_good)
        _check_probability("loss_bad", self.loss_bad)

    @property
    def bad_state_probability(self) -> float:
        """Stationary P(bad) = p_gb / (p_gb + p_bg)."""
        return self.p_gb / (self.p_gb + self.p_bg)


@dataclass(frozen=True)
class LinkBudgetConfig:
    """Passive sonar equation → SNR → BER → PER (Stojanovic 2007; Urick, Principles of UW Sound).

    TL(d) = k·10·log10(d / 1 m) + α(f)·d / 1 km, with Thorp's α(f) [dB/km];
    SNR = SL − TL − (NL + 10·log10 B); Eb/N0 = SNR·B / R (R = ``bitrate_bps``, or B without one);
    BER from ``modulation``; PER = 1 − (1 − BER)^(8·frame bytes). d is the acoustic path length.
    """

    enabled: bool = True  # false switches the model off (e.g. on one link, via [channel.links])
    source_level_db: float = 170.0  # SL [dB re 1 µPa @ 1 m]
    spreading_k: float = 1.5  # k: 1 cylindrical, 1.5 "practical", 2 spherical
    frequency_khz: float = 25.0  # carrier f for Thorp absorption (≈ 6.1 dB/km at 25 kHz)
    noise_level_db: float = 50.0  # NL, noise power spectral density [dB re 1 µPa²/Hz]
    bandwidth_hz: float = 5000.0  # receiver bandwidth B [Hz]
    modulation: Modulation = Modulation.BPSK

    def validate(self) -> None:
        if not 1.0 <= self.spreading_k <= 2.0:
            raise FieldError("spreading_k", "must be within [1, 2] (1 cylindrical … 2 spherical)")
        if self.frequency_khz <= 0:
            raise FieldError("frequency_khz", "must be positive")
        if self.bandwidth_hz <= 0:
            raise FieldError("bandwidth_hz", "must be positive")


@dataclass(frozen=True)
class OutageConfig:
    """A scheduled outage: the link is dead during [start_s, end_s).

    A reception at the receiver that overlaps the window is lost with fate "outage" (and does
    not interfere with others). ``src``/``dst`` restrict it to links from/to a node, ``node``
    to links from or to a node; with none of them every link is out.
    """

    start_s: float
    end_s: float
    src: str | None = None
    dst: str | None = None
    node: str | None = None

    def validate(self) -> None:
        if self.start_s < 0:
            raise FieldError("start_s", "cannot be negative")
        if self.end_s <= self.start_s:
            raise FieldError("end_s", f"must exceed start_s ({self.start_s})")
        if self.node is not None and (self.src is not None or self.dst is not None):
            raise FieldError("node", "give either node or src/dst, not both")
        if self.src is not None and self.src == self.dst:
            raise FieldError("dst", "must differ from src")

    def applies(self, src: str, dst: str) -> bool:
        """Whether this outage covers the directed link src → dst."""
        if self.node is not None:
            return self.node in (src, dst)
        return (self.src is None or self.src == src) and (self.dst is None or self.dst == dst)


@dataclass(frozen=True)
class LinkOverride:
    """Per-link values under ``[channel.links."SRC->DST"]``; an omitted key inherits.

    For each key the most specific link key that sets it wins: ``a->b``, then ``a->*``, then
    ``*->b``, then ``*->*``, then the ``[channel]`` value. A sub-table replaces the whole
    sub-table (give ``enabled = false`` to switch a model off on that link).
    """

    loss_probability: float | None = None
    gilbert_elliott: GilbertElliottConfig | None = None
    link_budget: LinkBudgetConfig | None = None
    max_range_m: float | None = None
    extra_delay_s: float | None = None
    jitter_s: float | None = None

    def validate(self) -> None:
        if self.loss_probability is not None:
            _check_probability("loss_probability", self.loss_probability)
        if self.max_range_m is not None and self.max_range_m <= 0:
            raise FieldError("max_range_m", "must be positive")
        for name in ("extra_delay_s", "jitter_s"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise FieldError(name, "cannot be negative")
        for name in ("gilbert_elliott", "link_budget"):
            sub = getattr(self, name)
            if sub is not None:
                try:
                    sub.validate()
                except FieldError as exc:
                    raise _nested(name, exc) from None


def parse_link_key(key: str) -> tuple[str, str]:
    """``"src->dst"`` → (src, dst); either end may be ``*``. Raises :class:`FieldError`."""
    parts = key.split("->")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise FieldError(f"links.{key}", 'a link key must read "SRC->DST" (either end may be "*")')
    src, dst = (p.strip() for p in parts)
    if src == dst and src != WILDCARD:
        raise FieldError(f"links.{key}", "a link needs two different nodes")
    return src, dst


# Keys of LinkOverride resolved per link (same names as the [channel] keys they override).
LINK_KEYS: tuple[str, ...] = tuple(f.name for f in fields(LinkOverride))


@dataclass(frozen=True)
class ChannelConfig:
    """Impairments of the γ-message link (docs/model.md#acoustic-channel). Keys scripted against keep their names.

    Defaults: the ideal link of the thesis (propagation delay only). ``bitrate_bps`` None or 0
    means no airtime; ``max_frame_bytes``, ``max_range_m``, ``tx_queue_max`` None mean no limit.
    """

    sound_speed_mps: float = 1500.0  # c [m/s] (Mackenzie 1981 gives 1539 m/s at 27 °C)
    bitrate_bps: float | None = None  # modem bit rate; None/0 = no airtime (ideal link)
    preamble_s: float = 0.0  # airtime added to every frame [s] (UnetStack example: 0.005)
    header_bytes: int = 0  # bytes the modem adds to each payload (frame = payload + header)
    max_frame_bytes: int | None = None  # larger frames are refused: fate "too_large"
    processing_latency_s: float = 0.0  # receiver decode latency after the last bit [s]
    tx_queue_max: int | None = None  # frames waiting at a busy modem; overflow drops the oldest
    # TDMA medium access: node i (scenario order) starts frames only in its slot i of every round of
    # n slots; None = start at once (ALOHA). A slot should hold airtime + propagation + a guard.
    tdma_slot_s: float | None = None
    half_duplex: bool = False  # a node cannot receive while transmitting: fate "half_duplex"
    collisions: bool = False  # overlapping receptions at a node are all lost: fate "collision"
    loss_probability: float = 0.0  # Bernoulli loss per packet and receiver
    gilbert_elliott: GilbertElliottConfig | None = None  # burst loss; absent = off
    max_range_m: float | None = None  # acoustic path longer than this: fate "out_of_range"
    link_budget: LinkBudgetConfig | None = None  # SNR → PER loss; absent = off
    extra_delay_s: float = 0.0  # fixed delay added to every delivery [s]
    jitter_s: float = 0.0  # random extra delay within [0, jitter_s] [s]
    jitter_distribution: JitterDistribution = JitterDistribution.UNIFORM
    preserve_order: bool = True  # deliveries on a link never overtake each other (FIFO)
    outages: tuple[OutageConfig, ...] = ()
    links: dict[str, LinkOverride] = field(default_factory=dict)  # per-link overrides

    def validate(self) -> None:
        if self.tdma_slot_s is not None and not self.tdma_slot_s > 0:
            raise FieldError("tdma_slot_s", "must be positive (omit it for no TDMA)")
        if self.sound_speed_mps <= 0:
            raise FieldError("sound_speed_mps", "must be positive")
        if self.bitrate_bps is not None and self.bitrate_bps < 0:
            raise FieldError("bitrate_bps", "cannot be negative (0 or absent means no airtime)")
        for name in ("preamble_s", "processing_latency_s", "extra_delay_s", "jitter_s"):
            if getattr(self, name) < 0:
                raise FieldError(name, "cannot be negative")
        if self.header_bytes < 0:
            raise FieldError("header_bytes", "cannot be negative")
        if self.max_frame_bytes is not None and self.max_frame_bytes < 1:
            raise FieldError("max_frame_bytes", "must be at least 1 (omit it for no limit)")
        if self.max_frame_bytes is not None and self.header_bytes >= self.max_frame_bytes:
            raise FieldError(
                "header_bytes", f"leaves no room for a payload in max_frame_bytes ({self.max_frame_bytes})"
            )
        if self.tx_queue_max is not None and self.tx_queue_max < 0:
            raise FieldError("tx_queue_max", "cannot be negative (omit it for an unbounded queue)")
        _check_probability("loss_probability", self.loss_probability)
        if self.max_range_m is not None and self.max_range_m <= 0:
            raise FieldError("max_range_m", "must be positive (omit it for no range limit)")
        for name in ("gilbert_elliott", "link_budget"):
            sub = getattr(self, name)
            if sub is not None:
                try:
                    sub.validate()
                except FieldError as exc:
                    raise _nested(name, exc) from None
        for i, outage in enumerate(self.outages):
            try:
                outage.validate()
            except FieldError as exc:
                raise _nested(f"outages[{i}]", exc) from None
        for key, override in self.links.items():
            parse_link_key(key)
            try:
                override.validate()
            except FieldError as exc:
                raise _nested(f"links.{key}", exc) from None

    def check_ids(self, ids: list[str]) -> None:
        """Check the node names in ``links`` and ``outages`` against the vehicle ids.

        Called by the scenario's ``validate()`` once the vehicles are known, so the key of the
        raised :class:`FieldError` is relative to the scenario root (``channel.…``).
        """
        known = ", ".join(ids)
        for key in self.links:
            for end in parse_link_key(key):
                if end != WILDCARD and end not in ids:
                    raise FieldError(f"channel.links.{key}", f"unknown vehicle id {end!r} (vehicles: {known})")
        for i, outage in enumerate(self.outages):
            for name in ("src", "dst", "node"):
                v = getattr(outage, name)
                if v is not None and v not in ids:
                    raise FieldError(f"channel.outages[{i}].{name}", f"unknown vehicle id {v!r} (vehicles: {known})")

    @property
    def has_airtime(self) -> bool:
        """Whether frames occupy the medium for a non-zero time."""
        return bool(self.bitrate_bps) or self.preamble_s > 0
