"""A real ground station against ``python -m sim``: MAVProxy connects, switches to GUIDED, logs telemetry.

The check reads MAVProxy's own telemetry log (.tlog: 8-byte big-endian microsecond stamp + one MAVLink frame
per record) with pymavlink's codec: the vehicle must appear at KBTP, in GUIDED, and MAVProxy must have fetched
its parameters and mission list.
"""

from __future__ import annotations

import importlib.util
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield

REPO = Path(__file__).resolve().parent.parent
#: Wall seconds the whole exchange may take before the test fails.
DEADLINE_S = 40.0


def read_tlog(path: Path) -> list[tuple[int, Any]]:
    """(time_us, message) for every complete, valid record of a tlog; a torn last record is ignored."""
    data = path.read_bytes()
    mav = mavlink.MAVLink(None)
    out: list[tuple[int, Any]] = []
    i = 0
    while i + 11 <= len(data):
        (stamp,) = struct.unpack(">Q", data[i : i + 8])
        j = i + 8
        if data[j] == mavlink.PROTOCOL_MARKER_V2:
            n = mavlink.HEADER_LEN_V2 + data[j + 1] + 2
            if data[j + 2] & mavlink.MAVLINK_IFLAG_SIGNED:
                n += mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
        elif data[j] == mavlink.PROTOCOL_MARKER_V1:
            n = mavlink.HEADER_LEN_V1 + data[j + 1] + 2
        else:
            break  # not a record boundary: stop rather than guess
        if j + n > len(data):
            break
        try:
            out.append((stamp, mav.decode(bytearray(data[j : j + n]))))
        except mavlink.MAVError:
            pass
        i = j + n
    return out


def _lines(stream: IO[str], sink: queue.Queue[str]) -> None:
    for line in stream:
        sink.put(line)


def _stop(proc: subprocess.Popen[Any]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait(timeout=10.0)


def _serve(*args: str) -> tuple[subprocess.Popen[str], str]:
    """``python -m sim --model kinematic --listen tcp:127.0.0.1:0 ARGS``: the process and the URL it serves."""
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0", *args],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    assert sim.stdout is not None
    sim_lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_lines, args=(sim.stdout, sim_lines), daemon=True).start()
    try:
        line = sim_lines.get(timeout=15.0).strip()
    except queue.Empty:
        _stop(sim)
        pytest.fail("python -m sim printed no 'listening' line within 15 s")
    assert line.startswith("listening tcp:127.0.0.1:"), line
    return sim, line.split()[1]


def _mavproxy(url: str, tmp_path: Path, tlog: Path, commands: str) -> tuple[subprocess.Popen[str], queue.Queue[str]]:
    """MAVProxy on ``url``, non-interactive, running ``commands`` (its --cmd), logging to ``tlog``, with a home of
    its own under ``tmp_path``: the process and a queue of its output lines."""
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    mavproxy = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={url}", "--non-interactive",
         f"--state-basedir={tmp_path / 'state'}", f"--logfile={tlog}", f"--cmd={commands}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
        env=dict(os.environ, HOME=str(home)))
    assert mavproxy.stdout is not None
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_lines, args=(mavproxy.stdout, lines), daemon=True).start()
    return mavproxy, lines


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_sees_guided_vehicle_at_kbtp(tmp_path: Path) -> None:
    tlog = tmp_path / "flight.tlog"
    sim, url = _serve("--start", "R08")
    mavproxy: subprocess.Popen[Any] | None = None
    try:
        # The vehicle has no MAVFTP: fetch parameters with PARAM_REQUEST_LIST at once instead of after MAVProxy's
        # FTP timeout. Until the first HEARTBEAT MAVProxy does not know the vehicle's modes: repeat the mode
        # command until it does.
        mavproxy, mp_lines = _mavproxy(url, tmp_path, tlog, "set param_ftp 0;repeat add 1 mode GUIDED;wp list")

        deadline = time.monotonic() + DEADLINE_S
        found: dict[str, Any] = {}
        while time.monotonic() < deadline and len(found) < 4:
            time.sleep(0.5)
            assert sim.poll() is None, "python -m sim died"
            if not tlog.exists():
                continue
            for _, m in read_tlog(tlog):
                if m.get_srcSystem() != 1:
                    continue  # MAVProxy logs what it sends, too
                kind = m.get_type()
                if kind == "HEARTBEAT" and m.custom_mode == mavlink.PLANE_MODE_GUIDED:
                    found["guided"] = m
                elif kind == "GLOBAL_POSITION_INT" and "guided" in found:
                    found["position"] = m
                elif kind == "PARAM_VALUE":
                    found["param"] = m
                elif kind == "MISSION_COUNT":
                    found["mission"] = m
        output = "".join(iter_queue(mp_lines))
        assert set(found) == {"guided", "position", "param", "mission"}, (sorted(found), output[-2000:])

        hb = found["guided"]
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        pos = found["position"]
        assert abs(pos.lat / 1e7 - airfield.THRESHOLD_08_LAT_DEG) < 0.01, pos.lat
        assert abs(pos.lon / 1e7 - airfield.THRESHOLD_08_LON_DEG) < 0.02, pos.lon
        assert 0 < pos.relative_alt < 300_000  # just after takeoff, climbing
        assert "Mode GUIDED" in output or "GUIDED>" in output
    finally:
        if mavproxy is not None:
            _stop(mavproxy)
        assert _stop(sim) == 0


def iter_queue(q: queue.Queue[str]) -> list[str]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_adsb_module_sees_the_traffic(tmp_path: Path) -> None:
    """``python -m sim --traffic 2``: MAVProxy's own adsb module decodes both aircraft's ADSB_VEHICLE (its ``adsb
    status`` counts two, one per ICAO address; its per-aircraft lines need a distance this MAVProxy never computes)
    and ``status ADSB_VEHICLE`` shows the last report decoded, with its callsign."""
    sim, url = _serve("--start", "R08", "--traffic", "2", "--seed", "1", "--speedup", "5")
    mavproxy: subprocess.Popen[Any] | None = None
    try:
        mavproxy, mp_lines = _mavproxy(url, tmp_path, tmp_path / "flight.tlog",
                                       "set param_ftp 0;module load adsb;repeat add 2 adsb status;"
                                       "repeat add 1 status ADSB_VEHICLE")
        deadline = time.monotonic() + DEADLINE_S
        output = ""
        # the count is per ICAO address; status shows the last report decoded (the second aircraft's, sent last)
        want = {"total threat count: 2", "ICAO_address : 10485761", "callsign : TFC2", "squawk : 1200"}
        while time.monotonic() < deadline and not all(w in output for w in want):
            time.sleep(0.5)
            assert sim.poll() is None, "python -m sim died"
            output += "".join(iter_queue(mp_lines))
        assert all(w in output for w in want), output[-2000:]
    finally:
        if mavproxy is not None:
            _stop(mavproxy)
        assert _stop(sim) == 0
