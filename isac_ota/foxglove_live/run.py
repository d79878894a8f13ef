"""The live view process: ``isac-ota foxglove-live --run RUN [--port 8765] [...]``.

Serves the run's Foxglove channels on ``ws://HOST:PORT`` (loopback by default) until SIGINT,
SIGTERM, a CONTROL STOP (``ctl/all`` or ``ctl/foxglove``) or ``--duration``.  Exit 0 after a clean
stop; 2 on a usage error (bad run id, port in use, Zenoh cannot open).
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

from isac_ota.protocol import Command, Kind, keys
from isac_ota.runtime.session import add_session_arguments, config_from_args

log = logging.getLogger("foxglove_live")
DEFAULT_PORT = 8765   # Foxglove's default for a WebSocket connection


def add_arguments(p: argparse.ArgumentParser) -> None:
    from isac_ota.runtime.role import connect_arguments

    p.add_argument("--run", metavar="ID", help="run id (the <run> of the key space; required)")
    p.add_argument("--run-id", dest="run", help=argparse.SUPPRESS)
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (loopback by default)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (0: any free port)")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix")
    connect_arguments(p)
    add_session_arguments(p)
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file")
    p.add_argument("--config", metavar="FILE", help="scenario (TOML or JSON): places the BS and the sensed object")
    p.add_argument("--id", dest="ident", default="0", help="id in alive/foxglove/<id>")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--log-level", default="INFO", help="Python logging level")


def run(args) -> int:
    from isac_ota.runtime.role import watcher_start

    ok, scenario = watcher_start(args, "foxglove-live")
    if not ok:
        return 2
    import zenoh

    from .live import LiveView

    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = zenoh.open(config_from_args(args, "foxglove"))
    except Exception as exc:  # bad endpoint, port in use
        print(f"isac-ota foxglove-live: cannot open Zenoh session: {exc}", file=sys.stderr)
        return 2
    ctl_sub = None
    try:
        view = LiveView(session, args.run, scenario, host=args.host, port=args.port, prefix=args.prefix,
                        ident=args.ident)
        try:
            view.start()
        except Exception as exc:  # the port is taken, the host is not an address here
            print(f"isac-ota foxglove-live: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 2

        def _ctl(sample):
            from isac_ota.protocol import decode
            try:
                f = decode(Kind.CONTROL, sample.payload.to_bytes())
            except Exception:
                return
            target = str(sample.key_expr).rsplit("/", 1)[-1]
            if f.command == Command.STOP and target in ("all", "foxglove", args.ident):
                stop.set()

        ctl_sub = session.declare_subscriber(keys.ctl_all(args.run, args.prefix), _ctl)
        print(json.dumps({"foxglove_ws": f"ws://{args.host}:{view.port}", "run": args.run}), flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                stop.wait(0.1)
        finally:
            view.close()
        log.info("sent %d Foxglove messages from %d frames (%d rejected)", view.messages, view.frames,
                 view.rejects.total)
    finally:
        if ctl_sub is not None:
            ctl_sub.undeclare()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def main(argv=None) -> int:
    from isac_ota.runtime.role import HelpFormatter

    parser = argparse.ArgumentParser(prog="isac-ota foxglove-live", description=__doc__.splitlines()[0],
                                     formatter_class=HelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
