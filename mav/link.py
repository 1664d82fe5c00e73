"""The planner's MAVLink link to one vehicle (an ArduPlane: real SITL, a real aircraft, or ``python -m sim``).

Everything it hands out is a small frozen dataclass (``core.state.Telemetry``, ``CommandResult``); pymavlink
objects appear only in the raw hooks meant for a ground-station forwarder (``on_message``, ``send``).

Identity: MAVLink 2 (ardupilotmega dialect), source system ``GCS_SYSTEM_ID`` = 255 (ArduPilot's default GCS id
parameter, MAV_GCS_SYSID in current ArduPlane, so the vehicle's GCS failsafe sees our heartbeat) and component
``PLANNER_COMPONENT_ID`` = 195 (MAV_COMP_ID_PATHPLANNER). Not 190 (MAV_COMP_ID_MISSIONPLANNER): QGroundControl and
Mission Planner use 255/190, and a forwarded ground station's COMMAND_ACKs must never be taken for ours.

Threading model: ``Link.open`` starts ONE daemon thread ("mavlink-link") that owns receiving: it reads the
transport (waits of at most 0.1 s), decodes every message, updates the latest ``Telemetry`` and the queue of
samples, matches COMMAND_ACKs to waiting commands, calls the ``on_message`` callbacks, and sends our HEARTBEAT
(MAV_TYPE_GCS) at ``heartbeat_hz`` (1 Hz) of wall time and of the vehicle's clock (its time_boot_ms), whichever
runs faster: a simulator at speed-up K hears us every simulated second, as a GCS failsafe that counts in its own
time expects (FS_LONG_TIMEOUT). Every public method is thread-safe: shared data sits under
one lock, sends are serialised by a second lock, and command transactions (``set_mode``, ``request_streams``,
``send_setpoint``) run one at a time. Every wait has a timeout in WALL seconds.

What a flight loop uses: ``wait_heartbeat``, ``request_streams``, ``set_mode("GUIDED")``; then per decision
``wait_state(t)`` (blocks until telemetry reaches simulation time t), ``drain_states()`` (every sample since the
last call) and ``send_setpoint(setpoint)``; ``traffic()`` is the other aircraft the vehicle reports as
ADSB_VEHICLE (an ArduPilot with an ADS-B receiver, or ``python -m sim --traffic N``). ``wait_state`` raises
LinkError once the vehicle is silent for ``link_timeout_s`` (3 s by default) or the connection failed;
``check_alive`` does the same check on its own.

Time: ``Telemetry.sim_time_s`` is the vehicle's clock (time_boot_ms: simulation time for a simulator). Stream
rates are in vehicle time too, so at speedup K a 4 Hz stream arrives at 4 K Hz of wall time, while acks,
timeouts and the link timeout are wall time: 1 wall second of waiting is K seconds of flight.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.errors import LinkError
from core.state import Setpoint, Telemetry
from core.traffic import TrafficPicture, TrafficState
from mav import mission, plane
from mav.messages import ACCEPTED_RESULT, TIMEOUT_RESULT, MAVMessage, codec, command_name, result_name, source
from mav.signing import Signing
from mav.transport import Transport, open_transport, parse_url

log = logging.getLogger(__name__)

MessageCallback: TypeAlias = Callable[[MAVMessage], None]

GCS_SYSTEM_ID: Final = 255
PLANNER_COMPONENT_ID: Final = mavlink.MAV_COMP_ID_PATHPLANNER  # 195
#: Wall seconds without any message from the vehicle after which the link counts as lost.
DEFAULT_LINK_TIMEOUT_S: Final = 3.0
#: Wall seconds a whole setpoint transaction (three commands, pipelined) may wait for its acks.
DEFAULT_SETPOINT_TIMEOUT_S: Final = 1.0
#: Wall seconds between retransmissions of a command that has not been acknowledged yet.
RESEND_INTERVAL_S: Final = 0.5
#: Longest single wait of the link thread on the transport (wall s): bounds the reaction to close().
POLL_S: Final = 0.1
#: At most this many states are queued between two ``drain_states`` calls (the oldest are dropped).
MAX_QUEUED_STATES: Final = 20_000


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one command: ``command`` its MAV_CMD name (e.g. "MAV_CMD_GUIDED_CHANGE_SPEED"),
    ``result`` the MAV_RESULT name of its ack ("ACCEPTED", "DENIED", "FAILED", "UNSUPPORTED",
    "TEMPORARILY_REJECTED", ...) or ``TIMEOUT_RESULT`` ("TIMEOUT") when no ack came, and ``latency_s`` the wall
    seconds from its first transmission to the ack (to giving up, for a timeout)."""

    command: str
    result: str
    latency_s: float

    @property
    def ok(self) -> bool:
        return self.result == ACCEPTED_RESULT

    @property
    def acknowledged(self) -> bool:
        return self.result != TIMEOUT_RESULT


# --- the link ---------------------------------------------------------------------------------------------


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
        signing: Signing | None = None,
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
        #: The vehicle's clock (ms) as last heard, and as it was at our last heartbeat (None: not heard yet).
        self._vehicle_ms: int | None = None
        self._heartbeat_vehicle_ms: int | None = None
        #: Parameter values the vehicle sent (PARAM_VALUE), by name.
        self._params: dict[str, float] = {}
        self._landed_state: int | None = None
        # Two codec objects: the link thread parses with one, senders pack with the other under _send_lock.
        self._signing = signing
        self._ids = (source_system, source_component)
        self._parser = self._codec()
        self._encoder = self._codec()

        self._cond = threading.Condition()  # guards everything below, down to _closed
        self._vehicle: tuple[int, int] | None = None
        self._decoder = plane.StateDecoder()
        #: Other aircraft the vehicle reports (ADSB_VEHICLE), on the vehicle's clock; refused reports counted.
        self._traffic = TrafficPicture()
        self._adsb_refused = 0
        self._latest: Telemetry | None = None
        self._queue: collections.deque[Telemetry] = collections.deque(maxlen=max_queued_states)
        self._dropped_states = 0
        self._pending: dict[int, _Pending] = {}
        self._last_rx_s = time.monotonic()
        self._error: LinkError | None = None
        #: Whether the vehicle's frames come signed (a hint when an unsigned link gets no answers).
        self._vehicle_signs = False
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
        signing: Signing | None = None,
    ) -> Link:
        """Connect to ``url`` (``mav.transport.parse_url``) and start the link thread; returns the running Link.

        timeout_s: wall seconds to wait for a TCP connection (a refused connection is retried until then).
        ConfigError for a bad URL, LinkError when the connection cannot be made. heartbeat_hz: our HEARTBEAT
        rate (wall time; 0 = none, e.g. for a link that only relays a ground station's traffic). signing:
        MAVLink 2 signing (``mav.signing``): everything sent is signed, and only frames signed with the key are
        taken.
        """
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and positive, got {timeout_s!r}")
        transport = open_transport(parse_url(url), timeout_s)
        try:
            link = cls(
                transport,
                source_system=source_system,
                source_component=source_component,
                link_timeout_s=link_timeout_s,
                heartbeat_hz=heartbeat_hz,
                signing=signing,
            )
        except BaseException:
            transport.close()
            raise
        link.start()
        log.info("link open: %s as %d/%d", link.name, source_system, source_component)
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
                log.warning("link thread did not stop within %.1f s", timeout_s)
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
                    raise LinkError(f"no heartbeat from a vehicle at {self.name} within {timeout_s:g} s"
                                    + self._signing_hint())
                self._cond.wait(min(remaining, POLL_S))
            return self._vehicle

    def signing_refusals(self) -> str:
        """How many frames signing refused here, and why ("" when none or unsigned): "3 frames refused by signing:
        2 bad signature, 1 unsigned"."""
        s = self._signing
        if s is None or not s.refused_total:
            return ""
        reasons = ", ".join(f"{n} {reason}" for reason, n in sorted(s.refused_counts().items()))
        return f"{s.refused_total} frames refused by signing: {reasons}"

    def _signing_hint(self) -> str:
        refusals = self.signing_refusals()
        return f" ({refusals}; does the vehicle sign with the same key?)" if refusals else ""

    def latest(self) -> Telemetry | None:
        """The newest state (None before the first); no liveness check (see ``check_alive``)."""
        with self._cond:
            return self._latest

    def drain_states(self) -> list[Telemetry]:
        """Every state received since the previous call, oldest first (at most ``max_queued_states``)."""
        with self._cond:
            states = list(self._queue)
            self._queue.clear()
            return states

    def traffic(self) -> list[TrafficState]:
        """The other aircraft the vehicle reported (ADSB_VEHICLE) within ``core.traffic.STALE_S`` of its clock, by
        ICAO address; each report is stamped with the vehicle's clock when it arrived."""
        with self._cond:
            return self._traffic.current((self._vehicle_ms or 0) * 1e-3)

    @property
    def adsb_refused(self) -> int:
        """ADSB_VEHICLE reports dropped: no valid position or altitude, or values no aircraft near the field has."""
        with self._cond:
            return self._adsb_refused

    def check_alive(self) -> None:
        """Raise LinkError if the link is closed or failed, or nothing came from the vehicle for
        ``link_timeout_s`` wall seconds (``wait_state`` makes the same check while it waits)."""
        with self._cond:
            self._raise_if_lost()

    def wait_state(self, min_sim_time_s: float = -math.inf, timeout_s: float = 5.0) -> Telemetry:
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

    def remove_message_callback(self, callback: MessageCallback) -> None:
        """Stop calling ``callback`` (no error when it was not registered)."""
        with self._cond:
            if callback in self._callbacks:
                self._callbacks.remove(callback)

    @property
    def encoder(self) -> Any:
        """The pymavlink ``MAVLink`` object whose ``*_encode`` methods build messages for ``send``.

        Use only ``*_encode`` (they build a message, nothing else); packing happens in ``send``.
        """
        return self._encoder

    def send(self, msg: MAVMessage) -> None:
        """Pack a pymavlink message under our ids (next sequence number) and send it; LinkError on failure."""
        with self._send_lock:
            if self._signing is not None:
                self._signing.refresh(self._encoder)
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
        number = plane.mode_number(name)
        (result,) = self._transact([plane.set_mode_command(self._require_vehicle(), number)], timeout_s)
        if not result.acknowledged:
            hint = ""
            if self._signing is None and self._vehicle_signs:
                hint = " (it signs its frames: it may refuse unsigned commands; give the signing key)"
            raise LinkError(
                f"the vehicle at {self.name} did not answer the change to mode {name} within {timeout_s:g} s{hint}"
            )
        return result

    def reboot(self, force: bool = False, timeout_s: float = 3.0) -> CommandResult:
        """Ask the vehicle to reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, ``plane.reboot_command``); return its ack.

        An armed ArduPilot refuses (FAILED) unless ``force`` (ArduPilot's magic value in param6): a forced reboot
        of a flying aircraft is for simulators (``python -m sim`` restarts at its start). After an ACCEPTED
        reboot the vehicle's clock (time_boot_ms) starts again at 0: this link's ``latest``, ``wait_state`` and
        queued states still hold the time before, so fly on a fresh link. LinkError if no ack within
        ``timeout_s`` wall seconds; a refusal is a result, not an error.
        """
        (result,) = self._transact([plane.reboot_command(self._require_vehicle(), force)], timeout_s)
        if not result.acknowledged:
            raise LinkError(f"the vehicle at {self.name} did not answer the reboot within {timeout_s:g} s")
        return result

    def request_streams(
        self, rate_hz: float = 4.0, timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S
    ) -> list[CommandResult]:
        """Ask for GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD at ``rate_hz`` (vehicle time) with
        MAV_CMD_SET_MESSAGE_INTERVAL; return the three results (in ``plane.STATE_MESSAGES`` order, a timeout
        result if unacked)."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and positive, got {rate_hz!r}")
        # One SET_MESSAGE_INTERVAL per message: the acks cannot tell them apart, so send them one by one.
        deadline = time.monotonic() + timeout_s
        return [self.request_message_rate(name, rate_hz, max(deadline - time.monotonic(), 0.0))
                for name in plane.STATE_MESSAGES]

    def command(self, msg: MAVMessage, timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S) -> CommandResult:
        """Send one COMMAND_LONG / COMMAND_INT (resent until acknowledged) and return its result; a missing ack
        is a timeout result."""
        (result,) = self._transact([msg], timeout_s)
        return result

    def landed_state(self) -> int | None:
        """The vehicle's last EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE; None before any)."""
        with self._cond:
            return self._landed_state

    def request_message_rate(self, message: str | int, rate_hz: float,
                             timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S) -> CommandResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ``message`` (a ``plane.STREAM_IDS`` name or a message id) at
        ``rate_hz`` (vehicle time)."""
        return self.command(plane.message_interval_command(self._require_vehicle(), message, rate_hz), timeout_s)

    def upload_mission(self, items: Sequence[Any], timeout_s: float = 10.0) -> int:
        """Upload ``items`` (``mav.mission.MissionItem``, seq 0 = home) with the mission protocol: MISSION_COUNT,
        then each item the vehicle asks for (MISSION_REQUEST or _INT) as MISSION_ITEM_INT, until its MISSION_ACK;
        returns the ack's MAV_MISSION_RESULT. LinkError when the vehicle does not finish within ``timeout_s``
        wall seconds (the count is re-sent while it asks for nothing)."""
        target = self._require_vehicle()
        requests: collections.deque[Any] = collections.deque()
        done = threading.Event()
        ack: list[int] = []

        def listen(msg: MAVMessage) -> None:
            if source(msg) != target:
                return
            kind = msg.get_type()
            if kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
                requests.append(int(msg.seq))
            elif kind == "MISSION_ACK":
                ack.append(int(msg.type))
                done.set()

        self.on_message(listen)
        try:
            deadline = time.monotonic() + timeout_s
            count = mavlink.MAVLink_mission_count_message(target[0], target[1], len(items), mission.MISSION)
            self.send(count)
            last_activity = time.monotonic()
            while not done.is_set():
                now = time.monotonic()
                if now > deadline:
                    raise LinkError(f"the vehicle at {self.name} did not take the {len(items)}-item mission within "
                                    f"{timeout_s:g} s")
                while requests:
                    seq = requests.popleft()
                    if 0 <= seq < len(items):
                        self.send(mission.item_message(items[seq], target))
                    last_activity = now
                if now - last_activity > 2 * RESEND_INTERVAL_S:
                    self.send(count)
                    last_activity = now
                done.wait(0.02)
        finally:
            self.remove_message_callback(listen)
        return ack[0]

    def read_params(self, names: Sequence[str], timeout_s: float = 5.0) -> dict[str, float]:
        """The vehicle's values of parameters ``names`` (PARAM_REQUEST_READ by name, re-asked every
        RESEND_INTERVAL_S): every one it answered within ``timeout_s`` wall seconds; a name it does not have
        is simply absent (ArduPilot does not answer unknown names)."""
        vehicle = self._require_vehicle()
        wanted = [str(n).upper() for n in names]
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                missing = [n for n in wanted if n not in self._params]
            if not missing or time.monotonic() >= deadline:
                break
            for name in missing:
                self.send(plane.param_read_request(vehicle, name))
            resend_at = min(time.monotonic() + RESEND_INTERVAL_S, deadline)
            with self._cond:
                while any(n not in self._params for n in missing) and time.monotonic() < resend_at:
                    self._raise_if_failed()
                    self._cond.wait(max(resend_at - time.monotonic(), 0.0))
        with self._cond:
            return {n: self._params[n] for n in wanted if n in self._params}

    def send_setpoint(self, setpoint: Setpoint, timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S
                      ) -> tuple[CommandResult, CommandResult, CommandResult]:
        """Send ``setpoint`` as ArduPlane's three GUIDED commands (``plane.setpoint_commands``) and return their
        results (speed, altitude, heading). The three are sent at once and their acks awaited together for at
        most ``timeout_s`` wall seconds in all; a missing ack gives a timeout result (no exception: the link
        timeout judges the link)."""
        speed, altitude, turn = self._transact(plane.setpoint_commands(self._require_vehicle(), setpoint), timeout_s)
        return speed, altitude, turn

    def update_setpoint(self, setpoint: Setpoint, commands: Sequence[int],
                        timeout_s: float = DEFAULT_SETPOINT_TIMEOUT_S) -> list[CommandResult]:
        """Send only the ``commands`` (MAV_CMD numbers of ``plane.SETPOINT_COMMANDS``) of ``setpoint``, e.g. a new
        heading and altitude while the speed stays, like ``send_setpoint``; their results in the order of
        ``plane.SETPOINT_COMMANDS``."""
        unknown = set(commands) - set(plane.SETPOINT_COMMANDS)
        if unknown:
            raise ValueError(f"not setpoint commands: {sorted(unknown)}")
        msgs = [m for m in plane.setpoint_commands(self._require_vehicle(), setpoint) if m.command in set(commands)]
        return self._transact(msgs, timeout_s) if msgs else []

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
                log.debug("%s -> %s in %.3f s", r.command, r.result, r.latency_s)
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
                if now >= next_heartbeat or self._heartbeat_due_by_vehicle_clock():
                    self._send_heartbeat()
                    self._heartbeat_vehicle_ms = self._vehicle_ms
                    next_heartbeat = max(next_heartbeat + self._heartbeat_period_s, now)
                data = self._transport.recv(min(POLL_S, max(next_heartbeat - time.monotonic(), 0.0)))
                if data:
                    self._handle_bytes(data)
        except LinkError as exc:
            if not self._stop.is_set():
                log.warning("%s", exc)
                self._fail(exc)
        except Exception as exc:  # a bug must not leave waiters hanging: report it as a link failure
            log.exception("link thread failed")
            self._fail(LinkError(f"the link to {self.name} failed: {exc!r}"))

    def _fail(self, error: LinkError) -> None:
        with self._cond:
            if self._error is None:
                self._error = error
            self._cond.notify_all()

    def _heartbeat_due_by_vehicle_clock(self) -> bool:
        """A heartbeat period of the vehicle's clock has passed since our last heartbeat (link thread only)."""
        now_ms, then_ms = self._vehicle_ms, self._heartbeat_vehicle_ms
        if now_ms is None or not math.isfinite(self._heartbeat_period_s):
            return False
        if then_ms is None:  # the first time we hear the clock: count from here
            self._heartbeat_vehicle_ms = now_ms
            return False
        # a clock that went back (the vehicle rebooted) starts the count afresh
        return now_ms < then_ms or now_ms - then_ms >= self._heartbeat_period_s * 1000.0

    def _send_heartbeat(self) -> None:
        self.send(plane.gcs_heartbeat())

    def _codec(self) -> Any:
        mav = codec(*self._ids)
        return mav if self._signing is None else self._signing.arm(mav)

    def _handle_bytes(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink can raise on corrupt input despite robust_parsing
            log.debug("%s: parser error %r; starting the stream afresh", self.name, exc)
            self._parser = self._codec()
            return
        for msg in msgs:
            self.handle_message(msg)

    def handle_message(self, msg: MAVMessage) -> None:
        """Process one received message (the link thread calls this; public for socket-free tests)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return  # corrupt or foreign bytes: MAVLink recovers at the next frame
        sender = source(msg)
        with self._cond:
            if self._vehicle is None and plane.is_vehicle_heartbeat(msg):
                self._vehicle = sender
                log.info("%s: vehicle %d/%d", self.name, sender[0], sender[1])
            if self._vehicle is None or sender[0] == self._vehicle[0]:
                self._last_rx_s = time.monotonic()
            if sender == self._vehicle:
                if msg._header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED:
                    self._vehicle_signs = True
                boot_ms = getattr(msg, "time_boot_ms", None)
                if isinstance(boot_ms, int):
                    self._vehicle_ms = boot_ms
                state = self._decoder.feed(msg)
                if state is not None:
                    if len(self._queue) == self._queue.maxlen:
                        if self._dropped_states == 0:
                            log.warning("%s: states are not drained; dropping the oldest", self.name)
                        self._dropped_states += 1
                    self._queue.append(state)
                    self._latest = state
                if kind == "COMMAND_ACK":
                    self._take_ack(msg)
                elif kind == "PARAM_VALUE":
                    self._params[plane.param_name(msg)] = float(msg.param_value)
                elif kind == "EXTENDED_SYS_STATE":
                    self._landed_state = int(msg.landed_state)
                elif kind == "ADSB_VEHICLE":
                    report = plane.traffic_from_adsb(msg, (self._vehicle_ms or 0) * 1e-3)
                    if report is None:
                        self._adsb_refused += 1
                    else:
                        self._traffic.update(report)
            self._cond.notify_all()
            callbacks = list(self._callbacks)
        for callback in callbacks:
            try:
                callback(msg)
            except Exception:
                log.exception("%s: on_message callback failed", self.name)

    def _take_ack(self, ack: Any) -> None:
        # Old firmware leaves the target fields 0; otherwise the ack must be addressed to us.
        if ack.target_system not in (0, self._ids[0]) or ack.target_component not in (0, self._ids[1]):
            return
        pending = self._pending.get(ack.command)
        if pending is None or pending.result is not None or ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
            return
        pending.result = int(ack.result)
        pending.acked_s = time.monotonic()
