"""Traffic-pattern rules as data: a TOML file of regions and STL rules, compiled once per scenario.

File format (see ``planner/data/kbtp_rules.toml``, the default)::

    [regions.downwind_26]            # a box in the runway frame; every bound names its unit
    x_m = [-1000, 2500]
    y_m = [-1800, -500]
    alt_ft_msl = [1900, 2600]        # also alt_m_msl, agl_ft, agl_m

    [rules.landing]
    description = "..."
    robustness_scale = 200           # optional: a meaningful margin in the robustness' units (m here)
    hard = false                     # optional: true ends a search path that violates it, as a failure
    hard_margin = 0                  # optional, with hard: the search ends a path already at this robustness
    applies_to = "landing"           # "landing", "takeoff", "all", or a list of scenarios like ["W->R26", "*->R08"]
    formula = "eventually(downwind_{runway} and eventually(base_{runway} and eventually(always(final_{runway}))))"

A formula is rtamt syntax over the state signals (``STATE_SIGNALS``) and the region names. Placeholders are
filled per scenario, so one rule serves every runway and direction: ``{runway}`` ("08" or "26": the landing
runway, or the departure runway of a takeoff), ``{goal}``, ``{start}`` and ``{runway_heading_deg}`` (true bearing
of the landing or departure direction).

A region's signal is its signed margin in metres: the minimum over its bounds of (value - lower) and
(upper - value), which is the robustness of the conjunction of its inequalities.

Separation from other traffic is declared like a region, by its minima::

    [separation.traffic_sep]
    horizontal_m = 500               # also horizontal_ft
    vertical_m = 150                 # also vertical_ft

Its signal is the margin of "every other aircraft is at least horizontal_m away horizontally or vertical_m
vertically": the minimum over the aircraft of max(horizontal distance - horizontal_m, vertical distance -
vertical_m), metres, which is the robustness of the conjunction over the aircraft of (h >= H or v >= V). It needs
the other aircraft's positions at the samples' times (``signals(..., traffic=)``); with none known it is
NO_TRAFFIC_MARGIN_M. A rule that reads a separation signal applies only to flights with traffic
(``compile_scenario(..., traffic=True)``), so that a flight alone is scored exactly as without the rule.

Bounds on what a file may cost, each far above what the shipped files need (in brackets): at most
MAX_RULES_FILE_BYTES bytes (7.9 kB), MAX_REGIONS regions and separations (21) and MAX_RULES rules (4); region bounds
within ``airfield.MAX_COORDINATE_M`` of the origin; each formula within the bounds of ``planner.stl.syntax`` (size,
nesting, horizon); and, per scenario, prefix summaries of at most MAX_SUMMARY_NUMBERS numbers per search node over
all its rules and their stages (544). Names are plain ASCII identifiers that rtamt does not reserve.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from string import Formatter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core import airfield, units
from core.errors import RulesError
from core.kinematic import CHI, VS, V, X, Y, Z
from planner.stl import CompiledFormula, Formula, Summary, compile_formula
from planner.stl.incremental import leaf_values
from planner.stl.stages import stage_prefixes
from planner.stl.syntax import RESERVED_NAMES

Array = NDArray[np.float64]

#: State signals at 1 Hz: x, y (m, runway frame), alt (m MSL), agl (m above the field), heading (deg true),
#: speed (m/s airspeed), vs (m/s, climb positive), ux, uy (the direction of flight as a unit vector in the runway
#: frame: ux = cos(course), along +x toward the 26 threshold; uy = sin(course), along +y; no wrap-around, unlike
#: heading).
STATE_SIGNALS = ("x", "y", "alt", "agl", "heading", "speed", "vs", "ux", "uy")

#: Region bound keys -> (signal, metres per unit, offset added after scaling)
_BOUND_KEYS: dict[str, tuple[str, float, float]] = {
    "x_m": ("x", 1.0, 0.0),
    "y_m": ("y", 1.0, 0.0),
    "alt_m_msl": ("alt", 1.0, 0.0),
    "alt_ft_msl": ("alt", units.FT_TO_M, 0.0),
    "agl_m": ("alt", 1.0, airfield.FIELD_ELEVATION_M),
    "agl_ft": ("alt", units.FT_TO_M, airfield.FIELD_ELEVATION_M),
}
#: Regions bound x, y and altitude MSL (height above the field is altitude less the field elevation).
_REGION_AXES = ("x", "y", "alt")
_PLACEHOLDERS = ("runway", "goal", "start", "runway_heading_deg", "downwind_sign")
#: Separation keys -> (minimum, metres per unit).
_SEPARATION_KEYS: dict[str, tuple[str, float]] = {
    "horizontal_m": ("horizontal", 1.0),
    "horizontal_ft": ("horizontal", units.FT_TO_M),
    "vertical_m": ("vertical", 1.0),
    "vertical_ft": ("vertical", units.FT_TO_M),
}
#: A separation signal's value where no other aircraft is known (m): farther than anything at an airfield.
NO_TRAFFIC_MARGIN_M = 100_000.0

#: Bounds on a rules file (see the module docstring).
MAX_RULES_FILE_BYTES = 1_000_000
MAX_REGIONS = 1_000
MAX_RULES = 100
#: The most numbers the prefix summaries of a scenario's rules (every stage of every rule that applies) may hold
#: per search node (``CompiledFormula.summary_size``): the search keeps one per node and term (160 kB per node,
#: 80 MB for the default 500 simulations).
MAX_SUMMARY_NUMBERS = 20_000
#: A name of a region or a rule: ASCII letters, digits and _, not starting with a digit, at most 64 characters.
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")

DEFAULT_RULES_NAME = "kbtp_rules.toml"
#: The rule sets shipped in the package, by the name ``--rules`` also takes: the default (FAA-style pattern) rules
#: and the paper's.
SHIPPED_RULES = {"pattern": DEFAULT_RULES_NAME, "paper": "paper_rules.toml"}


@dataclass(frozen=True)
class Region:
    """A box in the runway frame. ``lower``/``upper`` are in metres per axis of ``_REGION_AXES`` (x, y, alt MSL;
    +-inf when the region does not bound that axis)."""

    name: str
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def bounds(self) -> dict[str, tuple[float, float]]:
        """The finite bounds by signal name, metres."""
        return {ax: (lo, hi) for ax, lo, hi in zip(_REGION_AXES, self.lower, self.upper, strict=True)
                if math.isfinite(lo) or math.isfinite(hi)}


@dataclass(frozen=True)
class Separation:
    """Separation minima from other traffic (m): the signal is the margin described in the module docstring."""

    name: str
    horizontal_m: float
    vertical_m: float

    def margins(self, samples: Array, traffic: Array | None) -> Array:
        """(..., T) margin of state samples (..., T, 6) from the other aircraft at ``traffic`` (K, ..., T, 3 or 4)
        (x, y, alt MSL at the samples' times, broadcastable; nan for an aircraft not known then; a fourth column is
        the uncertainty of a predicted position, m, taken off the horizontal distance: an aircraft that may be
        anywhere within it is as near as its nearest point)."""
        s = np.asarray(samples, dtype=float)
        shape = s.shape[:-1]
        if traffic is None or traffic.shape[0] == 0:
            return np.full(shape, NO_TRAFFIC_MARGIN_M)
        q = np.asarray(traffic, dtype=float)
        horizontal = np.hypot(q[..., 0] - s[..., X], q[..., 1] - s[..., Y])
        if q.shape[-1] > 3:
            horizontal = horizontal - q[..., 3]
        vertical = np.abs(q[..., 2] - s[..., Z])
        each = np.maximum(horizontal - self.horizontal_m, vertical - self.vertical_m)  # (K, ..., T)
        each = np.where(np.isnan(each), NO_TRAFFIC_MARGIN_M, each)
        return np.minimum(np.broadcast_to(each.min(axis=0), shape), NO_TRAFFIC_MARGIN_M)


@dataclass(frozen=True)
class Rule:
    """One rule of a rules file, before its placeholders are filled."""

    name: str
    formula: str
    applies_to: tuple[str, ...]
    description: str = ""
    #: A meaningful margin in the units of the formula's robustness (m for regions, degrees for headings): the
    #: search normalises the rule's robustness as tanh(rho / robustness_scale). None: the search's default.
    robustness_scale: float | None = None
    #: A hard rule: in the search, a path whose trace violates it ends there as a failure (``planner.search``).
    hard: bool = False
    #: A hard rule's planning margin, in its robustness' units: the search ends a path whose robustness under it
    #: is at most this, so that the flight, off its predicted path by the wind and the autopilot, still keeps the
    #: rule itself (by which the flown trace is judged).
    hard_margin: float = 0.0

    def applies(self, scenario: airfield.Scenario) -> bool:
        for pattern in self.applies_to:
            if pattern == "all":
                return True
            if pattern == "landing" and scenario.is_landing:
                return True
            if pattern == "takeoff" and not scenario.is_landing:
                return True
            if "->" in pattern:
                start, goal = pattern.split("->", 1)
                if start in ("*", scenario.start) and goal in ("*", scenario.goal):
                    return True
        return False


def scenario_fields(scenario: airfield.Scenario) -> dict[str, str]:
    """Placeholder values for ``scenario``: ``downwind_sign`` is the sign of the downwind leg's direction along
    +x in standard left traffic (+1 for runway 26, whose downwind is flown toward +x; -1 for runway 08)."""
    runway = airfield.runway_in_use(scenario)
    heading = airfield.runway_heading_deg(runway)
    return {"runway": runway, "goal": scenario.goal, "start": scenario.start,
            "runway_heading_deg": f"{heading:.1f}", "downwind_sign": "1" if runway == "26" else "-1"}


@dataclass(frozen=True)
class RuleSet:
    """Regions and rules read from one file (``source`` names it in messages)."""

    source: str
    regions: Mapping[str, Region]
    rules: Mapping[str, Rule]
    separations: Mapping[str, Separation] = field(default_factory=dict)
    _box_cache: dict[tuple[str, ...], tuple[Array, Array]] = field(default_factory=dict, repr=False,
                                                                    compare=False)

    @property
    def signal_names(self) -> tuple[str, ...]:
        return STATE_SIGNALS + tuple(self.regions) + tuple(self.separations)

    def instantiate(self, rule: Rule, scenario: airfield.Scenario) -> str:
        """The rule's formula with the scenario's placeholders filled."""
        fields = scenario_fields(scenario)
        try:
            return rule.formula.format_map(fields)
        except (KeyError, IndexError, ValueError) as exc:
            raise RulesError(f"{self.source}, rule '{rule.name}': bad placeholder in the formula ({exc}); "
                             f"known placeholders: {', '.join('{' + p + '}' for p in _PLACEHOLDERS)}") from None

    def rules_for(self, scenario: airfield.Scenario) -> list[Rule]:
        return [r for r in self.rules.values() if r.applies(scenario)]

    def compile_rule(self, rule: Rule, scenario: airfield.Scenario) -> CompiledRule:
        text = self.instantiate(rule, scenario)
        where = f"{self.source}, rule '{rule.name}' for {scenario}"
        compiled = compile_formula(text, self.signal_names, where)
        if rule.hard and not _is_sample_safety(compiled.formula):
            raise RulesError(f"{where}: 'hard' needs a rule of the form always(...) whose inside reads one sample at "
                             "a time (no temporal operator in it), as a separation rule is")
        return CompiledRule(rule.name, text, compiled, self, rule.robustness_scale, rule.hard, rule.hard_margin)

    def compile_formula_text(self, text: str, name: str = "formula") -> CompiledRule:
        """A user's formula over the state signals and this file's regions."""
        return CompiledRule(name, text, compile_formula(text, self.signal_names, name), self)

    def compile_scenario(self, scenario: airfield.Scenario, traffic: bool = False) -> ScenarioRules:
        """Every rule that applies to ``scenario``, compiled, and their conjunction for the search; the rules that
        read a separation signal only for a flight with ``traffic``."""
        rules = [self.compile_rule(r, scenario) for r in self.rules_for(scenario)]
        rules = [r for r in rules if traffic or not r.reads_traffic]
        if not rules:
            return ScenarioRules(scenario, (), None)
        self._check_summaries(scenario, rules)
        if len(rules) == 1:
            combined = rules[0]
        else:
            # the conjunction of the parsed rules, as rtamt parses "(a) and (b) and (c)", without parsing it again
            text = " and ".join(f"({r.text})" for r in rules)
            formula = rules[0].compiled.formula
            for r in rules[1:]:
                formula = Formula("and", (formula, r.compiled.formula))
            combined = CompiledRule("+".join(r.name for r in rules), text, CompiledFormula(formula, text), self)
        return ScenarioRules(scenario, tuple(rules), combined)

    def _check_summaries(self, scenario: airfield.Scenario, rules: Sequence[CompiledRule]) -> None:
        """RulesError when the prefix summaries the search would keep for ``rules`` (every stage of each) hold
        more than MAX_SUMMARY_NUMBERS numbers per search node."""
        sizes = {r.name: sum(st.compiled.summary_size for st in r.stages) for r in rules}
        total = sum(sizes.values())
        if total > MAX_SUMMARY_NUMBERS:
            biggest = max(sizes, key=lambda n: sizes[n])
            raise RulesError(f"{self.source}, {scenario}: the rules' prefix summaries would hold {total:,} numbers "
                             f"per search node, more than {MAX_SUMMARY_NUMBERS:,} (rule '{biggest}': "
                             f"{sizes[biggest]:,}; a summary holds leaves x window + 2^unbounded operators)")

    def check(self, scenarios: Iterable[airfield.Scenario]) -> dict[str, int]:
        """Compile every rule for every scenario it applies to; returns rule name -> number of scenarios.
        Raises RulesError on the first problem; a rule that applies to no scenario is an error too."""
        counts = {name: 0 for name in self.rules}
        for sc in scenarios:
            compiled = [self.compile_rule(rule, sc) for rule in self.rules_for(sc)]
            self._check_summaries(sc, compiled)
            for rule in compiled:
                counts[rule.name] += 1
        unused = [n for n, c in counts.items() if c == 0]
        if unused:
            raise RulesError(f"{self.source}, rule '{unused[0]}': applies to no scenario "
                             "(check 'applies_to')")
        return counts

    # -- signals --------------------------------------------------------------------------------------------
    def signals(self, samples: Array, names: Iterable[str] | None = None,
                traffic: Array | None = None) -> dict[str, Array]:
        """Signal arrays (..., T) from state samples (..., T, 6), for ``names`` (default: all); ``traffic`` (K, ...,
        T, 3 or 4): the other aircraft at the samples' times, for the separation signals (``Separation.margins``)."""
        wanted = list(self.signal_names if names is None else names)
        out = state_signals(samples, [n for n in wanted if n in STATE_SIGNALS])
        region_names = [n for n in wanted if n in self.regions]
        if region_names:
            margins = self.region_margins(samples, region_names)
            out.update(zip(region_names, margins, strict=True))
        for n in wanted:
            if n in self.separations:
                out[n] = self.separations[n].margins(samples, traffic)
        unknown = [n for n in wanted if n not in out]
        if unknown:
            raise RulesError(f"{self.source}: unknown signal(s) {', '.join(unknown)}")
        return out

    def region_margins(self, samples: Array, names: Sequence[str]) -> Array:
        """(R, ..., T) signed margins in metres of the named regions."""
        s = np.asarray(samples, dtype=float)
        centre, half = self._boxes(tuple(names))  # (3, R, 1, ..., 1)
        # min over axes of min(v - lo, hi - v) = min over axes of (half - |v - centre|), axis-first so that
        # every operation runs over contiguous (R, ..., T) blocks
        pos = np.moveaxis(s[..., X:Z + 1], -1, 0)  # (3, ..., T)
        centre = centre.reshape(centre.shape[:2] + (1,) * (pos.ndim - 1))
        half = half.reshape(centre.shape)
        d = np.abs(pos[:, None] - centre)  # (3, R, ..., T)
        np.subtract(half, d, out=d)
        m = np.minimum(d[0], d[1])
        return np.minimum(m, d[2], out=m)

    def _boxes(self, names: tuple[str, ...]) -> tuple[Array, Array]:
        """(3, R) centres and half-widths per axis (x, y, alt) of the named regions, cached."""
        cache: dict[tuple[str, ...], tuple[Array, Array]] = self._box_cache
        got = cache.get(names)
        if got is None:
            lo = np.array([self.regions[n].lower for n in names])
            hi = np.array([self.regions[n].upper for n in names])
            bounded = np.isfinite(lo)
            lo, hi = np.where(bounded, lo, 0.0), np.where(bounded, hi, 0.0)  # an unbounded axis never binds
            centre = 0.5 * (lo + hi)
            half = np.where(bounded, 0.5 * (hi - lo), np.inf)
            got = cache[names] = (np.ascontiguousarray(centre.T), np.ascontiguousarray(half.T))
        return got


def state_signals(samples: Array, names: Iterable[str] = STATE_SIGNALS) -> dict[str, Array]:
    """State signals (..., T) from samples (..., T, 6) in the ``core.kinematic`` layout."""
    s = np.asarray(samples, dtype=float)
    out: dict[str, Array] = {}
    for n in names:
        if n == "x":
            out[n] = s[..., X]
        elif n == "y":
            out[n] = s[..., Y]
        elif n == "alt":
            out[n] = s[..., Z]
        elif n == "agl":
            out[n] = s[..., Z] - airfield.FIELD_ELEVATION_M
        elif n == "heading":
            out[n] = airfield.course_to_bearing_deg(s[..., CHI])
        elif n == "speed":
            out[n] = s[..., V]
        elif n == "vs":
            out[n] = s[..., VS]
        elif n == "ux":
            out[n] = np.cos(s[..., CHI])
        elif n == "uy":
            out[n] = np.sin(s[..., CHI])
        else:
            raise RulesError(f"unknown state signal '{n}' (known: {', '.join(STATE_SIGNALS)})")
    return out


@dataclass(frozen=True)
class CompiledRule:
    """One instantiated rule, compiled, with the signal computation it needs."""

    name: str
    text: str
    compiled: CompiledFormula
    ruleset: RuleSet
    robustness_scale: float | None = None
    hard: bool = False
    hard_margin: float = 0.0

    @cached_property
    def stages(self) -> tuple[CompiledRule, ...]:
        """The rule's stage prefixes (``planner.stl.stages``), compiled: prefix k holds once the first k stages of
        its sequenced eventualities are flown in order; the last is the rule itself (one entry for a rule without
        stages). The search's shaping gives credit for each (``planner.shaping``)."""
        prefixes = stage_prefixes(self.compiled.formula)
        out = [CompiledRule(f"{self.name}[stage {k + 1}]", str(f), CompiledFormula(f, str(f)), self.ruleset,
                            self.robustness_scale) for k, f in enumerate(prefixes[:-1])]
        return (*out, self)

    @cached_property
    def _region_atoms(self) -> tuple[str, ...] | None:
        """The leaf regions when the formula reads bare region names only (its leaves are their margins)."""
        atoms = self.compiled.atom_signals
        return atoms if atoms is not None and all(a in self.ruleset.regions for a in atoms) else None

    @cached_property
    def reads_traffic(self) -> bool:
        """Whether the rule reads a separation signal (it needs the other aircraft's positions, and applies only to
        flights with traffic)."""
        return any(n in self.ruleset.separations for n in self.compiled.signal_names)

    def leaves(self, samples: Array, traffic: Array | None = None) -> Array:
        """(L, ..., T) leaf values for state samples (..., T, 6) (``traffic``: see ``RuleSet.signals``)."""
        atoms = self._region_atoms
        if atoms is not None:
            return self.ruleset.region_margins(samples, atoms)
        return self.compiled.leaf_values(self.ruleset.signals(samples, self.compiled.signal_names, traffic))

    def robustness(self, samples: Array, traffic: Array | None = None) -> Array:
        """Robustness (metres for region terms) at time 0 of each trace (..., T, 6) -> (...)."""
        return self.compiled.robustness_leaves(self.leaves(samples, traffic))

    def summarize(self, samples: Array, traffic: Array | None = None) -> Summary:
        """Prefix summary of one trace (T, 6)."""
        return self.compiled.summarize(self.leaves(samples, traffic))

    def extend(self, summary: Summary, samples: Array) -> Summary:
        """Summary after appending samples (m, 6)."""
        return self.compiled.extend(summary, self.leaves(samples))

    def children(self, summary: Summary, samples: Array) -> Array:
        """Robustness of prefix + each child, children (B, m, 6) -> (B,)."""
        return self.compiled.children(summary, self.leaves(samples))


class LeafBank:
    """The leaf values of several compiled rules from one batch of samples, each distinct comparison computed
    once: a rule's stage prefixes (``CompiledRule.stages``) repeat most of the rule's comparisons, and the search
    scores them all on the same children. ``values(samples)[k]`` is rule k's (L_k, ..., T), exactly its
    ``CompiledRule.leaves(samples)``."""

    def __init__(self, rules: Sequence[CompiledRule]) -> None:
        self._rulesets: list[RuleSet] = []
        self._signals: list[set[str]] = []
        self._leaves: list[list[Any]] = []  # per rule set, its distinct leaves
        self._picks: list[tuple[int, NDArray[np.int64]]] = []  # per rule: (rule set, rows of its leaves)
        index: dict[tuple[int, Any], int] = {}
        for rule in rules:
            rs = next((k for k, r in enumerate(self._rulesets) if r is rule.ruleset), None)
            if rs is None:
                rs = len(self._rulesets)
                self._rulesets.append(rule.ruleset)
                self._signals.append(set())
                self._leaves.append([])
            self._signals[rs].update(rule.compiled.signal_names)
            rows = []
            for leaf in rule.compiled.leaves:
                row = index.get((rs, leaf))
                if row is None:
                    row = index[(rs, leaf)] = len(self._leaves[rs])
                    self._leaves[rs].append(leaf)
                rows.append(row)
            self._picks.append((rs, np.array(rows, dtype=np.int64)))
        self._names = [tuple(sorted(names)) for names in self._signals]  # per rule set, the signals its leaves read

    @property
    def reads_traffic(self) -> bool:
        """Whether any leaf reads a separation signal (``values`` then wants the traffic)."""
        return any(n in rs.separations for rs, names in zip(self._rulesets, self._names, strict=True) for n in names)

    def values(self, samples: Array, traffic: Array | None = None) -> list[Array]:
        """Every rule's (L_k, ..., T) leaf values for state samples (..., T, 6) (``traffic``: see
        ``RuleSet.signals``)."""
        distinct = [leaf_values(leaves, ruleset.signals(samples, names, traffic))
                    for ruleset, names, leaves in zip(self._rulesets, self._names, self._leaves, strict=True)]
        return [distinct[rs][rows] for rs, rows in self._picks]


@dataclass(frozen=True)
class ScenarioRules:
    """The rules of one scenario: each compiled on its own (for reports), and ``combined`` (their conjunction,
    for the search); ``combined`` is None when no rule applies."""

    scenario: airfield.Scenario
    rules: tuple[CompiledRule, ...]
    combined: CompiledRule | None


# ---------------------------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------------------------


def _is_sample_safety(f: Formula) -> bool:
    """Whether ``f`` is always(phi), unbounded, with no temporal operator in phi: a safety property that every
    stretch of samples can be judged on alone (what a hard rule must be)."""
    def temporal(g: Formula) -> bool:
        return g.op in ("eventually", "always", "until") or any(temporal(c) for c in g.children)

    return f.op == "always" and f.interval is None and not any(temporal(c) for c in f.children)


def _short(value: Any, most: int = 60) -> str:
    """``repr(value)`` cut to ``most`` characters, so that a message quoting a file's value stays one short line."""
    text = repr(value)
    return text if len(text) <= most else text[: most - 3] + "..."


def _check_name(where: str, what: str, name: str) -> None:
    if not _NAME.fullmatch(name):
        raise RulesError(f"{where}: the {what} name {_short(name)} must be a plain identifier (ASCII letters, "
                         "digits and _, not starting with a digit, at most 64 characters)")
    if name in RESERVED_NAMES:
        raise RulesError(f"{where}: the {what} name '{name}' is reserved by the formula syntax (rtamt's words "
                         "and one-letter operators, and time)")


def _number(value: Any) -> float | None:
    """A TOML number as a float; None for anything else, and for an integer too large to be a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        return float(value)
    except OverflowError:
        return None


def _signal_table(source: str, section: str, what: str, name: str, table: Any, like: str) -> str:
    """Check a table that declares a signal (a region, a separation): its name, that it is a table (``like``
    shows one) and that no state signal has the name; returns the "where" of its messages."""
    _check_name(f"{source}, {section}", what, name)
    where = f"{source}, {what} '{name}'"
    if not isinstance(table, dict):
        raise RulesError(f"{where}: must be a table of {like}")
    if name in STATE_SIGNALS:
        raise RulesError(f"{where}: the name is taken by a state signal")
    return where


def _parse_region(source: str, name: str, table: Any) -> Region:
    where = _signal_table(source, "regions", "region", name, table, "bounds like x_m = [lo, hi]")
    lower = [-math.inf] * 3
    upper = [math.inf] * 3
    seen: dict[str, str] = {}
    for key, value in table.items():
        if key not in _BOUND_KEYS:
            raise RulesError(f"{where}: unknown bound {_short(key)} (use one of {', '.join(_BOUND_KEYS)})")
        signal, scale, offset = _BOUND_KEYS[key]
        if signal in seen:
            raise RulesError(f"{where}: '{key}' and '{seen[signal]}' both bound the altitude"
                             if signal == "alt" else f"{where}: '{key}' is given twice")
        seen[signal] = key
        numbers = [_number(v) for v in value] if isinstance(value, list) and len(value) == 2 else [None]
        low, high = (numbers[0], numbers[1]) if len(numbers) == 2 else (None, None)
        if low is None or high is None:
            raise RulesError(f"{where}: '{key}' must be [lower, upper] numbers, got {_short(value)}")
        lo, hi = low * scale + offset, high * scale + offset
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
            raise RulesError(f"{where}: '{key}' must have finite lower < upper, got {_short(value)}")
        if max(abs(lo), abs(hi)) > airfield.MAX_COORDINATE_M:
            raise RulesError(f"{where}: '{key}' reaches beyond {airfield.MAX_COORDINATE_M / 1000:,.0f} km of the "
                             f"runway frame's origin, got {_short(value)}")
        i = _REGION_AXES.index(signal)
        lower[i], upper[i] = lo, hi
    if not seen:
        raise RulesError(f"{where}: has no bounds")
    return Region(name, (lower[0], lower[1], lower[2]), (upper[0], upper[1], upper[2]))


def _parse_separation(source: str, name: str, table: Any) -> Separation:
    where = _signal_table(source, "separation", "separation", name, table,
                          "minima like horizontal_m = 500, vertical_m = 150")
    minima: dict[str, tuple[str, float]] = {}
    for key, value in table.items():
        if key not in _SEPARATION_KEYS:
            raise RulesError(f"{where}: unknown key {_short(key)} (use one of {', '.join(_SEPARATION_KEYS)})")
        which, scale = _SEPARATION_KEYS[key]
        if which in minima:
            raise RulesError(f"{where}: '{key}' and '{minima[which][0]}' both give the {which} minimum")
        number = _number(value)
        if number is None or not math.isfinite(number) or number <= 0 or number * scale > airfield.MAX_COORDINATE_M:
            raise RulesError(f"{where}: '{key}' must be a positive distance, got {_short(value)}")
        minima[which] = (key, number * scale)
    missing = [w for w in ("horizontal", "vertical") if w not in minima]
    if missing:
        raise RulesError(f"{where}: gives no {' and no '.join(missing)} minimum (e.g. horizontal_m = 500, "
                         "vertical_m = 150)")
    return Separation(name, minima["horizontal"][1], minima["vertical"][1])


def _parse_rule(source: str, name: str, table: Any) -> Rule:
    _check_name(f"{source}, rules", "rule", name)
    where = f"{source}, rule '{name}'"
    if not isinstance(table, dict):
        raise RulesError(f"{where}: must be a table with 'formula' and 'applies_to'")
    unknown = set(table) - {"formula", "applies_to", "description", "robustness_scale", "hard", "hard_margin"}
    if unknown:
        raise RulesError(f"{where}: unknown key(s) {', '.join(_short(k, 30) for k in sorted(unknown)[:5])} "
                         "(use formula, applies_to, description, robustness_scale, hard, hard_margin)")
    hard = table.get("hard", False)
    if not isinstance(hard, bool):
        raise RulesError(f"{where}: 'hard' must be true or false, got {_short(hard)}")
    raw_margin = table.get("hard_margin", 0.0)
    margin = _number(raw_margin)
    if margin is None or not math.isfinite(margin) or margin < 0:
        raise RulesError(f"{where}: 'hard_margin' must be a number of at least 0, got {_short(raw_margin)}")
    if margin > 0 and not hard:
        raise RulesError(f"{where}: 'hard_margin' is the margin of a hard rule: give it with hard = true")
    raw_scale = table.get("robustness_scale")
    scale = _number(raw_scale)
    if raw_scale is not None and (scale is None or not math.isfinite(scale) or scale <= 0):
        raise RulesError(f"{where}: 'robustness_scale' must be a positive number, got {_short(raw_scale)}")
    formula = table.get("formula")
    if not isinstance(formula, str) or not formula.strip():
        raise RulesError(f"{where}: 'formula' must be a non-empty string")
    try:
        fields = [field_name for _, field_name, _, _ in Formatter().parse(formula)]
    except ValueError as exc:  # a lone '{' or '}'
        raise RulesError(f"{where}: bad placeholder in the formula ({exc}); write a placeholder as {{runway}}") \
            from None
    for field_name in fields:
        if field_name is not None and field_name not in _PLACEHOLDERS:
            raise RulesError(f"{where}: unknown placeholder '{{{field_name[:30]}}}' "
                             f"(known: {', '.join('{' + p + '}' for p in _PLACEHOLDERS)})")
    applies = table.get("applies_to", "all")
    patterns = [applies] if isinstance(applies, str) else applies
    if not isinstance(patterns, list) or not all(isinstance(p, str) for p in patterns) or not patterns:
        raise RulesError(f"{where}: 'applies_to' must be a string or a list of strings")
    for p in patterns:
        if p in ("landing", "takeoff", "all"):
            continue
        if "->" not in p:
            raise RulesError(f"{where}: 'applies_to' entry {_short(p)} is not landing, takeoff, all or START->GOAL")
        start, goal = p.split("->", 1)
        if start != "*" and start not in airfield.START_NAMES:
            raise RulesError(f"{where}: 'applies_to' entry {_short(p)}: unknown start {_short(start, 20)}")
        if goal != "*" and goal not in airfield.GOAL_NAMES:
            raise RulesError(f"{where}: 'applies_to' entry {_short(p)}: unknown goal {_short(goal, 20)}")
    description = table.get("description", "")
    if not isinstance(description, str):
        raise RulesError(f"{where}: 'description' must be a string")
    return Rule(name, formula, tuple(patterns), description, scale, hard, margin)


def parse_rules(text: str, source: str) -> RuleSet:
    """Parse rules from TOML ``text``; ``source`` names the file in messages."""
    if len(text) > MAX_RULES_FILE_BYTES:
        raise RulesError(f"{source}: the rules file has {len(text):,} characters, more than the "
                         f"{MAX_RULES_FILE_BYTES:,} a rules file may have")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RulesError(f"{source}: not valid TOML ({' '.join(str(exc).split())})") from None
    except RecursionError:
        raise RulesError(f"{source}: not valid TOML (arrays or tables nested too deeply)") from None
    except ValueError:  # tomllib's ValueError for an integer of more digits than Python converts (4300)
        raise RulesError(f"{source}: not valid TOML (an integer has too many digits to be read)") from None
    unknown = set(doc) - {"regions", "rules", "separation", "meta"}
    if unknown:
        names = ", ".join(_short(k, 30) for k in sorted(unknown)[:5])
        raise RulesError(f"{source}: unknown top-level table(s) {names} (use [regions.NAME], [separation.NAME] "
                         "and [rules.NAME])")
    regions_doc = doc.get("regions", {})
    rules_doc = doc.get("rules", {})
    separation_doc = doc.get("separation", {})
    if not isinstance(regions_doc, dict) or not isinstance(rules_doc, dict) or not isinstance(separation_doc, dict):
        raise RulesError(f"{source}: 'regions', 'separation' and 'rules' must be tables")
    if not rules_doc:
        raise RulesError(f"{source}: defines no rules")
    if len(regions_doc) + len(separation_doc) > MAX_REGIONS:
        raise RulesError(f"{source}: {len(regions_doc) + len(separation_doc):,} regions and separations, more than "
                         f"the {MAX_REGIONS:,} a rules file may have")
    if len(rules_doc) > MAX_RULES:
        raise RulesError(f"{source}: {len(rules_doc):,} rules, more than the {MAX_RULES:,} a rules file may have")
    regions = {name: _parse_region(source, name, t) for name, t in regions_doc.items()}
    separations = {name: _parse_separation(source, name, t) for name, t in separation_doc.items()}
    taken = sorted(set(regions) & set(separations))
    if taken:
        raise RulesError(f"{source}: '{taken[0]}' names both a region and a separation")
    rules = {name: _parse_rule(source, name, t) for name, t in rules_doc.items()}
    return RuleSet(source, regions, rules, separations)


def load_rules(path: str | Path | None = None) -> RuleSet:
    """Read a rules file, or a rule set shipped in the package: the default pattern rules when ``path`` is None
    (or "pattern"), the paper's for "paper" (``SHIPPED_RULES``; a file of that name in the working directory is
    not looked for)."""
    if path is None or (isinstance(path, str) and path in SHIPPED_RULES):
        name = SHIPPED_RULES[path] if isinstance(path, str) else DEFAULT_RULES_NAME
        text = resources.files("planner.data").joinpath(name).read_text(encoding="utf-8")
        return parse_rules(text, name)
    p = Path(path)
    try:
        if p.exists() and not p.is_file():  # a directory, or a pipe that would block the read
            raise RulesError(f"{p}: cannot read the rules file (not a regular file)")
        with p.open("rb") as fh:  # read one byte past the bound, never a whole huge (or endless) file
            data = fh.read(MAX_RULES_FILE_BYTES + 1)
    except OSError as exc:
        raise RulesError(f"{p}: cannot read the rules file ({exc.strerror or exc})") from None
    if len(data) > MAX_RULES_FILE_BYTES:
        raise RulesError(f"{p}: the rules file is larger than the {MAX_RULES_FILE_BYTES:,} bytes a rules file may "
                         "have")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise RulesError(f"{p}: the rules file is not UTF-8 text") from None
    return parse_rules(text, str(p))


def all_scenarios() -> list[airfield.Scenario]:
    """Every start/goal combination a rule could be asked about (landing: outer start to runway; takeoff:
    runway start to outer goal)."""
    outer = [n for n in airfield.START_NAMES if n not in ("R08", "R26")]
    out = [airfield.Scenario(s, g) for s in outer for g in ("R08", "R26")]
    out += [airfield.Scenario(s, g) for s in ("R08", "R26") for g in outer]
    return out
