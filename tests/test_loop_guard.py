"""The closed loop's guards (app/loop.py): a search that would run past the boundary is cut there, and a planner
that fails leaves the aircraft holding with the flight ended cleanly. A real vehicle on loopback, in-process."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from conftest import VehicleStubBackend

from app.loop import DEADLINE_MARGIN_S, FlightLoop
from app.setup import build_setup
from core import airfield, kinematic
from core.state import AircraftState
from mav.link import TIMEOUT_RESULT, CommandResult, Link
from planner.decision import Decision, Planner
from planner.flight import (
    EVENT_COMMAND_FAILED,
    EVENT_DEADLINE,
    EVENT_END,
    EVENT_ERROR,
    RESULT_COMMAND_FAILED,
    RESULT_PLANNER_ERROR,
    RESULT_TAKEN_OVER,
    EventRecord,
)

SPEEDUP = 20.0


class _Events:
    """A sink that keeps the events and the commands."""

    def __init__(self) -> None:
        self.events: list[EventRecord] = []
        self.commands: list[Any] = []

    def on_state(self, sample: Any) -> None:
        pass

    def on_decision(self, record: Any) -> None:
        pass

    def on_command(self, record: Any) -> None:
        self.commands.append(record)

    def on_traffic(self, sim_time_s: float, aircraft: Any) -> None:
        pass

    def on_event(self, record: EventRecord) -> None:
        self.events.append(record)


class _Planner:
    """A real planner whose searches are slow (``batch_s`` of wall time per batch) or fail at decision ``fail_at``."""

    def __init__(self, inner: Planner, batch_s: float = 0.0, fail_at: int | None = None,
                 before: Any = None) -> None:
        self._inner = inner
        self.batch_s = batch_s
        self.fail_at = fail_at
        self.before = before  # called with the decision's step before its search
        self.simulations: list[int] = []
        self.steps_left: list[int | None] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def decide(self, flown: np.ndarray, in_flight: Any = None, stop: Any = None, traffic: Any = None,
               steps_left: int | None = None) -> Decision:
        if self.fail_at is not None and self._inner.steps == self.fail_at:
            raise RuntimeError("the prior's weights are NaN")
        if self.before is not None:
            self.before(self._inner.steps)

        def slow_stop() -> bool:
            time.sleep(self.batch_s)
            return bool(stop is not None and stop())

        decision = self._inner.decide(flown, in_flight, stop=slow_stop, traffic=traffic, steps_left=steps_left)
        self.steps_left.append(steps_left)
        self.simulations.append(decision.result.simulations)
        return decision


def _loop(vehicle_serve: Any, planner: _Planner, steps: int, **vehicle_kwargs: Any
          ) -> tuple[FlightLoop, _Events, Link, Any]:
    vehicle_kwargs.setdefault("speedup", SPEEDUP)
    vehicle = vehicle_serve("W", **vehicle_kwargs)
    link = Link.open(vehicle.urls[0], timeout_s=5.0)
    link.wait_heartbeat(timeout_s=5.0)
    events = _Events()
    return FlightLoop(link, planner, steps, [events]), events, link, vehicle  # type: ignore[arg-type]


def _planner(simulations: int) -> Planner:
    setup = build_setup(airfield.Scenario("W", "R26"), "heuristic", None, True, simulations=simulations)
    return setup.planner(0)


def test_a_search_that_would_overrun_the_boundary_is_cut_and_nothing_is_late(vehicle_serve: Any) -> None:
    # 600 simulations in batches of 8 at 40 ms a batch take 3 s of wall time; a primitive lasts 2 s at speed-up
    # 10. The search looks at its deadline between batches, so a batch must be shorter than the margin (0.5 s of
    # simulation = 50 ms of wall time here) for the cut to land before the boundary.
    planner = _Planner(_planner(600), batch_s=0.04)
    loop, events, link, _ = _loop(vehicle_serve, planner, 3, speedup=10.0)
    with link:
        outcome = loop.run()
    assert outcome.steps == 3 and outcome.late_boundaries == 0
    assert planner.simulations[0] == 600  # decision 0 is made before the flight starts: no boundary to meet
    assert planner.steps_left == [3, 2, 1]  # each search knows how many primitives the flight has left
    assert all(0 < n < 600 for n in planner.simulations[1:]), planner.simulations
    cut = [e for e in events.events if e.kind == EVENT_DEADLINE]
    assert [e.detail["step"] for e in cut] == [2, 3]
    assert [e.detail["simulations"] for e in cut] == planner.simulations[1:]
    # each cut search still left its decision in time: setpoints go out within the late margin of the boundary
    sent = sorted({c.sim_time_s for c in events.commands if "track_s" not in c.params})
    assert len(sent) == 3 and np.all(np.abs(np.diff(sent) - 20.0) < 0.5 + DEADLINE_MARGIN_S), sent


def test_a_failing_planner_leaves_the_aircraft_holding_and_ends_the_flight_cleanly(vehicle_serve: Any) -> None:
    planner = _Planner(_planner(20), fail_at=2)
    loop, events, link, vehicle = _loop(vehicle_serve, planner, 5)
    with link:
        outcome = loop.run()
        state = link.wait_state(timeout_s=5.0)
    assert outcome.result == RESULT_PLANNER_ERROR and outcome.steps == 2
    assert "RuntimeError: the prior's weights are NaN" in outcome.message
    (error,) = [e for e in events.events if e.kind == EVENT_ERROR]
    assert error.message == outcome.message
    assert events.events[-1].kind == EVENT_END and events.events[-1].detail["result"] == RESULT_PLANNER_ERROR
    hold = vehicle.setpoint  # what the vehicle now flies: the hold, from the state when the planner failed
    assert hold.heading_deg == pytest.approx(state.state.heading_deg, abs=2.0)
    assert hold.alt_m_msl == pytest.approx(state.state.alt_m_msl, abs=15.0)
    assert hold.airspeed_m_s == pytest.approx(state.state.airspeed_m_s, abs=1.0)
    boundary = [c for c in events.commands if "track_s" not in c.params]
    assert len(boundary) == 3 * 2 + 3  # two decisions' setpoints, then the hold
    assert boundary[-1].params["hold"] and all("hold" not in c.params for c in events.commands[:-3])


def test_a_refused_setpoint_is_sent_once_more_then_the_flight_ends_naming_the_command(vehicle_serve: Any) -> None:
    # ArduPilot's default SITL plane: AIRSPEED_MAX 30 m/s, below the Cessna library's 70 and 90 kt.
    planner = _Planner(_planner(20))
    loop, events, link, vehicle = _loop(vehicle_serve, planner, 5, params={"AIRSPEED_MAX": 30.0})
    with link:
        outcome = loop.run()
    assert outcome.result == RESULT_COMMAND_FAILED and outcome.steps == 0
    assert outcome.message.startswith("the vehicle answered FAILED to MAV_CMD_GUIDED_CHANGE_SPEED (airspeed_m_s ")
    assert outcome.message.endswith(") twice")
    refusals = [e for e in events.events if e.kind == EVENT_COMMAND_FAILED]
    assert [(e.detail["command"], e.detail["attempt"]) for e in refusals] == [
        ("MAV_CMD_GUIDED_CHANGE_SPEED", 1), ("MAV_CMD_GUIDED_CHANGE_SPEED", 2)]
    assert all(e.detail["airspeed_m_s"] > 30.0 for e in refusals)
    # the whole setpoint twice, then nothing; no search beyond the first decision
    assert [c.params["attempt"] for c in events.commands] == [1, 1, 1, 2, 2, 2]
    assert planner.simulations == [20]
    assert events.events[-1].kind == EVENT_END and events.events[-1].detail["result"] == RESULT_COMMAND_FAILED


def test_a_setpoint_refused_once_is_flown_after_its_second_sending(vehicle_serve: Any) -> None:
    planner = _Planner(_planner(20))
    loop, events, link, vehicle = _loop(vehicle_serve, planner, 2)
    real = link.send_setpoint
    calls: list[int] = []

    def refuse_the_first(sp: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        speed, altitude, heading = real(sp, *args, **kwargs)
        if len(calls) == 1:  # as if the first speed command was lost: no ack
            speed = CommandResult(speed.command, TIMEOUT_RESULT, 1.0)
        return speed, altitude, heading

    link.send_setpoint = refuse_the_first  # type: ignore[method-assign]
    with link:
        outcome = loop.run()
    assert outcome.steps == 2 and outcome.result != RESULT_COMMAND_FAILED
    assert len(calls) == 3  # decision 1 twice, decision 2 once
    (refusal,) = [e for e in events.events if e.kind == EVENT_COMMAND_FAILED]
    assert (refusal.detail["command"], refusal.detail["result"], refusal.detail["attempt"]) == (
        "MAV_CMD_GUIDED_CHANGE_SPEED", TIMEOUT_RESULT, 1)


class _Drifting(VehicleStubBackend):
    """The stub aircraft in a 3 m/s wind nobody told the planner about: it drifts off every predicted path."""

    def step(self, dt: float) -> AircraftState:
        super().step(dt)
        self._x[kinematic.Y] += 3.0 * dt
        self._state = self._make_state(0.0)
        return self._state


def test_a_refused_tracking_update_is_sent_once_more_then_the_flight_ends_naming_it(vehicle_serve: Any) -> None:
    # While a primitive flies its heading is renewed toward the predicted path every 2 s (here: against the
    # drift); a vehicle that refuses a renewal twice in a row ends the flight like a refused setpoint, from inside
    # the search for the next primitive.
    planner = _Planner(_planner(200), batch_s=0.02)
    loop, events, link, _ = _loop(vehicle_serve, planner, 4, speedup=10.0, backend=_Drifting())
    real = link.update_setpoint

    def refuse_headings(sp: Any, commands: Any, *args: Any, **kwargs: Any) -> Any:
        results = real(sp, commands, *args, **kwargs)
        return [CommandResult(r.command, "DENIED", r.latency_s) if r.command == "MAV_CMD_GUIDED_CHANGE_HEADING"
                else r for r in results]

    link.update_setpoint = refuse_headings  # type: ignore[method-assign]
    with link:
        outcome = loop.run()
    assert outcome.result == RESULT_COMMAND_FAILED and outcome.steps == 1, outcome.message
    assert outcome.message.startswith("the vehicle answered DENIED to MAV_CMD_GUIDED_CHANGE_HEADING (heading_deg ")
    refusals = [e for e in events.events if e.kind == EVENT_COMMAND_FAILED]
    assert [(e.detail["command"], e.detail["attempt"]) for e in refusals] == [
        ("MAV_CMD_GUIDED_CHANGE_HEADING", 1), ("MAV_CMD_GUIDED_CHANGE_HEADING", 2)]
    tracked = [c for c in events.commands if "track_s" in c.params]
    first = events.commands[0].params["primitive"]
    assert tracked and all(c.params["primitive"] == first and 0.0 < c.params["track_s"] < 20.0 for c in tracked)
    assert planner.simulations[1] < 200  # the search for the second primitive stopped at the refusal
    assert events.events[-1].kind == EVENT_END and events.events[-1].detail["result"] == RESULT_COMMAND_FAILED


def test_a_mode_change_during_a_search_ends_the_flight_as_taken_over_and_nothing_more_is_sent(
        vehicle_serve: Any) -> None:
    # A pilot (or a failsafe) puts the vehicle in LOITER while the planner searches for the second primitive: the
    # tracking of the first notices it at its next renewal, sends nothing (LOITER would refuse it) and the flight
    # ends taken_over, not command_failed.
    switched: list[float] = []
    loop_link: list[Link] = []

    def loiter(step: int) -> None:
        if step == 1:
            with Link.open(vehicle.urls[0], timeout_s=5.0) as pilot:
                pilot.wait_heartbeat(timeout_s=5.0)
                assert pilot.set_mode("LOITER").ok
            switched.append(loop_link[0].wait_state(timeout_s=5.0).sim_time_s)

    planner = _Planner(_planner(400), batch_s=0.02, before=loiter)
    loop, events, link, vehicle = _loop(vehicle_serve, planner, 4, speedup=10.0, backend=_Drifting())
    loop_link.append(link)
    with link:
        outcome = loop.run()
    assert outcome.result == RESULT_TAKEN_OVER and outcome.message == "the vehicle left GUIDED for LOITER"
    assert outcome.steps == 1 and switched
    # The telemetry carries the mode of the last HEARTBEAT (one a second), so a renewal may be refused before the
    # change shows: at most one, twice, answered FAILED as outside GUIDED, and then nothing more.
    refusals = [e for e in events.events if e.kind == EVENT_COMMAND_FAILED]
    assert len(refusals) <= 2 and all(e.detail["result"] == "FAILED" for e in refusals)
    assert len({e.detail["command"] for e in refusals}) <= 1
    refused = [c for c in events.commands if c.result != "ACCEPTED"]
    assert len(refused) == len(refusals)
    # The switch may come right after the boundary's setpoints, before the vehicle's HEARTBEAT has shown GUIDED:
    # then the first renewal (TRACK_PERIOD_S after them) is what finds the vehicle out of GUIDED. Whatever went
    # out after the switch is that renewal's refusals, and nothing after them.
    assert [c for c in events.commands if c.sim_time_s > switched[0]] == refused
    assert planner.simulations[1] < 400  # the search stopped on it
