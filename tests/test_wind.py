"""Tests of core.wind: the meteorological sign convention of ``Wind.vector_m_s`` in the runway frame, parsing and
validating ``--wind`` (``WindSpec.parse``), the normalisation of the direction, the gust model of a fixed wind
((G - V) / 3, checked on the gusts the kinematic aircraft actually flies), and the seeded draws of ``random``.

The expected vectors are derived here from first principles (a wind FROM bearing b moves the air TOWARD b + 180,
whose east/north components are (sin, cos) of that bearing, projected on the runway axes measured from the
thresholds' coordinates), never with ``core.airfield.bearing_deg_to_course``, which ``Wind`` itself uses.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import airfield
from core.errors import ConfigError
from core.kinematic import horizontal_speed
from core.state import AircraftState, Setpoint
from core.wind import (
    CALM,
    GUST_FRACTION,
    MAX_WIND_KT,
    RANDOM_MAX_KT,
    RUNWAY_TIE_KT,
    Wind,
    WindSpec,
    components_kt,
    runway_into,
)
from sim.inprocess import make_backend

#: One international knot in m/s, written out (1852 m / 3600 s) rather than imported.
KNOT = 0.5144444444444445


def _runway_axes_enu() -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (east, north) of the runway frame's +x (08 threshold -> 26 threshold) and +y (90 deg left)."""
    e, n, _ = pymap3d.geodetic2enu(airfield.THRESHOLD_26_LAT_DEG, airfield.THRESHOLD_26_LON_DEG,
                                   airfield.FIELD_ELEVATION_M, airfield.THRESHOLD_08_LAT_DEG,
                                   airfield.THRESHOLD_08_LON_DEG, airfield.FIELD_ELEVATION_M)
    x_hat = np.array([e, n]) / math.hypot(e, n)
    y_hat = np.array([-x_hat[1], x_hat[0]])  # counter-clockwise (left) of +x, seen from above
    return x_hat, y_hat


def expected_vector(speed_m_s: float, from_deg: float) -> np.ndarray:
    """The air's runway-frame velocity for a METAR-style wind of ``speed_m_s`` FROM true bearing ``from_deg``."""
    toward = math.radians(from_deg + 180.0)
    enu = speed_m_s * np.array([math.sin(toward), math.cos(toward)])  # (east, north)
    x_hat, y_hat = _runway_axes_enu()
    return np.array([enu @ x_hat, enu @ y_hat])


# --- the sign convention ------------------------------------------------------------------------------------


def test_the_runway_frame_is_the_one_the_expected_vectors_assume() -> None:
    """+x points roughly east-north-east (runway 08 is about 072 true), +y roughly north."""
    x_hat, y_hat = _runway_axes_enu()
    assert 70.0 < math.degrees(math.atan2(x_hat[0], x_hat[1])) < 74.0
    assert y_hat[1] > 0.9 and y_hat[0] < 0.0  # north, a little west


def test_a_wind_from_250_blows_toward_plus_x() -> None:
    """From 250 is toward 070, two degrees left of the runway's 072: almost all +x, a little +y."""
    w = WindSpec.parse("12@250").draw(0)
    v = w.vector_m_s
    assert v.shape == (2,)
    speed = 12 * KNOT
    assert v[0] > 0.99 * speed
    assert 0.0 < v[1] < 0.05 * speed
    assert math.hypot(*v) == pytest.approx(speed, rel=1e-12)
    np.testing.assert_allclose(v, expected_vector(speed, 250.0), atol=1e-9)


@pytest.mark.parametrize(("from_deg", "sign_x", "sign_y"), [
    (0.0, -1, -1),    # a north wind blows south: mostly -y (y is roughly north), a little -x
    (90.0, -1, +1),   # an east wind blows west: mostly -x
    (180.0, +1, +1),  # a south wind blows north: mostly +y
    (270.0, +1, -1),  # a west wind blows east: mostly +x
    (71.9, -1, +1),   # straight down the runway toward 08's threshold: -x (y ~ 0)
])
def test_cardinal_winds_blow_the_way_a_metar_means(from_deg: float, sign_x: int, sign_y: int) -> None:
    w = Wind(10.0, from_deg, 0.0)
    expected = expected_vector(10.0, from_deg)
    np.testing.assert_allclose(w.vector_m_s, expected, atol=1e-9)
    assert np.sign(w.vector_m_s[0]) == sign_x
    if abs(expected[1]) > 0.1:
        assert np.sign(w.vector_m_s[1]) == sign_y


def test_the_vector_moves_a_parcel_where_the_geodesy_puts_it() -> None:
    """Air moving 1000 m toward bearing 070 from the 08 threshold (a geodetic displacement) lands, in the
    runway frame of ``core.airfield.geodetic_to_runway``, 1000 m along ``vector_m_s`` from the origin."""
    w = Wind(5.0, 250.0, 0.0)
    lat, lon, alt = pymap3d.enu2geodetic(1000.0 * math.sin(math.radians(70.0)), 1000.0 * math.cos(math.radians(70.0)),
                                         0.0, airfield.THRESHOLD_08_LAT_DEG, airfield.THRESHOLD_08_LON_DEG,
                                         airfield.FIELD_ELEVATION_M)
    x, y, _ = airfield.geodetic_to_runway(lat, lon, alt)
    np.testing.assert_allclose([float(x), float(y)], 1000.0 * w.vector_m_s / 5.0, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 30.0), st.floats(0.0, 360.0))
def test_every_vector_has_the_speed_and_the_opposite_of_the_from_direction(speed: float, from_deg: float) -> None:
    v = Wind(speed, from_deg, 0.0).vector_m_s
    np.testing.assert_allclose(v, expected_vector(speed, from_deg), atol=1e-9)
    # Winds from opposite directions blow opposite ways.
    np.testing.assert_allclose(Wind(speed, (from_deg + 180.0) % 360.0, 0.0).vector_m_s, -v, atol=1e-9)


def test_calm_is_no_wind_at_all() -> None:
    for spec in (WindSpec.parse("calm"), WindSpec.parse(" CALM "), WindSpec()):
        assert spec.mode == "calm"
        for seed in (None, 0, 1, 12345):
            w = spec.draw(seed)
            assert w == CALM and w.calm
            assert w.speed_m_s == 0.0 and w.gust_std_m_s == 0.0
            np.testing.assert_array_equal(w.vector_m_s, [0.0, 0.0])
    assert str(CALM) == "calm" and str(WindSpec.parse("calm")) == "calm"
    # A zero mean wind with gusts is not calm.
    gusty = WindSpec.parse("0@250G9").draw(0)
    assert not gusty.calm and gusty.gust_std_m_s == pytest.approx(3 * KNOT)
    np.testing.assert_array_equal(gusty.vector_m_s, [0.0, 0.0])


# --- parsing ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "speed", "from_deg", "gust"), [
    ("12@250", 12.0, 250.0, None),
    ("15@250G20", 15.0, 250.0, 20.0),
    (" 15 @ 250 g 20 ", 15.0, 250.0, 20.0),
    ("7.5@123.25G9.5", 7.5, 123.25, 9.5),
    ("0@0", 0.0, 0.0, None),
    ("12@250G12", 12.0, 250.0, 12.0),
    ("60@250G60", 60.0, 250.0, 60.0),
])
def test_a_fixed_wind_parses_to_its_numbers(text: str, speed: float, from_deg: float, gust: float | None) -> None:
    spec = WindSpec.parse(text)
    assert (spec.mode, spec.speed_kt, spec.from_deg, spec.gust_kt) == ("fixed", speed, from_deg, gust)
    w = spec.draw(3)
    assert w.speed_m_s == pytest.approx(speed * KNOT, rel=1e-12)
    assert w.from_deg == from_deg
    assert WindSpec.parse(str(spec)) == spec  # what it prints reads back the same


@pytest.mark.parametrize("text", [
    "abc", "", "   ", "10@", "@250", "10@250G", "10 250", "10@250G20G30", "10kt@250", "10@250x", "12@250,G18",
    "1e1@250", "nan@250", "inf@250", "10@nan", "-5@250", "10@-20", "10@250G-3", "fixed", "variable",
])
def test_a_malformed_wind_is_a_config_error_that_shows_the_format(text: str) -> None:
    with pytest.raises(ConfigError, match=r"--wind must be calm, random or SPEED_KT@DIR_DEG\[Ggust\]") as info:
        WindSpec.parse(text)
    assert repr(text) in str(info.value)  # it names what it was given
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(("text", "message"), [
    ("61@250", r"wind speed must be 0\.\.60 kt, got 61\.0"),
    ("100@250", r"wind speed must be 0\.\.60 kt"),
    ("12@300G5", r"gusts must be between the wind speed and 60 kt, got 5\.0"),
    ("12@300G11.9", r"gusts must be between the wind speed and 60 kt"),
    ("50@300G61", r"gusts must be between the wind speed and 60 kt, got 61\.0"),
])
def test_a_wind_out_of_range_is_a_config_error_that_says_which_bound(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        WindSpec.parse(text)


def test_the_constructor_validates_what_parse_cannot_reach() -> None:
    bad_specs: list[dict[str, Any]] = [
        {"mode": "gusty"}, {"mode": "fixed", "speed_kt": -1.0}, {"mode": "fixed", "speed_kt": math.nan},
        {"mode": "fixed", "speed_kt": MAX_WIND_KT + 0.1}, {"mode": "fixed", "from_deg": -0.1},
        {"mode": "fixed", "from_deg": 360.1}, {"mode": "fixed", "from_deg": math.nan},
        {"mode": "fixed", "speed_kt": 10.0, "gust_kt": math.nan},
    ]
    for spec_kwargs in bad_specs:
        with pytest.raises(ConfigError):
            WindSpec(**spec_kwargs)
    bad_winds: list[dict[str, float]] = [
        {"speed_m_s": -0.1}, {"gust_std_m_s": -0.1}, {"speed_m_s": math.inf}, {"from_deg": math.nan},
    ]
    for wind_kwargs in bad_winds:
        with pytest.raises(ConfigError):
            Wind(**wind_kwargs)


# --- the direction, modulo 360 ------------------------------------------------------------------------------


def test_a_wind_from_360_is_a_wind_from_north() -> None:
    """METARs write a north wind as 360: parse normalises it to 0, the same wind as 0."""
    for text in ("10@360", "10@360.0", "10@360G14"):
        spec = WindSpec.parse(text)
        assert spec.from_deg == 0.0
        np.testing.assert_allclose(spec.draw(0).vector_m_s, WindSpec.parse("10@0").draw(0).vector_m_s, atol=1e-12)
    assert WindSpec.parse("10@359.5").from_deg == 359.5


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 60), st.integers(0, 3600).map(lambda d: d / 10.0))
def test_parsed_directions_are_in_0_360_and_mean_the_same_wind(speed: int, from_deg: float) -> None:
    spec = WindSpec.parse(f"{speed}@{from_deg}")
    assert 0.0 <= spec.from_deg < 360.0
    assert spec.from_deg == pytest.approx(from_deg % 360.0)
    np.testing.assert_allclose(spec.draw(0).vector_m_s, expected_vector(speed * KNOT, from_deg), atol=1e-9)


@pytest.mark.parametrize("text", ["10@400", "10@720", "10@2500G15"])
def test_a_direction_beyond_360_is_rejected(text: str) -> None:
    with pytest.raises(ConfigError, match="0..360 degrees"):
        WindSpec.parse(text)


# --- the gust model of a fixed wind -------------------------------------------------------------------------


def test_a_fixed_wind_has_no_gusts_unless_asked_and_then_a_third_of_the_gust_margin() -> None:
    assert WindSpec.parse("15@250").draw(0).gust_std_m_s == 0.0
    assert WindSpec.parse("15@250G24").draw(0).gust_std_m_s == pytest.approx(3.0 * KNOT, rel=1e-12)
    assert WindSpec.parse("15@250G15").draw(0).gust_std_m_s == 0.0
    assert str(WindSpec.parse("15@250G24").draw(0)) == "15 kt from 250, gusts 3.0 kt rms"
    assert str(WindSpec.parse("15@250").draw(0)) == "15 kt from 250"


def _flown_winds(wind: Wind, seed: int, seconds: int) -> np.ndarray:
    """(seconds, 2) wind the product's kinematic aircraft flies in (``sim.inprocess.make_backend``), one sample a
    second in level flight: ground velocity minus air velocity, from its reported states."""
    backend = make_backend("kinematic", wind, seed)
    v, course = 36.0, 0.3
    alt = airfield.PATTERN_ALTITUDE_M_MSL
    start = AircraftState(0.0, 0.0, 0.0, alt, course, course, v, v, 0.0)
    backend.reset(start, Setpoint(v, alt, 2.54, float(airfield.course_to_bearing_deg(course))))
    out = np.empty((seconds, 2))
    for k in range(seconds):
        s = backend.step(1.0)
        v2d = float(horizontal_speed(s.airspeed_m_s, s.vs_m_s))
        out[k] = (s.groundspeed_m_s * math.cos(s.course_rad) - v2d * math.cos(s.heading_rad),
                  s.groundspeed_m_s * math.sin(s.course_rad) - v2d * math.sin(s.heading_rad))
    return out


def test_the_gusts_flown_have_the_standard_deviation_of_a_third_of_the_margin() -> None:
    """15@250G24: gusts of (24 - 15) / 3 = 3 kt rms per axis around the mean wind, as flown. The gusts are
    correlated (3 s), so 3000 one-second samples after a 30 s warm-up (the gusts start at 0) are worth about 1000
    independent ones: the sample std is within ~2.3 % (1 sigma) of the true one, the mean within ~0.05 sigma."""
    wind = WindSpec.parse("15@250G24").draw(0)
    sigma = (24.0 - 15.0) / 3.0 * KNOT
    samples = _flown_winds(wind, seed=11, seconds=3030)[30:]
    gusts = samples - expected_vector(15.0 * KNOT, 250.0)
    assert np.all(np.abs(gusts.mean(axis=0)) < 0.25 * sigma), gusts.mean(axis=0)
    std = gusts.std(axis=0)
    assert np.all(np.abs(std / sigma - 1.0) < 0.10), (std, sigma)
    assert abs(math.sqrt(np.mean(gusts**2)) / sigma - 1.0) < 0.07
    # No gusts: the aircraft flies in the mean wind exactly.
    steady = _flown_winds(WindSpec.parse("15@250").draw(0), seed=11, seconds=20)
    np.testing.assert_allclose(steady, np.broadcast_to(expected_vector(15.0 * KNOT, 250.0), steady.shape), atol=1e-9)


# --- random: seeded draws from the documented distribution --------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**63 - 1))
def test_random_is_the_same_for_a_seed_and_different_for_another(seed: int) -> None:
    one = WindSpec.parse("random").draw(seed)
    assert WindSpec.parse(" Random ").draw(seed) == one
    assert WindSpec("random").draw(seed) == one
    other = WindSpec.parse("random").draw(seed + 1 if seed < 2**63 - 1 else seed - 1)
    assert other.speed_m_s != one.speed_m_s and other.from_deg != one.from_deg


def test_random_without_a_seed_is_the_draw_of_seed_0() -> None:
    """As ``python -m sim`` documents: without --seed the wind draw is that of seed 0."""
    assert WindSpec.parse("random").draw(None) == WindSpec.parse("random").draw(0)


def test_a_fixed_wind_does_not_depend_on_the_seed() -> None:
    spec = WindSpec.parse("12@250G18")
    assert spec.draw(None) == spec.draw(0) == spec.draw(1) == spec.draw(987654321)


def test_random_draws_light_winds_uniformly_as_documented() -> None:
    """Mean speed uniform in [0, 10) kt, direction uniform in [0, 360) deg, gusts of 20 % of the mean speed per
    axis; over 4000 seeds (standard error of the mean speed 0.046 kt, of each direction cosine 0.011)."""
    n = 4000
    draws = [WindSpec.parse("random").draw(seed) for seed in range(n)]
    kt = np.array([w.speed_m_s for w in draws]) / KNOT
    deg = np.array([w.from_deg for w in draws])
    gust = np.array([w.gust_std_m_s for w in draws])
    assert RANDOM_MAX_KT == 10.0 and GUST_FRACTION == 0.2  # what the module docstring promises
    assert kt.min() >= 0.0 and kt.max() < 10.0
    assert kt.min() < 0.05 and kt.max() > 9.95  # the whole range is used
    assert abs(kt.mean() - 5.0) < 0.2 and abs(kt.std() - 10.0 / math.sqrt(12.0)) < 0.15
    counts = np.histogram(kt, bins=10, range=(0.0, 10.0))[0]
    assert np.all(np.abs(counts - n / 10) < 5 * math.sqrt(n / 10 * 0.9)), counts
    assert deg.min() >= 0.0 and deg.max() < 360.0
    counts = np.histogram(deg, bins=8, range=(0.0, 360.0))[0]
    assert np.all(np.abs(counts - n / 8) < 5 * math.sqrt(n / 8 * 7 / 8)), counts
    rad = np.radians(deg)
    assert abs(np.cos(rad).mean()) < 0.05 and abs(np.sin(rad).mean()) < 0.05
    np.testing.assert_allclose(gust, 0.2 * kt * KNOT, rtol=1e-12)
    # Speed and direction are drawn independently: light and strong winds come from everywhere.
    assert abs(np.corrcoef(kt, np.cos(rad))[0, 1]) < 0.08 and abs(np.corrcoef(kt, np.sin(rad))[0, 1]) < 0.08
    # And every drawn wind's vector follows the convention.
    for w in draws[:50]:
        np.testing.assert_allclose(w.vector_m_s, expected_vector(w.speed_m_s, w.from_deg), atol=1e-9)


# --- METAR and the runway in use -----------------------------------------------------------------------------


@pytest.mark.parametrize(("report", "expected"), [
    ("KBTP 151953Z 25012G18KT 10SM CLR 05/M03 A3012", WindSpec("fixed", 12.0, 250.0, 18.0)),
    ("METAR KBTP 151953Z 07008KT 10SM CLR 05/M03 A3012", WindSpec("fixed", 8.0, 70.0, None)),
    ("KBTP 151953Z 36010KT 10SM", WindSpec("fixed", 10.0, 0.0, None)),  # 360 is north
    ("KBTP 151953Z 00000KT 10SM CLR", WindSpec("calm")),
    ("KBTP 151953Z VRB03KT 10SM CLR", WindSpec("calm")),  # light and variable: flown as calm
])
def test_a_metar_gives_its_wind(report: str, expected: WindSpec) -> None:
    parsed = WindSpec.from_metar(report)
    assert parsed == expected
    assert parsed.reported  # a reported wind, which the planner is told


@pytest.mark.parametrize(("report", "message"), [
    ("KBTP 151953Z 10SM CLR", "has no wind group"),
    ("not a report at all", "has no wind group"),
    ("KBTP 151953Z VRB12KT 10SM", "variable wind of 12 kt has no direction"),
    ("KBTP 151953Z 25075KT 10SM", "beyond 60 kt"),
])
def test_a_metar_without_a_usable_wind_is_refused_in_one_sentence(report: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        WindSpec.from_metar(report)


def test_random_is_not_a_reported_wind() -> None:
    assert not WindSpec.parse("random").reported and WindSpec.parse("12@250").reported


@pytest.mark.parametrize("from_deg", [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0])
def test_the_runway_in_use_is_the_one_with_the_headwind(from_deg: float) -> None:
    spec = WindSpec("fixed", 10.0, from_deg)
    choice = runway_into(spec, spec.draw(0))
    heads = {r: components_kt(10.0, from_deg, r)[0] for r in airfield.RUNWAY_GOALS}
    other = "R08" if choice.runway == "R26" else "R26"
    assert heads[choice.runway] >= heads[other] or abs(heads["R08"] - heads["R26"]) < RUNWAY_TIE_KT
    assert choice.headwind_kt == pytest.approx(heads[choice.runway])
    # the angle to the runway heading decides: within 90 degrees of 072 is runway 08
    off = (from_deg - airfield.runway_heading_deg("R08") + 180.0) % 360.0 - 180.0
    if abs(abs(off) - 90.0) > 5.0:
        assert choice.runway == ("R08" if abs(off) < 90.0 else "R26")


def test_calm_and_a_pure_crosswind_take_the_calm_wind_runway_and_a_strong_crosswind_is_flagged() -> None:
    assert runway_into(WindSpec("calm"), CALM).runway == "R26"
    across = (airfield.runway_heading_deg("R08") + 90.0) % 360.0
    spec = WindSpec("fixed", 15.0, across, 20.0)
    choice = runway_into(spec, spec.draw(0))
    assert choice.runway == "R26" and "favours neither runway" in choice.reason
    assert choice.crosswind_kt == pytest.approx(20.0) and choice.beyond_crosswind_limit  # the gust's peak
    assert "beyond a C172's demonstrated 15 kt" in choice.reason


@given(st.floats(0.0, 40.0), st.floats(0.0, 360.0), st.floats(-3000.0, 3000.0), st.floats(-3000.0, 3000.0),
       st.floats(-math.pi, math.pi))
@settings(max_examples=50, deadline=None)
def test_a_library_told_the_wind_rolls_out_as_if_given_it(speed: float, from_deg: float, x: float, y: float,
                                                           chi: float) -> None:
    from planner.primitives import paper_library

    wind = Wind(speed, from_deg)
    lib = paper_library()
    told = lib.with_wind(wind.vector_m_s)
    state = np.array([x, y, 700.0, chi, 40.0, 0.0])
    expected = lib.rollout(state[None], wind.vector_m_s)
    np.testing.assert_allclose(told.rollout(state[None]), expected)
    np.testing.assert_allclose(told.rollout_each(state[None], np.array([7])), expected[:, 7])
    np.testing.assert_allclose(told.rollout_one(state, 7), expected[0, 7])
