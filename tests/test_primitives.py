"""Tests of planner.primitives: the library as data, its order, its geometry, and rollouts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from core.airframe import CESSNA_172, Airframe
from core.angles import wrap_course_rad
from core.errors import ConfigError
from core.kinematic import CHI, VS, V, X, Y, Z, propagate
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
