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
import warnings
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
#: A METAR's variable wind up to this speed (kt) is flown as calm.
VARIABLE_CALM_KT: Final = 6.0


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

    @classmethod
    def from_metar(cls, text: str) -> WindSpec:
        """The wind of a METAR report ("KBTP 151953Z 25012G18KT 10SM CLR 05/M03 A3012": 12 kt from 250, gusts to
        18), parsed with the ``metar`` package. Calm (00000KT) and a variable wind of at most VARIABLE_CALM_KT
        ("VRB03KT") are calm; a stronger variable wind has no direction to fly and is refused; so is a report
        without a wind group or one the parser cannot read (ConfigError, one sentence)."""
        from metar import Metar

        try:
            with warnings.catch_warnings():  # unparsed groups are warned about: the wind group is what counts
                warnings.simplefilter("ignore")
                report = Metar.Metar(" ".join(str(text).split()), strict=False)
        except Exception as exc:  # the parser raises its own ParserError and plain ValueErrors
            raise ConfigError(f"--metar: cannot read {text!r}: {str(exc).splitlines()[0]}") from None
        if report.wind_speed is None:
            raise ConfigError(f"--metar: the report {text!r} has no wind group (e.g. 25012G18KT)")
        speed = float(report.wind_speed.value("KT"))
        gust = float(report.wind_gust.value("KT")) if report.wind_gust is not None else None
        if report.wind_dir is None:  # VRB
            if speed <= VARIABLE_CALM_KT and gust is None:
                return cls("calm")
            raise ConfigError(f"--metar: a variable wind of {speed:g} kt has no direction to fly; give --wind "
                              "SPEED_KT@DIR_DEG instead")
        if speed == 0.0 and gust is None:
            return cls("calm")
        from_deg = float(report.wind_dir.value()) % 360.0
        if speed > MAX_WIND_KT or (gust is not None and gust > MAX_WIND_KT):
            raise ConfigError(f"--metar: a wind of {speed:g} kt (gusts {gust}) is beyond {MAX_WIND_KT:g} kt")
        return cls("fixed", speed, from_deg, gust)

    @property
    def reported(self) -> bool:
        """A wind a pilot is told (a fixed wind or a METAR's; calm too): the planner predicts with its mean. A
        ``random`` wind is the weather nobody reported."""
        return self.mode != "random"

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


# --- the runway in use ---------------------------------------------------------------------------------------

#: The start or goal name that means "the runway in use" (``runway_into`` picks it from the wind).
RUNWAY_IN_USE: Final = "R"
#: Headwind components closer than this (kt) are a tie: the calm-wind runway is then used.
RUNWAY_TIE_KT: Final = 1.0
#: Runway of a calm wind or a tie (KBTP's runway 26: the project's default landing, and the one of the paper).
CALM_WIND_RUNWAY: Final = "R26"
#: A Cessna 172's maximum demonstrated crosswind component (kt): above it the choice is reported as beyond it.
MAX_CROSSWIND_KT: Final = 15.0


@dataclass(frozen=True)
class RunwayChoice:
    """The runway in use for a wind: ``runway`` ("R08" / "R26"), its headwind (kt, negative: tailwind) and
    crosswind (kt, magnitude) components of the mean wind and of the gusts' peak, and why (one sentence)."""

    runway: str
    headwind_kt: float
    crosswind_kt: float
    reason: str

    @property
    def beyond_crosswind_limit(self) -> bool:
        return self.crosswind_kt > MAX_CROSSWIND_KT


def components_kt(speed_kt: float, from_deg: float, runway: str) -> tuple[float, float]:
    """(headwind, crosswind) components (kt) of a wind of ``speed_kt`` from ``from_deg`` on ``runway``."""
    angle = math.radians(from_deg - airfield.runway_heading_deg(runway))
    return speed_kt * math.cos(angle), abs(speed_kt * math.sin(angle))


def runway_into(spec: WindSpec, wind: Wind) -> RunwayChoice:
    """The runway with the larger headwind component of ``wind``'s mean (a tie within RUNWAY_TIE_KT, calm
    included: CALM_WIND_RUNWAY), as a pilot picks it from the reported wind. The crosswind reported is that of the
    gust speed when ``spec`` gives one (the peak a pilot must handle)."""
    speed_kt = wind.speed_m_s / KT_TO_M_S
    head = {r: components_kt(speed_kt, wind.from_deg, r) for r in airfield.RUNWAY_GOALS}
    (a, (ha, _)), (b, (hb, _)) = head.items()
    if abs(ha - hb) < RUNWAY_TIE_KT:
        runway, why = CALM_WIND_RUNWAY, f"the wind ({wind}) favours neither runway: the calm-wind runway"
    else:
        runway = a if ha > hb else b
        why = f"{head[runway][0]:.0f} kt of headwind on it in {wind}"
    peak = spec.gust_kt if spec.mode == "fixed" and spec.gust_kt is not None else speed_kt
    cross = components_kt(peak, wind.from_deg, runway)[1]
    if cross > MAX_CROSSWIND_KT:
        why += f"; its crosswind of {cross:.0f} kt is beyond a C172's demonstrated {MAX_CROSSWIND_KT:g} kt"
    return RunwayChoice(runway, head[runway][0], cross, why)


def resolve_runway_in_use(start: str, goal: str, spec: WindSpec, seed: int | None
                          ) -> tuple[str, str, RunwayChoice | None]:
    """``start`` and ``goal`` with RUNWAY_IN_USE replaced by the runway into the wind ``spec`` draws for ``seed``,
    and the choice (None when neither names it)."""
    if RUNWAY_IN_USE not in (start, goal):
        return start, goal, None
    choice = runway_into(spec, spec.draw(seed))
    return (choice.runway if start == RUNWAY_IN_USE else start, choice.runway if goal == RUNWAY_IN_USE else goal,
            choice)
