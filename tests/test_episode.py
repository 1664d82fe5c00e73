"""In-process episodes: success judged on what was flown, trimmed at the event, rules judged on the trace."""

from __future__ import annotations

import numpy as np

from core import airfield
from planner.episode import RESULT_GOAL, RESULT_TIMEOUT, RESULT_WRONG_GOAL, fly_episode, result_of_event
from planner.policy import HeuristicPolicy, ProgressValue
from planner.primitives import build_library
from planner.rules import load_rules
from planner.search import SearchConfig

LIB = build_library()


def _run(scenario: str, fly=None, max_steps: int = 30, sims: int = 60):  # type: ignore[no-untyped-def]
    sc = airfield.Scenario.parse(scenario)
    rules = load_rules().compile_scenario(sc)
    return fly_episode(sc, HeuristicPolicy(LIB), ProgressValue(), LIB, rules, SearchConfig(simulations=sims),
                       seed=0, max_steps=max_steps, fly=fly, keep_decisions=True)


def test_success_is_judged_on_the_flown_trajectory_not_on_the_plan() -> None:
    """The aircraft ignores the planner and flies straight ahead: a landing from the west cannot succeed, and
    the result is what the straight flight met (leaving the area on the far side)."""
    straight = LIB.index("90kt/0fpm/S0")
    ep = _run("W->R26", fly=lambda state, action, rng: LIB.rollout_one(state, straight))
    assert ep.result == RESULT_WRONG_GOAL and ep.event == "E"
    code, idx = airfield.first_event(ep.trace)
    assert int(idx) == ep.trace.shape[0] - 1  # trimmed at the first event sample
    assert all(d.result.simulations == 60 for d in ep.decisions)


def test_timeout_and_trace_bookkeeping() -> None:
    ep = _run("SW->R26", max_steps=2)
    assert ep.result == RESULT_TIMEOUT and ep.steps == 2
    assert ep.trace.shape == (41, 6) and ep.sim_time_s == 40.0
    np.testing.assert_array_equal(ep.trace[0], airfield.start_state("SW"))
    assert set(ep.robustness) == {"landing"} and ep.robustness["landing"] < 0 and not ep.satisfied


def test_a_landing_with_the_heuristic_reaches_the_runway_and_follows_the_pattern() -> None:
    ep = _run("SW->R26", sims=150)
    assert ep.result == RESULT_GOAL and ep.success
    assert ep.robustness["landing"] > 0


def test_result_of_event() -> None:
    wanted = airfield.GOAL_R26
    assert result_of_event(wanted, wanted) == "goal"
    assert result_of_event(airfield.GOAL_R08, wanted) == "wrong_goal"
    assert result_of_event(airfield.EVENT_GROUND, wanted) == "ground"
    assert result_of_event(airfield.EVENT_OUT_OF_BOUNDS, wanted) == "out_of_bounds"
