"""STL robustness by numbers: negation normal form and the evaluation of whole traces.

Semantics: rtamt's discrete-time, standard (quantitative) semantics over a finite trace sampled at 1 Hz:

- ``e1 >= e2``, ``e1 > e2``: e1 - e2; ``e1 <= e2``, ``e1 < e2``: e2 - e1; ``e1 == e2``: -|e1 - e2|
- ``not p``: -p;  ``p and q``: min;  ``p or q``: max;  ``p -> q``: max(-p, q)
- ``eventually p``: max over [t, end];  ``always p``: min over [t, end]
- ``eventually[a,b] p``: max over [t+a, min(t+b, end)] (-inf when empty); ``always[a,b]``: min (+inf when empty)
- ``p until q``: max over t' >= t of min(q(t'), min over [t, t') of p);  ``until[a,b]`` restricts t' to
  [t+a, t+b] (-inf when empty)

A :class:`~planner.stl.syntax.Formula` is put in negation normal form (``_nnf``: implications expanded,
negations pushed down to the comparisons, which become numbered leaves ``_Leaf``; eventually/always and
until/release dualised) as a tree of ``_Node``. ``_eval_numeric`` computes the robustness signal of a node at
every time of a window of leaf values, vectorised over leading batch axes. ``planner.stl.incremental`` builds
the compiled formula and its prefix summaries on these.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.errors import RulesError
from planner.stl.syntax import Expr, Formula

Array = NDArray[np.float64]

INF = math.inf

# --------------------------------------------------------------------------------------------------------------
# Negation normal form with numbered nodes
# --------------------------------------------------------------------------------------------------------------


@dataclass
class _Node:
    """A node of the NNF formula. op: 'leaf', 'and', 'or', 'F', 'G', 'U', 'R'."""

    op: str
    children: list[_Node] = field(default_factory=list)
    interval: tuple[int, int] | None = None
    leaf: int = -1  # index into the leaf list (for 'leaf')
    horizon: float = 0.0  # samples ahead the value at t depends on (inf for unbounded)
    var: int = -1  # summary variable index for unbounded temporal nodes


@dataclass(frozen=True)
class _Leaf:
    expr_pos: Expr  # the robustness of the comparison is sign * value(expr_pos) (or -|.| for ==)
    sign: float
    is_eq: bool


def _nnf(f: Formula, negate: bool, leaves: list[_Leaf]) -> _Node:
    op = f.op
    if op == "cmp":
        assert f.lhs is not None and f.rhs is not None
        diff = Expr("sub", (f.lhs, f.rhs))
        if f.cmp in (">=", ">"):
            lf = _Leaf(diff, -1.0 if negate else 1.0, False)
        elif f.cmp in ("<=", "<"):
            lf = _Leaf(diff, 1.0 if negate else -1.0, False)
        else:
            lf = _Leaf(diff, 1.0 if negate else -1.0, True)
        leaves.append(lf)
        return _Node("leaf", leaf=len(leaves) - 1)
    if op == "not":
        return _nnf(f.children[0], not negate, leaves)
    if op == "implies":
        a, b = f.children
        return _nnf(Formula("or", (Formula("not", (a,)), b)), negate, leaves)
    if op in ("and", "or"):
        kids = [_nnf(c, negate, leaves) for c in f.children]
        real = op if not negate else ("or" if op == "and" else "and")
        return _Node(real, kids)
    if op in ("eventually", "always"):
        kid = _nnf(f.children[0], negate, leaves)
        real = {"eventually": "F", "always": "G"}[op]
        if negate:
            real = "G" if real == "F" else "F"
        return _Node(real, [kid], f.interval)
    if op == "until":
        lhs = _nnf(f.children[0], negate, leaves)
        rhs = _nnf(f.children[1], negate, leaves)
        return _Node("R" if negate else "U", [lhs, rhs], f.interval)
    raise RulesError(f"internal: unexpected operator {op}")


def _bare_signal(e: Expr) -> str:
    """The signal name when ``e`` is ``name - 0`` (an atom), else ''."""
    if e.op == "sub" and e.args[0].op == "var" and e.args[1].op == "const" and e.args[1].value == 0.0:
        return e.args[0].name
    return ""


def _eval_expr(e: Expr, sig: Mapping[str, Array]) -> Array | float:
    if e.op == "var":
        return sig[e.name]
    if e.op == "const":
        return e.value
    if e.op == "abs":
        return np.abs(_eval_expr(e.args[0], sig))
    a = _eval_expr(e.args[0], sig)
    b = _eval_expr(e.args[1], sig)
    if e.op == "add":
        return a + b
    if e.op == "sub":
        return a - b
    if e.op == "mul":
        return a * b
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.divide(a, b)


# --------------------------------------------------------------------------------------------------------------
# Numeric evaluation over whole windows, vectorised over a leading batch axis: arrays are (B, T)
# --------------------------------------------------------------------------------------------------------------


def _rev_cummax(a: Array) -> Array:
    return np.maximum.accumulate(a[..., ::-1], axis=-1)[..., ::-1]


def _rev_cummin(a: Array) -> Array:
    return np.minimum.accumulate(a[..., ::-1], axis=-1)[..., ::-1]


def _window(a: Array, lo: int, hi: int, fill: float, reduce: Any) -> Array:
    """out[..., t] = reduce(a[..., t+lo .. min(t+hi, T-1)]), ``fill`` when the window is empty.

    By doubling: after k steps m[i] reduces the 2**k samples from i on, and a window of ``width`` samples is the
    reduction of two such spans that overlap (exact for min and max, which are idempotent): about log2(width)
    array operations instead of width."""
    t_len = a.shape[-1]
    width = hi - lo + 1
    m = np.concatenate([a, np.full(a.shape[:-1] + (hi + 1,), fill)], axis=-1)
    span = 1
    while 2 * span <= width:
        m = reduce(m[..., :-span], m[..., span:])
        span *= 2
    second = lo + width - span
    return reduce(m[..., lo:lo + t_len], m[..., second:second + t_len])


def _until_bounded(c: Array, d: Array, lo: int, hi: int, release: bool) -> Array:
    """Bounded until (or its dual, release) over windows [t+lo, t+hi], vectorised over time."""
    t_len = c.shape[-1]
    best = np.full(c.shape, INF if release else -INF)
    run = np.full(c.shape, -INF if release else INF)  # running min (max for release) of c over [t, t+k)
    for k in range(0, min(hi, t_len - 1) + 1):
        if k > 0:
            ck = np.full(c.shape, -INF if release else INF)
            ck[..., : t_len - k + 1] = c[..., k - 1:]
            run = np.maximum(run, ck) if release else np.minimum(run, ck)
        if k < lo:
            continue
        dk = np.full(c.shape, INF if release else -INF)
        dk[..., : t_len - k] = d[..., k:]
        if release:
            best = np.minimum(best, np.maximum(dk, run))
        else:
            best = np.maximum(best, np.minimum(dk, run))
    return best


def _until_unbounded(c: Array, d: Array, release: bool) -> Array:
    out = np.empty_like(d)
    cur = d[..., -1].copy()
    out[..., -1] = cur
    for t in range(d.shape[-1] - 2, -1, -1):
        if release:
            cur = np.minimum(d[..., t], np.maximum(c[..., t], cur))
        else:
            cur = np.maximum(d[..., t], np.minimum(c[..., t], cur))
        out[..., t] = cur
    return out


def _eval_numeric(node: _Node, leaves: Sequence[Array], out: dict[int, Array] | None = None) -> Array:
    """Signal of ``node`` over the window; records every node's signal in ``out`` (keyed by id) if given."""
    if node.op == "leaf":
        val = leaves[node.leaf]
    else:
        val = _apply(node.op, node.interval, [_eval_numeric(c, leaves, out) for c in node.children])
    if out is not None:
        out[id(node)] = val
    return val


def _apply(op: str, interval: tuple[int, int] | None, args: Sequence[Array]) -> Array:
    """Signal of an operator node (not a leaf) over the window from its children's signals ``args``."""
    if op in ("and", "or"):
        return np.minimum(args[0], args[1]) if op == "and" else np.maximum(args[0], args[1])
    if op in ("F", "G"):
        if interval is None:
            return _rev_cummax(args[0]) if op == "F" else _rev_cummin(args[0])
        lo, hi = interval
        return _window(args[0], lo, hi, -INF if op == "F" else INF, np.maximum if op == "F" else np.minimum)
    # U, R
    if interval is None:
        return _until_unbounded(args[0], args[1], op == "R")
    return _until_bounded(args[0], args[1], interval[0], interval[1], op == "R")
