"""The closed loop: telemetry in, decisions made while the current primitive flies, setpoints out.

One flight, step by step (all times are simulation time, from the vehicle's telemetry):

1. Keep the 1 Hz flown history from telemetry (the first sample at or after each whole second since the start)
   and judge the goal on it: the flight ends at the first flown sample that meets an event.
2. Primitive k starts at the nominal boundary b_k = b_0 + 20 k: its setpoints are sent as soon as telemetry
   reaches b_k, computed from the state at that moment (heading change relative to the actual heading).
3. Right after, the planner searches for primitive k + 1 from the *predicted* end of primitive k (the flown
   history plus the kinematic prediction of primitive k), while the vehicle flies, so that nothing waits at the
   next boundary.

Every receive has a timeout; a lost link (no telemetry for 3 s of wall time, or a closed connection) ends the
flight with result ``link_lost``. Everything is recorded when a recorder is given.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from app.link import CommandResult, Link, VehicleState
from app.setup import PlannerSetup
from core import airfield
from core.errors import LinkError
from core.kinematic import STATE_DIM
from core.state import AircraftState
from logs import topics
from planner.episode import RESULT_LINK_LOST, RESULT_TIMEOUT, Episode, judge, result_of_event
from planner.primitives import DURATION_S
from planner.search import Search, SearchResult
from sim.autopilot import primitive_setpoint

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Telemetry rate asked of the vehicle (simulation time), so that a boundary is seen within 0.1 s.
STREAM_RATE_HZ = 10.0
#: Result when someone else (a ground station) switched the vehicle out of GUIDED.
RESULT_TAKEN_OVER = "taken_over"
#: Wall-time limits.
HEARTBEAT_TIMEOUT_S = 10.0
MODE_TIMEOUT_S = 5.0
STATE_TIMEOUT_S = 5.0


class RecorderLike(Protocol):
    def state(self, message: Any) -> None: ...
    def decision(self, message: Any) -> None: ...
    def tree(self, message: Any) -> None: ...
    def robustness(self, message: Any) -> None: ...
    def command(self, message: Any) -> None: ...
    def event(self, message: Any) -> None: ...


class FlightObserver(Protocol):
    """Something that watches the flight (e.g. a ground-station link): told of every decision and event."""

    def on_decision(self, step: int, boundary_s: float, result: SearchResult, predicted: Array,
                    flown_robustness: dict[str, float]) -> None: ...

    def on_event(self, kind: str, message: str) -> None: ...


class _NoRecorder:
    def state(self, message: Any) -> None: ...
    def decision(self, message: Any) -> None: ...
    def tree(self, message: Any) -> None: ...
    def robustness(self, message: Any) -> None: ...
    def command(self, message: Any) -> None: ...
    def event(self, message: Any) -> None: ...


@dataclass
class FlightOutcome(Episode):
    """How a closed-loop flight ended: an episode (``trace`` (T, 6) is the flown 1 Hz history from telemetry)
    plus why the loop stopped (``message``) and how many boundaries were sent more than 0.5 s late."""

    message: str = ""
    late_boundaries: int = 0


def state_vector(s: VehicleState) -> Array:
    """The planner's state (6,) from telemetry: course over ground as CHI."""
    return np.array([s.x_m, s.y_m, s.alt_m_msl, float(airfield.bearing_deg_to_course(s.course_deg)),
                     s.airspeed_m_s, s.vs_m_s])


def aircraft_state(s: VehicleState) -> AircraftState:
    return AircraftState(
        time_s=s.sim_time_s, x_m=s.x_m, y_m=s.y_m, alt_m_msl=s.alt_m_msl,
        course_rad=float(airfield.bearing_deg_to_course(s.course_deg)),
        heading_rad=float(airfield.bearing_deg_to_course(s.heading_deg)),
        airspeed_m_s=s.airspeed_m_s, groundspeed_m_s=s.groundspeed_m_s, vs_m_s=s.vs_m_s,
        roll_rad=s.roll_rad, pitch_rad=s.pitch_rad)


def state_record(s: VehicleState) -> dict[str, Any]:
    return topics.state_message(
        sim_time_s=s.sim_time_s, x_m=s.x_m, y_m=s.y_m, alt_m_msl=s.alt_m_msl, lat_deg=s.lat_deg,
        lon_deg=s.lon_deg, heading_deg=s.heading_deg, course_deg=s.course_deg, airspeed_m_s=s.airspeed_m_s,
        groundspeed_m_s=s.groundspeed_m_s, vs_m_s=s.vs_m_s, roll_deg=math.degrees(s.roll_rad),
        pitch_deg=math.degrees(s.pitch_rad), mode=s.mode)


class FlightLoop:
    """Flies ``setup.scenario`` through ``link``; ``say`` prints one line per decision."""

    def __init__(self, link: Link, setup: PlannerSetup, seed: int, max_steps: int,
                 recorder: RecorderLike | None = None, say: Callable[[str], None] = lambda _m: None,
                 wall_clock: Callable[[], float] = time.time,
                 observers: Sequence[FlightObserver] = ()) -> None:
        self.link = link
        self.observers = list(observers)
        self._stop_reason = ""
        self._stop_lock = threading.Lock()
        self._guided_seen = False
        self.steps = 0
        self.late = 0
        self.setup = setup
        self.rec: RecorderLike = recorder or _NoRecorder()
        self.say = say
        self.max_steps = max_steps
        self.wall_clock = wall_clock
        self.rng = np.random.default_rng(seed)
        self.search = Search(setup.scenario, setup.policy, setup.value, setup.library, setup.rules.rules,
                             setup.config)
        self.samples: list[Array] = []
        self.t0 = 0.0
        self.latest: VehicleState | None = None
        self.event_code = airfield.EVENT_NONE

    def request_stop(self, reason: str) -> None:
        """Stop commanding (thread-safe): e.g. a ground station took control. The loop ends at once with
        result ``taken_over`` and sends nothing more."""
        with self._stop_lock:
            if not self._stop_reason:
                self._stop_reason = reason

    @property
    def stopped(self) -> bool:
        return bool(self._stop_reason)

    def _event(self, sim_time_s: float, kind: str, message: str, detail: dict[str, Any] | None = None) -> None:
        self.rec.event(topics.event_message(sim_time_s, kind, message, detail))
        for obs in self.observers:
            obs.on_event(kind, message)

    # -- telemetry ------------------------------------------------------------------------------------------
    def _ingest(self, states: list[VehicleState]) -> None:
        """Record every telemetry sample; keep the 1 Hz history; judge events on the flown samples."""
        for s in states:
            self.rec.state(state_record(s))
            self.latest = s
            if s.mode == "GUIDED":
                self._guided_seen = True
            elif self._guided_seen and not self.stopped:
                self.request_stop(f"the vehicle left GUIDED for {s.mode}")
            if self.event_code != airfield.EVENT_NONE:
                continue
            while s.sim_time_s >= self.t0 + len(self.samples) - 1e-9:
                vec = state_vector(s)
                self.samples.append(vec)
                code = int(airfield.classify(vec))
                if code != airfield.EVENT_NONE and len(self.samples) > 1:
                    self.event_code = code
                    break

    def _wait_until(self, sim_time_s: float) -> bool:
        """Ingest telemetry until it reaches ``sim_time_s``; False if an event ended the flight first."""
        while self.event_code == airfield.EVENT_NONE and not self.stopped:
            if self.latest is not None and self.latest.sim_time_s >= sim_time_s:
                return True
            after = self.latest.sim_time_s if self.latest is not None else -math.inf
            self.link.wait_state(min_sim_time_s=min(sim_time_s, after + 1e-6), timeout_s=STATE_TIMEOUT_S)
            self._ingest(self.link.drain_states())
        return False

    # -- commands -------------------------------------------------------------------------------------------
    def _send(self, action: int) -> tuple[float, tuple[CommandResult, ...]]:
        lib = self.setup.library
        assert self.latest is not None
        now = self.latest
        sp = primitive_setpoint(aircraft_state(now), float(lib.airspeed_m_s[action]), float(lib.vs_m_s[action]),
                                float(lib.heading_change_rad[action]), float(DURATION_S))
        wall = self.wall_clock()
        results = self.link.send_setpoint(sp.airspeed_m_s, sp.alt_m_msl, sp.climb_rate_m_s, sp.heading_deg,
                                          sp.max_centripetal_m_s2)
        params = [{"airspeed_m_s": sp.airspeed_m_s}, {"alt_m_msl": sp.alt_m_msl, "rate_m_s": sp.climb_rate_m_s},
                  {"heading_deg": sp.heading_deg, "max_centripetal_m_s2": sp.max_centripetal_m_s2}]
        for r, p in zip(results, params, strict=True):
            self.rec.command(topics.command_message(now.sim_time_s, wall, r.command, {**p, "primitive": action},
                                                    None if r.result == "TIMEOUT" else r.result,
                                                    None if r.result == "TIMEOUT" else r.latency_s))
        refused = [r for r in results if not r.ok]
        if refused:
            log.warning("setpoint not accepted: %s", ", ".join(f"{r.command} {r.result}" for r in refused))
        return now.sim_time_s, results

    # -- decisions ------------------------------------------------------------------------------------------
    def _plan(self, history: Array) -> SearchResult:
        return self.search.run(history, seed=int(self.rng.integers(2**63)), stop=lambda: self.stopped)

    def _record_decision(self, step: int, boundary_s: float, res: SearchResult, start: Array,
                         predicted: Array, flown: Array) -> dict[str, float]:
        lib = self.setup.library
        self.rec.tree(topics.tree_message(step, boundary_s, res.snapshot()))
        kids = lib.rollout(start)
        children: dict[str, Array] = {}
        for rule in self.setup.rules.rules:
            children[rule.name] = rule.children(rule.summarize(flown), kids) if flown.shape[0] else \
                np.full(lib.n_actions, np.nan)
        flown_rho = judge(self.setup.rules, flown) if flown.shape[0] else {}
        self.rec.robustness(topics.robustness_message(step, boundary_s, flown_rho, children))
        self.rec.decision(topics.decision_message(step, boundary_s, res, lib.names[res.action], start, predicted))
        return flown_rho

    def _history(self, upto_s: float) -> Array:
        n = int(math.floor(upto_s - self.t0 + 1e-9)) + 1
        return np.array(self.samples[: max(1, min(n, len(self.samples)))])

    # -- the flight -----------------------------------------------------------------------------------------
    def _fly(self) -> None:
        """Fly until an event, a stop request or the last step; counts decisions in ``self.steps`` and
        boundaries sent more than 0.5 s late in ``self.late``."""
        sc = self.setup.scenario
        lib = self.setup.library
        link = self.link
        link.request_streams(STREAM_RATE_HZ)
        if self.stopped:  # a ground station took control before the flight began
            return
        res_mode = link.set_mode("GUIDED", timeout_s=MODE_TIMEOUT_S)
        if not res_mode.ok:
            raise LinkError(f"the vehicle refused GUIDED mode ({res_mode.result})")
        first = link.wait_state(timeout_s=STATE_TIMEOUT_S)
        link.drain_states()
        self.t0 = first.sim_time_s
        self._ingest([first])
        self._event(self.t0, topics.EVENT_START, f"flying {sc}",
                    {"scenario": str(sc), "start": sc.start, "goal": sc.goal})
        # Decision 0 is made on the spot; every later one while the previous primitive flies.
        res = self._plan(np.array(self.samples))
        # The vehicle flew on while decision 0 was planned: take in that telemetry, so that boundary 0 and
        # the setpoint's stamp are the moment it is really sent (not the first sample's time).
        self._ingest(link.drain_states())
        boundary0 = self.latest.sim_time_s if self.latest is not None else self.t0
        for step in range(self.max_steps):
            boundary = boundary0 + DURATION_S * step
            if (step > 0 and not self._wait_until(boundary)) or self.stopped:
                return
            sent_at, _ = self._send(res.action)
            if sent_at - boundary > 0.5:
                self.late += 1
            self.steps = step + 1
            assert self.latest is not None
            start = state_vector(self.latest)
            predicted = lib.rollout_one(start, res.action)
            flown = self._history(sent_at)
            flown_rho = self._record_decision(step, boundary, res, start, predicted, flown)
            for obs in self.observers:
                obs.on_decision(step, boundary, res, predicted, flown_rho)
            self.say(f"  step {step + 1:2d}  t={boundary - self.t0:6.0f} s  {lib.names[res.action]:<18} "
                     f"visits {int(res.visits[res.action]):4d}/{res.simulations}  {res.elapsed_s * 1000:6.0f} ms  "
                     f"child robustness {res.rho[res.action]:8.1f} m")
            if step + 1 < self.max_steps:
                res = self._plan(np.concatenate([flown, predicted], axis=0))
        self._wait_until(boundary0 + DURATION_S * self.max_steps)

    def run(self) -> FlightOutcome:
        sc = self.setup.scenario
        try:
            self._fly()
            message = ""
            if self.event_code != airfield.EVENT_NONE:
                result = result_of_event(self.event_code, sc.goal_index)
                event = airfield.event_name(self.event_code)
            elif self.stopped:
                result, event, message = RESULT_TAKEN_OVER, "none", self._stop_reason
                self.say(f"  planner stopped: {self._stop_reason}")
                t_now = self.latest.sim_time_s if self.latest is not None else 0.0
                self._event(t_now, topics.EVENT_MODE_CHANGE, self._stop_reason)
            else:
                result, event = RESULT_TIMEOUT, "none"
        except LinkError as exc:
            result, event, message = RESULT_LINK_LOST, "none", str(exc)
        trace = np.array(self.samples) if self.samples else np.zeros((0, STATE_DIM))
        if self.event_code != airfield.EVENT_NONE and trace.shape[0]:
            code, idx = airfield.first_event(trace[1:])
            if int(idx) >= 0:
                trace = trace[: int(idx) + 2]
        outcome = FlightOutcome(scenario=sc, result=result, steps=self.steps, trace=trace, event=event,
                                robustness=judge(self.setup.rules, trace) if trace.size else {},
                                message=message, late_boundaries=self.late)
        t_end = self.latest.sim_time_s if self.latest is not None else 0.0
        if result == "goal":
            self._event(t_end, topics.EVENT_GOAL, f"reached {sc.goal}")
        if result == RESULT_LINK_LOST:
            self._event(t_end, topics.EVENT_LINK_LOST, message)
        self._event(t_end, topics.EVENT_END, f"flight ended: {result}", {
            "result": result, "event": event, "steps": self.steps, "robustness": outcome.robustness,
            "satisfied": outcome.satisfied, "late_boundaries": self.late})
        return outcome
