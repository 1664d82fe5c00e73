"""Rules files: loading, refusals with file/rule/position, region semantics against rtamt, default rules."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import airfield
from core.errors import RulesError
from core.kinematic import STATE_DIM, Z
from planner.rules import STATE_SIGNALS, all_scenarios, load_rules, parse_rules, state_signals
from planner.stl import rtamt_robustness

GOOD = """
[regions.box]
x_m = [0, 100]
y_m = [-50, 50]
alt_ft_msl = [1500, 2500]

[rules.inside]
applies_to = "all"
formula = "eventually(box)"
"""


def _trace(points: list[tuple[float, float, float]]) -> np.ndarray:
    out = np.zeros((len(points), STATE_DIM))
    out[:, :3] = points
    out[:, 4] = 36.0
    return out


SEP = """
[separation.sep]
horizontal_m = 500
vertical_m = 150
"""


def test_default_rules_compile_for_every_scenario() -> None:
    rs = load_rules()
    counts = rs.check(all_scenarios())
    assert counts == {"landing": 16, "departure": 16, "straight_out": 16, "separation": 32}
    landing = rs.compile_scenario(airfield.Scenario("W", "R26"))
    assert [r.name for r in landing.rules] == ["landing"]
    assert "downwind_26" in landing.combined.text  # type: ignore[union-attr]
    takeoff = rs.compile_scenario(airfield.Scenario("R08", "S"))
    assert {r.name for r in takeoff.rules} == {"departure", "straight_out"}
    assert "gate_S" in takeoff.combined.text and "71.9" in takeoff.combined.text  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[rules.x]\nformula = 'eventually(box'\napplies_to = 'all'\n" + GOOD.split("[rules.inside]")[0],
         r"r.toml, rule 'x' for .*: line 1, column 15: missing '\)'"),
        (GOOD.replace("eventually(box)", "eventually(boxx)"), r"rule 'inside'.*unknown signal or region 'boxx'"),
        (GOOD.replace("eventually(box)", "once(box)"), r"rule 'inside'.*operator 'once' is not supported"),
        (GOOD.replace("x_m = [0, 100]", "x_m = [100, 0]"), r"region 'box': 'x_m' must have finite lower < upper"),
        (GOOD.replace("x_m = [0, 100]", "x_km = [0, 1]"), r"region 'box': unknown bound 'x_km'"),
        (GOOD.replace("x_m = [0, 100]", "x_m = [0, 'a']"), r"region 'box': 'x_m' must be \[lower, upper\]"),
        (GOOD.replace("alt_ft_msl", "alt_m_msl = [1, 2]\nagl_ft"), r"both bound the altitude"),
        (GOOD.replace('"all"', '"landings"'), r"'applies_to' entry 'landings'"),
        (GOOD.replace('"all"', '["Q->R26"]'), r"unknown start 'Q'"),
        (GOOD.replace("eventually(box)", "eventually(box_{rwy})"), r"unknown placeholder '\{rwy\}'"),
        (GOOD + "\n[rules.inside2\n", r"r.toml: not valid TOML"),
        ("[regions.box]\nx_m = [0, 1]\n", r"r.toml: defines no rules"),
        (GOOD.replace("[regions.box]", "[regions.x]"), r"region 'x': the name is taken by a state signal"),
        (GOOD + SEP.replace("vertical_m = 150", "vertical_m = -1"), r"separation 'sep': 'vertical_m' must be a "
         "positive distance"),
        (GOOD + SEP.replace("vertical_m = 150", ""), r"separation 'sep': gives no vertical minimum"),
        (GOOD + SEP.replace("vertical_m = 150", "vertical_m = 150\nvertical_ft = 500"), r"both give the vertical"),
        (GOOD + SEP.replace("horizontal_m", "horizontal_km"), r"separation 'sep': unknown key 'horizontal_km'"),
        (GOOD + SEP.replace("[separation.sep]", "[separation.box]"), r"'box' names both a region and a separation"),
        (GOOD.replace('applies_to = "all"', 'applies_to = "all"\nhard = "yes"'), r"'hard' must be true or false"),
        (GOOD.replace('applies_to = "all"', 'applies_to = "all"\nhard = true\nhard_margin = -5'),
         r"'hard_margin' must be a number of at least 0, got -5"),
        (GOOD.replace('applies_to = "all"', 'applies_to = "all"\nhard = true\nhard_margin = "50 m"'),
         r"'hard_margin' must be a number"),
        (GOOD.replace('applies_to = "all"', 'applies_to = "all"\nhard_margin = 50'),
         r"'hard_margin' is the margin of a hard rule: give it with hard = true"),
    ],
)
def test_broken_rules_files_name_file_rule_and_cause(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "r.toml"
    path.write_text(text)
    with pytest.raises(RulesError, match=message):
        load_rules(path).check(all_scenarios())


def test_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(RulesError, match="cannot read the rules file"):
        load_rules(tmp_path / "nope.toml")
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(RulesError, match="not UTF-8"):
        load_rules(bad)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-200, 300), st.floats(-120, 120), st.floats(400, 800)), min_size=2,
                max_size=30))
def test_region_signal_equals_the_conjunction_of_its_inequalities_in_rtamt(
        points: list[tuple[float, float, float]]) -> None:
    rs = parse_rules(GOOD, "r.toml")
    trace = _trace(points)
    margin = rs.region_margins(trace, ["box"])[0]
    lo_alt, hi_alt = 1500 * 0.3048, 2500 * 0.3048
    conj = (f"(x >= 0) and (x <= 100) and (y >= -50) and (y <= 50) and (alt >= {lo_alt!r}) "
            f"and (alt <= {hi_alt!r})")
    sig = state_signals(trace, ("x", "y", "alt"))
    for t in range(len(points) - 1):
        expected = rtamt_robustness(conj, {k: v[t:] for k, v in sig.items()})
        assert margin[t] == pytest.approx(expected, abs=1e-9)
    compiled = rs.compile_formula_text("eventually(box)")
    assert float(compiled.robustness(trace)) == pytest.approx(margin.max(), abs=1e-12)


def test_agl_bounds_are_altitude_bounds_above_the_field() -> None:
    rs = parse_rules(GOOD.replace("alt_ft_msl = [1500, 2500]", "agl_m = [10, 20]"), "r.toml")
    trace = _trace([(50, 0, airfield.FIELD_ELEVATION_M + 15)])
    assert rs.region_margins(trace, ["box"])[0, 0] == pytest.approx(5.0)


def test_state_signals_units() -> None:
    trace = _trace([(1, 2, airfield.FIELD_ELEVATION_M + 100)])
    trace[0, 3] = 0.0  # along +x
    sig = state_signals(trace)
    assert set(sig) == set(STATE_SIGNALS)
    assert sig["agl"][0] == pytest.approx(100.0)
    assert sig["heading"][0] == pytest.approx(airfield.RUNWAY_BEARING_DEG)
    assert sig["speed"][0] == 36.0
    assert trace[0, Z] == sig["alt"][0]


#: Course (rad, runway frame) flown on each leg of runway 26's left traffic; runway 08's is turned by 180 degrees.
LEG_COURSE_26 = {"downwind": 0.0, "base": np.pi / 2, "final": np.pi}
#: Samples per leg in the test traces (the downwind must be held for 30 s).
LEG_SAMPLES = {"downwind": 35, "base": 5, "final": 8}


def _pattern_trace(runway: str, legs: list[str], rules: str | None = None, course: dict[str, float] | None = None
                   ) -> np.ndarray:
    """A trace visiting the centres of the named regions of a rule set, flying each leg's direction of flight in
    standard left traffic for ``runway`` (or ``course``), level."""
    rs = load_rules(rules)
    pts = []
    for leg in legs:
        r = rs.regions[f"{leg}_{runway}"]
        c = [(lo + hi) / 2 for lo, hi in zip(r.lower, r.upper, strict=True)]
        chi = (course or LEG_COURSE_26)[leg] + (0.0 if runway == "26" else np.pi)
        pts += [(c[0], c[1], c[2], chi)] * LEG_SAMPLES[leg]
    out = _trace([p[:3] for p in pts])
    out[:, 3] = [p[3] for p in pts]
    return out


@pytest.mark.parametrize("runway", ["08", "26"])
def test_landing_rule_accepts_the_pattern_and_refuses_shortcuts(runway: str) -> None:
    rs = load_rules()
    rule = rs.compile_scenario(airfield.Scenario("S", f"R{runway}")).combined
    assert rule is not None
    assert float(rule.robustness(_pattern_trace(runway, ["downwind", "base", "final"]))) > 0
    assert float(rule.robustness(_pattern_trace(runway, ["final"]))) < 0  # straight in
    assert float(rule.robustness(_pattern_trace(runway, ["base", "final"]))) < 0  # no downwind
    assert float(rule.robustness(_pattern_trace(runway, ["downwind", "final"]))) < 0  # no base
    # The other runway's pattern (the mirror image, i.e. right-hand traffic for this runway) fails.
    other = "26" if runway == "08" else "08"
    assert float(rule.robustness(_pattern_trace(other, ["downwind", "base", "final"]))) < 0
    # The boxes flown in the wrong direction fail: downwind toward the landing direction, final the other way.
    wrong = {"downwind": np.pi, "base": np.pi / 2, "final": np.pi}
    assert float(rule.robustness(_pattern_trace(runway, ["downwind", "base", "final"], course=wrong))) < 0
    wrong = {"downwind": 0.0, "base": np.pi / 2, "final": 0.0}
    assert float(rule.robustness(_pattern_trace(runway, ["downwind", "base", "final"], course=wrong))) < 0
    # Too short a downwind (10 s) fails.
    short = _pattern_trace(runway, ["downwind", "base", "final"])[25:]
    assert float(rule.robustness(short)) < 0
    # A downwind that is no straight leg fails: the course swept at 3 degrees/s through the downwind course (a
    # tight circuit turning all the way round) is within 15 degrees of it for 10 s only.
    good = _pattern_trace(runway, ["downwind", "base", "final"])
    swept = good.copy()
    n_dw = LEG_SAMPLES["downwind"]
    swept[:n_dw, 3] += np.radians(3.0) * (np.arange(n_dw) - n_dw // 2)
    assert float(rule.robustness(swept)) < 0
    held = good.copy()
    held[:n_dw, 3] += np.radians(10.0) * np.sin(np.arange(n_dw))  # wandering within 10 degrees: still a leg
    assert float(rule.robustness(held)) > 0


def _with_final(runway: str, from_m: float, course_off_deg: float = 0.0, samples: int = 10) -> np.ndarray:
    """Downwind and base at their boxes' centres, then a final flown along the centre line from ``from_m`` before
    the threshold to 200 m before it, ``course_off_deg`` off the landing course, level."""
    rs = load_rules()
    head = _pattern_trace(runway, ["downwind", "base"])
    final = rs.regions[f"final_{runway}"]
    alt = (final.lower[2] + final.upper[2]) / 2
    dist = np.linspace(from_m, 200.0, samples)
    x = airfield.threshold_x_m(f"R{runway}") - np.cos(airfield.landing_course_rad(f"R{runway}")) * dist
    tail = _trace([(float(v), 0.0, alt) for v in x])
    tail[:, 3] = airfield.landing_course_rad(f"R{runway}") + np.radians(course_off_deg)
    return np.concatenate([head, tail])


@pytest.mark.parametrize("runway", ["08", "26"])
def test_the_landing_rule_numbers(runway: str) -> None:
    """Each number of the pattern rule decides: a downwind of 30 s, within 15 degrees; a final within 12 degrees,
    joined 1.1 km before the threshold (each just inside passes, just outside fails)."""
    rule = load_rules().compile_scenario(airfield.Scenario("S", f"R{runway}")).combined
    assert rule is not None
    good = _pattern_trace(runway, ["downwind", "base", "final"])
    assert float(rule.robustness(good)) > 0
    n_dw = LEG_SAMPLES["downwind"]
    assert float(rule.robustness(good[n_dw - 31:])) > 0  # 31 samples: 30 s
    assert float(rule.robustness(good[n_dw - 26:])) < 0  # 25 s
    for off, ok in ((15.5, False), (14.5, True), (-15.5, False), (-14.5, True)):
        turned = good.copy()
        turned[:n_dw, 3] += np.radians(off)
        assert (float(rule.robustness(turned)) > 0) == ok, off
    # a downwind swept at 1.5 degrees/s (25 degrees either side of its course) is no straight leg
    swept = good.copy()
    swept[:n_dw, 3] += np.radians(1.5) * (np.arange(n_dw) - n_dw // 2)
    assert float(rule.robustness(swept)) < 0
    # the final: aligned within 12 degrees, joined 1.1 km out
    assert float(rule.robustness(_with_final(runway, 1500.0))) > 0
    assert float(rule.robustness(_with_final(runway, 1500.0, 11.0))) > 0
    assert float(rule.robustness(_with_final(runway, 1500.0, -13.0))) < 0
    assert float(rule.robustness(_with_final(runway, 1150.0))) > 0
    assert float(rule.robustness(_with_final(runway, 1050.0))) < 0
    assert float(rule.robustness(_with_final(runway, 900.0))) < 0


@pytest.mark.parametrize("runway", ["08", "26"])
def test_a_360_on_downwind_breaks_the_landing_rule(runway: str) -> None:
    """A full turn flown on downwind (either way) between the downwind and the base breaks the rule, although the
    boxes are visited in order; the same loop flown before the downwind (outside the pattern's time) does not."""
    rs = load_rules()
    rule = rs.compile_scenario(airfield.Scenario("S", f"R{runway}")).combined
    assert rule is not None
    good = _pattern_trace(runway, ["downwind", "base", "final"])
    n_dw = LEG_SAMPLES["downwind"]
    for direction in (1.0, -1.0):
        loop = np.repeat(good[n_dw - 1 : n_dw], 12, axis=0).copy()
        loop[:, 3] = good[n_dw - 1, 3] + direction * np.linspace(0.0, 2 * np.pi, 12)
        looped = np.concatenate([good[:n_dw], loop, good[n_dw:]])
        assert float(rule.robustness(looped)) < 0, direction
        before = np.concatenate([loop, good])
        assert float(rule.robustness(before)) > 0, direction


@pytest.mark.parametrize("runway", ["08", "26"])
def test_the_papers_landing_rule_needs_only_the_boxes_in_order(runway: str) -> None:
    rs = load_rules("paper")
    rule = rs.compile_scenario(airfield.Scenario("S", f"R{runway}")).combined
    assert rule is not None
    any_way = {"downwind": np.pi, "base": 0.0, "final": 0.0}
    assert float(rule.robustness(_pattern_trace(runway, ["downwind", "base", "final"], "paper", any_way))) > 0
    assert float(rule.robustness(_pattern_trace(runway, ["final"], "paper"))) < 0
    assert set(rs.rules) == {"landing", "departure"}


def test_runway_08_boxes_mirror_runway_26() -> None:
    rs = load_rules()
    length = airfield.RUNWAY_LENGTH_M
    for leg in ("downwind", "base", "final", "turn", "pattern"):
        a, b = rs.regions[f"{leg}_26"], rs.regions[f"{leg}_08"]
        assert b.lower[0] == pytest.approx(length - a.upper[0], abs=1.0)
        assert b.upper[0] == pytest.approx(length - a.lower[0], abs=1.0)
        assert (b.lower[1], b.upper[1]) == (-a.upper[1], -a.lower[1])
        assert (b.lower[2], b.upper[2]) == (a.lower[2], a.upper[2])


def test_robustness_scale_is_read_and_checked(tmp_path: Path) -> None:
    rs = parse_rules(GOOD.replace('applies_to = "all"', 'applies_to = "all"\nrobustness_scale = 25'), "r.toml")
    assert rs.rules["inside"].robustness_scale == 25.0
    assert rs.compile_scenario(airfield.Scenario("W", "R26")).rules[0].robustness_scale == 25.0
    with pytest.raises(RulesError, match="'robustness_scale' must be a positive number"):
        parse_rules(GOOD.replace('applies_to = "all"', 'applies_to = "all"\nrobustness_scale = -1'), "r.toml")
    assert load_rules().rules["straight_out"].robustness_scale == 10.0


def test_the_separation_rule_applies_only_to_flights_with_traffic() -> None:
    rs = load_rules()
    for scenario in (airfield.Scenario("W", "R26"), airfield.Scenario("R08", "S")):
        alone = rs.compile_scenario(scenario)
        busy = rs.compile_scenario(scenario, traffic=True)
        assert "separation" not in {r.name for r in alone.rules}
        assert [r.name for r in busy.rules] == [r.name for r in alone.rules] + ["separation"]
        assert busy.rules[-1].reads_traffic and not any(r.reads_traffic for r in alone.rules)
    assert "separation" not in load_rules("paper").rules


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(2, 25), st.integers(0, 2**31 - 1))
def test_separation_signal_is_the_conjunction_over_aircraft_in_rtamt(aircraft: int, length: int, seed: int) -> None:
    """``always(sep)`` with K aircraft is rtamt's always(and_k (h_k >= H or v_k >= V)), the distances computed
    from the same positions; an aircraft not known (nan) drops out."""
    rs = parse_rules(GOOD + SEP.replace("vertical_m = 150", "vertical_ft = 500"), "r.toml")
    rng = np.random.default_rng(seed)
    trace = np.zeros((length, STATE_DIM))
    trace[:, :3] = rng.uniform([-2000, -2000, 400], [2000, 2000, 900], (length, 3))
    traffic = rng.uniform([-2000, -2000, 400], [2000, 2000, 900], (aircraft, length, 3))
    unknown = rng.random((aircraft, length)) < 0.2
    traffic[unknown] = np.nan
    rule = rs.compile_formula_text("always(sep)")
    got = float(rule.robustness(trace, traffic))
    vertical = 500 * 0.3048
    clauses, sig = [], {}
    for k in range(aircraft):
        known = ~unknown[k]
        h = np.where(known, np.hypot(traffic[k, :, 0] - trace[:, 0], traffic[k, :, 1] - trace[:, 1]), 1e9)
        v = np.where(known, np.abs(traffic[k, :, 2] - trace[:, 2]), 1e9)
        sig[f"h{k}"], sig[f"v{k}"] = h, v
        clauses.append(f"((h{k} >= 500) or (v{k} >= {vertical!r}))")
    expected = rtamt_robustness(f"always({' and '.join(clauses)})", sig)
    assert got == pytest.approx(min(expected, 100_000.0), abs=1e-6)
    # without traffic the signal is the "nothing known" margin
    assert float(rule.robustness(trace)) == 100_000.0
