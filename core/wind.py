"""Wind: what the user asks for (``WindSpec``: calm, random, or SPEED_KT@DIR_DEG[Ggust]) and what one flight
gets (``Wind``: a mean wind and its gusts), drawn from the flight's seed.

Directions are meteorological, as in a METAR: the true bearing the wind blows FROM (deg), speeds in knots at the
edges and m/s inside. ``Wind.vector_m_s`` is the runway-frame velocity of the air (the direction it moves
TOWARD), what ``core.kinematic.step`` and the simulators take.

``random`` (the product's default for flights and evaluation: light wind) draws per flight, from its seed:
direction uniform in [0, 360) degrees, mean speed uniform in [0, RANDOM_MAX_KT] (10 kt), gusts with a standard
deviation of GUST_FRACTION (20 %) of the mean speed per horizontal axis. A fixed ``SPEED_KT@DIR_DEG`` has no
gusts unless a gust speed is given (``15@250G20``: gusts to 20 kt, a standard deviation of a third of the
difference, so that the gust speed is about the 3-sigma peak).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from core.units import KT_TO_M_S

#: ``random``: the largest mean wind drawn (kt), and the gusts' standard deviation as a fraction of the mean.
RANDOM_MAX_KT: Final = 10.0
GUST_FRACTION: Final = 0.2
#: Largest wind accepted (kt): above a Cessna 172's useful range it is surely a typo.
MAX_WIND_KT: Final = 60.0
_FIXED: Final = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*@\s*(\d+(?:\.\d+)?)\s*(?:[Gg]\s*(\d+(?:\.\d+)?))?\s*$")
MODES: Final = ("calm", "random", "fixed")


@dataclass(frozen=True)
class Wind:
    """One flight's wind: mean ``speed_m_s`` from true bearing ``from_deg``, gusts of ``gust_std_m_s`` per axis."""

    speed_m_s: float = 0.0
    from_deg: float = 0.0
    gust_std_m_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("speed_m_s", "from_deg", "gust_std_m_s"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ConfigError(f"wind {name} must be finite, got {v!r}")
        if self.speed_m_s < 0 or self.gust_std_m_s < 0:
            raise ConfigError(f"wind speed and gusts must be >= 0, got {self.speed_m_s!r}, {self.gust_std_m_s!r}")

    @property
    def vector_m_s(self) -> NDArray[np.float64]:
        """(2,) runway-frame velocity of the air (m/s, toward), the mean wind without gusts."""
        toward = float(airfield.bearing_deg_to_course(self.from_deg + 180.0))
        return np.array([self.speed_m_s * math.cos(toward), self.speed_m_s * math.sin(toward)])

    @property
    def calm(self) -> bool:
        return self.speed_m_s == 0.0 and self.gust_std_m_s == 0.0

    def __str__(self) -> str:
        if self.calm:
            return "calm"
        text = f"{self.speed_m_s / KT_TO_M_S:.0f} kt from {self.from_deg:03.0f}"
        return text + (f", gusts {self.gust_std_m_s / KT_TO_M_S:.1f} kt rms" if self.gust_std_m_s > 0 else "")


CALM: Final = Wind()


@dataclass(frozen=True)
class WindSpec:
    """What ``--wind`` asked for: ``mode`` "calm", "random" or "fixed" (then ``speed_kt`` from ``from_deg``, gusts to
    ``gust_kt`` when given). ``parse`` reads the option's text; ``draw(seed)`` is one flight's ``Wind``."""

    mode: str = "calm"
    speed_kt: float = 0.0
    from_deg: float = 0.0
    gust_kt: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"wind mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (0.0 <= self.speed_kt <= MAX_WIND_KT):
            raise ConfigError(f"wind speed must be 0..{MAX_WIND_KT:g} kt, got {self.speed_kt!r}")
        if not (0.0 <= self.from_deg <= 360.0):
            raise ConfigError(f"wind direction must be 0..360 degrees, got {self.from_deg!r}")
        if self.gust_kt is not None and not (self.speed_kt <= self.gust_kt <= MAX_WIND_KT):
            raise ConfigError(f"gusts must be between the wind speed and {MAX_WIND_KT:g} kt, got {self.gust_kt!r}")

    @classmethod
    def parse(cls, text: str) -> WindSpec:
        """"calm", "random", or "SPEED_KT@DIR_DEG" with an optional "G" and gust speed ("12@250", "15@250G20")."""
        t = str(text).strip().lower()
        if t in ("calm", "random"):
            return cls(t)
        m = _FIXED.match(t)
        if m is None:
            raise ConfigError(f"--wind must be calm, random or SPEED_KT@DIR_DEG[Ggust] (e.g. 12@250G18), got {text!r}")
        gust = float(m.group(3)) if m.group(3) is not None else None
        from_deg = float(m.group(2))
        if from_deg > 360.0:  # a typo, not a direction: 400 must not be flown as 040
            raise ConfigError(f"wind direction must be 0..360 degrees, got {from_deg:g} in {text!r}")
        return cls("fixed", float(m.group(1)), from_deg % 360.0, gust)  # METAR's 360 (north) is 0

    def __str__(self) -> str:
        if self.mode != "fixed":
            return self.mode
        gust = f"G{self.gust_kt:g}" if self.gust_kt is not None else ""
        return f"{self.speed_kt:g}@{self.from_deg:g}{gust}"

    def draw(self, seed: int | None) -> Wind:
        """The wind of one flight (the same for the same seed; ``random`` only depends on the seed)."""
        if self.mode == "calm":
            return CALM
        if self.mode == "fixed":
            gust = 0.0 if self.gust_kt is None else (self.gust_kt - self.speed_kt) / 3.0 * KT_TO_M_S
            return Wind(self.speed_kt * KT_TO_M_S, self.from_deg, gust)
        rng = np.random.default_rng([0x57494E44, 0 if seed is None else int(seed)])  # "WIND"
        speed = float(rng.uniform(0.0, RANDOM_MAX_KT)) * KT_TO_M_S
        return Wind(speed, float(rng.uniform(0.0, 360.0)), GUST_FRACTION * speed)
