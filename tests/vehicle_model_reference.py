"""The built-in vehicle model as it was before the float-based stepping (main at 67ac985, isac_ota/vehicle_sim/model.py verbatim below this line): the reference tests/test_vehicle_model_equivalence.py compares the new stepping with.

Original docstring: Pure multicopter point-mass model used by the built-in MAVLink vehicle.

Everything here is in the vehicle's LOCAL_NED frame (x north, y east, z down, origin = home), like
the autopilot it stands in for. No I/O, no clocks: time only advances in :meth:`PointMass.step`.
The parameters come from a vehicle profile (isac_ota/vehicle_profile.py; docs/model.md "Built-in
vehicle profiles"); the defaults of :class:`ModelParams` are the model before profiles.

Physics (per substep h):
  * the autopilot turns the target (position / velocity / acceleration, any combination, as in
    SET_POSITION_TARGET_LOCAL_NED) into a commanded acceleration a_cmd (cascaded P position ->
    velocity, P velocity -> acceleration, plus acceleration feed-forward), clipped to the limits
    (horizontal: the tilt limit g tan(tilt));
  * under position / velocity targets the autopilot's own loops (with their integrators) cancel
    drag, thrust bias and gain error: modelled as exact compensation of a_cmd;
  * the achieved acceleration follows a_cmd through a dead time ``delay`` (PX4 measured 0.24 s), a
    jerk-limited ramp ``jerk_max_xy`` / ``jerk_max_z`` (ArduCopter measured 3.9 m/s^3) and a
    first-order lag ``tau`` (exact discretisation for a constant input over the substep);
  * a_net = gain * a - drag * v (+ climb_bias up, airborne), velocity limits (at a limit the
    achieved acceleration along the motion is dropped, ``limit_accel_at_speed``), ground contact
    at z = 0 (NED, z >= 0 is ground);
  * setpoint timeout (GUID_TIMEOUT / PX4 offboard loss): velocity / acceleration targets older than
    ``guid_timeout`` seconds (sim time) -> ``timeout_action``: "brake" (zero-velocity target,
    deceleration <= ``brake_accel``; ArduCopter) or "rtl" (climb to ``rtl_alt``, fly home, land,
    disarm; PX4).  Position targets do not time out unless ``timeout_position`` (PX4 offboard).
Disarmed: motors off, no control; an airborne vehicle falls with g until ground contact.
"""
from __future__ import annotations

import math
from collections import deque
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
    # profile parameters (defaults: no effect, the model before profiles)
    gain: float = 1.0                # achieved / commanded acceleration, horizontal
    gain_z: float | None = None      # vertical (None: = gain)
    drag_z: float | None = None      # vertical drag [1/s] (None: = drag)
    delay: float = 0.0               # dead time [s]
    jerk_max_xy: float = math.inf    # jerk limit of the acceleration ramp [m/s^3]
    jerk_max_z: float = math.inf
    climb_bias: float = 0.0          # upward acceleration under a zero vertical command [m/s^2]
    limit_accel_at_speed: bool = False   # at a velocity limit, drop the acceleration along the motion
    timeout_action: str = "brake"    # "brake" or "rtl"
    brake_accel: float = math.inf    # deceleration limit of the timeout brake [m/s^2]
    rtl_alt: float = 30.0            # RTL: climb to this height above home first [m]
    land_speed: float = 0.7          # RTL / land descent rate [m/s]

    @classmethod
    def from_profile(cls, p) -> "ModelParams":
        """The model parameters of a vehicle profile (isac_ota.vehicle_profile.VehicleProfile)."""
        return cls(tau=p.tau, drag=p.drag, drag_z=p.drag_z, gain=p.gain, gain_z=p.gain_z, delay=p.delay,
                   jerk_max_xy=p.jerk_max_xy, jerk_max_z=p.jerk_max_z, climb_bias=p.climb_bias,
                   accel_max_xy=p.accel_max_xy, accel_max_z=p.accel_max_z, vel_max_xy=p.speed_max_xy,
                   vel_max_up=p.climb_max, vel_max_down=p.descent_max, kp_pos=p.kp_pos, kv=p.kv,
                   guid_timeout=p.setpoint_timeout, timeout_position=p.timeout_action == "rtl",
                   timeout_action=p.timeout_action, brake_accel=p.brake_accel, rtl_alt=p.rtl_alt,
                   land_speed=p.land_speed,
                   # the ideal profile keeps the pre-profile model bit for bit
                   limit_accel_at_speed=p.name != "ideal")

    @property
    def plain(self) -> bool:
        """True when only the pre-profile physics is in play (kept bit-identical)."""
        return (self.gain == 1.0 and self.gain_z in (None, 1.0) and self.drag_z in (None, self.drag)
                and self.climb_bias == 0.0)


@dataclass
class Target:
    """A SET_POSITION_TARGET_LOCAL_NED-like target; None fields are ignored (type_mask bits set)."""
    pos: np.ndarray | None = None
    vel: np.ndarray | None = None
    acc: np.ndarray | None = None
    t: float = 0.0                   # sim time at which it was received
    failsafe: bool = False           # set by the model itself (RTL leg): never times out

    def times_out(self, params: ModelParams) -> bool:
        return not self.failsafe and (params.timeout_position or self.pos is None)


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
    failsafe: str | None = None      # "rtl" once the setpoint timeout started an RTL
    rtl_phase: str | None = None     # "climb", "return", "land"
    r: np.ndarray = field(default_factory=lambda: np.zeros(3))   # jerk-limited ramp state
    _hist: deque = field(default_factory=deque, repr=False)      # (t, a_cmd) for the dead time
    _rtl_alt: float = 0.0

    # ---- inputs -------------------------------------------------------------------------------
    def set_target(self, pos=None, vel=None, acc=None) -> None:
        f = (lambda x: None if x is None else np.asarray(x, dtype=float).copy())
        self.target = Target(f(pos), f(vel), f(acc), self.t)
        self.braking = False
        self.failsafe = self.rtl_phase = None

    def takeoff(self, altitude: float) -> None:
        """Climb to ``altitude`` metres above home, holding the current horizontal position."""
        self.set_target(pos=[self.p[0], self.p[1], -abs(altitude)])

    def clear_target(self) -> None:
        self.target = None
        self.braking = False
        self.failsafe = self.rtl_phase = None

    def rtl(self) -> None:
        """Return to launch: climb to max(rtl_alt, altitude), fly above home, land, disarm."""
        self.failsafe, self.rtl_phase = "rtl", "climb"
        self.braking = False
        self._rtl_alt = max(self.params.rtl_alt, self.altitude)
        self.target = Target(pos=np.array([self.p[0], self.p[1], -self._rtl_alt]), t=self.t,
                             failsafe=True)

    def land(self) -> None:
        """Descend at land_speed where it is; disarm on touchdown (PX4 AUTO_LAND)."""
        self.failsafe, self.rtl_phase = None, "land"
        self.braking = False
        self.target = Target(vel=np.array([0.0, 0.0, self.params.land_speed]), t=self.t, failsafe=True)

    def _rtl_progress(self) -> None:
        if self.rtl_phase == "climb" and self.altitude >= self._rtl_alt - 0.5:
            self.rtl_phase = "return"
            self.target = Target(pos=np.array([0.0, 0.0, -self._rtl_alt]), t=self.t, failsafe=True)
        elif (self.rtl_phase == "return" and math.hypot(self.p[0], self.p[1]) < 1.0
              and math.hypot(self.v[0], self.v[1]) < 0.5):
            self.rtl_phase = "land"
            self.target = Target(pos=None, vel=np.array([0.0, 0.0, self.params.land_speed]), t=self.t,
                                 failsafe=True)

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
            if P.timeout_action == "rtl":
                self.rtl()
            else:
                # GUID_TIMEOUT: stop (zero velocity target) and hold the current altitude/position
                self.target = Target(vel=np.zeros(3), t=self.t)
                self.braking = True
            tgt = self.target
        if self.rtl_phase is not None:
            self._rtl_progress()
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
        if self.braking and P.brake_accel < math.inf:
            n = math.hypot(a_cmd[0], a_cmd[1])
            if n > P.brake_accel:
                a_cmd[:2] *= P.brake_accel / n
        a_cmd = self._limit_accel(a_cmd)
        if v_t is not None and not P.plain:
            a_cmd = self._limit_accel(self._compensate(a_cmd))
        return a_cmd

    def _compensate(self, a_cmd: np.ndarray) -> np.ndarray:
        """What the autopilot's loops (with integrators) converge to under a position / velocity
        target: the command that yields a_cmd net of drag, climb bias and gain."""
        P = self.params
        gz = P.gain if P.gain_z is None else P.gain_z
        dz = P.drag if P.drag_z is None else P.drag_z
        bias = P.climb_bias if not self.on_ground else 0.0
        return np.array([(a_cmd[0] + P.drag * self.v[0]) / P.gain,
                         (a_cmd[1] + P.drag * self.v[1]) / P.gain,
                         (a_cmd[2] + dz * self.v[2] + bias) / gz])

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
            x = a_cmd
            if P.delay > 0.0:
                x = self._delayed(a_cmd)
            if P.jerk_max_xy < math.inf or P.jerk_max_z < math.inf:
                x = self.r = self._ramp(x, h)
            k = 1.0 - math.exp(-h / P.tau) if P.tau > 0 else 1.0
            self.a = self.a + (x - self.a) * k
            if P.plain:
                a_net = self.a - P.drag * self.v
            else:
                gz = P.gain if P.gain_z is None else P.gain_z
                dz = P.drag if P.drag_z is None else P.drag_z
                up = P.climb_bias if not self.on_ground else 0.0
                a_net = np.array([P.gain * self.a[0] - P.drag * self.v[0],
                                  P.gain * self.a[1] - P.drag * self.v[1],
                                  gz * self.a[2] - dz * self.v[2] - up])
        else:
            a_cmd = np.zeros(3)
            self.a = np.zeros(3)
            self.r = np.zeros(3)
            self._hist.clear()
            a_net = np.array([0.0, 0.0, G]) if not self.on_ground else np.zeros(3)
        self.v = self.v + a_net * h
        if self.armed:
            v_free = self.v
            self.v = self._limit_velocity(self.v)
            if P.limit_accel_at_speed and not np.array_equal(v_free, self.v):
                self._drop_accel_along(v_free)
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
                self.r[:2] = 0.0
                if self.r[2] > 0.0:
                    self.r[2] = 0.0
                if self.rtl_phase == "land":          # RTL ends: landed, motors off
                    self.armed = False
                    self.target = None
                    self.rtl_phase = None

    def _delayed(self, a_cmd: np.ndarray) -> np.ndarray:
        """a_cmd as commanded ``delay`` seconds ago (zero before anything was commanded)."""
        hist, t_old = self._hist, self.t - self.params.delay + 1e-9
        hist.append((self.t, a_cmd))
        while len(hist) > 1 and hist[1][0] <= t_old:
            hist.popleft()
        return hist[0][1] if hist[0][0] <= t_old else np.zeros(3)

    def _ramp(self, x: np.ndarray, h: float) -> np.ndarray:
        """Move the ramp state towards x at no more than the jerk limits (horizontal: the norm)."""
        P = self.params
        d = x - self.r
        out = self.r.copy()
        n = math.hypot(d[0], d[1])
        step = P.jerk_max_xy * h
        out[:2] += d[:2] * (1.0 if n <= step else step / n)
        out[2] += min(max(d[2], -P.jerk_max_z * h), P.jerk_max_z * h)
        return out

    def _drop_accel_along(self, v_free: np.ndarray) -> None:
        """At a speed limit the autopilot stops tilting into the motion: the achieved (and ramped)
        acceleration loses its component along the limited velocity."""
        n = math.hypot(self.v[0], self.v[1])
        if math.hypot(v_free[0], v_free[1]) > n + 1e-12 and n > 0:
            u = self.v[:2] / n
            for vec in (self.a, self.r):
                c = float(vec[:2] @ u)
                if c > 0:
                    vec[:2] -= c * u
        if v_free[2] != self.v[2]:
            for vec in (self.a, self.r):
                if vec[2] * self.v[2] > 0:
                    vec[2] = 0.0


# ---- isac_ota/vehicle_sim/fleetloop.py's batch step at 67ac985, verbatim -------------------------
def _eligible(m: PointMass, dt: float) -> bool:
    P, tgt = m.params, m.target
    if not m.armed or tgt is None or tgt.pos is not None or tgt.vel is not None or tgt.acc is None:
        return False
    if m.braking or m.rtl_phase is not None or P.delay > 0.0:
        return False
    if m.t + dt - tgt.t > P.guid_timeout - 1e-9:        # may time out within the step
        return False
    return m.p[2] + max(P.vel_max_down, 0.0) * dt < -0.05   # no ground contact within the step


def step_batch(models: list[PointMass], dt: float) -> int:
    """Advance every model by dt; the eligible ones of a shared parameter set in one vectorised
    integration.  Returns how many were batched."""
    if dt <= 0 or not models:
        return 0
    groups: dict[tuple, list[PointMass]] = {}
    for m in models:
        if _eligible(m, dt):
            groups.setdefault(tuple(vars(m.params).values()), []).append(m)
        else:
            m.step(dt)
    batched = 0
    for group in groups.values():
        if len(group) == 1:
            group[0].step(dt)
            continue
        _integrate(group, dt)
        batched += len(group)
    return batched


def _integrate(group: list[PointMass], dt: float) -> None:
    P = group[0].params
    n = max(1, int(math.ceil(dt / P.substep - 1e-9)))
    h = dt / n
    p = np.array([m.p for m in group])
    v = np.array([m.v for m in group])
    a = np.array([m.a for m in group])
    r = np.array([m.r for m in group])
    acc = np.array([m.target.acc for m in group], dtype=float)
    # the commanded acceleration of an acceleration-only target is constant over the step
    nxy = np.hypot(acc[:, 0], acc[:, 1])
    sc = np.where(nxy > P.accel_max_xy, P.accel_max_xy / np.where(nxy > 0, nxy, 1.0), 1.0)
    a_cmd = acc.copy()
    a_cmd[:, :2] *= sc[:, None]
    a_cmd[:, 2] = np.clip(a_cmd[:, 2], -P.accel_max_z, P.accel_max_z)
    k = 1.0 - math.exp(-h / P.tau) if P.tau > 0 else 1.0
    ramp = P.jerk_max_xy < math.inf or P.jerk_max_z < math.inf
    gz = P.gain if P.gain_z is None else P.gain_z
    dz = P.drag if P.drag_z is None else P.drag_z
    for _ in range(n):
        x = a_cmd
        if ramp:
            d = x - r
            dn = np.hypot(d[:, 0], d[:, 1])
            step = P.jerk_max_xy * h
            f = np.where(dn <= step, 1.0, step / np.where(dn > 0, dn, 1.0))
            r = r.copy()
            r[:, :2] += d[:, :2] * f[:, None]
            r[:, 2] += np.clip(d[:, 2], -P.jerk_max_z * h, P.jerk_max_z * h)
            x = r
        a = a + (x - a) * k
        if P.plain:
            a_net = a - P.drag * v
        else:
            a_net = np.empty_like(a)
            a_net[:, :2] = P.gain * a[:, :2] - P.drag * v[:, :2]
            a_net[:, 2] = gz * a[:, 2] - dz * v[:, 2] - P.climb_bias
        v_free = v + a_net * h
        v = v_free.copy()
        vn = np.hypot(v[:, 0], v[:, 1])
        over = vn > P.vel_max_xy
        if np.any(over):
            v[over, :2] *= (P.vel_max_xy / vn[over])[:, None]
        v[:, 2] = np.clip(v[:, 2], -P.vel_max_up, P.vel_max_down)
        if P.limit_accel_at_speed:
            hit = over & (vn > 0)
            if np.any(hit):
                u = v[hit, :2] / np.hypot(v[hit, 0], v[hit, 1])[:, None]
                for arr in (a, r):
                    c = np.einsum("ij,ij->i", arr[hit, :2], u)
                    arr[hit, :2] -= np.maximum(c, 0.0)[:, None] * u
            zhit = v_free[:, 2] != v[:, 2]
            if np.any(zhit):
                for arr in (a, r):
                    same = zhit & (arr[:, 2] * v[:, 2] > 0)
                    arr[same, 2] = 0.0
        p = p + v * h
    for i, m in enumerate(group):
        m.p, m.v, m.a, m.r = p[i].copy(), v[i].copy(), a[i].copy(), r[i].copy()
        for _ in range(n):
            m.t += h


