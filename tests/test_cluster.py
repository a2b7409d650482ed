"""``fleet sweep|sensitivity --cluster ADDRESS``: a batch's runs as tasks on a Dask cluster.

The summary of a batch on the cluster is that of the same batch run locally (``--jobs``), column
for column, but for what the wall clock and the run ids make differ between any two batches; each
run's trace.csv is byte-identical. Ctrl-C stops the running fleets on the workers (each run's
folder comes back, status aborted; the runs not started are ``not_started``), as for a local
batch. Dask's LocalCluster (one worker process, two threads, plain TCP on loopback) in the default
suite; a TLS scheduler and worker in two network namespaces with ``-m netns``, where clients
without the cluster's certificates are refused.
"""

from __future__ import annotations

import csv
import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed") if not os.environ.get("CI") else __import__("distributed")

from procs import (  # noqa: E402
    SWEEP_1B,
    assert_batch_interrupted,
    fleet_cmd,
    interrupt_when,
    processes_mentioning,
    wait_for,
)

SWEEP = list(SWEEP_1B)  # sweep 1b --duration 3 --grid channel.extra_delay_s=0,1
# the columns that differ run to run
CLOCK = {"lockstep_wall_s", "realtime_factor", "wall_per_tick_ms", "wall_time_s", "run_id", "startup_s"}


def clock(column: str) -> bool:
    """A wall-clock measurement or a run id: different in any two batches, local ones too."""
    return column in CLOCK or column.split(".")[-1].startswith(("solve_ms", "step_ms"))
_n = itertools.count()


def summary(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if not clock(k)} for row in csv.DictReader(f)]


def same_batch(cluster_out: Path, local_out: Path) -> None:
    rows = summary(cluster_out / "summary.csv")
    assert rows == summary(local_out / "summary.csv")
    assert [r["status"] for r in rows] == ["completed"] * len(rows)
    for r in rows:
        assert (cluster_out / r["folder"] / "trace.csv").read_bytes() == (local_out / r["folder"] / "trace.csv") \
            .read_bytes()
    assert (cluster_out / "summary.md").read_text() == (local_out / "summary.md").read_text()


@pytest.fixture(scope="module")
def local_batch(sweep_1b) -> Path:
    """SWEEP run locally with --jobs 2: the session's batch (tests/conftest.py), also read by
    tests/test_experiments.py."""
    return sweep_1b[0]


@pytest.fixture(scope="module")
def local_cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as cluster:
        yield cluster.scheduler_address


@pytest.mark.cluster
def test_sweep_on_a_local_cluster_is_the_local_sweep(local_cluster: str, local_batch: Path, tmp_path: Path):
    out = tmp_path / "sweep"
    r = subprocess.run(fleet_cmd(*SWEEP, "--cluster", local_cluster, "--out", str(out)), capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"2 at a time on the cluster at {local_cluster}" in r.stdout  # --jobs: the cluster's 2 threads
    assert "[2/2] done" in r.stderr  # the progress line, as locally
    same_batch(out, local_batch)
    assert all((out / "logs" / f"{row['folder'].split('/')[1]}.log").is_file() for row in summary(out / "summary.csv"))


@pytest.mark.cluster
def test_cluster_batch_ctrl_c_stops_the_fleets_on_the_workers(local_cluster: str, tmp_path: Path):
    out = tmp_path / "sweep"
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    before = set(tmp.glob("cpf-fleet-task-*"))
    proc = subprocess.Popen(fleet_cmd("sweep", "1b", "--duration", "300", "--jobs", "1", "--grid",
                                      "channel.extra_delay_s=0,1", "--cluster", local_cluster, "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def ticking() -> bool:  # the first run's folder on the worker has a trace row
        return any(len(p.read_text().splitlines()) > 1 for d in set(tmp.glob("cpf-fleet-task-*")) - before
                   for p in d.glob("run/trace.csv"))

    stdout, stderr = interrupt_when(proc, ticking, 120, "the first run on the worker to tick")
    rows = summary(out / "summary.csv")
    assert_batch_interrupted(proc, stdout, stderr, rows)
    assert 0 < int(rows[0]["ticks"]) < 6000
    wait_for(lambda: not processes_mentioning("cpf-fleet-task-"), 30, "the worker's fleets to be gone")
    assert not set(tmp.glob("cpf-fleet-task-*")) - before  # the worker cleaned up its run folders


@pytest.mark.parametrize("batch", [SWEEP, ["sensitivity", "4-current", "--duration", "3"]], ids=["sweep", "sens"])
def test_cluster_unreachable_is_one_line_and_exit_2(batch: list[str], tmp_path: Path):
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    r = subprocess.run(fleet_cmd(*batch, "--cluster", "tcp://127.0.0.1:9", "--out", str(tmp_path / "s")),
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip().count("\n") == 0 and "--cluster" in r.stderr and "cannot reach" in r.stderr, r.stderr


PROBE = """
import sys
from distributed import Client
from distributed.security import Security
address, ca, cert = sys.argv[1:4]  # cert: the folder of client.pem and client-key.pem; "-": no TLS
sec = None if cert == "-" else Security(tls_ca_file=f"{ca}/ca.pem", tls_client_cert=f"{cert}/client.pem",
                                        tls_client_key=f"{cert}/client-key.pem", require_encryption=True)
try:
    Client(address, timeout=4, security=sec, set_as_default=False).close()
    print("joined")
except (OSError, TimeoutError) as exc:
    print("refused", exc.__class__.__name__)
"""

RAW = """
import socket, ssl, sys
ctx = ssl.create_default_context(cafile=sys.argv[3])
ctx.check_hostname = False  # as Dask: the chain, not the name
if len(sys.argv) > 4:
    ctx.load_cert_chain(sys.argv[4], sys.argv[5])
try:
    with ctx.wrap_socket(socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=10)) as s:
        # TLS 1.3: the server's verdict on the client's certificate comes with the first read; a Dask
        # scheduler that took the connection speaks first (its handshake message)
        print("joined" if s.recv(1) else "closed")
except ssl.SSLError as exc:
    print("refused", exc.reason)
except OSError as exc:
    print("refused", exc.__class__.__name__)
"""


def test_a_plain_tcp_cluster_off_this_host_is_warned_about(capsys):
    from fleet.analysis.cluster import client_security

    for address in ("tcp://127.0.0.1:8786", "tcp://localhost:8786", "tcp://[::1]:8786"):
        assert client_security(address, None) is None
        assert capsys.readouterr().err == ""  # loopback: plain is fine
    for address in ("tcp://10.0.0.5:8786", "tcp://sched.example:8786"):
        assert client_security(address, None) is None
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"fleet: warning: --cluster {address}: ") and "tls://" in err[0]


def test_cluster_certificates_and_their_checks(tmp_path: Path):
    """The cluster's CA signs node (server and client use) and client (client use) certificates;
    the files are private; a tls:// scheduler needs them and a tcp:// one refuses them."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID as Eku

    from fleet.analysis.cluster import CLUSTER_TLS_FILES, client_security, write_cluster_tls
    from fleet.scenario.schema import ScenarioError

    d = write_cluster_tls(tmp_path / "tls")
    assert sorted(p.name for p in d.iterdir()) == sorted(CLUSTER_TLS_FILES)  # no CA key
    assert {oct(p.stat().st_mode & 0o777) for p in d.iterdir()} == {"0o600"} and d.stat().st_mode & 0o777 == 0o700
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for leaf, usages in (("node.pem", {Eku.SERVER_AUTH, Eku.CLIENT_AUTH}), ("client.pem", {Eku.CLIENT_AUTH})):
        cert = x509.load_pem_x509_certificate((d / leaf).read_bytes())
        cert.verify_directly_issued_by(ca)
        assert set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == usages
    sec = client_security("tls://192.0.2.1:8786", d)
    assert sec.require_encryption and sec.tls_client_cert == str(d / "client.pem")
    assert client_security("tcp://127.0.0.1:8786", None) is None  # loopback LocalCluster: plain
    for address, tls, message in (("tls://192.0.2.1:8786", None, "needs --cluster-tls"),
                                  ("tcp://192.0.2.1:8786", d, "needs a tls:// scheduler"),
                                  ("tls://192.0.2.1:8786", tmp_path, "no ca.pem")):
        with pytest.raises(ScenarioError, match=message):
            client_security(address, tls)


def test_dask_commands_carry_their_options_and_the_certificates():
    """The scheduler's and the worker's command lines (python -m fleet.analysis.cluster scheduler|worker
    --print), each option one that Dask's own command line has."""
    from fleet.analysis.cluster import SchedulerOptions, WorkerOptions, dask_command

    tls = Path("/c")
    certs = ["--tls-ca-file", "/c/ca.pem", "--tls-cert", "/c/node.pem", "--tls-key", "/c/node-key.pem"]
    scheduler = dask_command(SchedulerOptions(host="10.0.0.5", port=9000), tls)
    assert scheduler == [sys.executable, "-P", "-m", "distributed.cli.dask_scheduler", "--protocol", "tls", "--host",
                         "10.0.0.5", "--port", "9000", "--no-dashboard", *certs]
    worker = dask_command(WorkerOptions(address="tls://10.0.0.5:9000", nthreads=2), tls)
    assert worker == [sys.executable, "-P", "-m", "distributed.cli.dask_worker", "tls://10.0.0.5:9000",
                      "--nthreads", "2", "--nworkers", "1", "--no-dashboard", *certs]
    listening = dask_command(WorkerOptions(address="tls://10.0.0.5:9000", host="10.0.0.7"), tls)
    assert listening == [*worker[:6], "1", *worker[7:], "--host", "10.0.0.7"]
    for cmd in (scheduler, listening):
        usage = subprocess.run([*cmd[:4], "--help"], capture_output=True, text=True, timeout=60).stdout
        assert all(opt in usage for opt in cmd[4:] if opt.startswith("--")), cmd


@pytest.mark.netns
@pytest.mark.cluster
@pytest.mark.timeout(900)
def test_tls_sweep_with_scheduler_and_worker_in_two_namespaces(local_batch: Path, tmp_path: Path):
    """The scheduler (and the batch) in w, the worker in a, every Dask link TLS with the cluster's
    certificates (python -m fleet.analysis.cluster certs|scheduler|worker): clients in a without
    them are refused; the batch with them runs in a and is the local batch."""
    from netns import W_A, Hosts, require

    require()
    h = Hosts(f"cpf{os.getpid() % 100000}c{next(_n)}")
    procs: list[subprocess.Popen] = []
    cluster = [sys.executable, "-m", "fleet.analysis.cluster"]
    try:
        tls, other = tmp_path / "tls", tmp_path / "other"  # the cluster's, and another cluster's
        for d in (tls, other):
            subprocess.run([*cluster, "certs", str(d)], check=True, capture_output=True)
        address = f"tls://{W_A}:8786"
        sched_log = tmp_path / "scheduler.log"
        with open(sched_log, "wb") as log:
            procs.append(subprocess.Popen([*h.prefix("w"), *cluster, "scheduler", "--tls-dir", str(tls), "--host",
                                           W_A, "--port", "8786"], stdout=log, stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([*h.prefix("a"), *cluster, "worker", address, "--tls-dir", str(tls),
                                       "--nthreads", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_for(lambda: "joined" in subprocess.run([*h.prefix("a"), sys.executable, "-c", PROBE, address, str(tls),
                                                     str(tls)], capture_output=True, text=True).stdout, 120,
                 "the TLS scheduler")
        ca = str(tls / "ca.pem")
        strangers = {  # at once, from a: each refusal waits for its timeout
            "plain TCP": ([sys.executable, "-c", PROBE, f"tcp://{W_A}:8786", str(tls), "-"], ["refused"]),
            "another cluster's client certificate": ([sys.executable, "-c", PROBE, address, str(tls), str(other)],
                                                     ["refused"]),
            "no client certificate": ([sys.executable, "-c", RAW, W_A, "8786", ca],
                                      ["refused", "TLSV13_ALERT_CERTIFICATE_REQUIRED"]),
            "the same, with the certificate (the probe's control)": (
                [sys.executable, "-c", RAW, W_A, "8786", ca, str(tls / "client.pem"), str(tls / "client-key.pem")],
                ["joined"]),
        }
        running = {k: subprocess.Popen([*h.prefix("a"), *cmd], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                       text=True) for k, (cmd, _) in strangers.items()}
        seen = {k: p.communicate(timeout=120)[0].split()[:len(strangers[k][1])] for k, p in running.items()}
        assert seen == {k: want for k, (_, want) in strangers.items()}, seen
        assert "TLS handshake failed" in sched_log.read_text()  # the scheduler itself turned them away
        out = tmp_path / "sweep"
        r = subprocess.run([*h.prefix("w"), *fleet_cmd(*SWEEP, "--cluster", address, "--cluster-tls", str(tls),
                                                       "--out", str(out))], capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "2 at a time" in r.stdout  # the worker's two threads
        same_batch(out, local_batch)
        ss = subprocess.run([*h.prefix("a"), "ss", "-tnH"], capture_output=True, text=True).stdout
        assert f"{W_A}:8786" in ss, ss  # the worker's link to the scheduler leaves its namespace
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        h.close()
