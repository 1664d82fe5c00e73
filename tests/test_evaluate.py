"""evaluate's runner: the process pool gives the serial outcomes, and a failed episode ends the run with the
episode named (the project's own errors as they are, anything else as a WorkerError, exit 4)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from app.cli import main
from app.evaluate import EpisodeJob, EpisodeOutcome, EvaluateOptions, run_jobs, wilson_interval
from app.output import EXIT_SIMULATION, exit_code_for
from app.report import command_of, quality_rows, read_results, write_report
from core.errors import ConfigError, DataError, WorkerError


def _job(scenario: str, seed: int, **kw: object) -> EpisodeJob:
    options: dict[str, object] = {"simulations": 16, "max_steps": 3} | kw
    return EpisodeJob(scenario, "heuristic", True, seed, **options)  # type: ignore[arg-type]


def test_the_pool_gives_the_serial_outcomes_in_order() -> None:
    jobs = [_job("R08->N", 0), _job("W->R26", 1), _job("R26->S", 2, wind="12@300G20")]
    serial = run_jobs(jobs, workers=1)
    pooled = run_jobs(jobs, workers=2)
    assert [o.job for o in pooled] == jobs
    assert pooled == serial
    assert len({o.wind for o in serial}) == 3  # three different winds flown


def test_a_project_error_in_a_worker_is_raised_as_it_is() -> None:
    jobs = [_job("R08->N", 0, simulations=0)] + [_job("W->R26", k) for k in range(4)]
    with pytest.raises(ConfigError, match="simulations must be a positive integer"):
        run_jobs(jobs, workers=2)


def test_any_other_error_in_a_worker_names_the_episode_and_exits_4() -> None:
    jobs = [_job("W->R26", 0), _job("R08->N", -1)] + [_job("W->R26", k) for k in range(4)]
    with pytest.raises(WorkerError, match=r"episode 2 of 6 \(EpisodeJob\(scenario='R08->N'.*seed=-1") as info:
        run_jobs(jobs, workers=2)
    assert exit_code_for(info.value) == EXIT_SIMULATION


def test_the_wilson_interval_holds_the_rate_even_at_zero_and_one() -> None:
    for n in range(1, 400):
        for k in (0, n // 3, n):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)


def _outcome(scenario: str, stl: bool, seed: int, result: str, rho: float) -> EpisodeOutcome:
    job = EpisodeJob(scenario, "bc", stl, seed, simulations=16, max_steps=3)
    quality = {"full_turns": 0, "turn_reversals": 1, "straight_final_m": 0.0, "time_to_goal_s": None,
               "path_length_m": 5000.0}
    return EpisodeOutcome(job, result, rho, {"landing": rho}, rho > 0, 3, "calm", quality,
                          [[0.0, 0.0], [100.0, 50.0]])


def test_the_pattern_shares_count_satisfied_landings_with_a_long_final_and_no_360_in_the_pattern() -> None:
    def landed(seed: int, final_m: float, full: int, in_pattern: int | None, satisfied: bool = True) -> EpisodeOutcome:
        quality = {"full_turns": full, "turn_reversals": 0, "straight_final_m": final_m, "time_to_goal_s": 300.0,
                   "path_length_m": 12000.0}
        if in_pattern is not None:  # results written before pattern_full_turns: the circles anywhere count
            quality["pattern_full_turns"] = in_pattern
        job = EpisodeJob("W->R26", "bc", True, seed)
        return EpisodeOutcome(job, "goal", 10.0 if satisfied else -5.0, {"landing": 10.0}, satisfied, 15, "calm",
                              quality, [[0.0, 0.0]])

    outcomes = [landed(0, 1500.0, 0, 0), landed(1, 1500.0, 1, 0), landed(2, 900.0, 0, 0), landed(3, 1500.0, 1, 1),
                landed(4, 1500.0, 1, None), landed(5, 1500.0, 0, 0, satisfied=False)]
    (row,) = quality_rows(outcomes)
    # satisfied: seeds 0-4; long final and no 360 in the pattern: 0, 1; none anywhere: 0
    assert (row["pattern_share"], row["strict_share"]) == ("2/5 (0.40)", "1/5 (0.20)")


def test_a_report_is_rebuilt_from_its_results_alone(tmp_path: Path) -> None:
    options = EvaluateOptions(episodes=2, cells="W->R26", policies="bc", simulations=16, max_steps=3,
                              report=str(tmp_path))
    outcomes = [_outcome("W->R26", stl, seed, result, rho)
                for stl in (False, True) for seed, result, rho in ((0, "goal", 12.5), (1, "timeout", -math.inf))]
    write_report(tmp_path, options, outcomes, 61.0, command="python -m app evaluate --episodes 2")
    first = (tmp_path / "report.md").read_text()
    (tmp_path / "report.md").unlink()
    (tmp_path / "totals.png").unlink()
    options2, outcomes2, wall_s, command = read_results(tmp_path)
    assert (options2, wall_s, command) == (options, 61.0, "python -m app evaluate --episodes 2")
    assert [o.robustness for o in outcomes2] == [12.5, -math.inf, 12.5, -math.inf]
    assert outcomes2 == outcomes
    assert main(["evaluate", "--rebuild", str(tmp_path)]) == 0
    assert (tmp_path / "report.md").read_text() == first and (tmp_path / "totals.png").exists()
    (tmp_path / "results.json").write_text('{"options": {"episodes": 1}, "outcomes": "x"}')
    with pytest.raises(DataError, match="not the results of an evaluate run"):
        read_results(tmp_path)
    assert command_of(options) == ("python -m app evaluate --episodes 2 --cells 'W->R26' --policy bc "
                                   f"--simulations 16 --max-steps 3 --report {tmp_path}")


def test_a_wind_axis_picks_the_headwind_runway_for_every_episode_of_a_runway_in_use_cell() -> None:
    from core import airfield
    from core.wind import WindSpec, components_kt

    options = EvaluateOptions(episodes=2, cells="SW->R,R->N,W->R26", wind="compass:10", policies="heuristic",
                              stl="on")
    jobs = options.jobs()
    assert len(jobs) == 3 * 8 * 2
    assert {j.wind for j in jobs} == {f"10@{d}" for d in range(0, 360, 45)}
    for job in jobs:
        sc = airfield.Scenario.parse(job.scenario)
        spec = WindSpec.parse(job.wind)
        runway = sc.goal if job.cell == "SW->R" else sc.start if job.cell == "R->N" else None
        if runway is None:
            assert job.scenario == "W->R26"  # a named runway stays itself whatever the wind
            continue
        other = "R26" if runway == "R08" else "R08"
        mine, theirs = (components_kt(10.0, spec.from_deg, r)[0] for r in (runway, other))
        assert mine >= theirs or abs(mine - theirs) < 1.0, (job, mine, theirs)
    # the table's rows are a scenario in one wind
    outcomes = [EpisodeOutcome(j, "goal", 1.0, {"landing": 1.0}, True, 3, j.wind, {}, []) for j in jobs]
    from app.evaluate import summarise

    labels = {r.scenario for r in summarise(outcomes)}
    assert "SW->R08 10@90" in labels and "SW->R26 10@270" in labels and "total" in labels


@pytest.mark.parametrize(("cells", "wind", "message"), [
    ("SW->X", "calm", "unknown goal"),
    ("SW-R", "calm", "START->GOAL"),
    ("SW->R", "compass:abc", "--wind must be"),
    ("SW->R", ",", "names no wind"),
])
def test_bad_cells_and_wind_axes_are_refused_before_any_work(cells: str, wind: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        EvaluateOptions(cells=cells, wind=wind)


def test_turns_reach_every_episode_and_the_planner_and_a_bad_choice_is_refused() -> None:
    from app.evaluate import run_job
    from app.setup import build_setup
    from core import airfield

    assert {j.turns for j in EvaluateOptions(cells="W->R26", episodes=2).jobs()} == {"runway"}
    assert {j.turns for j in EvaluateOptions(cells="W->R26", episodes=2, turns="relative").jobs()} == {"relative"}
    landing = build_setup(airfield.Scenario("W", "R26"), "heuristic").library
    assert landing.lattice_rad == pytest.approx(math.radians(45.0)) and landing.final is not None
    assert build_setup(airfield.Scenario("R26", "N"), "heuristic").library.final is None  # nothing to intercept
    assert build_setup(airfield.Scenario("W", "R26"), "heuristic", turns="relative").library.lattice_rad == 0.0
    with pytest.raises(ConfigError, match="--turns"):
        EvaluateOptions(turns="absolute")
    with pytest.raises(ConfigError, match="turns"):
        build_setup(airfield.Scenario("W", "R26"), "heuristic", turns="absolute")
    # the two kinds of turns fly different episodes from the same seed
    base = EpisodeJob("W->R26", "heuristic", True, 3, simulations=16, max_steps=4, wind="calm")
    a, b = run_job(base), run_job(dataclasses.replace(base, turns="relative"))
    assert a.path != b.path


def test_traffic_reaches_the_episode_and_the_separation_rule_is_kept_only_when_asked() -> None:
    from app.evaluate import run_job, summarise

    on = run_job(_job("W->R26", 3, traffic=2))
    off = run_job(_job("W->R26", 3, traffic=2, separation=False))
    alone = run_job(_job("W->R26", 3))
    assert set(on.robustness_by_rule) == {"landing", "separation"}
    assert set(off.robustness_by_rule) == set(alone.robustness_by_rule) == {"landing"}
    assert on.quality["traffic"] == off.quality["traffic"] == 2 and "traffic" not in alone.quality
    # without the rule the planner ignores the traffic: it flies exactly the flight without any
    assert off.path == alone.path and off.robustness_by_rule == alone.robustness_by_rule
    assert run_job(_job("W->R26", 3, traffic=2)) == on  # the same seed flies the same traffic
    rows = {r.planner: r for r in summarise([on, off, alone]) if r.scenario == "total"}
    assert set(rows) == {"heuristic+MCTS+STL+sep", "heuristic+MCTS+STL"}
    assert rows["heuristic+MCTS+STL+sep"].loss_of_separation_rate == float(on.quality["loss_of_separation_s"] > 0)
    assert rows["heuristic+MCTS+STL"].episodes == 2  # the episode alone counts, its traffic share only off's
    assert rows["heuristic+MCTS+STL"].loss_of_separation_rate == float(off.quality["loss_of_separation_s"] > 0)


def test_the_traffic_axis_and_the_separation_modes_make_the_jobs() -> None:
    jobs = EvaluateOptions(cells="W->R26", policies="heuristic", stl="on", traffic="0,2", episodes=2).jobs()
    # traffic 0 once; traffic 2 with and without the separation rule
    assert sorted((j.traffic, j.separation) for j in jobs) == [(0, True)] * 2 + [(2, False)] * 2 + [(2, True)] * 2
    assert all(not j.separation for j in EvaluateOptions(cells="W->R26", traffic="1", separation="off").jobs())
    for bad in ("9", "one", "1,,2", "\u00b2", "1" * 5000):
        with pytest.raises(ConfigError, match="--traffic"):
            EvaluateOptions(traffic=bad)
    with pytest.raises(ConfigError, match="--separation"):
        EvaluateOptions(separation="maybe")


def test_a_report_with_traffic_has_its_separation_table(tmp_path: Path) -> None:
    from app.evaluate import run_job

    options = EvaluateOptions(cells="W->R26", policies="heuristic", stl="on", traffic="1", episodes=1,
                              simulations=16, max_steps=3)
    outcomes = [run_job(j) for j in options.jobs()]
    report = write_report(tmp_path, options, outcomes, 1.0).read_text()
    section = report.split("## Other traffic")[1].split("## Flown paths")[0]
    assert "| heuristic+MCTS+STL+sep | 1 |" in section and "| heuristic+MCTS+STL | 1 |" in section
    rebuilt_options, rebuilt, _, _ = read_results(tmp_path)
    assert rebuilt_options.traffic == "1" and [o.job for o in rebuilt] == [o.job for o in outcomes]
