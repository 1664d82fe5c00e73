"""The one decision path: from what has been flown (and what is being flown) to the next primitive.

``Planner.decide`` serves the in-process episode (``planner.episode``), evaluation (``app.evaluate``) and the
closed MAVLink loop (``app.loop``) alike. One decision, in order:

1. the planning history is the flown 1 Hz trace, followed by the predicted samples of the primitive in flight
   (in the closed loop, the next decision is made while the current primitive flies, from its predicted end);
2. ``planner.search.Search`` runs from the end of that history (prior from the policy, value from the value
   function, H from the rules) and picks the primitive;
3. the caller flies it: ``setpoint(state)`` is the GUIDED setpoint from the state where it really starts, and
   ``record(...)`` the decision as flown, for the flight's sinks (``planner.flight.FlightSink``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.state import AircraftState, Setpoint
from core.traffic import TrafficForecast
from planner.flight import DecisionRecord, judge
from planner.policy import Policy, ValueFunction
from planner.primitives import PrimitiveLibrary
from planner.rules import ScenarioRules
from planner.search import Search, SearchConfig, SearchResult

Array = NDArray[np.float64]


@dataclass(frozen=True)
class InFlight:
    """The primitive being flown while the next one is planned: ``action`` from state ``start`` (6,)."""

    start: Array
    action: int


@dataclass(frozen=True)
class Decision:
    """What one decision chose: ``step`` (from 0), the search's ``result`` (``action`` is its choice), the
    primitive's ``name``, and ``planned_from`` (6,) the state the search planned from."""

    step: int
    result: SearchResult
    name: str
    planned_from: Array

    @property
    def action(self) -> int:
        return self.result.action


class Planner:
    """Decides the primitives of one flight of ``scenario`` (a fresh tree each decision, as the paper).

    The search's seed of decision k is the k-th draw of a generator seeded with ``seed``, so a flight is
    reproducible for a seed and a simulation count.
    """

    def __init__(self, scenario: airfield.Scenario, policy: Policy, value: ValueFunction, library: PrimitiveLibrary,
                 rules: ScenarioRules, config: SearchConfig, seed: int) -> None:
        self.scenario = scenario
        self.library = library
        self.rules = rules
        self.config = config
        self.search = Search(scenario, policy, value, library, rules.rules, config)
        self._rng = np.random.default_rng(seed)
        self.steps = 0

    def decide(self, flown: Array, in_flight: InFlight | None = None, stop: Callable[[], bool] | None = None,
               traffic: TrafficForecast | None = None, steps_left: int | None = None) -> Decision:
        """The next primitive after ``flown`` (T, 6) 1 Hz samples and, when given, the primitive in flight.
        ``stop``, checked between batches, ends the search early (someone else took control); ``traffic``: the
        other aircraft on the flight's clock (sample k of ``flown`` at k s), for the separation rules;
        ``steps_left``: the primitives the flight may still fly, this one included (the search fails a path that
        ends the flight short of its goal; None: no limit)."""
        history = np.asarray(flown, dtype=float)
        if in_flight is not None:
            history = np.concatenate([history, self.library.rollout_one(in_flight.start, in_flight.action)])
        result = self.search.run(history, seed=int(self._rng.integers(2**63)), stop=stop, traffic=traffic,
                                 steps_left=steps_left)
        decision = Decision(self.steps, result, self.library.names[result.action], history[-1].copy())
        self.steps += 1
        return decision

    def setpoint(self, decision: Decision, state: AircraftState) -> Setpoint:
        """The GUIDED setpoint that flies ``decision``'s primitive from where the aircraft really is."""
        return self.library.setpoint(decision.action, state)

    def record(self, decision: Decision, sim_time_s: float, start: Array, flown: Array,
               traffic: TrafficForecast | None = None) -> DecisionRecord:
        """``decision`` as flown: its primitive from ``start`` (6,) at ``sim_time_s``, after ``flown`` (T, 6) (and
        ``traffic``, the other aircraft along it)."""
        predicted = self.library.rollout_one(start, decision.action)
        return DecisionRecord(decision.step, float(sim_time_s), decision.result, decision.name,
                              np.array(start, dtype=float), predicted, judge(self.rules, flown, traffic),
                              dict(decision.result.rho_by_rule))
