"""Priors and values for the search: the interfaces, and the baselines that need no training.

A policy maps the recent history of one aircraft and the scenario to a prior over the primitives; a value
function maps states to a value in [0, 1]. Learned policies (behaviour cloning, GoalGAIL) and the cost map
implement the same protocols.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from core.kinematic import X, Y, Z
from planner import guide
from planner.primitives import PrimitiveLibrary, build_library

Array = NDArray[np.float64]


@runtime_checkable
class Policy(Protocol):
    """``prior(histories (B, T, 6), scenario, ends) -> (B, A)`` probabilities, one row per history.

    A history is 1 Hz samples of one aircraft, newest last (T >= 1). ``ends`` (B, A, 6), when given, are the end
    states of every primitive flown from each history's last state, which the search has computed anyway; a
    policy may use them or ignore them. Batched so that the search can ask for several nodes in one call."""

    name: str

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None) -> Array: ...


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

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None) -> Array:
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

    def prior(self, histories: Array, scenario: airfield.Scenario, ends: Array | None = None) -> Array:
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


class ProgressValue:
    """Goal progress from the geometric guide (``planner.guide.progress``), in [0, 1]."""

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
