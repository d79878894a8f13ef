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
