"""The protocol every simulated aircraft backend follows (kinematic and JSBSim).

States and setpoints are ``core.state``'s types: SI, runway frame. Conversion to JSBSim units happens only in
the module that owns that edge.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from core.state import AircraftState, Setpoint


@runtime_checkable
class AircraftBackend(Protocol):
    """A simulated aircraft: ``reset`` to a state, ``command`` a setpoint, ``step`` simulation time."""

    def reset(self, initial: AircraftState, setpoint: Setpoint) -> AircraftState:
        """Start (trimmed, airborne) at ``initial`` flying ``setpoint``; returns the state at time 0."""
        ...

    def command(self, setpoint: Setpoint) -> None:
        """Replace the autopilot's targets; takes effect at the next ``step``."""
        ...

    def step(self, dt: float) -> AircraftState:
        """Advance simulation time by ``dt`` seconds (> 0) and return the new state."""
        ...

    @property
    def state(self) -> AircraftState:
        """The latest state."""
        ...
