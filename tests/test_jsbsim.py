"""The JSBSim c172x backend's autopilot: speed, vertical speed and heading held like a pilot would accept, also in
JSBSim's turbulence (seeded, repeatable, and safe at the gusts the product's winds give)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from core.airfield import PATTERN_ALTITUDE_M_MSL, bearing_deg_to_course, course_to_bearing_deg, start_state
from core.angles import wrap_pi
from core.errors import SimulationError
from core.state import AircraftState, Setpoint
from core.units import FPM_TO_M_S, FT_TO_M, KT_TO_M_S
from core.wind import GUST_FRACTION, Wind, WindSpec
from planner.primitives import paper_library, primitive_setpoint
from sim import jsbsim_properties
from sim.jsbsim_backend import JSBSimBackend, milspec_sigma_m_s, milspec_turbulence

V70 = 70.0 * KT_TO_M_S
V90 = 90.0 * KT_TO_M_S
VS500 = 500.0 * FPM_TO_M_S
MAX_BANK_RAD = math.radians(30.0)
#: Well below c172x's stall (its lift peaks near 16 degrees of angle of attack).
MAX_ALPHA_RAD = math.radians(12.0)


def start(v: float = V70, course: float = 0.3, vs: float = 0.0) -> AircraftState:
    return AircraftState(0.0, 0.0, 0.0, PATTERN_ALTITUDE_M_MSL, course, course, v, v, vs)


def hold(s: AircraftState) -> Setpoint:
    return Setpoint(s.airspeed_m_s, s.alt_m_msl, VS500, float(course_to_bearing_deg(s.heading_rad)))


class Recorder:
    """Steps a backend and keeps the worst bank, angle of attack and lowest airspeed seen."""

    def __init__(self, backend: JSBSimBackend) -> None:
        self.backend = backend
        self.max_bank = 0.0
        self.max_alpha = -math.inf
        self.min_airspeed = math.inf
        self.stalled = False

    def run(self, duration_s: float, dt: float = 0.1) -> list[AircraftState]:
        out = []
        for _ in range(int(round(duration_s / dt))):
            s = self.backend.step(dt)
            self.max_bank = max(self.max_bank, abs(s.roll_rad))
            self.max_alpha = max(self.max_alpha, self.backend.alpha_rad)
            self.min_airspeed = min(self.min_airspeed, s.airspeed_m_s)
            self.stalled = self.stalled or self.backend.stalled
            out.append(s)
        return out

    def assert_safe(self) -> None:
        assert not self.stalled
        assert self.max_alpha < MAX_ALPHA_RAD
        assert self.max_bank <= MAX_BANK_RAD
        assert self.min_airspeed > 60.0 * KT_TO_M_S


def test_property_catalogue_names_exist_in_c172x() -> None:
    import jsbsim

    fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
    fdm.set_debug_level(0)
    fdm.load_model("c172x")
    manager = fdm.get_property_manager()
    missing = [p.name for p in jsbsim_properties.ALL if manager.get_node(p.name, False) is None]
    assert len(jsbsim_properties.ALL) > 30 and missing == []


def test_jsbsim_is_silent(capfd: pytest.CaptureFixture[str]) -> None:
    backend = JSBSimBackend()
    s0 = backend.reset(start(V70, vs=-VS500), hold(start()))
    backend.step(1.0)
    with pytest.raises(SimulationError):  # a failing trim makes JSBSim complain
        JSBSimBackend().reset(start(15.0), hold(start(15.0)))
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    # c172x cannot descend at 500 ft/min at 70 kt clean even at idle: the autopilot sets 10 degrees of flap.
    assert s0.vs_m_s == pytest.approx(-VS500, abs=0.05)
    assert backend.flaps_deg == pytest.approx(10.0)


def test_untrimmable_start_raises() -> None:
    with pytest.raises(SimulationError, match="cannot be trimmed"):
        JSBSimBackend().reset(start(15.0), hold(start(15.0)))


def test_airspeed_70_to_90_kt_reached_and_held() -> None:
    backend = JSBSimBackend()
    s0 = backend.reset(start(V70), hold(start(V70)))
    backend.command(hold(s0).replace(airspeed_m_s=V90))
    rec = Recorder(backend)
    trace = rec.run(25.0)
    reached = next(k for k, s in enumerate(trace) if abs(s.airspeed_m_s - V90) < 0.5)
    assert reached * 0.1 < 15.0  # the target ramps at 1 m/s^2: 10.3 s, plus the engine's limits
    held = trace[reached:]
    assert max(abs(s.airspeed_m_s - V90) for s in held) < 1.0 * KT_TO_M_S * 2.0
    assert abs(trace[-1].airspeed_m_s - V90) < 0.3
    assert max(abs(s.alt_m_msl - s0.alt_m_msl) for s in trace) < 3.0
    rec.assert_safe()
    backend.command(hold(trace[-1]).replace(airspeed_m_s=V70))
    trace = rec.run(20.0)
    assert abs(trace[-1].airspeed_m_s - V70) < 0.5
    rec.assert_safe()


@pytest.mark.parametrize("v", [V70, V90])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_vertical_speed_500_fpm_reached_and_held(v: float, sign: float) -> None:
    backend = JSBSimBackend()
    s0 = backend.reset(start(v), hold(start(v)))
    target_alt = s0.alt_m_msl + sign * 100.0
    backend.command(hold(s0).replace(alt_m_msl=target_alt))
    rec = Recorder(backend)
    trace = rec.run(20.0)
    climb = [sign * s.vs_m_s for s in trace]
    # Reached within 5 s (the command ramps at 1 m/s^2), overshoot under 20 %, then held within 0.15 m/s.
    assert max(climb[:50]) > VS500 - 0.1
    assert max(climb) < 1.2 * VS500
    assert all(abs(c - VS500) < 0.15 for c in climb[80:])
    assert max(abs(s.airspeed_m_s - v) for s in trace) < 2.0 * KT_TO_M_S
    rec.assert_safe()
    # ... and the target altitude is captured without overshooting it by more than a few metres.
    trace = rec.run(30.0)
    assert max(sign * (s.alt_m_msl - target_alt) for s in trace) < 3.0
    assert abs(trace[-1].alt_m_msl - target_alt) < 1.0
    rec.assert_safe()


@pytest.mark.parametrize("change_deg", [90.0, -90.0])
def test_heading_change_of_90_deg_takes_twenty_seconds(change_deg: float) -> None:
    backend = JSBSimBackend()
    s0 = backend.reset(start(V90), hold(start(V90)))
    sp = primitive_setpoint(s0, V90, 0.0, math.radians(change_deg))
    backend.command(sp)
    rec = Recorder(backend)
    trace = rec.run(30.0)
    target = float(bearing_deg_to_course(sp.heading_deg))
    errors = [math.degrees(wrap_pi(s.heading_rad - target)) for s in trace]
    done = next(k for k, e in enumerate(errors) if abs(e) < 1.0)
    assert 18.0 <= (done + 1) * 0.1 <= 22.0
    assert max(math.copysign(1.0, change_deg) * e for e in errors[done:]) < 3.0  # overshoot
    assert abs(errors[-1]) < 1.0
    assert max(abs(s.alt_m_msl - s0.alt_m_msl) for s in trace) < 5.0
    rec.assert_safe()


def test_full_360_turn_keeps_altitude() -> None:
    backend = JSBSimBackend()
    s0 = backend.reset(start(V70), hold(start(V70)))
    bearing0 = float(course_to_bearing_deg(s0.heading_rad))
    rec = Recorder(backend)
    rate = math.radians(90.0) / 20.0
    trace: list[AircraftState] = []
    for quarter in (1, 2, 3, 4):  # right turn: 90 degrees more every 20 s, the last target the start heading
        target = (bearing0 + 90.0 * quarter) % 360.0
        backend.command(hold(s0).replace(heading_deg=target, max_centripetal_m_s2=V70 * rate))
        trace += rec.run(20.0)
    trace += rec.run(5.0)
    assert max(abs(s.alt_m_msl - s0.alt_m_msl) for s in trace) < 5.0
    assert abs(math.degrees(wrap_pi(trace[-1].heading_rad - s0.heading_rad))) < 1.0
    # Banked the whole way round (about 16 degrees; each target is eased into, but the next one comes first).
    assert min(s.roll_rad for s in trace[20:790]) > math.radians(5.0)
    rec.assert_safe()


def test_runway_start_climbs_out() -> None:
    """Just airborne over the 08 threshold, climbing at 500 ft/min at 70 kt: trims and keeps climbing."""
    x = start_state("R08")
    init = AircraftState(0.0, x[0], x[1], x[2], x[3], x[3], x[4], x[4], x[5])
    backend = JSBSimBackend()
    s0 = backend.reset(init, primitive_setpoint(init, float(x[4]), float(x[5]), 0.0))
    assert s0.vs_m_s == pytest.approx(float(x[5]), abs=0.05)
    rec = Recorder(backend)
    trace = rec.run(20.0)
    assert trace[-1].alt_m_msl - s0.alt_m_msl == pytest.approx(20.0 * float(x[5]), abs=4.0)
    rec.assert_safe()


def test_jsbsim_messages_go_to_logging(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG, logger="sim.jsbsim_backend"), pytest.raises(SimulationError):
        JSBSimBackend().reset(start(15.0), hold(start(15.0)))
    assert any(r.getMessage().startswith("JSBSim: ") for r in caplog.records)


# --- turbulence ------------------------------------------------------------------------------------------------

#: The gusts a 10 kt random wind gets (core.wind: 20 % of the mean speed per axis, 2 kt), and "15@250G25".
WIND_RANDOM_10KT = Wind(10.0 * KT_TO_M_S, 250.0, GUST_FRACTION * 10.0 * KT_TO_M_S)
WIND_15G25 = WindSpec.parse("15@250G25").draw(0)
#: A two-minute pattern-like sequence at 70 kt: hold, turns, a descent, a climb, a speed-up.
SEQUENCE = ("70kt/0fpm/S0", "70kt/0fpm/L90", "70kt/-500fpm/R90", "70kt/+500fpm/S0", "90kt/0fpm/R45", "70kt/0fpm/L45")


def _fly_hold(backend: JSBSimBackend, duration_s: float, dt: float = 1.0) -> list[AircraftState]:
    s0 = backend.reset(start(V70), hold(start(V70)))
    return [s0] + [backend.step(dt) for _ in range(int(round(duration_s / dt)))]


def test_turbulence_is_off_by_default_and_then_ignores_the_seed() -> None:
    calm = _fly_hold(JSBSimBackend(), 30.0)
    assert _fly_hold(JSBSimBackend(seed=5), 30.0) == calm
    backend = JSBSimBackend()
    _fly_hold(backend, 1.0)
    assert backend.turbulence is None and backend.turbulence_ned_m_s == (0.0, 0.0, 0.0)


def test_turbulence_changes_the_trajectory_and_repeats_for_a_seed() -> None:
    calm = _fly_hold(JSBSimBackend(wind_m_s=(3.0, -2.0)), 60.0)
    gusty = _fly_hold(JSBSimBackend(wind_m_s=(3.0, -2.0), gust_std_m_s=1.0, seed=3), 60.0)
    moved = max(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for a, b in zip(calm, gusty, strict=True))
    assert 5.0 < moved < 500.0
    assert max(abs(a.airspeed_m_s - b.airspeed_m_s) for a, b in zip(calm, gusty, strict=True)) > 0.5
    # Bit for bit with the same seed, in a new backend and after a reset of the same one; another seed differs.
    backend = JSBSimBackend(wind_m_s=(3.0, -2.0), gust_std_m_s=1.0, seed=3)
    assert _fly_hold(backend, 60.0) == gusty
    assert _fly_hold(backend, 60.0) == gusty
    other = _fly_hold(JSBSimBackend(wind_m_s=(3.0, -2.0), gust_std_m_s=1.0, seed=4), 60.0)
    assert max(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for a, b in zip(other, gusty, strict=True)) > 1.0


def test_milspec_mapping_picks_the_nearest_severity() -> None:
    assert milspec_turbulence(0.0) is None
    with pytest.raises(ValueError):
        milspec_turbulence(-1.0)
    sigmas = [milspec_sigma_m_s(k) for k in range(1, 8)]
    assert sigmas == sorted(sigmas) and 0.5 < sigmas[0] < 0.7
    for sigma in np.linspace(sigmas[0], sigmas[-1], 40):
        t = milspec_turbulence(float(sigma))
        assert t is not None and 1 <= t.severity <= 7
        # Nearest on a log scale: within half the largest step between rows (a factor of 2) of what was asked.
        assert 1 / math.sqrt(2.0) - 1e-9 <= t.sigma_m_s / sigma <= math.sqrt(2.0) + 1e-9
        assert t.windspeed_at_20ft_fps * FT_TO_M == pytest.approx(10.0 * sigma)


def test_turbulence_has_the_intensity_of_its_severity() -> None:
    backend = JSBSimBackend(gust_std_m_s=1.0, seed=11)
    assert backend.turbulence is not None and backend.turbulence.severity == 2
    backend.reset(start(V70), hold(start(V70)))
    samples = []
    for _ in range(240):
        backend.step(1.0)
        samples.append(backend.turbulence_ned_m_s)
    std = np.std(np.array(samples), axis=0)
    sigma = backend.turbulence.sigma_m_s
    # About 15 correlation times of the vertical component in 240 s: its spread estimates sigma within ~20 %.
    assert 0.6 * sigma < std[2] < 1.5 * sigma
    assert 0.3 * sigma < min(std[0], std[1]) and max(std[0], std[1]) < 2.0 * sigma


@pytest.mark.parametrize("wind", [WIND_RANDOM_10KT, WIND_15G25], ids=["random-10kt", "15G25"])
@pytest.mark.parametrize("seed", [1, 2])
def test_turbulence_keeps_the_aircraft_safe(wind: Wind, seed: int) -> None:
    lib = paper_library()
    backend = JSBSimBackend(wind_m_s=tuple(float(w) for w in wind.vector_m_s), gust_std_m_s=wind.gust_std_m_s,
                            seed=seed)
    s = backend.reset(start(V70), hold(start(V70)))
    rec = Recorder(backend)
    for name in SEQUENCE:
        backend.command(lib.setpoint(lib.index(name), s))
        s = rec.run(20.0)[-1]
    rec.assert_safe()
