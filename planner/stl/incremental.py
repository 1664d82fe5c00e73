"""Compiled STL formulas and the incremental prefix summaries the search uses.

:class:`CompiledFormula` (from :func:`compile_formula`) evaluates a formula over whole traces
(``robustness``, ``robustness_signal``, with ``planner.stl.evaluate``) and, for the search
(``CompiledFormula.summarize`` / ``extend`` / ``children``), over traces that are a prefix shared by all children
of a search node plus each child's own samples.

Fast path: the formula is put in negation normal form; every unbounded temporal node u gets a variable X_u, its
value at the boundary time n' = n - W (W = the largest horizon of the bounded subformulas). The robustness at
time 0 is then a monotone max-min (lattice) polynomial of those variables, kept in disjunctive normal form as
2**M coefficients c_S (``_Lattice``):

    rho(0) = max over subsets S of min(c_S, min over u in S of X_u)

So a prefix is summarised (:class:`Summary`) by 2**M numbers; a child costs one evaluation of the formula over
its own samples (plus W shared ones) to get X, and appending a segment to a prefix composes polynomials over that
segment only. Formulas outside that fragment (an unbounded operator inside a bounded one) or with more than
MAX_SUMMARY_VARIABLES unbounded operators fall back to evaluating the whole trace, vectorised over the children:
still exact, just not incremental.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.errors import RulesError
from planner.stl.evaluate import (
    INF,
    _apply,
    _bare_signal,
    _eval_expr,
    _eval_numeric,
    _Leaf,
    _nnf,
    _Node,
    _rev_cummax,
    _rev_cummin,
)
from planner.stl.syntax import Formula, parse_formula

Array = NDArray[np.float64]

#: Above this many unbounded temporal operators the prefix summary (2**M coefficients) is not used.
MAX_SUMMARY_VARIABLES = 6
#: From this many coefficients (2**M) on, ``_Lattice.dmin`` multiplies only the subsets in use.
_SPARSE_FROM = 16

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

    def const(self, value: Array) -> Array:
        out = np.full(np.shape(value) + (self.k,), -INF)
        out[..., 0] = value
        return out

    def var(self, u: int, shape: tuple[int, ...] = ()) -> Array:
        out = np.full(shape + (self.k,), -INF)
        out[..., 1 << u] = INF
        return out

    def dmin(self, f: Array, g: Array) -> Array:
        """min(f, g): the coefficient of U is the max over S | T = U of min(f_S, g_T).

        Over the pairs of subsets with a finite coefficient somewhere in f and in g only, when that saves work:
        the polynomials of a search hold a handful of their 2**M coefficients."""
        if self.k >= _SPARSE_FROM:
            fa = np.flatnonzero((f > -INF).reshape(-1, self.k).any(axis=0))
            ga = np.flatnonzero((g > -INF).reshape(-1, self.k).any(axis=0))
            if fa.size * ga.size * 4 <= self.k * self.k:
                s = np.repeat(fa, ga.size)
                t = np.tile(ga, fa.size)
                union = s | t
                order = np.argsort(union, kind="stable")
                subsets, starts = np.unique(union[order], return_index=True)
                out = np.full(np.broadcast_shapes(f.shape, g.shape), -INF)
                if s.size:
                    prod = np.minimum(f[..., s[order]], g[..., t[order]])
                    out[..., subsets] = np.maximum.reduceat(prod, starts, axis=-1)
                return out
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
        """f(g_1(Y), ..., g_M(Y)) for f = coef (..., K) and g (..., M, K) polynomials in new variables Y.

        f = max_S min(c_S, min_{u in S} g_u): only the subsets S with a finite coefficient somewhere in the batch
        contribute (a search node's polynomial has a handful of its 2**M), and the products min_{u in S} g_u are
        built from their subsets without the lowest variable, each once."""
        active = np.flatnonzero((coef > -INF).reshape(-1, self.k).any(axis=0))
        products: dict[int, Array] = {}

        def product(subset: int) -> Array:
            got = products.get(subset)
            if got is None:
                low = (subset & -subset).bit_length() - 1
                rest = subset & (subset - 1)
                got = g[..., low, :] if rest == 0 else self.dmin(product(rest), g[..., low, :])
                products[subset] = got
            return got

        out = np.full(coef.shape, -INF)
        for subset in active:
            if subset == 0:  # the constant term: min(c_0, +inf) at the empty product
                np.maximum(out[..., 0], coef[..., 0], out=out[..., 0])
            else:
                np.maximum(out, np.minimum(product(int(subset)), coef[..., subset, None]), out=out)
        return out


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
            else:  # bounded operators and until: the general evaluator's step, in forward time
                v = _apply(op, interval, [vals[k][..., ::-1] for k in kids])[..., ::-1]
            vals.append(v)
        out = np.empty(leaves.shape[1:-1] + (len(self._var_slots),))
        for i, slot in enumerate(self._var_slots):
            out[..., i] = root_value if (slot == root_slot and root_value is not None) else vals[slot][..., -1]
        return out

    # -- leaf signals -------------------------------------------------------------------------------------------
    def leaf_values(self, signals: Mapping[str, Array]) -> Array:
        """(L, ..., T) leaf robustness from signal arrays (..., T) keyed by name."""
        missing = [s for s in self.signal_names if s not in signals]
        if missing:
            raise RulesError(f"formula '{self.text}': no values for signal(s) {', '.join(missing)}")
        return leaf_values(self._leaves, signals)

    @property
    def leaves(self) -> tuple[_Leaf, ...]:
        """The formula's comparisons in leaf order (``leaf_values`` rows); equal comparisons of two formulas are
        equal (hashable) leaves, so that callers evaluating several formulas can compute shared ones once."""
        return tuple(self._leaves)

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

    @property
    def summary_size(self) -> int:
        """How many numbers a prefix summary of this formula holds per prefix (per search node): the last W samples
        of its L leaves and 2**M coefficients, L * W + 2**M; 0 for a formula outside the fast fragment, whose
        prefixes are kept whole instead."""
        if not self.incremental:
            return 0
        return len(self._leaves) * self.window + self._lat.k

    def best_case(self, summary: Summary) -> Array:
        """The highest robustness any continuation of the summarised prefixes can reach, (...,): the polynomial
        with every variable at +inf (it is monotone in them), so a value <= 0 means the prefix has already decided
        the formula violated whatever follows. +inf when the summary does not bound it (a prefix shorter than the
        window, or a formula outside the fast fragment)."""
        if summary.coef is None:
            return np.full(summary.leaves.shape[1:-1], INF)
        return summary.coef.max(axis=-1)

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


def leaf_values(leaves: Sequence[_Leaf], signals: Mapping[str, Array]) -> Array:
    """(L, ..., T) robustness of the comparisons ``leaves`` from signal arrays (..., T) keyed by name."""
    values = [np.asarray(_eval_expr(lf.expr_pos, signals), dtype=float) for lf in leaves]
    shape = np.broadcast_shapes(*[v.shape for v in values])
    out = np.empty((len(values),) + shape)
    for i, (lf, v) in enumerate(zip(leaves, values, strict=True)):
        if lf.is_eq:
            np.abs(v, out=out[i])
            out[i] *= lf.sign
        else:
            np.multiply(v, lf.sign, out=out[i])
    return out


def _rev_cummax_rows(a: Array) -> Array:
    """Reverse cumulative max along the time axis of a (..., T, K) polynomial signal (coefficient-wise max is
    the lattice max)."""
    return np.maximum.accumulate(a[..., ::-1, :], axis=-2)[..., ::-1, :].copy()


def compile_formula(text: str, signals: Iterable[str], where: str = "formula") -> CompiledFormula:
    """Parse ``text`` with rtamt and compile it."""
    return CompiledFormula(parse_formula(text, signals, where), text)
