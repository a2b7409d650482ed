"""The options of every CasADi NLP solver the vehicle builds: one builder for the MPC and both MHEs.

Where it sits: the MPC's NLP solvers (``vehicle/control/runner.py``), the kinematic MHE's window solvers
(``vehicle/estimation/mhe.py``) and the sway-aware MHE's (``vehicle/estimation/mhe_nav.py``) take their
``casadi.nlpsol`` options from :func:`nlpsol_options`; the compiled-solver cache keys its libraries on
them (``vehicle/solvers/cache.py``).

The same for every problem: the SX problem expanded, no timing print-out, no exception on failure (the
caller reads the status from ``stats()`` and applies its own fallback), the plug-ins silent, and the
caller's tolerance and iteration limit. Per plug-in:

- ``fatrop``: the structure detected from the stage-wise layout (``structure_detection = 'auto'``), for
  which it needs each constraint row's equality flag;
- ``ipopt`` (the thesis's reference): MUMPS; with ``ipopt_warm_start`` (the MPC, which passes the previous
  step's multipliers) the warm-start initial point with bound pushes of 1e-6 and μ_init = 1e-3;
- ``sqpmethod``: qrqp QPs on the exact Hessian clipped to positive definite (``eigen-clip``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fleet.scenario.estimation import MHESolver

PLUGINS = ("fatrop", "ipopt", "sqpmethod")


def nlpsol_options(
    plugin: str,
    *,
    tol: float,
    max_iter: int,
    equality: Sequence[bool] | None = None,
    ipopt_warm_start: bool = False,
    fatrop_mu_init: float | None = None,
) -> dict[str, Any]:
    """``casadi.nlpsol`` options of ``plugin`` (one of :data:`PLUGINS`).

    ``equality``: per constraint row, whether it is an equality (fatrop only, required there).
    ``ipopt_warm_start``: IPOPT starts from a previous solution and its multipliers.
    ``fatrop_mu_init``: fatrop's initial barrier parameter (default fatrop's own): a problem without
    inequalities leaves the barrier idle, and a small one saves time."""
    common: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
    if plugin == "fatrop":
        if equality is None:
            raise ValueError("fatrop needs the equality flag of every constraint row")
        fatrop: dict[str, Any] = {"print_level": 0, "tol": tol, "max_iter": max_iter}
        if fatrop_mu_init is not None:
            fatrop["mu_init"] = fatrop_mu_init
        return common | {"structure_detection": "auto", "equality": list(equality), "fatrop": fatrop}
    if plugin == "ipopt":
        ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes", "linear_solver": "mumps", "tol": tol,
                                 "max_iter": max_iter}  # fmt: skip
        if ipopt_warm_start:
            ipopt |= {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
                      "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                      "mu_init": 1e-3}  # fmt: skip
        return common | {"ipopt": ipopt}
    if plugin == "sqpmethod":
        return common | {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
            "convexify_strategy": "eigen-clip",
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "max_iter": max_iter,
            "tol_pr": tol,
            "tol_du": tol,
        }
    raise ValueError(f"unknown NLP solver plug-in {plugin!r} (choose from {', '.join(PLUGINS)})")


def mhe_plugin(kind: MHESolver) -> str:
    """The CasADi plug-in of an MHE's ``solver`` (not the sway-aware MHE's own Gauss-Newton)."""
    plugins = {MHESolver.FATROP: "fatrop", MHESolver.IPOPT: "ipopt", MHESolver.SQP_QRQP: "sqpmethod"}
    if kind not in plugins:
        raise ValueError(f"unknown MHE solver {kind!r}")
    return plugins[kind]
