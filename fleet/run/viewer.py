"""Rerun viewers of a run: the default blueprint, the viewer processes, and ``fleet view DIR``.

Where it sits: ``fleet run --view`` starts a viewer here (:func:`start_live`, in the CLI process,
before the fleet) and hands its gRPC address to the recorder, whose :class:`fleet.run.rrlog.RunLog`
streams the run to it and to ``run.rrd``; when the run is over the viewer stays open
(:func:`hold_open`) until it is closed or Ctrl-C (``--close-viewer``: stopped at once).
``fleet view DIR`` replays a recorded run.

    fleet view DIR [--view [native|web]] [--web-port N]
                                             open DIR/run.rrd (native where a display exists, else web;
                                             --view as for fleet run); a compare or sweep folder: every run

A viewer is the ``rerun`` binary of the installed rerun-sdk, started directly (not through the
``rerun`` Python wrapper, whose death would leave the binary running) in its own process group
with PR_SET_PDEATHSIG, so that stopping it, or the death of whoever started it, ends it:

- ``web``: ``rerun --serve-web`` hosts a gRPC proxy and the bundled web viewer, both bound to
  127.0.0.1; the browser address is ``http://127.0.0.1:<web port>/?url=<the proxy>``.
- ``native``: the desktop viewer (needs a display), hosting its own gRPC server on 127.0.0.1.

Analytics are off in every viewer started here: each runs with its own XDG config and data folders
(a temporary folder, removed when it stops) in which ``rerun analytics disable`` has been run, so
nothing is written to ``~/.config/rerun`` and nothing is sent.

Nothing here imports rerun at module level (``fleet run`` and ``fleet view`` import this module;
``import rerun`` costs ~1 s): the blueprint builder imports it when called.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

APP_ID = "cpf_fleet"  # the application id of every recording of a run (fleet.run.rrlog)
VIEWER_JSON = "viewer.json"  # written into the run folder once a live viewer is up
PR_SET_PDEATHSIG = 1
READY_TIMEOUT_S = 20.0


class ViewerError(RuntimeError):
    """A viewer could not be started (no binary, no display, port taken…)."""


# -- the default blueprint ---------------------------------------------------------------------------
def build_blueprint(*, cooperative: bool = True, bounds: tuple[float, float, float, float] | None = None,
                    collision: bool = False) -> Any:
    """The default layout: the map on the left; γ − s, the correction speeds, the error norms,
    V̇ against its bound and the message events stacked on the right; time panel on ``sim_time``
    following the newest data. ``bounds`` = (x_min, x_max, y_min, y_max) frames the map."""
    import rerun.blueprint as rrb

    map_kw: dict[str, Any] = {}
    if bounds is not None:
        x0, x1, y0, y1 = bounds
        # the map is drawn with y up (a static flip on world/, see fleet.run.rrlog): the view's y is −y
        map_kw["visual_bounds"] = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-y1, -y0])
    the_map = rrb.Spatial2DView(origin="/", contents=["world/**"], name="map (x right, y up) [m]", **map_kw)
    # every plot shows the run from t = 0 up to the time cursor (rerun's default is a window of
    # ±30 s around the cursor, which hides the start of the run from a live view)
    since_start = rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))
    whole = {"axis_x": rrb.TimeAxis(view_range=since_start),
             "time_ranges": [rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                                  end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))]}
    quiet = {"plot_legend": rrb.PlotLegend(visible=False), **whole}  # colours as on the map; γ − s names them
    plots = [rrb.TimeSeriesView(origin="plots/gamma", name="γ − s: path parameter less formation offset",
                                plot_legend=rrb.PlotLegend(corner="LeftTop"), **whole)]
    if cooperative:
        plots.append(rrb.TimeSeriesView(origin="plots/u_c", name="correction speed ũ_c", **quiet))
    plots += [
        rrb.TimeSeriesView(contents=["plots/error/**", "plots/cross_track/**"],
                           name="error norms |p − p_ref(γ)|, cross-track [m]", **quiet),
        # (a combining dot, as in V̇, is not drawn by the viewer's font)
        rrb.TimeSeriesView(contents=["plots/vdot/**", "plots/vdot_bound/**"],
                           name="dV/dt and its bound (lighter)", **quiet),
    ]
    if collision:  # [collision]: the closest approach of two vehicles (the neighbour plans are on the map)
        plots.append(rrb.TimeSeriesView(origin="plots/separation", name="smallest separation [m]", **quiet))
    if cooperative or collision:
        # one series per link, coloured by its sender; no legend (it would cover the two bands of
        # points); hovering a point names its link src→dst
        plots.append(rrb.TimeSeriesView(origin="comms", name="messages, coloured by sender: 1 delivered, 0 lost",
                                        axis_y=rrb.ScalarAxis(range=(-0.25, 1.25)), **quiet))
    return rrb.Blueprint(
        rrb.Horizontal(the_map, rrb.Vertical(*plots), column_shares=[3, 2]),
        rrb.TimePanel(timeline="sim_time", play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )


def scenario_bounds(sc: Any, margin_m: float = 5.0) -> tuple[float, float, float, float]:
    """Bounding box of the reference paths (over the run's span), the starts and the obstacles."""
    import numpy as np

    boxes = []
    for v in sc.vehicles:
        boxes.append(np.asarray(path_polyline(sc, v)))
        boxes.append(np.asarray([v.start[:2]]))
    for o in sc.obstacles:
        boxes.append(np.asarray([[o.center[0] - o.radius, o.center[1] - o.radius],
                                 [o.center[0] + o.radius, o.center[1] + o.radius]]))
    pts = np.vstack(boxes)
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def path_polyline(sc: Any, v: Any, n: int = 600) -> Any:
    """p_ref(γ) over what the run can reach: a lap of a circle, else 10 m behind the start to
    1.6 × the run's duration (in metres of γ) ahead of it, in the target's direction of travel."""
    import math

    path = v.path.build()
    if v.path.type.value == "circle":
        return path.polyline(v.gamma0, v.gamma0 + 2 * math.pi, n)
    ahead = max(60.0, sc.scenario.duration_s * 1.6)
    if float(v.speed.build().gamma_dot(path, v.gamma0)) < 0:  # a target in decreasing γ: ahead is below γ₀
        return path.polyline(v.gamma0 - ahead, v.gamma0 + 10.0, n)
    return path.polyline(v.gamma0 - 10.0, v.gamma0 + ahead, n)


def blueprint_for(sc: Any | None) -> Any:
    if sc is None:
        return build_blueprint()
    return build_blueprint(cooperative=bool(sc.cooperation.enabled), bounds=scenario_bounds(sc),
                           collision=bool(getattr(sc, "collision", None) and sc.collision.enabled))


# -- viewer processes ----------------------------------------------------------------------------------
def rerun_binary() -> tuple[str, bool]:
    """(path, direct): the rerun binary shipped in the rerun-sdk wheel, else ``rerun`` on PATH
    (the Python wrapper, which starts the binary as its child: ``direct`` is then False)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override, True
    with contextlib.suppress(ImportError):
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe), True
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("no rerun binary: is rerun-sdk installed?")
    return found, False


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_free(port: int) -> bool:
    """Can a server listen on 127.0.0.1:port? (SO_REUSEADDR, as the viewer's server sets it: a port
    in TIME_WAIT after the previous run's viewer is free.)"""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def grpc_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def web_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url(grpc_port), safe='')}"


def _die_with_parent() -> None:  # in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _private_home(exe: str) -> tuple[Path, dict[str, str]]:
    """A temporary XDG config/data home with rerun's analytics disabled, and the env using it."""
    home = Path(tempfile.mkdtemp(prefix="cpf-rerun-"))
    env = dict(os.environ)
    env.update(XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"),
               XDG_CACHE_HOME=str(home / "cache"))
    env.setdefault("RUST_LOG", "warn")
    ok = False
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        ok = subprocess.run([exe, "analytics", "disable"], env=env, stdin=subprocess.DEVNULL,
                            capture_output=True, timeout=20.0).returncode == 0
    cfg = home / "config" / "rerun" / "analytics.json"
    if not ok or not cfg.is_file():  # rerun's own file (re_analytics Config), written by hand
        cfg.parent.mkdir(parents=True, exist_ok=True)
        cfg.write_text(json.dumps({"analytics_enabled": False, "analytics_id": "00000000000000000000000000000000",
                                   "metadata": {}, "config_file_path": str(cfg),
                                   "data_dir_path": str(home / "data" / "rerun" / "analytics")}))
    return home, env


@dataclass
class Viewer:
    """One running viewer process (its own process group)."""

    kind: str  # "native" | "web"
    proc: subprocess.Popen
    grpc_port: int
    web_port: int | None
    home: Path
    log_path: Path | None
    _stopped: bool = field(default=False, repr=False)

    @property
    def grpc_url(self) -> str:
        return grpc_url(self.grpc_port)

    @property
    def url(self) -> str:
        """What to open: the browser address (web) or the gRPC address (native)."""
        return web_url(self.web_port, self.grpc_port) if self.web_port is not None else self.grpc_url

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "url": self.url, "grpc_url": self.grpc_url, "web_port": self.web_port,
                "pid": self.proc.pid}

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 3.0) -> None:
        """TERM the viewer's process group, KILL it after ``timeout_s``; remove its private home."""
        if self._stopped:
            return
        self._stopped = True
        for sig, wait in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=wait)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # anything the binary started
        shutil.rmtree(self.home, ignore_errors=True)


def start_viewer(kind: str, *, web_port: int = 9090, log_path: Path | None = None,
                 ready_timeout_s: float = READY_TIMEOUT_S) -> Viewer:
    """Start an empty viewer and wait until it listens; data comes over gRPC (``grpc_url``).
    ``web`` takes ``web_port`` if it is free, else a free port (the :class:`Viewer` says which)."""
    if kind not in ("native", "web"):
        raise ViewerError(f"unknown viewer kind {kind!r} (native or web)")
    if kind == "native" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerError("the native viewer needs a display (DISPLAY/WAYLAND_DISPLAY unset): use --view web")
    exe, direct = rerun_binary()
    gport = free_port()
    wport = None
    args = [exe, "--bind", "127.0.0.1", "--port", str(gport)]
    if kind == "web":
        wport = web_port if web_port and port_free(web_port) else free_port()
        args += ["--serve-web", "--web-viewer-port", str(wport), "--server-memory-limit", "1GiB"]
    else:
        args += ["--memory-limit", "50%", "--expect-data-soon"]
    home, env = _private_home(exe)
    log_f = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
    try:
        proc = subprocess.Popen(args, env=env, stdin=subprocess.DEVNULL, stdout=log_f, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=_die_with_parent if direct else None)
    except OSError as exc:
        shutil.rmtree(home, ignore_errors=True)
        raise ViewerError(f"could not start {exe}: {exc}") from None
    finally:
        if log_path is not None:
            log_f.close()
    viewer = Viewer(kind, proc, gport, wport, home, log_path)
    deadline = time.monotonic() + ready_timeout_s
    ports = [gport] + ([wport] if wport is not None else [])
    while not all(port_open(p) for p in ports):
        if proc.poll() is not None or time.monotonic() > deadline:
            why = f"exited with code {proc.returncode}" if proc.poll() is not None else "did not start listening"
            viewer.stop()
            raise ViewerError(f"the {kind} viewer {why}" + (f" (see {log_path})" if log_path else ""))
        time.sleep(0.05)
    return viewer


def write_viewer_json(run_dir: Path, viewer: Viewer) -> Path:
    """RUN/viewer.json: how to reach the live viewer (written atomically: readers poll for it)."""
    path = run_dir / VIEWER_JSON
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(viewer.info(), indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def start_live(kind: str, *, web_port: int, run_dir: Path, out: Any = None) -> Viewer:
    """The live viewer of ``fleet run --view``, started by the CLI process before the fleet (it
    owns the viewer, so the viewer outlives the recorder): log in RUN/logs/viewer.log, address
    printed and written to RUN/viewer.json. Raises :class:`ViewerError` (nothing left running)."""
    stream = out or sys.stdout
    logs = Path(run_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    viewer = start_viewer(kind, web_port=web_port, log_path=logs / "viewer.log")
    if kind == "web" and web_port and viewer.web_port != web_port:
        print(f"fleet: port {web_port} is taken; the web viewer is on {viewer.web_port}", file=stream)
    what = "open in a browser" if kind == "web" else "native viewer fed at"
    print(f"fleet: live viewer ({what}): {viewer.url}", file=stream, flush=True)
    write_viewer_json(Path(run_dir), viewer)
    return viewer


def hold_open(viewer: Viewer, out: Any = None) -> None:
    """After the run: keep the viewer up until it is closed (the native window) or the user
    presses Ctrl-C (or the process gets SIGTERM); then stop it. The handlers are in place before
    the line that invites Ctrl-C is printed: a Ctrl-C right after it is an exit, not an interrupt."""
    stream = out or sys.stdout
    how = "close its window or press Ctrl-C" if viewer.kind == "native" else "press Ctrl-C"
    asked: list[int] = []
    old = {s: signal.signal(s, lambda signum, _frame: asked.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"fleet: the run is over; the viewer stays open ({how} to exit)", file=stream, flush=True)
        while not asked and viewer.alive():
            time.sleep(0.1)
    finally:
        for s in old:  # a second Ctrl-C while the viewer stops changes nothing
            signal.signal(s, signal.SIG_IGN)
        viewer.stop()
        for s, h in old.items():
            signal.signal(s, h)


# -- fleet view DIR -------------------------------------------------------------------------------------
def _recordings(target: Path) -> list[tuple[Path, Path | None]]:
    """[(run.rrd, its run folder)] of a run folder, of an .rrd file, or of a folder of runs: every
    ``*/run.rrd`` of a ``fleet compare`` folder, ``runs/*/run.rrd`` of a sweep, by name."""
    if target.is_dir():
        rrd = target / "run.rrd"
        if rrd.is_file():
            return [(rrd, target)]
        runs = sorted(target.glob("*/run.rrd")) or sorted(target.glob("runs/*/run.rrd"))
        if runs:
            return [(r, r.parent) for r in runs]
        if (target / "runs").is_dir():  # a batch (fleet sweep/sensitivity) writes no run.rrd unless asked to
            raise ViewerError(f"{target}: no run.rrd in its runs (a batch records them only with --rrd: "
                              "run it again with --rrd)")
        raise ViewerError(f"{target}: no run.rrd here, nor in its sub-folders (was the run made with --no-rrd?)")
    if target.is_file() and target.suffix == ".rrd":
        return [(target, target.parent)]
    raise ViewerError(f"{target}: not a run folder or an .rrd file")


def _load_scenario(run_dir: Path | None) -> Any:
    if run_dir is None:
        return None
    from fleet.run.folder import RunFolder

    try:
        return RunFolder(run_dir).scenario()
    except Exception:  # an old folder the schema no longer reads: the generic layout will do
        return None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def replay(viewer: Viewer, rrd: Path, blueprint: Any, workdir: Path) -> Any:
    """Send a recorded run to a running viewer (over gRPC, as a live run is; the viewer's own
    file loader keeps a core busy while the file is open). Returns the stream: keep it open
    while the viewer is in use (closing it ends the recording in the viewer's proxy)."""
    import rerun as rr
    from rerun.chunk import RrdReader

    reader = RrdReader(_compacted(rrd, Path(tempfile.mkdtemp(dir=workdir))))
    entries = reader.recordings()
    if not entries:
        raise ViewerError(f"{rrd}: no recording in this file")
    rec = rr.RecordingStream(entries[0].application_id or APP_ID, recording_id=entries[0].recording_id,
                             send_properties=False)
    rec.set_sinks(rr.GrpcSink(viewer.grpc_url), default_blueprint=blueprint)
    rec.send_chunks(reader.store())
    rec.flush(timeout_sec=60.0)
    return rec


def _compacted(rrd: Path, workdir: Path) -> Path:
    """``rerun rrd optimize`` of a recording into ``workdir`` (few large chunks: a viewer takes in a
    recording made of many small chunks, as a live run writes them, slowly); the recording itself
    if that fails."""
    exe, _ = rerun_binary()
    home, env = _private_home(exe)
    out = workdir / rrd.name
    try:
        res = subprocess.run([exe, "rrd", "optimize", str(rrd), "-o", str(out)], stdin=subprocess.DEVNULL,
                             capture_output=True, timeout=300, env=env)
        ok = res.returncode == 0 and out.is_file() and out.stat().st_size > 0
    except (OSError, subprocess.SubprocessError):
        ok = False
    finally:
        shutil.rmtree(home, ignore_errors=True)
    return out if ok else rrd


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


@dataclass(frozen=True)
class ViewOptions:
    """``fleet view DIR [--view [native|web]] [--web-port N]`` (fleet/cli.py parses them)."""

    dir: str  # a run folder, a folder of runs (fleet compare, sweep) or an .rrd file
    view: str = "auto"  # which viewer, as fleet run --view: auto (native where a display exists), native, web
    web_port: int = 9090  # of the web viewer (a free one when it is taken)


def cmd_view(opts: ViewOptions) -> int:
    """``fleet view``: replay the recordings until the viewer is closed or Ctrl-C; the exit code."""
    try:
        runs = _recordings(Path(opts.dir))
    except ViewerError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    kind = opts.view if opts.view != "auto" else ("native" if has_display() else "web")
    viewer = None
    recs: list[Any] = []
    workdir = Path(tempfile.mkdtemp(prefix="cpf-view-"))
    old = {s: signal.signal(s, _interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        viewer = start_viewer(kind, web_port=opts.web_port)
        if kind == "web" and opts.web_port and viewer.web_port != opts.web_port:
            print(f"fleet: port {opts.web_port} is taken; serving on {viewer.web_port}", file=sys.stderr)
        for rrd, run_dir in runs:  # one recording each (its run id); the viewer lists them to switch between
            recs.append(replay(viewer, rrd, blueprint_for(_load_scenario(run_dir)), workdir))
        what = str(runs[0][0]) if len(runs) == 1 else f"{len(runs)} runs of {opts.dir}"
        if kind == "web":
            print(f"fleet: replaying {what}: open {viewer.url}  (Ctrl-C to stop)", flush=True)
        else:
            print(f"fleet: replaying {what} in the native viewer at {viewer.grpc_url} (close it or Ctrl-C to stop)",
                  flush=True)
        while viewer.alive():
            time.sleep(0.2)
        return 0
    except (ViewerError, RuntimeError) as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for rec in recs:  # before the viewer goes, or the stream reports a severed connection
            if viewer is not None and viewer.alive():
                with contextlib.suppress(RuntimeError):
                    rec.flush(timeout_sec=2.0)
            rec.disconnect()
        if viewer is not None:
            viewer.stop()
        shutil.rmtree(workdir, ignore_errors=True)
