"""`isac-ota channel`: the channel emulator process (the air). A thin loop around AirCore."""
from __future__ import annotations

import json
import sys

from deploy.scenario_args import add_scenario_arguments
from deploy.warmup import warm_up_role
from deploy.zenoh_session import Bus, ProcessLoop, role_arguments, role_scenario, setup_logging
from isac_ota.protocol import keys


def add_arguments(p):
    add_scenario_arguments(p)
    role_arguments(p)
    p.add_argument("--ul-loss", type=float, help="loss of a whole uplink slot at the BS")
    p.add_argument("--dl-loss", type=float, help="loss of a UAV's downlink sample")
    p.add_argument("--latency-ms", type=float)
    p.add_argument("--jitter-ms", type=float)


def emulation_overrides(args) -> dict:
    return {f"emulation.{k}": getattr(args, k, None) for k in ("ul_loss", "dl_loss", "latency_ms", "jitter_ms")}


def check_controller(scenario, role: str) -> None:
    from isac_ota.config import ConfigError

    if scenario.controller.kind != "isac-ota":
        raise ConfigError(f"controller.kind = {scenario.controller.kind!r}: the distributed emulation runs "
                          "the ISAC-OTA loop only (the baselines lqr/mpc/txpower-ota exchange no frames "
                          "over the air); use `isac-ota simulate --controller ...` for them")


def run(args) -> int:
    setup_logging(args.log_level)
    sc = role_scenario(args).with_overrides(emulation_overrides(args))
    check_controller(sc, "channel")
    from channel_emulator.core import AirCore

    bus = Bus(sc, args.run, "air", listen=args.listen, connect=args.connect)
    r, pre = args.run, sc.emulation.prefix
    for k in (keys.ul_tx_all(r, pre), keys.ul_radar(r, pre), keys.dl_tx(r, pre), keys.pose_all(r, pre),
              keys.ctl_all(r, pre), keys.ul_txb_all(r, pre), keys.dl_txb(r, pre), keys.pose_batch_all(r, pre)):
        bus.subscribe(k)
    try:
        core = AirCore(sc, r, "air")

        def on_config(cfg):
            core.imp.update(cfg.get("emulation", cfg))

        warm_up_role(sc, "air")      # real time: first-call costs before t0, not in period 0
        bus.alive("air", "air")
        loop = ProcessLoop(bus, core, on_config=on_config)
        rc = loop.run()
        return finish(bus, core, loop, rc)
    finally:
        bus.close()


def finish(bus, core, loop, rc: int) -> int:
    """Publish the process's final DIAG (totals, rejects) and close."""
    from isac_ota.protocol.frames import Diag

    stats = dict(core.stats)
    report = {"final": True, "stats": stats, "rejects": bus.rejects.as_dict(),
              "rejects_total": bus.rejects.total, "errors": loop.errors, "stopped_by": loop.stopped_by,
              "received": bus.received, "sent": bus.sent,
              "loop": loop.timing.report() if hasattr(loop, "timing") else {}, "t0": getattr(core, "t0", None)}
    try:
        period = min(int(getattr(core, "k", 0)), 10_000_000)
        bus.put(Diag(bus.run, period, 0, bus.sender, 0, extra=report))
        import time
        time.sleep(0.2)
    except Exception:
        pass
    print(json.dumps({"process": bus.sender, **report}), file=sys.stderr)
    bus.close()
    return rc
