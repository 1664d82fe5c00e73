"""A short soak (app/soak.py; the long one is ``python benchmarks/soak.py``): flights in a row against one simulator
process, in-process episodes in one process, and a flight flooded by a second client.

Bounds. Threads and open descriptors must be exactly the same at the last sample as at the first, in this process
and in the simulator. Memory is judged from the middle sample to the last, because the first run warms caches and
the allocator up (the resident size of an evaluate-like process grows by about 11 MB between its first and second
episode and then stays within 0.5 MB over 80 episodes; over 50 flights it moved by less than 0.5 MB): resident
memory may move by at most RSS_NOISE_MB (16 MB, some 30 times the drift measured, for a busy machine whose
allocator keeps what it got), and the objects the garbage collector tracks by at most 50 + 10 per run, where a
Link kept referenced after its flight is about 55 objects and a whole flight about 80: that is the bound that
catches a leak of one flight's objects per flight. Nothing here is timed.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from app.loop import LATE_BOUNDARY_S
from app.simproc import SimulatorProcess
from app.soak import (
    FlightProbe,
    Sample,
    SoakConfig,
    flood_comparison,
    growth,
    keep_up_warnings,
    sample_points,
    sample_process,
    soak_episodes,
    soak_flights,
    start_simulator,
)
from planner.flight import CommandRecord, EventRecord
from planner.primitives import DURATION_S

RSS_NOISE_MB = 16.0
OBJECTS_SLACK = 50
OBJECTS_PER_RUN = 10
#: Speed-up of the test's simulator: 20 leaves the loop 25 ms of wall time before a boundary counts as late (0.5 s
#: of simulation time), which a busy machine does not eat up by chance.
SPEEDUP = 20.0
FLIGHTS = 5
EPISODES = 20
#: Decisions per flight: 3 primitives of 20 s, 3 s of wall time at SPEEDUP; the flooded flight as long.
STEPS = 3


def _check_no_growth(samples: list[Sample], runs: int) -> None:
    first, mid, last = samples[0], samples[len(samples) // 2], samples[-1]
    assert (first.ours.threads, first.ours.fds) == (last.ours.threads, last.ours.fds), samples
    assert last.ours.rss_mb - mid.ours.rss_mb <= RSS_NOISE_MB, samples
    assert last.objects - mid.objects <= OBJECTS_SLACK + OBJECTS_PER_RUN * (runs - mid.index), samples
    if first.sim is not None and mid.sim is not None and last.sim is not None:
        assert (first.sim.threads, first.sim.fds) == (last.sim.threads, last.sim.fds), samples
        assert last.sim.rss_mb - mid.sim.rss_mb <= RSS_NOISE_MB, samples


@pytest.fixture(scope="module")
def soak_sim() -> Iterator[SimulatorProcess]:
    """One simulator process for the module's flights (each flight reboots it)."""
    with start_simulator(SoakConfig(speedup=SPEEDUP)) as sim:
        yield sim


# --- pieces, without processes ---------------------------------------------------------------------------------


def test_sample_points_and_growth() -> None:
    assert sample_points(50) == (1, 25, 50) and sample_points(5) == (1, 2, 5) and sample_points(1) == (1,)
    here = sample_process()
    assert here.rss_kb > 0 and here.threads >= 1 and here.fds >= 3
    a = Sample(1, here, 100, here)
    b = Sample(2, type(here)(here.rss_kb + 2048, here.threads + 1, here.fds), 130, None)
    g = growth([a, b])
    assert (g.rss_mb, g.threads, g.fds, g.objects, g.sim_fds) == (2.0, 1, 0, 30, None)


def test_flight_probe_measures_lag_from_the_nominal_boundary() -> None:
    class _Decision:
        def __init__(self, step: int, t: float) -> None:
            self.step, self.sim_time_s, self.primitive = step, t, f"p{step}"

    probe = FlightProbe()
    sp = {"primitive": 3}
    for step, boundary, sent in ((0, 10.0, 10.0), (1, 30.0, 30.2), (2, 50.0, 50.0)):
        for _ in range(3):
            probe.on_command(CommandRecord(sent, 0.0, "MAV_CMD_GUIDED_CHANGE_SPEED", sp, "ACCEPTED", 0.004))
        probe.on_decision(_Decision(step, boundary))  # type: ignore[arg-type]
    probe.on_command(CommandRecord(60.0, 0.0, "MAV_CMD_GUIDED_CHANGE_SPEED", {"hold": True}, "ACCEPTED", 0.1))
    probe.on_event(EventRecord(45.0, "deadline", "cut"))
    assert probe.lags_s == pytest.approx([0.2, 0.0])  # decision 0's lag is 0 by definition: left out
    assert probe.ack_latencies_s == pytest.approx([0.004] * 3)
    assert probe.primitives == ["p0", "p1", "p2"] and probe.deadline_cuts == 1


# --- the soak --------------------------------------------------------------------------------------------------


def test_in_process_episodes_do_not_grow() -> None:
    soak = soak_episodes(SoakConfig(steps=4), EPISODES)
    assert [s.index for s in soak.samples] == [1, EPISODES // 2, EPISODES]
    assert len(soak.episodes) == EPISODES and all(e.steps >= 1 for e in soak.episodes)
    _check_no_growth(soak.samples, EPISODES)


@pytest.mark.slow
def test_flights_in_a_row_against_one_simulator_do_not_grow(soak_sim: SimulatorProcess) -> None:
    config = SoakConfig(speedup=SPEEDUP, steps=STEPS)
    soak = soak_flights(soak_sim, config, FLIGHTS)
    assert [s.index for s in soak.samples] == [1, 2, FLIGHTS]
    assert all(s.sim is not None for s in soak.samples)
    # Every flight was put back at the start by the forced reboot and flew all its decisions.
    assert [(f.result, f.steps) for f in soak.flights] == [("timeout", STEPS)] * FLIGHTS, soak.flights
    assert all(len(f.lags_s) == STEPS - 1 for f in soak.flights)
    # Each began on a clock that started again at 0: without the reboot flight k would begin after k - 1 flights.
    assert all(0.0 <= f.start_sim_s < STEPS * DURATION_S for f in soak.flights), [f.start_sim_s for f in soak.flights]
    _check_no_growth(soak.samples, FLIGHTS)
    assert not keep_up_warnings(soak_sim)


@pytest.mark.slow
def test_a_flood_during_a_flight_changes_neither_outcome_nor_late_boundaries(soak_sim: SimulatorProcess) -> None:
    """About 3 s of wall time at 1000 messages per second of junk, valid-CRC garbage and valid commands for other
    systems from a second TCP client (its own process), during the same flight as a quiet one."""
    cmp = flood_comparison(soak_sim, SoakConfig(speedup=SPEEDUP, steps=STEPS), rate_hz=1000.0)
    quiet, flooded, fl = cmp.quiet, cmp.flooded, cmp.flood
    assert (flooded.result, flooded.steps) == (quiet.result, quiet.steps) == ("timeout", STEPS)
    assert flooded.late_boundaries == quiet.late_boundaries == 0
    assert max(flooded.lags_s) <= LATE_BOUNDARY_S
    assert fl["error"] is None and fl["answers"] == {}, fl
    assert fl["sent"] > 0 and all(fl["sent_by_kind"].get(k, 0) > 0 for k in ("junk", "garbage", "foreign")), fl
    # the flood ran through the whole flight (it began before the reboot; its report rounds to the millisecond)
    assert fl["seconds"] >= flooded.wall_s - 1e-3
    assert cmp.same_outcome
