"""JSBSim's Cessna 172 (``c172x`` from the jsbsim wheel) behind the ``AircraftBackend`` protocol.

This is the only module that owns an ``FGFDMExec``; it names properties only through
``sim.jsbsim_properties`` and converts to SI at its edge. The aircraft starts airborne at the requested state
with a full trim (``simulation/do_simple_trim = 1``) and runs at 120 Hz.

c172x has no airspeed or vertical-speed hold, so the project's autopilot is written here, running every frame:

- guidance (``sim.autopilot``, shared with the kinematic backend): the setpoint becomes a rate-limited
  airspeed target, a commanded vertical speed (captures the target altitude) and a commanded bank (the bank
  of the turn rate max_centripetal / v2D toward the target heading, captured without overshoot, <= 30 deg,
  changing at most 15 deg/s);
- airspeed -> throttle: PI with a vertical-speed feed-forward;
- vertical speed -> pitch -> elevator: a PI on the vertical-speed error adds to the flight-path angle plus the
  angle of attack, limited in pitch and in angle of attack (stall protection); a PI with pitch-rate damping
  then drives the elevator, through an inverse of the c172x elevator actuator's hysteresis; below 65 kt the
  commanded vertical speed gives way to airspeed (underspeed protection; calm flights never get that slow);
- bank -> aileron: PI with roll-rate damping and a roll-rate feed-forward; rudder: PI on the sideslip (turn
  coordination), a yaw damper and an aileron-rudder interconnect;
- flaps 10 deg during descents at low airspeed, where c172x cannot hold -500 ft/min clean even at idle.

The heading loop closes on the direction of the air-relative velocity (the kinematic model's CHI); the nose
heading differs from it by the sideslip, a fraction of a degree. State out: position from JSBSim's geodetic
position (``core.airfield.geodetic_to_runway``), course and groundspeed from the ground velocity, heading
from psi, true airspeed, climb rate, roll, pitch, throttle position.

Wind: a constant vector in the runway frame (m/s, the direction the air moves towards), like
``sim.kinematic_backend.KinematicBackend``; the aircraft starts with that airspeed relative to the air.

Turbulence (``gust_std_m_s`` > 0; off by default): JSBSim's own MIL-F-8785C Dryden model, ``atmosphere/turb-type``
3 (Milspec: the MIL-STD-1797A discretisation in Yeager, NASA CR-1998-206937), which disturbs all three velocity
components and the body rates. Its intensity comes from two settings (JSBSim's ``FGWinds::Turbulence``): below
1000 ft it is 0.1 x ``windspeed_at_20ft_AGL-fps`` per axis, above 2000 ft the severity's row of MIL-F-8785C
Fig. 7 (an integer 1..7, 0 = off), linear in between; JSBSim evaluates these heights above SEA LEVEL, so at KBTP
(field 1248 ft MSL) the field is in the blend and the pattern altitude (2248 ft MSL) above it.
``milspec_turbulence`` maps a gust standard deviation sigma (m/s per horizontal axis) to them: the wind at 20 ft
is 10 sigma (the intensity sigma near the field) and the severity is the row whose intensity at the pattern
altitude is nearest sigma (on a log scale); the rows there are about 0.6, 1.1, 2.1, 3.0, 4.2, 5.8 and 7.1 m/s,
so that is the resolution aloft, and the smallest turbulence JSBSim makes at altitude is about 0.6 m/s.
The vertical component is as strong as the horizontal ones there (isotropic) and correlated over about 15 s:
a climb at full throttle into such a downdraft is what the underspeed protection is for.
The turbulence starts after the trim, from a seeded generator (``atmosphere/randomseed``, the winds' own; or
``simulation/randomseed`` where JSBSim lacks it): the same seed flies the same trajectory, bit for bit, and
each ``reset`` restarts it. While it is on, the heading loop closes on the velocity relative to the total wind
(mean wind + turbulence), i.e. on the air-relative track the aircraft actually flies, so the gusts move the
aircraft as they do in the kinematic model instead of being chased as course errors.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Final

import jsbsim
import numpy as np

from core.airfield import (
    FIELD_ELEVATION_FT,
    PATTERN_ALTITUDE_FT_MSL,
    bearing_deg_to_course,
    course_to_bearing_deg,
    geodetic_to_runway,
    runway_to_geodetic,
)
from core.angles import wrap_pi
from core.errors import SimulationError
from core.state import AircraftState, Setpoint
from core.units import FT_TO_M, G_M_S2, KT_TO_M_S
from sim import jsbsim_properties as P
from sim.autopilot import AutopilotLimits, PIController, bank_command, rate_limit, vs_command

logger = logging.getLogger(__name__)

AIRCRAFT = "c172x"
FRAME_RATE_HZ = 120.0

# Facts of the c172x elevator channel (aircraft/c172x/c172x.xml), needed to invert its actuator: the command
# sum in [-1, 1] maps to -28..+23 degrees, the actuator has a hysteresis of 0.05 rad and a bias of 0.002 rad
# and clips at +-0.34 rad.
_ELEVATOR_DEG_NEG = 28.0
_ELEVATOR_DEG_POS = 23.0
_ELEVATOR_HYSTERESIS_RAD = 0.05
_ELEVATOR_BIAS_RAD = 0.002
_ELEVATOR_LIMIT_RAD = 0.34
_DEG_PER_RAD_JSBSIM = 1.0 / 0.01745
#: The hysteresis is re-crossed only for position changes larger than this (rad).
_ELEVATOR_DEADBAND_RAD = 1e-4

_FPS_TO_M_S = FT_TO_M

#: JSBSim's turbulence model used for gusts (``atmosphere/turb-type``): 3 = Milspec (Dryden spectrum).
TURBULENCE_TYPE_MILSPEC: Final = 3
#: MIL-F-8785C Fig. 7 as JSBSim tabulates it (``FGWinds`` POE_Table): the turbulence intensity (ft/s) of the
#: severities 1..7 at the two tabulated altitudes around the pattern altitude (ft, JSBSim reads them as MSL).
_MILSPEC_SIGMA_FPS: Final = (
    (1750.0, (2.2, 3.6, 6.9, 9.6, 13.0, 17.6, 21.5)),
    (3750.0, (1.5, 3.3, 7.4, 10.6, 16.0, 23.0, 28.4)),
)
#: Stream of the turbulence seed: ``SeedSequence([seed, _TURBULENCE_STREAM])``.
_TURBULENCE_STREAM = 2
#: MIL-F-8785C low-altitude model: intensity = this x the wind speed at 20 ft.
_MILSPEC_LOW_ALTITUDE_SIGMA_PER_WIND20 = 0.1


@dataclass(frozen=True)
class MilspecTurbulence:
    """JSBSim Milspec turbulence settings for a gust standard deviation: ``severity`` (1..7),
    ``windspeed_at_20ft_fps`` (ft/s), and ``sigma_m_s``, the intensity per axis (m/s) the severity gives at the
    pattern altitude."""

    severity: int
    windspeed_at_20ft_fps: float
    sigma_m_s: float


def milspec_sigma_m_s(severity: int, altitude_ft_msl: float = PATTERN_ALTITUDE_FT_MSL) -> float:
    """Turbulence intensity per axis (m/s) of a severity 1..7 at an altitude between 1750 and 3750 ft (clipped),
    interpolated in JSBSim's table as JSBSim does."""
    if not 1 <= severity <= len(_MILSPEC_SIGMA_FPS[0][1]):
        raise ValueError(f"severity must be 1..{len(_MILSPEC_SIGMA_FPS[0][1])}, got {severity!r}")
    (h0, row0), (h1, row1) = _MILSPEC_SIGMA_FPS
    f = min(max((altitude_ft_msl - h0) / (h1 - h0), 0.0), 1.0)
    return (row0[severity - 1] + f * (row1[severity - 1] - row0[severity - 1])) * _FPS_TO_M_S


def milspec_turbulence(gust_std_m_s: float) -> MilspecTurbulence | None:
    """The Milspec settings for gusts of ``gust_std_m_s`` per horizontal axis (None for 0: no turbulence)."""
    if not (math.isfinite(gust_std_m_s) and gust_std_m_s >= 0):
        raise ValueError(f"gust_std_m_s must be finite and non-negative, got {gust_std_m_s!r}")
    if gust_std_m_s == 0.0:
        return None
    rows = range(1, len(_MILSPEC_SIGMA_FPS[0][1]) + 1)
    severity = min(rows, key=lambda k: abs(math.log(milspec_sigma_m_s(k) / gust_std_m_s)))
    wind20_fps = gust_std_m_s / _MILSPEC_LOW_ALTITUDE_SIGMA_PER_WIND20 / _FPS_TO_M_S
    return MilspecTurbulence(severity, wind20_fps, milspec_sigma_m_s(severity))


@dataclass(frozen=True)
class JSBSimGains:
    """Gains and limits of the inner loops, tuned with ``benchmarks/jsbsim_fidelity.py``.

    Units are in the names: output per unit of input, aileron/rudder/throttle in JSBSim's normalised units,
    elevator in radians of deflection, pitch in radians. Roll: PI on the bank error, damping on the roll rate
    beyond the commanded one, and a feed-forward of the commanded roll rate. Pitch: PI on the pitch error plus
    pitch-rate damping. Vertical speed: a PI correction (limited to +-``vs_correction_limit_rad``) on top of
    the flight-path angle and the modelled angle of attack; pitch limits and ``alpha_max_rad`` bound it.
    Underspeed protection: below ``underspeed_floor_m_s`` the commanded vertical speed drops by
    ``underspeed_vs_per_m_s`` per m/s of deficit (airspeed before vertical speed, e.g. when a climb meets a
    sustained downdraft at full throttle); calm flights never reach the floor (their lowest airspeed is 67 kt in
    the tests and 69 kt in ``benchmarks/jsbsim_fidelity.py``).
    Airspeed: PI (integrating only within ``speed_integral_zone_m_s``) with feed-forwards of the commanded
    vertical speed, airspeed change and acceleration. Rudder: PI on the sideslip, a yaw damper and an
    aileron-rudder interconnect. Flaps: 10 degrees (``flap_norm``) while the commanded vertical speed is below
    ``flap_below_vs_m_s`` and the target airspeed below ``flap_max_airspeed_m_s``.
    """

    roll_kp_per_rad: float = 4.0
    roll_ki_per_rad_s: float = 0.2
    roll_kd_per_rad_s: float = 0.2
    roll_ff_per_rad_s: float = 1.0
    pitch_kp_rad_per_rad: float = 3.0
    pitch_ki_rad_per_rad_s: float = 0.8
    pitch_kq_rad_per_rad_s: float = 1.0
    vs_kp_rad_per_m_s: float = 0.03
    vs_ki_rad_per_m: float = 0.005
    vs_correction_limit_rad: float = math.radians(6.0)
    pitch_min_rad: float = math.radians(-10.0)
    pitch_max_rad: float = math.radians(14.0)
    alpha_max_rad: float = math.radians(11.0)
    underspeed_floor_m_s: float = 65.0 * KT_TO_M_S
    underspeed_vs_per_m_s: float = 4.0
    speed_kp_per_m_s: float = 0.2
    speed_ki_per_m: float = 0.02
    speed_integral_zone_m_s: float = 1.0
    throttle_per_vs_m_s: float = 0.08
    throttle_per_airspeed_m_s: float = 0.009
    throttle_per_accel_m_s2: float = 0.3
    rudder_kp_per_rad: float = 2.0
    rudder_ki_per_rad_s: float = 1.0
    yaw_damper_per_rad_s: float = 0.3
    rudder_per_aileron: float = 0.4
    flap_below_vs_m_s: float = -1.5
    flap_max_airspeed_m_s: float = 80.0 * KT_TO_M_S
    flap_norm: float = 1.0 / 3.0
    #: c172x's zero-lift angle of attack (its CLwbh table: CL = 0.25 at alpha 0, about 5.3 per rad).
    zero_lift_alpha_rad: float = -0.047
    #: Change of the trimmed angle of attack per degree of flap (c172x trims at 70 kt: -1.5 deg for 10 deg).
    alpha_per_flap_deg_rad: float = -0.0026


class _JSBSimLogger(jsbsim.FGLogger):
    """Routes JSBSim's console messages to Python logging (warnings and errors as warnings, the rest debug)."""

    def __init__(self) -> None:
        super().__init__()
        self._level = 0
        self._parts: list[str] = []

    def set_level(self, level: int) -> None:
        self._level = int(level)
        self._parts = []

    def file_location(self, filename: str, line: int) -> None:
        self._parts.append(f"{filename}:{line}: ")

    def message(self, message: str) -> None:
        self._parts.append(message)

    def format(self, format: int) -> None:
        pass

    def flush(self) -> None:
        text = "".join(self._parts).strip()
        self._parts = []
        if text:
            level = logging.WARNING if self._level >= int(jsbsim.LogLevel.WARN) else logging.DEBUG
            logger.log(level, "JSBSim: %s", text)


_thread_state = threading.local()


def _quiet_jsbsim() -> None:
    """Silence JSBSim's console output in the calling thread (its logger is thread-local)."""
    if getattr(_thread_state, "logger", None) is None:
        _thread_state.logger = _JSBSimLogger()
        jsbsim.set_logger(_thread_state.logger)
    jsbsim.FGJSBBase().debug_lvl = 0


class JSBSimBackend:
    """JSBSim c172x flying a ``Setpoint`` with the project's autopilot.

    wind_m_s: constant wind (wx, wy) in the runway frame (m/s, direction the air moves towards);
    gust_std_m_s: gusts (m/s per horizontal axis, 0 = off) flown as JSBSim's Milspec turbulence
    (``milspec_turbulence``); seed: seed of the turbulence (each ``reset`` restarts the same sequence; None = a
    fresh one at every ``reset``); limits: guidance limits shared with the kinematic backend; gains: inner-loop
    gains; root_dir: JSBSim data directory (default: the wheel's own, ``jsbsim.get_default_root_dir()``).
    """

    def __init__(
        self,
        wind_m_s: tuple[float, float] = (0.0, 0.0),
        gust_std_m_s: float = 0.0,
        seed: int | None = None,
        limits: AutopilotLimits | None = None,
        gains: JSBSimGains | None = None,
        root_dir: str | None = None,
    ) -> None:
        wx, wy = (float(w) for w in wind_m_s)
        if not (math.isfinite(wx) and math.isfinite(wy)):
            raise ValueError(f"wind_m_s must be two finite numbers, got {wind_m_s!r}")
        self._wind = (wx, wy)
        self._wind_ne = self._wind_north_east_m_s()
        self.turbulence = milspec_turbulence(float(gust_std_m_s))
        if seed is not None and (not isinstance(seed, int | np.integer) or seed < 0):
            raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
        self._seed = None if seed is None else int(seed)
        self.limits = limits if limits is not None else AutopilotLimits()
        self.gains = gains if gains is not None else JSBSimGains()
        self._root_dir = root_dir if root_dir is not None else jsbsim.get_default_root_dir()
        self._dt = 1.0 / FRAME_RATE_HZ
        self._fdm: jsbsim.FGFDMExec | None = None
        self._nodes: dict[str, jsbsim.FGPropertyNode] = {}
        self._setpoint: Setpoint | None = None
        self._state: AircraftState | None = None
        self._frames = 0
        self._time_goal = 0.0
        self._init_autopilot_state()

    # -- protocol -------------------------------------------------------------------------------------------

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        """Start airborne and trimmed at ``initial`` (position, heading, airspeed, vertical speed) flying
        ``setpoint``. The trim levels the wings; if no trim exists at the requested vertical speed, the
        aircraft is trimmed in level flight instead (logged) and the autopilot establishes the rest.
        Raises ``SimulationError`` when not even level flight can be trimmed (e.g. below the stall speed)."""
        values = (initial.x_m, initial.y_m, initial.alt_m_msl, initial.heading_rad, initial.airspeed_m_s)
        if not all(math.isfinite(v) for v in values + (initial.vs_m_s,)):
            raise ValueError(f"initial state must be finite: {initial!r}")
        if initial.airspeed_m_s <= 0 or abs(initial.vs_m_s) >= 0.5 * initial.airspeed_m_s:
            raise ValueError(f"initial airspeed must be positive and exceed 2 |vs|: {initial!r}")
        _quiet_jsbsim()
        self._state = None
        self._setpoint = setpoint
        gamma_deg = math.degrees(math.asin(initial.vs_m_s / initial.airspeed_m_s))
        flaps = self._flap_command(initial.vs_m_s, setpoint.airspeed_m_s)
        attempts = [(gamma_deg, flaps)]
        if flaps == 0.0 and gamma_deg < 0 and setpoint.airspeed_m_s < self.gains.flap_max_airspeed_m_s:
            attempts.append((gamma_deg, self.gains.flap_norm))
        if gamma_deg != 0.0:
            attempts.append((0.0, 0.0))
        for k, (gamma, flap) in enumerate(attempts):
            try:
                self._start(initial, gamma, flap)
                break
            except jsbsim.TrimFailureError as exc:
                if k == len(attempts) - 1:
                    raise SimulationError(
                        f"JSBSim {AIRCRAFT} cannot be trimmed at {initial.airspeed_m_s:.1f} m/s "
                        f"at {initial.alt_m_msl:.0f} m MSL"
                    ) from exc
                logger.info("trim failed at flight-path angle %.2f deg, flaps %.2f; trying the next", gamma, flap)
        self._frames = 0
        self._time_goal = 0.0
        self._init_autopilot_state()
        self._start_turbulence()
        self._state = self._make_state()
        return self._state

    def command(self, setpoint: Setpoint) -> None:
        """Replace the autopilot's targets; they take effect at the next ``step``."""
        self._require_reset()
        self._setpoint = setpoint

    def step(self, dt: float) -> AircraftState:
        """Advance by ``dt`` s (> 0), in whole 1/120 s frames: simulation time stays within one frame of the
        sum of the requested ``dt``s. Returns the new state."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and positive, got {dt!r}")
        self._require_reset()
        _quiet_jsbsim()
        fdm = self._fdm
        assert fdm is not None
        self._time_goal += dt
        n = int(math.floor(self._time_goal * FRAME_RATE_HZ + 1e-6)) - self._frames
        for _ in range(n):
            self._autopilot()
            if not fdm.run():
                raise SimulationError("JSBSim stopped running")
            self._frames += 1
        self._state = self._make_state()
        return self._state

    @property
    def state(self) -> AircraftState:
        """The latest state (raises ``SimulationError`` before the first ``reset``)."""
        self._require_reset()
        assert self._state is not None
        return self._state

    # -- extra read-outs (for tests and benchmarks) ----------------------------------------------------------

    @property
    def alpha_rad(self) -> float:
        """Angle of attack (rad)."""
        return self._get(P.aero_alpha_rad)

    @property
    def stalled(self) -> bool:
        """True while c172x's stall hysteresis is engaged."""
        return self._get(P.aero_stall_hyst_norm) > 0.0

    @property
    def flaps_deg(self) -> float:
        """Flap position (deg)."""
        return self._get(P.fcs_flap_pos_deg)

    @property
    def turbulence_ned_m_s(self) -> tuple[float, float, float]:
        """JSBSim's turbulence velocity now (m/s toward north, east, down; zeros without turbulence)."""
        return (
            self._get(P.atmosphere_turb_north_fps) * _FPS_TO_M_S,
            self._get(P.atmosphere_turb_east_fps) * _FPS_TO_M_S,
            self._get(P.atmosphere_turb_down_fps) * _FPS_TO_M_S,
        )

    # -- start-up ----------------------------------------------------------------------------------------------

    def _start(self, initial: AircraftState, gamma_deg: float, flap_norm: float) -> None:
        """A fresh FGFDMExec at ``initial``, trimmed (full) at ``gamma_deg`` with ``flap_norm`` flaps."""
        fdm = jsbsim.FGFDMExec(self._root_dir)
        fdm.set_debug_level(0)
        if not fdm.load_model(AIRCRAFT):
            raise SimulationError(f"JSBSim could not load {AIRCRAFT} from {self._root_dir}")
        fdm.set_dt(self._dt)
        self._fdm = fdm
        self._nodes = {}
        lat, lon, _ = runway_to_geodetic(initial.x_m, initial.y_m, initial.alt_m_msl)
        self._set(P.ic_lat_geod_deg, float(lat))
        self._set(P.ic_long_gc_deg, float(lon))
        self._set(P.ic_h_sl_ft, initial.alt_m_msl / FT_TO_M)
        self._set(P.ic_terrain_elevation_ft, FIELD_ELEVATION_FT)
        bearing_deg = float(course_to_bearing_deg(initial.heading_rad))
        self._set(P.ic_psi_true_deg, bearing_deg)
        self._set(P.ic_phi_deg, 0.0)
        # The wind goes in as speed and direction (the only writable form), and the initial velocity as a
        # ground velocity = air velocity + wind, using the wind as JSBSim reads it back: JSBSim 1.3's
        # initial-condition airspeed applies the wind with the opposite sign to its atmosphere model.
        wind_n, wind_e = self._wind_ne
        self._set(P.ic_vw_mag_fps, math.hypot(wind_n, wind_e) / _FPS_TO_M_S)
        self._set(P.ic_vw_dir_deg, math.degrees(math.atan2(wind_e, wind_n)))
        wn_fps, we_fps = self._get(P.ic_vw_north_fps), self._get(P.ic_vw_east_fps)
        gamma = math.radians(gamma_deg)
        v_fps = initial.airspeed_m_s / _FPS_TO_M_S
        psi = math.radians(bearing_deg)
        self._set(P.ic_vn_fps, v_fps * math.cos(gamma) * math.cos(psi) + wn_fps)
        self._set(P.ic_ve_fps, v_fps * math.cos(gamma) * math.sin(psi) + we_fps)
        self._set(P.ic_vd_fps, -v_fps * math.sin(gamma))
        self._set(P.fcs_flap_cmd_norm, flap_norm)
        self._set(P.propulsion_set_running, -1)
        if not fdm.run_ic():
            raise SimulationError("JSBSim rejected the initial conditions")
        got_n = self._get(P.atmosphere_wind_north_fps) * _FPS_TO_M_S
        got_e = self._get(P.atmosphere_wind_east_fps) * _FPS_TO_M_S
        if math.hypot(got_n - wind_n, got_e - wind_e) > 1e-6:
            raise SimulationError(
                f"JSBSim took the wind as ({got_n:.3f}, {got_e:.3f}) m/s north/east, "
                f"not ({wind_n:.3f}, {wind_e:.3f})"
            )
        self._set(P.simulation_do_simple_trim, 1)

    def _start_turbulence(self) -> None:
        """Turn the turbulence on (after the trim, which must not see it) and seed its generator."""
        turbulence = self.turbulence
        if turbulence is None:
            return
        self._set(P.atmosphere_turb_type_enum, TURBULENCE_TYPE_MILSPEC)
        self._set(P.atmosphere_turbulence_milspec_windspeed_at_20ft_agl_fps, turbulence.windspeed_at_20ft_fps)
        self._set(P.atmosphere_turbulence_milspec_severity_enum, turbulence.severity)
        # JSBSim takes an int seed: fold ours into 31 bits through numpy's seed mixing (fresh entropy for None).
        sequence = np.random.SeedSequence(None if self._seed is None else [self._seed, _TURBULENCE_STREAM])
        jsbsim_seed = int(sequence.generate_state(1, np.uint32)[0]) >> 1
        assert self._fdm is not None
        has_own = self._fdm.get_property_manager().get_node(P.atmosphere_randomseed.name, False) is not None
        self._set(P.atmosphere_randomseed if has_own else P.simulation_randomseed, jsbsim_seed)

    def _wind_north_east_m_s(self) -> tuple[float, float]:
        wx, wy = self._wind
        speed = math.hypot(wx, wy)
        if speed == 0.0:
            return 0.0, 0.0
        bearing = math.radians(float(course_to_bearing_deg(math.atan2(wy, wx))))
        return speed * math.cos(bearing), speed * math.sin(bearing)

    # -- the autopilot -----------------------------------------------------------------------------------------

    def _init_autopilot_state(self) -> None:
        g = self.gains
        self._roll_pi = PIController(g.roll_kp_per_rad, g.roll_ki_per_rad_s, -1.0, 1.0)
        self._pitch_pi = PIController(
            g.pitch_kp_rad_per_rad, g.pitch_ki_rad_per_rad_s, -_ELEVATOR_LIMIT_RAD, _ELEVATOR_LIMIT_RAD
        )
        self._vs_pi = PIController(
            g.vs_kp_rad_per_m_s, g.vs_ki_rad_per_m, -g.vs_correction_limit_rad, g.vs_correction_limit_rad
        )
        self._speed_pi = PIController(
            g.speed_kp_per_m_s, g.speed_ki_per_m, 0.0, 1.0, integral_zone=g.speed_integral_zone_m_s
        )
        self._rudder_pi = PIController(g.rudder_kp_per_rad, g.rudder_ki_per_rad_s, -1.0, 1.0)
        self._elevator_input_rad = 0.0
        if self._fdm is None:
            self._v_cmd = self._vs_cmd = self._phi_cmd = 0.0
            self._trim = (0.0, 0.0, 0.0, 0.0, 0.0)
            self._vs_trim = 0.0
            self._trim_alpha = 0.0
            self._trim_airspeed = 1.0
            self._trim_flaps_deg = 0.0
            return
        # Start every loop at the trim: the PI biases are the trimmed surface and throttle positions.
        aileron = self._get(P.fcs_aileron_cmd_norm)
        rudder = self._get(P.fcs_rudder_cmd_norm)
        throttle = self._get(P.fcs_throttle_cmd_norm)
        pitch_trim = self._get(P.fcs_pitch_trim_cmd_norm) + self._get(P.fcs_elevator_cmd_norm)
        # Move the whole trimmed pitch command into the pitch-trim input; the autopilot owns the elevator input.
        self._set(P.fcs_pitch_trim_cmd_norm, pitch_trim)
        self._set(P.fcs_elevator_cmd_norm, 0.0)
        elevator_rad = self._get(P.fcs_elevator_pos_rad)
        self._trim = (aileron, rudder, throttle, pitch_trim, elevator_rad)
        self._roll_pi.bias = aileron
        self._rudder_pi.bias = rudder
        self._pitch_pi.bias = elevator_rad
        self._speed_pi.bias = throttle
        self._elevator_input_rad = self._elevator_scale_rad(pitch_trim)
        self._v_cmd = self._get(P.velocities_vt_fps) * _FPS_TO_M_S
        self._vs_cmd = self._get(P.velocities_h_dot_fps) * _FPS_TO_M_S
        self._vs_trim = self._vs_cmd
        self._phi_cmd = self._get(P.attitude_phi_rad)
        self._trim_alpha = self._get(P.aero_alpha_rad)
        self._trim_airspeed = max(self._v_cmd, 1.0)
        self._trim_flaps_deg = self._get(P.fcs_flap_pos_deg)

    def _alpha_model(self, airspeed_m_s: float, bank_rad: float) -> float:
        """Angle of attack (rad) that level flight at ``airspeed_m_s`` and ``bank_rad`` needs, scaled from the
        trim point by the lift equation. A model rather than the measured alpha, whose transients would feed
        back positively into the pitch command."""
        a0 = self.gains.zero_lift_alpha_rad
        load = (self._trim_airspeed / max(airspeed_m_s, 1.0)) ** 2 / max(math.cos(bank_rad), 0.5)
        flap_change = self._get(P.fcs_flap_pos_deg) - self._trim_flaps_deg
        return a0 + (self._trim_alpha - a0) * load + self.gains.alpha_per_flap_deg_rad * flap_change

    def _flap_command(self, vs_cmd_m_s: float, airspeed_target_m_s: float) -> float:
        g = self.gains
        if vs_cmd_m_s < g.flap_below_vs_m_s and airspeed_target_m_s < g.flap_max_airspeed_m_s:
            return g.flap_norm
        return 0.0

    def _autopilot(self) -> None:
        """One frame of the autopilot: read the aircraft, write throttle, surfaces and flaps."""
        sp = self._setpoint
        assert sp is not None
        lim, g, dt = self.limits, self.gains, self._dt
        v = self._get(P.velocities_vt_fps) * _FPS_TO_M_S
        vs = self._get(P.velocities_h_dot_fps) * _FPS_TO_M_S
        alt = self._get(P.position_h_sl_ft) * FT_TO_M
        phi = self._get(P.attitude_phi_rad)
        theta = self._get(P.attitude_theta_rad)
        psi = self._get(P.attitude_psi_rad)
        p = self._get(P.velocities_p_rad_s)
        q = self._get(P.velocities_q_rad_s)
        r = self._get(P.velocities_r_rad_s)
        alpha = self._get(P.aero_alpha_rad)
        beta = self._get(P.aero_beta_rad)

        # Guidance, shared with the kinematic backend. Course = const - bearing, so the course error is minus
        # the bearing error: no frame conversion is needed for a difference of headings.
        v_prev = self._v_cmd
        self._v_cmd = rate_limit(self._v_cmd, sp.airspeed_m_s, lim.airspeed_accel_m_s2, dt)
        accel_cmd = (self._v_cmd - v_prev) / dt
        vs_target = vs_command(sp.alt_m_msl - alt, sp.climb_rate_m_s, lim)
        self._vs_cmd = rate_limit(self._vs_cmd, vs_target, lim.vs_accel_m_s2, dt)
        # The loop closes on the direction of the air-relative velocity (the kinematic model's CHI), which
        # follows the bank without the adverse-yaw wobble of the nose heading.
        if self.turbulence is None:
            wind_n, wind_e = self._wind_ne
        else:
            wind_n = self._get(P.atmosphere_total_wind_north_fps) * _FPS_TO_M_S
            wind_e = self._get(P.atmosphere_total_wind_east_fps) * _FPS_TO_M_S
        air_n = self._get(P.velocities_v_north_fps) * _FPS_TO_M_S - wind_n
        air_e = self._get(P.velocities_v_east_fps) * _FPS_TO_M_S - wind_e
        track = math.atan2(air_e, air_n) if air_n * air_n + air_e * air_e > 1.0 else psi
        heading_error = -wrap_pi(math.radians(sp.heading_deg) - track)
        v2d = math.sqrt(max(v * v - vs * vs, 1.0))
        phi_target = bank_command(heading_error, sp.max_centripetal_m_s2, v2d, lim)
        phi_prev = self._phi_cmd
        self._phi_cmd = rate_limit(self._phi_cmd, phi_target, lim.roll_rate_rad_s, dt)
        phi_cmd_rate = (self._phi_cmd - phi_prev) / dt

        # Airspeed -> throttle, with feed-forwards for the power a climb, a faster airspeed and an acceleration
        # need.
        self._speed_pi.bias = (
            self._trim[2]
            + g.throttle_per_vs_m_s * (self._vs_cmd - self._vs_trim)
            + g.throttle_per_airspeed_m_s * (self._v_cmd - self._trim_airspeed)
            + g.throttle_per_accel_m_s2 * accel_cmd
        )
        throttle = self._speed_pi.update(self._v_cmd - v, dt)

        # Vertical speed -> pitch: flight-path angle + angle of attack + a PI correction; then the limits.
        vs_cmd = self._vs_cmd
        if v < g.underspeed_floor_m_s:
            # Underspeed protection: below the floor, airspeed comes before vertical speed.
            vs_cmd -= g.underspeed_vs_per_m_s * (g.underspeed_floor_m_s - v)
        gamma_cmd = math.asin(max(-0.5, min(0.5, vs_cmd / max(v, 1.0))))
        correction = self._vs_pi.update(vs_cmd - vs, dt)
        theta_cmd = gamma_cmd + self._alpha_model(v, phi) * math.cos(phi) + correction
        # Stall protection: never ask for more pitch than keeps alpha below its limit.
        theta_cmd = min(theta_cmd, theta + (g.alpha_max_rad - alpha))
        theta_cmd = min(max(theta_cmd, g.pitch_min_rad), g.pitch_max_rad)
        # Pitch -> elevator (trailing edge down = nose down, hence the minus); a steady turn pitches at
        # omega sin(phi), which the damping must not fight.
        q_turn = G_M_S2 / max(v, 1.0) * math.sin(phi) * math.tan(phi)
        pitch_error = theta_cmd - theta
        pitch_out = self._pitch_pi.update(-pitch_error, dt) + g.pitch_kq_rad_per_rad_s * (q - q_turn)
        self._command_elevator_rad(pitch_out)

        # Bank -> aileron with roll-rate damping.
        self._roll_pi.bias = self._trim[0] + g.roll_ff_per_rad_s * phi_cmd_rate
        aileron = self._roll_pi.update(self._phi_cmd - phi, dt) - g.roll_kd_per_rad_s * (p - phi_cmd_rate)

        # Rudder: null the sideslip (positive rudder yaws the nose left, raising beta) and damp the yaw rate
        # beyond the turn's own.
        r_turn = G_M_S2 / max(v, 1.0) * math.sin(phi)
        rudder = (
            self._rudder_pi.update(-beta, dt)
            + g.yaw_damper_per_rad_s * (r - r_turn)
            - g.rudder_per_aileron * (aileron - self._trim[0])
        )

        self._set(P.fcs_throttle_cmd_norm, throttle)
        self._set(P.fcs_aileron_cmd_norm, min(max(aileron, -1.0), 1.0))
        self._set(P.fcs_rudder_cmd_norm, min(max(rudder, -1.0), 1.0))
        self._set(P.fcs_flap_cmd_norm, self._flap_command(self._vs_cmd, sp.airspeed_m_s))

    @staticmethod
    def _elevator_scale_rad(command_norm: float) -> float:
        """c172x's elevator command sum (norm) -> actuator input (rad)."""
        deg = command_norm * (_ELEVATOR_DEG_POS if command_norm >= 0 else _ELEVATOR_DEG_NEG)
        return deg / _DEG_PER_RAD_JSBSIM

    def _command_elevator_rad(self, position_rad: float) -> None:
        """Drive the elevator to ``position_rad`` through the inverse of the actuator's hysteresis.

        The actuator output only moves once its input leaves a band of +-hysteresis/2 around it, so the input is
        placed half a band beyond the wanted position in the direction of travel; within a tiny deadband of the
        present position the input is left where it is."""
        target = min(max(position_rad, -_ELEVATOR_LIMIT_RAD), _ELEVATOR_LIMIT_RAD) - _ELEVATOR_BIAS_RAD
        out = self._get(P.fcs_elevator_pos_rad) - _ELEVATOR_BIAS_RAD
        half = 0.5 * _ELEVATOR_HYSTERESIS_RAD
        if target > out + _ELEVATOR_DEADBAND_RAD:
            self._elevator_input_rad = target + half
        elif target < out - _ELEVATOR_DEADBAND_RAD:
            self._elevator_input_rad = target - half
        u_deg = self._elevator_input_rad * _DEG_PER_RAD_JSBSIM
        norm = u_deg / (_ELEVATOR_DEG_POS if u_deg >= 0 else _ELEVATOR_DEG_NEG)
        total = min(max(norm, -1.0), 1.0)
        self._set(P.fcs_elevator_cmd_norm, total - self._trim[3])

    # -- state out -----------------------------------------------------------------------------------------------

    def _make_state(self) -> AircraftState:
        lat = self._get(P.position_lat_geod_deg)
        lon = self._get(P.position_long_gc_deg)
        alt = self._get(P.position_h_sl_ft) * FT_TO_M
        x, y, _ = geodetic_to_runway(lat, lon, alt)
        vn = self._get(P.velocities_v_north_fps) * _FPS_TO_M_S
        ve = self._get(P.velocities_v_east_fps) * _FPS_TO_M_S
        psi_deg = math.degrees(self._get(P.attitude_psi_rad))
        heading = _bearing_to_course(psi_deg)
        ground = math.hypot(vn, ve)
        course = _bearing_to_course(math.degrees(math.atan2(ve, vn))) if ground > 1e-6 else heading
        return AircraftState(
            time_s=self._frames * self._dt,
            x_m=float(x),
            y_m=float(y),
            alt_m_msl=alt,
            course_rad=course,
            heading_rad=heading,
            airspeed_m_s=self._get(P.velocities_vt_fps) * _FPS_TO_M_S,
            groundspeed_m_s=ground,
            vs_m_s=self._get(P.velocities_h_dot_fps) * _FPS_TO_M_S,
            roll_rad=self._get(P.attitude_phi_rad),
            pitch_rad=self._get(P.attitude_theta_rad),
            throttle=self._get(P.fcs_throttle_pos_norm),
        )

    # -- properties ------------------------------------------------------------------------------------------

    def _require_reset(self) -> None:
        if self._state is None or self._fdm is None:
            raise SimulationError("the JSBSim backend has not been reset yet")

    def _node(self, prop: P.Property) -> jsbsim.FGPropertyNode:
        node = self._nodes.get(prop.name)
        if node is None:
            assert self._fdm is not None
            found = self._fdm.get_property_manager().get_node(prop.name, False)
            if found is None:
                raise SimulationError(f"JSBSim {AIRCRAFT} has no property {prop.name!r}")
            node = self._nodes[prop.name] = found
        return node

    def _get(self, prop: P.Property) -> float:
        if self._fdm is None:
            raise SimulationError("the JSBSim backend has not been reset yet")
        return float(self._node(prop).get_double_value())

    def _set(self, prop: P.Property, value: float) -> None:
        assert self._fdm is not None
        if prop.name.startswith(("ic/", "simulation/", "propulsion/")):
            # Writes with side effects (trim, engine start, initial conditions) go through the executive.
            self._fdm[prop.name] = value
        else:
            self._node(prop).set_double_value(value)


def _bearing_to_course(bearing_deg: float) -> float:
    """True bearing (deg) -> course angle (rad, CCW from +x) in [-pi, pi), via ``core.airfield``."""
    return float(bearing_deg_to_course(bearing_deg))
