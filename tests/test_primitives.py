"""Tests of planner.primitives: the library as data, its order, its geometry, and rollouts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from core import airfield
from core.airframe import CESSNA_172, Airframe
from core.angles import wrap_course_rad
from core.errors import ConfigError
from core.kinematic import CHI, VS, V, X, Y, Z, bank_for_turn_rate, propagate
from core.state import AircraftState
from core.units import FPM_TO_M_S, G_M_S2, KT_TO_M_S
from planner import primitives as pr

PAPER = pr.paper_library()
AUTHORS = pr.authors_library()
LIBS = [PAPER, AUTHORS]


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(wrap_course_rad(np.asarray(a) - np.asarray(b)))


def assert_states_close(got: np.ndarray, want: np.ndarray, tol: float = 1e-9) -> None:
    assert got.shape == want.shape
    cols = [X, Y, Z, V, VS]
    np.testing.assert_allclose(got[..., cols], want[..., cols], rtol=0, atol=tol)
    assert np.max(angle_diff(got[..., CHI], want[..., CHI]), initial=0.0) < tol


# --- the data -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lib", LIBS, ids=lambda lib: lib.variant)
def test_shapes_and_read_only(lib: pr.PrimitiveLibrary) -> None:
    assert lib.n_actions == pr.N_PRIMITIVES == 30
    assert len(lib.names) == len(set(lib.names)) == 30
    for arr in (lib.airspeed_m_s, lib.vs_m_s, lib.bank_rad, lib.heading_change_rad):
        assert arr.shape == (30,)
    assert lib.controls.shape == (30, 3)
    assert lib.rel_samples.shape == (30, pr.N_SAMPLES, 6) == (30, 20, 6)
    np.testing.assert_array_equal(lib.controls, np.stack([lib.airspeed_m_s, lib.vs_m_s, lib.bank_rad], -1))
    with pytest.raises(ValueError):
        lib.rel_samples[0, 0, 0] = 1.0
    with pytest.raises(ValueError):
        lib.controls[0, 0] = 1.0
    assert pr.DURATION_S == 20 and pr.SAMPLE_DT_S == 1.0
    np.testing.assert_array_equal(lib.sample_times_s, np.arange(1.0, 21.0))


def test_action_order_is_speed_major_then_vs_then_turn() -> None:
    for speed_i, kt in enumerate((70, 90)):
        for vs_i, fpm in enumerate((0, 500, -500)):
            for turn_i, turn in enumerate(("S0", "L45", "R45", "L90", "R90")):
                a = pr.action_index(speed_i, vs_i, turn_i)
                assert a == 15 * speed_i + 5 * vs_i + turn_i
                vs_label = "0" if fpm == 0 else f"{fpm:+d}"
                assert PAPER.names[a] == f"{kt}kt/{vs_label}fpm/{turn}"
                assert PAPER.airspeed_m_s[a] == pytest.approx(kt * KT_TO_M_S)
                assert PAPER.vs_m_s[a] == pytest.approx(fpm * FPM_TO_M_S)
                # Both variants agree on what an index means: speed, vs and turn direction.
                assert AUTHORS.airspeed_m_s[a] == PAPER.airspeed_m_s[a]
                assert AUTHORS.vs_m_s[a] == PAPER.vs_m_s[a]
                assert np.sign(AUTHORS.heading_change_rad[a]) == np.sign(PAPER.heading_change_rad[a])
    assert PAPER.names[pr.action_index(0, 1, 1)] == "70kt/+500fpm/L45"
    assert PAPER.index("90kt/-500fpm/R90") == 29
    assert AUTHORS.names[1] == "70kt/0fpm/L7bank"
    with pytest.raises(ConfigError):
        PAPER.index("70kt/0fpm/L7bank")
    with pytest.raises(ValueError):
        pr.action_index(2, 0, 0)


def test_paper_bank_angles_match_the_design() -> None:
    # The paper's library: about 8 and 16 deg at 70 kt, 10 and 20 deg at 90 kt (level flight), left turns negative.
    for speed_i, small, large in ((0, 8.0, 16.0), (1, 10.0, 20.0)):
        banks = np.degrees(PAPER.bank_rad[[pr.action_index(speed_i, 0, t) for t in range(5)]])
        assert banks[0] == 0.0
        assert banks[1] == pytest.approx(-small, abs=0.6) and banks[2] == pytest.approx(small, abs=0.6)
        assert banks[3] == pytest.approx(-large, abs=0.6) and banks[4] == pytest.approx(large, abs=0.6)
    # And exactly the coordinated-turn bank: tan(phi) = v2D * chi_dot / g.
    v2d = np.sqrt(PAPER.airspeed_m_s**2 - PAPER.vs_m_s**2)
    rate = PAPER.heading_change_rad / pr.DURATION_S
    np.testing.assert_allclose(np.tan(PAPER.bank_rad), -v2d * rate / G_M_S2, rtol=0, atol=1e-14)


def test_paper_heading_change_is_exact_at_20_s() -> None:
    want_deg = np.tile([0.0, 45.0, -45.0, 90.0, -90.0], 6)
    np.testing.assert_array_equal(PAPER.heading_change_rad, np.radians(want_deg))
    final = PAPER.rel_samples[:, -1, CHI]
    assert np.max(np.abs(final - np.radians(want_deg))) < 1e-12
    # Headings change linearly in time.
    t = np.arange(1, 21)
    want = np.radians(want_deg)[:, None] * t / 20
    assert np.max(np.abs(PAPER.rel_samples[..., CHI] - want)) < 1e-12


def test_authors_heading_changes() -> None:
    # The authors' library: bank 7 / 15 deg gives about 38 / 84 deg of turn at 70 kt and 30 / 65 deg at 90 kt.
    np.testing.assert_allclose(np.degrees(AUTHORS.bank_rad[:5]), [0, -7, 7, -15, 15], atol=1e-12)
    for speed_i, small, large in ((0, 38.0, 84.0), (1, 30.0, 65.0)):
        turns = np.degrees(AUTHORS.heading_change_rad[[pr.action_index(speed_i, 0, t) for t in range(5)]])
        np.testing.assert_allclose(turns, [0, small, -small, large, -large], atol=0.7)
    final = AUTHORS.rel_samples[:, -1, CHI]
    assert np.max(angle_diff(final, AUTHORS.heading_change_rad)) < 1e-12


def test_primitive_geometry_from_first_principles() -> None:
    v = 70 * KT_TO_M_S
    straight = PAPER.rel_samples[pr.action_index(0, 0, 0)]
    np.testing.assert_allclose(straight[:, X], v * np.arange(1, 21), atol=1e-9)
    np.testing.assert_allclose(straight[:, [Y, Z, CHI]], 0.0, atol=1e-12)
    # A 90-degree left turn over 20 s is a quarter circle of radius v / omega: it ends at (R, R).
    left90 = PAPER.rel_samples[pr.action_index(0, 0, 3)]
    radius = v / (math.pi / 2 / 20)
    np.testing.assert_allclose(left90[-1, [X, Y]], [radius, radius], atol=1e-9)
    right90 = PAPER.rel_samples[pr.action_index(0, 0, 4)]
    np.testing.assert_allclose(right90[-1, [X, Y]], [radius, -radius], atol=1e-9)
    climb = PAPER.rel_samples[pr.action_index(1, 1, 0)]
    np.testing.assert_allclose(climb[:, Z], 2.54 * np.arange(1, 21), atol=1e-9)
    np.testing.assert_allclose(climb[:, VS], 2.54, atol=1e-12)
    # In a climb the ground-plane speed is sqrt(v^2 - vs^2).
    v90 = 90 * KT_TO_M_S
    assert climb[-1, X] == pytest.approx(20 * math.sqrt(v90**2 - 2.54**2), abs=1e-9)
    descend = PAPER.rel_samples[pr.action_index(1, 2, 0)]
    assert descend[-1, Z] == pytest.approx(-50.8, abs=1e-9)


def test_rel_samples_come_from_propagate() -> None:
    for lib in LIBS:
        for a in (0, 7, 13, 29):
            origin = np.array([0.0, 0.0, 0.0, 0.0, lib.airspeed_m_s[a], lib.vs_m_s[a]])
            np.testing.assert_array_equal(lib.rel_samples[a], propagate(origin, lib.controls[a], 20, 1.0))


def test_build_library() -> None:
    assert pr.build_library("paper") is PAPER
    assert pr.build_library("authors") is AUTHORS
    assert pr.build_library() is PAPER
    with pytest.raises(ConfigError, match="paper, authors"):
        pr.build_library("mine")


def test_library_validates_shapes() -> None:
    with pytest.raises(ValueError, match="rel_samples"):
        pr.PrimitiveLibrary(
            variant="x",
            names=("a",),
            airspeed_m_s=np.ones(1),
            vs_m_s=np.zeros(1),
            bank_rad=np.zeros(1),
            controls=np.ones((1, 3)),
            heading_change_rad=np.zeros(1),
            rel_samples=np.zeros((1, 10, 6)),
        )


# --- rollouts -----------------------------------------------------------------------------------------------

state_strategy = st.tuples(
    st.floats(-20_000, 20_000),
    st.floats(-20_000, 20_000),
    st.floats(0, 3000),
    st.floats(-4 * math.pi, 4 * math.pi),
    st.floats(20, 60),
    st.floats(-5, 5),
)


def reference_rollout(lib: pr.PrimitiveLibrary, states: np.ndarray, wind: np.ndarray | None) -> np.ndarray:
    """Propagate every primitive from every state with core.kinematic.propagate: (B, 6) -> (B, A, 20, 6)."""
    b = states.shape[0]
    s = np.broadcast_to(states[:, None, :], (b, lib.n_actions, 6))
    c = np.broadcast_to(lib.controls[None], (b, lib.n_actions, 3))
    w = None if wind is None else np.broadcast_to(np.asarray(wind).reshape(-1, 1, 2), (b, lib.n_actions, 2))
    return propagate(s, c, pr.N_SAMPLES, pr.SAMPLE_DT_S, w)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(state_strategy, min_size=1, max_size=4),
    st.sampled_from(LIBS),
    st.one_of(st.none(), hnp.arrays(np.float64, (2,), elements=st.floats(-15, 15))),
)
def test_rollout_equals_propagate(states_list: list, lib: pr.PrimitiveLibrary, wind: np.ndarray | None) -> None:
    states = np.array(states_list, dtype=float)
    got = lib.rollout(states, wind)
    assert got.shape == (len(states), 30, 20, 6)
    assert_states_close(got, reference_rollout(lib, states, wind))
    assert np.all((got[..., CHI] >= -math.pi) & (got[..., CHI] < math.pi))


def test_rollout_with_per_state_wind() -> None:
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(-5000, 5000, (5, 3)), rng.uniform(-3, 3, 5), np.full(5, 40.0), np.zeros(5)])
    wind = rng.uniform(-10, 10, (5, 2))
    got = PAPER.rollout(states, wind)
    assert_states_close(got, reference_rollout(PAPER, states, wind))
    # Wind adds wind * t to the still-air positions.
    still = PAPER.rollout(states)
    t = np.arange(1, 21)
    shift = np.broadcast_to(wind[:, None, None, :] * t[:, None], got[..., :2].shape)
    np.testing.assert_allclose(got[..., :2] - still[..., :2], shift, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="wind"):
        PAPER.rollout(states, np.zeros(3))


def test_rollout_leading_shapes_and_validation() -> None:
    s = np.array([100.0, 200.0, 500.0, 1.0, 40.0, 0.0])
    assert PAPER.rollout(s).shape == (30, 20, 6)
    assert PAPER.rollout(np.stack([[s, s], [s, s]])).shape == (2, 2, 30, 20, 6)
    with pytest.raises(ValueError, match="last axis"):
        PAPER.rollout(np.zeros((2, 5)))


def test_rollout_one_matches_rollout() -> None:
    s = np.array([-3000.0, 1500.0, 700.0, 2.5, 46.0, 1.0])
    all_ = PAPER.rollout(s[None], np.array([3.0, -2.0]))
    for a in range(30):
        np.testing.assert_array_equal(PAPER.rollout_one(s, a, np.array([3.0, -2.0])), all_[0, a])
    assert PAPER.rollout_one(s, np.int64(4)).shape == (20, 6)
    for bad in (-1, 30):
        with pytest.raises(ValueError, match="action"):
            PAPER.rollout_one(s, bad)
    with pytest.raises(TypeError):
        PAPER.rollout_one(s, 1.5)  # type: ignore[arg-type]


def test_chaining_two_45_degree_turns_is_one_90_degree_turn() -> None:
    left45 = pr.action_index(0, 0, 1)
    s0 = np.array([200.0, -400.0, 600.0, 3.0, 36.0, 0.0])  # near +pi: the result must wrap
    first = PAPER.rollout_one(s0, left45)
    second = PAPER.rollout_one(first[-1], left45)
    # The true heading is carried from the last sample (not from the chord of the samples).
    assert abs(float(wrap_course_rad(second[-1, CHI] - s0[CHI])) - math.pi / 2) < 1e-12
    assert -math.pi <= second[-1, CHI] < math.pi
    chained = np.concatenate([first, second])
    assert_states_close(chained, propagate(s0, PAPER.controls[left45], 40, 1.0))


def test_a_smaller_library_rolls_out_the_same() -> None:
    sub = pr.PrimitiveLibrary(
        variant="sub",
        names=PAPER.names[:3],
        airspeed_m_s=PAPER.airspeed_m_s[:3],
        vs_m_s=PAPER.vs_m_s[:3],
        bank_rad=PAPER.bank_rad[:3],
        controls=PAPER.controls[:3],
        heading_change_rad=PAPER.heading_change_rad[:3],
        rel_samples=PAPER.rel_samples[:3],
    )
    s = np.array([[0.0, 0.0, 500.0, 0.5, 40.0, 0.0]])
    np.testing.assert_array_equal(sub.rollout(s), PAPER.rollout(s)[:, :3])


# --- fitted to an airframe ----------------------------------------------------------------------------------

#: ArduPilot's default SITL plane (Tools/autotest/models/plane.parm), TECS limits at ArduPlane's defaults.
SITL_PLANE = {"AIRSPEED_MIN": 10.0, "AIRSPEED_CRUISE": 22.0, "AIRSPEED_MAX": 30.0, "ROLL_LIMIT_DEG": 65.0}


def test_the_cessna_library_is_kept_for_the_cessna_and_a_small_plane_gets_one_fitted_to_it() -> None:
    assert pr.library_for(CESSNA_172) is pr.paper_library()
    assert pr.c172_fits(CESSNA_172) == ""
    small = Airframe.from_params(SITL_PLANE, "the SITL plane")
    assert (small.climb_max_m_s, small.sink_max_m_s) == (5.0, 5.0)  # ArduPlane's defaults when not reported
    assert pr.c172_fits(small) == "90 kt (46.3 m/s) is above its AIRSPEED_MAX 30 m/s"
    lib = pr.library_for(small)
    paper = pr.paper_library()
    assert lib.variant == "paper@the SITL plane" and lib.n_actions == paper.n_actions
    # the same structure, index for index: two speeds, level/climb/descent, straight/45/90 over 20 s
    np.testing.assert_allclose(lib.heading_change_rad, paper.heading_change_rad)
    np.testing.assert_allclose(np.sign(lib.vs_m_s), np.sign(paper.vs_m_s))
    assert [n.split("/", 1)[1] for n in lib.names] == [n.split("/", 1)[1] for n in paper.names]
    fast, slow = 22.0, 22.0 * 70.0 / 90.0
    np.testing.assert_allclose(lib.airspeed_m_s, np.repeat([slow, fast], 15))
    assert lib.names[0].startswith("33kt/") and lib.names[15].startswith("43kt/")
    assert np.all(np.abs(lib.vs_m_s) <= 500.0 * FPM_TO_M_S + 1e-12)
    assert np.degrees(np.abs(lib.bank_rad).max()) <= 0.9 * 65.0
    # inside the envelope, with the stall margin
    assert lib.airspeed_m_s.min() >= 1.25 * small.airspeed_min_m_s and lib.airspeed_m_s.max() <= 30.0
    # its primitives are as the kinematic model flies them
    np.testing.assert_allclose(lib.rel_samples, propagate(_origins(lib), lib.controls, pr.N_SAMPLES, 1.0))
    assert pr.scaled_steps(45, lib) == math.ceil(45 * paper.airspeed_m_s.mean() / lib.airspeed_m_s.mean())
    assert pr.scaled_steps(45, paper) == 45


def _origins(lib: pr.PrimitiveLibrary) -> np.ndarray:
    origin = np.zeros((lib.n_actions, 6))
    origin[:, V], origin[:, VS] = lib.airspeed_m_s, lib.vs_m_s
    return origin


def test_slow_climbers_get_gentler_climbs_and_an_envelope_without_room_is_refused() -> None:
    lazy = Airframe.from_params({**SITL_PLANE, "TECS_CLMB_MAX": 1.5, "TECS_SINK_MAX": 4.0})
    lib = pr.airframe_library(lazy)
    np.testing.assert_allclose(np.abs(lib.vs_m_s).max(), 0.9 * 1.5)
    assert lib.names[5] == f"33kt/+{0.9 * 1.5 / FPM_TO_M_S:.0f}fpm/S0"
    with pytest.raises(ConfigError, match="leaves no room for two primitive speeds"):
        pr.airframe_library(Airframe.from_params({**SITL_PLANE, "AIRSPEED_MIN": 17.0}))
    with pytest.raises(ConfigError, match="needs 10 degrees of bank, its ROLL_LIMIT_DEG is 8"):
        pr.airframe_library(Airframe.from_params({**SITL_PLANE, "ROLL_LIMIT_DEG": 8.0}))
    with pytest.raises(ConfigError, match="cannot be flown by the vehicle: 90 kt"):
        pr.library_for(Airframe.from_params(SITL_PLANE), "c172")
    with pytest.raises(ConfigError, match="did not report AIRSPEED_MAX"):
        Airframe.from_params({k: v for k, v in SITL_PLANE.items() if k != "AIRSPEED_MAX"})
    with pytest.raises(ConfigError, match="is not below AIRSPEED_MAX"):
        Airframe.from_params({**SITL_PLANE, "AIRSPEED_MIN": 30.0})
    with pytest.raises(ConfigError, match="finite positive"):
        Airframe.from_params({**SITL_PLANE, "ROLL_LIMIT_DEG": math.nan})


# --- the runway lattice and the centre-line intercept -------------------------------------------------------

LATTICE = pr.paper_library().on_runway_lattice()
R26_FINAL = pr.paper_library().on_runway_lattice(airfield.Scenario("N", "R26"))
LATTICE_RAD = math.radians(pr.LATTICE_DEG)


def _lattice_reference(lib: pr.PrimitiveLibrary, states: np.ndarray) -> np.ndarray:
    """Every primitive from every state by core.kinematic.propagate, each with the bank that turns it by its own
    heading change (``heading_changes``) in 20 s: (B, 6) -> (B, A, 20, 6)."""
    delta = lib.heading_changes(states)  # (B, A)
    v = np.broadcast_to(lib.airspeed_m_s, delta.shape)
    vs = np.broadcast_to(lib.vs_m_s, delta.shape)
    controls = np.stack([v, vs, bank_for_turn_rate(v, vs, delta / pr.DURATION_S)], axis=-1)
    s = np.broadcast_to(states[:, None, :], delta.shape + (6,))
    return propagate(s, controls, pr.N_SAMPLES, pr.SAMPLE_DT_S)


@settings(max_examples=40, deadline=None)
@given(st.lists(state_strategy, min_size=1, max_size=4), st.sampled_from([LATTICE, R26_FINAL]))
def test_lattice_rollouts_fly_each_primitives_own_turn_and_end_on_the_lattice(states_list: list,
                                                                             lib: pr.PrimitiveLibrary) -> None:
    states = np.array(states_list, dtype=float)
    got = lib.rollout(states)
    assert_states_close(got, _lattice_reference(lib, states), tol=1e-6)  # a micrometre: courses within 1e-9 rad of
    # the lattice are taken as on it
    delta = lib.heading_changes(states)
    # on the lattice alone within half a lattice step of the nominal change; a final's intercept adds at most
    # INTERCEPT_MAX_DEG, and only to the primitives aiming at the landing course (a state on the centre line near
    # the threshold, say)
    lattice = dataclasses.replace(lib, final=None).heading_changes(states)
    assert np.all(np.abs(lattice - lib.heading_change_rad) <= LATTICE_RAD / 2 + 1e-9)
    extra = delta - lattice
    assert np.all(np.abs(extra) <= math.radians(pr.INTERCEPT_MAX_DEG) + 1e-9)
    if lib.final is not None:
        aiming = np.abs(wrap_course_rad(states[:, None, CHI] + lattice - lib.final[0])) < 1e-6
        assert np.all(extra[~aiming] == 0.0)
    else:  # an end course on the lattice
        ends = (states[:, None, CHI] + delta) / LATTICE_RAD
        np.testing.assert_allclose(ends, np.round(ends), atol=1e-9)
        # the straight primitives go to the nearest lattice course; the turns 45 / 90 degrees on from it
        nearest = LATTICE_RAD * np.round(states[:, CHI] / LATTICE_RAD)
        for a in range(lib.n_actions):
            want = nearest + lib.heading_change_rad[a]
            np.testing.assert_allclose(wrap_course_rad(states[:, CHI] + delta[:, a] - want), 0.0, atol=1e-9)


def test_on_the_lattice_the_primitives_are_the_papers() -> None:
    on = np.array([[500.0, -700.0, 600.0, k * LATTICE_RAD, 40.0, 0.0] for k in range(-4, 4)])
    np.testing.assert_array_equal(LATTICE.heading_changes(on), np.broadcast_to(PAPER.heading_change_rad, (8, 30)))
    assert LATTICE.relative(on) is LATTICE.rel_samples  # no arcs computed for states on the lattice
    assert_states_close(LATTICE.rollout(on), PAPER.rollout(on))
    # an unlatticed library never snaps
    off = on + np.array([0, 0, 0, 0.3, 0, 0])
    np.testing.assert_array_equal(PAPER.heading_changes(off), np.broadcast_to(PAPER.heading_change_rad, (8, 30)))
    # the runway heading itself is on the lattice: a straight primitive from 18 degrees off it turns onto it
    start = np.array([-3000.0, 0.0, 600.0, math.radians(18.1), 46.0, 0.0])
    straight = pr.action_index(1, 0, 0)
    assert LATTICE.rollout_one(start, straight)[-1, CHI] == pytest.approx(0.0, abs=1e-12)


def test_the_intercept_turns_onto_the_centre_line_and_stays_on_it() -> None:
    left90 = pr.action_index(0, 2, 3)  # 70 kt, descending, large left: base to final for runway 26
    straight = pr.action_index(0, 2, 0)

    def fly(lib: pr.PrimitiveLibrary, start: np.ndarray, actions: list[int]) -> np.ndarray:
        samples = [start[None]]
        for a in actions:
            samples.append(lib.rollout_one(samples[-1][-1], a))
        return np.concatenate(samples)

    for offset in (-450.0, -200.0, 0.0, 150.0, 400.0):
        # on base toward +y, 2.5 km out, ``offset`` m beside the centre line
        base = np.array([airfield.RUNWAY_LENGTH_M + 2500.0, offset, 550.0, math.pi / 2, 36.0, -2.54])
        path = fly(R26_FINAL, base, [left90, *[straight] * 5])
        # never more than INTERCEPT_MAX_DEG off the landing course after the turn, and on the centre line,
        # aligned, within three more primitives (a turn begun on the centre line cannot end on it; one begun
        # 400 m north of it, turning north, is still 70 m off then)
        assert np.all(np.abs(wrap_course_rad(path[20:, CHI] - math.pi)) <= math.radians(pr.INTERCEPT_MAX_DEG) + 1e-9)
        settled = 80 if offset < 300 else 100
        assert np.all(np.abs(path[settled:, Y]) < 20.0), (offset, path[settled:, Y])
        assert np.all(np.abs(wrap_course_rad(path[settled:, CHI] - math.pi)) < math.radians(5.0))
        # the plain lattice turn ends about a turn radius (460 m) beyond where it started
        plain = fly(LATTICE, base, [left90, straight])
        assert plain[-1, Y] == pytest.approx(offset + math.sqrt(36.0**2 - 2.54**2) * 40.0 / math.pi, abs=1.0)
    # far beside the centre line, or past the threshold, or aiming elsewhere: the lattice turn unchanged
    for state in ([airfield.RUNWAY_LENGTH_M + 2500.0, -1500.0, 550.0, math.pi / 2, 36.0, 0.0],
                  [airfield.RUNWAY_LENGTH_M - 400.0, -300.0, 550.0, math.pi / 2, 36.0, 0.0],
                  [airfield.RUNWAY_LENGTH_M + 2500.0, -300.0, 550.0, 0.0, 36.0, 0.0]):
        np.testing.assert_allclose(R26_FINAL.heading_changes(np.array(state)),
                                   LATTICE.heading_changes(np.array(state)), atol=1e-12)
    # a runway 08 landing intercepts its own centre line, toward +x
    r08 = pr.paper_library().on_runway_lattice(airfield.Scenario("S", "R08"))
    base08 = np.array([-2500.0, -300.0, 550.0, math.pi / 2, 36.0, -2.54])
    path = fly(r08, base08, [pr.action_index(0, 2, 4), straight, straight, straight])  # large right onto final
    assert np.all(np.abs(path[80:, Y]) < 20.0) and abs(path[-1, CHI]) < math.radians(3.0)


def test_a_lattice_setpoint_flies_the_courses_heading_change_from_the_heading() -> None:
    # a crab of 6 degrees (course right of heading) is kept: the target course lands on the lattice
    state = AircraftState(time_s=0.0, x_m=-4000.0, y_m=2000.0, alt_m_msl=600.0, course_rad=math.radians(40.0),
                          heading_rad=math.radians(46.0), airspeed_m_s=46.3, groundspeed_m_s=44.0, vs_m_s=0.0)
    for a in range(30):
        sp = LATTICE.setpoint(a, state)
        change = LATTICE.heading_changes(state.vector())[a]
        assert sp.heading_deg == pytest.approx(float(airfield.course_to_bearing_deg(state.heading_rad + change)))
        course_after = state.course_rad + change
        assert course_after / LATTICE_RAD == pytest.approx(round(course_after / LATTICE_RAD), abs=1e-9)
    with pytest.raises(ValueError, match="lattice"):
        dataclasses.replace(PAPER, final=(0.0, 0.0))
    with pytest.raises(ValueError, match="lattice_rad"):
        dataclasses.replace(PAPER, lattice_rad=-1.0)


# --- tracking a primitive -----------------------------------------------------------------------------------


def _tracked_state(path_state: np.ndarray, crab_rad: float = 0.0) -> AircraftState:
    s = AircraftState.from_vector(path_state)
    return s.replace(heading_rad=s.course_rad + crab_rad)


@settings(max_examples=60, deadline=None)
@given(chi0=st.floats(-math.pi, math.pi), action=st.integers(0, 29), k=st.integers(0, 14),
       crab=st.floats(-0.2, 0.2))
def test_on_its_path_the_tracking_heading_is_the_chord_to_the_point_ahead(chi0: float, action: int, k: int,
                                                                          crab: float) -> None:
    # a constant-rate turn from course a to course b: the chord between two of its points points at (a + b) / 2
    s0 = np.array([100.0, -200.0, 700.0, chi0, float(PAPER.airspeed_m_s[action]), float(PAPER.vs_m_s[action])])
    path = PAPER.rollout_one(s0, action)
    final = PAPER.setpoint(action, AircraftState.from_vector(s0))
    here = path[k - 1] if k else s0  # on the path, k s into it
    sp = pr.tracking_setpoint(s0, path, float(k), _tracked_state(here, crab), final)
    rate = float(PAPER.heading_change_rad[action]) / pr.DURATION_S
    chord = chi0 + rate * (k + pr.TRACK_LOOKAHEAD_S / 2.0)
    want = float(airfield.course_to_bearing_deg(chord + crab))
    assert abs((sp.heading_deg - want + 180.0) % 360.0 - 180.0) < 0.05
    # the altitude is the path's one lookahead ahead; speed and climb rate stay the primitive's
    assert sp.alt_m_msl == pytest.approx(s0[Z] + PAPER.vs_m_s[action] * (k + pr.TRACK_LOOKAHEAD_S), abs=1e-6)
    assert (sp.airspeed_m_s, sp.climb_rate_m_s) == (final.airspeed_m_s, final.climb_rate_m_s)
    assert sp.max_centripetal_m_s2 == max(pr.TRACK_ACCEL_MARGIN * final.max_centripetal_m_s2,
                                          pr.DEFAULT_CENTRIPETAL_M_S2)


def test_tracking_steers_back_to_the_path_and_never_aims_behind() -> None:
    s0 = np.array([0.0, 0.0, 700.0, 0.0, 46.3, 0.0])  # flying +x
    straight = pr.action_index(1, 0, 0)
    path = PAPER.rollout_one(s0, straight)
    final = PAPER.setpoint(straight, AircraftState.from_vector(s0))
    on = AircraftState.from_vector(path[9])
    # 100 m right of the path (-y when flying +x): the heading turns left of the course (a smaller bearing)
    right = pr.tracking_setpoint(s0, path, 10.0, on.replace(y_m=on.y_m - 100.0), final)
    left = pr.tracking_setpoint(s0, path, 10.0, on.replace(y_m=on.y_m + 100.0), final)
    along = float(airfield.course_to_bearing_deg(0.0))
    assert 0.0 < (along - right.heading_deg) % 360.0 < 90.0
    assert 0.0 < (left.heading_deg - along) % 360.0 < 90.0
    # 15 s ahead of its schedule (a faster aircraft): the aim is still ahead of it, not back along the path
    ahead = AircraftState.from_vector(path[-1])
    sp = pr.tracking_setpoint(s0, path, 5.0, ahead, final)
    assert abs((sp.heading_deg - along + 180.0) % 360.0 - 180.0) < 1.0


def test_tracking_altitudes_stay_between_the_start_and_the_primitives_end() -> None:
    # a descent that the floor cuts short: the setpoints never go below the floor the primitive's setpoint keeps
    low = airfield.FIELD_ELEVATION_M + airfield.MIN_TARGET_HEIGHT_M + 20.0
    s0 = np.array([0.0, 0.0, low, 0.0, 36.0, 0.0])
    descent = pr.action_index(0, 2, 0)
    path = PAPER.rollout_one(s0, descent)
    final = PAPER.setpoint(descent, AircraftState.from_vector(s0))
    assert final.alt_m_msl == pytest.approx(airfield.FIELD_ELEVATION_M + airfield.MIN_TARGET_HEIGHT_M)
    alts = [pr.tracking_setpoint(s0, path, float(k), AircraftState.from_vector(path[k - 1] if k else s0),
                                 final).alt_m_msl for k in range(20)]
    assert min(alts) == pytest.approx(final.alt_m_msl) and max(alts) <= low
    assert np.all(np.diff(alts) <= 1e-9)
    # a climb flown from a steeper one (a take-off at 10 m/s): above its path, it is still asked to climb at the
    # primitive's rate, not to level off until the path catches up (a climb-out rule wants it climbing)
    s0 = np.array([0.0, 0.0, 420.0, 0.0, 36.0, 10.0])
    climb = pr.action_index(0, 1, 0)
    path = PAPER.rollout_one(s0, climb)
    final = PAPER.setpoint(climb, AircraftState.from_vector(s0))
    for k, above in ((2, 15.0), (10, 30.0), (18, 60.0)):
        here = AircraftState.from_vector(path[k - 1]).replace(alt_m_msl=float(path[k - 1, Z]) + above)
        sp = pr.tracking_setpoint(s0, path, float(k), here, final)
        assert sp.alt_m_msl == pytest.approx(here.alt_m_msl + final.climb_rate_m_s * pr.TRACK_LOOKAHEAD_S)
    with pytest.raises(ValueError, match="path"):
        pr.tracking_setpoint(s0, path[:1], 0.0, AircraftState.from_vector(s0), final)


def test_an_autopilot_given_the_tracking_setpoints_flies_the_predicted_path() -> None:
    # The project's own autopilot (it rolls into a turn at 15 deg/s, so it starts the turn late): a 90-degree
    # turn flown from its one setpoint ends about 40 m from where the planner predicts it; with the setpoint
    # renewed every 2 s toward the path, within a quarter of that.
    from mav.plane import with_altitude_lead
    from sim.kinematic_backend import KinematicBackend

    def end_error(action: int, tracked: bool) -> float:
        s0 = np.array([0.0, 0.0, 700.0, 0.3, float(PAPER.airspeed_m_s[action]), 0.0])
        start = AircraftState.from_vector(s0)
        path = PAPER.rollout_one(s0, action)
        final = PAPER.setpoint(action, start)
        backend = KinematicBackend()
        state = backend.reset(start, with_altitude_lead(final, start.alt_m_msl))
        for k in range(1, 11):
            for _ in range(20):
                state = backend.step(0.1)
            if tracked and k < 10:
                backend.command(with_altitude_lead(pr.tracking_setpoint(s0, path, 2.0 * k, state, final),
                                                   state.alt_m_msl))
        return math.hypot(state.x_m - path[-1, X], state.y_m - path[-1, Y])

    for action in (pr.action_index(1, 0, 3), pr.action_index(1, 1, 4)):
        once, tracked = end_error(action, False), end_error(action, True)
        assert once > 30.0
        assert tracked < 0.25 * once, (once, tracked)
