"""Ground stations (QGroundControl, MAVProxy, Mission Planner): the bridge that puts one between the planner's
vehicle link and the vehicle, and the stream everything bound for a station goes through.

``StationBridge`` forwards every vehicle message to the station unchanged (its bytes, except the sequence number,
see below) and every station message to the vehicle unchanged, so the station sees the vehicle, its parameters
and its modes, and can command it. On top, ``show(msg)`` adds messages of ours (STATUSTEXT, NAMED_VALUE_FLOAT)
and ``offer_path(path)`` the planned path as a mission (``mav.mission.MissionServer``): offered with MISSION_COUNT
when the station is known, and given to the station's own download (MISSION_REQUEST_LIST), which is what makes
it appear where a station ignores a MISSION_COUNT it did not ask for (MAVProxy prints "Mission is stale"; its
``wp list`` then fetches the path; QGroundControl downloads on connecting and on Plan > Download).

Identity (what the station sees as the source of our messages): the vehicle's own ids, system 1 component 1
(MAV_COMP_ID_AUTOPILOT1), as if the autopilot sent them. A companion component id (191, 195) would be the honest
label, but MAVProxy prints STATUSTEXT only from the component it locked on to (its target component, the
autopilot), and a mission download is answered by the component it was addressed to, the autopilot. The cost of
sharing the ids is the sequence number: the station counts lost packets per (system, component), so frames we add
would show as losses of the vehicle's. ``StationStream`` therefore numbers the autopilot's frames it forwards
after the first added one anew (their sequence shifted by the number of frames added, CRC recomputed; a signed
frame is passed unchanged), so the station sees one gap-free sequence, and the vehicle's real losses still show
as gaps. With signing, the frames we add are signed as a stream of their own (link id ADDED_LINK_ID), and the
station's frames must be signed to be taken or forwarded.

Taking control: a station that switches the vehicle out of GUIDED (SET_MODE or COMMAND_LONG / COMMAND_INT
MAV_CMD_DO_SET_MODE to another mode) stops the planner at once (the ``bind`` callback, with a reason such as
"ground station switched to LOITER"); a vehicle heartbeat that leaves GUIDED after being in it does too. The
station's command still goes to the vehicle. The station's REQUEST_DATA_STREAM is not forwarded (as MAVProxy does
not forward it either): it would lower the telemetry rates the planner set. While the planner flies, a station's
mission download gets the planned path instead of the vehicle's stored mission.

``ReplayResponder`` answers a station during a re-streamed recording (``app.restream``): the mission, HOME_POSITION
on request, DENIED to any other command.

Threads: the link threads of both links call the ``on_message`` callbacks; everything bound for the station is
queued and sent by one sender thread ("gcs-sender"), which also runs the mission timeouts. Nothing here blocks the
caller. Times are wall seconds unless named otherwise.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.errors import LinkError
from mav import plane
from mav.link import GCS_SYSTEM_ID, PLANNER_COMPONENT_ID, Link
from mav.messages import MAVMessage, command_ack, frame_seq, resequence, source
from mav.mission import MISSION_TIMEOUT_S, MissionServer, Waypoint, for_system
from mav.plane import PlaneMode
from mav.signing import Signing

log = logging.getLogger(__name__)

#: The signing link id of the frames the bridge adds under the vehicle's ids (the vehicle signs as link 0).
ADDED_LINK_ID: Final = 1
#: Longest wait of the sender thread (wall s): bounds the mission timeouts' lateness and the reaction to close().
SENDER_POLL_S: Final = 0.1
#: At most this many messages wait for the sender (the oldest are dropped: the station sees a gap).
MAX_QUEUED: Final = 10_000
#: After a station's mode change took control, ``close`` waits at most this long (wall s) for the vehicle's ack of
#: it to reach the station, so that the station does not time out on a command the vehicle did answer.
TAKEOVER_ACK_WAIT_S: Final = 1.0
#: The ids a re-streamed recording is sent as (an ArduPlane's).
REPLAY_IDS: Final = (1, mavlink.MAV_COMP_ID_AUTOPILOT1)


class StationStream:
    """Everything bound for the ground station, in order, sent by one thread ("gcs-sender").

    ``forward(msg)`` passes a received message's bytes on; ``send(msg)`` packs one of ours as ``identity``
    (system, component). Frames of ``identity`` (ours and forwarded ones) leave with one gap-free sequence (see
    the module docstring); others are passed byte for byte. ``add_ticker(f)`` has the sender call ``f()`` at
    least every SENDER_POLL_S. A station that cannot be reached costs a logged warning, never an exception.
    """

    def __init__(self, station: Link, identity: tuple[int, int], *, max_queued: int = MAX_QUEUED,
                 signing: Signing | None = None) -> None:
        if max_queued < 1:
            raise ValueError(f"max_queued must be >= 1, got {max_queued!r}")
        self.station = station
        self.identity = (int(identity[0]), int(identity[1]))
        self._encoder = mavlink.MAVLink(None, srcSystem=self.identity[0], srcComponent=self.identity[1])
        # Signed, our frames are a stream of their own (ADDED_LINK_ID): the vehicle's signed frames under the same
        # ids carry the vehicle's timestamps, and one stream's timestamps must only grow.
        self._signing = None if signing is None else signing.for_link(ADDED_LINK_ID)
        if self._signing is not None:
            self._signing.arm(self._encoder)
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
        self._put((bytes(msg.get_msgbuf()), source(msg)))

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
            data = self._pack(payload) if frame is None else self._renumber(frame, payload)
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
        if self._signing is not None:
            self._signing.refresh(self._encoder)
        data = bytes(msg.pack(self._encoder))
        self._offset = (self._offset + 1) % 256
        self._last_seq = seq
        return data

    def _renumber(self, frame: bytes, sender: tuple[int, int]) -> bytes:
        if sender != self.identity:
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


def open_station_link(url: str, timeout_s: float = 5.0, signing: Signing | None = None) -> Link:
    """The link to a station: no heartbeat of its own (what the station gets is packed by StationStream).

    Its own ids are the planner's (255/195, ``mav.link``), not the vehicle's: whatever the Link itself might send
    must never pass for the autopilot. With ``signing`` the station's frames must be signed with the key."""
    return Link.open(url, timeout_s, source_system=GCS_SYSTEM_ID, source_component=PLANNER_COMPONENT_ID,
                     heartbeat_hz=0, signing=signing)


class StationBridge:
    """Forwards between the vehicle link and a station link and adds our messages (see the module docstring).

    Make it with ``StationBridge.open(url, vehicle_link)`` after the vehicle's first heartbeat; ``bind(stop)`` whom
    to tell when the station takes control; ``close()`` at the end (or use it as a context manager).
    """

    def __init__(self, vehicle: Link, station: Link, *, mission_timeout_s: float = MISSION_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic, signing: Signing | None = None) -> None:
        ids = vehicle.vehicle
        if ids is None:
            raise LinkError(f"no vehicle heard on {vehicle.name} yet: wait for its heartbeat first")
        self.vehicle_link = vehicle
        self.station_link = station
        self.vehicle_ids = ids
        self.stream = StationStream(station, ids, signing=signing)
        self.mission = MissionServer(self.stream.send, ids[0], timeout_s=mission_timeout_s, clock=clock)
        self.stream.add_ticker(self.mission.tick)
        self._lock = threading.Lock()
        self._acked = threading.Condition(self._lock)
        self._closed = False
        #: The command number whose ack the station still waits for after it took control (None: none).
        self._takeover_ack: int | None = None
        self.station_ids: tuple[int, int] | None = None
        #: The vehicle's clock (ms) as last seen in its telemetry (None before any).
        self.time_boot_ms: int | None = None
        self._guided_seen = False
        self._takeover = ""
        self._request_stop: Callable[[str], None] | None = None
        self._dropped_stream_requests = 0
        self.to_station = 0
        self.to_vehicle = 0
        vehicle.on_message(self._from_vehicle)
        station.on_message(self._from_station)

    @classmethod
    def open(cls, url: str, vehicle: Link, *, timeout_s: float = 5.0, signing: Signing | None = None
             ) -> StationBridge:
        """Open the station link at ``url`` (``mav.transport.parse_url``: udpout:HOST:PORT, udpin:, tcp:) and start
        forwarding. ConfigError for a bad URL, LinkError when the link cannot be made. With ``signing`` the
        station must sign with the key, and what we add for it is signed."""
        if vehicle.vehicle is None:
            raise LinkError(f"no vehicle heard on {vehicle.name} yet: wait for its heartbeat first")
        station = open_station_link(url, timeout_s, signing)
        try:
            return cls(vehicle, station, signing=signing)
        except BaseException:
            station.close()
            raise

    # -- lifecycle --------------------------------------------------------------------------------------------

    def bind(self, request_stop: Callable[[str], None]) -> None:
        """Whom to tell when the station takes control; told at once if it already did."""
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

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Let the vehicle's ack of a station's take-over through (at most TAKEOVER_ACK_WAIT_S), send what is queued
        (for at most 1 s), stop forwarding, close the station link; idempotent."""
        with self._lock:
            if self._closed:
                return
            deadline = time.monotonic() + TAKEOVER_ACK_WAIT_S
            while self._takeover_ack is not None and time.monotonic() < deadline:
                self._acked.wait(max(deadline - time.monotonic(), 0.0))
            self._closed = True
        self.stream.close()
        self.station_link.close()

    def __enter__(self) -> StationBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- ours ---------------------------------------------------------------------------------------------------

    def show(self, msg: MAVMessage) -> None:
        """Queue one of our messages for the station, sent as the vehicle (nothing after ``close``)."""
        if not self._closed:
            self.stream.send(msg)

    def offer_path(self, path: Sequence[Waypoint]) -> None:
        """Make ``path`` the station's mission, pushed to it once it is known."""
        if not self._closed:
            self.mission.offer(path, push_to=self.station_ids)

    # -- traffic ----------------------------------------------------------------------------------------------

    def _from_vehicle(self, msg: MAVMessage) -> None:
        if self._closed:
            return
        if source(msg) == self.vehicle_ids:
            t = getattr(msg, "time_boot_ms", None)
            if isinstance(t, int):
                self.time_boot_ms = t
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                if msg.custom_mode == PlaneMode.GUIDED:
                    self._guided_seen = True
                elif self._guided_seen:
                    self._take_over(f"the vehicle left GUIDED for {plane.mode_name(msg.custom_mode)}")
            elif kind == "HOME_POSITION":
                self.mission.set_home(Waypoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3))
        self.stream.forward(msg)
        self.to_station += 1
        if msg.get_type() == "COMMAND_ACK" and msg.command == self._takeover_ack:
            with self._lock:
                self._takeover_ack = None
                self._acked.notify_all()

    def _from_station(self, msg: MAVMessage) -> None:
        if self._closed:
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            self.station_ids = source(msg)
        request = plane.requested_mode(msg, self.vehicle_ids[0])
        mode = None if request is None else plane.custom_mode_of(*request)
        if mode is not None and mode != PlaneMode.GUIDED:
            with self._lock:
                self._takeover_ack = plane.SET_MODE_ACK_COMMAND if kind == "SET_MODE" else int(msg.command)
            self._take_over(f"ground station switched to {plane.mode_name(mode)}")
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


class ReplayResponder:
    """Answers a station during a replay (an ``on_message`` callback of the station link): the mission,
    HOME_POSITION on request, DENIED to any other command and mode change (a recording cannot be commanded)."""

    def __init__(self, stream: StationStream, mission: MissionServer) -> None:
        self.stream = stream
        self.mission = mission
        self.station_ids: tuple[int, int] | None = None

    def __call__(self, msg: MAVMessage) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            self.station_ids = source(msg)
            return
        if self.mission.handle(msg):
            return
        sysid = self.stream.identity[0]
        peer = source(msg)
        if kind in ("COMMAND_LONG", "COMMAND_INT") and for_system(msg, sysid):
            home_wanted = msg.command == mavlink.MAV_CMD_GET_HOME_POSITION or (
                msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.param1 == mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            result = mavlink.MAV_RESULT_ACCEPTED if home_wanted else mavlink.MAV_RESULT_DENIED
            self.stream.send(command_ack(msg.command, result, peer))
            if home_wanted:
                home = self.mission.home
                self.stream.send(plane.home_position(home.lat_deg, home.lon_deg, home.alt_m_msl))
        elif kind == "SET_MODE" and for_system(msg, sysid):
            self.stream.send(command_ack(plane.SET_MODE_ACK_COMMAND, mavlink.MAV_RESULT_DENIED, peer))
