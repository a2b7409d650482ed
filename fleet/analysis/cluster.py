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
retries aside). Needs the optional extra ``cluster`` (``.venv/bin/pip install '.[cluster]'`` from the source folder).

Security: a ``tls://`` scheduler with ``--cluster-tls DIR`` (:data:`CLUSTER_TLS_FILES`) makes every
Dask link (client ↔ scheduler ↔ worker) TLS with mutual authentication against the cluster's own
CA; a client without a certificate that CA signed is refused. ``python -m fleet.analysis.cluster
certs DIR`` makes such a folder (:func:`write_cluster_tls`, the ``cryptography`` code of the run's
Zenoh certificates), ``… scheduler --tls-dir DIR --host ADDR`` and ``… worker tls://ADDR:PORT
--tls-dir DIR`` start Dask's scheduler and worker with it (docs/multi-host.md). A plain ``tcp://``
address stays plain (Dask's LocalCluster in the tests: loopback only).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.run.hints import install_hint
from fleet.scenario.schema import ScenarioError

POLL_S = 0.5
WORKER_WAIT_S = 60.0
MAX_FILE_BYTES = 512 << 20  # a run folder larger than this is a failure, not a memory blow-up


CLUSTER_TLS_FILES = ("ca.pem", "node.pem", "node-key.pem", "client.pem", "client-key.pem")


def write_cluster_tls(folder: Path, *, days: int = 30) -> Path:
    """A cluster's certificates in ``folder`` (0700, :data:`CLUSTER_TLS_FILES` 0600): a CA made for
    this cluster alone, whose private key is never written; ``node.pem`` for the scheduler and the
    workers (each both listens and connects: server and client use) and ``client.pem`` for the
    batches (client use only). Dask checks the chain, not the address (``check_hostname`` off: the
    CA is the trust), so the certificates name no host. ECDSA P-256, valid ``days``."""
    from cryptography.x509.oid import ExtendedKeyUsageOID as Eku

    from fleet.bus.session import write_certificates

    return write_certificates(folder, "cpf-fleet cluster CA",
                              [("cpf-fleet cluster node", [Eku.SERVER_AUTH, Eku.CLIENT_AUTH], []),
                               ("cpf-fleet cluster client", [Eku.CLIENT_AUTH], [])], CLUSTER_TLS_FILES, days=days)


def tls_files(tls_dir: str | Path, key: str = "--cluster-tls") -> Path:
    """The folder of :data:`CLUSTER_TLS_FILES`, checked (bad input: exit 2)."""
    d = Path(tls_dir)
    missing = [f for f in CLUSTER_TLS_FILES if not (d / f).is_file()]
    if missing:
        raise ScenarioError(key, str(d), f"no {missing[0]} (python -m fleet.analysis.cluster certs DIR makes them)")
    return d


def _loopback(address: str) -> bool:
    """Whether a Dask address (``tcp://HOST:PORT``, ``inproc://…``) stays on this host."""
    import ipaddress
    from urllib.parse import urlsplit

    if not address.startswith(("tcp://", "tls://")):
        return True  # inproc:// and the like never leave the process
    host = urlsplit(address).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: assume it leaves


def client_security(address: str, tls_dir: str | Path | None) -> Any:
    """The batch's Dask security: the cluster's CA and client certificate for a ``tls://``
    scheduler (``--cluster-tls DIR``, or Dask's own ``distributed.comm.tls`` configuration), None
    for a plain ``tcp://`` one."""
    import dask

    tls = address.startswith("tls://")
    if tls_dir is None:
        if tls and not dask.config.get("distributed.comm.tls.ca-file", None):
            raise ScenarioError("--cluster", address, "a tls:// scheduler needs --cluster-tls DIR (or Dask's "
                                "distributed.comm.tls configuration)")
        if not tls and not _loopback(address):  # allowed (a network the user trusts), but said
            print(f"fleet: warning: --cluster {address}: the batch's links to the cluster leave this host "
                  "unencrypted (use a tls:// scheduler and --cluster-tls DIR, docs/multi-host.md)", file=sys.stderr)
        return None
    if not tls:
        raise ScenarioError("--cluster-tls", str(tls_dir), f"needs a tls:// scheduler address, not {address}")
    from distributed.security import Security

    d = tls_files(tls_dir)
    return Security(tls_ca_file=str(d / "ca.pem"), tls_client_cert=str(d / "client.pem"),
                    tls_client_key=str(d / "client-key.pem"), require_encryption=True)


def connect(address: str, tls_dir: str | Path | None = None) -> Any:
    """A Dask client of the scheduler at ``address``; bad input (no Dask, no scheduler, no
    certificates for a ``tls://`` one, or refused): exit 2."""
    try:
        from distributed import Client
    except ImportError:
        raise ScenarioError("--cluster", address, f"needs Dask distributed: {install_hint('cluster')}") from None
    import dask

    security = client_security(address, tls_dir)
    try:  # Dask's own connect timeout (distributed.comm.timeouts.connect, 30 s unless configured)
        return Client(address, timeout=dask.config.get("distributed.comm.timeouts.connect"), set_as_default=False,
                      security=security)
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
            cmd = [sys.executable, "-P", "-c", child, str(os.getpid()), "run", *argv, "--out", str(out)]
            proc = subprocess.Popen(cmd, stdout=log_f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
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

    def __init__(self, address: str, tls_dir: str | Path | None = None) -> None:
        from distributed import Event

        self.address = address
        self.client = connect(address, tls_dir)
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


# -- python -m fleet.analysis.cluster certs|scheduler|worker: a TLS cluster (docs/multi-host.md) --
@dataclass(frozen=True)
class SchedulerOptions:
    """``… scheduler --host ADDRESS [--port P]``: where the TLS scheduler listens."""

    host: str
    port: int = 8786


@dataclass(frozen=True)
class WorkerOptions:
    """``… worker tls://ADDRESS:PORT [--nthreads N] [--host ADDRESS]``: the scheduler to join, the
    runs at a time on this worker, and the address it listens on (None: Dask's choice)."""

    address: str
    nthreads: int = 1
    host: str | None = None


def dask_command(node: SchedulerOptions | WorkerOptions, tls_dir: Path) -> list[str]:
    """The ``dask scheduler``/``dask worker`` command line with the cluster's certificates."""
    tls = ["--tls-ca-file", str(tls_dir / "ca.pem"), "--tls-cert", str(tls_dir / "node.pem"),
           "--tls-key", str(tls_dir / "node-key.pem")]
    if isinstance(node, SchedulerOptions):
        return [sys.executable, "-P", "-m", "distributed.cli.dask_scheduler", "--protocol", "tls", "--host", node.host,
                "--port", str(node.port), "--no-dashboard", *tls]
    cmd = [sys.executable, "-P", "-m", "distributed.cli.dask_worker", node.address, "--nthreads", str(node.nthreads),
           "--nworkers", "1", "--no-dashboard", *tls]
    return cmd + (["--host", node.host] if node.host else [])


def main(argv: list[str] | None = None) -> int:
    """``python -m fleet.analysis.cluster``: its own small command line (not a ``fleet`` command),
    parsed here into the options above."""
    ap = argparse.ArgumentParser(prog="python -m fleet.analysis.cluster",
                                 description="a Dask cluster whose every link is TLS (fleet sweep|sensitivity "
                                             "--cluster tls://… --cluster-tls DIR)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("certs", help="make a cluster's CA (its key never written) and certificates in DIR")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--days", type=int, default=30, help="validity (default 30)")
    p = sub.add_parser("scheduler", help="start a TLS Dask scheduler (exec dask scheduler --protocol tls …)")
    p.add_argument("--tls-dir", required=True, metavar="DIR")
    p.add_argument("--host", required=True, metavar="ADDRESS", help="the address it listens on")
    p.add_argument("--port", type=int, default=8786)
    p.add_argument("--print", action="store_true", help="print the command instead of running it")
    p = sub.add_parser("worker", help="start a TLS Dask worker (exec dask worker tls://… --tls-ca-file …)")
    p.add_argument("address", metavar="tls://ADDRESS:PORT")
    p.add_argument("--tls-dir", required=True, metavar="DIR")
    p.add_argument("--nthreads", type=int, default=1, help="runs at a time on this worker (default 1)")
    p.add_argument("--host", default=None, metavar="ADDRESS", help="the address the worker listens on")
    p.add_argument("--print", action="store_true", help="print the command instead of running it")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "certs":
            d = write_cluster_tls(Path(args.dir), days=args.days)
            print(f"{d}: {', '.join(CLUSTER_TLS_FILES)} (the scheduler and workers need ca.pem, node*.pem; "
                  "the batches ca.pem, client*.pem)")
            return 0
        if args.cmd == "worker" and not args.address.startswith("tls://"):
            raise ScenarioError("worker", args.address, "expected a tls:// scheduler address")
        node = (SchedulerOptions(host=args.host, port=args.port) if args.cmd == "scheduler" else
                WorkerOptions(address=args.address, nthreads=args.nthreads, host=args.host))
        cmd = dask_command(node, tls_files(args.tls_dir, "--tls-dir").resolve())
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.print:
        print(" ".join(cmd))
        return 0
    os.execv(cmd[0], cmd)  # Dask's own process: its signals, its logs


if __name__ == "__main__":
    sys.exit(main())
