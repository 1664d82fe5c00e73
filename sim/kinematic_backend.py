"""The paper's kinematic aircraft behind the ``AircraftBackend`` protocol, with a rate-limited autopilot.

The dynamics are ``core.kinematic.step`` (never re-implemented here); this module only decides the control
(airspeed v, vertical speed vs, bank phi) held over each internal sub-step from the current ``Setpoint``:

- airspeed approaches its target at ``limits.airspeed_accel_m_s2``;
- vertical speed goes toward +-climb_rate until the target altitude, captured without overshoot
  (``sim.autopilot.vs_command``), changing at most ``limits.vs_accel_m_s2``;
- bank is the bank of the turn rate max_centripetal / v2D toward the target heading by the shortest way,
  captured without overshoot (``sim.autopilot.bank_command``), limited to ``limits.max_bank_rad`` and changing
  at most ``limits.roll_rate_rad_s``.

The setpoint's heading is the nose heading (degrees true), i.e. the model's CHI, which is air-relative: with
wind the course over ground differs. Wind is a constant runway-frame vector (m/s, the direction the air moves
towards) plus optional seeded gusts (first-order Gauss-Markov noise per axis, off by default).

Autopilot tracking error (``TrackingError``, off by default): a real autopilot never holds its targets exactly.
When it is on, each target (heading, altitude, airspeed) is flown with an error added that drifts in time, a
first-order Gauss-Markov process (zero mean, the given standard deviation, correlation time
``TrackingError.correlation_s``) started from its stationary distribution at ``reset``: the error of a real
autopilot (trim, sensor and control errors) wanders over tens of seconds whenever commands come, so how often
the targets are renewed (every 2 s while a primitive is tracked) does not change how noisy the flight is.
``setpoint`` still reports what was commanded. The gusts and the tracking error share the backend's seed but draw
from separate generators (``default_rng(seed)`` for the gusts, ``default_rng([seed, 1])`` for the tracking
error), so turning one on never changes the other's draws, and ``reset`` restarts both sequences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from core import kinematic
from core.airfield import bearing_deg_to_course
from core.angles import wrap_pi
from core.errors import SimulationError
from core.state import AircraftState, Setpoint
from core.units import KT_TO_M_S
from sim.autopilot import AutopilotLimits, bank_command, rate_limit, vs_command

#: Default internal integration step (s); ``step(dt)`` splits dt into equal sub-steps no longer than this.
DEFAULT_SUBSTEP_S = 0.05
#: Correlation time of the gust noise (s).
GUST_CORRELATION_S = 3.0
#: Indicative throttle for the telemetry only (the model has no engine): cruise setting at 70 kt level,
#: plus slopes per m/s of airspeed and per m/s of climb.
_THROTTLE_CRUISE = 0.55
_THROTTLE_PER_M_S_AIRSPEED = 0.02
_THROTTLE_PER_M_S_CLIMB = 0.12
_THROTTLE_REF_AIRSPEED_M_S = 70.0 * KT_TO_M_S
#: A biased airspeed target never goes below this fraction of the commanded airspeed (only matters for
#: tracking errors far larger than an autopilot's).
_MIN_AIRSPEED_TARGET_FRACTION = 0.5
#: Stream of the tracking-error generator: ``default_rng([seed, _TRACKING_STREAM])``.
_TRACKING_STREAM = 1


@dataclass(frozen=True)
class TrackingError:
    """Standard deviations of the autopilot's tracking error, one drifting error per target (module docstring).

    heading_deg: added to the heading target (deg); altitude_m: added to the altitude target (m);
    airspeed_m_s: added to the airspeed target (m/s). All finite and >= 0 (0 = that target is held exactly).
    correlation_s: the errors' correlation time (s, finite and > 0).
    """

    heading_deg: float
    altitude_m: float
    airspeed_m_s: float
    correlation_s: float = 20.0

    def __post_init__(self) -> None:
        for name in ("heading_deg", "altitude_m", "airspeed_m_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"tracking error {name} must be a finite number >= 0, got {value!r}")
        c = self.correlation_s
        if not (isinstance(c, int | float) and math.isfinite(c) and c > 0):
            raise ValueError(f"tracking error correlation_s must be a finite number > 0, got {c!r}")

    @property
    def std(self) -> np.ndarray:
        """(3,) the standard deviations in draw order: heading (deg), altitude (m), airspeed (m/s)."""
        return np.array([self.heading_deg, self.altitude_m, self.airspeed_m_s], dtype=float)


#: What a light aircraft's autopilot holds in smooth air: heading within a few degrees, altitude within about
#: 10 ft (3 m) and airspeed within about 1 kt (0.5 m/s): one standard deviation each, drifting over about a
#: primitive's 20 s.
DEFAULT_TRACKING_ERROR: Final = TrackingError(heading_deg=3.0, altitude_m=3.0, airspeed_m_s=0.5)


class KinematicBackend:
    """The kinematic model flying a ``Setpoint``.

    wind_m_s: constant wind (wx, wy) in the runway frame (m/s, direction the air moves towards);
    gust_std_m_s: standard deviation of the gust noise per axis (m/s, 0 = off); tracking: the autopilot's
    tracking error (None = off: the targets are flown exactly); seed: seed of the gust noise and of the
    tracking error (separate generators; each ``reset`` restarts both sequences; None = fresh ones at every
    ``reset``); substep_s: internal integration step (s); limits: the autopilot's limits.
    """

    def __init__(
        self,
        wind_m_s: tuple[float, float] = (0.0, 0.0),
        gust_std_m_s: float = 0.0,
        seed: int | None = None,
        substep_s: float = DEFAULT_SUBSTEP_S,
        limits: AutopilotLimits | None = None,
        tracking: TrackingError | None = None,
    ) -> None:
        wind = np.asarray(wind_m_s, dtype=float)
        if wind.shape != (2,) or not np.all(np.isfinite(wind)):
            raise ValueError(f"wind_m_s must be two finite numbers, got {wind_m_s!r}")
        if not (math.isfinite(gust_std_m_s) and gust_std_m_s >= 0):
            raise ValueError(f"gust_std_m_s must be finite and non-negative, got {gust_std_m_s!r}")
        if not (math.isfinite(substep_s) and substep_s > 0):
            raise ValueError(f"substep_s must be finite and positive, got {substep_s!r}")
        if tracking is not None and not isinstance(tracking, TrackingError):
            raise ValueError(f"tracking must be a TrackingError or None, got {tracking!r}")
        self._wind = wind
        self._gust_std = float(gust_std_m_s)
        self._seed = seed
        self._substep = float(substep_s)
        self.limits = limits if limits is not None else AutopilotLimits()
        self.tracking = tracking
        self._rng = np.random.default_rng(seed)
        self._tracking_rng = self._new_tracking_rng()
        self._gust = np.zeros(2)
        self._x = np.zeros(kinematic.STATE_DIM)
        self._phi = 0.0
        self._time = 0.0
        self._setpoint: Setpoint | None = None
        self._target_course = 0.0
        self._target_alt_m = 0.0
        self._target_airspeed_m_s = 0.0
        self._bias = np.zeros(3)  # the tracking error now: heading (deg), altitude (m), airspeed (m/s)
        self._state: AircraftState | None = None

    # -- protocol -------------------------------------------------------------------------------------------

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        """Place the aircraft at ``initial`` (position, heading, airspeed, vs, roll) flying ``setpoint``."""
        values = (initial.x_m, initial.y_m, initial.alt_m_msl, initial.heading_rad, initial.airspeed_m_s)
        if not all(math.isfinite(v) for v in values + (initial.vs_m_s, initial.roll_rad)):
            raise ValueError(f"initial state must be finite: {initial!r}")
        if initial.airspeed_m_s <= 0 or abs(initial.vs_m_s) >= initial.airspeed_m_s:
            raise ValueError(f"initial airspeed must be positive and exceed |vs|: {initial!r}")
        self._x = np.array(
            [
                initial.x_m,
                initial.y_m,
                initial.alt_m_msl,
                wrap_pi(initial.heading_rad),
                initial.airspeed_m_s,
                initial.vs_m_s,
            ]
        )
        bank_limit = self.limits.max_bank_rad
        self._phi = min(max(initial.roll_rad, -bank_limit), bank_limit)
        self._time = 0.0
        self._rng = np.random.default_rng(self._seed)
        self._tracking_rng = self._new_tracking_rng()
        self._bias = (self._tracking_rng.standard_normal(3) * self.tracking.std if self.tracking is not None
                      else np.zeros(3))
        self._gust = np.zeros(2)
        self._set_targets(setpoint)
        self._state = self._make_state()
        return self._state

    def command(self, setpoint: Setpoint) -> None:
        """Replace the targets; they take effect at the next ``step``."""
        self._require_reset()
        self._set_targets(setpoint)

    def step(self, dt: float) -> AircraftState:
        """Advance by ``dt`` s (> 0) in equal sub-steps of at most ``substep_s``; returns the new state."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and positive, got {dt!r}")
        self._require_reset()
        n = max(1, math.ceil(dt / self._substep - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep_once(h)
        self._time += dt
        self._state = self._make_state()
        return self._state

    @property
    def state(self) -> AircraftState:
        """The latest state (raises ``SimulationError`` before the first ``reset``)."""
        self._require_reset()
        assert self._state is not None
        return self._state

    @property
    def setpoint(self) -> Setpoint:
        """The targets being flown, as commanded (without the tracking error)."""
        self._require_reset()
        assert self._setpoint is not None
        return self._setpoint

    # -- internals ------------------------------------------------------------------------------------------

    def _require_reset(self) -> None:
        if self._state is None:
            raise SimulationError("the kinematic backend has not been reset yet")

    def _new_tracking_rng(self) -> np.random.Generator:
        seed = self._seed
        return np.random.default_rng(None if seed is None else [seed, _TRACKING_STREAM])

    def _set_targets(self, setpoint: Setpoint) -> None:
        self._setpoint = setpoint
        heading_deg, alt_m, airspeed_m_s = setpoint.heading_deg, setpoint.alt_m_msl, setpoint.airspeed_m_s
        if self.tracking is not None:
            bias = self._bias
            heading_deg = heading_deg + float(bias[0])
            alt_m = alt_m + float(bias[1])
            airspeed_m_s = max(airspeed_m_s + float(bias[2]), _MIN_AIRSPEED_TARGET_FRACTION * airspeed_m_s)
        self._target_course = float(bearing_deg_to_course(heading_deg))
        self._target_alt_m = alt_m
        self._target_airspeed_m_s = airspeed_m_s

    def _control(self, h: float) -> np.ndarray:
        """The (v, vs, phi) held over the next sub-step of ``h`` seconds, after the rate limits."""
        sp = self._setpoint
        assert sp is not None
        lim = self.limits
        v_now, vs_now = float(self._x[kinematic.V]), float(self._x[kinematic.VS])
        v = rate_limit(v_now, self._target_airspeed_m_s, lim.airspeed_accel_m_s2, h)
        vs_target = vs_command(self._target_alt_m - float(self._x[kinematic.Z]), sp.climb_rate_m_s, lim)
        vs = rate_limit(vs_now, vs_target, lim.vs_accel_m_s2, h)
        # Keep the flight path physical (|vs| < v) even for absurd climb-rate setpoints.
        vs = min(max(vs, -0.5 * v), 0.5 * v)
        v2d = float(kinematic.horizontal_speed(v, vs))
        error = wrap_pi(self._target_course - float(self._x[kinematic.CHI]))
        phi_target = bank_command(error, sp.max_centripetal_m_s2, v2d, lim)
        self._phi = rate_limit(self._phi, phi_target, lim.roll_rate_rad_s, h)
        return np.array([v, vs, self._phi])

    def _substep_once(self, h: float) -> None:
        if self.tracking is not None and self._setpoint is not None:  # the tracking error drifts (exact step)
            decay = math.exp(-h / self.tracking.correlation_s)
            noise = self._tracking_rng.standard_normal(3) * self.tracking.std
            self._bias = self._bias * decay + math.sqrt(1.0 - decay * decay) * noise
            self._set_targets(self._setpoint)
        control = self._control(h)
        wind = self._wind
        if self._gust_std > 0:
            decay = math.exp(-h / GUST_CORRELATION_S)
            noise = self._rng.standard_normal(2)
            self._gust = self._gust * decay + self._gust_std * math.sqrt(1.0 - decay * decay) * noise
            wind = wind + self._gust
        self._x = kinematic.step(self._x, control, h, wind)

    def _current_wind(self) -> np.ndarray:
        return self._wind + self._gust

    def _make_state(self) -> AircraftState:
        x = self._x
        v, vs, chi = float(x[kinematic.V]), float(x[kinematic.VS]), float(x[kinematic.CHI])
        v2d = float(kinematic.horizontal_speed(v, vs))
        wind = self._current_wind()
        gx = v2d * math.cos(chi) + float(wind[0])
        gy = v2d * math.sin(chi) + float(wind[1])
        ground = math.hypot(gx, gy)
        course = math.atan2(gy, gx) if ground > 1e-9 else chi
        throttle = (
            _THROTTLE_CRUISE
            + _THROTTLE_PER_M_S_AIRSPEED * (v - _THROTTLE_REF_AIRSPEED_M_S)
            + _THROTTLE_PER_M_S_CLIMB * vs
        )
        return AircraftState(
            time_s=self._time,
            x_m=float(x[kinematic.X]),
            y_m=float(x[kinematic.Y]),
            alt_m_msl=float(x[kinematic.Z]),
            course_rad=wrap_pi(course),
            heading_rad=chi,
            airspeed_m_s=v,
            groundspeed_m_s=ground,
            vs_m_s=vs,
            roll_rad=self._phi,
            # No angle of attack in this model: the pitch reported is the flight-path angle.
            pitch_rad=math.asin(max(-1.0, min(1.0, vs / v))) if v > 0 else 0.0,
            throttle=min(max(throttle, 0.0), 1.0),
        )
