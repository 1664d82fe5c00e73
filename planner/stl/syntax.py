"""STL front end: formula trees, parsing through rtamt with errors in plain words, and rtamt's own robustness.

:func:`parse_formula` checks the names first (rtamt would silently declare an unknown one), lets rtamt parse the
text, and converts its syntax tree into a :class:`Formula` over :class:`Expr` arithmetic, restricted to the
accepted operators: comparisons, arithmetic (+, -, *, /, abs) over signals and constants, not, and, or, implies,
and eventually, always, until, unbounded or over a whole-second interval [a,b] (the trace is sampled at 1 Hz).
Anything else rtamt can parse (next, prev, once, historically, since, rise, fall, xor, iff, sqrt, exp, pow, ...)
is refused with a :class:`~core.errors.RulesError` that says which operator and where; rtamt's own syntax errors
are reworded into a line, a column and a cause.

What a formula may cost is bounded, each bound far above what the shipped rules need (in brackets): at most
MAX_FORMULA_CHARS characters (345), MAX_FORMULA_NODES nodes of its syntax tree, every operator, comparison,
signal and number counted (71), MAX_FORMULA_DEPTH levels of nesting (12), and a horizon (the seconds ahead its
value at a time depends on: the sum of the nested intervals' upper ends) of at most MAX_HORIZON_S (20). The
characters and the nesting of brackets are checked before rtamt sees the text, so that its parser never
recurses without end; a formula above a bound is refused with the bound and the formula's value.

:func:`rtamt_robustness` evaluates a formula with rtamt itself: slow, it is the oracle the tests and benchmarks
compare ``planner.stl.evaluate`` and ``planner.stl.incremental`` with.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.errors import RulesError

Array = NDArray[np.float64]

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
#: Every word rtamt's lexer reads as something other than a name (its operators have one-letter aliases: G, F,
#: U, ...), and "time", the name of its time stamps: none of them can name a signal or a region.
RESERVED_NAMES: frozenset[str] = frozenset(_KEYWORDS | {
    "G", "F", "X", "U", "H", "O", "S", "Y", "W", "TRUE", "FALSE", "ps", "topic", "import", "input", "output",
    "internal", "const", "real", "float", "long", "complex", "int", "bool", "assertion", "specification", "from",
    "time"})

#: Bounds on what one formula may cost (see the module docstring).
MAX_FORMULA_CHARS = 10_000
MAX_FORMULA_NODES = 1_000
MAX_FORMULA_DEPTH = 40
#: The longest horizon (s) a formula may look ahead: every interval's upper end, and their sum along a nesting.
MAX_HORIZON_S = 3_600
#: A number in a formula longer than this many characters is refused (rtamt would convert it to inf or fail).
_MAX_NUMBER_CHARS = 30
#: The characters of the accepted syntax (rtamt's lexer knows a few more, which it drops with a message on
#: stderr, or uses for what this project refuses: ';' starts a second specification, '@' a ROS topic).
_ALLOWED_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_ \t\r\n()[]+-*/<>=!&|,.:")
_NUMBER = re.compile(r"(?<![A-Za-z0-9_.])[0-9][0-9.]*(?:[eE][+-]?[0-9]+)?")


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


def _listing(names: Sequence[str], most: int = 20) -> str:
    """Names joined by commas, the first ``most`` of them and how many more."""
    shown = ", ".join(names[:most])
    return shown if len(names) <= most else f"{shown} and {len(names) - most} more"


def _check_text(text: str, where: str) -> None:
    """Refuse, before rtamt parses it, a formula too long, with a character outside the syntax, brackets nested
    too deeply or a number too long to be one."""
    if len(text) > MAX_FORMULA_CHARS:
        raise RulesError(f"{where}: the formula has {len(text):,} characters, more than the {MAX_FORMULA_CHARS:,} "
                         "a formula may have")
    depth = 0
    for i, c in enumerate(text):
        if c not in _ALLOWED_CHARS:
            raise RulesError(f"{where}: column {i + 1}: the character {c!r} is not part of the formula syntax")
        if c in "([":
            depth += 1
            if depth > MAX_FORMULA_DEPTH:
                raise RulesError(f"{where}: column {i + 1}: brackets nested more than {MAX_FORMULA_DEPTH} deep")
        elif c in ")]":
            depth -= 1
    for m in _NUMBER.finditer(text):
        if len(m.group(0)) > _MAX_NUMBER_CHARS:
            raise RulesError(f"{where}: column {m.start() + 1}: the number {m.group(0)[:12]}... is longer than "
                             f"{_MAX_NUMBER_CHARS} characters")


def _measure(f: Formula) -> tuple[int, int, int]:
    """(nodes, depth, horizon in samples) of a formula tree: every formula and expression node counted, the depth
    in nodes along the longest path, the horizon the largest sum of the intervals' upper ends along a path."""
    nodes = 0
    depth = 0
    horizon = 0
    stack: list[tuple[Formula | Expr, int, int]] = [(f, 1, 0)]
    while stack:
        node, d, h = stack.pop()
        nodes += 1
        depth = max(depth, d)
        if isinstance(node, Formula):
            h += node.interval[1] if node.interval is not None else 0
            horizon = max(horizon, h)
            stack.extend((c, d + 1, h) for c in node.children)
            stack.extend((e, d + 1, h) for e in (node.lhs, node.rhs) if e is not None)
        else:
            stack.extend((a, d + 1, h) for a in node.args)
    return nodes, depth, horizon


def check_cost(f: Formula, where: str) -> None:
    """RulesError when ``f`` has more than MAX_FORMULA_NODES nodes, is nested deeper than MAX_FORMULA_DEPTH or
    looks further ahead than MAX_HORIZON_S seconds."""
    nodes, depth, horizon = _measure(f)
    if nodes > MAX_FORMULA_NODES:
        raise RulesError(f"{where}: the formula has {nodes:,} nodes (operators, comparisons, signals and numbers), "
                         f"more than the {MAX_FORMULA_NODES:,} a formula may have")
    if depth > MAX_FORMULA_DEPTH:
        raise RulesError(f"{where}: the formula is nested {depth} levels deep, more than the {MAX_FORMULA_DEPTH} "
                         "a formula may have")
    if horizon > MAX_HORIZON_S:
        raise RulesError(f"{where}: the formula looks {horizon:,} s ahead (the sum of its nested intervals' upper "
                         f"ends), more than the {MAX_HORIZON_S:,} s a formula may")


#: What the cached parser puts where a message names the formula; ``parse_formula`` puts its ``where`` there.
_WHERE = "<where>"


def parse_formula(text: str, signals: Iterable[str], where: str = "formula") -> Formula:
    """Parse ``text`` (rtamt syntax) over the given signal names into a :class:`Formula`.

    ``where`` prefixes every error message (e.g. "rules.toml, rule 'landing'"). Raises RulesError with the
    position and the cause in plain words for syntax errors, unknown names, refused operators and formulas
    beyond the bounds. A formula is parsed once per set of signal names (rtamt takes milliseconds; a rules file
    instantiates one rule to the same text for many scenarios); formulas are immutable, so they are shared.
    """
    try:
        return _parse(text, tuple(sorted(set(signals))))
    except RulesError as exc:
        message = str(exc)
        raise RulesError(where + message[len(_WHERE):] if message.startswith(_WHERE) else message) from None


@functools.lru_cache(maxsize=512)
def _parse(text: str, names: tuple[str, ...]) -> Formula:
    import rtamt  # imported lazily: it pulls in antlr and is slow to import
    from rtamt.exception.exception import RTAMTException

    where = _WHERE
    if not text or not text.strip():
        raise RulesError(f"{where}: the formula is empty")
    _check_text(text, where)
    # rtamt silently declares unknown names (with a warning) or raises a bare KeyError: check first.
    known = set(names)
    used: set[str] = set()
    for m in _IDENT.finditer(text):
        ident = m.group(0)
        if ident in _KEYWORDS:
            continue
        if ident in known:
            used.add(ident)
            continue
        if m.start() > 0 and (text[m.start() - 1].isdigit() or text[m.start() - 1] == "."):
            continue  # a unit suffix like "10s", or the exponent of a number like "1e5"
        raise RulesError(f"{where}: column {m.start() + 1}: unknown signal or region '{ident}' "
                         f"(known: {_listing(names)})")
    spec = rtamt.StlDiscreteTimeSpecification(semantics=rtamt.Semantics.STANDARD)
    for n in sorted(used):  # only the names the formula reads: a file's other regions cost rtamt nothing
        spec.declare_var(n, "float")
    spec.spec = text
    try:
        spec.parse()
    except RTAMTException as exc:
        raise RulesError(f"{where}: {_clean_rtamt_message(str(exc))}") from None
    except KeyError as exc:
        name = str(exc.args[0]) if exc.args else "?"
        raise RulesError(f"{where}: {_first_use(text, name)}: unknown signal or region '{name}'") from None
    except RecursionError:
        raise RulesError(f"{where}: rtamt cannot parse the formula: it nests or chains operators too deeply "
                         f"(a formula may nest {MAX_FORMULA_DEPTH} levels)") from None
    except Exception as exc:  # rtamt raises assorted internal errors on odd input
        raise RulesError(f"{where}: cannot parse the formula ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:200]})") from None
    if not spec.ast.specs:
        raise RulesError(f"{where}: the formula is empty")
    top = spec.ast.specs[-1]
    try:
        formula = _convert(top, text, where)
    except RecursionError:
        raise RulesError(f"{where}: the formula is nested more than {MAX_FORMULA_DEPTH} levels deep") from None
    check_cost(formula, where)
    if not formula.signals():
        raise RulesError(f"{where}: the formula reads no signal or region, so its value does not depend on the "
                         "flight")
    return formula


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
    if end > MAX_HORIZON_S:
        raise RulesError(f"{where}: interval [{node.begin},{node.end}] reaches {end} s ahead, more than the "
                         f"{MAX_HORIZON_S:,} s a formula may look ahead")
    return int(begin), int(end)


def _convert_expr(node: Any, text: str, where: str) -> Expr:
    kind = type(node).__name__
    if kind == "Variable":
        return Expr("var", name=node.var)
    if kind == "Constant":
        try:
            value = float(node.val)
        except (OverflowError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            raise RulesError(f"{where}: a number in the formula is too large to be a finite number")
        return Expr("const", value=value)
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
# The reference: rtamt itself
# --------------------------------------------------------------------------------------------------------------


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
