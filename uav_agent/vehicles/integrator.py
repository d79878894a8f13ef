"""The in-process double integrator: the simulator's dynamics, one UAV, bit for bit.

``step`` calls ``isac_ota.math.dynamics.step`` on shape (1, 6) with the held acceleration
(1, 3), the same elementwise arithmetic the offline simulator applies to the whole (N, 6) swarm,
so a lockstep emulation reproduces ``isac-ota simulate`` exactly.
"""
from __future__ import annotations

import numpy as np

from isac_ota.math.dynamics import step as _step


class IntegratorVehicle:
    """Vehicle backend (see uav_agent.vehicles.base.Vehicle) for lockstep and real-time runs."""

    def __init__(self, x0, dt: float | None = None):
        self._x = np.asarray(x0, float).reshape(1, 6).copy()
        self._u = np.zeros((1, 3))
        self._dt = dt
        self._open = False
        self.holding = False

    def start(self, timeout: float = 0.0) -> None:
        self._open = True

    def state(self) -> np.ndarray:
        return self._x[0].copy()

    def command_accel(self, a) -> None:
        a = np.asarray(a, float).reshape(3)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite acceleration {a}")
        self._u = a.reshape(1, 3).copy()
        self.holding = False

    def hold(self) -> None:
        """Failsafe: zero acceleration (the double integrator then coasts)."""
        self._u = np.zeros((1, 3))
        self.holding = True

    def step(self, dt: float | None = None) -> None:
        dt = self._dt if dt is None else dt
        self._x = _step(self._x, self._u, dt)

    def healthy(self) -> bool:
        return bool(np.all(np.isfinite(self._x)))

    def close(self) -> None:
        self._open = False
