"""The built-in vehicle's pure point-mass model (LOCAL_NED)."""
import numpy as np

from isac_ota.vehicle_sim.model import ModelParams, PointMass


def flying(**kw) -> PointMass:
    m = PointMass(params=ModelParams(**kw))
    m.armed = True
    m.p = np.array([0.0, 0.0, -10.0])
    return m


def stream(m: PointMass, acc, seconds: float, dt: float = 0.05) -> None:
    for _ in range(int(round(seconds / dt))):
        m.set_target(acc=acc)           # streamed each control period, as the agent does
        m.step(dt)


def test_step_response_north_then_hold_velocity():
    m = flying()
    stream(m, [1.0, 0.0, 0.0], 3.0)
    v3 = m.v[0]
    # ArduCopter 4.7 SITL measured ~2.8 m/s with ~0.3 s lag; first-order tau=0.3 gives 3 - 0.3 = 2.70
    assert 2.6 < v3 < 2.9, v3
    lag = 3.0 - v3
    assert 0.15 < lag < 0.4, lag
    assert abs(m.v[1]) < 1e-12 and abs(m.v[2]) < 1e-12 and abs(m.p[2] + 10.0) < 1e-9
    stream(m, [0.0, 0.0, 0.0], 1.5)     # residual lagged acceleration dies out (~5 tau)
    v_settled = m.v[0]
    assert abs(v_settled - 3.0) < 0.02  # the whole impulse 1 m/s^2 * 3 s ends up as velocity
    stream(m, [0.0, 0.0, 0.0], 2.0)
    assert abs(m.v[0] - v_settled) < 5e-3, "zero acceleration must hold the velocity (no drag)"
    assert not m.braking


def test_drag_decays_velocity():
    m = flying(drag=0.3)
    m.v = np.array([3.0, 0.0, 0.0])
    stream(m, [0.0, 0.0, 0.0], 2.0)
    assert m.v[0] < 3.0 * np.exp(-0.3 * 2.0) + 0.05


def test_guid_timeout_brakes():
    m = flying(guid_timeout=3.0)
    m.v = np.array([2.0, -1.0, 0.0])
    m.set_target(acc=[0.0, 0.0, 0.0])
    m.step(2.9)
    assert not m.braking and np.linalg.norm(m.v) > 2.0
    m.step(3.0)
    assert m.braking and np.linalg.norm(m.v) < 0.05


def test_limits_ground_and_takeoff():
    m = flying(accel_max_xy=2.0, vel_max_xy=4.0)
    stream(m, [10.0, 0.0, 0.0], 1.0)
    assert abs(m.a[0] - 2.0) < 0.1          # commanded acceleration clipped
    stream(m, [10.0, 0.0, 0.0], 5.0)
    assert abs(m.v[0] - 4.0) < 1e-6          # speed limited
    g = PointMass()
    g.armed = True
    g.set_target(acc=[0.0, 0.0, 3.0])       # push down on the ground: stays put
    g.step(1.0)
    assert g.p[2] == 0.0 and np.all(g.v == 0.0)
    g.takeoff(5.0)
    g.step(8.0)
    assert abs(g.altitude - 5.0) < 0.1 and abs(g.v[2]) < 0.05
    g.armed = False                          # motors off in the air: falls, stops on the ground
    g.step(3.0)
    assert g.p[2] == 0.0 and np.all(g.v == 0.0)


def test_deterministic_substeps():
    a, b = flying(), flying()
    stream(a, [0.3, -0.2, 0.1], 2.0, dt=0.1)
    stream(b, [0.3, -0.2, 0.1], 2.0, dt=0.1)
    np.testing.assert_array_equal(a.p, b.p)
