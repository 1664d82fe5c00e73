"""MAVLink 2 signing (mav/signing.py): the codec rules, the vehicle that refuses what is not signed, the planner's
link, a whole signed flight over loopback, an unsigned client refused while it flies, and MAVProxy signed."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from core.errors import ConfigError, LinkError
from core.state import Setpoint
from mav.link import Link
from mav.messages import codec, pack
from mav.plane import PlaneMode
from mav.signing import (
    BAD_SIGNATURE,
    READ_ONLY_MESSAGES,
    REPLAYED,
    UNSIGNED,
    Signing,
    key_from_passphrase,
    read_key_file,
    signing_from,
    timestamp_now,
    write_key_file,
)
from mav.station import ADDED_LINK_ID, StationStream
from mav.transport import MemoryPeer
from sim.vehicle import Vehicle, initial_conditions

REPO = Path(__file__).resolve().parent.parent
KEY = key_from_passphrase("correct horse battery staple")
OTHER_KEY = key_from_passphrase("wrong passphrase")
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _mode_command(mode: PlaneMode) -> Any:
    return mavlink.MAVLink_command_long_message(1, 1, SET_MODE, 0, CUSTOM, int(mode), 0, 0, 0, 0, 0)


def _types(parser: Any, data: bytes) -> list[str]:
    return [m.get_type() for m in parser.parse_buffer(data) or []]


# --- the codec's rules ----------------------------------------------------------------------------------------


def test_a_signed_frame_is_taken_once_and_every_other_kind_is_refused_with_its_reason() -> None:
    vehicle = Signing(KEY)
    parser = vehicle.arm(codec(1, 1))
    gcs = Signing(KEY, link_id=3).arm(codec(255, 190))
    frame = pack(gcs, _mode_command(PlaneMode.GUIDED))
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and frame[-13] == 3  # signed, as link 3
    assert _types(parser, frame) == ["COMMAND_LONG"]
    assert _types(parser, frame) == ["BAD_DATA"]  # the same frame again: a replay
    assert _types(vehicle.arm(codec(1, 1)), frame) == ["BAD_DATA"]  # replayed on another connection too
    assert vehicle.refused == {REPLAYED: 2}
    assert _types(parser, pack(codec(255, 190), _mode_command(PlaneMode.LOITER))) == ["BAD_DATA"]
    assert vehicle.last_refused == ("COMMAND_LONG", UNSIGNED, None)
    wrong = Signing(OTHER_KEY).arm(codec(255, 190))
    assert _types(parser, pack(wrong, _mode_command(PlaneMode.LOITER))) == ["BAD_DATA"]
    assert vehicle.last_refused == ("COMMAND_LONG", BAD_SIGNATURE, (255, 190))
    assert vehicle.refused == {REPLAYED: 2, UNSIGNED: 1, BAD_SIGNATURE: 1}
    assert _types(parser, pack(gcs, _mode_command(PlaneMode.GUIDED))) == ["COMMAND_LONG"]  # the next one is fine


def test_a_new_stream_may_start_at_most_a_minute_behind_and_a_forged_future_stamp_changes_nothing() -> None:
    vehicle = Signing(KEY)
    parser = vehicle.arm(codec(1, 1))
    for behind_s, taken in ((3600.0, False), (70.0, False), (50.0, True)):
        old = Signing(KEY, link_id=int(behind_s) % 250, clock=lambda b=behind_s: time.time() - b).arm(codec(255, 190))
        assert (_types(parser, pack(old, _mode_command(PlaneMode.GUIDED))) == ["COMMAND_LONG"]) is taken, behind_s
    gcs = Signing(KEY, link_id=7).arm(codec(255, 190))
    assert _types(parser, pack(gcs, _mode_command(PlaneMode.GUIDED))) == ["COMMAND_LONG"]
    # An attacker without the key rewrites a real frame's timestamp far ahead: the signature no longer matches, so
    # the stream's timestamp must not move (pymavlink's own check would lock the real sender out here).
    forged = bytearray(pack(gcs, _mode_command(PlaneMode.LOITER)))
    forged[-12:-6] = (2**47).to_bytes(6, "little")
    assert _types(parser, bytes(forged)) == ["BAD_DATA"]
    assert _types(parser, pack(gcs, _mode_command(PlaneMode.GUIDED))) == ["COMMAND_LONG"]


def test_read_only_messages_may_be_allowed_unsigned_but_never_a_command() -> None:
    vehicle = Signing(KEY, allow_unsigned=READ_ONLY_MESSAGES)
    parser = vehicle.arm(codec(1, 1))
    plain = codec(255, 190)
    assert _types(parser, pack(plain, mavlink.MAVLink_param_request_list_message(1, 1))) == ["PARAM_REQUEST_LIST"]
    assert _types(parser, pack(plain, mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))) == ["HEARTBEAT"]
    assert _types(parser, pack(plain, _mode_command(PlaneMode.GUIDED))) == ["BAD_DATA"]
    set_param = mavlink.MAVLink_param_set_message(1, 1, b"AIRSPEED_MAX", 99.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert _types(parser, pack(plain, set_param)) == ["BAD_DATA"]
    assert vehicle.refused == {UNSIGNED: 2}
    assert mavlink.MAVLINK_MSG_ID_SET_MODE not in READ_ONLY_MESSAGES


def test_keys_from_passphrases_and_files(tmp_path: Path) -> None:
    # MAVProxy's `signing setup` key: the SHA-256 of the passphrase
    assert key_from_passphrase("abc") == hashlib.sha256(b"abc").digest()
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert read_key_file(raw) == KEY
    hexed = tmp_path / "hex.key"
    write_key_file(hexed, KEY)
    assert read_key_file(hexed) == KEY and (hexed.stat().st_mode & 0o777) == 0o600
    for bad in (b"", b"short", b"z" * 64, KEY + b"\x00"):
        (tmp_path / "bad.key").write_bytes(bad)
        with pytest.raises(ConfigError, match="32 raw bytes or 64 hexadecimal digits"):
            read_key_file(tmp_path / "bad.key")
    with pytest.raises(ConfigError, match="cannot read the signing key"):
        read_key_file(tmp_path / "missing.key")
    with pytest.raises(ConfigError, match="not both"):
        signing_from(hexed, "also a passphrase")
    with pytest.raises(ConfigError, match="empty"):
        signing_from(None, "")
    assert signing_from(None, None) is None
    with pytest.raises(ConfigError):
        Signing(b"x" * 31)
    assert abs(timestamp_now(1420070400.0 + 1.0) - 100_000) <= 1  # 10 us units since 2015-01-01


# --- the vehicle ----------------------------------------------------------------------------------------------


def _signed_vehicle(backend: Any, allow: frozenset[int] = frozenset()) -> tuple[Vehicle, MemoryPeer]:
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(backend, initial, setpoint, listen="tcp:127.0.0.1:0",
                      signing=Signing(KEY, allow_unsigned=allow))
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    return vehicle, peer


def test_the_vehicle_obeys_signed_commands_only_and_says_what_it_refused(
        vehicle_stub_backend: Any) -> None:
    vehicle, peer = _signed_vehicle(vehicle_stub_backend())
    gcs = Signing(KEY, link_id=1)
    reader = gcs.arm(codec(255, 190))
    plain, wrong = codec(255, 190), Signing(OTHER_KEY).arm(codec(255, 190))
    signed = gcs.arm(codec(255, 190))

    vehicle.feed(peer, pack(plain, _mode_command(PlaneMode.GUIDED)))
    vehicle.feed(peer, pack(wrong, _mode_command(PlaneMode.GUIDED)))
    vehicle.feed(peer, pack(plain, mavlink.MAVLink_set_mode_message(1, CUSTOM, int(PlaneMode.GUIDED))))
    vehicle.advance(60)
    assert vehicle.mode == PlaneMode.FBWA
    out = [m for m in reader.parse_buffer(peer.take()) or [] if m.get_type() != "BAD_DATA"]
    assert out and gcs.refused_total == 0, "everything the vehicle sends is signed with the key"
    assert not [m for m in out if m.get_type() == "COMMAND_ACK"], "a refused command gets no answer"
    notes = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert notes == ["Signing: refused 3: last SET_MODE, unsigned"], notes
    assert vehicle.endpoint.signing is not None
    assert vehicle.endpoint.signing.refused == {UNSIGNED: 2, BAD_SIGNATURE: 1}

    guided = pack(signed, _mode_command(PlaneMode.GUIDED))
    vehicle.feed(peer, guided)
    vehicle.feed(peer, pack(signed, _mode_command(PlaneMode.LOITER)))
    vehicle.feed(peer, guided)  # a replay of the GUIDED command must not switch it back
    vehicle.advance(60)
    acks = [(m.command, m.result) for m in reader.parse_buffer(peer.take()) or [] if m.get_type() == "COMMAND_ACK"]
    assert acks == [(SET_MODE, mavlink.MAV_RESULT_ACCEPTED)] * 2
    assert vehicle.mode == PlaneMode.LOITER
    assert vehicle.endpoint.signing.refused[REPLAYED] == 1


def test_unsigned_read_only_requests_are_answered_when_allowed(vehicle_stub_backend: Any) -> None:
    vehicle, peer = _signed_vehicle(vehicle_stub_backend(), READ_ONLY_MESSAGES)
    plain = codec(255, 190)
    vehicle.feed(peer, pack(plain, mavlink.MAVLink_param_request_read_message(1, 1, b"AIRSPEED_MAX", -1)))
    vehicle.feed(peer, pack(plain, _mode_command(PlaneMode.GUIDED)))
    got = [m for m in codec(255, 190).parse_buffer(peer.take()) or [] if m.get_type() != "BAD_DATA"]
    assert [m.param_id for m in got if m.get_type() == "PARAM_VALUE"] == ["AIRSPEED_MAX"]
    assert not [m for m in got if m.get_type() == "COMMAND_ACK"] and vehicle.mode == PlaneMode.FBWA


class _StationSink:
    """Stands in for the station Link: keeps what is sent."""

    name = "station"

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def send_bytes(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def test_what_the_bridge_adds_for_a_station_is_signed_as_a_stream_of_its_own() -> None:
    sink = _StationSink()
    stream = StationStream(sink, (1, 1), signing=Signing(KEY))  # type: ignore[arg-type]
    vehicle = Signing(KEY).arm(codec(1, 1))  # the vehicle signs as link 0 under the same ids
    try:
        hud = pack(vehicle, mavlink.MAVLink_vfr_hud_message(30.0, 31.0, 90, 10, 600.0, 1.0))
        stream.forward(codec(9, 9).decode(bytearray(hud)))
        stream.send(mavlink.MAVLink_statustext_message(6, b"ours", 0, 0))
        stream.forward(codec(9, 9).decode(bytearray(pack(vehicle, mavlink.MAVLink_vfr_hud_message(
            30.0, 31.0, 90, 10, 601.0, 1.0)))))
        assert stream.flush(2.0)
    finally:
        stream.close()
    station = Signing(KEY)
    parser = station.arm(codec(255, 190))
    got = [m for f in sink.frames for m in parser.parse_buffer(f) or []]
    assert [m.get_type() for m in got] == ["VFR_HUD", "STATUSTEXT", "VFR_HUD"], station.refused
    assert sink.frames[0] == hud  # forwarded byte for byte
    assert [f[-13] for f in sink.frames] == [0, ADDED_LINK_ID, 0]


# --- over loopback: the planner's link, a whole signed flight, an intruder ---------------------------------------


def _start_sim(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen[str], str]:
    """``python -m sim`` on an ephemeral loopback port (its stderr in tmp_path/sim.err); returns it and its URL."""
    err = (tmp_path / "sim.err").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                             "--start", "W", "--speedup", "20", "--seed", "1", *extra],
                            stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
    err.close()
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    try:
        line = lines.get(timeout=30.0)
    except queue.Empty:
        proc.kill()
        pytest.fail("python -m sim printed no 'listening' line within 30 s")
    assert line.startswith("listening "), line
    return proc, line.split()[1].strip()


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10.0)


@pytest.mark.slow
def test_a_signed_flight_flies_while_an_unsigned_or_wrong_key_client_is_refused(tmp_path: Path) -> None:
    key_file = tmp_path / "key"
    write_key_file(key_file, KEY)
    sim, url = _start_sim(tmp_path, "--signing-key", str(key_file))
    fly: subprocess.Popen[str] | None = None
    try:
        with Link.open(url, timeout_s=10.0, signing=Signing(OTHER_KEY)) as wrong:
            with pytest.raises(LinkError, match="frames refused by signing: .*bad signature.*same key"):
                wrong.wait_heartbeat(timeout_s=2.0)
        fly = subprocess.Popen([sys.executable, "-m", "app", "fly", "--connect", url, "--start", "W", "--goal",
                                "R26", "--policy", "heuristic", "--simulations", "30", "--max-steps", "4",
                                "--signing-passphrase", "correct horse battery staple", "--json",
                                "--log", str(tmp_path / "signed.mcap")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        with Link.open(url, timeout_s=10.0) as intruder:  # no key: it hears the (signed) vehicle ...
            intruder.wait_heartbeat(timeout_s=10.0)
            deadline = time.monotonic() + 30.0
            while intruder.latest() is None or intruder.latest().mode != "GUIDED":  # type: ignore[union-attr]
                assert time.monotonic() < deadline, "the signed flight never switched the vehicle to GUIDED"
                intruder.request_streams(4.0)
                time.sleep(0.2)
            # ... but its mode change and setpoints are refused without an answer, and the flight goes on
            with pytest.raises(LinkError, match="did not answer the change to mode LOITER.*signs its frames"):
                intruder.set_mode("LOITER", timeout_s=1.0)
            results = intruder.send_setpoint(Setpoint(airspeed_m_s=40.0, alt_m_msl=900.0, climb_rate_m_s=2.0,
                                                      heading_deg=0.0), timeout_s=1.0)
            assert [r.result for r in results] == ["TIMEOUT"] * 3
            assert intruder.latest().mode == "GUIDED"  # type: ignore[union-attr]
        out, err = fly.communicate(timeout=180.0)
        assert fly.returncode == 1, err[-2000:]  # a timeout after 4 decisions: not reached, but flown to the end
        result = json.loads(out.strip().splitlines()[-1])
        assert (result["result"], result["steps"]) == ("timeout", 4), result
    finally:
        if fly is not None and fly.poll() is None:
            fly.kill()
            fly.wait(timeout=10.0)
        _stop(sim)
    assert "signing: refused" in (tmp_path / "sim.err").read_text()


@pytest.mark.slow
def test_fly_starts_its_simulator_signed_and_flies_it(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "app", "fly", "--sim", "kinematic", "--speedup", "40",
                           "--policy", "heuristic", "--simulations", "30", "--max-steps", "3",
                           "--signing-passphrase", "correct horse battery staple", "--json",
                           "--log", str(tmp_path / "f.mcap")],
                          capture_output=True, text=True, cwd=REPO, timeout=180.0)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (result["result"], result["steps"]) == ("timeout", 3), proc.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_with_the_passphrase_commands_the_signed_vehicle(tmp_path: Path) -> None:
    sim, url = _start_sim(tmp_path, "--signing-passphrase", "staple42")  # MAVProxy splits arguments at spaces
    home = tmp_path / "home"
    home.mkdir()
    mavproxy: subprocess.Popen[str] | None = None
    try:
        mavproxy = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={url}", "--non-interactive",
             f"--state-basedir={tmp_path / 'state'}", f"--logfile={tmp_path / 'f.tlog'}",
             "--cmd=set param_ftp 0;signing key staple42;repeat add 1 mode GUIDED"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
            env=dict(os.environ, HOME=str(home)))
        with Link.open(url, timeout_s=10.0, signing=Signing(key_from_passphrase("staple42"), link_id=9)) as watcher:
            watcher.wait_heartbeat(timeout_s=10.0)
            deadline = time.monotonic() + 40.0
            while True:
                watcher.request_streams(4.0)
                state = watcher.latest()
                if state is not None and state.mode == "GUIDED":
                    break
                assert time.monotonic() < deadline, "MAVProxy's signed mode change never reached the vehicle"
                time.sleep(0.5)
    finally:
        if mavproxy is not None:
            mavproxy.terminate()
            try:
                mavproxy.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                mavproxy.kill()
        _stop(sim)


def test_an_unsigned_heartbeat_never_keeps_the_failsafe_away_and_stream_rates_need_a_signature(
        vehicle_stub_backend: Any) -> None:
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(vehicle_stub_backend(), initial, setpoint, listen="tcp:127.0.0.1:0", mode=PlaneMode.GUIDED,
                      signing=Signing(KEY, allow_unsigned=READ_ONLY_MESSAGES),
                      params={"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1, "FS_LONG_TIMEOUT": 5})
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    signed, plain = Signing(KEY, link_id=2).arm(codec(255, 190)), codec(255, 190)
    beat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    vehicle.feed(peer, pack(signed, beat))
    for _ in range(8):  # an impostor's unsigned heartbeats, 1 Hz
        vehicle.feed(peer, pack(plain, beat))
        vehicle.advance(50)
    assert vehicle.mode == PlaneMode.RTL, "unsigned heartbeats kept the failsafe away"
    stop_all = mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0)
    vehicle.feed(peer, pack(plain, stop_all))
    peer.take()
    vehicle.advance(50)
    kinds = {m.get_type() for m in signed.parse_buffer(peer.take()) or []}
    assert "GLOBAL_POSITION_INT" in kinds, "an unsigned REQUEST_DATA_STREAM stopped the telemetry"


def test_the_vehicle_sends_with_the_newest_timestamp_it_took() -> None:
    ahead = Signing(KEY, link_id=4, clock=lambda: time.time() + 120.0)  # a station whose clock runs 2 min ahead
    vehicle = Signing(KEY)
    vehicle.arm(codec(1, 1)).parse_buffer(pack(ahead.arm(codec(255, 190)), _mode_command(PlaneMode.GUIDED)))
    assert vehicle.now() >= timestamp_now(time.time() + 119.0)
    # ... so the station, which refuses new streams more than a minute behind its clock, takes the vehicle's frames
    station = Signing(KEY, clock=lambda: time.time() + 120.0)
    out = pack(vehicle.arm(codec(1, 1)), mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3))
    assert _types(station.arm(codec(255, 190)), out) == ["HEARTBEAT"]


def test_signing_refuses_udp_listen_urls(vehicle_stub_backend: Any) -> None:
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    with pytest.raises(ConfigError, match="signing needs TCP listen URLs"):
        Vehicle(vehicle_stub_backend(), initial, setpoint, listen="udpin:127.0.0.1:0", signing=Signing(KEY))
