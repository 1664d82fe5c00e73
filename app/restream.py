"""``replay FILE --gcs URL``: re-stream a recorded flight (MCAP) to a ground station, as the ArduPlane it was.

The station sees system 1 component 1: HEARTBEAT with the recorded mode, GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD and
GPS_RAW_INT from every /vehicle/state sample (at most ``REPLAY_MAX_RATE_HZ`` samples per wall second), the
decisions as STATUSTEXT, the robustness as NAMED_VALUE_FLOAT and the planned paths as missions, at K times real
time; its commands are answered by ``mav.station.ReplayResponder`` (a recording cannot be commanded).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from app.gcs import event_severity, replay_decision_messages
from core.errors import ConfigError, DataError
from logs import topics
from logs.reader import read_flight
from logs.sink import telemetry_of
from mav import plane
from mav.messages import statustext
from mav.mission import MissionServer
from mav.station import REPLAY_IDS, SENDER_POLL_S, ReplayResponder, StationStream, open_station_link
from mav.transport import parse_url

#: Most telemetry samples sent per wall second (a 10 Hz recording at 20x would be 200 otherwise).
REPLAY_MAX_RATE_HZ: Final = 20.0
#: Wall seconds between heartbeats (stations judge a link by heartbeats in wall time).
REPLAY_HEARTBEAT_S: Final = 1.0
#: Wall seconds the stream stays up after the last sample (the station may still fetch the mission).
REPLAY_LINGER_S: Final = 1.0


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


def _mode_of(name: Any) -> int:
    try:
        return plane.mode_number(str(name))
    except ConfigError:
        return int(plane.PlaneMode.MANUAL)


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
    parse_url(url)
    items, flown = _replay_items(path)
    t0 = items[0].sim_time_s
    span = items[-1].sim_time_s - t0
    station = open_station_link(url)
    stream = StationStream(station, REPLAY_IDS)
    mission = MissionServer(stream.send, REPLAY_IDS[0], clock=clock)
    stream.add_ticker(mission.tick)
    responder = ReplayResponder(stream, mission)
    station.on_message(responder)
    say(f"re-streaming {os.fspath(path)} to {url} at {speed:g}x: {span:.0f} s of flight in {span / speed:.1f} s")
    states = decisions = 0
    mode: int | None = None
    last_heartbeat = -math.inf
    last_sample = -math.inf
    interrupted = False
    wall0 = clock()

    def beat() -> None:
        nonlocal last_heartbeat
        if mode is not None:
            stream.send(plane.vehicle_heartbeat(mode, armed=True))  # a recorded flight was airborne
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
                sample = telemetry_of(item.data)
                if sample is not None and (clock() - last_sample >= 1.0 / max_rate_hz or last):
                    for name in ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "GPS_RAW_INT"):
                        stream.send(plane.telemetry_message(name, sample))
                    states += 1
                    last_sample = clock()
            elif item.kind == "decision":
                decisions += 1
                msgs, path_wps = replay_decision_messages(item.data, flown.get(int(item.data.get("step", 0))) or {},
                                                          item.sim_time_s)
                for msg in msgs:
                    stream.send(msg)
                if path_wps:
                    mission.offer(path_wps, push_to=responder.station_ids)
            else:
                kind = str(item.data.get("kind", ""))
                stream.send(statustext(f"planner: {item.data.get('message', '')}", event_severity(kind)))
        wait_until(clock() + max(linger_s, 0.0))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        stream.close()
        station.close()
    return RestreamReport(states, decisions, mission.served, span, clock() - wall0, interrupted)
