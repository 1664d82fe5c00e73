"""The compiled STL evaluator against rtamt (the oracle), on randomised formulas and traces."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from core.errors import RulesError
from planner.stl import MAX_SUMMARY_VARIABLES, compile_formula, parse_formula, rtamt_robustness
from planner.stl.incremental import _Lattice

SIGNALS = ("a", "b", "c")


def _interval(draw: st.DrawFn) -> str:
    if not draw(st.booleans()):
        return ""
    lo = draw(st.integers(0, 4))
    hi = lo + draw(st.integers(0, 6))
    return f"[{lo},{hi}]"


@st.composite
def atoms(draw: st.DrawFn) -> str:
    sig = draw(st.sampled_from(SIGNALS))
    kind = draw(st.integers(0, 5))
    const = draw(st.sampled_from(["0", "0.5", "-1", "2.25"]))
    op = draw(st.sampled_from([">=", ">", "<=", "<", "=="]))
    if kind == 0:
        return sig
    if kind == 1:
        other = draw(st.sampled_from(SIGNALS))
        return f"({sig} {op} {other})"
    if kind == 2:
        other = draw(st.sampled_from(SIGNALS))
        return f"(abs({sig} - {other}) {op} {const})"
    if kind == 3:
        other = draw(st.sampled_from(SIGNALS))
        return f"({sig} + 2 * {other} {op} {const})"
    return f"({sig} {op} {const})"


@st.composite
def formulas(draw: st.DrawFn, depth: int = 3) -> str:
    if depth == 0 or draw(st.integers(0, 3)) == 0:
        return draw(atoms())
    kind = draw(st.sampled_from(["not", "and", "or", "implies", "eventually", "always", "until"]))
    sub = formulas(depth - 1)
    if kind == "not":
        return f"not({draw(sub)})"
    if kind in ("and", "or"):
        return f"({draw(sub)} {kind} {draw(sub)})"
    if kind == "implies":
        return f"({draw(sub)} -> {draw(sub)})"
    if kind == "until":
        return f"(({draw(sub)}) until{_interval(draw)} ({draw(sub)}))"
    return f"{kind}{_interval(draw)}({draw(sub)})"


def traces(min_len: int = 2, max_len: int = 60) -> st.SearchStrategy[dict[str, np.ndarray]]:
    return (
        st.integers(min_len, max_len)
        .flatmap(
            lambda n: st.tuples(
                *[st.lists(st.floats(-5, 5, allow_nan=False, width=32), min_size=n, max_size=n) for _ in SIGNALS]
            )
        )
        .map(lambda cols: {k: np.asarray(v, dtype=float) for k, v in zip(SIGNALS, cols, strict=True)})
    )


def _assume_rtamt_can(text: str, length: int) -> None:
    """rtamt 0.4.10 mis-sizes its buffers when the trace is not longer than an interval's upper bound (it
    returns inf or raises IndexError there, e.g. for 'eventually[0,3](b) and (b >= 0)' over 3 samples), so the
    oracle is consulted only on traces longer than every bound. Our evaluator follows the semantics there too
    (see test_one_sample_trace_is_evaluated_by_the_semantics)."""
    bounds = [int(b) for b in re.findall(r"\[\d+,(\d+)\]", text)]
    assume(length > max(bounds, default=0))


SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(text=formulas(), sig=traces())
def test_whole_trace_agrees_with_rtamt(text: str, sig: dict[str, np.ndarray]) -> None:
    _assume_rtamt_can(text, len(sig["a"]))
    compiled = compile_formula(text, SIGNALS)
    expected = rtamt_robustness(text, sig)
    got = float(compiled.robustness(sig))
    assert got == pytest.approx(expected, abs=1e-9), (text, got, expected)


@SETTINGS
@given(text=formulas(), sig=traces(3, 60), data=st.data())
def test_prefix_summary_and_children_agree_with_rtamt(
    text: str, sig: dict[str, np.ndarray], data: st.DataObject
) -> None:
    """Prefix summaries built at once or by extension, then scored as children, equal rtamt's values."""
    _assume_rtamt_can(text, len(sig["a"]))
    compiled = compile_formula(text, SIGNALS)
    n_total = len(sig["a"])
    split = data.draw(st.integers(1, n_total - 1), label="split")
    leaves = compiled.leaf_values(sig)
    # A batch of children: the true suffix and a perturbed one; both must match rtamt.
    other = {k: v.copy() for k, v in sig.items()}
    for k in SIGNALS:
        other[k][split:] = other[k][split:][::-1] * 0.5 - 0.25
    children = np.stack([leaves[:, split:], compiled.leaf_values(other)[:, split:]], axis=1)
    expected = [rtamt_robustness(text, sig), rtamt_robustness(text, other)]

    at_once = compiled.summarize(leaves[:, :split])
    assert compiled.children(at_once, children) == pytest.approx(expected, abs=1e-9)

    step = data.draw(st.integers(1, 7), label="segment length")
    grown = compiled.summarize(leaves[:, :1])
    pos = 1
    while pos < split:
        grown = compiled.extend(grown, leaves[:, pos : min(pos + step, split)])
        pos = min(pos + step, split)
    assert grown.length == split
    assert compiled.children(grown, children) == pytest.approx(expected, abs=1e-9)


@SETTINGS
@given(text=formulas(), sig=traces(3, 60), data=st.data())
def test_best_case_bounds_every_continuation(text: str, sig: dict[str, np.ndarray], data: st.DataObject) -> None:
    """No continuation of a prefix scores above the prefix's best case (rtamt's values of the whole traces), and
    a prefix whose best case is <= 0 is violated by every continuation tried."""
    _assume_rtamt_can(text, len(sig["a"]))
    compiled = compile_formula(text, SIGNALS)
    split = data.draw(st.integers(1, len(sig["a"]) - 1), label="split")
    best = float(compiled.best_case(compiled.summarize(compiled.leaf_values(sig)[:, :split])))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1), label="seed"))
    for _ in range(3):
        other = {k: v.copy() for k, v in sig.items()}
        for k in SIGNALS:
            other[k][split:] = rng.uniform(-5, 5, size=len(sig["a"]) - split)
        assert rtamt_robustness(text, other) <= best + 1e-9, (text, best)
    assert rtamt_robustness(text, sig) <= best + 1e-9


def test_best_case_tells_a_decided_violation_from_an_open_one() -> None:
    always = compile_formula("always(a > 0)", SIGNALS)
    violated = always.leaf_values({"a": np.array([1.0, -2.0, 3.0])})
    assert float(always.best_case(always.summarize(violated))) == pytest.approx(-2.0)
    eventually = compile_formula("eventually(a > 5)", SIGNALS)
    still_open = eventually.leaf_values({"a": np.array([1.0, -2.0, 3.0])})
    assert float(eventually.best_case(eventually.summarize(still_open))) == np.inf


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
@given(text=formulas(depth=3), length=st.integers(2, 2000), seed=st.integers(0, 2**32 - 1))
def test_long_traces_agree_with_rtamt(text: str, length: int, seed: int) -> None:
    _assume_rtamt_can(text, length)
    rng = np.random.default_rng(seed)
    # Random walks, so that temporal operators see long stretches on either side of zero.
    sig = {k: np.cumsum(rng.normal(size=length)) * 0.3 for k in SIGNALS}
    compiled = compile_formula(text, SIGNALS)
    assert float(compiled.robustness(sig)) == pytest.approx(rtamt_robustness(text, sig), abs=1e-9)


def test_landing_shape_is_incremental_and_exact() -> None:
    text = "eventually(a > 0 and eventually(b > 0 and eventually(always(c > 0))))"
    compiled = compile_formula(text, SIGNALS)
    assert compiled.incremental and compiled.window == 0
    rng = np.random.default_rng(3)
    sig = {k: rng.normal(size=340) for k in SIGNALS}
    leaves = compiled.leaf_values(sig)
    summary = compiled.summarize(leaves[:, :300])
    summary = compiled.extend(summary, leaves[:, 300:320])
    # The summary keeps 2**M numbers, not the prefix.
    assert summary.coef is not None and summary.coef.shape == (16,) and summary.leaves.shape[-1] == 0
    got = compiled.children(summary, leaves[:, None, 320:])
    assert got[0] == pytest.approx(rtamt_robustness(text, sig), abs=1e-9)


def test_bounded_inside_unbounded_keeps_a_window_and_unbounded_inside_bounded_falls_back() -> None:
    assert compile_formula("always(eventually[0,5](a > 0))", SIGNALS).window == 5
    nested = compile_formula("eventually[0,5](always(a > 0))", SIGNALS)
    assert not nested.incremental
    many = " and ".join(f"eventually(a > {i})" for i in range(MAX_SUMMARY_VARIABLES + 1))
    assert not compile_formula(many, SIGNALS).incremental


def test_one_sample_trace_is_evaluated_by_the_semantics() -> None:
    compiled = compile_formula("eventually[1,2](a > 0) or always(b > 1)", SIGNALS)
    # eventually over an empty window is -inf; always over [t, end] is b - 1 at the single sample.
    assert float(compiled.robustness({"a": np.array([3.0]), "b": np.array([4.0])})) == 3.0
    with pytest.raises(RulesError, match="fewer than 2 samples"):
        rtamt_robustness("a > 0", {"a": [1.0]})


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("eventually(a > 0", r"column 17: missing '\)'"),
        ("next(a > 0)", "operator 'next' is not supported"),
        ("once(a > 0)", "operator 'once' is not supported"),
        ("historically[0,2](a > 0)", "operator 'historically' is not supported"),
        ("(a > 0) since (b > 0)", "operator 'since' is not supported"),
        ("sqrt(a) > 1", "operator 'sqrt' is not supported"),
        ("(a > 0) xor (b > 0)", "operator 'xor' is not supported"),
        ("eventually(wind > 3)", "column 12: unknown signal or region 'wind'"),
        ("eventually[0.5,2](a > 0)", "not a whole number of seconds"),
        ("", "empty"),
    ],
)
def test_refusals_name_position_and_cause(text: str, message: str) -> None:
    with pytest.raises(RulesError, match=message) as info:
        parse_formula(text, SIGNALS, where="rules.toml, rule 'x'")
    assert str(info.value).startswith("rules.toml, rule 'x'")
    assert "expecting {" not in str(info.value)  # no raw ANTLR token lists


@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
@given(text=formulas(), seed=st.integers(0, 2**32 - 1), n=st.integers(12, 40))
def test_batched_summaries_equal_one_by_one(text: str, seed: int, n: int) -> None:
    """Summaries with batch axes (several tree nodes at once) give the values of the one-prefix path."""
    compiled = compile_formula(text, SIGNALS)
    rng = np.random.default_rng(seed)
    batch, kids, m = 3, 4, 5
    sig = {k: rng.normal(size=(batch, n)) for k in SIGNALS}
    seg = {k: rng.normal(size=(batch, m)) for k in SIGNALS}
    child = {k: rng.normal(size=(batch, kids, m)) for k in SIGNALS}
    prefix_leaves = compiled.leaf_values(sig)  # (L, batch, n)
    summary = compiled.extend(compiled.summarize(prefix_leaves), compiled.leaf_values(seg))
    together = compiled.children(summary, compiled.leaf_values(child))  # (batch, kids)
    for b in range(batch):
        one = compiled.extend(compiled.summarize(prefix_leaves[:, b]), compiled.leaf_values(seg)[:, b])
        assert np.allclose(compiled.children(one, compiled.leaf_values(child)[:, b]), together[b], atol=1e-12,
                           rtol=0)
        assert np.allclose(compiled.children(summary.select(b), compiled.leaf_values(child)[:, b]), together[b],
                           atol=1e-12, rtol=0)
        full = {k: np.concatenate([np.repeat(np.concatenate([sig[k][b], seg[k][b]])[None], kids, 0),
                                   child[k][b]], axis=1) for k in SIGNALS}
        assert np.allclose(compiled.robustness(full), together[b], atol=1e-9, rtol=0)


@settings(max_examples=60, deadline=None)
@given(m=st.integers(1, MAX_SUMMARY_VARIABLES), seed=st.integers(0, 2**31 - 1),
       density=st.sampled_from([0.05, 0.2, 1.0]))
def test_lattice_products_and_composition_agree_with_their_definition(m: int, seed: int, density: float) -> None:
    """min and composition of max-min polynomials, dense or sparse (a search's have a handful of their 2**M
    coefficients, and the fast paths multiply only those), against the definitions evaluated at random points."""
    lat = _Lattice(m)
    rng = np.random.default_rng(seed)

    def poly(shape: tuple[int, ...]) -> np.ndarray:
        coef = rng.normal(size=shape + (lat.k,))
        coef[rng.random(coef.shape) > density] = -np.inf
        return coef

    f, g = poly((3, 4)), poly((3, 4))
    x = rng.normal(size=(3, 4, 7, m))  # 7 points per polynomial
    np.testing.assert_array_equal(lat.evaluate(lat.dmin(f, g), x),
                                  np.minimum(lat.evaluate(f, x), lat.evaluate(g, x)))
    # f(g_1(Y), ..., g_M(Y)) with g_u polynomials in Y: evaluate the inner ones, then the outer one.
    inner = poly((3, m))
    y = rng.normal(size=(3, 7, m))
    g_at_y = np.stack([lat.evaluate(inner[:, u], y) for u in range(m)], axis=-1)  # (3, 7, M)
    np.testing.assert_array_equal(lat.evaluate(lat.compose(f[:, 0], inner), y), lat.evaluate(f[:, 0], g_at_y))
