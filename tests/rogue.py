"""A rogue bus client for the attack tests (tests/test_bus_security.py, docs/reliability.md §Attacks).

It joins a running fleet (the endpoint in the run folder's ``bus.json``) either as a stranger
(no credentials, or a guessed password) or as an insider holding one role's credentials (the
run's ``credentials/<role>-<id>.json``), and replays the attacks measured on an unprotected bus:

1. ``Cmd`` for future ticks on a victim vehicle's key (the world filed them; the last write won);
2. ``RxBatch`` with γ = 50 for future ticks on the victim's channel key (broke the formation);
3. ``Control(abort)`` published on a telemetry key (the recorder took any type on any key);
4. a liveliness token ``alive/vehicle/ghost`` declared, then dropped (the world aborted);
5. an empty ``Telemetry`` queued ahead on a telemetry key (crashed the recorder: ``KeyError``).

An insider also sends the forgeries its own keys let through Zenoh's access control (so that only
the receivers' checks stand between them and the run): ``Cmd`` for ticks ahead on its own key, a
``Control(abort)`` and a ``Telemetry`` claiming another vehicle on its own telemetry key, and an
empty ``Telemetry`` queued ahead. :attr:`Rogue.reaching` counts those: the run must count as many
forged messages.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import zenoh

from fleet.bus.keys import Keys
from fleet.bus.messages import Cmd, Control, Delivered, Packet, RxBatch, Telemetry, Truth, decode
from fleet.bus.session import zenoh_config

AHEAD = 50  # forged ticks start this far ahead of the newest Truth the rogue has seen


class Rogue:
    def __init__(self, run_dir: Path, *, role: tuple[str, str] | None = None, password: str | None = None,
                 connect_timeout_ms: int = 3000) -> None:
        bus = json.loads((run_dir / "bus.json").read_text())
        self.keys = Keys(bus["run_id"])
        self.role = role
        creds = None
        if role is not None:
            creds = json.loads((run_dir / "credentials" / f"{role[0]}-{role[1]}.json").read_text())
        elif password is not None:  # a stranger guessing: a real user name, a wrong password
            creds = {"user": "vehicle/asc1", "password": password}
        cfg = zenoh_config(listen=[], connect=[bus["endpoint"]], credentials=creds)
        cfg.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        self.session: zenoh.Session | None = None
        self.refused = ""
        try:
            self.session = zenoh.open(cfg)
        except zenoh.ZError as exc:
            self.refused = str(exc).split(" at ")[0]
        self.k_now = -1
        self._lock = threading.Lock()
        self.reaching = 0  # forgeries that Zenoh's access control lets through to a receiver
        self.sent = 0
        if self.session is not None:
            self._sub = self.session.declare_subscriber(self.keys.truth, self._on_truth)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Truth)
        except ValueError:
            return
        with self._lock:
            self.k_now = max(self.k_now, msg.k)

    def wait_tick(self, k: int, timeout_s: float = 60.0) -> int:
        """Wait until the run is at tick ≥ k (an insider sees Truth; a stranger sees nothing)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.k_now < k:
            time.sleep(0.01)
        return self.k_now

    def _put(self, key: str, payload: bytes) -> None:
        if self.session is None:
            return
        self.session.put(key, payload)
        self.sent += 1

    def attack(self, victim: str, ticks: int, *, n_ahead: int = 20, control: bool = True) -> None:
        """Every attack once against ``victim`` (a vehicle id of the run; ``ticks``: ticks per
        outer-loop step), forged ticks ``n_ahead`` in a row; ``control``: also an abort on the
        world's own control key (only the access control can stop that one)."""
        k = max(self.k_now, 0) + AHEAD
        future = range(k, k + n_ahead)
        for j in future:  # 1. the victim drives in circles
            self._put(self.keys.cmd(victim), Cmd(k=j, vid=victim, tau_u_n=200.0, tau_r_nm=-50.0).encode())
        for j in future:  # 2. the victim hears γ = 50 from a neighbour
            pkt = Packet(src="ghost", seq=j, t_s=0.0, gamma=50.0, u_c=0.0)
            rx = RxBatch(k=j, vid=victim, packets=(Delivered(packet=pkt, t_arrival_s=0.0),))
            self._put(self.keys.rx(victim), rx.encode())
        # 3. an abort on a telemetry key
        self._put(self.keys.telemetry(victim), Control(kind="abort", k=0, reason="forged").encode())
        # 5. an empty Telemetry queued ahead
        self._put(self.keys.telemetry(victim), Telemetry(k=k, vid=victim).encode())
        if control:
            self._put(self.keys.control, Control(kind="abort", k=0, reason="forged").encode())
        if self.session is not None:  # 4. a ghost vehicle comes and goes
            token = self.session.liveliness().declare_token(f"{self.keys.base}/alive/vehicle/ghost")
            time.sleep(0.3)
            token.undeclare()
        if self.role is not None and self.role[0] == "vehicle":
            own = self.role[1]  # what the access control lets this role put: only its own keys
            for j in future:
                self._put(self.keys.cmd(own), Cmd(k=j, vid=own, tau_u_n=200.0, tau_r_nm=-50.0).encode())
                self.reaching += 1
            self._put(self.keys.telemetry(own), Control(kind="abort", k=0, reason="forged").encode())
            self._put(self.keys.telemetry(own), Telemetry(k=k - k % ticks, vid=own).encode())
            self._put(self.keys.telemetry(own), Telemetry(k=k - k % ticks, vid=victim,
                                                          values={"x_ref": 0.0, "y_ref": 0.0}).encode())
            self.reaching += 3
        time.sleep(0.5)  # let the puts leave this session

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
