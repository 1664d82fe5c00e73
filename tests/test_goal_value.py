"""The goal value (``planner.policy.GoalValue``): it knows the goal's geometry and height, nothing of the rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import airfield
from core.kinematic import CHI, VS, V, X, Y, Z
from planner.policy import FAF_DISTANCE_M, FAF_HEIGHT_M, GoalValue

R26 = airfield.Scenario("SW", "R26")
THRESHOLD_X = airfield.threshold_x_m("R26")
WEST = airfield.landing_course_rad("R26")


def _state(x: float, y: float, height: float, course: float) -> np.ndarray:
    s = np.zeros(6)
    s[[X, Y, Z, CHI, V, VS]] = x, y, airfield.FIELD_ELEVATION_M + height, course, 36.0, 0.0
    return s


def _value(*states: np.ndarray) -> np.ndarray:
    return GoalValue().value(np.stack(states), R26)


def test_on_final_nearer_and_on_the_glide_path_is_better() -> None:
    def on_path(out_m: float) -> float:
        return FAF_HEIGHT_M * out_m / FAF_DISTANCE_M

    near, far = _value(*(_state(THRESHOLD_X + out, 0, on_path(out), WEST) for out in (800.0, 2000.0)))
    assert near > far
    on, high, low = _value(*(_state(THRESHOLD_X + 1500, 0, on_path(1500) + dz, WEST) for dz in (0, 100, -60)))
    assert on > high and on > low


def test_off_the_final_the_height_does_not_count() -> None:
    """How to get down to the fix is not the goal's business (see the class docstring): abeam the threshold on the
    south side, flying east (a downwind, which the value knows nothing about), every height is worth the same."""
    low, high = _value(*(_state(THRESHOLD_X, -1000.0, h, 0.0) for h in (100.0, 650.0)))
    assert low == high


def test_the_value_is_the_same_on_either_side_of_the_runway() -> None:
    """No pattern side: mirrored states (left and right of the centre line, mirrored course) are worth the same."""
    north = _state(THRESHOLD_X + 3000, 1200, 300, math.radians(-30))
    south = _state(THRESHOLD_X + 3000, -1200, 300, math.radians(30))
    a, b = _value(north, south)
    assert a == pytest.approx(b)
