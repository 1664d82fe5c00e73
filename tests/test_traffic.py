"""Other traffic: the circuits ``core.traffic`` flies, ADSB_VEHICLE both ways (``mav.plane``), the vehicle
publishing it in memory and ``python -m sim --traffic N`` over loopback TCP."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from app.simproc import SimulatorProcess
from core import airfield
from core.traffic import (
    CIRCUIT_SIZES,
    CIRCUIT_UNCERTAINTY_M_S,
    CIRCUIT_UNCERTAINTY_MAX_M,
    ICAO_BASE,
    MAX_TRACKED,
    MAX_TRAFFIC,
    UNCERTAINTY_M_S,
    UNCERTAINTY_MAX_M,
    PatternTraffic,
    TrafficHistory,
    TrafficState,
)
from core.units import FT_TO_M
from core.wind import Wind, WindSpec, runway_into
from logs import topics
from logs.reader import read_flight
from mav import plane
from mav.messages import codec
from mav.transport import MemoryPeer
from planner.rules import NO_TRAFFIC_MARGIN_M
from sim.inprocess import make_backend
from sim.vehicle import Vehicle, initial_conditions

#: Wall seconds any one wait may take.
WAIT_S = 20.0


def _tracks(traffic: PatternTraffic, seconds: float, dt: float = 1.0) -> np.ndarray:
    """(T, N, 7) x, y, alt, course, speed, vs, time of every aircraft every ``dt`` s."""
    out = []
    for t in np.arange(0.0, seconds, dt):
        out.append([(s.x_m, s.y_m, s.alt_m_msl, s.course_rad, s.speed_m_s, s.vs_m_s, s.time_s)
                    for s in traffic.states(float(t))])
    return np.array(out)


@pytest.mark.parametrize("runway", ["R26", "R08"])
@pytest.mark.parametrize("seed", [0, 7])
def test_circuits_are_flown_continuously_on_the_traffic_side(runway: str, seed: int) -> None:
    traffic = PatternTraffic(MAX_TRAFFIC, seed, runway)
    p = _tracks(traffic, 900.0)  # more than one circuit for every aircraft
    side = -1.0 if runway == "R26" else 1.0  # runway 26's left traffic lies south (y < 0), 08's north
    for k, circuit in enumerate(traffic.circuits):
        track = p[:, k]
        step = np.hypot(np.diff(track[:, 0]), np.diff(track[:, 1]))
        # constant ground speed: each 1 s chord is the speed, a little less in the turns
        assert np.all(step <= circuit.speed_m_s + 1e-6)
        assert np.all(step >= circuit.speed_m_s * math.cos(circuit.speed_m_s / circuit.radius_m / 2) - 1e-6)
        # the course is the direction of motion (to within half a second of turning)
        direction = np.arctan2(np.diff(track[:, 1]), np.diff(track[:, 0]))
        err = np.abs(np.angle(np.exp(1j * (direction - track[:-1, 3]))))
        assert np.all(err <= 0.5 * circuit.speed_m_s / circuit.radius_m + 1e-6)
        # on the centre line or on the traffic side, within the pattern's extent
        assert np.all(side * track[:, 1] >= -1e-6)
        assert np.all(side * track[:, 1] <= circuit.width_m + 1e-6)
        # between the threshold height and the pattern altitude; level only on the downwind
        assert np.all(track[:, 2] >= airfield.FIELD_ELEVATION_M + 50.0 * FT_TO_M - 1e-6)
        assert np.all(track[:, 2] <= circuit.pattern_alt_m_msl + 1e-6)
        assert abs(circuit.pattern_alt_m_msl - airfield.PATTERN_ALTITUDE_M_MSL) <= 100.0 * FT_TO_M
        # the vertical speed is the slope of the altitude: a second's climb lies between the rates at its ends (a
        # second spans at most two pieces of the profile, at the touch-and-go a descent and a climb)
        dz, vs = np.diff(track[:, 2]), track[:, 5]
        assert np.all(dz >= np.minimum(vs[:-1], vs[1:]) - 1e-6) and np.all(dz <= np.maximum(vs[:-1], vs[1:]) + 1e-6)
        assert np.mean(np.abs(dz - vs[:-1]) < 1e-6) > 0.9
        # closed: one circuit later it is where it was
        period = circuit.length_m / circuit.speed_m_s
        a, b = traffic.states(10.0)[k], traffic.states(10.0 + period)[k]
        assert (a.x_m, a.y_m, a.alt_m_msl) == pytest.approx((b.x_m, b.y_m, b.alt_m_msl), abs=1e-6)
    # every aircraft lands on the runway in use: on the centre line, flying the landing course, descending
    course = airfield.landing_course_rad(runway)
    on_final = (np.abs(p[..., 1]) < 1.0) & (np.abs(np.angle(np.exp(1j * (p[..., 3] - course)))) < 1e-6)
    assert np.all(np.any(on_final & (p[..., 5] < 0), axis=0))


def test_aircraft_are_drawn_per_index_and_seed() -> None:
    few, many = PatternTraffic(2, 5).states(30.0), PatternTraffic(6, 5).states(30.0)
    assert few == many[:2]
    assert [s.icao for s in many] == [ICAO_BASE + k for k in range(6)]
    assert [s.callsign for s in many] == [f"TFC{k}" for k in range(1, 7)]
    assert PatternTraffic(2, 6).states(30.0) != few
    assert len(PatternTraffic(0)) == 0 and PatternTraffic(0).states(5.0) == []


@pytest.mark.parametrize("bad", [-1, MAX_TRAFFIC + 1, 1.5, True, "2"])
def test_a_bad_number_of_aircraft_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="whole number of aircraft"):
        PatternTraffic(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="runway"):
        PatternTraffic(1, runway="R27")


def _wire(msg: object) -> object:
    """``msg`` packed and parsed back, as a receiver sees it."""
    data = msg.pack(codec(1, 1))  # type: ignore[attr-defined]
    parser = mavlink.MAVLink(None)
    (back,) = parser.parse_buffer(data)
    return back


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-20_000, 20_000), y=st.floats(-20_000, 20_000), alt=st.floats(300, 4000),
       course=st.floats(-math.pi, math.pi), speed=st.floats(0, 120), vs=st.floats(-10, 10),
       icao=st.integers(0, 2**24 - 1))
def test_adsb_vehicle_round_trip(x: float, y: float, alt: float, course: float, speed: float, vs: float,
                                 icao: int) -> None:
    sent = TrafficState(icao, "N172SP", 3.0, x, y, alt, course, speed, vs)
    lat, lon, _ = airfield.runway_to_geodetic(x, y, alt)
    msg = _wire(plane.adsb_vehicle(sent, float(lat), float(lon)))
    assert msg.get_type() == "ADSB_VEHICLE"  # type: ignore[attr-defined]
    got = plane.traffic_from_adsb(msg, 7.5)  # type: ignore[arg-type]
    assert got is not None
    assert (got.icao, got.callsign, got.time_s) == (icao, "N172SP", 7.5)
    assert math.hypot(got.x_m - x, got.y_m - y) < 0.05  # degE7 is 1 cm
    assert got.alt_m_msl == pytest.approx(alt, abs=1e-3)
    assert abs(math.remainder(got.course_rad - course, 2 * math.pi)) < math.radians(0.01) or speed < 1e-9
    assert got.speed_m_s == pytest.approx(speed, abs=0.01)
    assert got.vs_m_s == pytest.approx(vs, abs=0.01)


def test_adsb_reports_without_a_position_or_beyond_reason_are_refused() -> None:
    good = TrafficState(ICAO_BASE, "TFC1", 0.0, 500.0, -900.0, 700.0, 0.0, 40.0, 0.0)
    lat, lon, _ = airfield.runway_to_geodetic(good.x_m, good.y_m, good.alt_m_msl)
    msg = plane.adsb_vehicle(good, float(lat), float(lon))
    assert plane.traffic_from_adsb(_wire(msg), 0.0) is not None  # type: ignore[arg-type]
    no_coords = _wire(plane.adsb_vehicle(good, float(lat), float(lon)))
    no_coords.flags &= ~mavlink.ADSB_FLAGS_VALID_COORDS  # type: ignore[attr-defined]
    assert plane.traffic_from_adsb(no_coords, 0.0) is None  # type: ignore[arg-type]
    no_alt = _wire(msg)
    no_alt.flags &= ~mavlink.ADSB_FLAGS_VALID_ALTITUDE  # type: ignore[attr-defined]
    assert plane.traffic_from_adsb(no_alt, 0.0) is None  # type: ignore[arg-type]
    for field, value in (("lat", 95 * 10**7), ("lon", -181 * 10**7), ("altitude", 50_000_000),
                         ("lat", int(float(lat) * 1e7) + 2 * 10**7)):  # 2 degrees north: 220 km away
        bad = _wire(msg)
        setattr(bad, field, value)
        assert plane.traffic_from_adsb(bad, 0.0) is None, field  # type: ignore[arg-type]
    # a report with no velocity is seen, but cannot be predicted
    still = _wire(msg)
    still.flags &= ~mavlink.ADSB_FLAGS_VALID_VELOCITY  # type: ignore[attr-defined]
    got = plane.traffic_from_adsb(still, 0.0)  # type: ignore[arg-type]
    assert got is not None and math.isnan(got.speed_m_s) and math.isnan(got.course_rad)


def test_the_vehicle_publishes_its_traffic_once_a_second_in_memory() -> None:
    traffic = PatternTraffic(3, 2)
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(make_backend("kinematic", Wind(0.0, 0.0), 0), initial, setpoint,
                      listen="tcp:127.0.0.1:0", traffic=traffic)
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    vehicle.advance(int(round(5.5 * vehicle.tick_hz)))
    parser = mavlink.MAVLink(None)
    msgs = [m for m in parser.parse_buffer(peer.take()) or [] if m.get_type() == "ADSB_VEHICLE"]
    assert len(msgs) == 3 * 6  # t = 0, 1, ..., 5 for each of the 3 aircraft
    for i, m in enumerate(msgs):
        # sent at the first tick at or after each whole second (the first at the first tick, dt_s)
        t = float(i // 3)
        want = traffic.states(t)[i % 3]
        got = plane.traffic_from_adsb(m, t)
        assert got is not None and got.icao == want.icao
        assert math.hypot(got.x_m - want.x_m, got.y_m - want.y_m) <= want.speed_m_s * vehicle.dt_s + 0.05
        assert got.alt_m_msl == pytest.approx(want.alt_m_msl, abs=abs(want.vs_m_s) * vehicle.dt_s + 1e-3)
    # without traffic, no ADSB_VEHICLE at all
    quiet = Vehicle(make_backend("kinematic", Wind(0.0, 0.0), 0), initial, setpoint, listen="tcp:127.0.0.1:0")
    quiet.reset()
    other = MemoryPeer()
    quiet.attach(other)
    quiet.advance(int(round(2.5 * quiet.tick_hz)))
    assert not [m for m in parser.parse_buffer(other.take()) or [] if m.get_type() == "ADSB_VEHICLE"]


def test_python_m_sim_traffic_over_tcp() -> None:
    with SimulatorProcess("kinematic", "W", speedup=10.0, seed=4, extra_args=["--traffic", "2"]) as sim:
        conn = mavutil.mavlink_connection(sim.url, source_system=255, source_component=190)
        try:
            seen: set[int] = set()
            deadline = time.monotonic() + WAIT_S
            while len(seen) < 2 and time.monotonic() < deadline:
                m = conn.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=1.0)
                if m is not None:
                    got = plane.traffic_from_adsb(m, 0.0)
                    assert got is not None
                    # in runway 26's pattern (calm wind: the calm-wind runway)
                    assert got.y_m <= 1e-6 and abs(got.x_m - airfield.RUNWAY_LENGTH_M / 2) < 6000
                    seen.add(got.icao)
            assert seen == {ICAO_BASE, ICAO_BASE + 1}
        finally:
            conn.close()
        assert any("2 other aircraft in the R26 pattern" in line for line in sim.stderr_tail)


@pytest.mark.parametrize("bad", ["9", "-1", "two"])
def test_python_m_sim_refuses_a_bad_traffic_count(bad: str) -> None:
    done = subprocess.run([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                           "--traffic", bad], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "--traffic" in done.stderr and "Traceback" not in done.stderr


def test_fly_with_traffic_records_what_the_vehicle_reports(tmp_path: Path) -> None:
    """``fly --traffic 2``: the simulator it starts flies two aircraft in the pattern; /traffic holds both once a
    second of simulation time, each where the pattern traffic of that seed is, valid against its schema; the
    flight is judged by the separation rule too, against the traffic it heard."""
    log = tmp_path / "flight.mcap"
    done = subprocess.run([sys.executable, "-m", "app", "fly", "--traffic", "2", "--seed", "3", "--speedup", "20",
                           "--max-steps", "2", "--simulations", "30", "--log", str(log), "--json"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode in (0, 1), done.stderr
    flight = read_flight(log)
    pictures = flight.payloads(topics.TRAFFIC.name)
    assert len(pictures) >= 30  # two primitives of 20 s
    validator = jsonschema.Draft202012Validator(dict(topics.TRAFFIC.schema))
    times = [p["sim_time_s"] for p in pictures]
    seconds = [math.floor(t + 1e-9) for t in times]
    assert all(b > a for a, b in zip(seconds, seconds[1:], strict=False))  # once in each second, at most
    # the simulator flies them on the runway its wind (fly's default, random, drawn from the seed) favours
    spec = WindSpec.parse("random")
    truth = PatternTraffic(2, 3, runway_into(spec, spec.draw(3)).runway)
    for p in pictures[5:]:
        assert not list(validator.iter_errors(p))
        assert [a["icao"] for a in p["aircraft"]] == [ICAO_BASE, ICAO_BASE + 1]
        for a in p["aircraft"]:
            want = truth.states(a["report_time_s"])[a["icao"] - ICAO_BASE]
            assert p["sim_time_s"] - 2.0 <= a["report_time_s"] <= p["sim_time_s"] + 1e-6
            # reported at the first tick of each second: within a tick's flight of the truth at that second
            assert math.hypot(a["x_m"] - want.x_m, a["y_m"] - want.y_m) < 5.0
    by_rule = json.loads(done.stdout)["robustness_by_rule"]
    assert set(by_rule) == {"landing", "separation"}
    # two primitives from SW, kilometres from the pattern: kept, by a margin of kilometres, not "nothing known"
    assert 1000 < by_rule["separation"] < 20_000


def test_the_forecast_is_where_the_aircraft_were_and_their_constant_velocity_after_now() -> None:
    """Reports every second of a flight: up to now the forecast is exactly where each aircraft was at whole
    seconds; after now each one's last report flown straight on; nothing before its first report or once its
    reports are older than stale_s; duplicate and older reports are skipped."""
    traffic = PatternTraffic(2, seed=5)
    seen = TrafficHistory()
    for t in range(0, 61):
        states = traffic.states(float(t))
        heard = states if t >= 10 else states[1:]  # aircraft 0 is first heard at 10 s
        seen.add(heard)
        seen.add([replace(s, x_m=s.x_m + 999.0) for s in heard])  # the same second again: skipped
    forecast = seen.forecast(40.0, "cv")
    assert len(forecast) == 2
    times = np.arange(0, 41)
    got = forecast.positions(times)
    truth = np.array([[[s.x_m, s.y_m, s.alt_m_msl] for s in traffic.states(float(t))] for t in times])
    np.testing.assert_allclose(got[1, :, :3], truth[:, 1], atol=1e-9)
    np.testing.assert_allclose(got[0, 10:, :3], truth[10:, 0], atol=1e-9)
    assert np.isnan(got[0, :10]).all()
    assert np.all(got[1, :, 3] == 0.0)  # where they were is certain
    last = traffic.states(40.0)
    ahead = forecast.positions(np.array([45.0, 70.0, 2000.0]))
    for k, s in enumerate(last):
        for j, t in enumerate((45.0, 70.0, 2000.0)):
            dt = t - 40.0
            expected = [s.x_m + s.speed_m_s * math.cos(s.course_rad) * dt,
                        s.y_m + s.speed_m_s * math.sin(s.course_rad) * dt, s.alt_m_msl + s.vs_m_s * dt]
            np.testing.assert_allclose(ahead[k, j, :3], expected, atol=1e-6)
    # the uncertainty grows with the lead time, up to its bound
    np.testing.assert_allclose(ahead[0, :, 3], [5 * UNCERTAINTY_M_S, min(30 * UNCERTAINTY_M_S, UNCERTAINTY_MAX_M),
                                                UNCERTAINTY_MAX_M])
    # an aircraft no longer heard: known while its last report is fresh, then not
    quiet = TrafficHistory(stale_s=10.0)
    for t in range(0, 21):
        quiet.add(traffic.states(float(t))[:1])
    late = quiet.forecast(35.0).positions(np.array([20.0, 29.0, 31.0, 50.0]))[..., :3]
    assert np.isfinite(late[0, :2]).all() and np.isnan(late[0, 2:]).all()
    # later reports than now are not in a forecast made at now
    assert np.allclose(seen.forecast(5.0).positions(np.array([5.0]))[0, 0, :3], truth[5, 1])


def test_the_traffic_history_keeps_a_bounded_number_of_aircraft() -> None:
    """At most MAX_TRACKED addresses: a new one waits while all are fresh and takes the place of the one heard
    longest ago once that one is stale; a report without velocity gives no turn to the next one."""
    seen = TrafficHistory(stale_s=10.0)
    many = [TrafficState(ICAO_BASE + k, f"T{k}", 0.0, 100.0 * k, 0.0, 600.0, 0.0, 40.0, 0.0) for k in range(50)]
    seen.add(many)
    assert len(seen) == MAX_TRACKED
    assert len(seen.forecast(0.0)) == MAX_TRACKED
    newcomer = TrafficState(ICAO_BASE + 99, "NEW", 5.0, 0.0, 5000.0, 600.0, 0.0, 40.0, 0.0)
    seen.add([newcomer])
    at5 = seen.forecast(5.0).positions(np.array([5.0]))[:, 0, :2].tolist()
    assert len(at5) == MAX_TRACKED and [0.0, 5000.0] not in at5  # all 32 fresh: the newcomer waits
    seen.add([TrafficState(ICAO_BASE + k, f"T{k}", 20.0, 100.0 * k, 0.0, 600.0, 0.0, 40.0, 0.0) for k in range(1, 32)])
    seen.add([replace(newcomer, time_s=20.0)])  # T0 was last heard at 0 s: stale, its place is taken
    got = seen.forecast(20.0).positions(np.array([20.0]))[:, 0, :2]
    assert len(seen) == MAX_TRACKED and [0.0, 5000.0] in got.tolist()
    still = TrafficHistory()
    still.add([TrafficState(1, "S", 0.0, 0.0, 0.0, 600.0, math.nan, math.nan, 0.0)])
    still.add([TrafficState(1, "S", 1.0, 0.0, 0.0, 600.0, math.pi / 2, 40.0, 0.0)])
    ahead = still.forecast(1.0, "pattern").positions(np.array([31.0]))[0, 0]
    np.testing.assert_allclose(ahead[:2], [0.0, 1200.0], atol=1e-6)  # straight on, no turn made up


def test_the_pattern_prediction_finishes_a_turn_on_the_next_leg() -> None:
    """An aircraft in a left turn from the downwind (+x for runway 26's circuit) is predicted to go on turning at
    its rate until it flies along +y (the base), then straight: exactly the circuit's quarter turn and base leg,
    where the constant-velocity prediction flies on along a tangent. Over many circuits the pattern prediction
    20 s ahead is nearer the truth than constant velocity."""
    speed, radius = 40.0, 400.0
    rate = speed / radius
    seen = TrafficHistory()
    for t in (0.0, 1.0):  # a left turn that started at t = 0 from course 0 at (0, -1000)
        chi = rate * t
        seen.add([TrafficState(1, "T", t, radius * math.sin(chi), -1000.0 + radius * (1 - math.cos(chi)), 600.0,
                               chi, speed, 0.0)])
    pattern = seen.forecast(1.0, "pattern").positions(np.array([1.0 + 10.0, 40.0]))[0]
    quarter_s = (math.pi / 2) / rate
    chi10 = rate * 11.0
    np.testing.assert_allclose(pattern[0, :2], [radius * math.sin(chi10), -1000.0 + radius * (1 - math.cos(chi10))],
                               atol=1e-6)
    np.testing.assert_allclose(pattern[1, :2], [radius, -1000.0 + radius + speed * (40.0 - quarter_s)], atol=1e-6)
    errors: dict[str, list[float]] = {"pattern": [], "cv": []}
    for seed in range(6):
        traffic = PatternTraffic(3, seed)
        history = TrafficHistory()
        for t in range(400):
            history.add(traffic.states(float(t)))
            if t % 9 == 4:
                truth = np.array([[s.x_m, s.y_m] for s in traffic.states(t + 20.0)])
                for model, got in errors.items():
                    p = history.forecast(float(t), model).positions(np.array([t + 20.0]))[:, 0, :2]
                    got.extend(np.hypot(*(p - truth).T))
    assert np.mean(errors["pattern"]) < 0.85 * np.mean(errors["cv"])


@pytest.mark.parametrize("runway", ["R26", "R08"])
def test_the_circuit_prediction_flies_each_aircraft_around_the_runway_in_use(runway: str) -> None:
    """With the runway in use the default prediction is "circuit": each aircraft once per circuit size, all equal
    up to now; ahead, every one on its circuit, with the circuit's uncertainty. Over many simulated circuits its
    first prediction 60 s ahead is within a third of the pattern prediction's mean error and the nearest of its
    sizes within a fifth (the pattern prediction does not see the next corner: a downwind's base turn, a base's
    turn onto final)."""
    errors: dict[str, list[float]] = {"pattern": [], "first": [], "nearest": []}
    for seed in range(4):
        traffic = PatternTraffic(3, seed, runway)
        history = TrafficHistory()
        for t in range(400):
            history.add(traffic.states(float(t)))
            if t % 13 != 6:
                continue
            forecast = history.forecast(float(t), runway=runway[1:])
            assert forecast.model == "circuit" and forecast.hypotheses == len(CIRCUIT_SIZES)
            truth = np.array([[s.x_m, s.y_m] for s in traffic.states(t + 60.0)])
            got = forecast.positions(np.array([t - 3.0, t + 60.0]))  # (3 * H, 2, 4)
            by_size = got.reshape(3, forecast.hypotheses, 2, 4)
            assert np.all(by_size[:, :, 0] == by_size[:, :1, 0])  # the past: one per aircraft
            np.testing.assert_allclose(by_size[:, :, 1, 3], min(60 * CIRCUIT_UNCERTAINTY_M_S,
                                                                CIRCUIT_UNCERTAINTY_MAX_M))  # all on the circuit
            np.testing.assert_array_equal(forecast.positions(np.array([t + 60.0]), False)[:, 0], by_size[:, 0, 1])
            miss = np.hypot(*(by_size[:, :, 1, :2] - truth[:, None]).transpose(2, 0, 1))  # (3, H)
            errors["first"].extend(miss[:, 0])
            errors["nearest"].extend(miss.min(axis=1))
            pattern = history.forecast(float(t), "pattern").positions(np.array([t + 60.0]))[:, 0, :2]
            errors["pattern"].extend(np.hypot(*(pattern - truth).T))
    mean = {k: float(np.mean(v)) for k, v in errors.items()}
    assert mean["first"] < mean["pattern"] / 3 and mean["nearest"] < mean["pattern"] / 5, mean


def test_the_circuit_prediction_leaves_an_aircraft_off_the_circuit_to_the_pattern_prediction() -> None:
    """An aircraft turning right, one flying 45 degrees off every leg, one far from the field and one on the far
    side of the runway crossing it are not flying the left-traffic circuit of runway 26: each is predicted as
    the pattern prediction predicts it (with its uncertainty), once per circuit size; a circuit forecast without a
    runway is refused."""
    cases = [(3000.0, -1000.0, 0.0, -0.05), (3000.0, -1000.0, math.pi / 4, 0.0), (3000.0, -9000.0, 0.0, 0.0),
             (1000.0, 1500.0, math.pi / 2, 0.0)]
    for k, (x, y, course, rate) in enumerate(cases):
        seen = TrafficHistory()
        for t in (0.0, 1.0):
            seen.add([TrafficState(k, "T", t, x, y, 600.0, course + rate * t, 40.0, 0.0)])
        times = np.array([5.0, 30.0, 90.0])
        circuit = seen.forecast(1.0, runway="26").positions(times)
        pattern = seen.forecast(1.0, "pattern").positions(times)
        np.testing.assert_allclose(circuit, np.repeat(pattern, len(CIRCUIT_SIZES), axis=0))
    with pytest.raises(ValueError, match="runway in use"):
        seen.forecast(1.0, "circuit")


def test_fly_separation_keeps_the_rule_with_no_traffic_heard(tmp_path: Path) -> None:
    """``fly --separation`` with no traffic: the separation rule judges the flight, and with nobody heard its
    margin is the "nothing known" one."""
    done = subprocess.run([sys.executable, "-m", "app", "fly", "--separation", "--speedup", "20", "--max-steps", "1",
                           "--simulations", "20", "--log", str(tmp_path / "f.mcap"), "--json"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode in (0, 1), done.stderr
    assert json.loads(done.stdout)["robustness_by_rule"]["separation"] == NO_TRAFFIC_MARGIN_M
