"""Does the live viewer keep pace with a run at real time? ``fleet run SCENARIO --realtime 1 --view``.

    python bench/bench_viewer_pace.py [--scenario 4b] [--duration 60] [--kind native,web] [--repeats 1] [--load N]

The run's own clock is the reference: a Zenoh subscriber on the run's truth key (bus.json) keeps
the world's newest tick k, i.e. sim time k · tick_s, as the world publishes it. Against it:

- ``native``: the desktop viewer, on this machine's display or on an Xvfb the bench starts
  (rendered by Mesa's lavapipe where there is no GPU). Every 0.5 s rerun's viewer-control API
  (``rerun.experimental.ViewerClient.get_state``) gives the newest sim_time the viewer holds
  (**data lag** = run time − that) and where its time cursor stands (**cursor lag**).
- ``web``: the web viewer rendered by headless Chromium (software WebGL), driven over the DevTools
  protocol (scripts/screenshot_viewer.py). Every 5 s a screenshot; the cursor's time is read off the
  time panel by tesseract (Debian: tesseract-ocr); the run's time is taken just before and just
  after the capture, and the lag is given at the midpoint (± half the capture's span).

A lag that stays flat over the run is a viewer keeping pace (it trails by the recorder's batching,
FLUSH_LIVE_S = 1 s, plus transport); one that grows is a viewer falling behind. Writes medians,
p95, maxima and the lag's drift (last third − first third) to bench/results/viewer_pace.json.
``--load N`` runs N busy loops beside it, for the viewer on a machine that is busy with other work.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import importlib.util
import io
import json
import os
import re
import select
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CURSOR_RE = re.compile(r"\+\s*(?:(\d+)\s*m\s*)?(\d+(?:[.,]\d+)?)\s*s")


class RunClock:
    """The world's newest tick, off the bus (the run's truth key), with the wall time it came."""

    def __init__(self, run_dir: Path, tick_s: float) -> None:
        import zenoh

        from fleet.bus.keys import Keys
        from fleet.bus.messages import Truth, decode
        from fleet.bus.session import zenoh_config

        bus = json.loads((run_dir / "bus.json").read_text())
        self.tick_s, self.k, self.first_wall = tick_s, -1, None
        self._lock = threading.Lock()
        creds = run_dir / "credentials" / "observer-observer.json"  # a listener's credentials (docs/keys.md §Trust)
        self.session = zenoh.open(zenoh_config(listen=[], connect=[bus["endpoint"]],
                                               credentials=json.loads(creds.read_text()) if creds.is_file() else None))

        def on_truth(sample) -> None:
            with contextlib.suppress(Exception):
                msg = decode(bytes(sample.payload.to_bytes()), Truth)
                with self._lock:
                    if msg.k > self.k:
                        self.k = msg.k
                        if self.first_wall is None:
                            self.first_wall = time.monotonic()

        self.sub = self.session.declare_subscriber(Keys(bus["run_id"]).truth, on_truth)

    def now_s(self) -> float | None:
        with self._lock:
            return self.k * self.tick_s if self.k >= 0 else None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
            self.session.close()


def start_xvfb() -> tuple[subprocess.Popen, str]:
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(w)
    number = b""
    deadline = time.monotonic() + 20.0
    while not number.endswith(b"\n") and time.monotonic() < deadline:
        if select.select([r], [], [], 0.5)[0]:
            chunk = os.read(r, 16)
            if not chunk:
                break
            number += chunk
    os.close(r)
    if not number.strip():
        raise RuntimeError("Xvfb did not start")
    return proc, f":{number.decode().strip()}"


def devtools_module():
    spec = importlib.util.spec_from_file_location("screenshot_viewer", ROOT / "scripts" / "screenshot_viewer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def read_cursor_s(png: bytes) -> float | None:
    """The time in the time panel's box (bottom right of the web viewer), by OCR."""
    from PIL import Image

    img = Image.open(io.BytesIO(png))
    w, h = img.size
    crop = img.crop((w - 260, h - 30, w, h)).resize((520, 60))
    with tempfile.NamedTemporaryFile(suffix=".png") as f:
        crop.save(f.name)
        res = subprocess.run(["tesseract", f.name, "-", "--psm", "7"], capture_output=True, text=True, timeout=30)
    m = CURSOR_RE.search(res.stdout)
    if not m:
        return None
    return 60.0 * int(m.group(1) or 0) + float(m.group(2).replace(",", "."))


def summarise(samples: list[tuple[float, float]]) -> dict[str, float]:
    """samples: (run time [s], lag [s])."""
    lags = sorted(lag for _, lag in samples)
    if not lags:
        return {"samples": 0}
    third = max(1, len(samples) // 3)
    first = statistics.median(lag for _, lag in samples[:third])
    last = statistics.median(lag for _, lag in samples[-third:])
    return {"samples": len(lags), "median_s": statistics.median(lags), "p95_s": lags[int(0.95 * (len(lags) - 1))],
            "max_s": lags[-1], "drift_s": last - first, "first_third_median_s": first,
            "last_third_median_s": last}


def one_run(kind: str, scenario: str, duration: float, work: Path, env: dict[str, str]) -> dict:
    from fleet.scenario.config import load_scenario

    tick_s = load_scenario(scenario).time.tick_s
    out = work / f"{kind}-run"
    cmd = [sys.executable, "-m", "fleet.cli", "run", scenario, "--duration", str(duration), "--realtime", "1",
           "--out", str(out), "--view", kind, "--close-viewer"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    clock = browser = None
    data: list[tuple[float, float]] = []
    cursor: list[tuple[float, float]] = []
    spans: list[float] = []
    unread = 0
    try:
        deadline = time.monotonic() + 120
        while not ((out / "viewer.json").is_file() and (out / "bus.json").is_file()):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{kind}: no viewer: {proc.stderr.read() if proc.stderr else ''}")
            time.sleep(0.1)
        info = json.loads((out / "viewer.json").read_text())
        clock = RunClock(out, tick_s)
        if kind == "native":
            from rerun.experimental import ViewerClient

            client = ViewerClient.connect(info["grpc_url"])
        else:
            sv = devtools_module()
            profile = Path(tempfile.mkdtemp(prefix="cpf-pace-chromium-"))
            browser = sv.DevTools(shutil.which("chromium"), profile, (1600, 1000))
            target = browser.call("Target.createTarget", {"url": "about:blank"})["targetId"]
            session = browser.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            browser.call("Emulation.setDeviceMetricsOverride", {"width": 1600, "height": 1000,
                                                                "deviceScaleFactor": 1, "mobile": False}, session)
            browser.call("Page.enable", session=session)
            browser.call("Page.navigate", {"url": info["url"]}, session)
        period = 0.5 if kind == "native" else 5.0
        while proc.poll() is None and not (out / "metrics.json").is_file():
            time.sleep(period)
            t_a = clock.now_s()
            if t_a is None or t_a < 2.0:  # the first seconds: the viewer is still starting
                continue
            if kind == "native":
                with contextlib.suppress(Exception):
                    state = client.get_state()
                    t_run = clock.now_s()
                    rec = next((r for r in state.recordings if r.store_id.startswith("Recording:cpf_fleet:")), None)
                    if rec is not None:
                        end = next((t.end for t in rec.timelines if t.name == "sim_time"), None)
                        if end is not None:
                            data.append((t_run, t_run - end / 1e9))
                        if rec.current_time is not None and rec.current_timeline == "sim_time":
                            cursor.append((t_run, t_run - rec.current_time / 1e9))
            else:
                png = base64.b64decode(browser.call("Page.captureScreenshot", {"format": "png"}, session,
                                                    timeout_s=120)["data"])
                t_b = clock.now_s()
                shown = read_cursor_s(png)
                if shown is None:
                    unread += 1
                    continue
                cursor.append(((t_a + t_b) / 2, (t_a + t_b) / 2 - shown))
                spans.append(t_b - t_a)
        proc.wait(timeout=120)
    finally:
        if browser is not None:
            browser.close()
        if clock is not None:
            clock.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=60)
    res = {"kind": kind, "cursor_lag": summarise(cursor)}
    if kind == "native":
        res["data_lag"] = summarise(data)
    else:
        res["capture_span_median_s"] = statistics.median(spans) if spans else None
        res["unreadable_shots"] = unread
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="4b")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--kind", default="native,web", help="comma-separated: native, web")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--load", type=int, default=0, metavar="N",
                    help="N busy-looping processes beside the run (a loaded machine; default none)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "viewer_pace.json"))
    args = ap.parse_args()
    kinds = [k.strip() for k in args.kind.split(",") if k.strip()]
    results: list[dict] = []
    xvfb = None
    env = dict(os.environ)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        if "native" in kinds and not env.get("DISPLAY"):
            xvfb, env["DISPLAY"] = start_xvfb()
        if "web" in kinds and (shutil.which("chromium") is None or shutil.which("tesseract") is None):
            print("pace: web needs chromium and tesseract (apt-get install chromium tesseract-ocr)", file=sys.stderr)
            return 2
        with tempfile.TemporaryDirectory(prefix="cpf-pace-") as tmp:
            for i in range(args.repeats):
                for kind in kinds:
                    r = one_run(kind, args.scenario, args.duration, Path(tmp) / str(i), env)
                    r["repeat"] = i
                    results.append(r)
                    print(json.dumps(r), flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        if xvfb is not None:
            xvfb.terminate()
            xvfb.wait(timeout=10)
    report = {"scenario": args.scenario, "duration_s": args.duration, "realtime": 1.0, "load": args.load,
              "runs": results}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    for kind in kinds:
        rs = [r for r in results if r["kind"] == kind]
        med = statistics.median(r["cursor_lag"].get("median_s", float("nan")) for r in rs)
        drift = statistics.median(r["cursor_lag"].get("drift_s", float("nan")) for r in rs)
        extra = ""
        if kind == "native":
            data = statistics.median(r["data_lag"].get("median_s", float("nan")) for r in rs)
            extra = f", data lag median {data:.2f} s"
        print(f"pace {kind}: cursor lag median {med:.2f} s, drift over the run {drift:+.2f} s{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
