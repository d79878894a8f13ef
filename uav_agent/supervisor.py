"""Vehicle health for the agent: a UAV whose vehicle is gone, its recovery, its rejoining.

``VehicleSupervisor.ok(n)`` is asked by the agent core before it reads, commands or steps UAV n:

* a vehicle that reports ``healthy() == False`` (no HEARTBEAT for vehicle.heartbeat_timeout_s, link
  closed, rebooted / disarmed) or raises a ``VehicleError`` from state / command / step (``fail(n)``)
  is **gone**: ``on_change(n, False)`` (the agent drops the UAV's liveliness token ``alive/uav/<n>``
  so the BS and the launcher know) and, when the vehicle can ``recover()`` (MavlinkVehicle), a
  background thread keeps trying ``recover(vehicle.recover_timeout_s)`` (reconnect, re-arm, take off,
  fly back to the last position seen in flight) until it succeeds or the agent closes;
* once recovered the UAV **rejoins** at the next period: ``on_change(n, True)`` re-declares its token.

While a UAV is gone the agent keeps the period flowing for it (POSE = the last known state, a silent
uplink = zero samples, no command, no step), so the lockstep swarm never waits for it.
The supervisor never blocks the agent loop: recovery runs beside it on the vehicle it owns meanwhile.
"""
from __future__ import annotations

import logging
import threading
import time

from uav_agent.vehicles.base import VehicleError

log = logging.getLogger("uav_agent.supervisor")


class VehicleSupervisor:
    def __init__(self, vehicles: dict, *, recover_timeout: float = 30.0, retry_pause: float = 1.0,
                 on_change=None):
        self.vehicles = vehicles
        self.recover_timeout = recover_timeout
        self.retry_pause = retry_pause
        self.on_change = on_change
        self.gone: set[int] = set()
        self.events: list[tuple[float, int, str]] = []     # (wall time, uav, 'gone' | 'rejoined')
        self._recovered: set[int] = set()
        self._threads: dict[int, threading.Thread] = {}
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self.stats = {"gone_events": 0, "rejoined": 0, "recover_attempts": 0}
        self._ok_until: dict[int, float] = {}   # n -> until when its last health check holds

    # a health verdict holds this long (heartbeat timeouts are seconds; a raised VehicleError or a
    # failed check ends it at once)
    HEALTH_TTL_S = 0.005

    def ok(self, n: int) -> bool:
        """True when UAV n's vehicle can be used this period (rejoins a recovered one)."""
        if n in self.gone:
            with self._lock:
                back = n in self._recovered
                self._recovered.discard(n)
            if not back:
                return False
            self.gone.discard(n)
            self.stats["rejoined"] += 1
            self._event(n, "rejoined")
            return True
        now = time.monotonic()
        if now < self._ok_until.get(n, 0.0):   # asked 4 times per UAV a period: one check serves them
            return True
        v = self.vehicles[n]
        try:
            healthy = bool(v.healthy())
        except Exception:   # noqa: BLE001 - a backend failing its health check is unhealthy
            healthy = False
        if not healthy:
            self.fail(n, "unhealthy (heartbeat / link lost, or no longer armed in GUIDED/OFFBOARD)")
            return False
        self._ok_until[n] = now + self.HEALTH_TTL_S
        return True

    def fail(self, n: int, why: str = "") -> None:
        """Declare UAV n gone (idempotent) and start its recovery."""
        self._ok_until.pop(n, None)
        if n in self.gone:
            return
        self.gone.add(n)
        self.stats["gone_events"] += 1
        log.warning("UAV %d gone: %s", n, why)
        self._event(n, "gone")
        v = self.vehicles[n]
        if hasattr(v, "recover") and not self._closed.is_set():
            t = threading.Thread(target=self._recover, args=(n, v), daemon=True, name=f"recover-{n}")
            self._threads[n] = t
            t.start()

    def _event(self, n: int, what: str) -> None:
        self.events.append((time.time(), n, what))
        if self.on_change is not None:
            try:
                self.on_change(n, what == "rejoined")
            except Exception:   # noqa: BLE001 - reporting must never break the loop
                log.exception("on_change(%d, %s)", n, what)

    def _recover(self, n: int, v) -> None:
        while not self._closed.is_set():
            self.stats["recover_attempts"] += 1
            try:
                v.recover(self.recover_timeout)
            except Exception as exc:   # noqa: BLE001 - keep trying until the run ends
                if self._closed.is_set():
                    return
                log.warning("UAV %d: recovery attempt failed: %s", n, exc)
                self._closed.wait(self.retry_pause)
                continue
            log.warning("UAV %d recovered, rejoining", n)
            with self._lock:
                self._recovered.add(n)
            return

    def close(self) -> None:
        self._closed.set()


class SupervisedVehicle:
    """The Vehicle the agent core sees for UAV n: the real one while it is usable; while it is gone,
    ``state()`` is the last known state and commands / steps are skipped (never raise)."""

    def __init__(self, n: int, vehicle, supervisor: VehicleSupervisor, x0=None):
        import numpy as np

        self.n = n
        self.vehicle = vehicle
        self.sup = supervisor
        self._last = None if x0 is None else np.asarray(x0, float).copy()

    def _guard(self, what: str, fn, *args):
        if not self.sup.ok(self.n):
            return None
        try:
            return fn(*args)
        except (VehicleError, OSError) as exc:
            self.sup.fail(self.n, f"{what}: {exc}")
            return None

    def start(self, timeout: float) -> None:
        self.vehicle.start(timeout)

    def state(self):
        x = self._guard("state", self.vehicle.state)
        if x is not None:
            self._last = x
        if self._last is None:
            raise RuntimeError(f"UAV {self.n}: no state yet")
        return self._last.copy()

    def command_accel(self, a) -> None:
        self._guard("command_accel", self.vehicle.command_accel, a)

    def hold(self) -> None:
        self._guard("hold", self.vehicle.hold)

    def step(self, dt: float) -> None:
        self._guard("step", self.vehicle.step, dt)

    def healthy(self) -> bool:
        return self.n not in self.sup.gone

    @property
    def clipped(self) -> int:
        """Commands the vehicle clipped to its limits (0 for backends without limits)."""
        return int(getattr(self.vehicle, "clipped", 0))

    def close(self) -> None:
        self.vehicle.close()
