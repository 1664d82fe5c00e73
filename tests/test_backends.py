"""One conformance test for every AircraftBackend (kinematic and JSBSim), plus the kinematic autopilot's own."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from core import kinematic
from core.airfield import (
    FIELD_ELEVATION_M,
    MIN_TARGET_HEIGHT_M,
    PATTERN_ALTITUDE_M_MSL,
    bearing_deg_to_course,
    course_to_bearing_deg,
)
from core.angles import wrap_pi
from core.errors import SimulationError
from core.state import AircraftState, Setpoint
from core.units import KT_TO_M_S
from mav.plane import ALTITUDE_LEAD_M, tracking_altitude, with_altitude_lead
from planner.primitives import paper_library, primitive_setpoint
from sim.autopilot import AutopilotLimits, bank_command, vs_command
from sim.backend import AircraftBackend
from sim.jsbsim_backend import JSBSimBackend
from sim.kinematic_backend import KinematicBackend

BackendFactory = Callable[..., AircraftBackend]
BACKENDS: dict[str, BackendFactory] = {"kinematic": KinematicBackend, "jsbsim": JSBSimBackend}

V70 = 70.0 * KT_TO_M_S
V90 = 90.0 * KT_TO_M_S
WIND = (4.0, -3.0)


def level_start(v: float = V90, course: float = 0.4, vs: float = 0.0) -> AircraftState:
    return AircraftState(
        time_s=0.0,
        x_m=-1500.0,
        y_m=800.0,
        alt_m_msl=PATTERN_ALTITUDE_M_MSL,
        course_rad=course,
        heading_rad=course,
        airspeed_m_s=v,
        groundspeed_m_s=v,
        vs_m_s=vs,
    )


def hold(s: AircraftState) -> Setpoint:
    """Keep doing what ``s`` does: its airspeed, altitude and heading."""
    return Setpoint(s.airspeed_m_s, s.alt_m_msl, 2.54, float(course_to_bearing_deg(s.heading_rad)))


def heading_error_deg(s: AircraftState, bearing_deg: float) -> float:
    return math.degrees(wrap_pi(s.heading_rad - float(bearing_deg_to_course(bearing_deg))))


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_backend_conformance(name: str) -> None:
    make = BACKENDS[name]
    backend = make()
    with pytest.raises(SimulationError):
        backend.step(1.0)  # not reset yet
    with pytest.raises(SimulationError):
        _ = backend.state

    # reset returns the initial state.
    init = level_start()
    s0 = backend.reset(init, hold(init))
    assert isinstance(backend, AircraftBackend)  # (after reset: the protocol check reads ``state``)
    assert s0.time_s == 0.0
    assert backend.state == s0
    assert math.hypot(s0.x_m - init.x_m, s0.y_m - init.y_m) < 0.01
    assert s0.alt_m_msl == pytest.approx(init.alt_m_msl, abs=0.01)
    assert abs(wrap_pi(s0.heading_rad - init.heading_rad)) < 1e-3
    assert abs(wrap_pi(s0.course_rad - init.course_rad)) < 1e-3
    assert s0.airspeed_m_s == pytest.approx(init.airspeed_m_s, abs=0.05)
    assert s0.groundspeed_m_s == pytest.approx(init.airspeed_m_s, abs=0.05)
    assert abs(s0.vs_m_s) < 0.05
    assert abs(s0.roll_rad) < math.radians(1.0)
    assert 0.0 < s0.throttle <= 1.0

    # Time advances by what is asked (JSBSim in whole 1/120 s frames).
    s = backend.step(0.25)
    assert s.time_s == pytest.approx(0.25, abs=1.0 / 120.0)
    s = backend.step(0.75)
    assert s.time_s == pytest.approx(1.0, abs=1.0 / 120.0)

    # Straight and level holds altitude and heading, and flies along the heading at the airspeed.
    s = backend.step(29.0)
    assert s.time_s == pytest.approx(30.0, abs=1.0 / 120.0)
    assert abs(s.alt_m_msl - init.alt_m_msl) < 3.0
    assert abs(math.degrees(wrap_pi(s.heading_rad - init.heading_rad))) < 1.0
    assert abs(s.airspeed_m_s - init.airspeed_m_s) < 0.5
    along = (s.x_m - init.x_m) * math.cos(init.heading_rad) + (s.y_m - init.y_m) * math.sin(init.heading_rad)
    across = -(s.x_m - init.x_m) * math.sin(init.heading_rad) + (s.y_m - init.y_m) * math.cos(init.heading_rad)
    assert along == pytest.approx(init.airspeed_m_s * 30.0, rel=0.02)
    assert abs(across) < 30.0

    # Setpoint changes are followed: slower, higher, 60 degrees to the right.
    target = Setpoint(V70, init.alt_m_msl + 40.0, 2.54, float(course_to_bearing_deg(init.heading_rad)) + 60.0)
    backend.command(target)
    s = backend.step(45.0)
    assert abs(s.airspeed_m_s - V70) < 1.0
    assert abs(s.alt_m_msl - target.alt_m_msl) < 3.0
    assert abs(heading_error_deg(s, target.heading_deg)) < 2.0
    assert abs(s.roll_rad) < math.radians(3.0)

    # Non-positive or non-finite time steps are refused.
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError):
            backend.step(bad)

    # A wind moves the aircraft over the ground: course and groundspeed come from the ground velocity.
    windy = make(wind_m_s=WIND)
    s0 = windy.reset(init, hold(init))
    air = np.array([math.cos(init.heading_rad), math.sin(init.heading_rad)]) * init.airspeed_m_s
    ground = air + np.asarray(WIND)
    assert s0.airspeed_m_s == pytest.approx(init.airspeed_m_s, abs=0.05)
    assert s0.groundspeed_m_s == pytest.approx(float(np.hypot(*ground)), abs=0.05)
    assert s0.course_rad == pytest.approx(math.atan2(ground[1], ground[0]), abs=1e-3)
    s = windy.step(20.0)
    expected = np.array([init.x_m, init.y_m]) + ground * 20.0
    assert float(np.hypot(s.x_m - expected[0], s.y_m - expected[1])) < 10.0
    assert abs(math.degrees(wrap_pi(s.heading_rad - init.heading_rad))) < 1.0


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_backend_reset_starts_over(name: str) -> None:
    backend = BACKENDS[name]()
    init = level_start(V70, course=-2.0)
    backend.reset(init, hold(init))
    backend.step(10.0)
    again = backend.reset(init, hold(init))
    assert again.time_s == 0.0
    assert math.hypot(again.x_m - init.x_m, again.y_m - init.y_m) < 0.01


# --- the shared guidance laws --------------------------------------------------------------------------------


def test_bank_command_turns_the_shortest_way_within_the_limit() -> None:
    lim = AutopilotLimits()
    v = V90
    # Target 10 deg counter-clockwise: a left turn, i.e. a negative (left-wing-down) bank.
    assert bank_command(math.radians(10.0), 2.0, v, lim) < 0
    assert bank_command(math.radians(-10.0), 2.0, v, lim) > 0
    assert bank_command(0.0, 2.0, v, lim) == 0.0
    # The rate away from the target is max_centripetal / v: bank = atan(a / g).
    assert abs(bank_command(math.radians(120.0), 2.0, v, lim)) == pytest.approx(math.atan(2.0 / 9.81))
    # Never beyond the bank limit, whatever the centripetal acceleration.
    assert abs(bank_command(math.radians(170.0), 50.0, v, lim)) == pytest.approx(lim.max_bank_rad)


def test_vs_command_captures_the_altitude() -> None:
    lim = AutopilotLimits()
    assert vs_command(500.0, 2.54, lim) == pytest.approx(2.54)
    assert vs_command(-500.0, 2.54, lim) == pytest.approx(-2.54)
    assert vs_command(0.0, 2.54, lim) == 0.0
    assert 0 < vs_command(1.0, 2.54, lim) < 1.0


def test_primitive_setpoint_follows_the_formula() -> None:
    s = level_start(V70, course=0.3)
    sp = primitive_setpoint(s, V90, 2.54, math.radians(90.0))
    assert sp.airspeed_m_s == V90
    assert sp.alt_m_msl == pytest.approx(s.alt_m_msl + 2.54 * 20.0)
    assert sp.climb_rate_m_s == pytest.approx(2.54)
    assert heading_error_deg(s, sp.heading_deg) == pytest.approx(-90.0)  # target is 90 deg to the left
    v2d = math.sqrt(V90**2 - 2.54**2)
    assert sp.max_centripetal_m_s2 == pytest.approx(v2d * math.radians(90.0) / 20.0)
    level = primitive_setpoint(s, V70, 0.0, 0.0)
    assert level.alt_m_msl == s.alt_m_msl and level.climb_rate_m_s == pytest.approx(2.54)


@pytest.mark.parametrize("height_m", [10.0, 30.0, 60.0, 200.0])
def test_no_descent_is_commanded_below_the_safe_height(height_m: float) -> None:
    s = dataclasses.replace(level_start(V70), alt_m_msl=FIELD_ELEVATION_M + height_m)
    floor = FIELD_ELEVATION_M + MIN_TARGET_HEIGHT_M
    down = primitive_setpoint(s, V70, -2.54, 0.0)
    # a descent ends at the safe height, or at once when already below it; a climb is untouched
    assert down.alt_m_msl == pytest.approx(max(s.alt_m_msl - 2.54 * 20.0, min(floor, s.alt_m_msl)))
    assert down.alt_m_msl >= min(floor, s.alt_m_msl)
    assert primitive_setpoint(s, V70, 2.54, 0.0).alt_m_msl == pytest.approx(s.alt_m_msl + 2.54 * 20.0)


# --- the kinematic backend's autopilot ---------------------------------------------------------------------------


@pytest.mark.parametrize("change_deg", [90.0, -90.0, 45.0])
@pytest.mark.parametrize("v", [V70, V90])
def test_kinematic_heading_change_takes_twenty_seconds(v: float, change_deg: float) -> None:
    backend = KinematicBackend()
    init = level_start(v, course=2.5)
    backend.reset(init, hold(init))
    sp = primitive_setpoint(init, v, 0.0, math.radians(change_deg))
    backend.command(sp)
    dt = 0.05
    done_at = None
    worst_past = 0.0
    prev_roll = 0.0
    for k in range(int(30.0 / dt)):
        s = backend.step(dt)
        err = heading_error_deg(s, sp.heading_deg)
        assert abs(s.roll_rad) <= math.radians(30.0) + 1e-9
        assert abs(s.roll_rad - prev_roll) <= math.radians(15.0) * dt + 1e-9
        prev_roll = s.roll_rad
        if done_at is None and abs(err) < 1.0:
            done_at = (k + 1) * dt
        if done_at is not None:
            # Past the target in the direction of the turn = overshoot.
            worst_past = max(worst_past, math.copysign(1.0, change_deg) * err)
    assert done_at is not None and 18.0 <= done_at <= 22.0
    assert worst_past < 0.5


def test_kinematic_altitude_capture_does_not_overshoot() -> None:
    backend = KinematicBackend()
    init = level_start(V70)
    target = init.alt_m_msl + 60.0
    backend.reset(init, Setpoint(V70, target, 2.54, float(course_to_bearing_deg(init.heading_rad))))
    highest = -math.inf
    vs_seen = []
    for _ in range(600):
        s = backend.step(0.1)
        highest = max(highest, s.alt_m_msl)
        vs_seen.append(s.vs_m_s)
    assert max(vs_seen) == pytest.approx(2.54, abs=1e-6)
    assert highest - target < 1.0
    assert abs(s.alt_m_msl - target) < 0.5


def test_kinematic_airspeed_is_rate_limited() -> None:
    backend = KinematicBackend()
    init = level_start(V70)
    backend.reset(init, hold(init).replace(airspeed_m_s=V90))
    s = backend.step(5.0)
    assert s.airspeed_m_s == pytest.approx(V70 + 5.0 * 1.0, abs=1e-6)
    s = backend.step(10.0)
    assert s.airspeed_m_s == pytest.approx(V90)


def test_kinematic_steady_flight_is_the_model_itself() -> None:
    """With nothing to change, the backend's trajectory is core.kinematic.propagate's, sample for sample."""
    backend = KinematicBackend(wind_m_s=WIND)
    init = level_start(V70, course=1.0)
    backend.reset(init, hold(init))
    x0 = np.array([init.x_m, init.y_m, init.alt_m_msl, init.heading_rad, V70, 0.0])
    expected = kinematic.propagate(x0, np.array([V70, 0.0, 0.0]), 10, 1.0, np.asarray(WIND))
    for k in range(10):
        s = backend.step(1.0)
        assert (s.x_m, s.y_m, s.alt_m_msl) == pytest.approx(tuple(expected[k, :3]), abs=1e-6)


def test_kinematic_primitive_matches_the_library() -> None:
    """A straight climbing primitive flown from its own start conditions lands where the library says."""
    lib = paper_library()
    a = lib.index("90kt/+500fpm/S0")
    init = level_start(V90, course=0.7, vs=2.54)
    backend = KinematicBackend()
    backend.reset(init, primitive_setpoint(init, V90, 2.54, 0.0))
    end = backend.step(20.0)
    x0 = np.array([init.x_m, init.y_m, init.alt_m_msl, init.heading_rad, V90, 2.54])
    predicted = lib.rollout_one(x0, a)[-1]
    assert math.hypot(end.x_m - predicted[0], end.y_m - predicted[1]) < 1.0
    # The altitude capture eases off the last few metres before the target.
    assert abs(end.alt_m_msl - predicted[2]) < 5.0


def test_kinematic_gusts_are_seeded_and_off_by_default() -> None:
    init = level_start(V70)

    def fly(**kwargs: float | int) -> tuple[float, float]:
        backend = KinematicBackend(**kwargs)  # type: ignore[arg-type]
        backend.reset(init, hold(init))
        s = backend.step(30.0)
        return s.x_m, s.y_m

    calm = fly()
    assert calm == fly()
    gusty = fly(gust_std_m_s=2.0, seed=7)
    assert gusty == fly(gust_std_m_s=2.0, seed=7)
    assert gusty != fly(gust_std_m_s=2.0, seed=8)
    assert 0.5 < math.hypot(gusty[0] - calm[0], gusty[1] - calm[1]) < 200.0


def test_kinematic_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError):
        KinematicBackend(wind_m_s=(math.nan, 0.0))
    with pytest.raises(ValueError):
        KinematicBackend(gust_std_m_s=-1.0)
    with pytest.raises(ValueError):
        KinematicBackend(substep_s=0.0)
    with pytest.raises(ValueError):
        KinematicBackend().reset(level_start().replace(airspeed_m_s=0.0), hold(level_start()))


def test_a_tracking_renewal_paces_a_descent_leads_a_climb_and_leaves_a_level_hold_alone() -> None:
    at = primitive_setpoint(level_start(V70), V70, 0.0, 0.0)
    start = at.alt_m_msl
    # a level primitive: the path's altitude as it is, whichever side of it the aircraft has drifted to
    for here in (start - 2.0, start + 2.0):
        assert tracking_altitude(at, start, start, here, start) == at
    # a descent, its target 5 s ahead 20 m down: no further than the path at the next renewal (12 m down), no
    # lead; and never above the aircraft (it sank faster than its path: it levels off, no climb back)
    down = at.replace(alt_m_msl=start - 20.0)
    assert tracking_altitude(down, start, start - 50.8, start - 10.0, start - 12.0).alt_m_msl == start - 12.0
    assert tracking_altitude(down, start, start - 50.8, start - 13.0, start - 12.0).alt_m_msl == start - 13.0
    assert tracking_altitude(down, start, start - 50.8, start - 25.0, start - 12.0).alt_m_msl == start - 25.0
    assert tracking_altitude(down.replace(alt_m_msl=start - 8.0), start, start - 50.8, start - 5.0,
                             start - 7.0).alt_m_msl == start - 7.0
    # nor below the safe height, where an aircraft that sank below it is sent back up
    floor = FIELD_ELEVATION_M + MIN_TARGET_HEIGHT_M
    to_floor = at.replace(alt_m_msl=floor)
    assert tracking_altitude(to_floor, floor + 50.8, floor, floor - 5.0, floor - 8.0).alt_m_msl == floor
    # a climb: never below the aircraft, the lead beyond
    up = at.replace(alt_m_msl=start + 20.0)
    assert tracking_altitude(up, start, start + 50.8, start + 10.0, start + 12.0).alt_m_msl == pytest.approx(
        start + 20.0 + ALTITUDE_LEAD_M)
    assert tracking_altitude(up, start, start + 50.8, start + 25.0, start + 12.0).alt_m_msl == pytest.approx(
        start + 25.0)


def test_a_climb_or_descent_is_commanded_a_little_beyond_its_end() -> None:
    sp = primitive_setpoint(level_start(V70), V70, 2.54, 0.0)
    here = level_start(V70).alt_m_msl
    assert with_altitude_lead(sp, here).alt_m_msl == pytest.approx(sp.alt_m_msl + ALTITUDE_LEAD_M)
    down = primitive_setpoint(level_start(V70), V70, -2.54, 0.0)
    assert with_altitude_lead(down, here).alt_m_msl == pytest.approx(down.alt_m_msl - ALTITUDE_LEAD_M)
    level = primitive_setpoint(level_start(V70), V70, 0.0, 0.0)
    assert with_altitude_lead(level, here) == level
    # never below the safe height: a descent to it stays there
    floor = FIELD_ELEVATION_M + MIN_TARGET_HEIGHT_M
    low = dataclasses.replace(level_start(V70), alt_m_msl=floor + 20.0)
    to_floor = primitive_setpoint(low, V70, -2.54, 0.0)
    assert to_floor.alt_m_msl == pytest.approx(floor)
    assert with_altitude_lead(to_floor, low.alt_m_msl).alt_m_msl == pytest.approx(floor)
