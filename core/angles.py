"""Angle wrapping, written once: course angles (rad) into [-pi, pi), bearings (deg) into [0, 360).

Each comes as an array version (numpy, any shape) and a scalar version (plain floats, for per-tick control
laws where numpy's overhead would dominate). All intervals are half-open, so +pi and 360 never come out, even
when rounding of the modulo lands exactly on the upper end.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def wrap_course_rad(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (rad) into the half-open [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=float)
    r = (a + np.pi) % (2.0 * np.pi) - np.pi
    return np.where(r >= np.pi, r - 2.0 * np.pi, r)


def wrap_pi(angle_rad: float) -> float:
    """Wrap one angle (rad) into the half-open [-pi, pi)."""
    r = (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
    return r - 2.0 * math.pi if r >= math.pi else r


def wrap_bearing_deg(bearing_deg: ArrayLike) -> NDArray[np.float64]:
    """Wrap bearings (deg) into the half-open [0, 360)."""
    b = np.asarray(bearing_deg, dtype=float) % 360.0
    return np.where(b >= 360.0, b - 360.0, b)


def wrap_bearing(bearing_deg: float) -> float:
    """Wrap one bearing (deg) into the half-open [0, 360)."""
    b = float(bearing_deg) % 360.0
    return 0.0 if b >= 360.0 else b
