"""The MAVLink backend against the built-in vehicle over real loopback MAVLink links (TCP and UDP)."""
import time

import numpy as np
import pytest

from uav_agent.vehicles import CommandRefused, VehicleError, VehicleTimeout
from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle
from isac_ota.vehicle_sim.model import ModelParams
from isac_ota.vehicle_sim.server import PX4_OFFBOARD, ServerOptions, VehicleServer

pytestmark = pytest.mark.timeout(60)

FAST_MODEL = dict(vel_max_up=4.0, accel_max_z=8.0)


def server(listen="tcpin:127.0.0.1:0", sysid=1, lockstep=False, home=(0, 0, 0), model=None, **opt):
    o = ServerOptions(ekf_ready_delay=opt.pop("ekf_ready_delay", 0.3),
                      model=ModelParams(**{**FAST_MODEL, **(model or {})}), **opt)
    return VehicleServer(listen, sysid=sysid, home=home, lockstep=lockstep, options=o).start()


from mavlink_helpers import mavlink_client as agent  # noqa: E402
from waiting import wait_for  # noqa: E402


def test_ardupilot_start_sequence_realtime(cleanup):
    """Real-time vehicle over TCP (the lockstep tests cover UDP)."""
    log = []
    srv = server("tcpin:127.0.0.1:0", sysid=4, ekf_ready_delay=0.8, home=(30, -20, 0))
    cleanup.append(srv)
    v = agent(srv, offset=(30, -20, 0), sysid=4, log=log, start_point=(30.5, -19.5, 2),
              settle_time=0.5)
    cleanup.append(v)
    t0 = time.monotonic()
    v.start(timeout=30)
    took = time.monotonic() - t0
    assert took < 20
    x = v.state()
    np.testing.assert_allclose(x[:3], [30.5, -19.5, 2], atol=0.3)
    assert np.linalg.norm(x[3:]) < 0.2
    assert v.healthy() and v.armed and v.custom_mode == 4
    assert srv.model.armed and srv.custom_mode == 4
    cmds = [c for c, _ in srv.acks]
    for c in (511, 176, 400, 22):          # SET_MESSAGE_INTERVAL, DO_SET_MODE, ARM, NAV_TAKEOFF
        assert c in cmds
    assert cmds.index(176) < cmds.index(400) < cmds.index(22)
    assert any(r == 1 for c, r in srv.acks if c == 400) or any("pre-arm" in s for s in log), \
        "EKF delay: either arming was TEMPORARILY_REJECTED first or the agent waited for pre-arm"
    assert any("armed" in s for s in log)
    # accelerations flow: +0.5 m/s^2 east for 1 s
    for _ in range(10):
        v.command_accel([0.5, 0.0, 0.0])
        time.sleep(0.1)
    assert wait_for(lambda: v.state()[3] > 0.2, 2.0)
    v.hold()
    assert wait_for(lambda: np.linalg.norm(v.state()[3:]) < 0.1, 5.0)


def test_lockstep_step_response_and_determinism(cleanup):
    """+1 m/s^2 north for 3 s over MAVLink (lockstep): ~2.7-2.8 m/s; then zero accel holds it.
    Two independent runs give bit-identical states."""
    finals = []
    for listen in ("tcpin:127.0.0.1:0", "udpin:127.0.0.1:0"):
        srv = server(listen, lockstep=True)
        v = agent(srv)
        cleanup += [srv, v]
        v.start(timeout=30)
        x0 = v.state()
        for _ in range(30):
            v.command_accel([0.0, 1.0, 0.0])   # north = swarm y
            v.step(0.1)
        x3 = v.state()
        dv = x3[4] - x0[4]
        assert 2.55 < dv < 2.9, dv
        assert abs(x3[3] - x0[3]) < 0.1 and abs(x3[5] - x0[5]) < 0.2
        for _ in range(15):
            v.command_accel([0.0, 0.0, 0.0])
            v.step(0.1)
        xa = v.state()
        for _ in range(20):
            v.command_accel([0.0, 0.0, 0.0])
            v.step(0.1)
        xb = v.state()
        assert abs(xb[4] - xa[4]) < 0.01, "zero acceleration holds the velocity"
        assert abs(xb[4] - 3.0 - x0[4]) < 0.05
        assert not srv.model.braking
        finals.append(xb)
        assert srv.steps > 60
    np.testing.assert_array_equal(finals[0], finals[1])


def test_px4_offboard_start(cleanup):
    log = []
    srv = server("udpin:127.0.0.1:0", sysid=2, autopilot="px4", ekf_ready_delay=0.5, lockstep=True)
    v = agent(srv, sysid=2, log=log, offset=(5, 5, 0))
    cleanup += [srv, v]
    v.start(timeout=30)
    assert srv.custom_mode == PX4_OFFBOARD and srv.model.armed
    assert v.healthy()
    assert abs(v.state()[2] - 2.0) < 0.35
    np.testing.assert_allclose(v.state()[:2], [5, 5], atol=0.3)
    assert any("OFFBOARD" in s for s in log)
    for _ in range(20):                            # PX4: setpoints must keep streaming (> 2 Hz)
        v.command_accel([0.0, 0.0, 0.0])
        v.step(0.1)
    assert not srv.model.braking and v.healthy()


def test_refused_arming(cleanup):
    log = []
    srv = server("tcpin:127.0.0.1:0", refuse_arm=True)
    v = agent(srv, log=log, arm_timeout=1.5, arm_retry_period=0.3)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(CommandRefused) as ei:
        v.start(timeout=20)
    assert time.monotonic() - t0 < 8
    assert ei.value.result_name == "MAV_RESULT_FAILED"
    assert "arming" in str(ei.value) and "PreArm" in str(ei.value) and srv.url in str(ei.value)
    assert not srv.model.armed


def test_ekf_wait_then_timeout_is_clear(cleanup):
    """Arming keeps being refused while the EKF is not ready: bounded by the start timeout."""
    log = []
    srv = server("udpin:127.0.0.1:0", ekf_ready_delay=60)
    v = agent(srv, log=log, arm_retry_period=0.3)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(VehicleError) as ei:
        v.start(timeout=3.0)
    assert time.monotonic() - t0 < 7
    assert "pre-arm" in str(ei.value) or "arming" in str(ei.value)
    assert any("waiting" in s or "refused" in s for s in log)


def test_rejected_mode(cleanup):
    srv = server("udpin:127.0.0.1:0", reject_guided=True)
    v = agent(srv, mode_retry_s=1.0)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(CommandRefused) as ei:
        v.start(timeout=20)
    assert time.monotonic() - t0 < 5
    assert ei.value.result_name == "MAV_RESULT_DENIED"
    assert "MAV_CMD_DO_SET_MODE" in str(ei.value)


@pytest.mark.parametrize("listen", ["tcpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
def test_vehicle_that_never_answers(listen, cleanup):
    srv = server(listen, no_heartbeat=True)
    v = agent(srv)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(VehicleTimeout) as ei:
        v.start(timeout=1.5)
    assert time.monotonic() - t0 < 3.5
    assert "HEARTBEAT" in str(ei.value) and srv.url in str(ei.value)


def test_vehicle_that_never_acks(cleanup):
    srv = server("tcpin:127.0.0.1:0", ignore_commands=True)
    v = agent(srv, command_timeout=0.3, command_retries=2)
    cleanup += [srv, v]
    t0 = time.monotonic()
    with pytest.raises(VehicleTimeout) as ei:
        v.start(timeout=20)
    assert time.monotonic() - t0 < 5
    assert "no COMMAND_ACK for MAV_CMD_SET_MESSAGE_INTERVAL" in str(ei.value)
    assert "3 attempt" in str(ei.value)


def test_nothing_listening(cleanup):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    v = MavlinkVehicle(f"tcp:127.0.0.1:{port}", options=MavlinkOptions(progress=lambda s: None))
    cleanup.append(v)
    t0 = time.monotonic()
    with pytest.raises(VehicleTimeout) as ei:
        v.start(timeout=1.0)
    assert time.monotonic() - t0 < 3
    assert f"tcp:127.0.0.1:{port}" in str(ei.value)


@pytest.mark.parametrize("listen", ["tcpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
def test_heartbeat_loss_mid_flight(listen, cleanup):
    srv = server(listen, lockstep=True)
    v = agent(srv, heartbeat_timeout=1.0)
    cleanup += [srv, v]
    v.start(timeout=20)
    v.opt.command_timeout, v.opt.command_retries = 0.2, 0   # short, after the start (a loaded machine)
    assert v.healthy()
    srv.go_silent()
    t0 = time.monotonic()
    assert wait_for(lambda: not v.healthy(), 3.0)
    # heartbeat_timeout after the last heartbeat (1 Hz, late ones on a loaded machine): <= 1 s after
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(VehicleTimeout):        # lockstep step gets no ACK: clear, bounded error
        v.step(0.1)
    v.hold()                                   # the failsafe path must not raise either


@pytest.mark.parametrize("listen", ["tcpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
def test_vehicle_restart_reconnect_rearm_rejoin(listen, cleanup):
    log = []
    srv = server(listen, sysid=3, lockstep=True)
    v = agent(srv, sysid=3, log=log, start_point=(1.0, 2.0, 2.5), heartbeat_timeout=1.0)
    cleanup.append(v)
    v.start(timeout=20)
    for _ in range(5):                          # move a little, then remember where we were
        v.command_accel([0.4, 0.0, 0.0])
        v.step(0.1)
    v.hold()
    for _ in range(30):
        v.step(0.1)
    assert np.linalg.norm(v.state()[3:]) < 0.1
    before = v.state()[:3]
    host, port = srv.address
    srv.close()                                 # the vehicle "reboots": same port, on the ground
    proto = listen.split(":")[0]
    srv2 = server(f"{proto}:{host}:{port}", sysid=3, lockstep=True)
    cleanup.append(srv2)
    assert wait_for(lambda: not v.healthy(), 5.0), "restart must be noticed (link/heartbeat/disarmed)"
    v.recover(timeout=25)
    assert v.healthy() and srv2.model.armed and srv2.custom_mode == 4
    np.testing.assert_allclose(v.state()[:3], before, atol=0.35)
    assert any("rejoined" in s for s in log)
    for _ in range(5):
        v.command_accel([0.0, 0.5, 0.0])
        v.step(0.1)
    assert v.state()[4] > 0.1                   # control flows to the new vehicle


def test_keepalive_then_stale_hold_and_guid_timeout_brake(cleanup):
    """The keep-alive renews a fresh command past GUID_TIMEOUT; a command older than stale_after is
    replaced by a zero-velocity hold (a stalled agent never keeps accelerating the vehicle)."""
    log = []
    srv = server("udpin:127.0.0.1:0", model={"guid_timeout": 0.6})
    v = agent(srv, keepalive=0.2, settle_time=0.3, stale_after=1.0, log=log)
    cleanup.append(srv)
    v.start(timeout=20)
    v.command_accel([0.3, 0.0, 0.0])           # commanded once, then the agent is idle
    time.sleep(0.8)
    assert not srv.model.braking, "keep-alive must re-send the setpoint before GUID_TIMEOUT"
    assert srv.model.target.acc is not None and abs(srv.model.target.acc[1] - 0.3) < 1e-6
    assert wait_for(lambda: srv.model.target.acc is None and srv.model.target.vel is not None, 1.5)
    assert v.stats["stale_holds"] == 1 and any("no command for" in s for s in log)
    assert wait_for(lambda: np.linalg.norm(srv.model.v) < 0.05, 5.0)
    v.close()                                  # setpoints stop -> the vehicle brakes by itself
    assert wait_for(lambda: srv.model.braking, 3.0)


def test_stalled_agent_does_not_keep_accelerating(cleanup):
    """Issue 12: one +1 m/s^2 command and 5 s of silence added 4.8 m/s. Now at most a * stale_after
    (0.5 s) plus the lag, then the vehicle is braked to a stop."""
    srv = server("tcpin:127.0.0.1:0")
    v = agent(srv, settle_time=0.3)
    cleanup += [srv, v]
    v.start(timeout=20)
    v.command_accel([0.0, 1.0, 0.0])
    peak, t_end = 0.0, time.monotonic() + 5.0
    while time.monotonic() < t_end:
        peak = max(peak, float(np.linalg.norm(srv.model.v)))
        time.sleep(0.02)
    assert peak < 0.8, peak                    # 1 m/s^2 * 0.5 s, less the 0.3 s lag
    assert np.linalg.norm(srv.model.v) < 0.05
    assert v.stats["stale_holds"] == 1
    v.command_accel([0.0, 0.5, 0.0])           # a fresh command resumes control
    assert wait_for(lambda: srv.model.target.acc is not None, 1.0)


def test_velaccel_integrates_elapsed_time_not_calls(cleanup):
    """Issue 12: velaccel added a * control_period per call (50 Hz calls, period 0.1: +1 m/s^2 for 3 s
    gave 8 m/s). v_ref now integrates over the time elapsed: ~3 m/s, and the vehicle follows."""
    srv = server("tcpin:127.0.0.1:0")
    v = agent(srv, setpoint_mode="velaccel", control_period=0.1, settle_time=0.3)
    cleanup += [srv, v]
    v.start(timeout=20)
    vy0 = v.state()[4]
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end:
        v.command_accel([0.0, 1.0, 0.0])
        time.sleep(0.02)
    vref_north = v._v_ref[0]                   # NED x = north
    assert 2.7 < vref_north - vy0 < 3.3, vref_north
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        v.command_accel([0.0, 0.0, 0.0])
        time.sleep(0.02)
    assert 2.6 < v.state()[4] - vy0 < 3.3, v.state()
    assert abs(v.state()[5]) < 0.2           # v_ref starts from the measured velocity (settled within 0.15)
    v.hold()


def test_velaccel_anti_windup_under_saturation(cleanup):
    """A vehicle that can do 1 m/s^2 asked for 5 m/s^2: v_ref stays within velaccel_window of the
    measured velocity (PX4: 194 vs 8 m/s at N=3 before), then the vehicle stops when asked."""
    srv = server("tcpin:127.0.0.1:0", lockstep=True, model={"accel_max_xy": 1.0})
    v = agent(srv, setpoint_mode="velaccel", velaccel_window=0.8)
    cleanup += [srv, v]
    v.start(timeout=20)
    for _ in range(150):                       # 3 s at 50 Hz
        v.command_accel([5.0, 0.0, 0.0])
        v.step(0.02)
        assert np.linalg.norm(v._v_ref - v._vel_ned) <= 0.8 + 1e-9
    ve = v.state()[3]
    assert 2.0 < ve < 3.5, ve                  # ~1 m/s^2 for 3 s, less the lag
    assert v.stats["velaccel_anchored"] > 50
    for _ in range(50):                        # -5 m/s^2: v_ref was never far ahead, so it brakes at once
        v.command_accel([-5.0, 0.0, 0.0])      # (unanchored, v_ref would be ~15 m/s and keep it going)
        v.step(0.02)
    # 1 s at -1 m/s^2 through the 0.3 s lag: -0.42 m/s (unanchored: still accelerating for ~2 s)
    assert v.state()[3] < ve - 0.3, (v.state()[3], ve)


def test_accel_and_speed_clipping_counted(cleanup):
    srv = server("tcpin:127.0.0.1:0", lockstep=True)
    v = agent(srv, accel_limit=(2.0, 1.0), speed_limit=(1.5, 1.0, 1.0))
    cleanup += [srv, v]
    v.start(timeout=20)
    v.command_accel([3.0, 4.0, 0.5])           # |a_xy| = 5 > 2 -> (1.2, 1.6)
    assert srv.received and v._setpoint[3] == pytest.approx([1.6, 1.2, -0.5])
    assert v.stats["clipped_accel"] == 1 and v.stats["clipped_speed"] == 0
    for _ in range(200):
        v.command_accel([2.0, 0.0, 0.0])
        v.step(0.02)
    # never pushed beyond the speed limit; the 0.3 s acceleration lag overshoots by ~2 * 0.3 m/s
    # (unclipped: 2 m/s^2 for 4 s = 8 m/s)
    assert abs(v.state()[3]) < 1.5 + 0.7
    assert v.stats["clipped_speed"] > 50
    for bad in ([np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]):     # any component (ENU or NED order)
        with pytest.raises(ValueError, match="non-finite"), np.errstate(invalid="ignore"):
            v.command_accel(bad)                           # (inf * 0 in the frame change: nan, no warning)


def test_server_protocol_answers(cleanup):
    """COMMAND_ACK results for unsupported/invalid commands, USER_1 outside lockstep, takeoff refusals."""
    srv = server("tcpin:127.0.0.1:0")
    v = agent(srv, command_retries=0)
    cleanup += [srv, v]
    v._connect(time.monotonic() + 5)
    with pytest.raises(CommandRefused) as ei:
        v.command(31010, 0.1, 1)                  # step, but the vehicle runs in real time
    assert ei.value.result_name == "MAV_RESULT_UNSUPPORTED"
    with pytest.raises(CommandRefused) as ei:
        v.command(22, 0, 0, 0, 0, 0, 0, 5.0)      # NAV_TAKEOFF while disarmed / not GUIDED
    assert ei.value.result_name == "MAV_RESULT_FAILED"
    with pytest.raises(CommandRefused) as ei:
        v.command(176, 1, 5)                      # LOITER: not implemented -> DENIED
    assert ei.value.result_name == "MAV_RESULT_DENIED"
    with pytest.raises(CommandRefused) as ei:
        v.command(183, 1, 1500)                   # DO_SET_SERVO: unsupported
    assert ei.value.result_name == "MAV_RESULT_UNSUPPORTED"
    assert v.command(512, 32) == 0                # REQUEST_MESSAGE LOCAL_POSITION_NED
    assert wait_for(lambda: v._pos_ned is not None, 2.0)


def test_cli_builds_server():
    import argparse

    from isac_ota.vehicle_sim import cli
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    a = p.parse_args(["-I", "2", "--home", "10,-5,0", "--lockstep", "--tau", "0.2"])
    srv = cli.build_server(a)
    try:
        assert srv.listen == "tcpin:127.0.0.1:5780" and srv.sysid == 3 and srv.lockstep
        assert srv.model.params.tau == 0.2 and tuple(srv.home) == (10, -5, 0)
        assert srv.url == "tcp:127.0.0.1:5780"
    finally:
        srv.close()


def test_repeated_hold_keeps_the_brake_without_resending(cleanup):
    """An agent behind the schedule holds every period: a hold while braking sends nothing new (the
    keep-alive still re-sends the zero-velocity setpoint at its rate), and a command resumes control."""
    srv = server("udpin:127.0.0.1:0")
    v = agent(srv, keepalive=0.2, settle_time=0.3)
    cleanup += [srv, v]
    v.start(timeout=20)

    def setpoints():
        return sum(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in list(srv.received))

    v.hold()
    assert wait_for(lambda: srv.model.target.vel is not None and srv.model.target.acc is None, 2.0)
    n0, t0 = setpoints(), time.monotonic()
    for _ in range(200):                       # 200 periods of a late agent within ~1 s
        v.hold()
        time.sleep(0.005)
    time.sleep(0.1)
    sent, elapsed = setpoints() - n0, time.monotonic() - t0
    assert v.stats["holds_kept"] == 200
    assert 1 <= sent <= elapsed / 0.2 + 2, (sent, elapsed)   # the keep-alive's re-sends only
    assert np.allclose(srv.model.target.vel, 0.0)
    v.command_accel([0.0, 0.5, 0.0])
    assert wait_for(lambda: srv.model.target.acc is not None, 1.0)
    v.hold()
    assert v.stats["holds_kept"] == 200        # a hold after a command brakes again (sent)
    assert wait_for(lambda: srv.model.target.acc is None, 1.0)


def test_the_same_command_again_is_not_resent(cleanup):
    """A period without control sends every UAV the same feed-forward: a command equal to the target the
    vehicle has goes no further (the keep-alive re-sends it at its rate), a different one goes out at once,
    and a vehicle commanded the same all along is never taken for a stalled agent (no stale hold)."""
    srv = server("udpin:127.0.0.1:0")
    v = agent(srv, keepalive=0.2, settle_time=0.3, stale_after=0.3)
    cleanup += [srv, v]
    v.start(timeout=20)

    def setpoints():
        return sum(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in list(srv.received))

    v.command_accel([0.0, 0.2, 0.0])
    assert wait_for(lambda: srv.model.target.acc is not None and abs(srv.model.target.acc[0] - 0.2) < 1e-6, 2.0)
    n0, t0 = setpoints(), time.monotonic()
    for _ in range(150):                       # 150 periods of 5 ms, ~0.9 s, > stale_after
        v.command_accel([0.0, 0.2, 0.0])
        time.sleep(0.005)
    sent, elapsed = setpoints() - n0, time.monotonic() - t0
    assert v.stats["setpoints_kept"] == 150 and v.stats["stale_holds"] == 0
    assert 1 <= sent <= elapsed / 0.2 + 2, (sent, elapsed)   # the keep-alive's re-sends only
    v.command_accel([0.0, -0.1, 0.0])          # a new target: sent at once
    assert wait_for(lambda: abs(srv.model.target.acc[0] + 0.1) < 1e-6, 1.0)
    assert v.stats["setpoints_kept"] == 150


def test_streams_keep_their_rate_when_the_loop_wakes_late():
    """A streamed message (LOCAL_POSITION_NED at 50 Hz) keeps its average rate when every wake-up is up
    to 40 % of an interval late (the next send is the next slot of a fixed grid), and a
    long gap is followed by one send, not a burst."""
    import random

    srv = server("udpin:127.0.0.1:0")
    try:
        from pymavlink.dialects.v20 import common as mavlink

        mid = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        srv._intervals = {mid: 0.02}
        srv._next_send = {mid: 0.0}
        sent = []
        srv._send_local_position = lambda: sent.append(srv._next_send[mid])
        srv._send_heartbeat = lambda: None
        rng = random.Random(1)
        t = srv._t0
        while t - srv._t0 < 10.0:              # 10 s of wake-ups, each late by 0-8 ms after its due time
            due = srv._next_send[mid]
            t = srv._t0 + due + rng.uniform(0.0, 0.008)
            srv._periodic(t)
        assert 498 <= len(sent) <= 502, len(sent)   # 50 Hz for 10 s, the first and last slots aside
        n = len(sent)
        srv._periodic(t + 0.2)                 # a 200 ms stall: one send, then the rate from there
        srv._periodic(t + 0.2)
        assert len(sent) == n + 1
    finally:
        srv.close()
