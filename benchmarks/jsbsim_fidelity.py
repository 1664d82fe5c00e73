"""How closely JSBSim's c172x, flown by the project's autopilot, follows the kinematic motion primitives.

For each of the 30 primitives of ``planner.primitives.paper_library()``: start JSBSim trimmed at pattern
altitude at the primitive's airspeed and vertical speed, settle for ``--settle`` seconds holding them, then
command the primitive's GUIDED setpoint (``planner.primitives.primitive_setpoint``) for 20 s and compare the flown
end state with the kinematic prediction ``rollout_one`` from the same start (and with the kinematic backend
flown through the same setpoint). Prints a table and the median / worst end-position error (horizontal, m),
heading error (deg) and altitude error (m).

Run: ``python benchmarks/jsbsim_fidelity.py [--settle 10] [--wind WX WY] [--json]``.
Target (no wind): median position error < 100 m and worst < 250 m after 20 s.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from core.airfield import PATTERN_ALTITUDE_M_MSL
from core.angles import wrap_pi
from core.state import AircraftState
from planner.primitives import DURATION_S, PrimitiveLibrary, paper_library, primitive_setpoint
from sim.jsbsim_backend import JSBSimBackend
from sim.kinematic_backend import KinematicBackend

MEDIAN_TARGET_M = 100.0
WORST_TARGET_M = 250.0
#: Start heading of every run (course, rad): any value works, the comparison is in the runway frame.
START_COURSE_RAD = 0.3


@dataclass(frozen=True)
class Result:
    """One primitive: end errors against the library (m, deg, m), the largest sample-wise horizontal error (m),
    and the end position error against the kinematic backend flown through the same setpoints (m)."""

    name: str
    position_error_m: float
    heading_error_deg: float
    altitude_error_m: float
    max_sample_error_m: float
    vs_kinematic_backend_m: float
    max_bank_deg: float
    min_airspeed_m_s: float


def fly(library: PrimitiveLibrary, action: int, settle_s: float, wind: tuple[float, float]) -> Result:
    """Fly primitive ``action`` on JSBSim after settling at its start conditions; compare with the model."""
    v = float(library.airspeed_m_s[action])
    vs = float(library.vs_m_s[action])
    change = float(library.heading_change_rad[action])
    backend = JSBSimBackend(wind_m_s=wind)
    start = AircraftState(
        time_s=0.0,
        x_m=0.0,
        y_m=0.0,
        alt_m_msl=PATTERN_ALTITUDE_M_MSL,
        course_rad=START_COURSE_RAD,
        heading_rad=START_COURSE_RAD,
        airspeed_m_s=v,
        groundspeed_m_s=v,
        vs_m_s=vs,
    )
    state = backend.reset(start, primitive_setpoint(start, v, vs, 0.0, duration_s=settle_s + DURATION_S))
    if settle_s > 0:
        state = backend.step(settle_s)
    s0 = state
    predicted = library.rollout_one(s0.air_vector(), action, wind=np.asarray(wind))
    setpoint = primitive_setpoint(s0, v, vs, change, duration_s=DURATION_S)
    backend.command(setpoint)
    # The kinematic backend from the same state with the same setpoint: the simulator the planner is tested on.
    reference = KinematicBackend(wind_m_s=wind)
    reference.reset(s0, setpoint)
    ref_end = reference.step(float(DURATION_S))
    errors = []
    max_bank = 0.0
    min_v = math.inf
    flown = s0
    for k in range(DURATION_S):
        for _ in range(10):
            flown = backend.step(0.1)
            max_bank = max(max_bank, abs(math.degrees(flown.roll_rad)))
            min_v = min(min_v, flown.airspeed_m_s)
        errors.append(math.hypot(flown.x_m - predicted[k, 0], flown.y_m - predicted[k, 1]))
    end = predicted[-1]
    return Result(
        name=library.names[action],
        position_error_m=errors[-1],
        heading_error_deg=math.degrees(wrap_pi(flown.heading_rad - float(end[3]))),
        altitude_error_m=flown.alt_m_msl - float(end[2]),
        max_sample_error_m=max(errors),
        vs_kinematic_backend_m=math.hypot(flown.x_m - ref_end.x_m, flown.y_m - ref_end.y_m),
        max_bank_deg=max_bank,
        min_airspeed_m_s=min_v,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settle", type=float, default=10.0, help="settling time before each primitive, s")
    parser.add_argument("--wind", type=float, nargs=2, default=(0.0, 0.0), metavar=("WX", "WY"),
                        help="constant wind, m/s, runway frame (direction the air moves towards)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    library = paper_library()
    t0 = time.perf_counter()
    results = [fly(library, a, args.settle, tuple(args.wind)) for a in range(library.n_actions)]
    wall = time.perf_counter() - t0
    pos = np.array([r.position_error_m for r in results])
    hdg = np.abs([r.heading_error_deg for r in results])
    alt = np.abs([r.altitude_error_m for r in results])
    summary = {
        "median_position_error_m": float(np.median(pos)),
        "worst_position_error_m": float(np.max(pos)),
        "median_heading_error_deg": float(np.median(hdg)),
        "worst_heading_error_deg": float(np.max(hdg)),
        "median_altitude_error_m": float(np.median(alt)),
        "worst_altitude_error_m": float(np.max(alt)),
        "median_vs_kinematic_backend_m": float(np.median([r.vs_kinematic_backend_m for r in results])),
        "worst_vs_kinematic_backend_m": float(max(r.vs_kinematic_backend_m for r in results)),
        "max_bank_deg": float(max(r.max_bank_deg for r in results)),
        "min_airspeed_m_s": float(min(r.min_airspeed_m_s for r in results)),
        "wall_s": wall,
    }
    ok = summary["median_position_error_m"] < MEDIAN_TARGET_M and summary["worst_position_error_m"] < WORST_TARGET_M
    if args.json:
        print(json.dumps({**summary, "meets_target": ok, "primitives": [r.__dict__ for r in results]}))
        return 0 if ok else 1
    print(
        f"{'primitive':<20} {'end pos m':>9} {'max pos m':>9} {'hdg deg':>8} {'alt m':>7} {'vs kin m':>8} "
        f"{'bank':>5} {'min v':>6}"
    )
    for r in results:
        print(
            f"{r.name:<20} {r.position_error_m:9.1f} {r.max_sample_error_m:9.1f} {r.heading_error_deg:8.2f} "
            f"{r.altitude_error_m:7.2f} {r.vs_kinematic_backend_m:8.1f} {r.max_bank_deg:5.1f} {r.min_airspeed_m_s:6.1f}"
        )
    print(
        f"end position error: median {summary['median_position_error_m']:.1f} m, "
        f"worst {summary['worst_position_error_m']:.1f} m (targets < {MEDIAN_TARGET_M:.0f} / < {WORST_TARGET_M:.0f})"
    )
    print(
        f"heading error: median {summary['median_heading_error_deg']:.2f} deg, "
        f"worst {summary['worst_heading_error_deg']:.2f} deg"
    )
    print(
        f"altitude error: median {summary['median_altitude_error_m']:.2f} m, "
        f"worst {summary['worst_altitude_error_m']:.2f} m"
    )
    print(
        f"against the kinematic backend: median {summary['median_vs_kinematic_backend_m']:.1f} m, "
        f"worst {summary['worst_vs_kinematic_backend_m']:.1f} m"
    )
    print(f"max bank {summary['max_bank_deg']:.1f} deg, min airspeed {summary['min_airspeed_m_s']:.1f} m/s, "
          f"{wall:.1f} s wall")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
