"""The motion-primitive library: 30 twenty-second primitives held as data, and the planner's rollouts.

A primitive holds airspeed, vertical speed and bank angle constant for DURATION_S seconds. Its samples
at t = 1, 2, ..., 20 s from the origin state (0, 0, 0, chi = 0) are generated once with
``core.kinematic.propagate``; a rollout from any state rotates them by the state's course and translates
them (the model is invariant under rotation and translation, so this equals propagating from that state).

Action order (the same in every variant, so an action index means the same everywhere):

    index = 15 * speed_i + 5 * vs_i + turn_i
    speed_i: 0 = 70 kt, 1 = 90 kt
    vs_i:    0 = level, 1 = climb 500 ft/min, 2 = descend 500 ft/min
    turn_i:  0 = straight, 1 = small left, 2 = small right, 3 = large left, 4 = large right

Left is counter-clockwise (course increases), i.e. a negative bank in the kinematic model's right-positive
convention. ``PrimitiveLibrary.on_runway_lattice`` turns the same primitives to target courses on the runway
frame's 45-degree lattice instead of by a fixed change, with a lead turn onto a landing's centre line
(``PrimitiveLibrary.heading_changes``); on the lattice they are exactly the fixed ones.

"paper": small/large = 45/90 degrees of heading change over the 20 s, with the bank that gives it (about 8/16
degrees at 70 kt, 10/20 at 90 kt). "authors": small/large = 7/15 degrees of bank, as in the
authors' code (about 38/84 degrees of turn at 70 kt, 30/65 at 90 kt).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from dataclasses import dataclass
from typing import Final, SupportsIndex

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core import airfield
from core.airfield import FIELD_ELEVATION_M, MIN_TARGET_HEIGHT_M, course_to_bearing_deg
from core.airframe import Airframe
from core.angles import wrap_course_rad, wrap_pi
from core.errors import ConfigError
from core.kinematic import (
    CHI,
    CONTROL_DIM,
    STATE_DIM,
    VS,
    V,
    X,
    Y,
    Z,
    bank_for_turn_rate,
    horizontal_speed,
    propagate,
    turn_rate,
)
from core.state import DEFAULT_CENTRIPETAL_M_S2, DEFAULT_CLIMB_RATE_M_S, AircraftState, Setpoint
from core.units import FPM_TO_M_S, KT_TO_M_S

FloatArray = NDArray[np.float64]

DURATION_S: Final = 20
#: The runway lattice of ``PrimitiveLibrary.on_runway_lattice``: target courses are multiples of this (deg) in
#: the runway frame, so the runway heading is one of them.
LATTICE_DEG: Final = 45.0
#: The centre-line intercept: ending at most one degree off the landing course per this many metres of offset
#: from the centre line, and between INTERCEPT_MIN_DEG and INTERCEPT_MAX_DEG (searched in INTERCEPT_STEP_DEG
#: steps; less than half the lattice, so that a straight primitive after it snaps back to the landing course),
#: from at most INTERCEPT_HALF_WIDTH_M beside the centre line, between INTERCEPT_PAST_M past the threshold and
#: INTERCEPT_RANGE_M before it (m).
INTERCEPT_M_PER_DEG: Final = 20.0
INTERCEPT_MIN_DEG: Final = 5.0
INTERCEPT_MAX_DEG: Final = 20.0
INTERCEPT_STEP_DEG: Final = 0.5
INTERCEPT_HALF_WIDTH_M: Final = 1000.0
INTERCEPT_PAST_M: Final = 100.0
INTERCEPT_RANGE_M: Final = 6000.0
#: A heading change within this of the nominal one (rad) is the nominal one (rounding on the lattice).
_NOMINAL_TOLERANCE_RAD: Final = 1e-9
SAMPLE_DT_S: Final = 1.0
#: Samples per primitive, at t = 1 .. DURATION_S s.
N_SAMPLES: Final = int(round(DURATION_S / SAMPLE_DT_S))
N_PRIMITIVES: Final = 30

AIRSPEEDS_KT: Final = (70.0, 90.0)
VERTICAL_SPEEDS_FPM: Final = (0.0, 500.0, -500.0)
#: Paper variant: heading change over the primitive, deg, counter-clockwise positive, in turn_i order.
PAPER_HEADING_CHANGES_DEG: Final = (0.0, 45.0, -45.0, 90.0, -90.0)
#: Authors variant: bank angle, deg, right-wing-down positive (so left turns are negative), in turn_i order.
AUTHORS_BANK_ANGLES_DEG: Final = (0.0, -7.0, 7.0, -15.0, 15.0)
N_SPEEDS: Final = len(AIRSPEEDS_KT)
N_VERTICAL_SPEEDS: Final = len(VERTICAL_SPEEDS_FPM)
N_TURNS: Final = len(PAPER_HEADING_CHANGES_DEG)
VARIANTS: Final = ("paper", "authors")
DEFAULT_VARIANT: Final = "paper"

_TURN_LABELS: Final = ("S", "L", "R", "L", "R")


def action_index(speed_i: int, vs_i: int, turn_i: int) -> int:
    """Action index of (speed_i, vs_i, turn_i) in the documented speed-major order."""
    if not (0 <= speed_i < N_SPEEDS and 0 <= vs_i < N_VERTICAL_SPEEDS and 0 <= turn_i < N_TURNS):
        raise ValueError(f"primitive indices out of range: speed {speed_i}, vs {vs_i}, turn {turn_i}")
    return (speed_i * N_VERTICAL_SPEEDS + vs_i) * N_TURNS + turn_i


@dataclass(frozen=True, eq=False)
class PrimitiveLibrary:
    """A library of A motion primitives as read-only arrays (A = 30 for the built-in variants).

    names: A labels such as "70kt/+500fpm/L45"; airspeed_m_s, vs_m_s, bank_rad (right positive): (A,);
    controls: (A, 3) = (v m/s, vs m/s, phi rad) for ``core.kinematic.step``; heading_change_rad: (A,) course
    change over the primitive (CCW positive, not wrapped); rel_samples: (A, N_SAMPLES, 6) states at
    t = 1 .. N_SAMPLES s (SAMPLE_DT_S apart) from the origin state (0, 0, 0, chi = 0).
    """

    variant: str
    names: tuple[str, ...]
    airspeed_m_s: FloatArray
    vs_m_s: FloatArray
    bank_rad: FloatArray
    controls: FloatArray
    heading_change_rad: FloatArray
    rel_samples: FloatArray
    #: The wind the planner was told (m/s along x, y, the air's velocity): every rollout drifts with it.
    wind_m_s: tuple[float, float] = (0.0, 0.0)
    #: 0: a primitive turns by its nominal heading change from the current course (the paper's primitives);
    #: > 0: its target course is the current course plus the nominal change, snapped to the nearest multiple
    #: of this angle in the runway frame (``heading_changes``), so courses stay on the runway's lattice.
    lattice_rad: float = 0.0
    #: With a lattice: the landing (course rad, threshold x m) whose centre line a primitive aiming along the
    #: landing course intercepts (``heading_changes``); None: no intercept.
    final: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        wind = tuple(float(w) for w in self.wind_m_s)
        if len(wind) != 2 or not all(math.isfinite(w) for w in wind):
            raise ValueError(f"PrimitiveLibrary.wind_m_s must be two finite numbers, got {self.wind_m_s!r}")
        object.__setattr__(self, "wind_m_s", wind)
        if not (math.isfinite(self.lattice_rad) and 0.0 <= self.lattice_rad <= math.pi):
            raise ValueError(f"PrimitiveLibrary.lattice_rad must be in [0, pi], got {self.lattice_rad!r}")
        if self.final is not None:
            final = tuple(float(f) for f in self.final)
            if len(final) != 2 or not all(math.isfinite(f) for f in final) or self.lattice_rad == 0.0:
                raise ValueError(f"PrimitiveLibrary.final must be (course rad, threshold x m) with a lattice, "
                                 f"got {self.final!r}")
            object.__setattr__(self, "final", final)
        n = len(self.names)
        expected = {
            "airspeed_m_s": (n,),
            "vs_m_s": (n,),
            "bank_rad": (n,),
            "controls": (n, CONTROL_DIM),
            "heading_change_rad": (n,),
            "rel_samples": (n, N_SAMPLES, STATE_DIM),
        }
        for field_name, shape in expected.items():
            arr = np.array(getattr(self, field_name), dtype=float)  # a private copy, then frozen
            if arr.shape != shape:
                raise ValueError(f"PrimitiveLibrary.{field_name} must have shape {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, field_name, arr)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def n_actions(self) -> int:
        return len(self.names)

    def with_wind(self, wind_m_s: ArrayLike) -> PrimitiveLibrary:
        """The same primitives, predicted in a constant wind (m/s along x, y) unless a rollout is given its own."""
        w = np.asarray(wind_m_s, dtype=float)
        return dataclasses.replace(self, wind_m_s=(float(w[0]), float(w[1])))

    def on_runway_lattice(self, scenario: airfield.Scenario | None = None) -> PrimitiveLibrary:
        """The same primitives with their target courses snapped to the runway frame's LATTICE_DEG lattice and,
        for a landing ``scenario``, the intercept of its runway's centre line (``heading_changes``)."""
        final = None
        if scenario is not None and scenario.is_landing:
            final = (airfield.landing_course_rad(scenario.goal), airfield.threshold_x_m(scenario.goal))
        return dataclasses.replace(self, lattice_rad=math.radians(LATTICE_DEG), final=final)

    def heading_changes(self, states: ArrayLike) -> FloatArray:
        """Heading change (rad, CCW positive) of each primitive from each state: (..., 6) -> (..., A).

        Without a lattice: the nominal ``heading_change_rad``. With one: target = lattice x round((chi +
        nominal) / lattice), so the straight primitives turn to the nearest lattice course and the turns to the
        next ones (the change is within half a lattice step of the nominal). With a ``final`` as well, a
        primitive whose target is the landing course, flown from within INTERCEPT_HALF_WIDTH_M of the centre
        line and INTERCEPT_PAST_M past to INTERCEPT_RANGE_M before the threshold, ends instead at the course
        landing course + theta (|theta| at most |offset| / INTERCEPT_M_PER_DEG, within INTERCEPT_MIN_DEG ..
        INTERCEPT_MAX_DEG: a steep intercept from afar, a gentle one near the centre line) after which one more
        primitive turning from theta back to the landing course ends on the centre line: the two constant-rate
        turns (from the deviation dev0 it has now to theta, then to 0) move it sideways by v2D DURATION_S
        (arc(dev0, theta) + arc(theta, 0)), arc(a, b) = (cos a - cos b) / (b - a), the mean of sin over the
        turn; theta makes that closest to minus its offset from the centre line (a lead turn from base, a gentle
        correction on final). The next decision plans it again from where the aircraft is."""
        s = np.asarray(states, dtype=float)
        nominal = self.heading_change_rad
        if self.lattice_rad == 0.0:
            return np.broadcast_to(nominal, s.shape[:-1] + nominal.shape).copy()
        chi = s[..., CHI, None]
        target = self.lattice_rad * np.round((chi + nominal) / self.lattice_rad)
        delta = target - chi
        if self.final is None:
            return delta
        course, x_threshold = self.final
        left = np.array([-math.sin(course), math.cos(course)])
        dx, dy = s[..., X, None] - x_threshold, s[..., Y, None]
        ahead = -(dx * math.cos(course) + dy * math.sin(course))  # m before the threshold
        offset = dx * left[0] + dy * left[1]  # m left of the centre line
        aiming = np.abs(wrap_course_rad(target - course)) < 1e-6
        near = (ahead >= -INTERCEPT_PAST_M) & (ahead <= INTERCEPT_RANGE_M) & (np.abs(offset) <= INTERCEPT_HALF_WIDTH_M)
        which = np.nonzero(np.broadcast_to(aiming & near, delta.shape))
        if not which[0].size:
            return delta
        dev0 = np.broadcast_to(wrap_course_rad(chi - course), delta.shape)[which][:, None]  # rad, left positive
        v2d = np.broadcast_to(horizontal_speed(self.airspeed_m_s, self.vs_m_s), delta.shape)[which][:, None]
        want = -np.broadcast_to(offset, delta.shape)[which][:, None]
        theta = np.radians(np.arange(-INTERCEPT_MAX_DEG, INTERCEPT_MAX_DEG + 1e-9, INTERCEPT_STEP_DEG))[None, :]
        limit = np.radians(np.clip(np.abs(want) / INTERCEPT_M_PER_DEG, INTERCEPT_MIN_DEG, INTERCEPT_MAX_DEG))
        sideways = v2d * DURATION_S * (_mean_sin(dev0, theta) + _mean_sin(theta, np.zeros_like(theta)))
        miss = np.where(np.abs(theta) <= limit + 1e-12, np.abs(sideways - want), np.inf)
        best = theta[0, np.argmin(miss, axis=1)]
        out = delta.copy()
        out[which] += best
        return out

    def relative(self, states: ArrayLike) -> FloatArray:
        """Every primitive's samples from each state, in the frame of its start (origin at the start, x along
        its course): (..., 6) -> (..., A, T, 6), or the library's ``rel_samples`` (A, T, 6) when no state needs
        other heading changes than the nominal ones (always without a lattice; on it, in the tree)."""
        s = np.asarray(states, dtype=float)
        if self.lattice_rad == 0.0:
            return self.rel_samples
        delta = self.heading_changes(s)
        off = np.abs(delta - self.heading_change_rad) > _NOMINAL_TOLERANCE_RAD
        if not off.any():
            return self.rel_samples
        rel = np.broadcast_to(self.rel_samples, delta.shape + self.rel_samples.shape[1:]).copy()
        rel[off] = self._arcs(delta[off], np.broadcast_to(np.arange(self.n_actions), delta.shape)[off])
        return rel

    def _arcs(self, delta: FloatArray, actions: NDArray[np.int64]) -> FloatArray:
        """Samples (K, T, 6) from the origin of primitives ``actions`` (K,) turning by ``delta`` (K,) rad at a
        constant rate over DURATION_S (``core.kinematic.step``'s exact arc)."""
        v2d = horizontal_speed(self.airspeed_m_s[actions], self.vs_m_s[actions])[:, None]
        w = (delta / DURATION_S)[:, None]
        t = self.sample_times_s[None, :]
        wt = w * t
        small = np.abs(w) < 1e-9
        safe = np.where(small, 1.0, w)
        out = np.empty(delta.shape + (N_SAMPLES, STATE_DIM))
        out[..., X] = v2d * np.where(small, t, np.sin(wt) / safe)
        out[..., Y] = v2d * np.where(small, wt * t / 2.0, 2.0 * np.sin(wt / 2.0) ** 2 / safe)  # 1 - cos, unrounded
        out[..., Z] = self.vs_m_s[actions][:, None] * t
        out[..., CHI] = wt
        out[..., V] = self.airspeed_m_s[actions][:, None]
        out[..., VS] = self.vs_m_s[actions][:, None]
        return out

    def _wind(self, wind: ArrayLike | None) -> ArrayLike | None:
        if wind is not None:
            return wind
        return self.wind_m_s if self.wind_m_s != (0.0, 0.0) else None

    @property
    def sample_times_s(self) -> FloatArray:
        """(N_SAMPLES,) times of the samples from the primitive's start, s."""
        return SAMPLE_DT_S * np.arange(1, N_SAMPLES + 1, dtype=float)

    def index(self, name: str) -> int:
        """Action index of a primitive name; ConfigError for an unknown name."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ConfigError(f"unknown primitive {name!r} in the {self.variant} library") from None

    def setpoint(self, action: SupportsIndex, state: AircraftState) -> Setpoint:
        """The GUIDED setpoint that flies primitive ``action`` from ``state`` (``primitive_setpoint``). The heading
        change is the one of the course over ground (``heading_changes`` of ``state.vector()``), so with a lattice
        the aircraft keeps the drift it has now as its crab angle and the target course lands on the lattice."""
        a = operator.index(action)
        return primitive_setpoint(state, float(self.airspeed_m_s[a]), float(self.vs_m_s[a]),
                                  float(self.heading_changes(state.vector())[a]), float(DURATION_S))

    def rollout(self, states: ArrayLike, wind: ArrayLike | None = None,
                relative: FloatArray | None = None) -> FloatArray:
        """Every primitive from every state: states (B, 6) -> (B, A, N_SAMPLES, 6).

        Equal (to rounding) to
        ``core.kinematic.propagate(states[b], controls[a], N_SAMPLES, SAMPLE_DT_S, wind)`` for each b, a,
        with CHI wrapped to [-pi, pi). Any leading shape works: (..., 6) -> (..., A, T, 6).
        ``wind``: optional constant wind velocity (m/s, runway frame), (2,) or (B, 2). ``relative``: this
        library's ``relative(states)``, when the caller has it already.
        """
        s = np.asarray(states, dtype=float)
        return self._place(s, self.relative(s) if relative is None else relative, self._wind(wind))

    def rollout_one(self, state: ArrayLike, action: SupportsIndex, wind: ArrayLike | None = None) -> FloatArray:
        """Primitive ``action`` from ``state`` (6,) -> (N_SAMPLES, 6) (or (..., 6) -> (..., N_SAMPLES, 6))."""
        a = operator.index(action)
        if not 0 <= a < self.n_actions:
            raise ValueError(f"action must be in [0, {self.n_actions}), got {action!r}")
        s = np.asarray(state, dtype=float)
        return self._place(s, self.relative(s)[..., a : a + 1, :, :], self._wind(wind))[..., 0, :, :]

    def rollout_each(self, states: ArrayLike, actions: ArrayLike) -> FloatArray:
        """Primitive ``actions[b]`` from ``states[b]``: states (B, 6), actions (B,) -> (B, N_SAMPLES, 6), in the
        library's wind."""
        s = np.asarray(states, dtype=float)
        a = np.asarray(actions, dtype=np.int64)
        if s.ndim != 2 or s.shape[1] != STATE_DIM or a.shape != s.shape[:1]:
            raise ValueError(f"states must be (B, {STATE_DIM}) and actions (B,), got {s.shape} and {a.shape}")
        if a.size and (a.min() < 0 or a.max() >= self.n_actions):
            raise ValueError(f"actions must be in [0, {self.n_actions})")
        rel = self.relative(s)
        rel = rel[a] if rel.ndim == 3 else rel[np.arange(a.size), a]  # (B, T, 6)
        chi0 = s[:, None, CHI]
        c, sn = np.cos(chi0), np.sin(chi0)
        out = np.empty(rel.shape)
        out[..., X] = s[:, None, X] + c * rel[..., X] - sn * rel[..., Y]
        out[..., Y] = s[:, None, Y] + sn * rel[..., X] + c * rel[..., Y]
        out[..., Z] = s[:, None, Z] + rel[..., Z]
        out[..., CHI] = wrap_course_rad(chi0 + rel[..., CHI])
        out[..., V] = rel[..., V]
        out[..., VS] = rel[..., VS]
        if self.wind_m_s != (0.0, 0.0):
            t = self.sample_times_s
            out[..., X] += self.wind_m_s[0] * t
            out[..., Y] += self.wind_m_s[1] * t
        return out

    def _place(self, s: FloatArray, rel: FloatArray, wind: ArrayLike | None) -> FloatArray:
        """Rotate by the start course and translate: s (..., 6), rel (A, T, 6) or (..., A, T, 6) -> (..., A, T, 6)."""
        if s.shape[-1:] != (STATE_DIM,):
            raise ValueError(f"states must have last axis {STATE_DIM}, got shape {s.shape}")
        start = s[..., None, None, :]  # (..., 1, 1, 6)
        chi0 = start[..., CHI]
        c, sn = np.cos(chi0), np.sin(chi0)
        rx, ry = rel[..., X], rel[..., Y]
        out = np.empty(s.shape[:-1] + rel.shape[-3:])
        out[..., X] = start[..., X] + c * rx - sn * ry
        out[..., Y] = start[..., Y] + sn * rx + c * ry
        out[..., Z] = start[..., Z] + rel[..., Z]
        out[..., CHI] = wrap_course_rad(chi0 + rel[..., CHI])
        out[..., V] = rel[..., V]
        out[..., VS] = rel[..., VS]
        if wind is not None:
            w = np.asarray(wind, dtype=float)
            if w.shape[-1:] != (2,):
                raise ValueError(f"wind must have last axis 2 (m/s along x, y), got shape {w.shape}")
            t = self.sample_times_s
            out[..., X] += w[..., 0, None, None] * t
            out[..., Y] += w[..., 1, None, None] * t
        return out


def _mean_sin(a: FloatArray, b: FloatArray) -> FloatArray:
    """Mean of sin over a constant-rate turn from angle ``a`` to ``b`` (rad): (cos a - cos b) / (b - a), sin a
    when they are equal."""
    d = b - a
    same = np.abs(d) < 1e-9
    return np.where(same, np.sin(a), (np.cos(a) - np.cos(b)) / np.where(same, 1.0, d))


def primitive_setpoint(
    state: AircraftState,
    airspeed_m_s: float,
    vs_m_s: float,
    heading_change_rad: float,
    duration_s: float = float(DURATION_S),
) -> Setpoint:
    """The GUIDED-mode setpoint that flies a motion primitive from ``state``.

    Airspeed ``airspeed_m_s``; target altitude current + vs * duration (the current one when vs = 0), reached
    at |vs| (500 ft/min when level), but never below MIN_TARGET_HEIGHT_M above the field (nor below the current
    altitude when that is lower: an aircraft just off the runway is not told to descend); target heading = the
    current heading + ``heading_change_rad`` (CCW positive, i.e. a positive change is a left turn); maximum
    centripetal acceleration v2D * |change| / duration, which makes the turn rate the primitive's (0 change gives
    the default, so small disturbances are corrected at a gentle rate).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be finite and positive, got {duration_s!r}")
    v2d = float(horizontal_speed(airspeed_m_s, vs_m_s))
    rate = abs(heading_change_rad) / duration_s
    heading = float(course_to_bearing_deg(state.heading_rad + heading_change_rad))
    extra = {} if rate == 0.0 else {"max_centripetal_m_s2": v2d * rate}
    floor = min(FIELD_ELEVATION_M + MIN_TARGET_HEIGHT_M, state.alt_m_msl)
    return Setpoint(
        airspeed_m_s=airspeed_m_s,
        alt_m_msl=max(state.alt_m_msl + vs_m_s * duration_s, floor),
        climb_rate_m_s=abs(vs_m_s) if vs_m_s != 0.0 else DEFAULT_CLIMB_RATE_M_S,
        heading_deg=heading,
        **extra,
    )


#: Tracking a primitive (``tracking_setpoint``): the setpoints aim this far ahead on its predicted path (s). About
#: the time constant of an autopilot's heading and altitude capture (ArduPlane's heading controller banks about
#: 0.9 degree per degree of error, which at 22 m/s is a 2-3 s capture; its TECS_TIME_CONST is 5 s), so that it
#: turns and climbs with the path instead of behind it.
TRACK_LOOKAHEAD_S: Final = 5.0
#: How much more centripetal acceleration than the primitive's own a tracking heading setpoint allows (at least
#: the default setpoint's): room to take back a lag.
TRACK_ACCEL_MARGIN: Final = 1.5
_TRACK_GRID_S: Final = 0.5
#: While a primitive flies, its heading and altitude targets are renewed every TRACK_PERIOD_S (simulation s) after
#: it was sent, the last at least TRACK_PERIOD_S / 2 before its end (``app.loop`` over MAVLink,
#: ``planner.episode`` in-process); a target is renewed only when it moved by TRACK_MIN_HEADING_DEG /
#: TRACK_MIN_ALT_M (``moved_targets``).
TRACK_PERIOD_S: Final = 2.0
TRACK_MIN_HEADING_DEG: Final = 1.0
TRACK_MIN_ALT_M: Final = 1.0


def moved_targets(sent: Setpoint, target: Setpoint) -> tuple[str, ...]:
    """Which of ``target``'s tracked fields ("alt_m_msl", "heading_deg") moved far enough from ``sent``'s to be
    renewed (TRACK_MIN_ALT_M, TRACK_MIN_HEADING_DEG; headings compared round the circle)."""
    moved = []
    if abs(target.alt_m_msl - sent.alt_m_msl) >= TRACK_MIN_ALT_M:
        moved.append("alt_m_msl")
    if abs(math.degrees(wrap_pi(math.radians(target.heading_deg - sent.heading_deg)))) >= TRACK_MIN_HEADING_DEG:
        moved.append("heading_deg")
    return tuple(moved)


def path_at(start: FloatArray, path: FloatArray, t: FloatArray) -> FloatArray:
    """Points (len(t), 3) x, y, z of the path ``start`` (6,) then ``path`` (N, 6) at 1 s spacing, at times ``t``
    (s from the start); past its end the last second's ground track goes on, level."""
    pts = np.vstack([start[None, :3], path[:, :3]])
    times = np.arange(len(pts), dtype=float)
    end_t = times[-1]
    inside = np.minimum(t, end_t)
    out = np.stack([np.interp(inside, times, pts[:, k]) for k in range(3)], axis=-1)
    beyond = np.maximum(t - end_t, 0.0)
    out[:, :2] += beyond[:, None] * (pts[-1, :2] - pts[-2, :2])[None, :]
    return out


def tracking_setpoint(start: ArrayLike, path: ArrayLike, elapsed_s: float, state: AircraftState, final: Setpoint,
                      lookahead_s: float = TRACK_LOOKAHEAD_S) -> Setpoint:
    """The setpoint that keeps an autopilot on a primitive's predicted path, ``elapsed_s`` into it, from where
    the aircraft is now (``state``). ``start`` (6,) is the state the primitive was sent from, ``path`` (N, 6) its
    predicted samples at 1 .. N s (``PrimitiveLibrary.rollout_one``), ``final`` the setpoint sent then
    (``primitive_setpoint``).

    An autopilot given only the end heading and altitude flies its own way there: ArduPlane's GUIDED heading
    control turns at the bank the centripetal limit allows, and in its simple plane model that turns a 90-degree
    primitive about 50 degrees in 20 s, ending 100 m off the predicted end. Pursuit keeps it on the path: the
    heading is toward the path's point ``lookahead_s`` ahead of the later of now and the path's nearest point
    (so the aim is never behind the aircraft), plus the crab angle the aircraft flies now; the altitude is the
    path's ``lookahead_s`` ahead, kept between the start's and ``final``'s (so never below the floor
    ``primitive_setpoint`` keeps), except that a climb always aims at least its climb rate x ``lookahead_s``
    above the aircraft: one that is above its path (after a steeper climb, e.g. a take-off) climbs on at the
    primitive's rate instead of levelling off until the path catches up, and none levels off before its end (a
    climb-out rule wants it climbing), at the price of ending up to that much above the path's end; airspeed
    and climb rate are ``final``'s, the centripetal limit TRACK_ACCEL_MARGIN times ``final``'s (at least the
    default). The airspeed is left alone: correcting it along the track (ArduPlane flies its target as indicated
    airspeed, 5-7% faster over the ground than predicted at pattern altitude) made ArduPlane's TECS trade the
    speed for height, climbing at up to 1.8 m/s on final in 3 of 3 SITL arrivals."""
    s0 = np.asarray(start, dtype=float)
    pts = np.asarray(path, dtype=float)
    if s0.shape != (STATE_DIM,) or pts.ndim != 2 or pts.shape[1] != STATE_DIM or len(pts) < 2:
        raise ValueError(f"tracking_setpoint: start (6,) and path (N >= 2, 6) expected, got {s0.shape}, {pts.shape}")
    if not (math.isfinite(elapsed_s) and math.isfinite(lookahead_s) and lookahead_s > 0):
        raise ValueError(f"tracking_setpoint: elapsed_s and lookahead_s > 0 must be finite, got {elapsed_s!r}, "
                         f"{lookahead_s!r}")
    grid = np.arange(0.0, len(pts) + 2.0 * lookahead_s + _TRACK_GRID_S, _TRACK_GRID_S)
    line = path_at(s0, pts, grid)
    nearest = float(grid[np.argmin(np.hypot(line[:, 0] - state.x_m, line[:, 1] - state.y_m))])
    aim_t = max(elapsed_s, nearest) + lookahead_s
    aim = path_at(s0, pts, np.array([aim_t, elapsed_s + lookahead_s]))
    course = math.atan2(aim[0, 1] - state.y_m, aim[0, 0] - state.x_m)
    crab = float(wrap_course_rad(state.heading_rad - state.course_rad))
    lo, hi = sorted((float(s0[Z]), final.alt_m_msl))
    alt = min(max(float(aim[1, 2]), lo), hi)
    if final.alt_m_msl > s0[Z]:
        alt = max(alt, state.alt_m_msl + final.climb_rate_m_s * lookahead_s)
    return final.replace(heading_deg=float(course_to_bearing_deg(course + crab)), alt_m_msl=alt,
                         max_centripetal_m_s2=max(TRACK_ACCEL_MARGIN * final.max_centripetal_m_s2,
                                                  DEFAULT_CENTRIPETAL_M_S2))


def _build(variant: str, turn_labels: tuple[str, ...], bank_or_turn: str,
           speeds_kt: tuple[float, ...] = AIRSPEEDS_KT, vertical_speeds_fpm: tuple[float, ...] = VERTICAL_SPEEDS_FPM
           ) -> PrimitiveLibrary:
    speed_kt, vs_fpm, turn_i = np.meshgrid(
        np.asarray(speeds_kt), np.asarray(vertical_speeds_fpm), np.arange(N_TURNS), indexing="ij"
    )
    speed_kt, vs_fpm, turn_i = speed_kt.ravel(), vs_fpm.ravel(), turn_i.ravel()  # speed-major order
    v = speed_kt * KT_TO_M_S
    vs = vs_fpm * FPM_TO_M_S
    if bank_or_turn == "turn":
        heading_change = np.radians(np.asarray(PAPER_HEADING_CHANGES_DEG)[turn_i])
        bank = bank_for_turn_rate(v, vs, heading_change / DURATION_S)
    else:
        bank = np.radians(np.asarray(AUTHORS_BANK_ANGLES_DEG)[turn_i])
        heading_change = turn_rate(v, vs, bank) * DURATION_S
    bank, heading_change = bank + 0.0, heading_change + 0.0  # no -0.0 for the straight primitives
    controls = np.stack([v, vs, bank], axis=-1)
    origin = np.zeros((len(v), STATE_DIM))
    origin[:, V], origin[:, VS] = v, vs
    rel = propagate(origin, controls, N_SAMPLES, SAMPLE_DT_S)
    names = tuple(
        f"{s:.0f}kt/{'0' if z == 0 else f'{z:+.0f}'}fpm/{turn_labels[t]}"
        for s, z, t in zip(speed_kt, vs_fpm, turn_i, strict=True)
    )
    return PrimitiveLibrary(
        variant=variant,
        names=names,
        airspeed_m_s=v,
        vs_m_s=vs,
        bank_rad=bank,
        controls=controls,
        heading_change_rad=heading_change,
        rel_samples=rel,
    )


@functools.cache
def paper_library() -> PrimitiveLibrary:
    """The paper's library: {70, 90} kt x {0, +-500} ft/min x heading change {0, +-45, +-90} deg in 20 s."""
    return _build("paper", _paper_labels(), "turn")


@functools.cache
def authors_library() -> PrimitiveLibrary:
    """The authors' code's library: the same speeds and vertical speeds, bank {0, +-7, +-15} deg."""
    labels = tuple(f"{lab}{abs(d):.0f}bank" for lab, d in zip(_TURN_LABELS, AUTHORS_BANK_ANGLES_DEG, strict=True))
    return _build("authors", labels, "bank")


def _paper_labels() -> tuple[str, ...]:
    return tuple(f"{lab}{abs(d):.0f}" for lab, d in zip(_TURN_LABELS, PAPER_HEADING_CHANGES_DEG, strict=True))


# --- fitted to an airframe ----------------------------------------------------------------------------------

#: The slow speed is this fraction of the fast one (70/90 kt in the paper), and at least STALL_MARGIN x min.
SLOW_TO_FAST: Final = AIRSPEEDS_KT[0] / AIRSPEEDS_KT[1]
STALL_MARGIN: Final = 1.25
#: Share of AIRSPEED_MAX, of the TECS limits and of ROLL_LIMIT_DEG a primitive may use.
ENVELOPE_SHARE: Final = 0.9
#: Two speeds closer than this are not two speeds.
MIN_SPEED_GAP_M_S: Final = 2.0


def c172_fits(airframe: Airframe) -> str:
    """"" when the paper's Cessna library is inside ``airframe``'s envelope, else why not (one clause)."""
    lib = paper_library()
    worst_bank = float(np.degrees(np.abs(lib.bank_rad).max()))
    v_lo, v_hi = float(lib.airspeed_m_s.min()), float(lib.airspeed_m_s.max())
    vs = float(np.abs(lib.vs_m_s).max())
    if v_hi > airframe.airspeed_max_m_s:
        return f"{AIRSPEEDS_KT[1]:.0f} kt ({v_hi:.1f} m/s) is above its AIRSPEED_MAX {airframe.airspeed_max_m_s:g} m/s"
    if v_lo < airframe.airspeed_min_m_s:
        return f"{AIRSPEEDS_KT[0]:.0f} kt ({v_lo:.1f} m/s) is below its AIRSPEED_MIN {airframe.airspeed_min_m_s:g} m/s"
    if vs > airframe.climb_max_m_s or vs > airframe.sink_max_m_s:
        return (f"500 ft/min ({vs:.2f} m/s) exceeds its TECS_CLMB_MAX {airframe.climb_max_m_s:g} or TECS_SINK_MAX "
                f"{airframe.sink_max_m_s:g} m/s")
    if worst_bank > airframe.roll_limit_deg:
        return f"a 90-degree turn needs {worst_bank:.0f} degrees of bank, above its ROLL_LIMIT_DEG"
    return ""


def airframe_library(airframe: Airframe) -> PrimitiveLibrary:
    """The paper's 30-primitive structure at speeds and rates ``airframe`` can fly: the fast speed its cruise
    (at most ENVELOPE_SHARE of AIRSPEED_MAX), the slow one SLOW_TO_FAST of it (at least STALL_MARGIN x
    AIRSPEED_MIN), climb and descent at 500 ft/min or ENVELOPE_SHARE of the TECS limits if lower, turns of 45 and
    90 degrees over 20 s. ConfigError (one sentence) when the envelope leaves no room for it."""
    fast = min(airframe.airspeed_cruise_m_s, ENVELOPE_SHARE * airframe.airspeed_max_m_s)
    slow = max(SLOW_TO_FAST * fast, STALL_MARGIN * airframe.airspeed_min_m_s)
    if fast - slow < MIN_SPEED_GAP_M_S:
        raise ConfigError(
            f"{airframe.name}'s airspeed range (AIRSPEED_MIN {airframe.airspeed_min_m_s:g}, AIRSPEED_CRUISE "
            f"{airframe.airspeed_cruise_m_s:g}, AIRSPEED_MAX {airframe.airspeed_max_m_s:g} m/s) leaves no room for "
            f"two primitive speeds {MIN_SPEED_GAP_M_S:g} m/s apart above {STALL_MARGIN:g} x AIRSPEED_MIN")
    vs_m_s = min(VERTICAL_SPEEDS_FPM[1] * FPM_TO_M_S,
                 ENVELOPE_SHARE * airframe.climb_max_m_s, ENVELOPE_SHARE * airframe.sink_max_m_s)
    vs_fpm = vs_m_s / FPM_TO_M_S
    speeds_kt = (slow / KT_TO_M_S, fast / KT_TO_M_S)
    lib = _build(f"paper@{airframe.name}", _paper_labels(), "turn", speeds_kt, (0.0, vs_fpm, -vs_fpm))
    bank = float(np.degrees(np.abs(lib.bank_rad).max()))
    if bank > ENVELOPE_SHARE * airframe.roll_limit_deg:
        raise ConfigError(f"{airframe.name} cannot turn 90 degrees in {DURATION_S} s at {fast:.1f} m/s: that needs "
                          f"{bank:.0f} degrees of bank, its ROLL_LIMIT_DEG is {airframe.roll_limit_deg:g}")
    return lib


#: ``library_for`` choices: the Cessna library, the one fitted to the airframe, or the first that can be flown.
LIBRARY_CHOICES: Final = ("auto", "c172", "airframe")


def library_for(airframe: Airframe, choice: str = "auto") -> PrimitiveLibrary:
    """The library to fly ``airframe`` with: "c172" the paper's (ConfigError if the airframe cannot fly it),
    "airframe" ``airframe_library``, "auto" the paper's when it fits, else the fitted one."""
    if choice not in LIBRARY_CHOICES:
        raise ConfigError(f"unknown primitive library choice {choice!r}; valid: {', '.join(LIBRARY_CHOICES)}")
    why = c172_fits(airframe)
    if choice == "c172" and why:
        raise ConfigError(f"the Cessna 172 primitives cannot be flown by {airframe.name}: {why}")
    if choice == "airframe" or why:
        return airframe_library(airframe)
    return paper_library()


def scaled_steps(steps: int, library: PrimitiveLibrary) -> int:
    """``steps`` decisions of the paper's library, as many for ``library`` as cover the same distance: scaled by
    the ratio of the two libraries' mean airspeeds."""
    ratio = float(paper_library().airspeed_m_s.mean() / library.airspeed_m_s.mean())
    return max(1, int(math.ceil(steps * ratio - 1e-9)))


def build_library(variant: str = DEFAULT_VARIANT) -> PrimitiveLibrary:
    """The library of a named variant ("paper" or "authors"); the same (immutable) object on every call."""
    if variant == "paper":
        return paper_library()
    if variant == "authors":
        return authors_library()
    raise ConfigError(f"unknown primitive library {variant!r}; valid: {', '.join(VARIANTS)}")
