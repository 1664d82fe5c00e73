"""The evaluation of the paper's Table I: episodes per scenario cell, with and without the STL term."""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Final

from app.output import EXIT_OK, print_json
from app.setup import DEFAULT_VALUE, build_setup
from core import airfield
from core.errors import ConfigError
from planner.episode import fly_episode
from planner.flight import RESULT_GOAL

#: z for a two-sided 95% interval.
Z95 = 1.959963984540054


@dataclass(frozen=True)
class EpisodeJob:
    scenario: str
    policy: str
    stl: bool
    seed: int
    simulations: int
    max_steps: int
    rules_path: str | None
    value: str = DEFAULT_VALUE


@dataclass(frozen=True)
class EpisodeOutcome:
    scenario: str
    policy: str
    stl: bool
    seed: int
    result: str
    robustness: float
    satisfied: bool
    steps: int


def run_job(job: EpisodeJob) -> EpisodeOutcome:
    setup = build_setup(airfield.Scenario.parse(job.scenario), job.policy, job.rules_path, job.stl,
                        simulations=job.simulations, value=job.value)
    ep = fly_episode(setup.planner(job.seed), max_steps=job.max_steps)
    return EpisodeOutcome(job.scenario, job.policy, job.stl, job.seed, ep.result, ep.combined_robustness,
                          ep.satisfied, ep.steps)


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denom
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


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


def parse_cells(text: str | None) -> list[airfield.Scenario]:
    """Cells from "W->R26,R08->N" or the groups "landing", "takeoff", "all" (the paper's table)."""
    if text is None or text == "all":
        return list(airfield.LANDING_SCENARIOS + airfield.TAKEOFF_SCENARIOS)
    out: list[airfield.Scenario] = []
    for part in text.split(","):
        part = part.strip()
        if part == "landing":
            out += airfield.LANDING_SCENARIOS
        elif part == "takeoff":
            out += airfield.TAKEOFF_SCENARIOS
        elif part:
            out.append(airfield.Scenario.parse(part))
    if not out:
        raise ConfigError("--cells names no scenario")
    return out


@dataclass(frozen=True)
class CellResult:
    """One row of the table: a planner (policy, with or without STL) on one scenario."""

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


def summarise(outcomes: Sequence[EpisodeOutcome], cells: Sequence[airfield.Scenario], policy: str,
              stl_modes: Sequence[bool]) -> list[CellResult]:
    rows: list[CellResult] = []
    for stl in stl_modes:
        for sc in cells:
            mine = [o for o in outcomes if o.scenario == str(sc) and o.stl == stl]
            n = len(mine)
            succ = sum(o.result == RESULT_GOAL for o in mine)
            sat = sum(o.satisfied for o in mine)
            mean, lo, hi = mean_interval([o.robustness for o in mine])
            rows.append(CellResult(
                planner=f"{policy}+MCTS" + ("+STL" if stl else ""), policy=policy, stl=stl, scenario=str(sc),
                episodes=n, success_rate=succ / n if n else math.nan, success_ci95=wilson_interval(succ, n),
                stl_score=sat / n if n else math.nan, stl_score_ci95=wilson_interval(sat, n),
                mean_robustness=mean, mean_robustness_ci95=(lo, hi),
                results={r: sum(o.result == r for o in mine) for r in sorted({o.result for o in mine})},
            ))
    return rows


def evaluate(cells: Sequence[airfield.Scenario], policy: str, episodes: int, seed: int, workers: int,
             simulations: int, max_steps: int, rules_path: str | None, stl_modes: Sequence[bool] = (False, True),
             progress: Callable[[int, int], None] | None = None, value: str = DEFAULT_VALUE) -> list[CellResult]:
    """Run every cell ``episodes`` times per STL mode; the same seeds are used with and without STL."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    jobs = [EpisodeJob(str(sc), policy, stl, seed + k, simulations, max_steps, rules_path, value)
            for stl in stl_modes for sc in cells for k in range(episodes)]
    # Fail fast on a bad policy, rules file or scenario before starting processes.
    build_setup(cells[0], policy, rules_path, True, simulations=simulations, value=value)
    outcomes: list[EpisodeOutcome] = []
    if workers == 1:
        for job in jobs:
            outcomes.append(run_job(job))
            if progress:
                progress(len(outcomes), len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for out in pool.map(run_job, jobs, chunksize=1):
                outcomes.append(out)
                if progress:
                    progress(len(outcomes), len(jobs))
    return summarise(outcomes, cells, policy, stl_modes)


@dataclass(frozen=True)
class EvaluateOptions:
    """What ``evaluate`` was asked: ``episodes`` per cell and mode, ``cells`` (``parse_cells``), the planner
    (``policy``, ``value``, ``rules``), ``stl`` "both", "on" or "off", ``workers`` processes, ``simulations`` per
    decision, ``max_steps`` per episode, the first ``seed`` (episode k uses seed + k), ``json``."""

    episodes: int = 10
    cells: str | None = None
    policy: str = "heuristic"
    value: str = DEFAULT_VALUE
    rules: str | None = None
    stl: str = "both"
    workers: int = 2
    simulations: int = 500
    max_steps: int = 30
    seed: int = 0
    json: bool = False

    def __post_init__(self) -> None:
        if self.stl not in STL_MODES:
            raise ConfigError(f"--stl must be one of {', '.join(STL_MODES)}, got {self.stl!r}")


#: The STL modes of ``--stl``: which planners (without, with the term) a run compares.
STL_MODES: Final = {"both": (False, True), "on": (True,), "off": (False,)}


def run_evaluate(options: EvaluateOptions) -> int:
    """The ``evaluate`` command: the table per cell and mode, totals, and the ``--json`` object."""
    from tqdm import tqdm

    cells = parse_cells(options.cells)
    modes = STL_MODES[options.stl]
    bar = tqdm(total=len(cells) * len(modes) * options.episodes, desc="episodes", unit="ep", file=sys.stderr,
               disable=None)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    rows = evaluate(cells, options.policy, options.episodes, options.seed, options.workers, options.simulations,
                    options.max_steps, options.rules, modes, progress, value=options.value)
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
    if options.json:
        print_json({"cells": [dataclasses.asdict(r) for r in rows]})
    return EXIT_OK
