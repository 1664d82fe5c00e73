"""An aircraft flown primitive by primitive in the calling process, without MAVLink (in-process episodes and
evaluation), and the one place that turns a model name, a wind and a seed into a backend.

``InProcessAircraft`` wraps any ``sim.backend.AircraftBackend``: ``reset(start)`` places it at a start with the
setpoint ``sim.vehicle.initial_conditions`` gives that start (what ``python -m sim`` flies before the first
command), and ``fly(setpoint, duration_s)`` commands a setpoint and steps the backend one second at a time,
returning the 1 Hz samples as kinematic vectors (x, y, z, chi, v, vs) with the course over ground as chi
(``AircraftState.vector()``), the same view the MAVLink loop's flown history keeps. The backend's own internal
step is its business (0.05 s sub-steps for the kinematic model, 120 Hz frames for JSBSim); stepping whole seconds
makes the samples land on whole seconds of simulation time.

``make_backend`` / ``make_aircraft``: "kinematic" is ``KinematicBackend`` with the wind, its gusts and
``DEFAULT_TRACKING_ERROR``; "jsbsim" is ``JSBSimBackend`` with the wind and its gusts as JSBSim turbulence; both
seeded by ``seed`` (None: fresh disturbances at every reset).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core.errors import ConfigError, SimulationError
from core.kinematic import STATE_DIM
from core.state import AircraftState, Setpoint
from core.wind import Wind
from sim.backend import AircraftBackend
from sim.kinematic_backend import DEFAULT_TRACKING_ERROR, KinematicBackend
from sim.vehicle import initial_conditions

#: The in-process aircraft models (and the simulators ``fly`` and ``evaluate`` fly).
MODELS: Final = ("kinematic", "jsbsim")
#: The step ``fly`` advances the backend by (s): one sample per step.
SAMPLE_DT_S = 1.0


class InProcessAircraft:
    """An AircraftBackend flown primitive by primitive, without MAVLink (for in-process episodes and evaluation)."""

    def __init__(self, backend: AircraftBackend) -> None:
        cls = type(backend)
        if not (all(callable(getattr(cls, name, None)) for name in ("reset", "command", "step"))
                and hasattr(cls, "state")):
            raise TypeError(f"backend must implement AircraftBackend, got {cls.__name__}")
        self._backend = backend
        self._reset = False

    @property
    def backend(self) -> AircraftBackend:
        return self._backend

    def reset(self, start: AircraftState) -> AircraftState:
        """Place the aircraft at ``start`` flying the setpoint ``sim.vehicle.initial_conditions`` gives it (hold
        its nose heading, altitude and airspeed; a climbing start climbs to pattern altitude); returns the state at
        time 0. A start vector becomes a state with ``AircraftState.from_vector``."""
        _, setpoint = initial_conditions(start.air_vector())
        state = self._backend.reset(start, setpoint)
        self._reset = True
        return state

    @property
    def state(self) -> AircraftState:
        """The latest state (the backend's)."""
        return self._backend.state

    def fly(self, setpoint: Setpoint, duration_s: int,
            renew: Callable[[int, AircraftState], Setpoint | None] | None = None) -> NDArray[np.float64]:
        """Command ``setpoint`` and fly it for ``duration_s`` whole seconds (a positive int): the (duration_s, 6)
        states at 1, 2, ..., duration_s s after now, as ``AircraftState.vector()`` (course over ground as chi).
        ``renew``, called after each whole second k < duration_s with k and the state then, may return new targets
        to command from then on (the tracking of ``planner.episode``)."""
        if isinstance(duration_s, bool) or not isinstance(duration_s, int | np.integer) or duration_s <= 0:
            raise ValueError(f"duration_s must be a positive whole number of seconds, got {duration_s!r}")
        if not self._reset:
            raise SimulationError("the in-process aircraft has not been reset yet")
        self._backend.command(setpoint)
        out = np.empty((int(duration_s), STATE_DIM))
        for k in range(int(duration_s)):
            state = self._backend.step(SAMPLE_DT_S)
            out[k] = state.vector()
            if renew is not None and k + 1 < duration_s:
                new = renew(k + 1, state)
                if new is not None:
                    self._backend.command(new)
        return out


def make_backend(model: str, wind: Wind, seed: int | None) -> AircraftBackend:
    """The backend of ``model`` ("kinematic" or "jsbsim") in ``wind`` (its mean and its gusts), seeded by ``seed``;
    the kinematic model also gets ``DEFAULT_TRACKING_ERROR``. ConfigError for another model name."""
    wx, wy = (float(w) for w in wind.vector_m_s)
    if model == "kinematic":
        return KinematicBackend(wind_m_s=(wx, wy), gust_std_m_s=wind.gust_std_m_s, tracking=DEFAULT_TRACKING_ERROR,
                                seed=seed)
    if model == "jsbsim":
        from sim.jsbsim_backend import JSBSimBackend  # imports jsbsim: only when asked for

        return JSBSimBackend(wind_m_s=(wx, wy), gust_std_m_s=wind.gust_std_m_s, seed=seed)
    raise ConfigError(f"the aircraft model must be one of {', '.join(MODELS)}, got {model!r}")


def make_aircraft(model: str, wind: Wind, seed: int | None) -> InProcessAircraft:
    """``make_backend(model, wind, seed)`` as an ``InProcessAircraft``."""
    return InProcessAircraft(make_backend(model, wind, seed))
