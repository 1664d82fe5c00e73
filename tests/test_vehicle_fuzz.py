"""Fuzzing the vehicle (sim/vehicle.py, mav/endpoint.py) over loopback TCP and in memory: random bytes, broken
frames and random valid messages.

Afterwards it must still serve heartbeats and answer valid commands, and its loop must not have failed.
Seeds are fixed, so a failure reproduces.
"""

from __future__ import annotations

import math
import random
import string
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mav.params import default_params
from mav.plane import PlaneMode

Serve = Callable[..., Any]
Connect = Callable[[str], Any]

#: The whole fuzz run must finish within this many wall seconds.
FUZZ_BUDGET_S = 30.0
N_RANDOM_STRINGS = 3000
N_BROKEN_FRAMES = 1000
N_RANDOM_MESSAGES = 3000

#: Messages the vehicle answers: most random messages are drawn from these, so the handlers get exercised.
HANDLED = (
    "COMMAND_LONG",
    "COMMAND_INT",
    "SET_MODE",
    "REQUEST_DATA_STREAM",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "MISSION_REQUEST_LIST",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_CLEAR_ALL",
)
COMMANDS = (
    mavlink.MAV_CMD_GUIDED_CHANGE_SPEED,
    mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE,
    mavlink.MAV_CMD_GUIDED_CHANGE_HEADING,
    mavlink.MAV_CMD_DO_SET_MODE,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_GET_HOME_POSITION,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,  # never with the force value: refused (FAILED), the flight goes on
)
PARAM_NAMES = tuple(p.name for p in default_params(1, 1.0))
CLASSES = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}


def _random_float(rng: random.Random) -> float:
    return rng.choice(
        (
            math.nan,
            math.inf,
            -math.inf,
            0.0,
            -1.0,
            1.0,
            rng.uniform(-2.0, 2.0),
            rng.uniform(-400.0, 400.0),
            rng.uniform(-1e7, 1e7),
            float(rng.randint(0, 6000)),
            3.4e38,
        )
    )


def _random_scalar(ftype: str, rng: random.Random) -> float | int:
    base = ftype.removesuffix("_mavlink_version")
    if base in ("float", "double"):
        return _random_float(rng)
    bits = int(base.removeprefix("u").removeprefix("int").removesuffix("_t"))
    if base.startswith("u"):
        return rng.choice((0, 1, 2, rng.randrange(1 << bits), (1 << bits) - 1))
    half = 1 << (bits - 1)
    return rng.choice((0, 1, -1, rng.randrange(-half, half), half - 1, -half))


def _random_message(rng: random.Random) -> Any:
    name = rng.choice(HANDLED) if rng.random() < 0.7 else rng.choice(tuple(CLASSES))
    cls = CLASSES[name]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values: list[Any] = []
    for field, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[field]
        if ftype == "char":
            if field == "param_id" and rng.random() < 0.5:
                values.append(rng.choice(PARAM_NAMES).encode())
            else:
                size = rng.randint(0, max(n, 1))
                values.append("".join(rng.choice(string.printable) for _ in range(size)).encode()[:n])
        elif n:
            values.append([_random_scalar(ftype, rng) for _ in range(n)])
        elif field == "target_system" and rng.random() < 0.7:
            values.append(1)
        elif field == "target_component" and rng.random() < 0.7:
            values.append(rng.choice((0, 1)))
        elif field == "command" and rng.random() < 0.7:
            values.append(rng.choice(COMMANDS))
        elif field == "param2" and rng.random() < 0.2:
            values.append(float(rng.choice(tuple(PlaneMode))))
        elif field == "custom_mode" and rng.random() < 0.5:
            values.append(int(rng.choice(tuple(PlaneMode))))
        else:
            values.append(_random_scalar(ftype, rng))
    return cls(*values)


def _random_bytes(rng: random.Random) -> bytes:
    data = bytearray(rng.randbytes(rng.randint(0, 200)))
    if data and rng.random() < 0.5:
        data[0] = rng.choice((0xFD, 0xFE))  # a frame start with a random length: a truncated frame
    return bytes(data)


def _packed(rng: random.Random, gcs: mavlink.MAVLink) -> bytes:
    """A random message that the encoder accepts, as MAVLink 2 (or now and then MAVLink 1) bytes."""
    while True:
        msg = _random_message(rng)
        try:
            return bytes(msg.pack(gcs, force_mavlink1=msg.id < 256 and rng.random() < 0.2))
        except Exception:  # a value the encoder itself refuses: draw again
            continue


def _broken_frame(rng: random.Random, gcs: mavlink.MAVLink) -> bytes:
    frame = bytearray(_packed(rng, gcs))
    kind = rng.randrange(3)
    if kind == 0:  # bad CRC or corrupted header/payload
        i = rng.randrange(len(frame))
        frame[i] ^= rng.randint(1, 255)
    elif kind == 1:  # truncated
        del frame[rng.randint(1, len(frame) - 1) :]
    else:  # duplicated header bytes
        frame = frame[:3] + frame
    return bytes(frame)


def test_fuzz_keeps_serving(vehicle_serve: Serve, vehicle_connect: Connect) -> None:
    vehicle = vehicle_serve(speedup=10.0)
    client = vehicle_connect(vehicle.url)
    assert client.recv_match("HEARTBEAT") is not None
    rng = random.Random(20240611)
    t0 = time.monotonic()
    for _ in range(N_RANDOM_STRINGS):
        client.send_bytes(_random_bytes(rng))
    for _ in range(N_BROKEN_FRAMES):
        client.send_bytes(_broken_frame(rng, client.mav))
    for _ in range(N_RANDOM_MESSAGES):
        client.send_bytes(_packed(rng, client.mav))
    assert time.monotonic() - t0 < FUZZ_BUDGET_S

    # A partial frame may still be pending in the vehicle's parser: 300 zero bytes complete and flush it.
    client.send_bytes(b"\x00" * 300)
    # From here on we speak as another component, so answers to the fuzz cannot pass for answers to us.
    client.mav.srcComponent = 191
    # Let it work through the backlog (TCP keeps order: our first answer comes after all the fuzz answers).
    deadline = time.monotonic() + FUZZ_BUDGET_S
    while True:
        ack = client.command_long(mavlink.MAV_CMD_GET_HOME_POSITION, timeout=1.0)
        if ack is not None or time.monotonic() > deadline:
            break
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert vehicle.running and vehicle.error is None
    assert client.connected

    # Still a working vehicle: heartbeats, a mode change, a setpoint, a parameter read.
    client.clear()
    assert client.recv_match("HEARTBEAT", timeout=2.0) is not None
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    ack = client.command_long(mavlink.MAV_CMD_DO_SET_MODE, custom, PlaneMode.GUIDED)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    ack = client.command_long(mavlink.MAV_CMD_GUIDED_CHANGE_HEADING, 1, 123.0, 2.0)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert vehicle.setpoint.heading_deg == 123.0
    assert client.recv_match("HEARTBEAT", lambda m: m.custom_mode == PlaneMode.GUIDED, timeout=2.0)
    client.clear()
    client.send(client.mav.param_request_read_encode(1, 1, b"SYSID_THISMAV", -1))
    param = client.recv_match("PARAM_VALUE", lambda m: m.param_id == "SYSID_THISMAV")
    assert param is not None and param.param_value == 1.0


def test_fuzz_in_memory_many_small_feeds(vehicle_stub_backend: Callable[[], Any]) -> None:
    """The same inputs fed byte-chunk by byte-chunk, without sockets, interleaved with simulation ticks."""
    from core import airfield
    from mav.transport import MemoryPeer
    from sim.vehicle import Vehicle, initial_conditions

    initial, setpoint = initial_conditions(airfield.start_state("S"))
    vehicle = Vehicle(vehicle_stub_backend(), initial, setpoint)
    vehicle.reset()
    peer = MemoryPeer()
    vehicle.attach(peer)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = random.Random(7)
    t0 = time.monotonic()
    stream = bytearray()
    for i in range(2000):
        stream += _random_bytes(rng) if i % 2 else _packed(rng, gcs)
    pos = 0
    while pos < len(stream):
        n = rng.randint(1, 64)
        vehicle.feed(peer, bytes(stream[pos : pos + n]))
        pos += n
        if rng.random() < 0.05:
            vehicle.advance(1)
    assert time.monotonic() - t0 < FUZZ_BUDGET_S
    peer.take()
    vehicle.feed(peer, b"\x00" * 300)
    vehicle.feed(peer, gcs.command_long_encode(1, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0, *[0.0] * 7).pack(gcs))
    reader = mavlink.MAVLink(None)
    reader.robust_parsing = True
    replies = [m.get_type() for m in reader.parse_buffer(peer.take()) or []]
    assert replies == ["HOME_POSITION", "COMMAND_ACK"]
    vehicle.advance(50)
    types = {m.get_type() for m in reader.parse_buffer(peer.take()) or []}
    assert "HEARTBEAT" in types
