"""The simulated vehicle (sim/vehicle.py, its protocol in mav/endpoint.py): codec in memory, the clock with a fake
wall clock, then loopback TCP/UDP, then ``python -m sim``."""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.errors import ConfigError
from core.state import Setpoint
from mav.link import Link
from mav.mission import MissionItem
from mav.plane import FLIGHT_SW_VERSION, FORCE_REBOOT_MAGIC, SET_MODE_ACK_COMMAND, PlaneMode, base_mode_for
from mav.transport import MemoryPeer
from sim import vehicle as vehicle_module
from sim.vehicle import Vehicle, initial_conditions

Serve = Callable[..., Any]
Connect = Callable[[str], Any]

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
FAILED = mavlink.MAV_RESULT_FAILED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
SPEED = mavlink.MAV_CMD_GUIDED_CHANGE_SPEED
ALTITUDE = mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE
HEADING = mavlink.MAV_CMD_GUIDED_CHANGE_HEADING
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
REBOOT = mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
GUIDED_BIT = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
STABILIZE_BIT = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
ARMED_BIT = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
NAN = float("nan")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Wall seconds any one wait on a condition may take.
WAIT_S = 5.0


def _wait_until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    """Poll ``condition`` until it holds; fail after ``timeout_s`` wall seconds (the sleep only paces the poll)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s:g} s: {what}")
        time.sleep(0.01)


def _sim_window(client: Any, seconds: float, clock: str = "GLOBAL_POSITION_INT") -> list[Any]:
    """Every message from the client's cursor on until the vehicle's clock, as stamped in its ``clock`` messages
    (time_boot_ms, or GPS_RAW_INT's time_usec), has advanced ``seconds`` from the first of them."""
    first: list[float] = []

    def done(m: Any) -> bool:
        if m.get_type() != clock:
            return False
        t = m.time_usec * 1e-6 if clock == "GPS_RAW_INT" else m.time_boot_ms * 1e-3
        if not first:
            first.append(t)
        return t >= first[0] + seconds - 1e-6

    out: list[Any] = client.collect(until=done)
    return out


def _gcs() -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    return mav


def _parse(gcs: mavlink.MAVLink, data: bytes) -> list[Any]:
    return [m for m in gcs.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def _memory_vehicle(backend: Any, start: str = "W") -> tuple[Vehicle, MemoryPeer, mavlink.MAVLink]:
    initial, setpoint = initial_conditions(airfield.start_state(start))
    vehicle = Vehicle(backend, initial, setpoint, listen="tcp:127.0.0.1:0")
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    return vehicle, peer, _gcs()


# --- in memory: the codec and the protocol without sockets ---------------------------------------------------


def test_telemetry_encoding_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    vehicle, peer, gcs = _memory_vehicle(vehicle_stub_backend(), "W")
    vehicle.advance(100)  # 2 s of simulation time at 50 Hz
    raw = peer.take()
    assert raw[0] == 0xFD, "MAVLink 2 frames"
    msgs = _parse(gcs, raw)
    assert msgs and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in msgs)
    assert all(m._header.incompat_flags == 0 for m in msgs)
    by_type: dict[str, list[Any]] = {}
    for m in msgs:
        by_type.setdefault(m.get_type(), []).append(m)
    # Streams start at the first tick (20 ms), then keep their rate on the 20 ms tick grid: 1 Hz heartbeat,
    # 4 Hz position (every 0.25 s, so 240 and 260 ms apart in turn).
    assert len(by_type["HEARTBEAT"]) == 3  # at 0.02, 1 and 2 s
    stamps = [m.time_boot_ms for m in by_type["GLOBAL_POSITION_INT"]]
    assert stamps == [20, 260, 500, 760, 1000, 1260, 1500, 1760, 2000]
    for name in ("SYS_STATUS", "GPS_RAW_INT", "ATTITUDE", "VFR_HUD"):
        assert by_type[name], name

    hb = by_type["HEARTBEAT"][-1]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (1, 3, PlaneMode.FBWA)
    assert hb.base_mode == CUSTOM | STABILIZE_BIT | ARMED_BIT
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE

    # The last position report against the state it was made from (state at that tick).
    gpi = by_type["GLOBAL_POSITION_INT"][-1]
    s = vehicle.state
    assert gpi.time_boot_ms == round(s.time_s * 1000) == 2000
    lat, lon, alt = airfield.runway_to_geodetic(s.x_m, s.y_m, s.alt_m_msl)
    assert gpi.lat == round(float(lat) * 1e7) and gpi.lon == round(float(lon) * 1e7)
    assert gpi.alt == round(float(alt) * 1000)
    assert gpi.relative_alt == round((s.alt_m_msl - airfield.FIELD_ELEVATION_M) * 1000)
    bearing = float(airfield.course_to_bearing_deg(s.course_rad))
    assert gpi.hdg == round(float(airfield.course_to_bearing_deg(s.heading_rad)) * 100) % 36000
    assert gpi.vx == round(s.groundspeed_m_s * math.cos(math.radians(bearing)) * 100)
    assert gpi.vy == round(s.groundspeed_m_s * math.sin(math.radians(bearing)) * 100)
    assert gpi.vz == 0
    # W start: west of the field, flying east (bearing 90) at 90 kt and pattern altitude.
    assert gpi.lon < airfield.THRESHOLD_08_LON_DEG * 1e7
    assert abs(gpi.hdg - 9000) <= 1
    hud = by_type["VFR_HUD"][-1]
    assert hud.airspeed == pytest.approx(airfield.OUTER_START_AIRSPEED_M_S, abs=1e-4)
    assert hud.alt == pytest.approx(airfield.PATTERN_ALTITUDE_M_MSL, abs=1e-3)
    assert hud.heading == 90 and hud.throttle == 60
    att = by_type["ATTITUDE"][-1]
    assert att.yaw == pytest.approx(math.radians(90.0), abs=1e-4)


def test_climbing_start_reports_climb_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    vehicle, peer, gcs = _memory_vehicle(vehicle_stub_backend(), "R08")
    vehicle.advance(50)
    gpi = [m for m in _parse(gcs, peer.take()) if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert vehicle.setpoint.alt_m_msl == pytest.approx(airfield.PATTERN_ALTITUDE_M_MSL)
    assert vehicle.state.vs_m_s > 2.0
    assert gpi.vz == round(-vehicle.state.vs_m_s * 100) < -200  # NED: climbing is negative vz
    assert 0 < gpi.relative_alt < 100_000


def test_heading_just_below_north_reports_north_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    start = airfield.start_state("S")
    start[3] = float(airfield.bearing_deg_to_course(359.998))
    initial, setpoint = initial_conditions(start)
    vehicle = Vehicle(vehicle_stub_backend(), initial, setpoint)
    peer = MemoryPeer()
    vehicle.attach(peer)
    vehicle.advance(1)
    msgs = {m.get_type(): m for m in _parse(_gcs(), peer.take())}
    assert msgs["VFR_HUD"].heading == 0
    assert msgs["GLOBAL_POSITION_INT"].hdg == 0
    assert msgs["GPS_RAW_INT"].cog == 0
    assert msgs["ATTITUDE"].yaw == pytest.approx(math.radians(-0.002), abs=1e-6)


def test_command_round_trip_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    backend = vehicle_stub_backend()
    vehicle, peer, gcs = _memory_vehicle(backend)
    vehicle.feed(peer, gcs.command_long_encode(1, 1, SET_MODE, 0, CUSTOM, PlaneMode.GUIDED, 0, 0, 0, 0, 0).pack(gcs))
    gcs.seq += 1
    vehicle.feed(peer, gcs.command_long_encode(1, 1, HEADING, 0, 1, 180.0, 2.0, 0, 0, 0, 0).pack(gcs))
    acks = [m for m in _parse(gcs, peer.take()) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(SET_MODE, ACCEPTED), (HEADING, ACCEPTED)]
    assert (acks[0].target_system, acks[0].target_component) == (255, 190)
    assert vehicle.mode == PlaneMode.GUIDED
    assert backend.commands[-1].heading_deg == 180.0
    assert backend.commands[-1].max_centripetal_m_s2 == 2.0
    vehicle.advance(50 * 40)  # 40 s at 3 deg/s covers the 90 degree turn
    assert float(airfield.course_to_bearing_deg(vehicle.state.heading_rad)) == pytest.approx(180.0, abs=0.5)


def test_garbage_is_dropped_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    vehicle, peer, gcs = _memory_vehicle(vehicle_stub_backend())
    good = gcs.command_long_encode(1, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    vehicle.feed(peer, bytes(bad_crc))
    vehicle.feed(peer, good[:7])  # truncated: nothing yet
    assert _parse(gcs, peer.take()) == []
    vehicle.feed(peer, b"\x00" * 300)  # completes the truncated frame (bad CRC), then plain noise
    vehicle.feed(peer, good)
    types = [m.get_type() for m in _parse(gcs, peer.take())]
    assert types == ["HOME_POSITION", "COMMAND_ACK"]


def _reboot_ack(vehicle: Vehicle, peer: MemoryPeer, gcs: mavlink.MAVLink, p1: float, p6: float,
                as_int: bool = False) -> tuple[int, list[Any]]:
    """Send MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (COMMAND_LONG, or COMMAND_INT with p6 as y); return the ack's result
    and everything the vehicle sent in answer."""
    if as_int:
        msg = gcs.command_int_encode(1, 1, 0, REBOOT, 0, 0, p1, 0, 0, 0, 0, int(p6), 0.0)
    else:
        msg = gcs.command_long_encode(1, 1, REBOOT, 0, p1, 0, 0, 0, 0, p6, 0)
    vehicle.feed(peer, msg.pack(gcs))
    gcs.seq = (gcs.seq + 1) % 256
    out = _parse(gcs, peer.take())
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert [a.command for a in acks] == [REBOOT]
    return acks[0].result, out


def test_reboot_is_refused_while_armed_unless_forced_in_memory(vehicle_stub_backend: Callable[[], Any]) -> None:
    """ArduPilot's GCS_MAVLINK::handle_preflight_reboot: armed (our vehicle always is) -> FAILED unless param6 is
    20190226, checked before param1; then param1 must be 1 (reboot) or 3 (to the bootloader), else UNSUPPORTED."""
    backend = vehicle_stub_backend()
    vehicle, peer, gcs = _memory_vehicle(backend)
    vehicle.feed(peer, gcs.command_long_encode(1, 1, SET_MODE, 0, CUSTOM, PlaneMode.GUIDED, 0, 0, 0, 0, 0).pack(gcs))
    gcs.seq += 1
    vehicle.advance(500)
    peer.take()
    assert FORCE_REBOOT_MAGIC == 20190226
    for p1, p6, as_int in ((1, 0.0, False), (1, 0.0, True), (3, 0.0, False), (2, 0.0, False), (0, 0.0, False),
                           (1, NAN, False), (1, FORCE_REBOOT_MAGIC - 2, False), (1, FORCE_REBOOT_MAGIC + 2, True)):
        result, _ = _reboot_ack(vehicle, peer, gcs, p1, p6, as_int)
        assert result == FAILED, (p1, p6, as_int)
    for p1 in (0, 2, 4, 42, NAN):  # forced, but not a reboot: shutdown (2) and the rest are not supported
        result, _ = _reboot_ack(vehicle, peer, gcs, p1, FORCE_REBOOT_MAGIC)
        assert result == UNSUPPORTED, p1
    # Nothing of that touched the flight.
    assert vehicle.sim_time_s == pytest.approx(10.0)
    assert vehicle.mode == PlaneMode.GUIDED and vehicle.endpoint.reboots == 0 and vehicle.armed


@pytest.mark.parametrize("as_int, p1", [(False, 1), (True, 1), (False, 3)])
def test_forced_reboot_restarts_the_aircraft_in_memory(vehicle_stub_backend: Callable[[], Any], as_int: bool,
                                                        p1: int) -> None:
    backend = vehicle_stub_backend()
    vehicle, peer, gcs = _memory_vehicle(backend, "W")
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    # Fly away from the start in GUIDED, with a parameter changed, a mission stored and a fast stream.
    vehicle.feed(peer, gcs.command_long_encode(1, 1, SET_MODE, 0, CUSTOM, PlaneMode.GUIDED, 0, 0, 0, 0, 0).pack(gcs))
    gcs.seq += 1
    vehicle.feed(peer, gcs.command_long_encode(1, 1, HEADING, 0, 1, 180.0, 2.0, 0, 0, 0, 0).pack(gcs))
    gcs.seq += 1
    vehicle.feed(peer, gcs.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000, 0, 0, 0, 0, 0).pack(gcs))
    gcs.seq += 1
    vehicle.feed(peer, gcs.param_set_encode(1, 1, b"FS_LONG_TIMEOUT", 9.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(gcs))
    gcs.seq += 1
    item = MissionItem.of(mavlink.MAVLink_mission_item_int_message(
        1, 1, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
        407745480, -799592370, 300.0, mavlink.MAV_MISSION_TYPE_MISSION))
    vehicle.endpoint.mission.items = [item]
    vehicle.advance(50 * 30)
    assert vehicle.state.x_m != pytest.approx(initial.x_m, abs=100.0)
    peer.take()

    result, out = _reboot_ack(vehicle, peer, gcs, p1, FORCE_REBOOT_MAGIC, as_int)
    assert result == ACCEPTED
    assert [m.get_type() for m in out] == ["COMMAND_ACK"]  # the ack, and nothing from before the reboot after it
    assert vehicle.endpoint.reboots == 1
    # Back at the start as the vehicle began: time 0, initial mode, state and setpoint, default stream rates.
    assert vehicle.sim_time_s == 0.0 and vehicle.mode == PlaneMode.FBWA and vehicle.armed
    s = vehicle.state
    assert (s.x_m, s.y_m, s.alt_m_msl, s.heading_rad, s.airspeed_m_s) == pytest.approx(
        (initial.x_m, initial.y_m, initial.alt_m_msl, initial.heading_rad, initial.airspeed_m_s))
    assert backend.commands == [setpoint] and vehicle.setpoint == setpoint
    # Kept, as ArduPilot keeps them in storage: parameters and the stored mission.
    assert vehicle.params["FS_LONG_TIMEOUT"] == 9.0
    assert vehicle.mission == (item,)
    # time_boot_ms restarts at 0, ATTITUDE at its default 4 Hz again, the heartbeat in the initial mode.
    vehicle.advance(50)
    after = _parse(gcs, peer.take())
    times = [m.time_boot_ms for m in after if m.get_type() == "GLOBAL_POSITION_INT"]
    assert times and times[0] <= 50 and times[-1] <= 1000
    assert len([m for m in after if m.get_type() == "ATTITUDE"]) <= 5
    heartbeats = [m for m in after if m.get_type() == "HEARTBEAT"]
    assert heartbeats and all(hb.custom_mode == PlaneMode.FBWA for hb in heartbeats)
    # The backend flies on from the start with the initial setpoint (the stub holds heading 090).
    vehicle.advance(50 * 10)
    assert float(airfield.course_to_bearing_deg(vehicle.state.heading_rad)) == pytest.approx(
        setpoint.heading_deg, abs=0.5)


def test_base_mode_bits() -> None:
    assert base_mode_for(PlaneMode.MANUAL, True) == CUSTOM | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | ARMED_BIT
    assert base_mode_for(PlaneMode.FBWA, False) == CUSTOM | STABILIZE_BIT
    for mode in (PlaneMode.GUIDED, PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER, PlaneMode.TAKEOFF):
        assert base_mode_for(mode, True) == CUSTOM | GUIDED_BIT | STABILIZE_BIT | ARMED_BIT


# Listen URLs (``mav.transport.parse_url(url, listen=True)``, formerly ``sim.vehicle.parse_listen_url``) are
# tested in tests/test_transport.py; here only that the vehicle refuses bad ones.


def test_constructor_rejects_bad_arguments(vehicle_stub_backend: Callable[[], Any]) -> None:
    initial, setpoint = initial_conditions(airfield.start_state("N"))
    # PlaneMode now names every ArduPlane mode; the simulator still starts only in a mode it flies.
    for kwargs in ({"speedup": 0.0}, {"speedup": NAN}, {"tick_hz": -1.0}, {"mode": 99}, {"mode": PlaneMode.CIRCLE}):
        with pytest.raises(ValueError):
            Vehicle(vehicle_stub_backend(), initial, setpoint, **kwargs)
    for listen in ("udpout:127.0.0.1:14550", "tcp:127.0.0.1:99999", "serial:/dev/ttyS0", []):
        with pytest.raises(ConfigError):
            Vehicle(vehicle_stub_backend(), initial, setpoint, listen=listen)
    with pytest.raises(TypeError):
        Vehicle(object(), initial, setpoint)  # type: ignore[arg-type]


# --- loopback TCP --------------------------------------------------------------------------------------------


def test_heartbeat_fields(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    assert vehicle.url == f"tcp:127.0.0.1:{vehicle.port}" and vehicle.port > 0
    client = vehicle_connect(vehicle.url)
    hb = client.recv_match("HEARTBEAT")
    assert hb is not None
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.get_msgbuf()[0] == 0xFD
    assert hb.type == mavlink.MAV_TYPE_FIXED_WING
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == PlaneMode.FBWA
    assert hb.base_mode == CUSTOM | STABILIZE_BIT | ARMED_BIT
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    # 1 Hz in simulation time: at speedup 10, consecutive heartbeats are ~1 s of sim time apart.
    stamps = []
    for _ in range(3):
        client.recv_match("HEARTBEAT")
        gpi = client.recv_match("GLOBAL_POSITION_INT")
        stamps.append(gpi.time_boot_ms)
    assert all(900 <= b - a <= 1300 for a, b in zip(stamps, stamps[1:], strict=False)), stamps


def test_mode_changes(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)
    ack = client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED)
    assert ack is not None and ack.result == ACCEPTED
    hb = client.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.GUIDED)
    assert hb is not None and hb.base_mode == CUSTOM | GUIDED_BIT | STABILIZE_BIT | ARMED_BIT

    # SET_MODE message, acknowledged with the SET_MODE message id as ArduPilot does.
    client.clear()
    client.send(client.mav.set_mode_encode(1, CUSTOM, PlaneMode.LOITER))
    ack = client.recv_match("COMMAND_ACK", lambda m: m.command == SET_MODE_ACK_COMMAND)
    assert ack is not None and ack.result == ACCEPTED
    assert client.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.LOITER) is not None

    # PlaneMode names every ArduPlane mode now; those the simulator does not fly (CIRCLE, QHOVER) are refused.
    for params in ((CUSTOM, 99), (CUSTOM, 2.5), (0, PlaneMode.GUIDED), (CUSTOM, NAN), (CUSTOM, PlaneMode.CIRCLE),
                   (CUSTOM, PlaneMode.QHOVER)):
        ack = client.command_long(SET_MODE, *params)
        assert ack is not None and ack.result == DENIED, params
    assert vehicle.mode == PlaneMode.LOITER


def test_leaving_guided_holds_current_state(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve(speedup=20.0)
    client = vehicle_connect(vehicle.url)
    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    assert client.command_long(HEADING, 1, 0.0, 3.0).result == ACCEPTED  # turn left from 090 toward 000
    assert client.command_long(SPEED, 0, 30.0).result == ACCEPTED
    # Wait (sim time, via telemetry) until the turn is under way, then leave GUIDED mid-turn.
    assert client.recv_match("VFR_HUD", lambda m: m.heading <= 70) is not None
    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.RTL).result == ACCEPTED
    hold: Setpoint = vehicle.backend.commands[-1]
    assert 45.0 <= hold.heading_deg <= 72.0
    assert hold.airspeed_m_s == pytest.approx(30.0)
    assert hold.alt_m_msl == pytest.approx(airfield.PATTERN_ALTITUDE_M_MSL, abs=0.5)
    # Everything after the ack is flown in RTL: for the next 6 s of simulation time (the vehicle's own clock, in
    # its telemetry) the heading stays where it was held.
    window = _sim_window(client, 6.0)
    huds = [m for m in window if m.get_type() == "VFR_HUD"]
    assert len(huds) >= 20  # 4 Hz
    assert all(abs(hud.heading - hold.heading_deg) <= 1.0 for hud in huds), [h.heading for h in huds]


def test_an_altitude_change_at_rate_0_is_flown_at_the_climb_or_sink_limit(
        vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve(params={"TECS_CLMB_MAX": 2.0, "TECS_SINK_MAX": 4.0})
    client = vehicle_connect(vehicle.url)
    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    here = airfield.PATTERN_ALTITUDE_M_MSL  # the W start's altitude
    assert client.command_int(ALTITUDE, 0, 0, 0.0, z=here + 50.0).result == ACCEPTED
    assert vehicle.backend.commands[-1].climb_rate_m_s == 2.0
    assert client.command_int(ALTITUDE, 0, 0, 0.0, z=here - 50.0).result == ACCEPTED
    assert vehicle.backend.commands[-1].climb_rate_m_s == 4.0
    assert client.command_int(ALTITUDE, 0, 0, -1.5, z=here - 50.0).result == ACCEPTED
    assert vehicle.backend.commands[-1].climb_rate_m_s == 1.5


def test_setpoint_acks(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)
    field = airfield.FIELD_ELEVATION_M

    # Outside GUIDED every setpoint fails, valid or not.
    assert client.command_long(SPEED, 0, 30.0).result == FAILED
    assert client.command_int(ALTITUDE, 0, 0, 2.0, z=800.0).result == FAILED
    assert client.command_long(HEADING, 1, 90.0, 2.0).result == FAILED
    assert len(vehicle.backend.commands) == 1  # only reset's setpoint reached the backend

    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    n_commands = len(vehicle.backend.commands)
    cases: list[tuple[str, Any, int]] = [
        ("speed ok", lambda: client.command_long(SPEED, 0, 30.0), ACCEPTED),
        ("speed ok int", lambda: client.command_int(SPEED, 0, 40.0), ACCEPTED),
        ("speed high", lambda: client.command_long(SPEED, 0, 80.5), FAILED),  # as ArduPlane answers
        ("speed low", lambda: client.command_long(SPEED, 0, 19.9), FAILED),
        ("speed nan", lambda: client.command_long(SPEED, 0, NAN), DENIED),
        ("groundspeed", lambda: client.command_long(SPEED, 1, 30.0), DENIED),
        ("alt ok", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=800.0), ACCEPTED),
        ("alt ok long p7", lambda: client.command_long(ALTITUDE, 0, 0, 3.0, 0, 0, 0, 900.0), ACCEPTED),
        # as ArduPlane: any target but 0 and -1 (below the field too), the rate's magnitude, 0 = as fast as allowed
        ("alt below field", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=field - 1.0), ACCEPTED),
        ("alt rate 0", lambda: client.command_int(ALTITUDE, 0, 0, 0.0, z=800.0), ACCEPTED),
        ("alt rate negative", lambda: client.command_int(ALTITUDE, 0, 0, -2.0, z=800.0), ACCEPTED),
        ("alt zero", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=0.0), DENIED),
        ("alt minus one", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=-1.0), DENIED),
        (
            "alt relative",
            lambda: client.command_int(ALTITUDE, 0, 0, 2.0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=300.0),
            ACCEPTED,
        ),
        ("alt too high", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=5001.0), DENIED),
        ("alt nan", lambda: client.command_int(ALTITUDE, 0, 0, 2.0, z=NAN), DENIED),
        (
            "alt local frame",
            lambda: client.command_int(ALTITUDE, 0, 0, 2.0, frame=mavlink.MAV_FRAME_LOCAL_NED, z=800.0),
            DENIED,
        ),
        ("heading ok", lambda: client.command_long(HEADING, 1, 359.9, 2.0), ACCEPTED),
        ("heading accel 0", lambda: client.command_long(HEADING, 1, 90.0, 0.0), ACCEPTED),  # ArduPlane: 0.05
        ("heading ok int", lambda: client.command_int(HEADING, 1, 0.0, 1.5), ACCEPTED),
        ("heading 360", lambda: client.command_long(HEADING, 1, 360.0, 2.0), DENIED),
        ("heading negative", lambda: client.command_long(HEADING, 1, -1.0, 2.0), DENIED),
        ("heading nan", lambda: client.command_long(HEADING, 1, NAN, 2.0), DENIED),
        ("heading inf accel", lambda: client.command_long(HEADING, 1, 90.0, math.inf), DENIED),
        ("heading type 2", lambda: client.command_long(HEADING, 2, 90.0, 2.0), DENIED),
        ("unknown command", lambda: client.command_long(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1), UNSUPPORTED),
        ("unknown int", lambda: client.command_int(31999), UNSUPPORTED),
    ]
    for name, send, expected in cases:
        ack = send()
        assert ack is not None, name
        assert ack.result == expected, (name, ack.result)
    accepted = sum(1 for name, _, r in cases if r == ACCEPTED and "unknown" not in name)
    assert len(vehicle.backend.commands) == n_commands + accepted
    # The setpoints combine: the last speed, altitude and heading all hold together.
    last = vehicle.backend.commands[-1]
    assert last.airspeed_m_s == 40.0
    assert last.alt_m_msl == pytest.approx(field + 300.0)
    assert last.climb_rate_m_s == 2.0
    assert (last.heading_deg, last.max_centripetal_m_s2) == (0.0, 1.5)
    assert vehicle.setpoint == last


def test_messages_for_other_systems_are_ignored(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)
    client.clear()
    mark = client.cursor
    for target in ((2, 1), (1, 5)):
        client.send(client.mav.command_long_encode(*target, SET_MODE, 0, CUSTOM, PlaneMode.GUIDED, 0, 0, 0, 0, 0))
        client.send(client.mav.param_request_list_encode(*target))
    # A command to us sent after them is handled after them (one TCP stream, read in order): any answer to them
    # would have arrived before its ack.
    barrier = client.command_long(mavlink.MAV_CMD_GET_HOME_POSITION)
    assert barrier is not None and barrier.result == ACCEPTED
    before_barrier = client.messages[mark : client.cursor - 1]
    assert [m for m in before_barrier if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")] == []
    assert vehicle.mode == PlaneMode.FBWA
    client.clear()
    client.send(client.mav.command_long_encode(0, 0, SET_MODE, 0, CUSTOM, PlaneMode.GUIDED, 0, 0, 0, 0, 0))
    ack = client.recv_match("COMMAND_ACK")  # broadcast is for everyone
    assert ack is not None and ack.result == ACCEPTED and vehicle.mode == PlaneMode.GUIDED


def test_param_protocol(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)
    client.clear()
    client.send(client.mav.param_request_list_encode(1, 1))
    first = client.recv_match("PARAM_VALUE")
    assert first is not None
    values = {first.param_index: first}
    while len(values) < first.param_count:
        m = client.recv_match("PARAM_VALUE")
        assert m is not None, f"got {len(values)} of {first.param_count} parameters"
        values[m.param_index] = m
    assert sorted(values) == list(range(first.param_count))
    assert all(m.param_count == first.param_count for m in values.values())
    by_name = {m.param_id: m.param_value for m in values.values()}
    assert by_name["SYSID_THISMAV"] == 1
    assert (by_name["AIRSPEED_MIN"], by_name["AIRSPEED_MAX"]) == (20.0, 80.0)

    client.clear()
    client.send(client.mav.param_request_read_encode(1, 1, b"AIRSPEED_MAX", -1))
    m = client.recv_match("PARAM_VALUE")
    assert m is not None and m.param_id == "AIRSPEED_MAX" and m.param_value == 80.0
    index = m.param_index
    client.send(client.mav.param_request_read_encode(1, 1, b"", index))
    assert client.recv_match("PARAM_VALUE").param_id == "AIRSPEED_MAX"

    # PARAM_SET changes the limit the speed command is checked against.
    client.clear()
    client.send(client.mav.param_set_encode(1, 1, b"AIRSPEED_MAX", 60.0, mavlink.MAV_PARAM_TYPE_REAL32))
    m = client.recv_match("PARAM_VALUE")
    assert m is not None and (m.param_id, m.param_value) == ("AIRSPEED_MAX", 60.0)
    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    assert client.command_long(SPEED, 0, 70.0).result == FAILED
    assert client.command_long(SPEED, 0, 55.0).result == ACCEPTED
    # Refused sets answer with the value in force.
    client.clear()
    client.send(client.mav.param_set_encode(1, 1, b"SYSID_THISMAV", 7.0, mavlink.MAV_PARAM_TYPE_INT16))
    m = client.recv_match("PARAM_VALUE")
    assert m is not None and (m.param_id, m.param_value) == ("SYSID_THISMAV", 1.0)
    client.clear()
    client.send(client.mav.param_set_encode(1, 1, b"AIRSPEED_MIN", NAN, mavlink.MAV_PARAM_TYPE_REAL32))
    m = client.recv_match("PARAM_VALUE")
    assert m is not None and (m.param_id, m.param_value) == ("AIRSPEED_MIN", 20.0)


def test_mission_protocol(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)
    client.clear()
    client.send(client.mav.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    count = client.recv_match("MISSION_COUNT")
    assert count is not None and count.count == 0

    # Upload three waypoints.
    lat0, lon0 = int(airfield.THRESHOLD_08_LAT_DEG * 1e7), int(airfield.THRESHOLD_08_LON_DEG * 1e7)
    client.clear()
    client.send(client.mav.mission_count_encode(1, 1, 3, mavlink.MAV_MISSION_TYPE_MISSION))
    for seq in range(3):
        req = client.recv_match(("MISSION_REQUEST_INT", "MISSION_ACK"))
        assert req is not None and req.get_type() == "MISSION_REQUEST_INT" and req.seq == seq
        client.send(
            client.mav.mission_item_int_encode(
                1,
                1,
                seq,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mavlink.MAV_CMD_NAV_WAYPOINT,
                0,
                1,
                0,
                0,
                0,
                0,
                lat0 + 1000 * seq,
                lon0,
                300.0 + seq,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        )
    ack = client.recv_match("MISSION_ACK")
    assert ack is not None and ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert [it.x for it in vehicle.mission] == [lat0, lat0 + 1000, lat0 + 2000]

    client.clear()
    client.send(client.mav.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    assert client.recv_match("MISSION_COUNT").count == 3
    client.send(client.mav.mission_request_int_encode(1, 1, 2, mavlink.MAV_MISSION_TYPE_MISSION))
    item = client.recv_match("MISSION_ITEM_INT")
    assert item is not None and (item.seq, item.x, item.y, item.z) == (2, lat0 + 2000, lon0, 302.0)
    # The deprecated MISSION_REQUEST gets a MISSION_ITEM (float degrees), as the mission protocol says.
    client.send(client.mav.mission_request_encode(1, 1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    item = client.recv_match(("MISSION_ITEM", "MISSION_ITEM_INT"))
    assert item is not None and item.get_type() == "MISSION_ITEM" and (item.seq, item.z) == (1, 301.0)
    assert item.x == pytest.approx((lat0 + 1000) * 1e-7, abs=1e-5) and item.y == pytest.approx(lon0 * 1e-7, abs=2e-5)
    # Fence and rally lists are empty.
    client.send(client.mav.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_FENCE))
    fence = client.recv_match("MISSION_COUNT")
    assert fence is not None and (fence.count, fence.mission_type) == (0, mavlink.MAV_MISSION_TYPE_FENCE)


def test_home_position_and_version(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    client = vehicle_connect(vehicle.url)

    def homes() -> list[Any]:
        return [m for m in client.messages if m.get_type() == "HOME_POSITION"]

    for ask in (
        lambda: client.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION),
        lambda: client.command_long(mavlink.MAV_CMD_GET_HOME_POSITION),
    ):
        before = len(homes())
        ack = ask()
        assert ack is not None and ack.result == ACCEPTED
        assert len(homes()) == before + 1  # sent just before its ack
        home = homes()[-1]
        assert home.latitude == round(airfield.THRESHOLD_08_LAT_DEG * 1e7)
        assert home.longitude == round(airfield.THRESHOLD_08_LON_DEG * 1e7)
        assert home.altitude == round(airfield.FIELD_ELEVATION_M * 1000)

    client.clear()
    assert client.command_long(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == ACCEPTED
    versions = [m for m in client.messages if m.get_type() == "AUTOPILOT_VERSION"]
    assert versions and versions[-1].flight_sw_version == FLIGHT_SW_VERSION
    assert versions[-1].capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    n = len(versions)
    ack = client.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACCEPTED
    assert len([m for m in client.messages if m.get_type() == "AUTOPILOT_VERSION"]) == n + 1
    assert client.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999).result == DENIED


def _stamps(client: Any, mtype: str, n: int) -> list[int]:
    out = []
    for _ in range(n):
        m = client.recv_match(mtype)
        assert m is not None, f"no {mtype}"
        out.append(m.time_boot_ms)
    return out


def test_message_interval(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve(speedup=10.0)
    client = vehicle_connect(vehicle.url)
    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
    ack = client.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 100_000)  # 10 Hz
    assert ack is not None and ack.result == ACCEPTED
    client.clear()
    stamps = _stamps(client, "ATTITUDE", 6)
    assert all(b - a == 100 for a, b in zip(stamps, stamps[1:], strict=False)), stamps

    client.command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, attitude)
    interval = next(m for m in reversed(client.messages) if m.get_type() == "MESSAGE_INTERVAL")
    assert (interval.message_id, interval.interval_us) == (attitude, 100_000)

    assert client.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1).result == ACCEPTED
    window = _sim_window(client, 4.0)  # 4 s of sim time (by its position reports) without one
    assert [m for m in window if m.get_type() == "ATTITUDE"] == []
    assert any(m.get_type() == "HEARTBEAT" for m in window)  # still alive
    assert client.recv_match("HEARTBEAT", timeout=1.0) is not None

    def interval_of(msg_id: int) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL's answer. It also orders: REQUEST_DATA_STREAM has no ack, but a command
        sent after it is handled after it (one TCP stream), so what follows the ack comes at the new rate."""
        assert client.command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id).result == ACCEPTED
        reply = next(m for m in reversed(client.messages) if m.get_type() == "MESSAGE_INTERVAL")
        assert reply.message_id == msg_id
        return int(reply.interval_us)

    # REQUEST_DATA_STREAM: position at 2 Hz, then stop it; 0 restores the default rate.
    position = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    client.send(client.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 2, 1))
    assert interval_of(position) == 500_000
    stamps = _stamps(client, "GLOBAL_POSITION_INT", 4)
    assert all(b - a == 500 for a, b in zip(stamps, stamps[1:], strict=False)), stamps
    client.send(client.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 2, 0))
    assert interval_of(position) == -1
    window = _sim_window(client, 4.0, clock="GPS_RAW_INT")  # 4 s of sim time (by GPS_RAW_INT) without one
    assert [m for m in window if m.get_type() == "GLOBAL_POSITION_INT"] == []
    assert client.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0).result == ACCEPTED
    stamps = _stamps(client, "ATTITUDE", 5)
    assert all(b - a in (240, 260) for a, b in zip(stamps, stamps[1:], strict=False)), stamps
    assert stamps[-1] - stamps[0] == 1000

    for params in ((mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000), (attitude, -2), (attitude, NAN), (12345, 1000)):
        assert client.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, *params).result == DENIED, params


def test_speedup_runs_simulation_time_faster(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    """Loosely, over loopback: at speedup 20 the vehicle's clock runs many times faster than the wall clock (the
    exact pacing is checked with a fake wall clock in the two tests below)."""
    vehicle = vehicle_serve(speedup=20.0)
    client = vehicle_connect(vehicle.url)
    first = client.recv_match("GLOBAL_POSITION_INT")
    assert first is not None
    t0 = time.monotonic()
    last = client.recv_match("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms >= first.time_boot_ms + 10_000)
    wall = time.monotonic() - t0
    assert last is not None, "10 s of simulation time did not pass within 5 s of wall time"
    sim = (last.time_boot_ms - first.time_boot_ms) / 1000.0
    assert 20.0 / 4 <= sim / wall <= 20.0 * 2, (sim, wall)  # 0.5 s expected; a busy machine may take longer
    vehicle.stop()
    assert vehicle.sim_time_s == pytest.approx(vehicle.state.time_s, abs=1e-6)  # ticks and backend agree


class _FakeWall:
    """A wall clock for ``Vehicle.run``: advanced only by the (patched) socket poll and by a slow backend."""

    def __init__(self) -> None:
        self.t0 = self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    @property
    def elapsed(self) -> float:
        return self.t - self.t0


def _run_on_fake_wall(monkeypatch: pytest.MonkeyPatch, backend: Any, speedup: float, wall_s: float,
                      tick_cost: float = 0.0) -> tuple[Vehicle, list[tuple[float, float]]]:
    """``Vehicle.run`` for ``wall_s`` fake wall seconds: the socket poll waits by advancing the fake clock, and each
    backend step costs ``tick_cost`` ticks' worth of wall time. Returns the vehicle and (wall s, sim s) at each
    poll."""
    wall = _FakeWall()
    monkeypatch.setattr(vehicle_module, "time", SimpleNamespace(monotonic=wall.monotonic))
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(backend, initial, setpoint, listen="tcp:127.0.0.1:0", speedup=speedup)
    wall_period = 1.0 / (vehicle.tick_hz * speedup)
    if tick_cost:
        step = backend.step

        def slow_step(dt: float) -> Any:
            wall.t += tick_cost * wall_period
            return step(dt)

        backend.step = slow_step
    polls: list[tuple[float, float]] = []

    def poll(timeout_s: float) -> None:
        assert 0.0 <= timeout_s <= 0.05  # never waits longer than a poll
        polls.append((wall.elapsed, vehicle.sim_time_s))
        wall.t += max(timeout_s, 1e-6)
        if wall.elapsed >= wall_s:
            vehicle.request_stop()

    monkeypatch.setattr(vehicle.endpoint, "poll", poll)
    vehicle.run()
    return vehicle, polls


@pytest.mark.parametrize("speedup", [0.5, 20.0])
def test_run_keeps_simulation_time_at_speedup_times_wall_time(
    monkeypatch: pytest.MonkeyPatch, vehicle_stub_backend: Callable[[], Any], speedup: float
) -> None:
    vehicle, polls = _run_on_fake_wall(monkeypatch, vehicle_stub_backend(), speedup, wall_s=2.0)
    dt = vehicle.dt_s
    assert vehicle.sim_time_s == pytest.approx(2.0 * speedup, abs=2 * dt)
    # Whenever it waits for the sockets, simulation time is where the wall clock says, at most a tick behind.
    assert all(-1e-9 <= wall * speedup - sim <= dt * 1.01 for wall, sim in polls), max(
        wall * speedup - sim for wall, sim in polls)
    assert vehicle.sim_time_s == pytest.approx(vehicle.state.time_s, abs=1e-6)
    assert vehicle.urls == []  # run() closed its socket


def test_run_drops_the_backlog_when_the_host_cannot_keep_up(
    monkeypatch: pytest.MonkeyPatch, vehicle_stub_backend: Callable[[], Any], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="sim.vehicle")
    speedup = 20.0
    # Every tick takes twice its share of wall time: simulation time runs at about half the speedup.
    vehicle, polls = _run_on_fake_wall(monkeypatch, vehicle_stub_backend(), speedup, wall_s=3.0, tick_cost=2.0)
    ratio = vehicle.sim_time_s / 3.0
    assert 0.4 * speedup <= ratio <= 0.55 * speedup, ratio
    assert [r.getMessage() for r in caplog.records if "keep up" in r.getMessage()] == [
        "cannot keep up with speedup 20; running slower"]  # once
    # Never in bursts: between two polls of the sockets at most one batch (20 ms of wall time's ticks).
    batch = int(0.02 * vehicle.tick_hz * speedup) * vehicle.dt_s
    assert max(b - a for (_, a), (_, b) in zip(polls, polls[1:], strict=False)) <= batch + 1e-9


def test_run_restarts_its_clock_after_a_reboot(monkeypatch: pytest.MonkeyPatch,
                                               vehicle_stub_backend: Callable[[], Any],
                                               caplog: pytest.LogCaptureFixture) -> None:
    """A reboot in the middle of run(): the clock starts again at 0 and keeps pace with the (fake) wall clock from
    there, without taking the jump back for a host that cannot keep up."""
    caplog.set_level(logging.WARNING, logger="sim.vehicle")
    wall = _FakeWall()
    monkeypatch.setattr(vehicle_module, "time", SimpleNamespace(monotonic=wall.monotonic))
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    speedup = 20.0
    vehicle = Vehicle(vehicle_stub_backend(), initial, setpoint, listen="tcp:127.0.0.1:0", speedup=speedup)
    peer = MemoryPeer()
    vehicle.attach(peer)
    gcs = _gcs()
    reboot = gcs.command_long_encode(1, 1, REBOOT, 0, 1, 0, 0, 0, 0, FORCE_REBOOT_MAGIC, 0).pack(gcs)
    before: list[float] = []

    def poll(timeout_s: float) -> None:
        wall.t += max(timeout_s, 1e-6)
        if not before and wall.elapsed >= 1.0:
            before.append(vehicle.sim_time_s)
            vehicle.feed(peer, reboot)
        if wall.elapsed >= 2.0:
            vehicle.request_stop()

    monkeypatch.setattr(vehicle.endpoint, "poll", poll)
    vehicle.run()
    assert before[0] == pytest.approx(1.0 * speedup, abs=0.1) and vehicle.endpoint.reboots == 1
    assert vehicle.sim_time_s == pytest.approx(1.0 * speedup, abs=2 * vehicle.dt_s)  # 1 wall s since the reboot
    assert not [r for r in caplog.records if "keep up" in r.getMessage()]


def test_reboot_over_loopback(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    """Link.reboot: refused without force, accepted with it; on the wire time_boot_ms starts again from 0, the
    heartbeat says FBWA again, and the vehicle serves on at its speed-up."""
    vehicle = vehicle_serve(speedup=10.0)
    watcher = vehicle_connect(vehicle.url)
    with Link.open(vehicle.url, timeout_s=WAIT_S) as link:
        link.wait_heartbeat(timeout_s=WAIT_S)
        assert link.set_mode("GUIDED").ok
        before = link.wait_state(min_sim_time_s=3.0, timeout_s=WAIT_S)
        refused = link.reboot()
        assert (refused.command, refused.result) == ("MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN", "FAILED")
        assert vehicle.mode == PlaneMode.GUIDED
        watcher.clear()
        accepted = link.reboot(force=True)
        assert accepted.ok, accepted
    assert vehicle.endpoint.reboots == 1
    after = watcher.recv_match("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms < before.sim_time_s * 1000)
    assert after is not None, "time_boot_ms did not start again after the reboot"
    assert watcher.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.FBWA) is not None
    assert watcher.recv_match("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms >= 5000) is not None
    # A fresh link after the reboot flies the restarted vehicle.
    with Link.open(vehicle.url, timeout_s=WAIT_S) as link:
        link.wait_heartbeat(timeout_s=WAIT_S)
        assert link.set_mode("GUIDED").ok
        first = link.wait_state(timeout_s=WAIT_S)
        assert link.wait_state(min_sim_time_s=first.sim_time_s + 2.0, timeout_s=WAIT_S).mode == "GUIDED"


def test_reconnect_and_two_clients(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve()
    a = vehicle_connect(vehicle.url)
    assert a.recv_match("HEARTBEAT") is not None
    a.close()
    b = vehicle_connect(vehicle.url)
    c = vehicle_connect(vehicle.url)
    assert b.recv_match("HEARTBEAT") is not None and c.recv_match("HEARTBEAT") is not None
    assert b.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    # The ack goes to the sender only; telemetry (the new mode) to both.
    assert c.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.GUIDED) is not None
    assert not any(m.get_type() == "COMMAND_ACK" for m in c.messages)
    # A client vanishing mid-frame does not disturb the next one.
    b.send_bytes(b"\xfd\x20\x00")
    b.close()
    d = vehicle_connect(vehicle.url)
    assert d.command_long(mavlink.MAV_CMD_GET_HOME_POSITION).result == ACCEPTED


def test_udp_listen(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve(listen=["udpin:127.0.0.1:0", "tcp:127.0.0.1:0"])
    assert vehicle.urls[0].startswith("udp:127.0.0.1:") and vehicle.urls[1].startswith("tcp:127.0.0.1:")
    client = vehicle_connect(vehicle.urls[0])
    # It has not heard from us yet: nothing comes while two heartbeat periods of simulation time pass.
    t0 = vehicle.sim_time_s
    _wait_until(lambda: vehicle.sim_time_s >= t0 + 2.5, "2.5 s of simulation time")
    assert client.recv_match("HEARTBEAT", timeout=0.1) is None and client.messages == []
    client.send(client.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    assert client.recv_match("HEARTBEAT") is not None
    assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
    tcp = vehicle_connect(vehicle.urls[1])
    assert tcp.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.GUIDED) is not None


def test_stop_closes_the_port(vehicle_serve: Serve) -> None:
    vehicle = vehicle_serve()
    port = vehicle.port
    vehicle.stop()
    assert not vehicle.running
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()


# --- python -m sim -------------------------------------------------------------------------------------------


def _run_sim(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "args",
    [
        ["--model", "bogus"],
        ["--model", "kinematic", "--listen", "udpout:127.0.0.1:14550"],
        ["--model", "kinematic", "--speedup", "0"],
        ["--model", "kinematic", "--speedup", "nan"],
        ["--model", "kinematic", "--start", "XX"],
        ["--model", "kinematic", "--seed", "one"],
        ["--no-such-flag"],
    ],
)
def test_cli_bad_arguments(args: list[str]) -> None:
    result = _run_sim(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stdout == ""


@pytest.mark.slow
def test_cli_serves_and_stops_on_sigterm(vehicle_connect: Connect) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim",
            "--model",
            "kinematic",
            "--listen",
            "tcp:127.0.0.1:0",
            "--start",
            "N",
            "--speedup",
            "5",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()  # readline returns at EOF too, if the process died
        assert line.startswith("listening tcp:127.0.0.1:"), (line, proc.stderr.read() if proc.stderr else "")
        client = vehicle_connect(line.split()[1])
        gpi = client.recv_match("GLOBAL_POSITION_INT")
        assert gpi is not None and gpi.lat > airfield.THRESHOLD_08_LAT_DEG * 1e7  # the N start is north
        assert client.command_long(SET_MODE, CUSTOM, PlaneMode.GUIDED).result == ACCEPTED
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10.0)
