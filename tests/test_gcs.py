"""Ground stations (app/gcs.py, app/restream.py, mav/station.py, mav/mission.py): the pieces in memory, then
MAVProxy as the station of ``fly --gcs`` and ``replay --gcs``, and a station that takes control with
``mode LOITER``.

The MAVProxy tests read MAVProxy's own telemetry log (.tlog, every message it received and sent, stamped with
its wall clock in microseconds) with pymavlink's log reader, and the flight's MCAP with logs.reader.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from app.gcs import GroundStation, path_waypoints, rule_value_names
from core import airfield
from logs.reader import read_flight
from logs.sink import telemetry_of
from mav.messages import SEVERITY, MAVMessage, frame_seq, resequence, value_names
from mav.mission import DEFAULT_HOME, MissionServer, Waypoint
from mav.plane import StateDecoder, custom_mode_of, requested_mode, telemetry_message, vehicle_heartbeat
from mav.station import StationBridge, StationStream
from planner.flight import EVENT_MODE_CHANGE, DecisionRecord, EventRecord

REPO = Path(__file__).resolve().parent.parent
GUIDED = mavlink.PLANE_MODE_GUIDED
LOITER = mavlink.PLANE_MODE_LOITER
#: Wall seconds any one wait of the process tests may take.
WAIT_S = 30.0
needs_mavproxy = pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
#: What ``app.restream`` sends of each recorded /vehicle/state sample, in this order.
REPLAYED = ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "GPS_RAW_INT")


def heartbeat(mode: int) -> MAVMessage:
    """An armed ArduPlane's HEARTBEAT in ``mode`` (what the old ``app.gcs.heartbeat`` made: always armed)."""
    return vehicle_heartbeat(mode, armed=True)


# --- in memory -----------------------------------------------------------------------------------------------


def _codec(system: int = 1, component: int = 1) -> Any:
    return mavlink.MAVLink(None, srcSystem=system, srcComponent=component)


def _wire(msg: Any, system: int = 1, component: int = 1, seq: int = 0) -> Any:
    """``msg`` as received: packed by (system, component) with sequence ``seq``, then decoded."""
    enc = _codec(system, component)
    enc.seq = seq
    return _codec().decode(bytearray(msg.pack(enc)))


def _decode_all(frames: list[bytes]) -> list[Any]:
    dec = _codec(9, 9)
    return [dec.decode(bytearray(f)) for f in frames]


def test_resequence_renumbers_with_a_valid_crc() -> None:
    hud = mavlink.MAVLink_vfr_hud_message(30.0, 31.0, 90, 0, 600.0, 0.0)  # trailing zeros: a truncated payload
    frame = bytes(_wire(hud, seq=5).get_msgbuf())
    out = resequence(frame, 300)
    assert out is not None and frame_seq(out) == 300 % 256
    back = _codec().decode(bytearray(out))  # raises on a bad CRC
    assert back.get_seq() == 44 and back.to_dict() == hud.to_dict()
    assert (back.get_srcSystem(), back.get_srcComponent()) == (1, 1)
    assert out[:4] == frame[:4] and out[5:-2] == frame[5:-2]  # only the sequence and the CRC differ

    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = heartbeat(GUIDED)
    frame1 = bytes(hb.pack(v1, force_mavlink1=True))
    assert frame1[0] == mavlink.PROTOCOL_MARKER_V1
    back1 = _codec().decode(bytearray(resequence(frame1, 7) or b""))
    assert back1.get_seq() == 7 and back1.custom_mode == GUIDED

    signed = bytearray(frame)
    signed[2] |= mavlink.MAVLINK_IFLAG_SIGNED
    assert resequence(bytes(signed), 1) is None
    assert resequence(frame[:-1], 1) is None
    assert resequence(b"\x00" * 20, 1) is None


@dataclass
class _Sink:
    """Stands in for the station Link: keeps what is sent, hears nothing."""

    name: str = "sink"
    frames: list[bytes] = field(default_factory=list)
    callbacks: list[Any] = field(default_factory=list)
    closed: bool = False

    def send_bytes(self, data: bytes) -> None:
        self.frames.append(bytes(data))

    def on_message(self, callback: Any) -> None:
        self.callbacks.append(callback)

    def close(self) -> None:
        self.closed = True


def test_station_stream_keeps_one_sequence_for_the_vehicle() -> None:
    sink = _Sink()
    stream = StationStream(sink, (1, 1))  # type: ignore[arg-type]
    hud = mavlink.MAVLink_vfr_hud_message(30.0, 31.0, 90, 10, 600.0, 1.0)
    other = _wire(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), system=255, component=190, seq=99)
    try:
        stream.forward(_wire(hud, seq=254))
        stream.send(mavlink.MAVLink_statustext_message(6, b"ours", 0, 0))
        stream.forward(_wire(hud, seq=255))
        stream.forward(other)
        stream.send(mavlink.MAVLink_statustext_message(6, b"ours again", 0, 0))
        stream.forward(_wire(hud, seq=0))
        stream.forward(_wire(hud, seq=2))  # the vehicle lost frame 1: the station must see that gap
        assert stream.flush(2.0)
    finally:
        stream.close()
    msgs = _decode_all(sink.frames)
    mine = [m for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
    assert [m.get_type() for m in mine] == ["VFR_HUD", "STATUSTEXT", "VFR_HUD", "STATUSTEXT", "VFR_HUD", "VFR_HUD"]
    assert [m.get_seq() for m in mine] == [254, 255, 0, 1, 2, 4]
    assert all(m.to_dict() == hud.to_dict() for m in mine if m.get_type() == "VFR_HUD")
    assert sink.frames[3] == bytes(other.get_msgbuf())  # another component's frame passes byte for byte


def _req(kind: str, seq: int = 0, src: tuple[int, int] = (255, 190), target: int = 1) -> Any:
    if kind == "list":
        msg = mavlink.MAVLink_mission_request_list_message(target, 1, 0)
    elif kind == "int":
        msg = mavlink.MAVLink_mission_request_int_message(target, 1, seq, 0)
    elif kind == "float":
        msg = mavlink.MAVLink_mission_request_message(target, 1, seq, 0)
    else:
        msg = mavlink.MAVLink_mission_ack_message(target, 1, mavlink.MAV_MISSION_ACCEPTED, 0)
    return _wire(msg, *src)


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_mission_server_download_of_the_planned_path() -> None:
    sent: list[Any] = []
    clock = _Clock()
    server = MissionServer(sent.append, 1, timeout_s=2.0, clock=clock)
    assert not server.handle(_req("list"))  # no plan yet: the vehicle's own mission answers
    path = [Waypoint(40.70 + 0.001 * i, -80.0, 700.0 + i) for i in range(3)]
    server.offer(path)  # nobody to push to
    assert sent == []
    assert server.handle(_req("list"))
    (count,) = sent
    assert count.get_type() == "MISSION_COUNT" and count.count == 4
    assert (count.target_system, count.target_component) == (255, 190)
    assert not server.handle(_req("int", 1, src=(255, 230)))  # another station's request is not ours
    for seq, kind in ((0, "int"), (1, "float"), (2, "int"), (3, "int")):
        assert server.handle(_req(kind, seq))
    items = sent[1:]
    # Changed on purpose with the move to mav.mission: the (deprecated) MISSION_REQUEST of item 1 is answered with
    # a MISSION_ITEM (float degrees), as the mission protocol says and the vehicle always did; it used to get a
    # MISSION_ITEM_INT like the MISSION_REQUEST_INTs.
    assert [m.get_type() for m in items] == ["MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ITEM_INT",
                                             "MISSION_ITEM_INT"]
    assert [m.seq for m in items] == [0, 1, 2, 3]
    home = items[0]
    assert home.frame == mavlink.MAV_FRAME_GLOBAL_INT
    assert (home.x, home.y) == (round(DEFAULT_HOME.lat_deg * 1e7), round(DEFAULT_HOME.lon_deg * 1e7))
    assert home.z == pytest.approx(DEFAULT_HOME.alt_m_msl, abs=1e-3)
    for m, wp in zip(items[1:], path, strict=True):
        assert m.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and m.command == mavlink.MAV_CMD_NAV_WAYPOINT
        if m.get_type() == "MISSION_ITEM":
            assert (m.x, m.y) == (pytest.approx(wp.lat_deg, abs=1e-7), pytest.approx(wp.lon_deg, abs=1e-7))
            wired = _wire(m)  # float32 on the wire: about 1e-6 degrees
            assert (wired.x, wired.y) == (pytest.approx(wp.lat_deg, abs=1e-5), pytest.approx(wp.lon_deg, abs=1e-5))
        else:
            assert (m.x, m.y) == (round(wp.lat_deg * 1e7), round(wp.lon_deg * 1e7))
        assert m.z == pytest.approx(wp.alt_m_msl - DEFAULT_HOME.alt_m_msl, abs=1e-3)
        assert (m.target_system, m.target_component, m.mission_type) == (255, 190, 0)
    assert server.served == 1 and server.active
    assert server.handle(_req("ack"))
    assert not server.active and server.acked == 1
    assert not server.handle(_req("int", 1))  # after the ack, requests go to the vehicle again
    sent.clear()
    assert server.handle(_req("list"))
    assert server.handle(_req("int", 9))  # past the end: refused, transfer over
    assert sent[-1].get_type() == "MISSION_ACK" and sent[-1].type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    assert not server.active


def test_mission_server_push_gives_up_quietly() -> None:
    sent: list[Any] = []
    clock = _Clock()
    server = MissionServer(sent.append, 1, timeout_s=2.0, clock=clock)
    first = [Waypoint(40.7, -80.0, 700.0)]
    server.offer(first, push_to=(255, 190))
    assert [m.get_type() for m in sent] == ["MISSION_COUNT"] and sent[0].count == 2
    second = [Waypoint(40.71, -80.0, 710.0), Waypoint(40.72, -80.0, 720.0)]
    server.offer(second, push_to=(255, 190))  # a transfer runs: pushed when it is over
    clock.t += 1.9
    server.tick()
    assert len(sent) == 1 and server.active
    clock.t += 0.2  # the station never asked
    server.tick()
    assert [m.get_type() for m in sent] == ["MISSION_COUNT", "MISSION_COUNT"] and sent[1].count == 3
    assert server.pushes == 2 and server.served == 0
    assert server.handle(_req("int", 2))
    assert sent[-1].x == round(40.72 * 1e7)


def commanded_mode(msg: Any, system_id: int) -> int | None:
    """The ArduPlane mode a station's message asks ``system_id`` for (what the old ``app.gcs.commanded_mode``
    returned): ``mav.plane.requested_mode`` then ``custom_mode_of``, as ``mav.station.StationBridge`` reads it."""
    request = requested_mode(msg, system_id)
    return None if request is None else custom_mode_of(*request)


def test_commanded_mode_reads_set_mode_and_do_set_mode() -> None:
    custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    long = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, custom, LOITER, 0, 0, 0, 0, 0)
    assert commanded_mode(_wire(long, 255, 230), 1) == LOITER
    cint = mavlink.MAVLink_command_int_message(0, 0, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, custom, 11, 0, 0, 0, 0,
                                               0.0)
    assert commanded_mode(_wire(cint, 255, 190), 1) == 11
    set_mode = mavlink.MAVLink_set_mode_message(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    assert commanded_mode(_wire(set_mode, 255, 190), 1) == GUIDED
    other = mavlink.MAVLink_command_long_message(2, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, custom, LOITER, 0, 0, 0, 0, 0)
    assert commanded_mode(_wire(other, 255, 190), 1) is None  # another vehicle
    no_custom = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, LOITER, 0, 0, 0, 0, 0)
    assert commanded_mode(_wire(no_custom, 255, 190), 1) is None
    speed = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 0, 30, 0, 0, 0, 0, 0)
    assert commanded_mode(_wire(speed, 255, 190), 1) is None
    # requested_mode passes the values as received; custom_mode_of judges them.
    assert requested_mode(_wire(no_custom, 255, 190), 1) == (0.0, float(LOITER))
    assert requested_mode(_wire(speed, 255, 190), 1) is None
    for bad in ((math.nan, LOITER), (custom, 2.5), (custom, math.inf), (256.0, LOITER), (-1.0, LOITER)):
        assert custom_mode_of(*bad) is None, bad
    assert custom_mode_of(custom, 99) == 99  # not an ArduPlane mode, but a valid request: the vehicle judges it


def test_value_names_fit_mavlink() -> None:
    names = rule_value_names(["landing", "landing_x", "takeoff climb", "rho"])
    assert names["landing"] == "rho_landin"
    assert all(len(n) <= 10 for n in names.values())
    assert len(set(names.values()) | {"rho"}) == 5  # distinct, and none is the combined value's name
    assert names["takeoff climb"] == "rho_takeof"
    # The generic form in mav.messages: any prefix, names already taken are avoided too.
    generic = value_names(["a b", "a_b", "landing", "landing_x"], "x_", taken={"x_a_b", "x_landing"})
    assert generic["landing"] == "x_landing1" and len(set(generic.values())) == 4
    assert all(n.startswith("x_") and len(n) <= 10 and n not in {"x_a_b", "x_landing"} for n in generic.values())


class _FakeVehicleLink(_Sink):
    vehicle = (1, 1)


@dataclass
class _Result:
    action: int


def _decision(step: int, sim_time_s: float, primitive: str, predicted: np.ndarray,
              flown: dict[str, float]) -> DecisionRecord:
    return DecisionRecord(step=step, sim_time_s=sim_time_s, result=_Result(1),  # type: ignore[arg-type]
                          primitive=primitive, start=predicted[0], predicted=predicted, flown_robustness=flown,
                          children_robustness={})


def test_ground_station_forwards_and_a_mode_change_takes_control() -> None:
    vehicle, station = _FakeVehicleLink(name="vehicle"), _Sink(name="station")
    stops: list[str] = []
    gs = GroundStation(StationBridge(vehicle, station), rules=["landing"])  # type: ignore[arg-type]
    gs.bind(stops.append)
    (from_vehicle,), (from_station,) = vehicle.callbacks, station.callbacks
    try:
        from_vehicle(_wire(heartbeat(GUIDED), seq=10))
        from_station(_wire(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190))
        rds = mavlink.MAVLink_request_data_stream_message(1, 1, 0, 4, 1)
        from_station(_wire(rds, 255, 190))  # not forwarded: the planner sets the rates
        predicted = np.column_stack([np.linspace(-5000, -4400, 20), np.full(20, -3000.0), np.full(20, 700.0),
                                     np.zeros(20), np.full(20, 36.0), np.zeros(20)])
        gs.on_decision(_decision(2, 40.0, "70kt/0fpm/L45", predicted, {"landing": -12.4}))
        assert gs.bridge.stream.flush(2.0)
        got = _decode_all(station.frames)
        kinds = [m.get_type() for m in got]
        assert kinds[:2] == ["HEARTBEAT", "STATUSTEXT"]
        assert got[1].text == "step 3: 70kt/0fpm/L45 rho -12 m"
        values = {m.name: m.value for m in got if m.get_type() == "NAMED_VALUE_FLOAT"}
        assert values == {"rho": pytest.approx(-12.4), "rho_landin": pytest.approx(-12.4)}
        # No vehicle clock seen yet (a heartbeat carries none): stamped with the decision's simulation time.
        assert {m.time_boot_ms for m in got if m.get_type() == "NAMED_VALUE_FLOAT"} == {40_000}
        (count,) = [m for m in got if m.get_type() == "MISSION_COUNT"]
        assert count.count == 21 and (count.target_system, count.target_component) == (255, 190)
        assert vehicle.frames and _decode_all(vehicle.frames)[0].get_type() == "HEARTBEAT"  # the station's

        guided = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                      mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0)
        from_station(_wire(guided, 255, 190))
        assert stops == []
        loiter = _wire(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER,
                                                            0, 0, 0, 0, 0), 255, 190)
        from_station(loiter)
        assert stops == ["ground station switched to LOITER"]
        assert vehicle.frames[-1] == bytes(loiter.get_msgbuf())  # the command still reaches the vehicle
        from_vehicle(_wire(heartbeat(LOITER), seq=11))
        assert stops == ["ground station switched to LOITER"]  # told once
        from_station(_req("list"))  # the station may fetch the vehicle's own mission again
        assert _decode_all(vehicle.frames[-1:])[0].get_type() == "MISSION_REQUEST_LIST"
        assert [m.get_type() for m in _decode_all(vehicle.frames)].count("REQUEST_DATA_STREAM") == 0

        # Flight events reach the station as STATUSTEXT; a take-over is a warning.
        gs.on_event(EventRecord(41.0, EVENT_MODE_CHANGE, "ground station switched to LOITER"))
        assert gs.bridge.stream.flush(2.0)
        (event,) = [m for m in _decode_all(station.frames) if m.get_type() == "STATUSTEXT"
                    and m.text.startswith("planner: ")]
        assert (event.text, event.severity) == ("planner: ground station switched to LOITER", SEVERITY["WARNING"])
    finally:
        gs.close()
    assert station.closed and gs.bridge.closed


def test_vehicle_leaving_guided_stops_the_planner_once_it_was_guided() -> None:
    vehicle, station = _FakeVehicleLink(name="vehicle"), _Sink(name="station")
    stops: list[str] = []
    gs = GroundStation(StationBridge(vehicle, station), ["a"])  # type: ignore[arg-type]
    (from_vehicle,) = vehicle.callbacks
    try:
        from_vehicle(_wire(heartbeat(mavlink.PLANE_MODE_FLY_BY_WIRE_A)))  # before the planner took over
        from_vehicle(_wire(heartbeat(GUIDED)))
        from_vehicle(_wire(heartbeat(mavlink.PLANE_MODE_RTL)))
        gs.bind(stops.append)  # a stop that came before bind is told at bind
        assert stops == ["the vehicle left GUIDED for RTL"] and gs.takeover_reason == stops[0]
    finally:
        gs.close()


def test_replayed_telemetry_decodes_to_the_recorded_state() -> None:
    x, y, alt = -3000.0, 1500.0, 650.0
    lat, lon, _ = airfield.runway_to_geodetic(x, y, alt)
    state = {"sim_time_s": 12.5, "x_m": x, "y_m": y, "alt_m_msl": alt, "lat_deg": float(lat), "lon_deg": float(lon),
             "heading_deg": 75.0, "course_deg": 80.0, "airspeed_m_s": 46.3, "groundspeed_m_s": 44.0,
             "vs_m_s": -2.5, "roll_deg": 20.0, "pitch_deg": -3.0, "mode": "GUIDED"}
    decoder = StateDecoder()
    decoder.feed(_wire(heartbeat(GUIDED)))
    sample = telemetry_of(state)
    assert sample is not None and sample.mode == "GUIDED"
    msgs = [_wire(telemetry_message(name, sample)) for name in REPLAYED]
    assert [m.get_type() for m in msgs] == ["GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "GPS_RAW_INT"]
    for m in msgs[1:]:
        decoder.feed(m)
    t = decoder.feed(msgs[0])
    assert t is not None
    s = t.state
    assert t.sim_time_s == pytest.approx(12.5) and t.mode == "GUIDED" and t.armed
    assert (s.x_m, s.y_m, s.alt_m_msl) == (pytest.approx(x, abs=0.05), pytest.approx(y, abs=0.05),
                                           pytest.approx(alt, abs=1e-3))
    assert s.heading_deg == pytest.approx(75.0) and s.course_deg == pytest.approx(80.0, abs=0.05)
    assert s.groundspeed_m_s == pytest.approx(44.0, abs=0.01) and s.vs_m_s == pytest.approx(-2.5)
    assert s.airspeed_m_s == pytest.approx(46.3, abs=1e-4)
    assert math.degrees(s.roll_rad) == pytest.approx(20.0, abs=1e-4)
    assert msgs[0].relative_alt == round((alt - airfield.FIELD_ELEVATION_M) * 1000)
    assert telemetry_of({**state, "lat_deg": None}) is None  # no position: nothing to send


def test_path_waypoints_are_the_runway_points() -> None:
    pts = np.array([[0.0, 0.0, airfield.FIELD_ELEVATION_M], [airfield.RUNWAY_LENGTH_M, 0.0, 500.0]])
    a, b = path_waypoints(pts)
    assert (a.lat_deg, a.lon_deg) == (pytest.approx(airfield.THRESHOLD_08_LAT_DEG, abs=1e-7),
                                      pytest.approx(airfield.THRESHOLD_08_LON_DEG, abs=1e-7))
    assert (b.lat_deg, b.lon_deg) == (pytest.approx(airfield.THRESHOLD_26_LAT_DEG, abs=1e-6),
                                      pytest.approx(airfield.THRESHOLD_26_LON_DEG, abs=1e-6))
    assert b.alt_m_msl == pytest.approx(500.0)
    with pytest.raises(ValueError, match="shape"):
        path_waypoints(np.zeros((3, 4)))


def _synthetic_flight(path: Path, seconds: float = 30.0) -> None:
    """A recording of ``seconds`` of straight flight at 10 Hz with one decision at its middle."""
    from logs import topics
    from logs.recorder import Recorder

    with Recorder(path) as rec:
        for k in range(int(seconds * 10) + 1):
            t = 100.0 + k / 10
            x, y, alt = -6000.0 + 40.0 * (t - 100.0), -2000.0, 700.0
            lat, lon, _ = airfield.runway_to_geodetic(x, y, alt)
            rec.state(topics.state_message(sim_time_s=t, x_m=x, y_m=y, alt_m_msl=alt, lat_deg=float(lat),
                                           lon_deg=float(lon), heading_deg=70.0, course_deg=70.0,
                                           airspeed_m_s=40.0, groundspeed_m_s=40.0, vs_m_s=0.0, roll_deg=0.0,
                                           pitch_deg=0.0, mode="GUIDED"))
            if k == int(seconds * 5):
                rec.robustness({"step": 0, "sim_time_s": t, "flown": {"landing": -50.0}, "children": {}})
                rec.write("/planner/decision", {
                    "step": 0, "sim_time_s": t, "primitive": {"index": 0, "name": "70kt/0fpm/S0"}, "visits": [1],
                    "q": [0.0], "prior": [1.0], "h": [0.0], "simulations": 1, "planning_wall_s": 0.01,
                    "budget": {"simulations": 1, "seconds": None}, "planned_from": [x, y, alt],
                    "predicted_path": [[x + 40.0 * i, y, alt] for i in range(1, 21)]})


def test_restream_is_bounded_answers_the_mission_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    from app.restream import restream

    mcap = tmp_path / "flight.mcap"
    _synthetic_flight(mcap)
    got: list[Any] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as station:
        station.bind(("127.0.0.1", 0))
        station.settimeout(0.1)
        url = f"udpout:127.0.0.1:{station.getsockname()[1]}"
        stop = threading.Event()
        asked = threading.Event()

        def listen() -> None:
            codec = _codec(255, 190)
            while not stop.is_set():
                try:
                    data, peer = station.recvfrom(65536)
                except TimeoutError:
                    continue
                for m in codec.parse_buffer(data) or []:
                    got.append(m)
                    if m.get_type() == "STATUSTEXT" and m.text.startswith("step ") and not asked.is_set():
                        asked.set()  # fetch the mission, as a station would
                        station.sendto(_req("list").get_msgbuf(), peer)
                    elif m.get_type() == "MISSION_COUNT":
                        for seq in range(m.count):
                            station.sendto(_req("int", seq).get_msgbuf(), peer)

        reader = threading.Thread(target=listen, daemon=True)
        reader.start()
        try:
            report = restream(mcap, url, 15.0, linger_s=0.5)
        finally:
            stop.set()
            reader.join(2.0)
    assert not report.interrupted and report.decisions == 1 and report.sim_span_s == pytest.approx(30.0)
    assert 2.0 <= report.wall_s < 2.0 + 0.5 + 0.7  # 30 s at 15x, then the linger
    assert 30 <= report.states <= 2.7 * 20 + 1  # at most 20 samples per wall second
    assert report.missions_served == 1
    items = [m for m in got if m.get_type() == "MISSION_ITEM_INT"]
    assert [m.seq for m in items] == list(range(21))
    assert [m.text for m in got if m.get_type() == "STATUSTEXT"][1] == "step 1: 70kt/0fpm/S0 rho -50 m"
    assert {m.get_type() for m in got} >= {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "GPS_RAW_INT",
                                          "NAMED_VALUE_FLOAT"}
    # everything comes from the replayed vehicle (a Link may send one GCS heartbeat of its own at start)
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in got
            if not (m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_GCS)} == {(1, 1)}

    calls = 0

    def interrupting_sleep(s: float) -> None:
        nonlocal calls
        calls += 1
        if calls == 5:
            raise KeyboardInterrupt
        time.sleep(s)

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as station:
        station.bind(("127.0.0.1", 0))
        report = restream(mcap, f"udpout:127.0.0.1:{station.getsockname()[1]}", 1.0, sleep=interrupting_sleep)
    assert report.interrupted and report.wall_s < 1.0


class _FakeClock:
    """Wall time for ``restream``: only its own sleeps advance it (by at least 1 ns, so that no wait can stall)."""

    def __init__(self) -> None:
        self.t0 = self.t = 5000.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0.0
        self.t += max(seconds, 1e-9)


def test_restream_paces_the_recording_at_its_speed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The pacing of ``restream`` on a fake clock: every sample leaves at its recorded time / speed, at most 20 per
    wall second, heartbeats every wall second (the loopback test above and MAVProxy's check it in real time)."""
    import app.restream
    from app.restream import REPLAY_HEARTBEAT_S, REPLAY_MAX_RATE_HZ, restream

    clock = _FakeClock()
    sent: list[tuple[float, Any]] = []

    class RecordingStream(StationStream):
        def send(self, msg: Any) -> None:
            sent.append((clock(), msg))
            super().send(msg)

    monkeypatch.setattr(app.restream, "StationStream", RecordingStream)
    mcap = tmp_path / "flight.mcap"
    _synthetic_flight(mcap)  # 100 .. 130 s at 10 Hz, the decision at 115 s
    speed = 15.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as station:  # a station that never answers
        station.bind(("127.0.0.1", 0))
        report = restream(mcap, f"udpout:127.0.0.1:{station.getsockname()[1]}", speed, linger_s=0.5, clock=clock,
                          sleep=clock.sleep)
    assert not report.interrupted and report.decisions == 1 and report.missions_served == 0
    assert report.wall_s == pytest.approx(30.0 / speed + 0.5, abs=1e-6)  # the span at 15x, then the linger
    wall0, first = sent[0]
    assert wall0 == clock.t0 and first.get_type() == "STATUSTEXT" and first.text == "replay of flight.mcap at 15x"

    def due(sim_time_s: float) -> float:
        return wall0 + (sim_time_s - 100.0) / speed

    positions = [(t, m) for t, m in sent if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(positions) == report.states and 30 <= report.states <= 30.0 / speed * REPLAY_MAX_RATE_HZ + 2
    for t, m in positions:  # each sample leaves when its recorded time comes, with the rest of its sample
        assert t == pytest.approx(due(m.time_boot_ms / 1000.0), abs=1e-6)
    assert positions[-1][1].time_boot_ms == 130_000  # the last sample is always sent
    gaps = [b - a for (a, _), (b, _) in zip(positions[:-2], positions[1:-1], strict=True)]  # the last is exempt
    assert min(gaps) >= 1.0 / REPLAY_MAX_RATE_HZ - 1e-6  # at most 20 samples per wall second
    for name in REPLAYED:
        assert len([m for _, m in sent if m.get_type() == name]) == report.states
    beats = [(t, m) for t, m in sent if m.get_type() == "HEARTBEAT"]
    assert beats[0][0] == wall0 and all(m.custom_mode == GUIDED and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                                        for _, m in beats)
    beat_times = [t for t, _ in beats] + [wall0 + report.wall_s]
    assert max(b - a for a, b in zip(beat_times, beat_times[1:], strict=False)) <= REPLAY_HEARTBEAT_S + 1e-6
    (decision,) = [(t, m) for t, m in sent if m.get_type() == "STATUSTEXT" and m.text.startswith("step ")]
    assert decision[0] == pytest.approx(due(115.0), abs=1e-6) and decision[1].text == "step 1: 70kt/0fpm/S0 rho -50 m"
    values = {m.name: (m.value, m.time_boot_ms) for _, m in sent if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert values == {"rho": (-50.0, 115_000), "rho_landin": (-50.0, 115_000)}


# --- MAVProxy as the station ---------------------------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class _Proc:
    """A child process whose output lines are collected by a thread."""

    def __init__(self, args: list[str], *, cwd: Path, env: dict[str, str] | None = None,
                 stdin: int | IO[Any] | None = subprocess.DEVNULL) -> None:
        self.proc = subprocess.Popen(args, cwd=cwd, env=env, stdin=stdin, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            self._new.put(line)

    def wait_for(self, text: str, timeout_s: float = WAIT_S) -> float:
        """Wait for an output line containing ``text``; return the wall time (time.time()) it was read."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or (self.proc.poll() is not None and self._new.empty()):
                pytest.fail(f"no line with {text!r} within {timeout_s:g} s; output:\n{self.output[-3000:]}")
            try:
                line = self._new.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if text in line:
                return time.time()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait(self, timeout_s: float = WAIT_S) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"process did not end within {timeout_s:g} s; output:\n{self.output[-3000:]}")

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def stop(self) -> None:
        """SIGINT (fly stops its simulator on it), then SIGKILL; by pid only."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)


@pytest.fixture
def mavproxy(tmp_path: Path) -> Iterator[Any]:
    """Factory: MAVProxy listening on a free loopback UDP port, headless, with its own HOME and state dir.
    Returns (process, port, tlog path); stopped after the test."""
    procs: list[_Proc] = []

    def start(commands: str, interactive: bool = False) -> tuple[_Proc, int, Path]:
        home = tmp_path / "mavproxy"
        home.mkdir(exist_ok=True)
        port = _free_udp_port()
        tlog = tmp_path / "station.tlog"
        args = [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}",
                f"--state-basedir={home / 'state'}", f"--logfile={tlog}", f"--cmd=set flushlogs 1;{commands}"]
        if not interactive:
            args.append("--non-interactive")
        p = _Proc(args, cwd=home, env=dict(os.environ, HOME=str(home)),
                  stdin=subprocess.PIPE if interactive else subprocess.DEVNULL)
        procs.append(p)
        p.wait_for("Waiting for heartbeat")  # its UDP port is bound
        return p, port, tlog

    yield start
    for p in procs:
        p.stop()


def _app(*args: str, cwd: Path) -> _Proc:
    return _Proc([sys.executable, "-m", "app", *args], cwd=cwd, env=dict(os.environ, PYTHONPATH=str(REPO)))


def _tlog(path: Path) -> list[Any]:
    """Every message of a MAVProxy telemetry log; ``_timestamp`` is MAVProxy's wall clock (s)."""
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            return out
        if m.get_type() != "BAD_DATA":
            out.append(m)


def _tlog_until(path: Path, done: Any, timeout_s: float = 10.0) -> list[Any]:
    """Read the tlog until ``done(messages)`` holds (MAVProxy writes it from a queue, a little late)."""
    deadline = time.monotonic() + timeout_s
    while True:
        msgs = _tlog(path) if path.exists() else []
        if done(msgs):
            return msgs
        if time.monotonic() > deadline:
            pytest.fail(f"{path.name} did not get the expected messages within {timeout_s:g} s")
        time.sleep(0.2)


def _ended(msgs: list[Any]) -> bool:
    """The flight's last STATUSTEXT is in."""
    return any(m.text.startswith("planner: flight ended") for m in _from(msgs, "STATUSTEXT"))


def _from(msgs: list[Any], kind: str, src: tuple[int, int] = (1, 1)) -> list[Any]:
    return [m for m in msgs if m.get_type() == kind and (m.get_srcSystem(), m.get_srcComponent()) == src]


def _gaps(msgs: list[Any], src: tuple[int, int] = (1, 1)) -> int:
    seqs = [m.get_seq() for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == src]
    return sum(1 for a, b in zip(seqs, seqs[1:], strict=False) if b != (a + 1) % 256)


def _path_points(decisions: list[dict[str, Any]]) -> set[tuple[int, int]]:
    """(lat degE7, lon degE7) of every planned path point of the recorded decisions."""
    out = set()
    for d in decisions:
        lat, lon, _ = airfield.runway_to_geodetic(*np.asarray(d["predicted_path"], dtype=float).T)
        out |= {(round(a * 1e7), round(b * 1e7)) for a, b in zip(lat, lon, strict=True)}
    return out


def _check_mission(msgs: list[Any], decisions: list[dict[str, Any]]) -> None:
    counts = [c.count for c in _from(msgs, "MISSION_COUNT")]
    # home + 20 s of planned path; a station that asks before the first decision gets the vehicle's own (empty)
    # mission, forwarded unchanged
    assert 21 in counts and all(c in (0, 21) for c in counts), counts
    assert 0 not in counts[counts.index(21):], counts  # once there is a plan, the station always gets it
    items = [m for m in _from(msgs, "MISSION_ITEM_INT") if m.seq > 0]
    assert len(items) >= 20
    planned = _path_points(decisions)
    assert {(m.x, m.y) for m in items} <= planned  # each waypoint is a point of a planned path
    assert all(m.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT for m in items)
    for m in items:  # within 15 km of KBTP
        assert abs(m.x * 1e-7 - airfield.THRESHOLD_08_LAT_DEG) < 0.15
        assert abs(m.y * 1e-7 - airfield.THRESHOLD_08_LON_DEG) < 0.2


def _check_robustness(msgs: list[Any], flown: list[dict[str, Any]]) -> None:
    rho = [m.value for m in _from(msgs, "NAMED_VALUE_FLOAT") if m.name == "rho"]
    recorded = [min(v for v in f.values() if v is not None) for f in flown if f]
    assert len(rho) >= 2
    assert all(any(abs(r - v) <= 1e-3 * max(1.0, abs(v)) for v in recorded) for r in rho), (rho, recorded)
    per_rule = {m.name for m in _from(msgs, "NAMED_VALUE_FLOAT")} - {"rho"}
    assert per_rule == {"rho_landin"}


@pytest.mark.slow
@needs_mavproxy
def test_mavproxy_sees_the_vehicle_and_the_plan_on_fly_gcs(tmp_path: Path, mavproxy: Any) -> None:
    station, port, tlog = mavproxy("set param_ftp 0;repeat add 1 wp list")
    mcap = tmp_path / "flight.mcap"
    fly = _app("fly", "--start", "SW", "--goal", "R26", "--speedup", "10", "--max-steps", "3", "--simulations",
               "50", "--log", str(mcap), "--gcs", f"udpout:127.0.0.1:{port}", "--json", cwd=tmp_path)
    try:
        assert fly.wait() == 1, fly.output[-3000:]  # 3 decisions do not reach the runway: timeout
    finally:
        fly.stop()
    out = json.loads(fly.lines[-1])
    assert out["result"] == "timeout" and out["steps"] == 3
    station.wait_for("AP: step 3:", timeout_s=5.0)  # MAVProxy prints the decisions (they come as 1/1)
    msgs = _tlog_until(tlog, _ended)
    station.stop()
    beats = _from(msgs, "HEARTBEAT")
    assert beats and all((b.type, b.autopilot) == (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
                         for b in beats)
    assert any(b.custom_mode == GUIDED for b in beats)
    assert "Mode GUIDED" in station.output
    assert _gaps(msgs) == 0  # our messages did not break the vehicle's sequence
    flight = read_flight(mcap)
    _check_mission(msgs, flight.payloads("/planner/decision"))
    _check_robustness(msgs, [r["flown"] for r in flight.payloads("/rules/robustness")])
    _check_decision_texts(msgs, flight)


def _check_decision_texts(msgs: list[Any], flight: Any) -> None:
    rho = {r["step"]: min(v for v in r["flown"].values() if v is not None)
           for r in flight.payloads("/rules/robustness")}
    wanted = [f"step {d['step'] + 1}: {d['primitive']['name']} rho {rho[d['step']]:.0f} m"
              for d in flight.payloads("/planner/decision")]
    assert [m.text for m in _from(msgs, "STATUSTEXT") if m.text.startswith("step ")] == wanted


@pytest.mark.slow
@needs_mavproxy
def test_mavproxy_sees_a_replayed_flight(tmp_path: Path, mavproxy: Any) -> None:
    mcap = tmp_path / "flight.mcap"
    fly = _app("fly", "--start", "SW", "--goal", "R26", "--speedup", "20", "--max-steps", "2", "--simulations",
               "50", "--log", str(mcap), cwd=tmp_path)
    assert fly.wait() == 1, fly.output[-3000:]
    flight = read_flight(mcap)
    states = flight.payloads("/vehicle/state")
    span = states[-1]["sim_time_s"] - states[0]["sim_time_s"]
    assert span > 30.0

    station, port, tlog = mavproxy("set param_ftp 0;repeat add 1 wp list")
    speed = 10.0
    replay = _app("replay", str(mcap), "--gcs", f"udpout:127.0.0.1:{port}", "--speed", f"{speed:g}", cwd=tmp_path)
    try:
        assert replay.wait(timeout_s=span / speed + 20.0) == 0, replay.output[-3000:]
    finally:
        replay.stop()
    assert "re-streaming done" in replay.output
    station.wait_for("AP: step 2:", timeout_s=5.0)
    msgs = _tlog_until(tlog, _ended)
    station.stop()
    beats = _from(msgs, "HEARTBEAT")
    assert {mavutil.mode_string_v10(b) for b in beats} == {s["mode"] for s in states}
    assert all((b.type, b.autopilot) == (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
               for b in beats)
    positions = _from(msgs, "GLOBAL_POSITION_INT")
    by_time = {round(s["sim_time_s"] * 1000): s for s in states}
    assert len(positions) >= 0.5 * min(len(states), span / speed * 20)
    for p in positions:
        s = by_time[p.time_boot_ms]  # every position sent is a recorded sample
        assert abs(p.lat * 1e-7 - s["lat_deg"]) < 2e-7 and abs(p.lon * 1e-7 - s["lon_deg"]) < 2e-7
        assert abs(p.alt * 1e-3 - s["alt_m_msl"]) < 2e-3
    assert {"ATTITUDE", "VFR_HUD", "GPS_RAW_INT"} <= {m.get_type() for m in msgs if m.get_srcSystem() == 1}
    # About K times real time, as MAVProxy's wall clock saw it (loosely: two busy processes stamp these; the exact
    # pacing is test_restream_paces_the_recording_at_its_speed's)
    wall = positions[-1]._timestamp - positions[0]._timestamp
    sim = (positions[-1].time_boot_ms - positions[0].time_boot_ms) / 1000.0
    assert 0.5 * sim / speed <= wall <= 1.5 * sim / speed + 0.5, (wall, sim / speed)
    assert _gaps(msgs) == 0
    _check_mission(msgs, flight.payloads("/planner/decision"))
    _check_robustness(msgs, [r["flown"] for r in flight.payloads("/rules/robustness")])
    _check_decision_texts(msgs, flight)


@pytest.mark.slow
@needs_mavproxy
def test_station_mode_loiter_stops_the_planner_within_a_second(tmp_path: Path, mavproxy: Any) -> None:
    station, port, tlog = mavproxy("set param_ftp 0", interactive=True)
    mcap = tmp_path / "flight.mcap"
    fly = _app("fly", "--start", "SW", "--goal", "R26", "--speedup", "10", "--max-steps", "8", "--simulations",
               "50", "--log", str(mcap), "--gcs", f"udpout:127.0.0.1:{port}", "--json", cwd=tmp_path)
    try:
        fly.wait_for("step  2")
        station.send("mode LOITER")
        assert fly.wait() == 1, fly.output[-3000:]
    finally:
        fly.stop()
    out = json.loads(fly.lines[-1])
    assert out["result"] == "taken_over" and out["steps"] < 8
    assert "planner stopped: ground station switched to LOITER" in fly.output

    def mode_commands(ms: list[Any]) -> list[Any]:
        return [m for m in _from(ms, "COMMAND_LONG", src=(255, 230)) if m.command == mavlink.MAV_CMD_DO_SET_MODE]

    def acked(ms: list[Any]) -> bool:
        return any(a.command == mavlink.MAV_CMD_DO_SET_MODE and a.result == mavlink.MAV_RESULT_ACCEPTED
                   and (a.target_system, a.target_component) == (255, 230) for a in _from(ms, "COMMAND_ACK"))

    msgs = _tlog_until(tlog, lambda ms: bool(mode_commands(ms)) and acked(ms))  # the vehicle switched
    station.stop()
    commands = mode_commands(msgs)
    assert commands[0].param2 == LOITER
    flight = read_flight(mcap)
    assert not flight.recovered  # the log was finished
    (stop,) = [m for m in flight.messages["/flight/event"] if m.data["kind"] == "mode_change"]
    assert stop.data["message"] == "ground station switched to LOITER"
    latency_s = stop.publish_time_ns / 1e9 - commands[0]._timestamp
    print(f"station command -> planner stopped: {latency_s * 1000:.0f} ms wall")
    assert 0.0 <= latency_s < 1.0, latency_s
    # no setpoint after the station's command
    sent = [m for m in flight.messages["/link/command"] if m.publish_time_ns / 1e9 > commands[0]._timestamp]
    assert sent == []


@pytest.mark.slow
@needs_mavproxy
@pytest.mark.parametrize("station_key", ["staple42", "wrong-key"])
def test_a_signed_flight_takes_the_signing_stations_command_and_refuses_a_wrong_key(
        tmp_path: Path, mavproxy: Any, station_key: str) -> None:
    """``fly --signing-passphrase P --gcs URL``: MAVProxy with ``signing key P`` sees the vehicle and takes control
    with ``mode LOITER``; a station with another key gets nothing it can verify and its mode change is refused."""
    station, port, tlog = mavproxy(f"set param_ftp 0;signing key {station_key}", interactive=True)
    mcap = tmp_path / "flight.mcap"
    fly = _app("fly", "--start", "SW", "--goal", "R26", "--speedup", "10", "--max-steps", "6", "--simulations",
               "50", "--log", str(mcap), "--gcs", f"udpout:127.0.0.1:{port}", "--signing-passphrase", "staple42",
               "--json", cwd=tmp_path)
    try:
        fly.wait_for("step  2")
        station.send("mode LOITER")
        code = fly.wait()
    finally:
        fly.stop()
    station.stop()
    out = json.loads(fly.lines[-1])
    flight = read_flight(mcap)
    kinds = [m.data["kind"] for m in flight.messages["/flight/event"]]
    if station_key == "staple42":
        assert code == 1 and out["result"] == "taken_over" and out["steps"] < 6, fly.output[-3000:]
        assert "planner stopped: ground station switched to LOITER" in fly.output
        assert "mode_change" in kinds
        # MAVProxy verified our frames: it shows the STATUSTEXTs the planner adds (signed as a stream of its own)
        assert "AP: planner: flight ended: taken_over" in station.output
        beats = _from(_tlog(tlog), "HEARTBEAT")
        assert beats and all(b._header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED for b in beats)
        assert "refused by signing" not in fly.output
    else:
        # the station's command never reached the vehicle; the flight ran its course
        assert code == 1 and out["result"] == "timeout" and out["steps"] == 6, fly.output[-3000:]
        assert "mode_change" not in kinds
        assert "ground station: " in fly.output and "frames refused by signing" in fly.output, fly.output[-3000:]
