"""``fleet sweep|sensitivity --cluster ADDRESS``: a batch's runs as tasks on a Dask cluster.

The summary of a batch on the cluster is that of the same batch run locally (``--jobs``), column
for column, but for what the wall clock and the run ids make differ between any two batches; each
run's trace.csv is byte-identical. Ctrl-C stops the running fleets on the workers (each run's
folder comes back, status aborted; the runs not started are ``not_started``), as for a local
batch. Dask's LocalCluster (one worker process, two threads) in the default suite; a scheduler and
a worker in two network namespaces with ``-m netns``.
"""

from __future__ import annotations

import csv
import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed") if not os.environ.get("CI") else __import__("distributed")

from procs import fleet_cmd, processes_mentioning, wait_for  # noqa: E402

SWEEP = ["sweep", "1b", "--duration", "3", "--grid", "channel.extra_delay_s=0,1"]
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
def local_batch(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "sweep"
    r = subprocess.run(fleet_cmd(*SWEEP, "--jobs", "2", "--out", str(out)), capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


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
    try:
        def ticking() -> bool:  # the first run's folder on the worker has a trace row
            return any(len(p.read_text().splitlines()) > 1 for d in set(tmp.glob("cpf-fleet-task-*")) - before
                       for p in d.glob("run/trace.csv"))

        wait_for(ticking, 120, "the first run on the worker to tick")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, stdout + stderr
    assert "interrupted" in stderr
    rows = summary(out / "summary.csv")
    assert rows[0]["status"] == "aborted" and rows[0]["exit_code"] == "1", rows[0]
    assert "interrupted" in rows[0]["reason"]
    assert rows[1]["status"] == "not_started"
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


@pytest.mark.netns
@pytest.mark.cluster
@pytest.mark.timeout(900)
def test_sweep_with_scheduler_and_worker_in_two_namespaces(local_batch: Path, tmp_path: Path):
    """The scheduler (and the batch) in w, the worker in a: the runs execute in a."""
    from netns import W_A, Hosts, require

    require()
    h = Hosts(f"cpf{os.getpid() % 100000}c{next(_n)}")
    procs: list[subprocess.Popen] = []
    try:
        address = f"tcp://{W_A}:8786"
        procs.append(subprocess.Popen([*h.prefix("w"), sys.executable, "-m", "distributed.cli.dask_scheduler",
                                       "--host", W_A, "--port", "8786", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen([*h.prefix("a"), sys.executable, "-m", "distributed.cli.dask_worker", address,
                                       "--nthreads", "2", "--nworkers", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "sweep"  # the client retries the scheduler until it is up (its 20 s timeout)
        r = subprocess.run([*h.prefix("w"), *fleet_cmd(*SWEEP, "--cluster", address, "--out", str(out))],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "2 at a time" in r.stdout  # the worker's two threads
        same_batch(out, local_batch)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        h.close()
