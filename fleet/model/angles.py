"""Angles wrapped to one turn: the one wrapping function of the project, and the branch nearest a reference.

Shared by the world (the compass reading of ``world/sim.py``, the plant's wrapped heading), the
vehicles (the heading branch of the estimators) and the recorder and report (heading errors against
the truth), so it lives in ``fleet``. A heading in a state stays continuous (never wrapped); these are
for a reading, a difference, or a branch. (The current observer's mid-interval heading and the MPC's
pursuit guess take the exact IEEE remainder ``math.remainder(Δψ, 2π)`` of a heading difference instead,
which the atan2 form matches only to the last bits.)
"""

from __future__ import annotations

import math

import numpy as np


def wrap_to_pi(angle: float | np.ndarray) -> float | np.ndarray:
    """The angle [rad] wrapped to [−π, π] as atan2(sin, cos): a float for a number, element-wise for an
    array. Any angle off the branch cut maps into (−π, π); ±π (to the last bit) come back as themselves."""
    if isinstance(angle, np.ndarray):
        return np.arctan2(np.sin(angle), np.cos(angle))
    return math.atan2(math.sin(angle), math.cos(angle))


def unwrap_near(angle: float, reference: float) -> float:
    """``angle`` moved by a multiple of 2π to the branch nearest ``reference`` [rad]."""
    return reference + wrap_to_pi(angle - reference)
