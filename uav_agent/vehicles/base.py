"""The vehicle interface every backend implements.

A backend is anything that can fly one UAV of the swarm: the in-process double integrator,
the MAVLink backend (:mod:`uav_agent.vehicles.mavlink`) talking to ArduPilot / PX4 SITL, real
autopilots or the built-in MAVLink vehicle (:mod:`vehicle_sim`).

All vectors are in the SWARM frame: ENU-like, x = east, y = north, z = up, metres and m/s
(see :mod:`uav_agent.vehicles.frames` for the single place where MAVLink NED is converted).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


class VehicleError(RuntimeError):
    """Base class of every vehicle backend error."""


class VehicleTimeout(VehicleError):
    """The vehicle did not answer (no heartbeat, no COMMAND_ACK, did not reach a state) in time."""


class CommandRefused(VehicleError):
    """The vehicle answered a command with a refusal (MAV_RESULT other than ACCEPTED).

    ``result`` is the MAV_RESULT value, ``result_name`` its name (e.g. ``MAV_RESULT_DENIED``),
    ``command`` the MAV_CMD value (None for non-MAVLink backends).
    """

    def __init__(self, message: str, *, command: int | None = None, result: int | None = None,
                 result_name: str | None = None):
        super().__init__(message)
        self.command = command
        self.result = result
        self.result_name = result_name


@runtime_checkable
class Vehicle(Protocol):
    def start(self, timeout: float) -> None:
        """Connect and bring the vehicle to flying at its start point; raises VehicleError subclasses."""

    def state(self) -> np.ndarray:
        """(6,) [x, y, z, vx, vy, vz] in the swarm frame (z up), metres, m/s."""

    def command_accel(self, a: np.ndarray) -> None:
        """(3,) acceleration in the swarm frame (z up), m/s^2; held until the next command."""

    def hold(self) -> None:
        """Failsafe: zero acceleration / brake."""

    def step(self, dt: float) -> None:
        """Lockstep: advance one control period of dt seconds (no-op for real-time backends)."""

    def healthy(self) -> bool:
        """Vehicle alive (heartbeat seen recently) and controllable."""

    def close(self) -> None:
        """Release the link / resources. Idempotent."""
