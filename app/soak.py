"""The soak: closed-loop flights in a row against one simulator process, in-process episodes in one process, and a
flight during which a second client floods the vehicle, with resident memory, threads and open file descriptors
sampled (``benchmarks/soak.py`` prints the figures; ``tests/test_soak.py`` runs a short version).

- ``soak_flights``: flight k (1..N) is a forced reboot of the vehicle (``Link.reboot(force=True)`` on a link of
  its own: the simulation restarts at the start state at time 0, so every flight starts alike), then an
  ``app.loop.FlightLoop`` over a fresh ``Link`` with a fresh planner of the same seed, as ``fly`` flies (without
  the recorder). Sampled after flights 1, N/2 and N.
- ``soak_episodes``: episode k (1..M) is ``app.evaluate.run_job``, what an evaluate worker runs for every episode
  (build the planner, ``planner.episode.fly_episode`` on ``sim.inprocess.make_aircraft``), with seed ``seed + k``
  in evaluate's random wind. Sampled after episodes 1, M/2 and M.
- ``flood_comparison``: the same flight twice (same seed, calm wind, each after a forced reboot), the second while
  ``python -m mav.flood`` (``mav.flood``: junk, valid-CRC garbage and valid messages for other systems) floods
  the vehicle from its own process and connection at ``rate_hz``.

A ``Sample`` is taken after ``gc.collect()``: VmRSS and Threads from /proc/PID/status and the entries of
/proc/PID/fd, of this process and of the simulator, and the number of objects this process's garbage collector
tracks (a leak of Python objects shows there without the allocator's noise; the soak's own record of each run
counts too, about one object per run). The simulator is read once its descriptor count has settled (it closes a
link's socket at its next poll), for at most SETTLE_S.

Boundary lag (``FlightProbe``): each decision's setpoints are stamped with the vehicle time of the state they were
sent from; the lag is that stamp minus the nominal boundary (decision 0 is sent on the spot, lag 0 by definition,
left out). ``late_boundaries`` counts lags above ``app.loop.LATE_BOUNDARY_S``.
"""

from __future__ import annotations

import gc
import json
import os
import queue
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

from app.evaluate import EpisodeJob, run_job
from app.loop import FlightLoop
from app.setup import DEFAULT_VALUE, PlannerSetup, build_setup
from app.simproc import SimulatorProcess
from core import airfield
from core.errors import LinkError
from core.state import Telemetry
from core.traffic import TrafficState
from mav.link import Link
from planner.flight import (
    EVENT_DEADLINE,
    RESULT_COMMAND_FAILED,
    RESULT_LINK_LOST,
    RESULT_PLANNER_ERROR,
    RESULT_TAKEN_OVER,
    CommandRecord,
    DecisionRecord,
    EventRecord,
)

#: Wall seconds to connect to the vehicle and to hear its heartbeat.
CONNECT_TIMEOUT_S: Final = 10.0
#: Wall seconds the simulator may take to close the sockets of the links that closed.
SETTLE_S: Final = 2.0
#: Wall seconds the flood process may take to start flooding, and to report once told to stop.
FLOOD_START_TIMEOUT_S: Final = 30.0
FLOOD_STOP_TIMEOUT_S: Final = 10.0
#: Flights that ended like this did not fly their decisions: the soak reports them as failures.
FAILED_RESULTS: Final = (RESULT_LINK_LOST, RESULT_PLANNER_ERROR, RESULT_TAKEN_OVER, RESULT_COMMAND_FAILED)


@dataclass(frozen=True)
class SoakConfig:
    """What every soak flight and episode flies: the simulator model and its speed-up (flights), the decisions per
    flight or episode, simulations per decision, the seed, the scenario, the prior and the value function."""

    model: str = "kinematic"
    speedup: float = 50.0
    steps: int = 4
    simulations: int = 50
    seed: int = 0
    scenario: str = str(airfield.DEFAULT_SCENARIO)
    policy: str = "heuristic"
    value: str = DEFAULT_VALUE

    def setup(self) -> PlannerSetup:
        return build_setup(airfield.Scenario.parse(self.scenario), self.policy, None, True,
                           simulations=self.simulations, value=self.value)


# --- process samples ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcessSample:
    """A process's resident memory (kB), threads and open file descriptors."""

    rss_kb: int
    threads: int
    fds: int

    @property
    def rss_mb(self) -> float:
        return self.rss_kb / 1024.0


def sample_process(pid: int | None = None) -> ProcessSample:
    """VmRSS and Threads from /proc/PID/status and the number of entries of /proc/PID/fd (this process when
    ``pid`` is None; the listing's own descriptor counts, the same in every sample). OSError if it is gone."""
    root = Path("/proc") / ("self" if pid is None else str(pid))
    fields: dict[str, str] = {}
    for line in (root / "status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return ProcessSample(int(fields["VmRSS"].split()[0]), int(fields["Threads"]), len(os.listdir(root / "fd")))


def cpu_seconds(pid: int | None = None) -> float:
    """User plus system CPU time a process has used (s), from /proc/PID/stat."""
    stat = (Path("/proc") / ("self" if pid is None else str(pid)) / "stat").read_text()
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": state is field 3, utime 14, stime 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Sample:
    """After flight or episode ``index`` (from 1): this process, its gc-tracked objects, and the simulator."""

    index: int
    ours: ProcessSample
    objects: int
    sim: ProcessSample | None = None


def _settled(pid: int) -> ProcessSample:
    """The simulator's sample once its descriptor count held still for 0.2 s (at most SETTLE_S)."""
    deadline = time.monotonic() + SETTLE_S
    last = sample_process(pid)
    still_since = time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = sample_process(pid)
        if now.fds != last.fds:
            still_since = time.monotonic()
        last = now
        if time.monotonic() - still_since >= 0.2:
            break
    return last


def take_sample(index: int, sim_pid: int | None = None) -> Sample:
    gc.collect()
    sim = _settled(sim_pid) if sim_pid is not None else None
    return Sample(index, sample_process(), len(gc.get_objects()), sim)


def sample_points(n: int) -> tuple[int, ...]:
    """Where a run of ``n`` is sampled: 1, n/2 and n (fewer when they coincide)."""
    return tuple(sorted({1, max(1, n // 2), n}))


@dataclass(frozen=True)
class Growth:
    """From the first sample to the last: resident memory (MB), threads, descriptors and gc-tracked objects of this
    process, and the simulator's (None without one)."""

    rss_mb: float
    threads: int
    fds: int
    objects: int
    sim_rss_mb: float | None
    sim_threads: int | None
    sim_fds: int | None


def growth(samples: Sequence[Sample]) -> Growth:
    a, b = samples[0], samples[-1]
    sa, sb = a.sim, b.sim
    if sa is None or sb is None:
        sim: tuple[float | None, int | None, int | None] = (None, None, None)
    else:
        sim = (sb.rss_mb - sa.rss_mb, sb.threads - sa.threads, sb.fds - sa.fds)
    return Growth(b.ours.rss_mb - a.ours.rss_mb, b.ours.threads - a.ours.threads, b.ours.fds - a.ours.fds,
                  b.objects - a.objects, *sim)


# --- one flight -----------------------------------------------------------------------------------------------


class FlightProbe:
    """A FlightSink that measures a flight: each decision's boundary lag (simulation s) and the slowest ack of its
    setpoint (wall s), the search cuts at a boundary, and the simulation time flown per wall second."""

    def __init__(self, wall_clock: Callable[[], float] = time.monotonic) -> None:
        self._wall = wall_clock
        self._commands: list[CommandRecord] = []
        self.lags_s: list[float] = []
        self.ack_latencies_s: list[float] = []
        self.primitives: list[str] = []
        self.deadline_cuts = 0
        self.states = 0
        self._first: tuple[float, float] | None = None
        self._last: tuple[float, float] | None = None

    def on_state(self, sample: Telemetry) -> None:
        self.states += 1
        point = (sample.sim_time_s, self._wall())
        if self._first is None:
            self._first = point
        self._last = point

    def on_command(self, record: CommandRecord) -> None:
        self._commands.append(record)

    def on_decision(self, record: DecisionRecord) -> None:
        sent = [c for c in self._commands if "primitive" in c.params and "track_s" not in c.params]  # the setpoint
        self._commands.clear()
        self.primitives.append(record.primitive)
        if sent:
            if record.step > 0:
                self.lags_s.append(max(c.sim_time_s for c in sent) - record.sim_time_s)
            latencies = [c.latency_s for c in sent if c.latency_s is not None]
            if latencies:
                self.ack_latencies_s.append(max(latencies))

    def on_traffic(self, sim_time_s: float, aircraft: Sequence[TrafficState]) -> None:
        pass

    def on_event(self, record: EventRecord) -> None:
        if record.kind == EVENT_DEADLINE:
            self.deadline_cuts += 1

    @property
    def sim_s(self) -> float:
        return 0.0 if self._first is None or self._last is None else self._last[0] - self._first[0]

    @property
    def start_sim_s(self) -> float:
        """The vehicle's clock at the flight's first telemetry sample (nan without one)."""
        return float("nan") if self._first is None else self._first[0]

    @property
    def speedup(self) -> float:
        """Simulation seconds per wall second over the flight's telemetry (nan with fewer than two samples)."""
        if self._first is None or self._last is None or self._last[1] <= self._first[1]:
            return float("nan")
        return self.sim_s / (self._last[1] - self._first[1])


@dataclass(frozen=True)
class FlightRecord:
    """One soak flight: its result, decisions, late boundaries, primitives flown, boundary lags (simulation s, one per
    decision after the first), slowest setpoint ack per decision (wall s), searches cut at a boundary, the
    simulation time flown, the vehicle's clock at the first sample (a few seconds after a reboot), the wall time
    of the whole flight (reboot included), the effective speed-up, and the simulator's CPU time over the flight
    per wall second (its share of one core; nan when its pid was not given)."""

    index: int
    result: str
    steps: int
    late_boundaries: int
    primitives: tuple[str, ...]
    lags_s: tuple[float, ...]
    ack_latencies_s: tuple[float, ...]
    deadline_cuts: int
    sim_s: float
    start_sim_s: float
    wall_s: float
    speedup: float
    sim_cpu_share: float = float("nan")
    message: str = ""

    @property
    def outcome(self) -> tuple[str, int]:
        return (self.result, self.steps)

    @property
    def failed(self) -> bool:
        return self.result in FAILED_RESULTS


def reboot_vehicle(url: str) -> None:
    """Reboot the vehicle at ``url`` (forced: it is armed and flying) on a link of its own; LinkError when it
    cannot be reached or does not accept."""
    with Link.open(url, timeout_s=CONNECT_TIMEOUT_S) as link:
        link.wait_heartbeat(timeout_s=CONNECT_TIMEOUT_S)
        result = link.reboot(force=True)
    if not result.ok:
        raise LinkError(f"the vehicle at {url} refused the forced reboot ({result.result})")


def fly_flight(url: str, setup: PlannerSetup, config: SoakConfig, index: int = 1,
               sim_pid: int | None = None) -> FlightRecord:
    """Reboot the vehicle, then fly ``config.steps`` decisions over a fresh link (see the module docstring);
    ``sim_pid``: the simulator's process, whose CPU time is measured."""
    t0 = time.monotonic()
    cpu0 = cpu_seconds(sim_pid) if sim_pid is not None else float("nan")
    reboot_vehicle(url)
    probe = FlightProbe()
    with Link.open(url, timeout_s=CONNECT_TIMEOUT_S) as link:
        link.wait_heartbeat(timeout_s=CONNECT_TIMEOUT_S)
        outcome = FlightLoop(link, setup.planner(config.seed), config.steps, [probe]).run()
    wall_s = time.monotonic() - t0
    cpu_share = (cpu_seconds(sim_pid) - cpu0) / wall_s if sim_pid is not None else float("nan")
    return FlightRecord(index, outcome.result, outcome.steps, outcome.late_boundaries, tuple(probe.primitives),
                        tuple(probe.lags_s), tuple(probe.ack_latencies_s), probe.deadline_cuts, probe.sim_s,
                        probe.start_sim_s, wall_s, probe.speedup, cpu_share, outcome.message)


def start_simulator(config: SoakConfig) -> SimulatorProcess:
    """The simulator the flights fly (not started yet): ``python -m sim`` on 127.0.0.1, an ephemeral port, calm wind,
    seeded; a context manager that stops it by pid."""
    start = airfield.Scenario.parse(config.scenario).start
    return SimulatorProcess(config.model, start, speedup=config.speedup, seed=config.seed, wind="calm")


def keep_up_warnings(sim: SimulatorProcess) -> list[str]:
    """The simulator's warnings that it could not keep up with its speed-up."""
    return [line for line in sim.stderr_tail if "keep up" in line]


# --- the soaks ------------------------------------------------------------------------------------------------


@dataclass
class FlightSoak:
    """``soak_flights``: every flight, the samples and the simulator's pid."""

    config: SoakConfig
    sim_pid: int
    flights: list[FlightRecord] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)

    @property
    def growth(self) -> Growth:
        return growth(self.samples)

    @property
    def outcomes(self) -> dict[str, int]:
        """How many flights ended how ("timeout after 4" -> 50)."""
        out: dict[str, int] = {}
        for f in self.flights:
            key = f"{f.result} after {f.steps}"
            out[key] = out.get(key, 0) + 1
        return out


def soak_flights(sim: SimulatorProcess, config: SoakConfig, flights: int,
                 progress: Callable[[FlightRecord], None] | None = None) -> FlightSoak:
    """``flights`` flights in a row against the running simulator ``sim`` (see the module docstring)."""
    setup = config.setup()
    points = sample_points(flights)
    soak = FlightSoak(config, sim.pid)
    for k in range(1, flights + 1):
        record = fly_flight(sim.url, setup, config, k, sim.pid)
        soak.flights.append(record)
        if progress is not None:
            progress(record)
        if k in points:
            soak.samples.append(take_sample(k, sim.pid))
    return soak


@dataclass(frozen=True)
class EpisodeRecord:
    index: int
    result: str
    steps: int
    wall_s: float


@dataclass
class EpisodeSoak:
    """``soak_episodes``: every episode and the samples."""

    config: SoakConfig
    episodes: list[EpisodeRecord] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)

    @property
    def growth(self) -> Growth:
        return growth(self.samples)


def soak_episodes(config: SoakConfig, episodes: int,
                  progress: Callable[[EpisodeRecord], None] | None = None) -> EpisodeSoak:
    """``episodes`` in-process episodes in this process (see the module docstring)."""
    points = sample_points(episodes)
    soak = EpisodeSoak(config)
    for k in range(1, episodes + 1):
        job = EpisodeJob(config.scenario, config.policy, True, config.seed + k, simulations=config.simulations,
                         max_steps=config.steps, value=config.value, sim=config.model)
        t0 = time.monotonic()
        out = run_job(job)
        record = EpisodeRecord(k, out.result, out.steps, time.monotonic() - t0)
        soak.episodes.append(record)
        if progress is not None:
            progress(record)
        if k in points:
            soak.samples.append(take_sample(k))
    return soak


# --- the flood ------------------------------------------------------------------------------------------------


class FloodProcess:
    """``python -m mav.flood URL --rate R --seed S --seconds MAX`` as a child process: ``start()`` returns once it
    floods; ``stop()`` (SIGTERM, then SIGKILL) returns its figures (``mav.flood.Flooder.stats``). A context
    manager that stops it."""

    def __init__(self, url: str, rate_hz: float, seed: int, max_s: float) -> None:
        self.cmd = [sys.executable, "-m", "mav.flood", url, "--rate", repr(float(rate_hz)), "--seed", str(seed),
                    "--seconds", repr(float(max_s))]
        self.proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr: list[str] = []
        self.stats: dict[str, Any] | None = None

    def start(self) -> FloodProcess:
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        proc = self.proc

        def pump_stdout() -> None:  # each pump closes its pipe once the process has gone
            assert proc.stdout is not None
            with proc.stdout:
                for line in proc.stdout:
                    self._lines.put(line.strip())
            self._lines.put(None)

        def pump_stderr() -> None:
            assert proc.stderr is not None
            with proc.stderr:
                for line in proc.stderr:
                    self._stderr.append(line.rstrip())
                    del self._stderr[:-20]

        threading.Thread(target=pump_stdout, name="flood-stdout", daemon=True).start()
        threading.Thread(target=pump_stderr, name="flood-stderr", daemon=True).start()
        line = self._next_line(FLOOD_START_TIMEOUT_S)
        if line is None or not line.startswith("flooding "):
            self.stop()
            why = self._stderr[-1] if self._stderr else f"it said {line!r}"
            raise LinkError(f"the flood process did not start flooding: {why}")
        return self

    def _next_line(self, timeout_s: float) -> str | None:
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def stop(self) -> dict[str, Any] | None:
        """Stop it and return its figures (None if it printed none)."""
        proc = self.proc
        if proc is None:
            return self.stats
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + FLOOD_STOP_TIMEOUT_S
        while self.stats is None and (remaining := deadline - time.monotonic()) > 0:
            line = self._next_line(remaining)
            if line is None:
                break
            if line.startswith("{"):
                self.stats = json.loads(line)
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=FLOOD_STOP_TIMEOUT_S)
        self.proc = None
        return self.stats

    def __enter__(self) -> FloodProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass(frozen=True)
class FloodComparison:
    """The same flight without and with the flood, and the flood's figures."""

    quiet: FlightRecord
    flooded: FlightRecord
    flood: Mapping[str, Any]

    @property
    def same_outcome(self) -> bool:
        """Same result, decisions and late boundaries."""
        q, f = self.quiet, self.flooded
        return (q.outcome, q.late_boundaries) == (f.outcome, f.late_boundaries)

    @property
    def same_primitives(self) -> bool:
        """Same primitives flown: likely, not guaranteed even without a flood, since decision 0 is planned from
        wherever the vehicle is when the flight's link has set GUIDED, some wall milliseconds after the reboot."""
        return self.quiet.primitives == self.flooded.primitives


def flood_comparison(sim: SimulatorProcess, config: SoakConfig, rate_hz: float = 1000.0,
                     flood_seed: int = 0) -> FloodComparison:
    """Fly ``config`` once quietly, then once while the flood process floods the vehicle at ``rate_hz``."""
    setup = config.setup()
    quiet = fly_flight(sim.url, setup, config, 1, sim.pid)
    max_s = 2 * config.steps * 20.0 / config.speedup + 60.0  # the flood ends even if nobody stops it
    with FloodProcess(sim.url, rate_hz, flood_seed, max_s) as flood:
        flooded = fly_flight(sim.url, setup, config, 2, sim.pid)
        stats = flood.stop()
    if stats is None:
        raise LinkError("the flood process reported no figures")
    return FloodComparison(quiet, flooded, stats)


# --- summaries ------------------------------------------------------------------------------------------------


def summary(values: Sequence[float]) -> dict[str, float | None]:
    """max and median (None when empty)."""
    vals = list(values)
    return {"max": max(vals) if vals else None, "median": statistics.median(vals) if vals else None}


def to_json(obj: Any) -> Any:
    """Dataclasses (and their properties worth keeping) as JSON-ready values."""
    if isinstance(obj, FlightSoak | EpisodeSoak):
        out: dict[str, Any] = {"config": asdict(obj.config), "samples": [asdict(s) for s in obj.samples],
               "growth": asdict(obj.growth) if obj.samples else None}
        if isinstance(obj, FlightSoak):
            out["sim_pid"] = obj.sim_pid
            out["outcomes"] = obj.outcomes
            out["flights"] = [asdict(f) for f in obj.flights]
        else:
            out["episodes"] = [asdict(e) for e in obj.episodes]
        return out
    if isinstance(obj, FloodComparison):
        return {"quiet": asdict(obj.quiet), "flooded": asdict(obj.flooded), "flood": dict(obj.flood),
                "same_outcome": obj.same_outcome, "same_primitives": obj.same_primitives}
    raise TypeError(f"cannot make JSON of {type(obj).__name__}")
