"""fleet/run/trace.py's Spill and SpilledRows: what is appended is read back exactly (NaN, inf, −0.0),
whether it is still in memory or already in the file, and reads between appends see every record."""

from __future__ import annotations

import math
import random

import numpy as np

from fleet.run.trace import Spill, SpilledRows


def test_records_come_back_exactly_across_the_pending_buffer():
    rng = random.Random(3)
    width = 3
    spill = Spill(width)
    rows: list[tuple[float, ...]] = []
    n = 3 * Spill.PENDING_VALUES // width + 7  # the buffer drained three times, then part-filled
    for i in range(n):
        row = tuple(rng.choice([rng.uniform(-1e6, 1e6), math.nan, math.inf, -math.inf, -0.0, 5e-324])
                    for _ in range(width))
        rows.append(row)
        spill.append(row)
        if i in (0, 170, Spill.PENDING_VALUES // width, n - 1):  # reads mid-stream, then more appends
            got = spill.load()
            assert got.shape == (i + 1, width)
            assert got.tobytes() == np.array(rows, dtype=np.float64).tobytes()
            assert spill.record(i).tobytes() == np.array(row, dtype=np.float64).tobytes()
            assert spill.load(pick=[2, 0], block_rows=64).tobytes() == np.array(rows)[:, [2, 0]].tobytes()
    assert spill.n == n
    spill.close()


def test_flags_and_rows():
    rows = SpilledRows(("t", "x", "gamma"))
    src = [{"t": 0.05 * i, "x": float(i)} if i % 3 else {"t": 0.05 * i, "gamma": -float(i)} for i in range(700)]
    for r in src:
        rows.append(r)
    rows.load()
    for i in (0, 1, 2, 699):
        for c in ("t", "x", "gamma"):
            assert (c in rows[i]) == (c in src[i])
            if c in src[i]:
                assert rows[i][c] == src[i][c]
