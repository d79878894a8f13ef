"""`isac-ota replay LOG.mcap`: publish a recorded log back onto Zenoh, as if the run were live.

Every message is published on its recorded key with its recorded bytes (the frame exactly as the
recorder received it), in file order, at its original timing: message i goes out
``(log_time_i - log_time_0) / speed`` after the first (``--speed 2`` twice as fast, ``--fast`` as
fast as possible: congestion control BLOCK, so nothing is dropped).  A live BS, recorder or any
subscriber of ``<prefix>/<run>/**`` sees it as a live run.

* ``--run NEW``: keys are rewritten to ``<prefix>/NEW/...`` and each frame's header.run with them
  (the frame is re-sealed: its CRC trailer recomputed; every other byte unchanged), so a replay
  does not collide with the original run id and passes the receivers' key/run checks.
* ``--restamp``: header.t_send_ns set to the replay's send time (also re-sealed).
* ``--topics PATTERN``: only topics matching a glob, either the whole key
  (``isac/run1/pose/*``) or the part after ``<prefix>/<run>/`` (``pose/*``, ``dl/**``); repeatable.
  ``--kinds POSE,DIAG``: only those kinds.  ``--no-control``: leave out CONTROL frames (a replayed
  STOP would stop the receiving recorder).
* ``--wait ROLE``: before starting, wait until a process of that role is alive in the target run
  (its liveliness token ``alive/<role>/*``), e.g. ``--wait recorder``; repeatable.
* The replay declares its own token ``alive/replay/<id>``.  Progress bar on stderr.

A damaged or truncated log is replayed up to the damage (stderr names the offset; exit 1).
"""
from __future__ import annotations

import argparse
import fnmatch
import sys
import time

from isac_ota.protocol import Kind, keys, message_class, seal

_TRAILER = 6


def add_arguments(p) -> None:
    from isac_ota.runtime.role import ZENOH_LISTEN, connect_arguments, multicast_arguments

    p.add_argument("log", metavar="LOG.mcap", help="the log to publish")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, metavar="X", help="time scale (1: real time)")
    g.add_argument("--fast", action="store_true", help="as fast as possible (no pacing)")
    p.add_argument("--topics", action="append", default=[], metavar="PATTERN",
                   help="only topics matching this glob (whole key or the part after <prefix>/<run>/)")
    p.add_argument("--kinds", default="", metavar="K1,K2", help="only these kinds, e.g. POSE,SENSING,DIAG")
    p.add_argument("--no-control", action="store_true", help="do not replay CONTROL frames")
    p.add_argument("--run", dest="new_run", metavar="ID", help="publish under this run id instead of the log's")
    p.add_argument("--run-id", dest="new_run", help=argparse.SUPPRESS)
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="the log's key prefix")
    p.add_argument("--restamp", action="store_true", help="set every frame's t_send_ns to the replay time")
    connect_arguments(p, ZENOH_LISTEN)
    multicast_arguments(p)
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file")
    p.add_argument("--wait", action="append", default=[], metavar="ROLE",
                   help="wait for a live process of this role in the target run before starting")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S",
                   help="give up (exit 1) when a --wait role is not alive after S seconds")
    p.add_argument("--id", dest="ident", default="0", help="replay id in alive/replay/<id>")
    p.add_argument("--linger", type=float, default=0.5, metavar="S", help="keep the session open after the last frame")
    p.add_argument("--skip-corrupt", action="store_true", help="skip damaged chunks and go on")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _matcher(patterns, prefix: str):
    if not patterns:
        return None
    pats = [p.replace("**", "*") for p in patterns]

    def ok(topic: str) -> bool:
        rel = topic
        try:
            info = keys.parse_key(topic, prefix)
            rel = topic[len(keys.root(info.run, prefix)) + 1:]
        except ValueError:
            pass
        return any(fnmatch.fnmatchcase(topic, p) or fnmatch.fnmatchcase(rel, p) for p in pats)

    return ok


def rewrite(kind: Kind, data: bytes, run: str | None = None, t_send_ns: int | None = None) -> bytes:
    """The frame with header.run and/or header.t_send_ns replaced, re-sealed (CRC recomputed)."""
    m = message_class(kind).FromString(data[:-_TRAILER])
    if run is not None:
        m.header.run = run
    if t_send_ns is not None:
        m.header.t_send_ns = int(t_send_ns)
    return seal(m)


def retarget(topic: str, new_run: str, prefix: str) -> str:
    info = keys.parse_key(topic, prefix)
    return keys.root(new_run, prefix) + topic[len(keys.root(info.run, prefix)):]


def _total(path: str) -> int | None:
    try:
        from mcap.reader import make_reader
        with open(path, "rb") as fh:
            s = make_reader(fh).get_summary()
        return int(s.statistics.message_count) if s and s.statistics else None
    except Exception:
        return None


def wait_for(session, run: str, roles, prefix: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for role in roles:
        while True:
            try:
                if any(r.ok is not None for r in session.liveliness().get(keys.alive_all(run, role, prefix),
                                                                           timeout=0.5)):
                    break
            except Exception:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"no live {role!r} in run {run!r} after {timeout:.0f} s")
            time.sleep(0.05)


def replay(session, path: str, *, speed: float = 1.0, fast: bool = False, topics=None, kinds=None,
           control: bool = True, new_run: str | None = None, prefix: str = keys.DEFAULT_PREFIX,
           restamp: bool = False, skip_corrupt: bool = False, progress: bool = False, reader_out: list | None = None) -> dict:
    """Publish the log's messages on ``session``; returns stats (published, wall_s, log_span_s, max_lag_ms)."""
    import zenoh

    from isac_ota.mcaplog.read import LogReader

    if speed <= 0:
        raise ValueError("--speed must be > 0")
    kinds = set(kinds) if kinds else None
    if not control:
        kinds = (kinds or set(Kind)) - {Kind.CONTROL}
    reader = LogReader(path, decode=False, kinds=kinds, skip_corrupt=skip_corrupt, prefix=prefix)
    if reader_out is not None:
        reader_out.append(reader)
    match = _matcher(topics, prefix)
    pubs: dict = {}
    keymap: dict = {}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=_total(path), desc="replay", unit="msg", file=sys.stderr, leave=False, mininterval=0.25)
    t_log0 = None
    w0 = time.perf_counter()
    n = skipped = 0
    max_lag = 0.0
    last_lt = None
    try:
        for m in reader:
            if match is not None and not match(m.key or m.topic):
                skipped += 1
                continue
            if m.kind is None or not m.key:
                skipped += 1
                continue
            if t_log0 is None:
                t_log0 = m.log_time_ns
                w0 = time.perf_counter()
            last_lt = m.log_time_ns
            if not fast:
                target = w0 + (m.log_time_ns - t_log0) / 1e9 / speed
                now = time.perf_counter()
                if target > now:
                    time.sleep(target - now)
                else:
                    max_lag = max(max_lag, now - target)
            key = keymap.get(m.key)
            if key is None:
                key = keymap[m.key] = retarget(m.key, new_run, prefix) if new_run else m.key
            data = m.data
            if new_run or restamp:
                data = rewrite(m.kind, data, new_run, time.time_ns() if restamp else None)
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(data)
            n += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
    return {"published": n, "skipped": skipped, "wall_s": time.perf_counter() - w0,
            "log_span_s": (last_lt - t_log0) / 1e9 if t_log0 is not None else 0.0,
            "max_lag_ms": 1e3 * max_lag, "complete": reader.complete, "error": reader.error,
            "error_offset": reader.error_offset}


def run(args) -> int:
    import json

    import zenoh

    from isac_ota.mcaplog.read import LogError
    from isac_ota.runtime.role import session_config

    from .logmeta import damage_message, warn

    try:
        kinds = [Kind[k.strip().upper()] for k in args.kinds.split(",") if k.strip()] if args.kinds else None
        if args.new_run:
            keys.root(args.new_run, args.prefix)
    except KeyError as exc:
        print(f"isac-ota replay: unknown kind {exc}; kinds: {', '.join(k.name for k in Kind)}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"isac-ota replay: {exc}", file=sys.stderr)
        return 2
    try:
        open(args.log, "rb").close()
    except OSError as exc:
        print(f"isac-ota replay: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(session_config(args))
    except Exception as exc:
        print(f"isac-ota replay: cannot open Zenoh session: {exc}", file=sys.stderr)
        return 2
    token = None
    readers: list = []
    try:
        run_id = args.new_run or _log_run(args.log, args.prefix)
        if run_id:
            token = session.liveliness().declare_token(keys.alive(run_id, "replay", args.ident, args.prefix))
        if args.wait:
            if not run_id:
                print("isac-ota replay: --wait needs the run id (--run, or a log with run_config)", file=sys.stderr)
                return 2
            wait_for(session, run_id, args.wait, args.prefix, args.wait_timeout)
        stats = replay(session, args.log, speed=args.speed, fast=args.fast, topics=args.topics, kinds=kinds,
                       control=not args.no_control, new_run=args.new_run, prefix=args.prefix,
                       restamp=args.restamp, skip_corrupt=args.skip_corrupt,
                       progress=not args.no_progress and sys.stderr.isatty(), reader_out=readers)
        time.sleep(max(0.0, args.linger))
    except TimeoutError as exc:
        print(f"isac-ota replay: {exc}", file=sys.stderr)
        return 1
    except LogError as exc:
        print(f"isac-ota replay: {exc}", file=sys.stderr)
        return 2
    finally:
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
        session.close()
    msg = damage_message("isac-ota replay", args.log, readers[0]) if readers else None
    warn(msg)
    print(json.dumps(stats), flush=True)
    return 1 if msg else 0


def _log_run(path: str, prefix: str) -> str | None:
    """The run id of a log: from run_config, else from its first topic."""
    from isac_ota.mcaplog.read import LogReader

    from .logmeta import read_run_config

    _, meta = read_run_config(path)
    if meta.get("run"):
        return meta["run"]
    for m in LogReader(path, decode=False):
        try:
            return keys.parse_key(m.key or m.topic, prefix).run
        except ValueError:
            continue
    return None
