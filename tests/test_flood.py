"""The flood (mav/flood.py): hostile traffic that a vehicle must ignore, and the client that sends it."""

from __future__ import annotations

import socket
from collections import Counter
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield
from mav import flood
from mav.flood import Flooder, JunkTraffic, v2_frame
from mav.messages import codec
from mav.plane import PlaneMode
from mav.transport import MemoryPeer
from sim.vehicle import Vehicle, initial_conditions

N_ITEMS = 3000


def _decode_alone(data: bytes) -> list[Any]:
    """The messages in ``data`` parsed on their own (a fresh parser), BAD_DATA left out."""
    try:
        msgs = codec(255, 0).parse_buffer(data) or []
    except Exception:
        return []
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


def test_v2_frame_has_a_valid_crc() -> None:
    good = mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 0, 3)
    encoder = codec(7, 1)
    packed = bytes(good.pack(encoder))
    payload = packed[10:-2]
    assert v2_frame(0, payload, 7, 1, 0) == packed
    (msg,) = _decode_alone(v2_frame(0, payload, 7, 1, 0))
    assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 7


def test_junk_traffic_is_never_addressed_to_the_vehicle() -> None:
    traffic = JunkTraffic(seed=5, vehicle_system=1)
    decoded: Counter[str] = Counter()
    for _ in range(N_ITEMS):
        for m in _decode_alone(traffic.next()):
            decoded[m.get_type()] += 1
            assert getattr(m, "target_system", None) not in (0, 1), m
            assert m.get_srcSystem() not in (1, 255), m
    kinds = traffic.counts
    assert set(kinds) == set(flood.KINDS) and all(n > N_ITEMS / 4 for n in kinds.values()), kinds
    # Garbage with a valid CRC decodes to messages of many kinds, and the foreign ones are the commands meant.
    assert len(decoded) > 50
    assert decoded["COMMAND_LONG"] > 50 and decoded["SET_MODE"] > 50 and decoded["PARAM_SET"] > 50


def test_junk_traffic_is_seeded() -> None:
    a, b = JunkTraffic(seed=3), JunkTraffic(seed=3)
    assert [a.next() for _ in range(200)] == [b.next() for _ in range(200)]
    assert JunkTraffic(seed=4).next() != JunkTraffic(seed=3).next()


def test_a_flooded_vehicle_answers_nothing_and_changes_nothing_in_memory(vehicle_stub_backend: Any) -> None:
    initial, setpoint = initial_conditions(airfield.start_state("W"))
    vehicle = Vehicle(vehicle_stub_backend(), initial, setpoint, listen="tcp:127.0.0.1:0")
    vehicle.reset()
    ours, hostile = MemoryPeer("ours"), MemoryPeer("hostile")
    gcs = codec(255, 190)
    vehicle.feed(ours, gcs.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PlaneMode.GUIDED,
                                               0, 0, 0, 0, 0).pack(gcs))
    assert vehicle.mode == PlaneMode.GUIDED
    ours.take()
    before = (vehicle.setpoint, vehicle.params, vehicle.mission)
    traffic = JunkTraffic(seed=11)
    for k in range(N_ITEMS):
        vehicle.feed(hostile, traffic.next())
        if k % 50 == 0:
            vehicle.advance(1)
    assert hostile.take() == b"" and ours.take() == b""  # nothing answered (telemetry goes to attached peers only)
    assert vehicle.mode == PlaneMode.GUIDED and vehicle.endpoint.reboots == 0
    assert (vehicle.setpoint, vehicle.params, vehicle.mission) == before


def test_flooder_over_loopback(vehicle_serve: Any) -> None:
    vehicle = vehicle_serve(speedup=10.0)
    flooder = Flooder(vehicle.url, rate_hz=1000.0, seed=2)
    flooder.connect()
    flooder.run(max_s=1.0)
    stats = flooder.stats()
    assert stats["sent"] > 0 and stats["error"] is None, stats
    assert stats["answers"] == {} and stats["received"] > 0  # telemetry, nothing else
    assert sum(stats["sent_by_kind"].values()) == stats["sent"]
    assert vehicle.running and vehicle.error is None and vehicle.mode == PlaneMode.FBWA


def test_flood_command_line_refusals() -> None:
    assert flood.main(["udp:127.0.0.1:5760"]) == 2
    assert flood.main(["tcp:127.0.0.1:5760", "--rate", "0"]) == 2
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert flood.main([f"tcp:127.0.0.1:{port}", "--seconds", "1"]) == 3


@pytest.mark.parametrize("system", [1, 7])
def test_junk_traffic_for_another_vehicle_system(system: int) -> None:
    traffic = JunkTraffic(seed=1, vehicle_system=system)
    for _ in range(500):
        for m in _decode_alone(traffic.next()):
            assert getattr(m, "target_system", None) not in (0, system)
