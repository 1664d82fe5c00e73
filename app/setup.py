"""Turn command-line choices into planner objects (shared by fly, evaluate and bench)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from planner import airfield
from planner.errors import ConfigError
from planner.policy import Policy, ProgressValue, ValueFunction, make_policy
from planner.primitives import PrimitiveLibrary, build_library
from planner.rules import RuleSet, ScenarioRules, load_rules
from planner.search import SearchConfig

POLICY_NAMES = ("bc", "goalgail", "heuristic", "uniform")
DEFAULT_POLICY = "heuristic"
DEFAULT_SIMULATIONS = 200


@dataclass(frozen=True)
class PlannerSetup:
    """Everything a flight needs from the planner side."""

    scenario: airfield.Scenario
    library: PrimitiveLibrary
    policy: Policy
    value: ValueFunction
    ruleset: RuleSet
    rules: ScenarioRules
    config: SearchConfig


def load_policy(spec: str, library: PrimitiveLibrary) -> Policy:
    """A policy by name (heuristic, uniform; bc, goalgail once trained weights ship) or a checkpoint path."""
    if spec in ("heuristic", "uniform"):
        return make_policy(spec, library)
    if spec in ("bc", "goalgail") or Path(spec).suffix == ".pt":
        raise ConfigError(f"policy {spec!r}: learned policies are not available in this version; "
                          "use --policy heuristic or --policy uniform")
    raise ConfigError(f"unknown policy {spec!r}; choose one of {', '.join(POLICY_NAMES)} or a checkpoint path")


def scenario_from(start: str | None, goal: str | None) -> airfield.Scenario:
    """The scenario from --start/--goal, defaulting to the default scenario's parts."""
    d = airfield.DEFAULT_SCENARIO
    return airfield.Scenario(start or d.start, goal or d.goal)


def build_setup(scenario: airfield.Scenario, policy: str = DEFAULT_POLICY, rules_path: str | None = None,
                stl: bool = True, simulations: int | None = DEFAULT_SIMULATIONS, budget_s: float | None = None,
                temperature: float = 1.0, c1: float = 0.5, c2: float = 1.0) -> PlannerSetup:
    library = build_library()
    ruleset = load_rules(rules_path)
    rules = ruleset.compile_scenario(scenario)
    config = SearchConfig(simulations=simulations, budget_s=budget_s, c1=c1, c2=c2 if stl else 0.0,
                          temperature=temperature)
    return PlannerSetup(scenario, library, load_policy(policy, library), ProgressValue(), ruleset, rules, config)
