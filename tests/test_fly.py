"""End-to-end closed-loop flights: ``python -m app fly`` against ``python -m sim`` over loopback MAVLink.

Every flight is a subprocess in its own session (so the simulator it starts belongs to the same process group);
each has a wall-clock timeout and is killed by process group id in a ``finally`` if it is still running. The
recordings are read back with ``logs.reader.read_flight`` and every JSON message is validated against its
schema in ``logs.topics``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from core import airfield
from core.errors import DataError
from core.kinematic import X, Y
from logs import topics
from logs.reader import FlightLog, LoggedMessage, read_flight
from planner import flight as fl
from planner.primitives import DURATION_S

#: Wall seconds a whole short flight may take (simulator start included) before it counts as hung.
FLY_TIMEOUT_S = 90.0
#: Telemetry rate the flight loop asks for (simulation time), see app.loop.STREAM_RATE_HZ.
STREAM_RATE_HZ = 10.0
#: Largest admissible delay of a primitive's setpoints after its nominal boundary (simulation seconds).
MAX_SETPOINT_LAG_S = 0.5
SETPOINT_COMMANDS = ("MAV_CMD_GUIDED_CHANGE_SPEED", "MAV_CMD_GUIDED_CHANGE_ALTITUDE", "MAV_CMD_GUIDED_CHANGE_HEADING")
SIM_LINE = re.compile(r"simulator pid (\d+) serving (tcp:[\d.]+:\d+)")


@dataclass
class Finished:
    """A finished subprocess: exit code, stdout, stderr and the wall seconds it ran."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float

    @property
    def result(self) -> dict[str, Any]:
        """The JSON object on the last stdout line (``--json``)."""
        lines = self.stdout.strip().splitlines()
        assert lines, f"no stdout; stderr:\n{self.stderr}"
        out = json.loads(lines[-1])
        assert isinstance(out, dict)
        return out


def _start(cmd: list[str], cwd: Path) -> subprocess.Popen[str]:
    """Start ``cmd`` in a new session (its children share its process group), pipes for stdout / stderr."""
    return subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _kill_group(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the process group led by ``proc`` (ours: started with start_new_session) and reap ``proc``."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        pass
    for pipe in (proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()


def _finish(proc: subprocess.Popen[str], timeout_s: float, started: float) -> Finished:
    out, err = proc.communicate(timeout=timeout_s)
    return Finished(proc.returncode, out, err, time.monotonic() - started)


def _fly(cwd: Path, *args: str, timeout_s: float = FLY_TIMEOUT_S) -> Finished:
    """Run ``python -m app fly ARGS`` in ``cwd`` to its end (killed after ``timeout_s`` wall seconds)."""
    started = time.monotonic()
    proc = _start([sys.executable, "-m", "app", "fly", *args], cwd)
    try:
        return _finish(proc, timeout_s, started)
    finally:
        _kill_group(proc)


def _port_of(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def _port_closed(port: int) -> bool:
    """True when nothing accepts TCP connections on 127.0.0.1:``port``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(("127.0.0.1", port))
        except ConnectionRefusedError:
            return True
        return False


def _pid_gone(pid: int) -> bool:
    """The process has exited (an orphan whose new parent has not reaped it yet, a zombie, counts as exited)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def _validate(log: FlightLog) -> None:
    """Every message of every project topic validates against its JSON Schema."""
    for topic in topics.TOPICS:
        validator = jsonschema.Draft202012Validator(dict(topic.schema))
        for m in log.messages.get(topic.name, ()):
            errors = sorted(validator.iter_errors(m.data), key=lambda e: list(e.path))
            assert not errors, f"{topic.name} at {m.sim_time_s:.3f} s: {errors[0].message}"


def _decision_commands(log: FlightLog) -> list[tuple[dict[str, Any], list[dict[str, Any]]]]:
    """Each decision with the setpoint commands sent for it: the commands stamped at one simulation time form
    one setpoint, and the k-th setpoint belongs to decision k (checked: same primitive)."""
    decisions = log.payloads(topics.PLANNER_DECISION.name)
    groups: list[list[dict[str, Any]]] = []
    for c in log.payloads(topics.LINK_COMMAND.name):
        if c["command"] not in SETPOINT_COMMANDS or "track_s" in c["params"]:  # tracking updates in between
            continue
        if groups and groups[-1][0]["sim_time_s"] == c["sim_time_s"]:
            groups[-1].append(c)
        else:
            groups.append([c])
    assert len(groups) == len(decisions), f"{len(groups)} setpoints for {len(decisions)} decisions"
    pairs = list(zip(decisions, groups, strict=True))
    for d, cmds in pairs:
        assert sorted(c["command"] for c in cmds) == sorted(SETPOINT_COMMANDS), d["step"]
        assert {c["params"]["primitive"] for c in cmds} == {d["primitive"]["index"]}, d["step"]
    return pairs


def vehicle_time_at_least(states: list[LoggedMessage], wall_time_s: float, speedup: float) -> float:
    """A lower bound of the vehicle's simulation time at wall time ``wall_time_s`` (s since the epoch).

    A state recorded (publish time, wall) at p was generated at or before p, and the vehicle's clock runs
    ``speedup`` times the wall clock, so at w >= p the vehicle's time is at least sim_time + speedup (w - p).
    """
    w_ns = round(wall_time_s * 1e9)
    bounds = [s.data["sim_time_s"] + speedup * (w_ns - s.publish_time_ns) / 1e9
              for s in states if s.publish_time_ns <= w_ns]
    assert bounds, f"no telemetry recorded before wall time {wall_time_s}"
    return max(bounds)


def _check_flight(log: FlightLog, out: dict[str, Any], sim: str, steps: int, url: str | None) -> None:
    """The recording of a default-scenario flight that timed out after ``steps`` decisions."""
    assert not log.recovered, log.recovery_note
    _validate(log)
    counts = log.counts
    # The project topics (other channels, e.g. Foxglove's views, may be there too).
    assert {t.name for t in topics.TOPICS} <= set(counts), counts
    for name in (topics.PLANNER_DECISION.name, topics.PLANNER_TREE.name, topics.RULES_ROBUSTNESS.name):
        assert counts[name] == steps, (name, counts)
    for name in (topics.PLANNER_DECISION.name, topics.PLANNER_TREE.name, topics.RULES_ROBUSTNESS.name):
        assert [m["step"] for m in log.payloads(name)] == list(range(steps)), name
    commands = log.payloads(topics.LINK_COMMAND.name)
    assert all(c["result"] == "ACCEPTED" for c in commands)
    # each decision's setpoint, then while its primitive flies the heading and altitude renewed toward its path
    pairs = _decision_commands(log)
    tracking = [c for c in commands if "track_s" in c["params"]]
    assert len(commands) == 3 * steps + len(tracking) and tracking
    for c in tracking:
        assert c["command"] != "MAV_CMD_GUIDED_CHANGE_SPEED"
        (d, cmds), = [(d, cmds) for d, cmds in pairs if 0 < c["sim_time_s"] - cmds[0]["sim_time_s"] < DURATION_S]
        assert c["params"]["primitive"] == d["primitive"]["index"]
        assert c["params"]["track_s"] == pytest.approx(c["sim_time_s"] - cmds[0]["sim_time_s"], abs=0.05)

    events = log.payloads(topics.FLIGHT_EVENT.name)
    assert [e["kind"] for e in events] == [fl.EVENT_START, fl.EVENT_END]
    # The flight lasts from the first telemetry (start event) until the last primitive's end.
    decision0 = log.payloads(topics.PLANNER_DECISION.name)[0]["sim_time_s"]
    flown_s = decision0 - events[0]["sim_time_s"] + steps * DURATION_S
    assert abs(out["sim_time_s"] - flown_s) <= 1.0, (out["sim_time_s"], flown_s)
    assert events[-1]["sim_time_s"] == pytest.approx(events[0]["sim_time_s"] + flown_s, abs=0.5)
    end = events[-1]["detail"]
    assert end["result"] == "timeout" and end["steps"] == steps
    assert end["robustness"] == out["robustness_by_rule"]

    states = log.payloads(topics.VEHICLE_STATE.name)
    assert len(states) >= 0.8 * STREAM_RATE_HZ * flown_s, len(states)
    times = [s["sim_time_s"] for s in states]
    assert all(b > a for a, b in zip(times, times[1:], strict=False)), "state times not increasing"
    assert times[-1] - times[0] >= flown_s - 0.5
    for s in states:
        assert abs(s["lat_deg"] - 40.77) < 0.12 and abs(s["lon_deg"] + 79.95) < 0.15, s
        lat, lon, _ = airfield.runway_to_geodetic(s["x_m"], s["y_m"], s["alt_m_msl"])
        assert abs(float(lat) - s["lat_deg"]) < 1e-5 and abs(float(lon) - s["lon_deg"]) < 1e-5, s
    start = airfield.start_state("SW")
    first = states[0]
    dist = math.hypot(first["x_m"] - start[X], first["y_m"] - start[Y])
    assert dist <= first["airspeed_m_s"] * first["sim_time_s"] + 50.0, (dist, first)

    cfg = log.config
    assert cfg["scenario"] == "SW->R26" and cfg["sim"] == sim and cfg["max_steps"] == str(steps)
    assert cfg["rule_formulas.landing"]
    if url is not None:
        assert cfg["url"] == url


def _check_default_timeout(tmp_path: Path, sim: str, steps: int, speedup: float = 20.0) -> None:
    log_path = tmp_path / "f.mcap"
    run = _fly(tmp_path, "--sim", sim, "--speedup", f"{speedup:g}", "--max-steps", str(steps), "--json", "--log",
               str(log_path))
    assert run.returncode == 1, run.stderr
    assert "Traceback" not in run.stderr
    out = run.result
    assert out["result"] == "timeout" and out["steps"] == steps
    assert (out["start"], out["goal"]) == ("SW", "R26")
    assert Path(out["log"]) == log_path
    assert out["late_boundaries"] == 0
    assert out["satisfied"] is False and out["robustness"] == min(out["robustness_by_rule"].values())
    found = SIM_LINE.search(run.stderr)
    assert found, run.stderr
    pid, url = int(found.group(1)), found.group(2)
    # fly stopped its simulator: the process is gone and its port no longer accepts connections.
    assert _pid_gone(pid), f"simulator pid {pid} still running after fly exited"
    assert _port_closed(_port_of(url))
    _check_flight(read_flight(log_path), out, sim, steps, url)


@pytest.mark.slow
def test_a_killed_fly_takes_its_simulator_along(tmp_path: Path) -> None:
    """SIGKILL of fly alone (not its process group): the simulator it started sees itself orphaned and stops."""
    # --json: the progress lines go to stderr
    proc = _start([sys.executable, "-m", "app", "fly", "--sim", "kinematic", "--speedup", "5", "--max-steps", "50",
                   "--policy", "heuristic", "--json", "--log", str(tmp_path / "f.mcap")], tmp_path)
    pid = None
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 60.0
        while pid is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            assert line, "fly ended before it started its simulator"
            found = SIM_LINE.search(line)
            if found:
                pid = int(found.group(1))
        assert pid is not None, "fly did not report its simulator within 60 s"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5.0)
        deadline = time.monotonic() + 5.0
        while not _pid_gone(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _pid_gone(pid), f"simulator pid {pid} still running 5 s after its fly was killed"
    finally:
        _kill_group(proc)


@pytest.mark.slow
def test_fly_kinematic_times_out_and_records_everything(tmp_path: Path) -> None:
    # at speed-up 10 a primitive is 2 s of wall time: the default search (GoalGAIL, the pattern rules' stage
    # prefixes) finishes before its boundary (no "deadline" event) on a busy 2-core machine too; at 20 it did not
    _check_default_timeout(tmp_path, "kinematic", 3, speedup=10.0)


@pytest.mark.slow
def test_fly_jsbsim_times_out_and_records_everything(tmp_path: Path) -> None:
    pytest.importorskip("jsbsim")
    # JSBSim's 120 Hz model and the search share two cores: at speed-up 10 a primitive is 2 s of wall time, so the
    # default search finishes before its boundary (no "deadline" event) even on a busy machine
    _check_default_timeout(tmp_path, "jsbsim", 2, speedup=10.0)


@pytest.mark.slow
def test_fly_setpoints_follow_the_boundaries(tmp_path: Path) -> None:
    steps = 6
    log_path = tmp_path / "t.mcap"
    run = _fly(tmp_path, "--sim", "kinematic", "--speedup", "10", "--max-steps", str(steps), "--json", "--log",
               str(log_path))
    assert run.returncode == 1, run.stderr
    out = run.result
    assert out["result"] == "timeout" and out["steps"] == steps
    assert out["late_boundaries"] == 0
    log = read_flight(log_path)
    pairs = _decision_commands(log)
    assert len(pairs) == steps
    boundaries = [d["sim_time_s"] for d, _ in pairs]
    for a, b in zip(boundaries, boundaries[1:], strict=False):
        assert b - a == pytest.approx(DURATION_S, abs=1e-6)
    for d, cmds in pairs[1:]:
        for c in cmds:
            lag = c["sim_time_s"] - d["sim_time_s"]
            assert 0.0 <= lag <= MAX_SETPOINT_LAG_S, (d["step"], c["command"], lag)
    # The stamps are honest: from the wall clock, the vehicle's time when each setpoint went out (decision 0
    # included) was at most 0.5 s past its stamp, which is at most 0.5 s past the boundary (k >= 1).
    states = log.select(topics.VEHICLE_STATE.name)
    for d, cmds in pairs:
        for c in cmds:
            at_least = vehicle_time_at_least(states, c["wall_time_s"], speedup=10.0)
            assert at_least - c["sim_time_s"] <= MAX_SETPOINT_LAG_S, (d["step"], c["command"], at_least)


# --- link failures --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _simulator(tmp_path: Path, *args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``python -m sim --model kinematic --listen tcp:127.0.0.1:0 --speedup 10 ARGS`` and the URL it serves;
    killed by process group afterwards."""
    proc = _start([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                   "--speedup", "10", *args], tmp_path)
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    try:
        line = lines.get(timeout=30.0)
        assert line is not None and line.startswith("listening tcp:"), line
        yield proc, line.split(None, 1)[1].strip()
    finally:
        _kill_group(proc)


@pytest.fixture
def fly_simulator(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], str]]:
    with _simulator(tmp_path) as served:
        yield served


def _wait_for_decision(log_path: Path, proc: subprocess.Popen[str], timeout_s: float) -> int:
    """Poll the recording (written while flying) until it holds a decision; returns how many it holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if log_path.exists():
            try:
                n = read_flight(log_path, topics=topics.PLANNER_DECISION.name).counts.get(
                    topics.PLANNER_DECISION.name, 0)
            except DataError:
                n = 0
            if n:
                return n
        time.sleep(0.2)
    return 0


def _check_lost_flight(fly: subprocess.Popen[str], log_path: Path, url: str, cut: float, started: float) -> None:
    """``fly`` must end within 5 s of ``cut`` with exit 3, a plain message and a readable recording."""
    try:
        run = _finish(fly, max(cut + 5.0 - time.monotonic(), 0.1), started)
    except subprocess.TimeoutExpired:
        pytest.fail("fly was still running 5 s after the link was cut")
    assert time.monotonic() - cut <= 5.0
    assert run.returncode == 3, run.stderr
    assert "Traceback" not in run.stderr
    assert any("lost the link" in line and url in line for line in run.stderr.splitlines()), run.stderr
    out = run.result
    assert out["result"] == "link_lost" and out["steps"] >= 1
    assert Path(out["log"]) == log_path
    log = read_flight(log_path)
    assert not log.recovered, log.recovery_note  # fly finished its recording despite the lost link
    _validate(log)
    kinds = [e["kind"] for e in log.payloads(topics.FLIGHT_EVENT.name)]
    assert kinds == [fl.EVENT_START, fl.EVENT_LINK_LOST, fl.EVENT_END]
    assert log.payloads(topics.FLIGHT_EVENT.name)[-1]["detail"]["result"] == "link_lost"
    assert log.counts[topics.PLANNER_DECISION.name] == out["steps"]


@pytest.mark.slow
def test_fly_reports_a_killed_simulator_as_link_lost(
        tmp_path: Path, fly_simulator: tuple[subprocess.Popen[str], str]) -> None:
    sim, url = fly_simulator
    log_path = tmp_path / "lost.mcap"
    started = time.monotonic()
    fly = _start([sys.executable, "-m", "app", "fly", "--connect", url, "--json", "--log", str(log_path)], tmp_path)
    try:
        _wait_for_decision(log_path, fly, timeout_s=6.0)
        assert fly.poll() is None, "fly ended before the simulator was killed"
        os.kill(sim.pid, signal.SIGKILL)
        cut = time.monotonic()
        _check_lost_flight(fly, log_path, url, cut, started)
    finally:
        _kill_group(fly)


@pytest.mark.slow
def test_fly_reports_a_silent_simulator_as_link_lost(
        tmp_path: Path, fly_simulator: tuple[subprocess.Popen[str], str]) -> None:
    """A vehicle that stops answering without closing the connection (SIGSTOP): the link timeout (3 s) ends it."""
    sim, url = fly_simulator
    log_path = tmp_path / "silent.mcap"
    started = time.monotonic()
    fly = _start([sys.executable, "-m", "app", "fly", "--connect", url, "--json", "--log", str(log_path)], tmp_path)
    try:
        assert _wait_for_decision(log_path, fly, timeout_s=6.0) >= 1
        os.kill(sim.pid, signal.SIGSTOP)
        cut = time.monotonic()
        _check_lost_flight(fly, log_path, url, cut, started)
    finally:
        _kill_group(fly)


def test_fly_to_a_closed_port_exits_3_with_one_sentence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """In-process, with the connect timeout cut to 0.5 s (the command waits CONNECT_TIMEOUT_S for a vehicle that
    may still be starting; nothing here depends on how long)."""
    import app.fly
    from app.cli import main

    monkeypatch.setattr(app.fly, "CONNECT_TIMEOUT_S", 0.5)
    # A bound socket that never listens: connections to it are refused, and no one else can take the port.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        code = main(["fly", "--connect", f"tcp:127.0.0.1:{port}", "--log", str(tmp_path / "none.mcap")])
    err = capsys.readouterr().err
    assert code == 3
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(port) in lines[0], err
    assert "connection refused" in lines[0]
    assert not (tmp_path / "none.mcap").exists()


@pytest.mark.slow
def test_fly_fits_its_primitives_to_a_small_airframe_and_refuses_the_cessna_ones(tmp_path: Path) -> None:
    """A vehicle with ArduPilot's default SITL plane envelope: 70/90 kt are above its AIRSPEED_MAX."""
    envelope = ("--param", "AIRSPEED_MIN=10", "--param", "AIRSPEED_CRUISE=22", "--param", "AIRSPEED_MAX=30")
    with _simulator(tmp_path, *envelope) as (_, url):
        refused = _fly(tmp_path, "--connect", url, "--primitives", "c172", "--json", "--log", str(tmp_path / "r.mcap"))
        assert refused.returncode == 2, refused.stderr
        assert ("the Cessna 172 primitives cannot be flown by the vehicle: 90 kt (46.3 m/s) is above its "
                "AIRSPEED_MAX 30 m/s") in refused.stderr
        assert "Traceback" not in refused.stderr
        log_path = tmp_path / "fitted.mcap"
        run = _fly(tmp_path, "--connect", url, "--policy", "heuristic", "--simulations", "50", "--max-steps", "2",
                   "--json", "--log", str(log_path))
    assert run.result["result"] == "timeout" and run.result["steps"] == 2, run.stderr
    assert "primitives fitted to the vehicle: 17.1 and 22.0 m/s" in run.stderr
    log = read_flight(log_path)
    cfg = log.config
    assert cfg["primitives"] == "paper@the vehicle" and cfg["airframe.airspeed_max_m_s"] == "30.0"
    assert cfg["max_steps"] == "2"
    speeds = {round(c["params"]["airspeed_m_s"], 3) for c in log.payloads(topics.LINK_COMMAND.name)
              if c["command"] == "MAV_CMD_GUIDED_CHANGE_SPEED"}
    assert speeds and speeds <= {round(22.0 * 70.0 / 90.0, 3), 22.0}, speeds
    assert all(c["result"] == "ACCEPTED" for c in log.payloads(topics.LINK_COMMAND.name))
