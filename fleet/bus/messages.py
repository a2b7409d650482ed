"""Every message on the bus: typed, frozen dataclasses over msgpack, with a schema version.

Data flow of one tick k (docs/architecture.md §One tick):

    world ──Truth(k)──────────────▶ channel, recorder
    world ──Meas(k)───────────────▶ vehicle i
    channel ──RxBatch(k)──────────▶ vehicle i          (packets delivered at tick k, maybe none)
    channel ──ChannelEvents(k)────▶ recorder           (fates decided at tick k)
    vehicle i ──TxBatch(k)────────▶ channel            (γ packets handed to the modem, maybe none)
    vehicle i ──Cmd(k)────────────▶ world              (τ to hold over [t_k, t_k+1))
    vehicle i ──Telemetry(k)──────▶ recorder           (at outer-loop steps)
    world ──Control(done/abort)───▶ everyone

``encode()`` gives bytes; ``decode(data)`` returns the message or raises :class:`MessageError`
(unknown type, wrong version, missing or mistyped field): the receiving process counts and drops
it, never crashes.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, get_args, get_origin, get_type_hints

import msgpack

SCHEMA_VERSION = 1


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind."""


_REGISTRY: dict[str, type[Message]] = {}


class Message:
    """Base of all messages: ``TYPE`` names the kind on the wire."""

    TYPE: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.TYPE:
            _REGISTRY[cls.TYPE] = cls

    def to_wire(self) -> dict[str, Any]:
        return {name: enc(getattr(self, name)) for name, enc in _codec(type(self)).encoders}

    def encode(self) -> bytes:
        body = self.to_wire()
        body["_t"] = self.TYPE
        body["_v"] = SCHEMA_VERSION
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def from_wire(cls, body: Any) -> Message:
        if not isinstance(body, dict):
            raise MessageError(f"{cls.__name__}: expected a map, got {type(body).__name__}")
        values = {}
        for name, conv, where, default in _codec(cls).decoders:
            if name in body:
                values[name] = conv(body[name], where)
            elif default is _REQUIRED:
                raise MessageError(f"{cls.__name__}: missing field {name!r}")
            else:
                values[name] = default()
        # what the frozen dataclass's __init__ would do (it has no __post_init__), at a third of its cost
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        return msg


# -- the codec: one converter per field type, built once per class from its annotations -----------
# A value's wire form is what msgpack packs; a decoder checks and converts what msgpack unpacked
# (arrays as lists) into the field's type, or raises MessageError naming the field.
Encoder = Callable[[Any], Any]
Decoder = Callable[[Any, str], Any]


@dataclass(frozen=True)
class _Codec:
    encoders: tuple[tuple[str, Encoder], ...]
    decoders: tuple[tuple[str, Decoder, str, Callable[[], Any]], ...]  # name, converter, "Class.field", default


def _REQUIRED() -> Any:  # the default of a field without one
    raise AssertionError("unreachable")


def _default(f: dataclasses.Field) -> Callable[[], Any]:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory
    if f.default is not dataclasses.MISSING:
        return lambda value=f.default: value
    return _REQUIRED


_CODECS: dict[type, _Codec] = {}


def _codec(cls: type) -> _Codec:
    c = _CODECS.get(cls)
    if c is None:
        if "__post_init__" in vars(cls) or not cls.__dataclass_params__.frozen:  # from_wire bypasses __init__
            raise TypeError(f"{cls.__name__}: a message is a frozen dataclass without __post_init__")
        hints = get_type_hints(cls)
        fields = dataclasses.fields(cls)
        c = _CODECS[cls] = _Codec(
            encoders=tuple((f.name, _encoder(hints[f.name])) for f in fields),
            decoders=tuple((f.name, _decoder(hints[f.name]), f"{cls.__name__}.{f.name}", _default(f))
                           for f in fields))
    return c


def _identity(v: Any) -> Any:
    return v


def _holds_messages(tp: Any) -> bool:
    if isinstance(tp, type) and issubclass(tp, Message):
        return True
    return any(_holds_messages(a) for a in get_args(tp) if a is not Ellipsis)


def _encoder(tp: Any) -> Encoder:
    """msgpack packs scalars, tuples and dicts of them as they are; only messages inside need work."""
    if not _holds_messages(tp):
        return _identity
    if isinstance(tp, type) and issubclass(tp, Message):
        return lambda v: v.to_wire()
    origin, args = get_origin(tp), get_args(tp)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        inner = _encoder(args[0])
        return lambda v: [inner(x) for x in v]
    if origin is tuple:
        inners = [_encoder(a) for a in args]
        return lambda v: [e(x) for e, x in zip(inners, v, strict=True)]
    if origin is dict:
        inner = _encoder(args[1])
        return lambda v: {k: inner(x) for k, x in v.items()}
    raise TypeError(f"unsupported message field type {tp!r}")  # a bug in this module


def _float(v: Any, where: str) -> float:
    if v.__class__ is float:
        return v
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise MessageError(f"{where}: expected a number")
    return float(v)


def _int(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(f"{where}: expected an integer")
    return v


def _scalar(tp: type, what: str) -> Decoder:
    def conv(v: Any, where: str) -> Any:
        if not isinstance(v, tp):
            raise MessageError(f"{where}: expected {what}")
        return v

    return conv


_SCALARS: dict[Any, Decoder] = {float: _float, int: _int, str: _scalar(str, "a string"),
                                bytes: _scalar(bytes, "bytes"), bool: _scalar(bool, "a boolean")}


def _exact(tp: Any) -> type | None:
    """The class every value of a scalar field type has on arrival (None for other types)."""
    return tp if tp in _SCALARS else None


def _decoder(tp: Any) -> Decoder:
    if tp in _SCALARS:
        return _SCALARS[tp]
    if isinstance(tp, type) and issubclass(tp, Message):
        return lambda v, where: tp.from_wire(v)
    origin, args = get_origin(tp), get_args(tp)
    # fast paths: where every element already has its field's exact class (a scalar type is the class
    # msgpack gives), the converters would return each one unchanged, so the container is taken as it is
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        inner, exact = _decoder(args[0]), _exact(args[0])

        def homogeneous(v: Any, where: str) -> tuple:
            if not isinstance(v, list | tuple):
                raise MessageError(f"{where}: expected an array")
            if exact is not None and all(x.__class__ is exact for x in v):
                return tuple(v)
            return tuple([inner(x, where) for x in v])

        return homogeneous
    if origin is tuple:
        inners = [_decoder(a) for a in args]
        exacts = [_exact(a) for a in args]

        def fixed(v: Any, where: str) -> tuple:
            if not isinstance(v, list | tuple):
                raise MessageError(f"{where}: expected an array")
            if len(v) != len(inners):
                raise MessageError(f"{where}: expected {len(inners)} values")
            if all(x.__class__ is e for x, e in zip(v, exacts, strict=True)):
                return tuple(v)
            return tuple([c(x, where) for c, x in zip(inners, v, strict=True)])

        return fixed
    if origin is dict:
        value, exact = _decoder(args[1]), _exact(args[1])

        def mapping(v: Any, where: str) -> dict:
            if not isinstance(v, dict):
                raise MessageError(f"{where}: expected a map")
            if exact is not None and all(k.__class__ is str and x.__class__ is exact for k, x in v.items()):
                return dict(v)
            return {str(k): value(x, where) for k, x in v.items()}

        return mapping
    raise TypeError(f"unsupported message field type {tp!r}")  # a bug in this module


def decode(data: bytes, expect: type[Message] | None = None) -> Message:
    """Decode bytes into a message (of type ``expect`` if given) or raise :class:`MessageError`."""
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise MessageError(f"not msgpack: {exc.__class__.__name__}") from None
    if not isinstance(body, dict):
        raise MessageError("not a message map")
    if body.get("_v") != SCHEMA_VERSION:
        raise MessageError(f"schema version {body.get('_v')!r}, expected {SCHEMA_VERSION}")
    cls = _REGISTRY.get(body.get("_t"))  # type: ignore[arg-type]
    if cls is None:
        raise MessageError(f"unknown message type {body.get('_t')!r}")
    if expect is not None and cls is not expect:
        raise MessageError(f"expected {expect.TYPE}, got {cls.TYPE}")
    return cls.from_wire(body)


# -- world → everyone ---------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleTruth(Message):
    """True state of one vehicle at t_k: η, ν (body-frame ground velocity), applied τ."""

    TYPE: ClassVar[str] = "vehicle_truth"
    vid: str
    x_m: float
    y_m: float
    psi_rad: float
    u_mps: float
    v_mps: float
    r_radps: float
    tau_u_n: float
    tau_r_nm: float
    clearance_m: float  # distance to the nearest obstacle boundary (inf without obstacles)
    lost: bool = False  # the vehicle is lost: no command from it, the world holds its plant at zero thrust


@dataclass(frozen=True)
class Truth(Message):
    TYPE: ClassVar[str] = "truth"
    k: int
    vehicles: tuple[VehicleTruth, ...]


@dataclass(frozen=True)
class Meas(Message):
    """Sensor readings of one vehicle at t_k: z_η = η + n_η, z_ν = (u_r, r) + n_ν (docs/model.md §Sensors)."""

    TYPE: ClassVar[str] = "meas"
    k: int
    vid: str
    x_m: float
    y_m: float
    psi_rad: float
    u_mps: float
    r_radps: float


# -- vehicle → world / channel / recorder ---------------------------------------------------------
@dataclass(frozen=True)
class Cmd(Message):
    """Thrust command of vehicle ``vid`` for [t_k, t_{k+1}) (zero-order hold)."""

    TYPE: ClassVar[str] = "cmd"
    k: int
    vid: str
    tau_u_n: float
    tau_r_nm: float


@dataclass(frozen=True)
class Packet(Message):
    """Information pack C_i = (t_k, γ_i(t_k), ũ_c^i(t_k)) of (5.8)–(5.10), with sender and sequence."""

    TYPE: ClassVar[str] = "packet"
    src: str
    seq: int
    t_s: float
    gamma: float
    u_c: float
    dsts: tuple[str, ...] = ()


# The trajectory packet's modem frame (:meth:`TrajectoryPacket.frame`): sender index (uint8), seq mod 2¹⁶
# (uint16), t_0 (float32), the reference point p_0 (2 × float32), the quantum q in cm (uint8), then per
# predicted position p_1 … p_N its step from the previous one in quanta (2 × int8): 16 + 2N bytes (36 at N = 10).
TRAJ_HEAD = struct.Struct("<BHfffB")
TRAJ_STEP_QUANTUM_M = 0.01  # the finest quantum; coarser (a multiple) when a step exceeds 127 quanta


@dataclass(frozen=True)
class TrajectoryPacket(Message):
    """A vehicle's predicted positions p_0 … p_N at t_0, t_0 + t_s, … (collision avoidance),
    as the modem sends them: quantised, relative to the reference point p_0 (float32), time-stamped.

    ``steps`` holds the N steps p_k − p_{k−1} in quanta of ``quantum_m`` (int8 pairs), accumulated from
    the *quantised* previous point, so the error of every point is ≤ q/2 per axis, no drift.
    :meth:`from_plan` builds one, :meth:`positions` decodes it, :meth:`frame` is the modem frame
    (``16 + 2N`` bytes) whose size the channel's airtime model counts."""

    TYPE: ClassVar[str] = "trajectory"
    src: str
    seq: int
    t_s: float  # t_0, the time of p_0 [s] (float32 on the modem)
    ref_xy: tuple[float, float]  # p_0 [m] (float32)
    quantum_m: float  # q [m], a multiple of 1 cm
    steps: bytes  # 2N int8: (Δx, Δy) per step, in quanta
    dsts: tuple[str, ...] = ()

    @classmethod
    def from_plan(cls, src: str, seq: int, t_s: float, plan_xy: object, dsts: tuple[str, ...] = ()) -> TrajectoryPacket:
        """Quantise the plan ((N+1) × 2 positions [m], the first at t_s)."""
        pts = [(float(x), float(y)) for x, y in plan_xy]  # type: ignore[union-attr]
        if not pts or not all(math.isfinite(c) for p in pts for c in p):
            raise ValueError("a plan needs at least one finite position")
        f32 = struct.Struct("<ff")
        ref = f32.unpack(f32.pack(*pts[0]))  # what the receiver gets
        biggest = max((abs(b[i] - a[i]) for a, b in itertools.pairwise(pts) for i in (0, 1)), default=0.0)
        n_cm = max(1, math.ceil(biggest / (126 * TRAJ_STEP_QUANTUM_M)))  # |step| ≤ 126 q + 1 rounding quantum
        if n_cm > 255:
            raise ValueError(f"a plan step of {biggest:.1f} m does not fit the packet")
        q = n_cm * TRAJ_STEP_QUANTUM_M
        out = bytearray()
        qx, qy = 0, 0  # the previous point, in quanta from ref
        for x, y in pts[1:]:
            nx, ny = round((x - ref[0]) / q), round((y - ref[1]) / q)
            dx, dy = max(-127, min(127, nx - qx)), max(-127, min(127, ny - qy))
            out += struct.pack("<bb", dx, dy)
            qx, qy = qx + dx, qy + dy
        return cls(src=src, seq=seq, t_s=float(struct.unpack("<f", struct.pack("<f", t_s))[0]), ref_xy=ref,
                   quantum_m=q, steps=bytes(out), dsts=tuple(dsts))

    def positions(self) -> list[tuple[float, float]]:
        """p_0 … p_N [m] as the receiver reconstructs them."""
        if len(self.steps) % 2:
            raise MessageError("TrajectoryPacket.steps: odd length")
        x0, y0 = self.ref_xy
        out = [(x0, y0)]
        qx = qy = 0
        for dx, dy in struct.iter_unpack("<bb", self.steps):
            qx, qy = qx + dx, qy + dy
            out.append((x0 + qx * self.quantum_m, y0 + qy * self.quantum_m))
        return out

    def frame(self, sender_index: int) -> bytes:
        """The modem frame: ``TRAJ_HEAD.size + len(steps)`` = 16 + 2N bytes."""
        head = TRAJ_HEAD.pack(sender_index, self.seq & 0xFFFF, self.t_s, self.ref_xy[0], self.ref_xy[1],
                              round(self.quantum_m / TRAJ_STEP_QUANTUM_M))
        return head + self.steps


@dataclass(frozen=True)
class EncounterEvent(Message):
    """An encounter's event decided in vehicle ``vid`` (collision avoidance), on its way to events.csv
    (vehicle → channel in TxBatch, channel → recorder in ChannelEvents, as the packet fates). ``kind``
    ``deadlock_break``: at ``t_s`` the vehicle broke the stall of the cluster ``members``, ordered
    ``order`` (the first goes first: the one given priority); ``count``: its breaks so far, this one
    included."""

    TYPE: ClassVar[str] = "encounter_event"
    vid: str
    t_s: float
    kind: str
    members: tuple[str, ...] = ()
    order: tuple[str, ...] = ()
    count: int = 0


@dataclass(frozen=True)
class TxBatch(Message):
    """The packets vehicle ``vid`` hands its modem at tick k (often none: the barrier still needs it).
    ``trajectories``: its trajectory packets (collision avoidance), after the γ packets in the modem's FIFO.
    ``events``: its encounter events of tick k (no packets: the channel passes them to the recorder)."""

    TYPE: ClassVar[str] = "tx"
    k: int
    vid: str
    packets: tuple[Packet, ...] = ()
    trajectories: tuple[TrajectoryPacket, ...] = ()
    events: tuple[EncounterEvent, ...] = ()


@dataclass(frozen=True)
class Telemetry(Message):
    """One outer-loop step of vehicle ``vid``: named scalars (docs/outputs.md) and the predicted plan."""

    TYPE: ClassVar[str] = "telemetry"
    k: int
    vid: str
    values: dict[str, float] = field(default_factory=dict)
    plan_xy: tuple[tuple[float, float], ...] = ()
    # collision avoidance: the neighbours' plans this step's OCP kept clear of, at t + k t_s, k = 1 … N
    neighbour_plans: dict[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)


# -- channel → vehicles / recorder -------------------------------------------------------------
@dataclass(frozen=True)
class Delivered(Message):
    TYPE: ClassVar[str] = "delivered"
    packet: Packet
    t_arrival_s: float


@dataclass(frozen=True)
class DeliveredTrajectory(Message):
    TYPE: ClassVar[str] = "delivered_trajectory"
    packet: TrajectoryPacket
    t_arrival_s: float


@dataclass(frozen=True)
class RxBatch(Message):
    """Packets delivered to vehicle ``vid`` at tick k, in a deterministic order (γ packets and, apart,
    trajectory packets)."""

    TYPE: ClassVar[str] = "rx"
    k: int
    vid: str
    packets: tuple[Delivered, ...] = ()
    trajectories: tuple[DeliveredTrajectory, ...] = ()


@dataclass(frozen=True)
class PacketFate(Message):
    """What became of one packet at one receiver (docs/model.md §Acoustic channel)."""

    TYPE: ClassVar[str] = "fate"
    src: str
    dst: str
    seq: int
    t_sent_s: float
    fate: str
    t_delivered_s: float  # NaN unless delivered
    delay_s: float  # NaN unless delivered
    detail: str = ""
    kind: str = "gamma"  # "gamma" (a Packet) | "trajectory" (a TrajectoryPacket)


@dataclass(frozen=True)
class ChannelEvents(Message):
    """The fates decided at tick k and the vehicles' encounter events of the batches taken at k
    (events.csv rows, in that order)."""

    TYPE: ClassVar[str] = "events"
    k: int
    fates: tuple[PacketFate, ...] = ()
    encounters: tuple[EncounterEvent, ...] = ()


# -- control ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Control(Message):
    """Run control from the world: ``done`` after the last tick, ``abort`` with a reason."""

    TYPE: ClassVar[str] = "control"
    kind: str  # "done" | "abort"
    k: int
    reason: str = ""
    stats: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Ack(Message):
    """The recorder's acknowledgement: it has taken in the world's Truth up to tick ``k`` (the
    world runs at most a window of ticks ahead of it: fleet/bus/node.py :func:`ack_window`)."""

    TYPE: ClassVar[str] = "ack"
    k: int


@dataclass(frozen=True)
class Finished(Message):
    """A process's goodbye with its counters (malformed messages dropped, deadline misses …)."""

    TYPE: ClassVar[str] = "finished"
    role: str
    pid: str
    stats: dict[str, float] = field(default_factory=dict)
