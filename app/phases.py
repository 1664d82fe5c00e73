"""Getting an ArduPlane to a scenario's start and, after a landing goal, onto the runway, as its users do it.

Before the planner flies (``prepare``):

- a departure (start R08 / R26) begins on that runway's threshold, disarmed or armed on the ground: the vehicle is
  armed (MAV_CMD_COMPONENT_ARM_DISARM, repeated while its pre-arm checks still fail), takes off in AUTO with a
  mission of home and a NAV_TAKEOFF along the runway, is put in GUIDED once it is
  ``airfield.RUNWAY_START_HEIGHT_M`` above the field (the scenario's start condition), climbing on along the
  runway, and handed to the planner once that climb has settled (``climb-out``: at least CLIMB_OUT_SETTLE_S in
  GUIDED and climbing at CLIMB_OUT_MIN_VS_M_S or more). ArduPlane's take-off climbs at full throttle, 9-10 m/s
  with its default plane, twice the steepest climb it is asked for in GUIDED (TECS_CLMB_MAX), and its TECS
  answers the mode change by pitching down so far that it sinks for a second or two about 5 s later: that is
  ArduPlane's transition, not the planner's flight, and the climb-out rule would judge it as a level-off;
- an arrival (an outer start, e.g. SW) first takes off the same way from wherever the vehicle stands (if it is on
  the ground), then flies in GUIDED with MAV_CMD_DO_REPOSITION to a point REPOSITION_BEYOND_M beyond the start on
  its radial, at the start's altitude, and from there toward the field (MAV_CMD_GUIDED_CHANGE_HEADING) until it
  crosses the start radius: there the scenario begins.

A vehicle already in the air near the start (the project's simulators place it there) skips all this, as does
``--no-reposition``; one that cannot reposition (MAV_CMD_DO_REPOSITION unsupported: the project's simulators
started at another start) flies the scenario from where it is.

After the landing goal (``land``): a mission of an approach point LAND_APPROACH_M out on the extended centre line
at LAND_APPROACH_HEIGHT_M and a NAV_LAND LAND_AIM_PAST_THRESHOLD_M beyond the threshold, flown in AUTO: ArduPlane's
own landing, a circuit to that final. The phase ends when EXTENDED_SYS_STATE says ON_GROUND and the vehicle has
disarmed (ArduPlane disarms LAND_DISARMDELAY after touchdown; we ask at once), with result ``landed``.

Every phase is an event ``phase`` in the log (``detail.phase``: takeoff, climb-out, reposition, approach, landing,
landed),
with the vehicle's state throughout; every wait is bounded in vehicle time and in wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

from core import airfield
from core.errors import LinkError
from core.state import Setpoint, Telemetry
from core.units import FT_TO_M
from mav import plane
from mav.link import CommandResult, Link
from mav.mission import MISSION_ACCEPTED, NAV_LAND, NAV_TAKEOFF, NAV_WAYPOINT, MissionItem, relative_item
from planner.flight import EVENT_PHASE, EventRecord, FlightSink

#: The answer of a vehicle that has no DO_REPOSITION (the project's simulators).
UNSUPPORTED: Final = "UNSUPPORTED"

#: Take-off climbs to this height above the field (m) in AUTO before any hand-over.
TAKEOFF_HEIGHT_M: Final = 120.0
#: Take-off pitch (deg), NAV_TAKEOFF's param1.
TAKEOFF_PITCH_DEG: Final = 10.0
#: Climb-out (departures): GUIDED, the runway heading and a climb to CLIMB_OUT_HEIGHT_M above the field (above
#: the 700 ft a departure climbs straight out to, so the climb never levels off before the planner's first
#: primitive), for at least CLIMB_OUT_SETTLE_S (vehicle s) and until climbing at CLIMB_OUT_MIN_VS_M_S; at most
#: CLIMB_OUT_TIMEOUT_S.
CLIMB_OUT_HEIGHT_M: Final = 300.0
CLIMB_OUT_SETTLE_S: Final = 8.0
CLIMB_OUT_MIN_VS_M_S: Final = 1.0
CLIMB_OUT_TIMEOUT_S: Final = 30.0
#: An arrival repositions to a point this far beyond its start (m, on the start's radial from the field centre).
REPOSITION_BEYOND_M: Final = 1500.0
#: ... and counts as there within this distance (m): ArduPlane loiters about 80-110 m around a guided point.
REPOSITION_ARRIVED_M: Final = 300.0
#: The turn toward the field from there: MAV_CMD_GUIDED_CHANGE_HEADING's acceleration limit (m/s^2).
REPOSITION_TURN_ACCEL_M_S2: Final = 10.0
#: A vehicle within these of the start (m horizontally, m vertically), in the air, is already placed.
PLACED_DISTANCE_M: Final = 3000.0
PLACED_HEIGHT_M: Final = 60.0
#: Landing: the approach point and the aim point of NAV_LAND (m).
LAND_APPROACH_M: Final = 2500.0
LAND_APPROACH_HEIGHT_M: Final = 300.0 * FT_TO_M
LAND_AIM_PAST_THRESHOLD_M: Final = 300.0
#: A position farther than this from the field (m) is not a fix near it.
NEAR_FIELD_M: Final = 50_000.0
#: Limits of each phase in vehicle seconds.
ARM_TIMEOUT_S: Final = 90.0
TAKEOFF_TIMEOUT_S: Final = 180.0
LAND_TIMEOUT_S: Final = 1200.0
#: Wall seconds any phase may take at most, whatever the speed-up.
WALL_LIMIT_S: Final = 900.0

PLANE_AUTO: Final = plane.PlaneMode.AUTO.name
PLANE_GUIDED: Final = plane.PlaneMode.GUIDED.name

Say = Callable[[str], None]


class PhaseFailed(Exception):
    """A phase could not be flown (a refusal, a timeout); the message says which and why."""


@dataclass(frozen=True)
class PhaseOptions:
    """``reposition``: take off / fly to the start first; ``land``: hand a landing goal to ArduPlane's landing."""

    reposition: bool = True
    land: bool = True


class Phases:
    """The phases around one flight on ``link`` (see the module docstring): their events and the vehicle's
    telemetry go to ``sinks`` (the recorder, a ground station); ``say`` prints a line."""

    def __init__(self, link: Link, scenario: airfield.Scenario, sinks: Sequence[FlightSink], say: Say) -> None:
        self.link = link
        self.scenario = scenario
        self.sinks = list(sinks)
        self.say = say
        self._wall_deadline = math.inf

    # -- before the flight ----------------------------------------------------------------------------------

    def prepare(self) -> None:
        """Bring the vehicle to the scenario's start (nothing when it is already placed there)."""
        self._wall_deadline = time.monotonic() + WALL_LIMIT_S
        now = self._wait_for_fix()
        start = tuple(float(v) for v in airfield.start_state(self.scenario.start))
        departure = self.scenario.start in airfield.RUNWAY_STARTS
        if self._placed(now, start):  # the project's simulators: nothing to do, nothing to record
            return
        if departure:
            self._check_on_threshold(now)
            self._take_off(until_height_m=airfield.RUNWAY_START_HEIGHT_M)
            self._climb_out()
            return
        if not self._airborne(now):
            self._take_off(until_height_m=TAKEOFF_HEIGHT_M * 0.8)
        self._reposition(start)

    def _placed(self, now: Telemetry, start: Sequence[float]) -> bool:
        s = now.state
        return (self._airborne(now) and math.hypot(s.x_m - start[0], s.y_m - start[1]) <= PLACED_DISTANCE_M
                and abs(s.alt_m_msl - start[2]) <= PLACED_HEIGHT_M)

    @staticmethod
    def _airborne(now: Telemetry) -> bool:
        return now.armed and now.state.alt_m_msl - airfield.FIELD_ELEVATION_M > 10.0

    def _check_on_threshold(self, now: Telemetry) -> None:
        runway = self.scenario.start
        x0 = airfield.threshold_x_m(runway)
        s = now.state
        if self._airborne(now) or math.hypot(s.x_m - x0, s.y_m) > 150.0:
            raise PhaseFailed(
                f"a {runway} departure starts on the {runway} threshold, and the vehicle is "
                f"{math.hypot(s.x_m - x0, s.y_m):.0f} m from it at {s.alt_m_msl - airfield.FIELD_ELEVATION_M:.0f} m "
                "above the field: start it there (ArduPlane SITL: --home at the threshold) or place it yourself and "
                "fly with --no-reposition")

    def take_off(self, until_height_m: float) -> None:
        """Take off from where the vehicle stands (see ``_take_off``), on its own: e.g. to test what follows."""
        self._wall_deadline = time.monotonic() + WALL_LIMIT_S
        self._wait_for_fix()
        self._take_off(until_height_m)

    def _wait_for_fix(self) -> Telemetry:
        """The first state with a position near the field: a vehicle just started reports lat/lon 0 until its
        GPS and EKF settle."""
        return self._until(lambda t: math.hypot(t.state.x_m, t.state.y_m) < NEAR_FIELD_M, ARM_TIMEOUT_S,
                           f"the vehicle reported no position within {NEAR_FIELD_M / 1000:.0f} km of the field")

    def _take_off(self, until_height_m: float) -> None:
        """Arm, upload [home, NAV_TAKEOFF], AUTO; return once the vehicle is ``until_height_m`` above the field."""
        self._phase("takeoff", f"arming and taking off in AUTO to {TAKEOFF_HEIGHT_M:.0f} m")
        self._arm()
        here = self._state()
        home = relative_item(0, NAV_WAYPOINT, here.lat_deg, here.lon_deg, 0.0)
        takeoff = relative_item(1, NAV_TAKEOFF, 0.0, 0.0, TAKEOFF_HEIGHT_M, param1=TAKEOFF_PITCH_DEG)
        self._upload([home, takeoff])
        self._set_current(1)
        self._mode(PLANE_AUTO)
        self._until(lambda t: t.state.alt_m_msl - airfield.FIELD_ELEVATION_M >= until_height_m,
                    TAKEOFF_TIMEOUT_S, f"the take-off did not reach {until_height_m:.0f} m above the field")

    def _climb_out(self) -> None:
        """GUIDED along the runway, climbing to CLIMB_OUT_HEIGHT_M, until the climb has settled (module docstring)."""
        self._phase("climb-out", f"GUIDED along runway {self.scenario.start[1:]}, climbing, until the climb settles")
        self._mode(PLANE_GUIDED)
        here = self._state()
        heading = airfield.runway_heading_deg(self.scenario.start)
        # Only the altitude (rate 0: as fast as TECS allows) and the heading are sent: the airspeed stays the one
        # ArduPlane flies (AIRSPEED_CRUISE in GUIDED), and this setpoint's airspeed and climb rate are not sent.
        sp = Setpoint(airspeed_m_s=max(here.state.airspeed_m_s, 1.0),
                      alt_m_msl=airfield.FIELD_ELEVATION_M + CLIMB_OUT_HEIGHT_M, climb_rate_m_s=1.0,
                      heading_deg=heading)
        for result in self.link.update_setpoint(sp, (plane.ALTITUDE_COMMAND, plane.HEADING_COMMAND)):
            self._accepted(result, result.command)
        entered = here.sim_time_s
        self._until(lambda t: t.sim_time_s - entered >= CLIMB_OUT_SETTLE_S and t.state.vs_m_s >= CLIMB_OUT_MIN_VS_M_S,
                    CLIMB_OUT_TIMEOUT_S, f"the climb did not settle at {CLIMB_OUT_MIN_VS_M_S:g} m/s or more")

    def _reposition(self, start: Sequence[float]) -> None:
        """GUIDED to a point beyond the start at its altitude, then toward the field until the start radius."""
        cx, cy = airfield.FIELD_CENTER_XY_M
        radial = math.atan2(start[1] - cy, start[0] - cx)
        px = start[0] + REPOSITION_BEYOND_M * math.cos(radial)
        py = start[1] + REPOSITION_BEYOND_M * math.sin(radial)
        lat, lon, _ = airfield.runway_to_geodetic(px, py, start[2])
        self._mode(PLANE_GUIDED)
        target = self._vehicle()
        msg = plane.reposition_command(target, float(lat), float(lon), start[2] - airfield.FIELD_ELEVATION_M)
        result = self.link.command(msg)
        if result.result == UNSUPPORTED:  # the project's simulators: they are placed at their own start
            self._phase("placed", "the vehicle cannot reposition (MAV_CMD_DO_REPOSITION unsupported): flying "
                        "from where it is")
            return
        self._accepted(result, "MAV_CMD_DO_REPOSITION")
        self._phase("reposition", f"flying to {REPOSITION_BEYOND_M:.0f} m beyond the {self.scenario.start} start")
        here = self._state().state
        distance = math.hypot(here.x_m - px, here.y_m - py)
        self._until(lambda t: math.hypot(t.state.x_m - px, t.state.y_m - py) <= REPOSITION_ARRIVED_M
                    and abs(t.state.alt_m_msl - start[2]) <= PLACED_HEIGHT_M,
                    distance / 10.0 + 300.0, "the vehicle did not reach the point before the start")
        self._phase("approach", f"turning toward the field to cross the {self.scenario.start} start")
        bearing = float(airfield.course_to_bearing_deg(start[3]))
        heading = plane.heading_command(target, bearing, REPOSITION_TURN_ACCEL_M_S2)
        self._accepted(self.link.command(heading), "MAV_CMD_GUIDED_CHANGE_HEADING")
        radius = math.hypot(start[0] - cx, start[1] - cy)
        self._until(lambda t: math.hypot(t.state.x_m - cx, t.state.y_m - cy) <= radius,
                    (REPOSITION_BEYOND_M + 2 * REPOSITION_ARRIVED_M) / 10.0 + 120.0,
                    "the vehicle did not cross the start radius")

    # -- after the flight -----------------------------------------------------------------------------------

    def land(self) -> None:
        """ArduPlane's landing on the goal runway, to touchdown and disarm (see the module docstring)."""
        self._wall_deadline = time.monotonic() + WALL_LIMIT_S
        runway = self.scenario.goal
        sign = 1.0 if runway == "R08" else -1.0  # the landing direction along +x
        x_threshold = airfield.threshold_x_m(runway)
        ax, aim_x = x_threshold - sign * LAND_APPROACH_M, x_threshold + sign * LAND_AIM_PAST_THRESHOLD_M
        field = airfield.FIELD_ELEVATION_M
        a_lat, a_lon, _ = airfield.runway_to_geodetic(ax, 0.0, field + LAND_APPROACH_HEIGHT_M)
        l_lat, l_lon, _ = airfield.runway_to_geodetic(aim_x, 0.0, field)
        here = self._state()
        self._phase("landing", f"handing over to ArduPlane's landing on {runway} (AUTO, NAV_LAND)")
        self.link.request_message_rate(plane.EXTENDED_SYS_STATE_ID, 2.0)
        items = [relative_item(0, NAV_WAYPOINT, here.lat_deg, here.lon_deg, 0.0),
                 relative_item(1, NAV_WAYPOINT, float(a_lat), float(a_lon), LAND_APPROACH_HEIGHT_M),
                 relative_item(2, NAV_LAND, float(l_lat), float(l_lon), 0.0)]
        self._upload(items)
        self._set_current(1)
        self._mode(PLANE_AUTO)
        self._until(lambda t: self.link.landed_state() == plane.LANDED_ON_GROUND, LAND_TIMEOUT_S,
                    "the vehicle did not touch down")
        # ArduPlane disarms by itself LAND_DISARMDELAY later if it refuses now
        self.link.command(plane.arm_command(self._vehicle(), arm=False))
        self._until(lambda t: not t.armed, 60.0, "the vehicle did not disarm after touchdown")
        s = self._state().state
        along = sign * (s.x_m - x_threshold)
        self._phase("landed", f"on the ground {along:.0f} m {'past' if along >= 0 else 'short of'} the {runway} "
                    f"threshold, {abs(s.y_m):.0f} m off the centre line, disarmed",
                    {"x_m": s.x_m, "y_m": s.y_m, "past_threshold_m": along})

    # -- pieces ---------------------------------------------------------------------------------------------

    def _phase(self, name: str, message: str, detail: dict[str, object] | None = None) -> None:
        self.say(f"  {name}: {message}")
        record = EventRecord(self._state().sim_time_s, EVENT_PHASE, message, {"phase": name, **(detail or {})})
        for sink in self.sinks:
            sink.on_event(record)

    def _vehicle(self) -> tuple[int, int]:
        ids = self.link.vehicle
        if ids is None:
            raise LinkError("no vehicle heard yet")
        return ids

    def _state(self) -> Telemetry:
        state = self.link.latest()
        return state if state is not None else self.link.wait_state(timeout_s=5.0)

    def _until(self, done: Callable[[Telemetry], bool], limit_s: float, failure: str) -> Telemetry:
        """Wait (taking in telemetry) until ``done(latest)``; PhaseFailed after ``limit_s`` of vehicle time."""
        first = self._state()
        while True:
            latest = self.link.wait_state(min_sim_time_s=self._state().sim_time_s + 0.05, timeout_s=5.0)
            for sample in self.link.drain_states():
                if math.hypot(sample.state.x_m, sample.state.y_m) < NEAR_FIELD_M:  # not the no-fix zeros
                    for sink in self.sinks:
                        sink.on_state(sample)
            if done(latest):
                return latest
            if latest.sim_time_s - first.sim_time_s > limit_s or time.monotonic() > self._wall_deadline:
                raise PhaseFailed(f"{failure} within {limit_s:.0f} s")

    def _arm(self) -> None:
        """ARM until accepted (ArduPlane refuses while its pre-arm checks run, about 20 s after boot)."""
        if self._state().armed:
            return
        first = self._state().sim_time_s
        last = ""
        while True:
            result = self.link.command(plane.arm_command(self._vehicle(), arm=True))
            if result.ok:
                break
            last = result.result
            now = self.link.wait_state(min_sim_time_s=self._state().sim_time_s + 1.0, timeout_s=5.0)
            if now.sim_time_s - first > ARM_TIMEOUT_S or time.monotonic() > self._wall_deadline:
                raise PhaseFailed(f"the vehicle refused to arm for {ARM_TIMEOUT_S:.0f} s (last answer {last})")
        self._until(lambda t: t.armed, 10.0, "the vehicle did not report itself armed")

    def _upload(self, items: list[MissionItem]) -> None:
        result = self.link.upload_mission(items)
        if result != MISSION_ACCEPTED:
            raise PhaseFailed(f"the vehicle refused the mission (MAV_MISSION_RESULT {result})")

    def _set_current(self, seq: int) -> None:
        self.link.command(plane.set_mission_current_command(self._vehicle(), seq))

    def _mode(self, name: str) -> None:
        result = self.link.set_mode(name)
        if not result.ok:
            raise PhaseFailed(f"the vehicle refused mode {name} ({result.result})")

    @staticmethod
    def _accepted(result: CommandResult, what: str) -> None:
        if not result.ok:
            raise PhaseFailed(f"the vehicle answered {result.result} to {what}")
