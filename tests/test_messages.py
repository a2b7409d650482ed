"""Messages round-trip through msgpack; bad payloads are rejected, never crash the decoder."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from fleet.bus.keys import Keys
from fleet.bus.messages import (
    Cmd,
    Control,
    Delivered,
    Meas,
    MessageError,
    Packet,
    RxBatch,
    Telemetry,
    Truth,
    TxBatch,
    VehicleTruth,
    decode,
)  # fmt: skip

SAMPLES = [
    Meas(k=3, vid="asc1", x_m=1.0, y_m=-2.5, psi_rad=0.1, u_mps=1.2, r_radps=-0.01),
    Cmd(k=3, vid="asc1", tau_u_n=10.0, tau_r_nm=-1.5),
    Truth(k=4, vehicles=(VehicleTruth(vid="a", x_m=1.0, y_m=2.0, psi_rad=3.0, u_mps=0.5, v_mps=0.0, r_radps=0.1,
                                      tau_u_n=1.0, tau_r_nm=0.0, clearance_m=math.inf),)),
    TxBatch(k=5, vid="auv1", packets=(Packet(src="auv1", seq=7, t_s=0.25, gamma=1.5, u_c=-0.01, dsts=("auv2",)),)),
    TxBatch(k=5, vid="auv1"),
    RxBatch(k=6, vid="auv2", packets=(Delivered(packet=Packet(src="auv1", seq=7, t_s=0.25, gamma=1.5, u_c=0.0),
                                                t_arrival_s=0.27),)),
    Telemetry(k=8, vid="asc1", values={"gamma": 0.5, "vdot": -0.1}, plan_xy=((1.0, 2.0), (3.0, 4.0))),
    Control(kind="done", k=100, stats={"ticks": 100.0}),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    back = decode(msg.encode())
    assert back == msg
    assert decode(msg.encode(), type(msg)) == msg


def test_garbage_is_rejected():
    for payload in (b"", b"\xc1", b"hello", msgpack.packb([1, 2, 3]), msgpack.packb({"_t": "meas"})):
        with pytest.raises(MessageError):
            decode(payload)


def test_wrong_version_type_or_field():
    good = msgpack.unpackb(SAMPLES[0].encode())
    with pytest.raises(MessageError, match="schema version"):
        decode(msgpack.packb({**good, "_v": 99}))
    with pytest.raises(MessageError, match="unknown message type"):
        decode(msgpack.packb({**good, "_t": "teleport"}))
    with pytest.raises(MessageError, match=r"Meas\.x_m: expected a number"):
        decode(msgpack.packb({**good, "x_m": "far"}))
    with pytest.raises(MessageError, match=r"missing field 'k'"):
        decode(msgpack.packb({key: v for key, v in good.items() if key != "k"}))
    with pytest.raises(MessageError, match="expected cmd, got meas"):
        decode(SAMPLES[0].encode(), Cmd)
    with pytest.raises(MessageError, match="expected an integer"):
        decode(msgpack.packb({**good, "k": True}))


def test_keys_are_scoped_by_run():
    a, b = Keys("run1"), Keys("run2")
    assert a.meas("asc1") == "cpf/run1/world/meas/asc1"
    assert a.meas("asc1") != b.meas("asc1")
    assert a.parse_alive(a.alive("vehicle", "asc1")) == ("vehicle", "asc1")
    assert a.parse_alive(b.alive("vehicle", "asc1")) is None
    with pytest.raises(ValueError, match="invalid vehicle id"):
        a.meas("a/b")
    with pytest.raises(ValueError, match="unknown role"):
        a.alive("submarine", "x")


def test_the_lost_flag_is_backward_compatible():
    """VehicleTruth.lost (faults): a Truth without it (an older sender) decodes as not lost, and one
    with it decodes in a reader that knows only the older fields (extra fields are ignored)."""
    from fleet.bus.messages import Truth, VehicleTruth, decode

    vt = VehicleTruth(vid="a", x_m=1.0, y_m=2.0, psi_rad=0.0, u_mps=0.0, v_mps=0.0, r_radps=0.0, tau_u_n=0.0,
                      tau_r_nm=0.0, clearance_m=math.inf, lost=True)
    body = msgpack.unpackb(Truth(k=3, vehicles=(vt,)).encode(), raw=False)
    assert body["vehicles"][0]["lost"] is True
    del body["vehicles"][0]["lost"]
    old = decode(msgpack.packb(body, use_bin_type=True), Truth)
    assert old.vehicles[0].lost is False and old.vehicles[0].x_m == 1.0
    assert decode(Truth(k=3, vehicles=(vt,)).encode(), Truth).vehicles[0].lost is True
    fields = {f for f in VehicleTruth.__dataclass_fields__ if f != "lost"}
    older = {k: v for k, v in body["vehicles"][0].items() if k in fields}
    assert VehicleTruth.from_wire({**older, "lost": True, "future_field": 1}).lost is True


def test_trajectory_packet_is_compact_quantised_and_backward_compatible():
    """The trajectory packet (collision avoidance): its modem frame is 16 + 2N bytes, every decoded
    point is within q/2 per axis of the plan (no drift along the horizon), a large step gets a coarser
    quantum, and TxBatch/RxBatch/PacketFate/Telemetry without the new fields (an older sender) decode
    with empty defaults while the new fields are ignored by a reader that knows only the older ones."""
    from fleet.bus.messages import (
        TRAJ_HEAD,
        DeliveredTrajectory,
        PacketFate,
        TrajectoryPacket,
    )

    rng = np.random.default_rng(3)
    for n, step_m in ((10, 0.3), (20, 0.2), (10, 3.0)):
        plan = np.cumsum(rng.uniform(-step_m, step_m, (n + 1, 2)), axis=0) + np.array([1234.5, -987.6])
        pkt = TrajectoryPacket.from_plan("asc1", 4, 12.2, plan, ("asc2",))
        assert len(pkt.frame(0)) == TRAJ_HEAD.size + 2 * n == 16 + 2 * n
        back = np.array(decode(pkt.encode(), TrajectoryPacket).positions())
        f32 = np.float32(plan[0]).astype(float)
        assert np.allclose(back[0], f32)
        assert np.max(np.abs(back - plan)) <= pkt.quantum_m / 2 + 1e-3  # float32 reference: < 1e-3 m here
        assert pkt.quantum_m == pytest.approx(0.01) if step_m < 1.0 else pkt.quantum_m > 0.01
    tx = TxBatch(k=5, vid="asc1", trajectories=(pkt,))
    rx = RxBatch(k=6, vid="asc2", trajectories=(DeliveredTrajectory(packet=pkt, t_arrival_s=12.3),))
    for msg in (tx, rx):
        assert decode(msg.encode()) == msg
        body = msgpack.unpackb(msg.encode(), raw=False)
        del body["trajectories"]
        assert decode(msgpack.packb(body, use_bin_type=True)).trajectories == ()
    fate = PacketFate(src="a", dst="b", seq=1, t_sent_s=0.0, fate="lost", t_delivered_s=math.nan,
                      delay_s=math.nan, kind="trajectory")
    body = msgpack.unpackb(fate.encode(), raw=False)
    del body["kind"]
    assert decode(msgpack.packb(body, use_bin_type=True)).kind == "gamma"
    tel = Telemetry(k=1, vid="a", neighbour_plans={"b": ((1.0, 2.0),)})
    body = msgpack.unpackb(tel.encode(), raw=False)
    assert Telemetry.from_wire({k: v for k, v in body.items() if k != "neighbour_plans"}).neighbour_plans == {}
    older = {f for f in TxBatch.__dataclass_fields__ if f != "trajectories"}
    assert set(TxBatch.from_wire({k: v for k, v in msgpack.unpackb(tx.encode(), raw=False).items()
                                  if k in older or k == "trajectories"}).trajectories) == {pkt}
