"""The channel process on the bus: the acoustic link between the vehicles' γ publishers and subscribers.

Where it sits: ``channel/__main__.py`` parses the command line into a :class:`ChannelConf` and runs
a :class:`ChannelNode` (a :class:`fleet.bus.node.Node`: session, mailbox, loop, end); the medium
is :class:`channel.model.ChannelModel`, which knows nothing of the bus.

Every γ packet travels vehicle → channel → vehicle (docs/architecture.md §One tick). Per tick
k ≥ 1 it waits for the world's Truth(k−1) and every vehicle's TxBatch(k−1), hands those packets to
the model with the true positions at t_k, and publishes each vehicle's RxBatch(k) (possibly
empty) and the fates decided at k as ChannelEvents(k). At the end it flushes the fates of packets
in flight.

The positions at t_k are the true positions at t_{k−1} advanced by the true ground velocity over
one tick (error ≤ ½·a·tick², below a millimetre for these vehicles). That takes the channel off
the lockstep's critical path: it computes RxBatch(k) while the world integrates to k, instead of
waiting for Truth(k) (docs/decisions.md).

Lost vehicles (``[faults]``, docs/decisions.md "Losing a vehicle"): the roster of tick k is every
vehicle not lost in Truth(k−1), less those whose scheduled crash is at k (the channel reads the
schedule itself: tick-exact), less one whose TxBatch(k−1) never came because it is gone (a later
Truth says it is lost, or its liveliness token vanished: an unscheduled loss). Only the roster gets
an RxBatch(k); a delivery due at k to or from a vehicle off the roster, or to one whose modem is
silent (a ``modem_silent`` fault), is not made: its fate is "lost" with the reason as detail.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass

from channel.model import ChannelModel
from fleet.bus.messages import (
    ChannelEvents,
    Delivered,
    DeliveredTrajectory,
    Message,
    Packet,
    PacketFate,
    RxBatch,
    TrajectoryPacket,
    Truth,
    TxBatch,
)
from fleet.bus.node import End, Node
from fleet.bus.options import SessionOptions
from fleet.bus.session import FORGED
from fleet.scenario.config import Scenario
from fleet.scenario.faults import FaultKind


def to_fate(f, sent: Packet | TrajectoryPacket | None = None) -> PacketFate:
    """The recorder's fate of a model fate; ``sent``: the packet it stands for (its own seq and kind)."""
    nan = float("nan")
    return PacketFate(
        src=f.src,
        dst=f.dst,
        seq=f.seq if sent is None else sent.seq,
        kind="trajectory" if isinstance(sent, TrajectoryPacket) else "gamma",
        t_sent_s=f.t_sent,
        fate=f.fate,
        t_delivered_s=f.t_arrival if f.t_arrival is not None else nan,
        delay_s=f.delay_s if f.delay_s is not None else nan,
        detail=f.detail,
    )


FRAME = struct.Struct("<BHfff")  # sender index, seq mod 2¹⁶, t_k, γ, ũ_c: 15 bytes


def frame(p: Packet | TrajectoryPacket, ids: list[str]) -> bytes:
    """The information pack C_i as a modem would send it: 15 bytes, plus the channel's
    ``header_bytes`` (so airtime and frame-size limits see a realistic frame, not our msgpack).
    The delivered packet is the original, at full precision. A trajectory packet (collision
    avoidance) is its own quantised frame, 16 + 2N bytes (:meth:`TrajectoryPacket.frame`)."""
    if isinstance(p, TrajectoryPacket):
        return p.frame(ids.index(p.src))
    return FRAME.pack(ids.index(p.src), p.seq & 0xFFFF, p.t_s, p.gamma, p.u_c)


def predicted_positions(truth: Truth, dt_s: float) -> dict[str, tuple[float, float]]:
    """True positions one tick after ``truth``: p + dt·J(ψ)(u, v) (ground velocity in {I})."""
    out = {}
    for v in truth.vehicles:
        c, s = math.cos(v.psi_rad), math.sin(v.psi_rad)
        out[v.vid] = (v.x_m + dt_s * (c * v.u_mps - s * v.v_mps), v.y_m + dt_s * (s * v.u_mps + c * v.v_mps))
    return out


def _cut_detail(f, cut: dict[str, str]) -> str:
    """Why a delivery was not made: the receiver's reason first (it is the one not listening)."""
    if f.dst in cut or cut.get(f.src) != "lost":
        return f"receiver {f.dst} {cut[f.dst]}"
    return f"sender {f.src} {cut[f.src]}"


def lost_in(truth: Truth) -> set[str]:
    return {v.vid for v in truth.vehicles if v.lost}


@dataclass(frozen=True)
class ChannelConf:
    """The channel process's options: its session; ``start_timeout_s``: how long to wait for its
    subscribers."""

    session: SessionOptions
    start_timeout_s: float = 60.0


@dataclass(frozen=True)
class ChannelInputs:
    """Tick k's inputs: Truth(k−1) (Truth(0) at k = 0) and each sender's TxBatch(k−1), None for a
    sender that is gone (k ≥ 1)."""

    truth: Truth
    batches: dict[str, TxBatch | None]


@dataclass(frozen=True)
class ChannelOutputs:
    """Tick k's results: who gets an RxBatch(k), what each receives, the fates decided at k, and the
    vehicles' encounter events of the batches taken at k (passed on to the recorder, in scenario order)."""

    roster: list[str]
    packets: dict[str, list[Delivered]]
    trajectories: dict[str, list[DeliveredTrajectory]]
    fates: list
    events: list = dataclasses.field(default_factory=list)


class ChannelNode(Node[ChannelInputs, ChannelOutputs]):
    """A lockstep follower one tick behind the world: Truth(k−1), TxBatch(k−1) in; RxBatch(k),
    ChannelEvents(k) out."""

    role = "channel"
    hears_control = True

    def __init__(self, conf: ChannelConf, sc: Scenario) -> None:
        super().__init__(conf.session, sc, "channel", start_timeout_s=conf.start_timeout_s)
        self.ids = list(sc.vehicle_ids)
        self.tick_s = sc.time.tick_s
        self.counts = {"packets_in": 0, "deliveries": 0, "bad_payloads": 0, "fates_sent": 0}
        self.in_flight: dict[tuple[str, int], Packet | TrajectoryPacket] = {}  # what each frame on the medium is
        # the model's seq per source: a γ packet keeps its own (so a run without trajectory packets is as
        # before), a trajectory packet takes the next one; fates go out with the packet's own seq and kind
        self.wire_seq: dict[str, int] = {}
        self.crash_tick = {vid: sc.faults.crash_tick(vid, self.tick_s) for vid in self.ids}
        # a run without modems (no cooperation, no collision avoidance): the vehicles send no TxBatch and
        # wait for no RxBatch, and this loop steps on Truth alone (its events.csv is empty either way)
        self.senders = self.ids if sc.acoustic else []
        # ticks 0 … K−1 step the medium; the vehicles' last batch (K−1) goes to the end (goodbye), after the
        # world's "done", whether or not it came before it (the same events.csv whatever the timing)
        self.last = sc.ticks

    def build(self) -> None:
        self.model = ChannelModel(self.sc.channel, seed=self.sc.scenario.seed, nodes=self.ids, tick_s=self.tick_s)

    # -- bus ----------------------------------------------------------------------------------------
    def declare(self) -> None:
        self.inbox(self.keys.truth, Truth, self._file_truth)
        if self.senders:
            self.inbox(self.keys.tx_all, TxBatch, self._file_tx)
        self.pub_rx = {vid: self.output(self.keys.rx(vid)) for vid in self.senders}
        self.pub_events = self.output(self.keys.events)

    def _file_truth(self, m: Message) -> object:
        return ("truth", m.k) if isinstance(m, Truth) else None

    def _file_tx(self, m: Message) -> object:
        # step k takes TxBatch(k−1); a vehicle may send TxBatch(k) before this loop reaches k + 1
        if not (isinstance(m, TxBatch) and m.vid in self.ids) or not self.k - 1 <= m.k <= self.k \
                or ("tx", m.k, m.vid) in self.mb.slots:
            return FORGED  # no vehicle of this run, a tick it cannot be at, or a second batch
        return ("tx", m.k, m.vid)

    # -- the medium -----------------------------------------------------------------------------------
    def offer(self, vid: str, p: Packet | TrajectoryPacket) -> int:
        """Hand ``p`` to the model's numbering: its seq on the medium."""
        last = self.wire_seq.get(vid, -1)
        w = max(p.seq, last + 1) if isinstance(p, Packet) else last + 1
        self.wire_seq[vid] = w
        self.in_flight[(vid, w)] = p
        return w

    def transmit(self, k: int, vid: str, batch: TxBatch) -> int:
        """Every packet of ``vid``'s TxBatch(k) onto the medium; how many."""
        packets = (*batch.packets, *batch.trajectories)
        for p in packets:
            dsts = p.dsts or tuple(d for d in self.ids if d != vid)
            self.model.transmit(k, vid, self.offer(vid, p), frame(p, self.ids), dsts)
        return len(packets)

    def fate_out(self, f) -> PacketFate:
        return to_fate(f, self.in_flight.get((f.src, f.seq)))

    def excused(self, vid: str, k: int) -> bool:
        """May tick k go on without TxBatch(k−1) from ``vid``? Yes if a Truth from k−1 on says it is
        lost, or (but not at its scheduled crash, which comes after its last batch) its token is gone —
        seen and then deleted: this process may hear a token later than the world, at the start."""
        if any(key[0] == "truth" and key[1] >= k - 1 and vid in lost_in(m) for key, m in list(self.mb.slots.items())):
            return True
        who = ("vehicle", vid)
        return self.crash_tick[vid] != k and who in self.mb.lost and who not in self.mb.present

    def inputs_in(self, k: int) -> bool:
        if k == 0:  # tick 0 starts when the world does
            return ("truth", 0) in self.mb.slots
        if ("truth", k - 1) not in self.mb.slots:
            return False
        gone = lost_in(self.mb.slots[("truth", k - 1)])
        return all(v in gone or ("tx", k - 1, v) in self.mb.slots or self.excused(v, k) for v in self.senders)

    # -- the lockstep ---------------------------------------------------------------------------------
    def ready(self, k: int) -> bool:
        return (k < self.last and self.inputs_in(k)) or self.told_to_end()

    def take(self, k: int) -> ChannelInputs | End:
        if not (k < self.last and self.inputs_in(k)):
            return self.control_end()
        if k == 0:
            return ChannelInputs(self.mb.slots[("truth", 0)], {})  # kept: tick 1 needs it too
        truth = self.mb.pop(("truth", k - 1))
        return ChannelInputs(truth, {vid: self.mb.pop(("tx", k - 1, vid)) for vid in self.senders})

    def step(self, k: int, inputs: ChannelInputs) -> ChannelOutputs:
        truth, ids = inputs.truth, self.ids
        roster = [v for v in ids if v not in lost_in(truth) and self.crash_tick[v] != k]
        events = []
        if k > 0:
            positions = predicted_positions(truth, self.tick_s)
            for vid in self.senders:  # scenario order: deterministic whatever the arrival order
                batch = inputs.batches[vid]
                if batch is None:  # lost: nothing from it at k − 1
                    if vid in roster:
                        roster.remove(vid)
                    continue
                self.counts["packets_in"] += self.transmit(k - 1, vid, batch)
                events.extend(batch.events)
        else:
            positions = {v.vid: (v.x_m, v.y_m) for v in truth.vehicles}
        deliveries, fates = self.model.step(k, positions)
        cut = {v: "lost" for v in ids if v not in roster}
        cut.update({v: "modem silent" for v in roster
                    if self.sc.faults.active(v, FaultKind.MODEM_SILENT, k, self.tick_s)})
        if cut:
            dropped = {(d.src, d.dst, d.seq) for d in deliveries
                       if d.dst in cut or cut.get(d.src) == "lost"}  # a silent modem's sent frames fly on
            deliveries = [d for d in deliveries if (d.src, d.dst, d.seq) not in dropped]
            fates = [dataclasses.replace(f, fate="lost", delay_s=None, detail=_cut_detail(f, cut))
                     if (f.src, f.dst, f.seq) in dropped and f.fate == "delivered" else f for f in fates]
        per_dst: dict[str, list[Delivered]] = {vid: [] for vid in ids}
        per_dst_traj: dict[str, list[DeliveredTrajectory]] = {vid: [] for vid in ids}
        for d in deliveries:
            pkt = self.in_flight.get((d.src, d.seq))
            if pkt is None:  # cannot happen: every delivery is of a packet handed in
                self.counts["bad_payloads"] += 1
                continue
            if isinstance(pkt, TrajectoryPacket):
                per_dst_traj[d.dst].append(DeliveredTrajectory(packet=pkt, t_arrival_s=d.t_arrival))
            else:
                per_dst[d.dst].append(Delivered(packet=pkt, t_arrival_s=d.t_arrival))
            self.counts["deliveries"] += 1
        return ChannelOutputs(roster, per_dst, per_dst_traj, fates, events)

    def publish(self, k: int, outputs: ChannelOutputs) -> None:
        for vid in outputs.roster if self.senders else ():
            self.pub_rx[vid].put(RxBatch(k=k, vid=vid, packets=tuple(outputs.packets[vid]),
                                         trajectories=tuple(outputs.trajectories[vid])).encode())
        if outputs.fates or outputs.events:
            self.pub_events.put(ChannelEvents(k=k, fates=tuple(self.fate_out(f) for f in outputs.fates),
                                              encounters=tuple(outputs.events)).encode())
            self.counts["fates_sent"] += len(outputs.fates)

    # -- the end ------------------------------------------------------------------------------------
    def goodbye(self, end: End) -> None:
        """The vehicles' last batch (tick K−1) and whatever is still in flight get their fates."""
        k = self.k
        events = []
        for vid in self.senders:
            batch = self.mb.pop(("tx", k - 1, vid)) if k > 0 else None
            if batch is not None:
                self.transmit(k - 1, vid, batch)
                events.extend(batch.events)
        rest = self.model.flush()
        if rest or events:
            self.pub_events.put(ChannelEvents(k=k, fates=tuple(self.fate_out(f) for f in rest),
                                              encounters=tuple(events)).encode())
            self.counts["fates_sent"] += len(rest)

    def stats(self, end: End) -> dict[str, float]:
        out = {key: float(v) for key, v in self.counts.items()}
        out["malformed"] = float(self.mb.malformed)
        out["forged"] = float(self.mb.forged)
        return out
