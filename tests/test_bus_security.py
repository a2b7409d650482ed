"""A bus that trusts no stranger (docs/keys.md §Trust, docs/reliability.md §Attacks).

Zenoh's own mechanisms, measured on real sessions in this process: a client without the run's
credentials (or with a wrong password) cannot join the world's router; the access control lets a
role put only on its own keys and declare only its own liveliness token. The receivers' own checks
(one message type per key, the sender id against the key, the tick they expect, unexpected
liveliness tokens), on real Zenoh sessions. Then real fleets under attack: each attack replayed by
a stranger leaves trace.csv byte-identical to a clean run; replayed by an insider holding one
vehicle's credentials, the forged messages are dropped and counted (``forged_messages``); the
secret and the passwords appear on no command line and in no environment.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from procs import wait_for
from rogue import Rogue

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Telemetry
from fleet.bus.session import FORGED, Mailbox, acl_config, listener_acl, write_credentials, zenoh_config
from fleet.run.recorder import RunRecorder
from fleet.scenario.config import load_scenario

IDS = ["a", "b"]


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def bus(tmp_path: Path):
    """A world-like router with the run's dictionary and access control, and a client factory."""
    keys = Keys("t")
    files = write_credentials(tmp_path / "credentials", b"0123456789abcdef" * 2, IDS)
    endpoint = free_endpoint()
    world_creds = json.loads(files[("world", "world")].read_text())
    router = zenoh.open(zenoh_config(listen=[endpoint], connect=[], role="world", credentials=world_creds,
                                     acl=acl_config(keys, IDS)))
    opened: list[zenoh.Session] = [router]

    def client(role: tuple[str, str] | None, password: str | None = None) -> zenoh.Session:
        creds = json.loads(files[role].read_text()) if role else None
        if password is not None:
            creds = {"user": "vehicle/a", "password": password}
        cfg = zenoh_config(listen=[], connect=[endpoint], credentials=creds)
        cfg.insert_json5("connect/timeout_ms", "1500")
        s = zenoh.open(cfg)
        opened.append(s)
        return s

    yield keys, router, client, files
    for s in reversed(opened):
        s.close()


KEEP: list[object] = []  # subscribers live as long as they are referenced


def heard(session: zenoh.Session, key: str) -> list[str]:
    got: list[str] = []
    KEEP.append(session.declare_subscriber(key, lambda s: got.append(str(s.key_expr))))
    return got


def test_a_client_without_the_credentials_cannot_join(bus) -> None:
    _, _, client, files = bus
    with pytest.raises(zenoh.ZError):
        client(None)
    with pytest.raises(zenoh.ZError):
        client(None, password="guess")
    client(("vehicle", "a"))  # the right password opens
    for f in files.values():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert stat.S_IMODE(next(iter(files.values())).parent.stat().st_mode) == 0o700


def test_each_role_puts_only_on_its_own_keys(bus) -> None:
    keys, router, client, _ = bus
    got = heard(router, keys.everything)
    alive: list[tuple[str, str]] = []
    KEEP.append(router.liveliness().declare_subscriber(keys.alive_all, lambda s: alive.append(
        (str(s.key_expr), str(s.kind)))))
    a = client(("vehicle", "a"))
    b = client(("vehicle", "b"))
    b_hears = heard(b, keys.everything)
    time.sleep(0.3)
    a.put(keys.cmd("b"), b"forged")  # another vehicle's command
    a.put(keys.rx("b"), b"forged")  # the channel's key
    a.put(keys.truth, b"forged")  # the world's key
    token = a.liveliness().declare_token(keys.alive("vehicle", "ghost"))
    a.put(keys.cmd("a"), b"own")
    a.put(keys.tx("a"), b"own")
    own_token = a.liveliness().declare_token(keys.alive("vehicle", "a"))
    client(("observer", "observer")).put(keys.cmd("a"), b"observer")  # an observer only listens
    wait_for(lambda: len(got) >= 2 and alive, 10, "the allowed puts")
    time.sleep(0.3)
    assert sorted(got) == [keys.cmd("a"), keys.tx("a")]
    assert sorted(b_hears) == [keys.cmd("a"), keys.tx("a")]  # the router forwards what it allows
    assert alive == [(keys.alive("vehicle", "a"), "SampleKind.PUT")]
    token.undeclare()
    own_token.undeclare()


def test_a_listener_admits_only_who_links_to_it_each_on_its_own_keys(tmp_path: Path) -> None:
    """Direct links (docs/keys.md §Trust): the channel listens with a dictionary of the vehicles
    alone and its own access control; a vehicle's packets reach it directly, once (the world brokers
    nothing between peers), another vehicle's key from it is dropped, and a role that does not link to
    the channel (the observer), or a wrong password, cannot link."""
    keys = Keys("t")
    files = write_credentials(tmp_path / "credentials", b"0123456789abcdef" * 2, IDS, peer=True)
    creds = {who: json.loads(f.read_text()) for who, f in files.items()}
    users = (tmp_path / "credentials" / "channel-users").read_text().split()
    assert [u.split(":")[0] for u in users] == ["vehicle/a", "vehicle/b"]
    assert not (tmp_path / "credentials" / "recorder-users").exists()  # the recorder stays a client
    assert stat.S_IMODE((tmp_path / "credentials" / "channel-users").stat().st_mode) == 0o600
    world_ep, chan_ep = free_endpoint(), free_endpoint()
    opened = [zenoh.open(zenoh_config(listen=[world_ep], connect=[], role="world", peer=True,
                                      credentials=creds[("world", "world")], acl=acl_config(keys, IDS)))]
    world = opened[0]
    opened.append(zenoh.open(zenoh_config(listen=[chan_ep], connect=[world_ep], role="channel", peer=True,
                                          credentials=creds[("channel", "channel")],
                                          acl=listener_acl(keys, IDS, "channel"))))
    channel = opened[1]

    def peer(who: tuple[str, str], password: str | None = None) -> zenoh.Session:
        c = dict(creds[who], **({"password": password} if password else {}))
        cfg = zenoh_config(listen=[], connect=[world_ep, chan_ep], role=who[0], credentials=c, peer=True)
        cfg.insert_json5("connect/timeout_ms", "1500")
        opened.append(zenoh.open(cfg))
        return opened[-1]

    try:
        at_channel = heard(channel, keys.everything)
        at_world = heard(world, keys.everything)
        a = peer(("vehicle", "a"))
        b_hears = heard(peer(("vehicle", "b")), keys.rx("b"))
        # the subscriptions' way to each peer: a matching status says only that some subscriber matches
        # (the world's, to everything), not the channel's, so this waits as the file's other tests do
        time.sleep(0.3)
        a.put(keys.tx("b"), b"forged")  # another vehicle's packets, straight to the channel
        a.put(keys.rx("b"), b"forged")  # the channel's own key
        a.put(keys.tx("a"), b"own")
        world.put(keys.truth, b"truth")  # the world's, on the link the channel opened to it
        channel.put(keys.rx("b"), b"rx")  # to vehicle b, directly
        wait_for(lambda: len(at_channel) >= 3 and len(at_world) >= 3 and b_hears, 10, "the allowed puts")
        time.sleep(0.3)  # what was dropped or duplicated would have come by now
        assert sorted(at_channel) == sorted([keys.rx("b"), keys.tx("a"), keys.truth])  # once each (rx: its own)
        assert b_hears == [keys.rx("b")]
        assert sorted(at_world) == sorted([keys.rx("b"), keys.tx("a"), keys.truth])  # it listens to all: once each
        for who, password in ((("observer", "observer"), None), (("vehicle", "a"), "guess")):
            with pytest.raises(zenoh.ZError):  # not in the channel's dictionary / a wrong password
                peer(who, password)
    finally:
        for x in reversed(opened):
            x.close()


def test_receivers_drop_and_count_what_cannot_be_genuine(bus) -> None:
    """One message type per key, the sender's id against the key, the tick (a ``file`` callback's
    FORGED), liveliness tokens of processes the run does not have — on an insider's own keys,
    which the access control lets through."""
    keys, router, client, _ = bus
    mb = Mailbox(keys)
    current = {"k": 3}
    mb.subscribe(router, keys.cmd_all, lambda m: ("cmd", m.k, m.vid) if m.k == current["k"] else FORGED, Cmd)
    mb.watch_liveliness(router, keys, {("vehicle", "a"), ("vehicle", "b")})
    a = client(("vehicle", "a"))
    time.sleep(0.3)
    a.put(keys.cmd("a"), Control(kind="abort", k=0).encode())  # another type on a Cmd key
    a.put(keys.cmd("a"), Cmd(k=3, vid="b", tau_u_n=1.0, tau_r_nm=0.0).encode())  # claims to be b
    a.put(keys.cmd("a"), Cmd(k=9, vid="a", tau_u_n=1.0, tau_r_nm=0.0).encode())  # a future tick
    a.put(keys.cmd("a"), b"\x00garbage")  # malformed, counted apart
    a.put(keys.cmd("a"), Cmd(k=3, vid="a", tau_u_n=1.0, tau_r_nm=0.0).encode())  # the genuine one
    wait_for(lambda: ("cmd", 3, "a") in mb.slots, 10, "the genuine command")
    assert (mb.forged, mb.malformed, list(mb.slots)) == (3, 1, [("cmd", 3, "a")])
    token = a.liveliness().declare_token(keys.alive("vehicle", "a"))
    wait_for(lambda: ("vehicle", "a") in mb.present, 10, "a's token")
    token.undeclare()
    wait_for(lambda: mb.lost, 10, "a's token gone")
    assert mb.lost == [("vehicle", "a")]

    # without access control (an unauthenticated router), a stranger's ghost is ignored and counted
    open_keys = Keys("u")
    endpoint = free_endpoint()
    with zenoh.open(zenoh_config(listen=[endpoint], connect=[], role="world")) as r2:
        mb2 = Mailbox(open_keys)
        mb2.watch_liveliness(r2, open_keys, {("vehicle", "a")})
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as stranger:
            ghost = stranger.liveliness().declare_token(open_keys.alive("vehicle", "ghost"))
            wait_for(lambda: mb2.forged, 10, "the ghost's token")
            ghost.undeclare()
            time.sleep(0.3)
        assert (mb2.forged, mb2.present, mb2.lost) == (1, set(), [])


def test_the_recorder_drops_telemetry_no_vehicle_can_have_sent(tmp_path: Path) -> None:
    """An empty Telemetry queued ahead crashed the recorder (KeyError 'x_ref'); now it is counted."""
    sc = load_scenario("1a")
    rec = RunRecorder(sc, tmp_path / "run", run_id="r1", rrd=False)
    tpc = sc.time.ticks_per_control
    rec.handle(Telemetry(k=3 * tpc, vid="asc1"))  # empty, ahead
    rec.handle(Telemetry(k=3 * tpc + (1 if tpc > 1 else sc.ticks), vid="asc1",
                         values={"x_ref": 0.0, "y_ref": 0.0}))  # not an outer-loop step of the run
    genuine = Telemetry(k=0, vid="asc1", values={"x_ref": 0.0, "y_ref": 0.0, "gamma": 0.0})
    rec.handle(genuine)
    rec.handle(genuine)  # a second one for the same step
    rec.handle(Telemetry(k=0, vid="nobody", values={"x_ref": 0.0, "y_ref": 0.0}))  # no vehicle of the run
    assert rec.own_forged == 3 and rec.telemetry_received == {"asc1": 1}
    m = rec.finalize(status="completed", reason="", wall_time_s=1.0)
    assert m["forged_messages"] == 3


# -- real fleets under attack ----------------------------------------------------------------------

# three vehicles, consensus + ETC: every attack applies; paced at real time (the trace is the same
# paced or not) so that the run is still going when the attacks land: unpaced, 12 s of 3a can end
# within the rogue's connect and its attacks, which then reach no one
SCENARIO = ["3a", "--duration", "12", "--no-rrd", "--realtime", "1"]


def start(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "fleet.cli", "run", *SCENARIO, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def started(out: Path) -> None:
    wait_for(lambda: (out / "trace.csv").is_file() and len((out / "trace.csv").read_text().splitlines()) > 4,
             90, "the run to start")


def finish(proc: subprocess.Popen, out: Path) -> dict:
    try:
        _, err = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return json.loads((out / "metrics.json").read_text())


def deadline_misses(m: dict) -> float:
    """Commands that came after their real-time deadline (the world held the previous one instead)."""
    return sum(float(v.get("deadline_misses") or 0.0) for v in (m.get("vehicles") or {}).values())


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> bytes:
    """The paced run without an attacker. A paced run is the unpaced one only if no command missed its
    real-time deadline (``--realtime`` holds the previous command then): made again, up to three times,
    until none did, so that a loaded machine does not make the reference differ from the lockstep's."""
    for attempt in range(3):
        out = tmp_path_factory.mktemp(f"clean{attempt}") / "run"
        m = finish(start(out), out)
        assert m["status"] == "completed" and m["forged_messages"] == 0
        if deadline_misses(m) == 0:
            break
    return (out / "trace.csv").read_bytes()


def secrets_seen(pids: list[int], texts: list[str]) -> list[str]:
    """Which of ``texts`` occur in the command line or the environment of ``pids``."""
    found = []
    for pid in pids:
        for what in ("cmdline", "environ"):
            try:
                data = Path(f"/proc/{pid}/{what}").read_bytes().decode(errors="replace")
            except OSError:
                continue
            found += [f"{pid} {what}: {t[:8]}…" for t in texts if t in data]
    return found


def children_of(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(d.name))
    return out


def paced(tmp_path: Path, name: str, attempt: Callable[[Path], dict]) -> tuple[Path, dict]:
    """``attempt(out)`` (a paced run with its attack, its own checks inside) made again, up to three
    times, while a command of the run missed its real-time deadline: only a run without a miss is the
    lockstep's trace (as :func:`clean`), whatever the load of the machine."""
    for k in range(3):
        out = tmp_path / f"{name}{k}"
        m = attempt(out)
        if deadline_misses(m) == 0:
            break
    return out, m


@pytest.mark.slow
def test_a_stranger_changes_nothing_and_no_secret_is_on_a_command_line(tmp_path: Path, clean: bytes) -> None:
    out, m = paced(tmp_path, "stranger", _stranger)
    assert (m["status"], m["forged_messages"], m["malformed_messages"]) == ("completed", 0, 0)
    assert not (out / "credentials").exists()  # the run's secret dies with the run
    assert (out / "trace.csv").read_bytes() == clean, f"{deadline_misses(m):g} deadline misses in this paced run"


def _stranger(out: Path) -> dict:
    proc = start(out)
    try:
        started(out)
        assert stat.S_IMODE((out / "bus.json").stat().st_mode) == 0o600
        creds = out / "credentials"
        passwords = [json.loads(f.read_text()).get("password") for f in creds.glob("*.json")]
        passwords = [p for p in passwords if p]  # the world's file names the dictionary
        assert len(passwords) == 6  # channel, recorder, observer, 3a's three vehicles
        launcher_children, todo = [], [proc.pid]  # every descendant (the vehicles are forks of the fork server)
        while todo:
            kids = children_of(todo.pop())
            launcher_children += kids
            todo += kids
        cmdlines = [Path(f"/proc/{p}/cmdline").read_bytes() for p in launcher_children]
        for role in (b"world", b"fleet.run.recorder", b"channel"):
            assert sum(b"\0" + role + b"\0" in c for c in cmdlines) == 1, role
        assert sum(b"\0vehicle\0--id\0" in c for c in cmdlines) == 3  # 3a's three vehicles
        assert secrets_seen([proc.pid, *launcher_children], passwords) == []
        results = []
        for kwargs in ({}, {"password": "guess"}):  # no credentials; a real user with a guessed password
            rogue = Rogue(out, **kwargs)
            rogue.attack("asc1", 1)
            results.append((rogue.refused != "", rogue.sent))
            rogue.close()
        assert results == [(True, 0), (True, 0)]
    except BaseException:
        proc.kill()
        raise
    return finish(proc, out)


@pytest.mark.slow
def test_an_insider_playing_another_role_is_dropped_and_counted(tmp_path: Path, clean: bytes) -> None:
    out, m = paced(tmp_path, "insider", _insider)
    assert m["status"] == "completed", m["reason"]
    assert m["forged_messages"] == m["_reaching"] > 0
    assert (out / "trace.csv").read_bytes() == clean, f"{deadline_misses(m):g} deadline misses in this paced run"
    assert os.path.exists(out / "metrics.json")


def _insider(out: Path) -> dict:
    proc = start(out)
    try:
        started(out)
        tpc = load_scenario(str(out / "scenario.toml")).time.ticks_per_control
        rogue = Rogue(out, role=("vehicle", "auv1"))  # holds auv1's credentials, attacks asc1
        assert rogue.refused == ""
        rogue.wait_tick(20)
        attacker = threading.Thread(target=rogue.attack, args=("asc1", tpc))
        attacker.start()
        attacker.join(30)
        rogue.close()
    except BaseException:
        proc.kill()
        raise
    m = finish(proc, out)
    m["_reaching"] = rogue.reaching  # what of the attack reached the fleet's processes
    return m
