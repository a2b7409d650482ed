"""fleet/bus/session.py TickTrace (the lockstep's timestamps for bench/bench_lockstep.py --decompose):
off by default, and what it writes is what bench_lockstep reads back."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

from fleet.bus.session import TickTrace

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_lockstep.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_lockstep", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_without_the_variable_nothing_is_kept_or_written(monkeypatch, tmp_path):
    monkeypatch.delenv("CPF_TICK_TRACE", raising=False)
    tr = TickTrace()
    tr.mark("world_top", 0)
    tr.save("world")
    assert tr.rows == [] and list(tmp_path.iterdir()) == []


def test_the_events_come_back_as_marked_first_of_a_tick_kept(monkeypatch, tmp_path):
    monkeypatch.setenv("CPF_TICK_TRACE", str(tmp_path))
    tr = TickTrace()
    tr.mark("meas_in", 3, 1.25)
    tr.mark("meas_in", 3, 9.0)  # a second at the same tick (another vehicle's): the first is the one read
    tr.mark("cmd_put", 4, 0.1 + 0.2)  # repr round-trips every bit
    tr.save("vehicle-a")
    got = _bench().read_trace(tmp_path / "vehicle-a.csv")
    assert got == {("meas_in", 3): 1.25, ("cmd_put", 4): 0.1 + 0.2}


def test_the_segments_other_than_the_puts_chain_into_exactly_one_tick():
    """Each segment starts where the one before ends, from world_top(k) to world_top(k + 1): their
    medians add up to about the tick, nothing counted twice or left out (the put() spans overlap
    their transits and are shown beside them)."""
    chain = [s for s in _bench().SEGMENTS if not s[2].endswith("_done")]
    assert chain[0][1] == "world_top" and chain[-1][2:] == ("world_top", 1)
    assert all(dk == 0 for *_, dk in chain[:-1])
    assert all(a[2] == b[1] for a, b in itertools.pairwise(chain))
