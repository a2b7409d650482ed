"""Columns of the run's CSV files and their formatting (docs/outputs.md documents each one).

``trace.csv`` holds one row per vehicle per outer-loop step, ordered by (tick, scenario vehicle
order), every value a deterministic function of scenario and seed, so two runs give byte-identical
files. Wall-clock measurements (any telemetry key ending in ``_ms``) and the benchmark's shadow-solver
results (``shadow_*``) go to ``timing.csv`` instead: they differ between runs by nature.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

# (column, unit/meaning) — the order is the file's.
TRACE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t", "s, simulation time k·tick_s"),
    ("k", "tick"),
    ("vehicle", "vehicle id"),
    ("x", "m, true position in {I}"),
    ("y", "m, true position in {I}"),
    ("psi", "rad, true heading (continuous, not wrapped)"),
    ("u", "m/s, true surge speed over ground, {B}"),
    ("v", "m/s, true sway speed over ground, {B}"),
    ("r", "rad/s, true yaw rate"),
    ("gamma", "path parameter of the virtual target"),
    ("x_ref", "m, p_ref(γ) x"),
    ("y_ref", "m, p_ref(γ) y"),
    ("u_d", "m/s, outer-loop surge command"),
    ("r_d", "rad/s, outer-loop yaw-rate command"),
    ("tau_u", "N, inner-loop surge force command at this tick"),
    ("tau_r", "N m, inner-loop yaw moment command at this tick"),
    ("tau_u_applied", "N, actuator surge force at t (after slew limit and saturation)"),
    ("tau_r_applied", "N m, actuator yaw moment at t"),
    ("e_pos", "m, |p − p_ref(γ)| position error norm"),
    ("cross_track", "m, distance from p to the path curve"),
    ("clearance", "m, distance to the nearest obstacle boundary (empty without obstacles)"),
    ("gamma_dot", "γ-units/s, u_ref(γ) + ũ_c"),
    ("u_c", "γ-units/s, cooperative correction ũ_c"),
    ("x_meas", "m, measured x"),
    ("y_meas", "m, measured y"),
    ("psi_meas", "rad, measured heading (wrapped)"),
    ("u_meas", "m/s, measured surge speed relative to water"),
    ("r_meas", "rad/s, measured yaw rate"),
    ("x_hat", "m, estimate used by the outer loop"),
    ("y_hat", "m, estimate used by the outer loop"),
    ("psi_hat", "rad, estimate used by the outer loop"),
    ("u_hat", "m/s, estimated surge speed (MHE)"),
    ("r_hat", "rad/s, estimated yaw rate (MHE)"),
    ("v_hat", "m/s, estimated relative sway v̂_r used by the outer loop (empty where none exists)"),
    ("cx_hat", "m/s, estimated current x (observer)"),
    ("cy_hat", "m/s, estimated current y (observer)"),
    ("lyapunov", "m², V = ½|e − δ_vec|²"),
    ("vdot", "m²/s, V̇ of the applied control"),
    ("vdot_bound", "m²/s, the bound the outer loop enforced (docs/model.md#contractive-constraint)"),
    ("vdot_ref", "m²/s, the FLC bound −εᵀK_k tanh ε (4.21)"),
    ("saturated", "1 if the unsaturated reference law ū_d lies outside U"),
    ("u_bar", "m/s, unsaturated reference law surge"),
    ("r_bar", "rad/s, unsaturated reference law yaw rate"),
    ("slack", "contractive-constraint slack s (0 unless the hard constraint was infeasible)"),
    ("solver_status", "0 success; see docs/outputs.md"),
    ("iterations", "solver iterations"),
    ("fallback", "1 if the saturated FLC law was applied instead of the OCP solution"),
    ("v_gamma", "γ-units/s, virtual-target speed correction (lmpc-vt)"),
    ("gamma_offset", "formation offset s_i(γ)"),
    ("lost", "1 if the vehicle is lost: no command from it, the world holds its plant at zero thrust; else 0"),
)
TRACE_NAMES = tuple(name for name, _ in TRACE_COLUMNS)

# cooperative runs add, per neighbour j, the vehicle's estimate γ̂_j (5.8) and the age of the
# information behind it, plus ξ̂_i and a broadcast flag
COOP_COLUMNS: tuple[tuple[str, str], ...] = (
    ("xi", "γ-units, ξ̂_i = (γ_i − s_i) − mean_j (γ̂_j − s_j)"),
    ("broadcast", "1 if the vehicle broadcast its information pack at this step"),
)


def trace_names(vehicle_ids: tuple[str, ...], cooperative: bool) -> tuple[str, ...]:
    """The trace.csv header of a run (fixed by the scenario, so every row has the same columns)."""
    if not cooperative:
        return TRACE_NAMES
    per = tuple(f"{stem}_{j}" for j in vehicle_ids for stem in ("gamma_hat", "info_age"))
    return TRACE_NAMES + tuple(n for n, _ in COOP_COLUMNS) + per

TIMING_COLUMNS: tuple[str, ...] = ("t", "k", "vehicle", "key", "value")  # long format, one row per timer

EVENT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_sent", "s, time the packet entered the sender's modem"),
    ("t_delivered", "s, arrival time at the receiver (empty unless delivered)"),
    ("src", "sender id"),
    ("dst", "receiver id"),
    ("seq", "sender's sequence number"),
    ("fate", "delivered | lost | collision | half_duplex | out_of_range | outage | too_large | in_flight"),
    ("delay_s", "s, t_delivered − t_sent (empty unless delivered)"),
    ("detail", "free text (e.g. the SNR of a link-budget loss)"),
    ("kind", "gamma (a γ packet of the cooperation) | trajectory (a predicted-trajectory packet, [collision])"),
)
EVENT_NAMES = tuple(name for name, _ in EVENT_COLUMNS)


def fmt(value: object) -> str:
    """Deterministic CSV text: shortest round-trip repr for floats, empty for None."""
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(value)


# -- bounded memory: what the recorder keeps of a run is on disk, not in lists (docs/outputs.md) --
# the trace columns the end-of-run metrics read (fleet/run/metrics.py, RunRecorder.finalize), plus
# every neighbour's info_age_<j>; the recorder spills these per row and reads them back at the end
METRIC_COLUMNS: tuple[str, ...] = (
    "t", "k", "x", "y", "psi", "gamma", "e_pos", "cross_track", "clearance", "saturated", "vdot", "vdot_bound",
    "vdot_ref", "slack", "u_d", "r_d", "x_hat", "y_hat", "psi_hat", "x_meas", "y_meas", "psi_meas", "cx_hat",
    "cy_hat", "gamma_offset",
)  # fmt: skip


class Spill:
    """Fixed-width records (float64, or uint8 flags), appended to an anonymous temporary file (gone
    when closed or when the process dies) and read back whole as an (n, width) array. Python floats
    round-trip exactly (NaN and inf included), so what is computed from them equals what lists gave."""

    PENDING_VALUES = 512  # values held in memory before they go to the file (4 KB of float64)

    def __init__(self, width: int, typecode: str = "d") -> None:
        import array
        import tempfile

        self.width, self.n, self.typecode = width, 0, typecode
        self._f = tempfile.TemporaryFile(prefix="fleet-spill-")  # noqa: SIM115 (closed by close())
        self._pending = array.array(typecode)

    def append(self, values) -> None:
        pending = self._pending
        pending.extend(values)
        self.n += 1
        if len(pending) >= self.PENDING_VALUES:
            self._drain()

    def _drain(self) -> None:
        self._pending.tofile(self._f)
        del self._pending[:]

    def load(self, pick: list[int] | None = None, block_rows: int = 1024):
        """The records as an (n, width) array, or only the fields ``pick`` as (n, len(pick)), read
        ``block_rows`` records at a time (what is read beyond the result is one block)."""
        import numpy as np

        dtype = np.float64 if self.typecode == "d" else np.uint8
        self._drain()
        self._f.flush()
        self._f.seek(0)
        if pick is None:
            data = np.fromfile(self._f, dtype=dtype, count=self.n * self.width).reshape(self.n, self.width)
        else:
            data = np.empty((self.n, len(pick)), dtype=dtype)
            block = np.empty((block_rows, self.width), dtype=dtype)
            for i in range(0, self.n, block_rows):
                m = min(block_rows, self.n - i)
                self._f.readinto(memoryview(block[:m]).cast("B"))
                data[i:i + m] = block[:m, pick]
        self._f.seek(0, 2)
        return data

    def record(self, i: int):
        """Record ``i`` alone, as a (width,) array."""
        import numpy as np

        dtype = np.dtype(np.float64 if self.typecode == "d" else np.uint8)
        self._drain()
        self._f.flush()
        self._f.seek(i * self.width * dtype.itemsize)
        data = np.fromfile(self._f, dtype=dtype, count=self.width)
        self._f.seek(0, 2)
        return data

    def close(self) -> None:
        self._f.close()


class SpilledRows:
    """A vehicle's trace rows as the metrics read them — a sequence of read-only mappings with a key
    where the row has a value — backed by two :class:`Spill` files instead of one dict per row (a
    dict of ~50 floats is ~3.6 KB; a spilled row is 9 bytes per metric column, on disk).

    ``load(columns)`` reads the spill back, keeping only ``columns``; rows are then views on that
    array: ``rows[i]["x"]`` is the very float that was appended (``k`` an int, as written).
    ``load(lazy=True)`` reads nothing at once: each column is read from the spill when asked for,
    so what is in memory is what the metric computed from the rows holds."""

    def __init__(self, columns: tuple[str, ...]) -> None:
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self._values = Spill(len(columns))
        self._present = Spill(len(columns), "B")  # 1 where the row has the key
        self._vals = None
        self._has = None
        self._pos: dict[str, int] = {}  # loaded column → its index in _vals (lazy: in the spill's record)
        self._lazy = False

    def append(self, row: dict) -> None:
        self._values.append([float(row[c]) if c in row else 0.0 for c in self.columns])
        self._present.append([c in row for c in self.columns])

    def load(self, columns: tuple[str, ...] | None = None, *, lazy: bool = False) -> SpilledRows:
        """Read the rows back with only ``columns`` (default: all), or (``lazy``) make them readable
        one column at a time from the spill; returns self."""
        cols = tuple(c for c in (columns or self.columns) if c in self.index)
        self._vals = self._has = None  # what was loaded before goes first
        self._lazy = lazy
        if lazy:
            self._pos = {c: self.index[c] for c in cols}
            return self
        pick = None if cols == self.columns else [self.index[c] for c in cols]
        self._vals, self._has = self._values.load(pick), self._present.load(pick).view(bool)
        self._pos = {c: j for j, c in enumerate(cols)}
        return self

    def column(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """One loaded column: its values (n,), NaN where a row lacks the key, and where it has it (n,)."""
        import numpy as np

        j = self._pos.get(key)
        if j is None:
            return np.full(len(self), np.nan), np.zeros(len(self), dtype=bool)
        if self._lazy:
            has = self._present.load([j])[:, 0].view(bool)
            return np.where(has, self._values.load([j])[:, 0], np.nan), has
        has = self._has[:, j]
        return np.where(has, self._vals[:, j], np.nan), has

    def _row(self, i: int):
        """(values, presence) of row ``i``, indexed by ``_pos``."""
        if self._lazy:
            return self._values.record(i), self._present.record(i).view(bool)
        return self._vals[i], self._has[i]

    def unload(self) -> None:
        self._vals = self._has = None
        self._pos = {}
        self._lazy = False

    def close(self) -> None:
        self.unload()
        self._values.close()
        self._present.close()

    def __len__(self) -> int:
        return self._values.n

    def __getitem__(self, i: int) -> _SpilledRow:
        n = self._values.n
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(i)
        return _SpilledRow(self, i)

    def __iter__(self):
        return (_SpilledRow(self, i) for i in range(self._values.n))

    def __reversed__(self):
        return (_SpilledRow(self, i) for i in range(self._values.n - 1, -1, -1))

    def __bool__(self) -> bool:
        return self._values.n > 0


class _SpilledRow:
    """One row of :class:`SpilledRows` as a read-only mapping."""

    __slots__ = ("_i", "_rows")

    def __init__(self, rows: SpilledRows, i: int) -> None:
        self._rows, self._i = rows, i

    def _col(self, key: object) -> int | None:
        j = self._rows._pos.get(key)
        return j if j is not None and self._rows._row(self._i)[1][j] else None

    def __contains__(self, key: object) -> bool:
        return self._col(key) is not None

    def __getitem__(self, key: str) -> float | int:
        j = self._col(key)
        if j is None:
            raise KeyError(key)
        v = float(self._rows._row(self._i)[0][j])
        return int(v) if key == "k" else v

    def get(self, key: str, default=None):
        return self[key] if self._col(key) is not None else default

    def __iter__(self):
        has = self._rows._row(self._i)[1]
        return (c for c, j in self._rows._pos.items() if has[j])

    def keys(self):
        return list(iter(self))

    def items(self):
        return [(c, self[c]) for c in self]

    def __len__(self) -> int:
        return sum(1 for _ in self)
