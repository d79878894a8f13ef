"""The built-in vehicles of a swarm: server options from ``scenario.vehicle``, one server per UAV."""
from __future__ import annotations

from isac_ota.fleet import homes, lockstep, sysid


def server_options(scenario, **faults):
    """ServerOptions of the built-in vehicle from ``scenario.vehicle`` (profile, boot, EKF delay;
    plus fault flags)."""
    from isac_ota.vehicle_profile import load

    from .server import ServerOptions

    from isac_ota.config import mavlink_signing_key

    vc = scenario.vehicle
    return ServerOptions.from_profile(load(vc.profile), boot=vc.boot, ekf_delay=vc.ekf_delay_s,
                                      signing_key=mavlink_signing_key(vc), **faults)


def host_servers(scenario, ids, listen: str = "tcpin:127.0.0.1:0", faults: dict | None = None,
                 start: bool = True) -> list:
    """One built-in VehicleServer per UAV id on free loopback ports (lockstep per the clock), each
    started in its own thread (start=False: constructed only, for a FleetLoop to serve)."""
    from .server import VehicleServer

    h = homes(scenario)
    out = []
    for n in ids:
        opt = server_options(scenario, **((faults or {}).get(n, {})))
        srv = VehicleServer(listen, sysid=sysid(scenario, n) or n + 1, home=h[n],
                            lockstep=lockstep(scenario), options=opt)
        out.append(srv.start() if start else srv)
    return out
