"""Hostile traffic for a vehicle: junk, valid-CRC garbage and valid messages for other systems, at a set rate.

It checks that a second client on a vehicle's port cannot disturb a flight (``app.soak``, ``benchmarks/soak.py``).
``JunkTraffic(seed, vehicle_system)`` draws, in equal shares, seeded:

- ``junk``: 1 to 120 random bytes, half of them starting like a frame (0xFD or 0xFE) with a random length byte,
  so that they swallow what follows as a truncated frame;
- ``garbage``: a MAVLink 2 frame with a valid CRC (the dialect's CRC extra byte) of a random message id the dialect
  knows, with a random payload of random length (MAVLink 2 zero-fills a short payload), from a random system. A
  frame that decodes to a message addressed to the vehicle (target_system 0 or the vehicle's) is drawn again: that
  would be a command, not garbage;
- ``foreign``: a valid message addressed to another system (2 to 254, never the vehicle nor broadcast) that the
  vehicle would obey if it took it: SET_MODE and MAV_CMD_DO_SET_MODE to RTL, a GUIDED heading, a forced reboot,
  PARAM_SET of AIRSPEED_MAX, MISSION_CLEAR_ALL, REQUEST_DATA_STREAM stopping every stream.

``Flooder(url, rate_hz, seed)`` connects to a TCP URL as one more client, sends ``rate_hz`` of those items per wall
second (paced on the wall clock; one item counts as one message), reads what the vehicle sends it and counts every
message that is not telemetry as an answer (a vehicle that ignores the flood answers none). It runs in the calling
thread until ``request_stop()`` (safe from a signal handler) or ``max_s``.

``python -m mav.flood tcp:HOST:PORT [--rate 1000] [--seed 0] [--seconds 60]`` does that as its own process: it
prints ``flooding URL`` once connected and, when it stops (SIGTERM, SIGINT or after ``--seconds``), one JSON
object with the figures (``Flooder.stats``). Exit status 0, 2 for bad arguments, 3 when it cannot connect.
"""

from __future__ import annotations

import argparse
import json
import random
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

from core.errors import ConfigError, LinkError
from core.state import Setpoint
from mav import plane
from mav.messages import MAVMessage, codec
from mav.transport import parse_url

KINDS: Final = ("junk", "garbage", "foreign")
#: What the vehicle streams to every client: not an answer to the flood.
TELEMETRY: Final = frozenset({"HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE",
                              "VFR_HUD", "BAD_DATA"})
#: Largest batch sent at once, as a share of a second's messages (a flooder that fell behind catches up in steps).
_MAX_BATCH_S: Final = 0.05
_CONNECT_TIMEOUT_S: Final = 5.0
_SEND_TIMEOUT_S: Final = 2.0
#: The GUIDED heading a foreign setpoint asks for (of another system).
_HEADING_SETPOINT: Final = Setpoint(airspeed_m_s=30.0, alt_m_msl=700.0, climb_rate_m_s=2.0, heading_deg=180.0)


def v2_frame(msg_id: int, payload: bytes, system: int, component: int, seq: int) -> bytes:
    """A MAVLink 2 frame (unsigned, no flags) of ``msg_id`` carrying ``payload`` as it is, with the valid CRC for
    the dialect's CRC extra byte of ``msg_id`` (KeyError for an id the dialect does not know)."""
    crc_extra = mavlink.mavlink_map[msg_id].crc_extra
    header = struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq % 256, system,
                         component, msg_id & 0xFFFF, msg_id >> 16)
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


class JunkTraffic:
    """Seeded hostile traffic for the vehicle at ``vehicle_system`` (see the module docstring); ``next()`` is one
    item (bytes), ``counts`` how many of each kind were drawn."""

    def __init__(self, seed: int = 0, vehicle_system: int = 1) -> None:
        self._rng = random.Random(seed)
        self.vehicle_system = vehicle_system
        self._others = [s for s in range(2, 255) if s != vehicle_system]
        self._ids = sorted(mavlink.mavlink_map)
        self._encoder = codec(self._others[0], 1)
        self._checker = codec(255, 0)
        self._seq = 0
        self.counts: Counter[str] = Counter()
        mode = float(plane.PlaneMode.RTL)
        custom = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self._foreign: list[Callable[[tuple[int, int]], MAVMessage]] = [
            lambda t: mavlink.MAVLink_set_mode_message(t[0], int(custom), int(mode)),
            lambda t: plane.command_long(t, mavlink.MAV_CMD_DO_SET_MODE, custom, mode),
            lambda t: plane.setpoint_commands(t, _HEADING_SETPOINT)[2],
            lambda t: plane.reboot_command(t, force=True),
            lambda t: mavlink.MAVLink_param_set_message(t[0], t[1], b"AIRSPEED_MAX", 10.0,
                                                        mavlink.MAV_PARAM_TYPE_REAL32),
            lambda t: mavlink.MAVLink_mission_clear_all_message(t[0], t[1], mavlink.MAV_MISSION_TYPE_MISSION),
            lambda t: mavlink.MAVLink_request_data_stream_message(t[0], t[1], mavlink.MAV_DATA_STREAM_ALL, 0, 0),
        ]

    def next(self) -> bytes:
        kind = self._rng.choice(KINDS)
        self.counts[kind] += 1
        if kind == "junk":
            return self.junk()
        if kind == "garbage":
            return self.garbage()
        return self.foreign()

    def junk(self) -> bytes:
        data = bytearray(self._rng.randbytes(self._rng.randint(1, 120)))
        if self._rng.random() < 0.5:
            data[0] = self._rng.choice((mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1))
        return bytes(data)

    def garbage(self) -> bytes:
        rng = self._rng
        for _ in range(100):
            msg_id = rng.choice(self._ids)
            size = mavlink.mavlink_map[msg_id].unpacker.size
            self._seq += 1
            frame = v2_frame(msg_id, rng.randbytes(rng.randint(1, size)), rng.choice(self._others),
                             rng.randint(0, 255), self._seq)
            if not self._for_vehicle(frame):
                return frame
        return self.junk()  # not expected: every id has payloads that are not addressed to the vehicle

    def foreign(self) -> bytes:
        target = (self._rng.choice(self._others), self._rng.choice((0, 1)))
        msg = self._rng.choice(self._foreign)(target)
        self._encoder.srcSystem = self._rng.choice(self._others)
        data = bytes(msg.pack(self._encoder))
        self._encoder.seq = (self._encoder.seq + 1) % 256
        return data

    def _for_vehicle(self, frame: bytes) -> bool:
        """Whether ``frame`` decodes to a message addressed to the vehicle (or to every system)."""
        try:
            msgs = self._checker.parse_buffer(frame) or []
        except Exception:  # pymavlink fails on some garbage (the vehicle then drops that chunk): not for it
            self._checker = codec(255, 0)
            return False
        return any(m.get_type() != "BAD_DATA" and getattr(m, "target_system", None) in (0, self.vehicle_system)
                   for m in msgs)


class Flooder:
    """One more TCP client of a vehicle that floods it (see the module docstring)."""

    def __init__(self, url: str, rate_hz: float = 1000.0, seed: int = 0, vehicle_system: int = 1) -> None:
        parsed = parse_url(url)
        if parsed.kind != "tcp":
            raise ConfigError(f"the flooder connects to a TCP URL (tcp:HOST:PORT), got {url!r}")
        if not (rate_hz > 0 and rate_hz < 1e6):
            raise ConfigError(f"the rate must be in (0, 1e6) messages per second, got {rate_hz!r}")
        self.url = url
        self._address = (parsed.host, parsed.port)
        self.rate_hz = float(rate_hz)
        self.traffic = JunkTraffic(seed, vehicle_system)
        self._reader = codec(255, 0)
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self.sent = 0
        self.sent_bytes = 0
        self.received = 0
        self.answers: Counter[str] = Counter()
        self.seconds = 0.0
        self.error: str | None = None

    def connect(self) -> None:
        """Connect (LinkError if that fails within 5 s)."""
        try:
            self._sock = socket.create_connection(self._address, timeout=_CONNECT_TIMEOUT_S)
        except OSError as exc:
            raise LinkError(f"the flooder cannot connect to {self.url}: {exc}") from None
        self._sock.settimeout(_SEND_TIMEOUT_S)

    def request_stop(self) -> None:
        self._stop.set()

    def run(self, max_s: float) -> None:
        """Flood until ``request_stop()`` or ``max_s`` wall seconds; closes the socket. A failure of the
        connection ends it and is kept in ``error``."""
        sock = self._sock
        if sock is None:
            raise LinkError("the flooder is not connected: call connect() first")
        t0 = time.monotonic()
        batch_cap = max(1, int(self.rate_hz * _MAX_BATCH_S))
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now - t0 >= max_s:
                    break
                due = int((now - t0) * self.rate_hz) - self.sent
                if due > 0:
                    n = min(due, batch_cap)
                    data = b"".join(self.traffic.next() for _ in range(n))
                    sock.sendall(data)
                    self.sent += n
                    self.sent_bytes += len(data)
                wait = (self.sent + 1) / self.rate_hz - (time.monotonic() - t0)
                readable, _, _ = select.select([sock], [], [], min(max(wait, 0.0), 0.01))
                if readable and not self._take(sock.recv(65536)):
                    self.error = "the vehicle closed the connection"
                    break
        except OSError as exc:
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.seconds = time.monotonic() - t0
            sock.close()
            self._sock = None

    def _take(self, data: bytes) -> bool:
        if not data:
            return False
        try:
            msgs = self._reader.parse_buffer(data) or []
        except Exception:
            self._reader = codec(255, 0)
            return True
        for m in msgs:
            self.received += 1
            if m.get_type() not in TELEMETRY:
                self.answers[m.get_type()] += 1
        return True

    def stats(self) -> dict[str, Any]:
        """What was sent (messages, by kind, bytes, wall seconds, the achieved rate), what came back (messages,
        answers by type) and the error that ended it (None)."""
        return {"url": self.url, "rate_hz": self.rate_hz, "sent": self.sent, "sent_by_kind": dict(self.traffic.counts),
                "sent_bytes": self.sent_bytes, "seconds": round(self.seconds, 3),
                "achieved_rate_hz": round(self.sent / self.seconds, 1) if self.seconds > 0 else 0.0,
                "received": self.received, "answers": dict(self.answers), "error": self.error}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mav.flood", description=__doc__.splitlines()[0])
    p.add_argument("url", help="the vehicle, tcp:HOST:PORT")
    p.add_argument("--rate", type=float, default=1000.0, help="messages per wall second (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=60.0, help="stop after this many wall seconds (default 60)")
    p.add_argument("--system", type=int, default=1, help="the vehicle's system id (default 1)")
    try:
        args = p.parse_args(argv)
        flooder = Flooder(args.url, args.rate, args.seed, args.system)
    except SystemExit as exc:
        return int(exc.code or 0) if exc.code in (0, None) else 2
    except ConfigError as exc:
        print(f"python -m mav.flood: {exc}.", file=sys.stderr)
        return 2

    try:
        flooder.connect()
    except LinkError as exc:
        print(f"python -m mav.flood: {exc}.", file=sys.stderr)
        return 3

    def on_signal(signum: int, frame: FrameType | None) -> None:
        flooder.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"flooding {args.url}", flush=True)
    flooder.run(args.seconds)
    print(json.dumps(flooder.stats()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
