"""Signal Temporal Logic: parsing through rtamt, and a compiled numpy evaluator that agrees with it.

Semantics: rtamt's discrete-time, standard (quantitative) semantics over a finite trace sampled at 1 Hz:

- ``e1 >= e2``, ``e1 > e2``: e1 - e2; ``e1 <= e2``, ``e1 < e2``: e2 - e1; ``e1 == e2``: -|e1 - e2|
- ``not p``: -p;  ``p and q``: min;  ``p or q``: max;  ``p -> q``: max(-p, q)
- ``eventually p``: max over [t, end];  ``always p``: min over [t, end]
- ``eventually[a,b] p``: max over [t+a, min(t+b, end)] (-inf when empty); ``always[a,b]``: min (+inf when empty)
- ``p until q``: max over t' >= t of min(q(t'), min over [t, t') of p);  ``until[a,b]`` restricts t' to
  [t+a, t+b] (-inf when empty)

Accepted: those operators, comparisons, and arithmetic (+, -, *, /, abs) over signals and constants. Anything
else rtamt can parse (next, prev, once, historically, since, rise, fall, xor, iff, sqrt, exp, pow, ...) is refused
with a :class:`~core.errors.RulesError` that says which operator and where.

Fast path used by the search (``CompiledFormula.summarize`` / ``extend`` / ``children``): a trace is a prefix
shared by all children of a search node plus each child's own samples. The formula is put in negation normal form;
every unbounded temporal node u gets a variable X_u, its value at the boundary time n' = n - W (W = the largest
horizon of the bounded subformulas). The robustness at time 0 is then a monotone max-min (lattice) polynomial of
those variables, kept in disjunctive normal form as 2**M coefficients c_S:

    rho(0) = max over subsets S of min(c_S, min over u in S of X_u)

So a prefix is summarised by 2**M numbers; a child costs one evaluation of the formula over its own samples
(plus W shared ones) to get X, and appending a segment to a prefix composes polynomials over that segment only.
Formulas outside that fragment (an unbounded operator inside a bounded one) or with too many unbounded operators
fall back to evaluating the whole trace, vectorised over the children: still exact, just not incremental.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.errors import RulesError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

INF = math.inf
#: Above this many unbounded temporal operators the prefix summary (2**M coefficients) is not used.
MAX_SUMMARY_VARIABLES = 6

# --------------------------------------------------------------------------------------------------------------
# Formula trees (what rtamt parsed, restricted to the accepted operators)
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Expr:
    """Arithmetic over signals. op: 'var' (name), 'const' (value), 'add', 'sub', 'mul', 'div', 'abs'."""

    op: str
    args: tuple[Expr, ...] = ()
    name: str = ""
    value: float = 0.0

    def __str__(self) -> str:
        if self.op == "var":
            return self.name
        if self.op == "const":
            return repr(self.value)
        if self.op == "abs":
            return f"abs({self.args[0]})"
        sym = {"add": "+", "sub": "-", "mul": "*", "div": "/"}[self.op]
        return f"({self.args[0]} {sym} {self.args[1]})"


@dataclass(frozen=True)
class Formula:
    """An STL formula. op: 'cmp' (with ``cmp`` in >=, >, <=, <, == and ``lhs``/``rhs``), 'not', 'and', 'or',
    'implies', 'eventually', 'always', 'until'. ``interval`` is (a, b) in samples (seconds at 1 Hz) or None for
    unbounded."""

    op: str
    children: tuple[Formula, ...] = ()
    interval: tuple[int, int] | None = None
    cmp: str = ""
    lhs: Expr | None = None
    rhs: Expr | None = None

    def __str__(self) -> str:
        iv = "" if self.interval is None else f"[{self.interval[0]},{self.interval[1]}]"
        if self.op == "cmp":
            return f"({self.lhs} {self.cmp} {self.rhs})"
        if self.op == "not":
            return f"not {self.children[0]}"
        if self.op in ("and", "or", "implies"):
            sym = {"and": "and", "or": "or", "implies": "->"}[self.op]
            return f"({self.children[0]} {sym} {self.children[1]})"
        if self.op == "until":
            return f"({self.children[0]} until{iv} {self.children[1]})"
        return f"{self.op}{iv}({self.children[0]})"

    def signals(self) -> set[str]:
        """Names of the signals the formula reads."""
        out: set[str] = set()

        def expr_names(e: Expr | None) -> None:
            if e is None:
                return
            if e.op == "var":
                out.add(e.name)
            for a in e.args:
                expr_names(a)

        def walk(f: Formula) -> None:
            expr_names(f.lhs)
            expr_names(f.rhs)
            for c in f.children:
                walk(c)

        walk(self)
        return out


# --------------------------------------------------------------------------------------------------------------
# Parsing through rtamt
# --------------------------------------------------------------------------------------------------------------

_REFUSED = {
    "Next": "next",
    "StrongNext": "strong next",
    "Previous": "prev",
    "StrongPrevious": "strong prev",
    "Once": "once",
    "TimedOnce": "once",
    "Historically": "historically",
    "TimedHistorically": "historically",
    "Since": "since",
    "TimedSince": "since",
    "TimedPrecedes": "precedes",
    "Rise": "rise",
    "Fall": "fall",
    "Xor": "xor",
    "Iff": "iff",
    "Sqrt": "sqrt",
    "Exp": "exp",
    "Pow": "pow",
}
_CMP = {"GEQ": ">=", "GREATER": ">", "LEQ": "<=", "LESS": "<", "EQUAL": "==", "NEQ": "!=="}
_UNIT_SECONDS = {"": Fraction(1), "s": Fraction(1), "ms": Fraction(1, 1000), "us": Fraction(1, 10**6),
                 "ns": Fraction(1, 10**9)}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_KEYWORDS = {"and", "or", "not", "eventually", "always", "until", "implies", "abs", "sqrt", "exp", "pow", "next",
             "prev", "once", "historically", "since", "rise", "fall", "xor", "iff", "true", "false", "s", "ms",
             "us", "ns", "unless", "precedes"}


def _clean_rtamt_message(message: str) -> str:
    """Turn rtamt/ANTLR's 'L:C: Syntax ERROR, mismatched input ... expecting {long list}' into plain words."""
    message = message.replace("RTAMT Exception:", "").strip()
    message = re.sub(r"expecting \{[^}]*\}", "where it expected something else", message)
    message = re.sub(r"\s+", " ", message)
    m = re.match(r"(\d+):(\d+):\s*(.*)", message)
    if m:
        line, col, cause = m.groups()
        cause = cause.replace("Syntax ERROR,", "").strip()
        return f"line {line}, column {int(col) + 1}: {cause}"
    return message


def _first_use(text: str, name: str) -> str:
    m = re.search(rf"\b{re.escape(name)}\b", text)
    return f"column {m.start() + 1}" if m else "unknown column"


def parse_formula(text: str, signals: Iterable[str], where: str = "formula") -> Formula:
    """Parse ``text`` (rtamt syntax) over the given signal names into a :class:`Formula`.

    ``where`` prefixes every error message (e.g. "rules.toml, rule 'landing'"). Raises RulesError with the
    position and the cause in plain words for syntax errors, unknown names and refused operators.
    """
    import rtamt  # imported lazily: it pulls in antlr and is slow to import
    from rtamt.exception.exception import RTAMTException

    names = sorted(set(signals))
    if not text or not text.strip():
        raise RulesError(f"{where}: the formula is empty")
    # rtamt silently declares unknown names (with a warning) or raises a bare KeyError: check first.
    for m in _IDENT.finditer(text):
        ident = m.group(0)
        if ident in _KEYWORDS or ident in names:
            continue
        if m.start() > 0 and (text[m.start() - 1].isdigit() or text[m.start() - 1] == "."):
            continue  # a unit suffix like "10s"
        known = ", ".join(names)
        raise RulesError(f"{where}: column {m.start() + 1}: unknown signal or region '{ident}' (known: {known})")
    spec = rtamt.StlDiscreteTimeSpecification(semantics=rtamt.Semantics.STANDARD)
    for n in names:
        spec.declare_var(n, "float")
    spec.spec = text
    try:
        spec.parse()
    except RTAMTException as exc:
        raise RulesError(f"{where}: {_clean_rtamt_message(str(exc))}") from None
    except KeyError as exc:
        name = str(exc.args[0]) if exc.args else "?"
        raise RulesError(f"{where}: {_first_use(text, name)}: unknown signal or region '{name}'") from None
    except Exception as exc:  # rtamt raises assorted internal errors on odd input
        raise RulesError(f"{where}: cannot parse the formula ({type(exc).__name__}: {exc})") from None
    top = spec.ast.specs[-1]
    return _convert(top, text, where)


def _kids(node: Any, n: int) -> list[Any]:
    # rtamt's nodes sometimes list their children twice; the first n are the operands.
    return list(node.children)[:n]


def _interval(node: Any, text: str, where: str) -> tuple[int, int]:
    begin = Fraction(node.begin) * _UNIT_SECONDS.get(getattr(node, "begin_unit", "") or "", Fraction(0))
    end = Fraction(node.end) * _UNIT_SECONDS.get(getattr(node, "end_unit", "") or "", Fraction(0))
    if begin.denominator != 1 or end.denominator != 1:
        raise RulesError(f"{where}: interval [{node.begin},{node.end}] is not a whole number of seconds "
                         "(the trace is sampled at 1 Hz)")
    if begin < 0 or end < begin:
        raise RulesError(f"{where}: interval [{node.begin},{node.end}] must satisfy 0 <= a <= b")
    return int(begin), int(end)


def _convert_expr(node: Any, text: str, where: str) -> Expr:
    kind = type(node).__name__
    if kind == "Variable":
        return Expr("var", name=node.var)
    if kind == "Constant":
        return Expr("const", value=float(node.val))
    if kind == "Abs":
        return Expr("abs", (_convert_expr(_kids(node, 1)[0], text, where),))
    ops = {"Addition": "add", "Subtraction": "sub", "Multiplication": "mul", "Division": "div"}
    if kind in ops:
        a, b = _kids(node, 2)
        return Expr(ops[kind], (_convert_expr(a, text, where), _convert_expr(b, text, where)))
    if kind in _REFUSED:
        raise RulesError(f"{where}: the operator '{_REFUSED[kind]}' is not supported "
                         f"(in '{node.name}'); supported are comparisons and +, -, *, /, abs")
    raise RulesError(f"{where}: '{node.name}' is not an arithmetic expression of signals")


def _convert(node: Any, text: str, where: str) -> Formula:
    kind = type(node).__name__
    if kind in _REFUSED:
        raise RulesError(f"{where}: the operator '{_REFUSED[kind]}' is not supported (in '{node.name}'); "
                         "supported are eventually, always, until (with or without [a,b]), and, or, not, "
                         "implies and comparisons")
    if kind == "Predicate":
        op = _CMP.get(node.operator.name)
        if op is None or op == "!==":
            raise RulesError(f"{where}: the comparison in '{node.name}' is not supported (use >=, >, <=, <, ==)")
        a, b = _kids(node, 2)
        return Formula("cmp", cmp=op, lhs=_convert_expr(a, text, where), rhs=_convert_expr(b, text, where))
    if kind in ("Variable", "Constant", "Addition", "Subtraction", "Multiplication", "Division", "Abs"):
        # A bare signal (e.g. a region name) is an atom whose robustness is its value, as in rtamt.
        return Formula("cmp", cmp=">=", lhs=_convert_expr(node, text, where), rhs=Expr("const", value=0.0))
    if kind == "Neg":
        return Formula("not", (_convert(_kids(node, 1)[0], text, where),))
    binary = {"Conjunction": "and", "Disjunction": "or", "Implies": "implies"}
    if kind in binary:
        a, b = _kids(node, 2)
        return Formula(binary[kind], (_convert(a, text, where), _convert(b, text, where)))
    if kind in ("Eventually", "Always"):
        return Formula(kind.lower(), (_convert(_kids(node, 1)[0], text, where),))
    if kind in ("TimedEventually", "TimedAlways"):
        return Formula(kind[5:].lower(), (_convert(_kids(node, 1)[0], text, where),),
                       interval=_interval(node, text, where))
    if kind == "Until":
        a, b = _kids(node, 2)
        return Formula("until", (_convert(a, text, where), _convert(b, text, where)))
    if kind == "TimedUntil":
        a, b = _kids(node, 2)
        return Formula("until", (_convert(a, text, where), _convert(b, text, where)),
                       interval=_interval(node, text, where))
    raise RulesError(f"{where}: the construct '{node.name}' ({kind}) is not supported")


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
    """out[..., t] = reduce(a[..., t+lo .. min(t+hi, T-1)]), ``fill`` when the window is empty."""
    t_len = a.shape[-1]
    width = hi - lo + 1
    pad = np.full(a.shape[:-1] + (hi + 1,), fill)
    padded = np.concatenate([a, pad], axis=-1)
    if width <= 32:
        out = padded[..., lo:lo + t_len].copy()
        for k in range(1, width):
            reduce(out, padded[..., lo + k:lo + k + t_len], out=out)
        return out
    view = np.lib.stride_tricks.sliding_window_view(padded, width, axis=-1)[..., lo:lo + t_len, :]
    return reduce.reduce(view, axis=-1)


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
    op = node.op
    if op == "leaf":
        val = leaves[node.leaf]
    elif op in ("and", "or"):
        vals = [_eval_numeric(c, leaves, out) for c in node.children]
        val = np.minimum(vals[0], vals[1]) if op == "and" else np.maximum(vals[0], vals[1])
    elif op in ("F", "G"):
        c = _eval_numeric(node.children[0], leaves, out)
        if node.interval is None:
            val = _rev_cummax(c) if op == "F" else _rev_cummin(c)
        else:
            lo, hi = node.interval
            val = _window(c, lo, hi, -INF if op == "F" else INF, np.maximum if op == "F" else np.minimum)
    else:  # U, R
        c = _eval_numeric(node.children[0], leaves, out)
        d = _eval_numeric(node.children[1], leaves, out)
        if node.interval is None:
            val = _until_unbounded(c, d, op == "R")
        else:
            val = _until_bounded(c, d, node.interval[0], node.interval[1], op == "R")
    if out is not None:
        out[id(node)] = val
    return val


# --------------------------------------------------------------------------------------------------------------
# Lattice polynomials in disjunctive normal form: arrays (..., K) with K = 2**M coefficients
# --------------------------------------------------------------------------------------------------------------


class _Lattice:
    """max-min polynomials of M variables: f(X) = max_S min(c_S, min_{u in S} X_u), as (..., K) arrays."""

    def __init__(self, m: int) -> None:
        self.m = m
        self.k = 1 << m
        ks = np.arange(self.k)
        s_idx, t_idx = np.meshgrid(ks, ks, indexing="ij")
        union = (s_idx | t_idx).ravel()
        order = np.argsort(union, kind="stable")
        self.pair_s = s_idx.ravel()[order]
        self.pair_t = t_idx.ravel()[order]
        self.offsets = np.searchsorted(union[order], ks)
        #: the variables of each subset S
        self.subset_vars = [tuple(u for u in range(m) if (int(k) >> u) & 1) for k in ks]
        # Subsets grouped by size, each with the subset minus its lowest variable and that variable, so that
        # compose() builds all products of one size in one batched call.
        sizes = np.array([bin(int(k)).count("1") for k in ks])
        self.levels = []
        for p in range(1, m + 1):
            subsets = ks[sizes == p]
            low = np.array([(int(x) & -int(x)).bit_length() - 1 for x in subsets], dtype=int)
            self.levels.append((subsets, subsets & (subsets - 1), low))

    def const(self, value: Array) -> Array:
        out = np.full(np.shape(value) + (self.k,), -INF)
        out[..., 0] = value
        return out

    def var(self, u: int, shape: tuple[int, ...] = ()) -> Array:
        out = np.full(shape + (self.k,), -INF)
        out[..., 1 << u] = INF
        return out

    def dmin(self, f: Array, g: Array) -> Array:
        prod = np.minimum(f[..., self.pair_s], g[..., self.pair_t])
        return np.maximum.reduceat(prod, self.offsets, axis=-1)

    def min_var(self, f: Array, u: int) -> Array:
        """min(f, X_u): every term gains u."""
        bit = 1 << u
        ks = np.arange(self.k)
        with_u = ks[(ks & bit) != 0]
        out = np.full(f.shape, -INF)
        out[..., with_u] = np.maximum(f[..., with_u], f[..., with_u ^ bit])
        return out

    def rev_scan_min(self, f: Array) -> Array:
        """out[..., t, :] = min over t' >= t of f[..., t', :] (time on axis -2; doubling scan)."""
        out = f.copy()
        n = out.shape[-2]
        shift = 1
        while shift < n:
            out[..., : n - shift, :] = self.dmin(out[..., : n - shift, :], out[..., shift:, :])
            shift *= 2
        return out

    def evaluate(self, coef: Array, x: Array) -> Array:
        """coef (..., K), x (..., B, M) -> (..., B)."""
        if self.m == 0:
            return np.broadcast_to(coef[..., None, 0], x.shape[:-1]).copy()
        # Only subsets with a finite coefficient somewhere contribute; they are few, and pairwise minima over
        # their variables beat a reduction over a short axis.
        active = np.flatnonzero((coef > -INF).reshape(-1, self.k).any(axis=0))
        out = np.full(x.shape[:-1], -INF)
        for s in active:
            term = coef[..., s, None]
            for u in self.subset_vars[s]:
                term = np.minimum(term, x[..., u])
            np.maximum(out, term, out=out)
        return out

    def compose(self, coef: Array, g: Array) -> Array:
        """f(g_1(Y), ..., g_M(Y)) for f = coef (..., K) and g (..., M, K) polynomials in new variables Y."""
        prods = np.full(coef.shape[:-1] + (self.k, self.k), -INF)
        prods[..., 0, 0] = INF
        for subsets, rest, low in self.levels:
            prods[..., subsets, :] = self.dmin(prods[..., rest, :], g[..., low, :])
        return np.minimum(prods, coef[..., :, None]).max(axis=-2)


# --------------------------------------------------------------------------------------------------------------
# The compiled formula
# --------------------------------------------------------------------------------------------------------------


@dataclass
class Summary:
    """What prefixes of ``length`` samples contribute to every extension of them; leading batch axes "..."
    summarise several prefixes of one length at once.

    ``coef`` (..., K) is the lattice polynomial of the robustness at time 0 in the variables at the boundary
    ``length - W``, or None when the prefix is too short (or the formula is outside the fast fragment); then
    ``leaves`` (L, ..., length) holds the whole prefix. Otherwise ``leaves`` (L, ..., W) holds the last W samples.
    """

    length: int
    coef: Array | None
    leaves: Array

    def select(self, index: int) -> Summary:
        """The summary of one prefix of a batch (first batch axis)."""
        coef = None if self.coef is None else self.coef[index]
        return Summary(self.length, coef, self.leaves[:, index])


class CompiledFormula:
    """A parsed formula compiled for fast evaluation over many traces that share a prefix."""

    def __init__(self, formula: Formula, text: str = "") -> None:
        self.formula = formula
        self.text = text or str(formula)
        self._leaves: list[_Leaf] = []
        self.root = _nnf(formula, False, self._leaves)
        self.signal_names = sorted(formula.signals())
        self._unbounded: list[_Node] = []
        self.incremental = self._annotate(self.root)
        finite = [n.horizon for n in self._walk(self.root) if math.isfinite(n.horizon)]
        self.window = int(max(finite)) if finite else 0
        if len(self._unbounded) > MAX_SUMMARY_VARIABLES:
            self.incremental = False
        for i, n in enumerate(self._unbounded):
            n.var = i
        self._lat = _Lattice(len(self._unbounded) if self.incremental else 0)
        self._program = self._flatten()
        #: When every leaf is a bare signal (e.g. a region name, robustness = its value), their names in leaf
        #: order, so that callers can hand the signals over as leaves without arithmetic; else None.
        self.atom_signals: tuple[str, ...] | None = None
        if all(lf.sign == 1.0 and not lf.is_eq and _bare_signal(lf.expr_pos) for lf in self._leaves):
            self.atom_signals = tuple(_bare_signal(lf.expr_pos) for lf in self._leaves)

    # -- structure ----------------------------------------------------------------------------------------------
    def _walk(self, n: _Node) -> Iterable[_Node]:
        yield n
        for c in n.children:
            yield from self._walk(c)

    def _annotate(self, n: _Node) -> bool:
        """Compute horizons; return whether the subtree is in the fast fragment."""
        ok = all([self._annotate(c) for c in n.children])
        child_h = max((c.horizon for c in n.children), default=0.0)
        if n.op in ("F", "G", "U", "R"):
            if n.interval is None:
                n.horizon = INF
                self._unbounded.append(n)
            else:
                n.horizon = n.interval[1] + child_h
                if not math.isfinite(child_h):
                    ok = False  # an unbounded operator inside a bounded one
        else:
            n.horizon = child_h
        return ok

    def _flatten(self) -> list[tuple[int, str, tuple[int, ...], tuple[int, int] | None, int]]:
        """The NNF tree in post-order as (slot, op, child slots, interval, leaf) for a loop without recursion;
        every node's slot is recorded in ``self._slot``."""
        program: list[tuple[int, str, tuple[int, ...], tuple[int, int] | None, int]] = []
        self._slot: dict[int, int] = {}

        def visit(n: _Node) -> int:
            kids = tuple(visit(c) for c in n.children)
            slot = len(program)
            program.append((slot, n.op, kids, n.interval, n.leaf))
            self._slot[id(n)] = slot
            return slot

        visit(self.root)
        self._var_slots = [self._slot[id(u)] for u in self._unbounded]
        return program

    def _start_values(self, leaves: Array) -> Array:
        """(..., M) values at the window's first sample of the unbounded temporal nodes, from leaf values
        (L, ..., T); the root, needed only there, is reduced rather than accumulated."""
        # Signals are kept in reversed time (index -1 is the window's first sample), so that the unbounded
        # operators are plain forward accumulations.
        vals: list[Array] = []
        root_slot = len(self._program) - 1
        root_value: Array | None = None
        reversed_leaves = leaves[..., ::-1]
        for slot, op, kids, interval, leaf in self._program:
            if op == "leaf":
                v = reversed_leaves[leaf]
            elif op == "and":
                v = np.minimum(vals[kids[0]], vals[kids[1]])
            elif op == "or":
                v = np.maximum(vals[kids[0]], vals[kids[1]])
            elif slot == root_slot and interval is None and op in ("F", "G"):
                root_value = vals[kids[0]].max(axis=-1) if op == "F" else vals[kids[0]].min(axis=-1)
                break
            elif interval is None and op == "F":
                v = np.maximum.accumulate(vals[kids[0]], axis=-1)
            elif interval is None and op == "G":
                v = np.minimum.accumulate(vals[kids[0]], axis=-1)
            else:  # bounded operators and until: the general evaluator, in forward time
                v = _eval_numeric(self._node_at(slot), list(leaves))[..., ::-1]
            vals.append(v)
        out = np.empty(leaves.shape[1:-1] + (len(self._var_slots),))
        for i, slot in enumerate(self._var_slots):
            out[..., i] = root_value if (slot == root_slot and root_value is not None) else vals[slot][..., -1]
        return out

    def _node_at(self, slot: int) -> _Node:
        for n in self._walk(self.root):
            if self._slot[id(n)] == slot:
                return n
        raise KeyError(slot)

    # -- leaf signals -------------------------------------------------------------------------------------------
    def leaf_values(self, signals: Mapping[str, Array]) -> Array:
        """(L, ..., T) leaf robustness from signal arrays (..., T) keyed by name."""
        missing = [s for s in self.signal_names if s not in signals]
        if missing:
            raise RulesError(f"formula '{self.text}': no values for signal(s) {', '.join(missing)}")
        values = [np.asarray(_eval_expr(lf.expr_pos, signals), dtype=float) for lf in self._leaves]
        shape = np.broadcast_shapes(*[v.shape for v in values])
        out = np.empty((len(values),) + shape)
        for i, (lf, v) in enumerate(zip(self._leaves, values, strict=True)):
            if lf.is_eq:
                np.abs(v, out=out[i])
                out[i] *= lf.sign
            else:
                np.multiply(v, lf.sign, out=out[i])
        return out

    # -- whole traces -------------------------------------------------------------------------------------------
    def robustness_signal(self, signals: Mapping[str, Array]) -> Array:
        """Robustness at every time: (..., T) from signals (..., T). Traces need at least 1 sample."""
        leaves = self.leaf_values(signals)
        return _eval_numeric(self.root, list(leaves))

    def robustness(self, signals: Mapping[str, Array]) -> Array:
        """Robustness at time 0 of each trace: (...,) from signals (..., T)."""
        return self.robustness_signal(signals)[..., 0]

    def robustness_leaves(self, leaves: Array) -> Array:
        """Robustness at time 0 from leaf values (L, ..., T)."""
        return _eval_numeric(self.root, list(leaves))[..., 0]

    # -- prefix summaries (the search's fast path) -------------------------------------------------------------
    def summarize(self, leaves: Array) -> Summary:
        """Summary of prefixes given their leaf values (L, ..., n)."""
        leaves = np.asarray(leaves, dtype=float)
        n = leaves.shape[-1]
        boundary = n - self.window
        if not self.incremental or boundary <= 0:
            return Summary(n, None, leaves)
        nodes: dict[int, Array] = {}
        _eval_numeric(self.root, list(leaves), nodes)
        sym = self._symbolic(self.root, nodes, boundary)
        coef = sym[..., 0, :] if sym.ndim == leaves.ndim else self._lat.const(sym[..., 0])
        return Summary(n, coef, leaves[..., n - self.window:])

    def extend(self, summary: Summary, segment: Array) -> Summary:
        """Summary of the prefixes followed by ``segment`` (L, ..., m) leaf values (batch axes as the summary's)."""
        segment = np.asarray(segment, dtype=float)
        n = summary.length + segment.shape[-1]
        window = np.concatenate([summary.leaves, segment], axis=-1)
        if summary.coef is None:
            return self.summarize(window)
        m = segment.shape[-1]
        if self._lat.m == 0:  # no unbounded operator: robustness at 0 was fixed once the prefix passed W
            return Summary(n, summary.coef, window[..., window.shape[-1] - self.window:])
        nodes: dict[int, Array] = {}
        _eval_numeric(self.root, list(window), nodes)
        syms: dict[int, Array] = {}
        self._symbolic(self.root, nodes, m, syms)
        g = np.stack([syms[id(u)][..., 0, :] for u in self._unbounded], axis=-2)  # (..., M, K)
        coef = self._lat.compose(summary.coef, g)
        return Summary(n, coef, window[..., window.shape[-1] - self.window:])

    def children(self, summary: Summary, child_leaves: Array) -> Array:
        """Robustness at time 0 of prefix + each child: child_leaves (L, ..., B, m) -> (..., B), where "..." are
        the summary's batch axes."""
        child_leaves = np.asarray(child_leaves, dtype=float)
        if summary.leaves.shape[-1] == 0:
            window = child_leaves
        else:
            prefix = np.broadcast_to(summary.leaves[..., None, :],
                                     child_leaves.shape[:-1] + (summary.leaves.shape[-1],))
            window = np.concatenate([prefix, child_leaves], axis=-1)
        if summary.coef is None:
            return self.robustness_leaves(window)
        if self._lat.m == 0:
            return np.broadcast_to(summary.coef[..., None, 0], child_leaves.shape[1:-1]).copy()
        return self._lat.evaluate(summary.coef, self._start_values(window))

    def _symbolic(self, node: _Node, nodes: Mapping[int, Array], length: int,
                  record: dict[int, Array] | None = None) -> Array:
        """Value of ``node`` over the first ``length`` samples of the window as a polynomial in the variables
        at ``length``: (..., length) when it does not depend on them, else (..., length, K)."""
        lat = self._lat
        if math.isfinite(node.horizon):
            val = nodes[id(node)][..., :length]
        elif node.op in ("and", "or"):
            a, b = (self._symbolic(c, nodes, length, record) for c in node.children)
            if a.ndim < b.ndim:
                a, b = b, a
            if b.ndim < a.ndim:  # a polynomial with a constant: coefficient-wise
                val = np.minimum(a, b[..., None]) if node.op == "and" else a.copy()
                if node.op == "or":
                    val[..., 0] = np.maximum(val[..., 0], b)
            else:
                val = lat.dmin(a, b) if node.op == "and" else np.maximum(a, b)
        elif node.op in ("F", "G"):
            c = self._symbolic(node.children[0], nodes, length, record)
            const = c.ndim == nodes[id(self.root)].ndim
            bit = 1 << node.var
            if node.op == "F":
                val = lat.const(_rev_cummax(c)) if const else _rev_cummax_rows(c)
                val[..., bit] = INF
            elif const:
                val = np.full(c.shape + (lat.k,), -INF)
                val[..., bit] = _rev_cummin(c)
            else:
                val = lat.min_var(lat.rev_scan_min(c), node.var)
        else:  # unbounded U / R: sequential over the segment
            c = self._symbolic(node.children[0], nodes, length, record)
            d = self._symbolic(node.children[1], nodes, length, record)
            ndim = nodes[id(self.root)].ndim
            cp = lat.const(c) if c.ndim == ndim else c
            dp = lat.const(d) if d.ndim == ndim else d
            val = np.empty(cp.shape)
            cur = lat.var(node.var, cp.shape[:-2])
            for t in range(length - 1, -1, -1):
                if node.op == "U":
                    cur = np.maximum(dp[..., t, :], lat.dmin(cp[..., t, :], cur))
                else:
                    cur = lat.dmin(dp[..., t, :], np.maximum(cp[..., t, :], cur))
                val[..., t, :] = cur
        if record is not None:
            record[id(node)] = val
        return val


def _rev_cummax_rows(a: Array) -> Array:
    """Reverse cumulative max along the time axis of a (..., T, K) polynomial signal (coefficient-wise max is
    the lattice max)."""
    return np.maximum.accumulate(a[..., ::-1, :], axis=-2)[..., ::-1, :].copy()


def compile_formula(text: str, signals: Iterable[str], where: str = "formula") -> CompiledFormula:
    """Parse ``text`` with rtamt and compile it."""
    return CompiledFormula(parse_formula(text, signals, where), text)


def rtamt_robustness(text: str, signals: Mapping[str, Sequence[float] | Array]) -> float:
    """Reference robustness at time 0 computed by rtamt (slow: for tests and benchmarks only).

    Guards against rtamt's traps: a fresh specification per call (a reused one silently keeps variables left
    out of a later call), and a clear error for a one-sample trace (which rtamt cannot evaluate).
    """
    import rtamt

    lengths = {len(v) for v in signals.values()}
    if len(lengths) != 1:
        raise RulesError("all signals of a trace must have the same length")
    (length,) = lengths
    if length < 2:
        raise RulesError("rtamt cannot evaluate a trace of fewer than 2 samples")
    spec = rtamt.StlDiscreteTimeSpecification(semantics=rtamt.Semantics.STANDARD)
    for name in signals:
        spec.declare_var(name, "float")
    spec.spec = text
    spec.parse()
    data: dict[str, list[float]] = {"time": [float(i) for i in range(length)]}
    data.update({k: [float(x) for x in v] for k, v in signals.items()})
    out = spec.evaluate(data)
    return float(out[0][1])
