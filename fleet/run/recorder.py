"""Recorder process: hears everything of a run and writes the run folder (docs/outputs.md).

``python -m fleet.run.recorder --run-id ID --scenario FILE --out DIR [--connect …]``

Where it sits: :class:`RecorderNode` is the process (a :class:`fleet.bus.node.Node`: session,
mailbox, loop, end), :class:`RunRecorder` its pure part (messages in, files out; no Zenoh).

It joins the world's Truth(k) with each vehicle's Telemetry(k) into ``trace.csv`` rows, written
in (tick, vehicle) order as soon as a tick is complete, ``timing.csv`` for wall-clock columns,
``events.csv`` for packet fates, ``run.rrd`` (rerun) and, at the end, ``metrics.json``. Files are
flushed every second and on every exit path (done, abort, lost world, SIGINT/SIGTERM), so what
happened is on disk whatever ends the run. The files are written in whole rows only
(``fleet.run.storage.RowFile``): a row is in the file or not, a full disk stops the run with the
file named (exit code ``STORAGE_EXIT_CODE``, status ``failed``, reason ``recorder: No space left on
device (RUN/trace.csv)``) and keeps every complete row, and metrics.json (``files``) says how many
rows each file holds, so a reader can tell a complete file from one cut short. It acknowledges the
world's Truth every quarter of the world's window (``Ack``: the world runs at most
``fleet.bus.node.ack_window`` ticks ahead of it). It ends after every process's Finished message
(with its sent counters) has arrived, or after a grace period.

Its memory does not grow with the run's duration: what the end-of-run metrics need of every row
(the metric columns, the timers, the packet fates, the per-tick formation quantities) is spilled to
anonymous temporary files (``fleet.run.trace.Spill``) and read back, one vehicle at a time, by
``finalize`` — the same floats in the same order, so metrics.json is what lists in memory gave.

A lost vehicle (docs/decisions.md "Losing a vehicle"): the world flags it in every Truth while it
is held; its rows carry the truth only, with ``lost = 1``; a tick is complete without its
telemetry, and the recorder does not wait for its goodbye if it is still lost at the end.
"""

from __future__ import annotations

import argparse
import errno
import functools
import json
import logging
import math
import re
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fleet.bus.messages import Ack, ChannelEvents, Control, EncounterEvent, Finished, Message, Telemetry, Truth
from fleet.bus.node import RECORDER, WORLD, End, Node, ack_window, load_scenario_of, run_processes
from fleet.bus.options import SessionOptions, add_session_arguments
from fleet.bus.session import die
from fleet.run.metrics import (
    agreement_verdict,
    assigned_progress,
    column,
    encounter_report,
    estimation_metrics,
    fleet_verdict,
    formation_metrics,
    json_safe,
    last_value,
    percentile,
    run_verdict,
    separation_metrics,
    short_run_note,
    surviving_components,
    vehicle_metrics,
    vehicle_verdict,
    verdict_result,
)
from fleet.run.storage import (
    FLUSH_BYTES,
    STORAGE_EXIT_CODE,
    RowFile,
    StorageError,
    free_bytes,
    reserve_bytes,
    write_whole,
)
from fleet.run.trace import (
    EVENT_NAMES,
    METRIC_COLUMNS,
    TIMING_COLUMNS,
    Spill,
    SpilledRows,
    fmt,
    is_encounter_column,
    trace_names,
)
from fleet.scenario.config import Scenario

log = logging.getLogger("recorder")


def release_free_memory() -> None:
    """Hand the heap's free pages back to the system (glibc ``malloc_trim``; elsewhere nothing):
    finalize reads one vehicle's columns at a time, and without this the arrays of the vehicle
    before stay resident as free heap, so the peak would grow with the run's duration."""
    global _malloc_trim
    if _malloc_trim is None:
        import ctypes
        import ctypes.util

        try:
            _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None
START_BYTES = 64 * 1024  # free at the start beyond the reserve, or the run is refused (a full disk)


def encounter_row(e: EncounterEvent) -> list[Any]:
    """An encounter event as an events.csv row (docs/outputs.md): ``t_sent`` its time, ``src`` the vehicle,
    ``dst`` the one the order puts first, ``seq`` the vehicle's count, ``fate`` what the vehicle does
    (``priority``: it goes first; ``yield``), ``detail`` the members and the order, ``kind`` its kind."""
    first = e.order[0] if e.order else ""
    detail = f"members {' '.join(e.members)}; order {' '.join(e.order)}"
    return [fmt(e.t_s), "", e.vid, first, e.count, "priority" if first == e.vid else "yield", "", detail, e.kind]


def link_metrics(fates: list[tuple[str, str, str, float, int]]) -> dict[str, dict[str, float]]:
    """Per directed link: delivered, lost (every fate but delivered and in_flight), in flight at
    the end, and the longest run of consecutive losses in send order."""
    links: dict[str, dict[str, float]] = {}
    for src, dst, fate, _t_sent, _seq in sorted(fates, key=lambda f: (f[0], f[1], f[3], f[4])):
        d = links.setdefault(f"{src}->{dst}", {"delivered": 0.0, "lost": 0.0, "in_flight": 0.0,
                                               "longest_loss_run": 0.0, "_run": 0.0})
        if fate == "delivered":
            d["delivered"] += 1
            d["_run"] = 0.0
        elif fate == "in_flight":
            d["in_flight"] += 1
        else:
            d["lost"] += 1
            d["_run"] += 1
            d["longest_loss_run"] = max(d["longest_loss_run"], d["_run"])
    for d in links.values():
        del d["_run"]
    return links


FATE_NAMES = ("delivered", "in_flight", "lost")  # what link_metrics tells apart (every other fate is a loss)
FATE_CODES = {name: i for i, name in enumerate(FATE_NAMES)}
AGREEMENT_COLUMNS = ("t", "k", "gamma", "gamma_offset")  # what metrics.agreement_verdict reads

VIEWER_URL = re.compile(r"rerun(\+https?)?://[^/\s]+/proxy")  # what rerun's GrpcSink accepts


@functools.lru_cache(maxsize=4096)  # a handful of keys, asked for every row
def _is_timing(key: str) -> bool:
    """Wall-clock measurements and the shadow solver's results: timing.csv, not trace.csv."""
    return key.endswith("_ms") or key.startswith("shadow_")


class RunRecorder:
    """The recorder's pure part: messages in, files out (no Zenoh; tests drive it directly)."""

    def __init__(self, sc: Scenario, out: Path, *, run_id: str, rrd: bool = True,
                 viewer_url: str | None = None) -> None:
        self.sc, self.out, self.run_id = sc, out, run_id
        self.ids = list(sc.vehicle_ids)
        self.paths = {v.id: v.path.build() for v in sc.vehicles}
        self.tpc = sc.time.ticks_per_control
        self.tick_s = sc.time.tick_s
        out.mkdir(parents=True, exist_ok=True)
        self.names = trace_names(sc.vehicle_ids, sc.cooperation.enabled, sc.collision.enabled)
        self.known = set(self.names)
        reserve = reserve_bytes(len(self.ids))  # kept free at every flush: the end of the run needs it
        # each file whole rows only, its header at once (a run stopped at any moment leaves it)
        self.trace = RowFile(out / "trace.csv", self.names, reserve=reserve)
        self.timing = RowFile(out / "timing.csv", TIMING_COLUMNS, reserve=reserve)
        self.events = RowFile(out / "events.csv", EVENT_NAMES, reserve=reserve)
        self.files = (self.trace, self.timing, self.events)
        free, least = free_bytes(out), reserve + START_BYTES
        if free < least:  # not even room for a short run and its metrics: say so before it starts
            raise StorageError(errno.ENOSPC, out, detail=f"{free // 1024} KiB free, at least "
                               f"{least // 1024} KiB needed to record a run of {len(self.ids)} vehicle(s)")
        self.fleet_ticks = Spill(4)  # per control tick: (t, γ error, separation, messages)
        self.truth: dict[int, Truth] = {}
        self.tel: dict[tuple[int, str], Telemetry] = {}
        self.next_k = 0  # next control tick to write
        metric_cols = METRIC_COLUMNS + tuple(n for n in self.names
                                             if n.startswith("info_age_") or is_encounter_column(n))
        self.rows: dict[str, SpilledRows] = {vid: SpilledRows(metric_cols) for vid in self.ids}
        self.timings: dict[str, dict[str, Spill]] = {vid: {} for vid in self.ids}
        self.gamma_track = {v.id: v.gamma0 for v in sc.vehicles}
        self.links: dict[tuple[str, str], Spill] = {}  # per directed link: (t_sent, seq, fate code)
        self.fates_count = 0
        self.delivered_count = 0
        self.traj_fates: dict[str, int] = {}  # fates of trajectory packets (collision avoidance), by fate
        self.traj_fates_count = 0
        self.sep_min: tuple[float, float, str, str] | None = None  # (distance, t, a, b) of the closest pair
        self.telemetry_received = {vid: 0 for vid in self.ids}
        self.finished: dict[tuple[str, str], Finished] = {}
        self.control: Control | None = None
        self.final_truth: Truth | None = None
        self.unknown_keys: set[str] = set()
        self.lost_now: set[str] = set()  # lost in the newest Truth
        self.lost_at: dict[str, int] = {}  # first tick each vehicle was flagged lost
        self.rejoined_at: dict[str, int] = {}  # first tick it was back after its (first) loss
        self.own_malformed = 0
        self.own_forged = 0  # messages no process of this run can have sent (docs/keys.md §Trust)
        self.storage_error: StorageError | None = None  # the first file the device refused
        self._last_flush = time.monotonic()
        self.rr = None
        if rrd or viewer_url:
            from fleet.run.rrlog import RunLog  # rerun costs ~1 s to import: only where it is used

            self.rr = RunLog(sc, run_id=run_id, path=out / "run.rrd" if rrd else None,
                             viewer_url=viewer_url)

    # -- input ---------------------------------------------------------------------------------
    def handle(self, msg: Message) -> None:
        if isinstance(msg, Truth):
            if self.final_truth is None or msg.k >= self.final_truth.k:
                self.lost_now = {v.vid for v in msg.vehicles if v.lost}
                for vid in self.lost_now:
                    self.lost_at.setdefault(vid, msg.k)
                for vid in set(self.lost_at) - self.lost_now:
                    self.rejoined_at.setdefault(vid, msg.k)
            self.truth[msg.k] = msg
            if msg.k % self.tpc != 0:
                self.truth.pop(msg.k)
            if self.final_truth is None or msg.k >= self.final_truth.k:
                self.final_truth = msg
            if self.rr is not None and msg.k % self.tpc == 0:  # poses at the outer-loop rate: cheap
                self.rr.truth(msg, self.tick_s)
        elif isinstance(msg, Telemetry):
            if msg.vid in self.telemetry_received and not self._genuine_telemetry(msg):
                self.own_forged += 1
            elif msg.vid in self.telemetry_received:
                self.telemetry_received[msg.vid] += 1
                self.tel[(msg.k, msg.vid)] = msg
                if self.rr is not None:
                    self.rr.telemetry(msg, self.tick_s)
        elif isinstance(msg, ChannelEvents):
            for f in msg.fates:
                delivered = f.fate == "delivered"
                self.events.writerow([fmt(f.t_sent_s), fmt(f.t_delivered_s) if delivered else "", f.src, f.dst,
                                      f.seq, f.fate, fmt(f.delay_s) if delivered else "", f.detail, f.kind])
                if f.kind != "gamma":  # trajectory packets: counted apart (the links' numbers are the γ packets')
                    self.traj_fates[f.fate] = self.traj_fates.get(f.fate, 0) + 1
                    self.fates_count += 1  # what the channel's goodbye counts (every kind)
                    self.traj_fates_count += 1
                    if self.rr is not None:
                        self.rr.fate(f)
                    continue
                code = FATE_CODES.get(f.fate, FATE_CODES["lost"])
                link = self.links.get((f.src, f.dst))
                if link is None:
                    link = self.links[(f.src, f.dst)] = Spill(3)
                link.append((f.t_sent_s, f.seq, code))
                self.fates_count += 1
                self.delivered_count += f.fate == "delivered"
                if self.rr is not None:
                    self.rr.fate(f)
            for e in msg.encounters:  # a deadlock broken (docs/outputs.md events.csv): after the tick's fates
                self.events.writerow(encounter_row(e))
        elif isinstance(msg, Finished):
            if (msg.role, msg.pid) in self.finished or not (
                    (msg.role, msg.pid) in (("world", "world"), ("channel", "channel"))
                    or (msg.role == "vehicle" and msg.pid in self.ids)):
                self.own_forged += 1  # a second goodbye, or one of a process this run does not have
            else:
                self.finished[(msg.role, msg.pid)] = msg
        elif isinstance(msg, Control):
            self.control = msg
        self._drain()

    def _genuine_telemetry(self, msg: Telemetry) -> bool:
        """Telemetry a vehicle of this run can have sent: at an outer-loop step not yet written,
        once per (tick, vehicle), with the reference point every outer-loop step reports."""
        k = msg.k
        return (k % self.tpc == 0 and k >= self.next_k and k < self.sc.ticks and (k, msg.vid) not in self.tel
                and all(isinstance(msg.values.get(name), float) for name in ("x_ref", "y_ref")))

    def _drain(self) -> None:
        """Write every complete control tick before the last tick K, in order (Truth(K), the final
        state, is no outer-loop step: no row, even when no vehicle is left to send telemetry)."""
        while self.next_k < self.sc.ticks:
            k = self.next_k
            tr = self.truth.get(k)
            if tr is None:
                break
            lost = {v.vid for v in tr.vehicles if v.lost}
            if any((k, vid) not in self.tel for vid in self.ids if vid not in lost):
                break
            self._write_tick(k, tr)
            self.next_k += self.tpc
        if time.monotonic() - self._last_flush > 1.0 or any(f.pending_bytes > FLUSH_BYTES for f in self.files):
            self.flush()

    def _write_tick(self, k: int, tr: Truth | None) -> None:
        truths = {v.vid: v for v in tr.vehicles} if tr is not None else {}
        written: dict[str, dict[str, Any]] = {}
        for vid in self.ids:
            tel = self.tel.pop((k, vid), None)
            vt = truths.get(vid)
            if tel is None and vt is None:
                continue
            row: dict[str, Any] = {"t": k * self.tick_s, "k": k, "vehicle": vid}
            if vt is not None:
                row.update(x=vt.x_m, y=vt.y_m, psi=vt.psi_rad, u=vt.u_mps, v=vt.v_mps, r=vt.r_radps,
                           tau_u_applied=vt.tau_u_n, tau_r_applied=vt.tau_r_nm,
                           clearance=vt.clearance_m if math.isfinite(vt.clearance_m) else None,
                           lost=int(vt.lost))
            if tel is not None:
                for key, val in tel.values.items():
                    if _is_timing(key):
                        spill = self.timings[vid].get(key)
                        if spill is None:
                            spill = self.timings[vid][key] = Spill(1)
                        spill.append((val,))
                    elif key in self.known:
                        row[key] = val
                    elif key not in self.unknown_keys:
                        self.unknown_keys.add(key)
                        log.info("telemetry key %r is not a trace column; not written", key)
                self._write_timing(k, vid, tel)
            if vt is not None and tel is not None:
                row["e_pos"] = math.hypot(vt.x_m - row["x_ref"], vt.y_m - row["y_ref"])
                path = self.paths[vid]
                g = path.closest_gamma((vt.x_m, vt.y_m), self.gamma_track[vid])
                self.gamma_track[vid] = g
                px, py = path.p(g)
                row["cross_track"] = math.hypot(vt.x_m - float(px), vt.y_m - float(py))
                self.rows[vid].append({k2: v2 for k2, v2 in row.items() if isinstance(v2, float | int)})
                if self.rr is not None:
                    self.rr.errors(vid, k, self.tick_s, row["e_pos"], row["cross_track"])
            self.trace.writerow([fmt(row.get(name)) for name in self.names])
            written[vid] = row
        if len(written) == len(self.ids) and len(self.ids) > 1:
            self._fleet_row(k, written)
        self.truth.pop(k, None)

    def _fleet_row(self, k: int, rows: dict[str, dict[str, Any]]) -> None:
        """Formation quantities of one control tick: max pairwise |(γ_i − s_i) − (γ_j − s_j)|, the
        smallest distance between two vehicles, the broadcasts."""
        held = [v for v in self.ids if rows[v].get("lost")]  # a lost vehicle has no γ: the others' error
        theta = [rows[v]["gamma"] - (rows[v].get("gamma_offset") or 0.0) for v in self.ids if "gamma" in rows[v]]
        err = max(theta) - min(theta) if len(theta) == len(self.ids) - len(held) and len(theta) > 1 else math.nan
        pos = [(rows[v]["x"], rows[v]["y"]) for v in self.ids if "x" in rows[v]]
        sep = min((math.dist(a, b) for i, a in enumerate(pos) for b in pos[i + 1:]), default=math.nan)
        self._closest_pair(k, rows)
        sent = sum(rows[v].get("broadcast") or 0.0 for v in self.ids)
        self.fleet_ticks.append((k * self.tick_s, err, sep, sent))  # a Spill: float() of each

    def _closest_pair(self, k: int, rows: dict[str, dict[str, Any]]) -> None:
        """Keep the smallest separation of the run with its pair and time (metrics.json), and log it."""
        has = [v for v in self.ids if "x" in rows[v]]
        best = min(((math.dist((rows[a]["x"], rows[a]["y"]), (rows[b]["x"], rows[b]["y"])), a, b)
                    for i, a in enumerate(has) for b in has[i + 1:]), default=None)
        if best is None:
            return
        if self.sep_min is None or best[0] < self.sep_min[0]:
            self.sep_min = (best[0], k * self.tick_s, best[1], best[2])
        if self.rr is not None and self.sc.collision.enabled and hasattr(self.rr, "separation"):
            self.rr.separation(k, self.tick_s, best[0])

    def _write_timing(self, k: int, vid: str, tel: Telemetry) -> None:
        """Long format (t, k, vehicle, key, value): vehicles may carry different timers."""
        t = fmt(k * self.tick_s)
        for key in sorted(key for key in tel.values if _is_timing(key)):
            self.timing.writerow([t, k, vid, key, fmt(tel.values[key])])

    def flush(self) -> None:
        """Every row written so far into its file, whole (:class:`StorageError` names a file the
        device refused; the others are still flushed)."""
        self._last_flush = time.monotonic()
        failed = None
        for f in self.files:
            try:
                f.flush()
            except StorageError as exc:
                failed = failed or exc
        if failed is not None:
            raise failed

    def close_files(self) -> StorageError | None:
        """Flush, sync and close the three files; the first storage failure, if any."""
        failed = next((f.failed for f in self.files if f.failed is not None), None)
        for f in self.files:
            try:
                f.close()
            except StorageError as exc:
                failed = failed or exc
        return failed

    # -- end -------------------------------------------------------------------------------------
    def missing(self, expected: set[tuple[str, str]]) -> list[str]:
        """What the recorder still waits for: goodbyes, and what the goodbyes say was sent — every
        vehicle's telemetry, the channel's packet fates and, after a completed run, the world's
        last Truth (the world publishes them in order, on one reliable publisher; Finished and
        Control come on other keys and may overtake them)."""
        gone = {("vehicle", vid) for vid in self.lost_now}  # crashed: no goodbye will come
        out = [f"{r}/{i} goodbye" for r, i in sorted(expected - set(self.finished) - gone)]
        for vid in self.ids:
            fin = self.finished.get(("vehicle", vid))
            if fin is not None and self.telemetry_received[vid] < fin.stats.get("telemetry_sent", 0):
                out.append(f"{vid} telemetry ({self.telemetry_received[vid]} of "
                           f"{fin.stats['telemetry_sent']:.0f})")
        fin = self.finished.get(("channel", "channel"))
        if fin is not None and self.fates_count < fin.stats.get("fates_sent", 0):
            out.append(f"packet fates ({self.fates_count} of {fin.stats['fates_sent']:.0f})")
        if self.control is not None and self.control.kind == "done":
            last = self.final_truth.k if self.final_truth is not None else -1
            if last < self.control.k:
                out.append(f"world truth (up to tick {last} of {self.control.k})")
        return out

    def complete(self, expected: set[tuple[str, str]]) -> bool:
        """Every process said goodbye and everything it sent is here."""
        return not self.missing(expected)

    def finalize(self, *, status: str, reason: str, wall_time_s: float) -> dict[str, Any]:
        """The end: the rows still pending written, the files closed, metrics.json written whole
        (``files``: the rows each CSV holds). A file the device refused makes the run ``failed``
        with ``recorder: <why> (<file>)`` as its reason (:attr:`storage_error`); metrics.json is
        then still written if it fits (the recorder kept room for it)."""
        # ticks that never completed (a crash mid-tick) are still written, in order, for every
        # vehicle whose telemetry arrived (the world's final state alone is no outer-loop step)
        pending = sorted({k for k, _ in self.tel})
        for k in pending:
            self._write_tick(k, self.truth.get(k))
        failed = self.close_files()
        if failed is not None:
            self.storage_error = failed
            status, reason = "failed", f"recorder: {failed}"
        ticks = self.control.k if self.control is not None else (self.final_truth.k if self.final_truth else 0)
        sim_time = ticks * self.tick_s
        metrics: dict[str, Any] = {
            "run_id": self.run_id,
            "scenario": self.sc.scenario.name,
            "seed": self.sc.scenario.seed,
            "status": status,
            "reason": reason,
            "ticks": ticks,
            "sim_time_s": sim_time,
            "wall_time_s": wall_time_s,
            "realtime_factor": sim_time / wall_time_s if wall_time_s > 0 else None,
            "malformed_messages": self.own_malformed + sum(f.stats.get("malformed", 0.0)
                                                           for f in self.finished.values()),
            "forged_messages": self.own_forged + sum(f.stats.get("forged", 0.0) for f in self.finished.values()),
            "vehicles": {},
        }
        wstats = self.control.stats if self.control is not None else {}
        if "lockstep_wall_s" in wstats and ticks:
            metrics["lockstep_wall_s"] = wstats["lockstep_wall_s"]
            metrics["wall_per_tick_ms"] = 1e3 * wstats["lockstep_wall_s"] / ticks
        if "recorder_wait_s" in wstats:  # the world held back by this recorder (its Ack window)
            metrics["recorder_wait_s"] = wstats["recorder_wait_s"]
            metrics["recorder_waits"] = wstats.get("recorder_waits", 0.0)
        if "stepped_ahead" in wstats:  # a pipelined world (python -m world --pipelined)
            metrics["plants_stepped_ahead"] = wstats["stepped_ahead"]
        # assigned progress over the time each vehicle's trace covers (0 … its last row; the verdict
        # checks that this is the run's duration, to one control step)
        t_end = {vid: rows.load(("t",), lazy=True)[-1]["t"] if rows else 0.0 for vid, rows in self.rows.items()}
        assigned = {v.id: assigned_progress(self.paths[v.id], v.speed.build(), v.gamma0, t_end[v.id])
                    for v in self.sc.vehicles}
        judged: dict[str, list[str]] = {}  # the verdict's failure lines of each vehicle judged
        for v in self.sc.vehicles:
            self.rows[v.id].load(lazy=True)  # a column in memory when a metric reads it
            vm = vehicle_metrics(self.rows[v.id])
            vm["controller"] = v.controller.value
            g_end = last_value(self.rows[v.id], "gamma")
            vm["progress_gamma"] = g_end - v.gamma0
            vm["assigned_progress_gamma"] = assigned[v.id]
            if abs(assigned[v.id]) > 1e-12:
                vm["progress_ratio"] = vm["progress_gamma"] / assigned[v.id]
            fin = self.finished.get(("vehicle", v.id))
            if fin is not None:
                for key in ("fallbacks", "slack_steps", "failures", "backup_solves", "packets_sent", "mhe_ms_p50",
                            "mhe_ms_p95", "mhe_ms_max", "mhe_solves", "mhe_failures", "messages_sent",
                            "packets_received", "packets_discarded", "trajectory_packets_sent", "trajectory_bytes_sent",
                            "trajectory_packets_received"):
                    if key in fin.stats:
                        vm[key] = fin.stats[key]
            for key in ("deadline_misses", "min_clearance_m", "penetration_ticks"):
                val = wstats.get(f"{key}.{v.id}")
                if val is not None and (key != "min_clearance_m" or self.sc.obstacles):
                    vm["min_obstacle_clearance_m" if key == "min_clearance_m" else key] = val
            est = estimation_metrics(self.rows[v.id], self.sc.current.velocity_mps)
            if not v.mhe.enabled:  # the outer loop used the measurement itself: nothing to compare
                est = {k2: x for k2, x in est.items() if not k2.startswith("estimate_")}
            if not v.observer.enabled:
                est = {k2: x for k2, x in est.items() if not k2.startswith("current_")}
            vm.update(est)
            rows = self.rows[v.id]
            if v.id not in self.lost_now:  # the verdict's checks of this vehicle, while its columns are here
                judged[v.id] = vehicle_verdict(
                    v.id, rows, gamma0=v.gamma0, assigned=assigned[v.id],
                    penetration_ticks=wstats.get(f"penetration_ticks.{v.id}", 0.0),
                    duration_s=self.sc.ticks * self.tick_s, control_step_s=self.sc.time.control_step_s,
                    rejoined=v.id in self.lost_at, mission_s=self.sc.scenario.mission_s)
            age_cols = [column(rows, c) for c in rows.columns if c.startswith("info_age_")]
            if age_cols:  # age of the neighbour information used, over every neighbour and row
                a = np.column_stack([vals for vals, _ in age_cols])
                ages = a[np.column_stack([has for _, has in age_cols]) & np.isfinite(a)]
                if ages.size:
                    vm["info_age_mean_s"] = float(np.mean(ages))
                del a, ages
            del age_cols, rows
            self.rows[v.id].unload()
            release_free_memory()
            for key, spill in sorted(self.timings[v.id].items()):
                if key == "mhe_ms":
                    continue  # the vehicle reports every MHE solve in its goodbye (above)
                vals = spill.load()[:, 0]
                if key.endswith("_ms"):
                    vm[f"{key}_p50"] = percentile(vals, 50)
                    vm[f"{key}_p95"] = percentile(vals, 95)
                    vm[f"{key}_max"] = float(np.max(vals))
                elif key == "shadow_du":
                    finite = vals[np.isfinite(vals)]
                    vm["shadow_du_max"] = float(np.max(finite)) if finite.size else math.nan
                elif key == "shadow_status":
                    vm["shadow_failures"] = float(np.count_nonzero(vals != 0))
            if v.id in self.lost_at:
                vm["lost_at_s"] = self.lost_at[v.id] * self.tick_s
                if v.id in self.rejoined_at:
                    vm["rejoined_at_s"] = self.rejoined_at[v.id] * self.tick_s
            metrics["vehicles"][v.id] = vm
        if self.fates_count - self.traj_fates_count:
            metrics["messages_sent_to_receivers"] = self.fates_count - self.traj_fates_count  # γ packets
            metrics["messages_delivered"] = self.delivered_count
            metrics["links"] = {}
            for (src, dst), spill in self.links.items():  # one link's fates in memory at a time
                metrics["links"].update(link_metrics([(src, dst, FATE_NAMES[round(c)], float(t), round(q))
                                                      for t, q, c in spill.load()]))
        if self.sc.cooperation.enabled:
            metrics.update(formation_metrics(self.fleet_ticks.load(), sim_time))
            metrics["messages_sent"] = sum(vm.get("messages_sent", 0.0) for vm in metrics["vehicles"].values())
        metrics.update(separation_metrics(self.sep_min, self.traj_fates, metrics["vehicles"]))
        sep_failures: list[str] = []
        if self.sc.collision.enabled:  # pairs, encounters and the separation verdict (fleet/run/metrics.py)
            for rows in self.rows.values():
                rows.load(lazy=True)
            run_keys, per_vehicle, sep_failures = encounter_report(
                self.rows, min_separation_m=self.sc.collision.min_separation_m,
                hull_radii_m={v.id: v.mpc.vehicle_radius_m for v in self.sc.vehicles},
                profiles={v.id: (self.paths[v.id], v.speed.build()) for v in self.sc.vehicles})
            metrics.update(run_keys)
            for vid, keys in per_vehicle.items():
                metrics["vehicles"][vid].update(keys)
        groups = None
        if self.lost_at:
            metrics["degraded"] = sorted(self.lost_at)
            if self.sc.cooperation.enabled:
                groups = surviving_components(self.ids, self.sc.cooperation.edges, sorted(self.lost_now))
                metrics["components"] = groups  # of the graph left at the end (one: still connected)
        # the verdict (metrics.mission_verdict, composed here from its parts so that one vehicle's
        # columns are in memory at a time): the run, each vehicle (above), then the agreement, which
        # reads t, k and γ − s of every vehicle
        failures = run_verdict(status, reason) + fleet_verdict(self.ids, sorted(self.lost_now),
                                                               self.sc.faults.min_vehicles)
        for vid in self.ids:
            failures += judged.get(vid, [])
        if self.sc.cooperation.enabled:
            for vid in self.ids:
                self.rows[vid].load(AGREEMENT_COLUMNS, lazy=True)
            failures += agreement_verdict(
                {vid: rows for vid, rows in self.rows.items() if vid not in self.lost_now},
                epsilon=self.sc.cooperation.epsilon, groups=groups, named=bool(self.lost_at),
                duration_s=self.sc.ticks * self.tick_s, mission_s=self.sc.scenario.mission_s)
        failures += sep_failures
        metrics["verdict"] = verdict_result(failures, lost={vid: k * self.tick_s for vid, k in self.lost_at.items()},
                                            lost_at_end=sorted(self.lost_now), groups=groups,
                                            short_run=short_run_note(self.sc.ticks * self.tick_s,
                                                                     self.sc.scenario.mission_s,
                                                                     cooperative=self.sc.cooperation.enabled,
                                                                     completed=status == "completed"))
        metrics["files"] = {f.path.name: {"rows": f.rows} for f in self.files}  # a reader checks it has them all
        for spill in [*self.rows.values(), *(s for t in self.timings.values() for s in t.values()),
                      *self.links.values(), self.fleet_ticks]:
            spill.close()
        if self.rr is not None:
            self.rr.close()
        try:
            write_whole(self.out / "metrics.json", json.dumps(json_safe(metrics), indent=2, sort_keys=True) + "\n")
        except StorageError as exc:
            self.storage_error = self.storage_error or exc
        return metrics


RECORDER_WAKE_S = 0.2  # the loop looks at its end conditions at least this often


@dataclass(frozen=True)
class RecorderConf:
    """The recorder process's options: its session; ``out``: the run folder it writes; ``rrd``:
    write ``run.rrd``; ``viewer_url``: also stream to the rerun viewer listening there;
    ``grace_s``: how long to wait for the goodbyes after ``Control(done)``."""

    session: SessionOptions
    out: str
    rrd: bool = True
    viewer_url: str | None = None
    grace_s: float = 15.0


class RecorderNode(Node[list[Message], None]):
    """The run's sink: it hears Truth, Telemetry, ChannelEvents, Control and Finished as streams
    and hands them to :class:`RunRecorder`. Its loop's unit is a wake-up (the messages in since
    the last, at least every :data:`RECORDER_WAKE_S`), not a tick; it acknowledges the world's
    Truth (``Ack``) every quarter of the world's window; it says no goodbye and stays for no one:
    the others stay for it. A run folder it cannot write (a full disk: :class:`StorageError`) ends
    it with :data:`STORAGE_EXIT_CODE` and the file named, at its start or at any flush."""

    role = "recorder"
    knows_run = True  # it acts on the world's loss
    says_goodbye = False
    lingers = False

    def __init__(self, conf: RecorderConf, sc: Scenario) -> None:
        super().__init__(conf.session, sc, "recorder")
        self.conf = conf
        self.messages: deque[Message] = deque()
        self.expected = run_processes(sc) - {RECORDER}  # whose goodbyes the end waits for
        self.status, self.reason = "completed", ""
        self.end_deadline: float | None = None
        self.started = False  # Truth(0) came: the lockstep began
        self.world_lost_at: float | None = None
        self.t0 = 0.0  # time.perf_counter() from which wall_time_s counts
        self.ack_every = max(1, ack_window(sc) // 4)
        self.acked = 0  # the tick of the last Ack sent

    def build(self) -> End | None:
        try:  # the run folder's files, their headers written; room on the device checked
            self.rec = RunRecorder(self.sc, Path(self.conf.out), run_id=self.conf.session.run_id, rrd=self.conf.rrd,
                                   viewer_url=self.conf.viewer_url)
        except StorageError as exc:
            return End(STORAGE_EXIT_CODE, f"recorder: {exc}")
        except OSError as exc:  # a folder it cannot make or open files in
            return End(STORAGE_EXIT_CODE, f"recorder: {exc.strerror or exc} ({exc.filename or self.conf.out})")
        self.t0 = time.perf_counter()
        return None

    def declare(self) -> None:
        for key, kind in ((self.keys.truth, Truth), (self.keys.telemetry_all, Telemetry),
                          (self.keys.events, ChannelEvents), (self.keys.control, Control),
                          (self.keys.finished_all, Finished)):  # one message type per key
            self.stream(key, kind, self.messages.append)
        self.pub_ack = self.output(self.keys.recorder_ack)

    def ready(self, k: int) -> bool:
        return bool(self.messages)

    def deadline(self, k: int) -> float:
        return time.monotonic() + RECORDER_WAKE_S

    def woken(self, k: int, ok: bool) -> bool:
        return True  # a stop signal too: what came is handled first

    def take(self, k: int) -> list[Message]:
        with self.mb.cond:
            return [self.messages.popleft() for _ in range(len(self.messages))]

    def step(self, k: int, inputs: list[Message]) -> End | None:
        rec = self.rec
        try:
            for msg in inputs:
                if isinstance(msg, Truth) and msg.k == 0:
                    self.started = True
                rec.handle(msg)
        except StorageError as exc:  # a full disk: stop the run, the file named, every whole row kept
            return self.failed(exc)
        self.acknowledge()
        if rec.control is not None and self.end_deadline is None:
            grace = self.conf.grace_s if rec.control.kind == "done" else 3.0
            self.end_deadline = time.monotonic() + grace
            if rec.control.kind == "abort":  # the world's own interrupt is an interrupt here too
                status = "interrupted" if rec.control.reason.startswith("interrupted (") else "aborted"
                self.status, self.reason = status, rec.control.reason
        if self.mb.stopped:
            self.status, self.reason = "interrupted", f"interrupted ({self.mb.stop_reason})"
            return self.ended()
        if self.end_deadline is not None and (rec.complete(self.expected) or time.monotonic() > self.end_deadline):
            if not rec.complete(self.expected) and self.status == "completed":
                self.reason = f"incomplete at the end: {', '.join(rec.missing(self.expected))}"
            return self.ended()
        if self.started and WORLD in self.mb.lost and rec.control is None:
            if self.world_lost_at is None:
                self.world_lost_at = time.monotonic()  # its last messages may still be on the way
            elif time.monotonic() - self.world_lost_at > 2.0:
                self.status, self.reason = "failed", "world process lost"
                return self.ended()
        return None

    def acknowledge(self) -> None:
        """``Ack(k)`` for the newest Truth taken in, every :attr:`ack_every` ticks (the world waits
        for it once it is a window ahead)."""
        truth = self.rec.final_truth
        if truth is not None and truth.k >= self.acked + self.ack_every:
            self.acked = truth.k
            self.pub_ack.put(Ack(k=truth.k).encode())

    def failed(self, exc: StorageError) -> End:
        self.status, self.reason = "failed", f"recorder: {exc}"
        return End(STORAGE_EXIT_CODE, self.reason)

    def ended(self) -> End:
        try:  # what is in memory into the files first: a device that refuses it decides the end
            self.rec.flush()
        except StorageError as exc:
            return self.failed(exc)
        return End(0 if self.status == "completed" else 1, self.reason)

    def goodbye(self, end: End) -> None:
        wall = time.perf_counter() - self.t0
        with self.mb.cond:
            left = [self.messages.popleft() for _ in range(len(self.messages))]
        try:
            for msg in left:
                self.rec.handle(msg)
        except StorageError as exc:
            if self.status != "failed":
                self.status, self.reason = "failed", f"recorder: {exc}"
        self.rec.own_malformed = self.mb.malformed
        self.rec.own_forged += self.mb.forged
        self.rec.finalize(status=self.status, reason=self.reason, wall_time_s=wall)

    def run(self) -> int:
        code = super().run()
        err = getattr(getattr(self, "rec", None), "storage_error", None)
        if err is not None and code != STORAGE_EXIT_CODE:  # the device refused only at the very end
            print(f"recorder: {err}", file=sys.stderr, flush=True)
            return STORAGE_EXIT_CODE
        return code


def parse_args(argv: list[str] | None = None) -> RecorderConf:
    ap = argparse.ArgumentParser(prog="python -m fleet.run.recorder", description=__doc__.splitlines()[0])
    add_session_arguments(ap)
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    ap.add_argument("--viewer-url", default=None, metavar="URL",
                    help="also stream to the rerun viewer listening at URL (rerun+http://HOST:PORT/proxy)")
    ap.add_argument("--grace", type=float, default=15.0, help="seconds to wait for goodbyes after the end")
    args = ap.parse_args(argv)
    return RecorderConf(session=SessionOptions.from_args(args), out=args.out, rrd=not args.no_rrd,
                        viewer_url=args.viewer_url, grace_s=args.grace)


def main(conf: RecorderConf) -> int:
    if conf.viewer_url is not None and not VIEWER_URL.fullmatch(conf.viewer_url):
        die(f"--viewer-url: {conf.viewer_url}: expected rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://)")
    sc = load_scenario_of(conf.session)
    return RecorderNode(conf, sc).run()


if __name__ == "__main__":
    sys.exit(main(parse_args()))
