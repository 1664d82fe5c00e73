"""Shared pytest fixtures. Each helper's fixtures carry its prefix (``vehicle_...`` for the MAVLink vehicle)."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core import airfield, kinematic
from core.state import AircraftState, Setpoint

# --- vehicle (sim/vehicle.py, mav/endpoint.py) -------------------------------------------------------------------

#: Every wait of the vehicle tests ends after this many wall seconds at most.
VEHICLE_TIMEOUT_S = 5.0
#: The test client's own ids (a ground station).
VEHICLE_GCS_SYSID = 255
VEHICLE_GCS_COMPID = 190


class VehicleStubBackend:
    """A tiny AircraftBackend for the vehicle tests: the kinematic model with a crude autopilot.

    It turns at 3 deg/s toward the heading setpoint, climbs at the setpoint rate toward the altitude and flies
    the setpoint airspeed exactly; ``commands`` records every setpoint it was given (reset's included).
    """

    def __init__(self) -> None:
        self.commands: list[Setpoint] = []
        self.steps = 0
        self._x = np.zeros(kinematic.STATE_DIM)
        self._t = 0.0
        self._setpoint: Setpoint | None = None
        self._state: AircraftState | None = None

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        self._x = np.array(
            [initial.x_m, initial.y_m, initial.alt_m_msl, initial.heading_rad, initial.airspeed_m_s, 0.0]
        )
        self._t = 0.0
        self.steps = 0
        self.commands = [setpoint]
        self._setpoint = setpoint
        self._state = self._make_state(0.0)
        return self._state

    def command(self, setpoint: Setpoint) -> None:
        self.commands.append(setpoint)
        self._setpoint = setpoint

    def step(self, dt: float) -> AircraftState:
        sp = self._setpoint
        assert sp is not None and dt > 0
        target = float(airfield.bearing_deg_to_course(sp.heading_deg))
        error = (target - self._x[kinematic.CHI] + math.pi) % (2 * math.pi) - math.pi
        rate = float(np.clip(error / dt, -math.radians(3.0), math.radians(3.0)))
        dz = sp.alt_m_msl - self._x[kinematic.Z]
        vs = float(np.clip(dz / dt, -sp.climb_rate_m_s, sp.climb_rate_m_s))
        v = sp.airspeed_m_s
        phi = float(kinematic.bank_for_turn_rate(v, vs, rate))
        self._x = kinematic.step(self._x, np.array([v, vs, phi]), dt)
        self._t += dt
        self.steps += 1
        self._state = self._make_state(phi)
        return self._state

    @property
    def state(self) -> AircraftState:
        assert self._state is not None
        return self._state

    def _make_state(self, phi: float) -> AircraftState:
        x = self._x
        v, vs = float(x[kinematic.V]), float(x[kinematic.VS])
        return AircraftState(
            time_s=self._t,
            x_m=float(x[kinematic.X]),
            y_m=float(x[kinematic.Y]),
            alt_m_msl=float(x[kinematic.Z]),
            course_rad=float(x[kinematic.CHI]),
            heading_rad=float(x[kinematic.CHI]),
            airspeed_m_s=v,
            groundspeed_m_s=float(kinematic.horizontal_speed(v, vs)),
            vs_m_s=vs,
            roll_rad=phi,
            pitch_rad=math.asin(vs / v) if v > 0 else 0.0,
            throttle=0.6,
        )


class VehicleClient:
    """A minimal ground station for tests: a TCP or UDP socket, pymavlink's codec and a reader thread.

    Received messages are kept in order; ``recv_match`` consumes up to the first match after the cursor and
    ``collect`` up to a count or a condition. Every wait has a timeout (seconds of wall time): ``recv_match``
    returns None when it expires, ``collect`` fails the test.
    """

    def __init__(self, url: str) -> None:
        kind, host, port = url.split(":")
        self.udp = kind.startswith("udp")
        self.address = (host, int(port))
        if self.udp:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", 0))
        else:
            self.sock = socket.create_connection(self.address, timeout=VEHICLE_TIMEOUT_S)
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=VEHICLE_GCS_SYSID, srcComponent=VEHICLE_GCS_COMPID)
        self.mav.robust_parsing = True
        self.messages: list[Any] = []
        self.bad = 0
        self.cursor = 0
        self._cond = threading.Condition()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            msgs = self.mav.parse_buffer(data) or []
            with self._cond:
                for m in msgs:
                    if m.get_type() == "BAD_DATA":
                        self.bad += 1
                    else:
                        self.messages.append(m)
                self._cond.notify_all()
        with self._cond:
            self._closed.set()
            self._cond.notify_all()

    @property
    def connected(self) -> bool:
        return not self._closed.is_set()

    def send_bytes(self, data: bytes) -> None:
        if self.udp:
            self.sock.sendto(data, self.address)
        else:
            self.sock.sendall(data)

    def send(self, msg: Any) -> None:
        self.send_bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def clear(self) -> None:
        """Forget everything received so far (the next match must arrive later)."""
        with self._cond:
            self.cursor = len(self.messages)

    def recv_match(
        self,
        mtype: str | tuple[str, ...],
        condition: Callable[[Any], bool] | None = None,
        timeout: float = VEHICLE_TIMEOUT_S,
    ) -> Any | None:
        types = (mtype,) if isinstance(mtype, str) else mtype
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self.cursor < len(self.messages):
                    m = self.messages[self.cursor]
                    self.cursor += 1
                    if m.get_type() in types and (condition is None or condition(m)):
                        return m
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed.is_set():
                    return None
                self._cond.wait(remaining)

    def collect(
        self,
        mtype: str | tuple[str, ...] | None = None,
        *,
        count: int | None = None,
        until: Callable[[Any], bool] | None = None,
        timeout: float = VEHICLE_TIMEOUT_S,
    ) -> list[Any]:
        """Messages of ``mtype`` (any type for None) from the cursor on, until ``count`` of them arrived or one
        meets ``until`` (it is the last one returned); the cursor moves past the last one returned.

        Fails the test if that does not happen within ``timeout`` wall seconds (or the connection closes).
        """
        if (count is None) == (until is None):
            raise ValueError("collect needs exactly one of count and until")
        types = None if mtype is None else ((mtype,) if isinstance(mtype, str) else mtype)
        deadline = time.monotonic() + timeout
        out: list[Any] = []
        with self._cond:
            while True:
                while self.cursor < len(self.messages):
                    m = self.messages[self.cursor]
                    self.cursor += 1
                    if types is not None and m.get_type() not in types:
                        continue
                    out.append(m)
                    if (count is not None and len(out) >= count) or (until is not None and until(m)):
                        return out
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed.is_set():
                    kinds = sorted({m.get_type() for m in out})
                    pytest.fail(f"collect({mtype!r}): only {len(out)} messages ({kinds}) within {timeout:g} s, "
                                f"{'count ' + str(count) if count is not None else 'until'} not met")
                self._cond.wait(remaining)

    def _ours(self, ack: Any) -> bool:
        """Addressed to our current ids (so answers to messages sent under other ids do not match)."""
        return bool(ack.target_system == self.mav.srcSystem and ack.target_component == self.mav.srcComponent)

    def command_long(self, command: int, *params: float, timeout: float = VEHICLE_TIMEOUT_S) -> Any | None:
        """Send COMMAND_LONG to system 1 and return its COMMAND_ACK (None on timeout)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.clear()
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        return self.recv_match("COMMAND_ACK", lambda m: self._ours(m) and m.command == command, timeout)

    def command_int(
        self,
        command: int,
        *params: float,
        frame: int = mavlink.MAV_FRAME_GLOBAL,
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        timeout: float = VEHICLE_TIMEOUT_S,
    ) -> Any | None:
        """Send COMMAND_INT to system 1 and return its COMMAND_ACK (None on timeout)."""
        p = list(params) + [0.0] * (4 - len(params))
        self.clear()
        self.send(self.mav.command_int_encode(1, 1, frame, command, 0, 0, *p, x, y, z))
        return self.recv_match("COMMAND_ACK", lambda m: self._ours(m) and m.command == command, timeout)

    def close(self) -> None:
        self._closed.set()
        self.sock.close()
        self._reader.join(VEHICLE_TIMEOUT_S)


@pytest.fixture
def vehicle_stub_backend() -> Callable[[], VehicleStubBackend]:
    """Factory of fresh VehicleStubBackend instances."""
    return VehicleStubBackend


@pytest.fixture
def vehicle_serve() -> Iterator[Callable[..., Any]]:
    """Factory: start a ``sim.vehicle.Vehicle`` on an ephemeral loopback TCP port (stopped after the test).

    Keyword arguments go to Vehicle; defaults: a fresh VehicleStubBackend (``vehicle.backend``), the
    W start, listen tcp:127.0.0.1:0, speedup 10.
    """
    from sim.vehicle import Vehicle, initial_conditions

    started: list[Any] = []

    def serve(start: str = "W", backend: Any = None, **kwargs: Any) -> Any:
        backend = backend if backend is not None else VehicleStubBackend()
        initial, setpoint = initial_conditions(airfield.start_state(start))
        kwargs.setdefault("listen", "tcp:127.0.0.1:0")
        kwargs.setdefault("speedup", 10.0)
        vehicle = Vehicle(backend, initial, setpoint, **kwargs)
        started.append(vehicle)
        return vehicle.start()

    yield serve
    for vehicle in started:
        vehicle.stop()
        assert not vehicle.running, "vehicle thread did not stop"
        assert vehicle.error is None, f"vehicle loop failed: {vehicle.error!r}"


@pytest.fixture
def vehicle_connect() -> Iterator[Callable[[str], VehicleClient]]:
    """Factory: connect a VehicleClient to a URL (``tcp:HOST:PORT`` or ``udp:HOST:PORT``); closed afterwards."""
    clients: list[VehicleClient] = []

    def connect(url: str) -> VehicleClient:
        client = VehicleClient(url)
        clients.append(client)
        return client

    yield connect
    for client in clients:
        client.close()
