"""The one-loop fleet of built-in vehicles: the vectorised step agrees with the scalar model, and
vehicles served by one FleetLoop behave as threaded ones (bring-up, control, lockstep)."""
import numpy as np
import pytest

from isac_ota import vehicle_profile as vp
from isac_ota.vehicle_sim.fleetloop import FleetLoop, step_batch
from isac_ota.vehicle_sim.model import ModelParams, PointMass

pytestmark = pytest.mark.timeout(90)


@pytest.mark.parametrize("profile", ["ideal", "arducopter", "px4"])
def test_step_batch_matches_the_scalar_model(profile):
    params = ModelParams.from_profile(vp.load(profile))
    rng = np.random.default_rng(3)

    def fleet():
        out = []
        for i in range(12):
            m = PointMass(params=params)
            m.armed = True
            m.p = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), -rng.uniform(3, 30)])
            out.append(m)
        return out

    a, b = fleet(), fleet()
    for m, n in zip(a, b):
        n.p = m.p.copy()
    a[0].armed = b[0].armed = False                   # falls: scalar path
    a[1].set_target(pos=[0, 0, -5.0])                 # position target: scalar path
    b[1].set_target(pos=[0, 0, -5.0])
    batched = 0
    for k in range(300):
        for j, (m, n) in enumerate(zip(a, b)):
            if j > 1 and k % 7 != 3:                  # setpoints at varying rates, some go stale
                acc = [np.sin(k / 9 + j) * 12, np.cos(k / 5 + j) * 12, np.sin(k / 4) * 2]
                m.set_target(acc=acc)
                n.set_target(acc=acc)
        dt = 0.013 + 0.011 * (k % 3)                  # real-time wake-ups are irregular
        for m in a:
            m.step(dt)
        batched += step_batch(b, dt)
    assert batched > 1000 or profile == "px4"         # px4 (dead time) is never batched
    for m, n in zip(a, b):
        np.testing.assert_allclose(n.p, m.p, rtol=0, atol=1e-9)
        np.testing.assert_allclose(n.v, m.v, rtol=0, atol=1e-9)
        assert n.t == pytest.approx(m.t, abs=1e-12) and n.armed == m.armed and n.braking == m.braking


def test_fleet_loop_serves_vehicles():
    from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer
    from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle

    opt = lambda: ServerOptions.from_profile(vp.load("arducopter"), ekf_delay=0.2)   # noqa: E731
    servers = [VehicleServer("tcpin:127.0.0.1:0", sysid=1 + i, options=opt()) for i in range(3)]
    servers.append(VehicleServer("udpin:127.0.0.1:0", sysid=4, lockstep=True, options=opt()))
    loop = FleetLoop(servers).start()
    vs = [MavlinkVehicle(s.url, sysid=s.sysid, options=MavlinkOptions(takeoff_alt=2.0, lockstep=s.lockstep,
                                                                      settle_time=0.3,
                                                                      progress=lambda s: None))
          for s in servers]
    try:
        import threading
        errs = []

        def up(v):
            try:
                v.start(timeout=40)
            except Exception as e:   # noqa: BLE001
                errs.append(e)
        th = [threading.Thread(target=up, args=(v,)) for v in vs]
        for t in th:
            t.start()
        for t in th:
            t.join(50)
        assert not errs, errs
        for v in vs:
            assert v.healthy() and abs(v.state()[2] - 2.0) < 0.3
        import time
        for _ in range(25):
            for v in vs:
                v.command_accel([0.0, 1.0, 0.0])
                v.step(0.02)
            time.sleep(0.02)
        assert all(v.state()[4] > 0.1 for v in vs)
        assert loop.batched > 0 and threading.active_count() < 30
    finally:
        for v in vs:
            v.close()
        loop.close()


def _gcs_frames(n: int, kind: str = "setpoint") -> bytes:
    from isac_ota.protocol.mavlink import mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = b""
    for i in range(n):
        if kind == "setpoint":
            msg = mavlink.MAVLink_set_position_target_local_ned_message(
                i, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110000111111, 0, 0, 0, 0, 0, 0, 0.5, -0.25, 0.0, 0, 0)
        else:
            msg = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
        out += msg.pack(mav)
    return out


def _client(srv):
    import socket
    import time

    sock = socket.create_connection(srv.address)
    t = time.monotonic()
    while srv.conn.port is None and time.monotonic() - t < 5:     # accepted by the first pump
        srv.pump()
        time.sleep(0.01)
    return sock


def test_pump_reads_a_short_tcp_burst_in_one_recv():
    """A TCP read shorter than asked is all the socket had: pump() handles it and does not recv again
    (the second recv only heard EAGAIN, one syscall and exception per readable socket)."""
    import time

    from isac_ota.vehicle_sim.server import VehicleServer

    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1)
    srv.prepare()
    sock = _client(srv)
    try:
        sock.sendall(_gcs_frames(20, "heartbeat") + _gcs_frames(30))
        time.sleep(0.2)
        calls = []
        real = srv.conn.recv
        srv.conn.recv = lambda n=None: calls.append(n) or real(n)
        n0 = len(srv.received)
        srv.pump()
        assert len(srv.received) - n0 == 50                        # every message handled
        assert calls == [65536]                                    # in one recv
        srv.pump()                                                 # nothing left: one recv, nothing handled
        assert len(srv.received) - n0 == 50 and len(calls) == 2
    finally:
        sock.close()
        srv.close()


def test_fleet_loop_handles_a_burst_longer_than_one_recv():
    """More than one recv's worth (64 KiB) sent at once: every message is handled, in order (the loop
    reads on while the reads come back full, then the next select reports what came after)."""
    import threading
    import time

    from isac_ota.vehicle_sim.server import VehicleServer

    srv = VehicleServer("tcpin:127.0.0.1:0", sysid=1)
    srv.prepare()
    sock = _client(srv)
    loop = FleetLoop([srv]).start()
    try:
        n0 = len(srv.received)
        burst = _gcs_frames(3000)                                  # ~150 KB of setpoints
        assert len(burst) > 2 * 65536
        th = threading.Thread(target=sock.sendall, args=(burst,))
        th.start()
        t = time.monotonic()
        while len(srv.received) - n0 < 3000 and time.monotonic() - t < 20:
            time.sleep(0.02)
        th.join(5)
        got = [m for m in srv.received[n0:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert [m.time_boot_ms for m in got] == list(range(3000))
    finally:
        loop.close()
        sock.close()
