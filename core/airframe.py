"""What an aircraft can fly: its envelope as ArduPlane's parameters give it.

``Airframe`` holds the figures the motion primitives depend on: the airspeed range and cruise speed
(AIRSPEED_MIN / _CRUISE / _MAX, m/s), the bank limit (ROLL_LIMIT_DEG) and the climb and sink limits of the
total-energy controller (TECS_CLMB_MAX, TECS_SINK_MAX, m/s). ``Airframe.from_params`` reads them from a vehicle's
parameter values (``mav.link.Link.read_params``); a TECS limit the vehicle does not report takes ArduPlane's
default (5 m/s). ``CESSNA_172`` is the aircraft of the project's own simulators (the kinematic model and JSBSim's
c172x): the envelope the paper's 70/90 kt library was made for.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Final

from core.errors import ConfigError
from core.units import KT_TO_M_S

#: The parameters ``Airframe.from_params`` reads, in the order a link asks for them.
ENVELOPE_PARAMS: Final = ("AIRSPEED_MIN", "AIRSPEED_CRUISE", "AIRSPEED_MAX", "ROLL_LIMIT_DEG", "TECS_CLMB_MAX",
                          "TECS_SINK_MAX")
#: Without them there is no envelope.
REQUIRED_PARAMS: Final = ("AIRSPEED_MIN", "AIRSPEED_CRUISE", "AIRSPEED_MAX", "ROLL_LIMIT_DEG")
#: ArduPlane's defaults for the TECS limits (m/s), used when a vehicle does not report them.
TECS_DEFAULT_M_S: Final = 5.0


@dataclass(frozen=True)
class Airframe:
    """An aircraft's envelope (see the module docstring); every figure finite and positive, min < cruise <= max."""

    name: str
    airspeed_min_m_s: float
    airspeed_cruise_m_s: float
    airspeed_max_m_s: float
    roll_limit_deg: float
    climb_max_m_s: float
    sink_max_m_s: float

    def __post_init__(self) -> None:
        figures = {k: v for k, v in asdict(self).items() if k != "name"}
        for key, value in figures.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{self.name}: {key} must be a finite positive number, got {value!r}")
        if not self.airspeed_min_m_s < self.airspeed_max_m_s:
            raise ConfigError(f"{self.name}: AIRSPEED_MIN {self.airspeed_min_m_s:g} m/s is not below AIRSPEED_MAX "
                              f"{self.airspeed_max_m_s:g} m/s")
        if not self.roll_limit_deg < 90.0:
            raise ConfigError(f"{self.name}: ROLL_LIMIT_DEG must be below 90, got {self.roll_limit_deg:g}")

    @classmethod
    def from_params(cls, params: Mapping[str, float], name: str = "the vehicle") -> Airframe:
        """The envelope from ArduPlane parameter values; ConfigError naming what is missing or wrong. A cruise
        speed outside [min, max] is taken as the nearest end (ArduPlane does the same with its target)."""
        missing = [p for p in REQUIRED_PARAMS if p not in params]
        if missing:
            raise ConfigError(f"{name} did not report {', '.join(missing)}: without its airspeed range and bank "
                              "limit the primitives cannot be fitted to it")
        lo, hi = float(params["AIRSPEED_MIN"]), float(params["AIRSPEED_MAX"])
        cruise = min(max(float(params["AIRSPEED_CRUISE"]), lo), hi)
        return cls(name, lo, cruise, hi, float(params["ROLL_LIMIT_DEG"]),
                   float(params.get("TECS_CLMB_MAX", TECS_DEFAULT_M_S)),
                   float(params.get("TECS_SINK_MAX", TECS_DEFAULT_M_S)))

    def as_dict(self) -> dict[str, float | str]:
        """For the log's metadata."""
        return asdict(self)


#: The project's simulated Cessna 172 (``mav.params.default_params`` serves these figures): the climb and sink
#: limits are its autopilot's, what it flies an altitude change commanded "as fast as allowed" at.
CESSNA_172: Final = Airframe("Cessna 172", airspeed_min_m_s=20.0, airspeed_cruise_m_s=90.0 * KT_TO_M_S,
                             airspeed_max_m_s=80.0, roll_limit_deg=30.0, climb_max_m_s=3.0, sink_max_m_s=3.0)
