"""Built-in MAVLink vehicle: a stand-in for ArduCopter SITL (GUIDED subset) or PX4 SITL (OFFBOARD subset).

It serves MAVLink on a pymavlink connection string (``tcpin:127.0.0.1:5760``, ``udpin:127.0.0.1:14550``,
``udpout:host:port`` ...) and implements what :class:`uav_agent.vehicles.mavlink.MavlinkVehicle` uses:

* HEARTBEAT at 1 Hz: type QUADROTOR, autopilot ARDUPILOTMEGA (or PX4), custom_mode, armed flag;
  SYS_STATUS at 1 Hz with the MAV_SYS_STATUS_PREARM_CHECK bit (healthy once the simulated EKF is ready).
* COMMAND_LONG, each answered with COMMAND_ACK (target = the sender):
    - MAV_CMD_SET_MESSAGE_INTERVAL (511): LOCAL_POSITION_NED (32), HOME_POSITION (242); others FAILED.
    - MAV_CMD_REQUEST_MESSAGE (512): LOCAL_POSITION_NED, HOME_POSITION, HEARTBEAT sent once.
    - MAV_CMD_DO_SET_MODE (176) and the SET_MODE message: ArduPilot GUIDED=4, LAND=9, BRAKE=17
      accepted, other modes DENIED; PX4 OFFBOARD (main mode 6) accepted only after >= 1 s of setpoints
      at > 2 Hz, otherwise DENIED.
    - MAV_CMD_COMPONENT_ARM_DISARM (400): TEMPORARILY_REJECTED (+ STATUSTEXT "PreArm: ...") until the
      EKF-ready delay has passed; ArduPilot needs GUIDED (or another GPS mode) to arm.
    - MAV_CMD_NAV_TAKEOFF (22): ArduPilot, GUIDED, armed and landed -> climbs to param7 metres.
    - MAV_CMD_USER_1 (31010), lockstep only: advance physics by param1 seconds; param2 is a step
      sequence number (a repeated number is acknowledged but not stepped again, so retries are safe).
      LOCAL_POSITION_NED is sent after the step and BEFORE the ACK, so when the agent sees the ACK its
      state is the post-step state. UNSUPPORTED when not in lockstep.
    - anything else: MAV_RESULT_UNSUPPORTED.
* SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED: position / velocity / acceleration (type_mask
  bits 0-8; yaw bits ignored; force bit -> ignored), applied in GUIDED (airborne) / OFFBOARD (armed).
* LOCAL_POSITION_NED streamed at the requested interval (off until requested, like the agent expects to
  have to request it), plus after every lockstep step.

* REQUEST_DATA_STREAM answered as ArduPilot does (no ACK; rate 0 or start_stop 0 stops):
  MAV_DATA_STREAM_POSITION -> LOCAL_POSITION_NED + GLOBAL_POSITION_INT, EXTENDED_STATUS -> SYS_STATUS,
  ALL -> both, so a stock ground station sees the vehicle without SET_MESSAGE_INTERVAL.

Autopilot boot behaviour (each switchable in :class:`ServerOptions`; ``ServerOptions.from_profile``
with boot="autopilot" sets them as the profile's autopilot does; default off = the simple boot):
``boot_on_connect`` (the boot clock starts when a client first speaks, like SITL), ``mode_reset_at_ready``
(ArduCopter accepts GUIDED early, then resets to STABILIZE at "ArduPilot Ready", ``ready_delay``),
``guided_needs_position`` ("Mode change to GUIDED failed: requires position" until the EKF uses GPS),
``arm_in_stabilize`` (pre-arm checks pass at ``arm_delay``; STABILIZE arms without position),
``position_after_ekf`` (no LOCAL_POSITION_NED / HOME_POSITION / GLOBAL_POSITION_INT before the EKF uses
GPS at ``ekf_ready_delay``), ``disarm_delay`` (auto-disarm on the ground, "Disarming motors"),
``sys_status`` (SYS_STATUS at 1 Hz unrequested; ArduPilot SERIAL0: off), ``boot_texts`` (ArduPilot's
boot STATUSTEXTs with their severities).  PX4 (``autopilot="px4"``): OFFBOARD only after setpoints
streamed, offboard loss -> AUTO_RTL (the model's timeout_action "rtl"), AUTO LOITER / RTL / LAND modes.

MAVLink 2 signing (``ServerOptions.signing_key``, scenario ``vehicle.signing``): the vehicle signs what it
sends and, as ArduPilot does once SETUP_SIGNING gave it a key, ignores every message that is unsigned
or signed with another key (RADIO_STATUS excepted); ``signing_stats()`` counts them, the rejected
SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT apart.  Signing off: nothing changes on the wire.

Fault injection (:class:`ServerOptions`): ``no_heartbeat`` (never sends anything at all),
``ignore_commands`` (heartbeats but never an ACK), ``silence_after`` (all output stops after T s:
heartbeat loss), ``refuse_arm``, ``reject_guided`` (GUIDED / OFFBOARD DENIED).

Real-time mode runs physics on the wall clock; lockstep mode only when stepped (deterministic).
"""
from __future__ import annotations

import math
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from isac_ota.protocol import mavlink as wire
from isac_ota.protocol.mavlink import mavlink, mavutil
from .model import ModelParams, PointMass

# Canberra CMAC, the ArduPilot SITL default location (used to publish HOME_POSITION lat/lon)
REF_LAT, REF_LON, REF_ALT = -35.363261, 149.165230, 584.0
EARTH_R = 6378137.0

MAV_CMD_USER_1 = 31010
ARDU_GUIDED, ARDU_LAND, ARDU_BRAKE, ARDU_STABILIZE = 4, 9, 17, 0
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LOITER = 4, 6, 3
PX4_SUB_RTL, PX4_SUB_LAND = 5, 6
PX4_HOLD = (PX4_MAIN_AUTO << 16) | (PX4_SUB_LOITER << 24)
PX4_RTL = (PX4_MAIN_AUTO << 16) | (PX4_SUB_RTL << 24)
PX4_LAND = (PX4_MAIN_AUTO << 16) | (PX4_SUB_LAND << 24)
PX4_OFFBOARD = PX4_MAIN_OFFBOARD << 16
MSG_SYS_STATUS, MSG_GLOBAL_POSITION_INT = 1, 33
_LPN = mavlink.MAVLink_local_position_ned_message
_LPN_ID, _LPN_EXTRA, _LPN_PACK = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _LPN.crc_extra, _LPN.unpacker.pack
_SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_RAW_LINKS = (mavutil.mavtcpin, mavutil.mavudp)    # links pump() reads itself (recv semantics known)
_RECV_MAX = 65536                                  # bytes asked of one recv


@dataclass
class ServerOptions:
    autopilot: str = "ardupilot"           # "ardupilot" (ArduCopter GUIDED) or "px4" (OFFBOARD)
    ekf_ready_delay: float = 1.0           # wall seconds after start before arming is accepted
    refuse_arm: bool = False               # fault: arming always refused (MAV_RESULT_FAILED)
    reject_guided: bool = False            # fault: GUIDED / OFFBOARD refused (MAV_RESULT_DENIED)
    no_heartbeat: bool = False             # fault: never send anything (vehicle that never answers)
    ignore_commands: bool = False          # fault: heartbeats, but commands are never acknowledged
    silence_after: float | None = None     # fault: all output stops after T wall seconds
    heartbeat_hz: float = 1.0
    model: ModelParams = field(default_factory=ModelParams)
    verbose: bool = False
    # autopilot boot behaviour (all off: the simple boot)
    boot_on_connect: bool = False          # boot clock starts when a client first speaks (SITL)
    mode_reset_at_ready: bool = False      # ArduCopter: mode -> STABILIZE at "ArduPilot Ready"
    ready_delay: float = 2.35              # boot clock s of "ArduPilot Ready"
    guided_needs_position: bool = False    # GUIDED / BRAKE FAILED ("requires position") before the EKF
    arm_in_stabilize: bool = False         # pre-arm passes at arm_delay; STABILIZE arms without position
    arm_delay: float = 22.0                # boot clock s at which the pre-arm checks pass
    position_after_ekf: bool = False       # no position messages before the EKF uses GPS
    disarm_delay: float = 0.0              # armed on the ground this long -> disarm (0: never)
    sys_status: bool = True                # SYS_STATUS at 1 Hz without being asked
    boot_texts: bool = False               # ArduPilot's boot STATUSTEXTs
    signing_key: bytes | None = None       # MAVLink 2 signing: unsigned / wrongly signed input ignored

    @classmethod
    def from_profile(cls, profile, boot: str = "simple", ekf_delay: float | None = None,
                     **kw) -> "ServerOptions":
        """Options of a built-in vehicle of ``profile`` (isac_ota.vehicle_profile.VehicleProfile).

        boot "simple": arming refused for ekf_delay s, position from boot, SYS_STATUS (the boot
        before profiles).  boot "autopilot": the profile's autopilot boot; the profile's boot times
        scale so that the EKF is ready at ekf_delay s (None: the profile's real time)."""
        if boot not in ("simple", "autopilot"):
            raise ValueError(f"boot must be 'simple' or 'autopilot', not {boot!r}")
        opt = dict(autopilot=profile.autopilot, model=ModelParams.from_profile(profile))
        t_ekf = profile.boot_position_s if ekf_delay is None else float(ekf_delay)
        opt["ekf_ready_delay"] = t_ekf
        if boot == "autopilot":
            scale = t_ekf / profile.boot_position_s if profile.boot_position_s > 0 else 0.0
            ap = profile.autopilot == "ardupilot"
            opt.update(boot_on_connect=True, position_after_ekf=True,
                       disarm_delay=profile.disarm_delay_s, sys_status=profile.sys_status)
            if ap:
                opt.update(mode_reset_at_ready=True, ready_delay=profile.boot_ready_s * scale,
                           guided_needs_position=True, arm_in_stabilize=True,
                           arm_delay=profile.boot_arm_s * scale, boot_texts=True)
        opt.update(kw)
        return cls(**opt)


def _signature_first(mav):
    """``MAVLink.check_signature`` that checks the signature before it touches the stream's timestamp.
    pymavlink's (2.4.50) records the timestamp of a frame first: one forged frame with the agent's
    link id and a timestamp ahead made every later frame of the agent "old" (refused; measured:
    the next lockstep step got no ACK). ArduPilot's C library checks the signature first, as here."""
    import hashlib

    def check(msgbuf, src_system: int, src_component: int) -> bool:
        sg = mav.signing
        h = hashlib.new("sha256")
        h.update(sg.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        tlow, thigh = mav.mav_sign_unpacker.unpack(bytes(msgbuf[-12:-6]))
        ts = tlow + (thigh << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = sg.stream_timestamps.get(stream)
        if last is not None and ts <= last:
            return False                        # a replay, or older than what the stream sent
        if last is None and ts + 6000 * 1000 < sg.timestamp:
            return False                        # a new stream more than a minute behind
        sg.stream_timestamps[stream] = ts
        sg.timestamp = max(sg.timestamp, ts)
        return True

    return check


def enu_home_to_latlon(home_enu) -> tuple[float, float, float]:
    """Swarm-frame home (east, north, up metres from the reference) -> lat, lon, alt (flat earth)."""
    e, n, u = (float(x) for x in home_enu)
    lat = REF_LAT + math.degrees(n / EARTH_R)
    lon = REF_LON + math.degrees(e / (EARTH_R * math.cos(math.radians(REF_LAT))))
    return lat, lon, REF_ALT + u


class VehicleServer:
    """One simulated vehicle serving MAVLink.

    listen   pymavlink connection string the vehicle serves on (port 0 = pick a free one, see .url).
    sysid    MAVLink system id (SYSID_THISMAV / MAV_SYS_ID); component id is 1 (autopilot).
    home     swarm-frame (ENU) position of the vehicle's home / local origin; published as HOME_POSITION
             lat/lon around the SITL default location. LOCAL_POSITION_NED is relative to home.
    lockstep physics advances only on MAV_CMD_USER_1 steps.
    """

    def __init__(self, listen: str = "tcpin:127.0.0.1:5760", sysid: int = 1, home=(0.0, 0.0, 0.0),
                 lockstep: bool = False, options: ServerOptions | None = None):
        self.listen = listen
        self.sysid = int(sysid)
        self.compid = 1
        self.home = np.asarray(home, dtype=float)
        self.lockstep = bool(lockstep)
        self.opt = options or ServerOptions()
        if self.opt.autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', not {self.opt.autopilot!r}")
        self.px4 = self.opt.autopilot == "px4"
        params = self.opt.model
        if self.px4 and params.guid_timeout == ModelParams().guid_timeout:
            params = ModelParams(**{**params.__dict__, "guid_timeout": 1.0, "timeout_position": True})
        self.model = PointMass(params=params)
        self.custom_mode = PX4_HOLD if self.px4 else ARDU_STABILIZE
        self.conn = mavutil.mavlink_connection(listen, source_system=self.sysid,
                                               source_component=self.compid)
        self.rejected: dict[int, int] = {}          # signing: msg id -> messages ignored (unsigned / bad sig)
        if self.opt.signing_key is not None:
            if len(self.opt.signing_key) != 32:
                raise ValueError("signing_key must be 32 bytes")
            self.conn.setup_signing(self.opt.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=self._accept_unsigned)
            self.conn.mav.check_signature = _signature_first(self.conn.mav)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._intervals: dict[int, float] = {}      # msg id -> interval [s]
        self._next_send: dict[int, float] = {}
        self._setpoint_times: deque = deque()       # wall times of recent setpoints (PX4 offboard check)
        self._last_step_seq: float | None = None
        self.steps = 0
        self._peer_seen = False
        self._boot_t0: float | None = None if self.opt.boot_on_connect else self._t0
        self._ready_done = False
        self._ekf_announced = False
        self._ground_armed_since: float | None = None
        self._requested: set[int] = set()           # streams asked for (SYS_STATUS via data streams)
        self.texts: list[tuple[int, str]] = []      # (severity, text) sent
        self.received: list = []                    # every message received (for tests/debugging)
        self.acks: list[tuple[int, int]] = []       # (command, result) sent

    # ---- lifecycle ----------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        c = self.conn
        sock = getattr(c, "listen", None) or getattr(c, "port", None)
        return sock.getsockname()[:2]

    @property
    def url(self) -> str:
        """The connection string an agent uses to reach this vehicle."""
        host, port = self.address
        if self.listen.startswith("tcpin:"):
            return f"tcp:{host}:{port}"
        if self.listen.startswith("udpin:") or self.listen.startswith("udp:"):
            return f"udpout:{host}:{port}"
        raise ValueError(f"no agent url for {self.listen}")

    def prepare(self) -> None:
        """Start the clocks (what start() does before its thread; a FleetLoop serves it instead)."""
        self._t0 = time.monotonic()
        self._next_hb = 0.0
        if not self.opt.boot_on_connect:
            self._boot_t0 = self._t0

    def start(self) -> "VehicleServer":
        self.prepare()
        self._thread = threading.Thread(target=self.serve_forever, name=f"vehicle-{self.sysid}",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except Exception:
            pass

    def go_silent(self) -> None:
        """Fault injection at run time: stop all output from now on (heartbeat loss)."""
        self.opt.silence_after = self._elapsed()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def _log(self, text: str) -> None:
        if self.opt.verbose:
            print(f"[vehicle {self.sysid}] {text}", file=sys.stderr, flush=True)

    # ---- helpers ------------------------------------------------------------------------------
    def _elapsed(self) -> float:
        return time.monotonic() - self._t0

    def _silent(self) -> bool:
        o = self.opt
        return o.no_heartbeat or (o.silence_after is not None and self._elapsed() > o.silence_after)

    def boot_elapsed(self) -> float:
        """Seconds on the boot clock (0 until a client spoke, with boot_on_connect)."""
        return 0.0 if self._boot_t0 is None else time.monotonic() - self._boot_t0

    def _ekf_ready(self) -> bool:
        if self.opt.boot_on_connect:
            return self._boot_t0 is not None and self.boot_elapsed() >= self.opt.ekf_ready_delay
        return self._elapsed() >= self.opt.ekf_ready_delay

    def _prearm_ready(self) -> bool:
        if self.opt.arm_in_stabilize:
            return self._boot_t0 is not None and self.boot_elapsed() >= self.opt.arm_delay
        return self._ekf_ready()

    def _has_position(self) -> bool:
        return not self.opt.position_after_ekf or self._ekf_ready()

    def _send(self, msg) -> None:
        if self._silent():
            return
        try:
            self.conn.mav.send(msg)
        except Exception as e:          # client went away: keep serving
            self._log(f"send failed: {e}")

    def _ack(self, m, command: int, result: int) -> None:
        self.acks.append((command, result))
        self._send(mavlink.MAVLink_command_ack_message(
            command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _statustext(self, text: str, severity=mavlink.MAV_SEVERITY_WARNING) -> None:
        self.texts.append((int(severity), text))
        del self.texts[:-200]
        self._send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _time_boot_ms(self) -> int:
        t = self.model.t if self.lockstep else self._elapsed()
        return int(t * 1000) & 0xFFFFFFFF

    @property
    def mode_is_control(self) -> bool:
        return self.custom_mode == (PX4_OFFBOARD if self.px4 else ARDU_GUIDED)

    # ---- outgoing -----------------------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        m = self.model
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if m.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode_is_control:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if m.armed else mavlink.MAV_STATE_STANDBY
        ap = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, ap, base,
                                                     self.custom_mode, status, 3))

    def _send_sys_status(self) -> None:
        bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        health = bit if (self._prearm_ready() and not self.opt.refuse_arm) else 0
        self._send(mavlink.MAVLink_sys_status_message(bit, bit, health, 0, 12600, -1, -1,
                                                      0, 0, 0, 0, 0, 0))

    def _send_local_position(self) -> None:
        if not self._has_position():           # ArduPilot: no local position before the EKF origin
            return
        m = self.model
        t = self._time_boot_ms()
        p, v = m.p.tolist(), m.v.tolist()
        if self._silent():
            return
        try:                                    # the bulk of the output: packed here, same bytes
            if wire.send_v2(self.conn.mav, _LPN_ID, _LPN_EXTRA, _LPN_PACK(t, *p, *v)):
                return
        except Exception as e:                  # client went away: keep serving (as _send)
            self._log(f"send failed: {e}")
            return
        self._send(_LPN(t, *p, *v))

    def _send_global_position(self) -> None:
        if not self._has_position():
            return
        m = self.model
        lat, lon, alt = enu_home_to_latlon(self.home + np.array([m.p[1], m.p[0], -m.p[2]]))
        cms = [int(round(float(x) * 100)) for x in m.v]
        self._send(mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms(), int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
            int(round(-float(m.p[2]) * 1000)), *cms, 65535))

    def _send_home(self) -> None:
        if not self._has_position():           # home is set with the EKF origin
            return
        lat, lon, alt = enu_home_to_latlon(self.home)
        self._send(mavlink.MAVLink_home_position_message(
            int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0))

    _SENDERS = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "_send_local_position",
                mavlink.MAVLINK_MSG_ID_HOME_POSITION: "_send_home",
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: "_send_heartbeat",
                MSG_SYS_STATUS: "_send_sys_status",
                MSG_GLOBAL_POSITION_INT: "_send_global_position"}
    # ArduPilot's data streams (GCS_MAVLink: STREAM_POSITION, STREAM_EXTENDED_STATUS) we can fill
    _DATA_STREAMS = {mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                                        MSG_GLOBAL_POSITION_INT),
                     mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (MSG_SYS_STATUS,)}

    # ---- signing ------------------------------------------------------------------------------
    _SETPOINT_IDS = (mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                     mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT)

    def _accept_unsigned(self, _mav, msg_id: int) -> bool:
        """pymavlink asks for every message without a valid signature: only RADIO_STATUS passes
        (as in ArduPilot); the rest is counted and dropped (pymavlink then yields BAD_DATA)."""
        if msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS:
            return True
        self.rejected[msg_id] = self.rejected.get(msg_id, 0) + 1
        if msg_id in self._SETPOINT_IDS and self.rejected[msg_id] in (1, 10, 100, 1000):
            print(f"vehicle {self.sysid}: ignored {self.rejected[msg_id]} unsigned or wrongly signed "
                  f"{mavlink.mavlink_map[msg_id].msgname}", file=sys.stderr, flush=True)
        return False

    def signing_stats(self) -> dict | None:
        """None with signing off; else the messages ignored (unsigned or wrongly signed), the
        setpoints among them, and pymavlink's good / bad signature counts."""
        if self.opt.signing_key is None:
            return None
        sg = self.conn.mav.signing
        return {"rejected": int(sum(self.rejected.values())),
                "rejected_setpoints": int(sum(self.rejected.get(i, 0) for i in self._SETPOINT_IDS)),
                "bad_signature": int(sg.badsig_count), "good_signature": int(sg.goodsig_count),
                "rejected_by_id": {str(k): v for k, v in sorted(self.rejected.items())}}

    # ---- incoming -----------------------------------------------------------------------------
    def _for_me(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        return ts in (0, self.sysid)

    def handle(self, m) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        if not self._peer_seen:             # a new client: greet it at once instead of within 1 s
            self._peer_seen = True
            if self._boot_t0 is None:       # SITL starts simulating when its client connects
                self._boot_t0 = time.monotonic()
                if self.opt.boot_texts:
                    for text in ("ArduCopter V4.7.0-dev (built-in vehicle)", "Frame: QUAD/X",
                                 "EKF3 IMU0 initialised", "EKF3 IMU1 initialised"):
                        self._statustext(text, mavlink.MAV_SEVERITY_INFO)
            self._send_heartbeat()
        self.received.append(m)
        if len(self.received) > 10000:
            del self.received[:5000]
        if t == "COMMAND_LONG" and self._for_me(m):
            if self.opt.ignore_commands:
                return
            self._command(m)
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and self._for_me(m):
            self._setpoint(m)
        elif t == "REQUEST_DATA_STREAM" and self._for_me(m):
            self._data_stream(m)
        elif t == "SET_MODE" and self._for_me(m):
            if self.opt.ignore_commands:
                return
            res = self._set_mode(int(m.base_mode), float(m.custom_mode), 0.0)
            self._ack(m, mavlink.MAV_CMD_DO_SET_MODE, res)
            self._send_heartbeat()

    def _data_stream(self, m) -> None:
        """ArduPilot: set the stream's rate (Hz); start_stop 0 or rate 0 stops it; no ACK."""
        sid = int(m.req_stream_id)
        ids = (sorted({i for v in self._DATA_STREAMS.values() for i in v})
               if sid == mavlink.MAV_DATA_STREAM_ALL else self._DATA_STREAMS.get(sid, ()))
        hz = float(m.req_message_rate) if int(m.start_stop) else 0.0
        for mid in ids:
            if hz <= 0:
                self._intervals.pop(mid, None)
            else:
                self._intervals[mid] = 1.0 / hz
                self._next_send[mid] = 0.0

    def _command(self, m) -> None:
        c = int(m.command)
        R = mavlink
        if c == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(m.param1), float(m.param2)
            if mid not in self._SENDERS:
                return self._ack(m, c, R.MAV_RESULT_FAILED)
            if us < 0:
                self._intervals.pop(mid, None)
            else:
                self._intervals[mid] = (us if us > 0 else 250000.0) / 1e6
                self._next_send[mid] = 0.0
            return self._ack(m, c, R.MAV_RESULT_ACCEPTED)
        if c == R.MAV_CMD_REQUEST_MESSAGE:
            name = self._SENDERS.get(int(m.param1))
            if name is None:
                return self._ack(m, c, R.MAV_RESULT_FAILED)
            self._ack(m, c, R.MAV_RESULT_ACCEPTED)
            return getattr(self, name)()
        if c == R.MAV_CMD_DO_SET_MODE:
            self._ack(m, c, self._set_mode(int(m.param1), m.param2, m.param3))
            return self._send_heartbeat()       # report the new mode at once (ArduPilot waits <= 1 s)
        if c == R.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(m, c, self._arm(m.param1 > 0.5, int(m.param2) == 21196))
            return self._send_heartbeat()
        if c == R.MAV_CMD_NAV_TAKEOFF:
            return self._ack(m, c, self._takeoff(float(m.param7)))
        if c == MAV_CMD_USER_1:
            if not self.lockstep:
                return self._ack(m, c, R.MAV_RESULT_UNSUPPORTED)
            dt, seq = float(m.param1), float(m.param2)
            if not (0.0 < dt <= 10.0):
                return self._ack(m, c, R.MAV_RESULT_DENIED)
            if seq == 0 or seq != self._last_step_seq:
                self.model.step(dt)
                self.steps += 1
                self._last_step_seq = seq
            self._send_local_position()
            return self._ack(m, c, R.MAV_RESULT_ACCEPTED)
        return self._ack(m, c, R.MAV_RESULT_UNSUPPORTED)

    def _set_mode(self, base_mode: int, p2: float, p3: float) -> int:
        R = mavlink
        if not base_mode & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_DENIED
        m = self.model
        if self.px4:
            main, sub = int(p2), int(p3)
            if main != PX4_MAIN_OFFBOARD:
                if main == PX4_MAIN_AUTO:
                    self.custom_mode = (main << 16) | (sub << 24)
                    if sub == PX4_SUB_RTL and m.armed:
                        m.rtl()
                    elif sub == PX4_SUB_LAND and m.armed:
                        m.land()
                    else:
                        m.set_target(vel=np.zeros(3))
                    return R.MAV_RESULT_ACCEPTED
                return R.MAV_RESULT_DENIED
            if self.opt.reject_guided:
                self._statustext("Switching to Offboard is currently not available")
                return R.MAV_RESULT_DENIED
            now = time.monotonic()
            recent = [t for t in self._setpoint_times if now - t <= 1.0]
            if len(recent) < 3 or now - recent[0] < 0.5:
                self._statustext("Switching to Offboard is currently not available")
                return R.MAV_RESULT_DENIED
            self.custom_mode = PX4_OFFBOARD
            return R.MAV_RESULT_ACCEPTED
        mode = int(p2)
        names = {ARDU_GUIDED: "GUIDED", ARDU_BRAKE: "BRAKE"}
        if (mode in names and self.opt.guided_needs_position and not self._ekf_ready()
                and (not self.opt.mode_reset_at_ready or self._ready_done)):
            self._statustext(f"Mode change to {names[mode]} failed: requires position")
            return R.MAV_RESULT_FAILED
        if mode == ARDU_STABILIZE and self.opt.arm_in_stabilize:
            self.custom_mode = mode
            m.clear_target()
            return R.MAV_RESULT_ACCEPTED
        if mode == ARDU_GUIDED:
            if self.opt.reject_guided:
                self._statustext("Flight mode change failed")
                return R.MAV_RESULT_DENIED
            if self.custom_mode != ARDU_GUIDED:
                self.custom_mode = mode
                if m.armed and not m.on_ground:
                    m.set_target(pos=m.p.copy())    # GUIDED entry: hold position
            return R.MAV_RESULT_ACCEPTED
        if mode in (ARDU_LAND, ARDU_BRAKE):
            self.custom_mode = mode
            m.set_target(vel=np.array([0.0, 0.0, 0.5 if mode == ARDU_LAND else 0.0]))
            return R.MAV_RESULT_ACCEPTED
        self._statustext("Flight mode change failed")
        return R.MAV_RESULT_DENIED

    def _arm(self, arm: bool, force: bool) -> int:
        R = mavlink
        m = self.model
        if not arm:
            if not m.on_ground and not force:
                return R.MAV_RESULT_FAILED
            if m.armed and self.opt.boot_texts:
                self._statustext("Disarming motors", mavlink.MAV_SEVERITY_INFO)
            m.armed = False
            m.clear_target()
            return R.MAV_RESULT_ACCEPTED
        if m.armed:
            return R.MAV_RESULT_ACCEPTED
        if self.opt.refuse_arm:
            self._statustext("PreArm: fault injected (refuse_arm)")
            return R.MAV_RESULT_FAILED
        if self.opt.arm_in_stabilize and not self.px4:
            # ArduCopter: pre-arm checks (MAV_RESULT_FAILED + CRITICAL texts) until they pass; then
            # STABILIZE arms without a position, GUIDED / BRAKE need one
            if not self._prearm_ready():
                self._statustext("PreArm: AHRS: waiting for home", mavlink.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_FAILED
            if self.custom_mode not in (ARDU_STABILIZE, ARDU_GUIDED, ARDU_BRAKE):
                self._statustext("Arm: Mode not armable", mavlink.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_FAILED
            if self.custom_mode != ARDU_STABILIZE and not self._ekf_ready():
                self._statustext("Arm: Mode requires position", mavlink.MAV_SEVERITY_CRITICAL)
                return R.MAV_RESULT_FAILED
            m.armed = True
            m.clear_target()
            self._ground_armed_since = time.monotonic()
            self._statustext("Arming motors", mavlink.MAV_SEVERITY_INFO)
            return R.MAV_RESULT_ACCEPTED
        if not self._ekf_ready():
            left = self.opt.ekf_ready_delay - self._elapsed()
            self._statustext(f"PreArm: EKF3 waiting for GPS ({left:.0f}s)")
            return R.MAV_RESULT_TEMPORARILY_REJECTED
        if not self.px4 and self.custom_mode not in (ARDU_GUIDED, ARDU_BRAKE):
            self._statustext("Arm: Mode not armable")
            return R.MAV_RESULT_FAILED
        m.armed = True
        m.clear_target()
        self._ground_armed_since = time.monotonic()
        if self.px4 and self.custom_mode == PX4_OFFBOARD and self._last_setpoint is not None:
            self._apply_setpoint(self._last_setpoint)
        self._statustext("Arming motors", mavlink.MAV_SEVERITY_INFO)
        return R.MAV_RESULT_ACCEPTED

    def _takeoff(self, alt: float) -> int:
        R = mavlink
        m = self.model
        if self.px4:
            return R.MAV_RESULT_UNSUPPORTED
        if self.custom_mode != ARDU_GUIDED or not m.armed or not m.on_ground or alt <= 0:
            return R.MAV_RESULT_FAILED
        m.takeoff(alt)
        return R.MAV_RESULT_ACCEPTED

    _last_setpoint = None

    def _setpoint(self, msg) -> None:
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            self._log(f"ignoring setpoint in frame {msg.coordinate_frame}")
            return
        mask = int(msg.type_mask)
        if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
            return
        pos = None if mask & 0b111 else np.array([msg.x, msg.y, msg.z])
        vel = None if mask & 0b111000 else np.array([msg.vx, msg.vy, msg.vz])
        acc = None if mask & 0b111000000 else np.array([msg.afx, msg.afy, msg.afz])
        if pos is None and vel is None and acc is None:
            return
        now = time.monotonic()
        st = self._setpoint_times                   # the last 2 s (times only grow: drop from the left)
        while st and now - st[0] > 2.0:
            st.popleft()
        st.append(now)
        self._last_setpoint = (pos, vel, acc)
        self._apply_setpoint(self._last_setpoint)

    def _apply_setpoint(self, sp) -> None:
        m = self.model
        if not (m.armed and self.mode_is_control):
            return
        if not self.px4 and m.on_ground:          # ArduCopter: needs NAV_TAKEOFF first
            return
        m.set_target(*sp)

    # ---- main loop ----------------------------------------------------------------------------
    def pump(self) -> None:
        """Read what the link has (one recv at a time, until it is empty) and handle every message
        completed, in order (the fleet loop's reader).  Same messages as ``conn.recv_match`` one at a time (isac_ota.protocol.mavlink.parse:
        pymavlink's robust parsing without its per-message header / body reads); the setpoint stream is
        not posted to the connection's message bookkeeping (conn.messages, packet-loss counts), which
        the vehicle never reads.  Links of other kinds: recv_match."""
        c = self.conn
        if not isinstance(c, _RAW_LINKS):
            msg = c.recv_match(blocking=False)
            while msg is not None:
                with self._lock:
                    self.handle(msg)
                msg = c.recv_match(blocking=False)
            return
        stream = isinstance(c, mavutil.mavtcpin)
        while True:                         # until the socket is empty (a short TCP read), as recv_match did
            data = c.recv(_RECV_MAX)
            if not data:
                return
            if c.first_byte:
                c.auto_mavlink_version(data)
            for msg in wire.parse(c.mav, data):
                if msg._header.msgId != _SETPOINT_ID:
                    c.post_message(msg)
                with self._lock:
                    self.handle(msg)
            if stream and len(data) < _RECV_MAX:
                # a TCP read shorter than asked took all the socket had: no second recv to hear EAGAIN
                # (one syscall and one exception in pymavlink per readable socket, half of the fleet's
                # recvs); bytes that come meanwhile keep the socket readable for the next select
                return

    def _check_tcp_eof(self) -> None:
        """pymavlink's tcpin never notices a client that hung up: detect it so a new one can connect."""
        c = self.conn
        port = getattr(c, "port", None)
        if not isinstance(c, mavutil.mavtcpin) or port is None:
            return
        try:
            data = port.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if data == b"":
            self._log("client disconnected")
            port.close()
            c.port = None
            c.fd = c.listen.fileno()
            c.mav.buf = bytearray()          # drop a partial frame of the old client
            c.mav.buf_index = 0
            self._peer_seen = False

    def _periodic(self, now: float) -> None:
        el = now - self._t0
        self._boot_events(now)
        if el >= self._next_hb:
            self._next_hb = el + 1.0 / self.opt.heartbeat_hz
            self._send_heartbeat()
            if self.opt.sys_status and MSG_SYS_STATUS not in self._intervals:
                self._send_sys_status()
        for mid, iv in list(self._intervals.items()):
            due = self._next_send.get(mid, 0.0)
            if el >= due:
                # the next slot of a grid of period iv on the monotonic clock: a late wake-up does not
                # lower the average rate (due = el + iv lost 8-15 % of a 50 Hz stream on a loaded host;
                # PX4's streams also keep a fixed rate), a long gap skips the missed slots (no burst), and
                # every vehicle of a fleet host streams on one phase, so one wake-up serves them all
                # (each on its own phase cost the 50-vehicle host 6.2 instead of 3.8 CPU ms a period)
                self._next_send[mid] = (math.floor(now / iv) + 1) * iv - self._t0
                getattr(self, self._SENDERS[mid])()
        # ArduCopter LAND: disarm once on the ground
        m = self.model
        if (not self.px4 and self.custom_mode == ARDU_LAND and m.armed and m.on_ground
                and m.target is not None):
            m.armed = False
            m.clear_target()

    def _boot_events(self, now: float) -> None:
        o, m = self.opt, self.model
        if self._boot_t0 is not None:
            b = now - self._boot_t0
            if o.mode_reset_at_ready and not self._ready_done and b >= o.ready_delay:
                self._ready_done = True
                if not self.px4:
                    self.custom_mode = ARDU_STABILIZE      # the initial mode is applied at ready
                self._statustext("ArduPilot Ready", mavlink.MAV_SEVERITY_INFO)
                self._send_heartbeat()
            if o.position_after_ekf and not self._ekf_announced and self._ekf_ready():
                self._ekf_announced = True
                if o.boot_texts:
                    for text in ("EKF3 IMU1 origin set", "EKF3 IMU0 origin set", "EKF3 IMU1 is using GPS",
                                 "EKF3 IMU0 is using GPS"):     # the last text the refusal showed
                        self._statustext(text, mavlink.MAV_SEVERITY_INFO)
        # auto-disarm: armed, on the ground and not taking off for disarm_delay (DISARM_DELAY)
        if o.disarm_delay > 0 and m.armed:
            if not m.on_ground or self._lifting():
                self._ground_armed_since = None
            elif self._ground_armed_since is None:
                self._ground_armed_since = now
            elif now - self._ground_armed_since >= o.disarm_delay:
                m.armed = False
                m.clear_target()
                self._ground_armed_since = None
                self._statustext("Disarming motors", mavlink.MAV_SEVERITY_INFO)
                self._send_heartbeat()
        # PX4: offboard loss -> the model flies RTL: report the mode
        if self.px4 and m.failsafe == "rtl" and self.custom_mode == PX4_OFFBOARD:
            self.custom_mode = PX4_RTL
            self._statustext("Failsafe activated: no offboard signal, RTL", mavlink.MAV_SEVERITY_CRITICAL)
            self._send_heartbeat()

    def _lifting(self) -> bool:
        tgt = self.model.target
        if tgt is None:
            return False
        return bool((tgt.pos is not None and tgt.pos[2] < self.model.p[2] - 0.05)
                    or (tgt.vel is not None and tgt.vel[2] < 0)
                    or (tgt.acc is not None and tgt.acc[2] < 0))

    def _wait_s(self, now: float) -> float:
        """How long the loop may wait for a message: until the next periodic send is due (heartbeat,
        streamed messages), at most 50 ms.  A fixed 10 ms poll woke 50 vehicle threads 5000 times a
        second in a fleet, most of it for nothing; the model integrates fixed substeps whatever
        the wake-up rate, and a message still wakes the loop at once."""
        el = now - self._t0
        due = min([self._next_hb, *self._next_send.values()]) if self._next_send else self._next_hb
        return min(0.05, max(0.0005, due - el))

    def serve_forever(self) -> None:
        self._next_hb = 0.0
        last = time.monotonic()
        next_eof_check = 0.0
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=self._wait_s(time.monotonic()))
                if msg is not None and not self.lockstep:
                    # the vehicle flies on the old command up to the moment the new one arrives
                    with self._lock:
                        t = time.monotonic()
                        self.model.step(min(t - last, 0.2))
                        last = t
                while msg is not None:
                    with self._lock:
                        self.handle(msg)
                    msg = self.conn.recv_match(blocking=False)
            except (OSError, ValueError) as e:
                if self._stop.is_set():
                    break
                self._log(f"recv error: {e}")
                time.sleep(0.01)
            now = time.monotonic()
            with self._lock:
                if not self.lockstep:
                    self.model.step(min(now - last, 0.2))
                last = now
                self._periodic(now)
            if now >= next_eof_check:
                next_eof_check = now + 0.1
                self._check_tcp_eof()
