"""`isac-ota vehicle-id CONNECTION`: identify a MAVLink vehicle's acceleration response, write a profile.

    isac-ota vehicle-id tcp:127.0.0.1:5760 --out my-copter.toml        # ArduCopter SITL / autopilot
    isac-ota vehicle-id udpin:0.0.0.0:14540 --out my-px4.toml           # PX4
    isac-ota run --set vehicle.profile=my-copter.toml                    # then fly 50 of it

The vehicle is brought up by :class:`uav_agent.vehicles.mavlink.MavlinkVehicle` (GUIDED / OFFBOARD,
armed, at ``--alt`` m above home; a vehicle already flying is not taken off again) and flown through a
fixed, bounded sequence of acceleration steps along north (``--axis east`` for east), each from rest
(the vehicle holds until it is below 0.15 m/s, at most 10 s), the other axes held by a PD loop:

  1. +1 m/s^2 for 3 s then 0 for 3 s, and the mirror image (gain, lag, drag: does v hold or decay?)
  2. +-3, +-6, +-10, +-20 m/s^2 for 1.5 s each (ramp / jerk limit, tilt limit; the issue 12 steps)
  3. +-20 m/s^2 for 3.5 s (speed limit)
  4. vertical: 0 for 3 s (drift: climb bias); 0 for 0.5 s, +1 up for 1.2 s, 0 for 1.8 s; the same down
  5. back to the start point (PD on position), hold.

Steps scale with ``--scale`` (0.5: half the amplitudes).  With --scale 1 the vehicle needs ~60 m clear
along the axis each way and ~10 m vertically; ~90 s of flight; the whole run is bounded by
``--timeout``.  The fit (isac_ota.vehicle_profile.fit_axis): a = gain * shape(a_sp) - drag * v (+ bias
vertically), shape = tilt/acceleration clip, dead time, jerk-limited ramp, first-order lag; the speed
limit from the plateau of step 3.  What the sequence cannot observe (a limit never reached, the
autopilot's boot times) is taken from the built-in profile of the same autopilot (``--base``) and
listed in the file's [notes].
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from isac_ota import vehicle_profile as vp

AXES = {"north": 1, "east": 0}          # swarm frame (x east, y north, z up) column of the axis


def add_arguments(p) -> None:
    p.add_argument("connection", help="pymavlink connection string of the vehicle (tcp:host:port, udpin:..., serial:...)")
    p.add_argument("--out", required=True, metavar="FILE", help="profile TOML to write")
    p.add_argument("--sysid", type=int, default=None, help="target system id (default: the first autopilot heartbeat)")
    p.add_argument("--name", default=None, help="profile name (default: the file name)")
    p.add_argument("--base", choices=vp.names(), default=None,
                   help="built-in profile for what cannot be identified (default: by autopilot, arducopter or px4)")
    p.add_argument("--axis", choices=sorted(AXES), default="north", help="horizontal axis of the steps")
    p.add_argument("--scale", type=float, default=1.0, help="scale of every step amplitude (0.1..1)")
    p.add_argument("--alt", type=float, default=10.0, help="height above home to identify at, m")
    p.add_argument("--dt", type=float, default=0.02, help="control period, s (setpoints at 1/dt Hz)")
    p.add_argument("--lockstep", action="store_true", help="built-in vehicle in lockstep (deterministic, fast)")
    p.add_argument("--timeout", type=float, default=300.0, help="bound on the whole identification, s")
    p.add_argument("--start-timeout", type=float, default=120.0, help="bring-up bound, s")
    p.add_argument("--no-return", action="store_true", help="do not fly back to the start point at the end")


class Recorder:
    """Flies the sequence on a vehicle with the Vehicle API and records (t, a_cmd, v) per sample."""

    def __init__(self, vehicle, dt: float, lockstep: bool, axis: int, deadline: float, log=print):
        self.v, self.dt, self.lockstep, self.axis = vehicle, dt, lockstep, axis
        self.deadline = deadline
        self.t = 0.0
        self.log = log
        self.samples: list[tuple] = []      # (kind, seg, t, a_cmd_axis, v_axis)
        self.seg = 0
        self.x0 = vehicle.state().copy()
        self._next = time.monotonic()

    def _tick(self) -> np.ndarray:
        if time.monotonic() > self.deadline:
            raise TimeoutError("vehicle-id: --timeout reached")
        if self.lockstep:
            self.v.step(self.dt)
        else:
            self._next += self.dt
            time.sleep(max(0.0, self._next - time.monotonic()))
        self.t += self.dt
        return self.v.state()

    def _hold_others(self, x, keep: tuple[int, ...]) -> np.ndarray:
        """PD on position for the axes not under test (keeps the vehicle near its start)."""
        a = 0.6 * (self.x0[:3] - x[:3]) - 1.2 * x[3:]
        a = np.clip(a, -2.0, 2.0)
        for k in keep:
            a[k] = 0.0
        return a

    def settle(self, max_s: float = 10.0) -> None:
        self.v.hold()
        calm = 0.0
        for _ in range(int(max_s / self.dt)):
            x = self._tick()
            calm = calm + self.dt if np.linalg.norm(x[3:]) < 0.15 else 0.0
            if calm >= 0.5:
                return
        self.log(f"vehicle-id: still moving at {np.linalg.norm(x[3:]):.2f} m/s after {max_s:.0f} s of hold")

    def segment(self, kind: str, col: int, legs) -> None:
        """One experiment from rest: legs = [(a_sp along col, seconds), ...]."""
        self.settle()
        x = self.v.state()
        for amp, secs in legs:
            for _ in range(int(round(secs / self.dt))):
                a = self._hold_others(x, (col,))
                a[col] = amp
                self.v.command_accel(a)
                self.samples.append((kind, self.seg, self.t, amp, float(x[3 + col])))
                x = self._tick()
        self.seg += 1

    def go_back(self, max_s: float = 30.0) -> None:
        self.settle()
        for _ in range(int(max_s / self.dt)):
            x = self.v.state()
            self.v.command_accel(np.clip(0.5 * (self.x0[:3] - x[:3]) - 1.1 * x[3:], -1.5, 1.5))
            self._tick()
            if np.linalg.norm(x[:3] - self.x0[:3]) < 0.5 and np.linalg.norm(x[3:]) < 0.2:
                break
        self.v.hold()

    def arrays(self, kind: str):
        rows = [r for r in self.samples if r[0] == kind]
        seg, t, a, v = (np.array([r[i] for r in rows], float) for i in (1, 2, 3, 4))
        return t, a, v, seg


def fly_sequence(rec: Recorder, scale: float = 1.0) -> None:
    h = rec.axis
    s = scale
    for sign in (1, -1):
        rec.segment("h", h, [(sign * 1.0 * s, 3.0), (0.0, 3.0)])
    for amp in (3.0, 6.0, 10.0, 20.0):
        for sign in (1, -1):
            rec.segment("h", h, [(sign * amp * s, 1.5)])
    for sign in (1, -1):
        rec.segment("speed", h, [(sign * 20.0 * s, 3.5)])
    rec.segment("z", 2, [(0.0, 3.0)])
    rec.segment("z", 2, [(0.0, 0.5), (1.0 * s, 1.2), (0.0, 1.8)])     # peak ~1.2 m/s: below the
    rec.segment("z", 2, [(0.0, 0.5), (-1.0 * s, 1.2), (0.0, 1.8)])    # usual 1.5 m/s descent limit


def fit(rec: Recorder, base: vp.VehicleProfile, name: str, source: str = "") -> tuple[vp.VehicleProfile, dict]:
    """The profile from a recorded sequence; returns (profile, report)."""
    t, a, v, seg = rec.arrays("h")
    ts, as_, vs, segs = rec.arrays("speed")
    # speed limit: a plateau under a large command in the long steps
    speed_max, observed_speed = base.speed_max_xy, False
    vmax = float(np.max(np.abs(vs))) if len(vs) else 0.0
    keep = np.ones(len(ts), bool)
    for sg in np.unique(segs):
        idx = np.flatnonzero(segs == sg)
        n_tail = max(3, int(0.8 / rec.dt))
        tail = np.abs(vs[idx[-n_tail:]])
        if len(idx) > 2 * n_tail and np.ptp(tail) < 0.05 * max(1.0, tail.max()) and tail.max() > 0.5 * vmax:
            observed_speed = True
            first = idx[np.argmax(np.abs(vs[idx]) >= 0.98 * tail.max())]
            keep[(segs == sg) & (np.arange(len(ts)) >= first)] = False
    if observed_speed:
        speed_max = vmax
    # horizontal fit on all steps (speed steps only up to the limit)
    T = np.concatenate([t, ts[keep]])
    A = np.concatenate([a, as_[keep]])
    V = np.concatenate([v, vs[keep]])
    S = np.concatenate([seg, segs[keep]])
    fh = vp.fit_axis(T, A, V, S)
    # drag also shapes the plateau: a plateau that drag explains is not a speed limit
    if observed_speed and fh.drag > 0:
        v_term = fh.gain * min(fh.accel_max, 20.0 * rec_scale(rec)) / fh.drag
        if v_term < 1.05 * vmax:
            observed_speed, speed_max = False, max(base.speed_max_xy, vmax)
    # acceleration limit: observed (a clip fitted) or at least the largest shaped acceleration seen
    shaped = vp.shape(A, rec.dt, fh.delay, fh.tau, fh.jerk, math.inf)[:, 0]
    peak = float(np.max(np.abs(shaped)))
    if fh.accel_max_observed:
        accel_max, accel_src = fh.accel_max, "fitted"
    elif base.accel_max_xy >= peak:
        accel_max, accel_src = base.accel_max_xy, f"not reached (>= {peak:.2f}): {base.name}'s"
    else:
        accel_max, accel_src = peak, f"not reached: lower bound {peak:.2f} (largest acceleration seen)"
    # vertical: dead time and lag as horizontally, jerk and linear terms fitted
    tz, az, vz, segz = rec.arrays("z")
    # (the first dead time of each segment is history only: the hold before it is still acting)
    fz = vp.fit_axis(tz, az, vz, segz, bias=True, delays=[fh.delay], taus=[fh.tau],
                     jerks=[1.0, 2.0, 3.0, 4.0, 5.0, 7.0, 10.0, 20.0, math.inf], accel_maxs=[math.inf],
                     skip_s=fh.delay + 3 * fh.tau + 0.04)
    prof = base.replace(
        name=name, description=f"identified by isac-ota vehicle-id {source}".strip(),
        gain=round(fh.gain, 4), delay=round(fh.delay, 4), tau=round(fh.tau, 4), jerk_max_xy=fh.jerk,
        accel_max_xy=accel_max, drag=round(fh.drag, 4), speed_max_xy=speed_max,
        gain_z=round(min(max(fz.gain, 0.05), 5.0), 4), drag_z=round(fz.drag, 4),
        climb_bias=round(fz.bias, 4), jerk_max_z=fz.jerk)
    report = {
        "horizontal_rms_m_s": round(fh.rms, 4), "vertical_rms_m_s": round(fz.rms, 4),
        "accel_max_xy": accel_src,
        "speed_max_xy": "fitted (plateau)" if observed_speed else f"not reached (max {vmax:.2f} m/s): {base.name}'s",
        "from_base": f"{base.name}: accel_max_z, climb_max, descent_max, kp_pos, kv, setpoint_timeout, "
                     "timeout_action, brake_accel, rtl_alt, land_speed, boot times",
        "samples": int(len(T) + len(tz)),
    }
    prof = dataclasses_replace_notes(prof, report)
    return prof, report


def rec_scale(rec) -> float:
    return getattr(rec, "scale", 1.0)


def dataclasses_replace_notes(prof, notes):
    import dataclasses

    return dataclasses.replace(prof, notes=dict(notes))


def identify(connection: str, *, sysid=None, lockstep=False, dt=0.02, axis="north", scale=1.0,
             alt=10.0, timeout=300.0, start_timeout=120.0, base=None, name="identified",
             go_back=True, progress=None, offset=(0.0, 0.0, 0.0)) -> tuple[vp.VehicleProfile, dict]:
    """Connect, bring up, fly the sequence, fit.  Returns (profile, report)."""
    from .vehicles.mavlink import PX4, MavlinkOptions, MavlinkVehicle

    if not 0.05 <= scale <= 1.0:
        raise ValueError("--scale must be in [0.05, 1]")
    if not 0.005 <= dt <= 0.2:
        raise ValueError("--dt must be in [0.005, 0.2] s")
    log = progress or (lambda s: print(s, file=sys.stderr, flush=True))
    t_end = time.monotonic() + timeout
    opt = MavlinkOptions(takeoff_alt=alt, lockstep=lockstep, stream_hz=min(100.0, 1.0 / dt),
                         control_period=dt, progress=log, position_tolerance=0.5, speed_tolerance=0.3,
                         settle_time=0.5)
    veh = MavlinkVehicle(connection, offset=offset, sysid=sysid, options=opt)
    try:
        veh.start(min(start_timeout, timeout))
        base_p = vp.load(base or ("px4" if veh.autopilot == PX4 else "arducopter"))
        log(f"vehicle-id: flying the step sequence ({'lockstep' if lockstep else 'real time'}, "
            f"scale {scale:g}, axis {axis}); base profile {base_p.name}")
        rec = Recorder(veh, dt, lockstep, AXES[axis], t_end, log=log)
        rec.scale = scale
        fly_sequence(rec, scale)
        if go_back:
            rec.go_back()
        prof, report = fit(rec, base_p, name, source=connection)
        return prof, report
    finally:
        try:
            veh.hold()
        except Exception:
            pass
        veh.close()


def run(args) -> int:
    import os

    name = args.name or os.path.splitext(os.path.basename(args.out))[0]
    try:
        prof, report = identify(args.connection, sysid=args.sysid, lockstep=args.lockstep, dt=args.dt,
                                axis=args.axis, scale=args.scale, alt=args.alt, timeout=args.timeout,
                                start_timeout=args.start_timeout, base=args.base, name=name,
                                go_back=not args.no_return)
    except ValueError as exc:
        print(f"isac-ota vehicle-id: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:   # noqa: BLE001 - a vehicle error ends the run with its message
        print(f"isac-ota vehicle-id: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    vp.save(prof, args.out)
    print(f"vehicle-id: wrote {args.out}: gain {prof.gain:.3f}, delay {prof.delay:.2f} s, tau {prof.tau:.2f} s, "
          f"jerk {prof.jerk_max_xy:.3g} m/s^3, drag {prof.drag:.3f} 1/s, accel_max {prof.accel_max_xy:.2f} m/s^2 "
          f"({report['accel_max_xy']}), speed_max {prof.speed_max_xy:.2f} m/s ({report['speed_max_xy']}), "
          f"climb bias {prof.climb_bias:.3f} m/s^2; rms {report['horizontal_rms_m_s']} / "
          f"{report['vertical_rms_m_s']} m/s", file=sys.stderr)
    return 0
