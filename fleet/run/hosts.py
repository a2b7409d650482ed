"""``fleet run --hosts FILE``: which host runs which processes, and how the launcher reaches it.

Where it sits: read by ``fleet run`` before the fleet starts; :class:`fleet.run.launcher.Fleet`
then starts every process as ``PREFIX… PYTHON -P -m fleet.run.remote MODULE ARGS…`` (the prefix is
``ssh HOST`` by default, ``ip netns exec NS`` in the tests) and hands it its files (the resolved
scenario, its own credentials, the TLS certificates) on standard input, never on a command line
(:mod:`fleet.run.remote`). The file (TOML, docs/multi-host.md)::

    port = 7447                      # the world's port on its host (default 7447)
    python = "python3"               # the interpreter on the hosts, Python >= 3.11 (default: python3)

    [hosts.w]                        # one table per host, any name
    prefix = ["ip", "netns", "exec", "cpf-w"]   # default ["ssh", "-T", "-o", "BatchMode=yes", NAME]
    roles = ["world", "recorder", "channel"]
    listen = ["10.250.1.1", "10.250.2.1"]       # the world's host: the addresses it listens on (TLS)
    shared = true                    # the launcher's run folder is at the same path here

    [hosts.r]                        # a recorder on a host of its own, no shared folder:
    prefix = ["ssh", "-T", "r.example"]
    roles = ["recorder"]
    workdir = "/data/cpf"            # it writes the run there (default: the host's temp folder)

    [hosts.a]
    prefix = ["ip", "netns", "exec", "cpf-a"]
    vehicles = ["auv1", "asc1"]
    connect = "10.250.1.1:7447"      # how this host reaches the world (default: its first address)

Every role (world, recorder, channel) and every vehicle of the scenario runs on exactly one host.
The recorder writes the run folder: on a ``shared`` host (same path, e.g. NFS) or one with an
empty prefix (this machine) straight into the launcher's folder; on any other host into a fresh
folder ``WORKDIR/cpf-fleet-run-RUNID`` there, which the launcher copies back through the host's
prefix when the run ends, fails or is interrupted (:func:`fetch_folder`: a tar stream from
``python -P -m fleet.run.remote fetch DIR`` on the host, then ``… remove DIR``). Bad input:
:class:`HostsError` (file, key, reason; exit 2).
"""

from __future__ import annotations

import contextlib
import ipaddress
import shlex
import subprocess
import tarfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from fleet.scenario.schema import ScenarioError

ROLES = ("world", "recorder", "channel")
DEFAULT_PORT = 7447
RUN_DIR_PREFIX = "cpf-fleet-run-"  # a remote recorder's folder: WORKDIR/cpf-fleet-run-RUNID
TMP = "@TMP@"  # in a remote command: the host's temp folder (fleet.run.remote resolves it)
FETCH_TIMEOUT_S = 900.0  # the copy-back of a remote recorder's folder (run.rrd can be large)


class HostsError(ScenarioError):
    """A hosts file that cannot be used (file, key, reason): ``fleet run`` exits 2."""


@dataclass
class Host:
    name: str
    prefix: list[str]
    roles: list[str] = field(default_factory=list)
    vehicles: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)  # the world's host only: addresses (no port)
    connect: str | None = None  # "ADDRESS:PORT" of the world as seen from this host
    shared: bool = False
    python: str = "python3"
    workdir: str | None = None  # where a non-shared recorder writes the run on this host (default: its temp folder)

    def command(self, args: list[str]) -> list[str]:
        """The local command that runs ``python -P -m fleet.run.remote ARGS…`` on this host (``-P``:
        the folder the process starts in is not on its module path: the host's installed fleet runs)."""
        inner = [self.python, "-P", "-m", "fleet.run.remote", *args]
        if self.prefix[:1] == ["ssh"]:  # ssh joins its arguments into one remote shell line
            return [*self.prefix, shlex.join(inner)]
        return [*self.prefix, *inner]


@dataclass
class HostPlan:
    path: str
    port: int
    hosts: list[Host]
    tls_dir: Path | None = None  # certificates given by the user (ca.pem, router.pem, …)

    def host_of(self, role: str, pid: str) -> Host:
        for h in self.hosts:
            if (role == "vehicle" and pid in h.vehicles) or (role != "vehicle" and role in h.roles):
                return h
        raise KeyError((role, pid))

    @property
    def world(self) -> Host:
        return self.host_of("world", "world")

    def recorder_dir(self, run_id: str) -> str | None:
        """Where the recorder writes the run on its host, when that is not the launcher's folder
        (a non-shared host with a prefix); None when it writes the launcher's folder itself."""
        h = self.host_of("recorder", "recorder")
        if h.shared or not h.prefix:
            return None
        return f"{(h.workdir or TMP).rstrip('/') or '/'}/{RUN_DIR_PREFIX}{run_id}"

    def world_endpoint(self, host: Host) -> str:
        """The endpoint the processes on ``host`` connect to: loopback TCP on the world's own host
        (it never leaves the host), TLS everywhere else."""
        if host is self.world:
            return f"tcp/127.0.0.1:{self.port}"
        return f"tls/{host.connect or f'{self.world.listen[0]}:{self.port}'}"

    def listen_endpoints(self) -> list[str]:
        return [f"tcp/127.0.0.1:{self.port}", *(f"tls/{a}:{self.port}" for a in self.world.listen)]

    def tls_names(self) -> list[str]:
        """Every address a client may reach the world by (the router certificate's names)."""
        names = list(self.world.listen)
        for h in self.hosts:
            if h.connect:
                names.append(h.connect.rsplit(":", 1)[0])
        return names


def _strings(path: str, key: str, value: object) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise HostsError(path, key, "expected a list of strings")
    return list(value)


def load_hosts(path: str, vehicle_ids: list[str]) -> HostPlan:
    """Read and check a hosts file against the scenario's vehicles."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise HostsError(path, "", exc.strerror or str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise HostsError(path, "", f"not TOML: {exc}") from None
    unknown = set(data) - {"port", "python", "hosts", "tls_dir"}
    if unknown:
        raise HostsError(path, sorted(unknown)[0], "unknown key (port, python, tls_dir, hosts)")
    port = data.get("port", DEFAULT_PORT)
    if not isinstance(port, int) or not 0 < port < 65536:
        raise HostsError(path, "port", "expected a TCP port (1-65535)")
    python = data.get("python", "python3")
    if not isinstance(python, str) or not python:
        raise HostsError(path, "python", "expected a string")
    tables = data.get("hosts")
    if not isinstance(tables, dict) or not tables:
        raise HostsError(path, "hosts", "expected at least one [hosts.NAME] table")
    hosts: list[Host] = []
    for name, t in tables.items():
        key = f"hosts.{name}"
        if not isinstance(t, dict):
            raise HostsError(path, key, "expected a table")
        bad = set(t) - {"prefix", "roles", "vehicles", "listen", "connect", "shared", "python", "workdir"}
        if bad:
            raise HostsError(path, f"{key}.{sorted(bad)[0]}", "unknown key")
        prefix = _strings(path, f"{key}.prefix", t["prefix"]) if "prefix" in t else \
            ["ssh", "-T", "-o", "BatchMode=yes", name]
        roles = _strings(path, f"{key}.roles", t.get("roles", []))
        for r in roles:
            if r not in ROLES:
                raise HostsError(path, f"{key}.roles", f"{r!r} is not a role ({', '.join(ROLES)}; vehicles apart)")
        listen = _strings(path, f"{key}.listen", t.get("listen", []))
        for a in listen:
            try:
                ipaddress.ip_address(a.strip("[]"))
            except ValueError:
                raise HostsError(path, f"{key}.listen", f"{a!r} is not an IP address") from None
        connect = t.get("connect")
        if connect is not None and (not isinstance(connect, str) or ":" not in connect):
            raise HostsError(path, f"{key}.connect", "expected ADDRESS:PORT")
        shared = t.get("shared", False)
        if not isinstance(shared, bool):
            raise HostsError(path, f"{key}.shared", "expected true or false")
        host_python = t.get("python", python)
        if not isinstance(host_python, str) or not host_python:
            raise HostsError(path, f"{key}.python", "expected a string")
        workdir = t.get("workdir")
        if workdir is not None and (not isinstance(workdir, str) or not workdir.startswith("/")):
            raise HostsError(path, f"{key}.workdir", "expected an absolute path on that host")
        hosts.append(Host(name, prefix, roles, _strings(path, f"{key}.vehicles", t.get("vehicles", [])),
                          listen, connect, shared, host_python, workdir))
    wanted = [(r, r) for r in ROLES] + [("vehicle", v) for v in vehicle_ids]
    for role, pid in wanted:
        on = [h.name for h in hosts if (pid in h.vehicles if role == "vehicle" else role in h.roles)]
        what = f"vehicle {pid}" if role == "vehicle" else f"the {role}"
        if len(on) != 1:
            raise HostsError(path, "hosts", f"{what} must run on exactly one host (it is on {len(on)})")
    for h in hosts:
        extra = set(h.vehicles) - set(vehicle_ids)
        if extra:
            raise HostsError(path, f"hosts.{h.name}.vehicles", f"{sorted(extra)[0]!r} is not a vehicle of the "
                             f"scenario ({', '.join(vehicle_ids)})")
    plan = HostPlan(path, port, hosts)
    world = plan.world
    others = [h for h in hosts if h is not world]
    if others and not world.listen:
        raise HostsError(path, f"hosts.{world.name}.listen", "the world's host needs the addresses it listens on")
    if world.listen and world.listen[0] in ("0.0.0.0", "::"):
        raise HostsError(path, f"hosts.{world.name}.listen", "name the addresses (the certificate names them)")
    tls_dir = data.get("tls_dir")
    if tls_dir is not None:
        d = (Path(path).parent / str(tls_dir)).resolve()
        missing = [f for f in ("ca.pem", "router.pem", "router-key.pem", "client.pem", "client-key.pem")
                   if not (d / f).is_file()]
        if missing:
            raise HostsError(path, "tls_dir", f"{d}: no {missing[0]}")
        plan.tls_dir = d
    return plan


def fetch_folder(host: Host, remote_dir: str, dest: Path, log_path: Path) -> str:
    """Copy a remote recorder's folder back into ``dest`` and remove it there; "" when done, else
    why not (the folder then stays on the host, and the reason says where).

    ``PREFIX… python -P -m fleet.run.remote fetch DIR`` waits until the recorder that writes DIR has
    ended (it holds a lock on DIR for as long as it runs), then writes DIR as a tar stream to its
    standard output; only regular files and folders inside ``dest`` are taken. Once every byte is
    in, ``… remove DIR`` deletes the remote copy."""
    with open(log_path, "ab") as log_f:
        try:
            proc = subprocess.Popen(host.command(["fetch", remote_dir]), stdout=subprocess.PIPE, stderr=log_f,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as exc:
            return f"could not copy the run folder back from host {host.name} ({exc}): it stays there at {remote_dir}"
        timer = threading.Timer(FETCH_TIMEOUT_S, proc.kill)
        timer.start()
        error = ""
        try:
            assert proc.stdout is not None
            with tarfile.open(fileobj=proc.stdout, mode="r|") as tar:
                for m in tar:
                    parts = Path(m.name).parts
                    if Path(m.name).is_absolute() or ".." in parts or not (m.isfile() or m.isdir()):
                        raise tarfile.TarError(f"refused member {m.name!r}")
                    if parts and parts != (".",):
                        kw = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
                        tar.extract(m, dest, set_attrs=False, **kw)
        except (tarfile.TarError, OSError) as exc:
            error = f"{exc.__class__.__name__}: {exc}"
        finally:
            with contextlib.suppress(OSError):
                proc.stdout.close()  # type: ignore[union-attr]
            rc = proc.wait()
            timer.cancel()
        if rc == 3:  # fleet.run.remote.NO_FOLDER (an empty stream: no tar either)
            return f"no run folder on host {host.name} at {remote_dir}: the recorder never started there"
        if rc != 0 or error:
            why = error or f"fetch exited with code {rc}"
            return f"could not copy the run folder back from host {host.name} ({why}; log: {log_path}): " \
                   f"it stays there at {remote_dir}"
        try:  # the copy is complete: a remote copy that cannot be removed is noted, not a failure
            rc = subprocess.run(host.command(["remove", remote_dir]), stdout=log_f, stderr=log_f,
                                stdin=subprocess.DEVNULL, timeout=120).returncode
        except subprocess.TimeoutExpired:
            rc = None
        if rc != 0:
            log_f.write(f"remove {remote_dir} on {host.name}: {f'exit {rc}' if rc else 'timed out'}\n".encode())
    return ""
