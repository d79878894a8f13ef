"""Swarm frame <-> MAVLink LOCAL_NED conversion: the ONE place where it happens.

Swarm frame (the paper's frame, what the BS controller sees): ENU-like,
    x = east, y = north, z = up               [m, m/s, m/s^2]
MAVLink MAV_FRAME_LOCAL_NED (ArduPilot and PX4 local frame, origin = the vehicle's EKF origin/home):
    x = north, y = east, z = down

Hence for any vector (position, velocity, acceleration):
    ned = (enu_y, enu_x, -enu_z)        enu = (ned_y, ned_x, -ned_z)
(the map is its own inverse).

Every vehicle has its own local origin (each SITL instance has its own home). The configured
``offset`` is the position of that origin in the swarm frame:
    swarm_position = offset + enu(local_ned_position)
Velocities and accelerations are not offset.
"""
from __future__ import annotations

import numpy as np

# permutation/sign matrix: ned = M @ enu, enu = M @ ned (M is an involution, M @ M = I)
_M = np.array([[0.0, 1.0, 0.0],
               [1.0, 0.0, 0.0],
               [0.0, 0.0, -1.0]])


def _vec3(v) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"expected a (...,3) vector, got shape {a.shape}")
    return a


def enu_to_ned(v) -> np.ndarray:
    """(...,3) ENU/swarm vector -> NED vector (no offset: velocities, accelerations, displacements)."""
    return _vec3(v) @ _M.T


def ned_to_enu(v) -> np.ndarray:
    """(...,3) NED vector -> ENU/swarm vector (no offset)."""
    return _vec3(v) @ _M.T


def local_ned_to_swarm_position(p_ned, offset) -> np.ndarray:
    """LOCAL_NED position of a vehicle -> swarm-frame position (swarm = offset + enu(local))."""
    return np.asarray(offset, dtype=float) + ned_to_enu(p_ned)


def swarm_position_to_local_ned(p_swarm, offset) -> np.ndarray:
    """Swarm-frame position -> that vehicle's LOCAL_NED position (inverse of the above)."""
    return enu_to_ned(_vec3(p_swarm) - np.asarray(offset, dtype=float))


def local_ned_to_swarm_state(p_ned, v_ned, offset) -> np.ndarray:
    """LOCAL_POSITION_NED (x, y, z, vx, vy, vz) -> (6,) swarm state [x, y, z, vx, vy, vz].

    The map above written out for the (3,) vectors of one vehicle: the agent reads 2 states per UAV a
    period, and the general (...,3) matrix form cost ~6 us each (the same numbers but for the sign of a
    zero, tests/test_mavlink_frames.py)."""
    p, v, o = p_ned, v_ned, offset
    return np.array((o[0] + p[1], o[1] + p[0], o[2] - p[2], v[1], v[0], -v[2]), dtype=float)


def swarm_state_to_local_ned(x_swarm, offset) -> tuple[np.ndarray, np.ndarray]:
    """(6,) swarm state -> (position NED, velocity NED) of that vehicle."""
    x = np.asarray(x_swarm, dtype=float)
    return swarm_position_to_local_ned(x[:3], offset), enu_to_ned(x[3:6])


EARTH_RADIUS = 6378137.0   # WGS-84 equatorial radius [m]


def latlon_to_offset(lat: float, lon: float, alt: float, ref_lat: float, ref_lon: float,
                     ref_alt: float = 0.0) -> np.ndarray:
    """Swarm-frame offset (east, north, up m) of a home at lat/lon/alt from a swarm reference point.

    Flat-earth (equirectangular) approximation, good to centimetres over a few km: use it to turn
    each SITL instance's --home / --custom-location into the agent's ``offset``.
    """
    n = np.radians(lat - ref_lat) * EARTH_RADIUS
    e = np.radians(lon - ref_lon) * EARTH_RADIUS * np.cos(np.radians(ref_lat))
    return np.array([e, n, alt - ref_alt], dtype=float)
