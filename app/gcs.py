"""Ground stations: forward a live flight to one (``fly --gcs URL``) and re-stream a recorded one (``replay --gcs``).

``fly --gcs`` puts ``GroundStation`` between the planner's vehicle link and a ground station (QGroundControl,
MAVProxy, Mission Planner): every vehicle message goes to the station unchanged (its bytes, except the sequence
number, see below) and every station message goes to the vehicle unchanged, so the station sees the vehicle,
its parameters and its modes, and can command it. On top, after each decision, the station gets the
planner's view:

- the decision as STATUSTEXT, e.g. ``step 3: 70kt/0fpm/L45 rho -12 m`` (primitive, robustness of the flown trace);
- the robustness of the flown trace as NAMED_VALUE_FLOAT: ``rho`` (the minimum over the rules, metres) and one
  ``rho_<rule>`` per rule (names cut to MAVLink's 10 characters, see ``value_names``);
- the planned path (the chosen primitive's predicted samples, 1 Hz) as a mission: item 0 is home (ArduPilot's
  convention, so the station does not take the first waypoint for home), items 1..N MAV_CMD_NAV_WAYPOINT in
  MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (altitude above home). ``MissionServer`` offers it with MISSION_COUNT and
  answers the station's MISSION_REQUEST_INT / MISSION_REQUEST with MISSION_ITEM_INT until MISSION_ACK; it also
  answers the station's own download (MISSION_REQUEST_LIST) with the planned path, which is what makes it
  appear where a station ignores a MISSION_COUNT it did not ask for (MAVProxy prints "Mission is stale"; its
  ``wp list`` then fetches the path; QGroundControl downloads on connecting and on Plan > Download). Nothing
  waits: a transfer nobody continues for MISSION_TIMEOUT_S wall seconds is dropped quietly.

Identity (what the station sees as the source of those messages): the vehicle's own ids, system 1 component 1
(MAV_COMP_ID_AUTOPILOT1), as if the autopilot sent them. A companion component id (191, 195) would be the
honest label, but MAVProxy prints STATUSTEXT only from the component it locked on to (its target component,
the autopilot), and a mission download is answered by the component it was addressed to, the autopilot. The
cost of sharing the ids is the sequence number: the station counts lost packets per (system, component), so
frames we add would show as losses of the vehicle's. ``StationStream`` therefore numbers the autopilot's frames
it forwards after the first added one anew (their sequence shifted by the number of frames added, CRC
recomputed; a signed frame is passed unchanged), so the station sees one gap-free sequence, and the vehicle's
real losses still show as gaps.

Taking control: a station that switches the vehicle out of GUIDED (SET_MODE or COMMAND_LONG / COMMAND_INT
MAV_CMD_DO_SET_MODE to another mode) stops the planner at once (``FlightLoop.request_stop``, with reason
"ground station switched to LOITER"); a vehicle heartbeat that leaves GUIDED after being in it does too. The
station's command still goes to the vehicle. The station's REQUEST_DATA_STREAM is not forwarded (as MAVProxy
does not forward it either): it would lower the telemetry rates the planner set. While the planner flies, a
station's mission download gets the planned path instead of the vehicle's stored mission.

``restream`` re-plays a recorded flight (MCAP) to a station as system 1 component 1, an ArduPlane: HEARTBEAT with
the recorded mode, GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD and GPS_RAW_INT from every /vehicle/state sample
(at most ``REPLAY_MAX_RATE_HZ`` samples per wall second), the decisions as STATUSTEXT, the robustness as
NAMED_VALUE_FLOAT and the planned paths as missions, at K times real time.

Threads: the link threads of both links call the ``on_message`` callbacks; everything bound for the station is
queued and sent by one sender thread ("gcs-sender"), which also runs the mission timeouts. Nothing here blocks
the flight loop: ``on_decision`` and ``on_event`` only queue messages. Times are wall seconds unless named
otherwise.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

from app.link import GCS_SYSTEM_ID, PLANNER_COMPONENT_ID, Link, MAVMessage, mode_name, mode_number, parse_link_url
from core import airfield
from core.errors import ConfigError, DataError, LinkError
from logs import topics
from logs.reader import read_flight

log = logging.getLogger(__name__)

#: Wall seconds a mission transfer may go without the station's next request before it is dropped.
MISSION_TIMEOUT_S: Final = 2.0
#: Longest wait of the sender thread (wall s): bounds the mission timeouts' lateness and the reaction to close().
SENDER_POLL_S: Final = 0.1
#: At most this many messages wait for the sender (the oldest are dropped: the station sees a gap).
MAX_QUEUED: Final = 10_000
#: MAVLink field sizes.
STATUSTEXT_CHARS: Final = 50
VALUE_NAME_CHARS: Final = 10
#: NAMED_VALUE_FLOAT name of the combined robustness (minimum over the rules) of the flown trace.
RHO_NAME: Final = "rho"
GUIDED: Final = mavlink.PLANE_MODE_GUIDED
#: Replay: most telemetry samples sent per wall second (a 10 Hz recording at 20x would be 200 otherwise).
REPLAY_MAX_RATE_HZ: Final = 20.0
#: Replay: wall seconds between heartbeats (stations judge a link by heartbeats in wall time).
REPLAY_HEARTBEAT_S: Final = 1.0
#: Replay: wall seconds the stream stays up after the last sample (the station may still fetch the mission).
REPLAY_LINGER_S: Final = 1.0
#: Replay: the vehicle's ids.
REPLAY_IDS: Final = (1, mavlink.MAV_COMP_ID_AUTOPILOT1)

_MISSION: Final = mavlink.MAV_MISSION_TYPE_MISSION
_V2_HEADER: Final = mavlink.HEADER_LEN_V2  # magic and 9 header bytes
_V1_HEADER: Final = mavlink.HEADER_LEN_V1


# --- frames and ids ------------------------------------------------------------------------------------------


def frame_seq(frame: bytes) -> int | None:
    """The sequence number of a MAVLink 1 or 2 frame (None if ``frame`` is not one)."""
    if len(frame) >= _V2_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V2:
        return frame[4]
    if len(frame) >= _V1_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V1:
        return frame[2]
    return None


def resequence(frame: bytes, seq: int) -> bytes | None:
    """``frame`` (one whole MAVLink 1 or 2 frame) with sequence number ``seq`` (mod 256) and its CRC recomputed.

    None when that is not possible: a signed frame (the signature covers the sequence), a message id this
    dialect does not know (no CRC extra byte), or bytes that are not exactly one frame.
    """
    if len(frame) >= _V2_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V2:
        if frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            return None
        header, seq_at = _V2_HEADER, 4
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    elif len(frame) >= _V1_HEADER and frame[0] == mavlink.PROTOCOL_MARKER_V1:
        header, seq_at = _V1_HEADER, 2
        msg_id = frame[5]
    else:
        return None
    end = header + frame[1]
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None or len(frame) != end + 2:
        return None
    out = bytearray(frame)
    out[seq_at] = int(seq) % 256
    crc = x25crc(bytes(out[1:end]))
    crc.accumulate(bytes([cls.crc_extra]))
    out[end:end + 2] = struct.pack("<H", crc.crc)
    return bytes(out)


def value_names(rules: Sequence[str]) -> dict[str, str]:
    """NAMED_VALUE_FLOAT name per rule: ``rho_`` + the rule name cut to 10 characters ("landing" ->
    "rho_landin"); a name already taken gets its last character replaced by a digit."""
    out: dict[str, str] = {}
    taken = {RHO_NAME}
    for rule in rules:
        clean = "".join(c if c.isalnum() or c == "_" else "_" for c in str(rule))
        name = f"rho_{clean}"[:VALUE_NAME_CHARS]
        k = 0
        while name in taken:
            k += 1
            name = f"{name[:VALUE_NAME_CHARS - len(str(k))]}{k}"
        taken.add(name)
        out[rule] = name
    return out


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> MAVMessage:
    """A STATUSTEXT of ``text`` (ASCII, cut to 50 characters, one chunk)."""
    data = text.encode("ascii", "replace")[:STATUSTEXT_CHARS]
    return mavlink.MAVLink_statustext_message(severity, data, 0, 0)


def named_value(name: str, value: float, time_boot_ms: int) -> MAVMessage:
    """A NAMED_VALUE_FLOAT (``name`` at most 10 characters; ``time_boot_ms`` the vehicle's clock, ms)."""
    if len(name) > VALUE_NAME_CHARS:
        raise ValueError(f"NAMED_VALUE_FLOAT names have at most {VALUE_NAME_CHARS} characters, got {name!r}")
    return mavlink.MAVLink_named_value_float_message(int(time_boot_ms) & 0xFFFFFFFF, name.encode("ascii"),
                                                     float(value))


def commanded_mode(msg: MAVMessage, system_id: int) -> int | None:
    """The ArduPlane mode a station's message asks system ``system_id`` for (SET_MODE, or COMMAND_LONG /
    COMMAND_INT MAV_CMD_DO_SET_MODE with the custom-mode flag), None if it asks for no mode change."""
    kind = msg.get_type()
    if kind == "SET_MODE":
        if msg.target_system in (0, system_id) and msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(msg.custom_mode)
        return None
    if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
        if msg.target_system not in (0, system_id):
            return None
        p1, p2 = msg.param1, msg.param2
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return int(p2)
    return None


# --- the station-bound stream --------------------------------------------------------------------------------


class StationStream:
    """Everything bound for the ground station, in order, sent by one thread ("gcs-sender").

    ``forward(msg)`` passes a received message's bytes on; ``send(msg)`` packs one of ours as ``identity``
    (system, component). Frames of ``identity`` (ours and forwarded ones) leave with one gap-free sequence (see
    the module docstring); others are passed byte for byte. ``add_ticker(f)`` has the sender call ``f()`` at
    least every SENDER_POLL_S. A station that cannot be reached costs a logged warning, never an exception.
    """

    def __init__(self, station: Link, identity: tuple[int, int], *, max_queued: int = MAX_QUEUED) -> None:
        if max_queued < 1:
            raise ValueError(f"max_queued must be >= 1, got {max_queued!r}")
        self.station = station
        self.identity = (int(identity[0]), int(identity[1]))
        self._encoder = mavlink.MAVLink(None, srcSystem=self.identity[0], srcComponent=self.identity[1])
        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[bytes | None, Any]] = collections.deque(maxlen=max_queued)
        self._busy = False
        self._stopped = False
        self._tickers: list[Callable[[], None]] = []
        self._offset = 0  # frames of ``identity`` we added so far (mod 256)
        self._last_seq: int | None = None
        self.sent = 0
        self.dropped = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name="gcs-sender", daemon=True)
        self._thread.start()

    def forward(self, msg: MAVMessage) -> None:
        """Queue a received message's original bytes for the station."""
        self._put((bytes(msg.get_msgbuf()), (msg.get_srcSystem(), msg.get_srcComponent())))

    def send(self, msg: MAVMessage) -> None:
        """Queue one of our messages (a pymavlink message object, not packed) for the station."""
        self._put((None, msg))

    def add_ticker(self, ticker: Callable[[], None]) -> None:
        with self._cond:
            self._tickers.append(ticker)

    def _put(self, item: tuple[bytes | None, Any]) -> None:
        with self._cond:
            if self._stopped:
                return
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(item)
            self._cond.notify_all()

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait (at most ``timeout_s``) until everything queued is sent; True if it was."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(min(remaining, SENDER_POLL_S))
            return True

    def close(self, timeout_s: float = 1.0) -> None:
        """Send what is queued (for at most ``timeout_s``), then stop the sender; idempotent."""
        self.flush(timeout_s)
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._queue and not self._stopped:
                    self._cond.wait(SENDER_POLL_S)
                if self._stopped:
                    return
                batch = list(self._queue)
                self._queue.clear()
                self._busy = bool(batch)
                tickers = list(self._tickers)
            for item in batch:
                self._emit(*item)
            for ticker in tickers:
                try:
                    ticker()
                except Exception:  # a bug in a ticker must not stop the stream
                    log.exception("ground-station ticker failed")
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def _emit(self, frame: bytes | None, payload: Any) -> None:
        try:
            if frame is None:
                data = self._pack(payload)
            else:
                data = self._renumber(frame, payload)
        except Exception:  # a message that cannot be packed is a bug: report it, keep streaming
            log.exception("cannot pack a message for the ground station")
            return
        try:
            self.station.send_bytes(data)
            self.sent += 1
        except LinkError as exc:
            if self.failed == 0:
                log.warning("ground station at %s: %s", self.station.name, exc)
            self.failed += 1

    def _pack(self, msg: Any) -> bytes:
        seq = 0 if self._last_seq is None else (self._last_seq + 1) % 256
        self._encoder.seq = seq
        data = bytes(msg.pack(self._encoder))
        self._offset = (self._offset + 1) % 256
        self._last_seq = seq
        return data

    def _renumber(self, frame: bytes, source: tuple[int, int]) -> bytes:
        if source != self.identity:
            return frame
        seq = frame_seq(frame)
        if seq is None:
            return frame
        out_seq = (seq + self._offset) % 256
        if out_seq != seq:
            renumbered = resequence(frame, out_seq)
            if renumbered is None:  # signed or unknown: pass it as it is
                out_seq = seq
            else:
                frame = renumbered
        self._last_seq = out_seq
        return frame


# --- missions ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Waypoint:
    """One mission point: WGS84 degrees and metres MSL."""

    lat_deg: float
    lon_deg: float
    alt_m_msl: float


#: Home when the vehicle has not reported one: the runway 08 threshold at field elevation (as ``python -m sim``).
DEFAULT_HOME: Final = Waypoint(airfield.THRESHOLD_08_LAT_DEG, airfield.THRESHOLD_08_LON_DEG,
                               airfield.FIELD_ELEVATION_M)


def path_waypoints(samples: ArrayLike) -> list[Waypoint]:
    """Waypoints of a runway-frame path: ``samples`` (T, 3) [x_m, y_m, alt_m_msl] or (T, 6) planner states."""
    a = np.asarray(samples, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (3, 6):
        raise ValueError(f"a path needs (T, 3) points or (T, 6) states, got shape {a.shape}")
    keep = np.isfinite(a[:, :3]).all(axis=1)
    lat, lon, alt = airfield.runway_to_geodetic(a[keep, 0], a[keep, 1], a[keep, 2])
    return [Waypoint(float(p), float(q), float(h)) for p, q, h in zip(lat, lon, alt, strict=True)]


def _deg_e7(deg: float) -> int:
    return int(round(deg * 1e7))


@dataclass
class _Transfer:
    peer: tuple[int, int]
    items: tuple[Waypoint, ...]  # home first
    home_alt_m: float
    pushed: bool
    deadline: float
    served: set[int]


class MissionServer:
    """Hands the latest planned path to a ground station over the mission protocol (thread-safe).

    ``offer(path, push_to)`` makes ``path`` the mission and, when ``push_to`` (the station's system,
    component) is known and no transfer runs, starts a transfer with MISSION_COUNT. ``handle(msg)`` takes the
    station's messages: a MISSION_REQUEST_LIST for the mission (addressed to ``system_id`` or to all) starts a
    transfer of the current path (while ``enabled`` and once there is one); MISSION_REQUEST_INT / MISSION_REQUEST
    of the running transfer's peer get MISSION_ITEM_INT; MISSION_ACK ends it. ``handle`` returns True for
    the messages it consumed (they are not for the vehicle). ``tick()`` drops a transfer idle for
    ``timeout_s`` and then pushes a path offered meanwhile. A transfer keeps the path it started with.
    """

    def __init__(self, send: Callable[[MAVMessage], None], system_id: int, *, timeout_s: float = MISSION_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and positive, got {timeout_s!r}")
        self._send = send
        self.system_id = int(system_id)
        self.timeout_s = float(timeout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._home = DEFAULT_HOME
        self._path: tuple[Waypoint, ...] | None = None
        self._transfer: _Transfer | None = None
        self._pending_push: tuple[int, int] | None = None
        self.enabled = True
        self.pushes = 0
        self.downloads = 0
        self.served = 0  # transfers whose every item was sent
        self.acked = 0  # transfers the station acknowledged as accepted

    @property
    def home(self) -> Waypoint:
        with self._lock:
            return self._home

    def set_home(self, home: Waypoint) -> None:
        with self._lock:
            self._home = home

    @property
    def active(self) -> bool:
        with self._lock:
            return self._transfer is not None

    def offer(self, path: Sequence[Waypoint], push_to: tuple[int, int] | None = None) -> None:
        """Make ``path`` the mission; push it to ``push_to`` now, or after the running transfer ends."""
        with self._lock:
            self._path = tuple(path)
            if push_to is None:
                return
            if self._transfer is None:
                self._start(push_to, pushed=True)
            else:
                self._pending_push = push_to

    def tick(self) -> None:
        with self._lock:
            now = self._clock()
            if self._transfer is not None and now >= self._transfer.deadline:
                log.debug("mission transfer to %s dropped: no request for %.1f s", self._transfer.peer,
                          self.timeout_s)
                self._transfer = None
            if self._transfer is None and self._pending_push is not None:
                peer, self._pending_push = self._pending_push, None
                self._start(peer, pushed=True)

    def handle(self, msg: MAVMessage) -> bool:
        kind = msg.get_type()
        if kind not in ("MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            return False
        if getattr(msg, "mission_type", _MISSION) != _MISSION or msg.target_system not in (0, self.system_id):
            return False
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._lock:
            if kind == "MISSION_REQUEST_LIST":
                if not self.enabled or self._path is None:
                    return False
                self._start(peer, pushed=False)
                return True
            tr = self._transfer
            if tr is None or tr.peer != peer:
                return False
            if kind == "MISSION_ACK":
                self._transfer = None
                if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                    self.acked += 1
                return True
            seq = int(msg.seq)
            if not 0 <= seq < len(tr.items):
                self._send(mavlink.MAVLink_mission_ack_message(peer[0], peer[1], mavlink.MAV_MISSION_INVALID_SEQUENCE,
                                                               _MISSION))
                self._transfer = None
                return True
            self._send(self._item(tr, seq))
            tr.deadline = self._clock() + self.timeout_s
            if seq not in tr.served:
                tr.served.add(seq)
                if len(tr.served) == len(tr.items):
                    self.served += 1
            return True

    def _start(self, peer: tuple[int, int], pushed: bool) -> None:
        """Begin a transfer of the current path to ``peer`` (lock held)."""
        assert self._path is not None
        home = self._home
        self._transfer = _Transfer(peer, (home, *self._path), home.alt_m_msl, pushed,
                                   self._clock() + self.timeout_s, set())
        if pushed:
            self.pushes += 1
        else:
            self.downloads += 1
        self._send(mavlink.MAVLink_mission_count_message(peer[0], peer[1], len(self._transfer.items), _MISSION))

    @staticmethod
    def _item(tr: _Transfer, seq: int) -> MAVMessage:
        wp = tr.items[seq]
        if seq == 0:  # home: absolute altitude, as ArduPilot reports it
            frame, z = mavlink.MAV_FRAME_GLOBAL_INT, wp.alt_m_msl
        else:
            frame, z = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, wp.alt_m_msl - tr.home_alt_m
        return mavlink.MAVLink_mission_item_int_message(
            tr.peer[0], tr.peer[1], seq, frame, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
            _deg_e7(wp.lat_deg), _deg_e7(wp.lon_deg), float(z), _MISSION)


# --- the live forwarder --------------------------------------------------------------------------------------


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


class GroundStation:
    """``fly --gcs``: forwards between the vehicle link and a station link and shows the planner's view.

    Make it with ``GroundStation.open(url, vehicle_link, primitive_names)`` after the vehicle's first heartbeat;
    pass it to ``FlightLoop(observers=[...])`` and ``bind(loop.request_stop)``; ``close()`` at the end (or use
    it as a context manager). See the module docstring for what the station sees.
    """

    def __init__(self, vehicle: Link, station: Link, primitive_names: Sequence[str], *,
                 rules: Sequence[str] = (), mission_timeout_s: float = MISSION_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        ids = vehicle.vehicle
        if ids is None:
            raise LinkError(f"no vehicle heard on {vehicle.name} yet: wait for its heartbeat first")
        self.vehicle_link = vehicle
        self.station_link = station
        self.vehicle_ids = ids
        self.names = tuple(primitive_names)
        self._value_names = value_names(rules)
        self.stream = StationStream(station, ids)
        self.mission = MissionServer(self.stream.send, ids[0], timeout_s=mission_timeout_s, clock=clock)
        self.stream.add_ticker(self.mission.tick)
        self._lock = threading.Lock()
        self._closed = False
        self._station_ids: tuple[int, int] | None = None
        self._time_boot_ms: int | None = None
        self._guided_seen = False
        self._takeover: str = ""
        self._request_stop: Callable[[str], None] | None = None
        self._dropped_stream_requests = 0
        self.to_station = 0
        self.to_vehicle = 0
        vehicle.on_message(self._from_vehicle)
        station.on_message(self._from_station)

    @classmethod
    def open(cls, url: str, vehicle: Link, primitive_names: Sequence[str], *, rules: Sequence[str] = (),
             timeout_s: float = 5.0) -> GroundStation:
        """Open the station link at ``url`` (``app.link.parse_link_url``: udpout:HOST:PORT, udpin:, tcp:) and
        start forwarding. ConfigError for a bad URL, LinkError when the link cannot be made."""
        ids = vehicle.vehicle
        if ids is None:
            raise LinkError(f"no vehicle heard on {vehicle.name} yet: wait for its heartbeat first")
        station = open_station_link(url, timeout_s)
        try:
            return cls(vehicle, station, primitive_names, rules=rules)
        except BaseException:
            station.close()
            raise

    # -- lifecycle --------------------------------------------------------------------------------------------

    def bind(self, request_stop: Callable[[str], None]) -> None:
        """Who to tell when the station takes control (``FlightLoop.request_stop``); told at once if it did."""
        with self._lock:
            self._request_stop = request_stop
            reason = self._takeover
        if reason:
            request_stop(reason)

    @property
    def takeover_reason(self) -> str:
        """Why the planner was told to stop ("" while it was not)."""
        with self._lock:
            return self._takeover

    def close(self) -> None:
        """Send what is queued (for at most 1 s), stop forwarding, close the station link; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.stream.close()
        self.station_link.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- traffic ----------------------------------------------------------------------------------------------

    def _from_vehicle(self, msg: MAVMessage) -> None:
        if self._closed:
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self.vehicle_ids:
            t = getattr(msg, "time_boot_ms", None)
            if isinstance(t, int):
                self._time_boot_ms = t
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                if msg.custom_mode == GUIDED:
                    self._guided_seen = True
                elif self._guided_seen:
                    self._take_over(f"the vehicle left GUIDED for {mode_name(msg.custom_mode)}")
            elif kind == "HOME_POSITION":
                self.mission.set_home(Waypoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3))
        self.stream.forward(msg)
        self.to_station += 1

    def _from_station(self, msg: MAVMessage) -> None:
        if self._closed:
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            self._station_ids = (msg.get_srcSystem(), msg.get_srcComponent())
        mode = commanded_mode(msg, self.vehicle_ids[0])
        if mode is not None and mode != GUIDED:
            self._take_over(f"ground station switched to {mode_name(mode)}")
        if self.mission.handle(msg):
            return
        if kind == "REQUEST_DATA_STREAM":
            if self._dropped_stream_requests == 0:
                log.info("not forwarding the ground station's REQUEST_DATA_STREAM (the planner sets the rates)")
            self._dropped_stream_requests += 1
            return
        try:
            self.vehicle_link.send_bytes(msg.get_msgbuf())
            self.to_vehicle += 1
        except LinkError as exc:  # the flight loop notices a lost vehicle link by itself
            log.debug("cannot forward %s to the vehicle: %s", kind, exc)

    def _take_over(self, reason: str) -> None:
        with self._lock:
            if self._takeover:
                return
            self._takeover = reason
            stop = self._request_stop
            self.mission.enabled = False  # the station's downloads get the vehicle's own mission again
        log.info("ground station takes control: %s", reason)
        if stop is not None:
            stop(reason)

    # -- the planner's view (FlightObserver) ------------------------------------------------------------------

    def on_decision(self, step: int, boundary_s: float, result: Any, predicted: Any,
                    flown_robustness: Mapping[str, float]) -> None:
        """STATUSTEXT of the decision, NAMED_VALUE_FLOAT of the flown robustness, the planned path as a mission.

        ``result``: the SearchResult (its ``action`` names the primitive); ``predicted`` (T, 6) the chosen
        primitive's predicted states (runway frame); ``flown_robustness`` rule -> robustness (m)."""
        if self._closed:
            return
        action = int(result.action)
        name = self.names[action] if 0 <= action < len(self.names) else f"primitive {action}"
        values = {k: float(v) for k, v in flown_robustness.items() if _finite(v)}
        rho = min(values.values()) if values else math.nan
        self.stream.send(statustext(_decision_text(step, name, rho)))
        t_ms = self._time_boot_ms if self._time_boot_ms is not None else int(round(boundary_s * 1000))
        for msg in _value_messages(values, self._value_names, t_ms):
            self.stream.send(msg)
        self.mission.offer(path_waypoints(predicted), push_to=self._station_ids)

    def on_event(self, kind: str, message: str) -> None:
        """Flight events as STATUSTEXT ("planner: ..."), warnings for a takeover or a lost link."""
        if self._closed:
            return
        self.stream.send(statustext(f"planner: {message}", _event_severity(kind)))


def _decision_text(step: int, primitive: str, rho: float) -> str:
    """STATUSTEXT of decision ``step`` (from 0; shown from 1, as fly prints it)."""
    rho_text = f"rho {rho:.0f} m" if math.isfinite(rho) else "rho n/a"
    return f"step {int(step) + 1}: {primitive} {rho_text}"


def _value_messages(values: Mapping[str, float], names: Mapping[str, str], time_boot_ms: int) -> list[MAVMessage]:
    """NAMED_VALUE_FLOATs: ``rho`` (minimum of ``values``) and one per rule (names from ``value_names``)."""
    if not values:
        return []
    known = dict(names)
    missing = [k for k in values if k not in known]
    if missing:
        known.update(value_names([*known, *missing]))
    out = [named_value(RHO_NAME, min(values.values()), time_boot_ms)]
    out.extend(named_value(known[rule], v, time_boot_ms) for rule, v in values.items())
    return out


def _event_severity(kind: str) -> int:
    if kind in (topics.EVENT_MODE_CHANGE, topics.EVENT_LINK_LOST):
        return int(mavlink.MAV_SEVERITY_WARNING)
    if kind == topics.EVENT_ERROR:
        return int(mavlink.MAV_SEVERITY_ERROR)
    return int(mavlink.MAV_SEVERITY_NOTICE if kind in (topics.EVENT_GOAL, topics.EVENT_END)
               else mavlink.MAV_SEVERITY_INFO)


def open_station_link(url: str, timeout_s: float = 5.0) -> Link:
    """The link to a station: no heartbeat of its own (what the station gets is packed by StationStream).

    Its own ids are the planner's (255/195, ``app.link``), not the vehicle's: whatever the Link itself might
    send must never pass for the autopilot."""
    return Link.open(url, timeout_s, source_system=GCS_SYSTEM_ID, source_component=PLANNER_COMPONENT_ID,
                     heartbeat_hz=0)


def check_url(url: str) -> None:
    """ConfigError unless ``url`` is a link URL (checked before anything is started)."""
    parse_link_url(url)


# --- replay --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RestreamReport:
    """What ``restream`` sent: telemetry samples, decisions, missions fully served, the recorded span (s of
    simulation time), the wall seconds it took, and whether Ctrl-C stopped it."""

    states: int
    decisions: int
    missions_served: int
    sim_span_s: float
    wall_s: float
    interrupted: bool


def _num(value: Any, default: float = 0.0) -> float:
    return float(value) if _finite(value) else default


def _mode_of(name: Any) -> int:
    text = str(name)
    try:
        return mode_number(text)
    except ConfigError:
        if text.startswith("MODE_") and text[5:].isdigit():
            return int(text[5:])
        return 0


def _base_mode(custom_mode: int) -> int:
    """HEARTBEAT.base_mode as ArduPlane sets it for ``custom_mode``, armed (a recorded flight was airborne)."""
    bits = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if custom_mode == mavlink.PLANE_MODE_MANUAL:
        return bits | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    guided_like = (mavlink.PLANE_MODE_AUTO, mavlink.PLANE_MODE_RTL, mavlink.PLANE_MODE_LOITER,
                   mavlink.PLANE_MODE_TAKEOFF, mavlink.PLANE_MODE_GUIDED)
    if custom_mode in guided_like:
        return bits | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    return bits | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED


def heartbeat(custom_mode: int) -> MAVMessage:
    """An ArduPlane HEARTBEAT in ArduPlane mode ``custom_mode``, armed and active."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             _base_mode(custom_mode), int(custom_mode), mavlink.MAV_STATE_ACTIVE, 3)


def telemetry(state: Mapping[str, Any], home_alt_m_msl: float = airfield.FIELD_ELEVATION_M) -> list[MAVMessage]:
    """GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD and GPS_RAW_INT of one recorded /vehicle/state sample (a dict of
    ``logs.topics.state_message``); [] when it has no position. Missing numbers count as 0."""
    if not all(_finite(state.get(k)) for k in ("lat_deg", "lon_deg", "alt_m_msl")):
        return []
    lat, lon, alt = float(state["lat_deg"]), float(state["lon_deg"]), float(state["alt_m_msl"])
    t_s = _num(state.get("sim_time_s"))
    t_ms = int(round(t_s * 1000)) & 0xFFFFFFFF
    heading = _num(state.get("heading_deg")) % 360.0
    course = math.radians(_num(state.get("course_deg"), heading))
    gs = _num(state.get("groundspeed_m_s"))
    vs = _num(state.get("vs_m_s"))
    airspeed = _num(state.get("airspeed_m_s"))
    lat_e7, lon_e7, alt_mm = _deg_e7(lat), _deg_e7(lon), int(round(alt * 1000))
    cdeg = int(round(heading * 100)) % 36000
    yaw = math.atan2(math.sin(math.radians(heading)), math.cos(math.radians(heading)))
    return [
        mavlink.MAVLink_global_position_int_message(
            t_ms, lat_e7, lon_e7, alt_mm, int(round((alt - home_alt_m_msl) * 1000)),
            int(round(gs * math.cos(course) * 100)), int(round(gs * math.sin(course) * 100)),
            int(round(-vs * 100)), cdeg),
        mavlink.MAVLink_attitude_message(t_ms, math.radians(_num(state.get("roll_deg"))),
                                         math.radians(_num(state.get("pitch_deg"))), yaw, 0.0, 0.0, 0.0),
        mavlink.MAVLink_vfr_hud_message(airspeed, gs, int(round(heading)) % 360, 0, alt, vs),
        mavlink.MAVLink_gps_raw_int_message(
            int(round(t_s * 1e6)), mavlink.GPS_FIX_TYPE_3D_FIX, lat_e7, lon_e7, alt_mm, 100, 100,
            int(round(gs * 100)), int(round(math.degrees(course) % 360.0 * 100)) % 36000, 12),
    ]


class _ReplayResponder:
    """Answers a station during a replay: the mission, HOME_POSITION on request, DENIED to any other command
    (a recording cannot be commanded)."""

    def __init__(self, stream: StationStream, mission: MissionServer) -> None:
        self.stream = stream
        self.mission = mission
        self.station_ids: tuple[int, int] | None = None

    def __call__(self, msg: MAVMessage) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            self.station_ids = (msg.get_srcSystem(), msg.get_srcComponent())
            return
        if self.mission.handle(msg):
            return
        sysid = self.stream.identity[0]
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.target_system in (0, sysid):
            home_wanted = msg.command == mavlink.MAV_CMD_GET_HOME_POSITION or (
                msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.param1 == mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            result = mavlink.MAV_RESULT_ACCEPTED if home_wanted else mavlink.MAV_RESULT_DENIED
            self.stream.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, peer[0], peer[1]))
            if home_wanted:
                self.stream.send(_home_position(self.mission.home))
        elif kind == "SET_MODE" and msg.target_system in (0, sysid):
            self.stream.send(mavlink.MAVLink_command_ack_message(mavlink.MAVLINK_MSG_ID_SET_MODE,
                                                                 mavlink.MAV_RESULT_DENIED, 0, 0, peer[0], peer[1]))


def _home_position(home: Waypoint) -> MAVMessage:
    return mavlink.MAVLink_home_position_message(_deg_e7(home.lat_deg), _deg_e7(home.lon_deg),
                                                 int(round(home.alt_m_msl * 1000)), 0.0, 0.0, 0.0,
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)


@dataclass(frozen=True)
class _Item:
    sim_time_s: float
    order: int
    kind: str  # "state", "decision", "event"
    data: Mapping[str, Any]


def _replay_items(path: str | os.PathLike[str]) -> tuple[list[_Item], dict[int, Mapping[str, Any]]]:
    wanted = (topics.VEHICLE_STATE.name, topics.PLANNER_DECISION.name, topics.RULES_ROBUSTNESS.name,
              topics.FLIGHT_EVENT.name)
    flight = read_flight(path, topics=wanted)
    kinds = {topics.VEHICLE_STATE.name: "state", topics.PLANNER_DECISION.name: "decision",
             topics.FLIGHT_EVENT.name: "event"}
    items: list[_Item] = []
    flown: dict[int, Mapping[str, Any]] = {}
    for i, m in enumerate(flight.timeline):
        if m.topic == topics.RULES_ROBUSTNESS.name:
            flown[int(m.data.get("step", -1))] = m.data.get("flown") or {}
        elif m.topic in kinds and isinstance(m.data, Mapping):
            items.append(_Item(m.sim_time_s, i, kinds[m.topic], m.data))
    if not any(it.kind == "state" for it in items):
        raise DataError(f"{flight.source} has no /vehicle/state messages to re-stream")
    items.sort(key=lambda it: (it.sim_time_s, it.order))
    return items, flown


def restream(path: str | os.PathLike[str], url: str, speed: float, *,
             say: Callable[[str], None] = lambda _m: None, linger_s: float = REPLAY_LINGER_S,
             max_rate_hz: float = REPLAY_MAX_RATE_HZ, clock: Callable[[], float] = time.monotonic,
             sleep: Callable[[float], None] = time.sleep) -> RestreamReport:
    """Re-stream the flight recorded at ``path`` to the ground station at ``url`` at ``speed`` times real time.

    Takes (recorded span) / ``speed`` + ``linger_s`` wall seconds; Ctrl-C ends it early (the report says so).
    ConfigError for a bad URL or speed, DataError for a file without vehicle states, LinkError when the
    station link cannot be opened. ``say`` gets one line at the start.
    """
    if not (isinstance(speed, int | float) and math.isfinite(speed) and speed > 0):
        raise ConfigError(f"--speed must be a positive number, got {speed!r}")
    if not (math.isfinite(max_rate_hz) and max_rate_hz > 0):
        raise ValueError(f"max_rate_hz must be finite and positive, got {max_rate_hz!r}")
    parse_link_url(url)
    items, flown = _replay_items(path)
    t0 = items[0].sim_time_s
    span = items[-1].sim_time_s - t0
    station = open_station_link(url)
    stream = StationStream(station, REPLAY_IDS)
    mission = MissionServer(stream.send, REPLAY_IDS[0], clock=clock)
    stream.add_ticker(mission.tick)
    responder = _ReplayResponder(stream, mission)
    station.on_message(responder)
    say(f"re-streaming {os.fspath(path)} to {url} at {speed:g}x: {span:.0f} s of flight in "
        f"{span / speed:.1f} s")
    states = decisions = 0
    mode: int | None = None
    last_heartbeat = -math.inf
    last_sample = -math.inf
    interrupted = False
    wall0 = clock()

    def beat() -> None:
        nonlocal last_heartbeat
        if mode is not None:
            stream.send(heartbeat(mode))
            last_heartbeat = clock()

    def wait_until(due: float) -> None:
        while True:
            now = clock()
            if now - last_heartbeat >= REPLAY_HEARTBEAT_S:
                beat()
            if now >= due:
                return
            next_beat = last_heartbeat + REPLAY_HEARTBEAT_S - now if mode is not None else SENDER_POLL_S
            sleep(max(min(due - now, SENDER_POLL_S, next_beat), 0.0))

    try:
        stream.send(statustext(f"replay of {os.path.basename(os.fspath(path))} at {speed:g}x"))
        for k, item in enumerate(items):
            wait_until(wall0 + (item.sim_time_s - t0) / speed)
            if item.kind == "state":
                new_mode = _mode_of(item.data.get("mode"))
                if new_mode != mode:
                    mode = new_mode
                    beat()
                last = k == len(items) - 1
                if clock() - last_sample >= 1.0 / max_rate_hz or last:
                    msgs = telemetry(item.data)
                    if msgs:
                        for msg in msgs:
                            stream.send(msg)
                        states += 1
                        last_sample = clock()
            elif item.kind == "decision":
                decisions += 1
                _replay_decision(stream, mission, item, flown, responder.station_ids)
            else:
                kind = str(item.data.get("kind", ""))
                stream.send(statustext(f"planner: {item.data.get('message', '')}", _event_severity(kind)))
        wait_until(clock() + max(linger_s, 0.0))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stream.close()
        station.close()
    return RestreamReport(states, decisions, mission.served, span, clock() - wall0, interrupted)


def _replay_decision(stream: StationStream, mission: MissionServer, item: _Item,
                     flown: Mapping[int, Mapping[str, Any]], station_ids: tuple[int, int] | None) -> None:
    data = item.data
    step = int(data.get("step", 0))
    primitive = data.get("primitive") or {}
    name = str(primitive.get("name", primitive.get("index", "?")))
    values = {str(k): float(v) for k, v in (flown.get(step) or {}).items() if _finite(v)}
    rho = min(values.values()) if values else math.nan
    stream.send(statustext(_decision_text(step, name, rho)))
    for msg in _value_messages(values, value_names(sorted(values)), int(round(item.sim_time_s * 1000))):
        stream.send(msg)
    path = data.get("predicted_path") or []
    if path:
        mission.offer(path_waypoints(np.asarray(path, dtype=float)), push_to=station_ids)
