"""A fleet across hosts, for real: three network namespaces of this machine (tests/netns.py).

The world, the channel and the recorder run in ``w``, vehicles auv1 and asc1 in ``a``, auv2 in
``b``, all started by one ``fleet run --hosts FILE`` through ``ip netns exec NS`` (the command
prefix ssh would be on real hosts). What is checked, each against a plain single-host
``fleet run`` of the same scenario and seed: trace.csv and events.csv byte-identical; the same
with a delaying TCP relay (20 ms ± 5 ms, seeded: tests/netrelay.py) on both links; the same with
one link cut for 2 s mid-run (``ip link set … down``, then up). Across the namespaces every link
is TLS (the relay sees a TLS handshake open each connection) and a process without the run's
certificate or password is refused; no secret is on any command line or in any environment;
nothing is left running in any namespace after a run, after Ctrl-C too. A recorder on a host
without the launcher's folder (``workdir``: a folder of its own) has its run folder copied back
(the relay test's recorder in ``b``, the Ctrl-C test's in ``w``).

Cost: ~3 min on 2 cores (five 10 s runs of scenario 3a); deselected by default, ``.ci/run``
runs ``pytest -m netns``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from netns import A_W, W_A, W_B, Hosts, require
from procs import decoy_folder, entry_point, fleet_cmd, installed_fleet, processes_mentioning, wait_for

SCENARIO = ["3a", "--duration", "10", "--seed", "7", "--no-rrd"]
RELAY = Path(__file__).with_name("netrelay.py")
_n = itertools.count()


@pytest.fixture
def hosts():
    require()
    h = Hosts(f"cpf{os.getpid() % 100000}x{next(_n)}")
    try:
        yield h
    finally:
        h.close()


@pytest.fixture(scope="module")
def single_host(tmp_path_factory) -> Path:
    """The reference: the same scenario and seed, all on this host."""
    require()
    out = tmp_path_factory.mktemp("single") / "run"
    r = subprocess.run(fleet_cmd("run", *SCENARIO, "--out", str(out), "-q"), capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stderr
    return out


def hosts_file(path: Path, h: Hosts, port_a: int = 7447, port_b: int = 7447, *, recorder: str = "w",
               workdir: Path | None = None) -> Path:
    """w: world, recorder, channel; a: auv1, asc1; b: auv2 (reaching the world on port_a/port_b).
    ``recorder``: its host; ``workdir``: that host does not share the launcher's files, the
    recorder writes the run there and the launcher copies it back."""
    share = f"workdir = {json.dumps(str(workdir))}" if workdir else "shared = true"
    w_roles = ["world", *(["recorder"] if recorder == "w" else []), "channel"]
    b_roles = ["recorder"] if recorder == "b" else []
    path.write_text(textwrap.dedent(f"""\
        python = {json.dumps(sys.executable)}
        port = 7447

        [hosts.w]
        prefix = {json.dumps(h.prefix("w"))}
        roles = {json.dumps(w_roles)}
        listen = ["{W_A}", "{W_B}"]
        {share if recorder == "w" else "shared = true"}

        [hosts.a]
        prefix = {json.dumps(h.prefix("a"))}
        vehicles = ["auv1", "asc1"]
        connect = "{W_A}:{port_a}"

        [hosts.b]
        prefix = {json.dumps(h.prefix("b"))}
        vehicles = ["auv2"]
        roles = {json.dumps(b_roles)}
        connect = "{W_B}:{port_b}"
        {share if recorder == "b" else ""}
        """))
    return path


def remote_run_dirs(workdir: Path) -> list[Path]:
    """A non-shared recorder host's run folders (fleet/run/hosts.py: WORKDIR/cpf-fleet-run-RUNID)."""
    return sorted(workdir.glob("cpf-fleet-run-*"))


def start_run(tmp_path: Path, hosts_toml: Path, *extra: str) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "run"
    proc = subprocess.Popen(fleet_cmd("run", *SCENARIO, *extra, "--hosts", str(hosts_toml), "--out", str(out), "-q"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return proc, out


def finish(proc: subprocess.Popen, h: Hosts, timeout_s: float = 300) -> str:
    text, _ = proc.communicate(timeout=timeout_s)
    assert not h.pids(), f"processes left in the namespaces: {h.pids()}"
    return text


def trace_rows(out: Path) -> int:
    try:
        return (out / "trace.csv").read_bytes().count(b"\n")
    except OSError:
        return 0


def assert_same_run(out: Path, ref: Path) -> None:
    for name in ("trace.csv", "events.csv"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), f"{name} differs from the single-host run"
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed", m.get("reason")
    assert set(m["launcher"]["processes"].values()) == {0}


def assert_same_prefix(out: Path, ref: Path) -> None:
    """A longer run's trace.csv up to the reference run's last row is the reference's, byte for byte."""
    ref_lines = (ref / "trace.csv").read_bytes().splitlines(keepends=True)
    lines = (out / "trace.csv").read_bytes().splitlines(keepends=True)
    assert len(lines) > len(ref_lines), "the run is no longer than the reference"
    assert lines[:len(ref_lines)] == ref_lines, "trace.csv differs from the single-host run"
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed", m.get("reason")
    assert set(m["launcher"]["processes"].values()) == {0}


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_across_three_hosts_same_trace_no_secret_in_sight(hosts: Hosts, single_host: Path, tmp_path: Path):
    # 24 times the reference's duration, in lockstep, so that the strangers' probes end while the run
    # is on (60 s of 3a could end before them); its rows up to the reference's end are the
    # reference's (a scenario's duration changes nothing before its end). Not paced: under --realtime
    # a command that misses its tick's deadline is replaced by the previous one, and on a loaded
    # machine one did (auv2 at k = 116, once)
    proc, out = start_run(tmp_path, hosts_file(tmp_path / "hosts.toml", hosts), "--duration", "240")
    try:
        creds = wait_for(lambda: sorted((out / "credentials").glob("*.json")) if trace_rows(out) >= 2 else None,
                         120, "the run's first ticks")
        # a stranger in b with auv2's real password, but without the run's client certificate: refused
        auv2 = json.loads((out / "credentials" / "vehicle-auv2.json").read_text())
        ca = str(out / "credentials" / "tls" / "ca.pem")
        probes = []  # the credentials on stdin: the password must not show in /proc below
        no_cert = {**auv2, "tls": {"root_ca_certificate": ca}}
        for endpoint, c in ((f"tcp/{W_B}:7447", auv2), (f"tls/{W_B}:7447", no_cert)):
            probes.append(subprocess.Popen([*hosts.prefix("b"), sys.executable, "-c", PROBE, endpoint],
                                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                           text=True))
            probes[-1].stdin.write(json.dumps(c) + "\n")
            probes[-1].stdin.close()
        secrets_ = [json.loads(p.read_text()).get("password") for p in creds]
        secrets_ = [s for s in secrets_ if s]
        assert len(secrets_) == 6  # channel, recorder, three vehicles, observer
        pids = hosts.pids()
        assert len(pids) >= 6  # every process of the run lives in a namespace
        for pid in pids:
            for what in ("cmdline", "environ"):
                with open(f"/proc/{pid}/{what}", "rb") as f:
                    seen = f.read().decode(errors="replace")
                assert not any(s in seen for s in secrets_), f"a password in /proc/{pid}/{what}"
        # the vehicles' links to the world leave their namespace: each one is TLS to the world's address
        ss = subprocess.run([*hosts.prefix("a"), "ss", "-tnH", "state", "established"], capture_output=True,
                            text=True).stdout
        assert f"{W_A}:7447" in ss and A_W in ss, ss
        assert [p.stdout.read().strip() for p in probes] == ["refused", "refused"]
        rows_refused = trace_rows(out)
    finally:
        text = finish(proc, hosts)
    assert proc.returncode == 0, text
    assert_same_prefix(out, single_host)  # the strangers changed nothing
    assert rows_refused < trace_rows(out), "the run had ended before the strangers gave up: proves nothing"
    m = json.loads((out / "metrics.json").read_text())
    assert m["launcher"]["hosts"] == {"w": ["world", "recorder", "channel"], "a": ["vehicle-auv1", "vehicle-asc1"],
                                      "b": ["vehicle-auv2"]}
    assert not (out / "credentials").exists()


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_delayed_links_same_trace(hosts: Hosts, single_host: Path, tmp_path: Path):
    """A relay in w on each link (port 7448 → the world's 7447), 20 ms ± 5 ms each way. The
    recorder runs in b, on a "disk" of b's own (the namespaces share one file system: b's recorder
    writes a folder the launcher does not look at), behind the relay: the launcher copies its run
    folder back at the end, byte for byte, and the copy on b is gone."""
    relays = [subprocess.Popen([*hosts.prefix("w"), sys.executable, str(RELAY), f"{addr}:7448", f"{addr}:7447",
                                "--delay-ms", "20", "--jitter-ms", "5", "--seed", str(i)],
                               stdout=subprocess.PIPE, text=True) for i, addr in enumerate((W_A, W_B))]
    for r in relays:
        assert r.stdout is not None and r.stdout.readline().startswith("relay")
    b_disk = tmp_path / "b-disk"
    proc, out = start_run(tmp_path, hosts_file(tmp_path / "hosts.toml", hosts, 7448, 7448, recorder="b",
                                               workdir=b_disk))
    text = finish_relays = None
    peek = []  # the recorder's folder on b while the run is on: it is there, and not the launcher's
    try:
        wait_for(lambda: remote_run_dirs(b_disk), 120, "the recorder's folder on b")
        peek = [remote_run_dirs(b_disk)[0]]
    except AssertionError:
        pass
    try:
        text = proc.communicate(timeout=400)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        finish_relays = []
        for r in relays:
            r.send_signal(signal.SIGTERM)
            finish_relays.append(json.loads(r.communicate(timeout=30)[0].strip().splitlines()[-1]))
    assert proc.returncode == 0, text
    assert peek and peek[0].name.endswith(json.loads((out / "metrics.json").read_text())["launcher"]["run_id"])
    assert_same_run(out, single_host)  # copied back from b: trace.csv and events.csv byte-identical
    assert {p.name for p in out.iterdir()} >= {"trace.csv", "events.csv", "timing.csv", "metrics.json", "logs"}
    assert not remote_run_dirs(b_disk), "the recorder's folder on b is still there"
    assert (out / "logs" / "recorder.log").is_file()  # its output came back through the prefix, as any process's
    ref = json.loads((single_host / "metrics.json").read_text())["launcher"]["wall_time_s"]
    wall = json.loads((out / "metrics.json").read_text())["launcher"]["wall_time_s"]
    print(f"\nwall time: {wall:.1f} s with 20 ± 5 ms on both links, {ref:.1f} s on one host; relays: {finish_relays}")
    for stats in finish_relays:
        assert stats["connections"] >= 1 and stats["connections"] == stats["tls_handshakes"]  # all TLS
        assert stats["min_delay_ms"] >= 15.0 and stats["mean_delay_ms"] >= 19.0


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_link_cut_for_two_seconds_same_trace(hosts: Hosts, single_host: Path, tmp_path: Path):
    proc, out = start_run(tmp_path, hosts_file(tmp_path / "hosts.toml", hosts))
    try:
        wait_for(lambda: trace_rows(out) > 30, 120, "30 ticks")
        before = trace_rows(out)
        hosts.link("a", "down")
        time.sleep(2.0)
        during = trace_rows(out)
        hosts.link("a", "up")
    finally:
        text = finish(proc, hosts)
    assert proc.returncode == 0, text
    assert during - before <= 3, "the lockstep went on without the cut-off vehicles"  # 3 rows: one tick
    assert_same_run(out, single_host)


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_every_host_runs_the_installed_code_from_a_folder_of_decoys(hosts: Hosts, single_host: Path, tmp_path: Path):
    """Started from a folder holding decoy world/, vehicle/, channel/ and fleet/ packages (each
    host's processes start in that folder too: ``ip netns exec`` keeps it), every process on every
    host runs the installed fleet: the single-host run's trace."""
    decoys = decoy_folder(tmp_path / "decoys")
    out = tmp_path / "run"
    proc = subprocess.Popen([*installed_fleet(), "run", *SCENARIO, "--hosts", str(hosts_file(tmp_path / "hosts.toml",
                                                                                             hosts)),
                             "--out", str(out), "-q"], cwd=decoys, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    text = finish(proc, hosts)
    logs = "".join(p.read_text(errors="replace") for p in sorted((out / "logs").glob("*.log")))
    assert "DECOY" not in text + logs, text + logs
    assert proc.returncode == 0, text
    assert_same_run(out, single_host)


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_ctrl_c_reaps_every_host(hosts: Hosts, single_host: Path, tmp_path: Path):
    """Ctrl-C mid-run, the recorder writing on a "disk" of w's own (not shared with the launcher):
    every host reaped, and what was recorded up to the interruption copied back."""
    w_disk = tmp_path / "w-disk"
    proc, out = start_run(tmp_path, hosts_file(tmp_path / "hosts.toml", hosts, workdir=w_disk))
    try:
        remote = wait_for(lambda: [d for d in remote_run_dirs(w_disk) if trace_rows(d) > 5], 120, "5 ticks")[0]
        proc.send_signal(signal.SIGINT)
    finally:
        text = finish(proc, hosts, 120)
    assert proc.returncode == 130, text  # 128 + SIGINT
    assert "interrupted (SIGINT)" in text
    assert not processes_mentioning(str(out))
    assert not (out / "credentials").exists()
    assert not remote.exists() and not remote_run_dirs(w_disk)
    rows = trace_rows(out)
    assert rows > 5, "the recorded ticks did not come back"
    head = (single_host / "trace.csv").read_bytes().splitlines()[:16]  # the header and five ticks of 3 rows
    assert (out / "trace.csv").read_bytes().splitlines()[:16] == head  # the lockstep's ticks, as on one host
    m = json.loads((out / "metrics.json").read_text())  # the recorder's, with the launcher's view added
    assert m["status"] != "completed" and m["ticks"] >= 5 and m["launcher"]["exit_code"] == 130, m


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_launcher_killed_nothing_survives_behind_an_ssh_like_prefix(hosts: Hosts, tmp_path: Path):
    """``setsid -w`` in the prefix forks the process into a session of its own, as sshd does: no
    process group, no parent-death signal reaches it; only the end of its standard input can."""
    hosts_toml = hosts_file(tmp_path / "hosts.toml", hosts)
    text = hosts_toml.read_text()
    for h in "wab":
        text = text.replace(json.dumps(hosts.prefix(h)), json.dumps([*hosts.prefix(h), "setsid", "-w"]))
    hosts_toml.write_text(text)
    proc, out = start_run(tmp_path, hosts_toml)
    try:
        wait_for(lambda: trace_rows(out) > 5, 120, "5 ticks")
        assert len(hosts.pids()) >= 6
        proc.kill()  # SIGKILL: the launcher cleans nothing up itself
        proc.wait(timeout=30)
        wait_for(lambda: not hosts.pids(), 60, "every process in every namespace to stop")
    finally:
        if proc.poll() is None:
            proc.kill()


PROBE = """
import json, sys
import zenoh
import fleet.bus.session as s
s.CONNECT_TIMEOUT_MS = 4000
creds = json.loads(sys.stdin.readline())
try:
    zenoh.open(s.zenoh_config(listen=[], connect=[sys.argv[1]], credentials=creds)).close()
    print("joined")
except zenoh.ZError:
    print("refused")
"""

ROUTER = """
import json, sys, time
import zenoh
from fleet.bus.keys import Keys
from fleet.bus.session import acl_config, zenoh_config
creds = json.loads(sys.argv[2])
with zenoh.open(zenoh_config(listen=[sys.argv[1]], connect=[], role="world", credentials=creds,
                             acl=acl_config(Keys("t"), ["a"]))):
    print("ready", flush=True)
    sys.stdin.read()
"""


@pytest.mark.netns
@pytest.mark.timeout(600)
def test_refused_without_certificate_or_password(hosts: Hosts, tmp_path: Path):
    """The world's router in w, TLS with mutual authentication; clients in a."""
    from fleet.bus.session import write_credentials, write_tls

    files = write_credentials(tmp_path / "creds", b"s" * 32, ["a"])
    tls = write_tls(tmp_path / "tls", [W_A])
    other = write_tls(tmp_path / "other-run", [W_A])  # the same layout, another run's CA
    world = {**json.loads(files[("world", "world")].read_text()), "tls": {"dir": str(tls)}}
    router = subprocess.Popen([*hosts.prefix("w"), sys.executable, "-c", ROUTER, f"tls/{W_A}:7447", json.dumps(world)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "ready"
        vehicle = json.loads(files[("vehicle", "a")].read_text())
        cases = {
            "everything": (f"tls/{W_A}:7447", {**vehicle, "tls": {"dir": str(tls)}}, "joined"),
            "no TLS": (f"tcp/{W_A}:7447", vehicle, "refused"),
            "no client certificate": (f"tls/{W_A}:7447", {**vehicle, "tls": {
                "root_ca_certificate": str(tls / "ca.pem")}}, "refused"),
            "another run's certificate": (f"tls/{W_A}:7447", {**vehicle, "tls": {
                "root_ca_certificate": str(tls / "ca.pem"), "connect_certificate": str(other / "client.pem"),
                "connect_private_key": str(other / "client-key.pem")}}, "refused"),
            "wrong password": (f"tls/{W_A}:7447", {**vehicle, "password": "0" * 64, "tls": {"dir": str(tls)}},
                               "refused"),
            "no password": (f"tls/{W_A}:7447", {"tls": {"dir": str(tls)}}, "refused"),
        }
        probes = {}  # at once: each refusal waits for its timeout
        for what, (endpoint, creds, _) in cases.items():
            probes[what] = subprocess.Popen([*hosts.prefix("a"), sys.executable, "-c", PROBE, endpoint],
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                            text=True)
            probes[what].stdin.write(json.dumps(creds) + "\n")
            probes[what].stdin.flush()
        seen = {}
        for what, p in probes.items():
            o, e = p.communicate(timeout=120)
            seen[what] = o.strip().splitlines()[-1] if o.strip() else e[-200:]
        assert seen == {what: want for what, (_, _, want) in cases.items()}
    finally:
        router.stdin.close()
        router.wait(timeout=30)


def test_bad_hosts_file_is_one_line_and_exit_2(tmp_path: Path):
    bad = tmp_path / "hosts.toml"
    bad.write_text('[hosts.w]\nroles = ["world", "recorder", "channel"]\n')
    out = tmp_path / "run"
    r = subprocess.run(fleet_cmd("run", "3a", "--hosts", str(bad), "--out", str(out)), capture_output=True,
                       text=True, timeout=180)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and f"{bad}: hosts: vehicle auv1 must run on exactly one host" \
        in r.stderr, r.stderr
    assert not out.exists()


def test_hosts_file_ssh_by_default_and_checked(tmp_path: Path):
    from fleet.run.hosts import HostsError, load_hosts

    f = tmp_path / "hosts.toml"
    f.write_text(textwrap.dedent("""\
        [hosts.here]
        prefix = []
        roles = ["world", "recorder", "channel"]
        listen = ["192.0.2.1"]

        [hosts."boat 1"]
        vehicles = ["auv1"]
        """))
    plan = load_hosts(str(f), ["auv1"])
    boat = plan.host_of("vehicle", "auv1")
    assert boat.prefix == ["ssh", "-T", "-o", "BatchMode=yes", "boat 1"]
    args = ["vehicle", "--id", "auv1", "--scenario", "@DIR@/scenario.toml", "--note", "it's; $(not run)"]
    cmd = boat.command(args)
    assert cmd[:-1] == boat.prefix and shlex.split(cmd[-1]) == ["python3", "-P", "-m", "fleet.run.remote", *args]
    assert plan.world_endpoint(boat) == "tls/192.0.2.1:7447"  # off the world's host: TLS
    assert plan.world_endpoint(plan.world) == "tcp/127.0.0.1:7447"  # on it: loopback
    assert plan.listen_endpoints() == ["tcp/127.0.0.1:7447", "tls/192.0.2.1:7447"]
    assert plan.recorder_dir("r1") is None  # an empty prefix: this machine, the launcher's folder
    f.write_text(f.read_text().replace('roles = ["world", "recorder", "channel"]', 'roles = ["world", "channel"]')
                 + 'roles = ["recorder"]\nworkdir = "/data/cpf/"\n')
    plan = load_hosts(str(f), ["auv1"])  # the recorder on the ssh host, no shared folder: it writes there
    assert plan.recorder_dir("r1") == "/data/cpf/cpf-fleet-run-r1"
    f.write_text(f.read_text().replace('workdir = "/data/cpf/"', "shared = true"))
    assert load_hosts(str(f), ["auv1"]).recorder_dir("r1") is None
    f.write_text(f.read_text().replace("shared = true", ""))
    assert load_hosts(str(f), ["auv1"]).recorder_dir("r1") == "@TMP@/cpf-fleet-run-r1"  # the host's temp folder
    bad = {
        'prefix = []\nroles = ["world", "recorder", "channel"]\nvehicles = ["auv1"]\nworkdir = "data"':
            "hosts.w.workdir: expected an absolute path",
        'prefix = []\nroles = ["world", "recorder", "channel", "pilot"]\nvehicles = ["auv1"]':
            "hosts.w.roles: 'pilot' is not a role",
        'prefix = []\nroles = ["world", "recorder", "channel"]\nvehicles = ["auv1", "auv9"]':
            "hosts.w.vehicles: 'auv9' is not a vehicle",
        'prefix = []\nroles = ["world", "recorder", "channel"]\nvehicles = ["auv1"]\nlisten = ["boat"]':
            "hosts.w.listen: 'boat' is not an IP address",
        'prefix = []\nroles = ["world", "recorder", "channel"]\nvehicles = ["auv1"]\nport = 1':
            "hosts.w.port: unknown key",
    }
    for body, message in bad.items():
        f.write_text("[hosts.w]\n" + body + "\n")
        with pytest.raises(HostsError, match=re.escape(message)):
            load_hosts(str(f), ["auv1"])


def test_fetch_waits_for_the_recorder_copies_byte_for_byte_and_removes(tmp_path: Path):
    """The copy-back of a non-shared recorder's folder (fleet.run.hosts.fetch_folder through an
    empty prefix, the same ``python -m fleet.run.remote fetch|remove`` a remote host runs): it
    waits while the recorder holds its folder, takes every file byte for byte, removes the remote
    copy, and refuses folders that are not a recorder's run folder."""
    from fleet.run.hosts import Host, fetch_folder

    remote = tmp_path / "host-disk" / "cpf-fleet-run-0123"
    (remote / "sub").mkdir(parents=True)
    blobs = {"trace.csv": os.urandom(200_000), "sub/part.bin": os.urandom(1000), "empty.csv": b""}
    for rel, data in blobs.items():
        (remote / rel).write_bytes(data)
    writer = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""\
        import fcntl, os, sys, time
        fd = os.open(sys.argv[1], os.O_RDONLY | os.O_DIRECTORY)
        fcntl.flock(fd, fcntl.LOCK_EX)  # as fleet.run.remote holds it for a recorder
        print("locked", flush=True)
        time.sleep(1.0)
        open(os.path.join(sys.argv[1], "metrics.json"), "w").write("{}\\n")  # its last file
        """), str(remote)], stdout=subprocess.PIPE, text=True)
    assert writer.stdout is not None and writer.stdout.readline().strip() == "locked"
    here = Host("here", [], python=sys.executable)
    dest = tmp_path / "run"
    dest.mkdir()
    assert fetch_folder(here, str(remote), dest, tmp_path / "fetch.log") == "", (tmp_path / "fetch.log").read_text()
    assert writer.wait(timeout=30) == 0
    assert {str(p.relative_to(dest)): p.read_bytes() for p in dest.rglob("*") if p.is_file()} == \
        {**blobs, "metrics.json": b"{}\n"}  # the file written while fetch waited came too
    assert not remote.exists() and (tmp_path / "host-disk").is_dir()
    assert "no run folder on host here" in fetch_folder(here, str(remote), dest, tmp_path / "fetch.log")
    from fleet.run.remote import main as remote_main

    for bad in (str(tmp_path / "host-disk"), "relative/cpf-fleet-run-1", f"{tmp_path}/cpf-fleet-run-1/../x"):
        for cmd in ("remove", "fetch"):
            assert remote_main([cmd, bad]) == 2
    assert (tmp_path / "host-disk").is_dir()


def test_every_remote_child_parses_back_what_the_hosts_placement_meant(tmp_path: Path):
    """The launch plan placed on hosts, without starting it: each process's own parser gives back
    the session options the placement built (TLS off the world's host, loopback on it, its files
    by ``@DIR@``), and the files it ships carry that process's credentials only."""
    from fleet.run.hosts import load_hosts
    from fleet.run.launcher import Fleet, HostsPlacement, launch_plan
    from fleet.scenario.config import load_scenario

    sc = load_scenario("3a")
    f = tmp_path / "hosts.toml"
    f.write_text(textwrap.dedent("""\
        [hosts.here]
        prefix = []
        roles = ["world", "recorder", "channel"]
        vehicles = ["asc1"]
        listen = ["192.0.2.1"]

        [hosts.boat]
        vehicles = ["auv1", "auv2"]
        """))
    plan = load_hosts(str(f), list(sc.vehicle_ids))
    out = tmp_path / "run"
    out.mkdir()
    (out / "scenario.toml").write_text("[scenario]\n")
    fleet = Fleet(sc, out, hosts=plan)
    place = HostsPlacement(fleet, out / "scenario.toml", plan)
    place.prepare()
    try:
        for spec in launch_plan(sc, recorder_out=place.recorder_out):
            opts = place.session(spec)
            conf = entry_point(spec.module).parse_args([*spec.args, *opts.argv()])
            assert conf.session == opts
            assert conf.session.scenario == "@DIR@/scenario.toml"
            assert conf.session.credentials == "@DIR@/credentials.json"
            host = plan.host_of(spec.role, spec.pid)
            if spec.role == "world":
                assert conf.session.listen == ("tcp/127.0.0.1:7447", "tls/192.0.2.1:7447") and not conf.session.connect
            else:
                assert conf.session.connect == ((plan.world_endpoint(host),)) and not conf.session.listen
                assert conf.session.connect[0].startswith("tcp/127.0.0.1" if host.name == "here" else "tls/")
            shipped_host, files = place.placed[spec.name]
            assert shipped_host is host and files["scenario.toml"] == "[scenario]\n"
            assert json.loads(files["credentials.json"])["user" if spec.role != "world" else "dictionary_file"] == \
                (f"{spec.role}/{spec.pid}" if spec.role != "world" else "@DIR@/users")
        assert place.recorder_out == str(out.resolve())  # a recorder on a host with no prefix: this folder
    finally:
        place.close()
