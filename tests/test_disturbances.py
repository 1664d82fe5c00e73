"""The stochastic domain on the simulator side: the kinematic autopilot's seeded tracking error, its separation from
the gusts, the in-process aircraft (both models) and ``python -m sim --wind``.

JSBSim's turbulence itself (intensity, repeatability, safety) is tested in ``tests/test_jsbsim.py``.
"""

from __future__ import annotations

import math
import os
import selectors
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from core import airfield
from core.airfield import PATTERN_ALTITUDE_M_MSL, bearing_deg_to_course, course_to_bearing_deg
from core.angles import wrap_pi
from core.errors import ConfigError, SimulationError
from core.state import AircraftState, Setpoint
from core.units import KT_TO_M_S
from core.wind import CALM, Wind, WindSpec
from planner.episode import fly_tracked
from planner.primitives import DURATION_S, paper_library
from sim.backend import AircraftBackend
from sim.inprocess import InProcessAircraft, make_aircraft
from sim.jsbsim_backend import JSBSimBackend
from sim.kinematic_backend import DEFAULT_TRACKING_ERROR, KinematicBackend, TrackingError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
V70 = 70.0 * KT_TO_M_S
V90 = 90.0 * KT_TO_M_S
WIND = (4.0, -3.0)


def level_start(v: float = V70, course: float = 0.4) -> AircraftState:
    return AircraftState(0.0, -1500.0, 800.0, PATTERN_ALTITUDE_M_MSL, course, course, v, v, 0.0)


def hold(s: AircraftState) -> Setpoint:
    return Setpoint(s.airspeed_m_s, s.alt_m_msl, 2.54, float(course_to_bearing_deg(s.heading_rad)))


def fly_states(backend: KinematicBackend, setpoints: list[Setpoint], seconds: int) -> list[AircraftState]:
    """Reset at a level start, then command each setpoint for ``seconds`` s; every 1 s state."""
    init = level_start()
    out = [backend.reset(init, hold(init))]
    for sp in setpoints:
        backend.command(sp)
        out += [backend.step(1.0) for _ in range(seconds)]
    return out


def some_setpoints(n: int, seed: int = 0) -> list[Setpoint]:
    """``n`` setpoints around the level start, each reachable from the last within 25 s."""
    rng = np.random.default_rng(seed)
    bearing = float(course_to_bearing_deg(0.4))
    out = []
    for _ in range(n):
        bearing = (bearing + float(rng.uniform(-30.0, 30.0))) % 360.0
        out.append(Setpoint(float(rng.uniform(36.0, 46.0)), PATTERN_ALTITUDE_M_MSL + float(rng.uniform(-20.0, 20.0)),
                            2.54, bearing))
    return out


# --- the tracking error ----------------------------------------------------------------------------------------


def test_tracking_error_is_validated() -> None:
    for bad in ((-1.0, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, math.inf)):
        with pytest.raises(ValueError):
            TrackingError(*bad)
    with pytest.raises(ValueError):
        KinematicBackend(tracking=(3.0, 3.0, 0.5))  # type: ignore[arg-type]


def test_tracking_error_biases_the_flown_targets_by_its_standard_deviations() -> None:
    """Over many commands, what the autopilot flies differs from the command by the tracking error: zero mean,
    the configured spread (each command flown 25 s, long enough to capture its target). The product's default
    (``make_aircraft`` flies it) is what a real autopilot holds: a few degrees of heading, a few metres of
    altitude, about a knot of airspeed, drifting over about 20 s."""
    tracking = DEFAULT_TRACKING_ERROR
    backend = KinematicBackend(tracking=tracking, seed=42)
    init = level_start()
    backend.reset(init, hold(init))
    errors = []
    for sp in some_setpoints(160):
        backend.command(sp)
        s = backend.step(25.0)
        assert backend.setpoint == sp  # what was commanded, not what is flown
        errors.append((
            math.degrees(wrap_pi(s.heading_rad - float(bearing_deg_to_course(sp.heading_deg)))),
            s.alt_m_msl - sp.alt_m_msl,
            s.airspeed_m_s - sp.airspeed_m_s,
        ))
    e = np.array(errors)
    std = np.array([tracking.heading_deg, tracking.altitude_m, tracking.airspeed_m_s])
    # Errors 25 s apart are correlated by exp(-25 / 20) = 0.29, which leaves about n (1 - r) / (1 + r) = 88 of
    # the 160 samples independent: spread within 25 % (about 3 standard errors of 1 / sqrt(2 x 88)), mean within
    # 4 / sqrt(88) standard deviations.
    r = math.exp(-25.0 / tracking.correlation_s)
    n_eff = len(e) * (1.0 - r) / (1.0 + r)
    assert np.all(np.abs(e.std(axis=0) / std - 1.0) < 0.25), e.std(axis=0)
    assert np.all(np.abs(e.mean(axis=0)) < 4.0 * std / math.sqrt(n_eff)), e.mean(axis=0)
    rms = np.sqrt(np.mean(e**2, axis=0))
    # Autopilot-sized, and on: 0.5-5 deg of heading, 0.5-10 m of altitude, 0.1-1 m/s (up to 2 kt) of airspeed.
    assert 0.5 < rms[0] < 5.0 and 0.5 < rms[1] < 10.0 and 0.1 < rms[2] < 1.0, rms
    # It drifts: the heading errors of consecutive commands are correlated about as exp(-25 / 20) says (a sample
    # correlation of 160 pairs: within about 3 of its standard errors, 0.08)
    lag1 = float(np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1])
    assert abs(lag1 - r) < 0.25, lag1


def test_renewing_the_same_targets_changes_nothing_the_tracking_error_is_in_time_not_per_command() -> None:
    # A tracked primitive renews its targets every 2 s: the error the autopilot flies must not depend on how often
    # commands come (a fresh error per command would make a tracked flight noisier than an untracked one).
    init = level_start()
    sp = some_setpoints(1)[0]

    def fly(renew_every: int | None) -> list[AircraftState]:
        backend = KinematicBackend(wind_m_s=WIND, gust_std_m_s=1.0, tracking=DEFAULT_TRACKING_ERROR, seed=11)
        backend.reset(init, sp)
        out = []
        for k in range(60):
            if renew_every is not None and k % renew_every == 0:
                backend.command(sp)
            out.append(backend.step(1.0))
        return out

    once = fly(None)
    assert fly(2) == once and fly(1) == once
    with pytest.raises(ValueError, match="correlation_s"):
        TrackingError(3.0, 3.0, 0.5, correlation_s=0.0)


def test_tracking_error_off_is_today_s_exact_behaviour() -> None:
    setpoints = some_setpoints(6)
    today = fly_states(KinematicBackend(wind_m_s=WIND), setpoints, 20)
    assert fly_states(KinematicBackend(wind_m_s=WIND, seed=9), setpoints, 20) == today
    assert fly_states(KinematicBackend(wind_m_s=WIND, tracking=None, seed=9), setpoints, 20) == today
    # A zero tracking error draws, but adds nothing.
    assert fly_states(KinematicBackend(wind_m_s=WIND, tracking=TrackingError(0.0, 0.0, 0.0), seed=9),
                      setpoints, 20) == today
    # Without tracking error and gusts the autopilot holds every target exactly.
    end = today[-1]
    assert end.alt_m_msl == pytest.approx(setpoints[-1].alt_m_msl, abs=0.01)
    assert end.airspeed_m_s == pytest.approx(setpoints[-1].airspeed_m_s, abs=1e-9)


def test_tracking_error_repeats_for_a_seed_and_on_reset() -> None:
    setpoints = some_setpoints(5)

    def make(seed: int) -> KinematicBackend:
        return KinematicBackend(wind_m_s=WIND, gust_std_m_s=1.0, tracking=DEFAULT_TRACKING_ERROR, seed=seed)

    first = fly_states(make(3), setpoints, 20)
    assert fly_states(make(3), setpoints, 20) == first
    backend = make(3)
    fly_states(backend, setpoints, 20)
    assert fly_states(backend, setpoints, 20) == first  # reset restarts both sequences
    other = fly_states(make(4), setpoints, 20)
    assert max(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for a, b in zip(first, other, strict=True)) > 1.0


def test_gusts_and_tracking_error_draw_from_separate_generators() -> None:
    """The kinematic autopilot never sees the wind, so the gusts only displace the aircraft: the displacement they
    cause is the same with or without the tracking error, and the tracking error's headings, altitudes and
    airspeeds are the same with or without the gusts; both only if neither changes the other's draws."""
    setpoints = some_setpoints(5)

    def fly(gust: float, tracking: TrackingError | None) -> np.ndarray:
        states = fly_states(KinematicBackend(gust_std_m_s=gust, tracking=tracking, seed=5), setpoints, 20)
        return np.array([(s.x_m, s.y_m, s.alt_m_msl, s.heading_rad, s.airspeed_m_s) for s in states])

    still, gusty = fly(0.0, None), fly(2.0, None)
    biased, both = fly(0.0, DEFAULT_TRACKING_ERROR), fly(2.0, DEFAULT_TRACKING_ERROR)
    gust_drift = gusty[:, :2] - still[:, :2]
    assert np.abs(gust_drift).max() > 5.0  # the gusts did something
    np.testing.assert_allclose(both[:, :2] - biased[:, :2], gust_drift, atol=1e-6)
    np.testing.assert_array_equal(both[:, 2:], biased[:, 2:])
    assert np.abs(biased[:, 2:] - still[:, 2:]).max() > 0.1  # and so did the tracking error


# --- the in-process aircraft ----------------------------------------------------------------------------------


class RecordingBackend:
    """Wraps a backend and keeps every ``step`` it was asked for, the state it returned and every command (the
    time it was given at, the setpoint)."""

    def __init__(self, inner: AircraftBackend) -> None:
        self.inner = inner
        self.steps: list[float] = []
        self.states: list[AircraftState] = []
        self.commands: list[tuple[float, Setpoint]] = []

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        self.reset_setpoint = setpoint
        return self.inner.reset(initial, setpoint)

    def command(self, setpoint: Setpoint) -> None:
        self.commands.append((self.inner.state.time_s, setpoint))
        self.inner.command(setpoint)

    def step(self, dt: float) -> AircraftState:
        self.steps.append(dt)
        self.states.append(self.inner.step(dt))
        return self.states[-1]

    @property
    def state(self) -> AircraftState:
        return self.inner.state


@pytest.mark.parametrize("model", ["kinematic", "jsbsim"])
def test_fly_returns_one_sample_per_whole_second(model: str) -> None:
    lib = paper_library()
    wind = Wind(6.0 * KT_TO_M_S, 250.0, 0.6)
    recorder = RecordingBackend(make_aircraft(model, wind, seed=1).backend)
    aircraft = InProcessAircraft(recorder)
    start = AircraftState.from_vector(airfield.start_state("SW"))
    s0 = aircraft.reset(start)
    assert s0.time_s == 0.0 and aircraft.state == s0
    assert recorder.reset_setpoint.heading_deg == pytest.approx(start.heading_deg)
    for _ in range(2):
        t0 = aircraft.state.time_s
        out = aircraft.fly(lib.setpoint(lib.index("90kt/0fpm/L45"), aircraft.state), DURATION_S)
        assert out.shape == (DURATION_S, 6) and np.all(np.isfinite(out))
        flown = recorder.states[-DURATION_S:]
        times = np.array([s.time_s for s in flown]) - t0
        np.testing.assert_allclose(times, np.arange(1, DURATION_S + 1), atol=1e-9)
        np.testing.assert_array_equal(out, np.array([s.vector() for s in flown]))  # course over ground as chi
        assert recorder.steps[-DURATION_S:] == [1.0] * DURATION_S
    assert aircraft.state.time_s == pytest.approx(2 * DURATION_S, abs=1e-9)
    # In wind the course over ground (what fly returns) is not the nose heading.
    assert abs(wrap_pi(float(out[-1, 3]) - aircraft.state.heading_rad)) > math.radians(0.5)


def test_fly_rejects_bad_durations_and_an_unreset_aircraft() -> None:
    aircraft = InProcessAircraft(KinematicBackend())
    sp = hold(level_start())
    with pytest.raises(SimulationError):
        aircraft.fly(sp, 20)
    aircraft.reset(level_start())
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError):
            aircraft.fly(sp, bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        InProcessAircraft(object())  # type: ignore[arg-type]


def test_a_calm_kinematic_primitive_ends_where_the_planner_predicts() -> None:
    lib = paper_library()
    start = AircraftState.from_vector(airfield.start_state("SW"))  # 90 kt, level
    for name, exact_tol_m in (("90kt/0fpm/S0", 0.01), ("90kt/0fpm/L45", 15.0), ("90kt/+500fpm/R45", 15.0)):
        a = lib.index(name)
        predicted = lib.rollout_one(start.vector(), a)
        exact = InProcessAircraft(KinematicBackend())
        exact.reset(start)
        flown = exact.fly(lib.setpoint(a, start), DURATION_S)
        # Without disturbances the only difference is the roll-rate limit easing into the turn.
        assert math.hypot(*(flown[-1, :2] - predicted[-1, :2])) < exact_tol_m, name
        assert abs(flown[-1, 2] - predicted[-1, 2]) < 5.0  # the altitude capture eases off the last metres
        # The product's calm kinematic aircraft flies the same within its autopilot's tracking error (3 deg of
        # heading over ~900 m is ~50 m; 4 sigma ~200 m).
        ends = []
        for seed in range(12):
            aircraft = make_aircraft("kinematic", CALM, seed)
            aircraft.reset(start)
            ends.append(aircraft.fly(lib.setpoint(a, start), DURATION_S)[-1])
        misses = np.hypot(*(np.array(ends)[:, :2] - predicted[-1, :2]).T)
        assert misses.max() < 200.0 and np.median(misses) < 100.0, (name, misses)
        assert misses.max() > 1.0  # the tracking error is on


@pytest.mark.parametrize("model", ["kinematic", "jsbsim"])
def test_tracking_keeps_an_in_process_primitive_on_its_predicted_path_in_a_crosswind(model: str) -> None:
    """The planner predicts in calm air from the course over ground; in 10 kt across the track a turning primitive
    flown from its setpoint alone ends 60-125 m from that prediction. Renewing the heading and altitude toward the
    predicted path every 2 s, as the MAVLink loop does, at 2, 4, ..., 18 s, ends it at most 60% as far."""
    lib = paper_library()
    wind = Wind(10.0 * KT_TO_M_S, 130.0, 0.0)  # across the SW start's track (045), from the right
    start = AircraftState.from_vector(airfield.start_state("SW"))
    for name in ("90kt/0fpm/L90", "70kt/-500fpm/R45"):
        a = lib.index(name)
        misses = {}
        for tracked in (False, True):
            recorder = RecordingBackend(make_aircraft(model, wind, seed=3).backend)
            aircraft = InProcessAircraft(recorder)
            aircraft.reset(start)
            predicted = lib.rollout_one(aircraft.state.vector(), a)
            if tracked:
                flown = fly_tracked(aircraft, lib, a)
                times = [round(t) for t, _ in recorder.commands[1:]]
                assert times and set(times) <= set(range(2, DURATION_S - 1, 2)), times
            else:
                flown = aircraft.fly(lib.setpoint(a, aircraft.state), DURATION_S)
                assert len(recorder.commands) == 1
            misses[tracked] = math.hypot(*(flown[-1, :2] - predicted[-1, :2]))
        assert misses[False] > 60.0 and misses[True] < 0.6 * misses[False], (name, misses)


def test_make_aircraft_builds_each_model_and_names_them_on_error() -> None:
    wind = WindSpec.parse("12@250G18").draw(7)
    kin = make_aircraft("kinematic", wind, seed=7).backend
    assert isinstance(kin, KinematicBackend) and kin.tracking == DEFAULT_TRACKING_ERROR
    jsb = make_aircraft("jsbsim", wind, seed=7).backend
    assert isinstance(jsb, JSBSimBackend) and jsb.turbulence is not None
    assert make_aircraft("jsbsim", CALM, seed=7).backend.turbulence is None  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="kinematic, jsbsim"):
        make_aircraft("x-plane", wind, seed=7)


def test_same_seed_same_in_process_flight_different_seed_different() -> None:
    lib = paper_library()
    wind = WindSpec.parse("random").draw(5)
    start = AircraftState.from_vector(airfield.start_state("W"))

    def flight(model: str, seed: int) -> np.ndarray:
        aircraft = make_aircraft(model, wind, seed)
        aircraft.reset(start)
        out = [aircraft.fly(lib.setpoint(lib.index(n), aircraft.state), DURATION_S)
               for n in ("90kt/0fpm/S0", "90kt/-500fpm/L45", "70kt/0fpm/R90")]
        return np.concatenate(out)

    for model in ("kinematic", "jsbsim"):
        one = flight(model, 1)
        np.testing.assert_array_equal(flight(model, 1), one)
        assert np.abs(flight(model, 2)[:, :2] - one[:, :2]).max() > 1.0, model


# --- python -m sim --wind ---------------------------------------------------------------------------------------


def _run_sim(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


@pytest.mark.slow
@pytest.mark.parametrize("wind", ["bad", "12@", "70@250", "15@250G10"])
def test_sim_cli_rejects_a_bad_wind_in_one_sentence(wind: str) -> None:
    result = _run_sim("--model", "kinematic", "--listen", "tcp:127.0.0.1:0", "--wind", wind)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m sim: ") and "Traceback" not in result.stderr
    assert result.stdout == ""


def _read_line_before(proc: subprocess.Popen[str], deadline_s: float) -> str:
    """The first line ``proc`` writes on stdout, waiting at most ``deadline_s`` wall seconds for it (``selectors`` on
    the pipe, never a blocking read); fails the test, with the child's stderr, if the deadline passes or the child
    closes its stdout first. Reads the pipe's file descriptor directly, so the text wrapper buffers nothing."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    end = time.monotonic() + deadline_s
    data = b""
    with selectors.DefaultSelector() as selector:
        selector.register(fd, selectors.EVENT_READ)
        while b"\n" not in data:
            left = end - time.monotonic()
            if left <= 0 or not selector.select(timeout=left):
                if time.monotonic() < end:
                    continue
                proc.kill()
                _, err = proc.communicate(timeout=10.0)
                pytest.fail(f"python -m sim printed no line on stdout within {deadline_s:g} s "
                            f"(stdout so far {data!r}; stderr {err!r})")
            chunk = os.read(fd, 4096)
            if not chunk:
                _, err = proc.communicate(timeout=10.0)
                pytest.fail(f"python -m sim closed stdout before a whole line (got {data!r}; exit {proc.returncode}; "
                            f"stderr {err!r})")
            data += chunk
    return data.split(b"\n", 1)[0].decode()


@pytest.mark.slow
def test_sim_cli_prints_the_wind_it_drew() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0", "--wind", "random",
         "--seed", "3", "--speedup", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = _read_line_before(proc, 30.0).strip()  # the wind line (on stderr) comes before it
        assert line.startswith("listening tcp:127.0.0.1:"), line
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10.0)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10.0)
    drawn = WindSpec.parse("random").draw(3)
    assert not drawn.calm
    wind_lines = [x for x in err.splitlines() if x.startswith("python -m sim: wind ")]
    assert wind_lines == [f"python -m sim: wind {drawn} (--wind random, seed 3)"], err
