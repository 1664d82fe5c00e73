"""The simulated vehicle: steps an aircraft backend in simulation time and serves it over MAVLink as an ArduPlane.

``Vehicle`` owns the clock (``speedup`` simulation seconds per wall second, ``tick_hz`` steps per simulation
second) and the backend (``sim.backend.AircraftBackend``); everything MAVLink (the protocol, ArduPlane's modes
and setpoints, parameters, missions, the sockets) is ``mav.endpoint.PlaneEndpoint``'s. Without sockets, for tests:
``reset()``, ``attach(MemoryPeer())``, ``feed(peer, data)`` and ``advance(ticks)``.

A reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, forced: the aircraft is always armed; see ``mav.endpoint``) restarts
the simulation as it began: the backend back at the initial state and setpoint (a seeded backend draws the same
disturbances again), the initial mode, default stream rates, and the clock at 0, so that time_boot_ms restarts at
0 as ArduPilot's does after a reboot. Unlike a real reboot the sockets stay open and connected clients stay
connected (a client sees time_boot_ms jump back; the soak benchmark opens a fresh link per flight), and the
parameters and the stored mission are kept, as ArduPilot keeps them in storage.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence

import numpy as np

from core import airfield
from core.errors import ConfigError
from core.state import DEFAULT_CLIMB_RATE_M_S, AircraftState, Setpoint
from core.traffic import PatternTraffic
from mav.endpoint import SYSTEM_ID, PlaneEndpoint
from mav.mission import MissionItem
from mav.params import ParamTable, default_params
from mav.plane import PlaneMode
from mav.signing import Signing
from mav.transport import Peer, parse_url
from sim.backend import AircraftBackend

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp:127.0.0.1:5760"
DEFAULT_TICK_HZ = 50.0


def initial_conditions(start: Sequence[float] | np.ndarray) -> tuple[AircraftState, Setpoint]:
    """The backend's initial state and setpoint from a start state (6,) = (x, y, z, chi, v, vs).

    Level starts hold their altitude, heading and airspeed. A climbing start (vs > 0.1 m/s, e.g. just after
    takeoff) climbs at its vertical speed to at least pattern altitude.
    """
    state = AircraftState.from_vector(np.asarray(start, dtype=float))
    climbing = state.vs_m_s > 0.1
    setpoint = Setpoint(
        airspeed_m_s=state.airspeed_m_s,
        alt_m_msl=max(state.alt_m_msl, airfield.PATTERN_ALTITUDE_M_MSL) if climbing else state.alt_m_msl,
        climb_rate_m_s=state.vs_m_s if climbing else DEFAULT_CLIMB_RATE_M_S,
        heading_deg=state.heading_deg,
    )
    return state, setpoint


def _looks_like_backend(backend: object) -> bool:
    """Duck-type check on the class: isinstance() against the Protocol would read ``state`` before reset."""
    cls = type(backend)
    return all(callable(getattr(cls, name, None)) for name in ("reset", "command", "step")) and hasattr(cls, "state")


class Vehicle:
    """A simulated ArduPlane: steps ``backend`` in simulation time and serves it over MAVLink.

    backend: the aircraft; initial, setpoint: where it starts and what it flies until told otherwise
    (``initial_conditions`` makes both from a start state; the setpoint defaults to holding the initial heading,
    altitude and airspeed); listen: one URL or several (``mav.transport.parse_url``, server form; port 0 picks a
    free port, see ``urls`` / ``port``); speedup: simulation seconds per wall second (> 0); tick_hz: simulation
    steps per simulation second (the backend is stepped by 1 / tick_hz s, and the highest telemetry rate is
    tick_hz); mode: the ArduPlane mode it starts in; signing: MAVLink 2 signing (``mav.signing.Signing``; None:
    unsigned, as ArduPilot's default); params: parameter values to start with (``mav.params``; ConfigError for
    an unknown name or a refused value); traffic: other aircraft flying the pattern (``core.traffic``), published
    as ADSB_VEHICLE as an ArduPilot with an ADS-B receiver does.

    Lifecycle: ``start()`` (bind, reset the backend, serve in a thread) and ``stop()``; or ``open()`` then
    ``run()`` in the calling thread, ended by ``request_stop()`` (safe from a signal handler).
    """

    def __init__(self, backend: AircraftBackend, initial: AircraftState, setpoint: Setpoint | None = None, *,
                 listen: str | Sequence[str] = DEFAULT_LISTEN, speedup: float = 1.0,
                 tick_hz: float = DEFAULT_TICK_HZ, mode: PlaneMode | int = PlaneMode.FBWA,
                 signing: Signing | None = None, params: dict[str, float] | None = None,
                 traffic: PatternTraffic | None = None) -> None:
        if not _looks_like_backend(backend):
            raise TypeError(f"backend must implement AircraftBackend, got {type(backend).__name__}")
        if not (isinstance(speedup, int | float) and math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        if not (isinstance(tick_hz, int | float) and math.isfinite(tick_hz) and 0 < tick_hz <= 1000):
            raise ValueError(f"tick_hz must be in (0, 1000], got {tick_hz!r}")
        try:
            initial_mode = PlaneMode(mode)
        except ValueError:
            raise ValueError(f"mode must be an ArduPlane mode, got {mode!r}") from None
        urls = [listen] if isinstance(listen, str) else list(listen)
        if not urls:
            raise ConfigError("at least one listen URL is needed")
        self._urls = [parse_url(u, listen=True) for u in urls]
        if signing is not None and any(u.kind == "udpin" for u in self._urls):
            raise ConfigError("signing needs TCP listen URLs: a UDP peer's address cannot be authenticated")
        self._backend = backend
        self._initial = initial
        self._initial_setpoint = setpoint
        self.speedup = float(speedup)
        self.tick_hz = float(tick_hz)
        self.dt_s = 1.0 / self.tick_hz
        self._ticks = 0
        table = ParamTable(default_params(SYSTEM_ID, self.speedup))
        for name, value in (params or {}).items():
            table.set(name, value)
        self.endpoint = PlaneEndpoint(backend.command, table, mode=initial_mode, sim_time=lambda: self.sim_time_s,
                                      signing=signing, reboot=self._reboot,
                                      traffic=None if traffic is None or not len(traffic) else traffic.states)
        self.endpoint.reset(initial, setpoint or self.endpoint.initial_setpoint(initial))
        self._state = initial
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._is_reset = False
        #: Resets so far (``reset()``, and every reboot): ``run()`` re-anchors its clock when this changes.
        self.resets = 0
        self.error: BaseException | None = None

    # -- public state ----------------------------------------------------------------------------------------

    @property
    def backend(self) -> AircraftBackend:
        return self._backend

    @property
    def mode(self) -> PlaneMode:
        return self.endpoint.mode

    @property
    def armed(self) -> bool:
        return self.endpoint.armed

    @property
    def state(self) -> AircraftState:
        """The latest aircraft state (runway frame, SI)."""
        return self._state

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint the backend was last commanded."""
        assert self.endpoint.setpoint is not None  # set from the start
        return self.endpoint.setpoint

    @property
    def sim_time_s(self) -> float:
        """Simulation time (s) since reset, as counted in ticks."""
        return self._ticks * self.dt_s

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        return self.endpoint.mission_items

    @property
    def params(self) -> dict[str, float]:
        return self.endpoint.params.values()

    @property
    def urls(self) -> list[str]:
        """The bound URLs (``tcp:HOST:PORT`` / ``udp:HOST:PORT``), available after ``open()``."""
        return self.endpoint.urls

    @property
    def url(self) -> str:
        """The first bound URL."""
        if not self.endpoint.urls:
            raise RuntimeError("the vehicle is not open yet: call open() or start() first")
        return self.endpoint.urls[0]

    @property
    def port(self) -> int:
        """The port actually bound by the first listen URL."""
        if not self.endpoint.ports:
            raise RuntimeError("the vehicle is not open yet: call open() or start() first")
        return self.endpoint.ports[0]

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- lifecycle -------------------------------------------------------------------------------------------

    def reset(self, *, reboot: bool = False) -> AircraftState:
        """Reset the backend to the initial state and setpoint, time 0, initial mode; returns the state. A
        ``reboot`` keeps the stored mission (``PlaneEndpoint.reset``)."""
        self._ticks = 0
        setpoint = self._initial_setpoint or self.endpoint.initial_setpoint(self._initial)
        self._state = self._backend.reset(self._initial, setpoint)
        self.endpoint.reset(self._state, setpoint, reboot=reboot)
        self._is_reset = True
        self.resets += 1
        return self._state

    def _reboot(self) -> None:
        """An accepted reboot (called by the endpoint, in the thread that serves it): restart the simulation. If
        the backend cannot start again the vehicle stops with that ``error`` (``run`` ends) and it propagates."""
        try:
            self.reset(reboot=True)
        except Exception as exc:
            self.error = exc
            self._stop.set()
            raise
        log.info("rebooted: back at the start, simulation time 0")

    def open(self) -> list[str]:
        """Bind the listen URLs (OSError if one cannot be bound), reset the backend; return the bound URLs."""
        urls = self.endpoint.listen(self._urls)
        if not self._is_reset:
            self.reset()
        return urls

    def close(self) -> None:
        """Close every socket (idempotent)."""
        self.endpoint.close()

    def start(self) -> Vehicle:
        """Open and serve in a daemon thread; returns self once the sockets are bound."""
        if self.running:
            raise RuntimeError("the vehicle is already running")
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._thread_main, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def _thread_main(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # kept for the owner: the thread must not die silently
            log.exception("vehicle loop failed")
            self.error = exc

    def request_stop(self) -> None:
        """Ask ``run()`` to return within one poll (<= 50 ms); safe from signal handlers and other threads."""
        self._stop.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving, join the thread (at most ``timeout_s``) and close the sockets."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                log.warning("vehicle thread did not stop within %.1f s", timeout_s)
            self._thread = None
        self.close()

    def __enter__(self) -> Vehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self) -> None:
        """Serve until ``request_stop()``: step the backend at speedup x real time and handle the sockets.

        If the host cannot keep up with the speedup, the backlog is dropped (simulation time then runs slower
        than asked, never in bursts) and a warning is logged once.
        """
        self.open()
        wall_period = 1.0 / (self.tick_hz * self.speedup)
        max_batch = max(1, int(0.02 / wall_period))  # ticks per loop pass before servicing the sockets
        max_lag = max(max_batch * 4, int(self.tick_hz * self.speedup))  # one wall second of ticks
        wall0, ticks0 = time.monotonic(), self._ticks
        resets = self.resets
        warned = False
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if self.resets != resets:  # a reboot set the clock back to 0: count from here
                    wall0, ticks0, resets = now, self._ticks, self.resets
                behind = ticks0 + int((now - wall0) / wall_period) - self._ticks
                if behind > max_lag:
                    if not warned:
                        log.warning("cannot keep up with speedup %g; running slower", self.speedup)
                        warned = True
                    wall0, ticks0, behind = now, self._ticks, 1
                for _ in range(min(behind, max_batch)):
                    self._tick()
                next_wall = wall0 + (self._ticks - ticks0 + 1) * wall_period
                self.endpoint.poll(min(max(next_wall - time.monotonic(), 0.0), 0.05))
            if self.error is not None:  # a failed reboot stopped the loop
                raise self.error
        finally:
            self.close()

    # -- socket-free interface -------------------------------------------------------------------------------

    def attach(self, peer: Peer) -> None:
        """Send telemetry to ``peer`` too (e.g. a ``mav.transport.MemoryPeer``)."""
        self.endpoint.attach(peer)

    def detach(self, peer: Peer) -> None:
        self.endpoint.detach(peer)

    def feed(self, peer: Peer, data: bytes) -> None:
        """Parse ``data`` received from ``peer`` and handle every complete, valid message; drop the rest."""
        if not self._is_reset:
            self.reset()
        self.endpoint.feed(peer, data)

    def advance(self, ticks: int = 1) -> AircraftState:
        """Step ``ticks`` ticks now (no wall clock), with the telemetry that falls due; return the state."""
        if not self._is_reset:
            self.reset()
        for _ in range(ticks):
            self._tick()
        return self._state

    def _tick(self) -> None:
        self._state = self._backend.step(self.dt_s)
        self._ticks += 1
        self.endpoint.update(self._state)
        self.endpoint.emit_due(self._ticks * self.dt_s)
