"""vehicle/solvers/buffered.py against CasADi's own DM call (the second code path), and the MPC's index-array
warm-start shift against the stage-by-stage loop it replaced."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fleet.model.paths import Circle, SpeedProfile
from fleet.scenario.mpc import MPCConfig
from vehicle.control.flc import FLCGains, InputSet
from vehicle.control.mpc import MPC
from vehicle.solvers.buffered import Buffered


def _mpc(**cfg) -> MPC:
    return MPC(path=Circle(center=(0.0, 0.0), radius=30.0), speed=SpeedProfile(unit="mps", base=1.0),
               gains=FLCGains(delta=-0.2), inputs=InputSet(), cfg=MPCConfig(solve_cap_ms=0.0, **cfg),
               obstacles=((20.0, 25.0, 2.0),), control_step_s=0.2)  # fmt: skip


def test_the_buffered_model_and_reference_give_the_dm_call_bit_for_bit():
    ocp = _mpc().ocp
    rng = np.random.default_rng(3)
    for _ in range(50):
        z, w, vc = rng.normal(size=4) * 10, rng.normal(size=2), tuple(rng.normal(size=2) * 0.1)
        uc, vr, g, sig = float(rng.normal() * 0.01), float(rng.normal() * 0.1), float(rng.normal() * 3), [-1.0]
        want = np.asarray(ocp.model(z, w, vc, uc, vr)).ravel()
        assert np.array_equal(ocp.model_np(z, w, vc, uc, vr), want)
        p, dp = ocp.reference(g, sig)
        p_np, dp_np = ocp.reference_np(g, sig)
        assert np.array_equal(p_np, np.asarray(p).ravel()) and np.array_equal(dp_np, np.asarray(dp).ravel())


def test_matrices_go_in_column_major_and_sparse_results_come_out_dense():
    a = ca.SX.sym("a", 2, 3)
    fn = ca.Function("f", [a], [ca.diag(a[:, 0]), a.T @ a])  # a structurally sparse (diagonal) result
    m = np.arange(6.0).reshape(2, 3)
    diag, gram = Buffered(fn)(m)
    assert np.array_equal(diag, np.array([[0.0, 0.0], [0.0, 3.0]]).ravel(order="F"))
    assert np.array_equal(gram, (m.T @ m).ravel(order="F"))
    only = Buffered(ca.Function("d", [a], [ca.diag(a[:, 0])]))(m)  # one sparse result: an array, not a tuple
    assert np.array_equal(only, diag)


def test_a_wrong_call_is_refused():
    x = ca.SX.sym("x")
    f = Buffered(ca.Function("g", [x], [2 * x]))
    with pytest.raises(TypeError, match="takes 1 arguments"):
        f(1.0, 2.0)
    with pytest.raises(ValueError):
        f(np.ones(3))


def test_the_index_shift_is_the_stage_by_stage_shift():
    ocp = _mpc().ocp
    xs = np.random.default_rng(0).normal(size=ocp.n_var)
    want = xs.copy()
    for k in range(ocp.n_stages):
        want[ocp.idx_z[k]] = xs[ocp.idx_z[k + 1]]
    for k in range(ocp.n_stages - 1):
        want[ocp.idx_w[k]] = xs[ocp.idx_w[k + 1]]
    assert np.array_equal(xs[ocp.shift_index], want)
    assert np.array_equal(xs[ocp.xy_index], np.stack([xs[i[:2]] for i in ocp.idx_z]))
