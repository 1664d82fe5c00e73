"""The planner's MAVLink link (mav/link.py, its decoding in mav/plane.py): decoding and commands in memory, then
against sim.vehicle over loopback."""

from __future__ import annotations

import math
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.errors import ConfigError, LinkError
from core.state import Setpoint, Telemetry
from mav.link import GCS_SYSTEM_ID, PLANNER_COMPONENT_ID, Link
from mav.messages import command_name, result_name
from mav.plane import StateDecoder, mode_name, mode_number
from mav.transport import MemoryTransport
from sim.kinematic_backend import KinematicBackend

Serve = Callable[..., Any]
OpenLink = Callable[..., Link]

GUIDED = 15
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.fixture
def link_open() -> Iterator[OpenLink]:
    """Factory: ``Link.open(url, ...)``; every link is closed after the test."""
    links: list[Link] = []

    def open_link(url: str, timeout_s: float = 5.0, **kwargs: Any) -> Link:
        link = Link.open(url, timeout_s, **kwargs)
        links.append(link)
        return link

    yield open_link
    for link in links:
        link.close()


def _free_port(kind: int) -> int:
    """A loopback port nobody listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def _kinematic_vehicle(serve: Serve, **kwargs: Any) -> Any:
    kwargs.setdefault("speedup", 20.0)
    return serve(backend=KinematicBackend(), **kwargs)


# --- in memory: decoding ---------------------------------------------------------------------------------------


class _Codec:
    """Packs messages as the vehicle (1/1) and parses them back as the link would see them."""

    def __init__(self, system: int = 1, component: int = 1) -> None:
        self.enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self.dec = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=PLANNER_COMPONENT_ID)

    def wire(self, msg: Any) -> Any:
        (out,) = self.dec.parse_buffer(msg.pack(self.enc))
        return out

    def heartbeat(self, custom_mode: int = GUIDED, base_mode: int = ARMED, kind: int = 1, autopilot: int = 3) -> Any:
        return self.wire(self.enc.heartbeat_encode(kind, autopilot, base_mode, custom_mode, 4, 3))

    def hud(self, airspeed: float = 30.5, heading: int = 131) -> Any:
        return self.wire(self.enc.vfr_hud_encode(airspeed, 28.0, heading, 55, 700.0, 1.4))

    def attitude(self, roll: float = 0.2, pitch: float = 0.05) -> Any:
        return self.wire(self.enc.attitude_encode(1000, roll, pitch, 2.3, 0.0, 0.0, 0.0))

    def position(
        self, x: float, y: float, alt: float, vx: int, vy: int, vz: int, hdg: int, time_ms: int = 12_345
    ) -> Any:
        lat, lon, _ = airfield.runway_to_geodetic(x, y, alt)
        return self.wire(
            self.enc.global_position_int_encode(
                time_ms,
                round(float(lat) * 1e7),
                round(float(lon) * 1e7),
                round(alt * 1000),
                round((alt - airfield.FIELD_ELEVATION_M) * 1000),
                vx,
                vy,
                vz,
                hdg,
            )
        )


def test_decoder_assembles_states_from_hand_built_messages() -> None:
    c = _Codec()
    d = StateDecoder()
    pos = c.position(1200.0, -800.0, 700.0, vx=-2000, vy=2000, vz=-150, hdg=13000)
    # No state until a HEARTBEAT, a VFR_HUD and an ATTITUDE have each been seen.
    assert d.feed(pos) is None
    assert d.feed(c.heartbeat()) is None
    assert d.feed(pos) is None
    assert d.feed(c.hud()) is None
    assert d.feed(pos) is None
    assert d.feed(c.attitude()) is None
    t = d.feed(pos)
    assert isinstance(t, Telemetry)
    s = t.state
    assert t.sim_time_s == s.time_s == pytest.approx(12.345)
    assert s.x_m == pytest.approx(1200.0, abs=0.02) and s.y_m == pytest.approx(-800.0, abs=0.02)
    assert s.alt_m_msl == pytest.approx(700.0)
    lat, lon, _ = airfield.runway_to_geodetic(1200.0, -800.0, 700.0)
    assert t.lat_deg == pytest.approx(float(lat), abs=1e-7) and t.lon_deg == pytest.approx(float(lon), abs=1e-7)
    assert s.heading_deg == pytest.approx(130.0)  # GLOBAL_POSITION_INT.hdg wins over VFR_HUD's 131
    assert s.course_deg == pytest.approx(135.0)  # south-east: vx (north) < 0, vy (east) > 0
    assert s.groundspeed_m_s == pytest.approx(math.hypot(20.0, 20.0))
    assert s.vs_m_s == pytest.approx(1.5)  # vz is down-positive
    assert s.airspeed_m_s == pytest.approx(30.5)
    assert (s.roll_rad, s.pitch_rad) == (pytest.approx(0.2), pytest.approx(0.05))
    assert s.throttle == pytest.approx(0.55)  # VFR_HUD.throttle is in percent
    assert (t.mode, t.armed) == ("GUIDED", True)

    # Unknown hdg falls back to VFR_HUD; standing still, the course is the heading; later messages take over.
    d.feed(c.heartbeat(custom_mode=5, base_mode=mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED))
    t2 = d.feed(c.position(0.0, 0.0, 400.0, vx=10, vy=-10, vz=0, hdg=65535))
    assert t2 is not None
    assert (t2.state.heading_deg, t2.state.course_deg) == (pytest.approx(131.0), pytest.approx(131.0))
    assert (t2.mode, t2.armed) == ("FBWA", False)
    # Due west: course 270, and a course just west of north stays in [0, 360).
    t3 = d.feed(c.position(0.0, 0.0, 400.0, vx=0, vy=-3000, vz=0, hdg=35999))
    assert t3 is not None and t3.state.course_deg == pytest.approx(270.0)
    assert t3.state.heading_deg == pytest.approx(359.99)
    t4 = d.feed(c.position(0.0, 0.0, 400.0, vx=3000, vy=-1, vz=0, hdg=0))
    assert t4 is not None and 359.9 < t4.state.course_deg < 360.0
    assert d.feed(c.hud()) is None


def test_names() -> None:
    """Mode, command and result names (URLs: tests/test_transport.py)."""
    assert (mode_name(15), mode_name(0), mode_name(99)) == ("GUIDED", "MANUAL", "MODE_99")
    assert (mode_number("guided"), mode_number("FBWA")) == (15, 5)
    with pytest.raises(ConfigError, match="unknown ArduPlane mode 'HOVER'"):
        mode_number("HOVER")
    assert command_name(43000) == "MAV_CMD_GUIDED_CHANGE_SPEED"
    assert command_name(43002) == "MAV_CMD_GUIDED_CHANGE_HEADING"
    assert (result_name(0), result_name(4), result_name(3)) == ("ACCEPTED", "FAILED", "UNSUPPORTED")
    # PlaneMode names every ArduPlane mode now, not only the simulator's.
    assert (mode_name(1), mode_name(17), mode_number("qhover")) == ("CIRCLE", "QSTABILIZE", 18)
    assert mode_number("MODE_99") == 99


class _MemoryVehicle(MemoryTransport):
    """A socket-free vehicle (system 1/1) on ``mav.transport.MemoryTransport``: answers every command with
    ``answer(msg)`` (None = stay silent)."""

    def __init__(self, answer: Callable[[Any], int | None]) -> None:
        super().__init__("memory", on_send=self._heard)
        self.answer = answer
        self.codec = _Codec()
        self.parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.heard: list[Any] = []  # every message the link sent, with its arrival wall time
        self.times: list[float] = []
        self.lock = threading.Lock()
        self.ack_target: tuple[int, int] | None = None  # None: address acks to the sender

    def push(self, msg: Any) -> None:
        self.deliver(msg.pack(self.codec.enc))

    def _heard(self, data: bytes) -> None:
        for m in self.parser.parse_buffer(data) or []:
            with self.lock:
                self.heard.append(m)
                self.times.append(time.monotonic())
            if m.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                result = self.answer(m)
                if result is not None:
                    ts, tc = self.ack_target or (m.get_srcSystem(), m.get_srcComponent())
                    self.push(self.codec.enc.command_ack_encode(m.command, result, 0, 0, ts, tc))

    def of_type(self, kind: str) -> list[Any]:
        with self.lock:
            return [m for m in self.heard if m.get_type() == kind]

    def times_of(self, kind: str) -> list[float]:
        with self.lock:
            return [t for m, t in zip(self.heard, self.times, strict=True) if m.get_type() == kind]


def _memory_link(vehicle: _MemoryVehicle, **kwargs: Any) -> Link:
    link = Link(vehicle, **kwargs)
    link.start()
    vehicle.push(vehicle.codec.enc.heartbeat_encode(1, 3, ARMED, GUIDED, 4, 3))
    assert link.wait_heartbeat(1.0) == (1, 1)
    return link


def test_commands_in_memory() -> None:
    silent_once: set[int] = set()

    def answer(m: Any) -> int | None:
        if m.command == mavlink.MAV_CMD_GUIDED_CHANGE_HEADING:
            return None  # never acked
        if m.command == mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE and m.command not in silent_once:
            silent_once.add(m.command)  # the first transmission is "lost"; the resend is acked
            return None
        return mavlink.MAV_RESULT_ACCEPTED

    v = _MemoryVehicle(answer)
    link = _memory_link(v)
    try:
        t0 = time.monotonic()
        speed, alt, heading = link.send_setpoint(Setpoint(36.0, 700.0, 2.54, 359.99999999, 3.6), timeout_s=0.8)
        assert time.monotonic() - t0 < 1.0
        assert (speed.command, speed.result) == ("MAV_CMD_GUIDED_CHANGE_SPEED", "ACCEPTED") and speed.ok
        assert speed.latency_s < 0.1
        assert (alt.result, heading.result) == ("ACCEPTED", "TIMEOUT")
        assert speed.acknowledged and alt.acknowledged and not heading.acknowledged and not heading.ok
        assert 0.45 < alt.latency_s < 0.7  # acked after one resend interval
        assert heading.latency_s == pytest.approx(0.8, abs=0.1)
        ints = v.of_type("COMMAND_INT")
        assert [m.command for m in ints[:3]] == [43000, 43001, 43002]  # pipelined: all three at once
        sp, al, hd = ints[:3]
        assert (sp.param1, sp.param2) == (mavlink.SPEED_TYPE_AIRSPEED, 36.0)
        assert (al.frame, al.z, al.param3) == (mavlink.MAV_FRAME_GLOBAL, 700.0, 0.0)  # rate 0: as fast as allowed
        assert (hd.param1, hd.param2, hd.param3) == (mavlink.HEADING_TYPE_HEADING, 0.0, pytest.approx(3.6))
        assert all((m.target_system, m.target_component) == (1, 1) for m in ints)
        assert all((m.get_srcSystem(), m.get_srcComponent()) == (255, 195) for m in ints)

        # Acks for another ground station (255/190) are not ours.
        v.ack_target = (255, 190)
        with pytest.raises(LinkError, match="did not answer the change to mode GUIDED within 0.3 s"):
            link.set_mode("GUIDED", timeout_s=0.3)
        v.ack_target = None
        result = link.set_mode("guided", timeout_s=0.5)
        assert (result.command, result.result) == ("MAV_CMD_DO_SET_MODE", "ACCEPTED")
        last = v.of_type("COMMAND_LONG")[-1]
        assert (last.param1, last.param2) == (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15.0)

        n_sent = len(v.heard)
        with pytest.raises(ConfigError):
            link.set_mode("HOVER")
        # An invalid setpoint cannot be made (Setpoint refuses it, naming the field), so it is never sent.
        for bad, names in (({"airspeed_m_s": math.nan}, r"airspeed_m_s must be finite"),
                           ({"climb_rate_m_s": 0.0}, r"must be positive.*climb_rate_m_s=0\.0"),
                           ({"heading_deg": math.inf}, r"heading_deg must be finite")):
            args: dict[str, float] = dict(
                airspeed_m_s=36.0, alt_m_msl=700.0, climb_rate_m_s=2.0, heading_deg=90.0, max_centripetal_m_s2=1.0
            )
            args.update(bad)
            with pytest.raises(ValueError, match=names):
                link.send_setpoint(Setpoint(**args))
        assert [m.get_type() for m in v.heard[n_sent:] if m.get_type() != "HEARTBEAT"] == []
    finally:
        link.close()
    with pytest.raises(LinkError, match="closed"):
        link.check_alive()


def test_heartbeat_rate_and_vehicle_filter_in_memory() -> None:
    v = _MemoryVehicle(lambda m: mavlink.MAV_RESULT_ACCEPTED)
    link = Link(v, heartbeat_hz=10.0)
    started = time.monotonic()
    link.start()
    try:
        gcs = _Codec(255, 190)
        # A ground station's heartbeat (forwarded, say) does not make it the vehicle.
        v.deliver(
            gcs.enc.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3).pack(gcs.enc)
        )
        with pytest.raises(LinkError, match="no heartbeat from a vehicle at memory within 0.2 s"):
            link.wait_heartbeat(0.2)
        with pytest.raises(LinkError, match="wait_heartbeat"):
            link.set_mode("GUIDED")
        v.push(v.codec.enc.heartbeat_encode(1, 3, ARMED, GUIDED, 4, 3))
        assert link.wait_heartbeat(1.0) == (1, 1)
        c = v.codec
        for msg in (c.enc.vfr_hud_encode(30.0, 30.0, 90, 50, 500.0, 0.0), c.enc.attitude_encode(0, 0, 0, 0, 0, 0, 0)):
            v.push(msg)
        other = _Codec(2, 1)  # another vehicle on the same link: ignored
        v.deliver(other.enc.global_position_int_encode(5000, 0, 0, 0, 0, 0, 0, 0, 0).pack(other.enc))
        lat, lon, _ = airfield.runway_to_geodetic(100.0, 50.0, 500.0)
        v.push(c.enc.global_position_int_encode(7000, round(float(lat) * 1e7), round(float(lon) * 1e7), 500_000, 0,
                                                0, 3000, 0, 9000))  # fmt: skip
        s = link.wait_state(7.0, timeout_s=1.0)
        assert (s.sim_time_s, round(s.state.x_m), round(s.state.y_m), s.state.course_deg) == (7.0, 100, 50, 90.0)
        assert link.latest() == s
        assert link.drain_states() == [s] and link.drain_states() == []
        with pytest.raises(LinkError, match="did not reach simulation time 8.00 s within 0.2 s"):
            link.wait_state(8.0, timeout_s=0.2)

        # 10 Hz of wall time: wait (with a deadline) for eight more, then look at their spacing. The link schedules
        # beat k no earlier than k periods after its start, so the count is bounded by the elapsed time; a busy
        # machine may delay single beats, so the typical (median) spacing is what shows the rate.
        n0 = len(v.of_type("HEARTBEAT"))
        _wait_until(lambda: len(v.of_type("HEARTBEAT")) >= n0 + 8, "eight more heartbeats")
        all_beats = v.of_type("HEARTBEAT")
        elapsed = time.monotonic() - started
        assert len(all_beats) <= elapsed * 10.0 + 1
        beats = all_beats[n0:]
        times = v.times_of("HEARTBEAT")[n0:]
        assert statistics.median(b - a for a, b in zip(times, times[1:], strict=False)) == pytest.approx(0.1, abs=0.04)
        hb = beats[0]
        assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 255, 195,
        )  # fmt: skip
    finally:
        link.close()


def test_link_timeout_in_memory() -> None:
    v = _MemoryVehicle(lambda m: None)
    link = _memory_link(v, link_timeout_s=0.3)
    try:
        link.check_alive()
        t0 = time.monotonic()
        with pytest.raises(LinkError, match=r"no telemetry for 0\.[3-9] s from the vehicle at memory"):
            link.wait_state(1e9, timeout_s=5.0)
        assert 0.3 <= time.monotonic() - t0 < 0.6
        with pytest.raises(LinkError, match="no telemetry"):
            link.check_alive()
    finally:
        link.close()


# --- loopback against sim.vehicle (kinematic model) --------------------------------------------------------------


def test_parameters_are_read_by_name_and_unknown_ones_are_absent(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve, start="W", params={"AIRSPEED_MAX": 30.0})
    link = link_open(vehicle.url)
    link.wait_heartbeat(2.0)
    started = time.monotonic()
    got = link.read_params(["airspeed_max", "TECS_CLMB_MAX", "NO_SUCH_PARAM"], timeout_s=1.0)
    assert got == {"AIRSPEED_MAX": 30.0, "TECS_CLMB_MAX": 3.0}
    assert time.monotonic() - started < 3.0  # the unknown name costs the timeout, no more


def test_heartbeat_and_state_at_kbtp(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve, start="W")
    link = link_open(vehicle.url)
    assert link.wait_heartbeat(2.0) == (1, 1)
    sample = link.wait_state(timeout_s=2.0)
    s = sample.state
    # The W start flies straight and level toward the field until told otherwise: where is it at s.time_s?
    x0, y0, z0, chi, v, _ = (float(a) for a in airfield.start_state("W"))
    t = sample.sim_time_s
    assert s.x_m == pytest.approx(x0 + v * t * math.cos(chi), abs=2.0)
    assert s.y_m == pytest.approx(y0 + v * t * math.sin(chi), abs=2.0)
    assert s.alt_m_msl == pytest.approx(z0, abs=0.01)
    bearing = float(airfield.course_to_bearing_deg(chi))
    assert s.heading_deg == pytest.approx(bearing, abs=0.02) and s.course_deg == pytest.approx(bearing, abs=0.1)
    assert s.airspeed_m_s == pytest.approx(v, abs=0.01) and s.groundspeed_m_s == pytest.approx(v, abs=0.05)
    assert s.vs_m_s == pytest.approx(0.0, abs=0.01) and s.roll_rad == pytest.approx(0.0, abs=1e-3)
    assert (sample.mode, sample.armed) == ("FBWA", True)
    lat, lon, _ = airfield.runway_to_geodetic(s.x_m, s.y_m, s.alt_m_msl)
    assert (sample.lat_deg, sample.lon_deg) == (pytest.approx(float(lat), abs=1e-7),
                                                pytest.approx(float(lon), abs=1e-7))


def test_request_streams_sets_the_rate(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve)
    link = link_open(vehicle.url)
    link.wait_heartbeat(2.0)
    results = link.request_streams(2.0)
    assert [r.command for r in results] == ["MAV_CMD_SET_MESSAGE_INTERVAL"] * 3
    assert all(r.ok for r in results), results
    t0 = link.wait_state(timeout_s=2.0).sim_time_s
    link.drain_states()
    link.wait_state(t0 + 10.0, timeout_s=2.0)
    times = [s.sim_time_s for s in link.drain_states()]
    assert all(b - a == pytest.approx(0.5, abs=0.021) for a, b in zip(times, times[1:], strict=False)), times
    assert 19 <= len(times) <= 21  # 10 s of simulation at 2 Hz (default 4 Hz)


def test_setpoints_need_guided(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve)
    link = link_open(vehicle.url)
    link.wait_heartbeat(2.0)
    before = vehicle.setpoint
    wanted = Setpoint(airspeed_m_s=40.0, alt_m_msl=800.0, climb_rate_m_s=2.0, heading_deg=45.0,
                      max_centripetal_m_s2=2.0)
    results = link.send_setpoint(wanted)
    assert [r.result for r in results] == ["FAILED"] * 3
    assert all(r.acknowledged and not r.ok for r in results)  # a refusal is an answer
    assert vehicle.setpoint == before

    result = link.set_mode("GUIDED")
    assert result.ok and result.latency_s < 0.5
    state = link.wait_state(link.wait_state(timeout_s=2.0).sim_time_s + 1.5, timeout_s=2.0)  # a heartbeat later
    assert state.mode == "GUIDED"

    results = link.send_setpoint(wanted)
    assert [r.command for r in results] == [
        "MAV_CMD_GUIDED_CHANGE_SPEED", "MAV_CMD_GUIDED_CHANGE_ALTITUDE", "MAV_CMD_GUIDED_CHANGE_HEADING",
    ]  # fmt: skip
    assert all(r.ok and r.latency_s < 0.5 for r in results), results
    sp = vehicle.setpoint
    # the climb is asked "as fast as allowed" (rate 0), which the vehicle flies at its TECS_CLMB_MAX
    assert (sp.airspeed_m_s, sp.alt_m_msl, sp.climb_rate_m_s, sp.heading_deg, sp.max_centripetal_m_s2) == (
        40.0, 800.0, 3.0, 45.0, 2.0,
    )  # fmt: skip
    assert vehicle.setpoint == wanted.replace(climb_rate_m_s=3.0)
    # Out of the vehicle's range: a refusal is a result, not an error.
    assert link.send_setpoint(wanted.replace(airspeed_m_s=150.0))[0].result == "FAILED"


def test_ninety_degree_turn_takes_twenty_seconds(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve, speedup=20.0)
    link = link_open(vehicle.url)
    link.wait_heartbeat(2.0)
    assert link.set_mode("GUIDED").ok
    s0 = link.wait_state(timeout_s=2.0).state
    target = (s0.heading_deg + 90.0) % 360.0  # a right turn
    accel = s0.airspeed_m_s * math.radians(90.0) / 20.0
    link.drain_states()
    results = link.send_setpoint(Setpoint(s0.airspeed_m_s, s0.alt_m_msl, 2.54, target, accel))
    assert all(r.ok for r in results), results
    t_end = None
    seen: list[Telemetry] = []
    while t_end is None:
        sample = link.wait_state(seen[-1].sim_time_s + 0.01 if seen else s0.time_s, timeout_s=3.0)
        new = link.drain_states()
        seen.extend(new or [sample])
        for t in new:
            if abs((t.state.heading_deg - target + 180.0) % 360.0 - 180.0) < 1.0:
                t_end = t.sim_time_s
                break
        assert seen[-1].sim_time_s - s0.time_s < 40.0, "the turn did not finish"
    duration = t_end - s0.time_s
    assert duration == pytest.approx(20.0, abs=2.0)
    # It turned right all the way (heading increasing), level.
    turned = [(t.state.heading_deg - s0.heading_deg) % 360.0 for t in seen if t.sim_time_s <= t_end]
    assert all(b >= a - 0.01 for a, b in zip(turned, turned[1:], strict=False))
    assert max(abs(t.state.alt_m_msl - s0.alt_m_msl) for t in seen) < 1.0
    assert max(t.state.roll_rad for t in seen) == pytest.approx(math.atan(accel / 9.81), abs=0.02)


def test_link_loss_when_the_vehicle_stops_tcp(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve)
    link = link_open(vehicle.url)
    link.wait_heartbeat(2.0)
    link.check_alive()
    vehicle.stop()
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="closed the connection"):
        link.wait_state(1e9, timeout_s=10.0)
    assert time.monotonic() - t0 < 1.0  # TCP: the close is seen at once
    with pytest.raises(LinkError):
        link.check_alive()


def test_link_loss_when_the_vehicle_stops_udp(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve, listen="udpin:127.0.0.1:0")
    link = link_open(f"udpout:127.0.0.1:{vehicle.port}")
    assert link.wait_heartbeat(2.0) == (1, 1)  # our heartbeat told it where we are
    link.wait_state(timeout_s=2.0)
    vehicle.stop()
    t0 = time.monotonic()
    # The age is printed to 0.1 s and polled every 50 ms, so it may read 3.0 or 3.1; the bound below is the check.
    with pytest.raises(LinkError, match=r"no telemetry for 3\.[01] s .*\(link timeout 3 s\)"):
        while time.monotonic() - t0 < 10.0:
            link.check_alive()
            time.sleep(0.05)  # paces the poll
    # The timeout counts from the last message, which came at most a few ms before the stop.
    assert 2.9 <= time.monotonic() - t0 <= 5.0


def test_wait_heartbeat_times_out_where_nobody_listens(link_open: OpenLink) -> None:
    link = link_open(f"udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}")
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=r"no heartbeat from a vehicle at udpout:127\.0\.0\.1:\d+ within 0.5 s"):
        link.wait_heartbeat(0.5)
    assert 0.5 <= time.monotonic() - t0 < 1.0


def test_tcp_connect_refused(link_open: OpenLink) -> None:
    # A bound socket that never listens: connections to it are refused, and no one else can take the port.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        t0 = time.monotonic()
        with pytest.raises(LinkError,
                           match=f"cannot connect to tcp:127.0.0.1:{port} within 0.5 s: connection refused"):
            link_open(f"tcp:127.0.0.1:{port}", timeout_s=0.5)  # retried until the timeout
        assert 0.5 <= time.monotonic() - t0 < 1.0


def test_raw_hooks_see_and_send_messages(vehicle_serve: Serve, link_open: OpenLink) -> None:
    vehicle = _kinematic_vehicle(vehicle_serve)
    link = link_open(vehicle.url)
    seen: list[Any] = []
    got_home = threading.Event()

    def hook(msg: Any) -> None:
        seen.append(msg)
        if msg.get_type() == "HOME_POSITION":
            got_home.set()

    link.on_message(hook)
    link.wait_heartbeat(2.0)
    link.send(
        link.encoder.command_long_encode(
            1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, float(mavlink.MAVLINK_MSG_ID_HOME_POSITION), 0, 0, 0, 0, 0, 0
        )
    )
    assert got_home.wait(2.0)
    link.wait_state(link.wait_state(timeout_s=2.0).sim_time_s + 1.5, timeout_s=2.0)  # a heartbeat later
    kinds = {m.get_type() for m in seen}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "COMMAND_ACK", "HOME_POSITION"} <= kinds
    # Raw bytes keep their source: a message packed by "another station" goes out unchanged.
    other = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    link.send_bytes(
        other.command_long_encode(1, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0).pack(other)
    )
    _wait_until(lambda: any(m.get_type() == "COMMAND_ACK" and m.target_system == 254 for m in list(seen)),
                "the other station's ack", timeout_s=2.0)
    acks = [m for m in list(seen) if m.get_type() == "COMMAND_ACK" and m.target_system == 254]
    assert acks and acks[0].command == mavlink.MAV_CMD_GET_HOME_POSITION


def _wait_until(condition: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
    """Poll ``condition`` until it holds; fail after ``timeout_s`` wall seconds (the sleep only paces the poll)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s:g} s: {what}")
        time.sleep(0.01)


def test_heartbeats_keep_pace_with_a_fast_vehicle_clock() -> None:
    """A simulator at speed-up 20 hears a 1 Hz heartbeat every simulated second, not every 20; a reboot (its clock
    going back) does not stop them."""
    v = _MemoryVehicle(lambda m: mavlink.MAV_RESULT_ACCEPTED)
    link = Link(v, heartbeat_hz=1.0)
    link.start()
    try:
        c = v.codec
        v.push(c.enc.heartbeat_encode(1, 3, ARMED, GUIDED, 4, 3))
        link.wait_heartbeat(1.0)
        for start_ms in (100_000, 0):  # then a reboot
            n0 = len(v.of_type("HEARTBEAT"))
            t0 = time.monotonic()
            for k in range(1, 101):  # 10 s of vehicle time at 10 Hz in about 0.5 s of wall time
                v.push(c.enc.attitude_encode(start_ms + 100 * k, 0, 0, 0, 0, 0, 0))
                time.sleep(0.005)
            _wait_until(lambda n0=n0: len(v.of_type("HEARTBEAT")) >= n0 + 9, "a heartbeat per second of vehicle time")
            wall = time.monotonic() - t0
            assert len(v.of_type("HEARTBEAT")) - n0 <= 11 + wall  # one per vehicle second (and one per wall second)
    finally:
        link.close()
