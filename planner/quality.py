"""Flight-quality measures of a flown pattern, as an instructor would judge it: ``flight_quality(trace, scenario)``.

The input is a flown 1 Hz trace (T, 6) in the ``core.kinematic`` layout (x m, y m, z m MSL, chi rad, v m/s,
vs m/s; sample k at k seconds after sample 0) and its ``core.airfield.Scenario``. The whole trace is judged (not
only the part inside the terminal area): a loop flown anywhere is a loop flown. The measures, exactly:

Turn runs. The course change from sample k to k + 1 is ``wrap(chi[k+1] - chi[k])`` in [-pi, pi) (so a 1 Hz
trace must turn less than 180 degrees per second, which any aircraft does); their running sum A (A[0] = 0) is
the accumulated, unwrapped course (counter-clockwise positive). A *straight leg* is a stretch of at least
``STRAIGHT_LEG_S`` seconds over which A stays within less than ``TURN_HYSTERESIS_DEG``: the legs of a pattern
(a downwind, a final) are straight legs, the few seconds between two turns of one manoeuvre are not. The trace
is cut at its straight legs, and each piece between them is split into alternating *runs* at its turning points
with hysteresis ``TURN_HYSTERESIS_DEG``: a turning point is confirmed once A has come back from its extreme by
at least that much, so wiggles smaller than the hysteresis neither split nor end a run. A run's turn is A at its
closing extreme minus A at its opening extreme (signed, rad). A wiggle before the first run of a piece is
established and a final swing back of less than the hysteresis belong to no run. So every run turns by at least
the hysteresis; consecutive runs of one piece turn opposite ways, runs on either side of a straight leg either.

- ``full_turns``: the sum over runs of floor(|turn| / 360 degrees) (with 1e-9 rad of slack for rounding): the
  circles flown, turning without a straight leg. A traffic pattern of straight legs joined by turns counts 0
  however much it turns in all (a full circuit with upwind and crosswind legs turns 360 degrees one way); two
  circles on final count 2.
- ``pattern_full_turns``: for a landing, the circles (as ``full_turns``) flown once in the pattern: from the
  start of the first downwind leg (below) on; the whole trace's when it flew none before the end sample, and for a
  departure (which starts in the pattern). A *downwind leg* is a straight leg (as above, but lasting at least
  ``DOWNWIND_LEG_S``) every sample of which flies within ``DOWNWIND_MAX_COURSE_ERROR_DEG`` of the reciprocal of
  the landing course, on the left-traffic side of the centre line (to the left of the landing direction,
  ``DOWNWIND_OFFSET_M`` from it). A loop flown before the aircraft joined its circuit (on a straight-in it then
  gave up, say) counts in ``full_turns`` but not here.
- ``turn_reversals``: how many pairs of consecutive runs turn opposite ways and both by at least
  ``REVERSAL_MIN_TURN_DEG`` (an S-turn; a right turn, a straight leg and a left turn count one too).
- ``time_to_goal_s``: the time (s, = index at 1 Hz) of the first sample with an event
  (``core.airfield.first_event``: ground, out of bounds, a runway box, a sector) when that event is the wanted
  goal, as ``fly`` judges success; None when the first event is another one or none was met.
- ``straight_final_m``: for a landing only (``Scenario.is_landing``; 0 otherwise). The end sample is the goal
  sample when ``time_to_goal_s`` is set, else the last sample. Walking back from it, a sample is on the final
  while its course is within ``FINAL_MAX_COURSE_ERROR_DEG`` of the landing course (``R08_LANDING_COURSE_RAD``
  toward +x, ``R26_LANDING_COURSE_RAD`` toward -x) and ``|y| <= FINAL_MAX_LATERAL_M`` (the goal box's half
  width); the measure is the horizontal path length from the first sample of that unbroken stretch to the end
  sample (m), 0 when the end sample itself is not on the final. When the end sample is the goal sample, the
  final goes on to the runway (the episode ends only because the goal box, on the final, is reached): the
  along-track distance left from the goal sample to the threshold is added, so that the measure is what a
  pilot calls the length of the final, the distance from where the aircraft was established to the threshold.
- ``path_length_m``: the horizontal path length of the whole trace, sum of hypot(dx, dy) between samples (m).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core import airfield
from core.angles import wrap_course_rad
from core.kinematic import CHI, STATE_DIM, X, Y, Z

FloatArray = NDArray[np.float64]

#: Time between trace samples (s): the flown history is 1 Hz.
SAMPLE_DT_S: Final = 1.0
#: A run of turning ends only once the course has come back from the run's extreme by at least this (deg).
TURN_HYSTERESIS_DEG: Final = 15.0
#: A straight leg, which ends a run of turning, lasts at least this long (s) without turning by the hysteresis.
STRAIGHT_LEG_S: Final = 15.0
#: A change of turning direction is a reversal when the runs on both sides turn at least this much (deg).
REVERSAL_MIN_TURN_DEG: Final = 15.0
#: One full turn (deg).
FULL_TURN_DEG: Final = 360.0
#: Largest course error from the landing course on the straight final (deg, inclusive).
FINAL_MAX_COURSE_ERROR_DEG: Final = 10.0
#: Largest cross-track offset |y| from the runway centre line on the straight final (m, inclusive).
FINAL_MAX_LATERAL_M: Final = airfield.RUNWAY_GOAL_HALF_WIDTH_M
#: A downwind leg: a straight leg of at least this long (s) ...
DOWNWIND_LEG_S: Final = 30.0
#: ... every sample within this of the reciprocal of the landing course (deg) ...
DOWNWIND_MAX_COURSE_ERROR_DEG: Final = 15.0
#: ... and this far to the left of the landing direction from the centre line (m): where a downwind is flown.
DOWNWIND_OFFSET_M: Final = (300.0, 3000.0)
#: Slack for rounding when counting full turns (rad): 360 degrees less this still counts one.
_FULL_TURN_SLACK_RAD: Final = 1e-9


@dataclass(frozen=True)
class FlightQuality:
    """The quality measures of one flown trace (see the module docstring for the exact definitions).

    full_turns: 360-degree turns flown; pattern_full_turns: those flown once in the pattern (from a landing's first
    downwind leg on; all of them when it flew none, and for a departure); turn_reversals: changes of turning
    direction between turns of at least REVERSAL_MIN_TURN_DEG; straight_final_m: length of the straight aligned
    final flown at the end (m, 0 for a departure or a misaligned end); time_to_goal_s: seconds from the start to
    the first sample in the wanted goal (None when it was not reached); path_length_m: horizontal path length (m).
    """

    full_turns: int
    pattern_full_turns: int
    turn_reversals: int
    straight_final_m: float
    time_to_goal_s: float | None
    path_length_m: float

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (ints, floats and None), keys as the field names."""
        return asdict(self)


def _check(trace: ArrayLike) -> FloatArray:
    s = np.asarray(trace, dtype=float)
    if s.ndim != 2 or s.shape[1] != STATE_DIM or s.shape[0] < 1:
        raise ValueError(f"trace must have shape (T, {STATE_DIM}) with T >= 1, got {s.shape}")
    if not np.all(np.isfinite(s[:, [X, Y, CHI]])):
        raise ValueError("trace positions and courses must be finite")
    return s


def accumulated_course_rad(chi_rad: ArrayLike) -> FloatArray:
    """The accumulated, unwrapped course change A (T,) (rad, CCW positive, A[0] = 0) of courses (T,) (rad):
    the running sum of the sample-to-sample changes, each wrapped to [-pi, pi)."""
    chi = np.asarray(chi_rad, dtype=float).reshape(-1)
    if chi.size == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(wrap_course_rad(np.diff(chi)))])


def straight_samples(chi_rad: ArrayLike, hysteresis_deg: float = TURN_HYSTERESIS_DEG,
                     leg_s: float = STRAIGHT_LEG_S) -> NDArray[np.bool_]:
    """Which samples of courses (T,) rad lie on a straight leg: a stretch of at least ``leg_s`` seconds over which
    the accumulated course stays within less than ``hysteresis_deg`` (bool (T,))."""
    return _straight(accumulated_course_rad(chi_rad), math.radians(hysteresis_deg), leg_s)


def _straight(a: FloatArray, h: float, leg_s: float) -> NDArray[np.bool_]:
    """``straight_samples`` of the accumulated course ``a`` (T,), hysteresis ``h`` rad."""
    n = int(math.ceil(leg_s / SAMPLE_DT_S - 1e-9))  # samples after the first of a window
    if a.size <= n:
        return np.zeros(a.size, dtype=bool)
    starts = np.ptp(np.lib.stride_tricks.sliding_window_view(a, n + 1), axis=1) < h  # (T - n,) straight windows
    return np.convolve(starts.astype(np.int64), np.ones(n + 1, dtype=np.int64)) > 0  # (T,) samples they cover

def turn_runs_rad(chi_rad: ArrayLike, hysteresis_deg: float = TURN_HYSTERESIS_DEG,
                  leg_s: float = STRAIGHT_LEG_S) -> FloatArray:
    """Signed turn (rad, CCW positive) of each run of turning one way, in order: courses (T,) rad -> (R,).

    The trace is cut at its straight legs (``straight_samples``: at least ``leg_s`` seconds without turning by
    the hysteresis); within each piece between them runs are split at the turning points of the accumulated
    course (``accumulated_course_rad``), each confirmed once the course has come back at least
    ``hysteresis_deg`` from its extreme. Every run turns at least that much; consecutive runs within a piece
    alternate in sign (see the module docstring).
    """
    a = accumulated_course_rad(chi_rad)
    if a.size == 0:
        return np.zeros(0)
    h = math.radians(hysteresis_deg)
    # cut at the middle sample of each straight leg: every turn lies within one piece
    edges = np.diff(np.r_[0, _straight(a, h, leg_s).astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    cuts = np.r_[0, (starts + ends) // 2, a.size - 1]
    runs: list[float] = []
    for first, last in zip(cuts[:-1], cuts[1:], strict=True):
        runs.extend(_runs(a[first : last + 1], h))
    return np.array(runs, dtype=float)


def _runs(a: FloatArray, h: float) -> list[float]:
    """The runs (rad) of one piece of accumulated course ``a`` (the hysteresis split, ``turn_runs_rad``)."""
    runs: list[float] = []
    # Before the first run: the lowest and highest course so far; the first run starts at one of them.
    lo = hi = float(a[0])
    direction = 0
    start = extreme = 0.0
    for v in map(float, a[1:]):
        if direction == 0:
            if v - lo >= h:
                direction, start, extreme = 1, lo, v
            elif hi - v >= h:
                direction, start, extreme = -1, hi, v
            else:
                lo, hi = min(lo, v), max(hi, v)
            continue
        if (v - extreme) * direction >= 0:  # still turning the run's way (or straight): the run goes on
            extreme = v
        elif (extreme - v) * direction >= h:  # came back by the hysteresis: the run ends at its extreme
            runs.append(extreme - start)
            direction, start, extreme = -direction, extreme, v
    if direction != 0:
        runs.append(extreme - start)
    return runs


def count_full_turns(runs_rad: ArrayLike) -> int:
    """Full turns in runs (R,) (rad): the sum of floor(|turn| / 360 degrees) over the runs."""
    r = np.abs(np.asarray(runs_rad, dtype=float))
    return int(np.sum(np.floor((r + _FULL_TURN_SLACK_RAD) / math.radians(FULL_TURN_DEG))))


def count_reversals(runs_rad: ArrayLike, min_turn_deg: float = REVERSAL_MIN_TURN_DEG) -> int:
    """Pairs of consecutive runs (R,) (rad) that turn opposite ways and both at least ``min_turn_deg``."""
    r = np.asarray(runs_rad, dtype=float)
    big = np.abs(r) >= math.radians(min_turn_deg)
    return int(np.sum(big[1:] & big[:-1] & (np.sign(r[1:]) != np.sign(r[:-1]))))


def path_length_m(trace: ArrayLike) -> float:
    """Horizontal path length (m) of a trace (T, 6): the sum of the distances between consecutive samples."""
    s = _check(trace)
    return float(np.sum(np.hypot(np.diff(s[:, X]), np.diff(s[:, Y]))))


def goal_sample(trace: ArrayLike, scenario: airfield.Scenario) -> int | None:
    """Index of the first sample of a trace (T, 6) with an event (``core.airfield.first_event``) when that event
    is the scenario's goal; None otherwise (another event first, or none)."""
    code, index = airfield.first_event(_check(trace))
    return int(index) if int(code) == scenario.goal_index else None


def time_to_goal_s(trace: ArrayLike, scenario: airfield.Scenario) -> float | None:
    """Seconds from sample 0 to ``goal_sample`` of a 1 Hz trace (T, 6); None when the goal was not reached."""
    k = goal_sample(trace, scenario)
    return None if k is None else k * SAMPLE_DT_S


def _end_index(s: FloatArray, end: int | None) -> int:
    """The sample index ``end`` names in trace ``s`` (None: the last); ValueError outside the trace."""
    last = s.shape[0] - 1 if end is None else int(end)
    if not 0 <= last < s.shape[0]:
        raise ValueError(f"end must index the trace (0..{s.shape[0] - 1}), got {end}")
    return last


def straight_final_m(trace: ArrayLike, scenario: airfield.Scenario, end: int | None = None,
                     to_threshold: bool = False) -> float:
    """Length (m, horizontal path) of the straight aligned final ending at sample ``end`` (default the last) of a
    trace (T, 6): the unbroken stretch back from ``end`` with the course within FINAL_MAX_COURSE_ERROR_DEG of
    the landing course and |y| <= FINAL_MAX_LATERAL_M, plus, when ``to_threshold``, the along-track distance
    from sample ``end`` to the threshold (0 past it). 0 for a departure or when sample ``end`` is off it."""
    s = _check(trace)
    if not scenario.is_landing:
        return 0.0
    last = _end_index(s, end)
    course = airfield.landing_course_rad(scenario.goal)
    error = np.abs(wrap_course_rad(s[: last + 1, CHI] - course))
    on_final = (error <= math.radians(FINAL_MAX_COURSE_ERROR_DEG)) & (np.abs(s[: last + 1, Y]) <= FINAL_MAX_LATERAL_M)
    if not on_final[last]:
        return 0.0
    off = np.flatnonzero(~on_final)
    first = int(off[-1]) + 1 if off.size else 0
    left = 0.0
    if to_threshold:
        left = max(0.0, (airfield.threshold_x_m(scenario.goal) - float(s[last, X])) * math.cos(course))
    return path_length_m(s[first : last + 1]) + left


def pattern_entry(trace: ArrayLike, scenario: airfield.Scenario, end: int | None = None) -> int:
    """Index of the first sample of the first downwind leg (module docstring) of a trace (T, 6) flying a landing
    ``scenario`` that lies wholly at or before sample ``end`` (default the last); 0 when there is none or for a
    departure. ValueError for an ``end`` outside the trace."""
    s = _check(trace)
    if not scenario.is_landing:
        return 0
    last = _end_index(s, end)
    n = int(math.ceil(DOWNWIND_LEG_S / SAMPLE_DT_S - 1e-9))  # samples after the first of a leg
    if last < n:
        return 0
    s = s[: last + 1]
    course = airfield.landing_course_rad(scenario.goal)
    left = (s[:, X] - airfield.threshold_x_m(scenario.goal)) * -math.sin(course) + s[:, Y] * math.cos(course)
    error = np.abs(wrap_course_rad(s[:, CHI] - course - math.pi))
    ok = ((error <= math.radians(DOWNWIND_MAX_COURSE_ERROR_DEG)) & (left >= DOWNWIND_OFFSET_M[0])
          & (left <= DOWNWIND_OFFSET_M[1])).astype(np.int64)
    windows = np.lib.stride_tricks.sliding_window_view
    straight = np.ptp(windows(accumulated_course_rad(s[:, CHI]), n + 1), axis=1) < math.radians(TURN_HYSTERESIS_DEG)
    every = windows(ok, n + 1).sum(axis=1) == n + 1  # every sample of the window on the leg
    starts = np.flatnonzero(straight & every)
    return int(starts[0]) if starts.size else 0


def flight_quality(trace: ArrayLike, scenario: airfield.Scenario) -> FlightQuality:
    """The quality measures of a flown 1 Hz trace (T, 6), T >= 1, flying ``scenario`` (module docstring).

    ValueError when the trace is not (T, 6) or its x, y or course is not finite.
    """
    s = _check(trace)
    runs = turn_runs_rad(s[:, CHI])
    goal = goal_sample(s, scenario)
    entry = pattern_entry(s, scenario, goal)
    return FlightQuality(full_turns=count_full_turns(runs),
                         pattern_full_turns=count_full_turns(turn_runs_rad(s[entry:, CHI])) if entry else
                         count_full_turns(runs),
                         turn_reversals=count_reversals(runs),
                         straight_final_m=straight_final_m(s, scenario, goal, to_threshold=goal is not None),
                         time_to_goal_s=None if goal is None else goal * SAMPLE_DT_S,
                         path_length_m=path_length_m(s))


#: A loss of separation from other traffic: closer than this horizontally and vertically at once (m); the default
#: rules' separation minima (``[separation.traffic_sep]``), which the measure keeps even when a run leaves that
#: rule out, so that runs with and without it are measured alike.
LOS_HORIZONTAL_M: Final = 500.0
LOS_VERTICAL_M: Final = 150.0


def traffic_separation(trace: ArrayLike, traffic: ArrayLike | None) -> dict[str, Any]:
    """How close a flown trace (T, 6) came to the other aircraft ``traffic`` (K, T, 3) (x, y, alt MSL at the
    trace's samples, nan where one was not known): ``closest_m`` the smallest horizontal distance to any of them at
    a sample where it was also within LOS_VERTICAL_M vertically (None when none ever was), ``loss_of_separation_s``
    the samples (s) with some aircraft closer than LOS_HORIZONTAL_M and LOS_VERTICAL_M at once, and
    ``traffic`` the number of aircraft."""
    s = _check(trace)
    if traffic is None or np.shape(traffic)[0] == 0:
        return {"traffic": 0, "closest_m": None, "loss_of_separation_s": 0}
    q = np.asarray(traffic, dtype=float)
    h = np.hypot(q[..., 0] - s[:, X], q[..., 1] - s[:, Y])  # (K, T)
    v = np.abs(q[..., 2] - s[:, Z])
    near = np.isfinite(q).all(axis=-1) & (v < LOS_VERTICAL_M)  # an aircraft not known is not near
    close = np.where(near, h, np.inf)
    closest = float(close.min()) if np.isfinite(close).any() else None
    loss = int(np.any(near & (h < LOS_HORIZONTAL_M), axis=0).sum())
    return {"traffic": int(q.shape[0]), "closest_m": None if closest is None else round(closest, 1),
            "loss_of_separation_s": loss}
