"""``fleet sweep|sensitivity --cluster ADDRESS``: a batch's runs as tasks on a Dask cluster.

Where it sits: beside :class:`fleet.analysis.experiments.BatchRunner`, which plans, shows
progress, handles Ctrl-C and writes the summary exactly as for a local batch; only where a run
executes changes. Each run is one task (:func:`run_on_worker`) that executes ``fleet run … --out
TMP`` on a worker (a child process, as locally), and returns the run folder's files and what
``fleet run`` printed; the batch writes them into ``DIR/runs/<name>/`` and ``DIR/logs/<name>.log``,
and from there everything is the local code path (same ``metrics.json`` reading, same rows).

Stopping: the batch's Ctrl-C (or ``--run-timeout``) sets a Dask :class:`distributed.Event` the
tasks poll; each then sends SIGINT to its ``fleet run`` (whose launcher aborts its fleet and
still writes its folder) and SIGKILL after the same grace period as locally; a second Ctrl-C
sets the kill event. A worker that dies mid-run turns the run into a failed row (Dask's own
retries aside). Needs the optional extra: ``pip install 'cpf-fleet[cluster]'``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from fleet.scenario.schema import ScenarioError

POLL_S = 0.5
WORKER_WAIT_S = 60.0
MAX_FILE_BYTES = 512 << 20  # a run folder larger than this is a failure, not a memory blow-up


def connect(address: str) -> Any:
    """A Dask client of the scheduler at ``address``; bad input (no Dask, no scheduler): exit 2."""
    try:
        from distributed import Client
    except ImportError:
        raise ScenarioError("--cluster", address, "needs Dask distributed: pip install 'cpf-fleet[cluster]'") from None
    import dask

    try:  # Dask's own connect timeout (distributed.comm.timeouts.connect, 30 s unless configured)
        return Client(address, timeout=dask.config.get("distributed.comm.timeouts.connect"), set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ScenarioError("--cluster", address, f"cannot reach the scheduler ({exc.__class__.__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def worker_threads(client: Any) -> int:
    """How many runs the cluster executes at once (its worker threads)."""
    return max(1, sum(client.nthreads().values()))


def run_on_worker(argv: list[str], scenario_text: str | None, stop_name: str, kill_name: str,
                  run_timeout_s: float | None, grace_s: float, child: str) -> dict[str, Any]:
    """The task: ``fleet run ARGV --out TMP`` on this worker; returns its exit code, whether it
    timed out, the folder's files (relative path → bytes) and what it printed."""
    from distributed import Event

    stop, kill = Event(stop_name), Event(kill_name)
    tmp = Path(tempfile.mkdtemp(prefix="cpf-fleet-task-"))
    try:
        argv = list(argv)
        if scenario_text is not None:  # a scenario file of the batch's host: shipped, not assumed here
            (tmp / "scenario.toml").write_text(scenario_text, encoding="utf-8")
            argv[0] = str(tmp / "scenario.toml")
        out, log_path = tmp / "run", tmp / "run.log"
        t0 = time.monotonic()
        with open(log_path, "wb") as log_f:
            proc = subprocess.Popen([sys.executable, "-c", child, str(os.getpid()), "run", *argv, "--out", str(out)],
                                    stdout=log_f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True)
        timed_out, interrupted, kill_at = False, False, float("inf")
        while True:
            try:
                proc.wait(timeout=POLL_S)
                break
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            if not interrupted and (stop.is_set() or (run_timeout_s and now - t0 > run_timeout_s)):
                timed_out = not stop.is_set()
                interrupted, kill_at = True, now + grace_s
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGINT)
            if now > kill_at or kill.is_set():
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
        files: dict[str, bytes] = {}
        total = 0
        if out.is_dir():
            for p in sorted(out.rglob("*")):
                if p.is_file():
                    total += p.stat().st_size
                    if total > MAX_FILE_BYTES:
                        raise RuntimeError(f"the run folder is larger than {MAX_FILE_BYTES >> 20} MiB")
                    files[str(p.relative_to(out))] = p.read_bytes()
        return {"exit_code": proc.returncode, "timed_out": timed_out, "files": files, "log": log_path.read_bytes(),
                "wall_s": time.monotonic() - t0, "worker_pid": os.getpid()}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class ClusterRun:
    """A run on the cluster as the batch runner sees a local child: ``poll`` and ``send_signal``
    (SIGINT: the batch's stop event; SIGKILL: its kill event)."""

    def __init__(self, backend: ClusterBackend, future: Any) -> None:
        self.backend, self.future = backend, future

    def poll(self) -> int | None:
        return 0 if self.future.done() else None

    def send_signal(self, sig: int) -> None:
        (self.backend.kill if sig == signal.SIGKILL else self.backend.stop).set()


class ClusterBackend:
    """One batch's runs on the cluster at ``address``."""

    def __init__(self, address: str) -> None:
        from distributed import Event

        self.address = address
        self.client = connect(address)
        try:  # --jobs defaults to the workers' threads: count them once at least one has joined
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            self.client.close()
            raise ScenarioError("--cluster", address,
                                f"no worker joined the scheduler in {WORKER_WAIT_S:g} s") from None
        tag = uuid.uuid4().hex[:12]
        self.stop_name, self.kill_name = f"cpf-fleet-stop-{tag}", f"cpf-fleet-kill-{tag}"
        self.stop = Event(self.stop_name, client=self.client)
        self.kill = Event(self.kill_name, client=self.client)

    def threads(self) -> int:
        return worker_threads(self.client)

    def submit(self, name: str, argv: tuple[str, ...], run_timeout_s: float | None, grace_s: float,
               child: str) -> ClusterRun:
        argv_l = list(argv)
        scenario_text = None
        if argv_l and Path(argv_l[0]).is_file():
            scenario_text = Path(argv_l[0]).read_text(encoding="utf-8")
        future = self.client.submit(run_on_worker, argv_l, scenario_text, self.stop_name, self.kill_name,
                                    run_timeout_s, grace_s, child, key=f"fleet-run-{name}-{uuid.uuid4().hex[:8]}",
                                    pure=False)
        return ClusterRun(self, future)

    @staticmethod
    def collect(run: ClusterRun, run_dir: Path, log_path: Path) -> tuple[int | None, bool, str]:
        """Wait for the task; write its files. Returns (exit code, timed out, failure text)."""
        try:
            result = run.future.result()
        except Exception as exc:  # a dead worker, a cancelled task: the run failed, the batch goes on
            log_path.write_text(f"cluster: {exc.__class__.__name__}: {exc}\n")
            return None, False, f"cluster: {exc.__class__.__name__}: {exc}"
        for rel, data in result["files"].items():
            p = run_dir / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        log_path.write_bytes(result["log"])
        return result["exit_code"], bool(result["timed_out"]), ""

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
