"""Tests of core.airfield: geodesy, headings, goal sectors, runway boxes, events, starts and scenarios."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pymap3d.vincenty
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import airfield as af
from core.errors import ConfigError
from core.kinematic import CHI, VS, V, X, Y, Z

CX, CY = af.FIELD_CENTER_XY_M
TOL_HEADING = math.radians(af.RUNWAY_GOAL_MAX_HEADING_ERROR_DEG)

# --- constants ----------------------------------------------------------------------------------------------


def test_unit_conversions() -> None:
    assert 70 * af.KT_TO_M_S == pytest.approx(36.011, abs=5e-4)
    assert 90 * af.KT_TO_M_S == pytest.approx(46.300, abs=5e-4)
    assert 500 * af.FPM_TO_M_S == pytest.approx(2.54, abs=1e-12)
    assert 1000 * af.FT_TO_M == pytest.approx(304.8, abs=1e-12)
    assert af.FIELD_ELEVATION_M == pytest.approx(1248 * 0.3048)
    assert af.PATTERN_ALTITUDE_M_MSL - af.FIELD_ELEVATION_M == pytest.approx(1000 * 0.3048)


def test_runway_length_and_bearing_match_an_independent_geodesic() -> None:
    dist_m, azimuth_deg = pymap3d.vincenty.vdist(
        af.THRESHOLD_08_LAT_DEG, af.THRESHOLD_08_LON_DEG, af.THRESHOLD_26_LAT_DEG, af.THRESHOLD_26_LON_DEG
    )
    # Vincenty measures on the ellipsoid (h = 0); the runway frame's plane is 380 m higher (scale 1 + h/R).
    assert af.RUNWAY_LENGTH_M == pytest.approx(float(dist_m), abs=0.2)
    assert af.RUNWAY_BEARING_DEG == pytest.approx(float(azimuth_deg), abs=0.01)
    assert 1450 < af.RUNWAY_LENGTH_M < 1465
    assert 71 < af.RUNWAY_BEARING_DEG < 73
    assert af.FIELD_CENTER_XY_M == (af.RUNWAY_LENGTH_M / 2, 0.0)


# --- geodesy ------------------------------------------------------------------------------------------------


def test_thresholds_in_the_runway_frame() -> None:
    x, y, z = af.geodetic_to_runway(af.THRESHOLD_08_LAT_DEG, af.THRESHOLD_08_LON_DEG, af.FIELD_ELEVATION_M)
    assert (float(x), float(y), float(z)) == pytest.approx((0.0, 0.0, af.FIELD_ELEVATION_M), abs=1e-9)
    x, y, z = af.geodetic_to_runway(af.THRESHOLD_26_LAT_DEG, af.THRESHOLD_26_LON_DEG, af.FIELD_ELEVATION_M)
    assert float(x) == pytest.approx(af.RUNWAY_LENGTH_M, abs=1e-6)
    assert abs(float(y)) < 1e-6
    assert float(z) == af.FIELD_ELEVATION_M
    assert np.ndim(x) == 0 and np.ndim(y) == 0 and np.ndim(z) == 0


def test_frame_orientation_north_is_left_of_the_runway() -> None:
    # A point 2 km due north of the 08 threshold: +y is 90 deg left of bearing ~72, i.e. bearing ~342.
    lat, lon, _ = pymap3d.enu2geodetic(
        0.0, 2000.0, 0.0, af.THRESHOLD_08_LAT_DEG, af.THRESHOLD_08_LON_DEG, af.FIELD_ELEVATION_M
    )
    x, y, _ = af.geodetic_to_runway(lat, lon, af.FIELD_ELEVATION_M)
    b = math.radians(af.RUNWAY_BEARING_DEG)
    assert float(x) == pytest.approx(2000.0 * math.cos(b), abs=1e-3)
    assert float(y) == pytest.approx(2000.0 * math.sin(b), abs=1e-3)
    assert float(y) > 1800


def test_altitude_passes_through_and_arrays_keep_shape() -> None:
    lat = np.full((2, 3), af.THRESHOLD_08_LAT_DEG) + np.arange(6).reshape(2, 3) * 0.01
    lon = np.full((2, 3), af.THRESHOLD_08_LON_DEG)
    alt = np.array([300.0, 700.0, 1500.0])
    x, y, z = af.geodetic_to_runway(lat, lon, alt)
    assert x.shape == y.shape == z.shape == (2, 3)
    np.testing.assert_array_equal(z, np.broadcast_to(alt, (2, 3)))
    la, lo, al = af.runway_to_geodetic(x, y, z)
    assert la.shape == lo.shape == al.shape == (2, 3)
    np.testing.assert_array_equal(al, z)


M_PER_DEG_LAT = 111_000.0
M_PER_DEG_LON = 111_000.0 * math.cos(math.radians(af.THRESHOLD_08_LAT_DEG))


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-15_000, 15_000),
    st.floats(-15_000, 15_000),
    st.floats(0.0, 4000.0),
)
def test_runway_geodetic_round_trip(x: float, y: float, z: float) -> None:
    lat, lon, alt = af.runway_to_geodetic(x, y, z)
    assert float(alt) == z
    x2, y2, z2 = af.geodetic_to_runway(lat, lon, alt)
    assert abs(float(x2) - x) < 1e-6
    assert abs(float(y2) - y) < 1e-6
    assert float(z2) == z
    lat3, lon3, _ = af.runway_to_geodetic(x2, y2, z2)
    assert abs(float(lat3) - float(lat)) * M_PER_DEG_LAT < 1e-6
    assert abs(float(lon3) - float(lon)) * M_PER_DEG_LON < 1e-6


def test_round_trip_vectorised_far_from_the_field() -> None:
    # At 15 km the earth's curvature drops the surface ~18 m below the ENU plane: the inverse must handle it.
    rng = np.random.default_rng(1)
    x = rng.uniform(-15_000, 15_000, 500)
    y = rng.uniform(-15_000, 15_000, 500)
    z = rng.uniform(0, 4000, 500)
    x2, y2, z2 = af.geodetic_to_runway(*af.runway_to_geodetic(x, y, z))
    assert np.max(np.abs(x2 - x)) < 1e-6 and np.max(np.abs(y2 - y)) < 1e-6
    np.testing.assert_array_equal(z2, z)


# --- headings -----------------------------------------------------------------------------------------------


def test_course_bearing_reference_values() -> None:
    b = af.RUNWAY_BEARING_DEG
    assert float(af.course_to_bearing_deg(0.0)) == pytest.approx(b)
    assert float(af.course_to_bearing_deg(math.pi / 2)) == pytest.approx(b - 90 + 360)
    assert float(af.course_to_bearing_deg(-math.pi / 2)) == pytest.approx(b + 90)
    assert float(af.bearing_deg_to_course(b)) == pytest.approx(0.0, abs=1e-15)
    # The course half-open at +pi: the reciprocal of the runway is -pi, never +pi.
    assert float(af.bearing_deg_to_course(b + 180)) == -math.pi
    assert float(af.bearing_deg_to_course(b - 180)) == -math.pi
    assert float(af.course_to_bearing_deg(math.radians(b))) == 0.0


def test_wrap_functions_are_half_open() -> None:
    assert float(af.wrap_course_rad(math.pi)) == -math.pi
    assert float(af.wrap_course_rad(np.nextafter(-math.pi, -4.0))) < math.pi
    assert float(af.wrap_bearing_deg(-1e-15)) == 0.0
    assert float(af.wrap_bearing_deg(360.0)) == 0.0


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4))
def test_course_bearing_round_trip_and_ranges(chi: float) -> None:
    bearing = af.course_to_bearing_deg(chi)
    assert 0.0 <= float(bearing) < 360.0
    chi2 = af.bearing_deg_to_course(bearing)
    assert -math.pi <= float(chi2) < math.pi
    assert abs(float(af.wrap_course_rad(float(chi2) - chi))) < 1e-9


# --- sectors ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", range(8))
def test_sector_edges_are_half_open(k: int) -> None:
    centre = 45.0 * k
    lower = (centre - 22.5) % 360.0
    upper = (centre + 22.5) % 360.0
    assert int(af.sector_of_bearing(centre)) == k
    assert int(af.sector_of_bearing(lower)) == k  # the lower edge is in the sector
    assert int(af.sector_of_bearing(np.nextafter(upper, -1.0))) == k
    assert int(af.sector_of_bearing(upper)) == (k + 1) % 8  # the upper edge belongs to the next sector
    assert int(af.sector_of_bearing(np.nextafter(lower, -1.0))) == (k - 1) % 8


def test_sector_names_and_vectorised() -> None:
    bearings = np.array([[0.0, 45.0, 90.0, 135.0], [180.0, 225.0, 270.0, 315.0]])
    np.testing.assert_array_equal(af.sector_of_bearing(bearings), np.arange(8).reshape(2, 4))
    assert [af.SECTOR_GOALS[int(af.sector_of_bearing(b))] for b in (10, 40, 359.9, -10, 400)] == [
        "N",
        "NE",
        "N",
        "N",
        "NE",
    ]


@settings(max_examples=1000, deadline=None)
@given(st.floats(0.0, 360.0, exclude_max=True))
def test_every_bearing_is_in_exactly_its_sector(bearing: float) -> None:
    k = int(af.sector_of_bearing(bearing))
    assert 0 <= k < 8
    lower, upper = 45.0 * k - 22.5, 45.0 * k + 22.5
    # Exactly one of the 8 intervals (taken modulo 360) holds the bearing.
    holders = [j for j in range(8) if any(45.0 * j - 22.5 <= b < 45.0 * j + 22.5 for b in (bearing, bearing - 360))]
    assert holders == [k]
    assert lower <= bearing < upper or lower <= bearing - 360 < upper


# --- classify: sectors, radii -------------------------------------------------------------------------------


def state(x: float, y: float, z: float = af.PATTERN_ALTITUDE_M_MSL, chi: float = 0.0) -> np.ndarray:
    return np.array([x, y, z, chi, 46.3, 0.0])


def point_on_bearing(bearing_deg: float, r_m: float, z: float = af.PATTERN_ALTITUDE_M_MSL) -> np.ndarray:
    course = float(af.bearing_deg_to_course(bearing_deg))
    return state(CX + r_m * math.cos(course), CY + r_m * math.sin(course), z)


@pytest.mark.parametrize("k", range(8))
def test_classify_sector_goals(k: int) -> None:
    assert int(af.classify(point_on_bearing(45.0 * k, 10_000))) == k
    assert int(af.classify(point_on_bearing(45.0 * k + 20, 10_000))) == k
    assert int(af.classify(point_on_bearing(45.0 * k - 20, 10_000))) == k
    assert int(af.classify(point_on_bearing(45.0 * k, 8_000))) == af.EVENT_NONE


def test_radius_edges() -> None:
    # Along +y from the centre dx = 0 exactly, so the radius is exact. +y is bearing ~342: sector N.
    at = [state(CX, r) for r in (af.TERMINAL_RADIUS_M, af.BOUNDARY_RADIUS_M)]
    assert int(af.classify(at[0])) == af.GOAL_N  # terminal radius inclusive
    assert int(af.classify(at[1])) == af.GOAL_N  # boundary itself is still in bounds
    assert int(af.classify(state(CX, np.nextafter(af.TERMINAL_RADIUS_M, 0)))) == af.EVENT_NONE
    assert int(af.classify(state(CX, np.nextafter(af.BOUNDARY_RADIUS_M, 1e9)))) == af.EVENT_OUT_OF_BOUNDS
    assert int(af.classify(state(CX, -af.TERMINAL_RADIUS_M))) == af.GOAL_S  # -y is bearing ~162


# --- classify: runway boxes ---------------------------------------------------------------------------------


def r08_inside() -> np.ndarray:
    return state(-300.0, 0.0, af.FIELD_ELEVATION_M + 100.0, 0.0)


def r26_inside() -> np.ndarray:
    return state(af.RUNWAY_LENGTH_M + 300.0, 0.0, af.FIELD_ELEVATION_M + 100.0, -math.pi)


def with_(s: np.ndarray, col: int, value: float) -> np.ndarray:
    out = s.copy()
    out[col] = value
    return out


def code(s: np.ndarray) -> int:
    return int(af.classify(s))


UP, DOWN = math.inf, -math.inf


@pytest.mark.parametrize(
    ("goal", "base", "x_min", "x_max"),
    [
        (af.GOAL_R08, r08_inside, af.R08_BOX_X_MIN_M, af.R08_BOX_X_MAX_M),
        (af.GOAL_R26, r26_inside, af.R26_BOX_X_MIN_M, af.R26_BOX_X_MAX_M),
    ],
)
def test_runway_box_position_and_height_edges(goal: int, base: object, x_min: float, x_max: float) -> None:
    s0 = base()  # type: ignore[operator]
    assert code(s0) == goal
    # Along track: both ends inclusive.
    assert code(with_(s0, X, x_min)) == goal
    assert code(with_(s0, X, x_max)) == goal
    assert code(with_(s0, X, np.nextafter(x_min, DOWN))) == af.EVENT_NONE
    assert code(with_(s0, X, np.nextafter(x_max, UP))) == af.EVENT_NONE
    # Cross track: |y| <= 150 inclusive, both sides.
    for sign in (1.0, -1.0):
        assert code(with_(s0, Y, sign * af.RUNWAY_GOAL_HALF_WIDTH_M)) == goal
        assert code(with_(s0, Y, sign * np.nextafter(af.RUNWAY_GOAL_HALF_WIDTH_M, UP))) == af.EVENT_NONE
    # Height: (0, 500 ft]; at the field elevation it is the ground.
    assert code(with_(s0, Z, af.RUNWAY_GOAL_MAX_ALT_M_MSL)) == goal
    assert code(with_(s0, Z, np.nextafter(af.RUNWAY_GOAL_MAX_ALT_M_MSL, UP))) == af.EVENT_NONE
    assert code(with_(s0, Z, np.nextafter(af.FIELD_ELEVATION_M, UP))) == goal
    assert code(with_(s0, Z, af.FIELD_ELEVATION_M)) == af.EVENT_GROUND
    # The box itself excludes the floor (not only through the ground event's precedence).
    assert not af.runway_goal_mask(with_(s0, Z, af.FIELD_ELEVATION_M), goal)
    assert af.runway_goal_mask(with_(s0, Z, np.nextafter(af.FIELD_ELEVATION_M, UP)), goal)
    assert af.RUNWAY_GOAL_MAX_ALT_M_MSL - af.FIELD_ELEVATION_M == pytest.approx(500 * 0.3048)
    # The documented distances from the threshold.
    assert x_max - x_min == pytest.approx(af.RUNWAY_GOAL_BEFORE_M + af.RUNWAY_GOAL_PAST_M)


def test_runway_box_is_on_the_approach_side() -> None:
    assert af.R08_BOX_X_MIN_M == -600.0 and af.R08_BOX_X_MAX_M == 100.0
    assert af.R26_BOX_X_MIN_M == pytest.approx(af.RUNWAY_LENGTH_M - 100.0)
    assert af.R26_BOX_X_MAX_M == pytest.approx(af.RUNWAY_LENGTH_M + 600.0)


def test_runway_08_heading_edges() -> None:
    s0 = r08_inside()
    assert code(with_(s0, CHI, TOL_HEADING)) == af.GOAL_R08
    assert code(with_(s0, CHI, -TOL_HEADING)) == af.GOAL_R08
    assert code(with_(s0, CHI, TOL_HEADING + 1e-9)) == af.EVENT_NONE
    assert code(with_(s0, CHI, -TOL_HEADING - 1e-9)) == af.EVENT_NONE
    assert code(with_(s0, CHI, 2 * math.pi + 0.1)) == af.GOAL_R08  # unwrapped course is fine
    assert code(with_(s0, CHI, math.pi)) == af.EVENT_NONE  # the wrong direction


def test_runway_26_heading_edges() -> None:
    s0 = r26_inside()
    assert code(with_(s0, CHI, math.pi)) == af.GOAL_R26
    for edge in (math.pi - TOL_HEADING, -math.pi + TOL_HEADING):
        inward = -1e-9 if edge > 0 else 1e-9
        assert code(with_(s0, CHI, edge - inward)) == af.GOAL_R26
        assert code(with_(s0, CHI, edge + inward)) == af.EVENT_NONE
    assert code(with_(s0, CHI, 0.0)) == af.EVENT_NONE


def test_landing_on_the_wrong_side_is_not_the_goal() -> None:
    # Over the 26 threshold flying +x (the 08 direction) or past it on the far side.
    assert code(with_(r26_inside(), CHI, 0.0)) == af.EVENT_NONE
    assert code(state(af.RUNWAY_LENGTH_M - 300.0, 0.0, af.FIELD_ELEVATION_M + 100.0, 0.0)) == af.EVENT_NONE


def test_runway_goal_mask_rejects_other_goals() -> None:
    with pytest.raises(ValueError, match="GOAL_R08"):
        af.runway_goal_mask(r08_inside(), af.GOAL_N)


# --- classify: ordering and shapes --------------------------------------------------------------------------


def test_classify_precedence() -> None:
    ground_far = point_on_bearing(90.0, 13_000, z=af.FIELD_ELEVATION_M - 5)
    assert code(ground_far) == af.EVENT_GROUND  # ground beats out of bounds
    ground_in_box = with_(r08_inside(), Z, af.FIELD_ELEVATION_M - 1)
    assert code(ground_in_box) == af.EVENT_GROUND  # ground beats a runway goal
    assert code(point_on_bearing(90.0, 13_000)) == af.EVENT_OUT_OF_BOUNDS  # out of bounds beats a sector
    assert code(point_on_bearing(90.0, 11_000)) == af.GOAL_E
    assert code(state(CX, 0.0)) == af.EVENT_NONE


def test_classify_hot_path_shape() -> None:
    rng = np.random.default_rng(0)
    samples = np.empty((4, 30, 20, 6))
    samples[..., X] = rng.uniform(-14_000, 14_000, (4, 30, 20))
    samples[..., Y] = rng.uniform(-14_000, 14_000, (4, 30, 20))
    samples[..., Z] = rng.uniform(300, 800, (4, 30, 20))
    samples[..., CHI] = rng.uniform(-math.pi, math.pi, (4, 30, 20))
    samples[..., V] = 40.0
    samples[..., VS] = 0.0
    codes = af.classify(samples)
    assert codes.shape == (4, 30, 20) and codes.dtype == np.int64
    flat = samples.reshape(-1, 6)
    np.testing.assert_array_equal(codes.reshape(-1), [af.classify(s) for s in flat])
    # Reference implementation, one sample at a time in plain python.
    for s, c in zip(flat[:300], codes.reshape(-1)[:300], strict=True):
        r = math.hypot(s[X] - CX, s[Y] - CY)
        if s[Z] <= af.FIELD_ELEVATION_M:
            want = af.EVENT_GROUND
        elif r > af.BOUNDARY_RADIUS_M:
            want = af.EVENT_OUT_OF_BOUNDS
        elif (
            -600 <= s[X] <= 100 and abs(s[Y]) <= 150 and s[Z] - af.FIELD_ELEVATION_M <= 152.4
            and abs(math.remainder(s[CHI], 2 * math.pi)) <= TOL_HEADING
        ):  # fmt: skip
            want = af.GOAL_R08
        elif (
            -100 <= s[X] - af.RUNWAY_LENGTH_M <= 600
            and abs(s[Y]) <= 150 and s[Z] - af.FIELD_ELEVATION_M <= 152.4
            and abs(math.remainder(s[CHI] - math.pi, 2 * math.pi)) <= TOL_HEADING
        ):  # fmt: skip
            want = af.GOAL_R26
        elif r >= af.TERMINAL_RADIUS_M:
            bearing = float(af.course_to_bearing_deg(math.atan2(s[Y] - CY, s[X] - CX)))
            want = int(((bearing + 22.5) % 360) // 45)
        else:
            want = af.EVENT_NONE
        assert c == want
    with pytest.raises(ValueError, match="last axis"):
        af.classify(np.zeros((3, 5)))


def test_first_event() -> None:
    traj = np.stack([state(CX + 1000.0 * i, 0.0) for i in range(12)])  # along +x: sector about E
    codes, idx = af.first_event(traj)
    assert int(idx) == 9 and int(codes) == af.classify(traj[9])  # r = 9000 m at i = 9
    batch = np.stack([traj, np.stack([state(CX, 0.0)] * 12)])
    codes, idx = af.first_event(batch)
    assert codes.tolist() == [int(af.classify(traj[9])), af.EVENT_NONE]
    assert idx.tolist() == [9, -1]
    landing = traj.copy()
    landing[3] = r08_inside()
    landing[5] = with_(r08_inside(), Z, af.FIELD_ELEVATION_M)
    codes, idx = af.first_event(landing)
    assert (int(codes), int(idx)) == (af.GOAL_R08, 3)
    with pytest.raises(ValueError):
        af.first_event(np.zeros(6))


def test_event_names() -> None:
    assert [af.event_name(c) for c in range(10)] == list(af.GOAL_NAMES)
    assert af.event_name(af.EVENT_NONE) == "none"
    assert af.event_name(af.EVENT_OUT_OF_BOUNDS) == "out_of_bounds"
    assert af.event_name(af.EVENT_GROUND) == "ground"
    assert af.event_name(np.int64(af.GOAL_R26)) == "R26"
    with pytest.raises(ValueError):
        af.event_name(12)


def test_goal_indices() -> None:
    assert af.GOAL_NAMES == ("N", "NE", "E", "SE", "S", "SW", "W", "NW", "R08", "R26")
    assert (af.GOAL_N, af.GOAL_SW, af.GOAL_R08, af.GOAL_R26) == (0, 5, 8, 9)
    assert af.SECTOR_GOALS == af.GOAL_NAMES[:8] and af.RUNWAY_GOALS == ("R08", "R26")
    assert {af.goal_index(g) for g in af.GOAL_NAMES} == set(range(10))
    assert af.EVENT_OUT_OF_BOUNDS not in range(10) and af.EVENT_GROUND not in range(10)
    with pytest.raises(ConfigError, match="valid goals"):
        af.goal_index("X")


# --- starts -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", af.OUTER_STARTS)
def test_outer_starts(name: str) -> None:
    s = af.start_state(name)
    assert s.shape == (6,)
    dx, dy = s[X] - CX, s[Y] - CY
    assert math.hypot(dx, dy) == pytest.approx(af.OUTER_START_RADIUS_M, abs=1e-6)
    bearing = float(af.course_to_bearing_deg(math.atan2(dy, dx)))
    want = 45.0 * af.OUTER_STARTS.index(name)
    assert abs((bearing - want + 180) % 360 - 180) < 1e-9
    # Course toward the field centre.
    assert abs(float(af.wrap_course_rad(s[CHI] - math.atan2(-dy, -dx)))) < 1e-12
    assert s[Z] == af.PATTERN_ALTITUDE_M_MSL
    assert s[V] == pytest.approx(90 * af.KT_TO_M_S) and s[VS] == 0.0


def test_runway_starts() -> None:
    r08, r26 = af.start_state("R08"), af.start_state("R26")
    assert r08.tolist() == pytest.approx(
        [450.0, 0.0, af.FIELD_ELEVATION_M + 50 * 0.3048, 0.0, 70 * af.KT_TO_M_S, 500 * af.FPM_TO_M_S]
    )
    assert r26[X] == pytest.approx(af.RUNWAY_LENGTH_M - 450.0)
    assert r26[CHI] == -math.pi  # heading -x, wrapped to [-pi, pi)
    np.testing.assert_array_equal(r26[[Y, Z, V, VS]], r08[[Y, Z, V, VS]])
    # Past the departure threshold, so not inside that runway's landing box.
    assert r08[X] > af.R08_BOX_X_MAX_M and r26[X] < af.R26_BOX_X_MIN_M


def test_no_start_is_an_event_and_all_are_in_the_terminal_area() -> None:
    starts = np.stack([af.start_state(n) for n in af.START_NAMES])
    assert starts.shape == (10, 6)
    np.testing.assert_array_equal(af.classify(starts), np.full(10, af.EVENT_NONE))
    r = np.hypot(starts[:, X] - CX, starts[:, Y] - CY)
    assert np.all(r < af.TERMINAL_RADIUS_M)
    assert af.START_NAMES == af.SECTOR_GOALS + ("R08", "R26")


def test_unknown_start_lists_valid_names() -> None:
    with pytest.raises(ConfigError, match="N, NE, E, SE, S, SW, W, NW, R08, R26"):
        af.start_state("north")


# --- scenarios ----------------------------------------------------------------------------------------------


def test_scenario_parse_and_str() -> None:
    s = af.Scenario.parse("W->R26")
    assert s == af.Scenario("W", "R26") and str(s) == "W->R26"
    assert s.is_landing and not s.is_takeoff and s.goal_index == af.GOAL_R26
    assert af.Scenario.parse(" R08 -> N ") == af.Scenario("R08", "N")
    assert not af.Scenario("R08", "N").is_landing and af.Scenario("R08", "N").is_takeoff
    assert str(af.DEFAULT_SCENARIO) == "SW->R26"
    with pytest.raises(AttributeError):
        s.start = "N"  # type: ignore[misc]


@pytest.mark.parametrize("text", ["W-R26", "W->R27", "X->R26", "W->R26->N", "", "->"])
def test_scenario_parse_rejects(text: str) -> None:
    with pytest.raises(ConfigError):
        af.Scenario.parse(text)


def test_scenario_constructor_validates() -> None:
    with pytest.raises(ConfigError, match="valid starts"):
        af.Scenario("R27", "N")
    with pytest.raises(ConfigError, match="valid goals"):
        af.Scenario("N", "north")


def test_paper_table_scenarios() -> None:
    assert [str(s) for s in af.LANDING_SCENARIOS] == [
        "N->R08", "N->R26", "S->R08", "S->R26", "E->R08", "E->R26", "W->R08", "W->R26",
    ]  # fmt: skip
    assert [str(s) for s in af.TAKEOFF_SCENARIOS] == [
        "R08->N", "R26->N", "R08->S", "R26->S", "R08->E", "R26->E", "R08->W", "R26->W",
    ]  # fmt: skip
    assert all(s.is_landing for s in af.LANDING_SCENARIOS)
    assert not any(s.is_landing for s in af.TAKEOFF_SCENARIOS)


def test_runway_in_use() -> None:
    assert af.runway_in_use(af.Scenario("W", "R26")) == "26"
    assert af.runway_in_use("N->R08") == "08"
    assert af.runway_in_use("R26->S") == "26"
    assert af.runway_in_use("R08") == "08" and af.runway_in_use("R26") == "26"
    assert af.runway_in_use("R08->R26") == "26"  # the landing runway wins
    with pytest.raises(ConfigError, match="no runway"):
        af.runway_in_use("N->S")
    with pytest.raises(ConfigError):
        af.runway_in_use("N")
    # runway_used: the same for every scenario, None where runway_in_use refuses
    for start in af.START_NAMES:
        for goal in af.GOAL_NAMES:
            sc = af.Scenario(start, goal)
            try:
                expected: str | None = af.runway_in_use(sc)
            except ConfigError:
                expected = None
            assert af.runway_used(sc) == expected


def test_each_runways_landing_course_threshold_and_heading_by_either_name() -> None:
    for name in ("R08", "08"):
        assert af.landing_course_rad(name) == af.R08_LANDING_COURSE_RAD
        assert af.threshold_x_m(name) == 0.0
        assert af.runway_heading_deg(name) == pytest.approx(af.RUNWAY_BEARING_DEG % 360.0)
    for name in ("R26", "26"):
        assert af.landing_course_rad(name) == af.R26_LANDING_COURSE_RAD
        assert af.threshold_x_m(name) == af.RUNWAY_LENGTH_M
        assert af.runway_heading_deg(name) == pytest.approx((af.RUNWAY_BEARING_DEG + 180.0) % 360.0)
    for bad in ("R27", "N", ""):
        for f in (af.landing_course_rad, af.threshold_x_m, af.runway_heading_deg):
            with pytest.raises(ConfigError, match="unknown runway"):
                f(bad)
