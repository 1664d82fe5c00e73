"""The search's shaping of the rules' robustness (planner.shaping, planner.stl.stages): stage prefixes are exact
STL (rtamt agrees), the credit does not saturate and is continuous, completing a stage raises H, a child that
meets an event is scored on its samples up to the event, and a violated landing is not a win (but beats running
out of time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import airfield
from core.errors import ConfigError
from planner.demos import store
from planner.demos.tracks import read_tracks
from planner.policy import HeuristicPolicy, ProgressValue
from planner.primitives import build_library
from planner.rules import LeafBank, load_rules, parse_rules
from planner.search import OUT_OF_TIME, Search, SearchConfig, _up_to_event
from planner.shaping import Shaping, credit
from planner.stl import compile_formula, parse_formula, rtamt_robustness
from planner.stl.stages import exact_when_padded, n_stages, stage_prefixes

SIGNALS = ("a", "b", "c", "d")
LIB = build_library()


def test_stage_prefixes_of_a_sequenced_eventuality() -> None:
    f = parse_formula("eventually(a and always(d) and eventually(b and eventually(always(c))))", SIGNALS)
    assert n_stages(f) == 3
    texts = [str(p) for p in stage_prefixes(f)]
    assert texts[0] == "eventually(((a >= 0.0) and always((d >= 0.0))))"
    assert texts[1] == "eventually((((a >= 0.0) and always((d >= 0.0))) and eventually((b >= 0.0))))"
    assert texts[2] == str(f)
    # a guard beside the chain is part of every prefix
    g = parse_formula("always(a -> always(d)) and eventually(a and eventually(b and eventually(c)))", SIGNALS)
    assert n_stages(g) == 3
    texts = [str(p) for p in stage_prefixes(g)]
    assert texts[0] == "(always(((a >= 0.0) -> always((d >= 0.0)))) and eventually((a >= 0.0)))"
    assert texts[1] == ("(always(((a >= 0.0) -> always((d >= 0.0)))) and "
                        "eventually(((a >= 0.0) and eventually((b >= 0.0)))))")
    assert texts[2] == str(g)
    for text in ("always(a and eventually(b))", "eventually(a) and eventually(b)", "eventually(a) or eventually(b)",
                 "(a -> eventually(b))", "a"):
        one = parse_formula(text, SIGNALS)
        assert n_stages(one) == 1 and [str(p) for p in stage_prefixes(one)] == [str(one)]
    assert exact_when_padded(f) and exact_when_padded(parse_formula("eventually(always[0,5](a))", SIGNALS))
    assert not exact_when_padded(parse_formula("eventually(eventually[2,5](a))", SIGNALS))


@st.composite
def chains(draw: st.DrawFn) -> str:
    """Random sequenced eventualities: eventually(atom [and always(atom)] [and eventually(...)]), 1-4 deep, with or
    without a guard always(atom -> ...) beside them."""
    def atom() -> str:
        sig = draw(st.sampled_from(SIGNALS))
        return draw(st.sampled_from([sig, f"({sig} >= 0.5)", f"({sig} <= -1)", f"(abs({sig}) <= 2)"]))

    depth = draw(st.integers(1, 4))
    inner = draw(st.sampled_from([atom(), f"always({atom()})", f"always[0,{draw(st.integers(0, 3))}]({atom()})"]))
    text = f"eventually({inner})"
    for _ in range(depth - 1):
        guard = f" and always({atom()})" if draw(st.booleans()) else ""
        text = f"eventually({atom()}{guard} and {text})"
    if draw(st.booleans()):  # a guard beside the chain, at the top
        text = f"always({atom()} -> always[0,{draw(st.integers(0, 3))}]({atom()})) and {text}"
    return text


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chains(), st.integers(8, 40), st.integers(0, 2**31 - 1))
def test_every_stage_prefix_agrees_with_rtamt(text: str, length: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    signals = {k: rng.uniform(-3, 3, length) for k in SIGNALS}
    for prefix in stage_prefixes(parse_formula(text, SIGNALS)):
        compiled = compile_formula(str(prefix), SIGNALS)
        ours = float(compiled.robustness({k: signals[k] for k in compiled.signal_names}))
        ref = rtamt_robustness(str(prefix), {k: signals[k] for k in compiled.signal_names})
        assert ours == pytest.approx(ref, abs=1e-9), str(prefix)


def _credit1(rho: float, scale: float) -> float:
    """``credit`` of one robustness value."""
    return float(credit(np.array(rho), scale))


def test_credit_keeps_a_gradient_far_away_and_is_continuous() -> None:
    scale = 300.0
    # Far away, where tanh(rho / 200 m) would read -1.0 for both, a kilometre still counts: credit decays like
    # scale / |rho| and its slope like scale / rho^2, never flattening to zero.
    far = credit(np.array([-10000.0, -9000.0]), scale)
    assert far[1] - far[0] > 0.003
    for r in (-1e4, -1e5, -1e6):
        assert _credit1(r, scale) * abs(r) / scale == pytest.approx(1.0, rel=2 * scale / abs(r))
        slope = (_credit1(r + 1.0, scale) - _credit1(r - 1.0, scale)) / 2.0
        assert slope > 0.0 and slope * r**2 / scale == pytest.approx(1.0, rel=3 * scale / abs(r))
    # 1 once the prefix holds, 1/2 at rho = -scale, in (0, 1] everywhere.
    np.testing.assert_array_equal(credit(np.array([0.0, 1e-12, 5.0, 1e9]), scale), 1.0)
    assert _credit1(-scale, scale) == pytest.approx(0.5)
    assert 0.0 < _credit1(-1e300, scale) < 1e-290
    # Continuous at 0: no jump between just below and at 0.
    for eps in (1e-9, 1e-3, 1.0):
        assert 1.0 - _credit1(-eps, scale) == pytest.approx(eps / scale, rel=max(2 * eps / scale, 1e-4))
    # Strictly increasing below 0, flat at 1 above; Lipschitz with constant 1 / scale (the slope at 0-).
    rho = np.linspace(-5000, 1000, 6001)
    d = np.diff(credit(rho, scale))
    assert np.all(d[rho[1:] <= 0.0] > 0.0) and np.all(d[rho[:-1] >= 0.0] == 0.0)
    assert np.max(np.abs(d)) <= 1.0 / scale + 1e-12
    # The scale broadcasts elementwise: a larger scale gives more credit for the same miss.
    np.testing.assert_allclose(credit(np.array([-300.0, -300.0]), np.array([300.0, 900.0])), [0.5, 0.75])


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e7, 1e7), st.floats(-1e7, 1e7), st.floats(1.0, 1e4))
def test_credit_is_monotone_in_rho(a: float, b: float, scale: float) -> None:
    lo, hi = sorted((a, b))
    c_lo, c_hi = _credit1(lo, scale), _credit1(hi, scale)
    assert 0.0 < c_lo <= c_hi <= 1.0
    if hi <= 0.0 and lo < hi:
        assert c_lo < c_hi or hi - lo < 1e-9 * max(1.0, abs(lo))  # strictly, up to rounding
    if lo >= 0.0:
        assert c_lo == c_hi == 1.0


@pytest.fixture(scope="module")
def demo_tracks(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[store.FlightInfo, np.ndarray]]:
    root = tmp_path_factory.mktemp("demos")
    demo = store.generate_demos(root, days=4, seed=5)
    by_key = {(t.source, t.aircraft): t for t in read_tracks(root / "processed_data")}
    out = []
    for f in demo.flights:
        if f.kind == "arrival":
            track = next(t for (src, a), t in by_key.items() if src.endswith(f.file) and a == f.aircraft)
            out.append((f, track.states()))
    return out


def test_completing_a_stage_raises_h_and_a_flown_pattern_ends_at_one(
        demo_tracks: list[tuple[store.FlightInfo, np.ndarray]]) -> None:
    """Along compliant landings of the pilot model: H of the trace so far jumps up (by about 2 / K) when the
    trace first satisfies each stage prefix, and is 1 once the whole rule holds; a rule-breaker never gets 1."""
    rules = load_rules()
    checked = 0
    for info, states in demo_tracks:
        landing = rules.compile_scenario(info.scenario).rules[0]
        shaping = Shaping.of([landing], 1000.0)
        k = len(landing.stages)
        ends = list(range(2, len(states) + 1, 5)) + [len(states)]
        by_term = np.array([[float(t.robustness(states[:n])) for t in landing.stages] for n in ends])  # (E, K)
        h = shaping.h(by_term.T)
        if info.intent != "compliant":
            assert h[-1] < 1.0
            continue
        assert h[-1] == pytest.approx(1.0)
        for stage in range(k):
            first = int(np.argmax(by_term[:, stage] > 0))
            assert by_term[first, stage] > 0 and first > 0
            assert h[first] > h[first - 1], (info, stage)
        checked += 1
    assert checked >= 10


def test_up_to_event_repeats_the_event_sample() -> None:
    kids = LIB.rollout(airfield.start_state("SW")[None, :])  # (1, A, 20, 6)
    at = np.full((1, LIB.n_actions), -1)
    at[0, 3] = 7
    out, src = _up_to_event(kids, at)
    np.testing.assert_array_equal(out[0, 3, :8], kids[0, 3, :8])
    assert np.all(out[0, 3, 8:] == kids[0, 3, 7])
    np.testing.assert_array_equal(np.delete(out, 3, axis=1), np.delete(kids, 3, axis=1))
    assert src is not None  # which sample each repeats: the traffic is taken at the same times
    np.testing.assert_array_equal(src[0, 3], np.minimum(np.arange(20), 7))
    np.testing.assert_array_equal(np.delete(src, 3, axis=1), np.broadcast_to(np.arange(20), (1, LIB.n_actions - 1, 20)))
    no_event, none = _up_to_event(kids, np.full((1, LIB.n_actions), -1))
    assert no_event is kids and none is None


def _landing_search(text: str, config: SearchConfig) -> tuple[Search, np.ndarray]:
    """A landing 300 m short of the runway 26 box, aligned and low: some children reach R26 within 20 s."""
    ruleset = parse_rules(text, "test.toml")
    sc = airfield.Scenario("E", "R26")
    rules = ruleset.compile_scenario(sc).rules
    start = np.array([airfield.RUNWAY_LENGTH_M + 1200.0, 0.0, airfield.FIELD_ELEVATION_M + 100.0, -math.pi,
                      36.0, 0.0])
    return Search(sc, HeuristicPolicy(LIB), ProgressValue(), LIB, rules, config), start


RULES_NEAR = """
[regions.near]
x_m = [2000, 3000]
y_m = [-300, 300]
agl_m = [0, 400]
[rules.stay]
applies_to = "landing"
formula = "always(near)"
"""


def test_an_event_child_is_scored_on_its_samples_up_to_the_event() -> None:
    search, start = _landing_search(RULES_NEAR, SearchConfig(simulations=30))
    res = search.run(start[None, :], seed=0)
    kids = LIB.rollout(start)
    events, at = airfield.first_event(kids)
    hit = np.flatnonzero(events == airfield.GOAL_R26)
    assert hit.size, "some primitives must reach the runway box"
    rule = search.rules[0]
    for a in hit:
        cut = np.concatenate([start[None, :], kids[a, : at[a] + 1]])
        assert res.rho_by_rule["stay"][a] == pytest.approx(float(rule.robustness(cut)), abs=1e-9)
        # after the event the primitive leaves the region (it flies on past the threshold): scoring all 20 samples
        # would see that, the samples up to the event do not
        whole = np.concatenate([start[None, :], kids[a]])
        assert float(rule.robustness(whole)) < res.rho_by_rule["stay"][a]


def test_a_rule_with_a_delayed_interval_scores_event_children_on_all_their_samples() -> None:
    # Repeating the event sample is not exact for "always[1, 100]" (``exact_when_padded``), so the search
    # scores such a child as flown on: all its 20 samples.
    search, start = _landing_search(RULES_NEAR.replace('"always(near)"', '"always[1, 100](near)"'),
                                    SearchConfig(simulations=30))
    res = search.run(start[None, :], seed=0)
    kids = LIB.rollout(start)
    events, _ = airfield.first_event(kids)
    hit = np.flatnonzero(events == airfield.GOAL_R26)
    assert hit.size
    rule = search.rules[0]
    for a in hit:
        whole = np.concatenate([start[None, :], kids[a]])
        assert res.rho_by_rule["stay"][a] == pytest.approx(float(rule.robustness(whole)), abs=1e-9)


RULES_NEVER = """
[regions.far]
x_m = [20000, 21000]
y_m = [0, 1]
[rules.impossible]
applies_to = "landing"
formula = "eventually(far)"
"""


def test_reaching_the_goal_with_a_rule_violated_is_not_a_win_in_stl_mode() -> None:
    config = SearchConfig()
    assert config.fail_value < config.violated_goal_value < 0.0  # below any flight still going, above a failure
    for c2, expected in ((1.0, config.violated_goal_value), (0.0, 1.0)):
        search, start = _landing_search(RULES_NEVER, SearchConfig(simulations=60, c2=c2))
        res = search.run(start[None, :], seed=1)
        goal = np.flatnonzero(res.tree.child_event[0] == airfield.GOAL_R26)
        visited = goal[res.visits[goal] > 0]
        assert visited.size
        np.testing.assert_allclose(res.q[visited], expected)
        if c2 > 0:  # with time to fly on, the search does not land with the rule open
            assert not np.isin(res.action, goal)


def test_out_of_time_a_violated_landing_beats_ending_the_flight_short_of_the_goal() -> None:
    """'eventually(far)' cannot be met in time: with the flight's last primitive to choose, every child that meets
    no event ends the flight without its goal (``OUT_OF_TIME``, the fail value), so the violated landing wins."""
    search, start = _landing_search(RULES_NEVER, SearchConfig(simulations=60, c2=1.0))
    res = search.run(start[None, :], seed=1, steps_left=1)
    events = res.tree.child_event[0]
    goal = events == airfield.GOAL_R26
    assert goal.any() and np.all(events[~goal] != airfield.EVENT_NONE)
    timed_out = events == OUT_OF_TIME
    assert timed_out.any()
    visited = res.visits > 0
    np.testing.assert_allclose(res.q[timed_out & visited], SearchConfig().fail_value)
    assert goal[res.action]
    assert res.tree.size == 1  # every child is terminal: no node below the root


def test_with_no_time_left_to_mend_a_rule_a_violated_landing_is_worth_the_goal() -> None:
    """A landing that leaves the flight fewer than ``mend_steps`` primitives is worth the goal value with the rule
    violated (no time for another circuit); with more left, or no limit told, it is not a win."""
    cfg = SearchConfig(simulations=60, c2=1.0)
    assert cfg.mend_steps > 1
    for steps_left, expected in ((None, cfg.violated_goal_value), (cfg.mend_steps + 1, cfg.violated_goal_value),
                                 (cfg.mend_steps, cfg.goal_value), (2, cfg.goal_value)):
        search, start = _landing_search(RULES_NEVER, cfg)
        res = search.run(start[None, :], seed=1, steps_left=steps_left)
        goal = np.flatnonzero(res.tree.child_event[0] == airfield.GOAL_R26)
        visited = goal[res.visits[goal] > 0]
        assert visited.size
        np.testing.assert_allclose(res.q[visited], expected, err_msg=f"steps_left={steps_left}")
    search, start = _landing_search(RULES_NEVER, SearchConfig(simulations=60, c2=1.0, mend_steps=0))
    res = search.run(start[None, :], seed=1, steps_left=1)
    goal = res.tree.child_event[0] == airfield.GOAL_R26
    # mend_steps = 0: never worth the goal with the rule violated, even on the last primitive, but still taken
    # over running out of time
    np.testing.assert_allclose(res.q[goal & (res.visits > 0)], cfg.violated_goal_value)
    assert goal[res.action]
    with pytest.raises(ConfigError, match="mend_steps"):
        SearchConfig(mend_steps=-1)


def test_the_deadline_fails_exactly_the_children_at_the_last_depth() -> None:
    """steps_left = 3: nodes at depth 0 and 1 have ordinary children, a node at depth 2 has only terminal ones
    (its children would be primitive 3, the flight's last); without a limit nothing is OUT_OF_TIME."""
    search, _ = _landing_search(RULES_NEVER, SearchConfig(simulations=400, c2=0.0))
    start = airfield.start_state("E")[None, :]
    res = search.run(start, seed=2, steps_left=3)
    tree = res.tree
    n = tree.size
    depth, events = tree.depth[:n], tree.child_event[:n]
    assert depth.max() == 2  # no node deeper than the last decision's start
    assert not np.any(events[depth < 2] == OUT_OF_TIME)
    last = events[depth == 2]
    assert last.size and np.all(last != airfield.EVENT_NONE) and np.any(last == OUT_OF_TIME)
    unlimited = search.run(start, seed=2)
    assert not np.any(unlimited.tree.child_event[: unlimited.tree.size] == OUT_OF_TIME)
    assert unlimited.tree.depth[: unlimited.tree.size].max() > 2
    with pytest.raises(ConfigError, match="steps_left"):
        search.run(start, seed=2, steps_left=0)


RULES_BROKEN = """
[rules.never_low]
applies_to = "landing"
formula = "always(alt > 5000)"
"""


def test_a_rule_the_history_already_broke_does_not_keep_the_planner_from_the_goal() -> None:
    """'always(alt > 5000)' is violated by the first flown sample whatever follows (its best case is below 0), so
    no path can mend it: reaching the runway is a win again, where an open rule ('eventually(far)' above) makes it
    a loss."""
    search, start = _landing_search(RULES_BROKEN, SearchConfig(simulations=60, c2=1.0))
    assert float(search.rules[0].compiled.best_case(search.rules[0].summarize(start[None, :]))) < 0
    res = search.run(start[None, :], seed=1)
    goal = np.flatnonzero(res.tree.child_event[0] == airfield.GOAL_R26)
    visited = goal[res.visits[goal] > 0]
    assert visited.size and np.all(res.rho[visited] < 0)
    np.testing.assert_allclose(res.q[visited], 1.0)


@pytest.mark.parametrize("scenario", ["SW->R26", "E->R08", "R26->N"])
def test_the_leaf_bank_gives_every_term_exactly_its_own_leaves(scenario: str) -> None:
    """The search computes the comparisons shared by a rule's stage prefixes once (``planner.rules.LeafBank``);
    each term must still get exactly the leaf values it would compute itself, in its own order."""
    scen = airfield.Scenario.parse(scenario)
    rules = load_rules().compile_scenario(scen).rules
    terms = Shaping.of(rules, 1000.0).terms
    rng = np.random.default_rng(5)
    start = airfield.start_state(scen.start)
    kids = LIB.rollout(start + rng.normal(scale=[800, 800, 60, 1.0, 3, 1], size=(4, 6)))  # (4, A, T, 6)
    bank = LeafBank(terms)
    assert len(terms) > len(rules) or not scen.is_landing  # a landing's prefixes are there
    for term, got in zip(terms, bank.values(kids), strict=True):
        np.testing.assert_array_equal(got, term.leaves(kids))
