"""The separation of the own plan from the neighbours' shared plans: soft rows of the OCP (collision
avoidance, thesis §1.4.2 and §7.2; docs/model.md §MPC).

Where it sits: the neighbours' plans arrive through the channel (``vehicle/cooperation/collision.py``
holds them and reads them at the stages' times); :func:`separation_params` packs them into the OCP's
parameters (``vehicle/control/mpc.py``, :meth:`~vehicle.control.mpc.MPC.set_neighbours`), and
:func:`separation_rows` writes the constraint rows and their penalty into the OCP
(``vehicle/control/ocp.py``). Pure CasADi/numpy.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def separation_rows(p_next: ca.SX, s: ca.SX, par: ca.SX, rho: float) -> tuple[ca.SX, ca.SX]:
    """The soft separation of one predicted position p = p_{k+1} from the neighbour slots of its stage.

    Per slot j, with the parameters (c_x, c_y, R) = ``par[3j:3j+3]`` (the neighbour's plan at the stage's
    time and the separation to keep, R = 0 for an unused slot) and the slack s_j ≥ 0 (a control of stage
    k, so the rows stay stage-wise for fatrop): the row √(|p − c|² + 10⁻⁴) + s_j − R ≥ 0 [m] and the exact
    penalty ρ s_j + s_j² (the contractive slack's form), so the OCP stays feasible
    when the neighbour cannot be cleared. p_{k+1} is taken as F(z_k, w_k), which the gap row makes equal.
    Returns (rows, penalty)."""
    rows, pen = [], 0
    for j in range(s.numel()):
        cx, cy, r = par[3 * j], par[3 * j + 1], par[3 * j + 2]
        d = ca.sqrt((p_next[0] - cx) ** 2 + (p_next[1] - cy) ** 2 + 1e-4)
        rows.append(d + s[j] - r)
        pen = pen + rho * s[j] + s[j] ** 2
    return ca.vertcat(*rows), pen


def separation_params(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """The OCP's separation parameters from centres (n_sep, N, 2) and radii (n_sep, N): stage-major."""
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    return np.concatenate([c, r[..., None]], axis=2).transpose(1, 0, 2).ravel()

