"""What a flight is made of, however it is flown (in-process or over MAVLink).

- ``FlownHistory``: the flown 1 Hz trace and the first event met on it, built from telemetry at any rate or from
  flown primitives; success is judged on it, never on what the tree saw.
- The results of a flight (``RESULT_*``, ``result_of_event``) and the finished flight (``Episode``).
- ``FlightSink``: how a flight reports what happens, as plain records (``DecisionRecord``, ``CommandRecord``,
  ``EventRecord``, and ``core.state.Telemetry`` for every telemetry sample); the flight recorder
  (``logs.sink.RecorderSink``) and the ground station (``app.gcs.GroundStation``) implement it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core import airfield
from core.kinematic import STATE_DIM
from core.state import Telemetry
from core.traffic import TrafficForecast, TrafficState
from planner.rules import ScenarioRules
from planner.search import SearchResult

Array = NDArray[np.float64]

#: Flight results (the ``result`` field of ``fly --json``).
RESULT_GOAL: Final = "goal"
RESULT_WRONG_GOAL: Final = "wrong_goal"
RESULT_TIMEOUT: Final = "timeout"
RESULT_OUT_OF_BOUNDS: Final = "out_of_bounds"
RESULT_GROUND: Final = "ground"
RESULT_LINK_LOST: Final = "link_lost"
#: Someone else (a ground station) switched the vehicle out of GUIDED.
RESULT_TAKEN_OVER: Final = "taken_over"
#: The planner failed (an exception in the search): the aircraft was left holding its heading, altitude, speed.
RESULT_PLANNER_ERROR: Final = "planner_error"
#: The vehicle refused a setpoint command (DENIED, FAILED, ...) or never acknowledged it, twice in a row.
RESULT_COMMAND_FAILED: Final = "command_failed"
#: The landing goal was reached and the autopilot's own landing took the aircraft to touchdown (``fly``).
RESULT_LANDED: Final = "landed"
#: Getting to the start (take-off, repositioning) failed: the scenario was never flown (``fly``).
RESULT_PHASE_FAILED: Final = "phase_failed"
RESULTS: Final = (RESULT_GOAL, RESULT_WRONG_GOAL, RESULT_TIMEOUT, RESULT_OUT_OF_BOUNDS, RESULT_GROUND,
                  RESULT_LINK_LOST, RESULT_TAKEN_OVER, RESULT_PLANNER_ERROR, RESULT_COMMAND_FAILED, RESULT_LANDED,
                  RESULT_PHASE_FAILED)
#: Decisions before an episode times out: 15 minutes of flight, a pattern from an outer start and one go-around.
DEFAULT_MAX_STEPS: Final = 45

#: Flight event kinds (``EventRecord.kind``, the /flight/event topic).
EVENT_START: Final = "start"
EVENT_GOAL: Final = "goal"
EVENT_END: Final = "end"
EVENT_LINK_LOST: Final = "link_lost"
EVENT_MODE_CHANGE: Final = "mode_change"
EVENT_ERROR: Final = "error"
#: A search cut short at the primitive boundary (the decision is what it had found by then).
EVENT_DEADLINE: Final = "deadline"
#: A setpoint command refused or unacknowledged (``detail``: command, result, attempt, parameters).
EVENT_COMMAND_FAILED: Final = "command_failed"
#: A phase around the planner's flight (``app.phases``; ``detail.phase``: takeoff, reposition, landing, ...).
EVENT_PHASE: Final = "phase"
#: The runway in use chosen from the wind (``detail``: runway, headwind_kt, crosswind_kt, reason).
EVENT_RUNWAY: Final = "runway"
EVENT_KINDS: Final = (EVENT_START, EVENT_GOAL, EVENT_END, EVENT_LINK_LOST, EVENT_MODE_CHANGE, EVENT_ERROR,
                      EVENT_DEADLINE, EVENT_COMMAND_FAILED, EVENT_PHASE, EVENT_RUNWAY)


def result_of_event(code: int, wanted: int) -> str:
    """Flight result for an event code met on the flown trajectory."""
    if code == wanted:
        return RESULT_GOAL
    if code == airfield.EVENT_GROUND:
        return RESULT_GROUND
    if code == airfield.EVENT_OUT_OF_BOUNDS:
        return RESULT_OUT_OF_BOUNDS
    return RESULT_WRONG_GOAL


class FlownHistory:
    """The flown 1 Hz history of one flight, (T, 6) states in the ``core.kinematic`` layout, and its first event.

    Sample k is the state at ``t0_s + k`` seconds, sample 0 the start. ``add(t_s, state)`` takes telemetry at any
    rate: each whole second that telemetry reaches gets the first sample at or after it (a gap in telemetry
    repeats that sample). ``extend(samples)`` appends samples that already continue the history at 1 Hz (a
    primitive flown in-process). Both stop at the first sample after the start that meets an event
    (``core.airfield.classify``): the history ends with that sample, ``event`` is its code and ``ended`` is True.
    """

    def __init__(self, start: ArrayLike, t0_s: float = 0.0) -> None:
        first = np.array(start, dtype=float).reshape(-1)
        if first.shape != (STATE_DIM,):
            raise ValueError(f"the start must be a state ({STATE_DIM},), got shape {np.shape(start)}")
        self.t0_s = float(t0_s)
        self._rows: list[Array] = [first]
        self._array: Array | None = None
        self.event = airfield.EVENT_NONE

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def samples(self) -> Array:
        """(T, 6) the history so far (a read-only array)."""
        if self._array is None or self._array.shape[0] != len(self._rows):
            self._array = np.array(self._rows)
            self._array.setflags(write=False)
        return self._array

    @property
    def ended(self) -> bool:
        """Whether an event ended the flight (nothing more is taken in)."""
        return self.event != airfield.EVENT_NONE

    @property
    def duration_s(self) -> float:
        """Seconds from the start to the last sample."""
        return float(len(self._rows) - 1)

    def add(self, t_s: float, state: ArrayLike) -> bool:
        """Take a telemetry sample at simulation time ``t_s``; returns ``ended``."""
        vec: Array | None = None
        while not self.ended and t_s >= self.t0_s + len(self._rows) - 1e-9:
            if vec is None:
                vec = np.array(state, dtype=float).reshape(STATE_DIM)
            self._rows.append(vec)
            code = int(airfield.classify(vec))
            if code != airfield.EVENT_NONE:
                self.event = code
        return self.ended

    def extend(self, samples: ArrayLike) -> bool:
        """Append (n, 6) samples at the next n whole seconds, up to the first one with an event; returns
        ``ended``."""
        s = np.asarray(samples, dtype=float)
        if self.ended or s.shape[0] == 0:
            return self.ended
        code, idx = airfield.first_event(s)
        if int(code) != airfield.EVENT_NONE:
            s = s[: int(idx) + 1]
            self.event = int(code)
        self._rows.extend(np.array(row) for row in s)
        return self.ended

    def upto(self, t_s: float) -> Array:
        """The samples at or before simulation time ``t_s`` (at least the start)."""
        n = int(math.floor(t_s - self.t0_s + 1e-9)) + 1
        return self.samples[: max(1, min(n, len(self._rows)))]


def judge(scenario_rules: ScenarioRules, trace: Array, traffic: TrafficForecast | None = None) -> dict[str, float]:
    """Robustness of the flown trace (T, 6) under each rule of the scenario, by rule name (metres); ``traffic``:
    the other aircraft on the trace's clock, for the rules that read a separation signal."""
    if trace.shape[0] < 1:
        return {}
    past = None
    if traffic is not None and any(r.reads_traffic for r in scenario_rules.rules):
        past = traffic.positions(np.arange(trace.shape[0]), False)
    return {r.name: float(r.robustness(trace, past if r.reads_traffic else None)) for r in scenario_rules.rules}


def combined_robustness(by_rule: Mapping[str, float]) -> float:
    """Robustness of the conjunction of the rules (the minimum), nan when no rule applies."""
    return min(by_rule.values()) if by_rule else math.nan


def satisfied(by_rule: Mapping[str, float]) -> bool:
    """Whether every rule holds (robustness > 0); False when no rule applies."""
    return bool(by_rule) and combined_robustness(by_rule) > 0


# --- records ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecisionRecord:
    """One decision as flown: ``step`` (from 0), ``sim_time_s`` its primitive's boundary, the search's ``result``,
    the ``primitive``'s name, ``start`` (6,) the state it is flown from and ``predicted`` (T, 6) its predicted
    samples from there, ``flown_robustness`` rule -> robustness of the trace flown up to the boundary, and
    ``children_robustness`` rule -> (A,) robustness of each root child's trace as the search saw it."""

    step: int
    sim_time_s: float
    result: SearchResult
    primitive: str
    start: Array
    predicted: Array
    flown_robustness: dict[str, float]
    children_robustness: dict[str, Array]


@dataclass(frozen=True)
class CommandRecord:
    """One command sent to the vehicle: ``command`` its name, ``params`` (SI, units in the keys), ``result`` the
    ack's name (None when no ack came) and ``latency_s`` (None without an ack); times of sending."""

    sim_time_s: float
    wall_time_s: float
    command: str
    params: Mapping[str, Any]
    result: str | None
    latency_s: float | None


@dataclass(frozen=True)
class EventRecord:
    """Something that happened to the flight: ``kind`` (EVENT_KINDS), one plain sentence, and details."""

    sim_time_s: float
    kind: str
    message: str
    detail: Mapping[str, Any] = field(default_factory=dict)


class FlightSink(Protocol):
    """Whoever watches a flight: told of every telemetry sample, decision, command, traffic picture and event, in
    order."""

    def on_state(self, sample: Telemetry) -> None: ...

    def on_decision(self, record: DecisionRecord) -> None: ...

    def on_command(self, record: CommandRecord) -> None: ...

    def on_traffic(self, sim_time_s: float, aircraft: Sequence[TrafficState]) -> None:
        """The other aircraft the vehicle reports (by ICAO address), once a second of simulation time while there
        are any, and once more (empty) when the last is no longer heard."""
        ...

    def on_event(self, record: EventRecord) -> None: ...


@dataclass
class Episode:
    """A finished flight. ``trace`` (T, 6) is the flown 1 Hz trajectory, starting with the start state and ending
    at the first event; ``message`` says why a flight stopped early (a take-over, a lost link)."""

    scenario: airfield.Scenario
    result: str
    steps: int
    trace: Array
    event: str
    robustness: dict[str, float] = field(default_factory=dict)
    decisions: list[DecisionRecord] = field(default_factory=list)
    message: str = ""
    #: (K, T, 3) the other aircraft along the trace (x, y, alt MSL; nan where not known), None without traffic.
    traffic: Array | None = None

    @property
    def success(self) -> bool:
        return self.result in (RESULT_GOAL, RESULT_LANDED)

    @property
    def combined_robustness(self) -> float:
        return combined_robustness(self.robustness)

    @property
    def satisfied(self) -> bool:
        return satisfied(self.robustness)

    @property
    def sim_time_s(self) -> float:
        return float(max(self.trace.shape[0] - 1, 0))


def episode_of(scenario: airfield.Scenario, history: FlownHistory, steps: int, rules: ScenarioRules,
               decisions: Sequence[DecisionRecord] = (), *, stopped: tuple[str, str] | None = None,
               traffic: TrafficForecast | None = None) -> Episode:
    """The finished flight: its result is the event that ended ``history`` (or a timeout), unless ``stopped``
    = (result, message) says it stopped for another reason first; the rules are judged on the flown trace (and
    ``traffic``, the other aircraft along it)."""
    trace = history.samples
    event = airfield.event_name(history.event)
    if history.ended:
        result, message = result_of_event(history.event, scenario.goal_index), ""
    elif stopped is not None:
        result, message = stopped
    else:
        result, message = RESULT_TIMEOUT, ""
    along = None if traffic is None else traffic.positions(np.arange(trace.shape[0]), False)[..., :3]
    return Episode(scenario, result, steps, np.array(trace), event, judge(rules, trace, traffic), list(decisions),
                   message, along)
