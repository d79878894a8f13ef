"""The MAVLink tests' client set-up, once: a ``MavlinkVehicle`` on a built-in vehicle server
(isac_ota.vehicle_sim.server) with the tests' defaults (2 m take-off, 1.5 s heartbeat timeout, the
server's lockstep, progress lines into ``log``).  The ``cleanup`` fixture is in conftest.py."""
from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle

CLIENT_DEFAULTS = {"takeoff_alt": 2.0, "heartbeat_timeout": 1.5}


def mavlink_client(srv, offset=(0, 0, 0), sysid=None, log=None, **opt) -> MavlinkVehicle:
    """A client of ``srv``; ``opt`` overrides the defaults (any ``MavlinkOptions`` field)."""
    o = {**CLIENT_DEFAULTS, "lockstep": bool(getattr(srv, "lockstep", False)),
         "progress": log.append if log is not None else (lambda s: None), **opt}
    return MavlinkVehicle(srv.url, offset=offset, sysid=sysid, options=MavlinkOptions(**o))
