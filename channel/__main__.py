"""Channel process: the acoustic link between the vehicles' γ publishers and subscribers.

``python -m channel --run-id ID --scenario FILE [--connect tcp/HOST:7447]``

Every γ packet travels vehicle → channel → vehicle (DESIGN §Channel). Per tick k ≥ 1 it waits for
the world's Truth(k−1) and every vehicle's TxBatch(k−1), hands those packets to
:class:`channel.model.ChannelModel` with the true positions at t_k, and publishes each vehicle's
RxBatch(k) (possibly empty) and the fates decided at k as ChannelEvents(k). At the end it flushes
the fates of packets in flight.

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

import argparse
import dataclasses
import logging
import math
import struct
import sys

from channel.model import ChannelModel
from fleet.bus.keys import Keys
from fleet.bus.messages import (
    ChannelEvents,
    Control,
    Delivered,
    DeliveredTrajectory,
    Finished,
    Message,
    Packet,
    PacketFate,
    RxBatch,
    TrajectoryPacket,
    Truth,
    TxBatch,
)
from fleet.bus.options import SessionOptions, add_session_arguments
from fleet.bus.session import (
    FORGED,
    Mailbox,
    install_stop_handlers,
    linger_until_gone,
    open_session,
    publisher,
    read_scenario_arg,
    setup_logging,
    wait_matching,
)
from fleet.scenario.faults import FaultKind

log = logging.getLogger("channel")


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m channel", description=__doc__.splitlines()[0])
    add_session_arguments(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    sc = read_scenario_arg(args.scenario)
    keys = Keys(args.run_id)
    ids = list(sc.vehicle_ids)
    model = ChannelModel(sc.channel, seed=sc.scenario.seed, nodes=ids, tick_s=sc.time.tick_s)
    mb = Mailbox(keys)
    install_stop_handlers(mb)
    counts = {"packets_in": 0, "deliveries": 0, "bad_payloads": 0, "fates_sent": 0}
    in_flight: dict[tuple[str, int], Packet | TrajectoryPacket] = {}  # what each frame on the medium stands for
    # the model's seq per source: a γ packet keeps its own (so a run without trajectory packets is as
    # before), a trajectory packet takes the next one; fates go out with the packet's own seq and kind
    wire_seq: dict[str, int] = {}

    def offer(vid: str, p: Packet | TrajectoryPacket) -> int:
        last = wire_seq.get(vid, -1)
        w = max(p.seq, last + 1) if isinstance(p, Packet) else last + 1
        wire_seq[vid] = w
        in_flight[(vid, w)] = p
        return w

    def fate_out(f) -> PacketFate:
        return to_fate(f, in_flight.get((f.src, f.seq)))
    faults, tick_s = sc.faults, sc.time.tick_s
    crash_tick = {vid: faults.crash_tick(vid, tick_s) for vid in ids}

    def lost_in(truth: Truth) -> set[str]:
        return {v.vid for v in truth.vehicles if v.lost}

    def excused(vid: str, k: int) -> bool:
        """May tick k go on without TxBatch(k−1) from ``vid``? Yes if a Truth from k−1 on says it is
        lost, or (but not at its scheduled crash, which comes after its last batch) its token is gone —
        seen and then deleted: this process may hear a token later than the world, at the start."""
        if any(key[0] == "truth" and key[1] >= k - 1 and vid in lost_in(m) for key, m in list(mb.slots.items())):
            return True
        return crash_tick[vid] != k and ("vehicle", vid) in mb.lost and ("vehicle", vid) not in mb.present

    def file_truth(m: Message) -> object:
        return ("truth", m.k) if isinstance(m, Truth) else None

    current = {"k": 0}  # the tick the loop below is at

    def file_tx(m: Message) -> object:
        # step k takes TxBatch(k−1); a vehicle may send TxBatch(k) before this loop reaches k + 1
        if not (isinstance(m, TxBatch) and m.vid in ids) or not current["k"] - 1 <= m.k <= current["k"] \
                or ("tx", m.k, m.vid) in mb.slots:
            return FORGED  # no vehicle of this run, a tick it cannot be at, or a second batch
        return ("tx", m.k, m.vid)

    opts = dataclasses.replace(SessionOptions.from_args(args), lease_s=faults.lease_s)
    with open_session(opts, "channel") as session:
        mb.watch_liveliness(session, keys)
        mb.watch_control(session, keys)
        mb.subscribe(session, keys.truth, file_truth, Truth)
        # a run without modems (no cooperation, no collision avoidance): the vehicles send no TxBatch and
        # wait for no RxBatch, and this loop steps on Truth alone (its events.csv is empty either way)
        senders = ids if sc.acoustic else []
        if senders:
            mb.subscribe(session, keys.tx_all, file_tx, TxBatch)
        pub_rx = {vid: publisher(session, keys.rx(vid)) for vid in senders}
        pub_events = publisher(session, keys.events)
        pub_fin = publisher(session, keys.finished("channel", "channel"))
        wait_matching([*pub_rx.values(), pub_events], mb, 60.0)
        token = session.liveliness().declare_token(keys.alive("channel", "channel"))
        status = 0
        k = 0
        # ticks 0 … K−1 step the medium; the vehicles' last batch (K−1) goes to the end below, after the
        # world's "done", whether or not it came before it (the same events.csv whatever the timing)
        last = sc.ticks
        while True:

            def inputs_in(k: int = k) -> bool:
                if k == 0:  # tick 0 starts when the world does
                    return ("truth", 0) in mb.slots
                if ("truth", k - 1) not in mb.slots:
                    return False
                gone = lost_in(mb.slots[("truth", k - 1)])
                return all(v in gone or ("tx", k - 1, v) in mb.slots or excused(v, k) for v in senders)

            def ready(k: int = k) -> bool:
                return (k < last and inputs_in(k)) or mb.control is not None or ("world", "world") in mb.lost

            if not mb.wait(ready, None):
                status = 1
                break
            if k < last and inputs_in(k):
                if k > 0:
                    truth = mb.pop(("truth", k - 1))
                    positions = predicted_positions(truth, sc.time.tick_s)
                    roster = [v for v in ids if v not in lost_in(truth) and crash_tick[v] != k]
                    for vid in senders:  # scenario order: deterministic whatever the arrival order
                        batch = mb.pop(("tx", k - 1, vid))
                        if batch is None:  # lost: nothing from it at k − 1
                            if vid in roster:
                                roster.remove(vid)
                            continue
                        for p in (*batch.packets, *batch.trajectories):
                            dsts = p.dsts or tuple(d for d in ids if d != vid)
                            model.transmit(k - 1, vid, offer(vid, p), frame(p, ids), dsts)
                            counts["packets_in"] += 1
                else:
                    truth = mb.slots[("truth", 0)]  # kept: tick 1 needs it too
                    positions = {v.vid: (v.x_m, v.y_m) for v in truth.vehicles}
                    roster = [v for v in ids if v not in lost_in(truth) and crash_tick[v] != 0]
                deliveries, fates = model.step(k, positions)
                cut = {v: "lost" for v in ids if v not in roster}
                cut.update({v: "modem silent" for v in roster if faults.active(v, FaultKind.MODEM_SILENT, k, tick_s)})
                if cut:
                    dropped = {(d.src, d.dst, d.seq) for d in deliveries
                               if d.dst in cut or cut.get(d.src) == "lost"}  # a silent modem's sent frames fly on
                    deliveries = [d for d in deliveries if (d.src, d.dst, d.seq) not in dropped]
                    fates = [dataclasses.replace(f, fate="lost", delay_s=None, detail=_cut_detail(f, cut))
                             if (f.src, f.dst, f.seq) in dropped and f.fate == "delivered" else f for f in fates]
                per_dst: dict[str, list[Delivered]] = {vid: [] for vid in ids}
                per_dst_traj: dict[str, list[DeliveredTrajectory]] = {vid: [] for vid in ids}
                for d in deliveries:
                    pkt = in_flight.get((d.src, d.seq))
                    if pkt is None:  # cannot happen: every delivery is of a packet handed in
                        counts["bad_payloads"] += 1
                        continue
                    if isinstance(pkt, TrajectoryPacket):
                        per_dst_traj[d.dst].append(DeliveredTrajectory(packet=pkt, t_arrival_s=d.t_arrival))
                    else:
                        per_dst[d.dst].append(Delivered(packet=pkt, t_arrival_s=d.t_arrival))
                    counts["deliveries"] += 1
                for vid in roster if senders else ():
                    pub_rx[vid].put(RxBatch(k=k, vid=vid, packets=tuple(per_dst[vid]),
                                            trajectories=tuple(per_dst_traj[vid])).encode())
                if fates:
                    pub_events.put(ChannelEvents(k=k, fates=tuple(fate_out(f) for f in fates)).encode())
                    counts["fates_sent"] += len(fates)
                k += 1
                current["k"] = k
                continue
            ctl = mb.control
            if not (isinstance(ctl, Control) and ctl.kind == "done"):
                status = 1
            break
        # the vehicles' last batch (tick K−1) and whatever is still in flight get their fates
        for vid in senders:
            batch = mb.pop(("tx", k - 1, vid)) if k > 0 else None
            for p in (*batch.packets, *batch.trajectories) if batch is not None else ():
                model.transmit(k - 1, vid, offer(vid, p), frame(p, ids), p.dsts or tuple(d for d in ids if d != vid))
        rest = model.flush()
        if rest:
            pub_events.put(ChannelEvents(k=k, fates=tuple(fate_out(f) for f in rest)).encode())
            counts["fates_sent"] += len(rest)
        stats = {key: float(v) for key, v in counts.items()}
        stats["malformed"] = float(mb.malformed)
        stats["forged"] = float(mb.forged)
        pub_fin.put(Finished(role="channel", pid="channel", stats=stats).encode())
        token.undeclare()
        linger_until_gone(mb, ("recorder", "recorder"))
    return status


if __name__ == "__main__":
    sys.exit(main())
