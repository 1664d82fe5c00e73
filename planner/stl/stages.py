"""The stages of a sequenced eventuality, derived from a formula's structure (for the search's shaping).

A *sequenced eventuality* is ``eventually(a and ... and eventually(b and ... eventually(c)))``: stage 1 is met
when ``a`` (with the conjuncts beside it) holds, stage 2 when ``b`` holds later, and so on. On a partial trace its
robustness says only how far the *next unmet* stage is, and nothing of the stages already flown. Its *stage
prefixes* say that too: prefix k is the formula with every continuation below depth k dropped, so

    landing  = eventually(dw and G(no_loop) and eventually(base and eventually(always(final))))
    prefix 1 = eventually(dw and G(no_loop))
    prefix 2 = eventually(dw and G(no_loop) and eventually(base))
    prefix 3 = landing

Each prefix is an ordinary STL formula (robustness exactly rtamt's); prefix k holds on a trace that has flown
the first k stages in order. A continuation is a conjunct that is itself an ``eventually`` (bounded or not)
directly under an ``eventually``; ``and`` nests are flattened. A conjunction at the top has the stages of its
conjuncts side by side: its prefix k is the conjunction of each conjunct's prefix k (or the conjunct itself when it
has fewer stages), so a guard beside a chain, ``always(dw -> G(no_loop)) and eventually(dw and eventually(...))``,
is part of every prefix. Anything else (a rule that is ``always(...)``, a disjunction, an implication at the top)
is one stage.
"""

from __future__ import annotations

from planner.stl.syntax import Formula


def _conjuncts(f: Formula) -> list[Formula]:
    if f.op == "and":
        return [c for child in f.children for c in _conjuncts(child)]
    return [f]


def _conjunction(parts: list[Formula]) -> Formula:
    out = parts[0]
    for p in parts[1:]:
        out = Formula("and", (out, p))
    return out


def n_stages(f: Formula) -> int:
    """How many stages the formula's sequenced eventualities have (1 for a formula that has none)."""
    if f.op == "and":
        return max(n_stages(c) for c in _conjuncts(f))
    if f.op != "eventually":
        return 1
    continuations = [c for c in _conjuncts(f.children[0]) if c.op == "eventually"]
    return 1 + max((n_stages(c) for c in continuations), default=0)


def _truncate(f: Formula, k: int) -> Formula | None:
    """``f`` with its continuations below depth ``k`` dropped; None when nothing of it is left (true)."""
    if f.op == "and":
        parts = [t for c in _conjuncts(f) if (t := _truncate(c, k)) is not None]
        return _conjunction(parts) if parts else None
    if f.op != "eventually":
        return f
    kept: list[Formula] = []
    for c in _conjuncts(f.children[0]):
        if c.op != "eventually":
            kept.append(c)
        elif k > 1:
            t = _truncate(c, k - 1)
            if t is not None:
                kept.append(t)
    if not kept:
        return None
    return Formula("eventually", (_conjunction(kept),), f.interval)


def stage_prefixes(f: Formula) -> list[Formula]:
    """[prefix 1, ..., prefix K] with prefix K = ``f`` itself (see the module docstring); a prefix that would be
    empty (``eventually(eventually(x))`` cut below the outer one) is left out."""
    k_max = n_stages(f)
    out = [t for k in range(1, k_max) if (t := _truncate(f, k)) is not None]
    return [*out, f]


def exact_when_padded(f: Formula) -> bool:
    """Whether repeating a trace's last sample leaves the formula's robustness at every time unchanged: true when no
    temporal operator has an interval starting after 0 (then a window that reaches past the end sees the last
    sample already). The search scores a child that meets an event (goal, ground, boundary) on its samples up to
    the event by repeating the event sample, which is exact for such formulas."""
    if f.interval is not None and f.interval[0] > 0:
        return False
    return all(exact_when_padded(c) for c in f.children)
