"""Ctrl-C and SIGTERM from the first instant of a ``fleet`` process: remembered, never a traceback.

Where it sits: the first thing the ``fleet`` command does (``fleet/__main__.py``, and
``fleet/cli.py`` run as ``python -m fleet.cli``), before the imports that take a second or more
(:func:`defer`): a signal then ends the process at once with its exit code and one line, since
nothing has been written or started yet. ``fleet run`` switches to remembering the signal
(:func:`hold`) before it claims its run folder, and its launcher (fleet/run/launcher.py
``Fleet.run``) takes the signals over and reads what came before it (:func:`pending`); every other
command gets Python's ``KeyboardInterrupt`` back (:func:`restore`). Exit codes 130 (SIGINT) and
143 (SIGTERM), :data:`EXIT_CODES`.

Installed explicitly, the handlers also hold where the process started with SIGINT ignored (a
background job of a shell without job control inherits SIG_IGN, and Python then installs no
``KeyboardInterrupt``): Ctrl-C reaches every command whatever its parent did.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_CODES = {"SIGINT": 128 + signal.SIGINT, "SIGTERM": 128 + signal.SIGTERM}  # 130, 143: the shell's convention

_pending: list[str] = []  # names of the signals received while held, in order
_deferred = False


def _leave(signum: int, _frame: Any) -> None:
    name = signal.Signals(signum).name
    try:
        sys.stderr.write(f"fleet: interrupted ({name}) before anything started; nothing was written\n")
        sys.stderr.flush()
    finally:
        os._exit(exit_code(name))


def _remember(signum: int, _frame: Any) -> None:
    _pending.append(signal.Signals(signum).name)


def defer() -> None:
    """From now on SIGINT and SIGTERM end the process at once, with their exit code and one line
    (nothing is written or started yet), until :func:`hold` or :func:`restore`."""
    global _deferred
    if threading.current_thread() is not threading.main_thread():
        return
    for s in STOP_SIGNALS:
        signal.signal(s, _leave)
    _deferred = True


def hold() -> None:
    """From now on (after :func:`defer`) SIGINT and SIGTERM are remembered (:func:`pending`), for the
    launcher to act on: the run folder is about to be written."""
    if not _deferred or threading.current_thread() is not threading.main_thread():
        return
    for s in STOP_SIGNALS:
        signal.signal(s, _remember)


def pending() -> str | None:
    """The first signal received while deferred (``"SIGINT"``, ``"SIGTERM"``), or None."""
    return _pending[0] if _pending else None


def exit_code(name: str) -> int:
    """The exit code of a command stopped by signal ``name``: 128 + its number."""
    return EXIT_CODES.get(name, 128 + int(getattr(signal, name, signal.SIGTERM)))


def restore() -> None:
    """Python's own handling back (SIGINT: ``KeyboardInterrupt``, SIGTERM: the default), set
    explicitly whatever the process inherited; a signal that came while deferred is raised now as
    ``KeyboardInterrupt``. Nothing to do when :func:`defer` was never called (an in-process caller)."""
    global _deferred
    if not _deferred or threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _deferred = False
    if _pending:
        raise KeyboardInterrupt
