"""Swarm frame (x east, y north, z up) <-> MAVLink LOCAL_NED (x north, y east, z down)."""
import numpy as np
import pytest

from uav_agent.vehicles import frames


def test_axes_map():
    east, north, up = np.eye(3)
    np.testing.assert_array_equal(frames.enu_to_ned(east), [0, 1, 0])    # east -> NED y
    np.testing.assert_array_equal(frames.enu_to_ned(north), [1, 0, 0])   # north -> NED x
    np.testing.assert_array_equal(frames.enu_to_ned(up), [0, 0, -1])     # up -> -down
    np.testing.assert_array_equal(frames.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_involution_and_batches():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 3))
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.enu_to_ned(v)[:, 0], v[:, 1])
    with pytest.raises(ValueError):
        frames.enu_to_ned([1.0, 2.0])


def test_offset_positions_and_state():
    offset = np.array([100.0, -50.0, 2.0])           # home of this vehicle in the swarm frame
    p_ned = np.array([3.0, 4.0, -10.0])              # 3 m north, 4 m east, 10 m up
    p = frames.local_ned_to_swarm_position(p_ned, offset)
    np.testing.assert_allclose(p, [104.0, -47.0, 12.0])
    np.testing.assert_allclose(frames.swarm_position_to_local_ned(p, offset), p_ned)
    x = frames.local_ned_to_swarm_state(p_ned, [1.0, 2.0, 0.5], offset)
    np.testing.assert_allclose(x, [104.0, -47.0, 12.0, 2.0, 1.0, -0.5])   # velocities: no offset
    pn, vn = frames.swarm_state_to_local_ned(x, offset)
    np.testing.assert_allclose(pn, p_ned)
    np.testing.assert_allclose(vn, [1.0, 2.0, 0.5])


def test_latlon_offset_matches_builtin_vehicle_home():
    from isac_ota.vehicle_sim.server import REF_ALT, REF_LAT, REF_LON, enu_home_to_latlon
    home = (120.0, -75.0, 3.0)
    lat, lon, alt = enu_home_to_latlon(home)
    off = frames.latlon_to_offset(lat, lon, alt, REF_LAT, REF_LON, REF_ALT)
    np.testing.assert_allclose(off, home, atol=1e-6)
    # 1e-5 deg of latitude ~ 1.11 m north
    assert abs(frames.latlon_to_offset(1e-5, 0, 0, 0, 0)[1] - 1.113) < 0.01


def test_state_conversion_is_the_general_map_written_out():
    """local_ned_to_swarm_state (written out for one vehicle's (3,) vectors) gives the numbers of the
    general (...,3) form, position + offset and velocity without it, for random inputs."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        p, v, o = rng.normal(0, 100, 3), rng.normal(0, 10, 3), rng.normal(0, 1000, 3)
        general = np.concatenate([frames.local_ned_to_swarm_position(p, o), frames.ned_to_enu(v)])
        x = frames.local_ned_to_swarm_state(p, v, o)
        assert x.shape == (6,) and x.dtype == np.float64
        np.testing.assert_array_equal(x, general)
