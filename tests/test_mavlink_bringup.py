"""Bring-up and recovery against the boot behaviour measured on real ArduCopter 4.7 SITL (issue 12),
reproduced on the built-in vehicle by a test subclass (times scaled down ~20x):

* GUIDED is accepted right after boot, then "ArduPilot Ready" resets the mode to STABILIZE;
* arming is accepted in STABILIZE without a position;
* LOCAL_POSITION_NED only once the EKF uses GPS; before that GUIDED is refused "requires position";
* DISARM_DELAY: armed on the ground without a takeoff, it disarms ("Disarming motors", INFO).

The agent of before issue 12 set GUIDED at once, armed in STABILIZE, waited for a position, was
auto-disarmed and had NAV_TAKEOFF refused; these tests fail on it."""
import time

import numpy as np
import pytest

from uav_agent.vehicles import VehicleError
from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle
from isac_ota.protocol.mavlink import mavlink
from isac_ota.vehicle_sim.model import ModelParams
from isac_ota.vehicle_sim.server import ARDU_GUIDED, ARDU_STABILIZE, ServerOptions, VehicleServer

pytestmark = pytest.mark.timeout(60)


class ArduBoot(VehicleServer):
    def __init__(self, listen="tcpin:127.0.0.1:0", *, ready_at=0.5, pos_at=2.0, arm_at=1.0,
                 disarm_delay=1.0, disarm_once_at_arm=False, **kw):
        super().__init__(listen, options=ServerOptions(ekf_ready_delay=arm_at,
                                                       model=ModelParams(vel_max_up=4.0, accel_max_z=8.0)), **kw)
        self.ready_at, self.pos_at, self.disarm_delay = ready_at, pos_at, disarm_delay
        self.disarm_once_at_arm = disarm_once_at_arm
        self._ready_done = False
        self._armed_at = None
        self.arm_modes = []          # custom_mode at each accepted arming
        self.mode_log = []           # (elapsed, mode, result)

    def _send_local_position(self):
        if self._elapsed() >= self.pos_at:
            super()._send_local_position()

    def _set_mode(self, base_mode, p2, p3):
        R = mavlink
        if int(p2) == ARDU_GUIDED and self.ready_at <= self._elapsed() < self.pos_at:
            self._statustext("Mode change to GUIDED failed: requires position")
            res = R.MAV_RESULT_FAILED
        else:
            res = super()._set_mode(base_mode, p2, p3)
        self.mode_log.append((self._elapsed(), int(p2), res))
        return res

    def _arm(self, arm, force):
        m = self.model
        if not arm or m.armed:
            return super()._arm(arm, force)
        if not self._ekf_ready():
            self._statustext("PreArm: EKF3 waiting for GPS")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        m.armed = True             # any mode, no position needed (STABILIZE arms)
        m.clear_target()
        self._armed_at = self._elapsed()
        self.arm_modes.append(self.custom_mode)
        self._statustext("Arming motors", mavlink.MAV_SEVERITY_INFO)
        if self.disarm_once_at_arm:
            self.disarm_once_at_arm = False
            self._armed_at = -1e9   # disarms at the next periodic check
        return mavlink.MAV_RESULT_ACCEPTED

    def _periodic(self, now):
        super()._periodic(now)
        el = now - self._t0
        if not self._ready_done and el >= self.ready_at:
            self._ready_done = True
            self.custom_mode = ARDU_STABILIZE
            self._statustext("ArduPilot Ready", mavlink.MAV_SEVERITY_INFO)
        m = self.model
        if (m.armed and m.on_ground and m.target is None and self._armed_at is not None
                and el - self._armed_at >= self.disarm_delay):
            m.armed = False
            self._statustext("Disarming motors", mavlink.MAV_SEVERITY_INFO)


def agent(srv, log, **opt):
    return mavlink_client(srv, sysid=1, log=log, **{"settle_time": 0.3, **opt})


from mavlink_helpers import mavlink_client  # noqa: E402
from waiting import wait_for  # noqa: E402


def test_arducopter_boot_position_first_then_guided_then_arm(cleanup):
    log = []
    srv = ArduBoot().start()
    v = agent(srv, log)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert srv.model.armed and srv.custom_mode == ARDU_GUIDED
    assert srv.arm_modes == [ARDU_GUIDED], "armed once, in GUIDED (not STABILIZE)"
    accepted = [t for t, mode, r in srv.mode_log if mode == ARDU_GUIDED and r == 0]
    assert accepted and accepted[0] >= srv.pos_at, "GUIDED only once there is a position"
    assert any("ArduPilot Ready" in s for s in log)          # informational texts about modes shown
    assert any("[INFO] Arming motors" in s for s in log)
    assert np.linalg.norm(v.state()[3:]) < 0.2 and abs(v.state()[2] - 2.0) < 0.3


def test_mode_reset_after_guided_is_caught_before_arming(cleanup):
    """Position early, GUIDED set, then "ArduPilot Ready" resets to STABILIZE before arming is possible:
    the mode check before arming runs the sequence again instead of arming in STABILIZE."""
    log = []
    srv = ArduBoot(ready_at=1.0, pos_at=0.2, arm_at=1.5).start()
    v = agent(srv, log, arm_retry_period=0.2)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert srv.arm_modes == [ARDU_GUIDED] and srv.custom_mode == ARDU_GUIDED and srv.model.armed
    assert sum(1 for _, mode, r in srv.mode_log if mode == ARDU_GUIDED and r == 0) == 2
    assert any("before arming" in s and "start sequence again" in s for s in log), log


def test_auto_disarm_before_takeoff_is_recovered(cleanup):
    """DISARM_DELAY fires between arming and NAV_TAKEOFF: "Disarming motors" is shown, the refused
    takeoff is explained by the next HEARTBEAT, and the sequence re-arms and takes off."""
    log = []
    srv = ArduBoot(ready_at=0.1, pos_at=0.3, arm_at=0.4, disarm_once_at_arm=True).start()
    v = agent(srv, log)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert srv.model.armed and not srv.model.on_ground
    assert len(srv.arm_modes) == 2
    assert any("Disarming motors" in s for s in log)
    assert any("disarmed" in s and "start sequence again" in s for s in log), log


def test_requires_position_refusal_is_shown_and_bounded(cleanup):
    """A vehicle that never gets a position: the agent never tries GUIDED or arming, and says why."""
    log = []
    srv = ArduBoot(pos_at=1e9).start()
    v = agent(srv, log)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(VehicleError) as ei:
        v.start(timeout=3.0)
    assert time.monotonic() - t0 < 6
    assert "LOCAL_POSITION_NED" in str(ei.value)
    assert srv.arm_modes == [] and all(mode != ARDU_GUIDED for _, mode, _ in srv.mode_log)


def test_restart_rejoins_first_try_within_ekf_ready_plus_margin(cleanup):
    """Issue 12: after an ArduCopter restart the rejoin took ~68 s and five attempts. The agent now
    waits for the position, then GUIDED, arm, takeoff, fly back: one recover() call, within the
    EKF wait plus a few seconds (scaled: target EKF-ready + 10 s)."""
    log = []
    srv = ArduBoot(ready_at=0.1, pos_at=0.3, arm_at=0.4).start()
    v = agent(srv, log, heartbeat_timeout=1.0)
    cleanup.append(v)
    v.start(timeout=30)
    host, port = srv.address
    srv.close()
    srv2 = ArduBoot(f"tcpin:{host}:{port}", ready_at=0.5, pos_at=2.0, arm_at=1.0).start()
    cleanup.append(srv2)
    t0 = time.monotonic()
    v.recover(timeout=30)
    took = time.monotonic() - t0
    assert srv2.model.armed and srv2.custom_mode == ARDU_GUIDED and srv2.arm_modes == [ARDU_GUIDED]
    assert took < srv2.pos_at + 8.0, took
    assert any("rejoined" in s for s in log)


# ---------------------------------------------------------------- the built-in profiles' own autopilot boot
@pytest.mark.parametrize("name", ["arducopter", "px4"])
def test_profile_autopilot_boot(name, cleanup):
    """The built-in vehicle with vehicle.boot = autopilot (the vehicle engineer's switches), EKF at 2 s."""
    from isac_ota.vehicle_profile import load
    from isac_ota.vehicle_sim.server import PX4_OFFBOARD

    log = []
    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions.from_profile(
        load(name), boot="autopilot", ekf_delay=2.0)).start()
    v = agent(srv, log, settle_time=0.5, position_tolerance=0.3, speed_tolerance=0.2)
    cleanup += [srv, v]
    t0 = time.monotonic()
    v.start(timeout=40)
    took = time.monotonic() - t0
    assert srv.model.armed and srv.custom_mode == (PX4_OFFBOARD if name == "px4" else ARDU_GUIDED)
    assert took < 2.0 + 15.0, took
    assert v.healthy()


# ---------------------------------------------------------------- hand back
@pytest.mark.parametrize("autopilot,how,mode", [("ardupilot", "hold", 17), ("ardupilot", "land", 9),
                                                ("px4", "hold", (4 << 16) | (3 << 24)),
                                                ("px4", "land", (4 << 16) | (6 << 24))])
def test_hand_back_hold_or_land(autopilot, how, mode, cleanup):
    log = []
    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(
        autopilot=autopilot, ekf_ready_delay=0.2, model=ModelParams(vel_max_up=4.0, accel_max_z=8.0))).start()
    v = agent(srv, log)
    cleanup += [srv, v]
    v.start(timeout=30)
    for _ in range(10):
        v.command_accel([1.0, 0.0, 0.0])
        time.sleep(0.05)
    what = v.hand_back(how)
    assert srv.custom_mode == mode, (what, srv.custom_mode)
    assert v._setpoint is None                     # the agent no longer streams setpoints
    assert any("handed back" in s for s in log)
    if how == "hold":
        assert wait_for(lambda: np.linalg.norm(srv.model.v[:2]) < 0.1, 5.0)
        z = srv.model.p[2]
        time.sleep(1.5)                            # the link is still open but silent: it keeps holding
        assert abs(srv.model.p[2] - z) < 0.2
    v.close()


def test_hand_back_when_brake_refused_holds_position_in_guided(cleanup):
    log = []

    class NoBrake(VehicleServer):
        def _set_mode(self, base_mode, p2, p3):
            if int(p2) == 17:
                return mavlink.MAV_RESULT_DENIED
            return super()._set_mode(base_mode, p2, p3)

    srv = NoBrake("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(
        ekf_ready_delay=0.2, model=ModelParams(vel_max_up=4.0, accel_max_z=8.0))).start()
    v = agent(srv, log)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert v.hand_back("hold") == "GUIDED hold"
    assert srv.custom_mode == ARDU_GUIDED and srv.model.target.pos is not None


def test_hand_back_of_a_disarmed_vehicle_does_nothing(cleanup):
    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(ekf_ready_delay=0.2)).start()
    v = agent(srv, [])
    cleanup += [srv, v]
    v._connect(time.monotonic() + 5)
    assert v.hand_back() == "not armed" and not srv.model.armed


# ---------------------------------------------------------------- limits from the autopilot's parameters
class WithParams(VehicleServer):
    PARAMS = {"ardupilot": {"ANGLE_MAX": 3000.0, "WPNAV_ACCEL": 250.0, "WPNAV_SPEED": 1000.0,
                            "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL_Z": 100.0},
              "px4": {"MPC_TILTMAX_AIR": 45.0, "MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0,
                      "MPC_Z_VEL_MAX_DN": 1.5, "MPC_ACC_UP_MAX": 4.0, "MPC_ACC_DOWN_MAX": 3.0}}

    def handle(self, m):
        if m.get_type() == "PARAM_REQUEST_READ":
            name = m.param_id.rstrip("\x00")
            table = self.PARAMS[self.opt.autopilot]
            if name in table:
                self._send(mavlink.MAVLink_param_value_message(
                    name.encode(), table[name], mavlink.MAV_PARAM_TYPE_REAL32, len(table), 0))
            return
        super().handle(m)


@pytest.mark.parametrize("autopilot,acc,spd", [("ardupilot", (2.5, 1.0), (10.0, 2.5, 1.5)),
                                               ("px4", (9.80665, 3.0), (12.0, 3.0, 1.5))])
def test_limits_read_from_parameters(autopilot, acc, spd, cleanup):
    log = []
    srv = WithParams("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(
        autopilot=autopilot, ekf_ready_delay=0.2, model=ModelParams(vel_max_up=4.0, accel_max_z=8.0))).start()
    v = agent(srv, log, read_limits=True)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert v.accel_limit == pytest.approx(acc) and v.speed_limit == pytest.approx(spd)
    v.command_accel([30.0, 0.0, 0.0])
    assert v.clipped == 1 and v._setpoint[3] == pytest.approx([0.0, acc[0], 0.0])


def test_limits_unanswered_parameters_are_reported(cleanup):
    log = []
    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(ekf_ready_delay=0.2)).start()
    v = agent(srv, log)
    cleanup += [srv, v]
    v._connect(time.monotonic() + 5)
    assert v.read_limits(timeout=0.5) is False and v.accel_limit is None
    assert any("no PARAM_VALUE" in s for s in log)


# ---------------------------------------------------------------- lockstep clock with an external autopilot
def test_lockstep_with_external_autopilot_is_refused_or_paced(cleanup):
    from isac_ota.config import ConfigError, Scenario

    with pytest.raises(ConfigError, match="--clock realtime"):
        Scenario().with_overrides({"vehicle.backend": "mavlink"})
    sc = Scenario().with_overrides({"vehicle.backend": "mavlink", "vehicle.external_lockstep": "pace"})
    from uav_agent.vehicles.fleet import mavlink_options
    assert mavlink_options(sc, 0, lockstep=False).pace
    Scenario().with_overrides({"vehicle.backend": "mavlink", "emulation.clock": "realtime"})
    # pacing: 20 steps of 50 ms take >= 0.95 s of wall time
    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1, options=ServerOptions(ekf_ready_delay=0.2)).start()
    v = MavlinkVehicle(srv.url, options=MavlinkOptions(pace=True, progress=lambda s: None))
    cleanup += [srv, v]
    t0 = time.monotonic()
    for _ in range(21):
        v.step(0.05)
    assert 0.95 <= time.monotonic() - t0 < 2.0
