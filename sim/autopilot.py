"""Guidance laws shared by the aircraft backends: setpoint errors -> commanded bank and vertical speed.

Both backends turn a ``Setpoint`` into the same targets with the same laws, so a primitive flown on the
kinematic model and on JSBSim asks for the same manoeuvre; they differ only in how the targets are reached
(instantly with rate limits for the kinematic model, through control surfaces for JSBSim).

Conventions are ``core.kinematic``'s: course/heading angles in radians from +x, counter-clockwise; bank in
radians, right wing down positive, so a positive bank turns clockwise (decreases the course).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from core.units import G_M_S2


@dataclass(frozen=True)
class AutopilotLimits:
    """Limits a pilot would accept, shared by both backends.

    max_bank_rad: bank limit; roll_rate_rad_s: how fast the commanded bank may change; airspeed_accel_m_s2:
    how fast the airspeed target is approached; vs_accel_m_s2: how fast the vertical speed may change;
    heading_capture_s / altitude_capture_s: time constants of the final linear capture of a heading / an
    altitude (they keep the laws smooth at zero error).
    """

    max_bank_rad: float = math.radians(30.0)
    roll_rate_rad_s: float = math.radians(15.0)
    airspeed_accel_m_s2: float = 1.0
    vs_accel_m_s2: float = 1.0
    heading_capture_s: float = 0.5
    altitude_capture_s: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "max_bank_rad",
            "roll_rate_rad_s",
            "airspeed_accel_m_s2",
            "vs_accel_m_s2",
            "heading_capture_s",
            "altitude_capture_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"autopilot limit {name} must be finite and positive, got {value!r}")
        if self.max_bank_rad >= math.radians(60.0):
            raise ValueError(f"max_bank_rad must be below 60 degrees, got {math.degrees(self.max_bank_rad)}")



def rate_limit(current: float, target: float, max_rate: float, dt: float) -> float:
    """Move ``current`` toward ``target`` by at most ``max_rate * dt`` (any unit, rate per second)."""
    step = max_rate * dt
    return current + min(max(target - current, -step), step)


def course_rate_command(
    heading_error_rad: float,
    max_rate_rad_s: float,
    airspeed_2d_m_s: float,
    limits: AutopilotLimits,
) -> float:
    """Commanded course rate (rad/s, CCW positive) that turns the shortest way and captures without overshoot.

    heading_error_rad: target minus current, wrapped into [-pi, pi); max_rate_rad_s: the turn rate the
    setpoint allows (max centripetal acceleration / horizontal speed). Far from the target the rate is
    ``max_rate_rad_s``; near it the rate follows the largest profile the roll-rate limit can still take back
    to zero (sqrt(2 * alpha * |error|), alpha = half the course acceleration a roll at the limit rate gives),
    and finally a linear capture with time constant ``limits.heading_capture_s``.
    """
    e = abs(heading_error_rad)
    alpha = 0.5 * G_M_S2 * limits.roll_rate_rad_s / max(airspeed_2d_m_s, 1.0)
    rate = min(max_rate_rad_s, math.sqrt(2.0 * alpha * e), e / limits.heading_capture_s)
    return math.copysign(rate, heading_error_rad)


def bank_command(
    heading_error_rad: float,
    max_centripetal_m_s2: float,
    airspeed_2d_m_s: float,
    limits: AutopilotLimits,
) -> float:
    """Commanded bank (rad, right positive, within +-``limits.max_bank_rad``) to remove ``heading_error_rad``.

    The turn rate is ``max_centripetal_m_s2 / airspeed_2d_m_s`` (rad/s) away from the target, with the capture
    of ``course_rate_command`` near it; the bank is the coordinated bank of that rate, atan(-rate * v / g).
    """
    v2d = max(airspeed_2d_m_s, 1.0)
    rate = course_rate_command(heading_error_rad, max_centripetal_m_s2 / v2d, v2d, limits)
    bank = math.atan(-rate * v2d / G_M_S2)
    return min(max(bank, -limits.max_bank_rad), limits.max_bank_rad)


def vs_command(altitude_error_m: float, climb_rate_m_s: float, limits: AutopilotLimits) -> float:
    """Commanded vertical speed (m/s, climb +) for ``altitude_error_m`` = target - current altitude (m).

    Magnitude ``climb_rate_m_s`` far from the target, then the largest profile the vertical-acceleration limit
    can stop in time (sqrt(2 * a/2 * |error|)), then a linear capture (``limits.altitude_capture_s``).
    """
    e = abs(altitude_error_m)
    rate = min(
        climb_rate_m_s,
        math.sqrt(2.0 * 0.5 * limits.vs_accel_m_s2 * e),
        e / limits.altitude_capture_s,
    )
    return math.copysign(rate, altitude_error_m)


@dataclass
class PIController:
    """Proportional-integral controller with output limits and two anti-windup guards.

    ``update(error, dt)`` returns ``bias + kp * error + ki * integral`` clipped to [out_min, out_max]; the
    integral only grows when the output is not saturated in the direction of the error, and only while
    |error| <= ``integral_zone`` (large errors are the proportional term's job).
    """

    kp: float
    ki: float
    out_min: float
    out_max: float
    bias: float = 0.0
    integral: float = 0.0
    integral_zone: float = math.inf

    def update(self, error: float, dt: float) -> float:
        unclipped = self.bias + self.kp * error + self.ki * (self.integral + error * dt)
        # The integral may only grow in the direction that leaves saturation.
        saturated_high = unclipped > self.out_max and self.ki * error > 0
        saturated_low = unclipped < self.out_min and self.ki * error < 0
        if not (saturated_high or saturated_low) and abs(error) <= self.integral_zone:
            self.integral += error * dt
        out = self.bias + self.kp * error + self.ki * self.integral
        return min(max(out, self.out_min), self.out_max)

    def reset(self, integral: float = 0.0) -> None:
        self.integral = integral
