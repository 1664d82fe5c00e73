"""The evaluation of the paper's Table I: episodes per scenario cell, planner and mode, in the stochastic domain.

Every episode is in-process (no MAVLink): the planner (``planner.decision``) decides each primitive and an
in-process aircraft (``sim.inprocess``: the kinematic model or JSBSim with their autopilots) flies its GUIDED
setpoint in the episode's wind, drawn from the episode's seed (``core.wind``). Episode k of every cell uses seed
``seed + k`` for every planner and mode, so the planners meet the same winds. Jobs run in a local process pool
(``--workers``) or as Ray tasks (``--ray``, ``app.ray_runner``); both give the same outcomes for the same seeds.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from app.setup import DEFAULT_TURNS, DEFAULT_VALUE, build_setup, check_turns
from core import airfield
from core.errors import ConfigError, ProjectError, WorkerError
from core.traffic import MAX_TRAFFIC, PatternTraffic
from core.wind import WindSpec, resolve_runway_in_use
from planner.episode import fly_episode
from planner.flight import DEFAULT_MAX_STEPS, RESULT_GOAL
from planner.quality import flight_quality, traffic_separation
from planner.search import SearchConfig
from sim.inprocess import MODELS, make_aircraft

#: z for a two-sided 95% interval.
Z95: Final = 1.959963984540054
#: The simulators an evaluation flies its episodes on (``sim.inprocess.make_aircraft``).
SIMULATORS: Final = MODELS
#: Simulations per decision in the table's episodes (fewer than ``fly``'s, for many episodes).
EVALUATE_SIMULATIONS: Final = 200
#: The policies of the paper's table.
TABLE_POLICIES: Final = ("bc", "goalgail")
#: The STL modes of ``--stl``: which planners (without, with the term) a run compares.
STL_MODES: Final = {"both": (False, True), "on": (True,), "off": (False,)}
#: Flown paths are kept every this many seconds (for the report's plots).
PATH_STEP_S: Final = 5


@dataclass(frozen=True)
class EpisodeJob:
    """One episode: a scenario ("W->R26"), a planner (policy, with the STL term or not, the value, the rules file
    or shipped rule set, simulations per decision, acting temperature, the selection rule's c1 and c2), the seed,
    and the domain (the simulator and the wind specification, drawn from the seed)."""

    scenario: str
    policy: str
    stl: bool
    seed: int
    simulations: int = EVALUATE_SIMULATIONS
    max_steps: int = DEFAULT_MAX_STEPS
    rules: str | None = None
    value: str = DEFAULT_VALUE
    sim: str = "kinematic"
    wind: str = "random"
    temperature: float = 0.0
    c1: float = SearchConfig.c1
    c2: float = SearchConfig.c2
    turns: str = DEFAULT_TURNS
    #: The cell as asked ("SW->R": the runway in use) when ``scenario`` is what it resolved to; "" otherwise.
    cell: str = ""
    #: Other aircraft flying the pattern of the runway in use (``core.traffic.PatternTraffic``, drawn from the
    #: seed), and whether the planner keeps the rules' separation rule with them (False: it ignores the traffic).
    traffic: int = 0
    separation: bool = True

    @property
    def keeps_separation(self) -> bool:
        """Whether the planner keeps the separation rule: there is traffic and it was not left out."""
        return self.traffic > 0 and self.separation


@dataclass(frozen=True)
class EpisodeOutcome:
    """What one episode did: its job, the result, the robustness of the flown trace (minimum over the rules, m)
    and per rule, whether every rule holds, the decisions made, the wind flown in, the flight-quality measures
    (``planner.quality``) and the flown path (x, y in m, every PATH_STEP_S seconds, for plots)."""

    job: EpisodeJob
    result: str
    robustness: float
    robustness_by_rule: dict[str, float]
    satisfied: bool
    steps: int
    wind: str
    quality: dict[str, Any]
    path: list[list[float]] = field(repr=False)

    @property
    def success(self) -> bool:
        return self.result == RESULT_GOAL


def run_job(job: EpisodeJob) -> EpisodeOutcome:
    """Fly one episode (see the module docstring); deterministic for the job."""

    scenario = airfield.Scenario.parse(job.scenario)
    spec = WindSpec.parse(job.wind)
    wind = spec.draw(job.seed)
    setup = build_setup(scenario, job.policy, job.rules, job.stl, simulations=job.simulations, value=job.value,
                        temperature=job.temperature, c1=job.c1, c2=job.c2, wind=wind if spec.reported else None,
                        turns=job.turns, traffic=job.keeps_separation)
    traffic = (PatternTraffic(job.traffic, job.seed, "R" + airfield.runway_in_use(scenario)) if job.traffic
               else None)
    ep = fly_episode(setup.planner(job.seed), max_steps=job.max_steps,
                     aircraft=make_aircraft(job.sim, wind, job.seed), traffic=traffic)
    quality = flight_quality(ep.trace, scenario).to_dict()
    if traffic is not None:
        quality.update(traffic_separation(ep.trace, ep.traffic))
    return EpisodeOutcome(job, ep.result, ep.combined_robustness, ep.robustness, ep.satisfied, ep.steps, str(wind),
                          quality, np.round(ep.trace[::PATH_STEP_S, :2], 1).tolist())


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denom
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / denom
    # The interval holds p; at p = 0 or 1 rounding could leave it a hair inside.
    return (max(0.0, min(centre - half, p)), min(1.0, max(centre + half, p)))


def mean_interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and normal-approximation 95% interval (nan when empty)."""
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return (math.nan, math.nan, math.nan)
    m = sum(vals) / len(vals)
    if len(vals) < 2:
        return (m, math.nan, math.nan)
    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1))
    half = Z95 * sd / math.sqrt(len(vals))
    return (m, m - half, m + half)


#: The wind a cell is checked with when it is parsed.
CALM_SPEC: Final = WindSpec("calm")


def parse_cells(text: str | None) -> list[str]:
    """Cells ("START->GOAL") from "W->R26,R08->N,SW->R" or the groups "landing", "takeoff", "all" (the paper's
    table); a start or goal ``R`` is the runway in use, chosen per episode from its wind (``resolve_cell``)."""
    if text is None or text == "all":
        return [str(sc) for sc in airfield.LANDING_SCENARIOS + airfield.TAKEOFF_SCENARIOS]
    out: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if part == "landing":
            out += [str(sc) for sc in airfield.LANDING_SCENARIOS]
        elif part == "takeoff":
            out += [str(sc) for sc in airfield.TAKEOFF_SCENARIOS]
        elif part:
            resolve_cell(part, CALM_SPEC, 0)  # validates the names
            out.append(part)
    if not out:
        raise ConfigError("--cells names no scenario")
    return out


def resolve_cell(cell: str, wind: WindSpec, seed: int) -> str:
    """``cell`` with a start or goal ``R`` replaced by the runway into the wind the episode of ``seed`` flies
    (``core.wind.runway_into``); ConfigError for a malformed cell."""
    if cell.count("->") != 1:
        airfield.Scenario.parse(cell)  # the error that shows the format
    start, goal = (part.strip() for part in cell.split("->"))
    start, goal, _ = resolve_runway_in_use(start, goal, wind, seed)
    return str(airfield.Scenario(start, goal))


def parse_winds(text: str) -> list[str]:
    """The wind axis: specifications separated by commas ("calm,10@0,10@90"), or "compass:KT" for KT knots from
    each of the eight compass directions (000, 045, ... 315); each checked (``WindSpec.parse``)."""
    t = text.strip()
    if t.lower().startswith("compass:"):
        speed = t.split(":", 1)[1].strip()
        specs = [f"{speed}@{d}" for d in range(0, 360, 45)]
    else:
        specs = [part.strip() for part in t.split(",") if part.strip()]
    if not specs:
        raise ConfigError("--wind names no wind")
    for spec in specs:
        WindSpec.parse(spec)
    return specs


#: The separation modes of ``--separation`` with traffic: the planner with the separation rule, without it, or both.
SEPARATION_MODES: Final = {"both": (True, False), "on": (True,), "off": (False,)}


def planner_name(policy: str, stl: bool, separation: bool = False) -> str:
    """The table's name of a planner: "goalgail+MCTS+STL", "+sep" when it keeps the separation rule in traffic."""
    return f"{policy}+MCTS" + ("+STL" if stl else "") + ("+sep" if separation else "")


def parse_traffic(text: str) -> list[int]:
    """The traffic axis: aircraft counts separated by commas ("0", "1,2,3"), each 0..MAX_TRAFFIC."""
    counts: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not re.fullmatch(r"[0-9]{1,2}", part) or not 0 <= int(part) <= MAX_TRAFFIC:
            raise ConfigError(f"--traffic takes aircraft counts 0-{MAX_TRAFFIC} separated by commas, got {text!r}")
        counts.append(int(part))
    return list(dict.fromkeys(counts))


@dataclass(frozen=True)
class CellResult:
    """One row of the table: a planner (policy, with or without STL) on one scenario, or in total
    (``scenario`` "total")."""

    planner: str
    policy: str
    stl: bool
    scenario: str
    episodes: int
    success_rate: float
    success_ci95: tuple[float, float]
    stl_score: float
    stl_score_ci95: tuple[float, float]
    mean_robustness: float
    mean_robustness_ci95: tuple[float, float]
    results: dict[str, int]
    #: With traffic: whether the planner kept the separation rule, and the share of the episodes that lost
    #: separation at least once (``planner.quality.traffic_separation``), with its interval; nan without traffic.
    separation: bool = False
    loss_of_separation_rate: float = math.nan
    loss_of_separation_ci95: tuple[float, float] = (math.nan, math.nan)


def cell_result(outcomes: Sequence[EpisodeOutcome], policy: str, stl: bool, scenario: str,
                separation: bool = False) -> CellResult:
    n = len(outcomes)
    succ = sum(o.success for o in outcomes)
    sat = sum(o.satisfied for o in outcomes)
    mean, lo, hi = mean_interval([o.robustness for o in outcomes])
    in_traffic = [o for o in outcomes if o.job.traffic > 0]
    lost = sum(o.quality.get("loss_of_separation_s", 0) > 0 for o in in_traffic)
    return CellResult(
        planner=planner_name(policy, stl, separation), policy=policy, stl=stl, scenario=scenario, episodes=n,
        success_rate=succ / n if n else math.nan, success_ci95=wilson_interval(succ, n),
        stl_score=sat / n if n else math.nan, stl_score_ci95=wilson_interval(sat, n),
        mean_robustness=mean, mean_robustness_ci95=(lo, hi),
        results={r: sum(o.result == r for o in outcomes) for r in sorted({o.result for o in outcomes})},
        separation=separation,
        loss_of_separation_rate=lost / len(in_traffic) if in_traffic else math.nan,
        loss_of_separation_ci95=wilson_interval(lost, len(in_traffic)) if in_traffic else (math.nan, math.nan))


def summarise(outcomes: Sequence[EpisodeOutcome]) -> list[CellResult]:
    """Per planner (in the order met; with traffic, with and without the separation rule apart), its rows per
    cell and then its total."""
    rows: list[CellResult] = []
    planners = list(dict.fromkeys((o.job.policy, o.job.stl, o.job.keeps_separation) for o in outcomes))
    several_winds = len({o.job.wind for o in outcomes}) > 1
    several_traffic = len({o.job.traffic for o in outcomes}) > 1

    def key(o: EpisodeOutcome) -> str:  # with a wind or traffic axis, a cell is a scenario in one wind / traffic
        return (o.job.scenario + (f" {o.job.wind}" if several_winds else "")
                + (f" {o.job.traffic} tfc" if several_traffic else ""))

    for policy, stl, separation in planners:
        mine = [o for o in outcomes if (o.job.policy, o.job.stl, o.job.keeps_separation) == (policy, stl, separation)]
        for sc in dict.fromkeys(key(o) for o in mine):
            rows.append(cell_result([o for o in mine if key(o) == sc], policy, stl, sc, separation))
        rows.append(cell_result(mine, policy, stl, "total", separation))
    return rows


@dataclass(frozen=True)
class EvaluateOptions:
    """What ``evaluate`` was asked: ``episodes`` per cell, planner and mode; ``cells`` (``parse_cells``); the
    planners: ``policies`` (comma-separated), ``value``, ``rules`` (a file, or "pattern" / "paper"), ``stl`` "both",
    "on" or "off", ``simulations`` per decision, ``max_steps`` per episode, ``temperature`` of acting, ``c1`` and
    ``c2`` of the selection rule (c2 only with the term), ``turns`` of the primitives (``app.setup.TURNS``); the
    domain: ``sim`` and ``wind``; the first ``seed`` (episode k uses seed + k); ``workers`` processes, or ``ray`` a
    Ray cluster address ("local" starts one on this machine); ``report`` a directory for the Markdown report;
    ``json``."""

    episodes: int = 10
    cells: str | None = None
    policies: str = ",".join(TABLE_POLICIES)
    value: str = DEFAULT_VALUE
    rules: str | None = None
    stl: str = "both"
    simulations: int = EVALUATE_SIMULATIONS
    max_steps: int = DEFAULT_MAX_STEPS
    temperature: float = 0.0
    c1: float = SearchConfig.c1
    c2: float = SearchConfig.c2
    turns: str = DEFAULT_TURNS
    sim: str = "kinematic"
    wind: str = "random"
    traffic: str = "0"
    separation: str = "both"
    seed: int = 0
    workers: int = 2
    ray: str | None = None
    report: str | None = None
    json: bool = False

    def __post_init__(self) -> None:
        if self.stl not in STL_MODES:
            raise ConfigError(f"--stl must be one of {', '.join(STL_MODES)}, got {self.stl!r}")
        if self.sim not in SIMULATORS:
            raise ConfigError(f"--sim must be one of {', '.join(SIMULATORS)}, got {self.sim!r}")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be at least 1, got {self.episodes}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {self.workers}")
        if self.temperature not in (0.0, 1.0):
            raise ConfigError(f"--temperature must be 0 (most visited) or 1 (proportional), got {self.temperature}")
        check_turns(self.turns)
        if not self.policy_list:
            raise ConfigError("--policy names no policy")
        parse_winds(self.wind)  # a bad --wind is found before any work
        parse_cells(self.cells)  # and a bad cell
        parse_traffic(self.traffic)
        if self.separation not in SEPARATION_MODES:
            raise ConfigError(f"--separation must be one of {', '.join(SEPARATION_MODES)}, got {self.separation!r}")

    @property
    def policy_list(self) -> list[str]:
        return [p.strip() for p in self.policies.split(",") if p.strip()]

    def jobs(self) -> list[EpisodeJob]:
        """Every episode, planner by planner (without the STL term first; with traffic, with the separation rule
        first), cell by cell, wind by wind, traffic by traffic, seed by seed; a cell with the runway in use
        (``R``) becomes the runway its episode's wind picks."""
        cells = parse_cells(self.cells)
        winds = {text: WindSpec.parse(text) for text in parse_winds(self.wind)}
        counts = parse_traffic(self.traffic)
        modes = SEPARATION_MODES[self.separation] if any(counts) else (True,)
        return [EpisodeJob(resolve_cell(cell, spec, self.seed + k), policy, stl, self.seed + k, self.simulations,
                           self.max_steps, self.rules, self.value, self.sim, wind, self.temperature, self.c1,
                           self.c2, self.turns, cell=cell, traffic=n, separation=separation)
                for policy in self.policy_list for stl in STL_MODES[self.stl] for separation in modes
                for cell in cells for wind, spec in winds.items() for n in counts
                for k in range(self.episodes) if n > 0 or separation == modes[0]]


def run_jobs(jobs: Sequence[EpisodeJob], workers: int, ray: str | None = None,
             progress: Callable[[int, int], None] | None = None) -> list[EpisodeOutcome]:
    """Run ``jobs`` in this process (one worker), a local process pool, or on Ray; outcomes in the jobs' order."""
    if ray is not None:
        from app.ray_runner import run_on_ray

        return run_on_ray(run_job, list(jobs), None if ray == "local" else ray, progress)
    outcomes: list[EpisodeOutcome] = []
    if workers == 1:
        for job in jobs:
            outcomes.append(run_job(job))
            if progress:
                progress(len(outcomes), len(jobs))
        return outcomes
    pool = ProcessPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(run_job, job) for job in jobs]
        for k, (job, future) in enumerate(zip(jobs, futures, strict=True)):
            try:
                outcomes.append(future.result())
            except ProjectError:
                raise
            except Exception as exc:  # a crashed worker (BrokenProcessPool) or a bug: name the episode
                raise WorkerError(f"episode {k + 1} of {len(jobs)} ({job!r}) failed in a worker: "
                                  f"{type(exc).__name__}: {exc}") from exc
            if progress:
                progress(len(outcomes), len(jobs))
    except BaseException:
        # A failure or Ctrl-C ends the run now: drop the queued episodes and stop the ones in flight.
        pool.shutdown(wait=False, cancel_futures=True)
        processes = getattr(pool, "_processes", None) or {}  # the executor has no public way to stop its workers
        for process in list(processes.values()):
            process.terminate()
        raise
    pool.shutdown()
    return outcomes


def evaluate(options: EvaluateOptions, progress: Callable[[int, int], None] | None = None) -> list[EpisodeOutcome]:
    """Every episode of ``options``; the same seeds for every planner and mode."""
    jobs = options.jobs()
    # Fail fast on a bad policy, rules file or scenario before starting processes.
    for policy in options.policy_list:
        build_setup(airfield.Scenario.parse(jobs[0].scenario), policy, options.rules, True,
                    simulations=options.simulations, value=options.value, c1=options.c1, c2=options.c2)
    return run_jobs(jobs, options.workers, options.ray, progress)
