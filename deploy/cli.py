"""`isac-ota`: one CLI drives every role (mininet style).

Each subcommand lives with the code it runs; this module only maps names to modules, each of which
provides ``add_arguments(parser)`` and ``run(args) -> int``.  Modules are imported lazily so
``isac-ota simulate`` never pays for Zenoh or MAVLink imports.
"""
from __future__ import annotations

from isac_ota.constants import pin_blas_threads

# One BLAS thread, set before numpy loads (why: isac_ota/constants.py).
pin_blas_threads()

import argparse  # noqa: E402
import os  # noqa: E402
import importlib  # noqa: E402
import sys  # noqa: E402

COMMANDS = {
    "simulate": ("deploy.simulate_cmd", "run the whole loop offline in one process"),
    "run": ("deploy.launch", "start recorder, channel emulator, BS and agents as processes and run K periods"),
    "bs": ("bs_controller.main", "the BS controller process"),
    "channel-emulator": ("channel_emulator.main", "the channel emulator process (role id 'air')"),
    "agent": ("uav_agent.main", "a UAV agent process (one UAV or a range)"),
    "record": ("isac_ota.recorder.run", "record every frame of a run to MCAP"),
    "foxglove-live": ("isac_ota.foxglove_live.run", "serve a running run to Foxglove over its WebSocket protocol"),
    "vehicle": ("isac_ota.vehicle_sim.cli", "the built-in MAVLink vehicle (ArduCopter GUIDED subset)"),
    "vehicle-id": ("uav_agent.vehicle_id", "identify a MAVLink vehicle's acceleration response, write a vehicle profile"),
    "figures": ("isac_ota.analysis.figures", "regenerate the paper's Figs. 3 to 9"),
    "replay": ("isac_ota.analysis.replay", "publish a recorded log back onto Zenoh"),
    "rerun-bs": ("isac_ota.analysis.rerun_bs", "re-run the BS algorithm on a log's recorded inputs"),
    "analyze": ("isac_ota.analysis.analyze", "plots, HTML report and JSON summary of MCAP logs"),
    "config": ("deploy.config_cmd", "print the scenario fields, defaults and allowed ranges"),
    "host": ("deploy.host", "start one host's roles of a multi-host deployment (topology TOML)"),
    "start": ("deploy.coordinator", "coordinate a multi-host run: START, collect, STOP, summary (starts no role)"),
    "router": ("deploy.router", "the Zenoh router the hosts meet at (Python router, or zenohd)"),
    "certs": ("deploy.security", "make a test CA and per-process certificates for mutual TLS"),
}
# Older names still accepted, silently (same parser, same behaviour, no warning): scripts keep working.
ALIASES = {"channel-emulator": ("channel",)}


def _warm_up(sc) -> float:
    from deploy.inmemory import warm_up

    return warm_up(sc)


def _host_vehicles(sc, ids) -> list:
    from isac_ota.vehicle_sim.fleet import host_servers

    return host_servers(sc, ids)


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("isac-ota-hil")
    except Exception:  # not installed (run from a source tree)
        return "unknown"


def build_parser(argv=None) -> tuple[argparse.ArgumentParser, object]:
    from isac_ota.runtime.role import HelpFormatter

    parser = argparse.ArgumentParser(prog="isac-ota", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"isac-ota {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = None
    if argv:
        wanted = next((a for a in argv if not a.startswith("-")), None)
    module = None
    for name, (modname, help_) in COMMANDS.items():
        aliases = ALIASES.get(name, ())
        p = sub.add_parser(name, aliases=list(aliases), help=help_, description=help_,
                           formatter_class=HelpFormatter)
        if wanted == name or wanted in aliases:
            module = importlib.import_module(modname)
            module.add_arguments(p)
            p.set_defaults(_module=module)
    return parser, module


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from isac_ota.config import ConfigError

    # The roles depend on nothing above them; what only the whole deployment knows is handed in.
    args.warm_up = _warm_up
    args.host_vehicles = _host_vehicles
    try:
        rc = int(args._module.run(args) or 0)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        return _closed_pipe()
    except ConfigError as exc:
        print(f"isac-ota {args.command}: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"isac-ota {args.command}: interrupted", file=sys.stderr)
        return 130


def _closed_pipe() -> int:
    """The reader went away (``isac-ota config | head``): stop quietly, as a Unix tool killed by
    SIGPIPE does (exit 141), without a traceback or a second error when Python flushes stdout."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141


if __name__ == "__main__":
    sys.exit(main())
