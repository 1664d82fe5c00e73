"""Priors and values for the search: the interfaces, and the baselines that need no training.

A policy maps the recent history of one aircraft and the scenario to a prior over the primitives; a value
function maps states to a value in [0, 1]. Learned policies (behaviour cloning, GoalGAIL) and the cost map
implement the same protocols.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from core.kinematic import CHI, X, Y, Z
from planner import guide
from planner.primitives import PrimitiveLibrary, build_library

Array = NDArray[np.float64]


@runtime_checkable
class Policy(Protocol):
    """``prior(histories (B, T, 6), scenario, ends, relative) -> (B, A)`` probabilities, one row per history.

    A history is 1 Hz samples of one aircraft, newest last (T >= 1). ``ends`` (B, A, 6), when given, are the end
    states of every primitive flown from each history's last state, and ``relative`` the primitives' samples from
    those states in the frame of their start (``PrimitiveLibrary.relative``), which the search has computed
    anyway; a policy may use them or ignore them. Batched so that the search can ask for several nodes in one
    call."""

    name: str

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None,
              relative: Array | None = None) -> Array: ...


@runtime_checkable
class ValueFunction(Protocol):
    """``value(states (B, 6), scenario) -> (B,)`` in [0, 1]: how promising each state is for the goal."""

    name: str

    def value(self, states: Array, scenario: airfield.Scenario) -> Array: ...


class UniformPolicy:
    """Every primitive equally likely."""

    name = "uniform"

    def __init__(self, library: PrimitiveLibrary | None = None) -> None:
        self.library = library or build_library()
        self._p = np.full(self.library.n_actions, 1.0 / self.library.n_actions)

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None,
              relative: Array | None = None) -> Array:
        return np.broadcast_to(self._p, (np.shape(histories)[0], self._p.size)).copy()


class HeuristicPolicy:
    """Goal-directed prior: primitives whose end point lies closer to the guide's target (``planner.guide``:
    toward the goal, or along the left-hand pattern for a landing) and whose end altitude is closer to the
    target altitude are more likely. Softmax of ``-(d - d_min) / distance_scale_m - |dz| / altitude_scale_m``,
    mixed with ``epsilon`` of the uniform prior so that every primitive stays explorable."""

    name = "heuristic"

    def __init__(self, library: PrimitiveLibrary | None = None, distance_scale_m: float = 120.0,
                 altitude_scale_m: float = 25.0, epsilon: float = 0.02) -> None:
        if distance_scale_m <= 0 or altitude_scale_m <= 0 or not 0.0 <= epsilon <= 1.0:
            raise ConfigError("heuristic prior: scales must be > 0 and epsilon in [0, 1]")
        self.library = library or build_library()
        self.distance_scale_m = distance_scale_m
        self.altitude_scale_m = altitude_scale_m
        self.epsilon = epsilon
        self._slow = self.library.airspeed_m_s <= self.library.airspeed_m_s.min() + 1e-9

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None,
              relative: Array | None = None) -> Array:
        states = np.asarray(histories, dtype=float)[:, -1, :]  # (B, 6)
        if ends is None:
            ends = self.library.rollout(states)[:, :, -1, :]  # (B, A, 6)
        point, alt = guide.target(states, scenario)  # (B, 2), (B,)
        d = np.hypot(ends[..., X] - point[:, None, 0], ends[..., Y] - point[:, None, 1])
        score = (-(d - d.min(axis=1, keepdims=True)) / self.distance_scale_m
                 - np.abs(ends[..., Z] - alt[:, None]) / self.altitude_scale_m)
        if scenario.is_landing:
            score = score + 0.5 * self._slow  # pattern speed
        p = np.exp(score - score.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        return (1.0 - self.epsilon) * p + self.epsilon / p.shape[1]


#: Goal value of a landing: the final approach fix lies this far out on the extended centre line (m), at this height
#: above the field (m, a 3.4-degree path to the threshold); the value falls to 0 over GOAL_VALUE_RANGE_M of path.
FAF_DISTANCE_M = 2500.0
FAF_HEIGHT_M = 150.0
GOAL_VALUE_RANGE_M = 16000.0
#: "On final" for the goal value: within this distance of the centre line (m), between the threshold and the fix,
#: flying within 30 degrees of the landing direction.
FINAL_HALF_WIDTH_M = 500.0
FINAL_COS = math.cos(math.radians(30.0))
#: Altitude error counts this many times as much as horizontal distance.
ALTITUDE_WEIGHT = 3.0
#: A heading error toward the next point of the path costs the arc flown to correct it: this radius (m, a 90-degree
#: primitive at 70 kt turns on about 460 m) times the error (rad).
TURN_RADIUS_M = 460.0


class GoalValue:
    """A value that knows only the goal, never the rules (the honest ablation's value, with the cost map):
    in [0, 1], falling with the path left to the goal.

    A landing's path is to the final approach fix (FAF_DISTANCE_M out on the extended centre line, counting the
    turn toward it: ``_path_to``) and then down the centre line to the threshold; once on final (near the centre
    line between the threshold and the fix, flying roughly the landing direction) it is the distance to the
    threshold plus ALTITUDE_WEIGHT times the error from a path descending from FAF_HEIGHT_M above the field at
    the fix to the threshold (off the final the altitude does not count). Nothing of downwind or base: without
    the STL term a planner guided by this value flies straight-in approaches, as the rules forbid. A departure's
    path is to the middle of its goal (with the turn toward it), the terminal circle on the goal sector's
    bearing, and the value falls to 0 over a terminal diameter, so that it has a slope everywhere in the area;
    nothing of the straight climb-out either.
    """

    name = "goal"

    def value(self, states: Array, scenario: airfield.Scenario) -> Array:
        s = np.asarray(states, dtype=float)
        if not scenario.is_landing:
            return self._departure(s, scenario)
        threshold_x = airfield.threshold_x_m(scenario.goal)
        out_dir = 1.0 if scenario.goal == "R26" else -1.0  # from the threshold along the approach, +x for 26
        landing_course = airfield.landing_course_rad(scenario.goal)
        along = (s[..., X] - threshold_x) * out_dir  # metres out on the approach side
        glide_z = airfield.FIELD_ELEVATION_M + FAF_HEIGHT_M * np.clip(along, 0.0, FAF_DISTANCE_M) / FAF_DISTANCE_M
        on_final = ((np.abs(s[..., Y]) <= FINAL_HALF_WIDTH_M) & (along >= -100.0) & (along <= FAF_DISTANCE_M)
                    & (np.cos(s[..., CHI] - landing_course) >= FINAL_COS))
        to_threshold = np.hypot(along, s[..., Y]) + ALTITUDE_WEIGHT * np.abs(s[..., Z] - glide_z)
        # Off the final the altitude does not count: how to get down to the fix is not the goal's business.
        faf_x = threshold_x + out_dir * FAF_DISTANCE_M
        to_faf = _path_to(s, faf_x, 0.0) + FAF_DISTANCE_M
        d = np.where(on_final, to_threshold, to_faf)
        return np.clip(1.0 - d / GOAL_VALUE_RANGE_M, 0.0, 1.0)

    @staticmethod
    def _departure(s: Array, scenario: airfield.Scenario) -> Array:
        aim = airfield.bearing_deg_to_course(airfield.SECTOR_WIDTH_DEG * airfield.GOAL_INDEX[scenario.goal])
        r = airfield.TERMINAL_RADIUS_M
        cx, cy = airfield.FIELD_CENTER_XY_M
        d = _path_to(s, cx + r * math.cos(aim), cy + r * math.sin(aim))
        return np.clip(1.0 - d / (2.0 * r), 0.0, 1.0)


def _path_to(s: Array, x: float, y: float) -> Array:
    """Length (m) of a path from states (..., 6) to the point (x, y): the distance plus TURN_RADIUS_M times the
    heading error toward it."""
    dx, dy = x - s[..., X], y - s[..., Y]
    error = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - s[..., CHI]))))
    return np.hypot(dx, dy) + TURN_RADIUS_M * error


class ProgressValue:
    """Goal progress from the geometric guide (``planner.guide.progress``), in [0, 1]. The guide knows the
    pattern's legs and the straight climb-out, so a planner valued by it already follows the rules: not for an
    ablation of the STL term (see ``GoalValue``)."""

    name = "progress"

    def value(self, states: Array, scenario: airfield.Scenario) -> Array:
        return guide.progress(np.asarray(states, dtype=float), scenario)


def make_policy(name: str, library: PrimitiveLibrary | None = None) -> Policy:
    """A policy by name: "uniform" or "heuristic" (learned ones are loaded by ``planner.learned``)."""
    if name == "uniform":
        return UniformPolicy(library)
    if name == "heuristic":
        return HeuristicPolicy(library)
    raise ConfigError(f"unknown policy {name!r}; choose uniform or heuristic")


class BlendedValue:
    """A weighted mean of value functions (each in [0, 1]), e.g. the demonstrations' cost map (where aircraft
    fly) with the guide's goal progress (which way is toward this goal)."""

    def __init__(self, parts: Sequence[tuple[ValueFunction, float]]) -> None:
        if not parts or any(w < 0 for _, w in parts) or sum(w for _, w in parts) <= 0:
            raise ConfigError("a blended value needs value functions with non-negative weights summing to > 0")
        total = sum(w for _, w in parts)
        self.parts = [(v, w / total) for v, w in parts]
        self.name = "+".join(v.name for v, _ in parts)

    def value(self, states: Array, scenario: airfield.Scenario) -> Array:
        out = np.zeros(np.shape(states)[0])
        for v, w in self.parts:
            out += w * v.value(states, scenario)
        return out
