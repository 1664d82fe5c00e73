"""The mission protocol, written once: the items, how a download is answered, the vehicle's store (uploads with
re-requests and clears) and the server that hands a ground station the planner's path.

Downloads are answered as the MAVLink mission protocol says: MISSION_REQUEST_LIST with MISSION_COUNT, a
MISSION_REQUEST_INT with MISSION_ITEM_INT and a (deprecated) MISSION_REQUEST with MISSION_ITEM, a sequence number
past the end with MISSION_ACK INVALID_SEQUENCE. ``MissionStore`` is the vehicle's mission (``mav.endpoint``);
``MissionServer`` offers a path that changes every decision to a ground station (``mav.station``), one transfer at
a time, dropped when the station goes quiet. Times are wall seconds.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from mav.messages import MAVMessage, clamp_int, source
from mav.plane import deg_e7

log = logging.getLogger(__name__)

MISSION: Final = mavlink.MAV_MISSION_TYPE_MISSION
#: Largest mission accepted in an upload (items).
MAX_MISSION_ITEMS: Final = 1000
#: Upload: re-request a missing item after this many wall seconds, give up after this many retries.
MISSION_RETRY_S: Final = 1.0
MISSION_MAX_RETRIES: Final = 5
#: A transfer to a ground station nobody continues for this many wall seconds is dropped.
MISSION_TIMEOUT_S: Final = 2.0

GLOBAL_FRAMES: Final = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})
_INT32: Final = (-(2**31), 2**31 - 1)


@dataclass(frozen=True)
class MissionItem:
    """One mission item, as MISSION_ITEM_INT carries it (x, y in degE7 for global frames, else 1e-4 m; z float)."""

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

    @classmethod
    def of(cls, msg: MAVMessage) -> MissionItem:
        """The item of a received MISSION_ITEM_INT or MISSION_ITEM (float x, y scaled to the integer form)."""
        if msg.get_type() == "MISSION_ITEM_INT":
            x, y = int(msg.x), int(msg.y)
        else:
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1e4
            x, y = clamp_int(msg.x * scale, *_INT32), clamp_int(msg.y * scale, *_INT32)
        return cls(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                   msg.param3, msg.param4, x, y, msg.z)


#: The mission items ``app.phases`` flies (MAV_CMD) and the upload's success (MAV_MISSION_RESULT).
NAV_WAYPOINT: Final = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LAND: Final = mavlink.MAV_CMD_NAV_LAND
NAV_TAKEOFF: Final = mavlink.MAV_CMD_NAV_TAKEOFF
MISSION_ACCEPTED: Final = mavlink.MAV_MISSION_ACCEPTED


def relative_item(seq: int, command: int, lat_deg: float, lon_deg: float, height_m: float,
                  param1: float = 0.0) -> MissionItem:
    """Item ``seq`` at (lat, lon) and ``height_m`` above home (MAV_FRAME_GLOBAL_RELATIVE_ALT); lat and lon 0 for
    a take-off, which climbs where it is."""
    return MissionItem(seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, command, 0, 1, param1, 0.0, 0.0, 0.0,
                       round(lat_deg * 1e7), round(lon_deg * 1e7), float(height_m))


def item_message(item: MissionItem, target: tuple[int, int], as_int: bool = True) -> MAVMessage:
    """MISSION_ITEM_INT (``as_int``) or MISSION_ITEM of ``item`` addressed to ``target`` (system, component)."""
    common = (target[0], target[1], item.seq, item.frame, item.command, item.current, item.autocontinue,
              item.param1, item.param2, item.param3, item.param4)
    if as_int:
        return mavlink.MAVLink_mission_item_int_message(*common, item.x, item.y, item.z, MISSION)
    scale = 1e-7 if item.frame in GLOBAL_FRAMES else 1e-4
    return mavlink.MAVLink_mission_item_message(*common, item.x * scale, item.y * scale, item.z, MISSION)


def mission_ack(target: tuple[int, int], result: int, mission_type: int = MISSION) -> MAVMessage:
    return mavlink.MAVLink_mission_ack_message(target[0], target[1], result, mission_type)


def answer_download(msg: MAVMessage, items: Sequence[MissionItem]) -> MAVMessage | None:
    """The answer to a download message of the mission (not fence or rally) type: MISSION_COUNT for
    MISSION_REQUEST_LIST, the item for MISSION_REQUEST(_INT), INVALID_SEQUENCE past the end; None for any other
    message."""
    kind = msg.get_type()
    peer = source(msg)
    if kind == "MISSION_REQUEST_LIST":
        return mavlink.MAVLink_mission_count_message(peer[0], peer[1], len(items), getattr(msg, "mission_type",
                                                                                             MISSION))
    if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
        if not 0 <= msg.seq < len(items):
            return mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        return item_message(items[msg.seq], peer, as_int=kind == "MISSION_REQUEST_INT")
    return None


def for_system(msg: MAVMessage, system_id: int, component_id: int | None = None) -> bool:
    """Addressed to ``system_id`` (and ``component_id``, when given) or broadcast."""
    if msg.target_system not in (0, system_id):
        return False
    return component_id is None or msg.target_component in (0, component_id)


# --- the vehicle's mission ------------------------------------------------------------------------------------


@dataclass
class _Upload:
    peer: object  # whoever uploads; replies go through ``reply``
    reply: Callable[[MAVMessage], None]
    target: tuple[int, int]  # the uploader's system and component ids
    count: int
    items: list[MissionItem]
    last_wall_s: float
    retries: int = 0


class MissionStore:
    """The vehicle's stored mission: download (``answer_download``), upload (MISSION_COUNT, then MISSION_REQUEST_INT
    per item, re-requested every MISSION_RETRY_S up to MISSION_MAX_RETRIES times, MISSION_ACK at the end), and
    MISSION_CLEAR_ALL. ``handle(msg, peer, reply)`` returns whether ``msg`` was a mission message; ``tick(now)``
    runs the re-requests."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.items: list[MissionItem] = []
        self._upload: _Upload | None = None
        self._clock = clock

    def clear(self) -> None:
        self.items = []
        self._upload = None

    def cancel_upload(self) -> None:
        """Drop an upload in progress (the stored mission stays)."""
        self._upload = None

    def handle(self, msg: MAVMessage, peer: object, reply: Callable[[MAVMessage], None]) -> bool:
        kind = msg.get_type()
        mission_type = getattr(msg, "mission_type", MISSION)
        if kind == "MISSION_REQUEST_LIST":
            reply(answer_download(msg, self.items if mission_type == MISSION else ()))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mission_type != MISSION:
                reply(mission_ack(source(msg), mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type))
            else:
                reply(answer_download(msg, self.items))
        elif kind == "MISSION_COUNT":
            self._begin_upload(msg, peer, reply)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            if mission_type == MISSION:
                self._store(msg, peer)
        elif kind == "MISSION_CLEAR_ALL":
            if mission_type in (MISSION, mavlink.MAV_MISSION_TYPE_ALL):
                self.clear()
            reply(mission_ack(source(msg), mavlink.MAV_MISSION_ACCEPTED, mission_type))
        else:
            return False
        return True

    def _begin_upload(self, msg: MAVMessage, peer: object, reply: Callable[[MAVMessage], None]) -> None:
        if msg.mission_type != MISSION:
            reply(mission_ack(source(msg), mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type))
        elif msg.count > MAX_MISSION_ITEMS:
            reply(mission_ack(source(msg), mavlink.MAV_MISSION_NO_SPACE, msg.mission_type))
        elif msg.count == 0:
            self.clear()
            reply(mission_ack(source(msg), mavlink.MAV_MISSION_ACCEPTED, msg.mission_type))
        else:
            self._upload = _Upload(peer, reply, source(msg), msg.count, [], self._clock())
            self._request_item()

    def _request_item(self) -> None:
        up = self._upload
        assert up is not None
        up.last_wall_s = self._clock()
        up.reply(mavlink.MAVLink_mission_request_int_message(up.target[0], up.target[1], len(up.items), MISSION))

    def _store(self, msg: MAVMessage, peer: object) -> None:
        up = self._upload
        if up is None or up.peer is not peer:
            return
        if msg.seq != len(up.items):
            self._request_item()
            return
        up.items.append(MissionItem.of(msg))
        up.retries = 0
        if len(up.items) < up.count:
            self._request_item()
            return
        self.items = up.items
        self._upload = None
        log.info("stored a mission of %d items", len(self.items))
        up.reply(mission_ack(up.target, mavlink.MAV_MISSION_ACCEPTED))

    def tick(self, closed: Callable[[object], bool] = lambda _p: False) -> None:
        """Re-request a missing item of a stalled upload; abandon it after MISSION_MAX_RETRIES or when its
        uploader is gone (``closed(peer)``)."""
        up = self._upload
        if up is None or self._clock() - up.last_wall_s < MISSION_RETRY_S:
            return
        if closed(up.peer) or up.retries >= MISSION_MAX_RETRIES:
            log.info("mission upload abandoned at %d of %d items", len(up.items), up.count)
            self._upload = None
            return
        up.retries += 1
        self._request_item()


# --- the planner's path for a ground station -----------------------------------------------------------------


@dataclass(frozen=True)
class Waypoint:
    """One mission point: WGS84 degrees and metres MSL."""

    lat_deg: float
    lon_deg: float
    alt_m_msl: float


#: Home when the vehicle has not reported one: the runway 08 threshold at field elevation (as ``python -m sim``).
DEFAULT_HOME: Final = Waypoint(airfield.THRESHOLD_08_LAT_DEG, airfield.THRESHOLD_08_LON_DEG,
                               airfield.FIELD_ELEVATION_M)


def waypoint_items(home: Waypoint, path: Sequence[Waypoint]) -> tuple[MissionItem, ...]:
    """The mission of a path: item 0 is home (ArduPilot's convention, absolute altitude, so that the station does
    not take the first waypoint for home), items 1..N MAV_CMD_NAV_WAYPOINT in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    (altitude above home)."""
    items = [MissionItem(0, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
                         deg_e7(home.lat_deg, 90.0), deg_e7(home.lon_deg), float(home.alt_m_msl))]
    for seq, wp in enumerate(path, start=1):
        items.append(MissionItem(seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                 0.0, 0.0, 0.0, 0.0, deg_e7(wp.lat_deg, 90.0), deg_e7(wp.lon_deg),
                                 float(wp.alt_m_msl - home.alt_m_msl)))
    return tuple(items)


@dataclass
class _Transfer:
    peer: tuple[int, int]
    items: tuple[MissionItem, ...]
    pushed: bool
    deadline: float
    served: set[int] = field(default_factory=set)


class MissionServer:
    """Hands the latest planned path to a ground station over the mission protocol (thread-safe).

    ``offer(path, push_to)`` makes ``path`` the mission and, when ``push_to`` (the station's system, component) is
    known and no transfer runs, starts a transfer with MISSION_COUNT. ``handle(msg)`` takes the station's messages:
    a MISSION_REQUEST_LIST for the mission (addressed to ``system_id`` or to all) starts a transfer of the current
    path (while ``enabled`` and once there is one); MISSION_REQUEST_INT / MISSION_REQUEST of the running transfer's
    peer are answered (``answer_download``); MISSION_ACK ends it. ``handle`` returns True for the messages it
    consumed (they are not for the vehicle). ``tick()`` drops a transfer idle for ``timeout_s`` and then pushes a
    path offered meanwhile. A transfer keeps the path it started with.
    """

    def __init__(self, send: Callable[[MAVMessage], None], system_id: int, *, timeout_s: float = MISSION_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic, home: Waypoint | None = None) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and positive, got {timeout_s!r}")
        self._send = send
        self.system_id = int(system_id)
        self.timeout_s = float(timeout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._home = home or DEFAULT_HOME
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
            if self._transfer is not None and self._clock() >= self._transfer.deadline:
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
        if getattr(msg, "mission_type", MISSION) != MISSION or not for_system(msg, self.system_id):
            return False
        peer = source(msg)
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
            reply = answer_download(msg, tr.items)
            assert reply is not None
            self._send(reply)
            if reply.get_type() == "MISSION_ACK":  # past the end: refused, the transfer is over
                self._transfer = None
                return True
            tr.deadline = self._clock() + self.timeout_s
            if msg.seq not in tr.served:
                tr.served.add(msg.seq)
                if len(tr.served) == len(tr.items):
                    self.served += 1
            return True

    def _start(self, peer: tuple[int, int], pushed: bool) -> None:
        """Begin a transfer of the current path to ``peer`` (lock held)."""
        assert self._path is not None
        self._transfer = _Transfer(peer, waypoint_items(self._home, self._path), pushed,
                                   self._clock() + self.timeout_s)
        if pushed:
            self.pushes += 1
        else:
            self.downloads += 1
        self._send(mavlink.MAVLink_mission_count_message(peer[0], peer[1], len(self._transfer.items), MISSION))
