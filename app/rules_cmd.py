"""``python -m app rules check [FILE]`` and ``rules eval --trace FILE (--rule NAME | --formula TEXT)``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.output import EXIT_OK, print_json
from core import airfield
from core.errors import ConfigError, DataError
from planner.flight import satisfied
from planner.rules import all_scenarios, load_rules
from planner.traces import read_csv_trace, states_from_positions, trajair_track

#: The first line a CSV trace must start with: t (s), x, y (m, runway frame), alt (m MSL).
CSV_HEADER = "t,x,y,alt"


@dataclass(frozen=True)
class RulesCheckOptions:
    """``rules check``: the rules file (None: the default shipped), ``json``."""

    file: str | None = None
    json: bool = False


@dataclass(frozen=True)
class RulesEvalOptions:
    """``rules eval``: the ``trace`` file (CSV t,x,y,alt or a TrajAir scene, ``aircraft`` picking one of its ids),
    a rule name or an rtamt ``formula`` (exactly one), the rules file, the ``scenario`` that fills a rule's
    placeholders (None: the default scenario), ``json``."""

    trace: str
    rule: str | None = None
    formula: str | None = None
    rules: str | None = None
    scenario: str | None = None
    aircraft: str | None = None
    json: bool = False

    def __post_init__(self) -> None:
        if (self.rule is None) == (self.formula is None):
            raise ConfigError("give exactly one of --rule and --formula")


def rules_check(options: RulesCheckOptions) -> int:
    ruleset = load_rules(options.file)
    counts = ruleset.check(all_scenarios())
    if options.json:
        print_json({"file": ruleset.source, "regions": sorted(ruleset.regions), "rules": counts, "ok": True})
    else:
        print(f"{ruleset.source}: {len(ruleset.regions)} regions, {len(ruleset.rules)} rules, all compile")
        for name, rule in ruleset.rules.items():
            print(f"  {name}: {counts[name]} scenarios  {rule.formula}")
    return EXIT_OK


def read_trace(path: str, aircraft: str | None) -> NDArray[np.float64]:
    """States (T, 6) of a CSV trace (header ``t,x,y,alt``) or of one aircraft of a TrajAir scene file."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{path}: no such file")
    if not p.is_file():
        raise ConfigError(f"{path}: not a file")
    try:
        with p.open("rb") as fh:
            head = fh.read(256).decode("utf-8", errors="replace").lstrip("\ufeff")  # a byte-order mark is no text
    except OSError as exc:
        raise DataError(f"{path}: cannot read the trace ({exc.strerror or exc})") from None
    first = head.splitlines()[0] if head.strip() else ""
    if first.replace(" ", "").startswith(CSV_HEADER):
        _, pos = read_csv_trace(p)
    elif "," in first:
        raise ConfigError(f"{path}, line 1: a CSV trace needs the header {CSV_HEADER} (s, m, m, m MSL), got "
                          f"{first[:40]!r}")
    else:
        _, pos = trajair_track(p, aircraft)
    return states_from_positions(pos)


def rules_eval(options: RulesEvalOptions) -> int:
    ruleset = load_rules(options.rules)
    states = read_trace(options.trace, options.aircraft)
    if options.formula is not None:
        rule = ruleset.compile_formula_text(options.formula, "formula")
        name = "formula"
    else:
        assert options.rule is not None
        if options.rule not in ruleset.rules:
            raise ConfigError(f"{ruleset.source}: no rule named {options.rule!r} (rules: {', '.join(ruleset.rules)})")
        scenario = airfield.Scenario.parse(options.scenario) if options.scenario else airfield.DEFAULT_SCENARIO
        rule = ruleset.compile_rule(ruleset.rules[options.rule], scenario)
        name = options.rule
    rho = float(rule.robustness(states))
    ok = satisfied({name: rho})
    if options.json:
        print_json({"rule": name, "formula": rule.text, "samples": int(states.shape[0]), "robustness": rho,
                    "satisfied": ok})
    else:
        print(f"{name}: robustness {rho:.3f} over {states.shape[0]} samples: {'satisfied' if ok else 'violated'}")
    return EXIT_OK
