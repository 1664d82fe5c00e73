"""The app's MAVLink link to the vehicle (an ArduPlane, real SITL or ``python -m sim``).

This is the only module of ``app`` that imports pymavlink. Everything it hands out is a small frozen
dataclass (``VehicleState``, ``CommandResult``); pymavlink objects appear only in the raw hooks meant for a
ground-station forwarder (``on_message``, ``send``, ``encoder``).

Identity: MAVLink 2 (ardupilotmega dialect), source system ``GCS_SYSTEM_ID`` = 255 (ArduPilot's default
SYSID_MYGCS, so the vehicle's GCS failsafe sees our heartbeat) and component ``PLANNER_COMPONENT_ID`` = 195
(MAV_COMP_ID_PATHPLANNER). Not 190 (MAV_COMP_ID_MISSIONPLANNER): QGroundControl and Mission Planner use 255/190,
and a forwarded ground station's COMMAND_ACKs must never be taken for ours.

Threading model: ``Link.open`` starts ONE daemon thread ("mavlink-link") that owns receiving: it reads the
socket (``select`` with <= 0.1 s timeouts), decodes every message, updates the latest ``VehicleState`` and
the queue of states, matches COMMAND_ACKs to waiting commands, calls the ``on_message`` callbacks, and sends
our HEARTBEAT (MAV_TYPE_GCS) at ``heartbeat_hz`` (1 Hz wall time). Every public method is thread-safe: shared
data sits under one lock, sends are serialised by a second lock, and command transactions (``set_mode``,
``request_streams``, ``send_setpoint``) run one at a time. Every wait has a timeout in WALL seconds.

The flight loop's view: ``wait_heartbeat``, ``request_streams``, ``set_mode("GUIDED")``; then per decision
``wait_state(t)`` (blocks until telemetry reaches simulation time t), ``drain_states()`` (every sample since
the last call), ``send_setpoint(...)``, and ``check_alive()`` (LinkError once the vehicle is silent for
``link_timeout_s``, 3 s by default, or the connection failed).

Time: ``VehicleState.sim_time_s`` is the vehicle's clock (time_boot_ms: simulation time for a simulator).
Stream rates are in vehicle time too, so at speedup K a 4 Hz stream arrives at 4 K Hz of wall time, while
acks, timeouts and the link timeout are wall time: 1 wall second of waiting is K seconds of flight.
"""

from __future__ import annotations

import collections
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.errors import ConfigError, LinkError

logger = logging.getLogger(__name__)

#: A decoded pymavlink message (only the raw hooks expose these).
MAVMessage: TypeAlias = Any
MessageCallback: TypeAlias = Callable[[MAVMessage], None]

GCS_SYSTEM_ID: Final = 255
PLANNER_COMPONENT_ID: Final = mavlink.MAV_COMP_ID_PATHPLANNER  # 195
#: Wall seconds without any message from the vehicle after which the link counts as lost.
DEFAULT_LINK_TIMEOUT_S: Final = 3.0
#: Wall seconds a whole setpoint transaction (three commands, pipelined) may wait for its acks.
DEFAULT_SETPOINT_TIMEOUT_S: Final = 1.0
#: Wall seconds between retransmissions of a command that has not been acknowledged yet.
RESEND_INTERVAL_S: Final = 0.5
#: Longest single wait of the link thread on the socket (wall s): bounds the reaction to close().
POLL_S: Final = 0.1
#: A send that cannot complete within this many wall seconds (the vehicle stopped reading) fails the link.
SEND_TIMEOUT_S: Final = 2.0
#: Wall seconds between attempts to connect to a TCP port that refuses (the vehicle may be starting).
CONNECT_RETRY_S: Final = 0.2
#: At most this many states are queued between two ``drain_states`` calls (the oldest are dropped).
MAX_QUEUED_STATES: Final = 20_000
#: Result of a command whose ack did not arrive within the timeout (not a MAV_RESULT name).
TIMEOUT_RESULT: Final = "TIMEOUT"

#: ArduPlane's mode numbers (HEARTBEAT.custom_mode) and names, as ArduPlane and ground stations spell them.
PLANE_MODES: Final[dict[int, str]] = {
    0: "MANUAL",
    1: "CIRCLE",
    2: "STABILIZE",
    3: "TRAINING",
    4: "ACRO",
    5: "FBWA",
    6: "FBWB",
    7: "CRUISE",
    8: "AUTOTUNE",
    10: "AUTO",
    11: "RTL",
    12: "LOITER",
    13: "TAKEOFF",
    14: "AVOID_ADSB",
    15: "GUIDED",
    16: "INITIALISING",
    17: "QSTABILIZE",
    18: "QHOVER",
    19: "QLOITER",
    20: "QLAND",
    21: "QRTL",
    22: "QAUTOTUNE",
    23: "QACRO",
    24: "THERMAL",
    25: "LOITERALTQLAND",
    26: "AUTOLAND",
}
PLANE_MODE_NUMBERS: Final[dict[str, int]] = {name: number for number, name in PLANE_MODES.items()}

#: The telemetry a VehicleState is assembled from (request_streams sets their rates).
STATE_MESSAGES: Final = ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD")
_MESSAGE_IDS: Final = {
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD,
}
_UNKNOWN_HDG: Final = 65535  # GLOBAL_POSITION_INT.hdg when the heading is not known
_MIN_GROUNDSPEED_FOR_COURSE_M_S: Final = 0.5


def mode_name(custom_mode: int) -> str:
    """ArduPlane mode name of a HEARTBEAT custom_mode ("MODE_<n>" for numbers ArduPlane does not define)."""
    return PLANE_MODES.get(int(custom_mode), f"MODE_{int(custom_mode)}")


def mode_number(name: str) -> int:
    """ArduPlane mode number of ``name`` (case-insensitive); ConfigError naming the valid modes otherwise."""
    number = PLANE_MODE_NUMBERS.get(str(name).strip().upper())
    if number is None:
        raise ConfigError(f"unknown ArduPlane mode {name!r}; known modes: {', '.join(PLANE_MODE_NUMBERS)}")
    return number


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums.get(enum, {}).get(int(value))
    name = entry.name if entry is not None else f"{prefix}{int(value)}"
    return str(name).removeprefix(prefix) if prefix == "MAV_RESULT_" else str(name)


def command_name(command: int) -> str:
    """MAV_CMD name of a command number, e.g. 43000 -> "MAV_CMD_GUIDED_CHANGE_SPEED"."""
    return _enum_name("MAV_CMD", command, "MAV_CMD_")


def result_name(result: int) -> str:
    """MAV_RESULT name without its prefix, e.g. 0 -> "ACCEPTED", 4 -> "FAILED"."""
    return _enum_name("MAV_RESULT", result, "MAV_RESULT_")


# --- value types --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleState:
    """One telemetry sample: a GLOBAL_POSITION_INT with the latest VFR_HUD, ATTITUDE and HEARTBEAT before it.

    sim_time_s: the vehicle's time_boot_ms in seconds (simulation time for a simulator); x_m, y_m: runway
    frame (m); alt_m_msl: altitude (m MSL); lat_deg, lon_deg: WGS84 (deg); heading_deg: nose heading, degrees
    true in [0, 360); course_deg: course over ground from the NED velocity, degrees true in [0, 360) (the
    heading when slower than 0.5 m/s); airspeed_m_s: VFR_HUD airspeed; groundspeed_m_s: horizontal speed over
    ground; vs_m_s: vertical speed, climb positive; roll_rad (right wing down positive), pitch_rad (nose up
    positive) from ATTITUDE; mode: ArduPlane mode name ("GUIDED", ...); armed: HEARTBEAT's safety-armed bit.
    """

    sim_time_s: float
    x_m: float
    y_m: float
    alt_m_msl: float
    lat_deg: float
    lon_deg: float
    heading_deg: float
    course_deg: float
    airspeed_m_s: float
    groundspeed_m_s: float
    vs_m_s: float
    roll_rad: float
    pitch_rad: float
    mode: str
    armed: bool


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one command: ``command`` its MAV_CMD name (e.g. "MAV_CMD_GUIDED_CHANGE_SPEED"),
    ``result`` the MAV_RESULT name of its ack ("ACCEPTED", "DENIED", "FAILED", "UNSUPPORTED",
    "TEMPORARILY_REJECTED", ...) or "TIMEOUT" when no ack came, and ``latency_s`` the wall seconds from its
    first transmission to the ack (to giving up, for "TIMEOUT")."""

    command: str
    result: str
    latency_s: float

    @property
    def ok(self) -> bool:
        return self.result == "ACCEPTED"


# --- decoding -----------------------------------------------------------------------------------------------


def _bearing(deg: float) -> float:
    b = float(deg) % 360.0
    return 0.0 if b >= 360.0 else b


class StateDecoder:
    """Assembles ``VehicleState`` samples from ONE vehicle's messages (no socket, not thread-safe).

    ``feed(msg)`` keeps the latest HEARTBEAT, VFR_HUD and ATTITUDE and returns a state for every
    GLOBAL_POSITION_INT once all three have been seen (earlier position samples return None, so every
    state is complete); any other message returns None.
    """

    def __init__(self) -> None:
        self._heartbeat: Any = None
        self._hud: Any = None
        self._attitude: Any = None

    def feed(self, msg: MAVMessage) -> VehicleState | None:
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

    def _assemble(self, pos: Any) -> VehicleState:
        hb, hud, att = self._heartbeat, self._hud, self._attitude
        lat, lon, alt = pos.lat * 1e-7, pos.lon * 1e-7, pos.alt * 1e-3
        x, y, _ = airfield.geodetic_to_runway(lat, lon, alt)
        vn, ve = pos.vx * 0.01, pos.vy * 0.01  # m/s north, east
        heading = pos.hdg * 0.01 if pos.hdg != _UNKNOWN_HDG else float(hud.heading)
        heading = _bearing(heading)
        groundspeed = math.hypot(vn, ve)
        course = (
            _bearing(math.degrees(math.atan2(ve, vn))) if groundspeed >= _MIN_GROUNDSPEED_FOR_COURSE_M_S else heading
        )
        return VehicleState(
            sim_time_s=pos.time_boot_ms * 1e-3,
            x_m=float(x),
            y_m=float(y),
            alt_m_msl=alt,
            lat_deg=lat,
            lon_deg=lon,
            heading_deg=heading,
            course_deg=course,
            airspeed_m_s=float(hud.airspeed),
            groundspeed_m_s=groundspeed,
            vs_m_s=-pos.vz * 0.01,
            roll_rad=float(att.roll),
            pitch_rad=float(att.pitch),
            mode=mode_name(hb.custom_mode),
            armed=bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        )


def is_vehicle_heartbeat(msg: MAVMessage) -> bool:
    """A HEARTBEAT from an autopilot (not from a ground station, an onboard computer or another GCS-like peer)."""
    return bool(
        msg.get_type() == "HEARTBEAT"
        and msg.type != mavlink.MAV_TYPE_GCS
        and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
    )


# --- transports ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: ``kind`` "tcp", "udpin" or "udpout", ``host`` and ``port``."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


_KINDS: Final = {"tcp": "tcp", "udpin": "udpin", "udp": "udpin", "udpout": "udpout"}


def parse_link_url(url: str) -> LinkUrl:
    """Parse a pymavlink-style URL: ``tcp:HOST:PORT`` (connect, as to SITL), ``udpin:HOST:PORT`` (``udp:``:
    listen there; replies go to the last sender) or ``udpout:HOST:PORT`` (send there). A missing host means
    127.0.0.1. ConfigError for anything else."""
    if not isinstance(url, str):
        raise ConfigError(f"link URL must be a string, got {url!r}")
    scheme, sep, rest = url.strip().partition(":")
    kind = _KINDS.get(scheme.lower())
    if not sep or kind is None:
        raise ConfigError(f"link URL {url!r} must look like tcp:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT")
    host, sep, port_text = rest.rpartition(":")
    host = host if sep and host else "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"link URL {url!r} has no valid port number") from None
    low = 0 if kind == "udpin" else 1
    if not low <= port <= 65535:
        raise ConfigError(f"link URL {url!r}: port must be in {low}..65535, got {port}")
    return LinkUrl(kind, host, port)


class Transport:
    """What a Link talks through (sockets here; an in-memory stand-in in tests): bytes in and out.

    ``recv(timeout_s)`` returns b"" when nothing arrived within ``timeout_s`` and raises LinkError when the
    connection is gone; ``send`` raises LinkError when the bytes cannot be sent; ``name`` names the peer in
    messages. Only the link thread calls ``recv``; ``send`` is called under the link's send lock.
    """

    name: str

    def recv(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _TcpTransport(Transport):
    def __init__(self, url: LinkUrl, timeout_s: float) -> None:
        self.name = str(url)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                sock = socket.create_connection((url.host, url.port), timeout=max(remaining, 0.01))
                break
            except ConnectionRefusedError:
                # The vehicle may still be starting (as SITL does): retry until the deadline.
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkError(
                        f"cannot connect to {url} within {timeout_s:g} s: connection refused (is the vehicle running?)"
                    ) from None
                time.sleep(min(CONNECT_RETRY_S, remaining))
            except OSError as exc:
                raise LinkError(f"cannot connect to {url}: {exc.strerror or exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(SEND_TIMEOUT_S)
        self.sock = sock

    def recv(self, timeout_s: float) -> bytes:
        try:
            readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
            if not readable:
                return b""
            data = self.sock.recv(65536)
        except (OSError, ValueError) as exc:
            raise LinkError(f"the connection to the vehicle at {self.name} failed: {exc}") from None
        if not data:
            raise LinkError(f"the vehicle at {self.name} closed the connection")
        return data

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError as exc:
            raise LinkError(f"cannot send to the vehicle at {self.name}: {exc}") from None

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()


class _UdpTransport(Transport):
    """udpin: bound to the URL, replies go to the last sender; udpout: sends to the URL, hears anyone."""

    def __init__(self, url: LinkUrl) -> None:
        self.name = str(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.remote: tuple[str, int] | None = None
        try:
            if url.kind == "udpin":
                self.sock.bind((url.host, url.port))
            else:
                self.remote = (url.host, url.port)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot listen on {url}: {exc.strerror or exc}") from None
        self._listen = url.kind == "udpin"

    def recv(self, timeout_s: float) -> bytes:
        try:
            readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
            if not readable:
                return b""
            data, address = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""  # an ICMP "port unreachable" from an earlier send: the peer is not up (yet)
        except (OSError, ValueError) as exc:
            raise LinkError(f"receiving on {self.name} failed: {exc}") from None
        if self._listen and address != self.remote:
            logger.info("%s: talking to %s:%d", self.name, address[0], address[1])
            self.remote = address
        return data

    def send(self, data: bytes) -> None:
        if self.remote is None:
            return  # udpin before anyone spoke to us: nowhere to send yet
        try:
            self.sock.sendto(data, self.remote)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # datagrams may be lost; a lost peer shows up as silence (the link timeout)
        except OSError as exc:
            raise LinkError(f"cannot send on {self.name}: {exc}") from None

    def close(self) -> None:
        self.sock.close()


# --- the link -----------------------------------------------------------------------------------------------


@dataclass
class _Pending:
    command: int
    message: Any  # the COMMAND_LONG / COMMAND_INT to (re)send
    first_sent_s: float = math.nan
    result: int | None = None
    acked_s: float = math.nan


class Link:
    """A MAVLink connection to one vehicle; see the module docstring for identity and threading.

    Make one with ``Link.open(url, timeout_s)`` (or ``Link(transport, ...)`` in tests), then
    ``wait_heartbeat``; use as a context manager or call ``close()``.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        source_system: int = GCS_SYSTEM_ID,
        source_component: int = PLANNER_COMPONENT_ID,
        link_timeout_s: float = DEFAULT_LINK_TIMEOUT_S,
        heartbeat_hz: float = 1.0,
        max_queued_states: int = MAX_QUEUED_STATES,
    ) -> None:
        for name, value in (("source_system", source_system), ("source_component", source_component)):
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise ValueError(f"{name} must be an integer in 1..255, got {value!r}")
        if not (math.isfinite(link_timeout_s) and link_timeout_s > 0):
            raise ValueError(f"link_timeout_s must be finite and positive, got {link_timeout_s!r}")
        if not (math.isfinite(heartbeat_hz) and heartbeat_hz >= 0):
            raise ValueError(f"heartbeat_hz must be finite and >= 0 (0 = no heartbeat), got {heartbeat_hz!r}")
        if max_queued_states < 1:
            raise ValueError(f"max_queued_states must be >= 1, got {max_queued_states!r}")
        self._transport = transport
        self.name = transport.name
        self.link_timeout_s = float(link_timeout_s)
        self._heartbeat_period_s = 1.0 / heartbeat_hz if heartbeat_hz > 0 else math.inf
        # Two codec objects: the link thread parses with one, senders pack with the other under _send_lock.
        self._parser = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._parser.robust_parsing = True
        self._encoder = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._ids = (source_system, source_component)

        self._cond = threading.Condition()  # guards everything below, down to _closed
        self._vehicle: tuple[int, int] | None = None
        self._decoder = StateDecoder()
        self._latest: VehicleState | None = None
        self._queue: collections.deque[VehicleState] = collections.deque(maxlen=max_queued_states)
        self._dropped_states = 0
        self._pending: dict[int, _Pending] = {}
        self._last_rx_s = time.monotonic()
        self._error: LinkError | None = None
        self._closed = False

        self._send_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._callbacks: list[MessageCallback] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        url: str,
        timeout_s: float = 5.0,
        *,
        source_system: int = GCS_SYSTEM_ID,
        source_component: int = PLANNER_COMPONENT_ID,
        link_timeout_s: float = DEFAULT_LINK_TIMEOUT_S,
        heartbeat_hz: float = 1.0,
    ) -> Link:
        """Connect to ``url`` (``parse_link_url``) and start the link thread; returns the running Link.

        timeout_s: wall seconds to wait for a TCP connection (a refused connection is retried until then).
        ConfigError for a bad URL, LinkError when the connection cannot be made. heartbeat_hz: our HEARTBEAT
        rate (wall time; 0 = none, e.g. for a link that only relays a ground station's traffic).
        """
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and positive, got {timeout_s!r}")
        spec = parse_link_url(url)
        transport: Transport = _TcpTransport(spec, timeout_s) if spec.kind == "tcp" else _UdpTransport(spec)
        try:
            link = cls(
                transport,
                source_system=source_system,
                source_component=source_component,
                link_timeout_s=link_timeout_s,
                heartbeat_hz=heartbeat_hz,
            )
        except BaseException:
            transport.close()
            raise
        link.start()
        logger.info("link open: %s as %d/%d", link.name, source_system, source_component)
        return link

    def start(self) -> None:
        """Start the link thread (``open`` does this)."""
        if self._thread is not None:
            raise RuntimeError("the link is already started")
        self._last_rx_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the link thread (joined for at most ``timeout_s``) and close the socket; idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                logger.warning("link thread did not stop within %.1f s", timeout_s)
        self._transport.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the vehicle and its telemetry -----------------------------------------------------------------------

    @property
    def vehicle(self) -> tuple[int, int] | None:
        """(system id, component id) of the vehicle, once its first HEARTBEAT arrived; None before."""
        with self._cond:
            return self._vehicle

    def wait_heartbeat(self, timeout_s: float = 5.0) -> tuple[int, int]:
        """Wait (at most ``timeout_s`` wall seconds) for a vehicle's HEARTBEAT; return its (system, component).

        The first autopilot heartbeat (not a ground station's) fixes the vehicle: telemetry and acks are only
        taken from it. LinkError on timeout or when the link fails meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._vehicle is None:
                self._raise_if_failed()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkError(f"no heartbeat from a vehicle at {self.name} within {timeout_s:g} s")
                self._cond.wait(min(remaining, POLL_S))
            return self._vehicle

    def latest(self) -> VehicleState | None:
        """The newest state (None before the first); no liveness check (see ``check_alive``)."""
        with self._cond:
            return self._latest

    def drain_states(self) -> list[VehicleState]:
        """Every state received since the previous call, oldest first (at most ``max_queued_states``)."""
        with self._cond:
            states = list(self._queue)
            self._queue.clear()
            return states

    def seconds_since_message(self) -> float:
        """Wall seconds since the last message from the vehicle (since ``start`` before any)."""
        with self._cond:
            return time.monotonic() - self._last_rx_s

    def check_alive(self) -> None:
        """Raise LinkError if the link is closed or failed, or nothing came from the vehicle for
        ``link_timeout_s`` wall seconds. The flight loop calls this (``wait_state`` calls it too)."""
        with self._cond:
            self._raise_if_lost()

    def wait_state(self, min_sim_time_s: float = -math.inf, timeout_s: float = 5.0) -> VehicleState:
        """Wait for a state with ``sim_time_s >= min_sim_time_s`` and return the newest one.

        Returns at once if the newest state already qualifies. Raises LinkError when the link is lost meanwhile
        (``check_alive``, i.e. within ``link_timeout_s``) or when ``timeout_s`` wall seconds pass first.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                latest = self._latest
                if latest is not None and latest.sim_time_s >= min_sim_time_s:
                    return latest
                self._raise_if_lost()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    have = "none" if latest is None else f"{latest.sim_time_s:.2f} s"
                    raise LinkError(
                        f"telemetry from {self.name} did not reach simulation time {min_sim_time_s:.2f} s "
                        f"within {timeout_s:g} s (latest state: {have})"
                    )
                self._cond.wait(min(remaining, POLL_S))

    # -- raw access for a forwarder --------------------------------------------------------------------------

    def on_message(self, callback: MessageCallback) -> None:
        """Call ``callback(msg)`` for every valid message received, from any system, in the link thread.

        The pymavlink message's ``get_msgbuf()`` holds its original bytes (for forwarding). Callbacks must be
        quick and must not wait for acks (they run in the thread that delivers them); ``send`` is fine.
        An exception in a callback is logged and otherwise ignored.
        """
        with self._cond:
            self._callbacks.append(callback)

    @property
    def encoder(self) -> Any:
        """The pymavlink ``MAVLink`` object whose ``*_encode`` methods build messages for ``send``.

        Use only ``*_encode`` (they build a message, nothing else); packing happens in ``send``.
        """
        return self._encoder

    def send(self, msg: MAVMessage) -> None:
        """Pack a pymavlink message under our ids (next sequence number) and send it; LinkError on failure."""
        with self._send_lock:
            data = msg.pack(self._encoder)
            self._encoder.seq = (self._encoder.seq + 1) % 256
            self._transport.send(data)

    def send_bytes(self, data: bytes) -> None:
        """Send bytes unchanged (e.g. a ground station's message, keeping its ids); LinkError on failure."""
        with self._send_lock:
            self._transport.send(bytes(data))

    # -- commands --------------------------------------------------------------------------------------------

    def set_mode(self, name: str, timeout_s: float = 3.0) -> CommandResult:
        """Ask for ArduPlane mode ``name`` ("GUIDED", ...) with MAV_CMD_DO_SET_MODE; return its ack.

        ConfigError for an unknown mode name (nothing is sent). Retransmitted every RESEND_INTERVAL_S until
        acked; LinkError if no ack within ``timeout_s`` wall seconds. A refusal is a result, not an error.
        """
        number = mode_number(name)
        vehicle = self._require_vehicle()
        msg = self._encoder.command_long_encode(
            vehicle[0],
            vehicle[1],
            mavlink.MAV_CMD_DO_SET_MODE,
            0,
            float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(number),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        (result,) = self._transact([msg], timeout_s)
        if result.result == TIMEOUT_RESULT:
            raise LinkError(
                f"the vehicle at {self.name} did not answer the change to mode {name} within {timeout_s:g} s"
            )
        return result

    def request_streams(
        self, rate_hz: float = 4.0, timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S
    ) -> list[CommandResult]:
        """Ask for GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD at ``rate_hz`` (vehicle time) with
        MAV_CMD_SET_MESSAGE_INTERVAL; return the three results (in STATE_MESSAGES order, "TIMEOUT" if unacked)."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and positive, got {rate_hz!r}")
        vehicle = self._require_vehicle()
        interval_us = float(round(1e6 / rate_hz))
        msgs = [
            self._encoder.command_long_encode(
                vehicle[0],
                vehicle[1],
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                float(_MESSAGE_IDS[name]),
                interval_us,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
            for name in STATE_MESSAGES
        ]
        # One SET_MESSAGE_INTERVAL per message: the acks cannot tell them apart, so send them one by one.
        results: list[CommandResult] = []
        deadline = time.monotonic() + timeout_s
        for msg in msgs:
            results.extend(self._transact([msg], max(deadline - time.monotonic(), 0.0)))
        return results

    def send_setpoint(
        self,
        airspeed_m_s: float,
        alt_m_msl: float,
        climb_rate_m_s: float,
        heading_deg: float,
        max_centripetal_m_s2: float,
        timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S,
    ) -> tuple[CommandResult, CommandResult, CommandResult]:
        """Send the GUIDED setpoint as three COMMAND_INTs and return their results (speed, altitude, heading).

        MAV_CMD_GUIDED_CHANGE_SPEED (p1 airspeed, p2 ``airspeed_m_s``), _ALTITUDE (frame MAV_FRAME_GLOBAL, z
        ``alt_m_msl``, p3 ``climb_rate_m_s``) and _HEADING (p1 heading, p2 ``heading_deg`` true, wrapped into
        [0, 360), p3 ``max_centripetal_m_s2``). The three are sent at once and their acks awaited together
        for at most ``timeout_s`` wall seconds in all; a missing ack gives result "TIMEOUT" (no exception: the
        link timeout judges the link). ValueError for a non-finite or non-positive value (nothing is sent).
        The names match ``sim.backend.Setpoint``, so ``send_setpoint(**dataclasses.asdict(sp))`` works.
        """
        values = {
            "airspeed_m_s": airspeed_m_s,
            "alt_m_msl": alt_m_msl,
            "climb_rate_m_s": climb_rate_m_s,
            "heading_deg": heading_deg,
            "max_centripetal_m_s2": max_centripetal_m_s2,
        }
        for key, value in values.items():
            if not (isinstance(value, int | float | np.floating) and math.isfinite(value)):
                raise ValueError(f"setpoint {key} must be a finite number, got {value!r}")
        for key in ("airspeed_m_s", "climb_rate_m_s", "max_centripetal_m_s2"):
            if values[key] <= 0:
                raise ValueError(f"setpoint {key} must be positive, got {values[key]!r}")
        heading = _bearing(heading_deg)
        if float(np.float32(heading)) >= 360.0:  # 359.99999... rounds to 360 in the float32 field
            heading = 0.0
        vehicle = self._require_vehicle()
        ts, tc = vehicle
        frame = mavlink.MAV_FRAME_GLOBAL
        enc = self._encoder
        msgs = [
            enc.command_int_encode(
                ts, tc, frame, mavlink.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 0,
                float(mavlink.SPEED_TYPE_AIRSPEED), float(airspeed_m_s), 0.0, 0.0, 0, 0, 0.0,
            ),
            enc.command_int_encode(
                ts, tc, frame, mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0,
                0.0, 0.0, float(climb_rate_m_s), 0.0, 0, 0, float(alt_m_msl),
            ),
            enc.command_int_encode(
                ts, tc, frame, mavlink.MAV_CMD_GUIDED_CHANGE_HEADING, 0, 0,
                float(mavlink.HEADING_TYPE_HEADING), heading, float(max_centripetal_m_s2), 0.0, 0, 0, 0.0,
            ),
        ]  # fmt: skip
        speed, altitude, turn = self._transact(msgs, timeout_s)
        return speed, altitude, turn

    def _require_vehicle(self) -> tuple[int, int]:
        with self._cond:
            self._raise_if_failed()
            if self._vehicle is None:
                raise LinkError(f"no vehicle heard on {self.name} yet: call wait_heartbeat() first")
            return self._vehicle

    def _transact(self, msgs: list[Any], timeout_s: float) -> list[CommandResult]:
        """Send commands with distinct MAV_CMD numbers at once, resend the unacked ones every
        RESEND_INTERVAL_S, and collect their acks for at most ``timeout_s`` wall seconds."""
        with self._command_lock:
            pending = [_Pending(m.command, m) for m in msgs]
            if len({p.command for p in pending}) != len(pending):
                raise ValueError("commands sent together must have distinct command numbers")
            deadline = time.monotonic() + timeout_s
            with self._cond:
                self._pending = {p.command: p for p in pending}
            try:
                attempt = 0
                while True:
                    for p in pending:
                        if p.result is None:
                            if attempt and p.message.get_type() == "COMMAND_LONG":
                                p.message.confirmation = min(attempt, 255)
                            if math.isnan(p.first_sent_s):
                                p.first_sent_s = time.monotonic()
                            self.send(p.message)
                    attempt += 1
                    resend_at = time.monotonic() + RESEND_INTERVAL_S
                    with self._cond:
                        while True:
                            if all(p.result is not None for p in pending):
                                break
                            self._raise_if_failed()
                            now = time.monotonic()
                            if now >= deadline or now >= resend_at:
                                break
                            self._cond.wait(min(deadline, resend_at) - now)
                    if all(p.result is not None for p in pending) or time.monotonic() >= deadline:
                        break
            finally:
                with self._cond:
                    self._pending = {}
            now = time.monotonic()
            results = []
            for p in pending:
                if p.result is None:
                    results.append(CommandResult(command_name(p.command), TIMEOUT_RESULT, now - p.first_sent_s))
                else:
                    results.append(
                        CommandResult(command_name(p.command), result_name(p.result), p.acked_s - p.first_sent_s)
                    )
            for r in results:
                logger.debug("%s -> %s in %.3f s", r.command, r.result, r.latency_s)
            return results

    # -- the link thread -------------------------------------------------------------------------------------

    def _raise_if_failed(self) -> None:
        """Raise the link's failure, or LinkError if it is closed (call with ``_cond`` held)."""
        if self._error is not None:
            raise self._error
        if self._closed:
            raise LinkError(f"the link to {self.name} is closed")

    def _raise_if_lost(self) -> None:
        """``_raise_if_failed``, and LinkError when the vehicle was silent too long (``_cond`` held)."""
        self._raise_if_failed()
        age = time.monotonic() - self._last_rx_s
        if age > self.link_timeout_s:
            raise LinkError(
                f"no telemetry for {age:.1f} s from the vehicle at {self.name} "
                f"(link timeout {self.link_timeout_s:g} s): the link is lost"
            )

    def _run(self) -> None:
        # With heartbeat_hz = 0 (a link that serves a ground station) no heartbeat is ever sent.
        next_heartbeat = time.monotonic() if math.isfinite(self._heartbeat_period_s) else math.inf
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_heartbeat:
                    self._send_heartbeat()
                    next_heartbeat = max(next_heartbeat + self._heartbeat_period_s, now)
                data = self._transport.recv(min(POLL_S, max(next_heartbeat - time.monotonic(), 0.0)))
                if data:
                    self._handle_bytes(data)
        except LinkError as exc:
            if not self._stop.is_set():
                logger.warning("%s", exc)
                self._fail(exc)
        except Exception as exc:  # a bug must not leave waiters hanging: report it as a link failure
            logger.exception("link thread failed")
            self._fail(LinkError(f"the link to {self.name} failed: {exc!r}"))

    def _fail(self, error: LinkError) -> None:
        with self._cond:
            if self._error is None:
                self._error = error
            self._cond.notify_all()

    def _send_heartbeat(self) -> None:
        self.send(
            self._encoder.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
            )
        )

    def _handle_bytes(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink can raise on corrupt input despite robust_parsing
            logger.debug("%s: parser error %r; starting the stream afresh", self.name, exc)
            src = self._ids
            self._parser = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
            self._parser.robust_parsing = True
            return
        for msg in msgs:
            self.handle_message(msg)

    def handle_message(self, msg: MAVMessage) -> None:
        """Process one received message (the link thread calls this; public for socket-free tests)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return  # corrupt or foreign bytes: MAVLink recovers at the next frame
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._cond:
            if self._vehicle is None and is_vehicle_heartbeat(msg):
                self._vehicle = source
                logger.info("%s: vehicle %d/%d", self.name, source[0], source[1])
            if self._vehicle is None or source[0] == self._vehicle[0]:
                self._last_rx_s = time.monotonic()
            if source == self._vehicle:
                state = self._decoder.feed(msg)
                if state is not None:
                    if len(self._queue) == self._queue.maxlen:
                        if self._dropped_states == 0:
                            logger.warning("%s: states are not drained; dropping the oldest", self.name)
                        self._dropped_states += 1
                    self._queue.append(state)
                    self._latest = state
                if kind == "COMMAND_ACK":
                    self._take_ack(msg)
            self._cond.notify_all()
            callbacks = list(self._callbacks)
        for callback in callbacks:
            try:
                callback(msg)
            except Exception:
                logger.exception("%s: on_message callback failed", self.name)

    def _take_ack(self, ack: Any) -> None:
        # Old firmware leaves the target fields 0; otherwise the ack must be addressed to us.
        if ack.target_system not in (0, self._ids[0]) or ack.target_component not in (0, self._ids[1]):
            return
        pending = self._pending.get(ack.command)
        if pending is None or pending.result is not None or ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
            return
        pending.result = int(ack.result)
        pending.acked_s = time.monotonic()
