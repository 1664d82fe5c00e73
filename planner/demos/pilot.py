"""The stochastic pilot model that generates KBTP traffic (the embedded default demonstration set).

A pilot model flies KBTP traffic with ``core.kinematic.step`` (waypoint guidance with bank and roll-rate limits,
in a slowly drifting wind). Each day draws a wind, which picks the runway (into the wind; 26 in light wind more
often than 08), and a Poisson number of flights at uniform times. Arrivals start 9.6-11.5 km out on a uniform
bearing; compliant ones fly the standard left-hand pattern: a 45-degree entry to the downwind (crossing
midfield 700-1000 ft above the pattern first when they come from the other side), base, final, ending just
past the threshold at 45-65 ft. About a third break the rules: straight-in (only from the approach side),
right-hand pattern, or an early base (turned within 400 m of the threshold). Departures lift off, climb
straight out to 750-1150 ft above the field, turn toward their sector's departure gate (6 km out) and leave past
9.7-11 km; a tenth of those that must turn 45 degrees or more turn early (250-480 ft). Pilots differ in pattern
width (0.8-1.45 km), base extension (1.5-2.6 km, so that the final is 1.1 km or more), pattern altitude (+-200
ft), glide angle (3-4.5 deg), speeds, bank (20-30 deg), climb and descent rates and guidance gains.
``_ar1_noise`` is the ADS-B-like position error (AR(1); by default 4 m horizontal, 2 m vertical, correlation
0.95 per second).

Each flight is a list of waypoints with target altitudes and airspeeds, built in a "pattern frame" in which
every runway looks like runway 26 (as in planner.guide): landing toward -x', left traffic on y' < 0. Runway 08's
pattern frame is the runway frame rotated by 180 degrees about the runway midpoint (x' = L - x, y' = -y, an
involution); a right-hand pattern mirrors y'. The pilots fly the waypoints with core.kinematic.step at
PILOT_DT_S sub-steps: L1 lateral guidance (Park, Deyst and How 2004) with fly-by waypoints, bank and roll-rate
limits, first-order altitude and airspeed control with climb/descent-rate limits, in the day's wind. Flights do
not see each other (no sequencing or spacing between aircraft).

This module plans and flies, and knows nothing of files: ``planner.demos.store.generate_demos`` draws the days
(``_plan_day``), flies them (``_fly``), adds the noise and writes the set. The store imports this module, never
the other way round. A change here that changes the generated traffic must bump
``planner.demos.store.GENERATOR_VERSION`` (part of the default set's cache name).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from core import airfield, angles, units
from core.errors import ConfigError
from core.kinematic import CHI, STATE_DIM, VS, V, X, Y, Z, horizontal_speed, step

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


#: Guidance sub-step (s); samples are recorded every 1 s.
PILOT_DT_S: Final = 0.5
_L: Final = airfield.RUNWAY_LENGTH_M
_FT: Final = units.FT_TO_M
_KT: Final = units.KT_TO_M_S
_FIELD: Final = airfield.FIELD_ELEVATION_M
_G: Final = 9.81


#: Strongest mean wind of a day (m/s, about 19 kt): stronger days are capped (training traffic stays home).
MAX_WIND_M_S: Final = 10.0


ARRIVAL_INTENTS: Final = ("compliant", "straight_in", "right_hand", "early_base")
DEPARTURE_INTENTS: Final = ("compliant", "early_turn")
BREAKING_INTENTS: Final = ("straight_in", "right_hand", "early_base", "early_turn")


@dataclass(frozen=True)
class PilotModelConfig:
    """Traffic and noise parameters of the generator (per day of ``day_length_s`` seconds of traffic).

    ``rule_breaking_fraction`` of the arrivals break the pattern rules (straight-in when they come from the
    approach side, right-hand pattern, early base); ``early_turn_fraction`` of the departures that must turn
    at least 45 degrees turn below 700 ft. ADS-B-like noise: an AR(1) error per axis with standard deviations
    ``noise_horizontal_m`` / ``noise_vertical_m`` and one-second correlation ``noise_correlation``. The days
    from ``days - round(test_fraction * days)`` on are written to ``processed_data/test``, the others to
    ``processed_data/train``.
    """

    flights_per_day: float = 24.0
    day_length_s: float = 10.0 * 3600.0
    arrival_fraction: float = 0.5
    rule_breaking_fraction: float = 1.0 / 3.0
    early_turn_fraction: float = 0.1
    mean_wind_m_s: float = 4.0
    noise_horizontal_m: float = 4.0
    noise_vertical_m: float = 2.0
    noise_correlation: float = 0.95
    max_flight_s: int = 1500
    test_fraction: float = 0.15

    def __post_init__(self) -> None:
        checks = {
            "flights_per_day": self.flights_per_day > 0,
            "day_length_s": self.day_length_s >= 600.0,
            "arrival_fraction": 0.0 <= self.arrival_fraction <= 1.0,
            "rule_breaking_fraction": 0.0 <= self.rule_breaking_fraction <= 1.0,
            "early_turn_fraction": 0.0 <= self.early_turn_fraction <= 1.0,
            "mean_wind_m_s": 0.0 <= self.mean_wind_m_s <= 15.0,
            "noise_horizontal_m": self.noise_horizontal_m >= 0.0,
            "noise_vertical_m": self.noise_vertical_m >= 0.0,
            "noise_correlation": 0.0 <= self.noise_correlation < 1.0,
            "max_flight_s": self.max_flight_s >= 60,
            "test_fraction": 0.0 <= self.test_fraction < 1.0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"PilotModelConfig: bad {name} = {getattr(self, name)!r}")


@dataclass
class _Plan:
    """One flight's plan in the runway frame (built in the pattern frame, converted)."""

    kind: str
    intent: str
    runway: str
    start: str
    goal: str
    day: int
    t0: int
    state0: Array  # (6,)
    wps: Array  # (K, 2) m
    alts: Array  # (K,) m MSL, target at each waypoint
    speeds: Array  # (K,) m/s airspeed on the leg that ends at each waypoint
    turn_agl: Array  # (K,) m: leave the leg ending at this waypoint once this high above the field (NaN: no)
    direct: BoolArray  # (K,) fly the leg ending at this waypoint direct to it (pursuit) rather than along it
    end_radius: float  # departures: done beyond this distance from the field centre (m); NaN for arrivals
    l1_m: float
    bank_max_rad: float
    roll_rate_rad_s: float
    climb_max_m_s: float
    descent_max_m_s: float
    alt_gain_1_s: float


def _pattern_to_runway(xy: Array, runway: str) -> Array:
    """Pattern frame <-> runway frame (an involution), points (..., 2)."""
    p = np.array(xy, dtype=float)
    if runway == "08":
        p[..., 0] = _L - p[..., 0]
        p[..., 1] = -p[..., 1]
    return p


def _course_to_runway(chi: float, runway: str) -> float:
    return float(angles.wrap_course_rad(chi + (math.pi if runway == "08" else 0.0)))


def _wind_at(day_wind: Array, t_abs: Array) -> Array:
    """(T, 2) wind (m/s) at absolute times (s) of a day: the day's mean plus a slow drift."""
    mean, amp, period, phase = day_wind[0:2], day_wind[2:4], day_wind[4], day_wind[5]
    s = np.sin(2.0 * np.pi * np.asarray(t_abs, dtype=float)[:, None] / period + phase + np.array([0.0, 1.3]))
    return mean[None, :] + amp[None, :] * s


def _draw_day_wind(rng: np.random.Generator, cfg: PilotModelConfig) -> Array:
    speed = min(rng.gamma(2.0, cfg.mean_wind_m_s / 2.0), MAX_WIND_M_S)
    theta = rng.uniform(-math.pi, math.pi)
    mean = np.array([speed * math.cos(theta), speed * math.sin(theta)])
    amp = rng.uniform(0.0, 1.0, size=2)
    return np.array([mean[0], mean[1], amp[0], amp[1], rng.uniform(3600.0, 4 * 3600.0),
                     rng.uniform(0, 2 * math.pi)])


def _day_runway(rng: np.random.Generator, day_wind: Array) -> str:
    """Runway into the wind; in light wind (|headwind| < 1 m/s) the calm-wind runway 26 with p = 0.6."""
    h = float(day_wind[0])
    if h >= 1.0:
        return "26"
    if h <= -1.0:
        return "08"
    return "26" if rng.random() < 0.6 else "08"


def _arrival_plan(rng: np.random.Generator, cfg: PilotModelConfig, runway: str, day: int, t0: int) -> _Plan:
    bearing = rng.uniform(0.0, 360.0)
    radius = rng.uniform(9600.0, 11500.0)
    course_out = float(airfield.bearing_deg_to_course(bearing))
    cx, cy = airfield.FIELD_CENTER_XY_M
    start_rw = np.array([cx + radius * math.cos(course_out), cy + radius * math.sin(course_out)])
    xs, ys = _pattern_to_runway(start_rw, runway)
    intent = "compliant"
    if rng.random() < cfg.rule_breaking_fraction:
        options = ["right_hand", "early_base"] + (["straight_in"] if xs >= _L + 2000.0 else [])
        intent = options[int(rng.integers(len(options)))]
    tpa = airfield.PATTERN_ALTITUDE_M_MSL + float(np.clip(rng.normal(0.0, 25.0), -60.0, 60.0))
    cruise = rng.uniform(2800.0, 4500.0) * _FT
    past = rng.uniform(20.0, 90.0)
    end_alt = _FIELD + rng.uniform(45.0, 65.0) * _FT
    gamma = math.radians(rng.uniform(3.0, 4.5))
    v_cruise = rng.uniform(95.0, 115.0) * _KT
    v_final = rng.uniform(60.0, 70.0) * _KT
    bank = math.radians(rng.uniform(20.0, 30.0))
    pts: list[tuple[float, float]] = [(xs, ys)]
    alts = [cruise]
    speeds = [v_cruise]
    direct_to: set[int] = set()
    if intent == "straight_in":
        d = rng.uniform(2500.0, 6000.0)
        side = 1.0 if ys >= 0 else -1.0
        pts += [(_L + d + rng.uniform(1000.0, 1800.0), side * rng.uniform(600.0, 1200.0)), (_L + d, 0.0)]
        alts += [min(cruise, _FIELD + 15.0 + (d + 1400.0) * math.tan(gamma) + 60.0),
                 _FIELD + 15.0 + d * math.tan(gamma)]
        speeds += [rng.uniform(80.0, 95.0) * _KT, rng.uniform(70.0, 85.0) * _KT]
    else:
        sigma = 1.0 if intent == "right_hand" else -1.0
        width = rng.uniform(800.0, 1450.0)
        join_x = _L / 2.0 + rng.uniform(-400.0, 300.0)
        a = (rng.uniform(900.0, 1600.0) + 1500.0) / math.sqrt(2.0)
        e0 = (join_x - a, sigma * (width + a))
        if intent == "early_base":
            ext = rng.uniform(250.0, 400.0)
            descent_x = _L + ext - rng.uniform(1200.0, 1600.0)
            base_alt = _FIELD + rng.uniform(400.0, 550.0) * _FT
            bank = math.radians(rng.uniform(27.0, 30.0))
            v_base = rng.uniform(62.0, 68.0) * _KT
            v_final = rng.uniform(60.0, 65.0) * _KT
        else:
            ext = rng.uniform(1500.0, 2600.0)
            descent_x = _L + rng.uniform(-300.0, 200.0)
            base_alt = min(_FIELD + rng.uniform(600.0, 850.0) * _FT, tpa - 30.0)
            v_base = rng.uniform(68.0, 78.0) * _KT
        final_alt = min(_FIELD + 15.0 + ext * math.tan(gamma), base_alt - 30.0)
        v_downwind = rng.uniform(75.0, 90.0) * _KT
        if np.sign(ys) == -sigma and abs(ys) > 1000.0:
            # from the side away from the pattern: cross midfield 700-1000 ft above the pattern, then turn
            # back onto the 45-degree entry
            xc = _L / 2.0 + rng.uniform(-300.0, 300.0)
            cross_alt = max(tpa + rng.uniform(700.0, 1000.0) * _FT, 2750.0 * _FT)
            pts += [(xc, -sigma * 1500.0), (xc, sigma * (width + rng.uniform(2200.0, 2800.0)))]
            alts += [cross_alt, cross_alt]
            speeds += [rng.uniform(85.0, 100.0) * _KT] * 2
            direct_to.add(len(pts))  # the turn back toward the entry: direct to its first point
        pts += [e0, (join_x, sigma * width), (descent_x, sigma * width), (_L + ext, sigma * width),
                (_L + ext, 0.0)]
        alts += [tpa, tpa, tpa, base_alt, final_alt]
        speeds += [v_downwind, v_downwind, v_downwind, v_base, v_final]
    pts.append((_L - past, 0.0))
    alts.append(end_alt)
    speeds.append(v_final)
    wps = _pattern_to_runway(np.array(pts), runway)
    first = wps[1] - wps[0]
    chi0 = math.atan2(first[1], first[0]) + math.radians(rng.uniform(-20.0, 20.0))
    state0 = np.array([wps[0, 0], wps[0, 1], cruise, float(angles.wrap_course_rad(chi0)), v_cruise, 0.0])
    start = airfield.SECTOR_GOALS[int(airfield.sector_of_bearing(bearing))]
    return _Plan("arrival", intent, runway, start, "R" + runway, day, t0, state0, wps, np.array(alts),
                 np.array(speeds), np.full(len(pts), np.nan), np.isin(np.arange(len(pts)), list(direct_to)),
                 math.nan, rng.uniform(220.0, 380.0), bank,
                 math.radians(rng.uniform(10.0, 15.0)), rng.uniform(2.5, 4.0),
                 rng.uniform(3.0, 4.5) if intent != "early_base" else 5.5, rng.uniform(0.08, 0.15))


def _departure_plan(rng: np.random.Generator, cfg: PilotModelConfig, runway: str, day: int, t0: int) -> _Plan:
    k = int(rng.integers(8))
    goal = airfield.SECTOR_GOALS[k]
    sector_course = float(airfield.bearing_deg_to_course(45.0 * k))
    runway_course = _course_to_runway(math.pi, runway)
    turn = abs(float(angles.wrap_course_rad(sector_course - runway_course)))
    intent = "compliant"
    if turn >= math.radians(45.0) and rng.random() < cfg.early_turn_fraction:
        intent = "early_turn"
    turn_agl = (rng.uniform(250.0, 480.0) if intent == "early_turn" else rng.uniform(750.0, 1150.0)) * _FT
    x0 = _L - rng.uniform(350.0, 700.0)
    y0 = rng.normal(0.0, 3.0)
    z0 = _FIELD + rng.uniform(20.0, 50.0) * _FT
    cruise = rng.uniform(2500.0, 5000.0) * _FT
    cx, cy = airfield.FIELD_CENTER_XY_M
    gate_c = sector_course + math.radians(rng.uniform(-4.0, 4.0))
    gate_r = 6000.0 + rng.uniform(-500.0, 500.0)
    exit_c = sector_course + math.radians(rng.uniform(-4.0, 4.0))
    pattern_pts = _pattern_to_runway(np.array([[x0, y0], [-6000.0, 0.0]]), runway)
    gate = (cx + gate_r * math.cos(gate_c), cy + gate_r * math.sin(gate_c))
    exit_pt = (cx + 13000.0 * math.cos(exit_c), cy + 13000.0 * math.sin(exit_c))
    wps = np.vstack([pattern_pts, [gate, exit_pt]])
    v_climb = rng.uniform(65.0, 78.0) * _KT
    v_out = rng.uniform(80.0, 105.0) * _KT
    climb = rng.uniform(2.5, 4.5)
    state0 = np.array([wps[0, 0], wps[0, 1], z0, runway_course, v_climb, climb])
    turn_at = np.array([np.nan, turn_agl, np.nan, np.nan])
    return _Plan("departure", intent, runway, "R" + runway, goal, day, t0, state0, wps,
                 np.array([z0, cruise, cruise, cruise]), np.array([v_climb, v_climb, v_out, v_out]), turn_at,
                 np.array([False, False, True, False]),
                 rng.uniform(9700.0, 11000.0), rng.uniform(220.0, 380.0), math.radians(rng.uniform(20.0, 30.0)),
                 math.radians(rng.uniform(10.0, 15.0)), climb, rng.uniform(3.0, 4.5), rng.uniform(0.08, 0.15))


def _anticipation(wps: Array, speeds: Array, bank: float, wind_m_s: float) -> Array:
    """(K,) distance (m) before waypoint k at which to turn onto the next leg (fly-by): R tan(turn / 2), with
    the turn radius R of the next leg's airspeed plus the wind speed (a tailwind widens the turn)."""
    k = len(wps)
    out = np.zeros(k)
    for i in range(1, k - 1):
        a = wps[i] - wps[i - 1]
        b = wps[i + 1] - wps[i]
        turn = abs(math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b)))
        radius = (speeds[i + 1] + wind_m_s) ** 2 / (_G * math.tan(bank))
        out[i] = radius * math.tan(min(turn, math.radians(100.0)) / 2.0)
    return out


def _leg_frame(wps: Array, rows: IntArray, leg: IntArray, state: Array) -> tuple[Array, Array, Array, Array,
                                                                                 Array, Array]:
    """Each flight's current leg from waypoint leg - 1 to waypoint leg: its start and end points (B, 2), length (B,)
    m, unit direction (B, 2), and the aircraft's along-track and cross-track (left positive) distances (B,) m."""
    a_pt, b_pt = wps[rows, leg - 1], wps[rows, leg]
    seg = b_pt - a_pt
    seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-6)
    u = seg / seg_len[:, None]
    rel = state[:, :2] - a_pt
    along = rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]
    cross = u[:, 0] * rel[:, 1] - u[:, 1] * rel[:, 0]
    return a_pt, b_pt, seg_len, u, along, cross


def _fly(plans: Sequence[_Plan], winds: Array, max_s: int) -> tuple[Array, IntArray]:
    """Fly every plan at once: positions (B, max_s, 3) m sampled at 1 Hz from the start state, and lengths (B,).

    ``winds`` (B, max_s, 2) m/s is the wind over each flight, second by second."""
    b = len(plans)
    kmax = max(len(p.wps) for p in plans)
    wps = np.zeros((b, kmax, 2))
    alts = np.zeros((b, kmax))
    speeds = np.zeros((b, kmax))
    turn_agl = np.full((b, kmax), np.nan)
    direct = np.zeros((b, kmax), dtype=bool)
    antic = np.zeros((b, kmax))
    n_wp = np.array([len(p.wps) for p in plans])
    for i, p in enumerate(plans):
        n = len(p.wps)
        wps[i, :n], alts[i, :n], speeds[i, :n], turn_agl[i, :n] = p.wps, p.alts, p.speeds, p.turn_agl
        direct[i, :n] = p.direct
        wps[i, n:], alts[i, n:], speeds[i, n:] = p.wps[-1], p.alts[-1], p.speeds[-1]
        antic[i, :n] = _anticipation(p.wps, p.speeds, p.bank_max_rad, float(np.hypot(*winds[i, 0])))
    l1 = np.array([p.l1_m for p in plans])
    bank_max = np.array([p.bank_max_rad for p in plans])
    roll_rate = np.array([p.roll_rate_rad_s for p in plans])
    climb_max = np.array([p.climb_max_m_s for p in plans])
    descent_max = np.array([p.descent_max_m_s for p in plans])
    k_alt = np.array([p.alt_gain_1_s for p in plans])
    end_radius = np.array([p.end_radius for p in plans])
    is_dep = np.isfinite(end_radius)
    state = np.array([p.state0 for p in plans]).reshape(b, STATE_DIM)
    # departures lift off crabbed into the wind, so that their ground track starts along the runway
    v2d0 = np.maximum(horizontal_speed(state[:, V], state[:, VS]), 1.0)
    c0 = state[:, CHI]
    w_perp = -winds[:, 0, 0] * np.sin(c0) + winds[:, 0, 1] * np.cos(c0)
    state[:, CHI] = np.where(is_dep, c0 - np.arcsin(np.clip(w_perp / v2d0, -0.5, 0.5)), c0)
    phi = np.zeros(b)
    leg = np.ones(b, dtype=np.int64)
    active = np.ones(b, dtype=bool)
    length = np.full(b, max_s, dtype=np.int64)
    out = np.zeros((b, max_s, 3))
    rows = np.arange(b)
    cx, cy = airfield.FIELD_CENTER_XY_M
    sub = int(round(1.0 / PILOT_DT_S))
    for t in range(max_s):
        out[:, t] = state[:, :3]
        # termination, judged on the recorded sample
        r = np.hypot(state[:, X] - cx, state[:, Y] - cy)
        _, _, seg_len, _, along, _ = _leg_frame(wps, rows, leg, state)
        done = np.where(is_dep, r >= end_radius, (leg >= n_wp - 1) & (along >= seg_len))
        finished = active & done
        length[finished] = t + 1
        active &= ~done
        if not active.any():
            break
        wind = winds[:, t]
        for _ in range(sub):
            a_pt, b_pt, seg_len, u, along, cross = _leg_frame(wps, rows, leg, state)
            # leg switching: fly-by anticipation, or the departure's turn once high enough
            agl = state[:, Z] - _FIELD
            trig = turn_agl[rows, leg]
            by_alt = np.isfinite(trig) & (agl >= trig)
            by_pos = (seg_len - along <= antic[rows, leg]) & (leg < n_wp - 1)
            switch = active & (by_alt | by_pos)
            if switch.any():
                hit = rows[switch & by_alt]
                wps[hit, leg[hit]] = state[hit, :2]
                alts[hit, leg[hit]] = state[hit, Z]
                leg = np.where(switch, np.minimum(leg + 1, n_wp - 1), leg)
                a_pt, b_pt, seg_len, u, along, cross = _leg_frame(wps, rows, leg, state)
            # L1 lateral guidance on the ground track
            v2d = horizontal_speed(state[:, V], state[:, VS])
            vg = np.stack([v2d * np.cos(state[:, CHI]) + wind[:, 0], v2d * np.sin(state[:, CHI]) + wind[:, 1]], 1)
            vg_n = np.maximum(np.hypot(vg[:, 0], vg[:, 1]), 1.0)
            ahead = np.sqrt(np.maximum(l1 * l1 - cross * cross, (0.3 * l1) ** 2))
            aim = a_pt + u * (along + ahead)[:, None] - state[:, :2]
            aim = np.where(direct[rows, leg][:, None], b_pt - state[:, :2], aim)
            eta = np.arctan2(vg[:, 0] * aim[:, 1] - vg[:, 1] * aim[:, 0], vg[:, 0] * aim[:, 0] + vg[:, 1] * aim[:, 1])
            s_eta = np.where(np.abs(eta) > np.pi / 2, np.sign(eta), np.sin(eta))
            a_lat = 2.0 * vg_n * vg_n / l1 * s_eta
            phi_cmd = np.clip(-np.arctan(a_lat / _G), -bank_max, bank_max)
            phi = phi + np.clip(phi_cmd - phi, -roll_rate * PILOT_DT_S, roll_rate * PILOT_DT_S)
            # altitude along the leg, with a feed-forward of the leg's gradient
            frac = np.clip(along / seg_len, 0.0, 1.0)
            a0, a1 = alts[rows, leg - 1], alts[rows, leg]
            h_ref = a0 + frac * (a1 - a0)
            vs = np.clip((a1 - a0) / seg_len * vg_n + k_alt * (h_ref - state[:, Z]), -descent_max, climb_max)
            v_ref = speeds[rows, leg]
            v = state[:, V] + np.clip(v_ref - state[:, V], -0.7 * PILOT_DT_S, 0.7 * PILOT_DT_S)
            ctrl = np.stack([v, vs, phi], axis=1)
            new = step(state, ctrl, PILOT_DT_S, wind)
            state = np.where(active[:, None], new, state)
    return out, length


def _plan_day(seed: int, day: int, cfg: PilotModelConfig) -> tuple[list[_Plan], Array]:
    rng = np.random.default_rng([seed, day, 0])
    day_wind = _draw_day_wind(rng, cfg)
    runway = _day_runway(rng, day_wind)
    n = max(1, int(rng.poisson(cfg.flights_per_day)))
    t0s = np.sort(rng.uniform(0.0, cfg.day_length_s, size=n)).astype(np.int64)
    plans = []
    for t0 in t0s:
        if rng.random() < cfg.arrival_fraction:
            plans.append(_arrival_plan(rng, cfg, runway, day, int(t0)))
        else:
            plans.append(_departure_plan(rng, cfg, runway, day, int(t0)))
    return plans, day_wind


def _ar1_noise(rng: np.random.Generator, n: int, sigma: Array, rho: float) -> Array:
    """(n, 3) stationary AR(1) errors with per-axis standard deviations ``sigma`` (3,) and lag-1 correlation."""
    e = rng.standard_normal((n, 3)) * sigma * math.sqrt(1.0 - rho * rho)
    out = np.empty((n, 3))
    out[0] = rng.standard_normal(3) * sigma
    for i in range(1, n):
        out[i] = rho * out[i - 1] + e[i]
    return out
