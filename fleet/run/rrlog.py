"""Rerun logging of a run (``run.rrd``, and a live viewer with ``fleet run --view``).

Used by the recorder (fleet/run/recorder.py): messages in, rerun entities out. Entity paths mirror the
fleet (DESIGN §Recording); statics are logged once, everything else on the timelines ``tick``
(sequence) and ``sim_time`` (duration k · tick_s); one recording per run, its id the run id, its
application id ``cpf_fleet``; every entity of vehicle i has the colour ``PALETTE[i]`` (scenario
order, as in ``fleet report``).

    world                  static transform: y up on the map (rerun's 2D views draw y down)
    world/paths/<vid>      static LineStrips2D of p_ref
    world/obstacles        static LineStrips2D circles
    world/truth/<vid>      Points2D position and Arrows2D heading (true state, every Truth message)
    world/estimate/<vid>   Points2D (x̂, ŷ) and Arrows2D ψ̂ (the vehicle's estimate, every control step)
    world/trail/<vid>      LineStrips2D of the last TRAIL_S seconds of the true position
    world/plan/<vid>       LineStrips2D predicted horizon (receding-horizon laws)
    world/neighbour_plans/<vid>/<src> LineStrips2D the plan of <src> that <vid>'s OCP kept clear of
                           ([collision]: extrapolated to its horizon, in <vid>'s colour, thin)
    world/target/<vid>     Points2D p_ref(γ)
    world/links/<src>/<dst> LineStrips2D src → dst while a packet's fate is fresh (green delivered,
                           red lost), cleared LINK_HOLD_S later
    plots/gamma/<vid>      Scalars γ − s (path parameter less its formation offset, docs/model.md#cooperation)
    plots/u_c/<vid>        Scalars ũ_c
    plots/error/<vid>      Scalars |p − p_ref(γ)|; plots/cross_track/<vid> the distance to the path
    plots/vdot/<vid>       Scalars V̇; plots/vdot_bound/<vid> the enforced bound
    plots/separation/min   Scalars the smallest distance between two vehicles ([collision] on)
    comms/<src>/<dst>      Scalars 1 delivered / 0 lost, at the send time

Cheap by construction: the recorder shares the fleet's cores. Samples are buffered (typed arrays,
~8 bytes a number) and sent as columns (``send_columns``, ~150 µs a call whatever its length) every
FLUSH_LIVE_S of wall time with a live viewer; to the file only, an entity's samples go as one chunk
once they fill CHUNK_BYTES, and the few single ``log`` calls (packet links and their clears) are
batched by rerun up to CHUNK_BYTES too, never by wall time (``FILE_BATCHER``): run.rrd's chunk
count, whose per-chunk index rerun's FileSink keeps in memory until the file's footer is written,
grows with the data, ~1 chunk per entity per 2 700 scalar samples, not with the wall time (every
exit path sends what is buffered, ``close``); styles (colours, radii,
labels, series names) are static, logged once per entity. On a 60 s run of 3a this costs ~0.2 s of
CPU, against ~0.8 s for logging each sample with ``rr.log`` as before (bench/bench_viewer.py measures whole runs).

Sinks: ``run.rrd`` (FileSink) and, with ``viewer_url``, a live viewer (GrpcSink to it), both fed by
the one stream; the default blueprint goes to both. The viewer itself belongs to whoever started
it (``fleet run --view``: the CLI process, fleet/run/viewer.py); the recorder only feeds it, so it
stays up after the run and a viewer on another host can be fed as well (docs/multi-host.md).
"""

from __future__ import annotations

import math
import time
from array import array
from collections import deque
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from fleet.bus.messages import PacketFate, Telemetry, Truth
from fleet.run import viewer as viewers
from fleet.scenario.config import Scenario

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127)]
DELIVERED_RGB, LOST_RGB = (0, 190, 80), (230, 30, 30)
# Wall seconds between column sends: every send makes one chunk per entity (~30 for three vehicles),
# and a viewer's cost goes with the number of chunks more than with their size (the web viewer in
# headless Chromium on 2 shared vCPUs took in ~20 chunks/s); run.rrd is smaller with fewer chunks.
FLUSH_LIVE_S = 1.0  # with a live viewer
CHUNK_BYTES = 64 * 1024  # to the file only: an entity's buffered samples go as one chunk at this size
# to the file only: rerun's own batcher (the single log calls) flushes on size alone; its default
# flushes every 200 ms of wall, i.e. one chunk per packet link in a slow run
FILE_BATCHER = rr.ChunkBatcherConfig(flush_tick=timedelta(days=365), flush_num_bytes=CHUNK_BYTES)
TRAIL_S = 60.0  # trail length [s of sim time]
TRAIL_DT_S = 0.5  # spacing of the trail's points [s]
TRAIL_EVERY_S = 1.0  # how often the trail is logged [s of sim time]
LINK_HOLD_S = 1.5  # how long a packet's link stays lit [s of sim time]
ARROW_M = 3.0  # length of the heading arrows [m]


def vehicle_colour(index: int) -> tuple[int, int, int]:
    return PALETTE[index % len(PALETTE)]


def _lighter(c: tuple[int, int, int], f: float = 0.5) -> tuple[int, int, int]:
    return tuple(round(x + (255 - x) * f) for x in c)  # type: ignore[return-value]


class _Rows:
    """Samples of one entity waiting to be sent as columns: ticks, times and the values in typed
    arrays (a strip, a variable-length polyline, as one array per sample)."""

    __slots__ = ("kind", "nbytes", "ticks", "times", "vals")

    def __init__(self, kind: str) -> None:
        self.kind = kind  # "scalar" | "point" | "pose" (x, y, ψ) | "strip"
        self.clear()

    def clear(self) -> None:
        self.ticks = array("q")
        self.times = array("d")
        self.vals: Any = [] if self.kind == "strip" else array("d")
        self.nbytes = 0

    def append(self, k: int, t: float, val: Any) -> None:
        self.ticks.append(k)
        self.times.append(t)
        if self.kind == "strip":
            self.vals.append(val)
            self.nbytes += 16 + val.nbytes
        elif self.kind == "scalar":
            self.vals.append(val)
            self.nbytes += 24
        else:
            self.vals.extend(val)
            self.nbytes += 16 + 8 * len(val)

    def values(self) -> np.ndarray:
        """(n,) scalars or (n, width) points and poses."""
        a = np.frombuffer(self.vals, dtype=np.float64) if len(self.vals) else np.zeros(0)
        return a if self.kind == "scalar" else a.reshape(-1, 2 if self.kind == "point" else 3)


class RunLog:
    def __init__(
        self, sc: Scenario, *, run_id: str, path: Path | None = None, stream: rr.RecordingStream | None = None,
        viewer_url: str | None = None,
    ) -> None:
        """``path``: write run.rrd there; ``viewer_url``: also stream to the viewer listening there
        (``rerun+http://HOST:PORT/proxy``: a viewer started by ``fleet run --view``, or any rerun
        viewer, on this host or another)."""
        self.rec = stream or rr.RecordingStream(viewers.APP_ID, recording_id=run_id,
                                                batcher_config=None if viewer_url else FILE_BATCHER)
        self.rec.set_log_time_enabled(False)  # the timelines are tick and sim_time
        self.viewer_url = viewer_url
        self.tick_s = sc.time.tick_s
        self.ids = list(sc.vehicle_ids)
        self.colour = {v.id: vehicle_colour(i) for i, v in enumerate(sc.vehicles)}
        self._rows: dict[str, _Rows] = {}
        self._styled: set[str] = set()
        self._flush_s = FLUSH_LIVE_S if viewer_url else math.inf  # the file: by size only (_add)
        self._chunk_bytes = None if viewer_url else CHUNK_BYTES  # a live viewer gets every sample each second
        self._last_flush = time.monotonic()
        self._pos: dict[str, tuple[float, float]] = {}  # latest true positions
        self._recent: deque[tuple[int, dict[str, tuple[float, float]]]] = deque(maxlen=int(30.0 / self.tick_s))
        self._trail = {vid: deque(maxlen=int(TRAIL_S / TRAIL_DT_S) + 1) for vid in self.ids}
        self._trail_next = dict.fromkeys(self.ids, 0.0)
        self._trail_log_next = 0.0
        self._links: dict[str, float] = {}  # lit link entity → sim time at which it goes dark

        sinks: list[Any] = []
        if path is not None:
            sinks.append(rr.FileSink(str(path)))
        if viewer_url:
            sinks.append(rr.GrpcSink(viewer_url))
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=viewers.blueprint_for(sc))
        elif stream is None:  # no file, no viewer: no sink at all (a stream without sinks buffers everything)
            self.rec.set_sinks()
        self.rec.send_recording_name(f"{sc.scenario.name} {run_id}")
        self._static(sc)

    # -- statics and styles --------------------------------------------------------------------------
    def _static(self, sc: Scenario) -> None:
        flip_y = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
        self.rec.log("world", rr.Transform3D(mat3x3=flip_y), static=True)
        for v in sc.vehicles:
            pts = viewers.path_polyline(sc, v)
            self.rec.log(f"world/paths/{v.id}", rr.LineStrips2D([pts], colors=[self.colour[v.id]], radii=[0.08],
                                                                 draw_order=[10.0]), static=True)
        if sc.obstacles:
            th = np.linspace(0, 2 * math.pi, 73)
            strips = [np.column_stack([o.center[0] + o.radius * np.cos(th), o.center[1] + o.radius * np.sin(th)])
                      for o in sc.obstacles]
            self.rec.log("world/obstacles", rr.LineStrips2D(strips, colors=[(80, 80, 80)], radii=[0.15]), static=True)

    def _style(self, entity: str) -> None:
        """Static look of an entity, logged before its first sample."""
        self._styled.add(entity)
        group, _, rest = entity.partition("/")
        kind, _, vid = rest.partition("/")
        c = self.colour.get(vid.split("/")[0], (0, 0, 0))
        light = _lighter(c)
        style: list[Any]
        if group == "world":
            style = {
                "truth": [rr.Points2D.from_fields(colors=[c], radii=[0.6], labels=[vid], show_labels=True,
                                                  draw_order=[40.0]),
                          rr.Arrows2D.from_fields(colors=[c], radii=[0.12], draw_order=[40.0])],
                "estimate": [rr.Points2D.from_fields(colors=[light], radii=[0.4], draw_order=[35.0]),
                             rr.Arrows2D.from_fields(colors=[light], radii=[0.08], draw_order=[35.0])],
                "trail": [rr.LineStrips2D.from_fields(colors=[c], radii=[0.05], draw_order=[20.0])],
                "plan": [rr.LineStrips2D.from_fields(colors=[light], radii=[0.1], draw_order=[25.0])],
                "neighbour_plans": [rr.LineStrips2D.from_fields(colors=[light], radii=[0.04], draw_order=[24.0])],
                "target": [rr.Points2D.from_fields(colors=[c], radii=[0.3], draw_order=[30.0])],
            }.get(kind, [])
        elif group == "plots" and kind == "vdot_bound":
            style = [rr.SeriesLines(colors=[light], names=[f"{vid} bound"], widths=[1.0])]
        elif group == "plots":
            style = [rr.SeriesLines(colors=[c], names=[vid], widths=[1.5])]
        elif group == "comms":
            src, dst = kind, vid
            style = [rr.SeriesPoints(colors=[self.colour.get(src, (0, 0, 0))], names=[f"{src}→{dst}"],
                                     markers=["circle"], marker_sizes=[3.0])]
        else:
            style = []
        if style:
            self.rec.log(entity, *style, static=True)

    # -- buffered samples ------------------------------------------------------------------------------
    def _add(self, entity: str, kind: str, k: int, t: float, val: Any) -> None:
        rows = self._rows.get(entity)
        if rows is None:
            if entity not in self._styled:
                self._style(entity)
            rows = self._rows[entity] = _Rows(kind)
        elif rows.kind != kind:  # a change of shape (e.g. ψ̂ appears): send what is there first
            self._send(entity, rows)
            rows.kind = kind
            rows.clear()
        rows.append(k, t, val)
        if self._chunk_bytes is not None and rows.nbytes >= self._chunk_bytes:
            self._send(entity, rows)

    def _send(self, entity: str, rows: _Rows) -> None:
        if not rows.ticks:
            return
        idx = [rr.TimeColumn("tick", sequence=np.frombuffer(rows.ticks, dtype=np.int64)),
               rr.TimeColumn("sim_time", duration=np.frombuffer(rows.times, dtype=np.float64))]
        if rows.kind == "scalar":
            cols: Any = rr.Scalars.columns(scalars=rows.values())
        elif rows.kind == "point":
            cols = rr.Points2D.columns(positions=rows.values())
        elif rows.kind == "pose":
            a = rows.values()
            xy = a[:, :2]
            vec = ARROW_M * np.column_stack([np.cos(a[:, 2]), np.sin(a[:, 2])])
            cols = [*rr.Points2D.columns(positions=xy), *rr.Arrows2D.columns(origins=xy, vectors=vec)]
        elif rows.kind == "strip":
            cols = rr.LineStrips2D.columns(strips=rows.vals)
        else:
            raise ValueError(f"unknown row kind {rows.kind!r}")
        self.rec.send_columns(entity, indexes=idx, columns=cols)
        rows.clear()

    def flush_rows(self) -> None:
        for entity, rows in self._rows.items():
            self._send(entity, rows)
        self._last_flush = time.monotonic()

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_s:
            self.flush_rows()

    def _scalar(self, entity: str, k: int, value: float | None) -> None:
        if value is not None and math.isfinite(value):
            self._add(entity, "scalar", k, k * self.tick_s, float(value))

    # -- messages ----------------------------------------------------------------------------------------
    def truth(self, msg: Truth, tick_s: float) -> None:
        k, t = msg.k, msg.k * tick_s
        pos = {}
        for v in msg.vehicles:
            self._add(f"world/truth/{v.vid}", "pose", k, t, (v.x_m, v.y_m, v.psi_rad))
            pos[v.vid] = (v.x_m, v.y_m)
            trail = self._trail.get(v.vid)
            if trail is not None and t >= self._trail_next[v.vid]:
                trail.append((v.x_m, v.y_m))
                self._trail_next[v.vid] = t + TRAIL_DT_S
        self._pos.update(pos)
        self._recent.append((k, pos))
        if t >= self._trail_log_next:
            self._trail_log_next = t + TRAIL_EVERY_S
            for vid, trail in self._trail.items():
                if len(trail) >= 1 and vid in pos:
                    self._add(f"world/trail/{vid}", "strip", k, t, np.asarray([*trail, pos[vid]], dtype=np.float32))
        if self._links:
            self._expire_links(k, t)
        self._maybe_flush()

    def telemetry(self, msg: Telemetry, tick_s: float) -> None:
        k, t = msg.k, msg.k * tick_s
        vid, val = msg.vid, msg.values
        if msg.plan_xy:
            self._add(f"world/plan/{vid}", "strip", k, t, np.asarray(msg.plan_xy, dtype=np.float32))
        for src, plan in msg.neighbour_plans.items():
            if plan:
                self._add(f"world/neighbour_plans/{vid}/{src}", "strip", k, t, np.asarray(plan, dtype=np.float32))
        if "x_ref" in val and "y_ref" in val:
            self._add(f"world/target/{vid}", "point", k, t, (val["x_ref"], val["y_ref"]))
        xh, yh, ph = val.get("x_hat"), val.get("y_hat"), val.get("psi_hat")
        if xh is not None and yh is not None and math.isfinite(xh) and math.isfinite(yh):
            if ph is not None and math.isfinite(ph):
                self._add(f"world/estimate/{vid}", "pose", k, t, (xh, yh, ph))
            else:
                self._add(f"world/estimate/{vid}", "point", k, t, (xh, yh))
        if "gamma" in val:
            self._scalar(f"plots/gamma/{vid}", k, val["gamma"] - (val.get("gamma_offset") or 0.0))
        for key in ("u_c", "vdot", "vdot_bound"):
            if key in val:
                self._scalar(f"plots/{key}/{vid}", k, val[key])
        self._maybe_flush()

    def errors(self, vid: str, k: int, tick_s: float, e_pos: float, cross_track: float) -> None:
        self._scalar(f"plots/error/{vid}", k, e_pos)
        self._scalar(f"plots/cross_track/{vid}", k, cross_track)
        self._maybe_flush()

    def separation(self, k: int, tick_s: float, d_m: float) -> None:
        """The smallest pairwise distance at tick k ([collision])."""
        self._scalar("plots/separation/min", k, d_m)
        self._maybe_flush()

    def fate(self, f: PacketFate) -> None:
        delivered = f.fate == "delivered"
        k_sent = round(f.t_sent_s / self.tick_s)
        self._add(f"comms/{f.src}/{f.dst}", "scalar", k_sent, f.t_sent_s, 1.0 if delivered else 0.0)
        t_event = f.t_delivered_s if delivered and math.isfinite(f.t_delivered_s) else f.t_sent_s
        k_event = round(t_event / self.tick_s)
        a, b = self._positions_at(k_event, f.src), self._positions_at(k_event, f.dst)
        if a is not None and b is not None:
            entity = f"world/links/{f.src}/{f.dst}"
            self.rec.set_time("tick", sequence=k_event)
            self.rec.set_time("sim_time", duration=t_event)
            self.rec.log(entity, rr.LineStrips2D([[a, b]], colors=[DELIVERED_RGB if delivered else LOST_RGB],
                                                 radii=[0.12 if delivered else 0.2], draw_order=[15.0]))
            self._links[entity] = t_event + LINK_HOLD_S
        self._maybe_flush()

    def _positions_at(self, k: int, vid: str) -> tuple[float, float] | None:
        for kk, pos in reversed(self._recent):
            if kk <= k and vid in pos:
                return pos[vid]
        return self._pos.get(vid)

    def _expire_links(self, k: int, t: float) -> None:
        dark = [e for e, until in self._links.items() if t >= until]
        if dark:
            self.rec.set_time("tick", sequence=k)
            self.rec.set_time("sim_time", duration=t)
            for entity in dark:
                self.rec.log(entity, rr.Clear(recursive=False))
                del self._links[entity]

    # -- end ------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Send what is buffered and finish run.rrd (and the stream to the viewer, which stays up)."""
        self.flush_rows()
        try:
            self.rec.flush(timeout_sec=10.0)
        except RuntimeError as exc:  # the live viewer went away (closed by the user): the file is whole
            print(f"recorder: live viewer: {exc}", flush=True)
        self.rec.disconnect()
