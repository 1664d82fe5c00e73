"""The flight recorder as a flight's sink: ``planner.flight``'s records in, ``logs.topics`` messages out.

``RecorderSink(recorder)`` implements ``planner.flight.FlightSink``: every telemetry sample becomes a
/vehicle/state message, every decision its /planner/tree, /rules/robustness and /planner/decision messages (in
that order, so that the decision's flush covers all three), every command a /link/command, every picture of the
other traffic a /traffic and every event a /flight/event message.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from core import airfield
from core.state import AircraftState, Telemetry
from core.traffic import TrafficState
from logs import topics
from logs.recorder import Recorder
from planner.flight import CommandRecord, DecisionRecord, EventRecord


def state_record(sample: Telemetry) -> dict[str, Any]:
    """/vehicle/state of one telemetry sample."""
    s = sample.state
    return topics.state_message(
        sim_time_s=s.time_s, x_m=s.x_m, y_m=s.y_m, alt_m_msl=s.alt_m_msl, lat_deg=sample.lat_deg,
        lon_deg=sample.lon_deg, heading_deg=s.heading_deg, course_deg=s.course_deg, airspeed_m_s=s.airspeed_m_s,
        groundspeed_m_s=s.groundspeed_m_s, vs_m_s=s.vs_m_s, roll_deg=math.degrees(s.roll_rad),
        pitch_deg=math.degrees(s.pitch_rad), mode=sample.mode)


def telemetry_of(message: Mapping[str, Any]) -> Telemetry | None:
    """The telemetry sample a recorded /vehicle/state message holds (``state_record``'s inverse); None when it has
    no position. Missing numbers count as 0 (a course missing falls back to the heading)."""
    def num(key: str, default: float = 0.0) -> float:
        v = message.get(key)
        return float(v) if isinstance(v, int | float) and math.isfinite(v) else default

    if not all(isinstance(message.get(k), int | float) and math.isfinite(message[k])
               for k in ("lat_deg", "lon_deg", "alt_m_msl")):
        return None
    heading = num("heading_deg")
    state = AircraftState(
        time_s=num("sim_time_s"), x_m=num("x_m"), y_m=num("y_m"), alt_m_msl=num("alt_m_msl"),
        course_rad=float(airfield.bearing_deg_to_course(num("course_deg", heading))),
        heading_rad=float(airfield.bearing_deg_to_course(heading)), airspeed_m_s=num("airspeed_m_s"),
        groundspeed_m_s=num("groundspeed_m_s"), vs_m_s=num("vs_m_s"), roll_rad=math.radians(num("roll_deg")),
        pitch_rad=math.radians(num("pitch_deg")))
    return Telemetry(state, num("lat_deg"), num("lon_deg"), str(message.get("mode", "")), True)


class RecorderSink:
    """Records a flight's records to ``recorder`` (see the module docstring)."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self._last_state_s = -math.inf

    def on_state(self, sample: Telemetry) -> None:
        """Record a telemetry sample once: one handed over twice (by the phases before a flight and the flight
        itself, say) or older than the newest recorded is left out, so /vehicle/state stays in time order."""
        if sample.sim_time_s <= self._last_state_s:
            return
        self._last_state_s = sample.sim_time_s
        self.recorder.state(state_record(sample))

    def on_decision(self, record: DecisionRecord) -> None:
        rec, t = self.recorder, record.sim_time_s
        rec.tree(topics.tree_message(record.step, t, record.result.snapshot()))
        rec.robustness(topics.robustness_message(record.step, t, record.flown_robustness,
                                                 record.children_robustness))
        rec.decision(topics.decision_message(record.step, t, record.result, record.primitive, record.start,
                                             record.predicted))

    def on_command(self, record: CommandRecord) -> None:
        self.recorder.command(topics.command_message(record.sim_time_s, record.wall_time_s, record.command,
                                                     record.params, record.result, record.latency_s))

    def on_traffic(self, sim_time_s: float, aircraft: Sequence[TrafficState]) -> None:
        self.recorder.traffic(topics.traffic_message(sim_time_s, aircraft))

    def on_event(self, record: EventRecord) -> None:
        self.recorder.event(topics.event_message(record.sim_time_s, record.kind, record.message, record.detail))
