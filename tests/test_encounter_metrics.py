"""The [collision] metrics and the separation verdict (fleet/run/metrics.py) on rows built by hand:
closest approaches against a brute-force search, the verdict's lines (pair, time, distance, contact),
the fallbacks by kind, the lag behind the target, the merged deadlock events."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.model.paths import Line, SpeedProfile
from fleet.run.metrics import (
    deadlock_events,
    encounter_metrics,
    encounter_report,
    pair_separations,
    separation_verdict,
)

LINE = Line(origin=(0.0, 0.0), direction=(1.0, 0.0))
ONE_MPS = SpeedProfile(unit="mps", base=1.0)


def rows_of(xy: np.ndarray, ts: float = 0.2, **cols) -> list[dict]:
    out = []
    for k, (x, y) in enumerate(xy):
        row = {"t": k * ts, "k": 4 * k, "x": float(x), "y": float(y)}
        row.update({c: float(v[k]) for c, v in cols.items() if not math.isnan(v[k])})
        out.append(row)
    return out


def test_pair_separations_are_the_brute_force_minima():
    rng = np.random.default_rng(3)
    tracks = {v: np.cumsum(rng.normal(0, 0.3, (60, 2)), axis=0) + rng.uniform(-5, 5, 2) for v in ("a", "b", "c")}
    rows = {v: rows_of(xy) for v, xy in tracks.items()}
    del rows["c"][10]  # a missing row: the pair's minimum over the ticks both have
    got = {tuple(p["pair"]): p for p in pair_separations(rows)}
    assert list(got) == [("a", "b"), ("a", "c"), ("b", "c")]
    for (a, b), p in got.items():
        ks = sorted({r["k"] for r in rows[a]} & {r["k"] for r in rows[b]})
        pa = {r["k"]: (r["x"], r["y"], r["t"]) for r in rows[a]}
        pb = {r["k"]: (r["x"], r["y"]) for r in rows[b]}
        d, t = min((math.dist(pa[k][:2], pb[k]), pa[k][2]) for k in ks)
        assert p["min_m"] == pytest.approx(d, abs=1e-12) and p["t_s"] == pytest.approx(t)


def test_the_separation_verdict_names_pair_time_distance_and_contacts():
    pairs = [{"pair": ["asc1", "asc2"], "min_m": 1.95, "t_s": 3.0},  # within the 0.1 m tolerance: fine
             {"pair": ["asc1", "auv3"], "min_m": 1.5, "t_s": 12.4},
             {"pair": ["asc2", "auv3"], "min_m": 0.8, "t_s": 20.0}]
    lines = separation_verdict(pairs, min_separation_m=2.0, hull_radii_m={"asc1": 0.5, "asc2": 0.5, "auv3": 0.5})
    assert lines == [
        "asc1 and auv3 1.5 m apart at t = 12.4 s, closer than min_separation_m − 0.1 m = 1.9 m",
        "contact: asc2 and auv3 0.8 m apart (hulls 1 m) at t = 20 s, closer than min_separation_m − 0.1 m = 1.9 m",
    ]


def test_encounter_metrics_count_fallbacks_and_the_lag():
    n = 50
    t = 0.2 * np.arange(n)
    gamma = t.copy()  # the target at 1 m/s along the x axis
    # the vehicle on the line, lagging 0 s, then (encounter from step 10) up to 3 s behind, then catching up
    lag = np.where(t < 2.0, 0.0, np.minimum(t - 2.0, 3.0) - np.maximum(t - 7.0, 0.0))
    lag = np.maximum(lag, 0.0)
    x = gamma - lag
    role = np.where((t >= 2.0) & (t < 6.0), 1.0, 0.0)
    kind = np.zeros(n)
    kind[[3, 12, 13, 14]] = (1, 2, 3, 1)  # an FLC fallback before the encounter, one inside it
    brk = np.zeros(n)
    brk[20] = 1.0
    rows = rows_of(np.c_[x, np.zeros(n)], gamma=gamma, role_b=role, fallback_kind=kind, deadlock_break=brk)
    m = encounter_metrics(rows, path=LINE, speed=ONE_MPS)
    assert m["fallbacks_flc"] == 2 and m["fallbacks_plan"] == 1 and m["fallbacks_brake"] == 1
    assert m["fallbacks_flc_in_encounter"] == 1 and m["encounter_steps"] == 20 and m["deadlock_breaks"] == 1
    assert m["encounter_time_lost_s"] == pytest.approx(3.0)
    quiet = encounter_metrics(rows_of(np.c_[gamma, np.zeros(n)], gamma=gamma, role_b=np.zeros(n)), path=LINE,
                              speed=ONE_MPS)
    assert quiet["encounter_time_lost_s"] == 0.0 and quiet["encounter_steps"] == 0


def test_deadlock_events_merge_the_members_breaks():
    n = 100
    def brk(*steps):
        b = np.zeros(n)
        b[list(steps)] = 1.0
        return b
    rows = {"a": rows_of(np.zeros((n, 2)), deadlock_break=brk(20, 60)),
            "b": rows_of(np.zeros((n, 2)), deadlock_break=brk(20)),
            "c": rows_of(np.zeros((n, 2)), deadlock_break=brk(23, 90))}
    assert deadlock_events(rows) == [{"t_s": 4.0, "vehicles": ["a", "b", "c"]}, {"t_s": 12.0, "vehicles": ["a"]},
                                     {"t_s": 18.0, "vehicles": ["c"]}]


def test_the_report_composes_them():
    n = 20
    a = rows_of(np.c_[np.arange(n) * 0.2, np.zeros(n)], gamma=np.arange(n) * 0.2, role_b=np.zeros(n),
                fallback_kind=np.zeros(n), deadlock_break=np.zeros(n))
    b = rows_of(np.c_[np.arange(n) * 0.2, np.full(n, 1.2)], gamma=np.arange(n) * 0.2, role_a=np.zeros(n),
                fallback_kind=np.zeros(n), deadlock_break=np.zeros(n))
    run, per, failures = encounter_report({"a": a, "b": b}, min_separation_m=2.0, hull_radii_m={"a": 0.5, "b": 0.5},
                                          profiles={"a": (LINE, ONE_MPS), "b": (LINE, ONE_MPS)})
    assert run["pair_separations"] == [{"pair": ["a", "b"], "min_m": pytest.approx(1.2), "t_s": 0.0}]
    assert run["deadlock_breaks"] == 0 and set(per) == {"a", "b"}
    assert failures == ["a and b 1.2 m apart at t = 0 s, closer than min_separation_m − 0.1 m = 1.9 m"]


def test_the_viewer_labels_each_vehicles_roles_and_clears_them(tmp_path):
    """run.rrd (fleet/run/rrlog.py): world/roles/<vid> at the estimate while a role is held, labelled with
    every role towards every neighbour, orange while keeping clear; a Clear at the step it holds none."""
    from rerun.chunk import RrdReader

    from fleet.bus.messages import Telemetry
    from fleet.run.rrlog import KEEP_CLEAR_RGB, RunLog
    from fleet.scenario.config import load_scenario

    sc = load_scenario("6d")
    rrd = tmp_path / "run.rrd"
    log = RunLog(sc, run_id="roles", path=rrd)
    for k in range(0, 40, 4):
        held = k < 20
        vals = {"x_hat": 1.0 + k, "y_hat": 2.0, "x_ref": 0.0, "y_ref": 0.0, "role_asc2": 1.0 * held,
                "role_asc3": 3.0 * held, "role_asc4": 2.0 * held}
        log.telemetry(Telemetry(k=k, vid="asc1", values=vals), sc.time.tick_s)
    log.close()
    labels, positions, colours, clears = [], [], [], 0
    for ch in RrdReader(rrd).store().stream():
        if ch.entity_path.lstrip("/") != "world/roles/asc1":
            continue
        b = ch.to_record_batch()
        if "Clear:is_recursive" in b.schema.names:
            clears += ch.num_rows
            continue
        labels += [x[0] for x in b.column("Points2D:labels").to_pylist()]
        positions += [x[0] for x in b.column("Points2D:positions").to_pylist()]
        colours += [x[0] for x in b.column("Points2D:colors").to_pylist()]
    assert labels == ["asc1: give way asc2 · head-on asc3 · stand on asc4"] * 5
    assert [p[0] for p in positions] == [1.0, 5.0, 9.0, 13.0, 17.0] and clears == 1
    r, g, b_ = KEEP_CLEAR_RGB
    assert all(c == (r << 24) | (g << 16) | (b_ << 8) | 0xFF for c in colours)
