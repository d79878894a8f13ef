"""Sniff the agent's MAVLink output on the wire (UDP proxy between agent and built-in vehicle)."""
import numpy as np
import pytest

from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle
from isac_ota.vehicle_sim.model import ModelParams
from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer
from isac_ota.vehicle_sim.sniff import UdpSniffer

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("mode", ["accel", "velaccel"])
def test_agent_output_on_the_wire(mode):
    srv = VehicleServer("udpin:127.0.0.1:0", sysid=7, lockstep=True, home=(0, 0, 0),
                        options=ServerOptions(ekf_ready_delay=0.2,
                                              model=ModelParams(vel_max_up=4.0))).start()
    sniff = UdpSniffer(srv.address).start()
    v = MavlinkVehicle(sniff.url, offset=(0, 0, 0), sysid=7,
                       options=MavlinkOptions(lockstep=True, takeoff_alt=2.0, setpoint_mode=mode,
                                              control_period=0.1, progress=lambda s: None))
    try:
        v.start(timeout=20)
        n0 = len(sniff.from_agent)
        a_swarm = np.array([1.0, 2.0, -3.0])        # 1 east, 2 north, 3 down (z up negative)
        for _ in range(3):
            v.command_accel(a_swarm)
            v.step(0.1)
        v.hold()
        v.step(0.1)
        out = sniff.from_agent
        # --- start sequence: COMMAND_LONGs, in order, addressed to sysid 7 / compid 1
        cl = [m for m in out[:n0] if m.get_type() == "COMMAND_LONG"]
        assert all(m.get_msgId() == 76 and m.target_system == 7 and m.target_component == 1
                   for m in cl)
        seq = [int(m.command) for m in cl if m.command != 31010]
        for c in (511, 176, 400, 22):
            assert c in seq
        assert seq.index(511) < seq.index(176) < seq.index(400) < seq.index(22)
        interval = next(m for m in cl if m.command == 511)
        assert interval.param1 == 32 and interval.param2 == pytest.approx(1e6 / 20)   # LOCAL_POSITION_NED, 20 Hz
        mode_cmd = next(m for m in cl if m.command == 176)
        assert mode_cmd.param1 == 1 and mode_cmd.param2 == 4                        # custom, GUIDED
        assert next(m for m in cl if m.command == 400).param1 == 1
        assert next(m for m in cl if m.command == 22).param7 == pytest.approx(2.0)
        hb = [m for m in out if m.get_type() == "HEARTBEAT"]
        assert hb and all(m.type == 6 for m in hb)                                    # MAV_TYPE_GCS
        # --- the control setpoints
        sp = [m for m in out[n0:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        acc = [m for m in sp if m.type_mask == (3135 if mode == "accel" else 3079)]
        assert len(acc) >= 3
        for m in sp:
            assert m.get_msgId() == 84
            assert m.coordinate_frame == 1                  # MAV_FRAME_LOCAL_NED
            assert m.target_system == 7 and m.target_component == 1
        for m in acc:                                       # ENU (1, 2, -3) -> NED (2, 1, 3)
            assert (m.afx, m.afy, m.afz) == pytest.approx((2.0, 1.0, 3.0))
        if mode == "accel":
            assert 3135 == 0b110000111111
        else:                                               # velocity reference integrates a
            vx = sorted(set(round(m.vx, 6) for m in acc))   # NED x (north) += 2 m/s^2 * 0.1 s
            assert len(vx) == 3 and np.diff(vx) == pytest.approx([0.2, 0.2], abs=1e-5)
        hold = [m for m in sp if m.type_mask == 3527]       # hold: velocity 0
        assert hold and (hold[-1].vx, hold[-1].vy, hold[-1].vz) == (0.0, 0.0, 0.0)
        # each lockstep step is preceded by the current setpoint
        kinds = [m.get_type() for m in out[n0:] if m.get_type() in ("COMMAND_LONG",
                                                                   "SET_POSITION_TARGET_LOCAL_NED")]
        for i, k in enumerate(kinds):
            if k == "COMMAND_LONG":
                assert i > 0 and kinds[i - 1] == "SET_POSITION_TARGET_LOCAL_NED"
    finally:
        v.close()
        sniff.close()
        srv.close()
