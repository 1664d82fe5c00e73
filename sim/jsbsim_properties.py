"""Catalogue of the JSBSim properties the project reads and writes, with their units in their names.

This is the only module that spells JSBSim property paths; ``sim.jsbsim_backend`` refers to these constants
and converts to SI at its edge. Units follow JSBSim's suffixes: ``_ft`` feet, ``_fps`` feet per second,
``_kts`` knots (true unless ``vc`` = calibrated), ``_deg`` degrees, ``_rad`` radians, ``_rad_s`` radians per
second, ``_norm`` normalised control positions ([-1, 1] for surfaces, [0, 1] for throttle and flaps), ``_enum``
an integer code (listed in the description); a seed has no unit.
"""

from __future__ import annotations

from typing import NamedTuple


class Property(NamedTuple):
    """A JSBSim property: its path and what it means (with units)."""

    name: str
    description: str


# -- initial conditions (read by FGFDMExec.run_ic) -----------------------------------------------------------
ic_lat_geod_deg = Property("ic/lat-geod-deg", "initial geodetic latitude, degrees")
ic_long_gc_deg = Property("ic/long-gc-deg", "initial longitude, degrees (east positive)")
ic_h_sl_ft = Property("ic/h-sl-ft", "initial altitude above sea level, ft")
ic_terrain_elevation_ft = Property("ic/terrain-elevation-ft", "terrain elevation under the aircraft, ft MSL")
ic_psi_true_deg = Property("ic/psi-true-deg", "initial true heading, degrees clockwise from north")
ic_vn_fps = Property("ic/vn-fps", "initial ground velocity, north component, ft/s")
ic_ve_fps = Property("ic/ve-fps", "initial ground velocity, east component, ft/s")
ic_vd_fps = Property("ic/vd-fps", "initial ground velocity, down component, ft/s")
ic_vw_mag_fps = Property("ic/vw-mag-fps", "initial wind speed, ft/s")
ic_vw_dir_deg = Property("ic/vw-dir-deg", "initial wind direction, degrees (see ic_vw_north_fps for the sign)")
ic_vw_north_fps = Property("ic/vw-north-fps", "initial wind, north component, ft/s (read only)")
ic_vw_east_fps = Property("ic/vw-east-fps", "initial wind, east component, ft/s (read only)")
ic_phi_deg = Property("ic/phi-deg", "initial bank angle, degrees (right wing down positive)")

# -- simulation ----------------------------------------------------------------------------------------------
simulation_do_simple_trim = Property(
    "simulation/do_simple_trim", "writing a trim mode runs the trim: 0 longitudinal, 1 full, 2 ground"
)
simulation_sim_time_s = Property("simulation/sim-time-sec", "simulation time, s")
simulation_randomseed = Property(
    "simulation/randomseed", "seed (int) of the executive's random generator, which the turbulence uses unless "
    "atmosphere/randomseed gives it its own"
)

# -- position, velocity, attitude ----------------------------------------------------------------------------
position_lat_geod_deg = Property("position/lat-geod-deg", "geodetic latitude, degrees")
position_long_gc_deg = Property("position/long-gc-deg", "longitude, degrees (east positive)")
position_h_sl_ft = Property("position/h-sl-ft", "altitude above sea level, ft")
velocities_v_north_fps = Property("velocities/v-north-fps", "ground velocity, north component, ft/s")
velocities_v_east_fps = Property("velocities/v-east-fps", "ground velocity, east component, ft/s")
velocities_v_down_fps = Property("velocities/v-down-fps", "ground velocity, down component, ft/s")
velocities_vt_fps = Property("velocities/vt-fps", "true airspeed, ft/s")
velocities_vc_kts = Property("velocities/vc-kts", "calibrated airspeed, knots")
velocities_h_dot_fps = Property("velocities/h-dot-fps", "rate of climb, ft/s")
velocities_p_rad_s = Property("velocities/p-rad_sec", "body roll rate, rad/s (right wing down positive)")
velocities_q_rad_s = Property("velocities/q-rad_sec", "body pitch rate, rad/s (nose up positive)")
velocities_r_rad_s = Property("velocities/r-rad_sec", "body yaw rate, rad/s (nose right positive)")
attitude_phi_rad = Property("attitude/phi-rad", "bank (roll) angle, rad, right wing down positive")
attitude_theta_rad = Property("attitude/theta-rad", "pitch angle, rad, nose up positive")
attitude_psi_rad = Property("attitude/psi-rad", "true heading, rad, clockwise from north, [0, 2 pi)")
aero_alpha_rad = Property("aero/alpha-rad", "angle of attack, rad")
aero_beta_rad = Property("aero/beta-rad", "sideslip angle, rad (wind from the right positive)")
aero_stall_hyst_norm = Property("aero/stall-hyst-norm", "c172x stall hysteresis state, 0 = not stalled")

# -- atmosphere ----------------------------------------------------------------------------------------------
atmosphere_wind_north_fps = Property("atmosphere/wind-north-fps", "wind velocity toward north, ft/s")
atmosphere_wind_east_fps = Property("atmosphere/wind-east-fps", "wind velocity toward east, ft/s")
atmosphere_total_wind_north_fps = Property(
    "atmosphere/total-wind-north-fps", "wind + gust + turbulence toward north, ft/s (read only)"
)
atmosphere_total_wind_east_fps = Property(
    "atmosphere/total-wind-east-fps", "wind + gust + turbulence toward east, ft/s (read only)"
)
atmosphere_turb_north_fps = Property("atmosphere/turb-north-fps", "turbulence velocity toward north, ft/s")
atmosphere_turb_east_fps = Property("atmosphere/turb-east-fps", "turbulence velocity toward east, ft/s")
atmosphere_turb_down_fps = Property("atmosphere/turb-down-fps", "turbulence velocity downward, ft/s")
atmosphere_turb_type_enum = Property(
    "atmosphere/turb-type", "turbulence model: 0 none, 1 standard, 2 Culp, 3 Milspec (Dryden, MIL-STD-1797A "
    "discretisation, JSBSim's default), 4 Tustin (Dryden, bilinear discretisation)"
)
atmosphere_turbulence_milspec_windspeed_at_20ft_agl_fps = Property(
    "atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps",
    "Milspec/Tustin: wind speed at 20 ft, ft/s; sets the intensity 0.1 x this below 1000 ft (JSBSim evaluates "
    "the altitude above sea level) and blends to the severity's up to 2000 ft",
)
atmosphere_turbulence_milspec_severity_enum = Property(
    "atmosphere/turbulence/milspec/severity",
    "Milspec/Tustin: probability-of-exceedance curve of MIL-F-8785C Fig. 7 (int): 0 turbulence off, 1..7, "
    "3 light, 4 moderate, 6 severe; sets the intensity above 2000 ft",
)
atmosphere_randomseed = Property(
    "atmosphere/randomseed", "seed (int) of the turbulence's own random generator (JSBSim 1.3 has it)"
)

# -- controls ------------------------------------------------------------------------------------------------
fcs_aileron_cmd_norm = Property("fcs/aileron-cmd-norm", "aileron command, [-1, 1], positive rolls right")
fcs_elevator_cmd_norm = Property("fcs/elevator-cmd-norm", "elevator command, [-1, 1], positive = nose down")
fcs_rudder_cmd_norm = Property("fcs/rudder-cmd-norm", "rudder command, [-1, 1], positive yaws nose left")
fcs_throttle_cmd_norm = Property("fcs/throttle-cmd-norm", "throttle command, [0, 1]")
fcs_throttle_pos_norm = Property("fcs/throttle-pos-norm", "throttle position, [0, 1]")
fcs_mixture_cmd_norm = Property("fcs/mixture-cmd-norm", "mixture command, [0, 1]")
fcs_flap_cmd_norm = Property("fcs/flap-cmd-norm", "flap command, [0, 1] for 0..30 degrees")
fcs_flap_pos_deg = Property("fcs/flap-pos-deg", "flap position, degrees")
fcs_pitch_trim_cmd_norm = Property("fcs/pitch-trim-cmd-norm", "pitch trim command, [-1, 1] (set by the trim)")
fcs_roll_trim_cmd_norm = Property("fcs/roll-trim-cmd-norm", "roll trim command, [-1, 1]")
fcs_yaw_trim_cmd_norm = Property("fcs/yaw-trim-cmd-norm", "yaw trim command, [-1, 1]")
fcs_elevator_pos_rad = Property("fcs/elevator-pos-rad", "elevator deflection, rad, trailing edge down +")
propulsion_set_running = Property("propulsion/set-running", "writing -1 starts every engine, 1 the first")

#: Everything above, for checks and listings.
ALL: tuple[Property, ...] = tuple(v for v in list(globals().values()) if isinstance(v, Property))
