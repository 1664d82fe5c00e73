"""The tree search: determinism, anytime budget, terminals, the STL term, the selection rule, a golden tree."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core import airfield
from core.angles import wrap_course_rad
from core.errors import ConfigError, RulesError
from core.kinematic import CHI, STATE_DIM, V, X, Y, Z
from core.traffic import TrafficForecast, TrafficHistory, TrafficState
from planner.policy import HeuristicPolicy, ProgressValue, UniformPolicy
from planner.primitives import build_library
from planner.rules import NO_TRAFFIC_MARGIN_M, load_rules, parse_rules
from planner.search import BROKE_HARD_RULE, ROOT_INDEX, UNEXPANDED, Search, SearchConfig, selection_scores
from planner.shaping import credit

LIB = build_library()
GOLDEN = Path(__file__).with_name("data") / "golden_tree.json"


class ConstantValue:
    name = "constant"

    def value(self, states: np.ndarray, scenario: airfield.Scenario) -> np.ndarray:
        return np.full(len(states), 0.5)


def _state(x: float, y: float, alt: float, course_deg: float, v: float = 36.0) -> np.ndarray:
    s = np.zeros(STATE_DIM)
    s[X], s[Y], s[Z], s[CHI], s[V] = x, y, alt, math.radians(course_deg), v
    return s


def _landing_search(config: SearchConfig, policy: object | None = None) -> Search:
    sc = airfield.Scenario("SW", "R26")
    rules = load_rules().compile_scenario(sc)
    return Search(sc, policy or HeuristicPolicy(LIB), ProgressValue(), LIB, rules.rules, config)  # type: ignore[arg-type]


def test_same_seed_same_tree_and_different_seed_differs() -> None:
    history = airfield.start_state("SW")[None, :]
    for batch in (1, 8):
        s = _landing_search(SearchConfig(simulations=150, batch=batch))
        a, b, c = s.run(history, seed=3), s.run(history, seed=3), s.run(history, seed=4)
        assert a.action == b.action
        np.testing.assert_array_equal(a.visits, b.visits)
        np.testing.assert_array_equal(a.tree.state[: a.tree.size], b.tree.state[: b.tree.size])
        assert a.tree.size == b.tree.size
        assert not np.array_equal(a.tree.tiebreak[: a.tree.size], c.tree.tiebreak[: c.tree.size])
        assert a.visits.sum() == 150 and a.simulations == 150


def test_anytime_budget_stops_at_the_deadline() -> None:
    ticks = iter(np.arange(0.0, 1e6, 0.01))
    s = _landing_search(SearchConfig(simulations=None, budget_s=0.255, batch=1), )
    s.clock = lambda: float(next(ticks))
    res = s.run(airfield.start_state("SW")[None, :], seed=0)
    # One clock read at start, one per simulation: 0.26 s of ticks gives 25 simulations before the deadline.
    assert 20 <= res.simulations <= 26
    assert res.visits.sum() == res.simulations


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="simulations or a wall-clock budget"):
        SearchConfig(simulations=None)
    with pytest.raises(ConfigError, match="simulations must be a positive integer"):
        SearchConfig(simulations=0)
    with pytest.raises(ConfigError, match="temperature"):
        SearchConfig(temperature=0.5)
    with pytest.raises(ConfigError, match="c2 must be"):
        SearchConfig(c2=-1)
    with pytest.raises(ConfigError, match="history must be"):
        _landing_search(SearchConfig(simulations=5)).run(np.zeros((0, 6)))


def test_wanted_goal_is_terminal_with_the_top_value() -> None:
    # 700 m before the 26 threshold on final, descending: some primitives reach the landing box. Without the STL
    # term (with it, a landing that breaks the pattern rule is not a win: tests/test_shaping.py).
    state = _state(airfield.RUNWAY_LENGTH_M + 900, 0.0, airfield.FIELD_ELEVATION_M + 60, 180.0)
    s = _landing_search(SearchConfig(simulations=300, temperature=0.0, c2=0.0))
    res = s.run(state[None, :], seed=0)
    goal_edges = res.tree.child_event[ROOT_INDEX] == airfield.GOAL_R26
    assert goal_edges.any()
    assert goal_edges[res.action]
    assert np.all(res.q[goal_edges & (res.visits > 0)] == pytest.approx(1.0))
    assert np.all(res.tree.child[ROOT_INDEX][goal_edges] == UNEXPANDED)  # terminals make no node


def test_other_goals_and_leaving_are_terminal_with_the_lowest_value() -> None:
    # 8.3 km out, heading away: straight-ahead primitives cross the 9 km circle (a sector goal, not R26).
    cx, cy = airfield.FIELD_CENTER_XY_M
    state = _state(cx + 8300.0, cy, airfield.PATTERN_ALTITUDE_M_MSL, 0.0)
    res = _landing_search(SearchConfig(simulations=300)).run(state[None, :], seed=0)
    bad = res.tree.child_event[ROOT_INDEX] != airfield.EVENT_NONE
    assert bad.any() and not bad.all()
    assert np.all(res.q[bad & (res.visits > 0)] == pytest.approx(-1.0))
    assert res.visits[bad].sum() < res.visits[~bad].sum()


def test_the_stl_term_steers_toward_satisfying_children() -> None:
    """Uniform prior and a constant value: only the rule 'always(y > 0)' separates left from right turns."""
    rs = parse_rules("[rules.north]\napplies_to = 'all'\nformula = 'always(y > 0)'\n", "north.toml")
    sc = airfield.Scenario("SW", "R26")
    rules = rs.compile_scenario(sc).rules
    state = _state(-3000.0, 30.0, airfield.PATTERN_ALTITUDE_M_MSL, 0.0)
    left = np.array([LIB.heading_change_rad[a] > 0 for a in range(LIB.n_actions)])
    right = np.array([LIB.heading_change_rad[a] < 0 for a in range(LIB.n_actions)])
    shares = {}
    for c2 in (0.0, 1.0):
        s = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=600, c2=c2))
        res = s.run(state[None, :], seed=1)
        shares[c2] = res.visits[left].sum() / max(res.visits[right].sum(), 1)
        assert np.all(res.rho[left] > 0) and np.all(res.rho[right] < 0)  # reported with and without c2
    assert shares[0.0] == pytest.approx(1.0, rel=0.35)
    assert shares[1.0] > 3.0 * shares[0.0]


def test_selection_scores_follow_the_formula() -> None:
    cfg = SearchConfig(simulations=80, c1=1.3, c2=0.7, batch=1)
    res = _landing_search(cfg).run(airfield.start_state("SW")[None, :], seed=2)
    t = res.tree
    n = t.visits[ROOT_INDEX]
    q = np.where(n > 0, t.value_sum[ROOT_INDEX] / np.maximum(n, 1), t.node_value[ROOT_INDEX])
    h = np.where(n > 0, t.h_sum[ROOT_INDEX] / np.maximum(n, 1), t.h_init[ROOT_INDEX])
    expected = q + 1.3 * t.prior[ROOT_INDEX] * math.sqrt(n.sum()) / (1 + n) + 0.7 * h + t.tiebreak[ROOT_INDEX]
    np.testing.assert_allclose(selection_scores(t, ROOT_INDEX, cfg), expected, rtol=0, atol=1e-12)
    search = _landing_search(cfg)
    stages = np.stack([[float(term.robustness(np.concatenate([airfield.start_state("SW")[None, :], kid])))
                        for kid in LIB.rollout(airfield.start_state("SW"))] for term in search.shaping.terms])
    np.testing.assert_allclose(t.h_init[ROOT_INDEX], search.shaping.h(stages))


def test_the_logged_scores_are_the_ones_selection_maximises() -> None:
    """The snapshot's root_u (what the log shows) and the selection step use one function: at every visited node
    of a finished tree the next selection takes the argmax of the scores the log would show."""
    for c2 in (0.0, 1.0):
        cfg = SearchConfig(simulations=120, c2=c2)
        search = _landing_search(cfg)
        res = search.run(airfield.start_state("SW")[None, :], seed=4)
        tree = res.tree
        np.testing.assert_array_equal(res.snapshot().root_u, selection_scores(tree, ROOT_INDEX, cfg))
        nodes, actions = search._simulate(tree)
        for node, action in zip(nodes, actions, strict=True):
            assert action == int(np.argmax(selection_scores(tree, node, cfg)))
        # base is Q + c2 H + tiebreak on every edge of every node, visited or not
        for node in range(tree.size):
            expected = tree.q(node) + (c2 * tree.h(node) if c2 > 0 else 0.0) + tree.tiebreak[node]
            np.testing.assert_allclose(tree.base[node], expected, rtol=0, atol=1e-9)


def test_virtual_losses_of_a_batch_are_undone_exactly() -> None:
    """Paths selected one after another with virtual losses in between (sharing their first edges) change the
    visits, the sums and the node visits; undoing them restores every array bit for bit."""
    cfg = SearchConfig(simulations=200, c2=0.3)
    search = _landing_search(cfg)
    tree = search.run(airfield.start_state("SW")[None, :], seed=2).tree
    names = ("visits", "explore", "value_sum", "h_sum", "base", "node_visits")
    before = {n: getattr(tree, n).copy() for n in names}
    undo: list[Any] = []
    paths = []
    for _ in range(8):
        nodes, actions = search._simulate(tree)
        assert len(set(nodes.tolist())) == nodes.size  # a path's nodes are distinct
        paths.append((nodes, actions))
        search._virtual_loss(tree, nodes, actions, undo)
    assert len({(int(n[0]), int(a[0])) for n, a in paths}) < len(paths)  # some share the root edge
    assert not np.array_equal(tree.visits, before["visits"])
    search._undo(tree, undo)
    for n in names:
        assert getattr(tree, n).tobytes() == before[n].tobytes(), n


def test_snapshot_is_plain_data_and_consistent() -> None:
    res = _landing_search(SearchConfig(simulations=60)).run(airfield.start_state("SW")[None, :], seed=0)
    snap = res.snapshot()
    d = snap.to_dict()
    json.dumps(d)  # plain JSON
    n = res.tree.size
    assert len(d["position"]) == n and d["parent"][0] == -1
    assert snap.visits[0] == res.visits.sum()
    kids = np.flatnonzero(snap.parent == 0)
    assert snap.visits[kids].sum() <= res.visits.sum()


def _golden_run() -> dict[str, object]:
    sc = airfield.Scenario("SW", "R26")
    rules = load_rules().compile_scenario(sc).rules
    s = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=25, batch=1))
    res = s.run(airfield.start_state("SW")[None, :], seed=0)
    snap = res.snapshot().to_dict()
    return {"action": res.action, "parent": snap["parent"], "action_into": snap["action"],
            "visits": snap["visits"], "root_visits": snap["root_visits"],
            "position": [[round(v, 6) for v in p] for p in snap["position"]],  # type: ignore[attr-defined]
            "root_rho": [round(v, 6) for v in snap["root_rho"]]}  # type: ignore[attr-defined]


def test_golden_tree() -> None:
    """A small sequential search kept as JSON: any change in selection, expansion or backup shows here.
    Regenerate deliberately with `python tests/test_search.py` when the algorithm is meant to change."""
    assert json.loads(GOLDEN.read_text()) == _golden_run()


if __name__ == "__main__":
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(_golden_run(), indent=1) + "\n")
    print(f"wrote {GOLDEN}")


def test_h_is_the_mean_of_each_rules_normalised_robustness() -> None:
    """Two rules with their own scales: H of a child = the mean over the rules of 2 credit(rho_r, scale_r) - 1
    (planner.shaping; one stage each), not a term of their conjunction."""
    text = """
[rules.north]
applies_to = "all"
formula = "always(y > 0)"
robustness_scale = 50
[rules.low]
applies_to = "all"
formula = "always(alt < 5000)"
"""
    rs = parse_rules(text, "two.toml")
    sc = airfield.Scenario("SW", "R26")
    rules = rs.compile_scenario(sc).rules
    state = _state(-3000.0, 30.0, airfield.PATTERN_ALTITUDE_M_MSL, 0.0)
    cfg = SearchConfig(simulations=10, robustness_scale_m=300.0)
    res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, cfg).run(state[None, :], seed=0)
    north, low = res.rho_by_rule["north"], res.rho_by_rule["low"]
    expected = ((2 * credit(north, 50.0) - 1) + (2 * credit(low, 300.0) - 1)) / 2
    np.testing.assert_allclose(res.tree.h_init[ROOT_INDEX], expected)
    assert np.any(north < 0) and np.all(low > 0)  # both cases of the credit are exercised
    np.testing.assert_allclose(res.rho, np.minimum(north, low))


SEPARATION_RULES = """
[regions.box]
x_m = [-20000, 20000]
y_m = [-20000, 20000]
alt_m_msl = [0, 5000]

[separation.sep]
horizontal_m = 500
vertical_m = 150

[rules.inside]
applies_to = "all"
formula = "always(box)"

[rules.apart]
applies_to = "all"
formula = "always(sep)"
robustness_scale = 300
"""


def _traffic_ahead(history: np.ndarray, offset_m: float = 2500.0) -> TrafficForecast:
    """One aircraft ``offset_m`` ahead of the history's end on its course, at its altitude, flying head-on at 40
    m/s: its reports every second of the history, constant velocity afterwards."""
    end = history[-1]
    ux, uy = math.cos(end[CHI]), math.sin(end[CHI])
    seen = TrafficHistory()
    t_now = history.shape[0] - 1
    for t in range(history.shape[0]):
        back = 40.0 * (t_now - t)  # it came from farther ahead
        seen.add([TrafficState(1, "T1", float(t), end[X] + (offset_m + back) * ux, end[Y] + (offset_m + back) * uy,
                               end[Z], math.atan2(-uy, -ux), 40.0, 0.0)])
    return seen.forecast(float(t_now))


def test_the_tree_scores_separation_against_the_traffic_at_each_samples_time() -> None:
    """Every expanded node's children: the robustness the tree holds is the separation rule's on the whole trace
    (history, the path down the tree, the child), with the traffic where the forecast puts it at each sample's
    time (sample k at k s); so depth is turned into time correctly for the children and for the new nodes."""
    rs = parse_rules(SEPARATION_RULES, "sep.toml")
    sc = airfield.Scenario("SW", "R26")
    rules = rs.compile_scenario(sc, traffic=True).rules
    assert [r.name for r in rules] == ["inside", "apart"]
    history = LIB.rollout_one(_state(-3000.0, 0.0, 700.0, 0.0), 0)
    history = np.concatenate([_state(-3000.0, 0.0, 700.0, 0.0)[None], history])
    traffic = _traffic_ahead(history)
    res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=80)).run(
        history, seed=2, traffic=traffic)
    tree = res.tree
    apart = rules[1]
    checked = 0
    deepest = 0
    for node in range(tree.size):
        path, n = [], node
        while tree.parent[n] != -1:
            path.append((int(tree.parent[n]), int(tree.action[n])))
            n = int(tree.parent[n])
        samples = [history] + [LIB.rollout_one(tree.state[p], a) for p, a in reversed(path)]
        kids = LIB.rollout(tree.state[node][None])[0]
        for a in range(0, LIB.n_actions, 7):
            if tree.child_event[node, a] != airfield.EVENT_NONE:
                continue
            trace = np.concatenate(samples + [kids[a]])
            expected = float(apart.robustness(trace, traffic.positions(np.arange(trace.shape[0]))))
            inside = float(rules[0].robustness(trace))
            assert tree.rho[node, a] == pytest.approx(min(expected, inside), abs=1e-6)
            checked += 1
        deepest = max(deepest, len(path))
    assert checked > 50 and deepest >= 2
    # the head-on aircraft is met deeper in the tree: some traces lose separation there, others keep it
    kept = tree.rho[: tree.size][tree.child_event[: tree.size] == airfield.EVENT_NONE]
    assert kept.min() < 0 < kept.max()


def test_without_a_forecast_the_separation_rule_sees_no_traffic() -> None:
    rs = parse_rules(SEPARATION_RULES, "sep.toml")
    sc = airfield.Scenario("SW", "R26")
    rules = rs.compile_scenario(sc, traffic=True).rules
    state = _state(-3000.0, 0.0, 700.0, 0.0)
    res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=20)).run(
        state[None], seed=0)
    assert np.all(res.rho_by_rule["apart"] == NO_TRAFFIC_MARGIN_M)


def test_the_separation_rule_steers_the_search_away_from_head_on_traffic() -> None:
    """Uniform prior, constant value: with the separation rule the search turns away from an aircraft coming
    head-on (more visits to the children that keep separation than without the rule)."""
    rs = parse_rules(SEPARATION_RULES, "sep.toml")
    sc = airfield.Scenario("SW", "R26")
    state = _state(-3000.0, 0.0, 700.0, 0.0)
    traffic = _traffic_ahead(state[None], offset_m=1800.0)
    share = {}
    for with_rule in (False, True):
        rules = rs.compile_scenario(sc, traffic=with_rule).rules
        res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=600)).run(
            state[None], seed=1, traffic=traffic)
        apart = rs.compile_scenario(sc, traffic=True).rules[1]
        kept = np.array([float(apart.robustness(np.concatenate([state[None], k]),
                                                traffic.positions(np.arange(21)))) > 0
                         for k in LIB.rollout(state[None])[0]])
        assert kept.any() and not kept.all()
        share[with_rule] = res.visits[kept].sum() / res.visits.sum()
    assert share[True] > share[False] + 0.2


def test_a_hard_rule_ends_a_violating_path_as_a_failure() -> None:
    """With ``hard = true`` a child whose trace loses separation is a terminal failure (its edge backs up the
    fail value every visit); the same rule soft leaves it an ordinary child; without the term (c2 = 0) the search
    ignores the rule, hard or not."""
    sc = airfield.Scenario("SW", "R26")
    state = _state(-3000.0, 0.0, 700.0, 0.0)
    traffic = _traffic_ahead(state[None], offset_m=1800.0)
    hard_text = SEPARATION_RULES.replace("robustness_scale = 300", "robustness_scale = 300\nhard = true")
    results = {}
    for name, text, c2 in (("hard", hard_text, 0.3), ("soft", SEPARATION_RULES, 0.3), ("off", hard_text, 0.0)):
        rules = parse_rules(text, "sep.toml").compile_scenario(sc, traffic=True).rules
        assert rules[1].hard == (text == hard_text)
        cfg = SearchConfig(simulations=300, c2=c2)
        results[name] = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, cfg).run(
            state[None], seed=4, traffic=traffic)
    hard = results["hard"]
    lost = hard.rho_by_rule["apart"] <= 0
    assert lost.any() and not lost.all()
    events = hard.tree.child_event[ROOT_INDEX]
    np.testing.assert_array_equal(events == BROKE_HARD_RULE, lost)
    visited = lost & (hard.visits > 0)
    assert visited.any()
    np.testing.assert_allclose(hard.q[visited], SearchConfig().fail_value)
    for name in ("soft", "off"):
        assert not np.any(results[name].tree.child_event[: results[name].tree.size] == BROKE_HARD_RULE)
    # the failures draw fewer visits than the same children as soft violations
    assert hard.visits[lost].sum() < results["soft"].visits[lost].sum()


def test_a_hard_rules_margin_ends_paths_that_keep_the_rule_by_less() -> None:
    """``hard_margin`` fails every child whose robustness under the hard rule is at most the margin, also those
    that keep the rule itself by less; the robustness reported is the rule's own, unchanged."""
    sc = airfield.Scenario("SW", "R26")
    state = _state(-3000.0, 0.0, 700.0, 0.0)
    traffic = _traffic_ahead(state[None], offset_m=1800.0)
    hard_text = SEPARATION_RULES.replace("robustness_scale = 300", "robustness_scale = 300\nhard = true")
    results = {}
    for margin in (0, 12):
        text = hard_text.replace("hard = true", f"hard = true\nhard_margin = {margin}")
        rules = parse_rules(text, "sep.toml").compile_scenario(sc, traffic=True).rules
        assert rules[1].hard_margin == margin
        results[margin] = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules,
                                 SearchConfig(simulations=300, c2=0.3)).run(state[None], seed=4, traffic=traffic)
    rho = results[0].rho_by_rule["apart"]
    np.testing.assert_array_equal(results[12].rho_by_rule["apart"], rho)
    close = (rho > 0) & (rho <= 12)
    assert close.any() and (rho > 12).any()
    for margin, result in results.items():
        np.testing.assert_array_equal(result.tree.child_event[ROOT_INDEX] == BROKE_HARD_RULE, rho <= margin)


def test_a_hard_rule_is_judged_on_each_childs_own_samples() -> None:
    """A loss of separation already in the history (here: the primitive in flight, predicted into a conflict, as
    the closed loop plans) does not switch the hard rule off: children that keep separation on their own samples
    are ordinary, those that lose it fail. A hard rule must be a safety rule read one sample at a time."""
    sc = airfield.Scenario("SW", "R26")
    start = _state(-3000.0, 0.0, 700.0, 0.0)
    history = np.concatenate([start[None], LIB.rollout_one(start, 0)])  # 20 s straight on, into the traffic
    end = history[-1]
    seen = TrafficHistory()
    seen.add([TrafficState(1, "T1", 0.0, start[X] + 300.0, start[Y], start[Z], 0.0, 80.0, 0.0),  # pulls away ahead
              TrafficState(2, "T2", 0.0, end[X] + 2500.0 + 800.0, end[Y], end[Z], math.pi, 40.0, 0.0)])  # head-on
    traffic = seen.forecast(0.0, "cv")
    hard_text = SEPARATION_RULES.replace("robustness_scale = 300", "robustness_scale = 300\nhard = true")
    rules = parse_rules(hard_text, "sep.toml").compile_scenario(sc, traffic=True).rules
    res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=60)).run(
        history, seed=0, traffic=traffic)
    assert np.all(res.rho_by_rule["apart"] < 0)  # the history itself lost separation
    events = res.tree.child_event[ROOT_INDEX]
    kids = LIB.rollout(end[None])[0]
    own = np.array([float(rules[1].robustness(k, traffic.positions(np.arange(21, 41)))) for k in kids])
    assert (own > 0).any() and (own <= 0).any()
    np.testing.assert_array_equal(events == BROKE_HARD_RULE, own <= 0)
    for bad in ("always(eventually[0,5](sep))", "eventually(sep)", "always[0,10](sep)"):
        with pytest.raises(RulesError, match="'hard' needs a rule of the form always"):
            parse_rules(hard_text.replace('formula = "always(sep)"', f'formula = "{bad}"'),
                        "sep.toml").compile_scenario(sc, traffic=True)


def test_the_default_climb_out_rule_is_hard_no_primitive_levels_or_turns_below_700_ft() -> None:
    """The shipped rules' straight_out (below 700 ft above the field: within 15 degrees of the runway heading and
    climbing) is hard: from the R08 departure's start 50 ft above the runway every level or turning
    child is a terminal failure (the descents hit the ground first), and the search climbs straight out."""
    sc = airfield.Scenario("R08", "N")
    rules = load_rules(None).compile_scenario(sc).rules
    (straight_out,) = [r for r in rules if r.name == "straight_out"]
    assert straight_out.hard
    start = airfield.start_state("R08")
    res = Search(sc, UniformPolicy(LIB), ConstantValue(), LIB, rules, SearchConfig(simulations=200)).run(
        start[None], seed=3)
    kids = LIB.rollout(start[None])[0]
    climbing_straight = LIB.vs_m_s > 0
    climbing_straight &= np.abs(np.degrees(wrap_course_rad(kids[:, -1, CHI] - start[CHI]))) < 15.0
    assert climbing_straight.sum() == 2  # 70 and 90 kt, straight, climbing
    events = res.tree.child_event[ROOT_INDEX]
    descending = LIB.vs_m_s < 0  # they reach the ground first: a crash before the rule is asked
    np.testing.assert_array_equal(events == airfield.EVENT_GROUND, descending)
    np.testing.assert_array_equal(events == BROKE_HARD_RULE, ~climbing_straight & ~descending)
    assert climbing_straight[res.action]
