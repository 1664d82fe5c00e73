"""In-process episodes: success judged on what was flown, trimmed at the event, rules judged on the trace."""

from __future__ import annotations

import numpy as np

from core import airfield
from core.state import AircraftState, Setpoint
from planner.decision import Planner
from planner.episode import fly_episode
from planner.flight import RESULT_GOAL, RESULT_TIMEOUT, RESULT_WRONG_GOAL, FlownHistory, result_of_event
from planner.policy import HeuristicPolicy, ProgressValue
from planner.primitives import build_library
from planner.rules import load_rules
from planner.search import SearchConfig

LIB = build_library()


class _Straight:
    """An aircraft that ignores its setpoints and flies the 90 kt straight primitive."""

    def __init__(self) -> None:
        self._state: AircraftState | None = None

    def reset(self, start: AircraftState) -> AircraftState:
        self._state = start
        return start

    @property
    def state(self) -> AircraftState:
        assert self._state is not None
        return self._state

    def fly(self, setpoint: Setpoint, duration_s: int, renew: object = None) -> np.ndarray:
        flown = LIB.rollout_one(self.state.vector(), LIB.index("90kt/0fpm/S0"))[:duration_s]
        self._state = AircraftState.from_vector(flown[-1], self.state.time_s + duration_s)
        return flown


def _run(scenario: str, aircraft=None, max_steps: int = 30, sims: int = 60,  # type: ignore[no-untyped-def]
         lattice: bool = False):
    sc = airfield.Scenario.parse(scenario)
    rules = load_rules().compile_scenario(sc)
    lib = LIB.on_runway_lattice(sc) if lattice else LIB
    planner = Planner(sc, HeuristicPolicy(lib), ProgressValue(), lib, rules, SearchConfig(simulations=sims), seed=0)
    return fly_episode(planner, max_steps=max_steps, aircraft=aircraft, keep_decisions=True)


def test_success_is_judged_on_the_flown_trajectory_not_on_the_plan() -> None:
    """The aircraft ignores the planner and flies straight ahead: a landing from the west cannot succeed, and
    the result is what the straight flight met (leaving the area on the far side)."""
    ep = _run("W->R26", aircraft=_Straight())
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


def test_each_search_knows_the_primitives_the_flight_has_left() -> None:
    sc = airfield.Scenario.parse("SW->R26")
    planner = Planner(sc, HeuristicPolicy(LIB), ProgressValue(), LIB, load_rules().compile_scenario(sc),
                      SearchConfig(simulations=20), seed=0)
    told: list[int | None] = []
    search = planner.search.run

    def run(*args, steps_left=None, **kwargs):  # type: ignore[no-untyped-def]
        told.append(steps_left)
        return search(*args, steps_left=steps_left, **kwargs)

    planner.search.run = run  # type: ignore[method-assign]
    ep = fly_episode(planner, max_steps=4)
    assert ep.result == RESULT_TIMEOUT and told == [4, 3, 2, 1]


def test_a_landing_with_the_heuristic_reaches_the_runway_and_follows_the_pattern() -> None:
    # on the runway's lattice, as fly flies by default: the paper's relative turns end every final 18 degrees off
    # the runway from this start, which the pattern rule's final (within 12 degrees) refuses. With fly's 45
    # decisions: given only 30, this landing (decision 24) falls within the last mend_steps primitives, where a
    # violated landing is worth the goal too, and the search takes one 3.5 m outside the rule
    ep = _run("SW->R26", sims=150, lattice=True, max_steps=45)
    assert ep.result == RESULT_GOAL and ep.success
    assert ep.robustness["landing"] > 0


def test_result_of_event() -> None:
    wanted = airfield.GOAL_R26
    assert result_of_event(wanted, wanted) == "goal"
    assert result_of_event(airfield.GOAL_R08, wanted) == "wrong_goal"
    assert result_of_event(airfield.EVENT_GROUND, wanted) == "ground"
    assert result_of_event(airfield.EVENT_OUT_OF_BOUNDS, wanted) == "out_of_bounds"


def test_flown_history_resamples_telemetry_to_1_hz_and_stops_at_the_first_event() -> None:
    """Telemetry at 10 Hz with a gap: each whole second gets the first sample at or after it (a gap repeats it);
    the history ends with the first sample after the start that meets an event, and takes nothing after."""
    start = airfield.start_state("SW")
    h = FlownHistory(start, t0_s=100.0)
    for k in range(1, 26):  # 100.1 .. 102.5 s
        assert not h.add(100.0 + 0.1 * k, start + [k, 0, 0, 0, 0, 0])
    assert len(h) == 3  # t0, 101.0 (sample k=10), 102.0 (k=20)
    np.testing.assert_array_equal(h.samples[:, 0], [start[0], start[0] + 10, start[0] + 20])
    assert not h.add(105.0, start + [50, 0, 0, 0, 0, 0])  # 103, 104 and 105 s all get it
    assert len(h) == 6 and h.samples[3, 0] == h.samples[5, 0] == start[0] + 50
    np.testing.assert_array_equal(h.upto(103.5), h.samples[:4])
    below = start.copy()
    below[2] = airfield.FIELD_ELEVATION_M - 1.0
    assert h.add(106.0, below) and h.ended and h.event == airfield.EVENT_GROUND
    assert h.add(107.0, start) and len(h) == 7  # still ended: nothing is taken after the event
    # the same rule for primitives flown in-process: extend stops at the event
    h2 = FlownHistory(start)
    flown = np.repeat(start[None, :], 5, axis=0)
    flown[3, 2] = airfield.FIELD_ELEVATION_M
    assert h2.extend(flown) and len(h2) == 1 + 4 and h2.event == airfield.EVENT_GROUND
    # the start itself is never an event
    assert not FlownHistory(below).ended
