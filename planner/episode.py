"""In-process flights: decide (``planner.decision``), fly the primitive, judge the goal on what was flown.

This is the loop evaluation runs in parallel; the MAVLink loop (``app.loop``) makes the same decisions against a
simulator in another process. The aircraft is injected (``Aircraft``): ``sim.inprocess`` flies each primitive's
GUIDED setpoint on the kinematic model or JSBSim with their autopilots, in wind and gusts (the stochastic domain),
its targets renewed toward the predicted path as the MAVLink loop renews them (``fly_tracked``);
without one, the aircraft flies exactly the kinematic primitive the planner predicted (a deterministic domain,
for tests).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from core.state import AircraftState, Setpoint
from core.traffic import PatternTraffic, TrafficForecast, TrafficHistory
from planner.decision import Planner
from planner.flight import (
    DEFAULT_MAX_STEPS,
    EVENT_END,
    EVENT_START,
    DecisionRecord,
    Episode,
    EventRecord,
    FlightSink,
    FlownHistory,
    episode_of,
)
from planner.primitives import DURATION_S, TRACK_PERIOD_S, PrimitiveLibrary, moved_targets, tracking_setpoint

Array = NDArray[np.float64]


class Aircraft(Protocol):
    """An aircraft flown in-process, primitive by primitive (``sim.inprocess.InProcessAircraft``)."""

    def reset(self, start: AircraftState) -> AircraftState:
        """Start at ``start``; returns the state at time 0."""
        ...

    @property
    def state(self) -> AircraftState:
        """The latest state."""
        ...

    def fly(self, setpoint: Setpoint, duration_s: int,
            renew: Callable[[int, AircraftState], Setpoint | None] | None = None) -> Array:
        """Fly ``setpoint`` for ``duration_s`` seconds: (duration_s, 6) states at t = 1 .. duration_s s, in the
        ``core.kinematic`` layout with the course over ground as chi; ``renew(k, state)`` after each whole second
        k < duration_s may return new targets to fly from then on."""
        ...


def fly_tracked(aircraft: Aircraft, library: PrimitiveLibrary, action: int) -> Array:
    """Fly primitive ``action`` of ``library`` from where ``aircraft`` is, as the MAVLink loop flies it
    (``app.loop``): its setpoint, then every TRACK_PERIOD_S the heading and altitude toward the path the planner
    predicted for it (``planner.primitives.tracking_setpoint``, renewed when they moved by the TRACK_MIN_* steps;
    a renewed heading carries the tracking's centripetal limit, as its command does). Returns the flown samples."""
    now = aircraft.state
    final = library.setpoint(action, now)
    start = now.vector()
    path = library.rollout_one(start, action)
    sent = final

    def renew(elapsed_s: int, state: AircraftState) -> Setpoint | None:
        nonlocal sent
        if elapsed_s % TRACK_PERIOD_S or elapsed_s > DURATION_S - TRACK_PERIOD_S / 2.0:
            return None
        target = tracking_setpoint(start, path, float(elapsed_s), state, final)
        moved = moved_targets(sent, target)
        if not moved:
            return None
        if "heading_deg" in moved:
            moved += ("max_centripetal_m_s2",)
        sent = sent.replace(**{name: getattr(target, name) for name in moved})
        return sent

    return aircraft.fly(final, DURATION_S, renew=renew)


def fly_episode(planner: Planner, max_steps: int = DEFAULT_MAX_STEPS, aircraft: Aircraft | None = None,
                sinks: Sequence[FlightSink] = (), keep_decisions: bool = False,
                traffic: PatternTraffic | None = None) -> Episode:
    """Fly ``planner.scenario`` in-process from its start state. Success is judged on the flown samples only;
    with ``config.c2 == 0`` the search ignores the rules but the flown trace is still judged by them. The sinks
    hear every decision, the traffic once a second and the start and end events (in-process flights have no
    telemetry or commands). ``traffic``: other aircraft flying the pattern, reported to the planner every second
    (as ADS-B would: where each is, its velocity) and predicted by it (``core.traffic.TrafficForecast``)."""
    if max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {max_steps}")
    scenario = planner.scenario
    runway = airfield.runway_used(scenario)  # the traffic flies the circuit of the runway in use
    start = airfield.start_state(scenario.start)
    if aircraft is not None:
        start = aircraft.reset(AircraftState.from_vector(start)).vector()
    history = FlownHistory(start)
    for sink in sinks:
        sink.on_event(EventRecord(0.0, EVENT_START, f"flying {scenario}", {"scenario": str(scenario)}))
    decisions: list[DecisionRecord] = []
    seen = TrafficHistory()
    heard = 0  # seconds of the flight whose traffic the planner has heard

    def hear() -> TrafficForecast | None:
        nonlocal heard
        if traffic is None:
            return None
        while heard < len(history):
            aircraft = traffic.states(float(heard))
            seen.add(aircraft)
            for sink in sinks:
                sink.on_traffic(float(heard), aircraft)
            heard += 1
        return seen.forecast(history.duration_s, runway=runway)

    steps = 0
    for _ in range(max_steps):
        known = hear()
        decision = planner.decide(history.samples, traffic=known, steps_left=max_steps - steps)
        here = history.samples[-1]
        record = planner.record(decision, history.duration_s, here, history.samples, known)
        if aircraft is None:
            flown = planner.library.rollout_one(here, decision.action)
        else:
            flown = fly_tracked(aircraft, planner.library, decision.action)
        steps += 1
        if keep_decisions:
            decisions.append(record)
        for sink in sinks:
            sink.on_decision(record)
        if history.extend(flown):
            break
    episode = episode_of(scenario, history, steps, planner.rules, decisions, traffic=hear())
    for sink in sinks:
        sink.on_event(EventRecord(history.duration_s, EVENT_END, f"flight ended: {episode.result}",
                                  {"result": episode.result, "event": episode.event, "steps": steps}))
    return episode
