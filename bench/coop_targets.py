"""Quick in-process model of the virtual targets alone (docs/model.md#cooperation): n targets γ̇_i = ū_r(γ_i) + ũ_c^i
(5.6), each with its own ``vehicle.cooperation.consensus.Cooperation``, exchanging γ packets over an ideal channel
with a fixed delay (no vehicles, no MPC, no Zenoh). Scenario 3a's schedule by default: circles
R = 30, 35, 40 m (AUV1, ASC1, AUV2), ū_r = 0.020 rad/s, then 0.033 rad/s from γ ≥ π; offsets
(0, 0.2, 0) before π, (0.2, 0.2, 0.2) after; complete graph; u_max = 1.5 m/s; one lap (the
middle target's γ from 0 to 2π); control step 0.2 s (Table 6-3).

    python bench/coop_targets.py                      # ε sweep vs periodic vs continuous
    python bench/coop_targets.py --delay 2 --compensate-delay --max-silence 30

Prints, per run: broadcasts (all targets), broadcasts in the last fifth of the lap, the final
agreement max_ij |(γ_i − s_i) − (γ_j − s_j)| and its maximum over the last fifth, the lap time,
and the mean ũ_c at the end (a common speed bias of the ETC equilibrium).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

from fleet.bus.messages import Delivered, Packet
from fleet.model.paths import Circle, SpeedProfile
from fleet.scenario.coop import CooperationConfig, CoopMode, FormationPattern
from vehicle.cooperation.consensus import Cooperation, NominalFlow

IDS_3A = ("auv1", "asc1", "auv2")
RADII_3A = {"auv1": 30.0, "asc1": 35.0, "auv2": 40.0}
SPEED_3A = SpeedProfile(unit="gamma_rate", breakpoints=(math.pi,), values=(0.020, 0.033))
FORMATION_3A = (
    FormationPattern(from_gamma=0.0, offsets={"auv1": 0.0, "asc1": 0.2, "auv2": 0.0}),
    FormationPattern(from_gamma=math.pi, offsets={"auv1": 0.2, "asc1": 0.2, "auv2": 0.2}),
)


@dataclass(frozen=True)
class TargetsResult:
    broadcasts: int
    broadcasts_last_fifth: int
    agreement_final: float  # max spread of γ_i − s_i at the end [rad]
    agreement_last_fifth: float  # its maximum over the last fifth of the lap [rad]
    lap_s: float
    mean_u_c_final: float  # [rad/s]


def simulate_3a(cfg: CooperationConfig, *, step_s: float = 0.2, delay_s: float = 0.0) -> TargetsResult:
    """One lap of scenario 3a's virtual targets; packets arrive ``delay_s`` after they are sent
    (handed over at the first step after the arrival, never the step they were sent)."""
    coops = {
        v: Cooperation(cfg, vid=v, ids=IDS_3A, path=Circle((0.0, 0.0), RADII_3A[v]), speed=SPEED_3A, u_max_mps=1.5)
        for v in IDS_3A
    }
    flow = NominalFlow(Circle((0.0, 0.0), 1.0), SPEED_3A)  # ū_r is a γ-rate: the path does not matter
    gamma = dict.fromkeys(IDS_3A, 0.0)
    inbox: dict[str, list[Delivered]] = {v: [] for v in IDS_3A}
    tx_times: list[float] = []
    spreads: list[tuple[float, float]] = []
    u_c = dict.fromkeys(IDS_3A, 0.0)
    k = 0
    while gamma["asc1"] < 2.0 * math.pi:
        t = k * step_s
        for v in IDS_3A:
            due = [d for d in inbox[v] if d.t_arrival_s <= t]
            inbox[v] = [d for d in inbox[v] if d.t_arrival_s > t]
            out = coops[v].step(t, gamma[v], due)
            u_c[v] = out.u_c
            if out.broadcast is not None:
                b = out.broadcast
                tx_times.append(t)
                p = Packet(src=v, seq=int(b["seq"]), t_s=b["t_s"], gamma=b["gamma"], u_c=b["u_c"])
                arrival = t + max(delay_s, 1e-9)
                for w in coops[v].neighbours:
                    inbox[w].append(Delivered(packet=p, t_arrival_s=arrival))
        theta = [gamma[v] - cfg.offset(v, gamma[v]) for v in IDS_3A]
        spreads.append((t, max(theta) - min(theta)))
        for v in IDS_3A:
            gamma[v] = flow.advance(gamma[v], u_c[v], step_s)
        k += 1
    lap = k * step_s
    last = 0.8 * lap
    return TargetsResult(
        broadcasts=len(tx_times),
        broadcasts_last_fifth=sum(1 for t in tx_times if t >= last),
        agreement_final=spreads[-1][1],
        agreement_last_fifth=max(s for t, s in spreads if t >= last),
        lap_s=lap,
        mean_u_c_final=sum(u_c.values()) / len(u_c),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--eps", type=float, nargs="*", default=[0.001, 0.005, 0.01, 0.02])
    ap.add_argument("--periods", type=float, nargs="*", default=[1.0, 5.0, 10.0])
    ap.add_argument("--delay", type=float, default=0.0, help="fixed packet delay [s]")
    ap.add_argument("--compensate-delay", action="store_true")
    ap.add_argument("--discard-stale", action="store_true")
    ap.add_argument("--max-silence", type=float, default=None, help="re-broadcast after this silence [s]")
    ap.add_argument("--deadband-ratio", type=float, default=0.0, help="deadband = ratio·ε on ξ̂ (ETC runs)")
    ap.add_argument("--step", type=float, default=0.2, help="control step [s]")
    a = ap.parse_args()
    base = CooperationConfig(
        enabled=True,
        formation=FORMATION_3A,
        compensate_delay=a.compensate_delay,
        discard_stale=a.discard_stale,
        max_silence_s=a.max_silence,
    )
    runs = [
        (f"event ε={e:g}", replace(base, mode=CoopMode.EVENT, epsilon=e, deadband=a.deadband_ratio * e)) for e in a.eps
    ]
    runs += [(f"periodic {p:g} s", replace(base, mode=CoopMode.PERIODIC, period_s=p)) for p in a.periods]
    runs.append(("continuous", replace(base, mode=CoopMode.CONTINUOUS)))
    print(f"{'run':<18} {'bcasts':>6} {'last1/5':>7} {'agree_end':>10} {'agree_1/5':>10} {'lap_s':>7} {'mean_uc':>9}")
    for name, cfg in runs:
        r = simulate_3a(cfg, step_s=a.step, delay_s=a.delay)
        print(
            f"{name:<18} {r.broadcasts:>6d} {r.broadcasts_last_fifth:>7d} {r.agreement_final:>10.2e} "
            f"{r.agreement_last_fifth:>10.2e} {r.lap_s:>7.1f} {r.mean_u_c_final:>9.2e}"
        )


if __name__ == "__main__":
    main()
