"""The MAVLink vehicle endpoint: makes a simulated aircraft (any ``AircraftBackend``) look like an ArduPlane.

This is the only module of ``sim`` that imports pymavlink. It speaks MAVLink 2 (ardupilotmega dialect) as
system 1, component 1:

- HEARTBEAT at 1 Hz (simulation time) with MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_ARDUPILOTMEGA, the ArduPlane
  mode number as custom_mode and base_mode bits as ArduPlane sets them; it starts armed and airborne.
- Telemetry streams (SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD) at rates set by
  REQUEST_DATA_STREAM or MAV_CMD_SET_MESSAGE_INTERVAL; time_boot_ms / time_usec carry SIMULATION time.
- HOME_POSITION (runway 08 threshold at field elevation) and AUTOPILOT_VERSION on request, a small parameter
  table (PARAM_REQUEST_LIST / _READ / PARAM_SET) and a mission store (download and upload, MISSION_ITEM_INT).
- ArduPlane's GUIDED setpoint commands 43000-43002 and mode changes, each answered with a COMMAND_ACK.

Transport: ``tcp:HOST:PORT`` / ``tcpin:`` (listens, several clients, reconnects) and ``udp:HOST:PORT`` /
``udpin:`` (listens, replies to the last sender). The socket loop is our own (``select`` with timeouts), the
codec is pymavlink's ``MAVLink`` class (``parse_buffer`` / ``pack``), so nothing blocks forever and the
protocol is testable without sockets through ``MemoryPeer``, ``Vehicle.feed`` and ``Vehicle.advance``.

Units: SI inside (runway frame, ``sim.backend``); MAVLink units (degE7, mm, cm/s, centidegrees, degrees true)
only at the edge, converted with ``core.airfield``.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield, units
from core.errors import ConfigError
from core.state import AircraftState, Setpoint
from sim.backend import AircraftBackend

logger = logging.getLogger(__name__)

MAVMessage: TypeAlias = mavlink.MAVLink_message

SYSTEM_ID: Final = 1
COMPONENT_ID: Final = 1
DEFAULT_LISTEN: Final = "tcp:127.0.0.1:5760"
DEFAULT_TICK_HZ: Final = 50.0
#: Climb rate (m/s) of the initial and hold setpoints when nothing better is known: 500 ft/min.
DEFAULT_CLIMB_RATE_M_S: Final = 2.54
#: Highest altitude a setpoint may ask for (m MSL); the lowest is the field elevation.
MAX_ALTITUDE_M_MSL: Final = 5000.0
#: A TCP client that lets this many unsent bytes pile up is dropped (it is not reading).
MAX_PENDING_BYTES: Final = 1 << 20
#: Largest mission accepted in an upload (items).
MAX_MISSION_ITEMS: Final = 1000
#: Mission upload: re-request a missing item after this many wall seconds, give up after this many retries.
MISSION_RETRY_S: Final = 1.0
MISSION_MAX_RETRIES: Final = 5
#: Reported as AUTOPILOT_VERSION.flight_sw_version: 4.5.0, official (ArduPilot's encoding).
FLIGHT_SW_VERSION: Final = (4 << 24) | (5 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
#: SET_MODE is acknowledged with its message id as the command, as ArduPilot does.
SET_MODE_ACK_COMMAND: Final = mavlink.MAVLINK_MSG_ID_SET_MODE

_RESULT_NAMES: Final = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
}


class PlaneMode(IntEnum):
    """The ArduPlane mode numbers this vehicle accepts (HEARTBEAT.custom_mode)."""

    MANUAL = mavlink.PLANE_MODE_MANUAL
    FBWA = mavlink.PLANE_MODE_FLY_BY_WIRE_A
    AUTO = mavlink.PLANE_MODE_AUTO
    RTL = mavlink.PLANE_MODE_RTL
    LOITER = mavlink.PLANE_MODE_LOITER
    TAKEOFF = mavlink.PLANE_MODE_TAKEOFF
    GUIDED = mavlink.PLANE_MODE_GUIDED


_GUIDED_LIKE: Final = frozenset({PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER, PlaneMode.TAKEOFF, PlaneMode.GUIDED})


def base_mode_for(mode: PlaneMode, armed: bool) -> int:
    """HEARTBEAT.base_mode as ArduPlane sets it (no stick mixing): custom-mode flag, mode bits, armed bit."""
    bits = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode == PlaneMode.MANUAL:
        bits |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    elif mode in _GUIDED_LIKE:
        bits |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    else:
        bits |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        bits |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return bits


# --- telemetry streams --------------------------------------------------------------------------------------

#: Messages the vehicle can stream and their default rates (Hz, simulation time). HEARTBEAT is fixed at 1 Hz.
DEFAULT_RATES_HZ: Final = {
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 4.0,
}
_STREAM_IDS: Final = {
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD,
}
_STREAM_BY_ID: Final = {v: k for k, v in _STREAM_IDS.items()}
#: REQUEST_DATA_STREAM groups, as ArduPilot assigns these messages to them.
_DATA_STREAMS: Final = {
    mavlink.MAV_DATA_STREAM_ALL: tuple(DEFAULT_RATES_HZ),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
}
_SENSORS: Final = (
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
_CAPABILITIES: Final = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


@dataclass
class _Stream:
    interval_s: float  # simulation seconds between messages; <= 0 means disabled
    next_due_s: float = 0.0


# --- parameters ---------------------------------------------------------------------------------------------


@dataclass
class Param:
    """A parameter: value, MAV_PARAM_TYPE, allowed range [low, high] and whether PARAM_SET may change it."""

    name: str
    value: float
    param_type: int
    low: float
    high: float
    writable: bool = True


def default_params(speedup: float) -> list[Param]:
    """The vehicle's parameter table (ArduPlane names where ArduPlane has the parameter).

    AIRSPEED_MIN / AIRSPEED_MAX (m/s) bound MAV_CMD_GUIDED_CHANGE_SPEED; SYSID_THISMAV, ROLL_LIMIT_DEG and
    SIM_SPEEDUP describe the vehicle and are read-only.
    """
    i16, f32 = mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_REAL32
    return [
        Param("SYSID_THISMAV", float(SYSTEM_ID), i16, 1, 255, writable=False),
        Param("SYSID_MYGCS", 255.0, i16, 1, 255),
        Param("AIRSPEED_MIN", 20.0, f32, 5.0, 100.0),
        Param("AIRSPEED_MAX", 80.0, f32, 5.0, 100.0),
        Param("AIRSPEED_CRUISE", 90.0 * units.KT_TO_M_S, f32, 5.0, 100.0),
        Param("ROLL_LIMIT_DEG", 30.0, f32, 0.0, 90.0, writable=False),
        Param("SIM_SPEEDUP", float(speedup), f32, 0.0, math.inf, writable=False),
    ]


# --- missions -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionItem:
    """One stored mission item, as MISSION_ITEM_INT carries it (x, y in degE7 or local units, z float)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


@dataclass
class _Upload:
    peer: Peer
    target: tuple[int, int]  # the uploader's system and component ids
    count: int
    items: list[MissionItem]
    last_wall_s: float
    retries: int = 0


# --- peers and endpoints ------------------------------------------------------------------------------------


def _new_parser() -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
    mav.robust_parsing = True
    return mav


class Peer:
    """One party the vehicle talks to: its own MAVLink parser plus a way to send bytes to it."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.parser = _new_parser()
        self.closed = False

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.closed = True

    def reset_parser(self) -> None:
        self.parser = _new_parser()


class MemoryPeer(Peer):
    """A peer without a socket: everything sent to it accumulates in ``outbox`` (bytes) for tests."""

    def __init__(self, name: str = "memory") -> None:
        super().__init__(name)
        self.outbox = bytearray()

    def send(self, data: bytes) -> None:
        if not self.closed:
            self.outbox += data

    def take(self) -> bytes:
        """Return and clear what was sent so far."""
        data = bytes(self.outbox)
        self.outbox.clear()
        return data


class _TcpPeer(Peer):
    def __init__(self, sock: socket.socket, address: tuple[str, int]) -> None:
        super().__init__(f"tcp {address[0]}:{address[1]}")
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.pending = bytearray()

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        self.pending += data
        self.flush()
        if len(self.pending) > MAX_PENDING_BYTES:
            logger.warning("dropping %s: it is not reading (%d bytes unsent)", self.name, len(self.pending))
            self.close()

    def flush(self) -> None:
        while self.pending and not self.closed:
            try:
                n = self.sock.send(self.pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                logger.info("%s: send failed (%s); closing", self.name, exc)
                self.close()
                return
            del self.pending[:n]

    def close(self) -> None:
        if not self.closed:
            super().close()
            self.sock.close()


class _UdpPeer(Peer):
    """The last sender seen on a UDP endpoint; replies go to that address."""

    def __init__(self, sock: socket.socket, bound: str) -> None:
        super().__init__(f"udp {bound}")
        self.sock = sock
        self.address: tuple[str, int] | None = None

    def send(self, data: bytes) -> None:
        if self.closed or self.address is None:
            return
        try:
            self.sock.sendto(data, self.address)
        except OSError as exc:  # the remote end may be gone (ICMP unreachable) or the buffer full
            logger.debug("%s: sendto %s failed: %s", self.name, self.address, exc)


@dataclass(frozen=True)
class ListenSpec:
    """A parsed listen URL: ``kind`` "tcp" or "udp", ``host`` to bind, ``port`` (0 = ephemeral)."""

    kind: str
    host: str
    port: int


_SCHEMES: Final = {"tcp": "tcp", "tcpin": "tcp", "udp": "udp", "udpin": "udp"}


def parse_listen_url(url: str) -> ListenSpec:
    """Parse ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``udp:HOST:PORT`` or ``udpin:HOST:PORT``.

    ``tcp:PORT`` (no host) binds 127.0.0.1. ConfigError for anything else (e.g. ``udpout:``, a bad port).
    """
    if not isinstance(url, str):
        raise ConfigError(f"listen URL must be a string, got {url!r}")
    scheme, sep, rest = url.partition(":")
    if not sep or scheme.lower() not in _SCHEMES:
        raise ConfigError(
            f"listen URL {url!r} must look like tcp:HOST:PORT or udpin:HOST:PORT (tcp, tcpin, udp, udpin)"
        )
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        host, port_text = "", rest
    host = host or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"listen URL {url!r} has no valid port number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"listen URL {url!r}: port must be in 0..65535, got {port}")
    return ListenSpec(_SCHEMES[scheme.lower()], host, port)


class _TcpEndpoint:
    def __init__(self, spec: ListenSpec) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((spec.host, spec.port))
            self.sock.listen(8)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        host, port = self.sock.getsockname()[:2]
        self.port: int = port
        self.url = f"tcp:{host}:{port}"
        self.clients: list[_TcpPeer] = []

    def peers(self) -> list[Peer]:
        return list(self.clients)

    def close(self) -> None:
        for client in self.clients:
            client.close()
        self.clients.clear()
        self.sock.close()


class _UdpEndpoint:
    def __init__(self, spec: ListenSpec) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((spec.host, spec.port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        host, port = self.sock.getsockname()[:2]
        self.port: int = port
        self.url = f"udp:{host}:{port}"
        self.peer = _UdpPeer(self.sock, self.url)

    def peers(self) -> list[Peer]:
        return [self.peer] if self.peer.address is not None else []

    def close(self) -> None:
        self.peer.close()
        self.sock.close()


# --- helpers ------------------------------------------------------------------------------------------------


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _clamp_int(value: float, low: int, high: int) -> int:
    """Round to the nearest integer and clamp into [low, high]; non-finite values give ``low`` or ``high``."""
    if math.isnan(value):
        return low
    if math.isinf(value):
        return high if value > 0 else low
    return min(max(int(round(value)), low), high)


def _wrap_bearing(deg: float) -> float:
    b = deg % 360.0
    return 0.0 if b >= 360.0 else b


def _bearing_deg(course_rad: float) -> float:
    return float(airfield.course_to_bearing_deg(course_rad))


def initial_conditions(start: Sequence[float] | np.ndarray) -> tuple[AircraftState, Setpoint]:
    """The backend's initial state and setpoint from a start state (6,) = (x, y, z, chi, v, vs).

    Level starts hold their altitude, heading and airspeed. A climbing start (vs > 0.1 m/s, e.g. just after
    takeoff) climbs at its vertical speed to at least pattern altitude.
    """
    s = np.asarray(start, dtype=float)
    if s.shape != (6,) or not np.all(np.isfinite(s)):
        raise ValueError(f"start must be 6 finite numbers (x, y, z, chi, v, vs), got {start!r}")
    x, y, z, chi, v, vs = (float(a) for a in s)
    if v <= 0 or abs(vs) >= v:
        raise ValueError(f"start airspeed must be positive and exceed |vs|, got v={v}, vs={vs}")
    ground = math.sqrt(v * v - vs * vs)
    state = AircraftState(
        time_s=0.0,
        x_m=x,
        y_m=y,
        alt_m_msl=z,
        course_rad=chi,
        heading_rad=chi,
        airspeed_m_s=v,
        groundspeed_m_s=ground,
        vs_m_s=vs,
    )
    climbing = vs > 0.1
    setpoint = Setpoint(
        airspeed_m_s=v,
        alt_m_msl=max(z, airfield.PATTERN_ALTITUDE_M_MSL) if climbing else z,
        climb_rate_m_s=vs if climbing else DEFAULT_CLIMB_RATE_M_S,
        heading_deg=_bearing_deg(chi),
    )
    return state, setpoint


@dataclass(frozen=True)
class _Command:
    """COMMAND_LONG and COMMAND_INT brought to one shape: p5, p6 are COMMAND_INT's x, y; p7 its z."""

    command: int
    frame: int
    params: tuple[float, float, float, float, float, float, float]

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


# --- the vehicle --------------------------------------------------------------------------------------------


class Vehicle:
    """A simulated ArduPlane: steps ``backend`` in simulation time and serves it over MAVLink.

    backend: the aircraft (``sim.backend.AircraftBackend``); initial, setpoint: where it starts and what it
    flies until told otherwise (``initial_conditions`` makes both from a start state; the setpoint defaults to
    holding the initial heading, altitude and airspeed); listen: one URL or several (``parse_listen_url``;
    port 0 picks a free port, see ``urls`` / ``port``); speedup: simulation seconds per wall second (> 0);
    tick_hz: simulation steps per simulation second (the backend is stepped by 1 / tick_hz s, and the highest
    telemetry rate is tick_hz); mode: the ArduPlane mode it starts in.

    Lifecycle: ``start()`` (bind, reset the backend, serve in a thread) and ``stop()``; or ``open()`` then
    ``run()`` in the calling thread, ended by ``request_stop()`` (safe from a signal handler). Without
    sockets: ``reset()``, ``attach(MemoryPeer())``, ``feed(peer, data)`` and ``advance(ticks)``.
    """

    def __init__(
        self,
        backend: AircraftBackend,
        initial: AircraftState,
        setpoint: Setpoint | None = None,
        *,
        listen: str | Sequence[str] = DEFAULT_LISTEN,
        speedup: float = 1.0,
        tick_hz: float = DEFAULT_TICK_HZ,
        mode: PlaneMode | int = PlaneMode.FBWA,
    ) -> None:
        if not _looks_like_backend(backend):
            raise TypeError(f"backend must implement AircraftBackend, got {type(backend).__name__}")
        if not (isinstance(speedup, int | float) and math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        if not (isinstance(tick_hz, int | float) and math.isfinite(tick_hz) and 0 < tick_hz <= 1000):
            raise ValueError(f"tick_hz must be in (0, 1000], got {tick_hz!r}")
        try:
            self._initial_mode = PlaneMode(mode)
        except ValueError:
            raise ValueError(f"mode must be one of {[m.name for m in PlaneMode]}, got {mode!r}") from None
        urls = [listen] if isinstance(listen, str) else list(listen)
        if not urls:
            raise ConfigError("at least one listen URL is needed")
        self._specs = [parse_listen_url(u) for u in urls]
        self._backend = backend
        self._initial = initial
        self._initial_setpoint = setpoint
        self.speedup = float(speedup)
        self.tick_hz = float(tick_hz)
        self.dt_s = 1.0 / self.tick_hz

        self._encoder = _new_parser()
        self._endpoints: list[_TcpEndpoint | _UdpEndpoint] = []
        self._memory_peers: list[Peer] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._is_reset = False
        self.error: BaseException | None = None

        self._params = default_params(self.speedup)
        self._param_index = {p.name: i for i, p in enumerate(self._params)}
        self._home = airfield.runway_to_geodetic(0.0, 0.0, airfield.FIELD_ELEVATION_M)
        self._geo_cache: tuple[float, tuple[float, float, float]] | None = None
        self._handlers: dict[str, Callable[[Peer, Any], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item_int,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
        }
        self._reset_runtime()

    # -- public state ----------------------------------------------------------------------------------------

    @property
    def backend(self) -> AircraftBackend:
        return self._backend

    @property
    def mode(self) -> PlaneMode:
        return self._mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def state(self) -> AircraftState:
        """The latest aircraft state (runway frame, SI)."""
        return self._state

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint the backend was last commanded."""
        return self._setpoint

    @property
    def sim_time_s(self) -> float:
        """Simulation time (s) since reset, as counted in ticks."""
        return self._ticks * self.dt_s

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        return tuple(self._mission)

    @property
    def params(self) -> dict[str, float]:
        return {p.name: p.value for p in self._params}

    @property
    def urls(self) -> list[str]:
        """The bound URLs (``tcp:HOST:PORT`` / ``udp:HOST:PORT``), available after ``open()``."""
        return [e.url for e in self._endpoints]

    @property
    def url(self) -> str:
        """The first bound URL."""
        if not self._endpoints:
            raise RuntimeError("the vehicle is not open yet: call open() or start() first")
        return self._endpoints[0].url

    @property
    def port(self) -> int:
        """The port actually bound by the first listen URL."""
        if not self._endpoints:
            raise RuntimeError("the vehicle is not open yet: call open() or start() first")
        return self._endpoints[0].port

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- lifecycle -------------------------------------------------------------------------------------------

    def _reset_runtime(self) -> None:
        self._ticks = 0
        self._mode = self._initial_mode
        self._armed = True
        self._setpoint = self._initial_setpoint or _hold_setpoint(self._initial, None, self._limits())
        self._state = self._initial
        self._prev_state = self._initial
        self._heartbeat = _Stream(1.0)
        self._streams = {name: _Stream(1.0 / hz) for name, hz in DEFAULT_RATES_HZ.items()}
        self._mission: list[MissionItem] = []
        self._upload: _Upload | None = None

    def reset(self) -> AircraftState:
        """Reset the backend to the initial state and setpoint, time 0, initial mode; returns the state."""
        self._reset_runtime()
        self._state = self._backend.reset(self._initial, self._setpoint)
        self._prev_state = self._state
        self._is_reset = True
        return self._state

    def open(self) -> list[str]:
        """Bind the listen URLs (OSError if one cannot be bound), reset the backend; return the bound URLs."""
        if self._endpoints:
            return self.urls
        try:
            for spec in self._specs:
                self._endpoints.append(_TcpEndpoint(spec) if spec.kind == "tcp" else _UdpEndpoint(spec))
        except OSError:
            self.close()
            raise
        if not self._is_reset:
            self.reset()
        for url in self.urls:
            logger.info("listening %s", url)
        return self.urls

    def close(self) -> None:
        """Close every socket (idempotent)."""
        for endpoint in self._endpoints:
            endpoint.close()
        self._endpoints = []

    def start(self) -> Vehicle:
        """Open and serve in a daemon thread; returns self once the sockets are bound."""
        if self.running:
            raise RuntimeError("the vehicle is already running")
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def _thread_main(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # kept for the owner: the thread must not die silently
            logger.exception("vehicle loop failed")
            self.error = exc

    def request_stop(self) -> None:
        """Ask ``run()`` to return within one poll (<= 50 ms); safe from signal handlers and other threads."""
        self._stop.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving, join the thread (at most ``timeout_s``) and close the sockets."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                logger.warning("vehicle thread did not stop within %.1f s", timeout_s)
            self._thread = None
        self.close()

    def __enter__(self) -> Vehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self) -> None:
        """Serve until ``request_stop()``: step the backend at speedup x real time and handle the sockets.

        If the host cannot keep up with the speedup, the backlog is dropped (simulation time then runs slower
        than asked, never in bursts) and a warning is logged once.
        """
        self.open()
        wall_period = 1.0 / (self.tick_hz * self.speedup)
        max_batch = max(1, int(0.02 / wall_period))  # ticks per loop pass before servicing the sockets
        max_lag = max(max_batch * 4, int(self.tick_hz * self.speedup))  # one wall second of ticks
        wall0, ticks0 = time.monotonic(), self._ticks
        warned = False
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                behind = ticks0 + int((now - wall0) / wall_period) - self._ticks
                if behind > max_lag:
                    if not warned:
                        logger.warning("cannot keep up with speedup %g; running slower", self.speedup)
                        warned = True
                    wall0, ticks0, behind = now, self._ticks, 1
                for _ in range(min(behind, max_batch)):
                    self._tick()
                self._service_timeouts(time.monotonic())
                next_wall = wall0 + (self._ticks - ticks0 + 1) * wall_period
                self._poll(min(max(next_wall - time.monotonic(), 0.0), 0.05))
        finally:
            self.close()

    # -- socket-free interface -------------------------------------------------------------------------------

    def attach(self, peer: Peer) -> None:
        """Send telemetry to ``peer`` too (e.g. a MemoryPeer)."""
        self._memory_peers.append(peer)

    def detach(self, peer: Peer) -> None:
        if peer in self._memory_peers:
            self._memory_peers.remove(peer)

    def feed(self, peer: Peer, data: bytes) -> None:
        """Parse ``data`` received from ``peer`` and handle every complete, valid message; drop the rest."""
        if not self._is_reset:
            self.reset()
        try:
            messages = peer.parser.parse_buffer(data) or []
        except Exception as exc:  # a parser bug must not kill the vehicle: start that peer's stream afresh
            logger.debug("%s: parser error %r; resetting its parser", peer.name, exc)
            peer.reset_parser()
            return
        for msg in messages:
            name = msg.get_type()
            handler = self._handlers.get(name)
            if handler is None:
                continue  # BAD_DATA, UNKNOWN_*, heartbeats and everything we do not answer
            try:
                handler(peer, msg)
            except Exception:
                logger.exception("%s: failed to handle %s", peer.name, name)

    def advance(self, ticks: int = 1) -> AircraftState:
        """Step ``ticks`` ticks now (no wall clock), with the telemetry that falls due; return the state."""
        if not self._is_reset:
            self.reset()
        for _ in range(ticks):
            self._tick()
        return self._state

    # -- simulation ------------------------------------------------------------------------------------------

    def _tick(self) -> None:
        self._prev_state = self._state
        self._state = self._backend.step(self.dt_s)
        self._ticks += 1
        self._emit_due(self._ticks * self.dt_s)

    def _emit_due(self, t: float) -> None:
        peers = self._all_peers()
        if _due(self._heartbeat, t) and peers:
            self._send(peers, self._heartbeat_msg())
        for name, stream in self._streams.items():
            if _due(stream, t) and peers:
                self._send(peers, self._telemetry_msg(name))

    # -- sending ---------------------------------------------------------------------------------------------

    def _all_peers(self) -> list[Peer]:
        peers: list[Peer] = [p for p in self._memory_peers if not p.closed]
        for endpoint in self._endpoints:
            peers.extend(endpoint.peers())
        return peers

    def _send(self, peers: Sequence[Peer], msg: MAVMessage) -> None:
        try:
            data = msg.pack(self._encoder)
        except Exception as exc:  # an unencodable field value is a bug, but the vehicle keeps serving
            logger.error("cannot encode %s: %r", msg.get_type(), exc)
            return
        self._encoder.seq = (self._encoder.seq + 1) % 256
        for peer in peers:
            peer.send(data)

    def _reply(self, peer: Peer, msg: MAVMessage) -> None:
        self._send([peer], msg)

    def _ack(self, peer: Peer, msg: Any, command: int, result: int) -> None:
        logger.debug("%s: command %d -> %s", peer.name, command, _RESULT_NAMES.get(result, result))
        self._reply(
            peer,
            self._encoder.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()),
        )

    # -- telemetry messages ----------------------------------------------------------------------------------

    def _time_boot_ms(self) -> int:
        return _clamp_int(self._state.time_s * 1000.0, 0, 0xFFFFFFFF)

    def _geodetic(self) -> tuple[float, float, float]:
        s = self._state
        if self._geo_cache is None or self._geo_cache[0] != s.time_s:
            lat, lon, alt = airfield.runway_to_geodetic(s.x_m, s.y_m, s.alt_m_msl)
            self._geo_cache = (s.time_s, (float(lat), float(lon), float(alt)))
        return self._geo_cache[1]

    def _heartbeat_msg(self) -> MAVMessage:
        return self._encoder.heartbeat_encode(
            mavlink.MAV_TYPE_FIXED_WING,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode_for(self._mode, self._armed),
            int(self._mode),
            mavlink.MAV_STATE_ACTIVE,
            3,
        )

    def _telemetry_msg(self, name: str) -> MAVMessage:
        s, enc = self._state, self._encoder
        if name == "SYS_STATUS":
            # No fence is present, yet ArduPilot reports its health bit set (unbreached); ground stations read
            # a cleared bit as a breach.
            health = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
            return enc.sys_status_encode(_SENSORS, _SENSORS, health, 200, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        if name == "ATTITUDE":
            return self._attitude_msg()
        if name == "VFR_HUD":
            return enc.vfr_hud_encode(
                s.airspeed_m_s,
                s.groundspeed_m_s,
                _clamp_int(_bearing_deg(s.heading_rad), 0, 360) % 360,
                _clamp_int(s.throttle * 100.0, 0, 100),
                s.alt_m_msl,
                s.vs_m_s,
            )
        lat, lon, alt = self._geodetic()
        lat_e7 = _clamp_int(lat * 1e7, -900_000_000, 900_000_000)
        lon_e7 = _clamp_int(lon * 1e7, -1_800_000_000, 1_800_000_000)
        alt_mm = _clamp_int(alt * 1000.0, -(2**31), 2**31 - 1)
        course = _bearing_deg(s.course_rad)
        if name == "GPS_RAW_INT":
            return enc.gps_raw_int_encode(
                _clamp_int(s.time_s * 1e6, 0, 2**64 - 1),
                mavlink.GPS_FIX_TYPE_3D_FIX,
                lat_e7,
                lon_e7,
                alt_mm,
                100,
                150,
                _clamp_int(s.groundspeed_m_s * 100.0, 0, 65534),
                _clamp_int(course * 100.0, 0, 36000) % 36000,
                12,
            )
        if name == "GLOBAL_POSITION_INT":
            c = math.radians(course)
            return enc.global_position_int_encode(
                self._time_boot_ms(),
                lat_e7,
                lon_e7,
                alt_mm,
                _clamp_int((s.alt_m_msl - airfield.FIELD_ELEVATION_M) * 1000.0, -(2**31), 2**31 - 1),
                _clamp_int(s.groundspeed_m_s * math.cos(c) * 100.0, -32768, 32767),
                _clamp_int(s.groundspeed_m_s * math.sin(c) * 100.0, -32768, 32767),
                _clamp_int(-s.vs_m_s * 100.0, -32768, 32767),
                _clamp_int(_bearing_deg(s.heading_rad) * 100.0, 0, 36000) % 36000,
            )
        raise ValueError(f"not a streamed message: {name!r}")

    def _attitude_msg(self) -> MAVMessage:
        s, p = self._state, self._prev_state
        dt = s.time_s - p.time_s
        yaw_deg = _bearing_deg(s.heading_rad)
        yaw = math.radians(yaw_deg if yaw_deg < 180.0 else yaw_deg - 360.0)
        if dt > 0:
            # Euler-angle rates from the last tick; yaw rate is clockwise-positive, the course CCW-positive.
            dheading = (s.heading_rad - p.heading_rad + math.pi) % (2.0 * math.pi) - math.pi
            rates = ((s.roll_rad - p.roll_rad) / dt, (s.pitch_rad - p.pitch_rad) / dt, -dheading / dt)
        else:
            rates = (0.0, 0.0, 0.0)
        return self._encoder.attitude_encode(self._time_boot_ms(), s.roll_rad, s.pitch_rad, yaw, *rates)

    def _home_msg(self) -> MAVMessage:
        lat, lon, alt = self._home
        return self._encoder.home_position_encode(
            _clamp_int(float(lat) * 1e7, -900_000_000, 900_000_000),
            _clamp_int(float(lon) * 1e7, -1_800_000_000, 1_800_000_000),
            _clamp_int(float(alt) * 1000.0, -(2**31), 2**31 - 1),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            _clamp_int(self._state.time_s * 1e6, 0, 2**64 - 1),
        )

    def _autopilot_version_msg(self) -> MAVMessage:
        zeros8 = [0] * 8
        return self._encoder.autopilot_version_encode(
            _CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0, [0] * 18
        )

    def _message_by_id(self, msg_id: int) -> MAVMessage | None:
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat_msg()
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_msg()
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version_msg()
        if msg_id in _STREAM_BY_ID:
            return self._telemetry_msg(_STREAM_BY_ID[msg_id])
        return None

    # -- message handlers ------------------------------------------------------------------------------------

    @staticmethod
    def _for_us(msg: Any) -> bool:
        """Addressed to us or broadcast? Messages for other systems are ignored, as ArduPilot does."""
        return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)

    def _on_command_long(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._handle_command(peer, msg, _Command(msg.command, mavlink.MAV_FRAME_GLOBAL, params))

    def _on_command_int(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._handle_command(peer, msg, _Command(msg.command, msg.frame, params))

    def _handle_command(self, peer: Peer, msg: Any, cmd: _Command) -> None:
        handler = {
            mavlink.MAV_CMD_GUIDED_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE: self._cmd_change_altitude,
            mavlink.MAV_CMD_GUIDED_CHANGE_HEADING: self._cmd_change_heading,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
        }.get(cmd.command)
        result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(peer, cmd)
        self._ack(peer, msg, cmd.command, result)

    # Setpoints --------------------------------------------------------------------------------------------

    def _limits(self) -> tuple[float, float]:
        return self._param("AIRSPEED_MIN"), self._param("AIRSPEED_MAX")

    def _apply_setpoint(self, **changes: float) -> int:
        if self._mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        try:
            new = self._setpoint.replace(**changes)
        except ValueError:
            return mavlink.MAV_RESULT_DENIED
        self._backend.command(new)
        self._setpoint = new
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, peer: Peer, cmd: _Command) -> int:
        if self._mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        low, high = self._limits()
        if not _finite(cmd.p1, cmd.p2, cmd.p3) or cmd.p1 != mavlink.SPEED_TYPE_AIRSPEED:
            return mavlink.MAV_RESULT_DENIED
        if not low <= cmd.p2 <= high:
            return mavlink.MAV_RESULT_DENIED
        return self._apply_setpoint(airspeed_m_s=cmd.p2)

    def _cmd_change_altitude(self, peer: Peer, cmd: _Command) -> int:
        if self._mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        if cmd.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            offset = 0.0
        elif cmd.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            offset = float(self._home[2])
        else:
            return mavlink.MAV_RESULT_DENIED
        if not _finite(cmd.p3, cmd.p7) or cmd.p3 <= 0:
            return mavlink.MAV_RESULT_DENIED
        alt = cmd.p7 + offset
        if not airfield.FIELD_ELEVATION_M <= alt <= MAX_ALTITUDE_M_MSL:
            return mavlink.MAV_RESULT_DENIED
        return self._apply_setpoint(alt_m_msl=alt, climb_rate_m_s=cmd.p3)

    def _cmd_change_heading(self, peer: Peer, cmd: _Command) -> int:
        if self._mode != PlaneMode.GUIDED:
            return mavlink.MAV_RESULT_FAILED
        if not _finite(cmd.p1, cmd.p2, cmd.p3):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p1 not in (mavlink.HEADING_TYPE_COURSE_OVER_GROUND, mavlink.HEADING_TYPE_HEADING):
            return mavlink.MAV_RESULT_DENIED
        if not (0.0 <= cmd.p2 < 360.0) or cmd.p3 <= 0:
            return mavlink.MAV_RESULT_DENIED
        return self._apply_setpoint(heading_deg=cmd.p2, max_centripetal_m_s2=cmd.p3)

    # Modes ------------------------------------------------------------------------------------------------

    def _set_mode(self, base_mode: float, custom_mode: float) -> int:
        if not _finite(base_mode, custom_mode) or not 0 <= base_mode <= 255:
            return mavlink.MAV_RESULT_DENIED
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or custom_mode != int(custom_mode):
            return mavlink.MAV_RESULT_DENIED
        try:
            mode = PlaneMode(int(custom_mode))
        except ValueError:
            return mavlink.MAV_RESULT_DENIED
        if mode != self._mode:
            # Every mode change starts by holding what the aircraft is doing now; GUIDED setpoints follow.
            hold = _hold_setpoint(self._state, self._setpoint, self._limits())
            self._backend.command(hold)
            self._setpoint = hold
            logger.info("mode %s -> %s", self._mode.name, mode.name)
            self._mode = mode
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, peer: Peer, cmd: _Command) -> int:
        return self._set_mode(cmd.p1, cmd.p2)

    def _on_set_mode(self, peer: Peer, msg: Any) -> None:
        if msg.target_system != SYSTEM_ID:
            return
        self._ack(peer, msg, SET_MODE_ACK_COMMAND, self._set_mode(msg.base_mode, msg.custom_mode))

    def _cmd_arm_disarm(self, peer: Peer, cmd: _Command) -> int:
        if not _finite(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p1 == 1:
            return mavlink.MAV_RESULT_ACCEPTED  # already armed
        if cmd.p1 == 0:
            return mavlink.MAV_RESULT_FAILED  # a flying aeroplane is not disarmed
        return mavlink.MAV_RESULT_DENIED

    # Streams and requests ---------------------------------------------------------------------------------

    def _cmd_set_message_interval(self, peer: Peer, cmd: _Command) -> int:
        if not _finite(cmd.p1, cmd.p2) or cmd.p1 != int(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        name = _STREAM_BY_ID.get(int(cmd.p1))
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

    def _set_interval(self, name: str, interval_s: float) -> None:
        stream = self._streams[name]
        stream.interval_s = interval_s
        stream.next_due_s = self.sim_time_s + interval_s if interval_s > 0 else 0.0

    def _cmd_get_message_interval(self, peer: Peer, cmd: _Command) -> int:
        if not _finite(cmd.p1) or cmd.p1 != int(cmd.p1) or not 0 <= cmd.p1 <= 0xFFFF:
            return mavlink.MAV_RESULT_DENIED
        msg_id = int(cmd.p1)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            interval_us = 1_000_000
        elif msg_id in _STREAM_BY_ID:
            interval = self._streams[_STREAM_BY_ID[msg_id]].interval_s
            interval_us = _clamp_int(interval * 1e6, 0, 2**31 - 1) if interval > 0 else -1
        else:
            interval_us = 0  # not available
        self._reply(peer, self._encoder.message_interval_encode(msg_id, interval_us))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, peer: Peer, cmd: _Command) -> int:
        if not _finite(cmd.p1) or cmd.p1 != int(cmd.p1):
            return mavlink.MAV_RESULT_DENIED
        reply = self._message_by_id(int(cmd.p1))
        if reply is None:
            return mavlink.MAV_RESULT_DENIED
        self._reply(peer, reply)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, peer: Peer, cmd: _Command) -> int:
        self._reply(peer, self._home_msg())
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, peer: Peer, cmd: _Command) -> int:
        if cmd.p1 != 1:
            return mavlink.MAV_RESULT_DENIED
        self._reply(peer, self._autopilot_version_msg())
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        names = _DATA_STREAMS.get(msg.req_stream_id, ())
        rate = msg.req_message_rate
        for name in names:
            self._set_interval(name, 1.0 / rate if msg.start_stop and rate > 0 else 0.0)

    # Parameters -------------------------------------------------------------------------------------------

    def _param(self, name: str) -> float:
        return self._params[self._param_index[name]].value

    def _param_value_msg(self, index: int) -> MAVMessage:
        p = self._params[index]
        return self._encoder.param_value_encode(p.name.encode("ascii"), p.value, p.param_type, len(self._params), index)

    def _on_param_request_list(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        for index in range(len(self._params)):
            self._reply(peer, self._param_value_msg(index))

    def _on_param_request_read(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        if msg.param_index == -1:
            index = self._param_index.get(msg.param_id)
        else:
            index = msg.param_index if 0 <= msg.param_index < len(self._params) else None
        if index is not None:  # unknown parameters get no answer, as ArduPilot does
            self._reply(peer, self._param_value_msg(index))

    def _on_param_set(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        index = self._param_index.get(msg.param_id)
        if index is None:
            return
        p = self._params[index]
        value = float(msg.param_value)
        if p.param_type != mavlink.MAV_PARAM_TYPE_REAL32 and math.isfinite(value):
            value = float(round(value))
        ok = p.writable and math.isfinite(value) and p.low <= value <= p.high
        if ok and p.name in ("AIRSPEED_MIN", "AIRSPEED_MAX"):
            low = value if p.name == "AIRSPEED_MIN" else self._param("AIRSPEED_MIN")
            high = value if p.name == "AIRSPEED_MAX" else self._param("AIRSPEED_MAX")
            ok = low < high
        if ok:
            p.value = value
        else:
            logger.info("%s: refused PARAM_SET %s = %r", peer.name, p.name, msg.param_value)
        # Both outcomes are answered with the value now in force, as ArduPilot does.
        self._reply(peer, self._param_value_msg(index))

    # Missions ---------------------------------------------------------------------------------------------

    def _mission_ack(self, peer: Peer, msg: Any, result: int, mission_type: int) -> None:
        self._reply(
            peer,
            self._encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type),
        )

    def _on_mission_request_list(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        count = len(self._mission) if msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        self._reply(
            peer,
            self._encoder.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type),
        )

    def _on_mission_count(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(peer, msg, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._mission_ack(peer, msg, mavlink.MAV_MISSION_NO_SPACE, msg.mission_type)
            return
        if msg.count == 0:
            self._mission = []
            self._upload = None
            self._mission_ack(peer, msg, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)
            return
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        self._upload = _Upload(peer, target, msg.count, [], time.monotonic())
        self._request_item()

    def _request_item(self) -> None:
        up = self._upload
        assert up is not None
        up.last_wall_s = time.monotonic()
        self._reply(
            up.peer,
            self._encoder.mission_request_int_encode(
                up.target[0], up.target[1], len(up.items), mavlink.MAV_MISSION_TYPE_MISSION
            ),
        )

    def _on_mission_item_int(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg) or msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        self._store_item(peer, msg, msg.x, msg.y)

    def _on_mission_item(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg) or msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if msg.frame in _GLOBAL_FRAMES:
            x, y = _clamp_int(msg.x * 1e7, -(2**31), 2**31 - 1), _clamp_int(msg.y * 1e7, -(2**31), 2**31 - 1)
        else:
            x, y = _clamp_int(msg.x * 1e4, -(2**31), 2**31 - 1), _clamp_int(msg.y * 1e4, -(2**31), 2**31 - 1)
        self._store_item(peer, msg, x, y)

    def _store_item(self, peer: Peer, msg: Any, x: int, y: int) -> None:
        up = self._upload
        if up is None or up.peer is not peer:
            return
        if msg.seq != len(up.items):
            self._request_item()
            return
        up.items.append(
            MissionItem(
                msg.seq,
                msg.frame,
                msg.command,
                msg.current,
                msg.autocontinue,
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                x,
                y,
                msg.z,
            )
        )
        up.retries = 0
        if len(up.items) < up.count:
            self._request_item()
            return
        self._mission = up.items
        self._upload = None
        logger.info("%s: stored a mission of %d items", peer.name, len(self._mission))
        self._mission_ack(peer, msg, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)

    def _on_mission_request(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self._mission):
            self._mission_ack(peer, msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        it = self._mission[msg.seq]
        ts, tc = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = self._encoder.mission_item_int_encode(
                ts,
                tc,
                it.seq,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        else:
            scale = 1e-7 if it.frame in _GLOBAL_FRAMES else 1e-4
            reply = self._encoder.mission_item_encode(
                ts,
                tc,
                it.seq,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x * scale,
                it.y * scale,
                it.z,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        self._reply(peer, reply)

    def _on_mission_clear_all(self, peer: Peer, msg: Any) -> None:
        if not self._for_us(msg):
            return
        if msg.mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._mission = []
            self._upload = None
        self._mission_ack(peer, msg, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _service_timeouts(self, now_wall_s: float) -> None:
        up = self._upload
        if up is None or now_wall_s - up.last_wall_s < MISSION_RETRY_S:
            return
        if up.peer.closed or up.retries >= MISSION_MAX_RETRIES:
            logger.info("%s: mission upload abandoned at %d of %d items", up.peer.name, len(up.items), up.count)
            self._upload = None
            return
        up.retries += 1
        self._request_item()

    # -- sockets ---------------------------------------------------------------------------------------------

    def _poll(self, timeout_s: float) -> None:
        readers: list[Any] = []
        writers: list[Any] = []
        for endpoint in self._endpoints:
            readers.append(endpoint.sock)
            if isinstance(endpoint, _TcpEndpoint):
                endpoint.clients = [c for c in endpoint.clients if not c.closed]
                readers.extend(c.sock for c in endpoint.clients)
                writers.extend(c.sock for c in endpoint.clients if c.pending)
        if not readers:
            time.sleep(timeout_s)
            return
        try:
            readable, writable, _ = select.select(readers, writers, [], timeout_s)
        except (OSError, ValueError):  # a socket closed under us; the next pass rebuilds the lists
            return
        readable_set, writable_set = set(readable), set(writable)
        for endpoint in list(self._endpoints):
            if isinstance(endpoint, _TcpEndpoint):
                self._service_tcp(endpoint, readable_set, writable_set)
            elif endpoint.sock in readable_set:
                self._service_udp(endpoint)

    def _service_tcp(self, endpoint: _TcpEndpoint, readable: set[Any], writable: set[Any]) -> None:
        if endpoint.sock in readable:
            try:
                sock, address = endpoint.sock.accept()
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                logger.warning("accept on %s failed: %s", endpoint.url, exc)
            else:
                client = _TcpPeer(sock, address)
                endpoint.clients.append(client)
                logger.info("%s: client connected %s", endpoint.url, client.name)
                self._send([client], self._heartbeat_msg())  # so it need not wait up to a second
        for client in list(endpoint.clients):
            if client.closed:
                continue
            if client.sock in writable:
                client.flush()
            if client.sock in readable:
                self._read_tcp(client)

    def _read_tcp(self, client: _TcpPeer) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            logger.info("%s: receive failed (%s); closing", client.name, exc)
            client.close()
            return
        if not data:
            logger.info("%s: disconnected", client.name)
            client.close()
            return
        self.feed(client, data)

    def _service_udp(self, endpoint: _UdpEndpoint) -> None:
        for _ in range(64):  # bounded, so a flood cannot starve the simulation
            try:
                data, address = endpoint.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED from an earlier sendto
                logger.debug("%s: recvfrom failed: %s", endpoint.url, exc)
                return
            peer = endpoint.peer
            if peer.address != address:
                if peer.address is not None:
                    peer.reset_parser()
                peer.address = address
                logger.info("%s: talking to %s:%d", endpoint.url, address[0], address[1])
            self.feed(peer, data)


_GLOBAL_FRAMES: Final = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)


def _looks_like_backend(backend: object) -> bool:
    """Duck-type check on the class: isinstance() against the Protocol would read ``state`` before reset."""
    cls = type(backend)
    return all(callable(getattr(cls, name, None)) for name in ("reset", "command", "step")) and hasattr(cls, "state")


def _due(stream: _Stream, t: float) -> bool:
    """Whether ``stream`` is due at simulation time ``t``; advances its schedule when it is."""
    if stream.interval_s <= 0 or t + 1e-9 < stream.next_due_s:
        return False
    stream.next_due_s += stream.interval_s
    if stream.next_due_s <= t:  # fell behind (rate raised, or slower ticks than the rate): no bursts
        stream.next_due_s = t + stream.interval_s
    return True


def _hold_setpoint(state: AircraftState, previous: Setpoint | None, limits: tuple[float, float]) -> Setpoint:
    """Hold the current heading, altitude (field elevation .. MAX_ALTITUDE) and airspeed (within limits)."""
    low, high = limits
    base = previous or Setpoint(
        airspeed_m_s=max(low, 1.0),
        alt_m_msl=airfield.FIELD_ELEVATION_M,
        climb_rate_m_s=DEFAULT_CLIMB_RATE_M_S,
        heading_deg=0.0,
    )
    airspeed = state.airspeed_m_s if math.isfinite(state.airspeed_m_s) else base.airspeed_m_s
    alt = state.alt_m_msl if math.isfinite(state.alt_m_msl) else base.alt_m_msl
    heading = _bearing_deg(state.heading_rad) if math.isfinite(state.heading_rad) else base.heading_deg
    return base.replace(
        airspeed_m_s=min(max(airspeed, low), high),
        alt_m_msl=min(max(alt, airfield.FIELD_ELEVATION_M), MAX_ALTITUDE_M_MSL),
        heading_deg=_wrap_bearing(heading),
    )
