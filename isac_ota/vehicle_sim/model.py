"""Pure multicopter point-mass model used by the built-in MAVLink vehicle.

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


@dataclass(frozen=True)   # the fleet loop caches a parameter set's values by identity (fleetloop._KEYS)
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

    # ---- physics ------------------------------------------------------------------------------
    # The state lives in plain floats while a step runs (numpy's per-call cost on 3-vectors was most of
    # the built-in vehicle host's physics time, issue 14 section 1); every formula and its order of
    # operations is the array model's (tests/vehicle_model_reference.py), so trajectories are the same
    # bit for bit (tests/test_vehicle_model_equivalence.py).  p, v, a, r are arrays again after the step.
    def step(self, dt: float) -> None:
        """Advance the simulation by dt seconds (deterministic: fixed substeps)."""
        if dt <= 0:
            return
        n = max(1, int(math.ceil(dt / self.params.substep - 1e-9)))
        h = dt / n
        S = self.p.tolist() + self.v.tolist() + self.a.tolist() + self.r.tolist()
        for _ in range(n):
            self._substep(S, h)
        self._store(S)

    def _store(self, S: list) -> None:
        self.p, self.v = np.array(S[0:3]), np.array(S[3:6])
        self.a, self.r = np.array(S[6:9]), np.array(S[9:12])

    def _substep(self, S: list, h: float) -> None:
        P = self.params
        px, py, pz, vx, vy, vz, ax, ay, az, rx, ry, rz = S
        armed = self.armed
        if armed:
            cx, cy, cz, vt = self._commanded_accel(S)
            xx, xy, xz = cx, cy, cz
            if P.delay > 0.0:
                xx, xy, xz = self._delayed((cx, cy, cz))
            if P.jerk_max_xy < math.inf or P.jerk_max_z < math.inf:
                dx, dy, dz = xx - rx, xy - ry, xz - rz
                nd = math.hypot(dx, dy)
                st = P.jerk_max_xy * h
                f = 1.0 if nd <= st else st / nd
                rx = rx + dx * f
                ry = ry + dy * f
                jz = P.jerk_max_z * h
                rz = rz + min(max(dz, -jz), jz)
                xx, xy, xz = rx, ry, rz
            k = 1.0 - math.exp(-h / P.tau) if P.tau > 0 else 1.0
            ax = ax + (xx - ax) * k
            ay = ay + (xy - ay) * k
            az = az + (xz - az) * k
            if P.plain:
                d = P.drag
                nx, ny, nz = ax - d * vx, ay - d * vy, az - d * vz
            else:
                gz = P.gain if P.gain_z is None else P.gain_z
                dz_ = P.drag if P.drag_z is None else P.drag_z
                up = P.climb_bias if not pz >= -1e-3 else 0.0
                nx = P.gain * ax - P.drag * vx
                ny = P.gain * ay - P.drag * vy
                nz = gz * az - dz_ * vz - up
        else:
            cz = 0.0
            ax = ay = az = rx = ry = rz = 0.0
            self._hist.clear()
            nx, ny, nz = (0.0, 0.0, G) if not pz >= -1e-3 else (0.0, 0.0, 0.0)
        vx = vx + nx * h
        vy = vy + ny * h
        vz = vz + nz * h
        if armed:
            fx, fy, fz = vx, vy, vz                     # v_free
            nv = math.hypot(vx, vy)
            if nv > P.vel_max_xy:
                s = P.vel_max_xy / nv
                vx, vy = vx * s, vy * s
            vz = min(max(vz, -P.vel_max_up), P.vel_max_down)   # NED: negative = up
            if P.limit_accel_at_speed and not (fx == vx and fy == vy and fz == vz):
                # at a speed limit the autopilot stops tilting into the motion: the achieved (and
                # ramped) acceleration loses its component along the limited velocity
                nv = math.hypot(vx, vy)
                if math.hypot(fx, fy) > nv + 1e-12 and nv > 0:
                    ux, uy = vx / nv, vy / nv
                    c = ax * ux + ay * uy
                    if c > 0:
                        ax, ay = ax - c * ux, ay - c * uy
                    c = rx * ux + ry * uy
                    if c > 0:
                        rx, ry = rx - c * ux, ry - c * uy
                if fz != vz:
                    if az * vz > 0:
                        az = 0.0
                    if rz * vz > 0:
                        rz = 0.0
        px = px + vx * h
        py = py + vy * h
        pz = pz + vz * h
        self.t += h
        # ground contact (NED: z >= 0 is at/below ground)
        if pz >= 0.0:
            pz = 0.0
            if vz > 0.0:
                vz = 0.0
            if not armed or cz >= 0.0:              # not lifting off: sits on the ground
                vx = vy = vz = 0.0
                if az > 0.0:
                    az = 0.0
                ax = ay = 0.0
                rx = ry = 0.0
                if rz > 0.0:
                    rz = 0.0
                if self.rtl_phase == "land":          # RTL ends: landed, motors off
                    self.armed = False
                    self.target = None
                    self.rtl_phase = None
        S[:] = (px, py, pz, vx, vy, vz, ax, ay, az, rx, ry, rz)

    # ---- control ------------------------------------------------------------------------------
    def _commanded_accel(self, S: list) -> tuple:
        """(a_cmd x, y, z, whether a velocity target was in play) for the state S."""
        P = self.params
        tgt = self.target
        if tgt is not None and tgt.times_out(P) and self.t - tgt.t > P.guid_timeout:
            if P.timeout_action == "rtl":
                self._store(S)                  # rtl() reads the position
                self.rtl()
            else:
                # GUID_TIMEOUT: stop (zero velocity target) and hold the current altitude/position
                self.target = Target(vel=np.zeros(3), t=self.t)
                self.braking = True
            tgt = self.target
        if self.rtl_phase is not None:
            self._store(S)
            self._rtl_progress()
            tgt = self.target
        if tgt is None:
            return 0.0, 0.0, 0.0, False
        cx = cy = cz = 0.0
        pos, vel, acc = tgt.pos, tgt.vel, tgt.acc
        vt = False
        if pos is not None:
            kp = P.kp_pos
            tx, ty, tz = pos.tolist()
            wx, wy, wz = kp * (tx - S[0]), kp * (ty - S[1]), kp * (tz - S[2])
            if vel is not None:
                ux, uy, uz = vel.tolist()
                wx, wy, wz = wx + ux, wy + uy, wz + uz
            vt = True
        elif vel is not None:
            wx, wy, wz = vel.tolist()
            vt = True
        if vt:
            n = math.hypot(wx, wy)
            if n > P.vel_max_xy:
                s = P.vel_max_xy / n
                wx, wy = wx * s, wy * s
            wz = min(max(wz, -P.vel_max_up), P.vel_max_down)   # NED: negative = up
            kv = P.kv
            cx, cy, cz = cx + kv * (wx - S[3]), cy + kv * (wy - S[4]), cz + kv * (wz - S[5])
        if acc is not None:
            ux, uy, uz = acc.tolist()
            cx, cy, cz = cx + ux, cy + uy, cz + uz
        if self.braking and P.brake_accel < math.inf:
            n = math.hypot(cx, cy)
            if n > P.brake_accel:
                s = P.brake_accel / n
                cx, cy = cx * s, cy * s
        cx, cy, cz = self._limit_accel(cx, cy, cz)
        if vt and not P.plain:
            # what the autopilot's loops (with integrators) converge to under a position / velocity
            # target: the command that yields a_cmd net of drag, climb bias and gain
            gz = P.gain if P.gain_z is None else P.gain_z
            dz = P.drag if P.drag_z is None else P.drag_z
            bias = P.climb_bias if not S[2] >= -1e-3 else 0.0
            cx, cy, cz = self._limit_accel((cx + P.drag * S[3]) / P.gain, (cy + P.drag * S[4]) / P.gain,
                                           (cz + dz * S[5] + bias) / gz)
        return cx, cy, cz, vt

    def _limit_accel(self, x: float, y: float, z: float) -> tuple:
        P = self.params
        n = math.hypot(x, y)
        if n > P.accel_max_xy:
            s = P.accel_max_xy / n
            x, y = x * s, y * s
        return x, y, min(max(z, -P.accel_max_z), P.accel_max_z)

    def _delayed(self, a_cmd: tuple) -> tuple:
        """a_cmd as commanded ``delay`` seconds ago (zero before anything was commanded)."""
        hist, t_old = self._hist, self.t - self.params.delay + 1e-9
        hist.append((self.t, a_cmd))
        while len(hist) > 1 and hist[1][0] <= t_old:
            hist.popleft()
        return hist[0][1] if hist[0][0] <= t_old else (0.0, 0.0, 0.0)
