"""`isac-ota start --topology T`: the coordinator of a multi-host run; it starts no role.

Connects to the topology's router (client mode, its own certificate ``launcher`` when the run is
secured), answers the roles' clock queries (isac_ota/runtime/clocksync.py), waits until every role of
the topology is alive and has reported its clock offset, refuses to start (and stops the roles) when
a role runs another scenario or, in real time, when an offset exceeds ``emulation.clock_offset_max_ms``,
then sends CONTROL START, collects POSE / DIAG / SENSING until the last period as `isac-ota run` does,
sends STOP and prints the same summary (plus each role's clock offset).
"""
from __future__ import annotations

import argparse

import json
import sys
import time

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("--topology", required=True, metavar="T.toml", help="the deployment: hosts, their roles, the Zenoh router (docs/architecture.md)")
    p.add_argument("--run", dest="run_id", metavar="ID", help="override the topology's run id")
    p.add_argument("--run-id", dest="run_id", help=argparse.SUPPRESS)
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S",
                   help="wait this long for every role to be alive and clocked")
    p.add_argument("--stall-timeout", type=float, default=None, metavar="S",
                   help="abort when no period completes for S (default: 3 phase timeouts + 10 s)")
    p.add_argument("--role-gone-timeout", type=float, default=30.0, metavar="S",
                   help="end the run when a role's liveliness token is gone this long without it rejoining "
                        "(a role killed on its host and started again by hand; default 30 s)")
    p.add_argument("--states-out", metavar="FILE.npy", help="write the (K+1, N, 6) state trajectory")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--log-level", default="WARNING", help="log level of the started processes")


def run(args) -> int:
    from deploy.launch import RT_LEAD_S, Collector, _watch_alive, control_verdict, round_trip_warnings
    from isac_ota.summary import print_summary
    from deploy.topology import Deployment
    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import Command, Control
    from isac_ota.runtime.bus import Bus
    from isac_ota.runtime.clocksync import ClockService, scenario_sha
    from isac_ota.runtime.role import setup_logging

    setup_logging(args.log_level)
    dep = Deployment.load(args.topology)
    if args.run_id:
        dep.run = args.run_id
    sc = dep.scenario()
    from isac_ota.runtime.role import check_controller
    check_controller(sc, "start")
    run_id, em, K = dep.run, sc.emulation, sc.swarm.periods
    from isac_ota.runtime.budget import budget_warnings
    for w in budget_warnings(sc):   # the air's configured latency; the measured round trip once clocked
        print(f"isac-ota start: warning: {w}", file=sys.stderr, flush=True)
    realtime = em.clock == "realtime"
    try:
        bus = Bus(sc, run_id, "launcher")
    except Exception as exc:   # router unreachable, bad certificate
        print(f"isac-ota start: cannot reach the router {dep.router}: {exc}", file=sys.stderr)
        return 2
    pre = em.prefix
    sha = scenario_sha(sc)
    clock = ClockService(bus.session, run_id, pre, sha)
    for k in (keys.pose_all(run_id, pre), keys.pose_batch_all(run_id, pre), f"{keys.root(run_id, pre)}/diag/*",
              keys.sense(run_id, pre), f"{keys.root(run_id, pre)}/log/*"):
        bus.subscribe(k)
    expected, clocked = dep.expected_alive(), dep.clocked()
    state: dict = {"start": None, "col": None}   # what the START queryable answers a late joiner with

    def answer_start():
        st, col_ = state["start"], state["col"]
        if st is None:
            return None
        k = col_.frontier() if col_ is not None else 0
        return Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1, {**st.config, "k": k})

    bus.serve_start(answer_start)   # a role restarted on its host gets the run's START (t0, k) and rejoins
    alive_now: set = set()
    _watch_alive(bus, run_id, pre, alive_now)
    rc, col, t_start, t_end = 0, None, None, None
    t_begin = time.time()
    try:
        problems = _wait_ready(bus, clock, expected, clocked, args.start_timeout, run_id, pre, em, sha, realtime)
        if problems:
            print("isac-ota start: refusing to start run " + run_id + ":\n  " + "\n  ".join(problems), file=sys.stderr)
            rc = 2
            return rc
        rtt = round_trip_warnings(sc, clock, clocked, "isac-ota start", wait_s=0.0) if realtime else None
        time.sleep(0.5)
        t_start = time.time()
        t0_ns = int((t_start + (RT_LEAD_S if realtime else 0.0)) * 1e9)
        start = Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1, {"t0_ns": t0_ns})
        bus.put(start)
        print(f"isac-ota start: START sent, run {run_id}, {K} periods ({em.clock})", file=sys.stderr, flush=True)
        col = Collector(sc)
        state["col"], state["start"] = col, start
        gone_roles: dict = {}   # liveliness name -> [since, period]
        stall = args.stall_timeout or (3 * em.phase_timeout_s + 10.0)
        last_progress = last_start = time.time()
        while not col.complete():
            for f in bus.drain(0.05):
                if col.add(f):
                    last_progress = time.time()
            now = time.time()
            if not col.begun() and now - last_start > 1.0:
                start.t_send_ns = time.time_ns()
                bus.put(start)   # repeated until every agent has begun (processes ignore duplicates)
                last_start = now
            _check_gone(expected, alive_now, gone_roles, col, now, args.role_gone_timeout)
            if gone_roles:
                last_progress = now   # a role is gone: its bound (--role-gone-timeout) applies, not the stall
            if now - last_progress > stall:
                gone = sorted(expected - _alive(bus, run_id, pre))
                raise RuntimeError(f"no progress for {stall:.0f} s (period {col.progress()} of {K}); "
                                   + (f"gone: {gone} (their host stopped or lost the router)" if gone else
                                      "every role is still alive (a frame lost for good, or a stuck role)"))
        t_end = time.time()
    except RuntimeError as exc:
        print(f"isac-ota start: {exc}", file=sys.stderr)
        rc = 1
    except KeyboardInterrupt:
        print("isac-ota start: interrupted, stopping the run", file=sys.stderr)
        rc = 130
    finally:
        bus.put(Control(run_id, 0, 0, "launcher", time.time_ns(), Command.STOP))
        finals_from = {"air", "bs"} | {n for n in clocked if n.startswith("agent")}
        t_stop = time.time()
        t_wait = t_stop + 10.0
        while time.time() < t_wait and col is not None and not finals_from <= set(col.finals):
            for f in bus.drain(0.05):
                col.add(f)
        clock.close()
        bus.close()
    if rc:
        return rc
    s = col.summary()
    s.update({"mcap": None, "run": run_id, "clock": em.clock, "exit_codes": {},
              "wall_s": t_end - t_start, "launch_s": t_start - t_begin, "logs": None,
              "clock_offsets_ms": {n: r.get("offset_ms") for n, r in sorted(clock.reports.items())},
              "clock_delays_ms": {n: r.get("delay_ms") for n, r in sorted(clock.reports.items())},
              "finals_missing": sorted(finals_from - set(col.finals)), "stop_s": time.time() - t_stop,
              "startup_round_trip_ms": rtt, "role_outages": col.outages})
    rc = control_verdict(s, sc.swarm.uavs, K, "isac-ota start")
    if args.states_out:
        np.save(args.states_out, col.states)
    if args.json:
        json.dump(s, sys.stdout)
        sys.stdout.write("\n")
    else:
        print_summary(s)
        print("clock offsets ms     " + ", ".join(f"{n} {v:+.3f}" for n, v in s["clock_offsets_ms"].items()))
    return rc


def _check_gone(expected: set, alive_now: set, gone: dict, col, now: float, bound: float) -> None:
    """A role whose liveliness token is lost (killed on its host, its host cut off) has ``bound`` s
    for a token of the same name to come back (the role started again by hand): then its outage is
    counted in ``col.outages``, else the run ends (RuntimeError)."""
    for name in sorted(expected):
        up = name in alive_now
        g = gone.get(name)
        if g is None and not up:
            gone[name] = [now, col.frontier()]
            print(f"isac-ota start: {name} gone (liveliness token lost) at period {col.frontier()}; waiting up to "
                  f"{bound:.0f} s for it to rejoin (start it again on its host with the same id)",
                  file=sys.stderr, flush=True)
        elif g is not None and up:
            back = col.frontier()
            col.outages.append({"role": name.split("/", 1)[1], "gone_period": g[1], "back_period": back,
                                "gone_s": round(now - g[0], 2)})
            print(f"isac-ota start: {name} back at period {back} after {now - g[0]:.1f} s", file=sys.stderr,
                  flush=True)
            del gone[name]
        elif g is not None and now - g[0] > bound:
            raise RuntimeError(f"{name} gone for {bound:.0f} s since period {g[1]} (of {col.K}): ending the run "
                               "(--role-gone-timeout)")


def _alive(bus, run_id, prefix) -> set:
    root = f"{prefix}/{run_id}/alive/"
    return {k[len(root):] for k in bus.alive_list(timeout=0.5) if k.startswith(root)}


def _wait_ready(bus, clock, expected, clocked, timeout, run_id, prefix, em, sha, realtime) -> list[str]:
    """Wait for every liveliness token and every clock report; the reasons not to start (clocksync.check)."""
    from isac_ota.runtime.clocksync import check

    t_end = time.time() + timeout
    seen: set = set()
    while time.time() < t_end:
        seen = _alive(bus, run_id, prefix)
        if expected <= seen and clocked <= set(clock.reports):
            return check(clock.reports, clocked, em.clock_offset_max_ms, sha, realtime)
        time.sleep(0.2)
    missing = sorted(expected - seen)
    unclocked = sorted(clocked - set(clock.reports))
    return [f"after {timeout:.0f} s: not alive: {missing or 'none'}; no clock report from: {unclocked or 'none'} "
            "(is every host started, and does it reach the router?)"]
