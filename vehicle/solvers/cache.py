"""Compiled solvers, cached on disk: the NLP functions a solver evaluates, as C built once by gcc.

Where it sits: between the solvers' builders (vehicle/control/runner.py, rti.py, vehicle/estimation/mhe.py,
vehicle/estimation/mhe_nav.py) and CasADi. :func:`nlpsol` takes the same arguments as
``casadi.nlpsol``; it builds the symbolic solver, generates C for the functions that solver
evaluates (``generate_dependencies``: the objective, constraints, their gradient, Jacobian and
Lagrangian Hessian), compiles them once into a shared library and returns ``casadi.nlpsol(name,
plugin, "<library>.so", opts)``: the same solver over compiled functions (fatrop's
``structure_detection='auto'`` and ``equality`` work unchanged, they read the Jacobian's sparsity,
which the library carries). :func:`compiled` does the same for any CasADi Function
(``casadi.external`` of the library, the name used at generation).

Off unless asked for: ``CPF_SOLVER_CACHE=DIR`` compiles into DIR, ``CPF_SOLVER_CACHE=on`` (or
``fleet run --compile``) into ``$XDG_CACHE_HOME/cpf-fleet/solvers`` (``~/.cache/…``); unset or
``off`` runs the solvers uncompiled (docs/decisions.md "Compiled solvers"). An entry is
``<name>-<key>.so`` with its SHA-256 in ``<name>-<key>.sha256``; the key hashes the problem (the
serialized CasADi oracle, the plug-in, its options and the name: what the generated C is made of),
the CasADi version, the compiler's ``--version`` line and the flags. A library is written under a
temporary name and renamed into place; concurrent processes asking for one key take its lock file
(``<key>.lock``, ``flock``): exactly one compiles, the others wait and load its result; at most
``os.cpu_count()`` compilations run at once on a machine (``slot-<i>.lock``). A library whose
digest does not match (truncated, corrupted) is rebuilt. No compiler (``$CC``, default ``gcc``),
a failed compilation or a library CasADi cannot load: the uncompiled solver, with one warning
line on stderr per process, never a failed run. The compiled code runs the same operations in
the same order as CasADi's SX virtual machine (gcc without ``-ffast-math``, no FMA on the x86-64
baseline): the iterates are bit-identical in the runs measured (docs/decisions.md).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import casadi as ca

ENV_DIR = "CPF_SOLVER_CACHE"
OFF_VALUES = frozenset({"off", "0", "false", "no", "none"})
ON_VALUES = frozenset({"on", "1", "true", "yes"})  # the default folder
# -O1: the same solve time as -O2/-O3 within the noise (fatrop L-MPC median, docs/benchmarks.md)
# at about half gcc's time on the Hessian of the L-MPC (the largest function: ~8000 lines of C)
CFLAGS = ("-O1", "-fPIC", "-shared")
LIBS = ("-lm",)

_warned = False
_compiler_ids: dict[str, str | None] = {}
_used: list[str] = []  # the libraries this process got from the cache (precompile's stamp lists them)


def cache_dir() -> Path | None:
    """The cache directory, or None when compilation is off (``CPF_SOLVER_CACHE`` unset or ``off``)."""
    val = (os.environ.get(ENV_DIR) or "").strip()
    if not val or val.lower() in OFF_VALUES:
        return None
    if val.lower() not in ON_VALUES:
        return Path(val).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cpf-fleet" / "solvers"


def enabled() -> bool:
    return cache_dir() is not None


def warned() -> bool:
    """A solver of this process runs uncompiled (the reason went to stderr once)."""
    return _warned


def libraries_used() -> list[str]:
    """The file names of the libraries this process got from the cache since :func:`forget_used`."""
    return list(_used)


def forget_used() -> None:
    del _used[:]


def warn_once(reason: str) -> None:
    """One line on stderr per process: why a solver runs uncompiled."""
    global _warned
    if not _warned:
        _warned = True
        print(f"solver_cache: {reason}; using the uncompiled solvers", file=sys.stderr, flush=True)


def _compiler() -> tuple[str, str | None]:
    """($CC, its ``--version`` first line) or (cc, None) when there is no working compiler."""
    cc = os.environ.get("CC") or "gcc"
    if cc not in _compiler_ids:
        ident = None
        exe = shutil.which(cc)
        if exe is not None:
            with contextlib.suppress(OSError, subprocess.SubprocessError):
                res = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30)
                if res.returncode == 0:
                    ident = (res.stdout.splitlines() or [exe])[0]
        _compiler_ids[cc] = ident
    return cc, _compiler_ids[cc]


def key_of(*parts: str) -> str:
    """The cache key: SHA-256 over the problem's parts, the CasADi version, the compiler and its flags."""
    h = hashlib.sha256()
    for part in (*parts, ca.__version__, _compiler()[1] or "", " ".join(CFLAGS + LIBS)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def valid(lib: Path) -> bool:
    """The library is there and its SHA-256 matches its ``.sha256`` (not truncated or corrupted)."""
    try:
        return _digest(lib) == lib.with_suffix(".sha256").read_text().strip()
    except OSError:
        return False


@contextlib.contextmanager
def _flock(path: Path) -> Iterator[None]:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def _compile_slot(root: Path) -> Iterator[None]:
    """One of ``os.cpu_count()`` machine-wide slots (64 vehicles must not start 64 gcc at once)."""
    n = max(1, os.cpu_count() or 1)
    fds = []
    try:
        while True:
            for i in range(n):
                fd = os.open(root / f"slot-{i}.lock", os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    continue
                fds.append(fd)
                break
            if fds:
                break
            time.sleep(0.05)
        yield
    finally:
        for fd in fds:
            os.close(fd)


def library(key_parts: tuple[str, ...], stem: str, source: Callable[[], str]) -> Path | None:
    """The cached shared library for ``key_parts`` (the problem), compiled now from ``source()`` (its C)
    if absent or invalid; None (with one warning) when compilation is off or fails. ``stem`` names
    the file (readability)."""
    root = cache_dir()
    if root is None:
        return None
    cc, ident = _compiler()
    if ident is None:
        warn_once(f"no working C compiler ({cc!r})")
        return None
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        warn_once(f"cache directory {root}: {exc.strerror}")
        return None
    lib = root / f"{stem}-{key_of(*key_parts)}.so"
    _used.append(lib.name)
    if valid(lib):
        return lib
    with _flock(lib.with_suffix(".lock")):
        if valid(lib):  # another process compiled it while this one waited
            return lib
        try:
            code = source()
        except RuntimeError as exc:
            warn_once(f"code generation for {stem} failed ({(str(exc).splitlines() or ['?'])[0]})")
            return None
        with _compile_slot(root), tempfile.TemporaryDirectory(dir=root, prefix=f".tmp-{stem}-") as tmp:
            src = Path(tmp) / f"{stem}.c"
            src.write_text(code)
            out = Path(tmp) / f"{stem}.so"
            try:
                res = subprocess.run([cc, *CFLAGS, str(src), "-o", str(out), *LIBS],
                                     capture_output=True, text=True)
            except OSError as exc:
                warn_once(f"{cc} failed to start: {exc.strerror}")
                return None
            if res.returncode != 0 or not out.exists():
                first = (res.stderr.strip().splitlines() or [f"exit {res.returncode}"])[0]
                _compiler_ids[cc] = None  # one failure is enough: no more attempts in this process
                warn_once(f"{cc} failed ({first})")
                return None
            tmp_digest = Path(tmp) / "digest"
            tmp_digest.write_text(_digest(out) + "\n")
            os.replace(tmp_digest, lib.with_suffix(".sha256"))  # the digest first: readers check the library
            os.replace(out, lib)
    return lib


def _source(file_name: str, functions: list[ca.Function]) -> str:
    cg = ca.CodeGenerator(file_name, {})
    for fn in functions:
        cg.add(fn)
    return cg.dump()


def nlpsol(name: str, plugin: str, nlp: dict[str, Any], opts: dict[str, Any]) -> ca.Function:
    """``casadi.nlpsol(name, plugin, nlp, opts)`` with its NLP functions compiled (cached); the
    uncompiled solver when compilation is off or fails.

    The key is the problem itself (the serialized oracle (x, p) -> (f, g), the plug-in, the options
    and the name), which determines the generated C: a warm start neither builds the symbolic solver
    nor generates C (8 ms in place of ~0.6 s for the L-MPC)."""
    if not enabled():
        return ca.nlpsol(name, plugin, nlp, opts)
    built: list[ca.Function] = []

    def source() -> str:  # as solver.generate_dependencies writes it: the oracle and its derived functions
        solver = ca.nlpsol(name, plugin, nlp, opts)
        built.append(solver)
        return _source(f"{name}.c", [solver.oracle(), *(solver.get_function(f) for f in solver.get_function())])

    try:
        oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])
        problem = oracle.serialize()
    except RuntimeError as exc:
        warn_once(f"{name}: the problem cannot be serialized ({(str(exc).splitlines() or ['?'])[0]})")
        return ca.nlpsol(name, plugin, nlp, opts)
    lib = library((problem, name, plugin, json.dumps(opts, sort_keys=True, default=str)), name, source)
    if lib is not None:
        try:  # the library's functions are plain C already: nothing to expand
            return ca.nlpsol(name, plugin, str(lib), {**opts, "expand": False})
        except RuntimeError as exc:
            warn_once(f"CasADi could not load {lib.name} ({(str(exc).splitlines() or ['?'])[0]})")
    return built[0] if built else ca.nlpsol(name, plugin, nlp, opts)


def compiled(fn: ca.Function) -> ca.Function:
    """A CasADi Function as compiled C (``casadi.external`` of the cached library, under the name it
    was generated with); ``fn`` itself when compilation is off or fails."""
    if not enabled():
        return fn
    name = fn.name()
    try:
        problem = fn.serialize()
    except RuntimeError as exc:
        warn_once(f"{name}: the function cannot be serialized ({(str(exc).splitlines() or ['?'])[0]})")
        return fn
    lib = library((problem, name), name, lambda: _source(f"{name}.c", [fn]))
    if lib is None:
        return fn
    try:
        return ca.external(name, str(lib))
    except RuntimeError as exc:
        warn_once(f"CasADi could not load {lib.name} ({(str(exc).splitlines() or ['?'])[0]})")
        return fn
