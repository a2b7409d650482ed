"""Tests of the acoustic-channel core (channel/model.py) and its configuration
(fleet/scenario/channel.py) against answers from the literature and from independent calculation:
1500 m ⇒ 1.000 s, 32 B at 80 bps ⇒ 3.2 s on air, d0 / (c − v) for a receding receiver, Thorp's
6.1 dB/km at 25 kHz, Gilbert–Elliott stationary bad-state probability p_gb / (p_gb + p_bg) and
mean burst 1 / p_bg (statistically, seeded), plus collisions, half-duplex, outages, range, the
link budget, jitter bounds and order, the bookkeeping (one fate per pair) and determinism."""

from __future__ import annotations

import itertools
import math
import sys
from collections import Counter
from collections.abc import Callable, Mapping

import pytest

from channel.model import (
    COLLISION,
    DELIVERED,
    FATES,
    HALF_DUPLEX,
    IN_FLIGHT,
    LOST,
    OUT_OF_RANGE,
    OUTAGE,
    TOO_LARGE,
    ChannelModel,
    Delivery,
    Fate,
    packet_error_rate,
    snr_db,
    thorp_absorption_db_per_km,
)
from fleet.scenario.channel import (
    ChannelConfig,
    GilbertElliottConfig,
    JitterDistribution,
    LinkBudgetConfig,
    LinkOverride,
    OutageConfig,
)
from fleet.scenario.config import apply_override, parse_value
from fleet.scenario.schema import FieldError, ScenarioError, build, dumps_toml, to_plain

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

TICK = 0.05
C = 1500.0

Positions = Callable[[float], Mapping[str, tuple[float, float]]]
Send = tuple[str, int, bytes, tuple[str, ...]]


def static(**xy: tuple[float, float]) -> Positions:
    return lambda t: xy


class Run:
    """Drive a model in lockstep: step(k) → transmit(k, …) → step(k+1) …, then flush."""

    def __init__(self, model: ChannelModel, positions: Positions) -> None:
        self.model, self.positions = model, positions
        self.deliveries: list[tuple[int, Delivery]] = []
        self.fates: list[Fate] = []
        self.sent: list[tuple[str, int, str]] = []  # (src, seq, dst) pairs handed to the model

    def go(self, ticks: int, sends: Mapping[int, list[Send]], *, flush: bool = True) -> Run:
        for k in range(ticks + 1):
            d, f = self.model.step(k, self.positions(k * self.model.tick_s))
            self.deliveries += [(k, x) for x in d]
            self.fates += f
            for src, seq, payload, dsts in sends.get(k, []):
                self.model.transmit(k, src, seq, payload, dsts)
                self.sent += [(src, seq, dst) for dst in dsts]
        if flush:
            self.fates += self.model.flush()
        return self

    def fate(self, src: str, seq: int, dst: str) -> Fate:
        (f,) = [f for f in self.fates if (f.src, f.seq, f.dst) == (src, seq, dst)]
        return f

    def tick_of(self, src: str, seq: int, dst: str) -> int:
        (k,) = [k for k, d in self.deliveries if (d.src, d.seq, d.dst) == (src, seq, dst)]
        return k


def model(cfg: ChannelConfig | None = None, *, nodes: tuple[str, ...] = ("a", "b"), seed: int = 7) -> ChannelModel:
    return ChannelModel(cfg or ChannelConfig(), seed=seed, nodes=nodes, tick_s=TICK)


# ---- propagation, airtime, latency ---------------------------------------------------------------


def test_1500_m_takes_one_second_and_is_handed_out_at_that_tick():
    run = Run(model(), static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(30, {0: [("a", 1, b"g", ("b",))]})
    f = run.fate("a", 1, "b")
    assert f.fate == DELIVERED
    assert f.t_arrival == pytest.approx(1.0, abs=1e-12)
    assert f.delay_s == pytest.approx(1.0, abs=1e-12)
    assert run.tick_of("a", 1, "b") == 20  # t_20 = 1.000 s: handed out at the first tick ≥ arrival
    (_, d) = run.deliveries[0]
    assert (d.dst, d.src, d.seq, d.payload, d.t_sent) == ("b", "a", 1, b"g", 0.0)


def test_arrival_between_ticks_is_exact_and_handed_out_at_the_next_tick():
    run = Run(model(), static(a=(0.0, 0.0), b=(0.0, 1000.0))).go(20, {3: [("a", 1, b"g", ("b",))]})
    f = run.fate("a", 1, "b")
    assert f.t_arrival == pytest.approx(0.15 + 1000.0 / C, abs=1e-12)
    assert run.tick_of("a", 1, "b") == math.ceil((0.15 + 1000.0 / C) / TICK)


def test_colocated_nodes_still_take_one_tick():
    run = Run(model(), static(a=(0.0, 0.0), b=(0.0, 0.0))).go(3, {1: [("a", 1, b"g", ("b",))]})
    assert run.tick_of("a", 1, "b") == 2
    assert run.fate("a", 1, "b").delay_s == 0.0


def test_32_bytes_at_80_bps_are_3_2_s_on_air():
    m = model(ChannelConfig(bitrate_bps=80.0))
    assert m.airtime_s(32) == pytest.approx(3.2, abs=1e-12)
    run = Run(m, static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(100, {0: [("a", 1, bytes(32), ("b",))]})
    assert run.fate("a", 1, "b").t_arrival == pytest.approx(1.0 + 3.2, abs=1e-9)
    assert run.tick_of("a", 1, "b") == 84


def test_preamble_header_processing_and_extra_delay_add_up():
    cfg = ChannelConfig(
        bitrate_bps=800.0, preamble_s=0.005, header_bytes=8, processing_latency_s=0.1, extra_delay_s=0.25
    )
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(750.0, 0.0))).go(60, {0: [("a", 1, bytes(16), ("b",))]})
    expected = 0.5 + (0.005 + 8 * 24 / 800.0) + 0.1 + 0.25
    assert run.fate("a", 1, "b").delay_s == pytest.approx(expected, abs=1e-9)


def test_receding_receiver_gets_d0_over_c_minus_v():
    v = 12.0  # m/s along +x, straight line: the tick interpolation is exact
    d0 = 1500.0
    k_sent = 4
    t_s = k_sent * TICK

    def pos(t: float) -> dict[str, tuple[float, float]]:
        return {"a": (0.0, 0.0), "b": (d0 + v * (t - t_s), 0.0)}

    run = Run(model(), pos).go(40, {k_sent: [("a", 1, b"g", ("b",))]})
    assert run.fate("a", 1, "b").delay_s == pytest.approx(d0 / (C - v), abs=1e-9)


def test_approaching_receiver_and_moving_source_use_positions_at_send_and_arrival():
    v = 8.0
    d0 = 900.0

    def pos(t: float) -> dict[str, tuple[float, float]]:  # both move; b closes in on a's sending point
        return {"a": (3.0 * t, 0.0), "b": (0.0, d0 - v * t)}

    run = Run(model(), pos).go(40, {0: [("a", 1, b"g", ("b",))]})
    assert run.fate("a", 1, "b").delay_s == pytest.approx(d0 / (C + v), abs=1e-9)


def test_curved_receiver_track_within_the_stated_interpolation_bound():
    r, w = 1500.0, 0.05  # receiver on a circle of radius r about (2000, 0): 75 m/s, 3.75 m/s²
    acc = r * w * w

    def pos(t: float) -> dict[str, tuple[float, float]]:
        return {"a": (0.0, 0.0), "b": (2000.0 + r * math.cos(w * t), r * math.sin(w * t))}

    run = Run(model(), pos).go(80, {0: [("a", 1, b"g", ("b",))]})
    t_a = run.fate("a", 1, "b").t_arrival
    # independent answer: bisection of |p_b(t)| = c·t on the true (curved) track
    lo, hi = 0.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        x, y = pos(mid)["b"]
        lo, hi = (mid, hi) if math.hypot(x, y) > C * mid else (lo, mid)
    bound = acc * TICK**2 / (8 * (C - r * w))
    assert abs(t_a - lo) <= bound + 1e-12


# ---- half-duplex, collisions, queueing -----------------------------------------------------------


AIR = ChannelConfig(bitrate_bps=80.0)  # 32 B → 3.2 s


def test_two_overlapping_frames_at_one_receiver_are_both_lost():
    cfg = ChannelConfig(bitrate_bps=80.0, collisions=True)
    pos = static(r=(0.0, 0.0), a=(1500.0, 0.0), b=(-750.0, 0.0))
    sends = {0: [("a", 1, bytes(32), ("r",)), ("b", 1, bytes(32), ("r",))]}
    run = Run(model(cfg, nodes=("r", "a", "b")), pos).go(120, sends)
    assert run.fate("a", 1, "r").fate == COLLISION
    assert run.fate("b", 1, "r").fate == COLLISION
    assert run.fate("a", 1, "r").t_arrival == pytest.approx(4.2, abs=1e-9)  # when the last bit was in


def test_two_frames_that_do_not_overlap_both_arrive():
    cfg = ChannelConfig(bitrate_bps=80.0, collisions=True)
    pos = static(r=(0.0, 0.0), a=(1500.0, 0.0), b=(-750.0, 0.0))
    # a's frame occupies [1.0, 4.2] at r; b's, sent at 3.70 s, occupies [4.2, 7.4]: touching only
    sends = {0: [("a", 1, bytes(32), ("r",))], 74: [("b", 1, bytes(32), ("r",))]}
    run = Run(model(cfg, nodes=("r", "a", "b")), pos).go(200, sends)
    assert run.fate("a", 1, "r").fate == DELIVERED
    assert run.fate("b", 1, "r").fate == DELIVERED


def test_a_frame_addressed_elsewhere_still_jams_the_receiver():
    cfg = ChannelConfig(bitrate_bps=80.0, collisions=True)
    pos = static(r=(0.0, 0.0), a=(1500.0, 0.0), b=(-750.0, 0.0), z=(-750.0, 10.0))
    # b → z is heard at r during [0.5, 3.7]; a → r (sent at 2.2 s) occupies [3.2, 6.4] at r: jammed.
    # At z, a's frame arrives at 3.7 s, after b's frame to z ended (3.2067 s): b → z is clean.
    sends = {0: [("b", 1, bytes(32), ("z",))], 44: [("a", 1, bytes(32), ("r",))]}
    run = Run(model(cfg, nodes=("r", "a", "b", "z")), pos).go(160, sends)
    assert run.fate("a", 1, "r").fate == COLLISION
    assert "with b#1" in run.fate("a", 1, "r").detail
    assert run.fate("b", 1, "z").fate == DELIVERED
    assert run.fate("b", 1, "z").t_arrival == pytest.approx(10.0 / C + 3.2, abs=1e-9)
    assert len(run.fates) == 2  # fates only for addressed receivers


def test_collisions_off_means_overlapping_frames_both_arrive():
    pos = static(r=(0.0, 0.0), a=(1500.0, 0.0), b=(-750.0, 0.0))
    sends = {0: [("a", 1, bytes(32), ("r",)), ("b", 1, bytes(32), ("r",))]}
    run = Run(model(AIR, nodes=("r", "a", "b")), pos).go(120, sends)
    assert {f.fate for f in run.fates} == {DELIVERED}


def test_a_transmitting_node_hears_nothing():
    cfg = ChannelConfig(bitrate_bps=80.0, half_duplex=True)
    pos = static(a=(0.0, 0.0), b=(1500.0, 0.0))
    # a → b occupies [1.0, 4.2] at b; b transmits during [3.5, 6.7]: a's frame is lost at b.
    # b → a occupies [4.5, 7.7] at a, when a is silent again (its frame ended at 3.2 s): delivered.
    sends = {0: [("a", 1, bytes(32), ("b",))], 70: [("b", 1, bytes(32), ("a",))]}
    run = Run(model(cfg), pos).go(200, sends)
    assert run.fate("a", 1, "b").fate == HALF_DUPLEX
    assert run.fate("b", 1, "a").fate == DELIVERED
    run_off = Run(model(AIR), pos).go(200, sends)
    assert run_off.fate("a", 1, "b").fate == DELIVERED


def test_a_node_transmitting_at_the_same_time_loses_the_crossing_frames():
    cfg = ChannelConfig(bitrate_bps=80.0, half_duplex=True)
    sends = {0: [("a", 1, bytes(32), ("b",)), ("b", 1, bytes(32), ("a",))]}
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(120, sends)
    assert run.fate("a", 1, "b").fate == HALF_DUPLEX
    assert run.fate("b", 1, "a").fate == HALF_DUPLEX


def test_frames_of_one_modem_are_serialised_fifo():
    sends = {0: [("a", 1, bytes(32), ("b",)), ("a", 2, bytes(32), ("b",))], 1: [("a", 3, bytes(32), ("b",))]}
    run = Run(model(AIR), static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(250, sends)
    assert [run.fate("a", s, "b").t_arrival for s in (1, 2, 3)] == pytest.approx([4.2, 7.4, 10.6], abs=1e-9)
    assert "queue_s=6.35" in run.fate("a", 3, "b").detail


def test_a_full_transmit_queue_drops_the_oldest_waiting_frame():
    cfg = ChannelConfig(bitrate_bps=80.0, tx_queue_max=1)
    sends = {0: [("a", 1, bytes(32), ("b",)), ("a", 2, bytes(32), ("b",))], 1: [("a", 3, bytes(32), ("b",))]}
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(250, sends)
    assert run.fate("a", 1, "b").fate == DELIVERED  # on air
    assert run.fate("a", 2, "b").fate == LOST and "tx_queue_overflow" in run.fate("a", 2, "b").detail
    assert run.fate("a", 3, "b").t_arrival == pytest.approx(7.4, abs=1e-9)


def test_frames_over_max_frame_bytes_are_refused():
    cfg = ChannelConfig(max_frame_bytes=64, header_bytes=4)
    sends = {0: [("a", 1, bytes(60), ("b",)), ("a", 2, bytes(61), ("b",))]}
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(150.0, 0.0))).go(10, sends)
    assert run.fate("a", 1, "b").fate == DELIVERED
    too = run.fate("a", 2, "b")
    assert (too.fate, too.t_arrival, too.delay_s) == (TOO_LARGE, None, None)
    assert "65 B > max_frame_bytes 64" in too.detail


# ---- losses --------------------------------------------------------------------------------------


def _one_link_fates(cfg: ChannelConfig, n: int, *, seed: int = 11, d_m: float = 75.0) -> list[Fate]:
    """n packets a → b, one per tick, in order of seq."""
    sends = {k: [("a", k, b"gamma", ("b",))] for k in range(n)}
    run = Run(model(cfg, seed=seed), static(a=(0.0, 0.0), b=(d_m, 0.0))).go(n + math.ceil(d_m / C / TICK) + 2, sends)
    fates = sorted(run.fates, key=lambda f: f.seq)
    assert len(fates) == n and IN_FLIGHT not in {f.fate for f in fates}
    return fates


def test_bernoulli_loss_fraction_within_statistical_bounds():
    p, n = 0.3, 20_000
    fates = _one_link_fates(ChannelConfig(loss_probability=p), n)
    frac = sum(f.fate == LOST for f in fates) / n
    assert abs(frac - p) < 4 * math.sqrt(p * (1 - p) / n)
    assert {f.fate for f in fates} == {LOST, DELIVERED}


def _runs(flags: list[bool]) -> list[int]:
    out, cur = [], 0
    for x in flags:
        if x:
            cur += 1
        elif cur:
            out.append(cur)
            cur = 0
    if cur:
        out.append(cur)
    return out


@pytest.mark.parametrize(("p_gb", "p_bg"), [(0.05, 0.25), (0.1, 0.5)])
def test_gilbert_elliott_stationary_loss_and_mean_burst(p_gb: float, p_bg: float):
    n = 20_000
    ge = GilbertElliottConfig(p_gb=p_gb, p_bg=p_bg, loss_good=0.0, loss_bad=1.0)
    fates = _one_link_fates(ChannelConfig(gilbert_elliott=ge), n)
    lost = [f.fate == LOST for f in fates]
    pi_b = p_gb / (p_gb + p_bg)
    lam = 1.0 - p_gb - p_bg  # lag-1 correlation of the chain: variance of the mean ∝ (1+λ)/(1−λ)
    sd_frac = math.sqrt(pi_b * (1 - pi_b) * (1 + lam) / (1 - lam) / n)
    assert abs(sum(lost) / n - pi_b) < 4 * sd_frac
    bursts = _runs(lost)
    mean_burst = sum(bursts) / len(bursts)
    sd_burst = math.sqrt((1 - p_bg) / p_bg**2 / len(bursts))  # geometric run lengths
    assert abs(mean_burst - 1 / p_bg) < 4 * sd_burst
    assert all("gilbert_elliott state=bad" in f.detail for f in fates if f.fate == LOST)


def test_gilbert_elliott_good_state_losses():
    n = 20_000
    ge = GilbertElliottConfig(p_gb=0.0, p_bg=1.0, loss_good=0.2, loss_bad=1.0)  # never bad
    frac = sum(f.fate == LOST for f in _one_link_fates(ChannelConfig(gilbert_elliott=ge), n)) / n
    assert abs(frac - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n)


def test_range_cut_off():
    cfg = ChannelConfig(max_range_m=1000.0)
    pos = static(a=(0.0, 0.0), b=(800.0, 0.0), far=(1200.0, 0.0))
    run = Run(model(cfg, nodes=("a", "b", "far")), pos).go(40, {0: [("a", 1, b"g", ("b", "far"))]})
    assert run.fate("a", 1, "b").fate == DELIVERED
    f = run.fate("a", 1, "far")
    assert (f.fate, f.t_arrival) == (OUT_OF_RANGE, None)


def test_range_of_a_receiver_moving_out_of_range_uses_the_path_at_arrival():
    cfg = ChannelConfig(max_range_m=1000.0)

    def pos(t: float) -> dict[str, tuple[float, float]]:
        return {"a": (0.0, 0.0), "b": (995.0 + 10.0 * t, 0.0)}  # 995 m at sending, ≈ 1001.7 m at arrival

    run = Run(model(cfg), pos).go(40, {0: [("a", 1, b"g", ("b",))]})
    assert run.fate("a", 1, "b").fate == OUT_OF_RANGE


def test_thorp_absorption_at_25_khz():
    assert thorp_absorption_db_per_km(25.0) == pytest.approx(6.1, abs=0.05)
    assert thorp_absorption_db_per_km(10.0) == pytest.approx(1.2, abs=0.05)  # the usual ≈ 1.2 dB/km at 10 kHz


def test_link_budget_per_increases_with_distance():
    lb = LinkBudgetConfig(source_level_db=170.0, spreading_k=1.5, frequency_khz=25.0)
    d = [500.0 * i for i in range(1, 20)]
    per = [packet_error_rate(x, 32, lb, 80.0) for x in d]
    snr = [snr_db(x, lb) for x in d]
    assert all(p1 <= p2 for p1, p2 in itertools.pairwise(per))
    assert all(s1 > s2 for s1, s2 in itertools.pairwise(snr))
    assert per[0] < 1e-6 and per[-1] > 1 - 1e-6
    # SNR by hand at 1 km: 170 − (15·3 + 6.105) − (50 + 10·log10 5000) ≈ 31.91 dB
    assert snr_db(1000.0, lb) == pytest.approx(170 - 45 - 6.105 - 50 - 36.990, abs=0.01)


def test_link_budget_loss_fraction_follows_the_per():
    lb = LinkBudgetConfig(source_level_db=170.0)
    cfg = ChannelConfig(link_budget=lb, bitrate_bps=None)
    n = 2000
    # find a distance with PER ≈ 0.5 for the 5-byte frame (no bit rate: Eb/N0 = SNR)
    lo, hi = 100.0, 20_000.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if packet_error_rate(mid, 5, lb, None) < 0.5 else (lo, mid)
    distances = (0.5 * lo, lo, 1.2 * lo, 2.0 * lo)
    frac = [sum(f.fate == LOST for f in _one_link_fates(cfg, n, d_m=d)) / n for d in distances]
    per = [packet_error_rate(d, 5, lb, None) for d in distances]
    assert per[0] < 1e-9 and per[1] == pytest.approx(0.5, abs=1e-6) and per[3] > 1 - 1e-9
    assert frac[0] == 0.0 and frac[3] == 1.0
    assert frac[0] < frac[1] < frac[2] < frac[3]
    for f, p in zip(frac, per, strict=True):
        assert abs(f - p) <= 4 * math.sqrt(p * (1 - p) / n)


def test_outage_window_and_its_links():
    cfg = ChannelConfig(outages=(OutageConfig(start_s=1.0, end_s=2.0, src="a"),))
    pos = static(a=(0.0, 0.0), b=(150.0, 0.0), c=(0.0, 150.0))
    sends = {k: [("a", k, b"g", ("b", "c")), ("b", k, b"g", ("c",))] for k in (10, 30, 40)}  # arrive +0.1 s
    run = Run(model(cfg, nodes=("a", "b", "c")), pos).go(50, sends)
    got = {(f.src, f.seq, f.dst): f.fate for f in run.fates}
    assert got == {
        ("a", 10, "b"): DELIVERED, ("a", 10, "c"): DELIVERED, ("b", 10, "c"): DELIVERED,  # 0.6 s
        ("a", 30, "b"): OUTAGE, ("a", 30, "c"): OUTAGE, ("b", 30, "c"): DELIVERED,  # 1.6 s: only a's links
        ("a", 40, "b"): DELIVERED, ("a", 40, "c"): DELIVERED, ("b", 40, "c"): DELIVERED,  # 2.1 s
    }  # fmt: skip
    assert run.fate("a", 30, "b").t_arrival == pytest.approx(1.6, abs=1e-9)


def test_outage_boundaries_are_half_open():
    cfg = ChannelConfig(outages=(OutageConfig(start_s=1.0, end_s=2.0),))
    sends = {k: [("a", k, b"g", ("b",))] for k in (17, 18, 37, 38)}  # arrivals 0.95, 1.0, 1.95, 2.0 s
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(150.0, 0.0))).go(50, sends)
    got = {f.seq: f.fate for f in run.fates}
    assert got == {17: DELIVERED, 18: OUTAGE, 37: OUTAGE, 38: DELIVERED}


# ---- delay distribution --------------------------------------------------------------------------


@pytest.mark.parametrize("law", list(JitterDistribution))
def test_extra_delay_and_jitter_bounds(law: JitterDistribution):
    cfg = ChannelConfig(extra_delay_s=0.3, jitter_s=0.2, jitter_distribution=law)
    n = 1000
    sends = {4 * k: [("a", k, b"g", ("b",))] for k in range(n)}  # 0.2 s apart: jitter cannot reorder
    run = Run(model(cfg), static(a=(0.0, 0.0), b=(300.0, 0.0))).go(4 * n + 20, sends)
    delays = [f.delay_s for f in run.fates]
    assert len(delays) == n and all(f.fate == DELIVERED for f in run.fates)
    base = 300.0 / C + 0.3
    assert min(delays) >= base - 1e-12 and max(delays) <= base + 0.2 + 1e-12
    mean = sum(delays) / n - base
    assert mean == pytest.approx(0.1, abs=0.01)  # both laws are symmetric about J/2
    spread = max(delays) - min(delays)
    assert spread > (0.19 if law is JitterDistribution.UNIFORM else 0.15)


def test_jitter_never_reorders_a_link_unless_allowed():
    sends = {k: [("a", k, b"g", ("b",))] for k in range(400)}  # one per tick, jitter of 10 ticks
    pos = static(a=(0.0, 0.0), b=(300.0, 0.0))
    fifo = Run(model(ChannelConfig(jitter_s=0.5)), pos).go(420, sends)
    order = [d.seq for _, d in fifo.deliveries]
    assert order == sorted(order) and len(order) == 400
    free = Run(model(ChannelConfig(jitter_s=0.5, preserve_order=False)), pos).go(420, sends)
    order = [d.seq for _, d in free.deliveries]
    assert order != sorted(order)
    assert all(f.delay_s <= 0.2 + 0.5 + 1e-12 for f in free.fates)


# ---- per-link overrides --------------------------------------------------------------------------


def test_per_link_overrides_most_specific_wins():
    cfg = ChannelConfig(
        loss_probability=0.1,
        extra_delay_s=1.0,
        links={
            "*->*": LinkOverride(jitter_s=0.5),
            "*->b": LinkOverride(loss_probability=0.2, extra_delay_s=2.0),
            "a->*": LinkOverride(loss_probability=0.3),
            "a->b": LinkOverride(loss_probability=0.4, gilbert_elliott=GilbertElliottConfig(enabled=False)),
            "c->a": LinkOverride(gilbert_elliott=GilbertElliottConfig(p_gb=0.2)),
        },
        gilbert_elliott=GilbertElliottConfig(),
    )
    m = model(cfg, nodes=("a", "b", "c"))
    ab, cb, ac, ca, ba = (m.link_params(*x) for x in (("a", "b"), ("c", "b"), ("a", "c"), ("c", "a"), ("b", "a")))
    assert (ab.loss_probability, ab.extra_delay_s, ab.jitter_s, ab.gilbert_elliott) == (0.4, 2.0, 0.5, None)
    assert (cb.loss_probability, cb.extra_delay_s) == (0.2, 2.0)
    assert (ac.loss_probability, ac.extra_delay_s) == (0.3, 1.0)
    assert ca.gilbert_elliott == GilbertElliottConfig(p_gb=0.2) and ba.gilbert_elliott == GilbertElliottConfig()
    assert ba.loss_probability == 0.1


def test_a_per_link_loss_acts_on_that_link_only():
    cfg = ChannelConfig(links={"a->b": LinkOverride(loss_probability=1.0)})
    sends = {k: [("a", k, b"g", ("b", "c")), ("b", k, b"g", ("a",))] for k in range(50)}
    run = Run(model(cfg, nodes=("a", "b", "c")), static(a=(0, 0), b=(10, 0), c=(0, 10))).go(60, sends)
    by_link = Counter((f.src, f.dst, f.fate) for f in run.fates)
    assert by_link == {("a", "b", LOST): 50, ("a", "c", DELIVERED): 50, ("b", "a", DELIVERED): 50}


# ---- bookkeeping and determinism ------------------------------------------------------------------

BUSY = ChannelConfig(
    bitrate_bps=1200.0,
    preamble_s=0.005,
    header_bytes=4,
    max_frame_bytes=40,
    processing_latency_s=0.02,
    tx_queue_max=2,
    half_duplex=True,
    collisions=True,
    loss_probability=0.1,
    gilbert_elliott=GilbertElliottConfig(p_gb=0.1, p_bg=0.4, loss_bad=0.8),
    max_range_m=900.0,
    link_budget=LinkBudgetConfig(source_level_db=150.0),
    extra_delay_s=0.05,
    jitter_s=0.1,
    outages=(OutageConfig(start_s=3.0, end_s=4.0, node="v2"),),
)
NODES = ("v1", "v2", "v3", "v4")


def _busy_positions(t: float) -> dict[str, tuple[float, float]]:
    return {
        "v1": (1.0 * t, 0.0),
        "v2": (200.0 + 0.5 * t, 300.0 * math.sin(0.1 * t)),
        "v3": (-400.0 + 1.5 * t, 100.0),
        "v4": (850.0 - 2.0 * t, -20.0),
    }


def _busy_sends(ticks: int) -> dict[int, list[Send]]:
    sends: dict[int, list[Send]] = {}
    for k in range(ticks):
        for i, src in enumerate(NODES):
            if (k * k + 5 * i) % 11 == 0:  # an irregular, deterministic traffic pattern
                size = 8 + (k * 5 + i) % 40  # some over max_frame_bytes
                dsts = tuple(n for n in NODES if n != src and (k + i + len(n)) % 3 != 0) or (NODES[(i + 1) % 4],)
                sends.setdefault(k, []).append((src, 1000 * k + i, bytes(size), dsts))
    return sends


def test_every_packet_and_receiver_gets_exactly_one_fate():
    run = Run(model(BUSY, nodes=NODES), _busy_positions).go(200, _busy_sends(200))
    keys = [(f.src, f.seq, f.dst) for f in run.fates]
    assert len(keys) == len(set(keys))
    assert set(keys) == set(run.sent)
    kinds = Counter(f.fate for f in run.fates)
    assert set(kinds) <= set(FATES)
    assert set(FATES) == set(kinds), kinds  # the traffic exercises every fate
    delivered = {(f.src, f.seq, f.dst): f for f in run.fates if f.fate == DELIVERED}
    assert {(d.src, d.seq, d.dst) for _, d in run.deliveries} == set(delivered)
    for k, d in run.deliveries:  # handed out at the first tick at or after the arrival, never earlier
        assert (k - 1) * TICK < d.t_arrival <= k * TICK + 1e-9 or d.t_arrival <= d.t_sent + TICK
        assert d.t_arrival == delivered[(d.src, d.seq, d.dst)].t_arrival
    assert all(f.t_arrival is None and f.delay_s is None for f in run.fates if f.fate == IN_FLIGHT)


def test_deliveries_are_sorted():
    run = Run(model(BUSY, nodes=NODES), _busy_positions).go(200, _busy_sends(200))
    by_tick: dict[int, list[Delivery]] = {}
    for k, d in run.deliveries:
        by_tick.setdefault(k, []).append(d)
    for ds in by_tick.values():
        keys = [(d.t_arrival, d.src, d.seq, d.dst) for d in ds]
        assert keys == sorted(keys)


def test_same_seed_same_fates_other_seed_other_fates():
    def fates(seed: int) -> list[Fate]:
        return Run(model(BUSY, nodes=NODES, seed=seed), _busy_positions).go(200, _busy_sends(200)).fates

    assert fates(3) == fates(3)
    assert fates(3) != fates(4)


def test_fates_do_not_depend_on_the_order_of_sources_within_a_tick():
    sends = _busy_sends(200)
    reversed_sends = {k: list(reversed(v)) for k, v in sends.items()}  # each source's own order is kept
    a = Run(model(BUSY, nodes=NODES), _busy_positions).go(200, sends)
    b = Run(model(BUSY, nodes=tuple(reversed(NODES))), _busy_positions).go(200, reversed_sends)
    assert a.fates == b.fates
    assert a.deliveries == b.deliveries


def test_a_link_fate_does_not_depend_on_other_links_traffic():
    cfg = ChannelConfig(loss_probability=0.5, jitter_s=0.2)
    pos = static(a=(0, 0), b=(100, 0), c=(0, 100))
    only_ab = {k: [("a", k, b"g", ("b",))] for k in range(100)}
    with_more = {k: [("a", k, b"g", ("b",) if k % 2 else ("c", "b")), ("c", k, b"x", ("b",))] for k in range(100)}
    f1 = [f for f in Run(model(cfg, nodes=("a", "b", "c")), pos).go(110, only_ab).fates if f.dst == "b"]
    f2 = [f for f in Run(model(cfg, nodes=("a", "b", "c")), pos).go(110, with_more).fates]
    assert f1 == [f for f in f2 if (f.src, f.dst) == ("a", "b")]


def test_thesis_defaults_are_propagation_delay_only():
    cfg = ChannelConfig()
    assert not cfg.has_airtime
    sends = {k: [(s, k, bytes(500), tuple(n for n in NODES if n != s)) for s in NODES] for k in range(100)}
    run = Run(model(cfg, nodes=NODES), _busy_positions).go(110, sends, flush=False)
    assert {f.fate for f in run.fates} == {DELIVERED}
    for f in run.fates:  # delay = |p_dst(t_a) − p_src(t_s)| / c, checked at the arrival position
        xs, ys = _busy_positions(f.t_sent)[f.src]
        xd, yd = _busy_positions(f.t_arrival)[f.dst]
        assert f.delay_s == pytest.approx(math.hypot(xd - xs, yd - ys) / C, abs=1e-6)


def test_flush_reports_in_flight_and_closes():
    m = model(AIR)
    run = Run(m, static(a=(0.0, 0.0), b=(1500.0, 0.0))).go(10, {0: [("a", 1, bytes(32), ("b",))]})
    (f,) = run.fates
    assert (f.fate, f.t_arrival) == (IN_FLIGHT, None)
    with pytest.raises(RuntimeError, match="flushed"):
        m.step(11, {"a": (0, 0), "b": (1500, 0)})


# ---- misuse and configuration errors -------------------------------------------------------------


def test_lockstep_misuse_is_refused():
    m = model()
    with pytest.raises(ValueError, match=r"must follow step\(0\)"):
        m.transmit(0, "a", 1, b"g", ("b",))
    m.step(0, {"a": (0, 0), "b": (1, 0)})
    with pytest.raises(ValueError, match="bad destination 'a'"):
        m.transmit(0, "a", 1, b"g", ("a",))
    with pytest.raises(ValueError, match="unknown source"):
        m.transmit(0, "x", 1, b"g", ("b",))
    m.transmit(0, "a", 5, b"g", ("b",))
    with pytest.raises(ValueError, match="increasing per source"):
        m.transmit(0, "a", 5, b"g", ("b",))
    with pytest.raises(ValueError, match="consecutive"):
        m.step(2, {"a": (0, 0), "b": (1, 0)})
    with pytest.raises(ValueError, match="no position for node 'b'"):
        m.step(1, {"a": (0, 0)})
    with pytest.raises(ValueError, match="faster than sound"):
        m.step(1, {"a": (0, 0), "b": (100, 0)})
    with pytest.raises(ValueError, match="non-negative integer"):
        ChannelModel(ChannelConfig(), seed=-1, nodes=("a", "b"), tick_s=TICK)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"loss_probability": 1.5}, r"loss_probability: must be within \[0, 1\]"),
        ({"sound_speed_mps": 0.0}, "sound_speed_mps: must be positive"),
        ({"bitrate_bps": -80.0}, "bitrate_bps: cannot be negative"),
        ({"jitter_s": -0.1}, "jitter_s: cannot be negative"),
        ({"max_frame_bytes": 0}, "max_frame_bytes: must be at least 1"),
        ({"max_frame_bytes": 8, "header_bytes": 8}, "header_bytes: leaves no room"),
        ({"tx_queue_max": -1}, "tx_queue_max: cannot be negative"),
        ({"max_range_m": 0.0}, "max_range_m: must be positive"),
        ({"gilbert_elliott": GilbertElliottConfig(p_bg=0.0)}, r"gilbert_elliott.p_bg: must be within \(0, 1\]"),
        ({"link_budget": LinkBudgetConfig(spreading_k=2.5)}, r"link_budget.spreading_k: must be within \[1, 2\]"),
        ({"outages": (OutageConfig(start_s=5.0, end_s=5.0),)}, r"outages\[0\].end_s: must exceed start_s"),
        ({"outages": (OutageConfig(start_s=0.0, end_s=1.0, node="a", src="b"),)}, r"outages\[0\].node: give either"),
        ({"links": {"a-b": LinkOverride()}}, 'links.a-b: a link key must read "SRC->DST"'),
        ({"links": {"a->a": LinkOverride()}}, "links.a->a: a link needs two different nodes"),
        ({"links": {"a->b": LinkOverride(jitter_s=-1.0)}}, "links.a->b.jitter_s: cannot be negative"),
    ],
)
def test_config_validation_errors(kwargs: dict, match: str):
    with pytest.raises(FieldError, match=match):
        ChannelConfig(**kwargs).validate()


def test_check_ids_names_the_unknown_vehicle():
    cfg = ChannelConfig(links={"a->ghost": LinkOverride(loss_probability=0.5)})
    with pytest.raises(FieldError, match=r"channel.links.a->ghost: unknown vehicle id 'ghost' \(vehicles: a, b\)"):
        cfg.check_ids(["a", "b"])
    cfg = ChannelConfig(outages=(OutageConfig(start_s=0.0, end_s=1.0, dst="zz"),))
    with pytest.raises(FieldError, match=r"channel.outages\[0\].dst: unknown vehicle id 'zz'"):
        cfg.check_ids(["a", "b"])
    ChannelConfig(links={"*->b": LinkOverride()}).check_ids(["a", "b"])
    with pytest.raises(FieldError, match="unknown vehicle id 'c'"):
        model(ChannelConfig(links={"c->*": LinkOverride()}))


def test_config_from_toml_errors_name_the_key():
    # an optional sub-table: fleet.scenario.schema reports the table's key and the known keys
    with pytest.raises(ScenarioError, match=r"s.toml: channel.gilbert_elliott: unknown key \(known here: .*p_bg"):
        build(ChannelConfig, {"gilbert_elliott": {"p_bad": 0.1}}, key="channel", file="s.toml")
    with pytest.raises(ScenarioError, match=r"channel.links.a->b.loss_probability: must be within"):
        build(ChannelConfig, {"links": {"a->b": {"loss_probability": 2.0}}}, key="channel", file="s.toml")
    with pytest.raises(ScenarioError, match=r"channel.jitter_distribution: expected one of 'uniform', 'normal'"):
        build(ChannelConfig, {"jitter_distribution": "gauss"}, key="channel", file="s.toml")


def test_config_round_trips_through_toml():
    text = """
    bitrate_bps = 80.0
    half_duplex = true
    loss_probability = 0.2
    jitter_distribution = "normal"
    [gilbert_elliott]
    p_gb = 0.1
    p_bg = 0.4
    [link_budget]
    modulation = "fsk"
    [[outages]]
    start_s = 10.0
    end_s = 20.0
    src = "auv1"
    [links."auv1->auv2"]
    loss_probability = 0.5
    [links."auv1->auv2".gilbert_elliott]
    enabled = false
    [links."*->auv3"]
    extra_delay_s = 0.5
    """
    cfg = build(ChannelConfig, tomllib.loads(text), key="channel")
    assert cfg.links["auv1->auv2"].gilbert_elliott == GilbertElliottConfig(enabled=False)
    again = build(ChannelConfig, tomllib.loads(dumps_toml(to_plain(cfg))), key="channel")
    assert again == cfg
    assert build(ChannelConfig, tomllib.loads(dumps_toml(to_plain(ChannelConfig()))), key="channel") == ChannelConfig()


def test_per_link_keys_can_be_set_from_the_command_line():
    raw: dict = {"channel": {"loss_probability": 0.1}}
    apply_override(raw, "channel.links.auv1->auv2.loss_probability", parse_value("0.5"), "s.toml")
    apply_override(raw, "channel.gilbert_elliott.p_bg", parse_value("0.2"), "s.toml")
    cfg = build(ChannelConfig, raw["channel"], key="channel")
    assert cfg.links["auv1->auv2"] == LinkOverride(loss_probability=0.5)
    assert cfg.gilbert_elliott == GilbertElliottConfig(p_bg=0.2)
    m = ChannelModel(cfg, seed=0, nodes=("auv1", "auv2"), tick_s=TICK)
    assert (m.link_params("auv1", "auv2").loss_probability, m.link_params("auv2", "auv1").loss_probability) == (
        0.5,
        0.1,
    )


def test_tdma_slots_separate_simultaneous_broadcasts():
    """Three nodes broadcasting at the same instant: without TDMA every frame is lost to half-duplex
    (each node is on air while the others' frames arrive); with TDMA slots every frame arrives."""
    from fleet.scenario.channel import ChannelConfig

    def run(cfg: ChannelConfig) -> list[str]:
        nodes = ["a", "b", "c"]
        m = ChannelModel(cfg, seed=1, nodes=nodes, tick_s=0.05)
        pos = {"a": (0.0, 0.0), "b": (10.0, 0.0), "c": (0.0, 10.0)}
        fates: list[str] = []
        for k in range(200):
            _, f = m.step(k, pos)
            fates += [x.fate for x in f]
            if k == 0:
                for i, n in enumerate(nodes):
                    m.transmit(k, n, 1, bytes(32 - i), [d for d in nodes if d != n])
        fates += [x.fate for x in m.flush()]
        return fates

    base = {"bitrate_bps": 1000.0, "half_duplex": True, "collisions": True}
    aloha = run(ChannelConfig(**base))
    tdma = run(ChannelConfig(**base, tdma_slot_s=0.4))
    assert aloha.count("delivered") == 0 and len(aloha) == 6
    assert tdma == ["delivered"] * 6
