"""The transport every process shares: the Zenoh session, publishers, the lockstep mailbox.

Each process (:class:`fleet.bus.node.Node`) opens one session with :func:`open_session` from its
:class:`fleet.bus.options.SessionOptions` (multicast scouting off, explicit endpoints: loopback by
default, any hosts with ``--connect``/``--listen``), subscribes through a :class:`Mailbox`, then
declares its liveliness token: Zenoh callbacks only decode and file messages by (kind, key); the
main thread waits on a condition with a deadline. Malformed payloads are counted and dropped.
Publishers are reliable with congestion control BLOCK, so nothing a run records is dropped
(congestion control DROP loses messages of a burst).

Trust (docs/keys.md §Trust, docs/decisions.md): the world's session is a Zenoh *router* that
accepts only clients proving a per-role password (``transport/auth/usrpwd``, the run's dictionary
file) and lets each role publish only its own keys (``access_control``, :func:`acl_config`); every
other process is a *client* of it, so every message between two processes crosses the world's
access control; with direct links (``SessionOptions.peer``, one host) the channel and the vehicles
are peers and the vehicles' packets go straight to the channel's listener, which has its own
dictionary and access control (:func:`listener_acl`). Receivers check what they can themselves:
one message type per key, the sender's id against the key (:meth:`Keys.sender`), the tick they
expect (``FORGED`` from a ``file`` callback); what fails is dropped and counted (``forged``).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import hmac
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from fleet.bus.keys import Keys
from fleet.bus.messages import Control, Message, MessageError, decode
from fleet.bus.options import SessionOptions

log = logging.getLogger("fleet.bus")
BLOCK_BEFORE_CLOSE_S = 5.0  # Zenoh's own wait_before_close: the least a blocked link waits


def zenoh_config(*, listen: list[str], connect: list[str], config_file: str | None = None,
                 role: str | None = None, credentials: dict[str, Any] | None = None,
                 acl: dict[str, Any] | None = None, lease_s: float | None = None, peer: bool = False) -> zenoh.Config:
    """The world (``role="world"``) is a router listening on ``listen``; every other session is a
    client of it (``connect``), or with ``peer`` a Zenoh peer linked to ``connect`` alone (the world
    and the listeners of :data:`PEER_LISTENERS`), listening on ``listen`` (a listener's; a vehicle's
    is empty); the world then brokers nothing between peers. No multicast or gossip scouting
    (values are JSON5). ``credentials``: a client's ``user``/``password``, a listener's also its
    ``dictionary_file``, or the router's ``dictionary_file``; ``acl``: the router's or a listener's
    access control (:func:`acl_config`).

    ``lease_s``: the transport lease (``transport/link/tx/lease``, ms in Zenoh; its default 10 s):
    how long a silent process stays alive. Zenoh sends ``keep_alive`` (4) keep-alives per lease, a
    ratio, so it needs no adjustment (the scenario's ``faults.lease_s``). A link whose queue is
    blocked (its reader paused) is closed no sooner than the lease either
    (``…/congestion_control/block/wait_before_close``, Zenoh's default 5 s): a process paused for
    less than the lease loses nothing (docs/decisions.md "A stall within the lease costs nothing")."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    router = role == "world"
    peer_mode = peer and not router
    cfg.insert_json5("mode", '"router"' if router else '"peer"' if peer_mode else '"client"')
    if peer_mode:  # explicit links only: the world, and the listeners (started at the same time: retried)
        cfg.insert_json5("scouting/gossip/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("connect/exit_on_failure", "true")
        cfg.insert_json5("connect/retry", '{"period_init_ms": 20, "period_max_ms": 200, "period_increase_factor": 1.5}')
    if router and peer:  # peers linked to each other talk directly: no second copy through the router
        cfg.insert_json5("routing/router/peers_failover_brokering", "false")
    if lease_s is not None:
        cfg.insert_json5("transport/link/tx/lease", str(round(lease_s * 1000.0)))
        cfg.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                         str(round(max(lease_s, BLOCK_BEFORE_CLOSE_S) * 1e6)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if router and not listen and connect and all(_is_loopback(e) for e in connect):
        listen = ["tcp/127.0.0.1:0"]  # stay on loopback (Zenoh's default listens on every interface)
    if listen and router:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if not router:  # a refused client (no or wrong credentials) fails instead of retrying forever
        cfg.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    for name in ("user", "password", "dictionary_file"):
        if credentials and credentials.get(name):
            cfg.insert_json5(f"transport/auth/usrpwd/{name}", json.dumps(credentials[name]))
    if acl is not None:
        cfg.insert_json5("access_control", json.dumps(acl))
    tls = (credentials or {}).get("tls")
    if tls:
        insert_tls(cfg, tls, router=router)
    return cfg


# -- TLS across hosts (docs/multi-host.md §Secure) ------------------------------------------------
TLS_FILES = ("ca.pem", "router.pem", "router-key.pem", "client.pem", "client-key.pem")


def insert_tls(cfg: zenoh.Config, tls: dict[str, Any], *, router: bool) -> None:
    """Zenoh's TLS with mutual authentication (``transport/link/tls``): the router presents
    ``router.pem`` and accepts only clients whose certificate the run's CA signed; a client checks
    the router's certificate (name included) against the same CA. ``tls``: the folder of
    :data:`TLS_FILES` (``{"dir": …}``) or their paths by Zenoh's names."""
    if "dir" in tls:
        d = Path(tls["dir"])
        tls = {"root_ca_certificate": d / "ca.pem",
               **({"listen_certificate": d / "router.pem", "listen_private_key": d / "router-key.pem"} if router else
                  {"connect_certificate": d / "client.pem", "connect_private_key": d / "client-key.pem"})}
    for name, value in tls.items():
        cfg.insert_json5(f"transport/link/tls/{name}", json.dumps(str(value)))
    cfg.insert_json5("transport/link/tls/enable_mtls", "true")


def write_tls(folder: Path, names: list[str], *, days: int = 2) -> Path:
    """A run's certificates in ``folder`` (0700, :data:`TLS_FILES` 0600): a CA made for this run
    alone, whose private key is never written (nobody can issue another certificate), the
    router's certificate for ``names`` (IP addresses or DNS names the clients connect to; loopback
    always) and one client certificate. ECDSA P-256, valid ``days``."""
    from cryptography.x509.oid import ExtendedKeyUsageOID as Eku

    return write_certificates(folder, "cpf-fleet run CA",
                              [("cpf-fleet world", [Eku.SERVER_AUTH], [*names, "127.0.0.1", "localhost"]),
                               ("cpf-fleet client", [Eku.CLIENT_AUTH], [])], TLS_FILES, days=days)


def write_certificates(folder: Path, ca_name: str, leaves: list[tuple[str, list[Any], list[str]]],
                       files: tuple[str, ...], *, days: int) -> Path:
    """``folder`` (0700) with a CA named ``ca_name`` made for it alone (its private key never
    written) and one certificate per leaf (common name, extended key usages, subject alternative
    names: IP addresses or DNS names, none for a certificate that names no host), written 0600
    as ``files``: the CA's certificate, then each leaf's certificate and key. ECDSA P-256, valid
    ``days`` (from five minutes ago: clocks differ)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(minutes=5)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name(ca_name)).issuer_name(name(ca_name))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    texts = [ca.public_bytes(serialization.Encoding.PEM).decode()]
    for cn, usages, sans in leaves:
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca.subject).public_key(key.public_key())
             .serial_number(x509.random_serial_number()).not_valid_before(now)
             .not_valid_after(now + datetime.timedelta(days=days))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage(usages), critical=False))
        if sans:
            alt: list[x509.GeneralName] = []
            for s in dict.fromkeys(sans):
                try:
                    alt.append(x509.IPAddress(ipaddress.ip_address(s.strip("[]"))))
                except ValueError:
                    alt.append(x509.DNSName(s))
            b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        texts += [b.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM).decode(),
                  key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()).decode()]
    for file, text in zip(files, texts, strict=True):
        _write_private(folder / file, text)
    return folder


CONNECT_TIMEOUT_MS = 30000
# With direct links (``SessionOptions.peer``) these roles listen, and these link to each: every
# vehicle to the channel. Only the listener's link to the world has no username at the listener.
PEER_LISTENERS: dict[str, tuple[str, ...]] = {"channel": ("vehicle",)}


def role_user(role: str, pid: str) -> str:
    """The Zenoh username of a process (one per role and id)."""
    if ":" in pid or any(c.isspace() for c in pid):
        raise ValueError(f"process id {pid!r} cannot be a Zenoh username (no ':' or spaces)")
    return f"{role}/{pid}"


def role_password(secret: bytes, role: str, pid: str) -> str:
    """HMAC-SHA256(secret, role/id): each role's password, derived from the run's secret."""
    return hmac.new(secret, role_user(role, pid).encode(), hashlib.sha256).hexdigest()


def run_roles(vehicle_ids: list[str]) -> list[tuple[str, str]]:
    """Every client (role, id) of a run: the channel, the recorder, each vehicle, an observer."""
    return [("channel", "channel"), ("recorder", "recorder"), *(("vehicle", v) for v in vehicle_ids),
            ("observer", "observer")]


def _write_private(path: Path, text: str) -> None:
    """Create ``path`` readable and writable by its owner only (0600), whatever the umask."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        os.fchmod(fd, 0o600)
        f.write(text)


def write_credentials(folder: Path, secret: bytes, vehicle_ids: list[str], *,
                      peer: bool = False) -> dict[tuple[str, str], Path]:
    """The run's credentials: ``folder`` (0700) with the world's password dictionary ``users``
    and one ``<role>-<id>.json`` per client role (0600 each). With ``peer`` (direct links) each
    listener of :data:`PEER_LISTENERS` also gets ``<role>-users``, the dictionary of the roles that
    link to it alone, named in its file. Returns the file of each process."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    users = folder / "users"
    files: dict[tuple[str, str], Path] = {}
    lines: dict[tuple[str, str], str] = {}
    for role, pid in run_roles(vehicle_ids):
        user, password = role_user(role, pid), role_password(secret, role, pid)
        lines[(role, pid)] = f"{user}:{password}"
        files[(role, pid)] = folder / f"{role}-{pid}.json"
        own: dict[str, str] = {"user": user, "password": password}
        if peer and role in PEER_LISTENERS:
            own["dictionary_file"] = str(folder / f"{role}-users")
        _write_private(files[(role, pid)], json.dumps(own) + "\n")
    if peer:
        for role, linked in PEER_LISTENERS.items():
            _write_private(folder / f"{role}-users",
                           "".join(f"{line}\n" for (r, _), line in lines.items() if r in linked))
    _write_private(users, "\n".join(lines.values()) + "\n")
    files[("world", "world")] = folder / "world.json"
    _write_private(files[("world", "world")], json.dumps({"dictionary_file": str(users)}) + "\n")
    return files


def read_credentials(path: str) -> dict[str, Any]:
    """A process's credential file (``--credentials``); a bad one is a one-line error and exit 2."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        die(f"{path}: credentials: {exc.__class__.__name__}: {exc}")
    if not isinstance(data, dict) or not (("user" in data and "password" in data) or "dictionary_file" in data):
        die(f"{path}: credentials: expected {{user, password}} or {{dictionary_file}}")
    return {k: v if k == "tls" and isinstance(v, dict) else str(v) for k, v in data.items()}


def acl_config(keys: Keys, vehicle_ids: list[str]) -> dict[str, Any]:
    """The world's access control: default deny; every client may subscribe under the run's keys
    and receive what the router forwards; each role may put only on its own keys and declare only
    its own liveliness token (docs/keys.md §Trust)."""
    b = keys.base
    own: dict[tuple[str, str], list[str]] = {
        ("channel", "channel"): [f"{b}/channel/rx/*", keys.events, keys.finished("channel", "channel"),
                                 keys.alive("channel", "channel")],
        ("recorder", "recorder"): [keys.recorder_ack, keys.finished("recorder", "recorder"),
                                   keys.alive("recorder", "recorder")],
        **{("vehicle", v): [keys.cmd(v), keys.tx(v), keys.telemetry(v), keys.finished("vehicle", v),
                            keys.alive("vehicle", v)] for v in vehicle_ids},
    }
    rules: list[dict[str, Any]] = [
        {"id": "forward", "permission": "allow", "flows": ["egress"], "key_exprs": [f"{b}/**"],
         "messages": ["put", "delete", "declare_subscriber", "liveliness_token",
                      "declare_liveliness_subscriber", "liveliness_query", "query", "reply"]},
        {"id": "listen", "permission": "allow", "flows": ["ingress"], "key_exprs": [f"{b}/**"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for i, (role, pid) in enumerate(run_roles(vehicle_ids)):
        rule_ids = ["forward", "listen"]
        if (role, pid) in own:
            rules.append({"id": f"own{i}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "liveliness_token"], "key_exprs": own[(role, pid)]})
            rule_ids.append(f"own{i}")
        subjects.append({"id": f"s{i}", "usernames": [role_user(role, pid)]})
        policies.append({"rules": rule_ids, "subjects": [f"s{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def listener_acl(keys: Keys, vehicle_ids: list[str], listener: str) -> dict[str, Any]:
    """A listener's access control (direct links, :data:`PEER_LISTENERS`): each role that links to
    it may put on no key another process owns (every key of the world, the other roles and the other
    vehicles, their goodbyes and liveliness tokens). The default is allow: the link the listener
    opened to the world carries no username, and the world (trusted: it is the router) sends and
    relays what it must on it."""
    b = keys.base
    owned: dict[tuple[str, str], list[str]] = {
        ("world", "world"): [f"{b}/world/**"], ("channel", "channel"): [f"{b}/channel/**"],
        ("recorder", "recorder"): [f"{b}/recorder/**"],
        **{("vehicle", v): [f"{b}/vehicle/{v}/**"] for v in vehicle_ids}}
    for role, pid in [("world", "world"), *run_roles(vehicle_ids)]:
        owned.setdefault((role, pid), []).extend([keys.finished(role, pid), f"{b}/alive/{role}/{pid}"])
    rules, subjects, policies = [], [], []
    for i, (role, pid) in enumerate(run_roles(vehicle_ids)):
        if role not in PEER_LISTENERS[listener]:
            continue
        rules.append({"id": f"others{i}", "permission": "deny", "flows": ["ingress"],
                      "messages": ["put", "delete", "liveliness_token", "query", "reply"],
                      "key_exprs": [k for who, ks in owned.items() if who != (role, pid) for k in ks]})
        subjects.append({"id": f"s{i}", "usernames": [role_user(role, pid)]})
        policies.append({"rules": [f"others{i}"], "subjects": [f"s{i}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0]
    return host.startswith("127.") or host in ("localhost", "[::1]")


@contextlib.contextmanager
def open_session(opts: SessionOptions, role: str | None = None,
                 vehicle_ids: list[str] | tuple[str, ...] = ()) -> Iterator[zenoh.Session]:
    """The process's session (:func:`zenoh_config` from ``opts``); the world's (``role="world"``)
    enforces the run's access control when it has credentials (``vehicle_ids``: the scenario's)."""
    creds = read_credentials(opts.credentials) if opts.credentials else None
    acl = None
    if creds and role == "world":
        acl = acl_config(Keys(opts.run_id), list(vehicle_ids))
    elif creds and opts.peer and role in PEER_LISTENERS:
        acl = listener_acl(Keys(opts.run_id), list(vehicle_ids), role)
    cfg = zenoh_config(listen=list(opts.listen), connect=list(opts.connect), config_file=opts.zenoh_config,
                       role=role, credentials=creds, acl=acl, lease_s=opts.lease_s, peer=opts.peer)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:  # refused credentials, an unreachable world: one line, exit 2
        die(f"cannot open the bus ({', '.join(opts.connect or opts.listen)}): {str(exc).split(' at ')[0]}")
    with session:
        yield session


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
        express=True,  # lockstep messages are on the critical path: no batching delay
    )


class TickTrace:
    """Timestamps of the lockstep's path, for ``bench/bench_lockstep.py --decompose``: off unless
    ``CPF_TICK_TRACE=DIR`` is set, then each process keeps (event, k, CLOCK_MONOTONIC seconds) in
    memory — a clock shared by the processes of one host — and writes them to ``DIR/<name>.csv``
    at :meth:`save`. Events: ``<kind>_in``/``<kind>_filed`` when a message of a slot (kind, k, …)
    enters a subscriber's callback and is filed (:class:`Mailbox`), and whatever the loops mark."""

    def __init__(self) -> None:
        self.dir = os.environ.get("CPF_TICK_TRACE") or None
        self.rows: list[tuple[str, int, float]] = []

    def mark(self, event: str, k: int, t: float | None = None) -> None:
        if self.dir is not None:
            self.rows.append((event, k, time.monotonic() if t is None else t))

    def save(self, name: str) -> None:
        if self.dir is None:
            return
        with open(Path(self.dir) / f"{name}.csv", "w", encoding="utf-8") as f:
            f.write("event,k,t_s\n")
            f.writelines(f"{e},{k},{t!r}\n" for e, k, t in self.rows)


TRACE = TickTrace()

# the world logs this line at ticks 0, 10 and at the end (k = ticks); the launcher reads startup_s from tick 0's
TICK_MARK = "world: tick {k} starts at unix time "
FORGED = object()  # what a ``file`` callback returns for a message that cannot be genuine (counted)


class Mailbox:
    """Messages filed by (kind, key) for the main thread; liveliness of the run's processes.

    ``file`` turns a message into a slot key (None to ignore it, ``FORGED`` to drop and count
    it); ``wait(pred, timeout)`` blocks until ``pred()`` holds, the deadline passes or
    :meth:`stop` is called. Before ``file`` sees a message, the mailbox drops and counts as
    ``forged`` one of another type than the key carries, and one whose sender id differs from
    the key's (``keys``: the run's keys, :meth:`Keys.sender`).
    """

    def __init__(self, keys: Keys | None = None) -> None:
        self.cond = threading.Condition()
        self.keys = keys
        self._sender = None if keys is None else functools.lru_cache(maxsize=1024)(keys.sender)  # per key, once
        self.slots: dict[Any, Message] = {}
        self.malformed = 0
        self.forged = 0
        self.present: set[tuple[str, str]] = set()
        self.lost: list[tuple[str, str]] = []
        self.stopped = False
        self.stop_reason = ""
        self.control: Message | None = None
        self._subs: list[Any] = []  # keep subscriber objects referenced

    # -- callbacks (Zenoh threads): decode, check, file, notify; nothing else ----------------------
    def _receive(self, sample: zenoh.Sample, expect: type[Message] | None) -> Message | None:
        """The sample's message, or None (counted) if it is malformed or forged."""
        try:
            msg = decode(sample.payload.to_bytes())
        except MessageError as exc:
            with self.cond:
                self.malformed += 1
            log.warning("dropped malformed message on %s: %s", sample.key_expr, exc)
            return None
        why = ""
        if expect is not None and type(msg) is not expect:
            why = f"a {msg.TYPE} on a {expect.TYPE} key"
        elif self._sender is not None:
            sender = self._sender(str(sample.key_expr))
            if sender is not None:
                field, value = sender
                carried = f"{getattr(msg, 'role', '')}/{getattr(msg, 'pid', '')}" if field == "role/pid" \
                    else getattr(msg, field, value)
                if carried != value:
                    why = f"{field} {carried!r} on the key of {value!r}"
        if why:
            self.count_forged(f"{why} ({sample.key_expr})")
            return None
        return msg

    def count_forged(self, what: str) -> None:
        with self.cond:
            self.forged += 1
        log.warning("dropped forged message: %s", what)

    def subscribe(
        self, session: zenoh.Session, key: str, file: Callable[[Message], Any], expect: type[Message]
    ) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            t_in = time.monotonic() if TRACE.dir else 0.0
            msg = self._receive(sample, expect)
            if msg is None:
                return
            with self.cond:  # file() runs under the lock: it may look at the slots
                slot = file(msg)
                if slot is FORGED:
                    self.count_forged(f"{msg.TYPE} for tick {getattr(msg, 'k', '?')} ({sample.key_expr})")
                    return
                if slot is None:  # not for this process, or too late for its tick
                    return
                self.slots[slot] = msg
                if TRACE.dir and isinstance(slot, tuple) and len(slot) > 1 and isinstance(slot[1], int):
                    TRACE.mark(f"{slot[0]}_in", slot[1], t_in)
                    TRACE.mark(f"{slot[0]}_filed", slot[1])
                self.cond.notify_all()

        self._subs.append(session.declare_subscriber(key, on_sample))

    def subscribe_stream(self, session: zenoh.Session, key: str, expect: type[Message] | None,
                         sink: Callable[[Message], None]) -> None:
        """Deliver every valid message to ``sink`` (called on Zenoh's thread: keep it trivial)."""

        def on_sample(sample: zenoh.Sample) -> None:
            msg = self._receive(sample, expect)
            if msg is None:
                return
            with self.cond:
                sink(msg)
                self.cond.notify_all()

        self._subs.append(session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, session: zenoh.Session, keys: Keys,
                         expected: set[tuple[str, str]] | None = None) -> None:
        """Track the run's liveliness tokens; one of a (role, id) not in ``expected`` (when given)
        is ignored and counted as forged."""

        def on_token(sample: zenoh.Sample) -> None:
            who = keys.parse_alive(str(sample.key_expr))
            if who is None:
                return
            if expected is not None and who not in expected:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.count_forged(f"liveliness token of {who[0]}/{who[1]}, not of this run")
                return
            with self.cond:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.present.add(who)
                else:
                    self.present.discard(who)
                    self.lost.append(who)
                self.cond.notify_all()

        self._subs.append(session.liveliness().declare_subscriber(keys.alive_all, on_token, history=True))

    def watch_control(self, session: zenoh.Session, keys: Keys) -> None:
        def on_control(msg: Message) -> None:
            self.control = msg

        self.subscribe_stream(session, keys.control, Control, on_control)

    # -- main thread -------------------------------------------------------------------------------
    def stop(self, reason: str) -> None:
        with self.cond:
            if not self.stopped:
                self.stopped, self.stop_reason = True, reason
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout_s: float | None) -> bool:
        """True when ``pred()`` holds (checked under the lock); False on timeout or stop."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                if self.stopped:
                    return False
                remaining = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
            return True

    def pop(self, slot: Any) -> Message | None:
        with self.cond:
            return self.slots.pop(slot, None)


def install_stop_handlers(mailbox: Mailbox) -> None:
    """SIGINT/SIGTERM end the process's loop cleanly (no traceback), whatever it is waiting on."""

    def handler(signum: int, _frame: Any) -> None:
        mailbox.stop(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


_LOADED: dict[tuple[str, int, int], Any] = {}  # (path, mtime, size) → Scenario, filled by the fork server


def read_scenario_arg(path: str):
    """Load the ``--scenario`` file of a process; a bad one is a one-line error and exit 2. A file
    the vehicle fork server (fleet/run/forkserver.py) loaded before forking is not parsed again
    (the same file, unchanged: its path, mtime and size; the Scenario is frozen)."""
    from fleet.scenario.config import load_scenario  # local: keeps bus importable without the schema
    from fleet.scenario.schema import ScenarioError

    try:
        st = os.stat(path)
        key = (str(Path(path).resolve()), st.st_mtime_ns, st.st_size)
    except OSError:
        key = None
    if key is not None and key in _LOADED:
        return _LOADED[key]
    try:
        sc = load_scenario(str(Path(path)))
    except ScenarioError as exc:
        die(str(exc))
    if key is not None:
        _LOADED[key] = sc
    return sc


def die(message: str, code: int = 2) -> None:
    """One line on stderr and a non-zero exit: how every process reports bad input."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


def linger_until_gone(mailbox: Mailbox, who: tuple[str, str], timeout_s: float = 30.0) -> None:
    """Keep the session open until ``who`` (normally the recorder) has left, so that everything
    this process published reaches it before the session closes."""
    deadline = time.monotonic() + timeout_s
    with mailbox.cond:
        while who in mailbox.present and time.monotonic() < deadline:
            mailbox.cond.wait(0.1)


def wait_matching(publishers: list[zenoh.Publisher], mailbox: Mailbox, timeout_s: float) -> bool:
    """Wait until every publisher has a matching subscriber (its peer's subscription has reached
    this session), so that the first message of the run cannot be published into the void. Every
    process declares its subscribers first, then waits here, then declares its liveliness token."""
    deadline = time.monotonic() + timeout_s
    pause = 0.005  # growing to 50 ms: 64 vehicles polling every 5 ms through a slow start-up burnt a core
    while time.monotonic() < deadline and not mailbox.stopped:
        if all(p.matching_status.matching for p in publishers):
            return True
        time.sleep(pause)
        pause = min(0.05, pause * 1.5)
    return all(p.matching_status.matching for p in publishers)
