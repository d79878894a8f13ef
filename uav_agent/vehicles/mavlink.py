"""MAVLink vehicle backend: fly an ArduCopter (GUIDED) or PX4 (OFFBOARD) autopilot with acceleration setpoints.

    v = MavlinkVehicle("tcp:127.0.0.1:5760", offset=(0, 0, 0), sysid=1,
                       options=MavlinkOptions(takeoff_alt=10))
    v.start(timeout=120)            # heartbeat, stream request, mode, arm, takeoff, fly to start point
    x = v.state()                   # swarm frame (x east, y north, z up)
    v.command_accel([0.0, 1.0, 0])  # +1 m/s^2 north -> SET_POSITION_TARGET_LOCAL_NED afx=1, type_mask 3135

Connection strings are pymavlink's (``tcp:host:port``, ``udpin:0.0.0.0:14540`` / ``udp:...`` to listen,
``udpout:host:port`` to send first) plus ``serial:/dev/ttyUSB0:57600`` (or ``/dev/ttyUSB0,57600``).

No thread of its own: the process's MAVLink hub (mavhub.py: one thread, one selector over every
vehicle's socket) reads the link, decodes only HEARTBEAT, LOCAL_POSITION_NED, COMMAND_ACK,
STATUSTEXT, SYS_STATUS and PARAM_VALUE (filtered on the raw header) and dispatches them here, and runs
this vehicle's keep-alive (``_keep``: GCS heartbeat at 1 Hz; re-sends the current setpoint when nothing
was sent for ``keepalive`` seconds, so ArduCopter's GUID_TIMEOUT / PX4's offboard loss never fires while
the agent is alive; but an acceleration / velocity setpoint that the agent has not renewed for
``stale_after`` seconds is replaced by a zero-velocity hold, so a stalled agent never keeps
accelerating a vehicle).

Bring-up (``start`` / ``recover``), the same for ArduPilot and PX4 (docs/sitl.md): position first
(LOCAL_POSITION_NED flows only once the EKF has a position), then the mode (GUIDED / OFFBOARD,
confirmed from HEARTBEAT, retried while refused for ``mode_retry_s``), the mode checked again before
every arming attempt and before takeoff (ArduCopter resets to STABILIZE at "ArduPilot Ready"),
"armed" confirmed from HEARTBEAT, and the whole sequence re-run when the vehicle disarms on the
ground (ArduCopter DISARM_DELAY) or leaves the mode before it is airborne.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import frames
from isac_ota.protocol.mavlink import enum_name, mavlink, mavutil
from .base import CommandRefused, VehicleError, VehicleTimeout
from . import mavhub

# SET_POSITION_TARGET_LOCAL_NED type_mask values (bit set = field ignored;
# bits 0-2 position, 3-5 velocity, 6-8 acceleration, 9 force, 10 yaw, 11 yaw rate)
TYPE_MASK_ACCEL = 0b110000111111        # 3135: acceleration only
TYPE_MASK_VEL_ACCEL = 0b110000000111    # 3079: velocity + acceleration feed-forward
TYPE_MASK_VEL = 0b110111000111          # 3527: velocity only (hold/brake: v = 0)
TYPE_MASK_POS = 0b110111111000          # 3576: position only (takeoff/start point/rejoin)

SP_STRUCT = mavlink.MAVLink_set_position_target_local_ned_message.unpacker     # wire order
SP_CRC_EXTRA = mavlink.MAVLink_set_position_target_local_ned_message.crc_extra
MAV_CMD_USER_1 = 31010                  # lockstep step of the built-in vehicle (param1 = dt)
ARDU_GUIDED, ARDU_LAND, ARDU_BRAKE = 4, 9, 17
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_LOITER, PX4_SUB_LAND = 3, 6         # AUTO sub modes: LOITER is QGroundControl's "Hold"
G = 9.80665

ARDUPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
PX4 = mavlink.MAV_AUTOPILOT_PX4


class _Restart(VehicleError):
    """The vehicle left the state the start sequence had reached (disarmed, mode changed): run it again."""


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@dataclass
class MavlinkOptions:
    compid: int | None = None               # target component (None: the heartbeat's, normally 1)
    source_system: int = 255                # our MAVLink system id (GCS-like)
    source_component: int = 190             # MAV_COMP_ID_MISSIONPLANNER
    start_point: tuple | None = None        # swarm-frame start point; None: above home at takeoff_alt
    takeoff_alt: float = 10.0               # m above home (used when start_point is None)
    heartbeat_timeout: float = 3.0          # healthy() is False after this long without HEARTBEAT
    command_timeout: float = 1.0            # per attempt, waiting for COMMAND_ACK
    command_retries: int = 3                # extra attempts on no answer
    arm_timeout: float | None = None        # how long arming may be refused (None: rest of start timeout)
    arm_retry_period: float = 1.0
    stream_hz: float = 20.0                 # LOCAL_POSITION_NED rate requested
    keepalive: float | None = None          # re-send period of the current setpoint (None: 0.5 s AP, 0.1 s PX4)
    stale_after: float = 0.5                # s without a fresh command_accel -> zero-velocity hold (real time)
    setpoint_mode: str = "accel"            # "accel" (type_mask 3135) or "velaccel" (3079)
    control_period: float = 0.1             # s, nominal command period (first velaccel interval, pacing)
    velaccel_window: float = 1.0            # m/s, velaccel: |v_ref - v_measured| bound (anti-windup)
    accel_limit: tuple | None = None        # (xy, z) m/s^2 achievable: commands are clipped and counted
    speed_limit: tuple | None = None        # (xy, up, down) m/s: no acceleration pushes beyond them
    read_limits: bool = False               # read the limits from the autopilot's parameters at start
    mode_retry_s: float = 4.0               # a refused mode change is retried this long
    pace: bool = False                      # step() paces to the wall clock (external vehicle, lockstep clock)
    on_exit: str = "hold"                   # hand_back(): "hold" (AP BRAKE, PX4 HOLD) or "land"
    lockstep: bool = False                  # vehicle advances only on step() (built-in vehicle)
    lockstep_dt: float = 0.05               # step used while waiting during start()/recover()
    position_tolerance: float = 0.25        # m, arrival at the start point
    speed_tolerance: float = 0.15           # m/s, arrival at the start point
    settle_time: float = 1.0                # s (vehicle time) within both tolerances before start() returns
    progress: Callable[[str], None] | None = None   # progress sink (default: stderr)
    signing_key: bytes | None = None        # MAVLink 2 signing: everything sent is signed with it


def _f3(x) -> tuple | None:
    """A setpoint vector as a tuple of 3 floats (None: not set).  The command path works on plain floats:
    on 3-vectors each numpy call costs 1-4 us, ~35 us a command with 50 commands a period (issue 14)."""
    if x is None or type(x) is tuple:
        return x
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())


class MavlinkVehicle:
    """A swarm vehicle behind a MAVLink link (implements uav_agent.vehicles.base.Vehicle).

    conn    pymavlink connection string (see module doc).
    offset  swarm-frame (ENU) position of the vehicle's LOCAL_NED origin (its home):
            swarm = offset + enu(local).
    sysid   target system id (None: the first autopilot heartbeat seen on the link).
    """

    def __init__(self, conn: str, offset=(0.0, 0.0, 0.0), sysid: int | None = None,
                 options: MavlinkOptions | None = None):
        self.conn_str = conn
        self.offset = np.asarray(offset, dtype=float).reshape(3)
        self.opt = options or MavlinkOptions()
        if self.opt.setpoint_mode not in ("accel", "velaccel"):
            raise ValueError("setpoint_mode must be 'accel' or 'velaccel'")
        if self.opt.on_exit not in ("hold", "land"):
            raise ValueError("on_exit must be 'hold' or 'land'")
        self._want_sysid = sysid
        self.sysid: int | None = sysid
        self.compid: int | None = self.opt.compid
        self.autopilot: int | None = None
        self._progress = self.opt.progress or _stderr
        self._link = None
        self._link_down = False
        self._send_lock = threading.RLock()
        self._cv = threading.Condition()
        self._closed = False
        self._started = False
        self._t0 = time.monotonic()
        # vehicle state seen by the reader
        self._last_hb = -1e9
        self._last_rx = -1e9                    # any message from the vehicle (bring-up liveness)
        self._armed = False
        self._custom_mode = -1
        self._pos_ned: np.ndarray | None = None
        self._vel_ned: np.ndarray | None = None
        self._pos_rx = 0
        self._pos_time_ms = 0
        self._last_flying_pos: np.ndarray | None = None
        self._acks: list[tuple[int, int, float]] = []
        self._last_text = ""
        self._texts_shown: dict[str, float] = {}
        self._prearm_ok: bool | None = None
        self._params: dict[str, float] = {}
        # setpoint
        self._setpoint: tuple | None = None     # (type_mask, pos, vel, acc) NED
        self._last_sp_send = -1e9
        self._last_cmd = -1e9                   # monotonic time of the last command_accel / hold
        self._v_ref: tuple | None = None        # NED, floats
        self._a_prev: tuple | None = None       # the acceleration commanded since _t_ref (velaccel)
        self._t_ref: float | None = None
        self._vclock = 0.0                      # lockstep: vehicle time advanced by step() [s]
        self._pace_next: float | None = None
        self._step_seq = 0
        self._holding = False
        self.accel_limit = None if self.opt.accel_limit is None else tuple(float(x) for x in self.opt.accel_limit)
        self.speed_limit = None if self.opt.speed_limit is None else tuple(float(x) for x in self.opt.speed_limit)
        self.stats = {"commands": 0, "clipped": 0, "clipped_accel": 0, "clipped_speed": 0,
                      "stale_holds": 0, "velaccel_anchored": 0, "holds_kept": 0,
                      "setpoints_kept": 0}
        self._next_hb = 0.0                     # monotonic time of the next GCS heartbeat
        self._hub = mavhub.hub()                # the process's one MAVLink thread and selector

    # ================================================================ public API (Vehicle)
    def start(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        self._connect(deadline)
        self._bring_up(deadline, self._start_point_local())

    def state(self) -> np.ndarray:
        with self._cv:
            if self._pos_ned is None:
                raise VehicleError(f"no LOCAL_POSITION_NED received yet from {self._who()}")
            return frames.local_ned_to_swarm_state(self._pos_ned, self._vel_ned, self.offset)

    def command_accel(self, a) -> None:
        e, n, u = np.asarray(a, dtype=float).reshape(3).tolist()
        a_ned = self._clip((n, e, -u))         # ENU -> NED (frames.enu_to_ned)
        self.stats["commands"] += 1
        if self._holding:
            self._progress(f"{self._who()}: control resumed")
            self._holding = False
        self._last_cmd = time.monotonic()
        if self.opt.setpoint_mode == "velaccel":
            self._set_setpoint(TYPE_MASK_VEL_ACCEL, vel=self._velocity_reference(a_ned), acc=a_ned)
        else:
            self._set_setpoint(TYPE_MASK_ACCEL, acc=a_ned)

    def _clock(self) -> float:
        """The vehicle's time: lockstep, the sum of the steps taken; otherwise the wall clock."""
        return self._vclock if self.opt.lockstep else time.monotonic()

    def _velocity_reference(self, a_ned: tuple) -> tuple:
        """velaccel: v_ref integrates the commanded accelerations over the time that actually elapsed
        between commands, anchored within ``velaccel_window`` of the measured velocity (anti-windup: a
        vehicle that cannot follow, saturated or speed-limited, is never asked for a velocity that runs
        away from its own) and within the speed limit.  NED, plain floats."""
        now = self._clock()
        with self._cv:
            mx, my, mz = self._vel_ned.tolist() if self._vel_ned is not None else (0.0, 0.0, 0.0)
        if self._v_ref is None or self._t_ref is None:
            vx, vy, vz = mx, my, mz
        else:
            el = min(max(now - self._t_ref, 0.0), 5.0 * self.opt.control_period + 0.5)
            (px, py, pz), (ax, ay, az) = self._v_ref, self._a_prev
            vx, vy, vz = px + ax * el, py + ay * el, pz + az * el
            dx, dy, dz = vx - mx, vy - my, vz - mz
            w = self.opt.velaccel_window
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            if n > w:
                vx, vy, vz = mx + dx * (w / n), my + dy * (w / n), mz + dz * (w / n)
                self.stats["velaccel_anchored"] += 1
        if self.speed_limit is not None:
            sxy, up, down = self.speed_limit
            h = math.hypot(vx, vy)
            if h > sxy:
                vx, vy = vx * (sxy / h), vy * (sxy / h)
            vz = min(max(vz, -up), down)              # NED: negative = up
        v_ref = (vx, vy, vz)
        self._v_ref, self._a_prev, self._t_ref = v_ref, a_ned, now
        return v_ref

    @property
    def clipped(self) -> int:
        """Commands clipped so far (acceleration or speed limit)."""
        return self.stats["clipped"]

    def _clip(self, a_ned: tuple) -> tuple:
        """The acceleration the vehicle can achieve (NED, 3 floats): |a_xy| <= accel_limit[0],
        |a_z| <= accel_limit[1], and no component that would push beyond the speed limit; each clip is
        counted."""
        x, y, z = a_ned
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"non-finite acceleration command {list(a_ned)}")
        changed = False
        if self.accel_limit is not None:
            axy, az = self.accel_limit
            h = math.hypot(x, y)
            if h > axy * (1 + 1e-9) or abs(z) > az * (1 + 1e-9):
                if h > axy:
                    x, y = x * (axy / h), y * (axy / h)
                z = min(max(z, -az), az)
                self.stats["clipped_accel"] += 1
                changed = True
        v = self._vel_ned
        if self.speed_limit is not None and v is not None:
            sxy, up, down = self.speed_limit
            vx, vy, vz = v.tolist()
            clipped = False
            h = math.hypot(vx, vy)
            if h >= sxy and h > 0:
                along = (x * vx + y * vy) / h
                if along > 0:            # pushing faster along the velocity: keep only the turn / brake
                    x, y = x - along * vx / h, y - along * vy / h
                    clipped = True
            if (vz <= -up and z < 0) or (vz >= down and z > 0):
                z = 0.0
                clipped = True
            if clipped:
                self.stats["clipped_speed"] += 1
                changed = True
        if not changed:
            return a_ned
        self.stats["clipped"] += 1
        return (x, y, z)

    def hold(self) -> None:
        """Brake: zero-velocity setpoint (ArduCopter/PX4 stop and hover), re-sent by the keep-alive."""
        self._last_cmd = time.monotonic()
        if not self._holding:
            self._progress(f"{self._who()}: HOLD (zero velocity)")
        self._holding = True
        self._v_ref = self._t_ref = None
        if not self._set_setpoint(TYPE_MASK_VEL, vel=np.zeros(3)):
            # already braking (an agent behind the schedule holds every period): the keep-alive re-sends it
            self.stats["holds_kept"] += 1

    def step(self, dt: float) -> None:
        """Lockstep: re-send the current setpoint, then MAV_CMD_USER_1(dt) and wait for its ACK.
        A vehicle on its own wall clock with ``pace``: wait until dt of wall time has passed since
        the previous step (the lockstep emulation then runs no faster than the autopilot)."""
        if not self.opt.lockstep:
            if self.opt.pace:
                now = time.monotonic()
                if self._pace_next is not None and now < self._pace_next:
                    time.sleep(self._pace_next - now)
                    now = self._pace_next
                self._pace_next = now + float(dt)
            return
        self._step_seq += 1
        self._send_setpoint()
        self.command(MAV_CMD_USER_1, float(dt), float(self._step_seq))
        self._vclock += float(dt)

    def healthy(self) -> bool:
        """A message within heartbeat_timeout, link up, and (once started) armed in GUIDED/OFFBOARD.

        Any message counts, not only HEARTBEAT: a lockstep vehicle answers every step while its 1 Hz
        wall-clock heartbeat comes late on a loaded machine (N=50 runs at load 30 declared UAVs gone
        that were flying); a silent or closed link still stops everything within the bound."""
        if self._closed or self._link is None or self._link_down:
            return False
        with self._cv:
            if time.monotonic() - max(self._last_hb, self._last_rx) > self.opt.heartbeat_timeout:
                return False
            if self._started and not (self._armed and self._mode_ok()):
                return False
        return True

    def hand_back(self, how: str | None = None, timeout: float = 5.0) -> str:
        """End of run / Ctrl-C / abort: leave an airborne vehicle in a mode that needs no GCS.

        hold: ArduPilot BRAKE (falls back to a GUIDED position hold if BRAKE is refused), PX4 HOLD
        (AUTO.LOITER); land: ArduPilot LAND, PX4 AUTO.LAND.  Returns what was done (for the log)."""
        how = how or self.opt.on_exit
        if self._link is None or self._link_down or self.autopilot is None:
            return "no link"
        with self._cv:
            armed = self._armed
        if not armed:
            return "not armed"
        deadline = time.monotonic() + timeout
        px4 = self.autopilot == PX4
        if px4:
            p2, p3 = PX4_MAIN_AUTO, (PX4_SUB_LAND if how == "land" else PX4_SUB_LOITER)
            want = (p2 << 16) | (p3 << 24)
            name = "AUTO.LAND" if how == "land" else "HOLD"
        else:
            p2, p3 = (ARDU_LAND if how == "land" else ARDU_BRAKE), 0
            want = p2
            name = "LAND" if how == "land" else "BRAKE"
        self._started = False
        try:
            self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, p3,
                         retries=1)
            while self._custom_mode != want and time.monotonic() < deadline and not self._link_down:
                with self._cv:
                    self._cv.wait(0.05)
            if self._custom_mode == want:
                with self._send_lock:
                    self._setpoint = None          # the autopilot flies its own mode now
                self._progress(f"{self._who()}: handed back in {name}")
                return name
            raise VehicleError(f"HEARTBEAT still shows custom_mode {self._custom_mode}")
        except VehicleError as exc:
            if how == "hold" and not px4 and self._pos_ned is not None:
                # GUIDED position target: no GUID_TIMEOUT for position, the copter holds there
                self._set_setpoint(TYPE_MASK_POS, pos=self._pos_ned.copy())
                self._progress(f"{self._who()}: {name} refused ({exc}); holding position in GUIDED")
                return "GUIDED hold"
            self._progress(f"{self._who()}: hand-back to {name} failed: {exc}")
            return "failed"

    def close(self) -> None:
        self._closed = True
        self._hub.detach(self)
        self._close_link()

    # ================================================================ extra API
    def recover(self, timeout: float, rejoin_point=None) -> None:
        """Reconnect, re-arm, take off and fly back (after a vehicle restart or a heartbeat loss).

        rejoin_point: swarm-frame point to fly to; default the last position seen while flying
        (or the start point). Control resumes with the next command_accel (holds until then).
        """
        deadline = time.monotonic() + timeout
        if rejoin_point is not None:
            target = frames.swarm_position_to_local_ned(rejoin_point, self.offset)
        elif self._last_flying_pos is not None:
            target = self._last_flying_pos.copy()
        else:
            target = self._start_point_local()
        self._progress(f"{self._who()}: recovering (reconnect, re-arm, rejoin at "
                       f"{np.round(frames.local_ned_to_swarm_position(target, self.offset), 2)})")
        self._started = False
        self._setpoint = None
        self._v_ref = self._t_ref = None
        self._close_link()
        with self._cv:
            self._last_hb = self._last_rx = -1e9
            self._pos_ned = self._vel_ned = None
        self._connect(deadline)
        self._bring_up(deadline, target)
        self._progress(f"{self._who()}: rejoined")

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def custom_mode(self) -> int:
        return self._custom_mode

    def command(self, command: int, *params: float, retries: int | None = None,
                timeout: float | None = None) -> int:
        """COMMAND_LONG checked against its COMMAND_ACK; returns MAV_RESULT_ACCEPTED.

        Retries (confirmation 1, 2, ...) when no ACK comes; IN_PROGRESS extends the wait.
        Raises CommandRefused (with the MAV_RESULT name) or VehicleTimeout.
        """
        retries = self.opt.command_retries if retries is None else retries
        timeout = self.opt.command_timeout if timeout is None else timeout
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        name = enum_name("MAV_CMD", command)
        for attempt in range(retries + 1):
            t_sent = time.monotonic()
            self._send(mavlink.MAVLink_command_long_message(
                self.sysid or 0, self.compid or 0, command, min(attempt, 255), *p))
            wait_until = t_sent + timeout
            with self._cv:
                while True:
                    ack = self._take_ack(command, t_sent)
                    if ack is not None:
                        if ack == mavlink.MAV_RESULT_IN_PROGRESS:
                            wait_until = time.monotonic() + timeout
                            continue
                        if ack == mavlink.MAV_RESULT_ACCEPTED:
                            return ack
                        rname = enum_name("MAV_RESULT", ack)
                        text = f" (last STATUSTEXT: {self._last_text!r})" if self._last_text else ""
                        raise CommandRefused(f"{name} refused by {self._who()}: {rname}{text}",
                                             command=command, result=ack, result_name=rname)
                    left = wait_until - time.monotonic()
                    if left <= 0 or self._link_down or self._closed:
                        break
                    self._cv.wait(min(left, 0.1))
            if self._link_down or self._closed:
                break
        raise VehicleTimeout(f"no COMMAND_ACK for {name} from {self._who()} after {attempt + 1} "
                             f"attempt(s) of {timeout:.1f}s" + (" (link down)" if self._link_down else ""))

    # ================================================================ connection
    def _who(self) -> str:
        return f"{self.conn_str} (sysid {self.sysid if self.sysid is not None else '?'})"

    def _open(self):
        s = self.conn_str
        kw = dict(source_system=self.opt.source_system, source_component=self.opt.source_component)
        if s.startswith("serial:"):
            dev, _, baud = s[len("serial:"):].rpartition(":")
            if not dev:
                dev, baud = baud, "57600"
            return mavutil.mavlink_connection(dev, baud=int(baud), **kw)
        if s.startswith("tcp:"):
            return mavutil.mavlink_connection(s, retries=0, **kw)
        return mavutil.mavlink_connection(s, **kw)

    def _connect(self, deadline: float) -> None:
        t_open = time.monotonic()
        last_err = None
        while True:
            try:
                link = self._open()
                break
            except (OSError, ValueError) as e:       # e.g. TCP connection refused: SITL not up yet
                last_err = e
                if isinstance(e, ValueError) or time.monotonic() + 0.2 > deadline:
                    raise VehicleTimeout(f"cannot open {self.conn_str}: {last_err}") from e
                time.sleep(0.2)
        if self.opt.signing_key is not None:
            # sign everything sent; replies are taken signed or not (pymavlink counts good / bad
            # signatures): the vehicle authenticates the agent's commands, not the other way round
            link.setup_signing(self.opt.signing_key, sign_outgoing=True,
                               allow_unsigned_callback=lambda _mav, _msgid: True)
        # pymavlink's TCP link prints and spins on EOF/reset; make it report the link as down instead
        if isinstance(link, mavutil.mavtcp):
            link.handle_eof = link.handle_disconnect = (lambda lk=link: self._on_link_lost(lk))
        with self._send_lock:
            self._link = link
            self._link_down = False
        self._hub.attach(self, link)           # read by the process's one MAVLink thread (mavhub.py)
        self._send_gcs_heartbeat()
        self._wait_heartbeat(deadline, t_open)

    def _on_link_lost(self, link) -> None:
        # only the current link can be declared lost: a late EOF from a link that recover() already
        # replaced must not take the new one down
        with self._send_lock:
            if link is not self._link:
                return
        if not self._link_down:
            self._link_down = True
            self._progress(f"{self._who()}: link lost (connection closed by peer)")
        with self._cv:
            self._cv.notify_all()

    def _close_link(self) -> None:
        with self._send_lock:
            link, self._link = self._link, None
        if link is not None:
            self._hub.detach(self, link)
            try:
                link.close()
            except Exception:
                pass

    def _wait_heartbeat(self, deadline: float, t0: float) -> None:
        with self._cv:
            while self._last_hb < t0 or self.autopilot is None:
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    who = f"sysid {self._want_sysid}" if self._want_sysid is not None else "any autopilot"
                    raise VehicleTimeout(f"no HEARTBEAT from {who} on {self.conn_str} within "
                                         f"{time.monotonic() - t0:.1f}s")
                self._cv.wait(min(left, 0.1))
        if self.autopilot not in (ARDUPILOT, PX4):
            raise VehicleError(f"{self._who()}: unsupported autopilot "
                               f"{enum_name('MAV_AUTOPILOT', self.autopilot)}")
        self._progress(f"{self._who()}: heartbeat, autopilot "
                       f"{enum_name('MAV_AUTOPILOT', self.autopilot)}")

    # ================================================================ keep-alive (run by the hub)
    def _keep(self, now: float) -> float:
        """The keep-alive duties due at ``now`` (GCS heartbeat at 1 Hz; the current setpoint re-sent when
        nothing was sent for ``keepalive`` s; a zero-velocity hold when the agent stopped commanding an
        acceleration for ``stale_after`` s); returns when the next one is due.  Run by the process's
        MAVLink hub thread (mavhub.py), never by a thread of this vehicle."""
        if self._closed:
            return now + mavhub.MAX_WAIT
        if now + mavhub.SLACK >= self._next_hb:
            self._next_hb = now + 1.0
            self._send_gcs_heartbeat()
        sp = self._setpoint
        if (sp is not None and sp[0] in (TYPE_MASK_ACCEL, TYPE_MASK_VEL_ACCEL) and not self.opt.lockstep
                and now - self._last_cmd > self.opt.stale_after):
            # the agent stopped commanding (stalled loop, lost process): never keep accelerating
            self.stats["stale_holds"] += 1
            self._progress(f"{self._who()}: no command for {now - self._last_cmd:.2f} s "
                           f"(> {self.opt.stale_after:g} s): HOLD (zero velocity)")
            self._holding = True
            self._v_ref = self._t_ref = None
            self._set_setpoint(TYPE_MASK_VEL, vel=np.zeros(3))
        ka = self._keepalive_s()
        if self._setpoint is not None and now + mavhub.SLACK - self._last_sp_send >= ka:
            self._send_setpoint()
        return self._due()

    def _keepalive_s(self) -> float:
        return self.opt.keepalive or (0.1 if self.autopilot == PX4 else 0.5)

    def _due(self) -> float:
        """When the next keep-alive duty is due (heartbeat, setpoint re-send, stale bound)."""
        due = self._next_hb
        sp = self._setpoint
        if sp is not None:
            due = min(due, self._last_sp_send + self._keepalive_s())
            if sp[0] in (TYPE_MASK_ACCEL, TYPE_MASK_VEL_ACCEL) and not self.opt.lockstep:
                due = min(due, self._last_cmd + self.opt.stale_after + 1e-3)
        return due

    def _dispatch(self, m) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        with self._cv:
            if t == "HEARTBEAT":
                if m.type == mavlink.MAV_TYPE_GCS or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                    return
                if self.sysid is None:
                    self.sysid = src
                if src != self.sysid or (self.compid is not None and comp != self.compid):
                    return
                if self.compid is None:
                    self.compid = comp
                self.autopilot = m.autopilot
                self._last_hb = time.monotonic()
                self._armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self._custom_mode = int(m.custom_mode)
                self._cv.notify_all()
                return
            if self.sysid is not None and src != self.sysid:
                return
            self._last_rx = time.monotonic()
            if t == "LOCAL_POSITION_NED":
                self._position_locked(m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz)
            elif t == "COMMAND_ACK":
                ts = getattr(m, "target_system", 0)
                if ts in (0, self.opt.source_system):
                    self._acks.append((int(m.command), int(m.result), time.monotonic()))
                    del self._acks[:-50]
                    self._cv.notify_all()
            elif t == "STATUSTEXT":
                self._last_text = m.text
                # every warning or worse, and the informational texts about arming, modes and the EKF
                # (ArduCopter's "Disarming motors" is INFO); a repeated text at most every 10 s
                if m.severity <= mavlink.MAV_SEVERITY_WARNING or m.text.startswith(
                        ("PreArm", "Arm", "Disarm", "Mode", "Flight mode", "EKF", "ArduPilot Ready",
                         "Takeoff", "Land", "Failsafe", "Offboard", "Switching")):
                    now = time.monotonic()
                    if now - self._texts_shown.get(m.text, -1e9) >= 10.0:
                        self._texts_shown[m.text] = now
                        sev = enum_name("MAV_SEVERITY", m.severity).replace("MAV_SEVERITY_", "")
                        self._progress(f"{self._who()}: [{sev}] {m.text}")
            elif t == "PARAM_VALUE":
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else str(m.param_id)
                self._params[name] = float(m.param_value)
                self._cv.notify_all()
            elif t == "SYS_STATUS":
                bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
                if m.onboard_control_sensors_present & bit:
                    self._prearm_ok = bool(m.onboard_control_sensors_health & bit)

    def _position(self, src: int, time_boot_ms: int, x: float, y: float, z: float,
                  vx: float, vy: float, vz: float) -> None:
        """LOCAL_POSITION_NED from the hub's fast path (the unsigned frame unpacked without a message
        object); the same as _dispatch of the decoded message."""
        with self._cv:
            if self.sysid is not None and src != self.sysid:
                return
            self._last_rx = time.monotonic()
            self._position_locked(time_boot_ms, x, y, z, vx, vy, vz)

    def _position_locked(self, time_boot_ms, x, y, z, vx, vy, vz) -> None:
        self._pos_ned = np.array([x, y, z], dtype=float)
        self._vel_ned = np.array([vx, vy, vz], dtype=float)
        self._pos_rx += 1
        self._pos_time_ms = int(time_boot_ms)
        if self._started and self._armed and -z > 0.5:
            self._last_flying_pos = self._pos_ned.copy()
        self._cv.notify_all()

    def _take_ack(self, command: int, since: float):
        for i, (c, r, t) in enumerate(self._acks):
            if c == command and t >= since:
                del self._acks[i]
                return r
        return None

    # ================================================================ sending
    def _send(self, msg) -> None:
        with self._send_lock:
            link = self._link
            if link is None:
                return
            try:
                link.mav.send(msg)
            except Exception:
                self._on_link_lost(link)

    def _send_gcs_heartbeat(self) -> None:
        self._send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def _set_setpoint(self, mask: int, pos=None, vel=None, acc=None) -> bool:
        """Make this the vehicle's target and send it; False when it already was (real time: not sent)."""
        with self._send_lock:
            new = (mask, _f3(pos), _f3(vel), _f3(acc))
            if not self.opt.lockstep and new == self._setpoint:
                # the target the autopilot already has (a period without control sends the same
                # feed-forward to every UAV, a late agent holds every period): the keep-alive re-sends it
                # at its rate.  Sent anyway, these were 50 TCP sends at the period's end that made the
                # next uplink late (issue 14)
                self.stats["setpoints_kept"] += 1
                return False
            self._setpoint = new
            self._send_setpoint()
        self._hub.due(self._due())             # wakes the hub only if it would sleep past it
        return True

    def _send_setpoint(self) -> None:
        with self._send_lock:
            sp = self._setpoint
            if sp is None:
                return
            mask, pos, vel, acc = sp
            z = (0.0, 0.0, 0.0)               # a setpoint's vectors are float tuples (_f3)
            pos = z if pos is None else pos
            vel = z if vel is None else vel
            acc = z if acc is None else acc
            ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
            link = self._link
            if link is None:
                return
            try:
                # the bytes pymavlink would send, packed without a message object (mavhub.send_packed)
                sent = mavhub.send_packed(link, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, SP_CRC_EXTRA,
                                          SP_STRUCT.pack(ms, *pos, *vel, *acc, 0.0, 0.0, mask,
                                                         self.sysid or 0, self.compid or 0,
                                                         mavlink.MAV_FRAME_LOCAL_NED))
            except Exception:
                self._on_link_lost(link)
                sent = True
            if not sent:
                self._send(mavlink.MAVLink_set_position_target_local_ned_message(
                    ms, self.sysid or 0, self.compid or 0, mavlink.MAV_FRAME_LOCAL_NED, mask,
                    *(float(x) for x in pos), *(float(x) for x in vel), *(float(x) for x in acc),
                    0.0, 0.0))
            self._last_sp_send = time.monotonic()

    # ================================================================ start sequences
    def _start_point_local(self) -> np.ndarray:
        if self.opt.start_point is not None:
            return frames.swarm_position_to_local_ned(self.opt.start_point, self.offset)
        return np.array([np.nan, np.nan, -abs(self.opt.takeoff_alt)])   # nan: above current xy

    def _mode_ok(self) -> bool:
        if self.autopilot == PX4:
            return (self._custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        return self._custom_mode == ARDU_GUIDED

    def _advance(self, deadline: float, what: str) -> None:
        if time.monotonic() > deadline:
            raise VehicleTimeout(f"{self._who()}: timed out {what}")
        # twice the in-flight bound, and any message counts (a lockstep vehicle answers every step while
        # its wall-clock heartbeat is late on a loaded machine): a busy vehicle must not abort a bring-up
        if self._link_down or (time.monotonic() - max(self._last_hb, self._last_rx)
                               > 2 * self.opt.heartbeat_timeout):
            raise VehicleTimeout(f"{self._who()}: lost heartbeat/link while {what}")
        if self.opt.lockstep:
            self.step(self.opt.lockstep_dt)
        else:
            time.sleep(0.05)

    def _wait_position(self, deadline: float) -> None:
        t0 = time.monotonic()
        next_report = t0 + 5.0
        while self._pos_ned is None:
            self._advance(deadline, "waiting for LOCAL_POSITION_NED (EKF position not ready yet; "
                                    "ArduCopter SITL needs ~40 s after boot)")
            if time.monotonic() > next_report:
                next_report = time.monotonic() + 5.0
                self._progress(f"{self._who()}: waiting for a position (EKF), "
                               f"{time.monotonic() - t0:.0f} s")

    # ---------------------------------------------------------------- limits from parameters
    _AP_PARAMS = ("ANGLE_MAX", "WPNAV_ACCEL", "WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN",
                  "WPNAV_ACCEL_Z")
    _PX4_PARAMS = ("MPC_TILTMAX_AIR", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
                   "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX")

    def read_limits(self, timeout: float = 2.0) -> bool:
        """Achievable acceleration / speed from the autopilot's parameters (PARAM_REQUEST_READ).

        ArduPilot: a_xy = min(g tan(ANGLE_MAX), WPNAV_ACCEL), a_z = WPNAV_ACCEL_Z, speeds WPNAV_SPEED,
        WPNAV_SPEED_UP / _DN (cm, cdeg).  PX4: a_xy = g tan(MPC_TILTMAX_AIR), a_z = min(MPC_ACC_UP_MAX,
        MPC_ACC_DOWN_MAX), speeds MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN.  False (limits unchanged)
        when the vehicle does not answer."""
        names = self._PX4_PARAMS if self.autopilot == PX4 else self._AP_PARAMS
        for nm in names:
            self._send(mavlink.MAVLink_param_request_read_message(
                self.sysid or 0, self.compid or 0, nm.encode(), -1))
        t_end = time.monotonic() + timeout
        with self._cv:
            while not all(nm in self._params for nm in names) and time.monotonic() < t_end:
                self._cv.wait(0.05)
            p = dict(self._params)
        if not any(nm in p for nm in names):
            self._progress(f"{self._who()}: no PARAM_VALUE for {', '.join(names)}: limits "
                           f"{'not known, commands not clipped' if self.accel_limit is None else 'as configured'}")
            return False
        if self.autopilot == PX4:
            axy = G * np.tan(np.radians(p.get("MPC_TILTMAX_AIR", 45.0)))
            az = min(p.get("MPC_ACC_UP_MAX", 4.0), p.get("MPC_ACC_DOWN_MAX", 3.0))
            spd = (p.get("MPC_XY_VEL_MAX", 12.0), p.get("MPC_Z_VEL_MAX_UP", 3.0), p.get("MPC_Z_VEL_MAX_DN", 1.5))
        else:
            axy = min(G * np.tan(np.radians(p.get("ANGLE_MAX", 3000.0) / 100.0)), p.get("WPNAV_ACCEL", 250.0) / 100.0)
            az = p.get("WPNAV_ACCEL_Z", 100.0) / 100.0
            spd = (p.get("WPNAV_SPEED", 1000.0) / 100.0, p.get("WPNAV_SPEED_UP", 250.0) / 100.0,
                   p.get("WPNAV_SPEED_DN", 150.0) / 100.0)
        self.accel_limit = (float(axy), float(az))
        self.speed_limit = tuple(float(x) for x in spd)
        self._progress(f"{self._who()}: limits from parameters: |a_xy| <= {axy:.2f}, |a_z| <= {az:.2f} m/s^2, "
                       f"speed {spd[0]:.1f} m/s, up {spd[1]:.1f}, down {spd[2]:.1f} m/s")
        return True

    # ---------------------------------------------------------------- bring-up
    def _bring_up(self, deadline: float, target: np.ndarray) -> None:
        hz = max(self.opt.stream_hz, 1.0)
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                     1e6 / hz)
        self._wait_position(deadline)          # position first: no mode / arming before the EKF has one
        if self.opt.read_limits:
            self.read_limits()
        for attempt in range(1, 6):
            try:
                if self.autopilot == PX4:
                    self._bring_up_px4(deadline, target)
                else:
                    self._bring_up_ardupilot(deadline, target)
                self._fly_to(deadline, target)
                break
            except _Restart as exc:
                if attempt == 5 or time.monotonic() > deadline:
                    raise VehicleError(f"{self._who()}: start sequence failed 5 times, last: {exc}") from None
                self._progress(f"{self._who()}: {exc}; start sequence again (attempt {attempt + 1})")
        self._holding = False
        self._started = True
        self._progress(f"{self._who()}: ready at {np.round(self.state()[:3], 2)} (swarm frame)")

    def _mode_label(self) -> str:
        return "OFFBOARD" if self.autopilot == PX4 else "GUIDED"

    def _check_still(self, what: str, armed: bool = True) -> None:
        """The state reached so far still holds (HEARTBEAT): mode, and armed if ``armed``."""
        if not self._mode_ok():
            raise _Restart(f"mode is custom_mode {self._custom_mode}, not {self._mode_label()}, {what}")
        if armed and not self._armed:
            raise _Restart(f"disarmed {what}")

    def _ensure_mode(self, deadline: float) -> None:
        """GUIDED / OFFBOARD, confirmed from HEARTBEAT; a refusal is retried for ``mode_retry_s``
        (ArduCopter: "requires position" right after the EKF starts)."""
        if self._mode_ok():
            return
        p2 = PX4_MAIN_OFFBOARD if self.autopilot == PX4 else ARDU_GUIDED
        label = self._mode_label()
        t0 = time.monotonic()
        t_end = min(deadline, t0 + self.opt.mode_retry_s)
        told = False
        while True:
            try:
                self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, 0.0)
            except CommandRefused as e:
                if time.monotonic() >= t_end:
                    raise CommandRefused(f"MAV_CMD_DO_SET_MODE {label} refused by {self._who()} for "
                                         f"{time.monotonic() - t0:.1f}s: {e.result_name}"
                                         + (f" (last STATUSTEXT: {self._last_text!r})" if self._last_text else ""),
                                         command=e.command, result=e.result, result_name=e.result_name) from None
                if not told:
                    told = True
                    self._progress(f"{self._who()}: {label} refused ({e.result_name}"
                                   + (f", {self._last_text!r}" if self._last_text else "") + "), retrying")
                t_retry = time.monotonic() + 0.5
                while time.monotonic() < t_retry:
                    self._advance(deadline, f"retrying {label}")
                continue
            t_conf = min(deadline, time.monotonic() + 3.0)
            while not self._mode_ok() and time.monotonic() < t_conf:
                self._advance(deadline, f"waiting for HEARTBEAT to show {label}")
            if self._mode_ok():
                self._progress(f"{self._who()}: {label}")
                return
            if time.monotonic() >= t_end:
                raise VehicleError(f"{self._who()}: {label} ACCEPTED but HEARTBEAT still shows "
                                   f"custom_mode {self._custom_mode}")

    def _already_flying(self) -> bool:
        return self._armed and self._pos_ned is not None and -self._pos_ned[2] > 0.5

    def _bring_up_ardupilot(self, deadline: float, target: np.ndarray) -> None:
        self._ensure_mode(deadline)
        if self._already_flying():
            self._progress(f"{self._who()}: already armed and airborne, skipping takeoff")
            return
        alt = -float(target[2])
        if alt < 0.5:
            raise VehicleError(f"{self._who()}: start point {alt:.2f} m above home is too low to fly")
        self._arm(deadline)
        self._check_still("before takeoff")
        try:
            self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, alt)
        except CommandRefused:
            # refused because it disarmed (DISARM_DELAY) or left GUIDED? the next HEARTBEAT says
            t_hb, t_end = self._last_hb, time.monotonic() + 2.5
            while self._last_hb == t_hb and time.monotonic() < t_end:
                self._advance(deadline, "waiting for HEARTBEAT after a refused NAV_TAKEOFF")
            self._check_still("when NAV_TAKEOFF was refused")
            raise
        self._progress(f"{self._who()}: taking off to {alt:.1f} m")
        self._wait_altitude(deadline, alt)

    def _bring_up_px4(self, deadline: float, target: np.ndarray) -> None:
        if not self._already_flying():
            if not self._mode_ok():
                climb = np.array([self._pos_ned[0], self._pos_ned[1], target[2]])
                self._set_setpoint(TYPE_MASK_POS, pos=climb)   # keeper streams it (> 2 Hz)
                t_end = time.monotonic() + 1.2
                while time.monotonic() < t_end:
                    self._advance(deadline, "streaming setpoints before OFFBOARD")
        else:
            self._set_setpoint(TYPE_MASK_POS, pos=self._pos_ned.copy())
        self._ensure_mode(deadline)
        if not self._already_flying():
            self._arm(deadline)
            self._wait_altitude(deadline, -float(target[2]))

    def _arm(self, deadline: float) -> None:
        """Arm, the mode checked before every attempt, "armed" confirmed from HEARTBEAT."""
        if self._armed:
            return
        t_end = deadline if self.opt.arm_timeout is None else min(deadline,
                                                                   time.monotonic() + self.opt.arm_timeout)
        t0 = time.monotonic()
        next_report = 0.0
        last: CommandRefused | None = None
        while True:
            self._check_still("before arming", armed=False)
            now = time.monotonic()
            if self._prearm_ok is False and now < t_end:
                msg = "waiting for pre-arm checks / EKF"
            else:
                try:
                    self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, retries=1)
                    t_conf = min(deadline, time.monotonic() + 3.0)
                    while not self._armed and time.monotonic() < t_conf:
                        self._advance(deadline, "waiting for HEARTBEAT to show armed")
                    if self._armed:
                        self._progress(f"{self._who()}: armed after {time.monotonic() - t0:.1f}s")
                        return
                    msg = "arming ACCEPTED but HEARTBEAT not armed"
                except CommandRefused as e:
                    last = e
                    msg = f"arming refused ({e.result_name})"
            now = time.monotonic()
            if now >= t_end:
                waited = now - t0
                if last is not None:
                    raise CommandRefused(f"{self._who()}: arming still refused after {waited:.1f}s: "
                                         f"{last.result_name}"
                                         + (f" ({self._last_text})" if self._last_text else ""),
                                         command=last.command, result=last.result,
                                         result_name=last.result_name)
                raise VehicleTimeout(f"{self._who()}: pre-arm checks not passed after {waited:.1f}s"
                                     + (f" ({self._last_text})" if self._last_text else ""))
            if now >= next_report:
                next_report = now + 5.0
                self._progress(f"{self._who()}: {msg}, waited {now - t0:.0f}s "
                               f"(limit {t_end - t0:.0f}s)")
            t_retry = min(t_end, now + self.opt.arm_retry_period)
            while time.monotonic() < t_retry:
                self._advance(deadline, "waiting to arm")

    def _wait_altitude(self, deadline: float, alt: float) -> None:
        next_report = time.monotonic() + 2.0
        while self._pos_ned is None or -self._pos_ned[2] < 0.9 * alt:
            self._check_still(f"while climbing to {alt:.1f} m")
            self._advance(deadline, f"climbing to {alt:.1f} m")
            if time.monotonic() > next_report and self._pos_ned is not None:
                next_report = time.monotonic() + 2.0
                self._progress(f"{self._who()}: climbing {-self._pos_ned[2]:.1f}/{alt:.1f} m")

    def _fly_to(self, deadline: float, target: np.ndarray) -> None:
        self._wait_position(deadline)
        target = np.array(target, dtype=float)
        if np.isnan(target[0]):
            target[:2] = self._pos_ned[:2]
        self._set_setpoint(TYPE_MASK_POS, pos=target)
        tol, vtol = self.opt.position_tolerance, self.opt.speed_tolerance
        settled_since = None        # vehicle time (LOCAL_POSITION_NED time_boot_ms) of settling
        while True:
            with self._cv:
                err = float(np.linalg.norm(self._pos_ned - target))
                spd = float(np.linalg.norm(self._vel_ned))
                t_vehicle = self._pos_time_ms / 1000.0
            if err < tol and spd < vtol:
                if settled_since is None or t_vehicle < settled_since:
                    settled_since = t_vehicle
                if t_vehicle - settled_since >= self.opt.settle_time:
                    return
            else:
                settled_since = None
            self._check_still("while flying to the start point")
            self._advance(deadline, f"flying to the start point (still {err:.1f} m away)")
