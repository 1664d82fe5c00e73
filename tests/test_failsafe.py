"""ArduPlane's ground-station heartbeat failsafe in the simulated vehicle (mav/endpoint.py): in memory on the
vehicle's clock, then a planner killed with SIGKILL in GUIDED."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.errors import ConfigError
from mav.link import Link
from mav.messages import codec, pack
from mav.plane import PlaneMode
from mav.transport import MemoryPeer
from sim.vehicle import Vehicle, initial_conditions

REPO = Path(__file__).resolve().parent.parent
TICK_HZ = 50


def _vehicle(backend: Any, **params: float) -> tuple[Vehicle, MemoryPeer]:
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(backend, initial, setpoint, listen="tcp:127.0.0.1:0", mode=PlaneMode.GUIDED,
                      tick_hz=TICK_HZ, params=params)
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    return vehicle, peer


def _gcs_heartbeat(system: int = 255) -> bytes:
    return pack(codec(system, 190), mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                                                     mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))


def _texts(peer: MemoryPeer) -> list[str]:
    return [m.text for m in codec(255, 190).parse_buffer(peer.take()) or [] if m.get_type() == "STATUSTEXT"]


def _seconds(vehicle: Vehicle, seconds: float) -> None:
    vehicle.advance(round(seconds * TICK_HZ))


def test_a_silent_ground_station_sends_guided_to_rtl_after_the_long_timeout_and_back_clears_it(
        vehicle_stub_backend: Any) -> None:
    vehicle, peer = _vehicle(vehicle_stub_backend(), FS_GCS_ENABL=1, FS_LONG_ACTN=1, FS_LONG_TIMEOUT=5)
    vehicle.feed(peer, _gcs_heartbeat())
    heard = vehicle.sim_time_s
    while vehicle.mode == PlaneMode.GUIDED:
        vehicle.advance()
        assert vehicle.sim_time_s < heard + 6.0, "no failsafe within FS_LONG_TIMEOUT + 1 s"
    assert vehicle.mode == PlaneMode.RTL
    assert 5.0 < vehicle.sim_time_s - heard <= 5.0 + 2.0 / TICK_HZ
    assert _texts(peer) == ["GCS Failsafe On: switched to RTL"]
    _seconds(vehicle, 3)
    assert _texts(peer) == [], "announced once"
    vehicle.feed(peer, _gcs_heartbeat())
    vehicle.advance()
    assert _texts(peer) == ["GCS Failsafe Cleared"] and vehicle.mode == PlaneMode.RTL  # the mode stays


def test_the_failsafe_follows_the_parameters(vehicle_stub_backend: Any) -> None:
    # FS_LONG_ACTN 0: GUIDED flies on (the failsafe is still declared)
    vehicle, peer = _vehicle(vehicle_stub_backend(), FS_GCS_ENABL=1, FS_LONG_ACTN=0, FS_LONG_TIMEOUT=2)
    vehicle.feed(peer, _gcs_heartbeat())
    _seconds(vehicle, 3)
    assert vehicle.mode == PlaneMode.GUIDED and _texts(peer) == ["GCS Failsafe On: switched to GUIDED"]
    # off (ArduPlane's default), a station that was never heard, or another system's heartbeats: nothing
    for params, beats in (({"FS_GCS_ENABL": 0}, [255]), ({"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1}, []),
                          ({"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1}, [200]),
                          ({"FS_GCS_ENABL": 3, "FS_LONG_ACTN": 1}, [255])):  # 3: in AUTO only
        vehicle, peer = _vehicle(vehicle_stub_backend(), **params)
        for system in beats:
            vehicle.feed(peer, _gcs_heartbeat(system))
        _seconds(vehicle, 8)
        assert vehicle.mode == PlaneMode.GUIDED and _texts(peer) == [], params
    # LOITER switches to RTL whatever FS_LONG_ACTN says, as ArduPlane's long failsafe does
    vehicle, peer = _vehicle(vehicle_stub_backend(), FS_GCS_ENABL=1, FS_LONG_ACTN=0, FS_LONG_TIMEOUT=2)
    loiter = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PlaneMode.LOITER,
                                                  0, 0, 0, 0, 0)
    vehicle.feed(peer, _gcs_heartbeat() + pack(codec(255, 190), loiter))
    _seconds(vehicle, 3)
    assert vehicle.mode == PlaneMode.RTL


def test_the_failsafe_parameters_are_read_and_set_over_mavlink_and_checked(vehicle_stub_backend: Any) -> None:
    vehicle, peer = _vehicle(vehicle_stub_backend())
    gcs = codec(255, 190)
    for name, value in (("FS_GCS_ENABL", 1.0), ("FS_LONG_TIMEOUT", 3.0), ("FS_LONG_ACTN", 1.0),
                        ("FS_LONG_ACTN", 9.0)):
        vehicle.feed(peer, pack(gcs, mavlink.MAVLink_param_set_message(1, 1, name.encode(), value,
                                                                       mavlink.MAV_PARAM_TYPE_INT16)))
    values = [(m.param_id, m.param_value) for m in gcs.parse_buffer(peer.take()) or []
              if m.get_type() == "PARAM_VALUE"]
    assert values == [("FS_GCS_ENABL", 1.0), ("FS_LONG_TIMEOUT", 3.0), ("FS_LONG_ACTN", 1.0),
                      ("FS_LONG_ACTN", 1.0)]  # 9 is refused: the value in force is answered
    with pytest.raises(ConfigError, match="FS_LONG_ACTN cannot be set to 9"):
        _vehicle(vehicle_stub_backend(), FS_LONG_ACTN=9)
    with pytest.raises(ConfigError, match="no parameter 'FS_NOPE'"):
        _vehicle(vehicle_stub_backend(), FS_NOPE=1)


@pytest.mark.slow
def test_a_killed_planner_leaves_the_vehicle_in_its_failsafe_action_within_the_timeout(tmp_path: Path) -> None:
    err = (tmp_path / "sim.err").open("w")
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                            "--start", "W", "--param", "FS_GCS_ENABL=1", "--param", "FS_LONG_ACTN=1"],
                           stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
    err.close()
    fly: subprocess.Popen[str] | None = None
    lines: queue.Queue[str] = queue.Queue()
    assert sim.stdout is not None
    threading.Thread(target=lambda: [lines.put(x) for x in sim.stdout], daemon=True).start()  # type: ignore[union-attr]
    try:
        url = lines.get(timeout=30.0).split()[1]
        fly = subprocess.Popen([sys.executable, "-m", "app", "fly", "--connect", url, "--start", "W", "--goal",
                                "R26", "--policy", "heuristic", "--simulations", "30",
                                "--log", str(tmp_path / "f.mcap")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
        # The watcher sends no heartbeat of its own: it must not keep the failsafe away.
        with Link.open(url, timeout_s=10.0, heartbeat_hz=0, source_component=191) as watcher:
            watcher.wait_heartbeat(timeout_s=10.0)
            deadline = time.monotonic() + 60.0
            while (s := watcher.latest()) is None or s.mode != "GUIDED" or s.sim_time_s < 5.0:
                assert time.monotonic() < deadline, "the planner never flew the vehicle in GUIDED"
                watcher.request_streams(10.0)
                time.sleep(0.2)
            os.kill(fly.pid, signal.SIGKILL)
            fly.wait(timeout=10.0)
            killed_at = watcher.wait_state(timeout_s=5.0).sim_time_s
            while (s := watcher.wait_state(min_sim_time_s=killed_at, timeout_s=5.0)).mode == "GUIDED":
                assert s.sim_time_s < killed_at + 5.0 + 1.0 + 0.5, "no failsafe within FS_LONG_TIMEOUT + 1 s"
                watcher.drain_states()
                time.sleep(0.05)
            assert s.mode == "RTL", s.mode
            # its last heartbeat came at most 1 s (wall, speed-up 1) before the kill
            assert killed_at + 5.0 - 1.5 <= s.sim_time_s <= killed_at + 5.0 + 1.0 + 0.5
    finally:
        if fly is not None and fly.poll() is None:
            fly.kill()
            fly.wait(timeout=10.0)
        sim.terminate()
        sim.wait(timeout=10.0)
    assert "GCS Failsafe On: switched to RTL" in (tmp_path / "sim.err").read_text()
