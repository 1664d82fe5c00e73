"""Other aircraft in KBTP's traffic pattern: flown live by the simulator (``PatternTraffic``), and as a receiver
of their ADS-B reports knows them (``TrafficPicture``: the latest report per aircraft, stale ones forgotten,
constant-velocity prediction).

Each aircraft flies closed left-traffic circuits of the runway in use, touch-and-go after touch-and-go, as a
student in the pattern does: upwind from the threshold, a climbing left turn onto the crosswind, downwind at
pattern altitude, base, and a descending final to the threshold. The circuit is a rectangle in the runway's
pattern frame with each corner a constant-rate 90-degree turn, flown at a constant ground speed, so a position is
an exact function of time (no integration, nothing to drift): the aircraft starts at a seeded point of its circuit
and moves along it. Aircraft differ (drawn from the seed) in speed (65-90 kt), pattern width (0.8-1.45 km abeam,
wider where its 30-degree-bank turns need it),
base leg (1.5-2.6 km past the threshold), upwind leg (0.6-1.4 km past the runway's far end), altitude (+-100 ft
about the pattern altitude) and where in the circuit they start; aircraft k of a seed is the same whatever the
number of aircraft.

Frames as everywhere (``core.airfield``): the runway frame, x along the runway from the 08 threshold, y to its
left. Runway 26's circuit lies south of the runway (y < 0), runway 08's north: the same circuit turned by 180
degrees about the runway's midpoint.

Vertical profile along the circuit (height above the field): from 50 ft at the threshold it climbs on the upwind
and crosswind to the pattern altitude, which it keeps on the downwind; it descends on the base to 600 ft and on
the final, linearly with distance, to 50 ft at the threshold. The vertical speed reported is the profile's slope
times the ground speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Final

import numpy as np

from core import airfield
from core.units import FT_TO_M, KT_TO_M_S

#: At most this many other aircraft (TrajAir's busiest scenes hold 8 aircraft in all).
MAX_TRAFFIC: Final = 8
#: ICAO address of aircraft k: this + k (in the range ICAO leaves for national use; unique per aircraft).
ICAO_BASE: Final = 0xA0_0000
#: The corners are level constant-rate turns at this bank angle (rad).
BANK_RAD: Final = math.radians(30.0)
#: A crosswind and a base leg are at least this long (m): the width is widened when the turns need it.
MIN_SIDE_LEG_M: Final = 200.0
_G: Final = 9.80665
#: Height above the field at the threshold, on both ends of the circuit (m).
THRESHOLD_HEIGHT_M: Final = 50.0 * FT_TO_M
#: Height at the end of the base leg (m above the field).
BASE_END_HEIGHT_M: Final = 600.0 * FT_TO_M


@dataclass(frozen=True)
class TrafficState:
    """Where one other aircraft is at ``time_s``: its ICAO address and callsign, position in the runway frame (m, m
    MSL), course over ground (rad, runway frame, counter-clockwise from +x), ground speed and vertical speed
    (m/s, up positive)."""

    icao: int
    callsign: str
    time_s: float
    x_m: float
    y_m: float
    alt_m_msl: float
    course_rad: float
    speed_m_s: float
    vs_m_s: float


@dataclass(frozen=True)
class Circuit:
    """One aircraft's circuit in the pattern frame of runway 26 (landing toward -x, traffic south): the rectangle
    x in [x_upwind, x_base], y in [-width, 0], corners rounded with radius ``radius_m``, flown at ``speed_m_s``
    counter-clockwise seen from above (left turns) starting from the 26 threshold toward -x."""

    speed_m_s: float
    width_m: float
    x_base_m: float
    x_upwind_m: float
    pattern_alt_m_msl: float

    @property
    def radius_m(self) -> float:
        return self.speed_m_s**2 / (_G * math.tan(BANK_RAD))

    @cached_property
    def legs(self) -> tuple[tuple[str, float], ...]:
        """(kind, length m) of each piece in flying order from the runway 26 threshold: straight legs and the
        four quarter turns between them."""
        r = self.radius_m
        arc = 0.5 * math.pi * r
        upwind = airfield.RUNWAY_LENGTH_M - self.x_upwind_m - r  # threshold (x = L) to the first turn
        cross = self.width_m - 2 * r
        down = self.x_base_m - self.x_upwind_m - 2 * r
        base = self.width_m - 2 * r
        final = self.x_base_m - r - airfield.RUNWAY_LENGTH_M
        return (("upwind", upwind), ("turn", arc), ("crosswind", cross), ("turn", arc), ("downwind", down),
                ("turn", arc), ("base", base), ("turn", arc), ("final", final))

    @cached_property
    def _ends(self) -> tuple[float, ...]:
        """Path distance (m) at the end of each piece of ``legs``."""
        return tuple(float(e) for e in np.cumsum([length for _, length in self.legs]))

    @property
    def length_m(self) -> float:
        return self._ends[-1]

    def at(self, s_m: float) -> tuple[float, float, float, float, float]:
        """(x, y, alt MSL, course, climb gradient dz/ds) at path distance ``s_m`` (taken modulo the length) from
        the threshold, in runway 26's frame."""
        s = s_m % self.length_m
        r = self.radius_m
        x, y, chi = airfield.RUNWAY_LENGTH_M, 0.0, math.pi  # at the 26 threshold, flying the landing direction
        travelled = 0.0
        for (kind, piece), end in zip(self.legs, self._ends, strict=True):
            d = min(max(s - travelled, 0.0), piece)  # flown of this piece
            if kind == "turn":  # a left turn about the centre to the left of the course
                cx, cy = x - r * math.sin(chi), y + r * math.cos(chi)
                chi += d / r
                x, y = cx + r * math.sin(chi), cy - r * math.cos(chi)
            else:
                x, y = x + d * math.cos(chi), y + d * math.sin(chi)
            if s <= end:
                break
            travelled = end
        alt, grad = self._profile(s)
        return x, y, alt, chi, grad

    def _profile(self, s: float) -> tuple[float, float]:
        """Altitude (m MSL) and its gradient along the path at distance ``s`` (0 <= s < length)."""
        ends = self._ends
        climb_end, down_end, base_end, total = ends[2], ends[4], ends[7], ends[-1]  # crosswind, downwind, onto final
        low = airfield.FIELD_ELEVATION_M + THRESHOLD_HEIGHT_M
        top = self.pattern_alt_m_msl
        base_low = airfield.FIELD_ELEVATION_M + BASE_END_HEIGHT_M
        if s < climb_end:
            g = (top - low) / climb_end
            return low + g * s, g
        if s < down_end:
            return top, 0.0
        if s < base_end:
            g = (base_low - top) / (base_end - down_end)
            return top + g * (s - down_end), g
        g = (low - base_low) / (total - base_end)
        return base_low + g * (s - base_end), g


class PatternTraffic:
    """``n`` aircraft (0 .. MAX_TRAFFIC) flying left-traffic circuits of ``runway`` ("R08" / "R26"), drawn from
    ``seed`` (module docstring). ``states(t)`` gives every aircraft's ``TrafficState`` at simulation time t."""

    def __init__(self, n: int, seed: int = 0, runway: str = "R26") -> None:
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_TRAFFIC:
            raise ValueError(f"traffic must be a whole number of aircraft in 0..{MAX_TRAFFIC}, got {n!r}")
        if runway not in airfield.RUNWAY_GOALS:
            raise ValueError(f"runway must be one of {', '.join(airfield.RUNWAY_GOALS)}, got {runway!r}")
        self.runway = runway
        self.circuits: list[Circuit] = []
        self._phase_m: list[float] = []
        for k in range(n):
            rng = np.random.default_rng([seed, k])
            speed = float(rng.uniform(65.0, 90.0)) * KT_TO_M_S
            radius = speed**2 / (_G * math.tan(BANK_RAD))
            width = max(float(rng.uniform(800.0, 1450.0)), 2 * radius + MIN_SIDE_LEG_M)
            circuit = Circuit(speed_m_s=speed, width_m=width,
                              x_base_m=airfield.RUNWAY_LENGTH_M + float(rng.uniform(1500.0, 2600.0)),
                              x_upwind_m=-float(rng.uniform(600.0, 1400.0)),
                              pattern_alt_m_msl=airfield.PATTERN_ALTITUDE_M_MSL
                              + float(rng.uniform(-100.0, 100.0)) * FT_TO_M)
            self.circuits.append(circuit)
            self._phase_m.append(float(rng.uniform(0.0, circuit.length_m)))

    def __len__(self) -> int:
        return len(self.circuits)

    def states(self, t_s: float) -> list[TrafficState]:
        out = []
        for k, (circuit, phase) in enumerate(zip(self.circuits, self._phase_m, strict=True)):
            x, y, alt, chi, grad = circuit.at(phase + circuit.speed_m_s * t_s)
            if self.runway == "R08":  # runway 26's circuit turned by 180 degrees about the midpoint
                x, y, chi = airfield.RUNWAY_LENGTH_M - x, -y, chi + math.pi
            chi = math.atan2(math.sin(chi), math.cos(chi))
            out.append(TrafficState(ICAO_BASE + k, f"TFC{k + 1}", float(t_s), x, y, alt, chi, circuit.speed_m_s,
                                    grad * circuit.speed_m_s))
        return out


#: A report not renewed for this long (s of the receiver's clock) is dropped: the aircraft is no longer seen.
STALE_S: Final = 10.0
#: At most this many aircraft are kept (a flood of addresses cannot grow the picture without bound).
MAX_TRACKED: Final = 32


class TrafficPicture:
    """The other aircraft as last heard, by ICAO address: ``update`` with each decoded report, ``current(now)``
    for those heard within ``stale_s``, ``predict`` to extrapolate them (not thread-safe: the owner locks).

    A report older than the one kept for its address is ignored (out of order); beyond ``max_tracked``
    addresses the one heard longest ago is dropped.
    """

    def __init__(self, stale_s: float = STALE_S, max_tracked: int = MAX_TRACKED) -> None:
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s must be finite and positive, got {stale_s!r}")
        if max_tracked < 1:
            raise ValueError(f"max_tracked must be at least 1, got {max_tracked!r}")
        self.stale_s = float(stale_s)
        self.max_tracked = int(max_tracked)
        self._latest: dict[int, TrafficState] = {}

    def update(self, report: TrafficState) -> None:
        kept = self._latest.get(report.icao)
        if kept is not None and report.time_s < kept.time_s:
            return
        self._latest[report.icao] = report
        if len(self._latest) > self.max_tracked:
            oldest = min(self._latest.values(), key=lambda s: s.time_s)
            del self._latest[oldest.icao]

    def current(self, now_s: float) -> list[TrafficState]:
        """The aircraft heard within ``stale_s`` before ``now_s`` (receiver clock, s), by address; older ones are
        forgotten. A report from after ``now_s`` (a clock set back by a reboot) is forgotten too."""
        keep = {a: s for a, s in self._latest.items() if now_s - self.stale_s <= s.time_s <= now_s + 1e-9}
        self._latest = keep
        return [keep[a] for a in sorted(keep)]

    def predict(self, now_s: float, times_s: np.ndarray) -> np.ndarray:
        """Constant-velocity positions (N, T, 3) (x, y, alt MSL) of the ``current(now_s)`` aircraft at the times
        ``times_s`` (T,) (same clock), each extrapolated from its own report; an aircraft whose report carries no
        velocity stays where it was reported."""
        aircraft = self.current(now_s)
        t = np.asarray(times_s, dtype=float)
        out = np.empty((len(aircraft), t.size, 3))
        for k, s in enumerate(aircraft):
            dt = t - s.time_s
            moving = math.isfinite(s.speed_m_s) and math.isfinite(s.course_rad)
            vx = s.speed_m_s * math.cos(s.course_rad) if moving else 0.0
            vy = s.speed_m_s * math.sin(s.course_rad) if moving else 0.0
            vz = s.vs_m_s if math.isfinite(s.vs_m_s) else 0.0
            out[k, :, 0] = s.x_m + vx * dt
            out[k, :, 1] = s.y_m + vy * dt
            out[k, :, 2] = s.alt_m_msl + vz * dt
        return out
