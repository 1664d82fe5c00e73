"""The vehicle side of MAVLink: a simulated aircraft served as an ArduPlane (system 1, component 1).

``PlaneEndpoint`` is ArduPlane's protocol and its mode logic, without a clock and without sockets of its own:

- HEARTBEAT at 1 Hz (the caller's simulation time) with ArduPlane's mode numbers and base_mode bits
  (``mav.plane``); it starts armed and airborne.
- Telemetry streams (SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD) at rates set by
  REQUEST_DATA_STREAM or MAV_CMD_SET_MESSAGE_INTERVAL; time_boot_ms / time_usec carry simulation time.
- HOME_POSITION (runway 08 threshold at field elevation) and AUTOPILOT_VERSION on request, the parameter table
  (``mav.params``) and the mission store (``mav.mission``).
- ArduPlane's GUIDED setpoint commands 43000-43002 and mode changes, each answered with a COMMAND_ACK:
  ACCEPTED, DENIED (invalid, not finite), FAILED (not in GUIDED; an airspeed outside AIRSPEED_MIN..MAX;
  disarming in flight), UNSUPPORTED, as the ArduPlane SITL answers them (a COMMAND_LONG's altitude is above home;
  an altitude change takes any target but 0 and -1, its rate 0 meaning TECS_CLMB_MAX / TECS_SINK_MAX).
  Every mode change starts by holding the current heading, altitude and airspeed; GUIDED setpoints follow.
- MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN as ArduPilot answers it (GCS_MAVLINK::handle_preflight_reboot): the vehicle is
  always armed, so without ArduPilot's force value in param6 (``plane.FORCE_REBOOT_MAGIC``, 20190226) it is
  FAILED; forced, param1 1 (reboot) or 3 (reboot to the bootloader, which a simulator does not have: a plain
  reboot) is ACCEPTED and the owner's ``reboot`` callback restarts the aircraft (``sim.vehicle.Vehicle``: back at
  its start, time 0); any other param1 is UNSUPPORTED. Without a ``reboot`` callback it is UNSUPPORTED.

The owner (``sim.vehicle.Vehicle``) feeds it the aircraft's state every tick (``update``) and lets it emit what
is due (``emit_due``); new setpoints reach the aircraft through the ``command`` callback. Bytes come in through
``feed(peer, data)`` (from ``mav.transport.Listeners`` or a ``MemoryPeer``) and go out to every attached peer.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.angles import wrap_bearing
from core.errors import ConfigError
from core.state import DEFAULT_CLIMB_RATE_M_S, AircraftState, Setpoint, Telemetry
from core.traffic import TrafficState
from mav import plane
from mav.messages import MAVMessage, clamp_int, codec, command_ack, finite, result_name, source, statustext
from mav.mission import MissionItem, MissionStore, for_system
from mav.params import ParamTable
from mav.plane import Command, PlaneMode
from mav.signing import Signing
from mav.transport import Listeners, MavUrl, Peer

log = logging.getLogger(__name__)

SYSTEM_ID: Final = 1
COMPONENT_ID: Final = 1
#: Highest altitude a setpoint may ask for (m MSL); the lowest is the field elevation.
MAX_ALTITUDE_M_MSL: Final = 5000.0
#: The smallest heading-change acceleration limit (m/s^2): ArduPlane raises smaller ones (0 included) to it.
MIN_HEADING_ACCEL_M_S2: Final = 0.05
#: Refused frames (signing) are reported at most this often (simulation s).
SIGNING_REPORT_S: Final = 1.0
#: The ArduPlane modes the simulated vehicle flies (others are DENIED).
SIM_MODES: Final = frozenset({PlaneMode.MANUAL, PlaneMode.FBWA, PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER,
                              PlaneMode.TAKEOFF, PlaneMode.GUIDED})
#: Messages the vehicle streams and their default rates (Hz, simulation time). HEARTBEAT is fixed at 1 Hz.
DEFAULT_RATES_HZ: Final = {
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 4.0,
}
#: ADSB_VEHICLE reports per second of each other aircraft (``traffic``), as a 1 Hz ADS-B receiver forwards them.
ADSB_RATE_HZ: Final = 1.0
_POSITIONAL: Final = frozenset({"GPS_RAW_INT", "GLOBAL_POSITION_INT"})


@dataclass
class _Stream:
    interval_s: float  # simulation seconds between messages; <= 0 means disabled
    next_due_s: float = 0.0

    def due(self, t: float) -> bool:
        """Whether the stream is due at simulation time ``t``; advances its schedule when it is."""
        if self.interval_s <= 0 or t + 1e-9 < self.next_due_s:
            return False
        self.next_due_s += self.interval_s
        if self.next_due_s <= t:  # fell behind (rate raised, or slower ticks than the rate): no bursts
            self.next_due_s = t + self.interval_s
        return True


def hold_setpoint(state: AircraftState, previous: Setpoint | None, limits: tuple[float, float]) -> Setpoint:
    """Hold the current heading, altitude (field elevation .. MAX_ALTITUDE) and airspeed (within limits)."""
    low, high = limits
    base = previous or Setpoint(airspeed_m_s=max(low, 1.0), alt_m_msl=airfield.FIELD_ELEVATION_M,
                                climb_rate_m_s=DEFAULT_CLIMB_RATE_M_S, heading_deg=0.0)
    airspeed = state.airspeed_m_s if math.isfinite(state.airspeed_m_s) else base.airspeed_m_s
    alt = state.alt_m_msl if math.isfinite(state.alt_m_msl) else base.alt_m_msl
    heading = state.heading_deg if math.isfinite(state.heading_rad) else base.heading_deg
    return base.replace(airspeed_m_s=min(max(airspeed, low), high),
                        alt_m_msl=min(max(alt, airfield.FIELD_ELEVATION_M), MAX_ALTITUDE_M_MSL),
                        heading_deg=wrap_bearing(heading))


class PlaneEndpoint:
    """ArduPlane's side of the protocol for one simulated aircraft (see the module docstring).

    command: called with every new setpoint for the aircraft; params: the parameter table; mode: the mode it
    starts in (one of SIM_MODES); sim_time: the caller's simulation clock (s); signing: MAVLink 2 signing
    (``mav.signing``): everything sent is signed and only frames signed with the key are taken, bar the ids the
    ``Signing`` allows unsigned; refusals are logged and reported as STATUSTEXT at most every
    SIGNING_REPORT_S of simulation time; reboot: called for an accepted MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, before
    its ACCEPTED ack is sent (the owner restarts the aircraft and calls ``reset(..., reboot=True)``; None: the
    command is UNSUPPORTED); traffic: the other aircraft at a simulation time (``core.traffic``), sent to every
    peer as ADSB_VEHICLE, ADSB_RATE_HZ per aircraft (None: no ADS-B receiver, as ArduPilot without one).
    """

    def __init__(self, command: Callable[[Setpoint], None], params: ParamTable, *, mode: PlaneMode,
                 sim_time: Callable[[], float], signing: Signing | None = None,
                 reboot: Callable[[], None] | None = None,
                 traffic: Callable[[float], Sequence[TrafficState]] | None = None) -> None:
        if mode not in SIM_MODES:
            raise ValueError(f"mode must be one of {sorted(m.name for m in SIM_MODES)}, got {mode!r}")
        self._command = command
        self.params = params
        self._initial_mode = mode
        self._sim_time = sim_time
        self.signing = signing
        self._reboot = reboot
        #: Reboots accepted so far (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN).
        self.reboots = 0
        self._encoder = codec(SYSTEM_ID, COMPONENT_ID)
        if signing is not None:
            signing.arm(self._encoder)
        #: Simulation time of the last HEARTBEAT from the ground station's system (MAV_GCS_SYSID); None: none yet.
        self._gcs_seen_s: float | None = None
        self.gcs_failsafe = False
        self._refusals_reported = 0
        self._refusals_report_due_s = -math.inf
        self._memory_peers: list[Peer] = []
        self._listeners: Listeners | None = None
        lat, lon, alt = airfield.runway_to_geodetic(0.0, 0.0, airfield.FIELD_ELEVATION_M)
        self.home = (float(lat), float(lon), float(alt))
        self._geo_cache: tuple[float, tuple[float, float]] | None = None
        self.mission = MissionStore()
        self.mode = mode
        self.armed = True
        self.setpoint: Setpoint | None = None
        self._state: AircraftState | None = None
        self._prev: AircraftState | None = None
        self._heartbeat = _Stream(1.0)
        self._traffic = traffic
        self._adsb = _Stream(1.0 / ADSB_RATE_HZ)
        self._streams = {name: _Stream(1.0 / hz) for name, hz in DEFAULT_RATES_HZ.items()}
        self._commands: dict[int, Callable[[Command], int]] = {
            mavlink.MAV_CMD_GUIDED_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE: self._cmd_change_altitude,
            mavlink.MAV_CMD_GUIDED_CHANGE_HEADING: self._cmd_change_heading,
            mavlink.MAV_CMD_DO_SET_MODE: lambda cmd: self._set_mode(cmd.p1, cmd.p2),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._cmd_reboot,
        }
        #: Commands whose answer is a message besides the ack: (peer, command) -> result.
        self._requests: dict[int, Callable[[Peer, Command], int]] = {
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda peer, cmd: self._reply_ok(peer, self._home_msg()),
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }

    # -- lifecycle ---------------------------------------------------------------------------------------------

    def reset(self, state: AircraftState, setpoint: Setpoint, *, reboot: bool = False) -> None:
        """Start over at ``state`` flying ``setpoint``: initial mode, armed, default rates, no GCS failsafe, and
        no mission. A ``reboot`` keeps what ArduPilot keeps in storage across one: the parameters (always kept
        here), the stored mission (an upload in progress is dropped) and the signing key and timestamp."""
        self.mode = self._initial_mode
        self.armed = True
        self.setpoint = setpoint
        self._state = self._prev = state
        self._geo_cache = None
        self._heartbeat = _Stream(1.0)
        self._adsb = _Stream(1.0 / ADSB_RATE_HZ)
        self._streams = {name: _Stream(1.0 / hz) for name, hz in DEFAULT_RATES_HZ.items()}
        if reboot:
            self.mission.cancel_upload()
        else:
            self.mission.clear()
        self._gcs_seen_s = None
        self.gcs_failsafe = False
        self._refusals_report_due_s = -math.inf  # the clock starts again at 0

    def listen(self, urls: Sequence[MavUrl]) -> list[str]:
        """Bind the listen URLs (OSError if one cannot be bound); return the bound URLs."""
        if self.signing is not None and any(u.kind == "udpin" for u in urls):
            # A UDP peer's reply address follows whoever sent the last datagram, before anything is verified:
            # one forged packet would redirect the vehicle's traffic.
            raise ConfigError("signing needs TCP listen URLs: a UDP peer's address cannot be authenticated")
        if self._listeners is None:
            self._listeners = Listeners(list(urls), (SYSTEM_ID, COMPONENT_ID))
            for url in self._listeners.urls:
                log.info("listening %s", url)
        return self._listeners.urls

    @property
    def urls(self) -> list[str]:
        return [] if self._listeners is None else self._listeners.urls

    @property
    def ports(self) -> list[int]:
        return [] if self._listeners is None else self._listeners.ports

    def close(self) -> None:
        """Close every socket (idempotent)."""
        if self._listeners is not None:
            self._listeners.close()
            self._listeners = None

    def poll(self, timeout_s: float) -> None:
        """Service the sockets for at most ``timeout_s`` wall seconds, and the mission upload's re-requests."""
        self.mission.tick(closed=lambda peer: isinstance(peer, Peer) and peer.closed)
        if self._listeners is None:
            return
        self._listeners.poll(timeout_s, self.feed, lambda peer: self._send([peer], self._heartbeat_msg()))

    def attach(self, peer: Peer) -> None:
        """Send telemetry to ``peer`` too (e.g. a MemoryPeer)."""
        self._memory_peers.append(peer)

    def detach(self, peer: Peer) -> None:
        if peer in self._memory_peers:
            self._memory_peers.remove(peer)

    # -- the aircraft --------------------------------------------------------------------------------------------

    def update(self, state: AircraftState) -> None:
        """The aircraft's newest state (called every tick, before ``emit_due``)."""
        self._prev, self._state = self._state, state

    def emit_due(self, t: float) -> None:
        """Send the heartbeat and the streams due at simulation time ``t`` to every peer."""
        self._check_gcs_failsafe(t)
        peers = self._all_peers()
        if self.signing is not None and peers:
            self._report_refusals(t, peers)
        if self._heartbeat.due(t) and peers:
            self._send(peers, self._heartbeat_msg())
        for name, stream in self._streams.items():
            if stream.due(t) and peers:
                self._send(peers, self._telemetry_msg(name))
        if self._traffic is not None and self._adsb.due(t) and peers:
            for other in self._traffic(t):
                lat, lon, _ = airfield.runway_to_geodetic(other.x_m, other.y_m, other.alt_m_msl)
                self._send(peers, plane.adsb_vehicle(other, float(lat), float(lon)))

    def _check_gcs_failsafe(self, t: float) -> None:
        """ArduPlane's GCS heartbeat failsafe: with FS_GCS_ENABL 1 or 2 (3: in AUTO only), once a ground station
        was heard, FS_LONG_TIMEOUT s of silence from MAV_GCS_SYSID starts the long failsafe: GUIDED and AUTO switch to
        RTL when FS_LONG_ACTN is 1 (0 flies on), the manual modes, LOITER and TAKEOFF to RTL either way, RTL stays;
        a heartbeat within the timeout clears it (the mode stays). Both are announced as STATUSTEXT."""
        enabled = int(self.params["FS_GCS_ENABL"])
        if self._gcs_seen_s is None or enabled == 0:
            return
        silent = t - self._gcs_seen_s > self.params["FS_LONG_TIMEOUT"]
        if self.gcs_failsafe:
            if not silent:
                self.gcs_failsafe = False
                self._announce("GCS Failsafe Cleared")
            return
        if not silent or (enabled == 3 and self.mode != PlaneMode.AUTO):
            return
        self.gcs_failsafe = True
        if self.mode in (PlaneMode.GUIDED, PlaneMode.AUTO):
            switch = int(self.params["FS_LONG_ACTN"]) == 1
        else:
            switch = self.mode != PlaneMode.RTL
        if switch:
            self._enter_mode(PlaneMode.RTL)
            self._send(self._all_peers(), self._heartbeat_msg())  # the new mode at once, as ArduPlane does
        self._announce(f"GCS Failsafe On: switched to {self.mode.name}")

    def _announce(self, text: str) -> None:
        log.warning("%s", text)
        self._send(self._all_peers(), statustext(text, mavlink.MAV_SEVERITY_WARNING))

    def _report_refusals(self, t: float, peers: list[Peer]) -> None:
        assert self.signing is not None
        total = self.signing.refused_total
        if total == self._refusals_reported or t < self._refusals_report_due_s:
            return
        new = total - self._refusals_reported
        self._refusals_reported = total
        self._refusals_report_due_s = t + SIGNING_REPORT_S
        last = self.signing.last_refused
        what = "" if last is None else f": last {last[0]}, {last[1]}"
        log.warning("signing: refused %d frame(s) (%d in all%s)", new, total, what)
        self._send(peers, statustext(f"Signing: refused {total}{what}"[:50], mavlink.MAV_SEVERITY_WARNING))

    def _limits(self) -> tuple[float, float]:
        return self.params["AIRSPEED_MIN"], self.params["AIRSPEED_MAX"]

    def initial_setpoint(self, state: AircraftState) -> Setpoint:
        """Holding ``state`` within the airspeed limits (what the vehicle flies when given no setpoint)."""
        return hold_setpoint(state, None, self._limits())

    # -- receiving ---------------------------------------------------------------------------------------------

    def feed(self, peer: Peer, data: bytes) -> None:
        """Parse ``data`` received from ``peer`` and handle every complete, valid message; drop the rest."""
        if self.signing is not None and not Signing.armed(peer.parser):
            self.signing.arm(peer.parser)  # a new peer, or one whose parser was reset
        try:
            messages = peer.parser.parse_buffer(data) or []
        except Exception as exc:  # a parser bug must not kill the vehicle: start that peer's stream afresh
            log.debug("%s: parser error %r; resetting its parser", peer.name, exc)
            peer.reset_parser()
            return
        for msg in messages:
            try:
                self.handle(peer, msg)
            except Exception:
                log.exception("%s: failed to handle %s", peer.name, msg.get_type())

    def handle(self, peer: Peer, msg: MAVMessage) -> None:
        """Answer one message from ``peer``; messages for other systems are ignored, as ArduPilot does."""
        kind = msg.get_type()
        if kind == "HEARTBEAT" and source(msg)[0] == int(self.params["MAV_GCS_SYSID"]):
            if self.signing is None or msg.get_signed():  # with signing, only a signed heartbeat is the station's
                self._gcs_seen_s = self._sim_time()
            return
        if kind == "SET_MODE":
            request = plane.requested_mode(msg, SYSTEM_ID)
            if request is not None:
                self._ack(peer, msg, plane.SET_MODE_ACK_COMMAND, self._set_mode(*request))
            return
        if not hasattr(msg, "target_system") or not for_system(msg, SYSTEM_ID, COMPONENT_ID):
            return  # BAD_DATA, heartbeats and everything else not addressed to us
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            cmd = Command.of(msg)
            answer = self._requests.get(cmd.command)
            if answer is not None:
                result = answer(peer, cmd)
            else:
                handler = self._commands.get(cmd.command)
                result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(cmd)
            self._ack(peer, msg, cmd.command, result)
        elif kind == "REQUEST_DATA_STREAM":
            rate = msg.req_message_rate
            for name in plane.DATA_STREAMS.get(msg.req_stream_id, ()):
                self._set_interval(name, 1.0 / rate if msg.start_stop and rate > 0 else 0.0)
        elif not self.params.handle(msg, lambda reply: self._send([peer], reply)):
            self.mission.handle(msg, peer, lambda reply: self._send([peer], reply))

    # -- sending -----------------------------------------------------------------------------------------------

    def _all_peers(self) -> list[Peer]:
        peers: list[Peer] = [p for p in self._memory_peers if not p.closed]
        if self._listeners is not None:
            peers.extend(self._listeners.peers())
        return peers

    def _send(self, peers: Sequence[Peer], msg: MAVMessage) -> None:
        if self.signing is not None:
            self.signing.refresh(self._encoder)
        try:
            data = msg.pack(self._encoder)
        except Exception as exc:  # an unencodable field value is a bug, but the vehicle keeps serving
            log.error("cannot encode %s: %r", msg.get_type(), exc)
            return
        self._encoder.seq = (self._encoder.seq + 1) % 256
        for peer in peers:
            peer.send(data)

    def _reply_ok(self, peer: Peer, msg: MAVMessage) -> int:
        self._send([peer], msg)
        return mavlink.MAV_RESULT_ACCEPTED

    def _ack(self, peer: Peer, msg: Any, command: int, result: int) -> None:
        log.debug("%s: command %d -> %s", peer.name, command, result_name(result))
        self._send([peer], command_ack(command, result, source(msg)))

    # -- messages ----------------------------------------------------------------------------------------------

    def _heartbeat_msg(self) -> MAVMessage:
        return plane.vehicle_heartbeat(self.mode, self.armed)

    def _telemetry(self, positional: bool) -> Telemetry:
        s = self._state
        assert s is not None, "the endpoint has no state yet: call reset() first"
        lat = lon = 0.0
        if positional:  # geodesy only for the messages that carry a position
            if self._geo_cache is None or self._geo_cache[0] != s.time_s:
                la, lo, _ = airfield.runway_to_geodetic(s.x_m, s.y_m, s.alt_m_msl)
                self._geo_cache = (s.time_s, (float(la), float(lo)))
            lat, lon = self._geo_cache[1]
        return Telemetry(s, lat, lon, self.mode.name, self.armed)

    def _telemetry_msg(self, name: str) -> MAVMessage:
        return plane.telemetry_message(name, self._telemetry(name in _POSITIONAL), self._prev)

    def _home_msg(self) -> MAVMessage:
        t = self._state.time_s if self._state is not None else 0.0
        return plane.home_position(*self.home, time_s=t)

    def _message_by_id(self, msg_id: int) -> MAVMessage | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat_msg()
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_msg()
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return plane.autopilot_version()
        if msg_id in plane.STREAM_BY_ID:
            return self._telemetry_msg(plane.STREAM_BY_ID[msg_id])
        return None

    # -- setpoints ---------------------------------------------------------------------------------------------

    def _apply_setpoint(self, **changes: float) -> int:
        if self.mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        assert self.setpoint is not None
        try:
            new = self.setpoint.replace(**changes)
        except ValueError:
            return mavlink.MAV_RESULT_DENIED
        self._command(new)
        self.setpoint = new
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, cmd: Command) -> int:
        if self.mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        low, high = self._limits()
        if not finite(cmd.p1, cmd.p2, cmd.p3) or cmd.p1 != mavlink.SPEED_TYPE_AIRSPEED:
            return mavlink.MAV_RESULT_DENIED
        if not low <= cmd.p2 <= high:  # outside AIRSPEED_MIN..AIRSPEED_MAX: FAILED, as ArduPlane answers
            return mavlink.MAV_RESULT_FAILED
        return self._apply_setpoint(airspeed_m_s=cmd.p2)

    def _cmd_change_altitude(self, cmd: Command) -> int:
        if self.mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        if cmd.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            offset = 0.0
        elif cmd.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            offset = self.home[2]
        else:
            return mavlink.MAV_RESULT_DENIED
        # As ArduPlane: 0 and -1 are refused (a default, a dangerous value), any other target is taken; the rate
        # is |p3|, 0 meaning as fast as the climb or sink limit allows.
        if not finite(cmd.p3, cmd.p7) or cmd.p7 in (0.0, -1.0):
            return mavlink.MAV_RESULT_DENIED
        alt = cmd.p7 + offset
        if not -MAX_ALTITUDE_M_MSL <= alt <= MAX_ALTITUDE_M_MSL:
            return mavlink.MAV_RESULT_DENIED
        rate = abs(cmd.p3)
        if rate == 0.0:
            climbing = self._state is None or alt >= self._state.alt_m_msl
            rate = self.params["TECS_CLMB_MAX" if climbing else "TECS_SINK_MAX"]
        return self._apply_setpoint(alt_m_msl=alt, climb_rate_m_s=rate)

    def _cmd_change_heading(self, cmd: Command) -> int:
        if self.mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        if not finite(cmd.p1, cmd.p2, cmd.p3):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p1 not in (mavlink.HEADING_TYPE_COURSE_OVER_GROUND, mavlink.HEADING_TYPE_HEADING):
            return mavlink.MAV_RESULT_DENIED
        if not 0.0 <= cmd.p2 < 360.0:
            return mavlink.MAV_RESULT_DENIED
        # ArduPlane takes any limit, raised to MIN_HEADING_ACCEL_M_S2
        return self._apply_setpoint(heading_deg=cmd.p2, max_centripetal_m_s2=max(cmd.p3, MIN_HEADING_ACCEL_M_S2))

    # -- modes -------------------------------------------------------------------------------------------------

    def _set_mode(self, base_mode: float, custom_mode: float) -> int:
        number = plane.custom_mode_of(base_mode, custom_mode)
        if number is None or number not in {int(m) for m in SIM_MODES}:
            return mavlink.MAV_RESULT_DENIED
        self._enter_mode(PlaneMode(number))
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode: PlaneMode) -> None:
        """Switch to ``mode`` (if it is not the current one), holding the current heading, altitude and speed."""
        if mode != self.mode:
            assert self._state is not None
            hold = hold_setpoint(self._state, self.setpoint, self._limits())
            self._command(hold)
            self.setpoint = hold
            log.info("mode %s -> %s", self.mode.name, mode.name)
            self.mode = mode

    def _cmd_arm_disarm(self, cmd: Command) -> int:
        if not finite(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p1 == 1:
            return mavlink.MAV_RESULT_ACCEPTED  # already armed
        if cmd.p1 == 0:
            return mavlink.MAV_RESULT_FAILED  # a flying aeroplane is not disarmed
        return mavlink.MAV_RESULT_DENIED

    def _cmd_reboot(self, cmd: Command) -> int:
        """ArduPilot's order: FAILED while armed (always, here) unless forced, then UNSUPPORTED for a param1 other
        than reboot (1) or reboot to the bootloader (3), else reboot and ACCEPTED (the ack goes out after the
        restart, so nothing from before the reboot follows it)."""
        if self._reboot is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self.armed and not plane.reboot_forced(cmd):
            return mavlink.MAV_RESULT_FAILED
        if cmd.p1 not in (plane.REBOOT_AUTOPILOT, plane.REBOOT_TO_BOOTLOADER):
            return mavlink.MAV_RESULT_UNSUPPORTED
        log.info("reboot (forced while armed): the aircraft restarts at its start")
        self.reboots += 1
        try:
            self._reboot()
        except Exception as exc:  # the backend could not start again (JSBSim cannot trim): the owner stops
            log.error("reboot failed: %s", exc)
            return mavlink.MAV_RESULT_FAILED
        return mavlink.MAV_RESULT_ACCEPTED

    # -- streams and requests ----------------------------------------------------------------------------------

    def _set_interval(self, name: str, interval_s: float) -> None:
        stream = self._streams[name]
        stream.interval_s = interval_s
        stream.next_due_s = self._sim_time() + interval_s if interval_s > 0 else 0.0

    def _cmd_set_message_interval(self, cmd: Command) -> int:
        if not finite(cmd.p1, cmd.p2) or cmd.p1 != int(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        name = plane.STREAM_BY_ID.get(int(cmd.p1))
        if name is None:  # not streamable (HEARTBEAT stays at 1 Hz: it is the link's liveness signal)
            return mavlink.MAV_RESULT_DENIED
        if cmd.p2 == -1:
            self._set_interval(name, 0.0)
        elif cmd.p2 == 0:
            self._set_interval(name, 1.0 / DEFAULT_RATES_HZ[name])
        elif cmd.p2 > 0:
            self._set_interval(name, cmd.p2 * 1e-6)
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, peer: Peer, cmd: Command) -> int:
        if not finite(cmd.p1) or cmd.p1 != int(cmd.p1) or not 0 <= cmd.p1 <= 0xFFFF:
            return mavlink.MAV_RESULT_DENIED
        msg_id = int(cmd.p1)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            interval_us = 1_000_000
        elif msg_id in plane.STREAM_BY_ID:
            interval = self._streams[plane.STREAM_BY_ID[msg_id]].interval_s
            interval_us = clamp_int(interval * 1e6, 0, 2**31 - 1) if interval > 0 else -1
        else:
            interval_us = 0  # not available
        return self._reply_ok(peer, mavlink.MAVLink_message_interval_message(msg_id, interval_us))

    def _cmd_request_message(self, peer: Peer, cmd: Command) -> int:
        if not finite(cmd.p1) or cmd.p1 != int(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        reply = self._message_by_id(int(cmd.p1))
        return mavlink.MAV_RESULT_DENIED if reply is None else self._reply_ok(peer, reply)

    def _cmd_request_capabilities(self, peer: Peer, cmd: Command) -> int:
        if cmd.p1 != 1:
            return mavlink.MAV_RESULT_DENIED
        return self._reply_ok(peer, plane.autopilot_version())

    @property
    def mission_items(self) -> tuple[MissionItem, ...]:
        return tuple(self.mission.items)
