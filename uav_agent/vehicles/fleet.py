"""The agent's vehicles from ``scenario.vehicle``: MAVLink options, construction, parallel start.
The swarm's vehicle geometry (start points, homes, connection strings) is ``isac_ota.fleet``."""
from __future__ import annotations

import threading
import time

from isac_ota.config import ConfigError, mavlink_signing_key
from isac_ota.fleet import command_timeout, connection, homes, lockstep, start_points, sysid


def vehicle_limits(scenario) -> tuple[tuple | None, tuple | None, bool]:
    """(accel_limit (xy, z), speed_limit (xy, up, down), read_from_autopilot) by ``vehicle.limits``:
    builtin: the profile's; mavlink: read from the autopilot's parameters at start."""
    vc = scenario.vehicle
    if vc.limits == "none":
        return None, None, False
    if vc.backend == "mavlink":
        return None, None, True
    from isac_ota.vehicle_profile import load

    p = load(vc.profile)
    return (p.accel_max_xy, p.accel_max_z), (p.speed_max_xy, p.climb_max, p.descent_max), False


def mavlink_options(scenario, i: int, *, lockstep: bool, progress=None):
    from .mavlink import MavlinkOptions

    vc = scenario.vehicle
    acc, spd, read = vehicle_limits(scenario)
    return MavlinkOptions(start_point=tuple(float(x) for x in start_points(scenario)[i]),
                          takeoff_alt=vc.takeoff_alt,
                          heartbeat_timeout=vc.heartbeat_timeout_s,
                          command_timeout=command_timeout(scenario),
                          setpoint_mode=vc.setpoint_mode,
                          control_period=scenario.swarm.dt,
                          velaccel_window=vc.velaccel_window,
                          stale_after=vc.stale_s,
                          accel_limit=acc, speed_limit=spd, read_limits=read,
                          on_exit=vc.on_exit,
                          pace=(vc.backend == "mavlink" and scenario.emulation.clock == "lockstep"),
                          stream_hz=float(min(100.0, max(20.0, 1.0 / scenario.swarm.dt))),
                          lockstep=lockstep,
                          position_tolerance=vc.start_tolerance,
                          speed_tolerance=vc.start_tolerance,
                          signing_key=mavlink_signing_key(vc),
                          progress=progress)


def hand_back_all(vehicles: dict, how: str, timeout: float = 5.0) -> dict:
    """End of run / Ctrl-C / abort: every vehicle that can (MavlinkVehicle) is put in hold or land,
    in parallel; {uav: what was done}."""
    done: dict = {}

    def one(n, v):
        try:
            done[n] = v.hand_back(how, timeout=timeout)
        except Exception as exc:   # noqa: BLE001 - reported, never raised at shutdown
            done[n] = f"failed: {exc}"

    threads = [threading.Thread(target=one, args=(n, v), daemon=True, name=f"handback-{n}")
               for n, v in vehicles.items() if hasattr(v, "hand_back")]
    for t in threads:
        t.start()
    t_end = time.monotonic() + timeout + 2.0
    for t in threads:
        t.join(max(0.0, t_end - time.monotonic()))
    return done


def make_vehicles(scenario, ids, backend: str | None = None, urls: list[str] | None = None,
                  progress=None, host_servers=None) -> tuple[dict, list]:
    """{n: vehicle} (not started) and the in-process built-in servers hosted for them (if any).

    backend builtin: ``urls`` are the built-in vehicle servers' connection strings (one per id, from
    the launcher's vehicle host); without them ``host_servers(scenario, ids)`` (the CLI hands in
    ``isac_ota.vehicle_sim.fleet.host_servers``) hosts them in this process (a standalone ``isac-ota agent``).  backend mavlink: ``vehicle.connection`` (or ``urls``).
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
        if host_servers is None:
            raise ConfigError("built-in vehicles without --vehicle-urls: start the agent from the isac-ota CLI "
                              "(it hosts them in-process) or give the vehicle host's URLs")
        servers = host_servers(scenario, ids)
        urls = [s.url for s in servers]
    if urls is None:
        urls = [connection(scenario, n) for n in ids]
    ls = lockstep(scenario) and backend == "builtin"
    out = {n: MavlinkVehicle(u, offset=h[n], sysid=sysid(scenario, n),
                             options=mavlink_options(scenario, n, lockstep=ls, progress=progress))
           for n, u in zip(ids, urls)}
    return out, servers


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
