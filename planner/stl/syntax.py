"""STL front end: formula trees, parsing through rtamt with errors in plain words, and rtamt's own robustness.

:func:`parse_formula` checks the names first (rtamt would silently declare an unknown one), lets rtamt parse the
text, and converts its syntax tree into a :class:`Formula` over :class:`Expr` arithmetic, restricted to the
accepted operators: comparisons, arithmetic (+, -, *, /, abs) over signals and constants, not, and, or, implies,
and eventually, always, until, unbounded or over a whole-second interval [a,b] (the trace is sampled at 1 Hz).
Anything else rtamt can parse (next, prev, once, historically, since, rise, fall, xor, iff, sqrt, exp, pow, ...)
is refused with a :class:`~core.errors.RulesError` that says which operator and where; rtamt's own syntax errors
are reworded into a line, a column and a cause.

:func:`rtamt_robustness` evaluates a formula with rtamt itself: slow, it is the oracle the tests and benchmarks
compare ``planner.stl.evaluate`` and ``planner.stl.incremental`` with.
"""

from __future__ import annotations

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
