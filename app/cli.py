"""The command line: ``python -m app {fly,evaluate,bench,rules} ...``. The only module that reads argv.

Exit codes: 0 success (for ``fly``: the wanted goal was reached), 1 the flight ended otherwise, 2 a usage or
configuration error, 3 the link to the vehicle failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from collections.abc import Sequence
from typing import Any

from app.setup import DEFAULT_SIMULATIONS, DEFAULT_VALUE, VALUE_NAMES
from core.errors import ConfigError, LinkError, ProjectError

log = logging.getLogger("app")

EXIT_OK = 0
EXIT_NOT_REACHED = 1
EXIT_USAGE = 2
EXIT_LINK = 3


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def _json_default(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Replace non-finite floats by None so that the output is strict JSON."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    return o


def print_json(obj: Any) -> None:
    print(json.dumps(_clean(obj), default=_json_default), flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------------------------------------


def _add_planner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="heuristic",
                   help="bc, goalgail, heuristic, uniform, or a checkpoint path (default: heuristic)")
    p.add_argument("--rules", metavar="FILE", help="rules file (TOML); default: the KBTP rules shipped")
    p.add_argument("--value", choices=VALUE_NAMES, default=DEFAULT_VALUE,
                   help=f"leaf value function (default {DEFAULT_VALUE})")
    p.add_argument("--no-stl", action="store_true", help="search without the STL term (c2 = 0)")
    p.add_argument("--seed", type=_nonneg_int, default=0, help="random seed (default 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m app", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fly = sub.add_parser("fly", help="fly one scenario with the planner in the loop")
    fly.add_argument("--sim", choices=("kinematic", "jsbsim"), default="kinematic",
                     help="simulator to start (default kinematic)")
    fly.add_argument("--connect", metavar="URL", help="fly a vehicle that is already running at this MAVLink URL")
    fly.add_argument("--start", help="start: N NE E SE S SW W NW (outer) or R08 R26 (runway); default SW")
    fly.add_argument("--goal", help="goal: R08 R26 (landing) or N ... NW (departure sector); default R26")
    _add_planner_options(fly)
    budget = fly.add_mutually_exclusive_group()
    budget.add_argument("--simulations", type=_positive_int,
                        help=f"simulations per decision (default {DEFAULT_SIMULATIONS})")
    budget.add_argument("--budget", type=_positive_float, metavar="SECONDS",
                        help="wall-clock planning budget per decision instead of a simulation count")
    fly.add_argument("--speedup", type=_positive_float, default=1.0, help="simulation speed-up (default 1)")
    fly.add_argument("--max-steps", type=_positive_int, default=30, help="decisions before timeout (default 30)")
    fly.add_argument("--log", metavar="PATH", help="MCAP file to record to (default runs/<time>_<scenario>.mcap)")
    fly.add_argument("--gcs", metavar="URL", help="forward to a ground station, e.g. udpout:127.0.0.1:14550")
    fly.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    ev = sub.add_parser("evaluate", help="episodes per scenario cell with and without the STL term")
    ev.add_argument("--episodes", type=_positive_int, default=10, help="episodes per cell and mode (default 10)")
    ev.add_argument("--cells", help="comma-separated scenarios (W->R26,R08->N) or landing, takeoff, all")
    ev.add_argument("--workers", type=_positive_int, default=2, help="parallel processes (default 2)")
    ev.add_argument("--simulations", type=_positive_int, default=DEFAULT_SIMULATIONS,
                    help=f"simulations per decision (default {DEFAULT_SIMULATIONS})")
    ev.add_argument("--max-steps", type=_positive_int, default=30, help="decisions per episode (default 30)")
    ev.add_argument("--stl", choices=("both", "on", "off"), default="both",
                    help="run with the STL term, without it, or both (default)")
    ev.add_argument("--policy", default="heuristic", help="policy (default heuristic)")
    ev.add_argument("--value", choices=VALUE_NAMES, default=DEFAULT_VALUE,
                    help=f"leaf value function (default {DEFAULT_VALUE})")
    ev.add_argument("--rules", metavar="FILE", help="rules file (TOML)")
    ev.add_argument("--seed", type=_nonneg_int, default=0, help="first seed (episode k uses seed + k)")
    ev.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    bench = sub.add_parser("bench", help="search and STL speed on this machine")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (for a smoke test)")
    bench.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    rp = sub.add_parser("replay", help="summarise, plot or re-stream a recorded flight (MCAP)")
    rp.add_argument("file", metavar="FILE", help="the flight's MCAP file (a cut-short file is recovered)")
    rp.add_argument("--steps", action="store_true", help="print a per-decision timeline")
    rp.add_argument("--plot", metavar="PNG", help="write a plot: path, regions, runway, a tree, robustness")
    rp.add_argument("--decision", type=_positive_int, metavar="K",
                    help="decision whose tree --plot draws (1 = first, as fly numbers them; default the middle)")
    rp.add_argument("--gcs", metavar="URL",
                    help="re-stream the flight to a ground station, e.g. udpout:127.0.0.1:14550")
    rp.add_argument("--speed", type=_positive_float, default=1.0, metavar="K",
                    help="re-streaming speed, K times real time (default 1)")
    rp.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    tr = sub.add_parser("train", help="train a learned policy (bc or goalgail) on demonstrations")
    tr.add_argument("--algo", choices=("bc", "goalgail"), required=True, help="behaviour cloning or GoalGAIL")
    tr.add_argument("--data", metavar="DIR",
                    help="TrajAir scenes (its train/ subtree if it has one); default: the embedded set")
    tr.add_argument("--out", metavar="PATH", help="checkpoint to write (default runs/<algo>.pt)")
    tr.add_argument("--epochs", type=_positive_int, help="training epochs (default 30)")
    tr.add_argument("--seed", type=_nonneg_int, default=0, help="random seed (default 0)")
    tr.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    dm = sub.add_parser("demos", help="demonstration sets: generate synthetic KBTP traffic in TrajAir format")
    dsub = dm.add_subparsers(dest="demos_command", required=True, metavar="SUBCOMMAND")
    gen = dsub.add_parser("generate", help="fly the stochastic pilot model and write TrajAir scenes")
    gen.add_argument("--out", required=True, metavar="DIR", help="directory to write (processed_data/, manifest)")
    gen.add_argument("--days", type=_positive_int, help="days of traffic (default: the embedded set's)")
    gen.add_argument("--seed", type=_nonneg_int, help="random seed (default: the embedded set's)")
    gen.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    rules = sub.add_parser("rules", help="check rules files and evaluate rules on traces")
    rsub = rules.add_subparsers(dest="rules_command", required=True, metavar="SUBCOMMAND")
    check = rsub.add_parser("check", help="parse and compile every rule for every scenario")
    check.add_argument("file", nargs="?", help="rules file (default: the KBTP rules shipped)")
    check.add_argument("--json", action="store_true")
    rev = rsub.add_parser("eval", help="robustness of a trace under a rule or a formula")
    rev.add_argument("--trace", required=True, metavar="FILE",
                     help="CSV with header t,x,y,alt (s, m, m, m MSL) at 1 Hz, or a TrajAir scene file")
    what = rev.add_mutually_exclusive_group(required=True)
    what.add_argument("--rule", metavar="NAME", help="a rule of the rules file")
    what.add_argument("--formula", metavar="TEXT", help="an rtamt formula over state signals and region names")
    rev.add_argument("--rules", metavar="FILE", help="rules file (default: the KBTP rules shipped)")
    rev.add_argument("--scenario", default=None,
                     help="scenario that fills the rule's placeholders, e.g. W->R26 (default SW->R26)")
    rev.add_argument("--id", help="aircraft id in a TrajAir scene with several aircraft")
    rev.add_argument("--json", action="store_true")
    return parser


# ---------------------------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------------------------


def cmd_rules_check(args: argparse.Namespace) -> int:
    from planner.rules import all_scenarios, load_rules

    ruleset = load_rules(args.file)
    counts = ruleset.check(all_scenarios())
    if args.json:
        print_json({"file": ruleset.source, "regions": sorted(ruleset.regions), "rules": counts, "ok": True})
    else:
        print(f"{ruleset.source}: {len(ruleset.regions)} regions, {len(ruleset.rules)} rules, all compile")
        for name, rule in ruleset.rules.items():
            print(f"  {name}: {counts[name]} scenarios  {rule.formula}")
    return EXIT_OK


def _read_trace(path: str, aircraft: str | None) -> Any:
    from pathlib import Path

    from planner.traces import read_csv_trace, states_from_positions, trajair_track

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{path}: no such file")
    if not p.is_file():
        raise ConfigError(f"{path}: not a file")
    with p.open("rb") as fh:
        head = fh.read(256).decode("utf-8", errors="replace")
    first = head.splitlines()[0] if head.strip() else ""
    if first.replace(" ", "").startswith("t,x,y,alt"):
        _, pos = read_csv_trace(p)
    elif "," in first:
        raise ConfigError(f"{path}, line 1: a CSV trace needs the header t,x,y,alt (s, m, m, m MSL), got {first!r}")
    else:
        _, pos = trajair_track(p, aircraft)
    return states_from_positions(pos)


def cmd_rules_eval(args: argparse.Namespace) -> int:
    from core import airfield
    from planner.rules import load_rules

    ruleset = load_rules(args.rules)
    states = _read_trace(args.trace, args.id)
    if args.formula is not None:
        rule = ruleset.compile_formula_text(args.formula, "formula")
        name = "formula"
    else:
        if args.rule not in ruleset.rules:
            raise ConfigError(f"{ruleset.source}: no rule named {args.rule!r} "
                              f"(rules: {', '.join(ruleset.rules)})")
        scenario = airfield.Scenario.parse(args.scenario) if args.scenario else airfield.DEFAULT_SCENARIO
        rule = ruleset.compile_rule(ruleset.rules[args.rule], scenario)
        name = args.rule
    rho = float(rule.robustness(states))
    satisfied = rho > 0
    if args.json:
        print_json({"rule": name, "formula": rule.text, "samples": int(states.shape[0]), "robustness": rho,
                    "satisfied": satisfied})
    else:
        print(f"{name}: robustness {rho:.3f} over {states.shape[0]} samples: "
              f"{'satisfied' if satisfied else 'violated'}")
    return EXIT_OK


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.evaluate import evaluate, parse_cells

    cells = parse_cells(args.cells)
    modes = {"both": (False, True), "on": (True,), "off": (False,)}[args.stl]
    bar = tqdm(total=len(cells) * len(modes) * args.episodes, desc="episodes", unit="ep", file=sys.stderr,
               disable=None)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    rows = evaluate(cells, args.policy, args.episodes, args.seed, args.workers, args.simulations,
                    args.max_steps, args.rules, modes, progress, value=args.value)
    bar.close()
    print(f"{'planner':<22} {'scenario':<9} {'n':>4} {'success':>8} {'STL score':>10} {'mean rho (m)':>13}")
    for r in rows:
        print(f"{r.planner:<22} {r.scenario:<9} {r.episodes:>4} {r.success_rate:>8.2f} {r.stl_score:>10.2f} "
              f"{r.mean_robustness:>13.1f}")
    for stl in modes:
        mine = [r for r in rows if r.stl == stl]
        n = sum(r.episodes for r in mine)
        succ = sum(r.success_rate * r.episodes for r in mine) / n
        sat = sum(r.stl_score * r.episodes for r in mine) / n
        print(f"{'total ' + ('with STL' if stl else 'without STL'):<32} {n:>4} {succ:>8.2f} {sat:>10.2f}")
    if args.json:
        print_json({"cells": [dataclasses.asdict(r) for r in rows]})
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    from app.bench import run_bench

    out = run_bench(quick=args.quick, progress=lambda m: print(m, file=sys.stderr, flush=True))
    if not args.json:
        for k, v in out.items():
            print(f"{k}: {v}")
    else:
        print_json(out)
    return EXIT_OK


def cmd_fly(args: argparse.Namespace) -> int:
    from app.fly import fly

    return fly(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from app.replay import replay

    return replay(args)



def cmd_train(args: argparse.Namespace) -> int:
    from app.train_cmd import run_train

    return run_train(args)

def cmd_demos(args: argparse.Namespace) -> int:
    from app.demos_cmd import run_demos

    return run_demos(args)


COMMANDS = {"fly": cmd_fly, "evaluate": cmd_evaluate, "bench": cmd_bench, "replay": cmd_replay, "train": cmd_train,
            "demos": cmd_demos}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    # rtamt warns through the root logger about implicit declarations we never rely on.
    logging.getLogger().handlers[0].addFilter(lambda r: not r.getMessage().startswith("The variable"))
    try:
        if args.command == "rules":
            return cmd_rules_check(args) if args.rules_command == "check" else cmd_rules_eval(args)
        return COMMANDS[args.command](args)
    except LinkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_LINK
    except ProjectError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a file the user named cannot be read or written
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
