"""Rerun logging of a run (``run.rrd``): entity paths mirror the fleet (DESIGN §Recording).

Used by the recorder. Statics (paths, obstacles) are logged once; poses, plans and signals on
the timelines ``tick`` and ``sim_time``. One recording id per run (the run id).

    world/paths/<vid>      static LineStrips2D of p_ref
    world/obstacles        static LineStrips2D circles
    world/truth/<vid>      Points2D pose (and heading arrow)
    world/plan/<vid>       LineStrips2D predicted horizon (receding-horizon laws)
    world/target/<vid>     Points2D p_ref(γ)
    plots/gamma/<vid>      Scalars γ
    plots/u_c/<vid>        Scalars ũ_c
    plots/error/<vid>      Scalars |p − p_ref(γ)|
    plots/vdot/<vid>       Scalars V̇; plots/vdot_bound/<vid> the enforced bound
    comms/<src>/<dst>      Scalars 1 delivered / 0 lost, at the send time
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr

from fleet.config import Scenario
from fleet.messages import PacketFate, Telemetry, Truth

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127)]


def vehicle_colour(index: int) -> tuple[int, int, int]:
    return PALETTE[index % len(PALETTE)]


class RunLog:
    def __init__(
        self, sc: Scenario, *, run_id: str, path: Path | None = None, stream: rr.RecordingStream | None = None,
        view: str | None = None, web_port: int = 9090,
    ) -> None:
        self.rec = stream or rr.RecordingStream("cpf_fleet", recording_id=run_id)
        if path is not None:
            self.rec.save(str(path))
        self.view, self.web_port = view, web_port  # live viewer: fleet/viewer.py (issue 7)
        self.colour = {v.id: vehicle_colour(i) for i, v in enumerate(sc.vehicles)}
        self._static(sc)

    def _static(self, sc: Scenario) -> None:
        lap = 2 * math.pi
        for v in sc.vehicles:
            path = v.path.build()
            span = lap if v.path.type.value == "circle" else max(60.0, sc.scenario.duration_s * 1.6)
            pts = path.polyline(v.gamma0 - (0.0 if v.path.type.value == "circle" else 10.0), v.gamma0 + span, 600)
            self.rec.log(f"world/paths/{v.id}", rr.LineStrips2D([pts], colors=[self.colour[v.id]], radii=[0.08]),
                         static=True)
        if sc.obstacles:
            th = np.linspace(0, 2 * math.pi, 73)
            strips = [np.column_stack([o.center[0] + o.radius * np.cos(th), o.center[1] + o.radius * np.sin(th)])
                      for o in sc.obstacles]
            self.rec.log("world/obstacles", rr.LineStrips2D(strips, colors=[(80, 80, 80)], radii=[0.15]), static=True)

    def _time(self, k: int, tick_s: float) -> None:
        self.rec.set_time("tick", sequence=k)
        self.rec.set_time("sim_time", duration=k * tick_s)

    def truth(self, msg: Truth, tick_s: float) -> None:
        self._time(msg.k, tick_s)
        for v in msg.vehicles:
            c = self.colour.get(v.vid, (0, 0, 0))
            self.rec.log(f"world/truth/{v.vid}", rr.Points2D([[v.x_m, v.y_m]], colors=[c], radii=[0.6],
                                                              labels=[v.vid]))

    def telemetry(self, msg: Telemetry, tick_s: float) -> None:
        self._time(msg.k, tick_s)
        vid, val = msg.vid, msg.values
        c = self.colour.get(vid, (0, 0, 0))
        if msg.plan_xy:
            self.rec.log(f"world/plan/{vid}", rr.LineStrips2D([list(msg.plan_xy)], colors=[c], radii=[0.1]))
        if "x_ref" in val:
            self.rec.log(f"world/target/{vid}", rr.Points2D([[val["x_ref"], val["y_ref"]]], colors=[c], radii=[0.3]))
        for key, entity in (("gamma", "plots/gamma"), ("u_c", "plots/u_c"), ("vdot", "plots/vdot"),
                            ("vdot_bound", "plots/vdot_bound")):
            if key in val and math.isfinite(val[key]):
                self.rec.log(f"{entity}/{vid}", rr.Scalars([val[key]]))

    def errors(self, vid: str, k: int, tick_s: float, e_pos: float, cross_track: float) -> None:
        self._time(k, tick_s)
        self.rec.log(f"plots/error/{vid}", rr.Scalars([e_pos]))
        self.rec.log(f"plots/cross_track/{vid}", rr.Scalars([cross_track]))

    def fate(self, f: PacketFate) -> None:
        self.rec.set_time("sim_time", duration=f.t_sent_s)
        self.rec.log(f"comms/{f.src}/{f.dst}", rr.Scalars([1.0 if f.fate == "delivered" else 0.0]))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
