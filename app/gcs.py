"""``fly --gcs URL``: a ground station (QGroundControl, MAVProxy, Mission Planner) watches the flight.

``GroundStation`` is a flight sink (``planner.flight.FlightSink``) over ``mav.station.StationBridge``: the bridge
forwards the vehicle to the station and back (and stops the planner when the station takes control); the sink
adds the planner's view after each decision:

- the decision as STATUSTEXT, e.g. ``step 3: 70kt/0fpm/L45 rho -12 m`` (primitive, robustness of the flown trace);
- the robustness of the flown trace as NAMED_VALUE_FLOAT: ``rho`` (the minimum over the rules, metres) and one
  ``rho_<rule>`` per rule (names cut to MAVLink's 10 characters, see ``rule_value_names``);
- the planned path (the chosen primitive's predicted samples, 1 Hz) as a mission (``mav.mission``);
- flight events as STATUSTEXT ("planner: ..."), warnings for a take-over or a lost link.

Nothing here blocks the flight loop: every message is queued for the bridge's sender thread.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike

from core import airfield
from core.errors import LinkError
from core.state import Telemetry
from core.traffic import TrafficState
from mav.link import Link
from mav.messages import SEVERITY, MAVMessage, finite, named_value, statustext, value_names
from mav.mission import Waypoint
from mav.signing import Signing
from mav.station import StationBridge
from mav.transport import parse_url
from planner.flight import (
    EVENT_END,
    EVENT_ERROR,
    EVENT_GOAL,
    EVENT_LINK_LOST,
    EVENT_MODE_CHANGE,
    CommandRecord,
    DecisionRecord,
    EventRecord,
)

#: NAMED_VALUE_FLOAT name of the combined robustness (minimum over the rules) of the flown trace.
RHO_NAME: Final = "rho"


def rule_value_names(rules: Sequence[str]) -> dict[str, str]:
    """NAMED_VALUE_FLOAT name per rule: ``rho_`` + the rule name cut to 10 characters ("landing" -> "rho_landin");
    a name already taken gets its last character replaced by a digit."""
    return value_names(list(rules), "rho_", taken={RHO_NAME})


def path_waypoints(samples: ArrayLike) -> list[Waypoint]:
    """Waypoints of a runway-frame path: ``samples`` (T, 3) [x_m, y_m, alt_m_msl] or (T, 6) planner states."""
    a = np.asarray(samples, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (3, 6):
        raise ValueError(f"a path needs (T, 3) points or (T, 6) states, got shape {a.shape}")
    keep = np.isfinite(a[:, :3]).all(axis=1)
    lat, lon, alt = airfield.runway_to_geodetic(a[keep, 0], a[keep, 1], a[keep, 2])
    return [Waypoint(float(p), float(q), float(h)) for p, q, h in zip(lat, lon, alt, strict=True)]


def decision_text(step: int, primitive: str, rho: float) -> str:
    """STATUSTEXT of decision ``step`` (from 0; shown from 1, as fly prints it)."""
    rho_text = f"rho {rho:.0f} m" if math.isfinite(rho) else "rho n/a"
    return f"step {int(step) + 1}: {primitive} {rho_text}"


def value_messages(values: Mapping[str, float], names: Mapping[str, str], time_boot_ms: int) -> list[MAVMessage]:
    """NAMED_VALUE_FLOATs: ``rho`` (minimum of ``values``) and one per rule (names from ``rule_value_names``)."""
    if not values:
        return []
    known = dict(names)
    missing = [k for k in values if k not in known]
    if missing:
        known.update(rule_value_names([*known, *missing]))
    out = [named_value(RHO_NAME, min(values.values()), time_boot_ms)]
    out.extend(named_value(known[rule], v, time_boot_ms) for rule, v in values.items())
    return out


def event_severity(kind: str) -> int:
    """STATUSTEXT severity of a flight event."""
    if kind in (EVENT_MODE_CHANGE, EVENT_LINK_LOST):
        return SEVERITY["WARNING"]
    if kind == EVENT_ERROR:
        return SEVERITY["ERROR"]
    return SEVERITY["NOTICE"] if kind in (EVENT_GOAL, EVENT_END) else SEVERITY["INFO"]


def check_url(url: str) -> None:
    """ConfigError unless ``url`` is a link URL (checked before anything is started)."""
    parse_url(url)


class GroundStation:
    """``fly --gcs``: the bridge to a station plus the planner's view of the flight (see the module docstring).

    Make it with ``GroundStation.open(url, vehicle_link, rules)`` after the vehicle's first heartbeat; pass it to
    ``FlightLoop(sinks=[...])`` and ``bind(loop.request_stop)``; ``close()`` at the end (or use it as a context
    manager).
    """

    def __init__(self, bridge: StationBridge, rules: Sequence[str] = ()) -> None:
        self.bridge = bridge
        self._value_names = rule_value_names(rules)

    @classmethod
    def open(cls, url: str, vehicle: Link, rules: Sequence[str] = (), *, timeout_s: float = 5.0,
             signing: Signing | None = None) -> GroundStation:
        """Open the station link at ``url`` and start forwarding (signed with ``signing``). ConfigError for a bad
        URL, LinkError when the link cannot be made or no vehicle has been heard yet."""
        if vehicle.vehicle is None:
            raise LinkError(f"no vehicle heard on {vehicle.name} yet: wait for its heartbeat first")
        return cls(StationBridge.open(url, vehicle, timeout_s=timeout_s, signing=signing), rules)

    def bind(self, request_stop: Callable[[str], None]) -> None:
        self.bridge.bind(request_stop)

    @property
    def takeover_reason(self) -> str:
        return self.bridge.takeover_reason

    def close(self) -> None:
        self.bridge.close()

    def signing_report(self) -> str:
        """"" unless signing refused frames from the station; then what and a hint, for the user."""
        refusals = self.bridge.station_link.signing_refusals()
        return f"ground station: {refusals}; does the station sign with the same key?" if refusals else ""

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the sink ---------------------------------------------------------------------------------------------

    def on_state(self, sample: Telemetry) -> None:
        """Telemetry reaches the station through the bridge itself."""

    def on_command(self, record: CommandRecord) -> None:
        """Commands reach the station through the bridge itself (as the vehicle's acks)."""

    def on_decision(self, record: DecisionRecord) -> None:
        """STATUSTEXT of the decision, NAMED_VALUE_FLOAT of the flown robustness, the planned path as a mission."""
        values = {k: float(v) for k, v in record.flown_robustness.items() if finite(v)}
        rho = min(values.values()) if values else math.nan
        self.bridge.show(statustext(decision_text(record.step, record.primitive, rho)))
        t_ms = self.bridge.time_boot_ms
        for msg in value_messages(values, self._value_names,
                                  t_ms if t_ms is not None else int(round(record.sim_time_s * 1000))):
            self.bridge.show(msg)
        self.bridge.offer_path(path_waypoints(record.predicted))

    def on_traffic(self, sim_time_s: float, aircraft: Sequence[TrafficState]) -> None:
        pass  # the station hears the vehicle's own ADSB_VEHICLE, forwarded with the rest of its traffic

    def on_event(self, record: EventRecord) -> None:
        self.bridge.show(statustext(f"planner: {record.message}", event_severity(record.kind)))


def replay_decision_messages(data: Mapping[str, Any], flown: Mapping[str, Any],
                             sim_time_s: float) -> tuple[list[MAVMessage], list[Waypoint]]:
    """What a recorded /planner/decision shows a station: its STATUSTEXT and NAMED_VALUE_FLOATs (from the
    /rules/robustness of its step, ``flown``), and its planned path (empty when it has none)."""
    step = int(data.get("step", 0))
    primitive = data.get("primitive") or {}
    name = str(primitive.get("name", primitive.get("index", "?")))
    values = {str(k): float(v) for k, v in flown.items() if finite(v)}
    rho = min(values.values()) if values else math.nan
    msgs = [statustext(decision_text(step, name, rho))]
    msgs += value_messages(values, rule_value_names(sorted(values)), int(round(sim_time_s * 1000)))
    path = data.get("predicted_path") or []
    return msgs, path_waypoints(np.asarray(path, dtype=float)) if path else []
