"""In-process flights: decide (``planner.decision``), fly the primitive, judge the goal on what was flown.

This is the loop evaluation runs in parallel; the MAVLink loop (``app.loop``) makes the same decisions against a
simulator in another process. Flying is injected (``Flyer``): by default the aircraft flies exactly the predicted
kinematic primitive.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from planner.decision import Decision, Planner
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

Array = NDArray[np.float64]

#: Flies one primitive in-process: ``fly(start (6,), decision) -> (T, 6)`` the samples at t = 1 .. T s.
Flyer = Callable[[Array, Decision], Array]


def fly_episode(planner: Planner, max_steps: int = DEFAULT_MAX_STEPS, fly: Flyer | None = None,
                sinks: Sequence[FlightSink] = (), keep_decisions: bool = False) -> Episode:
    """Fly ``planner.scenario`` in-process from its start state. Success is judged on the flown samples only;
    with ``config.c2 == 0`` the search ignores the rules but the flown trace is still judged by them. The sinks
    hear every decision and the start and end events (in-process flights have no telemetry or commands)."""
    if max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {max_steps}")
    scenario = planner.scenario
    history = FlownHistory(airfield.start_state(scenario.start))
    for sink in sinks:
        sink.on_event(EventRecord(0.0, EVENT_START, f"flying {scenario}", {"scenario": str(scenario)}))
    decisions: list[DecisionRecord] = []
    steps = 0
    for _ in range(max_steps):
        decision = planner.decide(history.samples)
        start = history.samples[-1]
        record = planner.record(decision, history.duration_s, start, history.samples)
        flown = fly(start, decision) if fly is not None else planner.library.rollout_one(start, decision.action)
        steps += 1
        if keep_decisions:
            decisions.append(record)
        for sink in sinks:
            sink.on_decision(record)
        if history.extend(flown):
            break
    episode = episode_of(scenario, history, steps, planner.rules, decisions)
    for sink in sinks:
        sink.on_event(EventRecord(history.duration_s, EVENT_END, f"flight ended: {episode.result}",
                                  {"result": episode.result, "event": episode.event, "steps": steps}))
    return episode
