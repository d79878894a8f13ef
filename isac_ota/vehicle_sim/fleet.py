"""The built-in vehicles of a swarm: server options from ``scenario.vehicle``, one server per UAV."""
from __future__ import annotations

from isac_ota.fleet import homes, lockstep, sysid


def server_options(scenario, **faults):
    """ServerOptions of the built-in vehicle from ``scenario.vehicle`` (plus fault flags)."""
    from .model import ModelParams
    from .server import ServerOptions

    vc = scenario.vehicle
    mp = ModelParams(tau=vc.tau, drag=vc.drag, accel_max_xy=vc.accel_max, accel_max_z=vc.accel_max,
                     vel_max_xy=vc.speed_max, vel_max_up=vc.climb_max, vel_max_down=vc.climb_max)
    return ServerOptions(ekf_ready_delay=vc.ekf_delay_s, model=mp, **faults)


def host_servers(scenario, ids, listen: str = "tcpin:127.0.0.1:0", faults: dict | None = None) -> list:
    """Start one built-in VehicleServer per UAV id on free loopback ports (lockstep per the clock)."""
    from .server import VehicleServer

    h = homes(scenario)
    out = []
    for n in ids:
        opt = server_options(scenario, **((faults or {}).get(n, {})))
        out.append(VehicleServer(listen, sysid=sysid(scenario, n) or n + 1, home=h[n],
                                 lockstep=lockstep(scenario), options=opt).start())
    return out
