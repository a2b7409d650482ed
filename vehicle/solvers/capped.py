"""Solver calls timed in thread CPU time, and capped: the one place where the vehicle's solvers use a thread.

Where it sits: under the receding-horizon loop's solver instances (``vehicle/control/runner.py``: the
NLP solvers and the real-time iteration of ``vehicle/control/rti.py``). Every solve is timed by the CPU
clock of the thread that runs it (``time.thread_time``: a loaded machine does not make a solve look
slow). With ``mpc.solve_cap_ms`` = 0 (the default) the solve runs in the caller's thread and nothing
here starts a thread. With a cap > 0 every solve runs in one daemon worker thread per solver instance
(:class:`CappedWorker`) while the caller waits, watching that thread's CPU clock every 20 ms; past the
cap the caller stops waiting (``TimeoutError``) and the instance must not be used again: nothing inside
fatrop can be trusted to stop a solve (measured: it loops in its search-direction computation at ~1e4 m
from the target, ``max_iter`` notwithstanding), so the abandoned call keeps its thread, lowered to nice
19 so that its spinning takes only idle CPU. The caller then falls back to the FLC law
(``vehicle/control/mpc.py``).
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from collections.abc import Callable
from typing import Any


class CappedWorker:
    """One daemon thread that runs calls for the caller, who waits for the result and abandons a call
    once the worker thread has burnt more than ``cap_ms`` of CPU time (its own CPU clock). An abandoned
    call keeps the thread (it is lowered to nice 19); the worker must not be given another call."""

    _POLL_S = 0.02

    def __init__(self, cap_ms: float) -> None:
        self.cap_s = cap_ms / 1e3
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="mpc-solve", daemon=True)
        self._thread.start()
        self._clock = time.pthread_getcpuclockid(self._thread.ident)

    def _loop(self) -> None:
        while True:
            fn, box, done = self._jobs.get()
            try:
                box.append((True, fn()))
            except BaseException as exc:  # handed to the caller
                box.append((False, exc))
            done.set()

    def call(self, fn: Any) -> tuple[bool, Any]:
        """(True, fn()) or (False, exception); raises TimeoutError past the cap."""
        box: list[tuple[bool, Any]] = []
        done = threading.Event()
        c0 = time.clock_gettime(self._clock)
        self._jobs.put((fn, box, done))
        while not done.wait(self._POLL_S):
            if time.clock_gettime(self._clock) - c0 > self.cap_s:
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, self._thread.native_id, 19)
                raise TimeoutError
        return box[0]


def thread_timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(fn() — or the RuntimeError it raised, CasADi's evaluation errors —, the thread CPU time of the
    call in ms), measured in the thread that runs it."""
    t0 = time.thread_time()
    try:
        out = fn()
    except RuntimeError as exc:
        out = exc
    return out, 1e3 * (time.thread_time() - t0)


class CappedCall:
    """``call(fn)`` → :func:`thread_timed` of ``fn``: in the caller's thread when ``cap_ms`` ≤ 0, else in a
    :class:`CappedWorker` started here; raises ``TimeoutError`` when the worker passes the cap (then this
    object must not be called again), and re-raises any other exception of the call."""

    def __init__(self, cap_ms: float) -> None:
        self.cap_ms = cap_ms
        self._worker = CappedWorker(cap_ms) if cap_ms > 0 else None

    def __call__(self, fn: Callable[[], Any]) -> tuple[Any, float]:
        if self._worker is None:
            return thread_timed(fn)
        ok, val = self._worker.call(lambda: thread_timed(fn))
        if not ok:
            raise val
        return val
