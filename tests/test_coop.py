"""The cooperative layer's pure core (vehicle/cooperation/consensus.py, fleet/scenario/coop.py; thesis ch. 5,
docs/model.md#cooperation).

Virtual targets alone: n targets γ̇_i = ū_r(γ_i) + ũ_c^i (5.6), ũ_c held over a step, packets
carried by a small in-test channel (fixed delay, delivered at the first step after arrival, never
the step they were sent — as the fleet's lockstep does). Answers are checked against independent
code paths: a normalised Laplacian built with numpy for (5.3)/(5.7), closed-form flows for (5.8).
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from fleet.bus.messages import Delivered, Packet
from fleet.model.paths import Circle, Line, Sinusoid, SpeedProfile
from fleet.scenario.coop import CooperationConfig, CoopMode, FormationPattern
from fleet.scenario.schema import FieldError, ScenarioError, build, dumps_toml, to_plain
from vehicle.cooperation.consensus import Cooperation, CoopOutput, NominalFlow, gamma_rate_bounds

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# scenario 3a (Table 6-4, docs/model.md#scenarios): AUV1 R30, ASC1 R35, AUV2 R40; ū_r 0.020 then 0.033 rad/s
IDS_3A = ["auv1", "asc1", "auv2"]
RADII_3A = {"auv1": 30.0, "asc1": 35.0, "auv2": 40.0}
SPEED_3A = SpeedProfile(unit="gamma_rate", breakpoints=(math.pi,), values=(0.020, 0.033))
FORMATION_3A = (
    FormationPattern(from_gamma=0.0, offsets={"auv1": 0.0, "asc1": 0.2, "auv2": 0.0}),
    FormationPattern(from_gamma=math.pi, offsets={"auv1": 0.2, "asc1": 0.2, "auv2": 0.2}),
)
U_MAX = 1.5  # m/s (Table 6-2)
STEP_S = 0.2  # outer-loop t_s (Table 6-3)


# -- an in-test model of the virtual targets and the channel ----------------------------------------
@dataclass
class Run:
    t: list[float] = field(default_factory=list)
    gamma: list[dict[str, float]] = field(default_factory=list)  # γ_i at each step (before advancing)
    out: list[dict[str, CoopOutput]] = field(default_factory=list)
    tx: list[tuple[float, str]] = field(default_factory=list)  # (t, src) of every broadcast
    coops: dict[str, Cooperation] = field(default_factory=dict)


def simulate(
    cfg: CooperationConfig,
    *,
    ids: list[str],
    paths: dict[str, object],
    speed: SpeedProfile,
    gamma0: dict[str, float],
    steps: int | None = None,
    until_gamma: tuple[str, float] | None = None,
    until_gamma_below: tuple[str, float] | None = None,
    step_s: float = STEP_S,
    delay_s: float | Callable[[int], float] = 0.0,
    u_max: float = U_MAX,
    reverse_batches: bool = False,
) -> Run:
    """Step every target's Cooperation, deliver broadcasts ``delay_s`` late (a function of the
    packet's seq for a reordering channel), advance γ (5.6) with ũ_c held over the step."""
    delay = delay_s if callable(delay_s) else (lambda seq: delay_s)
    run = Run()
    run.coops = {v: Cooperation(cfg, vid=v, ids=ids, path=paths[v], speed=speed, u_max_mps=u_max) for v in ids}
    flow = NominalFlow(Line((0.0, 0.0), (1.0, 0.0)), speed)  # the γ-rate profile does not use the path
    gamma = dict(gamma0)
    inbox: dict[str, list[Delivered]] = {v: [] for v in ids}
    k = 0
    while True:
        if steps is not None and k >= steps:
            break
        if until_gamma is not None and gamma[until_gamma[0]] >= until_gamma[1]:
            break
        if until_gamma_below is not None and gamma[until_gamma_below[0]] <= until_gamma_below[1]:
            break
        t = k * step_s
        outs = {}
        for v in ids:
            due = [d for d in inbox[v] if d.t_arrival_s <= t]
            inbox[v] = [d for d in inbox[v] if d.t_arrival_s > t]
            if reverse_batches:
                due.reverse()
            outs[v] = run.coops[v].step(t, gamma[v], due)
        for v in ids:
            b = outs[v].broadcast
            if b is not None:
                run.tx.append((t, v))
                p = Packet(src=v, seq=int(b["seq"]), t_s=b["t_s"], gamma=b["gamma"], u_c=b["u_c"])
                for w in run.coops[v].neighbours:
                    inbox[w].append(Delivered(packet=p, t_arrival_s=t + delay(p.seq)))
        run.t.append(t)
        run.gamma.append(dict(gamma))
        run.out.append(outs)
        for v in ids:
            gamma[v] = flow.advance(gamma[v], outs[v].u_c, step_s)  # ũ_c held over the step
        k += 1
    return run


def circles_3a() -> dict[str, object]:
    return {v: Circle((0.0, 0.0), RADII_3A[v]) for v in IDS_3A}


def spread(values) -> float:
    v = list(values)
    return max(v) - min(v)


def cfg_3a(**kw) -> CooperationConfig:
    return CooperationConfig(enabled=True, formation=FORMATION_3A, **kw)


def run_3a_lap(cfg: CooperationConfig, **kw) -> Run:
    """One lap of 3a: until the middle vehicle's γ reaches 2π (docs/model.md#scenarios)."""
    return simulate(
        cfg, ids=IDS_3A, paths=circles_3a(), speed=SPEED_3A, gamma0=dict.fromkeys(IDS_3A, 0.0),
        until_gamma=("asc1", 2.0 * math.pi), **kw,
    )  # fmt: skip


# -- (5.3)–(5.7) on pure graphs ----------------------------------------------------------------------
IDS5 = ["a", "b", "c", "d", "e"]
GRAPHS = {
    "line": [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")],
    "ring": [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("e", "a")],
    "complete": [],  # default: the complete graph
    "star": [("c", "a"), ("c", "b"), ("c", "d"), ("c", "e")],
}


def normalised_laplacian(ids: list[str], edges: list[tuple[str, str]]) -> np.ndarray:
    """L_D = D⁻¹ (D − A) (5.3), built independently of the code under test."""
    n = len(ids)
    idx = {v: i for i, v in enumerate(ids)}
    pairs = edges or [(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n)]
    A = np.zeros((n, n))
    for a, b in pairs:
        A[idx[a], idx[b]] = A[idx[b], idx[a]] = 1.0
    D = np.diag(A.sum(axis=1))
    return np.linalg.inv(D) @ (D - A)


@pytest.mark.parametrize("graph", sorted(GRAPHS))
def test_continuous_consensus_obeys_normalised_laplacian_and_converges(graph):
    edges = GRAPHS[graph]
    offsets = {"a": 0.0, "b": 0.3, "c": -0.2, "d": 0.1, "e": 0.0}
    cfg = CooperationConfig(
        enabled=True, mode=CoopMode.CONTINUOUS, edges=tuple(edges),
        formation=(FormationPattern(from_gamma=0.0, offsets=offsets),),
    )  # fmt: skip
    rng = np.random.default_rng(7)
    gamma0 = dict(zip(IDS5, rng.uniform(-2.0, 2.0, size=5).tolist(), strict=True))
    speed = SpeedProfile(unit="gamma_rate", values=(0.5,))
    paths = {v: Line((0.0, 0.0), (1.0, 0.0)) for v in IDS5}  # |∂p/∂γ| = 1
    run = simulate(cfg, ids=IDS5, paths=paths, speed=speed, gamma0=gamma0, steps=1500, step_s=0.1, u_max=1e3)
    L_D = normalised_laplacian(IDS5, edges)
    s = np.array([offsets[v] for v in IDS5])
    for k in range(1, len(run.t)):  # from the step at which the start packets have arrived
        g = np.array([run.gamma[k][v] for v in IDS5])
        xi_ref = L_D @ (g - s)  # (5.3) on the coordination variables γ − s
        xi = np.array([run.out[k][v].xi for v in IDS5])
        np.testing.assert_allclose(xi, xi_ref, rtol=0, atol=1e-12)
        u_c = np.array([run.out[k][v].u_c for v in IDS5])
        np.testing.assert_allclose(u_c, -0.5 * np.tanh(xi_ref), rtol=0, atol=1e-12)  # (5.7)
    final = {v: run.gamma[-1][v] - offsets[v] for v in IDS5}
    assert spread(final.values()) < 1e-6  # (5.1) on γ_i − s_i
    assert max(abs(run.out[-1][v].u_c) for v in IDS5) < 1e-6  # γ̇_i → ū_r (Definition 5.1)
    assert spread(gamma0[v] - offsets[v] for v in IDS5) > 1.0  # the test started far from consensus


# -- validation ---------------------------------------------------------------------------------------
def build_coop(table: dict) -> CooperationConfig:
    return build(CooperationConfig, table, key="cooperation", file="s.toml")


def test_toml_form_builds_and_round_trips():
    text = """
[cooperation]
enabled = true
mode = "event"
epsilon = 0.005
edges = [["auv1", "asc1"], ["asc1", "auv2"]]
[[cooperation.formation]]
from_gamma = 0.0
offsets = { auv1 = 0.0, asc1 = 0.2, auv2 = 0.0 }
[[cooperation.formation]]
from_gamma = 3.141592653589793
offsets = { auv1 = 0.2, asc1 = 0.2, auv2 = 0.2 }
"""
    cfg = build_coop(tomllib.loads(text)["cooperation"])
    cfg.check_ids(IDS_3A)
    assert cfg.mode is CoopMode.EVENT and cfg.epsilon == 0.005 and cfg.k_xi == 0.5
    assert cfg.edges == (("auv1", "asc1"), ("asc1", "auv2"))
    assert cfg.neighbours(IDS_3A) == {"auv1": ("asc1",), "asc1": ("auv1", "auv2"), "auv2": ("asc1",)}
    assert cfg.offset("asc1", 1.0) == 0.2 and cfg.offset("auv2", math.pi) == 0.2
    again = build_coop(tomllib.loads(dumps_toml({"cooperation": to_plain(cfg)}))["cooperation"])
    assert to_plain(again) == to_plain(cfg)


def test_defaults_are_the_thesis_variant():
    cfg = CooperationConfig()
    assert not cfg.enabled and cfg.mode is CoopMode.EVENT and cfg.k_xi == 0.5 and cfg.epsilon == 0.01
    assert not (cfg.compensate_delay or cfg.discard_stale) and cfg.max_silence_s is None
    assert cfg.deadband == 0.0 and cfg.edges == () and cfg.formation == ()
    assert cfg.neighbours(IDS_3A)["asc1"] == ("auv1", "auv2")  # complete graph


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"edges": [["auv1", "asc1"], ["auv2", "auv2"]]}, r"cooperation\.edges\[1\]: self-loop 'auv2'"),
        ({"edges": [["auv1", "asc1"], ["asc1", "auv1"]]}, r"cooperation\.edges\[1\]: duplicate edge .*edges\[0\]"),
        ({"edges": [["auv1", "asc1"], ["auv1", "asc1"]]}, r"edges\[1\]: duplicate edge"),
        ({"mode": "periodic"}, r"cooperation\.period_s: required for mode = \"periodic\""),
        ({"mode": "sometimes"}, r"cooperation\.mode: expected one of 'continuous', 'event', 'periodic'"),
        ({"epsilon": 0.0}, r"cooperation\.epsilon: must be positive"),
        ({"k_xi": -0.5}, r"cooperation\.k_xi: must be positive"),
        ({"deadband": -0.1}, r"cooperation\.deadband: cannot be negative"),
        ({"max_silence_s": 0.0}, r"cooperation\.max_silence_s: must be positive"),
        ({"min_speed_ratio": 1.5}, r"cooperation\.min_speed_ratio: must be within \[0, 1\]"),
        ({"graph": []}, r"cooperation\.graph: unknown key"),
        (
            {"formation": [{"from_gamma": 1.0, "offsets": {"a": 0.0}}, {"from_gamma": 1.0, "offsets": {"a": 1.0}}]},
            r"cooperation\.formation\[1\]\.from_gamma: must exceed",
        ),
        ({"formation": [{"from_gamma": 0.0, "offsets": {}}]}, r"cooperation\.formation\[0\]\.offsets: needs one"),
    ],
)
def test_bad_tables_are_rejected_with_key_and_reason(table, match):
    with pytest.raises(ScenarioError, match=match):
        build_coop(table)


@pytest.mark.parametrize(
    ("cfg", "ids", "match"),
    [
        (
            CooperationConfig(edges=(("auv1", "asc1"), ("asc1", "auv9"))),
            IDS_3A,
            r"cooperation\.edges\[1\]: unknown vehicle id 'auv9' \(vehicles: auv1, asc1, auv2\)",
        ),
        (
            CooperationConfig(edges=(("a", "b"), ("c", "d"))),
            ["a", "b", "c", "d"],
            r"cooperation\.edges: the graph is not connected \(components: a, b \| c, d\)",
        ),
        (
            CooperationConfig(edges=(("auv1", "asc1"),)),
            IDS_3A,
            r"not connected \(components: asc1, auv1 \| auv2\)",
        ),
        (
            CooperationConfig(formation=(FormationPattern(0.0, {"auv1": 0.0, "asc1": 0.2}),)),
            IDS_3A,
            r"cooperation\.formation\[0\]\.offsets: no offset for auv2",
        ),
        (
            CooperationConfig(formation=(FormationPattern(0.0, {"auv1": 0.0, "asc1": 0.2, "auv2": 0, "x": 1}),)),
            IDS_3A,
            r"cooperation\.formation\[0\]\.offsets\.x: unknown vehicle id 'x'",
        ),
        (CooperationConfig(enabled=True), ["asc1"], r"cooperation\.enabled: cooperation needs at least two"),
    ],
)
def test_ids_graph_and_formation_are_checked_against_the_vehicles(cfg, ids, match):
    with pytest.raises(FieldError, match=match):
        cfg.check_ids(ids)


# -- ETC (5.8)–(5.10) -------------------------------------------------------------------------------
def test_self_estimate_equals_every_neighbours_estimate_between_events():
    run = run_3a_lap(cfg_3a(mode=CoopMode.EVENT, epsilon=0.01))
    checked = 0
    for k in range(1, len(run.t)):
        for i in IDS_3A:
            for j in run.coops[i].neighbours:
                # j's γ̂_i (from i's last packet, delivered without delay) vs i's own γ̂_i (5.8)
                assert abs(run.out[k][j].estimates[i] - run.out[k][i].gamma_hat_self) <= 1e-12
                checked += 1
    assert checked == 6 * (len(run.t) - 1)
    assert len(run.tx) > 10  # events happened (not only the start broadcasts) …
    assert max(run.gamma[-1].values()) > math.pi  # … and the estimates crossed ū_r's breakpoint


def test_estimate_flow_is_exact_across_speed_breakpoints():
    # γ̂(t) = γ(t_k) + ∫ [ū_r(γ̂) + ũ_c(t_k)] (5.8), ū_r = 0.020 below π, 0.033 above; closed form
    flow = NominalFlow(Line((0.0, 0.0), (1.0, 0.0)), SPEED_3A)
    g0, c = math.pi - 0.05, 0.005
    t_cross = 0.05 / (0.020 + c)
    for dt in (1.0, t_cross, t_cross + 3.7, 100.0):
        expect = g0 + (0.020 + c) * dt if dt <= t_cross else math.pi + (0.033 + c) * (dt - t_cross)
        assert flow.advance(g0, c, dt) == pytest.approx(expect, abs=1e-13)
    # backwards through the breakpoint: −0.007 above π, −0.020 below
    t_back = 0.01 / 0.007
    expect = math.pi - 0.020 * (5.0 - t_back)
    assert flow.advance(math.pi + 0.01, -0.040, 5.0) == pytest.approx(expect, abs=1e-13)
    # rates pointing at the breakpoint from both sides (+0.008 below, −0.005 above): γ̂ stops on it
    towards = NominalFlow(
        Line((0.0, 0.0), (1.0, 0.0)), SpeedProfile("gamma_rate", breakpoints=(1.0,), values=(0.033, 0.02))
    )
    assert towards.advance(1.01, -0.025, 50.0) == 1.0
    assert towards.advance(0.99, -0.025, 50.0) == 1.0
    assert towards.advance(0.99, -0.025, 1.0) == pytest.approx(0.998, abs=1e-15)
    # a speed in m/s on a circle: γ̇ = v/R + c, linear (closed form)
    circle = NominalFlow(Circle((0.0, 0.0), 30.0), SpeedProfile(unit="mps", base=1.0), rk4_step_s=0.05)
    assert circle.advance(0.3, 0.01, 7.3) == pytest.approx(0.3 + (1.0 / 30.0 + 0.01) * 7.3, abs=1e-12)


def test_a_constant_speed_on_a_line_or_a_circle_flows_in_closed_form_as_rk4_does():
    for path in (Line((1.0, 2.0), (0.6, 0.8)), Line((0.0, 0.0), (3.0, 0.0)), Circle((5.0, -1.0), 30.0)):
        for base in (1.0, -0.7):
            fast = NominalFlow(path, SpeedProfile(unit="mps", base=base))
            rk4 = NominalFlow(path, SpeedProfile(unit="mps", base=base))
            rk4._rate = None  # the general RK4 of the same flow: the second code path
            assert fast._rate is not None
            for g0, c, dt in ((0.3, 0.01, 7.3), (-2.0, -0.02, 0.2), (5.0, 0.0, 60.0), (1.0, 0.5, 0.0)):
                assert fast.advance(g0, c, dt) == pytest.approx(rk4.advance(g0, c, dt), abs=1e-11)
            assert fast.u_r(1.234) == pytest.approx(rk4.u_r(1.234), rel=1e-14)
    # a speed that varies along the path, or a path whose |∂p/∂γ| varies, keeps the RK4
    assert NominalFlow(Circle((0.0, 0.0), 30.0),
                       SpeedProfile(unit="mps", base=1.0, amplitude=0.2, wavenumber=1.0))._rate is None
    wave = NominalFlow(Sinusoid(10.0, 0.1), SpeedProfile(unit="mps", base=1.0), rk4_step_s=0.01)
    assert wave._rate is None
    fine = NominalFlow(Sinusoid(10.0, 0.1), SpeedProfile(unit="mps", base=1.0), rk4_step_s=0.001)
    assert wave.advance(0.0, 0.0, 10.0) == pytest.approx(fine.advance(0.0, 0.0, 10.0), abs=1e-9)


def test_no_message_after_consensus_with_a_constant_speed_profile():
    speed = SpeedProfile(unit="gamma_rate", values=(0.02,))
    gamma0 = {"auv1": 0.0, "asc1": 0.3, "auv2": -0.2}
    eps = 0.01

    def go(cfg):
        return simulate(cfg, ids=IDS_3A, paths=circles_3a(), speed=speed, gamma0=gamma0, steps=15000)  # 3000 s

    # with a dead zone of ε/2 on ξ̂ (the recommended variant): silence for good once agreed
    run = go(CooperationConfig(enabled=True, epsilon=eps, deadband=eps / 2))
    t_last = max(t for t, _ in run.tx)
    assert 3 < len(run.tx) < 40 and t_last < 100.0
    late = [k for k, t in enumerate(run.t) if t > t_last]
    assert all(max(run.out[k][v].gap for v in IDS_3A) < eps for k in late)  # (5.9) never fires again
    tail = [k for k in late if run.t[k] > 1500.0]
    assert max(abs(run.out[k][v].u_c) for k in tail for v in IDS_3A) < 1e-12  # ũ_c → 0: γ̇_i → ū_r
    assert spread(run.gamma[-1].values()) < eps

    # the law without a dead zone: agreement too, but the held ũ_c^j(t_k) make the gaps creep, so a
    # few events recur at (at least) doubling intervals — messages fade out rather than stop
    run = go(CooperationConfig(enabled=True, epsilon=eps))
    assert spread(run.gamma[-1].values()) < eps
    after = [t for t, _ in run.tx if t > 100.0]
    assert len(after) <= 6
    gaps = np.diff([100.0, *after])
    assert np.all(gaps[1:] >= 1.5 * gaps[:-1])


ETC_EPSILONS = (0.001, 0.005, 0.01, 0.02)
PERIODS_S = (1.0, 2.0, 3.0, 4.0, 5.0, 10.0)


def lap_stats(run: Run, cfg: CooperationConfig) -> tuple[int, float, float]:
    """(broadcasts, final agreement, worst agreement over the last fifth of the lap)."""
    theta = [[g[v] - cfg.offset(v, g[v]) for v in IDS_3A] for g in run.gamma]
    last = 0.8 * run.t[-1]
    worst = max(spread(th) for t, th in zip(run.t, theta, strict=True) if t >= last)
    return len(run.tx), spread(theta[-1]), worst


def test_etc_needs_far_fewer_broadcasts_than_periodic_for_comparable_agreement(capsys):
    rows: dict[str, tuple[int, float, float, float]] = {}
    runs = [(f"event ε={e:g}", cfg_3a(mode=CoopMode.EVENT, epsilon=e)) for e in ETC_EPSILONS]
    runs += [(f"periodic {p:g} s", cfg_3a(mode=CoopMode.PERIODIC, period_s=p)) for p in PERIODS_S]
    runs.append(("continuous", cfg_3a(mode=CoopMode.CONTINUOUS)))
    for name, cfg in runs:
        r = run_3a_lap(cfg)
        rows[name] = (*lap_stats(r, cfg), r.t[-1])
    with capsys.disabled():
        print("\n3a virtual targets, one lap: broadcasts | agreement at the end | worst in the last fifth | lap [s]")
        for name, (n, end, worst, lap) in rows.items():
            print(f"  {name:<16} {n:>5d} | {end:.2e} | {worst:.2e} | {lap:.1f}")
    for eps in ETC_EPSILONS:
        n, end, worst, _ = rows[f"event ε={eps:g}"]
        # the sparsest periodic schedule that agrees at least as well over the last fifth of the lap
        match = max((p for p in PERIODS_S if rows[f"periodic {p:g} s"][2] <= worst), default=None)
        assert match is not None
        assert 3 * n < rows[f"periodic {match:g} s"][0], (eps, match)  # far fewer messages
        assert 20 <= n <= 120 and worst < 1.5 * eps  # 25–120 per lap, agreement ~1e-3 rad (decisions.md)
    assert rows["continuous"][0] > 3000  # a packet every 0.2 s from each of the three


# -- formation switch and speed bound -----------------------------------------------------------------
def test_formation_switch_happens_where_configured():
    run = run_3a_lap(cfg_3a(mode=CoopMode.EVENT))
    for v in IDS_3A:
        s = [o[v].offset for o in run.out]
        g = [gm[v] for gm in run.gamma]
        expect = [0.2 if (v == "asc1" or gi >= math.pi) else 0.0 for gi in g]
        assert s == expect
    for v in ("auv1", "auv2"):  # the outer targets switch exactly at the first step with γ_i ≥ π
        k = next(k for k, o in enumerate(run.out) if o[v].offset == 0.2)
        assert run.gamma[k][v] >= math.pi > run.gamma[k - 1][v]
    # a neighbour's offset is evaluated on its estimated γ: ξ̂ of the middle target uses s_j(γ̂_j)
    o = run.out[-1]["asc1"]
    theta_j = [o.estimates[j] - 0.2 for j in ("auv1", "auv2")]
    assert o.xi == pytest.approx(run.gamma[-1]["asc1"] - 0.2 - sum(theta_j) / 2, abs=1e-12)
    cfg = CooperationConfig(formation=(*FORMATION_3A, FormationPattern(5.0, {"auv1": 1.0, "asc1": 0, "auv2": 0})))
    assert [cfg.offset("auv1", g) for g in (-1.0, 0.0, 3.14, math.pi, 4.99, 5.0, 9.0)] == [0, 0, 0, 0.2, 0.2, 1, 1]


def test_correction_speed_bound_holds():
    run = run_3a_lap(cfg_3a(mode=CoopMode.EVENT))
    at_top = at_bottom = 0
    for outs, g in zip(run.out, run.gamma, strict=True):
        for v in IDS_3A:
            u_r = 0.020 if g[v] < math.pi else 0.033
            gamma_dot = u_r + outs[v].u_c
            assert RADII_3A[v] * gamma_dot <= U_MAX + 1e-12  # |∂p/∂γ| (ū_r + ũ_c) ≤ u_max
            assert gamma_dot >= -1e-15  # the target never runs backwards
            assert abs(outs[v].u_c) <= 0.5  # |ũ_c| ≤ K_ξ
            lo, hi = -u_r, U_MAX / RADII_3A[v] - u_r  # independent clip of the law
            assert outs[v].u_c == pytest.approx(min(max(outs[v].u_c_unbounded, lo), hi), abs=1e-15)
            at_top += RADII_3A[v] * gamma_dot > U_MAX - 1e-9
            at_bottom += gamma_dot < 1e-12
    assert at_top > 10 and at_bottom > 10  # both bounds were active (else the test shows nothing)
    # target_speed_max_mps and min_speed_ratio move the bounds
    c = Cooperation(
        cfg_3a(target_speed_max_mps=1.0, min_speed_ratio=0.5), vid="auv2", ids=IDS_3A,
        path=Circle((0.0, 0.0), 40.0), speed=SPEED_3A, u_max_mps=U_MAX,
    )  # fmt: skip
    assert c.u_c_bounds(1.0) == pytest.approx((-0.010, 1.0 / 40.0 - 0.020))


# -- robust exchange over a delayed channel ---------------------------------------------------------
def estimate_error(run: Run) -> float:
    """Mean |γ̂_j − γ_j| over steps, vehicles and neighbours (once every estimate exists)."""
    errs = [
        abs(run.out[k][i].estimates[j] - run.gamma[k][j])
        for k in range(len(run.t))
        for i in IDS_3A
        for j in run.coops[i].neighbours
        if not math.isnan(run.out[k][i].estimates[j])
    ]
    return float(np.mean(errs))


def test_delay_compensation_beats_the_plain_receiver():
    d = 2.0  # e.g. ~1.5 km of propagation + a few seconds of airtime at 80 bps
    plain = run_3a_lap(cfg_3a(mode=CoopMode.EVENT), delay_s=d)
    comp = run_3a_lap(cfg_3a(mode=CoopMode.EVENT, compensate_delay=True), delay_s=d)
    e_plain, e_comp = estimate_error(plain), estimate_error(comp)
    assert e_comp < 0.25 * e_plain
    assert e_plain > 0.5 * d * 0.020  # the plain receiver lags by ~d·γ̇ …
    # … so every target believes it leads, brakes, and the formation crawls (the thesis assumes no delay)
    assert plain.t[-1] > 1.5 * comp.t[-1]
    ages = [o["asc1"].ages["auv1"] for o in comp.out[20:]]
    assert min(ages) >= d - 1e-9  # the information used is at least d old


def test_stale_and_out_of_order_packets_are_discarded_with_discard_stale():
    speed = SpeedProfile(unit="gamma_rate", values=(0.02,))
    path = Circle((0.0, 0.0), 35.0)

    def pkt(seq, t_s, gamma, t_arr):
        return Delivered(packet=Packet(src="auv1", seq=seq, t_s=t_s, gamma=gamma, u_c=0.0), t_arrival_s=t_arr)

    for discard in (False, True):
        cfg = CooperationConfig(enabled=True, discard_stale=discard, compensate_delay=True)
        c = Cooperation(cfg, vid="asc1", ids=IDS_3A, path=path, speed=speed, u_max_mps=U_MAX)
        c.step(10.0, 0.2, [pkt(5, 9.0, 0.18, 9.5)])
        out = c.step(11.0, 0.22, [pkt(5, 9.0, 0.18, 10.5), pkt(3, 7.0, 0.10, 10.6)])  # a duplicate, then older
        if discard:
            assert out.estimates["auv1"] == pytest.approx(0.18 + 0.02 * 2.0)  # seq 5 kept
            assert out.ages["auv1"] == pytest.approx(2.0)
            assert (out.received, out.discarded) == (3, 2)
        else:  # the plain receiver files whatever comes last: it falls back to seq 3
            assert out.estimates["auv1"] == pytest.approx(0.10 + 0.02 * 4.0)
            assert out.ages["auv1"] == pytest.approx(4.0)
            assert (out.received, out.discarded) == (3, 0)
        assert math.isnan(out.estimates["auv2"]) and math.isnan(out.ages["auv2"])  # not heard from yet
        tel = out.telemetry()
        assert tel["coop_gamma_hat_auv1"] == out.estimates["auv1"] and tel["coop_discarded"] == out.discarded

    # a reordering channel over a whole lap: even packets take 1.0 s, odd ones 0.4 s, so every even
    # packet arrives after its odd successor; discard_stale drops exactly those, the plain one regresses
    def alternating(seq: int) -> float:
        return 1.0 if seq % 2 == 0 else 0.4

    for discard in (False, True):
        cfg = cfg_3a(mode=CoopMode.CONTINUOUS, discard_stale=discard, compensate_delay=True)
        run = run_3a_lap(cfg, delay_s=alternating)
        out = run.out[-1]["asc1"]
        t_k = [run.t[k] - run.out[k]["asc1"].ages["auv1"] for k in range(6, len(run.t))]
        if discard:
            assert out.discarded == pytest.approx(out.received / 2, abs=2)
            assert all(b >= a - 1e-9 for a, b in itertools.pairwise(t_k))  # never older info
        else:
            assert out.discarded == 0
            assert sum(b < a - 1e-9 for a, b in itertools.pairwise(t_k)) > 100  # regresses


def test_plain_receiver_anchors_at_arrival_and_the_compensated_one_at_the_time_stamp():
    speed = SpeedProfile(unit="gamma_rate", values=(0.02,))
    sent = Packet(src="auv1", seq=0, t_s=4.0, gamma=0.5, u_c=0.01)
    for compensate, anchor in ((False, 7.0), (True, 4.0)):
        c = Cooperation(
            CooperationConfig(enabled=True, compensate_delay=compensate), vid="asc1", ids=IDS_3A,
            path=Circle((0.0, 0.0), 35.0), speed=speed, u_max_mps=U_MAX,
        )  # fmt: skip
        out = c.step(8.0, 0.55, [Delivered(packet=sent, t_arrival_s=7.0)])
        assert out.estimates["auv1"] == pytest.approx(0.5 + (0.02 + 0.01) * (8.0 - anchor), abs=1e-15)  # (5.8)
        assert out.ages["auv1"] == pytest.approx(4.0)  # t − t_k either way
        ahead = c.forecast([0.0, 2.0])["auv1"]  # (5.15): the neighbour propagated over a horizon
        assert ahead == pytest.approx((out.estimates["auv1"], out.estimates["auv1"] + 0.03 * 2.0), abs=1e-15)
    # packets from the vehicle itself, from no neighbour, or with non-finite numbers are ignored
    c = Cooperation(
        CooperationConfig(enabled=True, edges=(("auv1", "asc1"), ("asc1", "auv2"))), vid="auv1", ids=IDS_3A,
        path=Circle((0.0, 0.0), 30.0), speed=speed, u_max_mps=U_MAX,
    )  # fmt: skip
    bad = [
        Packet(src="auv1", seq=0, t_s=1.0, gamma=0.1, u_c=0.0),
        Packet(src="auv2", seq=0, t_s=1.0, gamma=0.1, u_c=0.0),
        Packet(src="asc1", seq=0, t_s=1.0, gamma=math.nan, u_c=0.0),
    ]
    out = c.step(2.0, 0.1, [Delivered(packet=p, t_arrival_s=1.5) for p in bad])
    assert (out.received, out.ignored, out.u_c) == (3, 3, 0.0) and math.isnan(out.estimates["asc1"])
    assert c.neighbours == ("asc1",)


def test_max_silence_triggers_a_rebroadcast():
    speed = SpeedProfile(unit="gamma_rate", values=(0.02,))
    gamma0 = {"auv1": 0.0, "asc1": 0.0, "auv2": 0.0}  # agreed from the start: ETC alone stays silent
    base = CooperationConfig(enabled=True)
    quiet = simulate(base, ids=IDS_3A, paths=circles_3a(), speed=speed, gamma0=gamma0, steps=1000)
    assert len(quiet.tx) == 3  # the start broadcasts only
    run = simulate(
        replace(base, max_silence_s=30.0), ids=IDS_3A, paths=circles_3a(), speed=speed, gamma0=gamma0, steps=1000
    )
    for v in IDS_3A:
        times = [t for t, src in run.tx if src == v]
        assert times == pytest.approx([30.0 * m for m in range(7)], abs=1e-9)  # 0, 30, …, 180 s in 200 s
        reasons = [o[v].reason for o in run.out if o[v].reason]
        assert reasons == ["start"] + ["silence"] * 6


def test_deterministic_and_independent_of_packet_order():
    a = run_3a_lap(cfg_3a(mode=CoopMode.EVENT), delay_s=0.5)
    b = run_3a_lap(cfg_3a(mode=CoopMode.EVENT), delay_s=0.5, reverse_batches=True)
    assert a.tx == b.tx
    assert [o["auv2"].u_c for o in a.out] == [o["auv2"].u_c for o in b.out]


# -- speed assignments of either sign: ū_r < 0 runs the path in decreasing γ ------------------------
# 3a mirrored about the x axis (scenarios/3a-cw.toml): (x, y) → (x, −y) maps the circle's p(γ) onto
# p(−γ), so the mirrored mission has γ' = −γ, ū_r'(γ') = −ū_r(−γ'), s'_i(γ') = −s_i(−γ').
SPEED_3A_CW = SpeedProfile(unit="gamma_rate", breakpoints=(-math.pi,), values=(-0.033, -0.020))
FORMATION_3A_CW = (
    FormationPattern(from_gamma=-2.0 * math.pi, offsets={"auv1": -0.2, "asc1": -0.2, "auv2": -0.2}),
    FormationPattern(from_gamma=-math.pi, offsets={"auv1": 0.0, "asc1": -0.2, "auv2": 0.0}),
)


def run_3a_cw_lap(cfg: CooperationConfig, **kw) -> Run:
    """One clockwise lap: until the middle vehicle's γ reaches −2π (at most 400 s: frozen targets)."""
    return simulate(
        replace(cfg, formation=FORMATION_3A_CW), ids=IDS_3A, paths=circles_3a(), speed=SPEED_3A_CW,
        gamma0=dict.fromkeys(IDS_3A, 0.0), until_gamma_below=("asc1", -2.0 * math.pi), steps=2000, **kw,
    )  # fmt: skip


@pytest.mark.parametrize("mode", [CoopMode.EVENT, CoopMode.CONTINUOUS])
def test_decreasing_gamma_mirrors_increasing_gamma(mode):
    """The trajectory of γ with ū_r < 0 is the mirror image (γ → −γ) of the one with ū_r > 0 on the
    mirrored path, step by step: the law, the bounds, the estimates and the events."""
    cfg = cfg_3a(mode=mode, deadband=0.005, compensate_delay=True)
    ccw = run_3a_lap(cfg, delay_s=0.6)
    cw = run_3a_cw_lap(cfg, delay_s=0.6)
    assert len(cw.t) == len(ccw.t) > 500  # the lap takes as long
    assert cw.tx == ccw.tx  # the same broadcasts at the same times
    for g_ccw, g_cw, o_ccw, o_cw in zip(ccw.gamma, cw.gamma, ccw.out, cw.out, strict=True):
        for v in IDS_3A:
            assert g_cw[v] == pytest.approx(-g_ccw[v], abs=1e-12)
            assert o_cw[v].u_c == pytest.approx(-o_ccw[v].u_c, abs=1e-12)
            assert o_cw[v].xi == pytest.approx(-o_ccw[v].xi, abs=1e-12)
            assert o_cw[v].offset == pytest.approx(-o_ccw[v].offset, abs=1e-12)
    # and it reaches agreement on γ − s (the consensus works in decreasing γ)
    final = cw.out[-1]
    assert spread(cw.gamma[-1][v] - final[v].offset for v in IDS_3A) < 2 * cfg.epsilon


def test_correction_speed_bound_holds_in_decreasing_gamma():
    """|∂p/∂γ|·|ū_r + ũ_c| ≤ u_max and the target never reverses (γ̇ ≤ 0), both bounds active."""
    run = run_3a_cw_lap(cfg_3a(mode=CoopMode.EVENT))
    at_top = at_bottom = 0
    for outs, g in zip(run.out, run.gamma, strict=True):
        for v in IDS_3A:
            u_r = -0.020 if g[v] >= -math.pi else -0.033
            gamma_dot = u_r + outs[v].u_c
            assert RADII_3A[v] * abs(gamma_dot) <= U_MAX + 1e-12
            assert gamma_dot <= 1e-15  # never reversed: γ only decreases
            lo, hi = -U_MAX / RADII_3A[v] - u_r, -u_r  # independent clip of the law
            assert outs[v].u_c == pytest.approx(min(max(outs[v].u_c_unbounded, lo), hi), abs=1e-15)
            at_top += RADII_3A[v] * abs(gamma_dot) > U_MAX - 1e-9
            at_bottom += abs(gamma_dot) < 1e-12
    assert at_top > 10 and at_bottom > 10
    # the lap was completed (γ is recorded before the step that crosses −2π): the targets never froze
    assert run.gamma[-1]["asc1"] < -2.0 * math.pi + 0.033 * STEP_S
    assert run.t[-1] < 1.2 * (math.pi / 0.020 + math.pi / 0.033)
    # min_speed_ratio and target_speed_max_mps bound the magnitude: 0.5·0.020 ≤ |γ̇| ≤ 1.0/40
    c = Cooperation(
        cfg_3a(target_speed_max_mps=1.0, min_speed_ratio=0.5), vid="auv2", ids=IDS_3A,
        path=Circle((0.0, 0.0), 40.0), speed=SpeedProfile(unit="gamma_rate", values=(-0.020,)), u_max_mps=U_MAX,
    )  # fmt: skip
    assert c.u_c_bounds(-1.0) == pytest.approx((-1.0 / 40.0 + 0.020, 0.010))


@pytest.mark.parametrize("ratio", [0.0, 0.3, 1.0])
def test_gamma_rate_bounds_are_mirror_symmetric_and_keep_the_direction(ratio):
    rng = np.random.default_rng(7)
    for u_r, norm, u_max in zip(rng.uniform(-0.2, 0.2, 200), rng.uniform(0.5, 50.0, 200), rng.uniform(0.1, 2.0, 200),
                                strict=True):
        lo, hi = gamma_rate_bounds(u_r, norm, u_max, ratio)
        assert lo <= hi
        m_lo, m_hi = gamma_rate_bounds(-u_r, norm, u_max, ratio)
        assert (m_lo, m_hi) == pytest.approx((-hi, -lo), abs=1e-15)
        sigma = math.copysign(1.0, u_r)
        for u_c in (lo, hi):  # the extremes of γ̇ = ū_r + ũ_c
            gd = u_r + u_c
            if abs(u_r) * norm <= u_max:  # ū_r reachable: both bounds hold
                assert sigma * gd >= ratio * abs(u_r) - 1e-15
            assert abs(gd) * norm <= u_max + 1e-12
            assert sigma * gd >= -1e-15  # never reversed
    assert gamma_rate_bounds(0.0, 10.0, 1.0, 0.5) == (-0.1, 0.1)  # no direction to keep at ū_r = 0


def test_a_path_speed_profile_in_decreasing_gamma_is_followed():
    """A negative path speed (``mps`` < 0: γ decreasing at 1 m/s on a line) through the RK4 flow:
    two targets agree and run backwards along the line at |∂p/∂γ| |γ̇| ≤ u_max."""
    speed = SpeedProfile(unit="mps", base=-1.0)
    line = Line((0.0, 0.0), (0.6, 0.8))  # |∂p/∂γ| = 1
    ids = ["a", "b"]
    cfg = CooperationConfig(enabled=True, mode=CoopMode.EVENT, epsilon=0.05)
    coops = {v: Cooperation(cfg, vid=v, ids=ids, path=line, speed=speed, u_max_mps=1.5) for v in ids}
    flow = NominalFlow(line, speed)
    gamma = {"a": 0.0, "b": -3.0}
    inbox: dict[str, list] = {v: [] for v in ids}
    for k in range(600):
        t = k * STEP_S
        outs = {v: coops[v].step(t, gamma[v], inbox[v]) for v in ids}
        inbox = {v: [] for v in ids}
        for v in ids:
            b = outs[v].broadcast
            if b is not None:
                w = "b" if v == "a" else "a"
                inbox[w].append(Delivered(packet=Packet(src=v, seq=int(b["seq"]), t_s=t, gamma=b["gamma"],
                                                        u_c=b["u_c"]), t_arrival_s=t))
            gd = -1.0 + outs[v].u_c
            assert -1.5 - 1e-12 <= gd <= 1e-15
            gamma[v] = flow.advance(gamma[v], outs[v].u_c, STEP_S)
    assert abs(gamma["a"] - gamma["b"]) < 2 * cfg.epsilon
    assert gamma["a"] < -0.8 * 600 * STEP_S  # moved on, in decreasing γ


def test_bundled_3a_cw_is_3a_mirrored():
    """scenarios/3a-cw.toml is 3a under (x, y, ψ) → (x, −y, −ψ): ū_r'(γ) = −ū_r(−γ), s'_i(γ) = −s_i(−γ)."""
    from fleet.scenario.config import load_scenario

    ccw, cw = load_scenario("3a"), load_scenario("3a-cw")
    probe = [g for g in np.linspace(-9.0, 9.0, 181) if abs(abs(g) - math.pi) > 1e-6]  # off the breakpoints
    for a, b in zip(ccw.vehicles, cw.vehicles, strict=True):
        assert (a.id, a.model, a.controller, a.gamma0) == (b.id, b.model, b.controller, b.gamma0)
        assert (b.start[0], b.start[1], b.start[2]) == pytest.approx((a.start[0], -a.start[1], -a.start[2]))
        pa, pb = a.path.build(), b.path.build()
        sa, sb = a.speed.build(), b.speed.build()
        for g in probe:
            xa, ya = pa.p(-g)
            xb, yb = pb.p(g)
            assert (float(xb), float(yb)) == pytest.approx((float(xa), -float(ya)), abs=1e-12)
            assert float(sb.gamma_dot(pb, g)) == pytest.approx(-float(sa.gamma_dot(pa, -g)))
            assert cw.cooperation.offset(b.id, g) == pytest.approx(-ccw.cooperation.offset(a.id, -g))
    same = ("enabled", "mode", "k_xi", "epsilon", "deadband", "edges")
    assert [getattr(cw.cooperation, k) for k in same] == [getattr(ccw.cooperation, k) for k in same]
    assert (cw.time, cw.scenario.duration_s) == (ccw.time, ccw.scenario.duration_s)
