"""`python -m app fly`: start (or connect to) a simulated aircraft and fly one scenario over MAVLink."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from contextlib import ExitStack
from datetime import datetime
from pathlib import Path
from typing import Any

from app.gcs import GroundStation, check_url
from app.link import Link
from app.loop import FlightLoop, FlightOutcome
from app.setup import DEFAULT_SIMULATIONS, build_setup, ensure_writable, scenario_from
from app.simproc import SimulatorProcess
from core.errors import LinkError
from logs.recorder import Recorder, default_log_path

RUNS_DIR = "runs"
CONNECT_TIMEOUT_S = 10.0


def describe(out: FlightOutcome) -> str:
    goal = out.scenario.goal
    if out.result == "goal":
        head = f"reached {goal} after {out.steps} decisions ({out.sim_time_s:.0f} s of flight)"
    elif out.result == "timeout":
        head = f"did not reach {goal} within {out.steps} decisions ({out.sim_time_s:.0f} s)"
    elif out.result == "wrong_goal":
        head = f"left toward {out.event} instead of {goal} after {out.steps} decisions"
    elif out.result == "taken_over":
        head = f"the planner stopped commanding after {out.steps} decisions ({out.message})"
    elif out.result == "link_lost":
        head = f"lost the link to the vehicle after {out.steps} decisions ({out.message})"
    else:
        head = f"flight ended ({out.result.replace('_', ' ')}) after {out.steps} decisions"
    rules = ", ".join(f"{k} {v:.1f} m ({'satisfied' if v > 0 else 'violated'})" for k, v in out.robustness.items())
    return f"{out.scenario}: {head}; rules: {rules or 'none apply'}"


def outcome_json(out: FlightOutcome, log_path: str | None) -> dict[str, Any]:
    rho = out.combined_robustness
    return {
        "result": out.result,
        "start": out.scenario.start,
        "goal": out.scenario.goal,
        "steps": out.steps,
        "sim_time_s": out.sim_time_s,
        "robustness": rho if math.isfinite(rho) else None,
        "robustness_by_rule": out.robustness,
        "satisfied": out.satisfied,
        "late_boundaries": out.late_boundaries,
        "log": log_path,
    }


def fly(args: argparse.Namespace) -> int:
    from app.cli import EXIT_LINK, EXIT_NOT_REACHED, EXIT_OK, print_json

    if args.gcs:
        check_url(args.gcs)  # a bad --gcs URL is a usage error, found before anything starts
    scenario = scenario_from(args.start, args.goal)
    simulations = None if args.budget else (args.simulations or DEFAULT_SIMULATIONS)
    setup = build_setup(scenario, args.policy, args.rules, not args.no_stl, simulations=simulations,
                        budget_s=args.budget, value=args.value)
    out_stream = sys.stderr if args.json else sys.stdout

    def say(message: str) -> None:
        print(message, file=out_stream, flush=True)

    log_path = Path(args.log) if args.log else default_log_path(RUNS_DIR, scenario, datetime.now())
    ensure_writable(log_path, "flight log")  # before the simulator starts, which can take a while (JSBSim)
    sim: SimulatorProcess | None = None
    try:
        if args.connect:
            url = args.connect
            say(f"connecting to {url}")
        else:
            sim = SimulatorProcess(args.sim, scenario.start, speedup=args.speedup, seed=args.seed)
            say(f"starting the {args.sim} simulator (speed-up {args.speedup:g})")
            url = sim.start()
            say(f"simulator pid {sim.pid} serving {url}")
        with Link.open(url, timeout_s=CONNECT_TIMEOUT_S) as link, Recorder(log_path) as rec, ExitStack() as stack:
            link.wait_heartbeat(timeout_s=CONNECT_TIMEOUT_S)
            station = None
            if args.gcs:
                station = stack.enter_context(GroundStation.open(
                    args.gcs, link, setup.library.names, rules=[r.name for r in setup.rules.rules]))
                say(f"ground station {args.gcs}: forwarding the vehicle, with the plan as a mission")
            rec.config({
                "scenario": str(scenario), "sim": "connect" if args.connect else args.sim, "url": url,
                "policy": setup.policy.name, "value": setup.value.name, "rules": setup.ruleset.source,
                "rule_formulas": {r.name: r.text for r in setup.rules.rules}, "seed": args.seed,
                "speedup": args.speedup, "max_steps": args.max_steps,
                "search": dataclasses.asdict(setup.config), "primitives": setup.library.variant,
            })
            rec.enable_foxglove(setup.ruleset.regions, [r.text for r in setup.rules.rules])
            say(f"flying {scenario}: policy {setup.policy.name}, "
                f"{'with' if setup.config.c2 > 0 else 'without'} the STL term, log {log_path}")
            loop = FlightLoop(link, setup, seed=args.seed, max_steps=args.max_steps, recorder=rec, say=say,
                              observers=[station] if station is not None else [])
            if station is not None:
                station.bind(loop.request_stop)
            outcome = loop.run()
    except LinkError as exc:
        if args.json:
            print_json({"result": "link_lost", "start": scenario.start, "goal": scenario.goal, "steps": 0,
                        "sim_time_s": 0.0, "robustness": None, "satisfied": False,
                        "log": str(log_path) if log_path.exists() else None, "error": str(exc)})
        raise
    finally:
        if sim is not None:
            sim.stop()
    say(describe(outcome))
    if args.json:
        print_json(outcome_json(outcome, str(log_path)))
    if outcome.result == "link_lost":
        return EXIT_LINK
    return EXIT_OK if outcome.success else EXIT_NOT_REACHED
