"""Tests of the compiled-solver cache (vehicle/solvers/cache.py): the compiled solvers against the
uncompiled ones on the same problems (a second code path), a damaged cache entry rebuilt, two
processes compiling one problem once, no compiler giving the uncompiled solver with one warning, and
a short real fleet run giving the same trace from a cold and from a warm cache."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fleet import cli
from fleet.model.paths import Circle, SpeedProfile
from fleet.scenario.config import Controller
from fleet.scenario.estimation import MHESolver
from fleet.scenario.mpc import MPCConfig
from vehicle.control.flc import FLCGains, InputSet, OuterInput
from vehicle.control.mpc import MPC
from vehicle.estimation.mhe import build_window_solver
from vehicle.solvers import cache as solver_cache

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """An empty cache directory and a process that has not warned or probed a compiler yet."""
    monkeypatch.setenv("CPF_SOLVER_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(solver_cache, "_warned", False)
    monkeypatch.setattr(solver_cache, "_compiler_ids", {})
    return tmp_path / "cache"


def small_function(name: str = "sc_test_f") -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.vertcat(ca.sin(x[0]) * x[1] ** 2, ca.exp(x[2]) - x[0] * x[1])])


def is_compiled(fn: ca.Function) -> bool:
    return fn.class_name() == "External" or all(
        fn.get_function(f).class_name() == "External" for f in fn.get_function())


def lmpc(monkeypatch, cache: str) -> MPC:
    monkeypatch.setenv("CPF_SOLVER_CACHE", cache)
    return MPC(path=Circle(center=(0.0, 0.0), radius=30.0), speed=SpeedProfile(unit="mps", base=1.0),
               gains=FLCGains(delta=-0.2), inputs=InputSet(), cfg=MPCConfig(solver="fatrop"), obstacles=(),
               control_step_s=0.2, variant=Controller.LMPC)  # fmt: skip


@pytest.mark.full
def test_compiled_lmpc_gives_the_uncompiled_solution(monkeypatch, fleet_runs):
    # the cache the fleet's vehicle compiled 1b's L-MPC into (the same problem: no second gcc run;
    # another problem would be compiled here)
    plain, fast = lmpc(monkeypatch, "off"), lmpc(monkeypatch, str(fleet_runs[0]))
    assert not is_compiled(plain.solver.solver) and is_compiled(fast.solver.solver)
    for eta, g in [((28.0, 5.0, 1.7), 0.1), ((0.0, 33.0, math.pi), 1.5), ((29.0, 3.0, 1.6), 0.1)]:
        u = OuterInput(eta=np.asarray(eta), v_r=0.0, current=(0.0, 0.0), gamma=g, u_c=0.0)
        a, b = plain.step(u), fast.step(u)
        assert b.telemetry["solver_status"] == a.telemetry["solver_status"] == 0
        assert b.telemetry["iterations"] == a.telemetry["iterations"]
        assert (b.u_d, b.r_d) == pytest.approx((a.u_d, a.r_d), abs=1e-9)


def test_compiled_mhe_window_gives_the_uncompiled_estimate(monkeypatch, solver_cache_dir):
    n = 3
    kw = dict(step_s=0.2, w_eta=np.array([10.0, 10.0, 100.0]), w_nu=np.array([5.0, 20.0]), inputs=InputSet(),
              kind=MHESolver.FATROP, tol=1e-8, max_iter=100)  # fmt: skip
    monkeypatch.setenv("CPF_SOLVER_CACHE", "off")
    plain = build_window_solver(n, **kw)
    monkeypatch.setenv("CPF_SOLVER_CACHE", solver_cache_dir)
    fast = build_window_solver(n, **kw)
    assert is_compiled(fast.solver) and not is_compiled(plain.solver)
    rng = np.random.default_rng(3)
    t = np.arange(n + 1) * 0.2
    z = np.vstack([1.0 * t + 0.05 * rng.standard_normal(n + 1), 0.2 * t + 0.05 * rng.standard_normal(n + 1),
                   0.1 + 0.01 * rng.standard_normal(n + 1)])
    u_m = np.vstack([np.full(n, 1.0), np.zeros(n)])
    p = np.concatenate([z.T.ravel(), u_m.T.ravel(), [0.01, -0.02], z[:, 0], np.eye(3).ravel()])
    x0 = np.zeros(5 * n + 3)
    args = dict(x0=x0, p=p, lbx=plain.lbx, ubx=plain.ubx, lbg=plain.lbg, ubg=plain.ubg)
    a, b = plain.solver(**args), fast.solver(**args)
    assert plain.solver.stats()["success"] and fast.solver.stats()["success"]
    np.testing.assert_allclose(np.asarray(b["x"]), np.asarray(a["x"]), rtol=0, atol=1e-9)


def test_compiled_function_matches_and_a_damaged_entry_is_rebuilt(fresh):
    f = small_function()
    c = solver_cache.compiled(f)
    assert c.class_name() == "External"
    x = [0.3, -1.2, 0.7]
    np.testing.assert_allclose(np.asarray(c(x)), np.asarray(f(x)), rtol=0, atol=1e-15)
    (lib,) = fresh.glob("sc_test_f-*.so")
    good = lib.read_bytes()
    for damage in (good[: len(good) // 2], good[:100] + b"\0" * (len(good) - 100)):  # truncated, corrupted
        bad = lib.with_name("damaged")
        bad.write_bytes(damage)
        os.replace(bad, lib)  # a new file: the library this process has mapped stays intact
        again = solver_cache.compiled(f)
        assert lib.read_bytes() == good  # rebuilt (gcc is deterministic on one source)
        np.testing.assert_allclose(np.asarray(again(x)), np.asarray(f(x)), rtol=0, atol=1e-15)


def test_two_processes_asking_at_once_compile_once(fresh, tmp_path):
    log = tmp_path / "cc.log"
    cc = tmp_path / "cc"
    cc.write_text(f"#!/bin/sh\necho \"$@\" >> {log}\nsleep 1\nexec gcc \"$@\"\n")
    cc.chmod(0o755)
    script = textwrap.dedent("""
        import sys, casadi as ca
        sys.path.insert(0, sys.argv[1])
        from test_solver_cache import small_function
        from vehicle.solvers import cache as solver_cache
        print(solver_cache.compiled(small_function()).class_name())
    """)
    env = dict(os.environ, CPF_SOLVER_CACHE=str(fresh), CC=str(cc))
    procs = [subprocess.Popen([sys.executable, "-c", script, str(ROOT / "tests")], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]  # fmt: skip
    outs = [p.communicate(timeout=120) for p in procs]
    assert [o.strip() for o, _ in outs] == ["External", "External"], outs
    compiles = [line for line in log.read_text().splitlines() if "--version" not in line]
    assert len(compiles) == 1, compiles
    assert len(list(fresh.glob("sc_test_f-*.so"))) == 1


@pytest.mark.parametrize("how", ["CC=false", "PATH without a compiler"])
def test_no_compiler_gives_the_uncompiled_solver_with_one_warning(fresh, monkeypatch, capsys, how):
    if how == "CC=false":
        monkeypatch.setenv("CC", "false")
    else:
        monkeypatch.delenv("CC", raising=False)
        monkeypatch.setenv("PATH", str(fresh / "nothing-here"))
    f = small_function()
    assert solver_cache.compiled(f) is f
    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "p": ca.SX.sym("p", 0), "f": (x[0] - 1) ** 2 + (x[1] + 2) ** 2, "g": x[0] + x[1]}
    opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}}
    s = solver_cache.nlpsol("sc_test_nlp", "ipopt", nlp, opts)
    assert not is_compiled(s)
    np.testing.assert_allclose(np.asarray(s(x0=[0, 0], lbg=-10, ubg=10)["x"]).ravel(), [1.0, -2.0], atol=1e-6)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("solver_cache: ") and "uncompiled" in err[0], err


def test_compiling_is_off_unless_asked_for(monkeypatch, tmp_path):
    monkeypatch.delenv("CPF_SOLVER_CACHE", raising=False)
    assert solver_cache.cache_dir() is None  # the default: uncompiled
    for off in ("", "off", "0", "no"):
        monkeypatch.setenv("CPF_SOLVER_CACHE", off)
        assert solver_cache.cache_dir() is None
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CPF_SOLVER_CACHE", "on")  # what fleet run --compile sets
    assert solver_cache.cache_dir() == tmp_path / "cpf-fleet" / "solvers"
    monkeypatch.setenv("CPF_SOLVER_CACHE", str(tmp_path / "mine"))
    assert solver_cache.cache_dir() == tmp_path / "mine"
    args = cli.build_parser().parse_args(["run", "1b", "--compile"])
    assert args.compile


@pytest.fixture(scope="module")
def fleet_runs(tmp_path_factory) -> tuple[Path, dict]:
    """A short real fleet run of 1b with the L-MPC three times: from a cold cache, from the same
    cache warm, and uncompiled; what each left (its exit, logs, trace, and after the cold run the
    cache's files). The cache then holds the fleet's compiled L-MPC for the test that compares it
    with the uncompiled one."""
    tmp = tmp_path_factory.mktemp("fleet-cache")
    cache = tmp / "cache"
    runs = {}
    for name, val in (("cold", str(cache)), ("warm", str(cache)), ("uncompiled", "")):
        out = tmp / name
        env = dict(os.environ, CPF_SOLVER_CACHE=val)  # empty: the default, uncompiled
        res = subprocess.run([sys.executable, "-m", "fleet.cli", "run", "1b", "--controller", "lmpc",
                              "--solver", "fatrop", "--duration", "5", "--out", str(out), "--no-rrd", "-q"],
                             env=env, capture_output=True, text=True, timeout=280)  # fmt: skip
        runs[name] = {"res": res, "logs": "".join(p.read_text() for p in (out / "logs").glob("*.log")),
                      "trace": (out / "trace.csv").read_bytes() if (out / "trace.csv").is_file() else None,
                      "libs": sorted(cache.glob("lmpc_fatrop-*.so")), "stamps": sorted(cache.glob("scenario-*.json"))}
    return cache, runs


@pytest.mark.full
def test_a_fleet_run_gives_the_same_trace_from_a_cold_and_a_warm_cache(fleet_runs):
    _, runs = fleet_runs
    for name, r in runs.items():
        assert r["res"].returncode == 0, (name, r["res"].stderr)
        assert "solver_cache" not in r["logs"]  # no warning: compiled (or deliberately not)
    (lib,), (stamp,) = runs["cold"]["libs"], runs["cold"]["stamps"]  # compiled, once; the fork server's precompile
    assert json.loads(stamp.read_text()) == [lib.name]  # the warm run builds nothing before the world
    assert runs["warm"]["libs"] == runs["cold"]["libs"]  # nothing new built warm
    traces = [runs[n]["trace"] for n in ("cold", "warm", "uncompiled")]
    assert traces[0] == traces[1]  # the cache's state does not show in the trace
    assert traces[0] == traces[2]  # nor, with gcc here, whether the solver was compiled at all
