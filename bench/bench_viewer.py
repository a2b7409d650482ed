"""What the live viewer costs the fleet: whole runs with and without ``--view web``.

    python bench/bench_viewer.py [--scenario 3a] [--duration 60] [--repeats 5] [--browser] [--native]

Each repeat runs ``fleet run SCENARIO --duration S`` twice, interleaved: as-is (the recorder writes
run.rrd) and with ``--view web`` (the recorder also streams to a rerun web viewer on 127.0.0.1).
With ``--browser`` a third run opens the viewer's page in headless Chromium for the whole run (the
web viewer then renders on the same cores, in software); with ``--native`` another runs the desktop
viewer (on $DISPLAY, else on an Xvfb started here; lavapipe renders it on the CPU). The measure is
the world's lockstep wall time per tick, ``wall_per_tick_ms`` in metrics.json; the report gives
medians and the ratio view / no view (the acceptance bound is < 1.20). Because wall time on a shared machine moves with
whatever else runs there, it also samples the CPU seconds of the recorder, the viewer and the rest
of the fleet from /proc (a measure other load does not change). Writes bench/results/viewer.json.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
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
BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=1600,1000"]


class CpuSampler:
    """CPU seconds (user + system) of the run's processes, sampled from /proc while they live: the
    recorder, the rest of the fleet (world, channel, vehicles; their command lines name the run
    folder) and the viewer (its pid from viewer.json). Independent of other load on the machine."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.last: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._tck = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _find(self) -> dict[int, str]:
        found = {}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) in self.last:
                continue
            with contextlib.suppress(OSError):
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                if str(self.out) in cmd and " -m " in cmd:
                    found[int(d.name)] = "recorder" if "fleet.run.recorder" in cmd else "fleet"
        with contextlib.suppress(OSError, ValueError, KeyError):
            found[json.loads((self.out / "viewer.json").read_text())["pid"]] = "viewer"
        return found

    def _loop(self) -> None:
        n = 0
        while not self._stop.is_set():
            if n % 10 == 0:  # new processes appear during start-up
                for pid, role in self._find().items():
                    self.last.setdefault(pid, (role, 0.0))
            for pid, (role, _) in list(self.last.items()):
                with contextlib.suppress(OSError, IndexError, ValueError):
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    self.last[pid] = (role, (int(fields[11]) + int(fields[12])) / self._tck)
            n += 1
            self._stop.wait(0.1)

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        cpu: dict[str, float] = {"recorder": 0.0, "fleet": 0.0, "viewer": 0.0}
        for role, sec in self.last.values():
            cpu[role] += sec
        return cpu


def fleet_run(scenario: str, duration: float, out: Path, *, view: str | None, browser: str | None = None,
              web_port: int = 9090, env: dict[str, str] | None = None) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "run", scenario, "--duration", str(duration), "--out", str(out)]
    if view == "web":
        cmd += ["--view", "web", "--web-port", str(web_port), "--close-viewer"]
    elif view == "native":
        cmd += ["--view", "native", "--close-viewer"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    sampler = CpuSampler(out)
    chrome = None
    profile = None
    try:
        if browser is not None:
            deadline = time.monotonic() + 60.0
            while not (out / "viewer.json").is_file() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            if (out / "viewer.json").is_file():
                url = json.loads((out / "viewer.json").read_text())["url"]
                profile = tempfile.mkdtemp(prefix="cpf-bench-chromium-")
                chrome = subprocess.Popen([browser, *BROWSER_FLAGS, f"--user-data-dir={profile}", url],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        _, err = proc.communicate()
    finally:
        cpu = sampler.stop()
        if chrome is not None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(chrome.pid, sig)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    chrome.wait(timeout=5.0)
                    break
        if profile:
            shutil.rmtree(profile, ignore_errors=True)
    if proc.returncode != 0:
        raise SystemExit(f"fleet run failed ({' '.join(cmd)}): {err.strip()}")
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["cpu_s"] = cpu
    return metrics


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="3a")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--browser", action="store_true", help="also: the web viewer open in headless Chromium")
    ap.add_argument("--native", action="store_true", help="also: the native viewer (on $DISPLAY, else an Xvfb)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "viewer.json"))
    args = ap.parse_args()
    browser = shutil.which("chromium") if args.browser else None
    if args.browser and browser is None:
        raise SystemExit("--browser needs chromium (apt-get update && apt-get install -y chromium)")
    modes = ["no_view", "view_web"] + (["view_web_browser"] if browser else [])
    modes += ["view_native"] if args.native else []
    env, xvfb = dict(os.environ), None
    if args.native and not env.get("DISPLAY"):
        xvfb = subprocess.Popen(["Xvfb", ":96", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        env["DISPLAY"] = ":96"
        time.sleep(1.0)
    per_tick: dict[str, list[float]] = {m: [] for m in modes}
    rtf: dict[str, list[float]] = {m: [] for m in modes}
    cpu: dict[str, dict[str, list[float]]] = {m: {"recorder": [], "viewer": [], "fleet": []} for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for mode in modes:
                view = None if mode == "no_view" else ("native" if mode == "view_native" else "web")
                m = fleet_run(args.scenario, args.duration, Path(tmp) / f"{mode}-{i}", view=view,
                              browser=browser if mode == "view_web_browser" else None, web_port=args.web_port,
                              env=env)
                per_tick[mode].append(m["wall_per_tick_ms"])
                rtf[mode].append(m["realtime_factor"])
                for role, sec in m["cpu_s"].items():
                    cpu[mode][role].append(sec)
                print(f"repeat {i + 1}/{args.repeats} {mode:>17}: wall_per_tick_ms={m['wall_per_tick_ms']:.3f} "
                      f"realtime_factor={m['realtime_factor']:.2f} cpu_s recorder={m['cpu_s']['recorder']:.2f} "
                      f"viewer={m['cpu_s']['viewer']:.2f} rest={m['cpu_s']['fleet']:.2f}", flush=True)
    if xvfb is not None:
        xvfb.terminate()
        xvfb.wait(timeout=10)
    med = statistics.median
    base = med(per_tick["no_view"])
    result = {
        "scenario": args.scenario,
        "duration_s": args.duration,
        "repeats": args.repeats,
        "cpus": os.cpu_count(),
        "wall_per_tick_ms": {m: v for m, v in per_tick.items()},
        "wall_per_tick_ms_median": {m: med(v) for m, v in per_tick.items()},
        "realtime_factor_median": {m: med(v) for m, v in rtf.items()},
        "ratio_to_no_view": {m: med(v) / base for m, v in per_tick.items() if m != "no_view"},
        "cpu_s_median": {m: {role: med(v) for role, v in roles.items()} for m, roles in cpu.items()},
        "load_average_at_end": os.getloadavg(),
        "bound": 1.20,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    for m in modes:
        ratio = "" if m == "no_view" else f"  ratio {result['ratio_to_no_view'][m]:.3f}"
        c = result["cpu_s_median"][m]
        print(f"{m:>17}: median wall_per_tick_ms {result['wall_per_tick_ms_median'][m]:.3f}{ratio}; median CPU s: "
              f"recorder {c['recorder']:.2f}, viewer {c['viewer']:.2f}, world+channel+vehicles {c['fleet']:.2f}")
    print(f"wrote {args.out}")
    return 0 if result["ratio_to_no_view"]["view_web"] < result["bound"] else 1


if __name__ == "__main__":
    sys.exit(main())
