"""A geometric pilot's guide: where to fly next for a goal, used by the heuristic prior and the progress value.

For a landing the guide follows the left-hand pattern of the goal runway in a "pattern frame" in which every
runway looks like runway 26 (downwind at y' < 0 flown toward +x', base beyond x' = L, final toward -x'):
runway 08's pattern frame is the runway frame rotated by 180 degrees about the runway midpoint. The legs, by
position (all numbers are named constants below):

    0 entry     anywhere else                  -> the downwind entry point, at pattern altitude
    1 downwind  abeam the runway on the traffic side              -> the base turn point beyond the threshold
    2 base      beyond the threshold on the traffic side, not flying toward -x' -> the final turn point
    3 final     on the centre line, flying -x'                   -> the threshold, descending

For a departure the guide climbs straight out to STRAIGHT_OUT_AGL_M, then heads for the goal sector's exit
point beyond the terminal circle, climbing to DEPARTURE_ALT_M_MSL.

Everything is vectorised over states (..., 6) in the ``core.kinematic`` layout.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield, units
from core.kinematic import CHI, X, Y, Z

Array = NDArray[np.float64]

L: Final = airfield.RUNWAY_LENGTH_M
FT: Final = units.FT_TO_M
#: Downwind leg offset from the centre line (m) and its extent along the runway (m, pattern frame).
DOWNWIND_OFFSET_M: Final = 1200.0
DOWNWIND_ZONE_Y_M: Final = (-2000.0, -400.0)
DOWNWIND_ZONE_X_M: Final = (-2500.0, L + 1200.0)
#: Radius of a 90-degree primitive turn at pattern speed (70 kt: v / (pi/2 / 20 s) ~ 460 m): the turns onto base
#: and final start this far before the leg they join, so that they roll out on it.
TURN_RADIUS_M: Final = 460.0
#: The base leg lies this far beyond the landing threshold.
BASE_LEG_X_M: Final = L + 1900.0
BASE_ZONE_X_MIN_M: Final = L + 1200.0
BASE_ZONE_Y_M: Final = (-2200.0, 400.0)
ENTRY_POINT_M: Final = (L / 2.0 - 800.0, -DOWNWIND_OFFSET_M)
BASE_TURN_POINT_M: Final = (BASE_LEG_X_M - TURN_RADIUS_M, -DOWNWIND_OFFSET_M)
FINAL_TURN_POINT_M: Final = (BASE_LEG_X_M, -TURN_RADIUS_M)
THRESHOLD_POINT_M: Final = (L, 0.0)
#: Final: within this distance of the centre line (m), flying within 60 degrees of the landing direction.
FINAL_ZONE_HALF_WIDTH_M: Final = 450.0
FINAL_ZONE_COS: Final = 0.5
PATTERN_ALT_M_MSL: Final = airfield.PATTERN_ALTITUDE_M_MSL
BASE_ALT_M_MSL: Final = airfield.FIELD_ELEVATION_M + 700.0 * FT
FINAL_TURN_ALT_M_MSL: Final = airfield.FIELD_ELEVATION_M + 500.0 * FT
THRESHOLD_ALT_M_MSL: Final = airfield.FIELD_ELEVATION_M + 50.0 * FT
#: Departures: straight out until this height above the field (700 ft), then to the sector.
STRAIGHT_OUT_AGL_M: Final = 700.0 * FT
DEPARTURE_ALT_M_MSL: Final = airfield.FIELD_ELEVATION_M + 2500.0 * FT
DEPARTURE_EXIT_RADIUS_M: Final = airfield.TERMINAL_RADIUS_M + 1500.0

N_LEGS: Final = 4
_LEG_TARGETS: Final = np.array([ENTRY_POINT_M, BASE_TURN_POINT_M, FINAL_TURN_POINT_M, THRESHOLD_POINT_M])
_LEG_ALTS: Final = np.array([PATTERN_ALT_M_MSL, BASE_ALT_M_MSL, FINAL_TURN_ALT_M_MSL, THRESHOLD_ALT_M_MSL])
#: Path length (m) from each leg's target to the threshold, so that progress adds up along the pattern.
_REMAINING_M: Final = np.array([
    (BASE_TURN_POINT_M[0] - ENTRY_POINT_M[0]) + DOWNWIND_OFFSET_M + (BASE_LEG_X_M - L),
    DOWNWIND_OFFSET_M + (BASE_LEG_X_M - L),
    BASE_LEG_X_M - L,
    0.0,
])


def to_pattern_frame(states: Array, runway: str) -> tuple[Array, Array, Array]:
    """(x', y', chi') of states (..., 6) in the pattern frame of ``runway`` ("08" or "26")."""
    s = np.asarray(states, dtype=float)
    if runway == "26":
        return s[..., X], s[..., Y], s[..., CHI]
    return L - s[..., X], -s[..., Y], s[..., CHI] + np.pi


def landing_leg(states: Array, runway: str) -> NDArray[np.int64]:
    """Pattern leg 0..3 of each state (..., 6) for landing on ``runway``."""
    x, y, chi = to_pattern_frame(states, runway)
    c = np.cos(chi)
    final = (np.abs(y) < FINAL_ZONE_HALF_WIDTH_M) & (x > L - 300.0) & (-c > FINAL_ZONE_COS)
    # On base only when arriving from downwind (not flying toward -x'): traffic from beyond the threshold
    # that heads for the field is still entering the pattern, not on base (no straight-in via "base").
    base = (x >= BASE_ZONE_X_MIN_M) & (y > BASE_ZONE_Y_M[0]) & (y < BASE_ZONE_Y_M[1]) & (c > -0.5)
    downwind = ((y > DOWNWIND_ZONE_Y_M[0]) & (y < DOWNWIND_ZONE_Y_M[1]) & (x > DOWNWIND_ZONE_X_M[0])
                & (x < DOWNWIND_ZONE_X_M[1]))
    return np.where(final, 3, np.where(base, 2, np.where(downwind, 1, 0))).astype(np.int64)


def landing_target(states: Array, runway: str) -> tuple[Array, Array, NDArray[np.int64]]:
    """Target point (..., 2) in the runway frame, target altitude (...) m MSL and leg (...)."""
    leg = landing_leg(states, runway)
    tx, ty = _LEG_TARGETS[leg, 0], _LEG_TARGETS[leg, 1]
    if runway == "08":
        tx, ty = L - tx, -ty
    return np.stack([tx, ty], axis=-1), _LEG_ALTS[leg], leg


def departure_target(states: Array, goal: str, runway: str) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Target point (..., 2), target altitude (...) and whether still in the straight-out climb."""
    s = np.asarray(states, dtype=float)
    agl = s[..., Z] - airfield.FIELD_ELEVATION_M
    straight = agl < STRAIGHT_OUT_AGL_M
    k = airfield.GOAL_INDEX[goal]
    chi = airfield.bearing_deg_to_course(45.0 * k)
    cx, cy = airfield.FIELD_CENTER_XY_M
    exit_pt = np.array([cx + DEPARTURE_EXIT_RADIUS_M * np.cos(chi), cy + DEPARTURE_EXIT_RADIUS_M * np.sin(chi)])
    sign = 1.0 if runway == "08" else -1.0
    ahead = np.stack([s[..., X] + sign * 2000.0, np.zeros_like(s[..., Y])], axis=-1)
    target = np.where(straight[..., None], ahead, exit_pt)
    alt = np.full(agl.shape, DEPARTURE_ALT_M_MSL)
    return target, alt, straight


def target(states: Array, scenario: airfield.Scenario) -> tuple[Array, Array]:
    """Where the guide wants each state (..., 6) to go: point (..., 2) m and altitude (...) m MSL."""
    runway = airfield.runway_in_use(scenario) if (scenario.is_landing or scenario.is_takeoff) else "26"
    if scenario.is_landing:
        pt, alt, _ = landing_target(states, runway)
    else:
        pt, alt, _ = departure_target(states, scenario.goal, runway)
    return pt, alt


def progress(states: Array, scenario: airfield.Scenario) -> Array:
    """Goal progress in [0, 1] of each state (..., 6): 1 at the goal, falling with the remaining path."""
    s = np.asarray(states, dtype=float)
    if scenario.is_landing:
        runway = airfield.runway_in_use(scenario)
        pt, alt, leg = landing_target(s, runway)
        d = np.hypot(s[..., X] - pt[..., 0], s[..., Y] - pt[..., 1]) + _REMAINING_M[leg]
        d = d + 3.0 * np.abs(s[..., Z] - alt)
        return np.clip(1.0 - d / 16000.0, 0.0, 1.0) * (0.55 + 0.15 * leg)
    k = airfield.GOAL_INDEX[scenario.goal]
    if k >= 8:
        raise ValueError(f"progress: {scenario.goal} is not a sector goal")
    chi = airfield.bearing_deg_to_course(45.0 * k)
    cx, cy = airfield.FIELD_CENTER_XY_M
    along = (s[..., X] - cx) * np.cos(chi) + (s[..., Y] - cy) * np.sin(chi)
    across = np.abs(-(s[..., X] - cx) * np.sin(chi) + (s[..., Y] - cy) * np.cos(chi))
    return np.clip((along - 0.5 * across) / airfield.TERMINAL_RADIUS_M, 0.0, 1.0)
