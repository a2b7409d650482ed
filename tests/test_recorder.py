"""The recorder's pure part (fleet/run/recorder.py ``RunRecorder``), driven with messages directly.

The end of a run: the goodbyes (``Finished``) and ``Control(done)`` travel on other keys than the
world's ``Truth`` stream and the channel's packet fates, and may overtake them (seen: a sensitivity
run at 20× real time wrote its last 88 rows without the true state). The recorder is complete only
when everything the goodbyes say was sent is in.
"""

from __future__ import annotations

import csv
from pathlib import Path

from fleet.bus.messages import ChannelEvents, Control, Finished, PacketFate, Telemetry, Truth, VehicleTruth
from fleet.run.recorder import RunRecorder
from fleet.scenario.config import load_scenario

EXPECTED = {("world", "world"), ("channel", "channel"), ("vehicle", "asc1")}


def truth(k: int) -> Truth:
    return Truth(k=k, vehicles=(VehicleTruth(vid="asc1", x_m=0.1 * k, y_m=1.0, psi_rad=0.0, u_mps=1.0, v_mps=0.0,
                                             r_radps=0.0, tau_u_n=0.0, tau_r_nm=0.0, clearance_m=float("inf")),))


def telemetry(k: int) -> Telemetry:
    return Telemetry(k=k, vid="asc1", values={"x_ref": 0.1 * k, "y_ref": 0.0, "gamma": 0.1 * k, "u_d": 1.0})


def recorder(tmp_path: Path) -> tuple[RunRecorder, list[int]]:
    sc = load_scenario("1a")
    assert [v.id for v in sc.vehicles] == ["asc1"]
    controls = list(range(0, 10, sc.time.ticks_per_control))
    return RunRecorder(sc, tmp_path / "run", run_id="r1", rrd=False), controls


def goodbyes(rec: RunRecorder, controls: list[int], *, fates_sent: int = 0) -> None:
    rec.handle(Control(kind="done", k=10))
    rec.handle(Finished(role="world", pid="world"))
    rec.handle(Finished(role="channel", pid="channel", stats={"fates_sent": float(fates_sent)}))
    rec.handle(Finished(role="vehicle", pid="asc1", stats={"telemetry_sent": float(len(controls))}))


def rows(rec: RunRecorder) -> list[dict[str, str]]:
    rec.finalize(status="completed", reason="", wall_time_s=1.0)
    with open(rec.out / "trace.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_goodbyes_before_the_last_truth_leave_the_recorder_waiting(tmp_path: Path) -> None:
    rec, controls = recorder(tmp_path)
    for k in range(6):
        rec.handle(truth(k))
    for k in controls:
        rec.handle(telemetry(k))
    goodbyes(rec, controls)  # overtook truth 6 … 10
    assert not rec.complete(EXPECTED)
    assert rec.missing(EXPECTED) == ["world truth (up to tick 5 of 10)"]
    for k in range(6, 11):
        rec.handle(truth(k))
    assert rec.complete(EXPECTED)
    written = rows(rec)
    assert [int(r["k"]) for r in written] == controls
    assert all(r["x"] != "" and r["e_pos"] != "" for r in written)  # every row has the true state


def test_goodbyes_before_the_last_packet_fates_leave_the_recorder_waiting(tmp_path: Path) -> None:
    rec, controls = recorder(tmp_path)
    for k in range(11):
        rec.handle(truth(k))
    for k in controls:
        rec.handle(telemetry(k))
    goodbyes(rec, controls, fates_sent=2)
    fate = PacketFate(src="asc1", dst="asc2", seq=0, fate="lost", t_sent_s=0.1, t_delivered_s=float("nan"),
                      delay_s=float("nan"), detail="bernoulli")
    rec.handle(ChannelEvents(k=3, fates=(fate,)))
    assert rec.missing(EXPECTED) == ["packet fates (1 of 2)"]
    rec.handle(ChannelEvents(k=4, fates=(fate,)))
    assert rec.complete(EXPECTED)


def test_missing_goodbyes_and_telemetry_are_named(tmp_path: Path) -> None:
    rec, controls = recorder(tmp_path)
    for k in controls[:-1]:
        rec.handle(telemetry(k))
    rec.handle(Finished(role="vehicle", pid="asc1", stats={"telemetry_sent": float(len(controls))}))
    assert rec.missing(EXPECTED) == ["channel/channel goodbye", "world/world goodbye",
                                     f"asc1 telemetry ({len(controls) - 1} of {len(controls)})"]


def test_a_broken_deadlock_is_an_events_csv_row_after_the_fates_of_its_tick(tmp_path: Path) -> None:
    """An encounter event (a deadlock broken, passed on by the channel with the fates) is a row of
    events.csv as docs/outputs.md lists its columns, after the tick's fates; the packet readers skip it
    and the encounter reader returns it alone."""
    from fleet.bus.messages import EncounterEvent
    from fleet.run.folder import read_events

    rec, controls = recorder(tmp_path)
    for k in range(11):
        rec.handle(truth(k))
    for k in controls:
        rec.handle(telemetry(k))
    fate = PacketFate(src="asc1", dst="asc2", seq=7, fate="lost", t_sent_s=0.1, t_delivered_s=float("nan"),
                      delay_s=float("nan"), detail="bernoulli", kind="trajectory")
    brk = EncounterEvent(vid="asc1", t_s=0.2, kind="deadlock_break", members=("asc1", "asc2"),
                         order=("asc2", "asc1"), count=3)
    rec.handle(ChannelEvents(k=2, fates=(fate,), encounters=(brk,)))
    goodbyes(rec, controls, fates_sent=1)
    assert rec.complete(EXPECTED)
    rec.finalize(status="completed", reason="", wall_time_s=1.0)
    with open(rec.out / "events.csv", newline="") as f:
        written = list(csv.DictReader(f))
    assert [r["kind"] for r in written] == ["trajectory", "deadlock_break"]
    assert written[1] == {"t_sent": "0.2", "t_delivered": "", "src": "asc1", "dst": "asc2", "seq": "3",
                          "fate": "yield", "delay_s": "", "detail": "members asc1 asc2; order asc2 asc1",
                          "kind": "deadlock_break"}
    assert [r["kind"] for r in read_events(rec.out / "events.csv")] == ["trajectory"]
    assert [r["src"] for r in read_events(rec.out / "events.csv", encounters=True)] == ["asc1"]
