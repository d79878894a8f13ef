"""The recorder process: ``isac-ota record --run RUN --out LOG.mcap [...]`` or ``python -m isac_ota.recorder.run``.

Exit: 0 after a clean stop (SIGINT, SIGTERM, a CONTROL STOP frame, ``--duration`` elapsed, or -
started by ``isac-ota run`` - its launcher gone) with a complete MCAP file; 2 on a usage /
configuration error or an existing ``--out`` (a log is never overwritten); 5 when writing the
file failed (a full disk: said at once, the frames after it counted as not recorded).
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

from isac_ota.protocol import keys
from isac_ota.runtime.session import add_session_arguments, config_from_args

log = logging.getLogger("recorder")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from isac_ota.runtime.role import connect_arguments

    parser.add_argument("--run", metavar="ID", help="run id (the <run> of the key space; required)")
    parser.add_argument("--run-id", dest="run", help=argparse.SUPPRESS)
    parser.add_argument("--out", required=True, metavar="LOG.mcap", help="MCAP file to write")
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix")
    connect_arguments(parser)
    add_session_arguments(parser)
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config file")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="scenario (TOML or JSON) to store as the run_config metadata")
    parser.add_argument("--id", dest="ident", default="0", help="recorder id in alive/recorder/<id>")
    parser.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                        help="cut and flush a chunk at least this often (default 0.5 s)")
    parser.add_argument("--chunk-size", type=int, default=1024 * 1024, metavar="BYTES",
                        help="MCAP chunk size (default 1 MiB; benchmarks/recorder_cost.py)")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="lz4",
                        help="chunk compression (default lz4: a third of zstd's CPU for ~8 %% more bytes)")
    parser.add_argument("--linger", type=float, default=0.2, metavar="S",
                        help="keep recording this long after a CONTROL STOP (seconds)")
    parser.add_argument("--no-foxglove", dest="foxglove", action="store_false",
                        help="leave out the Foxglove channels derived from the frames (scene, poses, logs, "
                             "per-UAV error; isac_ota/mcaplog/foxglove.py), as `isac-ota run --no-foxglove`")
    parser.add_argument("--foxglove", dest="foxglove", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--foxglove-hz", type=positive_rate, default=None, metavar="HZ",
                        help=f"the swarm's Foxglove channels (scene, poses, per-UAV error) at this rate, at most one "
                             f"a period (default: {FOXGLOVE_HZ_REALTIME:g} for a real-time scenario, a viewer's rate: "
                             "deriving every period cost ~1.3 ms of CPU a period at N = 50, CPU a real-time run on 2 "
                             "cores needs; every period in lockstep); the frames are all recorded whatever this says")
    parser.add_argument("--log-level", default="INFO", help="Python logging level")


FOXGLOVE_HZ_REALTIME = 10.0


def foxglove_hz(given: float | None, scenario) -> float | None:
    """The swarm's Foxglove rate: ``given``, else FOXGLOVE_HZ_REALTIME for a real-time scenario (a dict, as the
    launcher's scenario.json), else None (every period)."""
    if given is not None:
        return given
    em = _emulation(scenario)
    return FOXGLOVE_HZ_REALTIME if isinstance(em, dict) and em.get("clock") == "realtime" else None


def _emulation(scenario):
    """The scenario dict's emulation section (None without one)."""
    return scenario.get("emulation") if isinstance(scenario, dict) else None


def positive_rate(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a rate in Hz") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r}: a rate > 0 Hz")
    return v


def run(args) -> int:
    from isac_ota.runtime.role import watcher_start

    # a JSON scenario is stored as given (the launcher's scenario.json), not re-validated
    ok, scenario = watcher_start(args, "record", tag="recorder", validate=False)
    if not ok:
        return 2
    import zenoh

    from .recorder import Recorder

    stop = threading.Event()

    def _signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, _signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = zenoh.open(config_from_args(args, "recorder", _emulation(scenario)))
    except Exception as exc:  # zenoh.ZError: bad endpoint, port in use
        print(f"isac-ota record: cannot open Zenoh session: {exc}", file=sys.stderr)
        return 2
    try:
        rec = Recorder(session, args.run, args.out, scenario, prefix=args.prefix, ident=args.ident,
                       flush_interval=args.flush_interval, chunk_size=args.chunk_size,
                       compression=args.compression, linger=args.linger,
                       foxglove=getattr(args, "foxglove", False), foxglove_hz=foxglove_hz(args.foxglove_hz, scenario))
        try:
            rec.start()
        except FileExistsError as exc:
            print(f"isac-ota record: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"isac-ota record: cannot write {args.out}: {exc}", file=sys.stderr)
            return 2
        from isac_ota.runtime.role import launcher_gone

        deadline = None if args.duration is None else time.monotonic() + args.duration
        next_check = time.monotonic() + 1.0
        try:
            while not stop.is_set() and not rec.stop_requested.is_set():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if now >= next_check:   # a child of `isac-ota run` stops with its launcher
                    next_check = now + 1.0
                    if launcher_gone():
                        log.warning("launcher gone: stopping")
                        break
                stop.wait(0.05)
        finally:
            rec.close()
        print(json.dumps({"mcap": args.out, "messages": rec.messages, "channels": len(rec.counts),
                          "rejects": rec.rejects.total, "not_recorded": rec.not_recorded,
                          "write_error": rec.write_error}), flush=True)
        if rec.write_error:
            return 5
    finally:
        # the file is complete: a Zenoh session that does not close (seen on a machine at load ~40:
        # the recorder SIGKILLed 30 s after writing its footer) must not cost the exit code
        closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
        closer.start()
        closer.join(5.0)
        for s, h in old.items():
            signal.signal(s, h)
        if closer.is_alive():
            log.warning("Zenoh session did not close in 5 s; exiting without it")
            import os
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(5 if getattr(locals().get("rec"), "write_error", None) else 0)
    return 0


def main(argv=None) -> int:
    from isac_ota.runtime.role import HelpFormatter

    parser = argparse.ArgumentParser(prog="isac-ota record", description="record a run to MCAP",
                                     formatter_class=HelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
