"""What every role process shares around its core: its command-line options, its scenario, logging,
the checks before it starts, the warm-up, and the final DIAG it publishes when it stops."""
from __future__ import annotations

import argparse
import json
import logging
import sys


LAUNCHER_ENV = "ISAC_OTA_LAUNCHER_PID"   # set by `isac-ota run` on its children (deploy/launch.py)


def launcher_gone() -> bool:
    """A child of `isac-ota run` whose launcher is gone (its parent changed): it must stop.  A role
    started on its own (ssh, a script that exits) has no launcher and is never 'orphaned'."""
    import os

    pid = os.environ.get(LAUNCHER_ENV)
    if not pid or not pid.isdigit():
        return False
    return os.getppid() != int(pid)
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows each option's default, except where there is nothing to show: no default
    (None: the scenario's value applies), an on/off flag, or a help text that already names it."""

    def _get_help_string(self, action):
        h = action.help or ""
        if (action.default is None or isinstance(action.default, bool) or action.default == []
                or action.default is argparse.SUPPRESS or "default" in h or action.nargs == 0):
            return h
        return super()._get_help_string(action)


def endpoint_list(text: str) -> list[str]:
    """An option value of Zenoh endpoints: ``tcp/127.0.0.1:7447,tcp/10.0.0.2:7447`` -> a list.  Every
    ``--connect`` / ``--listen`` takes a comma list and may be repeated (``action="extend"``)."""
    eps = [e.strip() for e in str(text).split(",") if e.strip()]
    if not eps:
        import argparse
        raise argparse.ArgumentTypeError(f"no endpoint in {text!r}")
    return eps


def role_arguments(p) -> None:
    """Options every role shares: run id, endpoints, the scenario as a JSON file."""
    g = p.add_argument_group("emulation")
    g.add_argument("--run", default="run", metavar="ID", help="run id (key space <prefix>/<run>/...)")
    g.add_argument("--run-id", dest="run", help=argparse.SUPPRESS)   # the old spelling of `isac-ota run`
    g.add_argument("--scenario-json", metavar="FILE", help="the whole scenario as JSON (the launcher writes it)")
    connect_arguments(g)
    g.add_argument("--clock", choices=("lockstep", "realtime"), help="clock mode (default: the scenario's)")
    g.add_argument("--log-level", default="WARNING", help="Python logging level of this process")


def connect_arguments(g, listen_help: str = "Zenoh endpoints to listen on, comma-separated (repeatable; "
                                           "default tcp/127.0.0.1:0)") -> None:
    """``--connect`` / ``--listen``: the same words on every command (a comma list, repeatable)."""
    g.add_argument("--connect", type=endpoint_list, action="extend", default=None, metavar="ENDPOINTS",
                   help="Zenoh endpoints to connect to, comma-separated, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", type=endpoint_list, action="extend", default=None, metavar="ENDPOINTS",
                   help=listen_help)


def role_scenario(args):
    """The scenario of a role: --scenario-json (from the launcher) or the usual scenario flags."""
    from isac_ota.config import Scenario

    from isac_ota.runtime.scenario_args import scenario_from_args

    if getattr(args, "scenario_json", None):
        with open(args.scenario_json) as fh:
            sc = Scenario.from_dict(json.load(fh))
        extra = {}
    else:
        sc = scenario_from_args(args)
        extra = {}
    if getattr(args, "clock", None):
        extra["emulation.clock"] = args.clock
    return sc.with_overrides(extra) if extra else sc


def watcher_start(args, prog: str, *, tag: str | None = None, validate: bool = True) -> tuple[bool, dict | None]:
    """The start of a process that watches a run (``record``, ``foxglove-live``): logging tagged with
    ``tag`` (default ``prog``), the required ``--run`` (checked here, not by argparse, so the hidden --run-id spelling also
    counts), its key root, and the ``--config`` scenario (``load_scenario_file``).  (False, None) after
    printing ``isac-ota <prog>: <error>`` on stderr (the caller exits 2); else (True, scenario or None)."""
    from isac_ota.protocol import keys
    from isac_ota.runtime.scenario_args import load_scenario_file

    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format=f"%(asctime)s {tag or prog} %(levelname)s %(message)s")
    if not args.run:
        print(f"isac-ota {prog}: --run ID is required", file=sys.stderr)
        return False, None
    try:
        keys.root(args.run, args.prefix)
        return True, load_scenario_file(args.config, validate=validate)
    except (ValueError, OSError) as exc:   # ConfigError is a ValueError
        print(f"isac-ota {prog}: {exc}", file=sys.stderr)
        return False, None


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def check_controller(scenario, role: str) -> None:
    from isac_ota.config import ConfigError

    if scenario.controller.kind != "isac-ota":
        raise ConfigError(f"controller.kind = {scenario.controller.kind!r}: the distributed emulation runs "
                          "the ISAC-OTA loop only (the baselines lqr/mpc/txpower-ota exchange no frames "
                          "over the air); use `isac-ota simulate --controller ...` for them")


def parse_ids(text: str, n_uavs: int) -> list[int]:
    """'0-9', '3', '0,2,5-7' or 'all' -> sorted UAV indices, each in [0, N)."""
    if text in (None, "", "all"):
        return list(range(n_uavs))
    ids: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = part.split("-", 1)
            ids.update(range(int(lo), int(hi) + 1))
        elif part:
            ids.add(int(part))
    bad = [i for i in ids if not 0 <= i < n_uavs]
    if bad or not ids:
        raise ValueError(f"UAV ids {text!r} must be in [0, {n_uavs}) (got {sorted(bad) or 'none'})")
    return sorted(ids)


def warm_up_role(sc, role: str, warm_up=None) -> None:
    """Real-time runs only: run ``warm_up(sc)`` (the whole loop in memory for two periods; the CLI
    hands the in-memory deployment in, ``deploy.inmemory.warm_up``) before the role announces itself
    (the launcher waits for every role's liveliness, so the warm-up is off the schedule).  A failure
    is logged, never fatal: the run then pays the first-call costs in its first periods."""
    if sc.emulation.clock != "realtime" or warm_up is None:
        return
    log = logging.getLogger(f"isac_ota.{role}")
    try:
        log.info("warm-up: %.0f ms", 1e3 * warm_up(sc))
    except Exception:   # noqa: BLE001 - the warm-up is an optimisation, the run goes on without it
        log.exception("warm-up failed (the first periods pay the first-call costs)")


def finish(bus, core, loop, rc: int) -> int:
    """Publish the process's final DIAG (totals, rejects) and close."""
    from isac_ota.protocol.frames import Diag

    stats = dict(core.stats)
    report = {"final": True, "stats": stats, "rejects": bus.rejects.as_dict(),
              "rejects_total": bus.rejects.total, "errors": loop.errors, "stopped_by": loop.stopped_by,
              "config_rejected": getattr(loop, "config_rejected", 0),
              "received": bus.received, "sent": bus.sent,
              # decoded frames vs those the loop handed to the core: a gap is a frame dropped unhandled;
              # frames still queued (undecoded) when the process stopped are counted apart
              "handled": getattr(loop, "handled", None), "unhandled": bus.received - getattr(loop, "handled", 0),
              "queued_at_exit": bus.inbox.qsize() if hasattr(bus, "inbox") else None,
              "loop": loop.timing.report() if hasattr(loop, "timing") else {}, "t0": getattr(core, "t0", None),
              "clock": getattr(bus, "clock", None),
              "latency": bus.latency_report() if hasattr(bus, "latency_report") else {}}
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
