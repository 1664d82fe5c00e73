"""KBTP (Pittsburgh-Butler Regional) facts, the runway frame, goals, events, starts and scenarios.

Runway frame (TrajAir's): origin at the runway 08 threshold, +x along the runway toward the runway 26
threshold, +y 90 degrees left of +x (roughly north), z = altitude in metres above mean sea level. The
horizontal coordinates come from pymap3d's geodetic <-> ENU conversion about the 08 threshold at field
elevation, rotated so that +x points at the 26 threshold; z is the geodetic altitude itself, passed through.

Headings inside the project are course angles (rad, from +x, counter-clockwise, wrapped to [-pi, pi));
pilots and MAVLink use true bearings (deg, clockwise from north, [0, 360)). "True" here means relative to
ENU north at the 08 threshold; over the 12 km terminal area the meridians converge by less than 0.1 degree,
which is ignored.

Every bound below is a named constant with its unit; each docstring/comment says whether an end is inclusive.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Final, SupportsIndex

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from core.angles import wrap_bearing_deg, wrap_course_rad
from core.errors import ConfigError
from core.kinematic import CHI, STATE_DIM, VS, V, X, Y, Z
from core.units import FPM_TO_M_S, FT_TO_M, KT_TO_M_S

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# --- airfield facts -----------------------------------------------------------------------------------------

FIELD_ELEVATION_FT: Final = 1248.0
FIELD_ELEVATION_M: Final = FIELD_ELEVATION_FT * FT_TO_M
#: No altitude setpoint goes below this height above the field (m; 100 ft): descents end there. ArduPlane takes
#: targets below the field; the landing itself is the autopilot's.
MIN_TARGET_HEIGHT_M: Final = 100.0 * FT_TO_M
#: Traffic pattern altitude: 1000 ft above the field.
PATTERN_ALTITUDE_FT_MSL: Final = 2248.0
PATTERN_ALTITUDE_M_MSL: Final = PATTERN_ALTITUDE_FT_MSL * FT_TO_M

THRESHOLD_08_LAT_DEG: Final = 40.774548
THRESHOLD_08_LON_DEG: Final = -79.959237
THRESHOLD_26_LAT_DEG: Final = 40.778630
THRESHOLD_26_LON_DEG: Final = -79.942803


def _threshold_26_enu() -> tuple[float, float]:
    e, n, _ = pymap3d.geodetic2enu(
        THRESHOLD_26_LAT_DEG,
        THRESHOLD_26_LON_DEG,
        FIELD_ELEVATION_M,
        THRESHOLD_08_LAT_DEG,
        THRESHOLD_08_LON_DEG,
        FIELD_ELEVATION_M,
    )
    return float(e), float(n)


_E26, _N26 = _threshold_26_enu()
#: Horizontal distance between the thresholds in the ENU plane at field elevation (about 1459.6 m).
RUNWAY_LENGTH_M: Final = math.hypot(_E26, _N26)
#: True bearing of +x, i.e. from the 08 threshold to the 26 threshold (about 71.9 deg).
RUNWAY_BEARING_DEG: Final = math.degrees(math.atan2(_E26, _N26))
_SIN_B: Final = math.sin(math.radians(RUNWAY_BEARING_DEG))
_COS_B: Final = math.cos(math.radians(RUNWAY_BEARING_DEG))

#: Runway midpoint in the runway frame (m): the centre of the goal sectors and of every radius below.
FIELD_CENTER_XY_M: Final = (RUNWAY_LENGTH_M / 2.0, 0.0)
#: Sector goals are reached at distance >= this from the field centre (inclusive).
TERMINAL_RADIUS_M: Final = 9000.0
#: Out of bounds at distance > this from the field centre (exclusive: exactly 12000 m is still in bounds).
BOUNDARY_RADIUS_M: Final = 12000.0
#: Outer starts lie at this distance from the field centre, inside the terminal area.
OUTER_START_RADIUS_M: Final = 8500.0
#: The largest magnitude (m) of any coordinate (x, y, altitude MSL) a rules file or a trace may hold: 1000 km, far
#: beyond the 12 km area, and far from where arithmetic on positions overflows or loses its metres.
MAX_COORDINATE_M: Final = 1.0e6

# --- geodesy ------------------------------------------------------------------------------------------------

#: runway_to_geodetic solves for the ENU up that gives the requested altitude; stop below this error (m).
_ALT_TOLERANCE_M: Final = 1e-8
_MAX_ALT_ITERATIONS: Final = 6


def geodetic_to_runway(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m_msl: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Geodetic (deg, deg, m MSL) -> runway frame (x m, y m, z m MSL), vectorised, inputs broadcast.

    z is the altitude passed through unchanged; x, y are the ENU east/north of the point (about the 08
    threshold at field elevation) rotated into the runway frame.
    """
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    alt = np.asarray(alt_m_msl, dtype=float)
    e, n, _ = pymap3d.geodetic2enu(lat, lon, alt, THRESHOLD_08_LAT_DEG, THRESHOLD_08_LON_DEG, FIELD_ELEVATION_M)
    e = np.asarray(e, dtype=float)
    n = np.asarray(n, dtype=float)
    x = e * _SIN_B + n * _COS_B
    y = n * _SIN_B - e * _COS_B
    z = np.array(np.broadcast_to(alt, np.shape(x)), dtype=float)
    return np.asarray(x), np.asarray(y), z


def runway_to_geodetic(x_m: ArrayLike, y_m: ArrayLike, z_m_msl: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Runway frame (x m, y m, z m MSL) -> geodetic (lat deg, lon deg, alt m MSL), vectorised; exact inverse.

    The returned altitude is z. Latitude and longitude are those of the point with ENU east/north given by
    (x, y) and geodetic altitude z; its ENU up starts at z - field elevation and is corrected (a few
    iterations) for the curvature of the earth, so that ``geodetic_to_runway`` gives back (x, y, z) to 1e-8 m.
    """
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    z = np.asarray(z_m_msl, dtype=float)
    x, y, z = np.broadcast_arrays(x, y, z)
    e = x * _SIN_B - y * _COS_B
    n = x * _COS_B + y * _SIN_B
    u = z - FIELD_ELEVATION_M
    lat = lon = np.full(np.shape(x), np.nan)
    for _ in range(_MAX_ALT_ITERATIONS):
        lat_i, lon_i, h = pymap3d.enu2geodetic(e, n, u, THRESHOLD_08_LAT_DEG, THRESHOLD_08_LON_DEG, FIELD_ELEVATION_M)
        lat, lon = np.asarray(lat_i, dtype=float), np.asarray(lon_i, dtype=float)
        err = z - np.asarray(h, dtype=float)
        # Non-finite inputs stay non-finite; they must not keep the loop going.
        if not np.max(np.abs(err), where=np.isfinite(err), initial=0.0) > _ALT_TOLERANCE_M:
            break
        u = u + err
    return lat, lon, np.array(z, dtype=float)


# --- headings -----------------------------------------------------------------------------------------------



def course_to_bearing_deg(chi_rad: ArrayLike) -> FloatArray:
    """Course angle (rad, from +x, CCW) -> true bearing (deg, clockwise from north) in [0, 360)."""
    return wrap_bearing_deg(RUNWAY_BEARING_DEG - np.degrees(np.asarray(chi_rad, dtype=float)))


def bearing_deg_to_course(bearing_deg: ArrayLike) -> FloatArray:
    """True bearing (deg, clockwise from north) -> course angle (rad, from +x, CCW) in [-pi, pi)."""
    return wrap_course_rad(np.radians(RUNWAY_BEARING_DEG - np.asarray(bearing_deg, dtype=float)))


# --- goals --------------------------------------------------------------------------------------------------

GOAL_NAMES: Final = ("N", "NE", "E", "SE", "S", "SW", "W", "NW", "R08", "R26")
N_GOALS: Final = len(GOAL_NAMES)
GOAL_N, GOAL_NE, GOAL_E, GOAL_SE, GOAL_S, GOAL_SW, GOAL_W, GOAL_NW, GOAL_R08, GOAL_R26 = range(10)
GOAL_INDEX: Final = {name: i for i, name in enumerate(GOAL_NAMES)}
#: Names of the eight sector goals; sector k is centred on true bearing 45 k degrees.
SECTOR_GOALS: Final = GOAL_NAMES[:8]
#: Names of the two runway goals.
RUNWAY_GOALS: Final = GOAL_NAMES[8:]
SECTOR_GOAL_INDICES: Final = tuple(range(8))
RUNWAY_GOAL_INDICES: Final = (GOAL_R08, GOAL_R26)

#: Angular width of a sector (deg); sector k covers true bearings [45 k - 22.5, 45 k + 22.5) (half-open).
SECTOR_WIDTH_DEG: Final = 45.0
SECTOR_HALF_WIDTH_DEG: Final = SECTOR_WIDTH_DEG / 2.0

# Runway goal box, identical for both runways about their own threshold and landing direction. "Before" is
# the along-track distance from the threshold on the approach side; all four box ends are inclusive.
#: Farthest before the threshold (on the approach side) still in the box, m (inclusive).
RUNWAY_GOAL_BEFORE_M: Final = 600.0
#: Farthest past the threshold (over the runway) still in the box, m (inclusive).
RUNWAY_GOAL_PAST_M: Final = 100.0
#: Largest cross-track offset |y| from the runway centreline, m (inclusive).
RUNWAY_GOAL_HALF_WIDTH_M: Final = 150.0
#: Height above the field: the box spans (0, RUNWAY_GOAL_MAX_HEIGHT_FT] (0 excluded: that is the ground).
RUNWAY_GOAL_MAX_HEIGHT_FT: Final = 500.0
RUNWAY_GOAL_MAX_HEIGHT_M: Final = RUNWAY_GOAL_MAX_HEIGHT_FT * FT_TO_M
#: Largest course error from the landing direction, deg (inclusive).
RUNWAY_GOAL_MAX_HEADING_ERROR_DEG: Final = 20.0

# The same bounds in runway-frame coordinates (compared directly, so the edges are exact).
R08_BOX_X_MIN_M: Final = 0.0 - RUNWAY_GOAL_BEFORE_M
R08_BOX_X_MAX_M: Final = 0.0 + RUNWAY_GOAL_PAST_M
R26_BOX_X_MIN_M: Final = RUNWAY_LENGTH_M - RUNWAY_GOAL_PAST_M
R26_BOX_X_MAX_M: Final = RUNWAY_LENGTH_M + RUNWAY_GOAL_BEFORE_M
#: Top of the runway box, m MSL (inclusive); its floor is FIELD_ELEVATION_M (exclusive).
RUNWAY_GOAL_MAX_ALT_M_MSL: Final = FIELD_ELEVATION_M + RUNWAY_GOAL_MAX_HEIGHT_M
#: Landing course on runway 08 (+x) and runway 26 (-x), rad.
R08_LANDING_COURSE_RAD: Final = 0.0
R26_LANDING_COURSE_RAD: Final = -math.pi
_COS_MAX_HEADING_ERROR: Final = math.cos(math.radians(RUNWAY_GOAL_MAX_HEADING_ERROR_DEG))


def goal_index(name: str) -> int:
    """Index 0..9 of a goal name; ConfigError for an unknown name."""
    try:
        return GOAL_INDEX[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown goal {name!r}; valid goals: {', '.join(GOAL_NAMES)}") from None


def sector_of_bearing(bearing_deg: ArrayLike) -> IntArray:
    """Sector index 0..7 (N, NE, ..., NW) of true bearings (deg, any real value, taken modulo 360).

    Sector k holds bearings in [45 k - 22.5, 45 k + 22.5) modulo 360: every bearing is in exactly one sector,
    and a bearing exactly on an edge belongs to the sector clockwise of it (22.5 -> NE, 337.5 -> N).
    """
    b = np.asarray(bearing_deg, dtype=float) % 360.0  # in [0, 360]; 360 (from -tiny) is N below, as it must
    k = (b + SECTOR_HALF_WIDTH_DEG) // SECTOR_WIDTH_DEG
    # The addition can round across an edge; the edges (multiples of 22.5) are exact floats, so fix up.
    lower = k * SECTOR_WIDTH_DEG - SECTOR_HALF_WIDTH_DEG
    k -= b < lower
    k += b >= lower + SECTOR_WIDTH_DEG
    return k.astype(np.int64) % 8


def _runway_masks(
    x: FloatArray, y: FloatArray, z: FloatArray, chi: FloatArray
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Landing-box membership (R08, R26) of samples given as coordinate arrays of one shape."""
    common = (np.abs(y) <= RUNWAY_GOAL_HALF_WIDTH_M) & (z > FIELD_ELEVATION_M) & (z <= RUNWAY_GOAL_MAX_ALT_M_MSL)
    cos_chi = np.cos(chi)
    r08 = common & (x >= R08_BOX_X_MIN_M) & (x <= R08_BOX_X_MAX_M) & (cos_chi >= _COS_MAX_HEADING_ERROR)
    r26 = common & (x >= R26_BOX_X_MIN_M) & (x <= R26_BOX_X_MAX_M) & (-cos_chi >= _COS_MAX_HEADING_ERROR)
    return r08, r26


def runway_goal_mask(samples: ArrayLike, goal: int) -> NDArray[np.bool_]:
    """Which samples (..., 6) are in the landing box of ``goal`` (GOAL_R08 or GOAL_R26): bool (...).

    Box (all in the runway frame): along track from RUNWAY_GOAL_BEFORE_M before the threshold on the
    approach side to RUNWAY_GOAL_PAST_M past it (both inclusive), |y| <= RUNWAY_GOAL_HALF_WIDTH_M,
    field elevation < z <= RUNWAY_GOAL_MAX_ALT_M_MSL, course within RUNWAY_GOAL_MAX_HEADING_ERROR_DEG of the
    landing direction (inclusive; any unwrapped course works).
    """
    if goal not in RUNWAY_GOAL_INDICES:
        raise ValueError(f"goal must be GOAL_R08 ({GOAL_R08}) or GOAL_R26 ({GOAL_R26}), got {goal!r}")
    s = np.asarray(samples, dtype=float)
    r08, r26 = _runway_masks(s[..., X], s[..., Y], s[..., Z], s[..., CHI])
    return r08 if goal == GOAL_R08 else r26


# --- events -------------------------------------------------------------------------------------------------

EVENT_NONE: Final = -1
#: Farther than BOUNDARY_RADIUS_M from the field centre.
EVENT_OUT_OF_BOUNDS: Final = 10
#: At or below field elevation (height above the field <= 0).
EVENT_GROUND: Final = 11

_TERMINAL_RADIUS2: Final = TERMINAL_RADIUS_M**2
_BOUNDARY_RADIUS2: Final = BOUNDARY_RADIUS_M**2


def classify(samples: ArrayLike) -> IntArray:
    """Event code of each state sample: (..., 6) -> (...) int64.

    Precedence: EVENT_GROUND (z <= field elevation), EVENT_OUT_OF_BOUNDS (distance from the field
    centre > BOUNDARY_RADIUS_M), GOAL_R08 / GOAL_R26 (inside that landing box), the sector goal of the
    bearing from the field centre (distance >= TERMINAL_RADIUS_M), else EVENT_NONE. Only the given
    samples are judged (no interpolation between them): pass what was flown to decide success.
    """
    s = np.asarray(samples, dtype=float)
    if s.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"samples must have last axis {STATE_DIM}, got shape {s.shape}")
    x, y, z = s[..., X], s[..., Y], s[..., Z]
    dx = x - FIELD_CENTER_XY_M[0]
    dy = y - FIELD_CENTER_XY_M[1]
    r2 = dx * dx + dy * dy
    code = np.full(x.shape, EVENT_NONE, dtype=np.int64)  # 0-d for a single sample
    far = r2 >= _TERMINAL_RADIUS2
    if far.any():  # the bearing is needed only beyond the terminal circle (rare in the search's hot path)
        bearing = RUNWAY_BEARING_DEG - np.degrees(np.arctan2(dy[far], dx[far]))  # from the field centre
        code[far] = sector_of_bearing(bearing)
    r08, r26 = _runway_masks(x, y, z, s[..., CHI])
    code[r08] = GOAL_R08
    code[r26] = GOAL_R26
    code[r2 > _BOUNDARY_RADIUS2] = EVENT_OUT_OF_BOUNDS
    code[z <= FIELD_ELEVATION_M] = EVENT_GROUND
    return code


def first_event(samples: ArrayLike) -> tuple[IntArray, IntArray]:
    """First event along the time axis of ``samples`` (..., T, 6): (codes (...), sample index (...)).

    Both are -1 where no sample has an event.
    """
    s = np.asarray(samples, dtype=float)
    if s.ndim < 2 or s.shape[-2] < 1:
        raise ValueError(f"samples must have shape (..., T, {STATE_DIM}) with T >= 1, got {s.shape}")
    codes = classify(s)
    hit = codes != EVENT_NONE
    idx = np.argmax(hit, axis=-1)
    found = np.take_along_axis(hit, idx[..., None], axis=-1)[..., 0]
    code = np.take_along_axis(codes, idx[..., None], axis=-1)[..., 0]
    return (
        np.where(found, code, EVENT_NONE).astype(np.int64),
        np.where(found, idx, -1).astype(np.int64),
    )


def event_name(code: SupportsIndex) -> str:
    """Name of an event code: the goal name ("N" ... "R26"), "out_of_bounds", "ground" or "none".

    ValueError for any other code.
    """
    c = operator.index(code)
    if 0 <= c < N_GOALS:
        return GOAL_NAMES[c]
    names = {EVENT_NONE: "none", EVENT_OUT_OF_BOUNDS: "out_of_bounds", EVENT_GROUND: "ground"}
    if c in names:
        return names[c]
    raise ValueError(f"unknown event code {code!r}")


# --- starts -------------------------------------------------------------------------------------------------

OUTER_STARTS: Final = SECTOR_GOALS
RUNWAY_STARTS: Final = RUNWAY_GOALS
START_NAMES: Final = OUTER_STARTS + RUNWAY_STARTS
OUTER_START_AIRSPEED_M_S: Final = 90.0 * KT_TO_M_S
#: Runway starts: this far past the departure threshold (m), 50 ft above the field, 70 kt, +500 ft/min.
RUNWAY_START_PAST_THRESHOLD_M: Final = 450.0
RUNWAY_START_HEIGHT_M: Final = 50.0 * FT_TO_M
RUNWAY_START_AIRSPEED_M_S: Final = 70.0 * KT_TO_M_S
RUNWAY_START_VS_M_S: Final = 500.0 * FPM_TO_M_S


def start_state(name: str) -> FloatArray:
    """Initial state (6,) = (x, y, z, chi, v, vs) of a named start (START_NAMES); ConfigError otherwise.

    Outer starts (N ... NW): on that true bearing at OUTER_START_RADIUS_M from the field centre, at pattern
    altitude, course toward the field centre, 90 kt, level. R08 / R26: just airborne after departing that
    runway, RUNWAY_START_PAST_THRESHOLD_M past its threshold on the centreline, 50 ft above the field, runway
    course, 70 kt, climbing 500 ft/min.
    """
    state = np.zeros(STATE_DIM)
    if name in OUTER_STARTS:
        course_out = float(bearing_deg_to_course(SECTOR_WIDTH_DEG * OUTER_STARTS.index(name)))
        state[X] = FIELD_CENTER_XY_M[0] + OUTER_START_RADIUS_M * math.cos(course_out)
        state[Y] = FIELD_CENTER_XY_M[1] + OUTER_START_RADIUS_M * math.sin(course_out)
        state[Z] = PATTERN_ALTITUDE_M_MSL
        state[CHI] = float(wrap_course_rad(course_out + math.pi))
        state[V] = OUTER_START_AIRSPEED_M_S
        state[VS] = 0.0
    elif name in RUNWAY_STARTS:
        if name == "R08":
            state[X], state[CHI] = RUNWAY_START_PAST_THRESHOLD_M, R08_LANDING_COURSE_RAD
        else:
            state[X], state[CHI] = RUNWAY_LENGTH_M - RUNWAY_START_PAST_THRESHOLD_M, R26_LANDING_COURSE_RAD
        state[Y] = 0.0
        state[Z] = FIELD_ELEVATION_M + RUNWAY_START_HEIGHT_M
        state[V] = RUNWAY_START_AIRSPEED_M_S
        state[VS] = RUNWAY_START_VS_M_S
    else:
        raise ConfigError(f"unknown start {name!r}; valid starts: {', '.join(START_NAMES)}")
    return state


# --- scenarios ----------------------------------------------------------------------------------------------

_ARROW: Final = "->"


@dataclass(frozen=True)
class Scenario:
    """A start (START_NAMES) and a wanted goal (GOAL_NAMES); ``str()`` and ``parse`` use "START->GOAL"."""

    start: str
    goal: str

    def __post_init__(self) -> None:
        if not isinstance(self.start, str) or self.start not in START_NAMES:
            raise ConfigError(f"unknown start {self.start!r}; valid starts: {', '.join(START_NAMES)}")
        if not isinstance(self.goal, str) or self.goal not in GOAL_NAMES:
            raise ConfigError(f"unknown goal {self.goal!r}; valid goals: {', '.join(GOAL_NAMES)}")

    @classmethod
    def parse(cls, text: str) -> Scenario:
        """Parse "START->GOAL" (whitespace around the names is ignored), e.g. "W->R26"."""
        if not isinstance(text, str) or text.count(_ARROW) != 1:
            raise ConfigError(f"scenario must look like 'W->R26' (START->GOAL), got {text!r}")
        start, goal = (part.strip() for part in text.split(_ARROW))
        return cls(start, goal)

    def __str__(self) -> str:
        return f"{self.start}{_ARROW}{self.goal}"

    @property
    def is_landing(self) -> bool:
        """True when the goal is a runway (R08 or R26)."""
        return self.goal in RUNWAY_GOALS

    @property
    def is_takeoff(self) -> bool:
        """True when the start is a runway start (R08 or R26)."""
        return self.start in RUNWAY_STARTS

    @property
    def goal_index(self) -> int:
        return GOAL_INDEX[self.goal]


def _runway_name(runway: str) -> str:
    name = runway.removeprefix("R")
    if name not in ("08", "26"):
        raise ConfigError(f"unknown runway {runway!r}; runways: {', '.join(RUNWAY_GOALS)}")
    return name


def runway_heading_deg(runway: str) -> float:
    """True heading of landing / taking off on ``runway`` ("08" / "R08": 071.9, "26" / "R26": 251.9)."""
    return RUNWAY_BEARING_DEG % 360.0 if _runway_name(runway) == "08" else (RUNWAY_BEARING_DEG + 180.0) % 360.0


def landing_course_rad(runway: str) -> float:
    """Course of landing on ``runway`` in the runway frame: R08_LANDING_COURSE_RAD (+x) or R26_LANDING_COURSE_RAD."""
    return R08_LANDING_COURSE_RAD if _runway_name(runway) == "08" else R26_LANDING_COURSE_RAD


def threshold_x_m(runway: str) -> float:
    """Where ``runway``'s threshold is along x (m; the runway frame starts at the 08 threshold)."""
    return 0.0 if _runway_name(runway) == "08" else RUNWAY_LENGTH_M


def runway_used(scenario: Scenario) -> str | None:
    """The runway ("08" or "26") ``scenario`` uses (``runway_in_use``), None for one that uses none."""
    return runway_in_use(scenario) if scenario.is_landing or scenario.is_takeoff else None


def runway_in_use(item: Scenario | str) -> str:
    """The runway ("08" or "26") a scenario uses: its landing runway, else its departure runway.

    ``item`` is a Scenario, a scenario string ("W->R26") or a runway goal/start name ("R08", "R26").
    ConfigError when it names no runway (an outer start with a sector goal).
    """
    if isinstance(item, str):
        if item in RUNWAY_GOALS:
            return item[1:]
        if _ARROW not in item:
            raise ConfigError(f"{item!r} is not a runway (R08, R26) nor a scenario like 'W->R26'")
        item = Scenario.parse(item)
    if item.goal in RUNWAY_GOALS:
        return item.goal[1:]
    if item.start in RUNWAY_STARTS:
        return item.start[1:]
    raise ConfigError(f"scenario {item} uses no runway")


_TABLE_SECTORS: Final = ("N", "S", "E", "W")
#: The paper's landing scenarios: X->R08 and X->R26 for X in N, S, E, W.
LANDING_SCENARIOS: Final = tuple(Scenario(x, r) for x in _TABLE_SECTORS for r in RUNWAY_GOALS)
#: The paper's takeoff scenarios: R08->X and R26->X for X in N, S, E, W.
TAKEOFF_SCENARIOS: Final = tuple(Scenario(r, x) for x in _TABLE_SECTORS for r in RUNWAY_STARTS)
DEFAULT_SCENARIO: Final = Scenario("SW", "R26")
