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
import threading
import time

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
    return 0.25 if vc.backend == "builtin" else 1.0


def mavlink_options(scenario, i: int, *, lockstep: bool, progress=None):
    from .mavlink import MavlinkOptions

    vc = scenario.vehicle
    return MavlinkOptions(start_point=tuple(float(x) for x in start_points(scenario)[i]),
                          takeoff_alt=vc.takeoff_alt,
                          heartbeat_timeout=vc.heartbeat_timeout_s,
                          command_timeout=command_timeout(scenario),
                          setpoint_mode=vc.setpoint_mode,
                          control_period=scenario.swarm.dt,
                          stream_hz=float(min(100.0, max(20.0, 1.0 / scenario.swarm.dt))),
                          lockstep=lockstep,
                          position_tolerance=vc.start_tolerance,
                          speed_tolerance=vc.start_tolerance,
                          progress=progress)


def server_options(scenario, **faults):
    """ServerOptions of the built-in vehicle from ``scenario.vehicle`` (plus fault flags)."""
    from vehicle_sim.model import ModelParams
    from vehicle_sim.server import ServerOptions

    vc = scenario.vehicle
    mp = ModelParams(tau=vc.tau, drag=vc.drag, accel_max_xy=vc.accel_max, accel_max_z=vc.accel_max,
                     vel_max_xy=vc.speed_max, vel_max_up=vc.climb_max, vel_max_down=vc.climb_max)
    return ServerOptions(ekf_ready_delay=vc.ekf_delay_s, model=mp, **faults)


def lockstep(scenario) -> bool:
    return scenario.emulation.clock == "lockstep"


def make_vehicles(scenario, ids, backend: str | None = None, urls: list[str] | None = None,
                  progress=None) -> tuple[dict, list]:
    """{n: vehicle} (not started) and the in-process built-in servers hosted for them (if any).

    backend builtin: ``urls`` are the built-in vehicle servers' connection strings (one per id, from
    the launcher's vehicle host); without them the servers are hosted in this process (a standalone
    ``isac-ota agent``).  backend mavlink: ``vehicle.connection`` (or ``urls``).
    """
    from isac_ota.reference import initial_state

    backend = backend or scenario.vehicle.backend
    ids = list(ids)
    if backend == "integrator":
        from .integrator import IntegratorVehicle

        x0 = initial_state(scenario)
        return {n: IntegratorVehicle(x0[n], scenario.swarm.dt) for n in ids}, []
    if backend not in ("builtin", "mavlink"):
        raise ConfigError(f"unknown vehicle backend {backend!r}")
    from .mavlink import MavlinkVehicle

    if urls is not None and len(urls) != len(ids):
        raise ConfigError(f"{len(urls)} vehicle connection strings for {len(ids)} UAVs")
    h = homes(scenario)
    servers = []
    if backend == "builtin" and urls is None:
        servers = host_servers(scenario, ids)
        urls = [s.url for s in servers]
    if urls is None:
        urls = [connection(scenario, n) for n in ids]
    ls = lockstep(scenario) and backend == "builtin"
    out = {n: MavlinkVehicle(u, offset=h[n], sysid=sysid(scenario, n),
                             options=mavlink_options(scenario, n, lockstep=ls, progress=progress))
           for n, u in zip(ids, urls)}
    return out, servers


def host_servers(scenario, ids, listen: str = "tcpin:127.0.0.1:0", faults: dict | None = None) -> list:
    """Start one built-in VehicleServer per UAV id on free loopback ports (lockstep per the clock)."""
    from vehicle_sim.server import VehicleServer

    h = homes(scenario)
    out = []
    for n in ids:
        opt = server_options(scenario, **((faults or {}).get(n, {})))
        out.append(VehicleServer(listen, sysid=sysid(scenario, n) or n + 1, home=h[n],
                                 lockstep=lockstep(scenario), options=opt).start())
    return out


def start_all(vehicles: dict, timeout: float) -> None:
    """Start every vehicle in parallel (each within ``timeout``); raise the first failure, naming the UAV."""
    errors: dict = {}

    def one(n, v):
        try:
            v.start(timeout)
        except Exception as exc:   # noqa: BLE001 - reported below with the UAV id
            errors[n] = exc

    threads = [threading.Thread(target=one, args=(n, v), daemon=True, name=f"start-{n}")
               for n, v in vehicles.items()]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(0.0, timeout + 5.0 - (time.monotonic() - t0)))
    late = [n for n, t in zip(vehicles, threads) if t.is_alive()]
    if late:
        errors.update({n: TimeoutError(f"start did not return within {timeout:.0f} s") for n in late})
    if errors:
        from .base import VehicleError

        first = errors[min(errors)]
        msg = "; ".join(f"UAV {k}: {type(e).__name__}: {e}" for k, e in sorted(errors.items()))
        raise (type(first) if isinstance(first, VehicleError) else VehicleError)(msg)
