"""Every Zenoh key expression of a run, in one place (docs/keys.md lists them).

All keys live under ``cpf/<run_id>/`` so concurrent runs (a sweep, two users on one network) never
hear each other. ``role`` is one of ``world``, ``channel``, ``vehicle``, ``recorder``.
"""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "cpf"
ROLES = ("world", "channel", "vehicle", "recorder")


def _check(name: str, what: str) -> str:
    if not name or any(c in name for c in "/*$?#") or name.strip() != name:
        raise ValueError(f"invalid {what} {name!r} for a key expression")
    return name


@dataclass(frozen=True)
class Keys:
    run_id: str

    def __post_init__(self) -> None:
        _check(self.run_id, "run id")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.run_id}"

    # world
    @property
    def truth(self) -> str:
        return f"{self.base}/world/truth"

    def meas(self, vid: str) -> str:
        return f"{self.base}/world/meas/{_check(vid, 'vehicle id')}"

    @property
    def control(self) -> str:
        return f"{self.base}/world/control"

    # vehicles
    def cmd(self, vid: str) -> str:
        return f"{self.base}/vehicle/{_check(vid, 'vehicle id')}/cmd"

    def tx(self, vid: str) -> str:
        return f"{self.base}/vehicle/{_check(vid, 'vehicle id')}/tx"

    def telemetry(self, vid: str) -> str:
        return f"{self.base}/vehicle/{_check(vid, 'vehicle id')}/telemetry"

    @property
    def cmd_all(self) -> str:
        return f"{self.base}/vehicle/*/cmd"

    @property
    def tx_all(self) -> str:
        return f"{self.base}/vehicle/*/tx"

    @property
    def telemetry_all(self) -> str:
        return f"{self.base}/vehicle/*/telemetry"

    # channel
    def rx(self, vid: str) -> str:
        return f"{self.base}/channel/rx/{_check(vid, 'vehicle id')}"

    @property
    def events(self) -> str:
        return f"{self.base}/channel/events"

    # recorder
    @property
    def recorder_ack(self) -> str:
        return f"{self.base}/recorder/ack"

    # every process
    def finished(self, role: str, pid: str) -> str:
        return f"{self.base}/finished/{role}/{_check(pid, 'process id')}"

    @property
    def finished_all(self) -> str:
        return f"{self.base}/finished/**"

    def alive(self, role: str, pid: str) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        return f"{self.base}/alive/{role}/{_check(pid, 'process id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.base}/alive/**"

    @property
    def everything(self) -> str:
        return f"{self.base}/**"

    def sender(self, key: str) -> tuple[str, str] | None:
        """The (field, value) a message on ``key`` must carry to match the key it came on: the
        vehicle id of a per-vehicle key (``vid``), the (role, id) of a goodbye (``role/pid``);
        None for keys that name no sender (docs/keys.md §Trust)."""
        prefix = f"{self.base}/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix):].split("/")
        if len(parts) == 3 and parts[0] == "vehicle":
            return ("vid", parts[1])
        if len(parts) == 3 and parts[:2] in (["world", "meas"], ["channel", "rx"]):
            return ("vid", parts[2])
        if len(parts) == 3 and parts[0] == "finished":
            return ("role/pid", f"{parts[1]}/{parts[2]}")
        return None

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness token key of this run, else None."""
        prefix = f"{self.base}/alive/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix):].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None
