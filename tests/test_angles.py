"""The one angle-wrapping function (fleet/model/angles.py) against the definition of a wrap: the same
direction, a whole number of turns away, on one turn; arrays element-wise as numbers; the branch
nearest a reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet.model.angles import unwrap_near, wrap_to_pi

ANGLES = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


@given(ANGLES)
def test_a_wrap_is_the_same_direction_whole_turns_away(a):
    w = wrap_to_pi(a)
    assert -math.pi <= w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-12)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-12)
    turns = (a - w) / (2 * math.pi)
    assert turns == pytest.approx(round(turns), abs=1e-9)


def test_known_values_and_the_ends_of_the_turn():
    assert wrap_to_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_to_pi(-7.0) == pytest.approx(-7.0 + 2 * math.pi)
    assert wrap_to_pi(0.25) == pytest.approx(0.25)
    assert wrap_to_pi(math.pi) == math.pi and wrap_to_pi(-math.pi) == -math.pi  # the two ends themselves


def test_an_array_is_wrapped_element_by_element_like_numbers():
    a = np.random.default_rng(4).uniform(-50.0, 50.0, 200)
    w = wrap_to_pi(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    np.testing.assert_allclose(w, [wrap_to_pi(float(x)) for x in a], rtol=0, atol=1e-15)
    assert isinstance(wrap_to_pi(np.float64(1.0)), float)  # a numpy scalar is a number


@given(ANGLES, ANGLES)
def test_unwrap_near_takes_the_branch_nearest_the_reference(angle, ref):
    u = unwrap_near(angle, ref)
    assert abs(u - ref) <= math.pi + 1e-9
    turns = (u - angle) / (2 * math.pi)
    assert turns == pytest.approx(round(turns), abs=1e-8)
    assert unwrap_near(-3.1, 3.1) == pytest.approx(-3.1 + 2 * math.pi)
    assert unwrap_near(0.2, 4 * math.pi) == pytest.approx(4 * math.pi + 0.2)
