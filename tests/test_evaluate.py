"""evaluate's runner: the process pool gives the serial outcomes, and a failed episode ends the run with the
episode named (the project's own errors as they are, anything else as a WorkerError, exit 4)."""

from __future__ import annotations

import pytest

from app.evaluate import EpisodeJob, run_jobs
from app.output import EXIT_SIMULATION, exit_code_for
from core.errors import ConfigError, WorkerError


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
