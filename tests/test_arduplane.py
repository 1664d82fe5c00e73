"""ArduPilot's own ArduPlane SITL: the same command script against it and the project's vehicle (acknowledgements and
flown response), and ``fly --connect`` from the runway to the goal.

The SITL binary is the one named by $ARDUPLANE_SITL (else ``arduplane`` on PATH); without it these tests are
skipped, saying so. Each SITL runs in a private working directory (it writes eeprom.bin and logs there) on
127.0.0.1 with a free port range (``-I N``: ports 5760 + 10 N ...), with logging off, and is stopped by its process
id.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from app.phases import Phases
from app.replay import primitive_end_errors_m
from core import airfield
from core.airframe import ENVELOPE_PARAMS, Airframe
from core.state import Telemetry
from mav import plane
from mav.link import Link
from planner.flight import EventRecord
from planner.primitives import (
    DURATION_S,
    TRACK_LOOKAHEAD_S,
    TRACK_PERIOD_S,
    PrimitiveLibrary,
    action_index,
    library_for,
    tracking_setpoint,
)

REPO = Path(__file__).resolve().parent.parent
#: KBTP runway 08 threshold, field elevation, runway heading (ArduPlane's --home).
HOME_08 = f"{airfield.THRESHOLD_08_LAT_DEG},{airfield.THRESHOLD_08_LON_DEG},{airfield.FIELD_ELEVATION_M:.0f},72"
SPEEDUP = 10


def _binary() -> str | None:
    named = os.environ.get("ARDUPLANE_SITL")
    if named:
        return named if Path(named).is_file() and os.access(named, os.X_OK) else None
    return shutil.which("arduplane")


needs_sitl = pytest.mark.skipif(_binary() is None, reason="no ArduPlane SITL binary ($ARDUPLANE_SITL or arduplane "
                                                          "on PATH)")


def _free_instance() -> int:
    """An -I offset whose four TCP ports (5760 + 10 I + 0..3) are free on 127.0.0.1."""
    for instance in range(11, 200):
        base = 5760 + 10 * instance
        try:
            for port in range(base, base + 4):
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return instance
    pytest.fail("no free port range for the SITL")


@pytest.fixture
def arduplane(tmp_path: Path) -> Iterator[Callable[[str], str]]:
    """Factory: start the SITL at home ``HOME`` (lat,lon,alt,heading); returns its MAVLink URL."""
    procs: list[subprocess.Popen[bytes]] = []

    def start(home: str = HOME_08) -> str:
        binary = _binary()
        assert binary is not None
        run = tmp_path / f"sitl{len(procs)}"
        run.mkdir()
        (run / "extra.parm").write_text("LOG_BITMASK 0\n")
        defaults = Path(binary).parent / "plane.parm"
        instance = _free_instance()
        files = f"{defaults},{run / 'extra.parm'}" if defaults.exists() else str(run / "extra.parm")
        procs.append(subprocess.Popen(
            [binary, "-w", "--model", "plane", "--speedup", str(SPEEDUP), "-I", str(instance), "--home", home,
             "--defaults", files], cwd=run, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True))
        return f"tcp:127.0.0.1:{5760 + 10 * instance}"

    yield start
    for proc in procs:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10.0)


@pytest.fixture
def own_vehicle(tmp_path: Path) -> Iterator[str]:
    """``python -m sim`` (kinematic, the W start, in the air) on a free port; its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                             "--speedup", str(SPEEDUP), "--start", "W", "--wind", "calm"],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("listening "), line
        yield line.split()[1]
    finally:
        proc.terminate()
        proc.wait(timeout=10.0)


# --- the conformance script --------------------------------------------------------------------------------


class _Sinks:
    def __init__(self) -> None:
        self.events: list[EventRecord] = []

    def on_state(self, sample: Telemetry) -> None:
        pass

    def on_traffic(self, sim_time_s: float, aircraft: Any) -> None:
        pass

    def on_event(self, record: EventRecord) -> None:
        self.events.append(record)

    def on_decision(self, record: Any) -> None:
        pass

    def on_command(self, record: Any) -> None:
        pass


def _after(link: Link, seconds: float) -> Telemetry:
    """The state ``seconds`` of vehicle time from now."""
    now = link.wait_state(timeout_s=5.0)
    state = link.wait_state(min_sim_time_s=now.sim_time_s + seconds, timeout_s=seconds / SPEEDUP + 10.0)
    link.drain_states()
    return state


def _heading_error(state: Telemetry, bearing: float) -> float:
    return abs((float(airfield.course_to_bearing_deg(state.state.course_rad)) - bearing + 180.0) % 360.0 - 180.0)


def _primitive_end_error(link: Link, library: PrimitiveLibrary, action: int, tracked: bool) -> list[float]:
    """Fly primitive ``action`` from where the vehicle is, from its setpoint alone or with the heading and
    altitude renewed every TRACK_PERIOD_S toward the predicted path (``tracking_setpoint``); how far from the
    path's end it ends, [horizontal, vertical] m."""
    start = link.wait_state(timeout_s=5.0)
    s0 = start.state.vector()
    path = library.rollout_one(s0, action)
    final = library.setpoint(action, start.state)
    assert all(r.ok for r in link.send_setpoint(plane.with_altitude_lead(final, start.state.alt_m_msl)))
    t = TRACK_PERIOD_S
    while tracked and t < DURATION_S - TRACK_PERIOD_S / 2.0:
        now = link.wait_state(min_sim_time_s=start.sim_time_s + t, timeout_s=t / SPEEDUP + 10.0)
        sp = tracking_setpoint(s0, path, now.sim_time_s - start.sim_time_s, now.state, final)
        sp = plane.with_altitude_lead(sp, now.state.alt_m_msl)
        assert all(r.ok for r in link.update_setpoint(sp, (plane.ALTITUDE_COMMAND, plane.HEADING_COMMAND)))
        t += TRACK_PERIOD_S
    end = link.wait_state(min_sim_time_s=start.sim_time_s + DURATION_S, timeout_s=DURATION_S / SPEEDUP + 10.0)
    link.drain_states()
    return [round(math.hypot(end.state.x_m - path[-1, 0], end.state.y_m - path[-1, 1]), 1),
            round(end.state.alt_m_msl - path[-1, 2], 1)]


def _script(link: Link) -> dict[str, Any]:
    """The same commands for any vehicle in GUIDED, in flight: their results and the flown response."""
    target = link.vehicle
    assert target is not None
    env = link.read_params(["AIRSPEED_MIN", "AIRSPEED_CRUISE", "AIRSPEED_MAX"], timeout_s=5.0)
    lo, cruise, hi = env["AIRSPEED_MIN"], env["AIRSPEED_CRUISE"], env["AIRSPEED_MAX"]
    speed, altitude, heading = plane.SETPOINT_COMMANDS
    glob, rel = mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    here = link.wait_state(timeout_s=5.0).state

    def cmd(command: int, frame: int, p1: float, p2: float, p3: float, z: float = 0.0) -> str:
        return link.command(plane.command_int(target, command, frame, p1, p2, p3, z=z)).result

    out: dict[str, Any] = {"acks": {}}
    acks = out["acks"]
    acks["speed above AIRSPEED_MAX"] = cmd(speed, glob, 0, hi + 5.0, 0)
    acks["speed below AIRSPEED_MIN"] = cmd(speed, glob, 0, lo - 2.0, 0)
    acks["groundspeed"] = cmd(speed, glob, 1, cruise, 0)
    acks["heading 360"] = cmd(heading, glob, 1, 360.0, 10.0)
    acks["heading -10"] = cmd(heading, glob, 1, -10.0, 10.0)
    acks["heading type 3"] = cmd(heading, glob, 3, 90.0, 10.0)
    acks["altitude 0"] = cmd(altitude, glob, 0, 0, 0, z=0.0)
    acks["altitude -1"] = cmd(altitude, glob, 0, 0, 0, z=-1.0)
    acks["altitude local frame"] = cmd(altitude, mavlink.MAV_FRAME_LOCAL_NED, 0, 0, 0, z=here.alt_m_msl)
    acks["altitude below home"] = cmd(altitude, rel, 0, 0, 0, z=-50.0)
    acks["altitude back"] = cmd(altitude, glob, 0, 0, 0, z=here.alt_m_msl)
    acks["speed cruise"] = cmd(speed, glob, 0, cruise, 0)
    # flown: 90 degrees of heading, 50 m of climb at rate 0 ("as fast as allowed")
    start = link.wait_state(timeout_s=5.0)
    bearing = (float(airfield.course_to_bearing_deg(start.state.course_rad)) + 90.0) % 360.0
    acks["heading +90"] = cmd(heading, glob, 0, bearing, 10.0)
    acks["climb 50 m at rate 0"] = cmd(altitude, glob, 0, 0, 0, z=start.state.alt_m_msl + 50.0)
    after = _after(link, 30.0)
    out["heading error after 30 s"] = _heading_error(after, bearing)
    out["climb after 30 s"] = after.state.alt_m_msl - start.state.alt_m_msl
    # flown: a primitive of the vehicle's own library (a climbing 90-degree left turn), from its one setpoint and
    # tracked as ``fly`` tracks it; how far from the predicted path each ends
    library = library_for(Airframe.from_params(link.read_params(ENVELOPE_PARAMS, timeout_s=5.0)))
    out["climb rate m/s"] = float(library.vs_m_s[action_index(1, 1, 3)])
    for tracked in (False, True):
        out[f"primitive end error m ({'tracked' if tracked else 'one setpoint'})"] = _primitive_end_error(
            link, library, action_index(1, 1, 3), tracked)
    # outside GUIDED every setpoint fails
    assert link.set_mode("LOITER").ok
    acks["speed in LOITER"] = cmd(speed, glob, 0, cruise, 0)
    acks["heading in LOITER"] = cmd(heading, glob, 1, 90.0, 10.0)
    acks["altitude in LOITER"] = cmd(altitude, glob, 0, 0, 0, z=here.alt_m_msl)
    return out


def _guided_in_the_air(link: Link) -> None:
    """Take the SITL off (AUTO, NAV_TAKEOFF), then GUIDED."""
    Phases(link, airfield.Scenario("R08", "N"), [_Sinks()], say=lambda _m: None).take_off(until_height_m=100.0)
    assert link.set_mode("GUIDED").ok


@pytest.mark.slow
@needs_sitl
def test_the_same_commands_get_the_same_answers_and_are_flown_alike(arduplane: Any, own_vehicle: str) -> None:
    results = {}
    for name, url in (("arduplane", arduplane()), ("project", own_vehicle)):
        with Link.open(url, timeout_s=30.0) as link:
            link.wait_heartbeat(timeout_s=30.0)
            link.request_streams(10.0)
            if name == "arduplane":
                _guided_in_the_air(link)
            else:
                assert link.set_mode("GUIDED").ok
            results[name] = _script(link)
    ours, theirs = results["project"], results["arduplane"]
    print(json.dumps(results, indent=1))
    assert ours["acks"] == theirs["acks"]
    assert theirs["acks"]["speed above AIRSPEED_MAX"] == "FAILED" and theirs["acks"]["groundspeed"] == "DENIED"
    for flown in (ours, theirs):
        assert flown["heading error after 30 s"] < 10.0, flown
        assert 40.0 <= flown["climb after 30 s"] <= 60.0, flown
        # tracked, both fly the predicted primitive: its end within 40 m horizontally, and not below the path's
        # end nor more above it than a climb's tracking may take it (its rate x the lookahead, plus the lead)
        horizontal, vertical = flown["primitive end error m (tracked)"]
        above = flown["climb rate m/s"] * TRACK_LOOKAHEAD_S + plane.ALTITUDE_LEAD_M
        assert horizontal < 40.0 and -5.0 <= vertical <= above + 2.0, flown
    # ArduPlane left to itself turns the 90 degrees slower than the primitive and ends far from it
    assert theirs["primitive end error m (one setpoint)"][0] > 2.0 * theirs["primitive end error m (tracked)"][0]


# --- fly --connect ------------------------------------------------------------------------------------------


def _fly(*args: str, timeout_s: float) -> tuple[dict[str, Any], str]:
    proc = subprocess.run([sys.executable, "-m", "app", "fly", *args, "--json"], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout_s)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


@pytest.mark.slow
@needs_sitl
def test_a_departure_from_the_runway_takes_off_and_reaches_its_sector(arduplane: Any, tmp_path: Path) -> None:
    url = arduplane()
    log = tmp_path / "departure.mcap"
    out, err = _fly("--connect", url, "--start", "R08", "--goal", "N", "--simulations", "200", "--log", str(log),
                    timeout_s=900.0)
    assert out["result"] == "goal" and out["robustness_by_rule"]["departure"] > 0, err[-3000:]
    assert "takeoff: arming and taking off in AUTO" in err
    assert "primitives fitted to the vehicle: 17.1 and 22.0 m/s" in err
    from logs.reader import read_flight

    flight = read_flight(log)
    phases = [e["detail"]["phase"] for e in flight.payloads("/flight/event") if e["kind"] == "phase"]
    assert phases == ["takeoff", "climb-out"]
    assert flight.config["primitives"] == "paper@the vehicle"
    commands = flight.payloads("/link/command")
    assert commands and all(c["result"] == "ACCEPTED" for c in commands)


@pytest.mark.slow
@needs_sitl
def test_an_arrival_is_flown_from_the_runway_to_its_start_through_the_pattern_to_touchdown(
        arduplane: Any, tmp_path: Path) -> None:
    """SW->R26 on a SITL standing on the 08 threshold: take-off, repositioning to the SW start, the planned
    pattern (its primitives tracked), ArduPlane's landing on runway 26, touchdown and disarm."""
    url = arduplane()
    log = tmp_path / "arrival.mcap"
    out, err = _fly("--connect", url, "--start", "SW", "--goal", "R26", "--simulations", "200", "--log", str(log),
                    timeout_s=1500.0)
    assert out["result"] == "landed", err[-3000:]
    from logs.reader import read_flight

    flight = read_flight(log)
    events = flight.payloads("/flight/event")
    phases = [e["detail"]["phase"] for e in events if e["kind"] == "phase"]
    assert phases[0] == "takeoff" and phases[-2:] == ["landing", "landed"], phases
    assert [e["kind"] for e in events if e["kind"] in ("start", "goal")] == ["start", "goal"]
    touchdown = [e for e in events if e["kind"] == "phase"][-1]["detail"]
    # on runway 26 (landing toward -x from the 26 threshold at x = RUNWAY_LENGTH_M), near the centre line
    assert 0.0 <= touchdown["past_threshold_m"] <= airfield.RUNWAY_LENGTH_M and abs(touchdown["y_m"]) < 30.0
    commands = flight.payloads("/link/command")
    assert all(c["result"] == "ACCEPTED" for c in commands)
    assert any("track_s" in c["params"] for c in commands)
    # the planned primitives ended where the planner predicted them, near enough to plan the pattern on
    ends = primitive_end_errors_m(flight)
    assert len(ends) >= 10 and sorted(ends)[int(0.9 * len(ends))] < 80.0, ends
