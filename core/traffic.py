"""Other aircraft in KBTP's traffic pattern: flown live by the simulator (``PatternTraffic``), and as a receiver
of their ADS-B reports knows them (``TrafficPicture``: the latest report per aircraft, stale ones forgotten), and
as the planner sees them over a flight (``TrafficHistory`` of the reports, ``TrafficForecast``: where each was and
where it is predicted to be).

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
    for those heard within ``stale_s`` (not thread-safe: the owner locks).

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


#: Prediction models of ``TrafficForecast``: "cv" flies each aircraft's last report straight on (constant
#: velocity); "pattern" goes on with the turn it is in (its turn rate over the last two reports) until it flies along
#: or across the runway (a multiple of 90 degrees in the runway frame: the next leg of a circuit), then straight;
#: "circuit" knows the runway in use and flies an aircraft in its left-traffic circuit around it, leg after leg,
#: under each of CIRCUIT_SIZES (the aircraft may fly any of them: one prediction per size), and is "pattern" for
#: an aircraft that does not fly that circuit (``_circuit_path``).
PREDICTIONS: Final = ("circuit", "pattern", "cv")
#: The circuit sizes "circuit" predicts with, m: (upwind leg past the runway's far end, width abeam, base leg past
#: the threshold), the middle one first. The span of light-aircraft circuits at a field like KBTP's (0.4-0.8 NM
#: abeam, the base turn 0.8-1.4 NM past the threshold; the simulator's traffic draws its own from the same span).
CIRCUIT_SIZES: Final = ((1000.0, 1125.0, 2050.0), (600.0, 800.0, 1500.0), (1400.0, 1450.0, 2600.0))
#: An aircraft flies the circuit when it is within this of the runway's midpoint (m), its course within
#: CIRCUIT_COURSE_TOLERANCE_RAD of a leg's (or it is turning left) and it is on its circuit's side of the runway
#: (beyond CIRCUIT_SIDE_SLACK_M on the other side only on the upwind or final).
CIRCUIT_AREA_M: Final = 6000.0
CIRCUIT_COURSE_TOLERANCE_RAD: Final = math.radians(25.0)
CIRCUIT_SIDE_SLACK_M: Final = 300.0
#: A turn slower than this (rad/s) is flown straight on.
TURN_MIN_RAD_S: Final = math.radians(1.0)
#: The predicted horizontal position is uncertain by this much per second of lead time (m/s), up to
#: UNCERTAINTY_MAX_M: an aircraft may start a turn at any moment, which no prediction from its reports knows.
UNCERTAINTY_M_S: Final = 10.0
UNCERTAINTY_MAX_M: Final = 300.0
#: The same for the circuit prediction, whose nearest size knows the next corners (README, "Other traffic").
CIRCUIT_UNCERTAINTY_M_S: Final = 5.0
CIRCUIT_UNCERTAINTY_MAX_M: Final = 150.0
#: Predictions are tabulated every second this far ahead (s); beyond it they go straight on.
_TABLE_S: Final = 900


def _predicted_path(x: float, y: float, alt: float, vx: float, vy: float, vz: float, turn_rad_s: float,
                    model: str) -> np.ndarray:
    """(_TABLE_S + 1, 3) positions 0, 1, ... s after a report (``PREDICTIONS``)."""
    speed = math.hypot(vx, vy)
    chi = math.atan2(vy, vx)
    lead = np.arange(_TABLE_S + 1, dtype=float)
    if model == "cv" or abs(turn_rad_s) < TURN_MIN_RAD_S or speed <= 0.0:
        return np.stack([x + vx * lead, y + vy * lead, alt + vz * lead], axis=1)
    quarter = math.pi / 2
    q = chi / quarter
    target = (math.floor(q + 1e-9) + 1) * quarter if turn_rad_s > 0 else (math.ceil(q - 1e-9) - 1) * quarter
    turn_s = (target - chi) / turn_rad_s  # > 0: until the course reaches the next leg's
    t_turn = np.minimum(lead, turn_s)
    course = chi + turn_rad_s * t_turn
    radius = speed / turn_rad_s  # signed: left turns positive
    px = x + radius * (np.sin(course) - math.sin(chi)) + speed * math.cos(target) * (lead - t_turn)
    py = y - radius * (np.cos(course) - math.cos(chi)) + speed * math.sin(target) * (lead - t_turn)
    return np.stack([px, py, alt + vz * lead], axis=1)


def _circuit_path(x: float, y: float, alt: float, vx: float, vy: float, vz: float, turn_rad_s: float,
                  runway: str, sizes: tuple[float, float, float]) -> np.ndarray | None:
    """(_TABLE_S + 1, 3) positions 0, 1, ... s after a report of an aircraft flying the left-traffic circuit of
    ``runway`` ("08" / "26") with ``sizes`` (CIRCUIT_SIZES), or None when it is not flying that circuit
    (PREDICTIONS). Legs as ``Circuit`` flies them, in runway 26's frame (landing toward -x, traffic south):
    upwind/final along -x, crosswind -y, downwind +x, base +y. From the report the aircraft goes on with its left
    turn to the next leg, or straight on its leg, and turns left (at 30 degrees of bank) onto the next leg where the
    circuit's corner begins; a corner it is already past is turned at once. Altitude: the reported vertical speed,
    held between the threshold height and the higher of the aircraft's and the pattern's altitude plus 100 ft."""
    speed = math.hypot(vx, vy)
    if speed < 1.0:
        return None
    chi = math.atan2(vy, vx)
    if runway == "08":  # into runway 26's frame: turned by 180 degrees about the midpoint
        x, y, chi = airfield.RUNWAY_LENGTH_M - x, -y, chi + math.pi
    if math.hypot(x - airfield.RUNWAY_LENGTH_M / 2.0, y) > CIRCUIT_AREA_M or turn_rad_s < -TURN_MIN_RAD_S:
        return None
    quarter = math.pi / 2
    turning = turn_rad_s > TURN_MIN_RAD_S
    q = (chi - math.pi) / quarter  # 0 upwind / final, 1 crosswind, 2 downwind, 3 base
    if turning:
        leg = math.floor(q + 1e-9) + 1  # the leg the turn goes to
    else:
        leg = round(q)
        if abs(math.remainder(chi - math.pi - leg * quarter, math.tau)) > CIRCUIT_COURSE_TOLERANCE_RAD:
            return None
    target = math.pi + leg * quarter
    if leg % 4 != 0 and y > CIRCUIT_SIDE_SLACK_M:
        return None
    rate = _G * math.tan(BANK_RAD) / speed
    radius = speed / rate
    upwind, width, base = sizes
    width = max(width, 2 * radius + MIN_SIDE_LEG_M)
    corner = (lambda px, py: px - (radius - upwind),  # metres to go on each leg to its corner's start
              lambda px, py: py - (radius - width),
              lambda px, py: airfield.RUNWAY_LENGTH_M + base - radius - px,
              lambda px, py: -radius - py)
    out = np.empty((_TABLE_S + 1, 2))
    out[0] = x, y
    for k in range(1, _TABLE_S + 1):
        left = 1.0  # seconds of this step still to fly
        while left > 1e-9:
            if turning:
                dchi = min(rate * left, target - chi)
                cx, cy = x - radius * math.sin(chi), y + radius * math.cos(chi)
                chi += dchi
                x, y = cx + radius * math.sin(chi), cy - radius * math.cos(chi)
                left -= dchi / rate
                if target - chi <= 1e-12:
                    turning, chi = False, target
            else:
                to_go = corner[leg % 4](x, y)
                d = min(max(to_go, 0.0), speed * left)
                x, y = x + d * math.cos(chi), y + d * math.sin(chi)
                left -= d / speed
                if left > 1e-9:  # at the corner: the left turn onto the next leg
                    leg += 1
                    target, turning = math.pi + leg * quarter, True
        out[k] = x, y
    if runway == "08":
        out = np.stack([airfield.RUNWAY_LENGTH_M - out[:, 0], -out[:, 1]], axis=1)
    lead = np.arange(_TABLE_S + 1, dtype=float)
    low = airfield.FIELD_ELEVATION_M + THRESHOLD_HEIGHT_M
    high = max(alt, airfield.PATTERN_ALTITUDE_M_MSL + 100.0 * FT_TO_M)
    return np.column_stack([out, np.clip(alt + vz * lead, min(low, alt), high)])


class TrafficForecast:
    """Where the other aircraft were and will be, on one flight's clock (seconds since its start: the index of a
    sample of its 1 Hz history), as known at ``now_s``. ``positions(times)`` gives, per aircraft and time, x, y,
    alt MSL and the uncertainty of the horizontal position (m): up to now, dead-reckoned from the latest report at
    or before that time (the reports come every second), uncertainty 0; after now, predicted from the last report
    at or before now by ``model`` (``PREDICTIONS``; "circuit" flies the circuit of ``runway``, "08" or "26"),
    uncertain by ``uncertainty_m_s`` per second since that report up to ``uncertainty_max_m`` (by default
    UNCERTAINTY_M_S and UNCERTAINTY_MAX_M; CIRCUIT_UNCERTAINTY_M_S and CIRCUIT_UNCERTAINTY_MAX_M for an aircraft
    "circuit" flies around its circuit). A model may predict an aircraft ``hypotheses`` ways (where it may be):
    ``positions`` gives every aircraft once per hypothesis (identical up to now). Nothing (nan) before an
    aircraft's first report or once its report is more than ``stale_s`` older than min(t, now). Immutable: a
    search reads it while the flight records more.
    """

    def __init__(self, reports: list[np.ndarray], now_s: float, stale_s: float = STALE_S, model: str = "pattern",
                 uncertainty_m_s: float | None = None, uncertainty_max_m: float | None = None,
                 runway: str | None = None) -> None:
        if model not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(PREDICTIONS)}, got {model!r}")
        if model == "circuit" and runway not in ("08", "26"):
            raise ValueError(f"the circuit prediction needs the runway in use, 08 or 26, got {runway!r}")
        #: per aircraft, (n, 7) reports sorted by time: t, x, y, alt, vx, vy, vz
        self._reports = [np.array(r, dtype=float) for r in reports]
        self.now_s = float(now_s)
        self.stale_s = float(stale_s)
        self.model = model
        self.runway = runway
        self.hypotheses = len(CIRCUIT_SIZES) if model == "circuit" else 1
        #: per aircraft, the time of its last report at or before now, its predicted paths from there
        #: (hypotheses, _TABLE_S + 1, 3) and their uncertainty (m/s, up to m)
        self._paths: list[tuple[float, np.ndarray, float, float] | None] = []
        for r in self._reports:
            r.setflags(write=False)
            last = r[-1]
            if self.now_s - last[0] > self.stale_s:
                self._paths.append(None)
                continue
            turn = 0.0
            moving = math.hypot(last[4], last[5]) > 0.0 and len(r) >= 2 and math.hypot(r[-2, 4], r[-2, 5]) > 0.0
            if moving and 0.0 < last[0] - r[-2, 0] <= 2.0 + 1e-9:  # a report without velocity gives no turn
                before = math.atan2(r[-2, 5], r[-2, 4])
                turn = math.remainder(math.atan2(last[5], last[4]) - before, math.tau) / (last[0] - r[-2, 0])
            x, y, alt, vx, vy, vz = (float(v) for v in last[1:7])
            found = ([_circuit_path(x, y, alt, vx, vy, vz, turn, runway, sizes) for sizes in CIRCUIT_SIZES]
                     if model == "circuit" and runway is not None else [None])
            circuits = [c for c in found if c is not None]
            rate, cap = CIRCUIT_UNCERTAINTY_M_S, CIRCUIT_UNCERTAINTY_MAX_M
            if len(circuits) < len(found):
                simple = _predicted_path(x, y, alt, vx, vy, vz, turn, "cv" if model == "cv" else "pattern")
                circuits = [simple] * self.hypotheses
                rate, cap = UNCERTAINTY_M_S, UNCERTAINTY_MAX_M
            self._paths.append((float(last[0]), np.stack(circuits),
                                rate if uncertainty_m_s is None else float(uncertainty_m_s),
                                cap if uncertainty_max_m is None else float(uncertainty_max_m)))

    def __len__(self) -> int:
        return len(self._reports)

    def positions(self, times_s: np.ndarray, hypotheses: bool = True) -> np.ndarray:
        """(K * hypotheses, *times.shape, 4) x, y, alt MSL and the horizontal uncertainty (m) of each aircraft at
        ``times_s`` (flight clock), aircraft by aircraft and each by hypothesis, nan where it is not known.
        ``hypotheses=False``: (K, ...), each aircraft by its first (for "circuit" the middle size's) prediction."""
        t = np.asarray(times_s, dtype=float)
        h = self.hypotheses if hypotheses else 1
        out = np.full((len(self._reports), h) + t.shape + (4,), np.nan)
        known = np.minimum(t, self.now_s)
        ahead = t > self.now_s
        for k, (r, path) in enumerate(zip(self._reports, self._paths, strict=True)):
            i = np.searchsorted(r[:, 0], known, side="right") - 1
            ok = (i >= 0) & (known - r[np.maximum(i, 0), 0] <= self.stale_s)
            rep = r[np.maximum(i, 0)]  # (*times, 7)
            dt = (t - rep[..., 0])[..., None]
            pos = np.broadcast_to(rep[..., 1:4] + rep[..., 4:7] * dt, (h,) + t.shape + (3,))
            radius = np.zeros(t.shape)
            if path is not None and np.any(ahead):
                t_last, tables, rate, cap = path
                lead = np.clip(t - t_last, 0.0, _TABLE_S - 1e-9)
                j = lead.astype(np.int64)
                frac = (lead - j)[..., None]
                for a in range(h):
                    table = tables[a]
                    predicted = table[j] * (1.0 - frac) + table[j + 1] * frac
                    beyond = np.maximum(t - t_last - _TABLE_S, 0.0)[..., None] * (table[-1] - table[-2])
                    out[k, a, ..., :3] = np.where(ahead[..., None], predicted + beyond, pos[a])
                radius = np.where(ahead, np.minimum(rate * (t - t_last), cap), 0.0)
            else:
                out[k, :, ..., :3] = pos
            out[k, :, ..., :3] = np.where(ok[..., None], out[k, :, ..., :3], np.nan)
            out[k, :, ..., 3] = np.where(ok, radius, np.nan)
        return out.reshape((len(self._reports) * h,) + t.shape + (4,))


class TrafficHistory:
    """The other aircraft's reports over one flight, on its clock (see ``TrafficForecast``), by ICAO address:
    ``add`` each picture as it comes (a report already kept, or older than the last kept, is skipped),
    ``forecast(now)`` for a search. At most MAX_TRACKED aircraft and one report per second each are kept, so a
    flight's history stays small whatever the link brings: a new address takes the place of the one heard longest
    ago once that one is stale, and is not kept while all are fresh."""

    def __init__(self, stale_s: float = STALE_S) -> None:
        self.stale_s = float(stale_s)
        self._reports: dict[int, list[tuple[float, ...]]] = {}

    def __len__(self) -> int:
        return len(self._reports)

    def add(self, aircraft: list[TrafficState], clock_offset_s: float = 0.0) -> None:
        """Take reports whose ``time_s`` is on a clock ``clock_offset_s`` ahead of the flight's (the simulation time
        of the flight's start, for a receiver on simulation time)."""
        for s in aircraft:
            t = s.time_s - clock_offset_s
            kept = self._reports.get(s.icao)
            if kept is None:
                if len(self._reports) >= MAX_TRACKED:
                    oldest = min(self._reports, key=lambda a: self._reports[a][-1][0])
                    if t - self._reports[oldest][-1][0] <= self.stale_s:
                        continue
                    del self._reports[oldest]
                kept = self._reports[s.icao] = []
            elif t < kept[-1][0] + 1.0 - 1e-9:
                continue
            moving = math.isfinite(s.speed_m_s) and math.isfinite(s.course_rad)
            vx = s.speed_m_s * math.cos(s.course_rad) if moving else 0.0
            vy = s.speed_m_s * math.sin(s.course_rad) if moving else 0.0
            vz = s.vs_m_s if math.isfinite(s.vs_m_s) else 0.0
            kept.append((t, s.x_m, s.y_m, s.alt_m_msl, vx, vy, vz))

    def forecast(self, now_s: float, model: str | None = None, runway: str | None = None) -> TrafficForecast:
        """What is known at ``now_s`` (flight clock): every report up to then, predicted by ``model`` (on
        ``runway``'s circuit for "circuit"; by default "circuit" when a runway is in use, else "pattern")."""
        if model is None:
            model = "pattern" if runway is None else "circuit"
        reports = []
        for icao in sorted(self._reports):
            rows = [r for r in self._reports[icao] if r[0] <= now_s + 1e-9]
            if rows:
                reports.append(np.array(rows))
        return TrafficForecast(reports, now_s, self.stale_s, model, runway=runway)
