"""Peak resident memory of the recorder process against the run's duration.

    python bench/bench_recorder_memory.py [--scenario 5] [--factors 1,10] [--controller NAME] [--no-rrd]

Runs ``fleet run SCENARIO --duration F·T`` (T the scenario's duration) for every factor F, real
processes over Zenoh, and samples the recorder's ``VmHWM`` (its peak resident set, file-backed
pages included) from ``/proc/PID/status`` every 20 ms until it exits; the last sample is its peak
(finalize, where the metrics are computed, takes far longer than 20 ms). Prints one line per run
(rows written, peak RSS, the per-row slope between runs) and writes
``bench/results/recorder_memory.json``. A bounded recorder has the same peak at every factor (the
acceptance: 10× within 10 % of 1×). A run of scenario 5 at 10× is 2700 s simulated, ~10+ min of wall.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from fleet.scenario.config import load_scenario


def _recorder_pid(out: Path) -> int | None:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"fleet.run.recorder" in cmd and str(out).encode() in cmd:
            return int(d.name)
    return None


def _hwm_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def measure(scenario: str, duration_s: float, out: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "run", scenario, "--duration", f"{duration_s:g}", "--out", str(out),
           "-q", *extra]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peak = {"kib": 0}

    def sample() -> None:
        pid = None
        while proc.poll() is None and pid is None:
            pid = _recorder_pid(out)
            time.sleep(0.02)
        while pid is not None:
            hwm = _hwm_kib(pid)
            if hwm is None:
                break
            peak["kib"] = max(peak["kib"], hwm)
            time.sleep(0.02)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    text, _ = proc.communicate()
    th.join(timeout=5)
    rows = 0
    if (out / "trace.csv").exists():
        with open(out / "trace.csv", encoding="utf-8") as f:
            rows = sum(1 for _ in f) - 1
    return {"duration_s": duration_s, "exit_code": proc.returncode, "trace_rows": rows,
            "recorder_peak_rss_mb": peak["kib"] / 1024, "wall_s": time.monotonic() - t0,
            "last_line": text.strip().splitlines()[-1] if text.strip() else ""}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="5")
    ap.add_argument("--factors", default="1,10", help="comma-separated multiples of the scenario's duration")
    ap.add_argument("--controller", default=None, help="outer loop of every vehicle (default: the scenario's)")
    ap.add_argument("--no-rrd", action="store_true", help="do not write run.rrd (default: written, as fleet run does)")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "recorder_memory.json"))
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    extra = (["--no-rrd"] if args.no_rrd else []) + (["--controller", args.controller] if args.controller else [])
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-recmem-") as tmp:
        for f in (float(x) for x in args.factors.split(",")):
            r = measure(args.scenario, f * sc.scenario.duration_s, Path(tmp) / f"x{f:g}", extra)
            r["factor"] = f
            results.append(r)
            print(f"×{f:g}: {r['duration_s']:g} s simulated, {r['trace_rows']} trace rows, recorder peak RSS "
                  f"{r['recorder_peak_rss_mb']:.1f} MB (exit {r['exit_code']}, {r['wall_s']:.0f} s wall)", flush=True)
    if len(results) > 1:
        a, b = results[0], results[-1]
        grown_kb = (b["recorder_peak_rss_mb"] - a["recorder_peak_rss_mb"]) * 1024
        slope = grown_kb / max(1, b["trace_rows"] - a["trace_rows"])
        ratio = b["recorder_peak_rss_mb"] / a["recorder_peak_rss_mb"]
        print(f"×{b['factor']:g} / ×{a['factor']:g}: {ratio:.3f} of the peak; {slope:.3f} KB per trace row")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    summary = {"scenario": args.scenario, "rrd": not args.no_rrd, "runs": results}
    Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
