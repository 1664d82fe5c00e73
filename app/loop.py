"""The closed loop: telemetry in, decisions made while the current primitive flies, setpoints out.

One flight, step by step (all times are simulation time, from the vehicle's telemetry):

1. Keep the 1 Hz flown history from telemetry (``planner.flight.FlownHistory``) and judge the goal on it: the
   flight ends at the first flown sample that meets an event.
2. Primitive k starts at the nominal boundary b_k = b_0 + 20 k: its setpoints are sent as soon as telemetry
   reaches b_k, computed from the state at that moment (heading change relative to the actual heading). While it
   flies, its heading and altitude targets are renewed every TRACK_PERIOD_S toward the path the planner
   predicted for it (``planner.primitives.tracking_setpoint``), so that the vehicle ends where the next decision was
   planned from; an autopilot left with the end targets alone flies its own way there (ArduPlane's turned
   90-degree primitives at 60% of their rate).
3. Right after, the planner (``planner.decision.Planner``, the same decision path as in-process episodes)
   searches for primitive k + 1 from the *predicted* end of primitive k, while the vehicle flies, so that
   nothing waits at the next boundary.

The search for primitive k + 1 stops when the vehicle's clock comes within DEADLINE_MARGIN_S of boundary k + 1
(event ``deadline``: it flies what the search found by then), so a slow machine never sends a boundary late
because of planning. An exception in the planner sends a hold setpoint (the current heading, altitude and
airspeed) and ends the flight with result ``planner_error`` and the error recorded (event ``error``): the aircraft
is never left without a setpoint and the log is kept.

A setpoint command the vehicle refuses (DENIED, FAILED, ...) or does not acknowledge is sent once more (the whole
setpoint, or the renewed targets, at once); refused again, the flight ends with result ``command_failed`` and a
reason naming the command, its result and its parameters (event ``command_failed`` for each refusal). The first
decision's setpoint is checked like every other, before the search for the second begins, so a vehicle that
cannot fly the library stops the flight at its first boundary.

Every receive has a timeout; a lost link (no telemetry for 3 s of wall time, or a closed connection) ends the
flight with result ``link_lost``. Everything the flight does goes to its sinks (``planner.flight.FlightSink``:
the recorder, a ground station).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core import airfield
from core.errors import LinkError
from core.kinematic import STATE_DIM
from core.state import DEFAULT_CLIMB_RATE_M_S, AircraftState, Setpoint, Telemetry
from core.traffic import TrafficForecast, TrafficHistory
from mav.link import CommandResult, Link
from mav.plane import (
    ALTITUDE_COMMAND,
    ALTITUDE_RATE_AS_ALLOWED,
    HEADING_COMMAND,
    SETPOINT_COMMANDS,
    PlaneMode,
    tracking_altitude,
    with_altitude_lead,
)
from planner.decision import Decision, InFlight, Planner
from planner.flight import (
    EVENT_COMMAND_FAILED,
    EVENT_DEADLINE,
    EVENT_END,
    EVENT_ERROR,
    EVENT_GOAL,
    EVENT_LINK_LOST,
    EVENT_MODE_CHANGE,
    EVENT_START,
    RESULT_COMMAND_FAILED,
    RESULT_GOAL,
    RESULT_LINK_LOST,
    RESULT_PLANNER_ERROR,
    RESULT_TAKEN_OVER,
    CommandRecord,
    Episode,
    EventRecord,
    FlightSink,
    FlownHistory,
    episode_of,
)
from planner.primitives import DURATION_S, TRACK_PERIOD_S, moved_targets, path_at, tracking_setpoint

log = logging.getLogger(__name__)

GUIDED = PlaneMode.GUIDED.name
#: Telemetry rate asked of the vehicle (simulation time), so that a boundary is seen within 0.1 s.
STREAM_RATE_HZ = 10.0
#: Wall-time limits of the mode change and of one wait for telemetry.
MODE_TIMEOUT_S = 5.0
STATE_TIMEOUT_S = 5.0
#: A primitive whose setpoints leave more than this after its nominal boundary (simulation s) counts as late.
LATE_BOUNDARY_S = 0.5
#: The search for the next primitive stops this long (simulation s) before its boundary.
DEADLINE_MARGIN_S = 0.5
#: After a command refused twice, how long (simulation s and wall s, both) to watch the vehicle's mode before
#: calling it a refusal: a vehicle taken out of GUIDED refuses every setpoint, and its telemetry carries the mode
#: of its last HEARTBEAT (about one a second), so a pilot's mode change can reach us after the refusal it caused.
MODE_CONFIRM_S = 1.5


class PlannerFailed(Exception):
    """The planner raised (its search or its setpoint); the message names the error."""

    @classmethod
    def of(cls, exc: Exception) -> PlannerFailed:
        return cls(f"the planner failed: {type(exc).__name__}: {exc}")


class CommandFailed(Exception):
    """The vehicle refused (or never acknowledged) a setpoint command twice; the message names it."""


@dataclass
class FlightOutcome(Episode):
    """How a closed-loop flight ended: an episode (``trace`` (T, 6) is the flown 1 Hz history from telemetry)
    plus how many boundaries were sent more than LATE_BOUNDARY_S late."""

    late_boundaries: int = 0


def setpoint_params(sp: Setpoint, commands: Sequence[int] = SETPOINT_COMMANDS) -> list[dict[str, float]]:
    """What each of the setpoint commands (of ``commands``, in SETPOINT_COMMANDS order: speed, altitude, heading)
    carries on the wire, units in the keys."""
    params = [{"airspeed_m_s": sp.airspeed_m_s}, {"alt_m_msl": sp.alt_m_msl, "rate_m_s": ALTITUDE_RATE_AS_ALLOWED},
              {"heading_deg": sp.heading_deg, "max_centripetal_m_s2": sp.max_centripetal_m_s2}]
    return [p for c, p in zip(SETPOINT_COMMANDS, params, strict=True) if c in commands]


def refusal_reason(result: CommandResult, params: dict[str, float]) -> str:
    """One sentence on a refused setpoint command: which, how it was answered, with what it carried."""
    carried = ", ".join(f"{k} {v:.1f}" for k, v in params.items())
    answer = "did not acknowledge" if not result.acknowledged else f"answered {result.result} to"
    return f"the vehicle {answer} {result.command} ({carried}) twice"


@dataclass
class _Track:
    """The primitive in flight, tracked: sent at ``sent_at_s`` from ``start`` with setpoint ``final`` (no
    altitude lead), its predicted ``path`` (N, 6), its nominal end ``ends_s``; the targets sent last and when the
    next is due."""

    action: int
    start: AircraftState
    path: np.ndarray
    sent_at_s: float
    ends_s: float
    final: Setpoint
    sent: Setpoint
    due_s: float


class FlightLoop:
    """Flies ``planner.scenario`` through ``link``; ``say`` prints one line per decision."""

    def __init__(self, link: Link, planner: Planner, max_steps: int, sinks: Sequence[FlightSink] = (),
                 say: Callable[[str], None] = lambda _m: None, wall_clock: Callable[[], float] = time.time,
                 on_goal: Callable[[], tuple[str, str]] | None = None) -> None:
        """``on_goal``: called once the goal is reached, before the flight's end is recorded; returns the
        flight's (result, message) from then on (e.g. ``landed`` after the autopilot's landing)."""
        self.on_goal = on_goal
        self.link = link
        self.planner = planner
        self.max_steps = max_steps
        self.sinks = list(sinks)
        self.say = say
        self.wall_clock = wall_clock
        self._stop_reason = ""
        self._stop_lock = threading.Lock()
        self._guided_seen = False
        self.steps = 0
        self.late = 0
        self.history: FlownHistory | None = None
        self.latest: Telemetry | None = None
        #: Simulation time at which the traffic is next handed to the sinks, and whether the last picture had any.
        self._traffic_due_s = -math.inf
        self._traffic_seen = False
        #: The other aircraft's reports over the flight, for the separation rules (``core.traffic``).
        self.seen_traffic = TrafficHistory()
        #: The primitive in flight, tracked (``_track``), and what stopped a tracking update inside a search.
        self._tracking: _Track | None = None
        self._track_error: Exception | None = None

    def request_stop(self, reason: str) -> None:
        """Stop commanding (thread-safe): e.g. a ground station took control. The loop ends at once with
        result ``taken_over`` and sends nothing more."""
        with self._stop_lock:
            if not self._stop_reason:
                self._stop_reason = reason

    @property
    def stopped(self) -> bool:
        return bool(self._stop_reason)

    @property
    def ended(self) -> bool:
        return self.history is not None and self.history.ended

    def _event(self, kind: str, message: str, detail: dict[str, object] | None = None,
               at_s: float | None = None) -> None:
        t = at_s if at_s is not None else self.latest.sim_time_s if self.latest is not None else 0.0
        record = EventRecord(t, kind, message, detail or {})
        for sink in self.sinks:
            sink.on_event(record)

    # -- telemetry ------------------------------------------------------------------------------------------
    def _ingest(self, samples: list[Telemetry]) -> None:
        """Hand every telemetry sample to the sinks; keep the 1 Hz history; notice a vehicle leaving GUIDED."""
        for s in samples:
            for sink in self.sinks:
                sink.on_state(s)
            self.latest = s
            if s.mode == GUIDED:
                self._guided_seen = True
            elif self._guided_seen and not self.stopped:
                self._taken_out_of_guided(s.mode)
            if self.history is not None:
                self.history.add(s.sim_time_s, s.state.vector())
        if samples:
            self._traffic(samples[-1].sim_time_s)

    def _traffic(self, t: float) -> None:
        """Once a second of simulation time, the other aircraft the vehicle reports to the sinks (while there are
        any, and once more when the last is gone); a clock set back (a reboot) starts the seconds afresh."""
        if self._traffic_due_s - t > 1.0:
            self._traffic_due_s = -math.inf
        if t < self._traffic_due_s:
            return
        self._traffic_due_s = math.floor(t) + 1.0
        aircraft = self.link.traffic()
        if self.history is not None:
            self.seen_traffic.add(aircraft, clock_offset_s=self.history.t0_s)
        if aircraft or self._traffic_seen:
            for sink in self.sinks:
                sink.on_traffic(t, aircraft)
        self._traffic_seen = bool(aircraft)

    def _wait_until(self, sim_time_s: float) -> bool:
        """Ingest telemetry until it reaches ``sim_time_s``, renewing the tracked targets when due (``_track``);
        False if an event or a stop ended the flight first."""
        while not self.ended and not self.stopped:
            if self.latest is not None and self.latest.sim_time_s >= sim_time_s:
                return True
            self._track()
            after = self.latest.sim_time_s if self.latest is not None else -math.inf
            self.link.wait_state(min_sim_time_s=min(sim_time_s, after + 1e-6), timeout_s=STATE_TIMEOUT_S)
            self._ingest(self.link.drain_states())
        return False

    # -- commands -------------------------------------------------------------------------------------------
    def _send(self, decision: Decision, boundary: float) -> tuple[float, tuple[CommandResult, ...]]:
        """Send the decision's setpoint at nominal boundary ``boundary``; once more if a command was refused or
        not acknowledged; CommandFailed if it was again. From then on its primitive is tracked (``_track``)."""
        assert self.latest is not None
        now = self.latest
        self._tracking = None
        try:
            final = self.planner.setpoint(decision, now.state)
            path = self.planner.library.rollout_one(now.state.vector(), decision.action)
        except Exception as exc:
            raise PlannerFailed.of(exc) from exc
        sp = with_altitude_lead(final, now.state.alt_m_msl)
        results = self._command_twice(sp, {"primitive": decision.action}, SETPOINT_COMMANDS, now.sim_time_s)
        self._tracking = _Track(decision.action, now.state, path, now.sim_time_s, boundary + DURATION_S, final, sp,
                                now.sim_time_s + TRACK_PERIOD_S)
        return now.sim_time_s, results

    def _track(self) -> None:
        """Renew the heading and altitude targets of the primitive in flight when due (TRACK_PERIOD_S), toward
        its predicted path (``planner.primitives.tracking_setpoint``); refused twice, CommandFailed. A vehicle
        seen out of GUIDED (a pilot's or a failsafe's mode change, noticed here while a search runs) stops the
        flight instead, as ``_ingest`` does."""
        tr = self._tracking
        if tr is None or self.stopped or self.ended:
            return
        now = self.link.latest()
        if now is None or now.sim_time_s < tr.due_s:
            return
        if self._guided_seen and now.mode != GUIDED:
            self._taken_out_of_guided(now.mode)
            return
        if now.sim_time_s > tr.ends_s - TRACK_PERIOD_S / 2.0:
            self._tracking = None
            return
        elapsed = now.sim_time_s - tr.sent_at_s
        tr.due_s = now.sim_time_s + TRACK_PERIOD_S
        try:
            target = tracking_setpoint(tr.start.vector(), tr.path, elapsed, now.state, tr.final)
        except Exception as exc:
            raise PlannerFailed.of(exc) from exc
        next_alt = float(path_at(tr.start.vector(), tr.path, np.array([elapsed + TRACK_PERIOD_S]))[0, 2])
        sp = tracking_altitude(target, tr.start.alt_m_msl, tr.final.alt_m_msl, now.state.alt_m_msl, next_alt)
        moved = moved_targets(tr.sent, sp)
        if not moved:
            return
        commands = [c for c, name in ((ALTITUDE_COMMAND, "alt_m_msl"), (HEADING_COMMAND, "heading_deg"))
                    if name in moved]
        self._command_twice(sp, {"primitive": tr.action, "track_s": round(elapsed, 1)}, commands, now.sim_time_s)
        tr.sent = tr.sent.replace(**{name: getattr(sp, name) for name in moved})

    def _track_in_search(self) -> bool:
        """``_track`` from inside a search's stop check: never raises; True (stop the search) once it failed,
        the failure kept for ``_decide`` to raise."""
        if self._track_error is None:
            try:
                self._track()
            except Exception as exc:  # a refused or lost command, a dead link: the loop ends on it after the search
                self._track_error = exc
        return self._track_error is not None

    def _command_twice(self, sp: Setpoint, label: dict[str, object], commands: Sequence[int], at_s: float
                       ) -> tuple[CommandResult, ...]:
        """Send ``commands`` of ``sp`` at vehicle time ``at_s``; once more if one was refused or not acknowledged;
        CommandFailed if it was again."""
        for attempt in (1, 2):
            results = self._command(sp, {**label, "attempt": attempt}, commands, at_s)
            refused = [(r, p) for r, p in zip(results, setpoint_params(sp, commands), strict=True) if not r.ok]
            for r, params in refused:
                self._event(EVENT_COMMAND_FAILED, f"{r.command} {r.result} (attempt {attempt})",
                            {"command": r.command, "result": r.result, "attempt": attempt, **params}, at_s)
            if not refused or self.stopped:  # taken over: nothing more is sent, the flight ends as taken_over
                return results
        if self._left_guided():
            return results
        r, params = refused[0]
        raise CommandFailed(refusal_reason(r, params))

    def _left_guided(self) -> bool:
        """Whether the vehicle reports a mode other than GUIDED after MODE_CONFIRM_S (of vehicle time and of wall
        time) from now, time for a HEARTBEAT sent after the refusal: then the flight stops as taken over, as
        ``_ingest`` would stop it."""
        first = self.link.latest()
        if first is None:
            return False
        latest, wall_end = first, time.monotonic() + MODE_CONFIRM_S
        while latest.sim_time_s < first.sim_time_s + MODE_CONFIRM_S or time.monotonic() < wall_end:
            latest = self.link.wait_state(min_sim_time_s=latest.sim_time_s + 0.05, timeout_s=STATE_TIMEOUT_S)
        if latest.mode != GUIDED:
            self._taken_out_of_guided(latest.mode)
            return True
        return False

    def _taken_out_of_guided(self, mode: str) -> None:
        """Someone else (a pilot, a failsafe, a ground station) put the vehicle in ``mode``: stop commanding."""
        self.request_stop(f"the vehicle left GUIDED for {mode}")

    def _command(self, sp: Setpoint, label: dict[str, object], commands: Sequence[int] = SETPOINT_COMMANDS,
                 at_s: float | None = None) -> tuple[CommandResult, ...]:
        """Send ``commands`` of ``sp`` (all three by default) and record them (their parameters plus ``label``),
        stamped ``at_s`` (default: the latest telemetry taken in)."""
        t = at_s if at_s is not None else self.latest.sim_time_s if self.latest is not None else 0.0
        wall = self.wall_clock()
        if tuple(commands) == SETPOINT_COMMANDS:
            results: tuple[CommandResult, ...] = self.link.send_setpoint(sp)
        else:
            results = tuple(self.link.update_setpoint(sp, commands))
        for r, params in zip(results, setpoint_params(sp, commands), strict=True):
            record = CommandRecord(t, wall, r.command, {**params, **label},
                                   r.result if r.acknowledged else None, r.latency_s if r.acknowledged else None)
            for sink in self.sinks:
                sink.on_command(record)
        refused = [r for r in results if not r.ok]
        if refused:
            log.warning("setpoint not accepted: %s", ", ".join(f"{r.command} {r.result}" for r in refused))
        return results

    def _decide(self, flown: np.ndarray, in_flight: InFlight | None, boundary: float | None) -> Decision:
        """The planner's next decision, its search stopped by a take-over or, with ``boundary`` (vehicle time),
        DEADLINE_MARGIN_S before it; a cut search is recorded as a ``deadline`` event. Exceptions propagate."""
        def cut() -> bool:
            if boundary is None:
                return False
            latest = self.link.latest()
            return latest is not None and latest.sim_time_s >= boundary - DEADLINE_MARGIN_S

        try:
            decision = self.planner.decide(flown, in_flight,
                                           stop=lambda: self._track_in_search() or self.stopped or cut(),
                                           traffic=self._known_traffic(),
                                           steps_left=self.max_steps - self.planner.steps)
        except Exception as exc:
            if self._track_error is not None:  # the tracking failed first: that ends the flight
                raise self._track_error from exc
            raise PlannerFailed.of(exc) from exc
        if self._track_error is not None:
            raise self._track_error
        wanted = self.planner.config.simulations
        if not self.stopped and boundary is not None and cut() and (
                wanted is None or decision.result.simulations < wanted):
            self._event(EVENT_DEADLINE, f"decision {decision.step + 1} cut at its boundary after "
                        f"{decision.result.simulations} simulations",
                        {"step": decision.step + 1, "simulations": decision.result.simulations})
        return decision

    def _known_traffic(self) -> TrafficForecast | None:
        """The other aircraft as known now, on the flight's clock; None before the flight or with none heard."""
        if self.history is None or not len(self.seen_traffic) or self.latest is None:
            return None
        return self.seen_traffic.forecast(self.latest.sim_time_s - self.history.t0_s,
                                          runway=airfield.runway_used(self.planner.scenario))

    def _hold(self, reason: str) -> None:
        """Leave the aircraft flying its current heading, altitude and airspeed, and say why. Nothing here may
        raise: a failure to send or to record is logged (a vehicle that refuses a part of the hold, e.g. a speed
        outside its limits, keeps its own hold for that part)."""
        self._tracking = None
        state = self.latest.state if self.latest is not None else None
        try:
            if state is not None:
                hold = Setpoint(airspeed_m_s=state.airspeed_m_s, alt_m_msl=state.alt_m_msl,
                                climb_rate_m_s=DEFAULT_CLIMB_RATE_M_S, heading_deg=state.heading_deg)
                self._command(hold, {"hold": True})
        except Exception as exc:  # a state the setpoint cannot take, a lost link, a failing sink
            log.warning("could not send the hold setpoint: %s", exc)
        try:
            self._event(EVENT_ERROR, reason)
        except Exception as exc:
            log.warning("could not record the planner's failure: %s", exc)

    # -- the flight -----------------------------------------------------------------------------------------
    def _fly(self) -> None:
        """Fly until an event, a stop request or the last step; counts decisions in ``self.steps`` and
        boundaries sent late in ``self.late``."""
        scenario = self.planner.scenario
        link = self.link
        link.request_streams(STREAM_RATE_HZ)
        if self.stopped:  # a ground station took control before the flight began
            return
        first = link.wait_state(timeout_s=STATE_TIMEOUT_S)
        link.drain_states()
        self.history = FlownHistory(first.state.vector(), first.sim_time_s)
        self._ingest([first])
        self._event(EVENT_START, f"flying {scenario}",
                    {"scenario": str(scenario), "start": scenario.start, "goal": scenario.goal})
        # Decision 0 is made on the spot, while the vehicle flies on in its mode (a take-off climbing straight
        # ahead, say, where GUIDED without a setpoint would circle; or a climb-out already in GUIDED); every later
        # one while the previous primitive flies.
        decision = self._decide(self.history.samples, None, None)
        if self.stopped:
            return
        res_mode = link.set_mode(GUIDED, timeout_s=MODE_TIMEOUT_S)
        if not res_mode.ok:
            raise LinkError(f"the vehicle refused GUIDED mode ({res_mode.result})")
        # The vehicle flew on while decision 0 was planned: take in that telemetry, so that boundary 0 and the
        # setpoint's stamp are the moment it is really sent (not the first sample's time).
        self._ingest(link.drain_states())
        boundary0 = self.latest.sim_time_s if self.latest is not None else first.sim_time_s
        for step in range(self.max_steps):
            boundary = boundary0 + DURATION_S * step
            if (step > 0 and not self._wait_until(boundary)) or self.stopped or self.ended:
                return
            sent_at, _ = self._send(decision, boundary)
            if sent_at - boundary > LATE_BOUNDARY_S:
                self.late += 1
            self.steps = step + 1
            assert self.latest is not None
            start = self.latest.state.vector()
            flown = self.history.upto(sent_at)
            record = self.planner.record(decision, boundary, start, flown, self._known_traffic())
            for sink in self.sinks:
                sink.on_decision(record)
            res = decision.result
            self.say(f"  step {step + 1:2d}  t={boundary - self.history.t0_s:6.0f} s  {decision.name:<18} "
                     f"visits {int(res.visits[res.action]):4d}/{res.simulations}  {res.elapsed_s * 1000:6.0f} ms  "
                     f"child robustness {res.rho[res.action]:8.1f} m")
            if step + 1 < self.max_steps:
                decision = self._decide(flown, InFlight(start, decision.action), boundary + DURATION_S)
        self._wait_until(boundary0 + DURATION_S * self.max_steps)

    def run(self) -> FlightOutcome:
        scenario = self.planner.scenario
        stopped: tuple[str, str] | None = None
        try:
            self._fly()
            if self.stopped and not self.ended:
                stopped = (RESULT_TAKEN_OVER, self._stop_reason)
                self.say(f"  planner stopped: {self._stop_reason}")
                self._event(EVENT_MODE_CHANGE, self._stop_reason)
        except LinkError as exc:
            stopped = (RESULT_LINK_LOST, str(exc))
        except CommandFailed as exc:  # the vehicle will not fly what we ask: stop commanding, say why
            self.say(f"  {exc}: the planner stops commanding")
            stopped = (RESULT_COMMAND_FAILED, str(exc))
        except PlannerFailed as exc:  # a planner bug: hold the aircraft, keep the log, end with its own result
            log.error("%s", exc, exc_info=exc.__cause__)
            self.say(f"  {exc}; the aircraft holds its heading, altitude and speed")
            self._hold(str(exc))
            stopped = (RESULT_PLANNER_ERROR, str(exc))
        if self.history is not None:
            ep = episode_of(scenario, self.history, self.steps, self.planner.rules, stopped=stopped,
                            traffic=self._known_traffic())
            outcome = FlightOutcome(ep.scenario, ep.result, ep.steps, ep.trace, ep.event, ep.robustness, [],
                                    ep.message, late_boundaries=self.late)
        else:  # the link failed before the first telemetry sample: nothing was flown
            assert stopped is not None
            outcome = FlightOutcome(scenario, stopped[0], 0, np.zeros((0, STATE_DIM)), "none", message=stopped[1])
        if outcome.result == RESULT_GOAL:
            self._event(EVENT_GOAL, f"reached {scenario.goal}")
            if self.on_goal is not None:
                outcome.result, outcome.message = self.on_goal()
        if outcome.result == RESULT_LINK_LOST:
            self._event(EVENT_LINK_LOST, outcome.message)
        self._event(EVENT_END, f"flight ended: {outcome.result}", {
            "result": outcome.result, "event": outcome.event, "steps": self.steps, "robustness": outcome.robustness,
            "satisfied": outcome.satisfied, "late_boundaries": self.late})
        return outcome
