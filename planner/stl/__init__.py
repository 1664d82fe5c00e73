"""Signal Temporal Logic: formulas parsed through rtamt, and a compiled numpy evaluator that agrees with it.

Semantics: rtamt's discrete-time, standard (quantitative) semantics over a finite trace sampled at 1 Hz (the
robustness of each operator is listed in :mod:`planner.stl.evaluate`).

Accepted: comparisons, arithmetic (+, -, *, /, abs) over signals and constants, ``not``, ``and``, ``or``, ``->``
(implies), and ``eventually``, ``always``, ``until``, each unbounded or over a whole-second interval ``[a,b]``.
Anything else rtamt can parse (next, prev, once, historically, since, rise, fall, xor, iff, sqrt, exp, pow, ...)
is refused with a :class:`~core.errors.RulesError` that says which operator and where.

The modules, in the order they build on each other (they import one another directly, never through this
package):

- :mod:`planner.stl.syntax`: the formula trees (:class:`Expr`, :class:`Formula`), parsing through rtamt with
  errors in plain words (:func:`parse_formula`), and :func:`rtamt_robustness`, rtamt's own robustness (the
  oracle of the tests and benchmarks).
- :mod:`planner.stl.evaluate`: negation normal form and the numeric evaluation of whole traces, vectorised over
  leading batch axes.
- :mod:`planner.stl.incremental`: :class:`CompiledFormula` (:func:`compile_formula`) and the fast path the search
  uses (``CompiledFormula.summarize`` / ``extend`` / ``children``): a prefix shared by all children of a search
  node is summarised (:class:`Summary`) by 2**M lattice-polynomial coefficients, so that a child costs one
  evaluation of the formula over its own samples. Formulas outside that fragment, or with more than
  MAX_SUMMARY_VARIABLES unbounded operators, fall back to evaluating the whole trace: still exact, just not
  incremental.
"""

from planner.stl.incremental import MAX_SUMMARY_VARIABLES, CompiledFormula, Summary, compile_formula
from planner.stl.syntax import Expr, Formula, parse_formula, rtamt_robustness

__all__ = [
    "Expr",
    "Formula",
    "parse_formula",
    "CompiledFormula",
    "Summary",
    "compile_formula",
    "rtamt_robustness",
    "MAX_SUMMARY_VARIABLES",
]
