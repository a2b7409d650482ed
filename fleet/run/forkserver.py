"""A fork server for the vehicle processes: one interpreter imports once, every vehicle is a fork.

``python -m fleet.run.forkserver --module vehicle`` (started by the launcher, :class:`ForkServer`)
imports ``vehicle.__main__`` and what it imports lazily (``--preload``: numpy, CasADi and its solver
plug-ins, Zenoh, the scenario schema: ~0.7 s of CPU per process, most of a vehicle's start-up),
loads the run's scenario once (``--scenario``: 0.3 s of CPU at 64 vehicles), and then reads
requests on stdin, one JSON line each: ``{"name", "args", "log"}``. For each it forks a child
that starts a new session, sends its output to ``log``, and runs ``main(parse_args(args))`` of
``vehicle.__main__`` exactly as ``python -m vehicle ARGS`` would; the exit code is the process's.
Every child is still its own OS process with its own Zenoh session (nothing is open before the fork: the server opens
no session and starts no thread), so one process per vehicle stays and the computation is the same.
Memory pages of the imported code are shared copy-on-write between the vehicles.

On stdout the server answers each request with ``{"name", "pid"}`` and reports each exit with
``{"pid", "code"}`` (``code`` as :attr:`subprocess.Popen.returncode`: −signal for a signal).
Children die with the server (PR_SET_PDEATHSIG), the server with the launcher. :class:`Adopted`
gives the launcher a ``Popen``-like handle on a child (``pid``, ``returncode``, ``wait``).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path
from typing import IO, Any

PR_SET_PDEATHSIG = 1


def _die_with(parent_pid: int) -> None:
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGKILL)


ROOM = 8192  # bytes of command line the server reserves (its --room argument) for its children's


def set_cmdline(argv: list[str]) -> bool:
    """Rewrite this process's /proc/PID/cmdline in place (the argv area the kernel reports, between
    arg_start and arg_end of /proc/self/stat), NUL-padded; False if it does not fit. Tools and
    tests that find a vehicle by its command line (``-m vehicle --id …``) see a fork as an exec'd one."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        start, end = int(fields[45]), int(fields[46])  # arg_start, arg_end (fields 48, 49 of proc(5))
    except (OSError, IndexError, ValueError):
        return False
    new = b"\0".join(a.encode() for a in argv) + b"\0"
    if not 0 < len(new) <= end - start:
        return False
    ctypes.memmove(start, new + b"\0" * (end - start - len(new)), end - start)
    return True


def _child(entry: Any, args: list[str], log: str, server_pid: int) -> None:
    """In the forked child: become ``python -m MODULE ARGS`` with output to ``log``; never returns."""
    code = 1
    try:
        os.setsid()
        _die_with(server_pid)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGCHLD})  # blocked by the server around fork
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD):
            signal.signal(s, signal.SIG_DFL)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.argv = [sys.argv[0], *args]
        set_cmdline([sys.executable, "-P", "-m", MODULE, *args])
        try:
            code = entry(args) or 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if exc.code is not None and not isinstance(exc.code, int):
                print(exc.code, file=sys.stderr)
        except BaseException:  # as the interpreter would: the traceback, exit 1
            traceback.print_exc()
            code = 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


MODULE = ""


def serve(module: str, preload: tuple[str, ...] = (), scenario: str = "", precompile: str = "") -> int:
    global MODULE
    MODULE = module
    entry_module = importlib.import_module(f"{module}.__main__")

    def entry(argv: list[str]) -> int:  # what ``python -m MODULE ARGV`` runs
        return entry_module.main(entry_module.parse_args(argv))

    for name in preload:  # what the process imports lazily (vehicle.mpc: CasADi and the OCP code)
        importlib.import_module(name)
    if scenario:  # the run's resolved scenario, parsed once for every vehicle (read_scenario_arg's cache)
        from fleet.bus.session import read_scenario_arg

        read_scenario_arg(scenario)
    with contextlib.suppress(ImportError):  # load the solver plug-ins once, shared by every fork
        import casadi

        for plugin in ("fatrop", "ipopt"):
            with contextlib.suppress(Exception):
                casadi.load_nlpsol(plugin)
    out = sys.stdout
    lock = threading.RLock()  # reap() runs as a signal handler, possibly inside send()
    children: set[int] = set()

    def send(obj: dict[str, Any]) -> None:
        with lock:
            out.write(json.dumps(obj) + "\n")
            out.flush()

    if precompile and scenario:  # "MODULE:FUNCTION"(scenario): the solvers compiled before any vehicle starts
        mod, _, fn = precompile.partition(":")
        try:
            getattr(importlib.import_module(mod), fn)(scenario)
        except Exception:  # the vehicles then build (and compile) their own, as without it
            traceback.print_exc()
    send({"ready": True})

    def reap(_signum: int = 0, _frame: Any = None) -> None:
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            children.discard(pid)
            send({"pid": pid, "code": os.waitstatus_to_exitcode(status)})

    signal.signal(signal.SIGCHLD, reap)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher stops the children, then closes stdin
    me = os.getpid()
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGCHLD})
        try:
            pid = os.fork()
            if pid == 0:
                _child(entry, list(req["args"]), str(req["log"]), me)
            children.add(pid)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGCHLD})
        send({"name": req["name"], "pid": pid})
    # stdin closed: the launcher is done; wait for the children still running, reporting them
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    while children:
        try:
            pid, status = os.waitpid(-1, 0)
        except ChildProcessError:
            break
        children.discard(pid)
        send({"pid": pid, "code": os.waitstatus_to_exitcode(status)})
    return 0


class Adopted:
    """A ``subprocess.Popen``-like handle on a child of the fork server (``pid``, ``returncode``,
    ``wait``, ``poll``); its exit is reported by :class:`ForkServer`."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._done = threading.Event()

    def _exited(self, code: int) -> None:
        self.returncode = code
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
        return self.returncode  # type: ignore[return-value]


class ForkServer:
    """The launcher's side: start the server, ask it for children, hear their exits."""

    def __init__(self, module: str, env: dict[str, str], log: Path, preexec: Any = None,
                 preload: tuple[str, ...] = (), scenario: Path | None = None, precompile: str = "") -> None:
        self._log = open(log, "wb")  # noqa: SIM115  (the server's own errors)
        # -P: the current folder is not on the server's module path (nor, forked, on its children's)
        cmd = [sys.executable, "-P", "-m", "fleet.run.forkserver", "--module", module, "--preload", ",".join(preload),
               *(["--scenario", str(scenario)] if scenario is not None else []),
               *(["--precompile", precompile] if precompile else []),
               "--room", "." * ROOM]
        self.proc = subprocess.Popen(cmd,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, env=env,
                                     start_new_session=True, preexec_fn=preexec, text=True, bufsize=1)
        self._children: dict[int, Adopted] = {}
        self._early: dict[int, int] = {}  # exits heard before the spawn reply was read
        self._replies: list[dict[str, Any]] = []
        self._ready = threading.Event()  # the server has loaded (and precompiled) and reads requests
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, args=(self.proc.stdout,), name="forkserver", daemon=True)
        self._reader.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            msg = json.loads(line)
            with self._cond:
                if "ready" in msg:
                    self._ready.set()
                elif "code" in msg:
                    child = self._children.get(msg["pid"])
                    if child is None:
                        self._early[msg["pid"]] = msg["code"]
                    else:
                        child._exited(msg["code"])
                else:
                    self._replies.append(msg)
                self._cond.notify_all()
        with self._cond:  # the server is gone: any child not reported is gone with it (PDEATHSIG)
            for child in self._children.values():
                if child.returncode is None:
                    child._exited(-signal.SIGKILL)
            self._replies.append({"name": None, "pid": None})
            self._ready.set()
            self._cond.notify_all()

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Until the server has done its loading (and ``precompile``); False if it died first or the
        timeout passed."""
        return self._ready.wait(timeout_s) and self.proc.poll() is None

    def spawn(self, name: str, args: list[str], log: Path, timeout_s: float = 120.0) -> Adopted:
        assert self.proc.stdin is not None
        with self._cond:
            self.proc.stdin.write(json.dumps({"name": name, "args": args, "log": str(log)}) + "\n")
            self.proc.stdin.flush()
            if not self._cond.wait_for(lambda: bool(self._replies), timeout_s):
                raise RuntimeError(f"the vehicle fork server did not start {name} (log: {self._log.name})")
            reply = self._replies.pop(0)
            if reply["pid"] is None:
                raise RuntimeError(f"the vehicle fork server died (log: {self._log.name})")
            child = Adopted(int(reply["pid"]))
            self._children[child.pid] = child
            if child.pid in self._early:
                child._exited(self._early.pop(child.pid))
        return child

    def close(self, timeout_s: float = 10.0) -> None:
        """No more children; the server exits once its children have (it is killed past the timeout)."""
        with contextlib.suppress(OSError, ValueError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self._reader.join(timeout=5.0)
        self._log.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fleet.run.forkserver", description=__doc__.splitlines()[0])
    ap.add_argument("--module", required=True, help="the process kind whose __main__ the children run")
    ap.add_argument("--scenario", default="", help="the run's resolved scenario file, loaded before forking")
    ap.add_argument("--preload", default="", help="comma-separated modules to import before forking")
    ap.add_argument("--precompile", default="", metavar="MODULE:FUNCTION",
                    help="called with the scenario file before the first fork (vehicle.solver_cache:precompile)")
    ap.add_argument("--room", default="", help="padding: room in the command line for the children's (set_cmdline)")
    args = ap.parse_args(argv)
    return serve(args.module, tuple(m for m in args.preload.split(",") if m), args.scenario, args.precompile)


if __name__ == "__main__":
    sys.exit(main())
