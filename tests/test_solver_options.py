"""The one options builder of the vehicle's NLP solvers (vehicle/solvers/options.py): every plug-in it
names solves a small problem to its analytic answer with them, fails without an exception, and a bad
request is refused."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fleet.scenario.estimation import MHESolver
from vehicle.solvers.options import PLUGINS, mhe_plugin, nlpsol_options


def _problem():
    # min (x − 1)² + (y − 2)² s.t. x + y = 1: the projection of (1, 2) on the line, (0, 1)
    x = ca.SX.sym("x", 2)
    return {"x": x, "f": (x[0] - 1) ** 2 + (x[1] - 2) ** 2, "g": x[0] + x[1]}


@pytest.mark.parametrize("plugin", PLUGINS)
@pytest.mark.parametrize("warm", [False, True])
def test_every_plugin_solves_to_the_analytic_answer(plugin, warm):
    opts = nlpsol_options(plugin, tol=1e-10, max_iter=100, equality=[True], ipopt_warm_start=warm,
                          fatrop_mu_init=1e-6 if warm else None)
    solver = ca.nlpsol("s", plugin, _problem(), opts)
    sol = solver(x0=[5.0, -3.0], lbg=1.0, ubg=1.0, **({"lam_g0": 0.0, "lam_x0": [0.0, 0.0]} if warm else {}))
    assert solver.stats()["success"]
    np.testing.assert_allclose(np.asarray(sol["x"]).ravel(), [0.0, 1.0], atol=1e-7)


@pytest.mark.parametrize("plugin", PLUGINS)
def test_a_failed_solve_returns_its_status_not_an_exception(plugin):
    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "f": (x[0] - 1) ** 4 + ca.exp(x[1]), "g": x[0] + x[1]}
    solver = ca.nlpsol("s", plugin, nlp, nlpsol_options(plugin, tol=1e-12, max_iter=1, equality=[True]))
    solver(x0=[30.0, -4.0], lbg=1.0, ubg=1.0)  # one iteration from far away: no solution, and no raise
    assert not solver.stats()["success"]


def test_bad_requests_are_refused():
    with pytest.raises(ValueError, match="equality"):
        nlpsol_options("fatrop", tol=1e-8, max_iter=10)
    with pytest.raises(ValueError, match="plug-in"):
        nlpsol_options("snopt", tol=1e-8, max_iter=10)
    own = {MHESolver.GAUSS_NEWTON, MHESolver.RTI}  # the sway-aware MHE's own solvers, not CasADi plug-ins
    assert {mhe_plugin(k) for k in MHESolver if k not in own} == set(PLUGINS)
    for kind in own:
        with pytest.raises(ValueError, match="MHE solver"):
            mhe_plugin(kind)
