"""Pure multicopter point-mass model used by the built-in MAVLink vehicle.

Everything here is in the vehicle's LOCAL_NED frame (x north, y east, z down, origin = home), like
the autopilot it stands in for. No I/O, no clocks: time only advances in :meth:`PointMass.step`.

Physics (per substep h):
  * the autopilot turns the target (position / velocity / acceleration, any combination, as in
    SET_POSITION_TARGET_LOCAL_NED) into a commanded acceleration a_cmd (cascaded P position ->
    velocity, P velocity -> acceleration, plus acceleration feed-forward), clipped to the limits;
  * the achieved acceleration follows a_cmd with a first-order lag ``tau`` (ArduCopter 4.7 SITL
    measured ~0.3 s), exact discretisation for a constant a_cmd over the substep;
  * optional linear drag ``drag`` [1/s] (a_net = a - drag * v; 0 = pure double integrator, like
    ArduCopter with GUID_OPTIONS=0), velocity limits, ground contact at z = 0 (NED, z >= 0 is ground);
  * GUID_TIMEOUT-style brake: velocity / acceleration targets older than ``guid_timeout`` seconds
    (sim time) are replaced by a zero-velocity target (ArduCopter "stops"); position targets do not
    time out unless ``timeout_position`` (PX4 offboard loss behaves that way).
Disarmed: motors off, no control; an airborne vehicle falls with g until ground contact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

G = 9.80665


@dataclass
class ModelParams:
    tau: float = 0.3                 # first-order acceleration response time constant [s]
    drag: float = 0.0                # linear drag [1/s]
    accel_max_xy: float = 5.0        # horizontal commanded acceleration limit (norm) [m/s^2]
    accel_max_z: float = 5.0         # vertical commanded acceleration limit [m/s^2]
    vel_max_xy: float = 15.0         # horizontal speed limit [m/s]
    vel_max_up: float = 2.5          # climb rate limit [m/s] (ArduCopter WPNAV_SPEED_UP 250 cm/s)
    vel_max_down: float = 1.5        # descent rate limit [m/s]
    kp_pos: float = 1.0              # position -> velocity gain [1/s]
    kv: float = 3.0                  # velocity -> acceleration gain [1/s]
    guid_timeout: float = 3.0        # GUID_TIMEOUT [s]; setpoints older than this -> brake
    timeout_position: bool = False   # position targets also time out (PX4 offboard loss)
    substep: float = 0.005           # integration substep [s]


@dataclass
class Target:
    """A SET_POSITION_TARGET_LOCAL_NED-like target; None fields are ignored (type_mask bits set)."""
    pos: np.ndarray | None = None
    vel: np.ndarray | None = None
    acc: np.ndarray | None = None
    t: float = 0.0                   # sim time at which it was received

    def times_out(self, params: ModelParams) -> bool:
        return params.timeout_position or self.pos is None


@dataclass
class PointMass:
    params: ModelParams = field(default_factory=ModelParams)
    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a: np.ndarray = field(default_factory=lambda: np.zeros(3))   # achieved acceleration (lagged)
    t: float = 0.0
    armed: bool = False
    target: Target | None = None
    braking: bool = False            # GUID_TIMEOUT brake active

    # ---- inputs -------------------------------------------------------------------------------
    def set_target(self, pos=None, vel=None, acc=None) -> None:
        f = (lambda x: None if x is None else np.asarray(x, dtype=float).copy())
        self.target = Target(f(pos), f(vel), f(acc), self.t)
        self.braking = False

    def takeoff(self, altitude: float) -> None:
        """Climb to ``altitude`` metres above home, holding the current horizontal position."""
        self.set_target(pos=[self.p[0], self.p[1], -abs(altitude)])

    def clear_target(self) -> None:
        self.target = None
        self.braking = False

    @property
    def on_ground(self) -> bool:
        return self.p[2] >= -1e-3

    @property
    def altitude(self) -> float:
        return -float(self.p[2])

    # ---- control ------------------------------------------------------------------------------
    def _commanded_accel(self) -> np.ndarray:
        P = self.params
        tgt = self.target
        if tgt is not None and tgt.times_out(P) and self.t - tgt.t > P.guid_timeout:
            # GUID_TIMEOUT: stop (zero velocity target) and hold the current altitude/position
            self.target = Target(vel=np.zeros(3), t=self.t)
            self.braking = True
            tgt = self.target
        if tgt is None:
            return np.zeros(3)
        a_cmd = np.zeros(3)
        v_t = None
        if tgt.pos is not None:
            v_t = P.kp_pos * (tgt.pos - self.p)
            if tgt.vel is not None:
                v_t = v_t + tgt.vel
        elif tgt.vel is not None:
            v_t = tgt.vel.copy()
        if v_t is not None:
            v_t = self._limit_velocity(v_t)
            a_cmd = a_cmd + P.kv * (v_t - self.v)
        if tgt.acc is not None:
            a_cmd = a_cmd + tgt.acc
        return self._limit_accel(a_cmd)

    def _limit_accel(self, a: np.ndarray) -> np.ndarray:
        P = self.params
        a = a.copy()
        n = math.hypot(a[0], a[1])
        if n > P.accel_max_xy:
            a[:2] *= P.accel_max_xy / n
        a[2] = min(max(a[2], -P.accel_max_z), P.accel_max_z)
        return a

    def _limit_velocity(self, v: np.ndarray) -> np.ndarray:
        P = self.params
        v = v.copy()
        n = math.hypot(v[0], v[1])
        if n > P.vel_max_xy:
            v[:2] *= P.vel_max_xy / n
        v[2] = min(max(v[2], -P.vel_max_up), P.vel_max_down)   # NED: negative = up
        return v

    # ---- physics ------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance the simulation by dt seconds (deterministic: fixed substeps)."""
        if dt <= 0:
            return
        n = max(1, int(math.ceil(dt / self.params.substep - 1e-9)))
        h = dt / n
        for _ in range(n):
            self._substep(h)

    def _substep(self, h: float) -> None:
        P = self.params
        if self.armed:
            a_cmd = self._commanded_accel()
            k = 1.0 - math.exp(-h / P.tau) if P.tau > 0 else 1.0
            self.a = self.a + (a_cmd - self.a) * k
            a_net = self.a - P.drag * self.v
        else:
            a_cmd = np.zeros(3)
            self.a = np.zeros(3)
            a_net = np.array([0.0, 0.0, G]) if not self.on_ground else np.zeros(3)
        self.v = self.v + a_net * h
        if self.armed:
            self.v = self._limit_velocity(self.v)
        self.p = self.p + self.v * h
        self.t += h
        # ground contact (NED: z >= 0 is at/below ground)
        if self.p[2] >= 0.0:
            self.p[2] = 0.0
            if self.v[2] > 0.0:
                self.v[2] = 0.0
            if not self.armed or a_cmd[2] >= 0.0:   # not lifting off: sits on the ground
                self.v[:] = 0.0
                if self.a[2] > 0.0:
                    self.a[2] = 0.0
                self.a[:2] = 0.0
