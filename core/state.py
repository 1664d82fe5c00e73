"""The aircraft's state and the autopilot's setpoint: one named type each, with explicit conversions.

Everything is SI and in the runway frame of ``core.airfield``. Three views of a state exist, and this module
converts between them:

- ``AircraftState``: one sample with names and units (the simulators' output, the link's decoded telemetry);
- the kinematic model's vector (6,) = (x, y, z, chi, v, vs) (``core.kinematic``), which the planner, its rollouts
  and the rules work on: ``AircraftState.vector()`` and ``AircraftState.from_vector()``;
- ``Telemetry``: an ``AircraftState`` as a vehicle reports it over MAVLink, with its position in WGS84, its flight
  mode and whether it is armed.

Conversion to MAVLink or JSBSim units happens only in the module that owns that edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core import airfield
from core.kinematic import CHI, STATE_DIM, VS, V, X, Y, Z, horizontal_speed
from core.units import FPM_TO_M_S, G_M_S2

#: Climb rate (m/s) used to hold or capture an altitude when nothing says otherwise: 500 ft/min.
DEFAULT_CLIMB_RATE_M_S: Final = 500.0 * FPM_TO_M_S
#: Centripetal acceleration of a setpoint that does not name one: a coordinated 20-degree bank (m/s^2).
DEFAULT_CENTRIPETAL_M_S2: Final = G_M_S2 * math.tan(math.radians(20.0))


@dataclass(frozen=True)
class AircraftState:
    """One sample of an aircraft.

    time_s: simulation time in seconds (since reset for a simulator; the vehicle's clock for telemetry); x_m, y_m:
    runway frame (m); alt_m_msl: altitude (m MSL); course_rad: course over ground from +x, counter-clockwise
    (rad); heading_rad: nose direction, same convention; airspeed_m_s: true airspeed; groundspeed_m_s; vs_m_s:
    vertical speed, climb positive; roll_rad (right wing down positive), pitch_rad (nose up positive); throttle in
    [0, 1].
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

    def vector(self) -> NDArray[np.float64]:
        """The kinematic model's state (6,) = (x, y, z, chi, v, vs), with the course over ground as chi."""
        return np.array([self.x_m, self.y_m, self.alt_m_msl, self.course_rad, self.airspeed_m_s, self.vs_m_s])

    def air_vector(self) -> NDArray[np.float64]:
        """The kinematic state (6,) with the nose heading as chi: the air-relative course, which the kinematic
        model integrates (in wind, the course over ground differs from it)."""
        return np.array([self.x_m, self.y_m, self.alt_m_msl, self.heading_rad, self.airspeed_m_s, self.vs_m_s])

    @classmethod
    def from_vector(cls, vector: ArrayLike, time_s: float = 0.0) -> AircraftState:
        """A state from the kinematic vector (6,): heading = course (no wind), groundspeed = the horizontal
        airspeed sqrt(v^2 - vs^2), wings level. ValueError unless it is 6 finite numbers with v > |vs|."""
        s = np.asarray(vector, dtype=float)
        if s.shape != (STATE_DIM,) or not np.all(np.isfinite(s)):
            raise ValueError(f"a state vector must be {STATE_DIM} finite numbers (x, y, z, chi, v, vs), got {vector!r}")
        v, vs = float(s[V]), float(s[VS])
        if v <= 0 or abs(vs) >= v:
            raise ValueError(f"airspeed must be positive and exceed |vs|, got v={v}, vs={vs}")
        chi = float(s[CHI])
        return cls(time_s=float(time_s), x_m=float(s[X]), y_m=float(s[Y]), alt_m_msl=float(s[Z]), course_rad=chi,
                   heading_rad=chi, airspeed_m_s=v, groundspeed_m_s=float(horizontal_speed(v, vs)), vs_m_s=vs)

    @property
    def heading_deg(self) -> float:
        """Nose heading, degrees true in [0, 360)."""
        return float(airfield.course_to_bearing_deg(self.heading_rad))

    @property
    def course_deg(self) -> float:
        """Course over ground, degrees true in [0, 360)."""
        return float(airfield.course_to_bearing_deg(self.course_rad))

    @property
    def agl_m(self) -> float:
        """Height above the field (m)."""
        return self.alt_m_msl - airfield.FIELD_ELEVATION_M


@dataclass(frozen=True)
class Telemetry:
    """An aircraft state as a vehicle reports it: the state, its WGS84 position (deg), its flight mode name (an
    ArduPlane mode such as "GUIDED") and whether it is armed."""

    state: AircraftState
    lat_deg: float
    lon_deg: float
    mode: str
    armed: bool

    @property
    def sim_time_s(self) -> float:
        """The vehicle's clock (s): simulation time for a simulator."""
        return self.state.time_s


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
    max_centripetal_m_s2: float = field(default=DEFAULT_CENTRIPETAL_M_S2)

    def __post_init__(self) -> None:
        for name in ("airspeed_m_s", "alt_m_msl", "climb_rate_m_s", "heading_deg", "max_centripetal_m_s2"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"setpoint {name} must be finite, got {value!r}")
        if self.airspeed_m_s <= 0 or self.climb_rate_m_s <= 0 or self.max_centripetal_m_s2 <= 0:
            raise ValueError(f"setpoint speeds and accelerations must be positive: {self!r}")

    def replace(self, **changes: float) -> Setpoint:
        return replace(self, **changes)
