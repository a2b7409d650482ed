"""Message codec per message kind: fleet/bus/messages.py against the generic reading of the
annotations it replaced (tests/generic_codec.py), measured in the same run.

    python bench/bench_messages.py [--repeats 7] [--n 64]

Messages of the sizes a tick of an N-vehicle fleet carries (Truth of N vehicles, an RxBatch of two
γ packets, a Telemetry of 40 values and a 21-point plan, …). CPU time per call (``process_time``,
so that other load on the machine weighs little), median over the repeats; writes
bench/results/messages.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import generic_codec  # noqa: E402

from fleet.bus.messages import (  # noqa: E402
    Cmd,
    Delivered,
    Meas,
    Packet,
    RxBatch,
    Telemetry,
    TrajectoryPacket,
    Truth,
    TxBatch,
    VehicleTruth,
    decode,
)


def samples(n: int) -> dict:
    def vt(i: int) -> VehicleTruth:
        return VehicleTruth(vid=f"auv{i}", x_m=1.0 + i, y_m=2.0, psi_rad=0.3, u_mps=1.0, v_mps=0.1, r_radps=0.01,
                            tau_u_n=10.0, tau_r_nm=1.0, clearance_m=float("inf"))

    pkt = Packet(src="auv1", seq=7, t_s=1.0, gamma=2.0, u_c=0.1, dsts=("auv2",))
    plan = tuple((float(i), 0.5 * i) for i in range(21))
    return {
        "Meas": Meas(k=10, vid="auv1", x_m=1.0, y_m=2.0, psi_rad=0.1, u_mps=1.0, r_radps=0.0),
        "Cmd": Cmd(k=10, vid="auv1", tau_u_n=1.0, tau_r_nm=2.0),
        "TxBatch (empty)": TxBatch(k=10, vid="auv1"),
        "TxBatch (γ + trajectory)": TxBatch(k=10, vid="auv1", packets=(pkt,),
                                            trajectories=(TrajectoryPacket.from_plan("auv1", 3, 1.0, plan[:11]),)),
        "RxBatch (2 γ packets)": RxBatch(k=10, vid="auv2", packets=(Delivered(packet=pkt, t_arrival_s=1.2),) * 2),
        "Telemetry (40 values, 21-point plan)": Telemetry(
            k=10, vid="auv1", values={f"v{i}": float(i) for i in range(40)}, plan_xy=plan),
        f"Truth ({n} vehicles)": Truth(k=10, vehicles=tuple(vt(i) for i in range(n))),
    }


def cpu_per_call(fn, budget_s: float = 0.05) -> float:
    calls, t0 = 0, time.process_time()
    while (spent := time.process_time() - t0) < budget_s:
        for _ in range(20):
            fn()
        calls += 20
    return spent / calls


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--n", type=int, default=64, help="vehicles in the Truth message")
    args = ap.parse_args(argv)
    rows = {}
    print("| message | bytes | encode µs: codec / generic | decode µs: codec / generic | decode speed-up |")
    print("|---|---|---|---|---|")
    for name, msg in samples(args.n).items():
        data = msg.encode()
        assert data == generic_codec.encode(msg) and decode(data) == generic_codec.decode(data)
        t = {key: [] for key in ("enc", "enc_ref", "dec", "dec_ref")}
        for _ in range(args.repeats):  # interleaved, so that a change of load hits both alike
            t["enc"].append(cpu_per_call(msg.encode))
            t["enc_ref"].append(cpu_per_call(lambda msg=msg: generic_codec.encode(msg)))
            t["dec"].append(cpu_per_call(lambda data=data: decode(data)))
            t["dec_ref"].append(cpu_per_call(lambda data=data: generic_codec.decode(data)))
        med = {key: statistics.median(v) * 1e6 for key, v in t.items()}
        rows[name] = {"bytes": len(data), **{f"{k}_us": v for k, v in med.items()}}
        print(f"| {name} | {len(data)} | {med['enc']:.1f} / {med['enc_ref']:.1f} | {med['dec']:.1f} / "
              f"{med['dec_ref']:.1f} | {med['dec_ref'] / med['dec']:.1f}× |")
    out = ROOT / "bench" / "results" / "messages.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
