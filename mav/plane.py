"""What ArduPlane means on the wire, written once for every side: the vehicle endpoint (``mav.endpoint``), the
planner's link (``mav.link``) and the ground-station bridge and replay (``mav.station``, ``app.gcs``).

- Modes: ``PlaneMode`` (HEARTBEAT.custom_mode numbers and the names ArduPlane and ground stations use),
  ``base_mode_for`` (HEARTBEAT.base_mode as ArduPlane sets it), ``vehicle_heartbeat`` / ``gcs_heartbeat``, and
  ``requested_mode`` (the mode a SET_MODE or MAV_CMD_DO_SET_MODE asks for).
- Telemetry: ``telemetry_message`` encodes one stream (SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, ATTITUDE,
  VFR_HUD) from a ``core.state.Telemetry`` with every field clamped to its wire range; ``StateDecoder`` assembles
  ``Telemetry`` from a vehicle's GLOBAL_POSITION_INT, VFR_HUD, ATTITUDE and HEARTBEAT.
- Setpoints: ``setpoint_commands`` are the three GUIDED commands (MAV_CMD_GUIDED_CHANGE_SPEED / _ALTITUDE /
  _HEADING as COMMAND_INT) that fly a ``core.state.Setpoint``; ``Command`` brings a received COMMAND_LONG or
  COMMAND_INT to one shape.
- Traffic: ``adsb_vehicle`` encodes another aircraft (``core.traffic.TrafficState``) as ADSB_VEHICLE, as an
  ArduPilot with an ADS-B receiver forwards it; ``traffic_from_adsb`` decodes one (None for a report without a
  valid position and altitude, or with values no aircraft has).
- Reboot: ``reboot_command`` (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, param1 1) and ``reboot_forced`` (ArduPilot's rule
  for rebooting while armed: param6 must carry ``FORCE_REBOOT_MAGIC``).

Units: SI and the runway frame inside (``core``); degE7, mm, cm/s, centidegrees and degrees true only here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.angles import wrap_bearing, wrap_pi
from core.errors import ConfigError
from core.state import AircraftState, Setpoint, Telemetry
from core.traffic import TrafficState
from mav.messages import MAVMessage, clamp_int, finite


class PlaneMode(IntEnum):
    """ArduPlane's flight modes (HEARTBEAT.custom_mode), named as ArduPlane and ground stations spell them."""

    MANUAL = 0
    CIRCLE = 1
    STABILIZE = 2
    TRAINING = 3
    ACRO = 4
    FBWA = 5
    FBWB = 6
    CRUISE = 7
    AUTOTUNE = 8
    AUTO = 10
    RTL = 11
    LOITER = 12
    TAKEOFF = 13
    AVOID_ADSB = 14
    GUIDED = 15
    INITIALISING = 16
    QSTABILIZE = 17
    QHOVER = 18
    QLOITER = 19
    QLAND = 20
    QRTL = 21
    QAUTOTUNE = 22
    QACRO = 23
    THERMAL = 24
    LOITERALTQLAND = 25
    AUTOLAND = 26


def mode_name(custom_mode: int) -> str:
    """ArduPlane mode name of a HEARTBEAT custom_mode ("MODE_<n>" for numbers ArduPlane does not define)."""
    try:
        return PlaneMode(int(custom_mode)).name
    except ValueError:
        return f"MODE_{int(custom_mode)}"


def mode_number(name: str) -> int:
    """ArduPlane mode number of ``name`` (case-insensitive; "MODE_<n>" gives n); ConfigError naming the valid
    modes otherwise."""
    text = str(name).strip().upper()
    if text in PlaneMode.__members__:
        return int(PlaneMode[text])
    if text.startswith("MODE_") and text[5:].isdigit():
        return int(text[5:])
    raise ConfigError(f"unknown ArduPlane mode {name!r}; known modes: {', '.join(PlaneMode.__members__)}")


#: Modes in which ArduPlane reports the GUIDED flag (it navigates by itself).
_GUIDED_LIKE: Final = frozenset({PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER, PlaneMode.TAKEOFF,
                                 PlaneMode.GUIDED, PlaneMode.CIRCLE, PlaneMode.AVOID_ADSB, PlaneMode.QRTL})
_MANUAL_LIKE: Final = frozenset({PlaneMode.MANUAL, PlaneMode.TRAINING, PlaneMode.ACRO})


def base_mode_for(mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode as ArduPlane sets it (no stick mixing): custom-mode flag, mode bits, armed bit."""
    bits = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode in _MANUAL_LIKE:
        bits |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    elif mode in _GUIDED_LIKE:
        bits |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    else:
        bits |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        bits |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return bits


def vehicle_heartbeat(mode: int, armed: bool) -> MAVMessage:
    """An ArduPlane's HEARTBEAT: fixed wing, ArduPilot, the mode as custom_mode, active."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             base_mode_for(mode, armed), int(mode), mavlink.MAV_STATE_ACTIVE, 3)


def gcs_heartbeat() -> MAVMessage:
    """A ground station's (or companion's) HEARTBEAT: MAV_TYPE_GCS, no autopilot."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def is_vehicle_heartbeat(msg: MAVMessage) -> bool:
    """A HEARTBEAT from an autopilot (not from a ground station, an onboard computer or another GCS-like peer)."""
    return bool(msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS
                and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID)


def requested_mode(msg: MAVMessage, system_id: int) -> tuple[float, float] | None:
    """(base_mode, custom_mode) that a SET_MODE, or a COMMAND_LONG / COMMAND_INT MAV_CMD_DO_SET_MODE (p1, p2),
    addressed to ``system_id`` (or to all, for commands) asks for; None for any other message. The values are
    as received (not validated): see ``custom_mode_of``."""
    kind = msg.get_type()
    if kind == "SET_MODE":
        return (float(msg.base_mode), float(msg.custom_mode)) if msg.target_system == system_id else None
    if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
        return (float(msg.param1), float(msg.param2)) if msg.target_system in (0, system_id) else None
    return None


def custom_mode_of(base_mode: float, custom_mode: float) -> int | None:
    """The ArduPlane mode number of a mode request, or None when it is not a valid custom-mode request (non-finite
    values, base_mode outside 0..255 or without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, a fractional mode)."""
    if not finite(base_mode, custom_mode) or not 0 <= base_mode <= 255 or custom_mode != int(custom_mode):
        return None
    if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    return int(custom_mode)


# --- telemetry -----------------------------------------------------------------------------------------------

#: The telemetry an ArduPlane streams and that ``telemetry_message`` encodes, by name and message id.
STREAM_IDS: Final = {
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD,
}
STREAM_BY_ID: Final = {v: k for k, v in STREAM_IDS.items()}
#: REQUEST_DATA_STREAM groups, as ArduPilot assigns these messages to them.
DATA_STREAMS: Final = {
    mavlink.MAV_DATA_STREAM_ALL: tuple(STREAM_IDS),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
}
#: The telemetry a ``Telemetry`` sample is assembled from (``mav.link.Link.request_streams`` sets their rates).
STATE_MESSAGES: Final = ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD")
SENSORS: Final = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
CAPABILITIES: Final = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
#: Reported as AUTOPILOT_VERSION.flight_sw_version: 4.5.0, official (ArduPilot's encoding).
FLIGHT_SW_VERSION: Final = (4 << 24) | (5 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
#: SET_MODE is acknowledged with its message id as the command, as ArduPilot does.
SET_MODE_ACK_COMMAND: Final = mavlink.MAVLINK_MSG_ID_SET_MODE
#: GPS_RAW_INT accuracy fields (cm): horizontal and vertical dilution as a small aircraft's GPS reports them.
GPS_EPH_CM: Final = 100
GPS_EPV_CM: Final = 150
GPS_SATELLITES: Final = 12
_INT32: Final = (-(2**31), 2**31 - 1)
_INT16: Final = (-32768, 32767)
_UNKNOWN_HDG: Final = 65535  # GLOBAL_POSITION_INT.hdg when the heading is not known
_MIN_GROUNDSPEED_FOR_COURSE_M_S: Final = 0.5


def deg_e7(deg: float, limit_deg: float = 180.0) -> int:
    """Degrees as MAVLink's degE7 integer, clamped to +-``limit_deg``."""
    return clamp_int(deg * 1e7, -int(limit_deg * 1e7), int(limit_deg * 1e7))


def time_boot_ms(time_s: float) -> int:
    """A vehicle clock (s) as MAVLink's time_boot_ms (uint32)."""
    return clamp_int(time_s * 1000.0, 0, 0xFFFFFFFF)


def telemetry_message(name: str, telemetry: Telemetry, previous: AircraftState | None = None) -> MAVMessage:
    """One telemetry message (``STREAM_IDS``) of ``telemetry``; ATTITUDE's rates come from ``previous`` (the state
    one tick earlier; zero without it). Every field is clamped into its wire range, so no value can fail to pack."""
    s = telemetry.state
    if name == "SYS_STATUS":
        # No fence is present, yet ArduPilot reports its health bit set (unbreached); ground stations read a
        # cleared bit as a breach.
        health = SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
        return mavlink.MAVLink_sys_status_message(SENSORS, SENSORS, health, 200, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
    heading = s.heading_deg if math.isfinite(s.heading_rad) else 0.0
    if name == "ATTITUDE":
        yaw = math.radians(heading if heading < 180.0 else heading - 360.0)
        rates = (0.0, 0.0, 0.0)
        if previous is not None and s.time_s > previous.time_s:
            dt = s.time_s - previous.time_s
            # Euler-angle rates; the yaw rate is clockwise-positive, the heading counter-clockwise.
            rates = ((s.roll_rad - previous.roll_rad) / dt, (s.pitch_rad - previous.pitch_rad) / dt,
                     -wrap_pi(s.heading_rad - previous.heading_rad) / dt)
        return mavlink.MAVLink_attitude_message(time_boot_ms(s.time_s), s.roll_rad, s.pitch_rad, yaw, *rates)
    if name == "VFR_HUD":
        return mavlink.MAVLink_vfr_hud_message(s.airspeed_m_s, s.groundspeed_m_s, clamp_int(heading, 0, 360) % 360,
                                               clamp_int(s.throttle * 100.0, 0, 100), s.alt_m_msl, s.vs_m_s)
    lat_e7, lon_e7 = deg_e7(telemetry.lat_deg, 90.0), deg_e7(telemetry.lon_deg)
    alt_mm = clamp_int(s.alt_m_msl * 1000.0, *_INT32)
    course = s.course_deg if math.isfinite(s.course_rad) else heading
    if name == "GPS_RAW_INT":
        return mavlink.MAVLink_gps_raw_int_message(
            clamp_int(s.time_s * 1e6, 0, 2**64 - 1), mavlink.GPS_FIX_TYPE_3D_FIX, lat_e7, lon_e7, alt_mm, GPS_EPH_CM,
            GPS_EPV_CM, clamp_int(s.groundspeed_m_s * 100.0, 0, 65534), clamp_int(course * 100.0, 0, 36000) % 36000,
            GPS_SATELLITES)
    if name == "GLOBAL_POSITION_INT":
        c = math.radians(course)
        return mavlink.MAVLink_global_position_int_message(
            time_boot_ms(s.time_s), lat_e7, lon_e7, alt_mm, clamp_int(s.agl_m * 1000.0, *_INT32),
            clamp_int(s.groundspeed_m_s * math.cos(c) * 100.0, *_INT16),
            clamp_int(s.groundspeed_m_s * math.sin(c) * 100.0, *_INT16),
            clamp_int(-s.vs_m_s * 100.0, *_INT16), clamp_int(heading * 100.0, 0, 36000) % 36000)
    raise ValueError(f"not a streamed message: {name!r}")


def home_position(lat_deg: float, lon_deg: float, alt_m_msl: float, time_s: float = 0.0) -> MAVMessage:
    """HOME_POSITION at (lat, lon, alt MSL), no approach vector; ``time_s`` the vehicle's clock."""
    return mavlink.MAVLink_home_position_message(
        deg_e7(lat_deg, 90.0), deg_e7(lon_deg), clamp_int(alt_m_msl * 1000.0, *_INT32), 0.0, 0.0, 0.0,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, clamp_int(time_s * 1e6, 0, 2**64 - 1))


def autopilot_version() -> MAVMessage:
    """AUTOPILOT_VERSION: ArduPlane 4.5.0 with MAVLink 2, COMMAND_INT and MISSION_INT."""
    zeros8 = [0] * 8
    return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, zeros8, zeros8, zeros8,
                                                     0, 0, 0, [0] * 18)


#: ADSB_VEHICLE flags of the project's traffic: position, altitude, course, speeds and callsign valid; simulated.
ADSB_FLAGS: Final = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
                     | mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY
                     | mavlink.ADSB_FLAGS_VALID_CALLSIGN | mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
                     | mavlink.ADSB_FLAGS_SIMULATED)
#: A report needs these to be used at all.
_ADSB_NEEDED: Final = mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
#: VFR squawk.
ADSB_SQUAWK_VFR: Final = 1200
#: Reports further than this from the field (m, horizontally) or outside this altitude band (m MSL) are refused.
ADSB_MAX_RANGE_M: Final = 100_000.0
ADSB_ALT_BAND_M: Final = (-500.0, 20_000.0)


def adsb_vehicle(traffic: TrafficState, lat_deg: float, lon_deg: float) -> MAVMessage:
    """ADSB_VEHICLE for ``traffic`` at (lat, lon): geometric altitude (MSL, mm), course over ground (cdeg),
    ground speed and vertical speed (cm/s, up positive), light aircraft, VFR squawk, 1 s since last contact."""
    bearing = float(airfield.course_to_bearing_deg(traffic.course_rad))
    return mavlink.MAVLink_adsb_vehicle_message(
        traffic.icao & 0xFFFFFFFF, deg_e7(lat_deg, 90.0), deg_e7(lon_deg), mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
        clamp_int(traffic.alt_m_msl * 1000.0, *_INT32), clamp_int(bearing * 100.0, 0, 36000) % 36000,
        clamp_int(traffic.speed_m_s * 100.0, 0, 65535), clamp_int(traffic.vs_m_s * 100.0, *_INT16),
        traffic.callsign.encode("ascii", "replace")[:9], mavlink.ADSB_EMITTER_TYPE_LIGHT, 1, ADSB_FLAGS,
        ADSB_SQUAWK_VFR)


def traffic_from_adsb(msg: MAVMessage, time_s: float) -> TrafficState | None:
    """The ``TrafficState`` an ADSB_VEHICLE reports, received at ``time_s`` (the receiver's clock, s), in the
    runway frame; None when it lacks a valid position or altitude, or its position or altitude is not one an
    aircraft near the field can have. Course and speeds a report does not mark valid are NaN (the aircraft is
    seen, but cannot be predicted)."""
    if (int(msg.flags) & _ADSB_NEEDED) != _ADSB_NEEDED:
        return None
    lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.altitude * 1e-3
    if not (finite(lat, lon, alt) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0
            and ADSB_ALT_BAND_M[0] <= alt <= ADSB_ALT_BAND_M[1]):
        return None
    x, y, _ = airfield.geodetic_to_runway(lat, lon, alt)
    cx, cy = airfield.FIELD_CENTER_XY_M
    if not (finite(float(x), float(y)) and math.hypot(float(x) - cx, float(y) - cy) <= ADSB_MAX_RANGE_M):
        return None
    flags = int(msg.flags)
    moving = flags & mavlink.ADSB_FLAGS_VALID_HEADING and flags & mavlink.ADSB_FLAGS_VALID_VELOCITY
    course = float(airfield.bearing_deg_to_course(msg.heading * 0.01)) if moving else math.nan
    speed = msg.hor_velocity * 0.01 if moving else math.nan
    vs = msg.ver_velocity * 0.01 if flags & mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID else math.nan
    callsign = msg.callsign if isinstance(msg.callsign, str) else bytes(msg.callsign).decode("ascii", "replace")
    return TrafficState(int(msg.ICAO_address), callsign.rstrip("\x00").strip(), float(time_s), float(x), float(y), alt,
                        course, speed, vs)


class StateDecoder:
    """Assembles ``Telemetry`` from ONE vehicle's messages (no socket, not thread-safe).

    ``feed(msg)`` keeps the latest HEARTBEAT, VFR_HUD and ATTITUDE and returns a sample for every
    GLOBAL_POSITION_INT once all three have been seen (earlier position samples return None, so every sample
    is complete); any other message returns None. The course is that of the NED velocity (the heading below
    0.5 m/s of groundspeed).
    """

    def __init__(self) -> None:
        self._heartbeat: Any = None
        self._hud: Any = None
        self._attitude: Any = None

    def feed(self, msg: MAVMessage) -> Telemetry | None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._heartbeat = msg
        elif kind == "VFR_HUD":
            self._hud = msg
        elif kind == "ATTITUDE":
            self._attitude = msg
        elif kind == "GLOBAL_POSITION_INT":
            if self._heartbeat is None or self._hud is None or self._attitude is None:
                return None
            return self._assemble(msg)
        return None

    def _assemble(self, pos: Any) -> Telemetry:
        hb, hud, att = self._heartbeat, self._hud, self._attitude
        lat, lon, alt = pos.lat * 1e-7, pos.lon * 1e-7, pos.alt * 1e-3
        x, y, _ = airfield.geodetic_to_runway(lat, lon, alt)
        vn, ve = pos.vx * 0.01, pos.vy * 0.01  # m/s north, east
        heading = wrap_bearing(pos.hdg * 0.01 if pos.hdg != _UNKNOWN_HDG else float(hud.heading))
        groundspeed = math.hypot(vn, ve)
        course = (wrap_bearing(math.degrees(math.atan2(ve, vn)))
                  if groundspeed >= _MIN_GROUNDSPEED_FOR_COURSE_M_S else heading)
        state = AircraftState(
            time_s=pos.time_boot_ms * 1e-3, x_m=float(x), y_m=float(y), alt_m_msl=alt,
            course_rad=float(airfield.bearing_deg_to_course(course)),
            heading_rad=float(airfield.bearing_deg_to_course(heading)),
            airspeed_m_s=float(hud.airspeed), groundspeed_m_s=groundspeed, vs_m_s=-pos.vz * 0.01,
            roll_rad=float(att.roll), pitch_rad=float(att.pitch), throttle=float(hud.throttle) / 100.0)
        return Telemetry(state, lat, lon, mode_name(hb.custom_mode),
                         bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))


# --- commands ------------------------------------------------------------------------------------------------

#: The GUIDED commands of one setpoint, in the order ``setpoint_commands`` returns them.
SETPOINT_COMMANDS: Final = (mavlink.MAV_CMD_GUIDED_CHANGE_SPEED, mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE,
                            mavlink.MAV_CMD_GUIDED_CHANGE_HEADING)
#: The two of them that a tracked primitive renews (``app.loop``) and a climb-out sends (``app.phases``).
ALTITUDE_COMMAND: Final = mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE
HEADING_COMMAND: Final = mavlink.MAV_CMD_GUIDED_CHANGE_HEADING


#: The rate (param3) of every MAV_CMD_GUIDED_CHANGE_ALTITUDE we send: 0, "as fast as the autopilot allows".
#: ArduPlane moves its altitude target toward the commanded one by at most rate x dt per update, from the
#: current altitude each time (ArduPlane/mode_guided.cpp, update_target_altitude), so a climb commanded at the
#: primitive's 2.54 m/s is flown at a few cm/s; with 0 it flies to the primitive's end altitude within its TECS
#: limits (TECS_CLMB_MAX / TECS_SINK_MAX), and the project's vehicle does the same.
ALTITUDE_RATE_AS_ALLOWED: Final = 0.0
#: How far beyond a climb's or descent's end altitude the target is put (m): an autopilot flying "as fast as
#: allowed" closes the last metres to its target slowly (ArduPlane's TECS with its 5 s time constant), so without
#: a lead it ends a 50.8 m step 1-3 m short, e.g. just above the 500 ft top of a runway goal.
ALTITUDE_LEAD_M: Final = 3.0


def with_altitude_lead(sp: Setpoint, current_alt_m: float) -> Setpoint:
    """``sp`` with its altitude target ALTITUDE_LEAD_M beyond its end altitude in the direction of the change (a
    level setpoint unchanged; never below airfield.MIN_TARGET_HEIGHT_M above the field)."""
    change = sp.alt_m_msl - current_alt_m
    if abs(change) < 1.0:
        return sp
    floor = airfield.FIELD_ELEVATION_M + airfield.MIN_TARGET_HEIGHT_M
    target = sp.alt_m_msl + math.copysign(ALTITUDE_LEAD_M, change)
    return sp.replace(alt_m_msl=max(target, min(floor, sp.alt_m_msl)))


def tracking_altitude(target: Setpoint, start_alt_m: float, end_alt_m: float, current_alt_m: float,
                      next_alt_m: float) -> Setpoint:
    """A tracking renewal's ``target`` (``planner.primitives.tracking_setpoint``) as sent to a vehicle that flies
    an altitude change as fast as allowed (ALTITUDE_RATE_AS_ALLOWED), for a primitive from ``start_alt_m`` to
    ``end_alt_m`` whose path is at ``next_alt_m`` at the next renewal.

    - Level: the target as it is. With a lead, the autopilot would aim ALTITUDE_LEAD_M past the altitude it
      holds at each renewal, the other way each time once it overshot: a final flown up and down at 1.4 m/s,
      climbing where the pattern rule wants it descending.
    - Descent: paced, no lead. The vehicle sinks at its limit (TECS_SINK_MAX, 3 m/s on the project's vehicle)
      toward any target below it, so a target further down than the path at the next renewal would make every
      -500 fpm primitive a 3 m/s one, ending 9 m below its path; and a target above the aircraft (it sank faster
      than its path) would make it climb back, so it levels off there instead; never below
      airfield.MIN_TARGET_HEIGHT_M above the field, as ``with_altitude_lead``.
    - Climb: never below the aircraft, with the lead beyond (``tracking_setpoint`` already keeps a climb
      climbing: a climb-out rule wants it so)."""
    change = end_alt_m - start_alt_m
    if abs(change) < 1.0:
        return target
    if change < 0:
        floor = airfield.FIELD_ELEVATION_M + airfield.MIN_TARGET_HEIGHT_M
        paced = min(max(target.alt_m_msl, next_alt_m), current_alt_m)
        return target.replace(alt_m_msl=max(paced, min(floor, target.alt_m_msl)))
    return with_altitude_lead(target.replace(alt_m_msl=max(target.alt_m_msl, current_alt_m)), current_alt_m)


def setpoint_commands(target: tuple[int, int], sp: Setpoint) -> list[MAVMessage]:
    """The COMMAND_INTs that fly ``sp`` in GUIDED: MAV_CMD_GUIDED_CHANGE_SPEED (p1 airspeed, p2 m/s),
    _ALTITUDE (frame MAV_FRAME_GLOBAL: MSL, z the target m, p3 ALTITUDE_RATE_AS_ALLOWED) and _HEADING (p1
    heading, p2 degrees true in [0, 360), p3 maximum centripetal acceleration m/s^2), addressed to ``target``
    (system, component). ``sp.climb_rate_m_s`` is not sent (see ALTITUDE_RATE_AS_ALLOWED)."""
    ts, tc = target
    frame = mavlink.MAV_FRAME_GLOBAL
    speed, altitude, _ = SETPOINT_COMMANDS
    return [
        mavlink.MAVLink_command_int_message(ts, tc, frame, speed, 0, 0, float(mavlink.SPEED_TYPE_AIRSPEED),
                                            float(sp.airspeed_m_s), 0.0, 0.0, 0, 0, 0.0),
        mavlink.MAVLink_command_int_message(ts, tc, frame, altitude, 0, 0, 0.0, 0.0, ALTITUDE_RATE_AS_ALLOWED, 0.0,
                                            0, 0, float(sp.alt_m_msl)),
        heading_command(target, sp.heading_deg, sp.max_centripetal_m_s2),
    ]


def param_read_request(target: tuple[int, int], name: str) -> MAVMessage:
    """PARAM_REQUEST_READ of parameter ``name`` (at most 16 ASCII characters) from ``target``."""
    return mavlink.MAVLink_param_request_read_message(target[0], target[1], name.encode("ascii")[:16], -1)


def param_name(msg: MAVMessage) -> str:
    """The parameter name of a PARAM_VALUE (pymavlink gives str or bytes, NUL padding possible)."""
    raw = msg.param_id
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
    return text.split("\0", 1)[0]


def command_int(target: tuple[int, int], command: int, frame: int, p1: float = 0.0, p2: float = 0.0,
                p3: float = 0.0, p4: float = 0.0, x: int = 0, y: int = 0, z: float = 0.0) -> MAVMessage:
    """A COMMAND_INT of ``command`` in ``frame`` (x, y degE7 for global frames, z m) to ``target``."""
    return mavlink.MAVLink_command_int_message(target[0], target[1], frame, command, 0, 0, float(p1), float(p2),
                                               float(p3), float(p4), int(x), int(y), float(z))


def command_long(target: tuple[int, int], command: int, *params: float) -> MAVMessage:
    """A COMMAND_LONG of ``command`` with up to seven parameters (the rest 0) to ``target``."""
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *p)


#: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param1: reboot the autopilot (REBOOT_SHUTDOWN_ACTION_REBOOT), or reboot and
#: stay in the bootloader (REBOOT_SHUTDOWN_ACTION_REBOOT_TO_BOOTLOADER); ArduPilot answers UNSUPPORTED to any other.
REBOOT_AUTOPILOT: Final = 1
REBOOT_TO_BOOTLOADER: Final = 3
#: ArduPilot refuses to reboot while armed (MAV_RESULT_FAILED) unless param6 (a COMMAND_INT's y) is this value
#: (``magic_force_reboot_value`` in GCS_MAVLINK::handle_preflight_reboot, libraries/GCS_MAVLink/GCS_Common.cpp).
FORCE_REBOOT_MAGIC: Final = 20190226


def reboot_command(target: tuple[int, int], force: bool = False) -> MAVMessage:
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN rebooting the autopilot (p1 = REBOOT_AUTOPILOT); with ``force`` p6 carries
    FORCE_REBOOT_MAGIC, without which an armed ArduPilot refuses. (20190226 is exact in the float32 field.)"""
    return command_long(target, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, float(REBOOT_AUTOPILOT), 0.0, 0.0, 0.0,
                        0.0, float(FORCE_REBOOT_MAGIC) if force else 0.0)


def reboot_forced(cmd: Command) -> bool:
    """Whether a MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN carries ArduPilot's force value in p6. ArduPilot converts a
    COMMAND_LONG's param6 to the int32 y of a COMMAND_INT (truncating) and compares it with FORCE_REBOOT_MAGIC."""
    p6 = cmd.params[5]
    return math.isfinite(p6) and int(p6) == FORCE_REBOOT_MAGIC


def set_mode_command(target: tuple[int, int], mode: int) -> MAVMessage:
    """MAV_CMD_DO_SET_MODE to ArduPlane mode ``mode`` (custom-mode flag in p1, the mode number in p2)."""
    return command_long(target, mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                        float(mode))


def message_interval_command(target: tuple[int, int], message: str | int, rate_hz: float) -> MAVMessage:
    """MAV_CMD_SET_MESSAGE_INTERVAL for ``message`` (a stream name of ``STREAM_IDS``, or a message id) at
    ``rate_hz``."""
    msg_id = STREAM_IDS[message] if isinstance(message, str) else int(message)
    return command_long(target, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(round(1e6 / rate_hz)))


# --- what getting to the start and onto the runway needs (``app.phases``) ------------------------------------

#: EXTENDED_SYS_STATE (its landed_state) and the state that means touchdown.
EXTENDED_SYS_STATE_ID: Final = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
LANDED_ON_GROUND: Final = mavlink.MAV_LANDED_STATE_ON_GROUND


def arm_command(target: tuple[int, int], arm: bool) -> MAVMessage:
    """MAV_CMD_COMPONENT_ARM_DISARM: arm (True) or disarm."""
    return command_long(target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)


def set_mission_current_command(target: tuple[int, int], seq: int) -> MAVMessage:
    """MAV_CMD_DO_SET_MISSION_CURRENT: fly mission item ``seq`` next."""
    return command_long(target, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, float(seq))


def reposition_command(target: tuple[int, int], lat_deg: float, lon_deg: float, height_m: float) -> MAVMessage:
    """MAV_CMD_DO_REPOSITION (COMMAND_INT) to (lat, lon) at ``height_m`` above home, switching to GUIDED if
    needed, default speed and loiter radius."""
    return mavlink.MAVLink_command_int_message(
        target[0], target[1], mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1.0,
        float(mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), 0.0, math.nan, round(lat_deg * 1e7),
        round(lon_deg * 1e7), float(height_m))


def heading_command(target: tuple[int, int], heading_deg: float, max_centripetal_m_s2: float) -> MAVMessage:
    """MAV_CMD_GUIDED_CHANGE_HEADING (COMMAND_INT) to ``heading_deg`` true, turning with at most
    ``max_centripetal_m_s2``."""
    heading = wrap_bearing(heading_deg)
    if float(np.float32(heading)) >= 360.0:  # 359.99999... rounds to 360 in the float32 field
        heading = 0.0
    return mavlink.MAVLink_command_int_message(target[0], target[1], mavlink.MAV_FRAME_GLOBAL,
                                               mavlink.MAV_CMD_GUIDED_CHANGE_HEADING, 0, 0,
                                               float(mavlink.HEADING_TYPE_HEADING), heading,
                                               float(max_centripetal_m_s2), 0.0, 0, 0, 0.0)


@dataclass(frozen=True)
class Command:
    """A received COMMAND_LONG or COMMAND_INT brought to one shape: ``params`` p1..p7, where a COMMAND_INT's x, y
    are p5, p6 and its z p7; ``frame`` is MAV_FRAME_GLOBAL_RELATIVE_ALT for a COMMAND_LONG (ArduPilot converts a
    COMMAND_LONG to a COMMAND_INT in that frame: its altitudes are above home)."""

    command: int
    frame: int
    params: tuple[float, float, float, float, float, float, float]

    @classmethod
    def of(cls, msg: MAVMessage) -> Command:
        if msg.get_type() == "COMMAND_INT":
            return cls(msg.command, msg.frame, (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                                                float(msg.y), msg.z))
        return cls(msg.command, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, (msg.param1, msg.param2, msg.param3,
                                                                        msg.param4, msg.param5, msg.param6,
                                                                        msg.param7))

    @property
    def p1(self) -> float:
        return self.params[0]

    @property
    def p2(self) -> float:
        return self.params[1]

    @property
    def p3(self) -> float:
        return self.params[2]

    @property
    def p7(self) -> float:
        return self.params[6]
