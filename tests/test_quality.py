"""Tests of ``planner.quality``: turns, reversals, the straight final, time to the goal and path length, on traces
flown with the project's own kinematic model (``core.kinematic.propagate``, ``planner.primitives``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import airfield, kinematic
from core.angles import wrap_course_rad
from core.kinematic import CHI, STATE_DIM, X, Y, Z
from core.units import KT_TO_M_S
from planner import quality as q
from planner.primitives import build_library

V_M_S = 90.0 * KT_TO_M_S
LANDING = airfield.Scenario("SW", "R26")
#: 100 m above the field: inside the runway boxes' height band.
FINAL_ALT_M_MSL = airfield.FIELD_ELEVATION_M + 100.0

#: A leg: (turn rate deg/s, CCW positive; seconds).
Leg = tuple[float, int]


def _state(x: float = 0.0, y: float = 0.0, chi: float = 0.0, z: float = FINAL_ALT_M_MSL,
           v: float = V_M_S, vs: float = 0.0) -> np.ndarray:
    out = np.zeros(STATE_DIM)
    out[[kinematic.X, kinematic.Y, kinematic.Z, kinematic.CHI, kinematic.V, kinematic.VS]] = x, y, z, chi, v, vs
    return out


def fly(start: np.ndarray, legs: list[Leg], vs: float = 0.0) -> np.ndarray:
    """The 1 Hz trace (T, 6) flown from ``start`` (sample 0) through ``legs`` at constant airspeed."""
    rows = [start[None, :]]
    cur = start
    v = float(start[kinematic.V])
    for rate_deg_s, seconds in legs:
        phi = float(kinematic.bank_for_turn_rate(v, vs, math.radians(rate_deg_s)))
        part = kinematic.propagate(cur, (v, vs, phi), seconds)
        rows.append(part)
        cur = part[-1]
    return np.concatenate(rows)


def rotate(trace: np.ndarray, theta: float, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The trace turned by ``theta`` (rad, CCW) about the origin and shifted."""
    c, s = math.cos(theta), math.sin(theta)
    out = trace.copy()
    out[:, X] = c * trace[:, X] - s * trace[:, Y] + shift[0]
    out[:, Y] = s * trace[:, X] + c * trace[:, Y] + shift[1]
    out[:, CHI] = wrap_course_rad(trace[:, CHI] + theta)
    return out


# --- turns and reversals ------------------------------------------------------------------------------------


def test_straight_flight_has_no_turns_and_its_path_is_speed_times_time() -> None:
    trace = fly(_state(chi=0.7), [(0.0, 200)])
    got = q.flight_quality(trace, LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 0)
    assert got.path_length_m == pytest.approx(V_M_S * 200, rel=1e-9)
    assert got.straight_final_m == 0.0 and got.time_to_goal_s is None


@pytest.mark.parametrize(("rate_deg_s", "seconds", "turns"), [
    (3.0, 125, 1),     # 375 degrees left
    (-3.0, 125, 1),    # 375 degrees right
    (3.0, 245, 2),     # 735 degrees: two circles
    (-6.0, 60, 1),     # exactly 360 degrees (to rounding) counts
    (3.0, 90, 0),      # 270 degrees
    (-3.0, 100, 0),    # 300 degrees
])
def test_full_turns_count_every_360_degrees_of_one_run(rate_deg_s: float, seconds: int, turns: int) -> None:
    trace = fly(_state(chi=-2.0), [(0.0, 30), (rate_deg_s, seconds), (0.0, 30)])
    got = q.flight_quality(trace, LANDING)
    assert got.full_turns == turns
    assert got.turn_reversals == 0
    # the path joins the 1 Hz samples: speed x time on the straight legs, a chord a second in the turn
    w = math.radians(abs(rate_deg_s))
    chord_m = 2 * V_M_S / w * math.sin(w / 2)
    assert got.path_length_m == pytest.approx(V_M_S * 60 + chord_m * seconds, rel=1e-9)


def test_straight_legs_end_a_run_and_a_circuit_is_not_a_circle() -> None:
    # a pattern: downwind, base, final (270 degrees left with straight legs between) counts 0 ...
    pattern = [(0.0, 40), (3.0, 30), (0.0, 20), (3.0, 30), (0.0, 20), (3.0, 30), (0.0, 40)]
    assert q.flight_quality(fly(_state(), pattern), LANDING).full_turns == 0
    # ... a right turn onto the entry first does not change that, but reverses once
    got = q.flight_quality(fly(_state(), [(-3.0, 15), *pattern]), LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 1)
    # ... nor does a full circuit: four 90-degree left turns joined by legs of STRAIGHT_LEG_S turn 360 degrees
    # one way, but fly no circle, and the turns on either side of a leg turn the same way (no reversal)
    leg = round(q.STRAIGHT_LEG_S)
    circuit = [(0.0, 40), (3.0, 30), (0.0, leg), (3.0, 30), (0.0, leg), (3.0, 30), (0.0, leg), (3.0, 30), (0.0, 40)]
    got = q.flight_quality(fly(_state(), circuit), LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 0)
    assert np.degrees(q.turn_runs_rad(fly(_state(), circuit)[:, CHI])) == pytest.approx([90.0] * 4, abs=1e-6)
    # legs of a few seconds join the four turns into one circle (a manoeuvre, not a pattern)
    square = [(0.0, 40), *[(3.0, 30), (0.0, 5)] * 4, (0.0, 40)]
    assert q.flight_quality(fly(_state(), square), LANDING).full_turns == 1
    # a right turn, a straight leg and a left turn is a reversal
    got = q.flight_quality(fly(_state(), [(0.0, 30), (-3.0, 30), (0.0, 40), (3.0, 30), (0.0, 30)]), LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 1)


def test_pattern_full_turns_count_the_circles_from_the_downwind_leg_on() -> None:
    """A loop flown before the aircraft joins its circuit counts in full_turns but not in pattern_full_turns; one
    flown after the downwind leg began counts in both; with no downwind leg every circle is in the pattern."""
    # south of runway 26's centre line flying west (toward the runway), a left circle, a left 180 onto an eastbound
    # downwind (on the left-traffic side, y < 0), then base and final
    start = _state(x=3000.0, y=-1000.0, chi=math.pi)
    circuit = [(0.0, 40), (3.0, 30), (0.0, 10), (3.0, 30), (0.0, 20)]
    before = fly(start, [(0.0, 20), (3.0, 120), (3.0, 60), *circuit])
    got = q.flight_quality(before, LANDING)
    assert (got.full_turns, got.pattern_full_turns) == (1, 0)
    # the downwind leg begins as the 180 ends (its last seconds turn by less than the hysteresis)
    assert 20 + 120 + 60 - q.TURN_HYSTERESIS_DEG / 3.0 <= q.pattern_entry(before, LANDING) <= 20 + 120 + 60 + 1
    # the same circle flown on the downwind leg
    on_downwind = fly(start, [(0.0, 20), (3.0, 60), (0.0, 40), (3.0, 120), *circuit])
    got = q.flight_quality(on_downwind, LANDING)
    assert (got.full_turns, got.pattern_full_turns) == (1, 1)
    # no downwind leg of 30 s (a tight circuit turning all the way): every circle counts
    tight = fly(start, [(0.0, 20), (3.0, 60), (0.0, 20), (3.0, 180), (0.0, 20)])
    got = q.flight_quality(tight, LANDING)
    assert q.pattern_entry(tight, LANDING) == 0
    assert got.full_turns == got.pattern_full_turns == 1
    # the downwind must be on the traffic side: the same flight mirrored north of the centre line has no entry
    mirrored = before.copy()
    mirrored[:, Y] = -before[:, Y]
    mirrored[:, CHI] = wrap_course_rad(-before[:, CHI])
    assert q.pattern_entry(mirrored, LANDING) == 0
    # runway 08's pattern is runway 26's turned about the runway's midpoint: the same entry
    turned = before.copy()
    turned[:, X] = airfield.RUNWAY_LENGTH_M - before[:, X]
    turned[:, Y] = -before[:, Y]
    turned[:, CHI] = wrap_course_rad(before[:, CHI] + math.pi)
    landing_08 = airfield.Scenario("NE", "R08")
    assert q.pattern_entry(turned, landing_08) == q.pattern_entry(before, LANDING)
    assert q.pattern_entry(turned, LANDING) == 0
    got = q.flight_quality(turned, landing_08)
    assert (got.full_turns, got.pattern_full_turns) == (1, 0)
    # every sample of the leg must fly the downwind course: a straight leg drifting from 28 to 14 degrees off it
    # is none
    drift = fly(_state(x=0.0, y=-1200.0, chi=math.radians(28.0)), [(-14.0 / 30.0, 31), (0.0, 5)])
    assert q.pattern_entry(drift, LANDING) == 0
    # while one that turns onto a course 10 degrees off it and holds that is: from where the turn ends
    onto = fly(_state(x=0.0, y=-1200.0, chi=math.radians(60.0)), [(-5.0, 10), (0.0, 40)])
    assert 7 <= q.pattern_entry(onto, LANDING) <= 10
    # the end must index the trace
    for end in (-1, len(before)):
        with pytest.raises(ValueError, match="end must index"):
            q.pattern_entry(before, LANDING, end)


def test_two_circles_on_final_count_two() -> None:
    # left pattern (270 degrees), two left circles on final, land: the pattern's turns join the circles' run
    pattern = [(0.0, 40), (3.0, 30), (0.0, 20), (3.0, 30), (0.0, 20), (3.0, 30), (0.0, 20)]
    circles = [(3.0, 240), (0.0, 40)]
    assert q.flight_quality(fly(_state(), pattern + circles), LANDING).full_turns == 2
    # two right circles on final: a run of their own, after one reversal
    right = [(-3.0, 240), (0.0, 40)]
    got = q.flight_quality(fly(_state(), pattern + right), LANDING)
    assert (got.full_turns, got.turn_reversals) == (2, 1)


def test_a_zigzag_of_alternating_45_degree_turns_counts_its_reversals() -> None:
    lib = build_library("paper")
    left, right = lib.index("90kt/0fpm/L45"), lib.index("90kt/0fpm/R45")
    state = _state(chi=1.0)
    rows = [state[None, :]]
    for k in range(7):
        part = lib.rollout_one(rows[-1][-1], left if k % 2 == 0 else right)
        rows.append(part)
    trace = np.concatenate(rows)
    got = q.flight_quality(trace, LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 6)
    runs = q.turn_runs_rad(trace[:, CHI])
    np.testing.assert_allclose(np.degrees(runs), [45, -45, 45, -45, 45, -45, 45], atol=1e-6)


def test_small_noise_and_wiggles_do_not_count() -> None:
    rng = np.random.default_rng(7)
    straight = fly(_state(chi=2.5), [(0.0, 300)])
    noisy = straight.copy()
    noisy[:, CHI] = wrap_course_rad(noisy[:, CHI] + np.radians(rng.normal(0.0, 2.0, len(noisy))))
    noisy[:, [X, Y]] += rng.normal(0.0, 1.0, (len(noisy), 2))
    got = q.flight_quality(noisy, LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 0)
    # the same noise on a 370-degree circle keeps it one full turn and one run
    circle = fly(_state(chi=2.5), [(0.0, 20), (3.0, 123), (0.0, 20)])
    circle[:, CHI] = wrap_course_rad(circle[:, CHI] + np.radians(rng.normal(0.0, 2.0, len(circle))))
    got = q.flight_quality(circle, LANDING)
    assert (got.full_turns, got.turn_reversals) == (1, 0)
    # a 10-degree correction the other way inside a circle neither splits it nor reverses
    wiggle = fly(_state(), [(3.0, 70), (-2.0, 5), (3.0, 60)])  # 210 - 10 + 180 = 380 degrees of net turn
    got = q.flight_quality(wiggle, LANDING)
    assert (got.full_turns, got.turn_reversals) == (1, 0)
    # but a 30-degree one does: runs of 210, -30 and 240 degrees, no full turn, a reversal each way
    split = fly(_state(), [(3.0, 70), (-3.0, 10), (3.0, 80)])
    got = q.flight_quality(split, LANDING)
    assert (got.full_turns, got.turn_reversals) == (0, 2)


def test_turn_runs_ignore_a_lead_in_wiggle_and_a_short_swing_back_at_the_end() -> None:
    a = np.radians([0.0, -5.0, -10.0, 20.0, 100.0, 100.0, 90.0])  # accumulated course, wraps not involved
    np.testing.assert_allclose(np.degrees(q.turn_runs_rad(a)), [110.0])
    assert q.turn_runs_rad(np.radians([0.0, 5.0, -5.0, 3.0])).size == 0
    assert q.count_reversals(np.radians([90.0, -10.0, 90.0])) == 0  # a 10-degree run is no turn to reverse
    assert q.count_full_turns(np.radians([-359.0, 361.0, 1080.0])) == 4


@settings(max_examples=60, deadline=None)
@given(
    legs=st.lists(st.tuples(st.one_of(st.just(0.0), st.integers(-60, 60).map(lambda k: k / 10 + 0.0137)),
                            st.integers(1, 90)), min_size=1, max_size=10),
    chi0=st.floats(-math.pi, math.pi, exclude_max=True),
    theta=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-5e3, 5e3), st.floats(-5e3, 5e3)),
)
def test_counts_do_not_depend_on_where_and_which_way_the_trace_lies(
        legs: list[Leg], chi0: float, theta: float, shift: tuple[float, float]) -> None:
    trace = fly(_state(chi=chi0), legs)
    base = q.flight_quality(trace, LANDING)
    turned = q.flight_quality(rotate(trace, theta, shift), LANDING)
    assert (turned.full_turns, turned.turn_reversals) == (base.full_turns, base.turn_reversals)
    assert turned.path_length_m == pytest.approx(base.path_length_m, rel=1e-9, abs=1e-6)
    mirrored = trace.copy()
    mirrored[:, Y], mirrored[:, CHI] = -trace[:, Y], wrap_course_rad(-trace[:, CHI])
    flipped = q.flight_quality(mirrored, LANDING)
    assert (flipped.full_turns, flipped.turn_reversals) == (base.full_turns, base.turn_reversals)


# --- the straight final -------------------------------------------------------------------------------------

#: 9 deg/s: a 90-degree turn in 10 s, so only its last sample (9 degrees off) is within the final's tolerance.
FAST_TURN_DEG_S = 9.0


def _base_turn_final(final_s: int, turn_deg: float = 90.0, offset_m: float = 0.0, after_s: int = 0) -> np.ndarray:
    """A left base leg north toward the runway 26 centre line, a turn onto final (``turn_deg`` at 9 deg/s; 90:
    aligned), then ``final_s`` s straight; the roll-out is ``offset_m`` left of the centre line and ``final_s`` s
    before the box; the trace continues ``after_s`` s more."""
    w = math.radians(FAST_TURN_DEG_S)
    r = V_M_S / w
    x_turn = airfield.R26_BOX_X_MAX_M + V_M_S * final_s + r - V_M_S / 2  # the box is entered mid-way between samples
    start = _state(x=x_turn, y=offset_m - r - V_M_S * 20, chi=math.pi / 2)
    return fly(start, [(0.0, 20), (FAST_TURN_DEG_S, round(turn_deg / FAST_TURN_DEG_S)), (0.0, final_s + after_s)])


def test_a_straight_aligned_final_into_the_r26_box_gives_its_length() -> None:
    final_s = 30
    trace = _base_turn_final(final_s, after_s=8)
    rollout = 20 + 10  # sample index where the turn ends
    assert abs(trace[rollout, Y]) < 1e-6 and trace[rollout, CHI] == pytest.approx(-math.pi)
    goal = int(np.flatnonzero(airfield.runway_goal_mask(trace, airfield.GOAL_R26))[0])
    assert goal == rollout + final_s
    got = q.flight_quality(trace, LANDING)
    assert got.time_to_goal_s == float(goal)
    straight = V_M_S * (goal - rollout)
    left = trace[goal, X] - airfield.RUNWAY_LENGTH_M  # the goal box is on the final: the rest of it to the threshold
    assert 0.0 < left <= airfield.RUNWAY_GOAL_BEFORE_M
    # flown to the goal sample (not to the trace's end; at most the turn's last second more), then to the threshold
    assert straight + left <= got.straight_final_m <= straight + left + V_M_S + 1e-6
    # without reaching the box, it is measured to the last sample
    short = trace[: goal - 5]
    got = q.flight_quality(short, LANDING)
    assert got.time_to_goal_s is None
    assert V_M_S * (goal - 6 - rollout) <= got.straight_final_m <= V_M_S * (goal - 5 - rollout) + 1e-6


def test_runway_08_final_is_judged_toward_plus_x() -> None:
    start = _state(x=airfield.R08_BOX_X_MIN_M - 2000.0, y=50.0, chi=0.0)
    trace = fly(start, [(0.0, 60)])
    got = q.flight_quality(trace, airfield.Scenario("N", "R08"))
    assert got.time_to_goal_s is not None
    goal_x = trace[int(got.time_to_goal_s), X]
    assert got.straight_final_m == pytest.approx(V_M_S * got.time_to_goal_s - goal_x, rel=1e-9)
    # the same trace judged for runway 26 is flown the wrong way
    assert q.flight_quality(trace, LANDING).straight_final_m == 0.0


@pytest.mark.parametrize(("turn_deg", "offset_m"), [(63.0, 0.0), (90.0, 300.0), (90.0, -160.0)])
def test_a_misaligned_or_offset_end_has_no_straight_final(turn_deg: float, offset_m: float) -> None:
    trace = _base_turn_final(30, turn_deg=turn_deg, offset_m=offset_m)
    got = q.flight_quality(trace, LANDING)
    assert got.straight_final_m == 0.0
    assert got.time_to_goal_s is None


def test_a_trace_ending_in_a_turn_has_no_straight_final() -> None:
    trace = _base_turn_final(30)[:26]  # five samples into the turn, 45 degrees off
    assert q.flight_quality(trace, LANDING).straight_final_m == 0.0


# --- departures and the time to the goal --------------------------------------------------------------------


def _departure_r26(seconds: int) -> np.ndarray:
    start = airfield.start_state("R26")
    v, vs = float(start[kinematic.V]), float(start[kinematic.VS])
    rows = [start[None, :], kinematic.propagate(start, (v, vs, 0.0), seconds)]
    return np.concatenate(rows)


def test_a_departure_has_no_straight_final_and_its_time_to_the_sector() -> None:
    trace = _departure_r26(320)  # straight out along the centre line, bearing 251.9: the W sector
    dist = np.hypot(trace[:, X] - airfield.FIELD_CENTER_XY_M[0], trace[:, Y] - airfield.FIELD_CENTER_XY_M[1])
    out = int(np.flatnonzero(dist >= airfield.TERMINAL_RADIUS_M)[0])
    got = q.flight_quality(trace, airfield.Scenario("R26", "W"))
    assert got.straight_final_m == 0.0  # aligned with the runway and on its centre line, but not landing
    assert got.time_to_goal_s == float(out)
    assert (got.full_turns, got.turn_reversals) == (0, 0)
    assert trace[out, Z] > airfield.FIELD_ELEVATION_M
    # another sector wanted: the first event is W, so the goal was not reached
    assert q.flight_quality(trace, airfield.Scenario("R26", "N")).time_to_goal_s is None
    # not far enough yet
    assert q.flight_quality(trace[:out], airfield.Scenario("R26", "W")).time_to_goal_s is None


def test_to_dict_and_bad_traces() -> None:
    got = q.flight_quality(fly(_state(), [(0.0, 10)]), LANDING)
    assert got.to_dict() == {"full_turns": 0, "pattern_full_turns": 0, "turn_reversals": 0, "straight_final_m": 0.0,
                             "time_to_goal_s": None, "path_length_m": pytest.approx(V_M_S * 10)}
    one = q.flight_quality(_state()[None, :], LANDING)
    assert (one.full_turns, one.turn_reversals, one.path_length_m) == (0, 0, 0.0)
    for bad in (np.zeros((0, 6)), np.zeros((5, 5)), np.zeros(6)):
        with pytest.raises(ValueError, match="shape"):
            q.flight_quality(bad, LANDING)
    nan = fly(_state(), [(0.0, 5)])
    nan[2, X] = np.nan
    with pytest.raises(ValueError, match="finite"):
        q.flight_quality(nan, LANDING)


def test_traffic_separation_counts_the_seconds_closer_than_both_minima() -> None:
    trace = np.zeros((5, STATE_DIM))
    trace[:, 0] = [0, 100, 200, 300, 400]
    trace[:, 2] = 600.0
    traffic = np.zeros((2, 5, 3))
    traffic[0, :, 0] = 750.0  # 750..350 m ahead at the same height: below 500 m from sample 3 on
    traffic[0, :, 2] = 600.0
    traffic[1, :, 0] = trace[:, 0]  # right overhead, 200 m above: vertically separated
    traffic[1, :, 2] = 800.0
    traffic[1, 4] = np.nan  # not known at the last sample
    got = q.traffic_separation(trace, traffic)
    assert got == {"traffic": 2, "closest_m": 350.0, "loss_of_separation_s": 2}
    traffic[1, :, 2] = 700.0  # now 100 m above: a loss at every sample it is known (0-3), with 3-4 from the other
    traffic[1, 4, 0] = np.nan  # a position only partly known is not known
    assert q.traffic_separation(trace, traffic)["loss_of_separation_s"] == 5
    assert q.traffic_separation(trace, traffic)["closest_m"] == 0.0
    assert q.traffic_separation(trace, None) == {"traffic": 0, "closest_m": None, "loss_of_separation_s": 0}
