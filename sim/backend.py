"""The protocol every simulated aircraft backend follows (kinematic and JSBSim), and its small value types.

Everything is SI and in the runway frame of ``planner.airfield``; conversion to MAVLink or JSBSim units
happens only in the module that owns that edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable


@dataclass(frozen=True)
class AircraftState:
    """One sample of the simulated aircraft.

    time_s: simulation time in seconds since reset; x_m, y_m: runway frame (m); alt_m_msl: altitude (m MSL);
    course_rad: course over ground from +x, counter-clockwise (rad); heading_rad: nose direction, same
    convention; airspeed_m_s: true airspeed; groundspeed_m_s; vs_m_s: vertical speed, climb positive;
    roll_rad (right wing down positive), pitch_rad (nose up positive); throttle in [0, 1].
    """

    time_s: float
    x_m: float
    y_m: float
    alt_m_msl: float
    course_rad: float
    heading_rad: float
    airspeed_m_s: float
    groundspeed_m_s: float
    vs_m_s: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    throttle: float = 0.0

    def replace(self, **changes: float) -> AircraftState:
        return replace(self, **changes)


@dataclass(frozen=True)
class Setpoint:
    """What the autopilot tracks: ArduPlane GUIDED-mode speed, altitude and heading targets.

    airspeed_m_s: target airspeed; alt_m_msl: target altitude; climb_rate_m_s: magnitude of the vertical rate
    used to reach it (> 0); heading_deg: target heading in degrees true, [0, 360); max_centripetal_m_s2:
    centripetal acceleration allowed in the turn, which sets the turn rate (omega = a / v).
    """

    airspeed_m_s: float
    alt_m_msl: float
    climb_rate_m_s: float
    heading_deg: float
    max_centripetal_m_s2: float = field(default=9.81 * math.tan(math.radians(20.0)))

    def __post_init__(self) -> None:
        for name in ("airspeed_m_s", "alt_m_msl", "climb_rate_m_s", "heading_deg", "max_centripetal_m_s2"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"setpoint {name} must be finite, got {value!r}")
        if self.airspeed_m_s <= 0 or self.climb_rate_m_s <= 0 or self.max_centripetal_m_s2 <= 0:
            raise ValueError(f"setpoint speeds and accelerations must be positive: {self!r}")

    def replace(self, **changes: float) -> Setpoint:
        return replace(self, **changes)


@runtime_checkable
class AircraftBackend(Protocol):
    """A simulated aircraft: ``reset`` to a state, ``command`` a setpoint, ``step`` simulation time."""

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        """Start (trimmed, airborne) at ``initial`` flying ``setpoint``; returns the state at time 0."""
        ...

    def command(self, setpoint: Setpoint) -> None:
        """Replace the autopilot's targets; takes effect at the next ``step``."""
        ...

    def step(self, dt: float) -> AircraftState:
        """Advance simulation time by ``dt`` seconds (> 0) and return the new state."""
        ...

    @property
    def state(self) -> AircraftState:
        """The latest state."""
        ...
