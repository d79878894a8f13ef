"""CLI of the built-in MAVLink vehicle: ``isac-ota vehicle ...`` (or ``python -m isac_ota.vehicle_sim ...``).

    isac-ota vehicle --listen tcpin:127.0.0.1:5760 --sysid 1 --home 0,0,0 [--lockstep]
    isac-ota vehicle -I 2            # like SITL -I 2: tcpin:127.0.0.1:5780, sysid 3
    isac-ota vehicle --profile arducopter --boot autopilot --ekf-delay 41   # ArduCopter SITL as measured
    isac-ota vehicle --profile px4 --listen udpin:127.0.0.1:14540           # PX4 SIH as measured
    isac-ota vehicle --profile my-vehicle.toml   # a profile written by `isac-ota vehicle-id`
    isac-ota vehicle --fleet --scenario-json s.json --ids 0-9 --urls-out urls.json [--fault restart:3:8]
                                     # host mode: one server per UAV of the scenario on free loopback
                                     # ports (what `isac-ota run` starts for vehicle.backend = builtin)
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading

from .model import ModelParams
from .server import ServerOptions, VehicleServer


def _vec3(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected x,y,z, got {text!r}")
    return tuple(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", default=None,
                   help="pymavlink connection string to serve on (default tcpin:127.0.0.1:5760+10*I); "
                        "e.g. udpin:127.0.0.1:14550 or udpout:127.0.0.1:14540 (PX4-like)")
    p.add_argument("-I", "--instance", type=int, default=0,
                   help="SITL-like instance number: port 5760+10*I and sysid I+1 unless given")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default I+1)")
    p.add_argument("--home", type=_vec3, default=(0.0, 0.0, 0.0),
                   help="swarm-frame (east,north,up m) position of this vehicle's home/local origin; "
                        "the agent's --offset for this vehicle must be the same")
    p.add_argument("--lockstep", action="store_true",
                   help="advance physics only on MAV_CMD_USER_1 steps from the agent (deterministic)")
    p.add_argument("--profile", default=None, metavar="NAME|FILE",
                   help="vehicle profile: arducopter, px4, ideal or a TOML file (docs/model.md 'Built-in "
                        "vehicle profiles'); sets the response, limits, timeouts and the autopilot flavour. "
                        "Without it: the pre-profile model (tau 0.3 s, 5 m/s^2, 15 m/s)")
    p.add_argument("--boot", choices=["simple", "autopilot"], default="simple",
                   help="with --profile: simple boot, or the profile's autopilot boot (ArduCopter: mode "
                        "reset at 'ArduPilot Ready', position only once the EKF uses GPS, auto-disarm ...)")
    p.add_argument("--autopilot", choices=["ardupilot", "px4"], default=None,
                   help="protocol flavour: ArduCopter GUIDED (default) or PX4 OFFBOARD (default: the profile's)")
    p.add_argument("--ekf-delay", type=float, default=None,
                   help="seconds after start before arming is accepted / the EKF uses GPS (default 1; "
                        "--profile with --boot autopilot: the profile's, ArduCopter SITL 41 s)")
    p.add_argument("--tau", type=float, default=None, help="acceleration response time constant [s] (default 0.3)")
    p.add_argument("--drag", type=float, default=None, help="linear drag [1/s] (0: double integrator)")
    p.add_argument("--guid-timeout", type=float, default=None,
                   help="brake when setpoints stop for this long [s] (default 3, PX4 flavour 1)")
    p.add_argument("--accel-max", type=float, default=None, help="acceleration limit [m/s^2] (default 5)")
    p.add_argument("--refuse-arm", action="store_true", help="fault: always refuse arming")
    p.add_argument("--reject-guided", action="store_true", help="fault: refuse GUIDED/OFFBOARD")
    p.add_argument("--ignore-commands", action="store_true", help="fault: never send COMMAND_ACK")
    p.add_argument("--silence-after", type=float, default=None,
                   help="fault: stop all output (heartbeat loss) after this many seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="log every MAVLink message")
    h = p.add_argument_group("host mode (--fleet): several vehicles of a scenario in one process")
    h.add_argument("--fleet", action="store_true",
                   help="serve one built-in vehicle per UAV of --ids, configured from the scenario's "
                        "[vehicle] section (homes, sysids, tau, drag, limits) and clock (lockstep)")
    h.add_argument("--scenario-json", metavar="FILE", help="host mode: the scenario (as the launcher writes it)")
    h.add_argument("--ids", default="all", metavar="RANGE", help="host mode: UAVs to serve, e.g. 0-9")
    h.add_argument("--host", default="127.0.0.1", help="host mode: address to listen on (port: free)")
    h.add_argument("--urls-out", metavar="FILE",
                   help="host mode: write {uav: agent connection string} JSON here once serving")
    h.add_argument("--stats-out", metavar="FILE",
                   help="host mode: at exit write {uav: MAVLink signing counts} JSON here (vehicle.signing on)")
    h.add_argument("--loop", action="store_true",
                   help="host mode: one event loop stepping every vehicle together (fleetloop.py; half "
                        "the CPU at N=50, benchmarks/vehicle_fleet.py; the default)")
    h.add_argument("--threads", action="store_true", help="host mode: one thread per vehicle (before the loop)")
    h.add_argument("--fault", action="append", default=[], metavar="KIND:UAV:T",
                   help="host mode fault drill (repeatable): silence:UAV:T (heartbeat loss) or "
                        "restart:UAV:T (reboot on the same port, on the ground), at T s of that "
                        "vehicle's clock (lockstep: simulated time since boot; else wall time)")


def build_server(args) -> VehicleServer:
    listen = args.listen or f"tcpin:127.0.0.1:{5760 + 10 * args.instance}"
    sysid = args.sysid if args.sysid is not None else args.instance + 1
    explicit = {k: v for k, v in (("tau", args.tau), ("drag", args.drag), ("accel_max_xy", args.accel_max),
                                  ("accel_max_z", args.accel_max), ("guid_timeout", args.guid_timeout))
                if v is not None}
    faults = dict(refuse_arm=args.refuse_arm, reject_guided=args.reject_guided,
                  ignore_commands=args.ignore_commands, silence_after=args.silence_after,
                  verbose=args.verbose)
    if args.profile:
        from isac_ota.vehicle_profile import ProfileError, load

        try:
            prof = load(args.profile)
        except ProfileError as exc:
            raise SystemExit(f"isac-ota vehicle: {exc}")
        ekf = args.ekf_delay if args.ekf_delay is not None else (None if args.boot == "autopilot" else 1.0)
        opt = ServerOptions.from_profile(prof, boot=args.boot, ekf_delay=ekf, **faults)
        if args.autopilot:
            opt.autopilot = args.autopilot
        opt.model = dataclasses.replace(opt.model, **explicit)
    else:
        mp = dict(tau=0.3, drag=0.0, accel_max_xy=5.0, accel_max_z=5.0)
        mp.update(explicit)
        opt = ServerOptions(autopilot=args.autopilot or "ardupilot",
                            ekf_ready_delay=1.0 if args.ekf_delay is None else args.ekf_delay,
                            model=ModelParams(**mp), **faults)
    return VehicleServer(listen, sysid=sysid, home=args.home, lockstep=args.lockstep, options=opt)


def parse_faults(items) -> list[tuple[str, int, float]]:
    out = []
    for item in items or []:
        try:
            kind, uav, t = item.split(":")
            if kind not in ("silence", "restart"):
                raise ValueError
            out.append((kind, int(uav), float(t)))
        except ValueError:
            raise SystemExit(f"isac-ota vehicle: --fault expects silence|restart:UAV:T, got {item!r}")
    return out


def _clock(srv) -> float:
    return srv.model.t if srv.lockstep else srv._elapsed()


def run_fleet(args) -> int:
    """Host mode: one VehicleServer per UAV of --ids, faults on schedule, until SIGTERM/SIGINT."""
    import json
    import os

    from isac_ota.config import Scenario
    from isac_ota import fleet as swarm
    from isac_ota.runtime.role import parse_ids

    from . import fleet

    if not args.scenario_json:
        raise SystemExit("isac-ota vehicle --fleet needs --scenario-json")
    with open(args.scenario_json) as fh:
        sc = Scenario.from_dict(json.load(fh))
    ids = parse_ids(args.ids, sc.swarm.uavs)
    faults = [f for f in parse_faults(args.fault) if f[1] in ids]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, lambda *_: stop.set())
        except ValueError:
            pass
    from .fleetloop import FleetLoop

    # one event loop is the default (half the CPU of a thread per vehicle at N = 50); it lost lockstep
    # ACKs at load 45-60 only with the old 0.25 s ACK wait (now 1 s, isac_ota.fleet.command_timeout)
    use_loop = not getattr(args, "threads", False)
    servers = dict(zip(ids, fleet.host_servers(sc, ids, listen=f"tcpin:{args.host}:0", start=not use_loop)))
    loop = FleetLoop(list(servers.values())).start() if use_loop else None
    urls = {str(n): s.url for n, s in servers.items()}
    if args.urls_out:
        tmp = args.urls_out + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(urls, fh)
        os.replace(tmp, args.urls_out)
    print(f"vehicle host: {len(servers)} built-in vehicle(s) ({'lockstep' if swarm.lockstep(sc) else 'real time'}, "
          f"{'one event loop' if use_loop else 'a thread each'}) "
          f"{json.dumps(urls)}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.02):
            for f in list(faults):
                kind, n, t = f
                srv = servers[n]
                if _clock(srv) < t:
                    continue
                faults.remove(f)
                if kind == "silence":
                    srv.go_silent()
                    print(f"vehicle host: UAV {n} (sysid {srv.sysid}) silent from t={_clock(srv):.2f} s",
                          file=sys.stderr, flush=True)
                else:
                    host, port = srv.address

                    def reboot(srv=srv, host=host, port=port):
                        if loop is not None:
                            loop.remove(srv)
                        srv.close()
                        new = VehicleServer(f"tcpin:{host}:{port}", sysid=srv.sysid, home=srv.home,
                                            lockstep=srv.lockstep, options=fleet.server_options(sc))
                        if loop is not None:
                            loop.add(new)
                            return new
                        return new.start()
                    servers[n] = loop.call(reboot) if loop is not None else reboot()
                    print(f"vehicle host: UAV {n} (sysid {srv.sysid}) restarted at t={t:.2f} s on "
                          f"{host}:{port}", file=sys.stderr, flush=True)
    finally:
        if loop is not None:
            loop.close()
        for srv in servers.values():
            srv.close()
        _report_signing(servers, getattr(args, "stats_out", None))
    return 0


def _report_signing(servers: dict, path: str | None) -> None:
    """Signing on: each vehicle's count of ignored (unsigned / wrongly signed) messages, on stderr
    and in ``path`` (the launcher adds it to the run's summary)."""
    import json
    import os

    stats = {str(n): s.signing_stats() for n, s in servers.items() if s.signing_stats() is not None}
    if not stats:
        return
    bad = {n: st["rejected"] for n, st in stats.items() if st["rejected"]}
    print(f"vehicle host: MAVLink signing: {sum(st['rejected'] for st in stats.values())} messages ignored "
          f"(unsigned or wrongly signed), {sum(st['rejected_setpoints'] for st in stats.values())} of them "
          f"setpoints" + (f"; by UAV {bad}" if bad else ""), file=sys.stderr, flush=True)
    if path:
        tmp = path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(stats, fh)
        os.replace(tmp, path)


def run(args) -> int:
    if getattr(args, "fleet", False):
        return run_fleet(args)
    srv = build_server(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, lambda *_: stop.set())
        except ValueError:      # not the main thread
            pass
    srv.start()
    try:
        url = srv.url
    except ValueError:
        url = "(see --listen)"
    print(f"vehicle sysid {srv.sysid} ({srv.opt.autopilot}{', profile ' + args.profile if args.profile else ''}{', lockstep' if args.lockstep else ''}) "
          f"serving MAVLink on {srv.listen}; agent connection string: {url}; home {tuple(float(x) for x in srv.home)}",
          file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        srv.close()
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="isac-ota vehicle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
