#!/usr/bin/env python3
"""Screenshot of the live web viewer during a run, taken with headless Chromium (docs/img/).

    python scripts/screenshot_viewer.py [--scenario 4b] [--realtime 1] [--wait 45] [--out docs/img/viewer-4b.png]
    python scripts/screenshot_viewer.py --native [...]     the desktop viewer instead (see below)

It starts ``fleet run SCENARIO --view web --web-port PORT --realtime F`` in a scratch folder, reads
the viewer's address from RUN/viewer.json, opens it in Chromium (Debian's ``chromium`` package:
``apt-get update && apt-get install -y chromium``) without a display, waits ``--wait`` seconds of
wall time while the fleet runs, and saves the page as PNG. Chromium is driven over the DevTools
protocol on a pipe (``--remote-debugging-pipe``: file descriptors 3 and 4, NUL-terminated JSON),
so nothing but the standard library is needed and no debugging port is opened. Everything it
started is stopped at the end (the fleet by SIGINT, Chromium by its process group).

With ``--native`` the run uses ``--view native`` on $DISPLAY (or on an Xvfb started here when
there is none) and the viewer renders the shot itself (rerun's ``ViewerClient.take_screenshot``
over its gRPC port): no browser needed.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  # WebGL on the CPU (SwiftShader): the viewer draws with wgpu on WebGL2 when no GPU is there
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--hide-scrollbars",
                  # keep the page drawing (and so taking in data) while nobody looks at it
                  "--disable-background-timer-throttling", "--disable-backgrounding-occluded-windows",
                  "--disable-renderer-backgrounding"]


class DevTools:
    """The Chrome DevTools protocol over ``--remote-debugging-pipe``."""

    def __init__(self, exe: str, profile: Path, size: tuple[int, int]) -> None:
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()
        def fds() -> None:  # in the child: Chromium reads fd 3 and writes fd 4
            r = fcntl.fcntl(to_chrome_r, fcntl.F_DUPFD, 10)  # out of the way of 3 and 4 first
            w = fcntl.fcntl(from_chrome_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        args = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
                "--remote-debugging-pipe", "about:blank"]
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, preexec_fn=fds, pass_fds=(3, 4),
                                     start_new_session=True)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            chunk = os.read(self._from_chrome, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        raise TimeoutError(method)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.call("Browser.close", timeout_s=5.0)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=5.0)
        for fd in (self._to_chrome, self._from_chrome):
            with contextlib.suppress(OSError):
                os.close(fd)


def screenshot(url: str, out: Path, *, wait_s: float, size: tuple[int, int], exe: str) -> None:
    profile = Path(tempfile.mkdtemp(prefix="cpf-chromium-"))  # a new empty profile every time
    dt = DevTools(exe, profile, size)
    try:
        target = dt.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = dt.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        dt.call("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1], "deviceScaleFactor": 1,
                                                       "mobile": False}, session)
        dt.call("Page.enable", session=session)
        dt.call("Page.bringToFront", session=session)
        dt.call("Page.navigate", {"url": url}, session)
        time.sleep(wait_s)
        # a software-rendered viewer on a busy machine can take a while to deliver a frame
        png = dt.call("Page.captureScreenshot", {"format": "png"}, session, timeout_s=300.0)["data"]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base64.b64decode(png))
    finally:
        dt.close()
        shutil.rmtree(profile, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="4b")
    ap.add_argument("--realtime", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--wait", type=float, default=45.0, help="wall seconds between opening the page and the shot")
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--size", default="1600x1000", help="window size WxH")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "viewer-4b.png"))
    ap.add_argument("--keep", default=None, metavar="DIR", help="run in DIR and keep it (default: a scratch folder)")
    ap.add_argument("--url", default=None, help="shoot this viewer address instead of starting a run")
    ap.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser") or "chromium")
    ap.add_argument("--native", action="store_true", help="the desktop viewer (on $DISPLAY or an Xvfb), no browser")
    args = ap.parse_args(argv)
    if args.native:
        return native(args)
    if shutil.which(args.chromium) is None and not Path(args.chromium).is_file():
        print("screenshot: no chromium (apt-get update && apt-get install -y chromium)", file=sys.stderr)
        return 2
    size = tuple(int(x) for x in args.size.lower().split("x"))
    if args.url:  # a viewer that is already up (e.g. fleet view DIR --web)
        screenshot(args.url, Path(args.out), wait_s=args.wait, size=size, exe=args.chromium)
        print(f"screenshot: wrote {args.out}")
        return 0
    scratch = None if args.keep else Path(tempfile.mkdtemp(prefix="cpf-shot-"))
    run_dir = Path(args.keep) if args.keep else scratch / "run"
    fleet = [sys.executable, "-m", "fleet.cli", "run", args.scenario, "--out", str(run_dir), "--view", "web",
             "--web-port", str(args.web_port), "--realtime", str(args.realtime)]
    if args.duration is not None:
        fleet += ["--duration", str(args.duration)]
    proc = subprocess.Popen(fleet, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        viewer_json = run_dir / "viewer.json"
        deadline = time.monotonic() + 120.0
        while not viewer_json.is_file():
            if proc.poll() is not None or time.monotonic() > deadline:
                print(f"screenshot: the run gave no viewer address:\n{proc.stdout.read() if proc.stdout else ''}",
                      file=sys.stderr)
                return 1
            time.sleep(0.1)
        url = json.loads(viewer_json.read_text())["url"]
        print(f"screenshot: {url} (waiting {args.wait:g} s)", flush=True)
        screenshot(url, Path(args.out), wait_s=args.wait, size=size, exe=args.chromium)
        print(f"screenshot: wrote {args.out}")
        return 0
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)  # the launcher stops and reaps the fleet
            try:
                proc.wait(timeout=60.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def native(args: argparse.Namespace) -> int:
    from rerun.experimental import ViewerClient

    env, xvfb = dict(os.environ), None
    scratch = None if args.keep else Path(tempfile.mkdtemp(prefix="cpf-shot-"))
    run_dir = Path(args.keep) if args.keep else scratch / "run"
    proc = None
    try:
        if not env.get("DISPLAY"):
            if shutil.which("Xvfb") is None:
                print("screenshot: no display and no Xvfb (apt-get install -y xvfb)", file=sys.stderr)
                return 2
            w, h = args.size.lower().split("x")
            xvfb = subprocess.Popen(["Xvfb", ":97", "-screen", "0", f"{w}x{h}x24", "-nolisten", "tcp"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            env["DISPLAY"] = ":97"
            time.sleep(1.0)
        cmd = [sys.executable, "-m", "fleet.cli", "run", args.scenario, "--out", str(run_dir), "--view", "native",
               "--realtime", str(args.realtime)]
        if args.duration is not None:
            cmd += ["--duration", str(args.duration)]
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        deadline = time.monotonic() + 120.0
        while not (run_dir / "viewer.json").is_file():
            if proc.poll() is not None or time.monotonic() > deadline:
                print(f"screenshot: the run gave no viewer address: {proc.stderr.read()}", file=sys.stderr)
                return 1
            time.sleep(0.1)
        info = json.loads((run_dir / "viewer.json").read_text())
        print(f"screenshot: native viewer at {info['grpc_url']} (waiting {args.wait:g} s)", flush=True)
        time.sleep(args.wait)
        png = ViewerClient.connect(info["grpc_url"]).take_screenshot()
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_bytes(png)
        print(f"screenshot: wrote {args.out}")
        return 0
    finally:
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait(timeout=10)
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
