"""The paper's kinematic aircraft model as one pure, vectorised transition function.

State layout (last axis, ``STATE_DIM`` = 6), SI units, runway frame (see ``core.airfield``); ``core.state``
converts between this vector and the named ``AircraftState``:

    X, Y     position in metres (+x along runway 08 -> 26, +y 90 degrees left of +x)
    Z        altitude in metres above mean sea level
    CHI      course angle in radians, from +x, counter-clockwise
    V        airspeed in m/s (the commanded airspeed, held during the step)
    VS       vertical speed in m/s, climb positive (held during the step)

Control layout (last axis, ``CONTROL_DIM`` = 3): airspeed ``v`` (m/s), vertical speed ``vs`` (m/s) and bank
angle ``phi`` (radians, positive = right wing down, so positive bank turns clockwise and *decreases* CHI).

The model is the paper's:  x' = v2D cos(chi) + wx,  y' = v2D sin(chi) + wy,  z' = vs,
chi' = -g tan(phi) / v2D  with  v2D = sqrt(v^2 - vs^2).  For controls held constant over ``dt`` the
integration is exact (a circular arc), so the result does not depend on how a span of time is split into
steps. This one function generates the primitive library, runs the kinematic simulator and predicts the
planner's rollouts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.angles import wrap_course_rad
from core.units import G_M_S2

X, Y, Z, CHI, V, VS = range(6)
STATE_DIM = 6
CONTROL_DIM = 3

#: Below this turn rate (rad/s) the arc is integrated with a series expansion to avoid 0/0.
_SMALL_RATE = 1e-9


def horizontal_speed(v: ArrayLike, vs: ArrayLike) -> NDArray[np.float64]:
    """Ground-plane airspeed v2D = sqrt(v^2 - vs^2) in m/s (vs is clipped to |vs| <= v)."""
    v = np.asarray(v, dtype=float)
    vs = np.asarray(vs, dtype=float)
    return np.sqrt(np.maximum(v * v - vs * vs, 0.0))


def turn_rate(v: ArrayLike, vs: ArrayLike, phi: ArrayLike) -> NDArray[np.float64]:
    """Course rate chi' in rad/s (counter-clockwise positive) for bank ``phi`` (rad, right positive)."""
    v2d = horizontal_speed(v, vs)
    return -G_M_S2 * np.tan(np.asarray(phi, dtype=float)) / np.maximum(v2d, 1e-6)


def bank_for_turn_rate(v: ArrayLike, vs: ArrayLike, chi_rate: ArrayLike) -> NDArray[np.float64]:
    """Bank angle (rad, right positive) that gives course rate ``chi_rate`` (rad/s, CCW positive)."""
    v2d = horizontal_speed(v, vs)
    return np.arctan(-np.asarray(chi_rate, dtype=float) * v2d / G_M_S2)


def step(
    state: ArrayLike,
    control: ArrayLike,
    dt: float,
    wind: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Advance ``state`` (..., 6) by ``dt`` seconds holding ``control`` (..., 3) constant.

    ``wind`` is an optional (..., 2) wind velocity (m/s, runway frame, the direction the air moves towards).
    Arrays broadcast against each other; the result has the broadcast shape with last axis 6.
    """
    s = np.asarray(state, dtype=float)
    c = np.asarray(control, dtype=float)
    v, vs, phi = c[..., 0], c[..., 1], c[..., 2]
    v2d = horizontal_speed(v, vs)
    w = turn_rate(v, vs, phi)
    chi0 = s[..., CHI]
    dchi = w * dt
    chi1 = chi0 + dchi
    small = np.abs(w) < _SMALL_RATE
    safe_w = np.where(small, 1.0, w)
    # Exact arc: integral of (cos, sin)(chi0 + w t) dt over [0, dt].
    dx_arc = (np.sin(chi1) - np.sin(chi0)) / safe_w
    dy_arc = (np.cos(chi0) - np.cos(chi1)) / safe_w
    mid = chi0 + 0.5 * dchi
    dx = v2d * np.where(small, np.cos(mid) * dt, dx_arc)
    dy = v2d * np.where(small, np.sin(mid) * dt, dy_arc)
    out = np.empty(np.broadcast_shapes(s.shape, c.shape[:-1] + (STATE_DIM,)), dtype=float)
    out[..., X] = s[..., X] + dx
    out[..., Y] = s[..., Y] + dy
    out[..., Z] = s[..., Z] + vs * dt
    out[..., CHI] = wrap_course_rad(chi1)
    out[..., V] = v
    out[..., VS] = vs
    if wind is not None:
        wv = np.asarray(wind, dtype=float)
        out[..., X] += wv[..., 0] * dt
        out[..., Y] += wv[..., 1] * dt
    return out



def propagate(
    state: ArrayLike,
    control: ArrayLike,
    n_steps: int,
    dt: float = 1.0,
    wind: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Samples after each of ``n_steps`` steps of ``dt`` s: shape (..., n_steps, 6); sample k is at (k+1)*dt."""
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}")
    cur = np.asarray(state, dtype=float)
    samples = []
    for _ in range(n_steps):
        cur = step(cur, control, dt, wind)
        samples.append(cur)
    return np.stack(samples, axis=-2)
