"""The vehicle process on the bus: one vehicle's estimators, path-following and cooperative controllers.

Where it sits: ``vehicle/__main__.py`` parses the command line into a :class:`VehicleConf` and runs
a :class:`VehicleNode` (a :class:`fleet.bus.node.Node`: session, mailbox, loop, end); the
computation is :class:`vehicle.core.VehicleCore`, which knows nothing of the bus.

Per tick k it waits for its Meas(k) from the world and its RxBatch(k) from the channel, runs
``VehicleCore.step``, and publishes Cmd(k), TxBatch(k) (possibly empty) and Telemetry (at
outer-loop steps). It never reads the true state and never hears another vehicle except through
the channel.

Scheduled faults of this vehicle (``[[faults.events]]``, fleet/scenario/faults.py), executed at
their ticks: ``crash`` — at its tick the process leaves (no Cmd, no goodbye; exit code 3) once
what it sent before has gone out (after a Control(abort) it exits with code 4); ``modem_silent`` —
empty TxBatch and no packet handed to the cooperation (the channel drops deliveries to it too);
``freeze`` — Cmd(k) repeats the last command before the window; ``sensor_dropout`` — no position
fix: (x, y) of Meas(k) are replaced by dead reckoning from the last estimate (:func:`dead_reckon`)
and the trace's x_meas, y_meas are NaN.

A rejoining vehicle (``--rejoin``: restarted by hand or by ``fleet run --restart-lost``) starts at
the first Meas the world sends it, re-initialising its estimators from it (``VehicleCore.rejoin``);
the same happens to a vehicle that finds the world ahead of it (it was dropped and re-admitted).
"""

from __future__ import annotations

import _signal  # signal's C module: signal.signal's enum conversions cost 4× the swap itself, every tick
import dataclasses
import logging
import math
import signal
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.bus.messages import Cmd, Meas, Message, RxBatch, Telemetry, TxBatch
from fleet.bus.node import End, Node
from fleet.bus.options import SessionOptions
from fleet.bus.session import FORGED, TRACE
from fleet.scenario.config import Scenario
from fleet.scenario.faults import ABORTED_EXIT_CODE, CRASH_EXIT_CODE, FaultKind
from vehicle.core import VehicleCore

log = logging.getLogger("vehicle")

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
CRASH_FLUSH_S = 0.2  # at a scheduled crash: time for what was sent before to go out (the trace needs it)


def solving(fn, *args):
    """``fn(*args)`` with SIGINT/SIGTERM at their default action (terminate the process).

    A step runs the MHE and MPC solvers in C code; a Python signal handler runs only when the
    interpreter gets the thread back, so a solve that never returns would make the process deaf to
    SIGTERM. During the step the kernel acts on the signal at once instead; outside it (waiting for
    messages) the node's clean stop handlers are in force, and a normal end still publishes
    Finished."""
    old = [_signal.signal(s, _signal.SIG_DFL) for s in _STOP_SIGNALS]
    try:
        return fn(*args)
    finally:
        for s, h in zip(_STOP_SIGNALS, old, strict=True):
            _signal.signal(s, h)


def dead_reckon(eta_hat, psi_meas: float, u_mps: float, v_mps: float, current: tuple[float, float],
                dt_s: float) -> tuple[float, float]:
    """The position one tick on without a fix: p + dt·(R(ψ)(u, v) + v̂_c) (3.26) from the last
    estimate, the measured heading ψ and surge u, the estimated sway v and current v̂_c."""
    c, s = math.cos(psi_meas), math.sin(psi_meas)
    return (float(eta_hat[0]) + dt_s * (c * u_mps - s * v_mps + current[0]),
            float(eta_hat[1]) + dt_s * (s * u_mps + c * v_mps + current[1]))


def _xy_pairs(points: Any) -> tuple[tuple[float, float], ...]:
    """An (n, 2) array of positions as the Telemetry field's pairs of Python floats (the same values)."""
    return tuple((a, b) for a, b in np.asarray(points, dtype=float).tolist())


@dataclass(frozen=True)
class VehicleConf:
    """The vehicle process's options: its session, its id (a vehicle of the scenario),
    ``start_timeout_s`` (how long to wait for its subscribers), ``rejoin`` (a restarted vehicle:
    join the running lockstep at the first tick the world sends)."""

    session: SessionOptions
    vid: str
    start_timeout_s: float = 60.0
    rejoin: bool = False


@dataclass(frozen=True)
class VehicleInputs:
    """One tick's inputs: the measurement and what the channel delivered."""

    meas: Meas
    packets: tuple = ()
    trajectories: tuple = ()


@dataclass(frozen=True)
class VehicleOutputs:
    """One tick's results, to publish: the thrust sent, the packets handed to the modem, the
    core's result (telemetry, plans) and whether the position fix was missing."""

    tau: tuple[float, float]
    packets: tuple
    trajectories: tuple
    result: Any
    dropout: bool
    events: tuple = ()  # encounter events (a deadlock broken): records, not modem traffic


class VehicleNode(Node[VehicleInputs, VehicleOutputs]):
    """A lockstep follower: Meas(k) (and RxBatch(k) with modems) in, Cmd(k), TxBatch(k), Telemetry out."""

    role = "vehicle"
    hears_control = True

    def __init__(self, conf: VehicleConf, sc: Scenario) -> None:
        super().__init__(conf.session, sc, conf.vid, start_timeout_s=conf.start_timeout_s)
        self.vid = conf.vid
        self.trace_name = f"vehicle-{conf.vid}"
        self.acoustic = sc.acoustic  # no modem in the run: no TxBatch to send, no RxBatch to wait for
        self.tick_s = sc.time.tick_s
        self.crash_k = sc.faults.crash_tick(conf.vid, self.tick_s)
        self.joining = conf.rejoin  # start at the first Meas the world sends
        self.telemetry_sent = 0
        self.packets_sent = 0
        self.last_tau = (0.0, 0.0)
        self.held_tau: tuple[float, float] | None = None
        self.step_cpu_s = 0.0  # CPU time of core.step (its solver threads included) since the last telemetry

    def build(self) -> None:
        self.core = VehicleCore(self.sc, self.vid)  # every solver, once, before the run starts

    def fault(self, kind: FaultKind, k: int) -> bool:
        return self.sc.faults.active(self.vid, kind, k, self.tick_s)

    # -- bus ----------------------------------------------------------------------------------------
    def declare(self) -> None:
        self.inbox(self.keys.meas(self.vid), Meas, self._file_meas)
        if self.acoustic:
            self.inbox(self.keys.rx(self.vid), RxBatch, self._file_rx)
        self.pub_cmd = self.output(self.keys.cmd(self.vid))
        self.pub_tx = self.output(self.keys.tx(self.vid)) if self.acoustic else None
        self.pub_tel = self.output(self.keys.telemetry(self.vid))

    def _expected_tick(self, kind: str, m: Message, lead: int | None) -> object:
        # not a past tick, at most ``lead`` ahead of this loop, once each (docs/keys.md §Trust)
        if m.k < self.k or (lead is not None and m.k > self.k + lead) or (kind, m.k) in self.mb.slots:
            return FORGED
        return (kind, m.k)

    def _file_meas(self, m: Message) -> object:
        # under --realtime the world does not wait for a late vehicle: no bound ahead
        return self._expected_tick("meas", m, None) if isinstance(m, Meas) and m.vid == self.vid else FORGED

    def _file_rx(self, m: Message) -> object:
        # the channel needs this vehicle's TxBatch(k) for RxBatch(k+1): never further ahead
        return self._expected_tick("rx", m, 1) if isinstance(m, RxBatch) and m.vid == self.vid else FORGED

    # -- the lockstep ---------------------------------------------------------------------------------
    def ahead(self, k: int) -> list[int]:
        """The ticks after ``k`` whose Meas is in (the world is ahead of this process)."""
        return sorted(key[1] for key in list(self.mb.slots) if key[0] == "meas" and key[1] > k)

    def inputs_in(self, k: int) -> bool:
        """This tick's Meas, and its RxBatch in a run with modems."""
        return ("meas", k) in self.mb.slots and (("rx", k) in self.mb.slots or not self.acoustic)

    def open_tick(self, k: int) -> End | None:
        if self.crash_k is not None and k == self.crash_k and not self.joining:
            log.warning("scheduled crash at tick %d: the process exits", k)
            time.sleep(CRASH_FLUSH_S)
            return End(CRASH_EXIT_CODE, "scheduled crash", goodbye=False)
        return None

    def ready(self, k: int) -> bool:
        if self.joining:
            return bool(self.ahead(-1)) or self.told_to_end()
        return self.inputs_in(k) or self.told_to_end() or (("meas", k) not in self.mb.slots and bool(self.ahead(k)))

    def take(self, k: int) -> VehicleInputs | End:
        if not self.joining and ("meas", k) not in self.mb.slots and self.ahead(k):  # Meas come in order
            self.joining = True  # dropped and re-admitted: the world is ahead of this process
            log.warning("the world is at tick %d, this vehicle at %d: rejoining", self.ahead(k)[0], k)
        if self.joining and self.ahead(-1):
            k = self.ahead(-1)[0]
            meas = self.mb.pop(("meas", k))
            with self.mb.cond:
                for key in [key for key in self.mb.slots if key[0] in ("meas", "rx") and key[1] < k]:
                    del self.mb.slots[key]
            self.core.rejoin(k, meas)
            self.k = k
            self.joining = False
            return VehicleInputs(meas)  # the channel adds this vehicle to its roster from the next tick
        if self.inputs_in(k):
            meas = self.mb.pop(("meas", k))
            rx = self.mb.pop(("rx", k))
            return VehicleInputs(meas, rx.packets, rx.trajectories) if rx is not None else VehicleInputs(meas)
        return self.control_end(aborted_code=ABORTED_EXIT_CODE)  # the world ended the run: not this vehicle's failure

    def step(self, k: int, inputs: VehicleInputs) -> VehicleOutputs:
        meas, rx_packets, rx_traj = inputs.meas, inputs.packets, inputs.trajectories
        core = self.core
        if self.fault(FaultKind.MODEM_SILENT, k):
            rx_packets = rx_traj = ()
        dropout = self.fault(FaultKind.SENSOR_DROPOUT, k) and core.eta_hat is not None
        if dropout:
            nu_u = float(core.nu_hat[0]) if core.nu_hat is not None else meas.u_mps
            x, y = dead_reckon(core.eta_hat, meas.psi_rad, nu_u, core.v_hat, core.current_hat, self.tick_s)
            meas = dataclasses.replace(meas, x_m=x, y_m=y)
        c0 = time.process_time()  # every thread: the solves run in the MPC's capped worker thread
        res = solving(core.step, k, meas, rx_packets, rx_traj)
        self.step_cpu_s += time.process_time() - c0
        tau_u, tau_r = res.tau
        if not (math.isfinite(tau_u) and math.isfinite(tau_r)):
            log.error("non-finite thrust at tick %d; holding zero thrust", k)
            tau_u, tau_r = 0.0, 0.0
        if self.fault(FaultKind.FREEZE, k):
            self.held_tau = self.last_tau if self.held_tau is None else self.held_tau
            tau_u, tau_r = self.held_tau
        else:
            self.held_tau = None
        self.last_tau = (tau_u, tau_r)
        silent = self.fault(FaultKind.MODEM_SILENT, k)
        return VehicleOutputs(tau=(tau_u, tau_r), packets=() if silent else tuple(res.packets),
                              trajectories=() if silent else tuple(res.trajectories), result=res, dropout=dropout,
                              events=tuple(res.events))

    def publish(self, k: int, outputs: VehicleOutputs) -> None:
        # the two messages the next tick waits for first, the recorder's after them
        tau_u, tau_r = outputs.tau
        body = Cmd(k=k, vid=self.vid, tau_u_n=tau_u, tau_r_nm=tau_r).encode()
        TRACE.mark("cmd_put", k)
        self.pub_cmd.put(body)
        TRACE.mark("cmd_put_done", k)
        if self.pub_tx is not None:
            self.pub_tx.put(TxBatch(k=k, vid=self.vid, packets=outputs.packets,
                                    trajectories=outputs.trajectories, events=outputs.events).encode())
        self.packets_sent += len(outputs.packets)
        res = outputs.result
        if res.telemetry is not None:
            tel = dict(res.telemetry)
            tel["tau_u"], tel["tau_r"] = tau_u, tau_r  # what was sent (a frozen command shows)
            tel["step_ms"], self.step_cpu_s = self.step_cpu_s * 1e3, 0.0  # CPU of the steps since the last one
            if outputs.dropout:
                tel["x_meas"] = tel["y_meas"] = math.nan  # no fix
            plan = () if res.plan is None else _xy_pairs(res.plan)
            held = {src: _xy_pairs(c) for src, c in res.neighbour_plans.items()}
            self.pub_tel.put(Telemetry(k=k, vid=self.vid, values=tel, plan_xy=plan, neighbour_plans=held).encode())
            self.telemetry_sent += 1

    # -- the end ------------------------------------------------------------------------------------
    def stats(self, end: End) -> dict[str, float]:
        out = {"telemetry_sent": float(self.telemetry_sent), "packets_sent": float(self.packets_sent),
               "malformed": float(self.mb.malformed), "forged": float(self.mb.forged), "ticks": float(self.k)}
        out.update(self.core.stats())
        return out
