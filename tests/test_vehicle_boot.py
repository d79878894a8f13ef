"""The built-in vehicle's autopilot boot and mode behaviour (issue 12 bullets 1-2), with a raw
MAVLink client (not the agent: its bring-up is tested against these behaviours on the agent side).

ArduCopter (ServerOptions.from_profile(arducopter, boot="autopilot")), boot times shortened but in
the measured order: GUIDED accepted early, reset to STABILIZE at "ArduPilot Ready", arming refused
until the pre-arm checks pass then allowed in STABILIZE without position, "Mode change to GUIDED
failed: requires position" until the EKF uses GPS (only then LOCAL_POSITION_NED), NAV_TAKEOFF refused
unless armed in GUIDED, auto-disarm after DISARM_DELAY, no SYS_STATUS unless requested.  PX4: OFFBOARD
needs streamed setpoints, offboard loss -> RTL."""
import threading
import time

import numpy as np
import pytest

from isac_ota import vehicle_profile as vp
from isac_ota.protocol.mavlink import mavlink, mavutil
from isac_ota.vehicle_sim.server import (ARDU_GUIDED, ARDU_STABILIZE, PX4_OFFBOARD, PX4_RTL, ServerOptions,
                                         VehicleServer)

pytestmark = pytest.mark.timeout(60)
R = mavlink
INFO, WARNING, CRITICAL = R.MAV_SEVERITY_INFO, R.MAV_SEVERITY_WARNING, R.MAV_SEVERITY_CRITICAL


class Client:
    """A minimal GCS: collects every message, sends COMMAND_LONG and waits for its ACK."""

    def __init__(self, url):
        self.link = mavutil.mavlink_connection(url, source_system=255, source_component=190, retries=0) \
            if url.startswith("tcp:") else mavutil.mavlink_connection(url, source_system=255,
                                                                      source_component=190)
        self.msgs: list = []
        self._stop = False
        self._lock = threading.Lock()
        self.t0 = time.monotonic()
        self.link.mav.heartbeat_send(R.MAV_TYPE_GCS, R.MAV_AUTOPILOT_INVALID, 0, 0, R.MAV_STATE_ACTIVE)
        self._th = threading.Thread(target=self._read, daemon=True)
        self._th.start()

    def _read(self):
        while not self._stop:
            try:
                m = self.link.recv_match(blocking=True, timeout=0.05)
            except Exception:
                return
            if m is not None and m.get_type() != "BAD_DATA":
                with self._lock:
                    self.msgs.append((time.monotonic(), m))

    def of(self, kind, since=0.0):
        with self._lock:
            return [m for t, m in self.msgs if m.get_type() == kind and t >= since]

    def texts(self):
        return [(m.severity, m.text) for m in self.of("STATUSTEXT")]

    def command(self, cmd, *p, timeout=2.0):
        p = list(p) + [0.0] * (7 - len(p))
        t = time.monotonic()
        self.link.mav.command_long_send(1, 1, cmd, 0, *p)
        while time.monotonic() < t + timeout:
            acks = [m for m in self.of("COMMAND_ACK", t) if m.command == cmd]
            if acks:
                return acks[0].result
            time.sleep(0.01)
        raise TimeoutError(f"no ACK for {cmd}")

    def mode(self):
        hb = self.of("HEARTBEAT")
        return hb[-1].custom_mode if hb else None

    def armed(self):
        hb = self.of("HEARTBEAT")
        return bool(hb and hb[-1].base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)

    def set_mode(self, custom, sub=0):
        return self.command(R.MAV_CMD_DO_SET_MODE, R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom, sub)

    def arm(self):
        return self.command(R.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def close(self):
        self._stop = True
        self._th.join(1.0)
        self.link.close()


from functools import partial  # noqa: E402

from waiting import wait_for as _wait_for  # noqa: E402

wait_for = partial(_wait_for, period=0.02)


def ardupilot(lockstep=False, **kw):
    kw = {"ready_delay": 0.5, "arm_delay": 1.0, **kw}
    opt = ServerOptions.from_profile(vp.load("arducopter"), boot="autopilot", ekf_delay=kw.pop("ekf", 2.0), **kw)
    return VehicleServer("tcpin:127.0.0.1:0", sysid=1, lockstep=lockstep, options=opt).start()


def test_from_profile_scales_boot_times():
    o = ServerOptions.from_profile(vp.load("arducopter"), boot="autopilot", ekf_delay=4.1)
    assert o.ekf_ready_delay == 4.1 and abs(o.ready_delay - 0.235) < 1e-9 and abs(o.arm_delay - 2.2) < 1e-9
    assert o.disarm_delay == 10.0 and not o.sys_status and o.mode_reset_at_ready and o.boot_on_connect
    real = ServerOptions.from_profile(vp.load("arducopter"), boot="autopilot")
    assert (real.ready_delay, real.arm_delay, real.ekf_ready_delay) == (2.35, 22.0, 41.0)
    simple = ServerOptions.from_profile(vp.load("arducopter"), boot="simple", ekf_delay=0.5)
    assert simple.sys_status and not (simple.mode_reset_at_ready or simple.position_after_ekf
                                      or simple.arm_in_stabilize or simple.boot_on_connect)
    assert simple.disarm_delay == 0.0
    with pytest.raises(ValueError):
        ServerOptions.from_profile(vp.load("px4"), boot="fast")


def test_ardupilot_boot_sequence_reproduces_the_failed_recipe(cleanup):
    """The issue's sequence, event by event: the recipe's takeoff is refused."""
    srv = ardupilot(ekf=2.5, disarm_delay=1.0)
    cleanup.append(srv)
    time.sleep(0.7)
    assert srv.boot_elapsed() == 0.0, "the boot clock starts when the client connects"
    c = Client(srv.url)
    cleanup.append(c)
    assert c.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50000) == R.MAV_RESULT_ACCEPTED
    assert c.set_mode(ARDU_GUIDED) == R.MAV_RESULT_ACCEPTED            # early: accepted
    assert wait_for(lambda: c.mode() == ARDU_GUIDED, 1.0)
    assert wait_for(lambda: (INFO, "ArduPilot Ready") in c.texts(), 2.0)
    assert wait_for(lambda: c.mode() == ARDU_STABILIZE, 1.0), "mode reset to STABILIZE at ready"
    assert c.arm() == R.MAV_RESULT_FAILED                               # pre-arm checks not passed
    assert any(s == CRITICAL and t.startswith("PreArm") for s, t in c.texts())
    assert c.set_mode(ARDU_GUIDED) == R.MAV_RESULT_FAILED               # after ready: needs position
    assert (WARNING, "Mode change to GUIDED failed: requires position") in c.texts()
    assert wait_for(lambda: srv.boot_elapsed() > 1.05, 2.0)
    assert c.arm() == R.MAV_RESULT_ACCEPTED                             # STABILIZE, no position
    assert wait_for(c.armed, 1.5) and c.mode() == ARDU_STABILIZE
    assert not c.of("LOCAL_POSITION_NED") and not c.of("GLOBAL_POSITION_INT")
    assert c.command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == R.MAV_RESULT_FAILED
    t_arm = time.monotonic()
    assert wait_for(lambda: (INFO, "Disarming motors") in c.texts(), 2.5)   # DISARM_DELAY
    assert 0.8 < time.monotonic() - t_arm < 2.0
    assert wait_for(lambda: not c.armed(), 1.5)
    assert wait_for(lambda: (INFO, "EKF3 IMU0 is using GPS") in c.texts(), 3.0)
    assert wait_for(lambda: len(c.of("LOCAL_POSITION_NED")) > 3, 1.0)   # only now: position
    assert not c.of("SYS_STATUS"), "ArduPilot SERIAL0 sends no SYS_STATUS unless asked"
    assert c.command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == R.MAV_RESULT_FAILED  # disarmed
    # the right order: position, then GUIDED, arm, take off
    assert c.set_mode(ARDU_GUIDED) == R.MAV_RESULT_ACCEPTED
    assert c.arm() == R.MAV_RESULT_ACCEPTED
    assert c.command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3) == R.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: srv.model.altitude > 1.0, 5.0)
    time.sleep(1.2)
    assert srv.model.armed, "no auto-disarm once flying"
    sev = {t: s for s, t in srv.texts}
    assert sev["ArduPilot Ready"] == INFO and sev["Arming motors"] == INFO


def test_ardupilot_guided_before_ready_then_arm_in_guided_needs_position(cleanup):
    srv = ardupilot(ekf=1.5, ready_delay=0.6, arm_delay=0.2)
    c = Client(srv.url)
    cleanup += [srv, c]
    assert c.set_mode(ARDU_GUIDED) == R.MAV_RESULT_ACCEPTED
    time.sleep(0.3)
    assert c.arm() == R.MAV_RESULT_FAILED                               # GUIDED without position
    assert any(t == "Arm: Mode requires position" for _, t in c.texts())


def test_data_streams_as_ardupilot(cleanup):
    """REQUEST_DATA_STREAM (no ACK): POSITION -> LOCAL_POSITION_NED + GLOBAL_POSITION_INT at the
    rate; EXTENDED_STATUS -> SYS_STATUS; start_stop 0 stops."""
    srv = VehicleServer("udpin:127.0.0.1:0", sysid=1, home=(100.0, 200.0, 0.0),
                        options=ServerOptions(ekf_ready_delay=0.0, sys_status=False)).start()
    c = Client(srv.url)
    cleanup += [srv, c]
    time.sleep(0.3)
    assert not c.of("LOCAL_POSITION_NED") and not c.of("SYS_STATUS")
    t = time.monotonic()
    c.link.mav.request_data_stream_send(1, 1, R.MAV_DATA_STREAM_POSITION, 10, 1)
    c.link.mav.request_data_stream_send(1, 1, R.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1)
    time.sleep(1.05)
    n_lp, n_gp, n_ss = (len(c.of(k, t)) for k in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYS_STATUS"))
    assert 8 <= n_lp <= 13 and 8 <= n_gp <= 13 and 1 <= n_ss <= 4, (n_lp, n_gp, n_ss)
    assert not c.of("COMMAND_ACK")
    g = c.of("GLOBAL_POSITION_INT")[-1]
    from isac_ota.vehicle_sim.server import enu_home_to_latlon
    lat, lon, _ = enu_home_to_latlon((100.0, 200.0, 0.0))
    assert abs(g.lat - lat * 1e7) <= 1 and abs(g.lon - lon * 1e7) <= 1 and g.relative_alt == 0
    c.link.mav.request_data_stream_send(1, 1, R.MAV_DATA_STREAM_ALL, 0, 0)
    time.sleep(0.2)
    t = time.monotonic()
    time.sleep(0.6)
    assert not c.of("LOCAL_POSITION_NED", t) and not c.of("SYS_STATUS", t)


def test_px4_offboard_rules_and_rtl_on_loss(cleanup):
    opt = ServerOptions.from_profile(vp.load("px4"), boot="autopilot", ekf_delay=0.2)
    srv = VehicleServer("udpin:127.0.0.1:0", sysid=1, options=opt).start()
    c = Client(srv.url)
    cleanup += [srv, c]
    assert wait_for(lambda: srv._ekf_ready(), 2.0)
    assert c.set_mode(6) == R.MAV_RESULT_DENIED                     # no setpoints streamed yet
    assert any("Offboard" in t for _, t in c.texts())

    def sp(z):
        c.link.mav.set_position_target_local_ned_send(0, 1, 1, R.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                      0, 0, z, 0, 0, 0, 0, 0, 0, 0, 0)
    for _ in range(12):
        sp(-5.0)
        time.sleep(0.1)
    assert c.set_mode(6) == R.MAV_RESULT_ACCEPTED
    assert c.arm() == R.MAV_RESULT_ACCEPTED
    t_end = time.monotonic() + 6
    while time.monotonic() < t_end and srv.model.altitude < 4.5:
        sp(-5.0)
        time.sleep(0.1)
    assert srv.model.altitude > 4.5 and srv.custom_mode == PX4_OFFBOARD
    t_last = time.monotonic()                                           # setpoints stop
    assert wait_for(lambda: srv.custom_mode == PX4_RTL, 3.0)
    assert 0.8 < time.monotonic() - t_last < 2.0                       # COM_OF_LOSS_T 1 s
    assert wait_for(lambda: c.mode() == PX4_RTL, 1.5)
    assert wait_for(lambda: srv.model.altitude > 8.0, 6.0), "RTL climbs towards 30 m"
    assert any(s <= WARNING and "RTL" in t for s, t in c.texts())
    assert c.of("SYS_STATUS"), "PX4 sends SYS_STATUS"


def test_simple_boot_is_unchanged(cleanup):
    """The default options keep the boot before profiles (what the agent's tests rely on)."""
    srv = VehicleServer("tcpin:127.0.0.1:0", options=ServerOptions(ekf_ready_delay=0.3)).start()
    c = Client(srv.url)
    cleanup += [srv, c]
    assert c.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50000) == R.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: len(c.of("LOCAL_POSITION_NED")) > 2, 1.0)   # position from boot
    assert c.arm() in (R.MAV_RESULT_TEMPORARILY_REJECTED, R.MAV_RESULT_FAILED)   # EKF / not GUIDED
    assert c.set_mode(ARDU_GUIDED) == R.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: c.arm() == R.MAV_RESULT_ACCEPTED, 2.0, period=0.1)
    assert wait_for(lambda: c.of("SYS_STATUS"), 1.5)
    time.sleep(1.5)
    assert c.mode() == ARDU_GUIDED and c.armed(), "no reset, no auto-disarm"
    np.testing.assert_array_equal(srv.model.p, [0.0, 0.0, 0.0])
