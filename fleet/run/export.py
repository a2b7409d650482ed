"""``fleet export RUN``: a run folder as one MCAP file of ROS 2 messages, which Foxglove, the ROS 2
bag tools and PlotJuggler open as they are (docs/outputs.md "MCAP export").

Where it sits: after a run, beside ``fleet report``: it reads only what the run folder holds
(``trace.csv``, ``events.csv``, ``metrics.json``, ``scenario.toml``; :func:`read_folder`) and writes
``RUN/run.mcap`` (or ``--out FILE``) with the libraries ``mcap`` and ``mcap-ros2-support`` (the
optional extra ``export``, imported when an export is asked for): they write the records and encode
every message as CDR from its ``ros2msg`` schema; the schemas are the ``.msg`` definitions shipped
in ``fleet/run/msg/`` (the standard ROS 2 types used and the project's own ``cpf_fleet_msgs``),
each embedded with its dependencies.

Frames: the world frame {I} (x east, y north, angles counter-clockwise from x; docs/model.md) is
ENU, the ROS ``map`` frame as it is; the body frame {B} (surge forward, sway to port) is the ROS
``base_link`` (x forward, y left), so nothing is rotated: ψ is the yaw about z. Times: simulated
time after a fixed epoch, ``EPOCH_UNIX_S`` (2000-01-01T00:00:00Z): a trace row at t has
log time = publish time = header stamp = EPOCH + t, so two exports of one folder are byte-identical.

    fleet export RUN [--format mcap] [--out FILE]   default RUN/run.mcap
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("export")

EPOCH_UNIX_S = 946_684_800  # 2000-01-01T00:00:00Z: t = 0 of every run (not 0: ROS reads a zero stamp as "latest")
EPOCH_NS = EPOCH_UNIX_S * 1_000_000_000
MAP_FRAME = "map"  # {I}, ENU
MSG_DIR = Path(__file__).with_name("msg")
PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
                        "uint32", "int64", "uint64", "string", "wstring"})
EXPORT_MISSING = ("fleet export needs the libraries mcap and mcap-ros2-support: "
                  ".venv/bin/pip install '.[export]' (in the cpf-fleet folder)")
OBSTACLE_HEIGHT_M = 1.0  # the obstacles' cylinders, drawn from z = −0.5 m to 0.5 m
OBSTACLE_RGBA = {"r": 0.55, "g": 0.55, "b": 0.55, "a": 0.6}
PATH_POINTS = 600  # a reference path's poses


class ExportError(RuntimeError):
    """A run folder or an output file the export cannot use (the message names it and the reason)."""


# -- schemas: the .msg definitions and their dependencies ---------------------------------------------------
def msg_text(name: str) -> str:
    """The ``.msg`` definition of ``pkg/msg/Type`` (or ``pkg/Type``) shipped in ``fleet/run/msg/``."""
    pkg, typ = name.split("/")[0], name.split("/")[-1]
    return (MSG_DIR / pkg / f"{typ}.msg").read_text(encoding="utf-8")


def _field_types(text: str) -> list[str]:
    """The complex (non-primitive) field types of a definition, as ``pkg/Type``, in order."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line:  # blank, or a constant
            continue
        base = re.split(r"[\[<]", line.split()[0])[0]
        if base not in PRIMITIVES:
            out.append(base)
    return out


def ros2_schema(name: str) -> str:
    """The ``ros2msg`` schema of ``name``: its definition, then each type it uses (depth first, each
    once) after a line of 80 ``=`` and ``MSG: pkg/Type``, as rosbag2 writes them."""
    parts, seen = [msg_text(name)], set()

    def visit(text: str) -> None:
        for dep in _field_types(text):
            if dep not in seen:
                seen.add(dep)
                dep_text = msg_text(dep)
                parts.append(f"{'=' * 80}\nMSG: {dep}\n{dep_text}")
                visit(dep_text)

    visit(parts[0])
    return "\n".join(p.rstrip("\n") for p in parts) + "\n"


# -- the run folder ----------------------------------------------------------------------------------------------
@dataclass
class RunFolder:
    """What the export reads of a run folder (the trace itself is streamed: :meth:`rows`)."""

    dir: Path
    vehicle_ids: list[str]  # scenario order, then any other id of the trace
    header: list[str]
    scenario: Any = None  # fleet.scenario.config.Scenario, None when scenario.toml is absent or unreadable
    metrics: dict[str, Any] = field(default_factory=dict)
    events: list[dict[str, str]] = field(default_factory=list)  # sorted by t_sent (stable)
    gamma_range: dict[str, tuple[float, float]] = field(default_factory=dict)  # finite γ min, max per vehicle
    ref_points: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # (x_ref, y_ref), no scenario

    def rows(self) -> Iterator[dict[str, str]]:
        """trace.csv's rows in file order (tick, then scenario order), cells as text ('' = not available)."""
        with open(self.dir / "trace.csv", newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            next(reader)
            n = len(self.header)
            for rec in reader:
                if len(rec) == n:  # a run cut mid-write may leave a short last line
                    yield dict(zip(self.header, rec, strict=True))


def read_folder(run_dir: str | Path) -> RunFolder:
    """The run folder's files the export needs (raises :class:`ExportError` naming what is wrong)."""
    try:
        return _read_folder(Path(run_dir))
    except BadCellError as exc:
        raise ExportError(f"{Path(run_dir) / exc.args[0]}: {exc.args[1]}") from None


def _read_folder(d: Path) -> RunFolder:
    if not d.is_dir():
        raise ExportError(f"{d}: no such run folder")
    trace = d / "trace.csv"
    if not trace.is_file():
        raise ExportError(f"{d}: no trace.csv here (a run folder of 'fleet run' is needed)")
    with open(trace, newline="", encoding="utf-8") as f:
        header = next(csv.reader(f), None)
    if not header or not {"t", "vehicle", "x", "y", "psi"} <= set(header):
        raise ExportError(f"{trace}: not a trace.csv (no header with t, vehicle, x, y, psi)")
    folder = RunFolder(dir=d, vehicle_ids=[], header=header)
    if (d / "scenario.toml").is_file():
        from fleet.scenario.config import load_scenario
        from fleet.scenario.schema import ScenarioError

        try:
            folder.scenario = load_scenario(str(d / "scenario.toml"))
        except ScenarioError as exc:  # an older folder the schema no longer reads: no paths, obstacles, noise
            log.warning("%s; exporting without the scenario (no paths from p_ref, no obstacles)", exc)
    seen: list[str] = []
    for row in folder.rows():  # a first pass: the vehicles, the stretch of γ, the reference points
        vid = row["vehicle"]
        if vid not in folder.ref_points:
            seen.append(vid)
            folder.ref_points[vid] = []
        g = _num(row, "gamma")
        if math.isfinite(g):
            lo, hi = folder.gamma_range.get(vid, (g, g))
            folder.gamma_range[vid] = (min(lo, g), max(hi, g))
        if folder.scenario is None and row.get("x_ref") and row.get("y_ref"):
            folder.ref_points[vid].append((_num(row, "x_ref"), _num(row, "y_ref")))
    if not seen:
        raise ExportError(f"{trace}: no rows (the run recorded no outer-loop step)")
    order = list(folder.scenario.vehicle_ids) if folder.scenario is not None else []
    folder.vehicle_ids = [v for v in order if v in seen] + [v for v in seen if v not in order]
    if (d / "metrics.json").is_file():
        try:
            folder.metrics = json.loads((d / "metrics.json").read_text(encoding="utf-8"))
        except ValueError as exc:
            raise ExportError(f"{d / 'metrics.json'}: not JSON ({exc})") from None
    if (d / "events.csv").is_file():
        with open(d / "events.csv", newline="", encoding="utf-8") as f:
            events = [r for r in csv.DictReader(f) if r.get("src") and r.get("dst") and r.get("t_sent")]
        folder.events = sorted(events, key=lambda r: _num(r, "t_sent", "events.csv"))
    return folder


# -- building the messages (plain dicts; the library encodes them from the schema) ------------------------
class BadCellError(ValueError):
    """A cell that is not a number: (file name in the run folder, what is wrong)."""


def _num(row: dict[str, str], name: str, file: str = "trace.csv") -> float:
    """A cell as a float; NaN where the cell is empty or the column absent."""
    text = row.get(name) or ""
    try:
        return float(text) if text else math.nan
    except ValueError:
        raise BadCellError(file, f"column {name}: {text[:40]!r} is not a number") from None


def _flag(row: dict[str, str], name: str) -> bool:
    v = _num(row, name)
    return math.isfinite(v) and v != 0.0


def _code(row: dict[str, str], name: str) -> int:
    v = _num(row, name)
    return int(v) if math.isfinite(v) else -1


def stamp_ns(t_s: float) -> int:
    """Simulated time t [s] as nanoseconds after the Unix epoch: EPOCH + t."""
    return EPOCH_NS + round(t_s * 1e9)


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _header(ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": _time(ns), "frame_id": frame_id}


def yaw_quaternion(psi_rad: float) -> dict[str, float]:
    """The rotation by ψ about z (ENU yaw), with w ≥ 0 (ψ wrapped to (−π, π] first)."""
    half = 0.5 * math.remainder(psi_rad, 2 * math.pi)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def _pose(x: float, y: float, psi: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": yaw_quaternion(psi)}


def _diag6(*d: float) -> list[float]:
    """A 6 × 6 row-major covariance (x, y, z, rotation about x, y, z) with this diagonal."""
    c = [0.0] * 36
    for i, v in enumerate(d):
        c[7 * i] = v
    return c


def _odometry(ns: int, base: str, pose: tuple[float, float, float], twist: tuple[float, float, float],
              pose_cov: list[float] | None = None, twist_cov: list[float] | None = None) -> dict[str, Any]:
    u, v, r = twist
    return {"header": _header(ns, MAP_FRAME), "child_frame_id": base,
            "pose": {"pose": _pose(*pose), "covariance": pose_cov or [0.0] * 36},
            "twist": {"twist": {"linear": {"x": u, "y": v, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": r}},
                      "covariance": twist_cov or [0.0] * 36}}


def topic_name(vid: str) -> str:
    """A vehicle id as a ROS 2 name token: ``-`` becomes ``_``, a leading digit gets a ``v``."""
    name = vid.replace("-", "_")
    return f"v{name}" if name[:1].isdigit() else name


@dataclass(frozen=True)
class Vehicle:
    """One vehicle as the export names it, and what the scenario tells of it."""

    id: str
    ns: str  # topic namespace /<ns>/…
    path: Any = None  # fleet.model.paths.Path, None without the scenario
    sensor_cov: tuple[list[float], list[float]] | None = None  # measured pose's and twist's covariance
    neighbours: tuple[str, ...] = ()  # ids j with a gamma_hat_<j> column in this vehicle's rows

    @property
    def base(self) -> str:
        return f"{self.ns}/base_link"


def _vehicles(folder: RunFolder) -> list[Vehicle]:
    out, names = [], {}
    for vid in folder.vehicle_ids:
        ns = topic_name(vid)
        if ns in names:
            raise ExportError(f"{folder.dir}: vehicles {names[ns]!r} and {vid!r} get the same topic name /{ns}")
        names[ns] = vid
        path = cov = None
        cfg = None
        if folder.scenario is not None:
            try:
                cfg = folder.scenario.vehicle(vid)
            except KeyError:
                cfg = None
        if cfg is not None:
            path = cfg.path.build()
            s = cfg.sensors
            cov = (_diag6(s.sigma2_x_m2, s.sigma2_y_m2, 0.0, 0.0, 0.0, s.sigma2_psi_rad2),
                   _diag6(s.sigma2_u_m2ps2, 0.0, 0.0, 0.0, 0.0, s.sigma2_r_rad2ps2))
        nbrs = tuple(j for j in folder.vehicle_ids if j != vid and f"gamma_hat_{j}" in folder.header)
        out.append(Vehicle(id=vid, ns=ns, path=path, sensor_cov=cov, neighbours=nbrs))
    return out


def _path_poses(folder: RunFolder, v: Vehicle, ns: int) -> list[dict[str, Any]]:
    """p_ref over the stretch of γ the run used (a circle: a whole lap), its tangent as orientation;
    without the scenario, the trace's reference points in order."""
    if v.path is not None and v.id in folder.gamma_range:
        lo, hi = folder.gamma_range[v.id]
        if v.path.kind == "circle":
            hi = max(hi, lo + 2 * math.pi)
        else:
            pad = 0.05 * (hi - lo) + 1e-6
            lo, hi = lo - pad, hi + pad
        import numpy as np

        g = np.linspace(lo, hi, PATH_POINTS)
        xy, heading = v.path.polyline(lo, hi, PATH_POINTS), v.path.heading(g)
        pts = [(float(x), float(y), float(h)) for (x, y), h in zip(xy, heading, strict=True)]
    else:
        xy, pts = folder.ref_points.get(v.id, []), []
        for i, (x, y) in enumerate(xy):  # the heading of the chord through the neighbouring points
            (xa, ya), (xb, yb) = xy[max(i - 1, 0)], xy[min(i + 1, len(xy) - 1)]
            pts.append((x, y, math.atan2(yb - ya, xb - xa)))
    return [{"header": _header(ns, MAP_FRAME), "pose": _pose(x, y, psi)} for x, y, psi in pts]


def _obstacles(folder: RunFolder, ns: int) -> dict[str, Any]:
    markers = []
    for i, ob in enumerate(folder.scenario.obstacles if folder.scenario is not None else ()):
        markers.append({"header": _header(ns, MAP_FRAME), "ns": "obstacles", "id": i, "type": 3, "action": 0,
                        "pose": _pose(float(ob.center[0]), float(ob.center[1]), 0.0),
                        "scale": {"x": 2 * ob.radius, "y": 2 * ob.radius, "z": OBSTACLE_HEIGHT_M},
                        "color": OBSTACLE_RGBA, "frame_locked": False, "text": f"obstacle {i}: r = {ob.radius:g} m"})
    return {"markers": markers}


def row_messages(row: dict[str, str], v: Vehicle, ns: int) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """The (topic, type, message) of one trace row of vehicle ``v`` at ``ns`` (docs/outputs.md "MCAP export")."""
    has = row.get
    t = f"/{v.ns}"
    x, y, psi = _num(row, "x"), _num(row, "y"), _num(row, "psi")
    yield "/tf", "tf2_msgs/msg/TFMessage", {"transforms": [{
        "header": _header(ns, MAP_FRAME), "child_frame_id": v.base,
        "transform": {"translation": {"x": x, "y": y, "z": 0.0}, "rotation": yaw_quaternion(psi)}}]}
    yield f"{t}/odom", "nav_msgs/msg/Odometry", _odometry(
        ns, v.base, (x, y, psi), (_num(row, "u"), _num(row, "v"), _num(row, "r")))
    if has("x_hat"):
        yield f"{t}/odom_estimate", "nav_msgs/msg/Odometry", _odometry(
            ns, v.base, (_num(row, "x_hat"), _num(row, "y_hat"), _num(row, "psi_hat")),
            (_num(row, "u_hat"), _num(row, "v_hat"), _num(row, "r_hat")))
    if has("x_meas"):
        pc, tc = v.sensor_cov or (None, None)
        yield f"{t}/odom_measured", "nav_msgs/msg/Odometry", _odometry(
            ns, v.base, (_num(row, "x_meas"), _num(row, "y_meas"), _num(row, "psi_meas")),
            (_num(row, "u_meas"), math.nan, _num(row, "r_meas")), pc, tc)
    if has("cx_hat"):
        yield f"{t}/current_estimate", "geometry_msgs/msg/Vector3Stamped", {
            "header": _header(ns, MAP_FRAME), "vector": {"x": _num(row, "cx_hat"), "y": _num(row, "cy_hat"), "z": 0.0}}
    if has("x_ref"):
        g = _num(row, "gamma")
        heading = 0.0
        if v.path is not None and math.isfinite(g):
            heading = float(v.path.heading(g)) + (math.pi if _num(row, "gamma_dot") < 0 else 0.0)
        yield f"{t}/reference", "geometry_msgs/msg/PoseStamped", {
            "header": _header(ns, MAP_FRAME), "pose": _pose(_num(row, "x_ref"), _num(row, "y_ref"), heading)}
    if has("u_d"):
        yield f"{t}/cmd_vel", "geometry_msgs/msg/TwistStamped", {
            "header": _header(ns, v.base), "twist": {"linear": {"x": _num(row, "u_d"), "y": 0.0, "z": 0.0},
                                                     "angular": {"x": 0.0, "y": 0.0, "z": _num(row, "r_d")}}}
    for topic, cols in (("cmd_wrench", ("tau_u", "tau_r")), ("wrench_applied", ("tau_u_applied", "tau_r_applied"))):
        if has(cols[0]):
            yield f"{t}/{topic}", "geometry_msgs/msg/WrenchStamped", {
                "header": _header(ns, v.base), "wrench": {"force": {"x": _num(row, cols[0]), "y": 0.0, "z": 0.0},
                                                          "torque": {"x": 0.0, "y": 0.0, "z": _num(row, cols[1])}}}
    if has("gamma"):
        yield f"{t}/gamma", "cpf_fleet_msgs/msg/CPFGamma", {
            "header": _header(ns), "vehicle_id": v.id, "gamma": _num(row, "gamma"),
            "gamma_dot": _num(row, "gamma_dot"), "u_c": _num(row, "u_c"), "v_gamma": _num(row, "v_gamma"),
            "gamma_offset": _num(row, "gamma_offset"), "xi": _num(row, "xi"), "broadcast": _flag(row, "broadcast"),
            "neighbour_ids": list(v.neighbours),
            "gamma_hat": [_num(row, f"gamma_hat_{j}") for j in v.neighbours],
            "info_age_s": [_num(row, f"info_age_{j}") for j in v.neighbours]}
    yield f"{t}/outer_loop", "cpf_fleet_msgs/msg/OuterLoop", {
        "header": _header(ns), "vehicle_id": v.id, "lost": _flag(row, "lost"),
        "position_error_m": _num(row, "e_pos"), "cross_track_m": _num(row, "cross_track"),
        "clearance_m": _num(row, "clearance"), "lyapunov_m2": _num(row, "lyapunov"), "vdot_m2ps": _num(row, "vdot"),
        "vdot_bound_m2ps": _num(row, "vdot_bound"), "vdot_ref_m2ps": _num(row, "vdot_ref"),
        "saturated": _flag(row, "saturated"), "u_bar_mps": _num(row, "u_bar"), "r_bar_radps": _num(row, "r_bar"),
        "slack_m2ps": _num(row, "slack"), "solver_status": _code(row, "solver_status"),
        "iterations": _code(row, "iterations"), "fallback": _flag(row, "fallback")}


def packet_fate(ev: dict[str, str]) -> tuple[int, dict[str, Any]]:
    """An events.csv row as (log time [ns], cpf_fleet_msgs/msg/PacketFate)."""
    ns, t_del, seq = stamp_ns(_num(ev, "t_sent", "events.csv")), _num(ev, "t_delivered", "events.csv"), \
        _num(ev, "seq", "events.csv")
    return ns, {"header": _header(ns), "kind": ev.get("kind") or "gamma", "src": ev["src"], "dst": ev["dst"],
                "seq": int(seq) if math.isfinite(seq) else 0, "fate": ev.get("fate") or "",
                "delivered": ev.get("fate") == "delivered",
                "delivered_stamp": _time(stamp_ns(t_del) if math.isfinite(t_del) else 0),
                "delay_s": _num(ev, "delay_s", "events.csv"), "detail": ev.get("detail") or ""}


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """A JSON object as MCAP metadata (string → string): nested keys joined by ``.``, a string leaf as
    it is, every other leaf as its JSON text (``0.5``, ``true``, ``null``, ``["auv1", "auv2"]``)."""
    out: dict[str, str] = {}
    for k, val in d.items():
        key = f"{prefix}{k}"
        if isinstance(val, dict) and val:
            out.update(flatten(val, key + "."))
        else:
            out[key] = val if isinstance(val, str) else json.dumps(val, sort_keys=True)
    return out


# -- writing ---------------------------------------------------------------------------------------------------
def _libraries() -> Any:
    try:
        from mcap_ros2.writer import Writer
    except ImportError as exc:
        raise ExportError(EXPORT_MISSING) from exc
    return Writer


def export_mcap(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the run folder ``run_dir`` as one MCAP file (default ``run_dir/run.mcap``); its path.

    Raises :class:`ExportError` (one line: the file and the reason) for a folder without a readable
    trace, an output it cannot write, or the extra ``export`` not installed. The file is written
    under a temporary name and renamed at the end: a failed export leaves no partial file."""
    Writer = _libraries()
    folder = read_folder(run_dir)
    out_path = Path(out) if out is not None else folder.dir / "run.mcap"
    if out_path.is_dir():
        raise ExportError(f"{out_path}: is a folder (--out names the .mcap file to write)")
    if not out_path.parent.is_dir():
        raise ExportError(f"{out_path}: no folder {out_path.parent} to write it in")
    vehicles = _vehicles(folder)
    tmp = out_path.with_name(f".{out_path.name}.part")
    try:
        with open(tmp, "wb") as f:
            w = Writer(f)  # zstd-compressed chunks of 1 MiB, CRCs, profile ros2
            _write_file_records(w, folder)
            _write_messages(w, folder, vehicles)
            w.finish()
        os.replace(tmp, out_path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"{out_path}: cannot write ({exc.strerror or exc})") from None
    except BadCellError as exc:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"{folder.dir / exc.args[0]}: {exc.args[1]}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out_path


def _write_messages(w: Any, folder: RunFolder, vehicles: list[Vehicle]) -> None:
    """Every message in log-time order: at t = 0 the obstacles and the reference paths, then per
    trace row its messages, the packet fates interleaved by their t_sent."""
    schemas: dict[str, Any] = {}

    def put(topic: str, typ: str, msg: dict[str, Any], ns: int) -> None:
        if typ not in schemas:
            schemas[typ] = w.register_msgdef(typ, ros2_schema(typ))
        w.write_message(topic, schemas[typ], msg, log_time=ns, publish_time=ns)

    def put_fate(ev: dict[str, str]) -> None:
        ns, fate = packet_fate(ev)
        put("/channel/packets", "cpf_fleet_msgs/msg/PacketFate", fate, ns)

    t0 = stamp_ns(0.0)
    if folder.scenario is not None and folder.scenario.obstacles:
        put("/obstacles", "visualization_msgs/msg/MarkerArray", _obstacles(folder, t0), t0)
    for v in vehicles:
        poses = _path_poses(folder, v, t0)
        if poses:
            put(f"/{v.ns}/path", "nav_msgs/msg/Path", {"header": _header(t0, MAP_FRAME), "poses": poses}, t0)
    by_id = {v.id: v for v in vehicles}
    events, e = folder.events, 0
    for row in folder.rows():
        v = by_id.get(row["vehicle"])
        if v is None or not row.get("x") or not row.get("t"):
            continue
        ns = stamp_ns(_num(row, "t"))
        while e < len(events) and stamp_ns(_num(events[e], "t_sent", "events.csv")) <= ns:
            put_fate(events[e])
            e += 1
        for topic, typ, msg in row_messages(row, v, ns):
            put(topic, typ, msg, ns)
    for ev in events[e:]:
        put_fate(ev)


def _write_file_records(w: Any, folder: RunFolder) -> None:
    """The run's metadata records (``cpf_fleet``: what the file is; ``metrics``: metrics.json
    flattened) and attachments (``metrics.json``, ``scenario.toml``: the files as they are)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        fleet_version = version("cpf-fleet")
    except PackageNotFoundError:
        fleet_version = "unknown"
    m = folder.metrics
    w.add_metadata("cpf_fleet", {
        "exporter": f"cpf-fleet {fleet_version} (fleet export)",
        "run_id": str(m.get("run_id", "")), "scenario": str(m.get("scenario", "")), "seed": str(m.get("seed", "")),
        "status": str(m.get("status", "")), "vehicles": json.dumps(folder.vehicle_ids),
        "epoch": "2000-01-01T00:00:00Z", "epoch_unix_ns": str(EPOCH_NS),
        "time": "simulated: log_time = publish_time = header.stamp = epoch + t [s] of the run",
        "frames": "map = {I}, ENU (x east, y north, yaw counter-clockwise from x); <id>/base_link = {B}, FLU",
    })
    if m:
        w.add_metadata("metrics", flatten(m))
    t0 = stamp_ns(0.0)
    for name, media in (("metrics.json", "application/json"), ("scenario.toml", "application/toml")):
        if (folder.dir / name).is_file():
            w.add_attachment(create_time=0, log_time=t0, name=name, media_type=media,
                             data=(folder.dir / name).read_bytes())


# -- the command ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExportOptions:
    """``fleet export RUN [--format mcap] [--out FILE]``."""

    dir: str
    out: str | None = None
    format: str = "mcap"


def cmd_export(opts: ExportOptions) -> int:
    import time

    start = time.perf_counter()
    try:
        path = export_mcap(opts.dir, opts.out)
    except ExportError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    size = path.stat().st_size
    print(f"{path}  ({size / 1e6:.3g} MB, {time.perf_counter() - start:.2g} s)")
    return 0
