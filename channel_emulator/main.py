"""`isac-ota channel-emulator` (alias `channel`): the channel emulator process, role id ``air``. A thin loop around
ChannelEmulatorCore."""
from __future__ import annotations


from isac_ota.runtime.scenario_args import add_scenario_arguments
from isac_ota.runtime.bus import Bus
from isac_ota.runtime.loop import ProcessLoop
from isac_ota.runtime.role import check_controller, finish, role_arguments, role_scenario, setup_logging, warm_up_role
from isac_ota.protocol import keys


def add_arguments(p):
    add_scenario_arguments(p)
    role_arguments(p)
    p.add_argument("--ul-loss", type=float, help="loss of a whole uplink slot at the BS")
    p.add_argument("--dl-loss", type=float, help="loss of a UAV's downlink sample")
    p.add_argument("--latency-ms", type=float, help="fixed one-way latency it adds (ms)")
    p.add_argument("--jitter-ms", type=float, help="uniform latency jitter it adds (ms)")


def emulation_overrides(args) -> dict:
    return {f"emulation.{k}": getattr(args, k, None) for k in ("ul_loss", "dl_loss", "latency_ms", "jitter_ms")}


def run(args) -> int:
    setup_logging(args.log_level)
    sc = role_scenario(args).with_overrides(emulation_overrides(args))
    check_controller(sc, "channel-emulator")
    from channel_emulator.core import ChannelEmulatorCore

    bus = Bus(sc, args.run, "air", listen=args.listen, connect=args.connect)
    r, pre = args.run, sc.emulation.prefix
    for k in keys.subscriptions("air", r, pre):
        bus.subscribe(k)
    try:
        core = ChannelEmulatorCore(sc, r, "air")

        from isac_ota.config import check_emulation_change

        def on_config(cfg):   # checked like the scenario: a bad value is refused (and counted), never applied
            core.imp.update(check_emulation_change(sc, cfg.get("emulation", cfg)))

        warm_up_role(sc, "air", getattr(args, "warm_up", None))      # real time: first-call costs before t0, not in period 0
        bus.alive("air", "air")
        loop = ProcessLoop(bus, core, on_config=on_config)
        rc = loop.run()
        return finish(bus, core, loop, rc)
    finally:
        bus.close()
