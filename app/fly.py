"""`python -m app fly`: fly one scenario and report it."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from app.setup import build_setup, scenario_from
from planner import airfield
from planner.episode import Decision, Episode, fly_episode
from planner.errors import ConfigError


def describe(ep: Episode) -> str:
    goal = ep.scenario.goal
    if ep.result == "goal":
        head = f"reached {goal} after {ep.steps} decisions ({ep.sim_time_s:.0f} s of flight)"
    elif ep.result == "timeout":
        head = f"did not reach {goal} within {ep.steps} decisions ({ep.sim_time_s:.0f} s)"
    elif ep.result == "wrong_goal":
        head = f"left toward {ep.event} instead of {goal} after {ep.steps} decisions"
    else:
        head = f"flight ended ({ep.result.replace('_', ' ')}) after {ep.steps} decisions"
    rules = ", ".join(f"{k} {v:.1f} m ({'satisfied' if v > 0 else 'violated'})" for k, v in ep.robustness.items())
    return f"{ep.scenario}: {head}; rules: {rules or 'none apply'}"


def episode_json(ep: Episode, log_path: str | None) -> dict[str, Any]:
    rho = ep.combined_robustness
    return {
        "result": ep.result,
        "start": ep.scenario.start,
        "goal": ep.scenario.goal,
        "steps": ep.steps,
        "sim_time_s": ep.sim_time_s,
        "robustness": rho if math.isfinite(rho) else None,
        "robustness_by_rule": ep.robustness,
        "satisfied": ep.satisfied,
        "log": log_path,
    }


def fly(args: argparse.Namespace) -> int:
    from app.cli import EXIT_NOT_REACHED, EXIT_OK, print_json

    if args.sim != "kinematic" or args.connect or args.gcs or args.log:
        raise ConfigError("this version flies in-process with the kinematic model only: "
                          "--sim jsbsim, --connect, --gcs and --log need the MAVLink loop")
    scenario = scenario_from(args.start, args.goal)
    setup = build_setup(scenario, args.policy, args.rules, not args.no_stl,
                        simulations=args.simulations if args.simulations or args.budget else 200,
                        budget_s=args.budget)
    lib = setup.library
    out = sys.stderr if args.json else sys.stdout
    print(f"flying {scenario} in-process (kinematic model), policy {setup.policy.name}, "
          f"{'with' if setup.config.c2 > 0 else 'without'} the STL term", file=out, flush=True)

    def report(d: Decision) -> None:
        r = d.result
        a = r.action
        rho = r.rho[a]
        print(f"  step {d.step + 1:2d}  {lib.names[a]:<18} visits {int(r.visits[a]):4d}/{r.simulations}  "
              f"{r.elapsed_s * 1000:6.0f} ms  child robustness {rho:8.1f} m", file=out, flush=True)

    ep = fly_episode(scenario, setup.policy, setup.value, lib, setup.rules, setup.config, seed=args.seed,
                     max_steps=args.max_steps, on_decision=report)
    print(describe(ep), file=out, flush=True)
    if args.json:
        print_json(episode_json(ep, None))
    return EXIT_OK if ep.success else EXIT_NOT_REACHED


__all__ = ["fly", "describe", "episode_json", "airfield"]
