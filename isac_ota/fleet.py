"""The swarm's vehicles from ``scenario.vehicle``: homes, start points, connection strings, options.

One place decides, for UAV i of the swarm (used by the agent, the launcher and the vehicle host):

* start point = ``isac_ota.reference.initial_state(scenario)[i]``, the simulator's initial state, so a
  run on vehicles starts where ``isac-ota simulate`` starts and the two are comparable.  The paper's
  initial altitude is z = 0; the vehicles' homes (their ground) lie ``vehicle.takeoff_alt`` below the
  swarm frame's z = 0 plane, so every vehicle arms on the ground, takes off and flies to its start
  point (x0, y0, init_z) and the run begins there (settled within ``vehicle.start_tolerance``).
* home (the swarm-frame position of the vehicle's LOCAL_NED origin = the MavlinkVehicle ``offset`` and
  the built-in vehicle's ``--home``): policy ``vehicle.homes`` (start | line | list).
* connection string: ``vehicle.connection.format(i=i, port=base_port + port_step*i, sysid=...)``
  (backend mavlink), or the URL of the built-in vehicle server (backend builtin).
"""
from __future__ import annotations

import json
import numpy as np

from isac_ota.config import ConfigError


def start_points(scenario) -> np.ndarray:
    """(N, 3) swarm-frame start points: the simulator's initial positions."""
    from isac_ota.reference import initial_state

    return initial_state(scenario)[:, :3].copy()


def homes(scenario) -> np.ndarray:
    """(N, 3) swarm-frame homes (vehicle local origins) by ``vehicle.homes``."""
    vc, N = scenario.vehicle, scenario.swarm.uavs
    if vc.homes == "start":
        h = start_points(scenario)
        h[:, 2] -= vc.takeoff_alt
        return h
    if vc.homes == "line":
        h = np.zeros((N, 3))
        h[:, 0] = vc.home_spacing * np.arange(N)
        h[:, 2] = -vc.takeoff_alt
        return h
    try:
        h = np.asarray(json.loads(vc.home_list or "null"), float)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"vehicle.home_list is not a JSON list of [east, north, up]: {exc}") from None
    if h.shape != (N, 3) or not np.all(np.isfinite(h)):
        raise ConfigError(f"vehicle.home_list must hold {N} finite [east, north, up] entries "
                          f"(vehicle.homes = 'list'), got shape {h.shape}")
    return h


def sysid(scenario, i: int) -> int | None:
    base = scenario.vehicle.sysid_base
    if base == 0:
        return None
    s = base + i
    if not 1 <= s <= 255:
        raise ConfigError(f"vehicle.sysid_base + UAV index = {s} is not a MAVLink system id (1..255)")
    return s


def connection(scenario, i: int) -> str:
    vc = scenario.vehicle
    port = vc.base_port + vc.port_step * i
    try:
        return vc.connection.format(i=i, port=port, sysid=sysid(scenario, i) or 0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"vehicle.connection = {vc.connection!r}: bad template ({exc}); "
                          "use {i}, {port} and {sysid}") from None


def command_timeout(scenario) -> float:
    vc = scenario.vehicle
    if vc.command_timeout_s > 0:
        return vc.command_timeout_s
    return 1.0   # builtin too: an ACK over loopback TCP takes ms, but a loaded 2-core host can delay it ~1 s


def lockstep(scenario) -> bool:
    return scenario.emulation.clock == "lockstep"
