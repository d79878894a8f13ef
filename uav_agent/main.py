"""`isac-ota agent --ids 0-9`: a UAV agent process hosting one UAV or a range of them.

Start: build the vehicles from ``scenario.vehicle`` (uav_agent/vehicles/fleet.py), bring every one up
in parallel (MAVLink: heartbeat, mode, arm, take off, fly to the start point = the simulator's initial
state; integrator: at once), and only then declare the agent's liveliness token (the launcher sends
START once every agent is alive, so the run begins with every vehicle airborne at its start point)
and one token ``alive/uav/<n>`` per UAV.  A vehicle lost mid-run (heartbeat / link) drops its UAV's
token, is reported by a LOG frame (``UAV n gone``), and is recovered in the background; it rejoins
(token and LOG ``UAV n rejoined``) without stopping the other UAVs (uav_agent/supervisor.py).
"""
from __future__ import annotations

import logging
import sys
import time

from isac_ota.runtime.scenario_args import add_scenario_arguments
from isac_ota.runtime.bus import Bus
from isac_ota.runtime.loop import ProcessLoop
from isac_ota.runtime.role import check_controller, finish, role_arguments, role_scenario, setup_logging, warm_up_role
from isac_ota.protocol import keys

log = logging.getLogger("uav_agent")


def add_arguments(p):
    add_scenario_arguments(p)
    role_arguments(p)
    p.add_argument("--ids", default="all", metavar="RANGE",
                   help="UAVs hosted by this process: '0-9', '3', '0,2,5-7' or 'all' (default)")
    p.add_argument("--vehicle", choices=("builtin", "integrator", "mavlink"), default=None,
                   help="vehicle backend (default: the scenario's vehicle.backend); builtin without "
                        "--vehicle-urls hosts the built-in MAVLink vehicles in this process")
    p.add_argument("--vehicle-urls", default=None, metavar="URL,URL,...",
                   help="MAVLink connection string of every hosted UAV, in --ids order (default: "
                        "vehicle.connection for mavlink; the launcher passes its vehicle hosts' URLs)")


def _hand_back(ident: str, vehicles: dict, how: str) -> dict:
    """Every airborne vehicle holds or lands (vehicle.on_exit) before the link closes: a closed link
    alone leaves PX4 to lose offboard and fly RTL, ArduCopter to brake on GUID_TIMEOUT in GUIDED."""
    from uav_agent.vehicles import fleet

    done = fleet.hand_back_all(vehicles, how)
    what = sorted(set(done.values()))
    print(f"{ident}: vehicles handed back ({how}): " + ", ".join(
        f"{sum(1 for x in done.values() if x == w)} {w}" for w in what), file=sys.stderr, flush=True)
    return {str(n): w for n, w in done.items()}


def _watch_air(bus, run: str, prefix: str):
    """A callable: is the channel emulator's liveliness token up (as this session sees it)?  Up until a DELETE."""
    import zenoh

    up = {"air": True}

    def cb(sample):
        try:
            up["air"] = sample.kind != zenoh.SampleKind.DELETE
        except Exception:   # noqa: BLE001 - never raise into zenoh
            pass

    bus._subs.append(bus.session.liveliness().declare_subscriber(keys.alive(run, "air", "air", prefix), cb,
                                                                 history=True))
    return lambda: up["air"]


def run(args) -> int:
    from isac_ota.config import ConfigError
    from isac_ota.protocol.frames import Log
    from uav_agent.agent import AgentCore
    from isac_ota.runtime.role import parse_ids
    from uav_agent.supervisor import SupervisedVehicle, VehicleSupervisor
    from uav_agent.vehicles import fleet
    from uav_agent.vehicles.base import VehicleError

    setup_logging(args.log_level)
    sc = role_scenario(args)
    if args.vehicle:
        sc = sc.with_overrides({"vehicle.backend": args.vehicle})
    check_controller(sc, "agent")
    try:
        ids = parse_ids(args.ids, sc.swarm.uavs)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    urls = [u.strip() for u in args.vehicle_urls.split(",")] if args.vehicle_urls else None
    ident = f"agent-{ids[0]}" if len(ids) == 1 else f"agent-{ids[0]}-{ids[-1]}"
    bus = Bus(sc, args.run, ident, listen=args.listen, connect=args.connect)
    r, pre = args.run, sc.emulation.prefix
    for k in keys.subscriptions("agent", r, pre, uavs=ids, process=ident):
        bus.subscribe(k)
    vehicles, servers, tokens = {}, [], {}
    sup = None
    handed = False
    backend = sc.vehicle.backend
    progress = (lambda s: print(s, file=sys.stderr, flush=True)) if backend == "mavlink" else log.info
    try:
        vehicles, servers = fleet.make_vehicles(sc, ids, backend, urls, progress=progress,
                                                   host_servers=getattr(args, "host_vehicles", None))
        t0 = time.monotonic()
        if backend == "integrator":
            for v in vehicles.values():
                v.start(0.0)
        else:
            print(f"{ident}: starting {len(vehicles)} {backend} vehicle(s)", file=sys.stderr, flush=True)
            try:
                fleet.start_all(vehicles, sc.vehicle.start_timeout_s)
            except VehicleError as exc:
                print(f"{ident}: vehicle start failed: {exc}", file=sys.stderr, flush=True)
                return 4
            print(f"{ident}: every vehicle airborne at its start point after "
                  f"{time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
        liveliness = bus.session.liveliness()

        def on_change(n: int, alive: bool) -> None:
            tok = tokens.pop(n, None)
            if tok is not None:
                tok.undeclare()
            if alive:
                tokens[n] = liveliness.declare_token(keys.alive(r, "uav", str(n), pre))
            msg = f"UAV {n} {'rejoined' if alive else 'gone'}"
            print(f"{ident}: {msg}", file=sys.stderr, flush=True)
            try:
                bus.put(Log(r, int(getattr(core, "k", 0)), 0, ident, time.time_ns(),
                            logging.WARNING if not alive else logging.INFO, msg, "uav_agent.supervisor"))
            except Exception:   # noqa: BLE001 - reporting must not break the loop
                log.exception("LOG frame")

        sup = VehicleSupervisor(vehicles, recover_timeout=sc.vehicle.recover_timeout_s, on_change=on_change)
        proxies = {n: SupervisedVehicle(n, v, sup, v.state()) for n, v in vehicles.items()}
        core = AgentCore(sc, r, ids, proxies, ident)
        if sc.emulation.clock == "lockstep":   # hold a period while the channel emulator is gone (AgentCore.poll)
            core.air_alive = _watch_air(bus, r, pre)
        for n in ids:
            tokens[n] = liveliness.declare_token(keys.alive(r, "uav", str(n), pre))
        warm_up_role(sc, "agent", getattr(args, "warm_up", None))      # real time: first-call costs before t0, not in period 0
        bus.alive("agent", ident)
        loop = ProcessLoop(bus, core)
        rc = loop.run()
        core.stats.update({**sup.stats, "uavs_gone": sorted(sup.gone),
                           "vehicle_events": [[round(t, 3), n, what] for t, n, what in sup.events],
                           "clipped": core.clipped_per_uav(),
                           "stale_holds": int(sum(v.stats.get("stale_holds", 0) for v in vehicles.values()
                                                  if hasattr(v, "stats")))})
        if backend != "integrator":          # before the final DIAG: the summary lists what was done
            core.stats["handed_back"] = _hand_back(ident, vehicles, sc.vehicle.on_exit)
            handed = True
        return finish(bus, core, loop, rc)
    finally:
        if sup is not None:
            sup.close()
        if not handed and backend != "integrator" and vehicles:   # Ctrl-C, abort, start failure
            _hand_back(ident, vehicles, sc.vehicle.on_exit)
        for tok in tokens.values():
            try:
                tok.undeclare()
            except Exception:   # noqa: BLE001
                pass
        for v in vehicles.values():
            v.close()
        for s in servers:
            s.close()
        bus.close()
