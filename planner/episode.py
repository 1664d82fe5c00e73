"""In-process flights: decide, fly the primitive with the kinematic model, judge the goal on what was flown.

This is the loop the evaluation runs in parallel; the MAVLink loop in ``app`` makes the same decisions against
a simulator in another process.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from planner.policy import Policy, ValueFunction
from planner.primitives import PrimitiveLibrary
from planner.rules import ScenarioRules
from planner.search import Search, SearchConfig, SearchResult

Array = NDArray[np.float64]

#: Episode results (the ``result`` field of ``fly --json``).
RESULT_GOAL: Final = "goal"
RESULT_WRONG_GOAL: Final = "wrong_goal"
RESULT_TIMEOUT: Final = "timeout"
RESULT_OUT_OF_BOUNDS: Final = "out_of_bounds"
RESULT_GROUND: Final = "ground"
RESULT_LINK_LOST: Final = "link_lost"
DEFAULT_MAX_STEPS: Final = 30


def result_of_event(code: int, wanted: int) -> str:
    """Episode result for an event code met on the flown trajectory."""
    if code == wanted:
        return RESULT_GOAL
    if code == airfield.EVENT_GROUND:
        return RESULT_GROUND
    if code == airfield.EVENT_OUT_OF_BOUNDS:
        return RESULT_OUT_OF_BOUNDS
    return RESULT_WRONG_GOAL


@dataclass(frozen=True)
class Decision:
    """One step of an episode: the search's result and what was flown afterwards (T, 6)."""

    step: int
    result: SearchResult
    flown: Array


@dataclass
class Episode:
    """A finished flight. ``trace`` (T, 6) is the flown 1 Hz trajectory, starting with the start state."""

    scenario: airfield.Scenario
    result: str
    steps: int
    trace: Array
    event: str
    robustness: dict[str, float] = field(default_factory=dict)
    decisions: list[Decision] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return self.result == RESULT_GOAL

    @property
    def combined_robustness(self) -> float:
        return combined_robustness(self.robustness)

    @property
    def satisfied(self) -> bool:
        return satisfied(self.robustness)

    @property
    def sim_time_s(self) -> float:
        return float(max(self.trace.shape[0] - 1, 0))


def combined_robustness(by_rule: dict[str, float]) -> float:
    """Robustness of the conjunction of the rules (the minimum), nan when no rule applies."""
    return min(by_rule.values()) if by_rule else math.nan


def satisfied(by_rule: dict[str, float]) -> bool:
    """Whether every rule holds (robustness > 0); False when no rule applies."""
    return bool(by_rule) and combined_robustness(by_rule) > 0


def judge(scenario_rules: ScenarioRules, trace: Array) -> dict[str, float]:
    """Robustness of the flown trace (T, 6) under each rule of the scenario, by rule name (metres)."""
    if trace.shape[0] < 1:
        return {}
    return {r.name: float(r.robustness(trace)) for r in scenario_rules.rules}


def fly_episode(
    scenario: airfield.Scenario,
    policy: Policy,
    value: ValueFunction,
    library: PrimitiveLibrary,
    rules: ScenarioRules,
    config: SearchConfig,
    seed: int,
    max_steps: int = DEFAULT_MAX_STEPS,
    keep_decisions: bool = False,
    fly: Callable[[Array, int, np.random.Generator], Array] | None = None,
    on_decision: Callable[[Decision], None] | None = None,
) -> Episode:
    """Fly one episode in-process. ``fly(state, action, rng) -> (T, 6)`` flies a primitive (default: exactly the
    kinematic primitive, so the only randomness is the action sampling); success is judged on the flown samples
    only. With ``config.c2 == 0`` the search ignores the rules but the flown trace is still judged by them."""
    if max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {max_steps}")
    rng = np.random.default_rng(seed)
    search = Search(scenario, policy, value, library, rules.rules, config)
    trace = airfield.start_state(scenario.start)[None, :]
    decisions: list[Decision] = []
    result, event = RESULT_TIMEOUT, "none"
    steps = 0
    for step in range(max_steps):
        res = search.run(trace, seed=int(rng.integers(2**63)))
        flown = (fly(trace[-1], res.action, rng) if fly is not None
                 else library.rollout_one(trace[-1], res.action))
        code, idx = airfield.first_event(flown)
        steps = step + 1
        if int(code) != airfield.EVENT_NONE:
            flown = flown[: int(idx) + 1]
        trace = np.concatenate([trace, flown], axis=0)
        d = Decision(step, res, flown)
        if keep_decisions:
            decisions.append(d)
        if on_decision is not None:
            on_decision(d)
        if int(code) != airfield.EVENT_NONE:
            result = result_of_event(int(code), scenario.goal_index)
            event = airfield.event_name(int(code))
            break
    return Episode(scenario, result, steps, trace, event, judge(rules, trace), decisions)
