"""Scale: N Mares with the L-MPC, ETC consensus on a ring (scenarios/scale-64.toml with its group's
count set to N), whole fleet runs over Zenoh, one OS process per vehicle.

    python bench/bench_scale.py [--n 1,4,16,32,64] [--duration 10] [--py-spy DIR] [--output scale.json]
                                [--compile] [--set KEY=VALUE]… [--scenario NAME --n N]

Per N it runs ``fleet run`` and samples every process of the run from /proc (CPU time per process
and per thread, RSS) every 0.2 s, and reports:

- ``startup_s``: launch → tick 0 (metrics.json, written by the launcher);
- ``wall_ms``: steady wall per tick, from the world's tick-10 mark to its last (world.log);
- ``compute_ms``: the vehicles' own compute per tick, the sum over vehicles of the CPU time of
  ``VehicleCore.step`` (its solver worker thread included: ``step_ms`` in timing.csv), steady
  ticks only;
- ``cpu_ms`` per role (world, channel, recorder, vehicles): process CPU per tick in the same
  window (interpolated between samples), and ``fleet_cpu_ms`` their sum;
- ``overhead``: wall × cores ÷ compute (1 would be every core busy with the vehicles' own work);
- ``rss_mb``: the peak of the summed RSS of every process of the run; ``pss_mb`` the same in PSS
  (a page shared by several processes counted once: the forks of the vehicle fork server);
- ``startup_cpu_s``: the CPU time every process of the run spent before tick 0 (load-independent);
- ``threads``: the CPU per tick of each process kind's threads by name (``comm``), the bus's
  Rust threads included, which a Python profiler does not see.

``--scenario NAME`` measures a bundled scenario (or a scenario file) the same way instead of the
generated Mares (``--n`` then only labels its row).

``--py-spy DIR``: also records one vehicle, the world, the channel and the recorder with py-spy
(collapsed stacks, 50 Hz, ``--native``) for ``--profile-s`` seconds after tick 10 and prints the
top frames by own time. A benchmark, not a test: the machine is shared, so compare numbers of one
invocation, and note the load average printed with each row.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEMPLATE = ROOT / "scenarios" / "scale-64.toml"
MARK = re.compile(r"^world: tick (\d+) starts at unix time ([0-9.]+)$")
CLK = os.sysconf("SC_CLK_TCK")


def scenario_text(n: int) -> str:
    text = TEMPLATE.read_text(encoding="utf-8")
    text, c1 = re.subn(r"(?m)^count = 64\b", f"count = {n}", text)
    text, c2 = re.subn(r'(?m)^name = "scale-64"', f'name = "scale-{n}"', text)
    if n == 1:  # consensus needs two vehicles: one alone runs the same L-MPC without it
        text = re.sub(r"(?m)^enabled = true", "enabled = false", text)
    if not (c1 == c2 == 1):
        raise SystemExit(f"{TEMPLATE}: expected one 'count = 64' and one 'name = \"scale-64\"'")
    return text


def role_of(cmdline: list[str]) -> str | None:
    if "-m" not in cmdline:
        return None
    mod = cmdline[cmdline.index("-m") + 1] if cmdline.index("-m") + 1 < len(cmdline) else ""
    return {"world": "world", "channel": "channel", "vehicle": "vehicle", "fleet.run.recorder": "recorder"}.get(mod)


def _stat_cpu(path: str) -> tuple[str, float] | None:
    try:
        raw = Path(path).read_text()
    except OSError:
        return None
    comm = raw[raw.index("(") + 1:raw.rindex(")")]
    fields = raw[raw.rindex(")") + 2:].split()
    return comm, (int(fields[11]) + int(fields[12])) / CLK  # utime + stime


class Sampler(threading.Thread):
    """Every ``period_s``: the run's processes (children of the launcher), their CPU, threads, RSS."""

    def __init__(self, launcher_pid: int, period_s: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.launcher_pid, self.period_s = launcher_pid, period_s
        self.samples: list[tuple[float, dict[int, float]]] = []  # (unix time, pid → CPU s)
        self.threads: list[tuple[float, dict[tuple[int, str], float]]] = []  # (pid, thread comm) → CPU s
        self.roles: dict[int, str] = {}
        self.peak_rss_mb = 0.0
        self.peak_pss_mb = 0.0
        self.nthreads: dict[int, int] = {}  # the most threads seen at once per process
        self.stop = threading.Event()

    def children(self) -> list[int]:
        """Every descendant of the launcher (the vehicles may be children of its fork server)."""
        parent: dict[int, int] = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
                except OSError:
                    continue
        out, todo = [], [self.launcher_pid]
        while todo:
            p = todo.pop()
            kids = [c for c, pp in parent.items() if pp == p]
            out += kids
            todo += kids
        return out

    def run(self) -> None:
        while not self.stop.is_set():
            t = time.time()
            cpu: dict[int, float] = {}
            thr: dict[tuple[int, str], float] = collections.defaultdict(float)
            rss = 0.0
            for pid in self.children():
                if pid not in self.roles:
                    try:
                        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
                    except OSError:
                        continue
                    role = role_of(cmd)
                    if role is None:
                        continue
                    self.roles[pid] = role
                st = _stat_cpu(f"/proc/{pid}/stat")
                if st is None:
                    continue
                cpu[pid] = st[1]
                with contextlib.suppress(OSError):
                    self.nthreads[pid] = max(self.nthreads.get(pid, 0), len(os.listdir(f"/proc/{pid}/task")))
                try:
                    for tid in os.listdir(f"/proc/{pid}/task"):
                        ts = _stat_cpu(f"/proc/{pid}/task/{tid}/stat")
                        if ts is not None:
                            thr[(pid, re.sub(r"[-_:]?\d+$", "", ts[0]))] += ts[1]
                    rss += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
                except OSError:
                    pass
            self.samples.append((t, cpu))
            self.threads.append((t, dict(thr)))
            self.peak_rss_mb = max(self.peak_rss_mb, rss)
            if len(self.samples) % 10 == 1:  # PSS: shared pages (a fork's) counted once over the fleet
                self.peak_pss_mb = max(self.peak_pss_mb, sum(_pss_mb(p) for p in cpu))
            self.stop.wait(self.period_s)

    def cpu_at(self, pid: int, t: float, series: list[tuple[float, dict]] | None = None, key=None) -> float:
        """Cumulative CPU of ``pid`` (or thread ``key``) at unix time ``t``, linear between samples."""
        series = self.samples if series is None else series
        key = pid if key is None else key
        pts = [(ts, d[key]) for ts, d in series if key in d]
        if not pts:
            return 0.0
        if t <= pts[0][0]:
            return pts[0][1]
        for (t0, c0), (t1, c1) in itertools.pairwise(pts):
            if t0 <= t <= t1:
                return c0 + (c1 - c0) * (t - t0) / (t1 - t0) if t1 > t0 else c1
        return pts[-1][1]


def _pss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def py_spy(pid: int, seconds: float, out: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("py-spy")
    return subprocess.Popen([str(exe), "record", "-p", str(pid), "-d", str(int(seconds)), "-r", "50", "--native",
                             "-f", "raw", "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def top_frames(raw: Path, n: int = 12) -> list[tuple[str, float]]:
    """The frames with the most own samples (a share of all samples) in py-spy's collapsed stacks."""
    own: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        leaf = stack.split(";")[-1]
        own[re.sub(r" \(.*?:\d+\)$", lambda m: m.group(0).split(":")[0] + ")", leaf)] += int(count)
        total += int(count)
    return [(f, c / total) for f, c in own.most_common(n)] if total else []


def run_one(n: int, duration: float, out_root: Path, spy_dir: Path | None, spy_s: float,
            extra: tuple[str, ...] = (), scenario: str | None = None) -> dict:
    if scenario is None:
        scen: Path | str = out_root / f"scale-{n}.toml"
        scen.write_text(scenario_text(n), encoding="utf-8")
    else:
        scen = scenario
    out = out_root / f"run-{n}"
    cmd = [sys.executable, "-m", "fleet.cli", "run", str(scen), "--duration", str(duration), "--out", str(out),
           *extra]
    load = Path("/proc/loadavg").read_text().split()[:3]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = Sampler(proc.pid)
    sampler.start()
    spies: list[subprocess.Popen] = []
    if spy_dir is not None:
        spy_dir.mkdir(parents=True, exist_ok=True)
        started = False
        while proc.poll() is None and not started:
            marks = [MARK.match(ln) for ln in _lines(out / "logs" / "world.log")]
            started = any(m is not None and m.group(1) == "10" for m in marks)
            time.sleep(0.1)
        picked: dict[str, int] = {}
        for pid, role in sorted(sampler.roles.items()):
            picked.setdefault(role, pid)
        for role, pid in picked.items():
            spies.append(py_spy(pid, spy_s, spy_dir / f"{role}-{n}.txt"))
    _stdout, stderr = proc.communicate()
    sampler.stop.set()
    sampler.join()
    for s in spies:
        s.wait()
    if proc.returncode != 0:
        raise SystemExit(f"fleet run (N = {n}) failed: {stderr.strip()[-400:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    marks = {int(m.group(1)): float(m.group(2)) for m in map(MARK.match, _lines(out / "logs" / "world.log")) if m}
    ticks = int(metrics["ticks"])
    k0 = 10
    t10, tend = marks[k0], marks[ticks]
    steady = ticks - k0
    compute_s: dict[str, float] = collections.defaultdict(float)
    for line in (out / "timing.csv").read_text().splitlines()[1:]:
        _t, k, vid, key, value = line.split(",")
        if key == "step_ms" and int(k) >= k0:  # a row holds the steps since the previous one
            compute_s[vid] += float(value) / 1e3
    covered = _covered_ticks(out, k0)
    compute_ms = 1e3 * sum(c / covered[v] for v, c in compute_s.items() if covered.get(v))
    t0 = marks[0]
    startup_cpu_s = sum(sampler.cpu_at(pid, t0) for pid in {p for _, d in sampler.samples for p in d})
    startup_by_role: dict[str, float] = collections.defaultdict(float)
    for pid, role in sampler.roles.items():
        startup_by_role[role] += sampler.cpu_at(pid, t0)
    startup_threads: dict[str, float] = collections.defaultdict(float)
    for key in {k for _, d in sampler.threads for k in d}:
        if sampler.roles.get(key[0]) == "vehicle":
            startup_threads[key[1]] += sampler.cpu_at(0, t0, sampler.threads, key)
    role_cpu: dict[str, float] = collections.defaultdict(float)
    for pid, role in sampler.roles.items():
        role_cpu[role] += sampler.cpu_at(pid, tend) - sampler.cpu_at(pid, t10)
    threads: dict[str, dict[str, float]] = collections.defaultdict(lambda: collections.defaultdict(float))
    keys = {k for _, d in sampler.threads for k in d}
    for key in keys:
        role = sampler.roles.get(key[0])
        if role is not None:
            d = sampler.cpu_at(0, tend, sampler.threads, key) - sampler.cpu_at(0, t10, sampler.threads, key)
            threads[role][key[1]] += 1e3 * d / steady
    cores = os.cpu_count() or 1
    wall_ms = 1e3 * (tend - t10) / steady
    cpu_ms = {r: 1e3 * c / steady for r, c in sorted(role_cpu.items())}
    row = {
        "n": n, "duration_s": duration, "ticks": ticks, "tick_s": 0.05, "loadavg": load,
        "startup_s": metrics.get("startup_s"), "startup_cpu_s": startup_cpu_s,
        "startup_cpu_s_by_role": dict(sorted(startup_by_role.items())),
        "startup_vehicle_threads_cpu_s": dict(sorted(startup_threads.items(), key=lambda kv: -kv[1])),
        "wall_ms": wall_ms,
        "compute_ms": compute_ms,
        "cpu_ms": cpu_ms, "fleet_cpu_ms": sum(cpu_ms.values()),
        "overhead": wall_ms * cores / compute_ms if compute_ms > 0 else float("nan"),
        "realtime_factor": 50.0 / wall_ms, "rss_mb": sampler.peak_rss_mb, "pss_mb": sampler.peak_pss_mb,
        "fleet_cpu_over_compute": sum(cpu_ms.values()) / compute_ms if compute_ms > 0 else float("nan"),
        "threads": {r: dict(sorted(t.items(), key=lambda kv: -kv[1])) for r, t in threads.items()},
        "threads_per_process": _threads_per_process(sampler),
    }
    if spy_dir is not None:
        row["profile"] = {p.stem: top_frames(p) for p in sorted(spy_dir.glob(f"*-{n}.txt")) if p.stat().st_size}
    return row


def _covered_ticks(out: Path, from_tick: int) -> dict[str, int]:
    """Per vehicle, the ticks whose step CPU is in its step_ms rows at k ≥ from_tick (a row holds
    the steps since the vehicle's previous row, so the first kept row covers from the one before)."""
    rows: dict[str, list[int]] = collections.defaultdict(list)
    for line in (out / "timing.csv").read_text().splitlines()[1:]:
        _t, k, vid, key, _v = line.split(",")
        if key == "step_ms":
            rows[vid].append(int(k))
    covered = {}
    for vid, ks in rows.items():
        ks.sort()
        kept = [k for k in ks if k >= from_tick]
        if kept:
            before = [k for k in ks if k < kept[0]]
            covered[vid] = kept[-1] - (before[-1] if before else -1)
    return covered


def _threads_per_process(sampler: Sampler) -> dict[str, float]:
    """Mean over the processes of each kind of the most threads seen at once."""
    counts: dict[str, list[int]] = collections.defaultdict(list)
    for pid, c in sampler.nthreads.items():
        if pid in sampler.roles:
            counts[sampler.roles[pid]].append(c)
    return {r: round(sum(c) / len(c), 1) for r, c in sorted(counts.items())}


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()
    except OSError:
        return []


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="1,4,16,32,64", help="comma-separated fleet sizes")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--py-spy", type=Path, default=None, metavar="DIR", help="profile with py-spy into DIR")
    ap.add_argument("--profile-s", type=float, default=5.0)
    ap.add_argument("--output", default="scale.json")
    ap.add_argument("--compile", action="store_true", help="compiled solvers (fleet run --compile)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to every run's fleet run --set (e.g. 'vehicles.*.mpc.solver=\"rti\"')")
    ap.add_argument("--scenario", default=None, metavar="NAME",
                    help="run this scenario (a bundled name or a file) as it is instead of N Mares; --n then "
                         "only labels the rows (give one value)")
    args = ap.parse_args()
    rows = []
    extra = (*(("--compile",) if args.compile else ()), *(a for kv in args.set for a in ("--set", kv)))
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        for n in [int(x) for x in args.n.split(",")]:
            row = run_one(n, args.duration, Path(tmp), args.py_spy, args.profile_s, extra, args.scenario)
            row["set"], row["compile"] = list(args.set), args.compile
            rows.append(row)
            cpu = " ".join(f"{r} {v:.2f}" for r, v in row["cpu_ms"].items())
            print(f"N={n:3d} load {' '.join(row['loadavg'])}: startup {row['startup_s']:.1f} s "
                  f"({row['startup_cpu_s']:.1f} CPU s), wall "
                  f"{row['wall_ms']:.1f} ms/tick ({row['realtime_factor']:.2f}× real time), compute "
                  f"{row['compute_ms']:.2f} ms, CPU/tick [{cpu}] ms, overhead {row['overhead']:.2f}, fleet CPU/compute "
                  f"{row['fleet_cpu_over_compute']:.2f}, peak RSS {row['rss_mb']:.0f} MB (PSS {row['pss_mb']:.0f} MB), "
                  f"threads/process {row['threads_per_process']}", flush=True)
            by_role = ", ".join(f"{r} {v:.1f}" for r, v in row["startup_cpu_s_by_role"].items())
            print(f"    start-up CPU s by role: {by_role}; vehicles' threads: " + ", ".join(f"{c} {v:.1f}" for c, v in
                                                        list(row["startup_vehicle_threads_cpu_s"].items())[:5]))
            for role, threads in row["threads"].items():
                top = ", ".join(f"{c} {v:.2f}" for c, v in list(threads.items())[:6])
                print(f"    {role} threads (CPU ms per tick): {top}")
            for name, frames in row.get("profile", {}).items():
                print(f"    py-spy {name}: " + "; ".join(f"{f} {100 * s:.0f}%" for f, s in frames[:8]))
    res = ROOT / "bench" / "results"
    res.mkdir(parents=True, exist_ok=True)
    (res / args.output).write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {res / args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
