"""The command line: ``python -m app {fly,evaluate,bench,replay,rules,train,demos} ...``; the only reader of argv.

Each command's options become a frozen options object (``FlyOptions``, ``EvaluateOptions``, ...), validated on
construction, which the command's module runs; errors map to the documented exit codes in ``app.output``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable, Sequence

from app.evaluate import EVALUATE_SIMULATIONS, SIMULATORS, TABLE_POLICIES
from app.output import EXIT_INTERRUPTED, exit_code_for
from app.setup import DEFAULT_POLICY, DEFAULT_SIMULATIONS, DEFAULT_TURNS, DEFAULT_VALUE, TURNS, TURNS_HELP, VALUE_NAMES
from core.errors import ProjectError
from core.wind import WindSpec
from mav.signing import add_signing_arguments
from planner.flight import DEFAULT_MAX_STEPS
from planner.primitives import LIBRARY_CHOICES
from planner.search import SearchConfig

log = logging.getLogger("app")


def _whole_number_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``low``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {v}")
        return v

    return parse


_positive_int = _whole_number_at_least(1)
_nonneg_int = _whole_number_at_least(0)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


# ---------------------------------------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------------------------------------


def _add_planner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default=DEFAULT_POLICY,
                   help=f"bc, goalgail, heuristic, uniform, or a checkpoint path (default: {DEFAULT_POLICY})")
    p.add_argument("--rules", metavar="FILE", help="rules file (TOML), or pattern (the default) or paper")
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
    fly.add_argument("--start", help="start: N NE E SE S SW W NW (outer) or R08 R26 (runway), R the runway into "
                                      "the wind; default SW")
    fly.add_argument("--goal", help="goal: R08 R26 (landing), R the runway into the wind, or N ... NW (departure "
                                     "sector); default R26")
    _add_planner_options(fly)
    budget = fly.add_mutually_exclusive_group()
    budget.add_argument("--simulations", type=_positive_int,
                        help=f"simulations per decision (default {DEFAULT_SIMULATIONS})")
    budget.add_argument("--budget", type=_positive_float, metavar="SECONDS",
                        help="wall-clock planning budget per decision instead of a simulation count")
    fly.add_argument("--speedup", type=_positive_float, default=1.0, help="simulation speed-up (default 1)")
    wind = fly.add_mutually_exclusive_group()
    wind.add_argument("--wind", default=None, metavar="calm|random|KT@DEG[Ggust]",
                      help="the wind, drawn from --seed (default random: up to 10 kt, gusts); a fixed one is "
                           "reported to the planner")
    wind.add_argument("--metar", metavar="REPORT",
                      help='the wind of a METAR report, e.g. "KBTP 151953Z 25012G18KT 10SM CLR 05/M03 A3012"')
    fly.add_argument("--temperature", type=float, choices=(0.0, 1.0), default=0.0,
                     help="0: fly the most visited primitive (default); 1: sample by visits (the paper)")
    fly.add_argument("--turns", choices=TURNS, default=DEFAULT_TURNS, help=TURNS_HELP)
    fly.add_argument("--max-steps", type=_positive_int, default=None,
                     help=f"decisions before timeout (default {DEFAULT_MAX_STEPS}, more for a slower airframe's "
                          "primitives)")
    fly.add_argument("--no-reposition", action="store_true",
                     help="fly from where the vehicle is: no take-off, no flight to the start first")
    fly.add_argument("--no-land", action="store_true",
                     help="end at the landing goal: do not hand a connected vehicle to ArduPlane's landing")
    fly.add_argument("--primitives", choices=LIBRARY_CHOICES, default="auto",
                     help="auto: the Cessna 172 primitives if the vehicle's envelope (its AIRSPEED_*, ROLL_LIMIT_DEG, "
                          "TECS_* parameters) admits them, else ones fitted to it (default); c172; airframe")
    fly.add_argument("--traffic", type=_nonneg_int, default=0, metavar="N",
                     help="other aircraft the started simulator flies in the pattern (0-8; recorded on /traffic, "
                          "kept apart from by the rules' separation rule)")
    fly.add_argument("--separation", action="store_true",
                     help="keep the rules' separation rule against the traffic the vehicle reports (ADSB_VEHICLE; "
                          "on with --traffic)")
    fly.add_argument("--log", metavar="PATH", help="MCAP file to record to (default runs/<time>_<scenario>.mcap)")
    fly.add_argument("--gcs", metavar="URL", help="forward to a ground station, e.g. udpout:127.0.0.1:14550")
    fly.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                     help="serve the flight live to Foxglove (WebSocket; default 127.0.0.1:8765, port 0: any free)")
    add_signing_arguments(fly)
    fly.add_argument("--json", action="store_true", help="print one JSON object as the last line")

    ev = sub.add_parser("evaluate", help="the paper's Table I: episodes per cell, planner and mode, in wind")
    ev.add_argument("--episodes", type=_positive_int, default=10,
                    help="episodes per cell, planner and mode (default 10)")
    ev.add_argument("--cells", help="comma-separated scenarios (W->R26,R08->N) or landing, takeoff, all (default)")
    ev.add_argument("--policy", default=",".join(TABLE_POLICIES),
                    help=f"policies, comma-separated (default {','.join(TABLE_POLICIES)}: the table's)")
    ev.add_argument("--stl", choices=("both", "on", "off"), default="both",
                    help="run with the STL term, without it, or both (default)")
    ev.add_argument("--simulations", type=_positive_int, default=EVALUATE_SIMULATIONS,
                    help=f"simulations per decision (default {EVALUATE_SIMULATIONS})")
    ev.add_argument("--max-steps", type=_positive_int, default=DEFAULT_MAX_STEPS,
                    help=f"decisions per episode (default {DEFAULT_MAX_STEPS})")
    ev.add_argument("--value", choices=VALUE_NAMES, default=DEFAULT_VALUE,
                    help=f"leaf value function (default {DEFAULT_VALUE})")
    ev.add_argument("--rules", metavar="FILE", help="rules file (TOML), or pattern (the default) or paper")
    ev.add_argument("--temperature", type=float, choices=(0.0, 1.0), default=0.0,
                    help="0: fly the most visited primitive (default); 1: sample by visits (the paper)")
    ev.add_argument("--turns", choices=TURNS, default=DEFAULT_TURNS, help=TURNS_HELP)
    ev.add_argument("--c1", type=float, default=SearchConfig.c1,
                    help=f"weight of the prior in the selection rule (default {SearchConfig.c1:g})")
    ev.add_argument("--c2", type=float, default=SearchConfig.c2,
                    help=f"weight of the STL term, with the term (default {SearchConfig.c2:g})")
    ev.add_argument("--sim", choices=SIMULATORS, default="kinematic",
                    help="the in-process aircraft: the kinematic model or JSBSim's Cessna 172 (default kinematic)")
    ev.add_argument("--wind", default="random", metavar="SPEC[,SPEC...]|compass:KT",
                    help="wind per episode, drawn from its seed (default random: up to 10 kt, with gusts); several "
                         "(calm,10@0,10@90) or compass:10 (10 kt from each of 8 directions) make a wind axis; a "
                         "fixed wind is told to the planner")
    ev.add_argument("--metar", metavar="REPORT", help="the wind of a METAR report (instead of --wind)")
    ev.add_argument("--traffic", default="0", metavar="N[,N...]",
                    help="other aircraft flying the pattern of the runway in use, per episode (default 0); several "
                         "counts (1,2,3) make a traffic axis")
    ev.add_argument("--separation", choices=("both", "on", "off"), default="both",
                    help="with traffic: the planner with the rules' separation rule, without it, or both (default)")
    ev.add_argument("--seed", type=_nonneg_int, default=0, help="first seed (episode k uses seed + k)")
    where = ev.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int, default=2, help="parallel processes (default 2)")
    where.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                    help="run the episodes as Ray tasks: on ADDRESS, or a local cluster (pip install -e '.[ray]')")
    ev.add_argument("--report", metavar="DIR", help="write the Markdown report (tables, CIs, plots) to DIR")
    ev.add_argument("--rebuild", metavar="DIR",
                    help="rebuild DIR's report from its results.json, flying nothing (other options ignored)")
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
    check.add_argument("file", nargs="?", help="rules file (TOML), or pattern (the default) or paper")
    check.add_argument("--json", action="store_true")
    rev = rsub.add_parser("eval", help="robustness of a trace under a rule or a formula")
    rev.add_argument("--trace", required=True, metavar="FILE",
                     help="CSV with header t,x,y,alt (s, m, m, m MSL) at 1 Hz, or a TrajAir scene file")
    what = rev.add_mutually_exclusive_group(required=True)
    what.add_argument("--rule", metavar="NAME", help="a rule of the rules file")
    what.add_argument("--formula", metavar="TEXT", help="an rtamt formula over state signals and region names")
    rev.add_argument("--rules", metavar="FILE", help="rules file (TOML), or pattern (the default) or paper")
    rev.add_argument("--scenario", default=None,
                     help="scenario that fills the rule's placeholders, e.g. W->R26 (default SW->R26)")
    rev.add_argument("--id", help="aircraft id in a TrajAir scene with several aircraft")
    rev.add_argument("--json", action="store_true")
    return parser


# ---------------------------------------------------------------------------------------------------------------
# Commands: argv -> options -> the command's module
# ---------------------------------------------------------------------------------------------------------------


def cmd_fly(args: argparse.Namespace) -> int:
    from app.fly import FlyOptions, fly

    return fly(FlyOptions(sim=args.sim, connect=args.connect, start=args.start, goal=args.goal, policy=args.policy,
                          rules=args.rules, value=args.value, stl=not args.no_stl, simulations=args.simulations,
                          budget=args.budget, speedup=args.speedup, max_steps=args.max_steps, seed=args.seed,
                          primitives=args.primitives, reposition=not args.no_reposition, land=not args.no_land,
                          log=args.log, gcs=args.gcs, json=args.json, wind=args.wind, metar=args.metar,
                          signing_key=args.signing_key, signing_passphrase=args.signing_passphrase,
                          foxglove=args.foxglove, temperature=args.temperature, turns=args.turns,
                          traffic=args.traffic, separation=args.separation))


def cmd_evaluate(args: argparse.Namespace) -> int:
    from app.evaluate import EvaluateOptions
    from app.evaluate_cmd import rebuild_report, run_evaluate

    if args.rebuild:
        return rebuild_report(args.rebuild)
    return run_evaluate(EvaluateOptions(
        episodes=args.episodes, cells=args.cells, policies=args.policy, value=args.value, rules=args.rules,
        stl=args.stl, simulations=args.simulations, max_steps=args.max_steps, temperature=args.temperature,
        c1=args.c1, c2=args.c2, turns=args.turns, sim=args.sim,
        wind=str(WindSpec.from_metar(args.metar)) if args.metar is not None else args.wind,
        traffic=args.traffic, separation=args.separation, seed=args.seed,
        workers=args.workers, ray=args.ray,
        report=args.report, json=args.json))


def cmd_bench(args: argparse.Namespace) -> int:
    from app.bench import bench_command

    return bench_command(quick=args.quick, as_json=args.json)


def cmd_replay(args: argparse.Namespace) -> int:
    from app.replay import ReplayOptions, replay

    return replay(ReplayOptions(file=args.file, steps=args.steps, plot=args.plot, decision=args.decision,
                                gcs=args.gcs, speed=args.speed, json=args.json))


def cmd_train(args: argparse.Namespace) -> int:
    from app.train_cmd import TrainOptions, run_train

    return run_train(TrainOptions(algo=args.algo, data=args.data, out=args.out, epochs=args.epochs, seed=args.seed,
                                  json=args.json))


def cmd_demos(args: argparse.Namespace) -> int:
    from app.demos_cmd import DemosOptions, run_demos

    return run_demos(DemosOptions(out=args.out, days=args.days, seed=args.seed, json=args.json))


def cmd_rules(args: argparse.Namespace) -> int:
    from app.rules_cmd import RulesCheckOptions, RulesEvalOptions, rules_check, rules_eval

    if args.rules_command == "check":
        return rules_check(RulesCheckOptions(file=args.file, json=args.json))
    return rules_eval(RulesEvalOptions(trace=args.trace, rule=args.rule, formula=args.formula, rules=args.rules,
                                       scenario=args.scenario, aircraft=args.id, json=args.json))


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "fly": cmd_fly, "evaluate": cmd_evaluate, "bench": cmd_bench, "replay": cmd_replay, "train": cmd_train,
    "demos": cmd_demos, "rules": cmd_rules,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    # rtamt warns through the root logger about implicit declarations we never rely on.
    logging.getLogger().handlers[0].addFilter(lambda r: not r.getMessage().startswith("The variable"))
    try:
        return COMMANDS[args.command](args)
    except (ProjectError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exit_code_for(exc)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
