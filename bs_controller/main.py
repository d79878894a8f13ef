"""`isac-ota bs`: the BS controller process. A thin loop around BSCore."""
from __future__ import annotations

from isac_ota.runtime.scenario_args import add_scenario_arguments
from isac_ota.runtime.bus import Bus
from isac_ota.runtime.loop import ProcessLoop
from isac_ota.runtime.role import check_controller, finish, role_arguments, role_scenario, setup_logging, warm_up_role
from isac_ota.protocol import keys


def add_arguments(p):
    add_scenario_arguments(p)
    role_arguments(p)


def run(args) -> int:

    setup_logging(args.log_level)
    sc = role_scenario(args)
    check_controller(sc, "bs")
    from bs_controller.core import BSCore

    bus = Bus(sc, args.run, "bs", listen=args.listen, connect=args.connect)
    r, pre = args.run, sc.emulation.prefix
    for k in keys.subscriptions("bs", r, pre):
        bus.subscribe(k)
    try:
        core = BSCore(sc, r, "bs")
        if sc.downlink.mode == "sca":  # import the solver before the first period, not inside it
            from isac_ota.math import downlink  # noqa: F401
        _watch_uavs(bus, core, r, pre)
        warm_up_role(sc, "bs", getattr(args, "warm_up", None))      # real time: first-call costs before t0, not in period 0
        bus.alive("bs", "bs")
        loop = ProcessLoop(bus, core)
        rc = loop.run()
        return finish(bus, core, loop, rc)
    finally:
        bus.close()


def _watch_uavs(bus, core, run: str, prefix: str) -> None:
    """The agents' per-UAV liveliness tokens alive/uav/<n>: a UAV whose vehicle is gone (heartbeat /
    link lost) drops its token, a recovered one re-declares it. Logged and counted (final DIAG
    stats uav_gone_events / uavs_gone); the run itself keeps going (the agent keeps the UAV's frames
    flowing with its last known state)."""
    import logging

    import zenoh

    log = logging.getLogger("bs_controller")
    root = keys.alive_all(run, "uav", prefix)[:-1]
    core.stats.setdefault("uav_gone_events", 0)
    gone: set = set()
    seen: set = set()

    def cb(sample):
        try:
            n = int(str(sample.key_expr)[len(root):])
            if sample.kind == zenoh.SampleKind.DELETE:
                if n in seen and n not in gone and not getattr(core, "done", False):
                    gone.add(n)
                    core.stats["uav_gone_events"] += 1
                    log.warning("UAV %d gone (liveliness token dropped)", n)
            else:
                seen.add(n)
                if n in gone:
                    gone.discard(n)
                    log.warning("UAV %d back", n)
            core.stats["uavs_gone"] = sorted(gone)
        except Exception:   # never raise into zenoh
            pass

    bus._subs.append(bus.session.liveliness().declare_subscriber(keys.alive_all(run, "uav", prefix), cb,
                                                                 history=True))

