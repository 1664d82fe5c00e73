"""Turn command-line choices into planner objects (shared by fly, evaluate and bench)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from core import airfield
from core.errors import ConfigError
from core.wind import Wind
from planner.decision import Planner
from planner.policy import BlendedValue, GoalValue, Policy, ProgressValue, ValueFunction, make_policy
from planner.primitives import PrimitiveLibrary, build_library
from planner.rules import RuleSet, ScenarioRules, load_rules
from planner.search import SearchConfig

POLICY_NAMES = ("bc", "goalgail", "heuristic", "uniform")
DEFAULT_POLICY = "goalgail"
DEFAULT_SIMULATIONS = 500
#: How the primitives turn (``build_setup``): on the runway lattice (the default) or relative to the course.
TURNS = ("runway", "relative")
DEFAULT_TURNS = "runway"
TURNS_HELP = ("runway: primitives turn to courses on the runway's 45-degree lattice and intercept the landing centre "
              "line (default); relative: by 45/90 degrees from the course (the paper)")


def check_turns(turns: str) -> None:
    """ConfigError (one sentence) unless ``turns`` is one of TURNS."""
    if turns not in TURNS:
        raise ConfigError(f"--turns must be one of {', '.join(TURNS)}, got {turns!r}")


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

    def planner(self, seed: int) -> Planner:
        """The decision path of one flight (``planner.decision.Planner``), seeded."""
        return Planner(self.scenario, self.policy, self.value, self.library, self.rules, self.config, seed)


#: Threads torch may use for a learned prior: its batches are small (<= 8 histories), where more threads only
#: add overhead, and evaluate runs several processes on a shared machine.
LEARNED_POLICY_THREADS = 1


def load_policy(spec: str, library: PrimitiveLibrary) -> Policy:
    """A policy by name (heuristic, uniform, or bc / goalgail with the default weights shipped in
    ``planner/data``) or the path of a checkpoint written by ``python -m app train``."""
    if spec in ("heuristic", "uniform"):
        return make_policy(spec, library)
    if spec in ("bc", "goalgail") or Path(spec).suffix == ".pt" or Path(spec).is_file():
        from planner.learned import load_policy as load_learned
        from planner.learned import set_threads

        set_threads(LEARNED_POLICY_THREADS)
        return load_learned(spec, library)
    raise ConfigError(f"unknown policy {spec!r}; choose one of {', '.join(POLICY_NAMES)} or a checkpoint path")


VALUE_NAMES = ("costmap+goal", "costmap", "goal", "progress", "costmap+progress")
#: The leaf value. "costmap" is the visit frequency of the embedded demonstrations (the paper's v(s),
#: ``planner.costmap``; built on first use into the cache directory): where aircraft fly. "goal" knows only the goal
#: (``planner.policy.GoalValue``: the path to the final approach fix, or toward the sector). "costmap+goal", their
#: mean, is the default: neither knows the pattern's legs or the climb-out rule, so "without the STL term" is an
#: honest ablation. "progress" is the geometric guide's goal progress, which does know the pattern
#: (``planner.guide``): kept for comparison, with "costmap+progress".
DEFAULT_VALUE = "costmap+goal"


def cache_dir() -> Path:
    """Where the embedded demonstration set and its cost map are generated on first use:
    $XDG_CACHE_HOME/follow-the-rules, else ~/.cache/follow-the-rules."""
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "follow-the-rules"


def load_value(name: str) -> ValueFunction:
    """The leaf value function by name (VALUE_NAMES)."""
    simple: dict[str, ValueFunction] = {"goal": GoalValue(), "progress": ProgressValue()}
    if name in simple:
        return simple[name]
    if name in ("costmap", "costmap+goal", "costmap+progress"):
        from planner.costmap import default_costmap

        costmap = default_costmap(cache_dir())
        if name == "costmap":
            return costmap
        return BlendedValue([(costmap, 0.5), (simple[name.split("+")[1]], 0.5)])
    raise ConfigError(f"unknown value function {name!r}; choose one of {', '.join(VALUE_NAMES)}")


def scenario_from(start: str | None, goal: str | None) -> airfield.Scenario:
    """The scenario from --start/--goal, defaulting to the default scenario's parts."""
    d = airfield.DEFAULT_SCENARIO
    return airfield.Scenario(start or d.start, goal or d.goal)


def build_setup(scenario: airfield.Scenario, policy: str = DEFAULT_POLICY, rules_path: str | None = None,
                stl: bool = True, simulations: int | None = DEFAULT_SIMULATIONS, budget_s: float | None = None,
                temperature: float = 0.0, c1: float = SearchConfig.c1, c2: float = SearchConfig.c2,
                value: str = DEFAULT_VALUE, library: PrimitiveLibrary | None = None,
                wind: Wind | None = None, turns: str = DEFAULT_TURNS, traffic: bool = False) -> PlannerSetup:
    """Everything the planner needs for ``scenario``; ``library`` the primitives (default: the paper's);
    ``wind`` the reported wind the planner predicts its primitives in (its mean, not its gusts; None: calm);
    ``turns`` (TURNS): "runway" snaps the primitives' target courses to the runway lattice and intercepts the
    landing centre line (``PrimitiveLibrary.on_runway_lattice``), "relative" turns them from the current course
    as the paper's do; ``traffic``: the flight has other traffic, so the rules that read a separation signal
    apply."""
    check_turns(turns)
    library = library or build_library()
    if turns == "runway":
        library = library.on_runway_lattice(scenario)
    if wind is not None and not wind.calm:
        library = library.with_wind(wind.vector_m_s)
    ruleset = load_rules(rules_path)
    rules = ruleset.compile_scenario(scenario, traffic=traffic)
    config = SearchConfig(simulations=simulations, budget_s=budget_s, c1=c1, c2=c2 if stl else 0.0,
                          temperature=temperature)
    return PlannerSetup(scenario, library, load_policy(policy, library), load_value(value), ruleset, rules, config)


def ensure_writable(path: Path, what: str) -> None:
    """ConfigError ("PATH: cannot write the WHAT (...)") unless a file can be written at ``path``; checked before
    long work (a flight, a training run) so that it fails at once. Creates the parent folders."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):  # really create one: os.access trusts root too much
            pass
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write the {what} ({exc.strerror or exc})") from None
    if path.is_dir() or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{path}: cannot write the {what} (not a writable file)")
