"""`isac-ota start --topology T`: the coordinator of a multi-host run; it starts no role.

Connects to the topology's router (client mode, its own certificate ``launcher`` when the run is
secured), answers the roles' clock queries (isac_ota/runtime/clocksync.py), waits until every role of
the topology is alive and has reported its clock offset, refuses to start (and stops the roles) when
a role runs another scenario or, in real time, when an offset exceeds ``emulation.clock_offset_max_ms``,
then sends CONTROL START (with the roster: which agent process hosts which UAVs), collects POSE /
DIAG / SENSING until the last period as `isac-ota run` does, sends STOP and prints the same summary
(plus each role's clock offset).

A role whose liveliness token goes away mid-run (its host killed, or cut from the router) is said on
stderr and in a LOG frame (so the recorder's log has it), and so is its return: a role started again
(``isac-ota host`` on its host) asks the ``start`` queryable for the run's START and rejoins at the
period the run is at; each outage is in the summary's ``role_outages``.  A role gone longer than
``--role-gone-timeout``, no period completed for the stall timeout, or for that long no new period
in which control reached a UAV (roles out of step, closing periods on their phase timeouts), ends
the run with exit 1 naming the roles that are gone.

Never silent after START: with no new period for 15 s one line says what it waits for (the UAVs whose
POSE is missing, the BS's period, the roles gone), the roles gone come from the liveliness subscriber
(no Zenoh query on the way to an error message), SIGTERM stops the run with STOP and a reason like
Ctrl-C, a native crash prints every thread's stack (faulthandler), and a loop stuck for 60 s prints
them too (``Watchdog``), again every 60 s while it stays stuck.
"""
from __future__ import annotations

import argparse

import json
import sys
import time

import numpy as np

from deploy.launch import DRAIN_LIMIT


def add_arguments(p) -> None:
    p.add_argument("--topology", required=True, metavar="T.toml", help="the deployment: hosts, their roles, the Zenoh router (docs/architecture.md)")
    p.add_argument("--run", dest="run_id", metavar="ID", help="override the topology's run id")
    p.add_argument("--run-id", dest="run_id", help=argparse.SUPPRESS)
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S",
                   help="wait this long for every role to be alive and clocked")
    p.add_argument("--stall-timeout", type=float, default=None, metavar="S",
                   help="abort when no period completes for S (default: 3 phase timeouts + 10 s)")
    p.add_argument("--role-gone-timeout", type=float, default=30.0, metavar="S",
                   help="end the run (exit 1) when a role is gone this long without rejoining")
    p.add_argument("--states-out", metavar="FILE.npy", help="write the (K+1, N, 6) state trajectory")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--log-level", default="WARNING", help="log level of the started processes")


def run(args) -> int:
    from deploy.launch import (RT_LEAD_S, Collector, _watch_alive, control_verdict, round_trip_warnings,
                               serve_late_start)
    from isac_ota.summary import print_summary
    from deploy.topology import Deployment, agent_ident
    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import Command, Control
    from isac_ota.runtime.bus import Bus
    from isac_ota.runtime.clocksync import ClockService, scenario_sha
    from isac_ota.runtime.role import setup_logging

    setup_logging(args.log_level)
    import faulthandler

    faulthandler.enable()   # a crash in native code (Zenoh) prints every thread's stack, not a silent exit
    _term_raises()
    dep = Deployment.load(args.topology)
    if args.run_id:
        dep.run = args.run_id
    sc = dep.scenario()
    from isac_ota.runtime.role import check_controller
    check_controller(sc, "start")
    run_id, em, K = dep.run, sc.emulation, sc.swarm.periods
    realtime = em.clock == "realtime"
    try:
        bus = Bus(sc, run_id, "launcher")
    except Exception as exc:   # router unreachable, bad certificate
        print(f"isac-ota start: cannot reach the router {dep.router}: {exc}", file=sys.stderr)
        return 2
    pre = em.prefix
    sha = scenario_sha(sc)
    clock = ClockService(bus.session, run_id, pre, sha)
    for k in keys.subscriptions("launcher", run_id, pre):
        bus.subscribe(k)
    expected, clocked = dep.expected_alive(), dep.clocked()
    roster = {agent_ident(lo, hi): [lo, hi] for lo, hi in dep.agent_ranges()}
    state: dict = {"start": None, "col": None}   # what the START queryable answers a role started again

    serve_late_start(bus, run_id, K, state)
    alive_now: set = set()
    _watch_alive(bus, run_id, pre, alive_now)
    rc, col, t_start, t_end = 0, None, None, None
    outages = Outages(bus, run_id, expected, alive_now, args.role_gone_timeout)
    t_begin = time.time()
    watchdog = None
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
        start = Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1,
                        {"t0_ns": t0_ns, "roster": roster})
        col = Collector(sc, roster)
        state["col"], state["start"] = col, start
        bus.put(start)
        print(f"isac-ota start: START sent, run {run_id}, {K} periods ({em.clock})", file=sys.stderr, flush=True)
        stall = args.stall_timeout or (3 * em.phase_timeout_s + 10.0)
        watchdog = Watchdog(WATCHDOG_S)
        collect(bus, col, start, outages, expected, alive_now, K, stall, watchdog=watchdog)
        t_end = time.time()
    except RuntimeError as exc:
        print(f"isac-ota start: {exc}", file=sys.stderr)
        rc = 1
    except KeyboardInterrupt as exc:
        print(f"isac-ota start: {exc or 'interrupted'}, stopping the run", file=sys.stderr, flush=True)
        rc = 130
    finally:
        if watchdog is not None:
            watchdog.pet(force=True)   # the stop below (STOP, the finals, closing the session) is watched too
        bus.put(Control(run_id, 0, 0, "launcher", time.time_ns(), Command.STOP))
        finals_from = {"air", "bs"} | {n for n in clocked if n.startswith("agent")}
        t_stop = time.time()
        t_wait = t_stop + 10.0
        while time.time() < t_wait and col is not None and not finals_from <= set(col.finals):
            for f in bus.drain(0.05):
                col.add(f)
        clock.close()
        bus.close()
        if watchdog is not None:
            watchdog.close()
    if rc:
        return rc
    s = col.summary()
    s["role_outages"] = outages.done + [{"role": r, "gone_period": k, "back_period": None,
                                         "gone_s": round(time.time() - t, 2)} for r, (t, k) in outages.gone.items()]
    s.update({"mcap": None, "run": run_id, "clock": em.clock, "exit_codes": {},
              "wall_s": t_end - t_start, "launch_s": t_start - t_begin, "logs": None,
              "clock_offsets_ms": {n: r.get("offset_ms") for n, r in sorted(clock.reports.items())},
              "clock_delays_ms": {n: r.get("delay_ms") for n, r in sorted(clock.reports.items())},
              "finals_missing": sorted(finals_from - set(col.finals)), "stop_s": time.time() - t_stop,
              "startup_round_trip_ms": rtt})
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


WATCHDOG_S = 60.0   # the coordinator's loop comes back every 50 ms; stuck this long, every thread's stack is printed
STATUS_S = 15.0     # no new period this long: one line on stderr saying what the coordinator is waiting for


FROZEN_S = 5.0      # one turn of the loop this much late: the process was not scheduled (not counted as a stall)


class Terminated(KeyboardInterrupt):
    """SIGTERM: stop the run (STOP to the roles) and say so, as Ctrl-C does."""


def _term_raises() -> None:
    import signal

    def _on_term(signum, _frame):
        raise Terminated(f"{signal.Signals(signum).name}")

    try:
        signal.signal(signal.SIGTERM, _on_term)
    except ValueError:   # not the main thread (tests)
        pass


class Watchdog:
    """A loop that does not come back (``pet``) within ``seconds`` gets every thread's stack printed on
    ``file`` (faulthandler, from its own thread), again every ``seconds`` while it stays stuck: a hung
    coordinator says where it hangs instead of leaving only its last line (issue 15: a router-host
    restart run whose coordinator log ended at "START sent")."""

    def __init__(self, seconds: float, file=None):
        self.seconds, self.file = float(seconds), file or sys.stderr
        self._last = 0.0
        self.pet()

    def pet(self, force: bool = False) -> None:
        import faulthandler

        now = time.monotonic()
        if now - self._last < 1.0 and not force:   # re-arming costs a lock round trip: once a second is enough
            return
        self._last = now
        try:
            faulthandler.dump_traceback_later(self.seconds, repeat=True, file=self.file)
        except (ValueError, OSError, AttributeError):   # no usable file descriptor (a captured stderr in tests)
            pass

    def close(self) -> None:
        import faulthandler

        faulthandler.cancel_dump_traceback_later()


def collect(bus, col, start, outages, expected: set, alive_now: set, K: int, stall: float, *,
            status_s: float = STATUS_S, watchdog=None, clock=time.time, say=None) -> None:
    """Collect the run's frames into ``col`` until its last period (``col.complete()``), after START.

    START is repeated every second until every UAV's period-0 POSE is in (processes ignore duplicates);
    role outages are tracked (``outages``).  With no new period for ``status_s`` one line says what is
    awaited (which UAVs' POSE, the BS's period, the roles gone), every ``status_s`` while it lasts.
    RuntimeError (the run ends, exit 1) when nothing progresses for ``stall`` s, or for that long no
    control reached a UAV.  Which roles are gone comes from ``alive_now`` (the liveliness subscriber's
    view), never from a Zenoh query: the reason to stop is said even when the session is wedged."""
    say = say or (lambda m: print(f"isac-ota start: {m}", file=sys.stderr, flush=True))
    last_progress = last_start = last_bs_t = last_status = clock()
    n_bs = 0   # periods in which control reached a UAV: must grow within the stall timeout
    sent = 1
    while not col.complete():
        if watchdog is not None:
            watchdog.pet()
        t_wait = clock()
        frames = bus.drain(0.05, limit=DRAIN_LIMIT)
        frozen = clock() - t_wait - 0.05
        if frozen > FROZEN_S:
            # a 50 ms wait (and at most DRAIN_LIMIT decodes) that took seconds: this process was not run
            # (measured here: 25-66 s, every role's loop at the same instant; the roles were not run either).
            # The run did not stall for that long: the stall and gone clocks leave it out
            last_progress, last_start, last_bs_t, last_status = (last_progress + frozen, last_start + frozen,
                                                                 last_bs_t + frozen, last_status + frozen)
            outages.skip(frozen)
            say(f"this process was not scheduled for {frozen:.0f} s (the machine stalled it): the stall and "
                "role-gone clocks leave that time out")
        for f in frames:
            if col.add(f):
                last_progress = clock()
        now = clock()
        outages.check(col.frontier(), col)
        if len(col.controlled) != n_bs:
            n_bs, last_bs_t = len(col.controlled), now
        gone = sorted(expected - set(alive_now))
        if now - last_bs_t > stall and col.begun():
            # POSEs alone can "progress" (every role closes its periods on the phase timeout) while
            # the channel emulator and the BS are out of step with the agents and no control reaches a UAV
            # (measured after the router's host restarted: the channel emulator rejoined behind the agents)
            raise RuntimeError(f"no period with control reaching a UAV for {stall:.0f} s (the BS at period "
                               f"{max(col.bs_diag, default=-1)}, the agents at {col.progress()}, of {K}): the channel "
                               "emulator and the BS are not in step with the agents" + (f"; gone: {gone}" if gone else ""))
        if not col.begun() and now - last_start > 1.0:
            start.t_send_ns = time.time_ns()
            bus.put(start)   # repeated until every agent has begun (processes ignore duplicates)
            last_start = now
            sent += 1
        if now - last_progress > stall:
            raise RuntimeError(f"no progress for {stall:.0f} s ({waiting_for(col, K, gone, sent)}); "
                               + (f"gone: {gone} (their host stopped or lost the router)" if gone else
                                  "every role is still alive (a frame lost for good, or a stuck role)"))
        if now - last_progress >= status_s and now - last_status >= status_s:
            last_status = now
            say(f"waiting {now - last_progress:.0f} s for a new period: {waiting_for(col, K, gone, sent)}")


def waiting_for(col, K: int, gone: list, sent: int) -> str:
    """What the run waits for, in a line: before the first period the UAVs whose period-0 POSE is missing
    (START sent ``sent`` times), after it the period, the BS's last DIAG and the missing POSEs."""
    g = f"; gone: {gone}" if gone else ""
    if not col.begun():
        missing = [int(n) for n in np.nonzero(~col.have[0])[0]]
        return f"no POSE of period 0 from UAVs {_ranges(missing)} yet, START sent {sent} times{g}"
    k = col.progress()
    nxt = min(K, k + 1)
    missing = [int(n) for n in np.nonzero(~col.have[nxt])[0]]
    return (f"period {k} of {K} complete, the BS's last DIAG period {max(col.bs_diag, default=-1)}, period {nxt} "
            f"lacks the POSEs of UAVs {_ranges(missing)}{g}")


def _ranges(ns: list) -> str:
    """[0, 1, 2, 5] -> '0-2, 5'."""
    out, i = [], 0
    while i < len(ns):
        j = i
        while j + 1 < len(ns) and ns[j + 1] == ns[j] + 1:
            j += 1
        out.append(f"{ns[i]}-{ns[j]}" if j > i else f"{ns[i]}")
        i = j + 1
    return ", ".join(out) or "none"


class Outages:
    """Roles whose liveliness token went away mid-run, and came back: each change said on stderr and
    as a LOG frame of the launcher (recorded in the run's log), each return counted in ``done``."""

    def __init__(self, bus, run_id: str, expected: set, alive_now: set, bound: float = float("inf")):
        self.bus, self.run, self.expected, self.alive_now = bus, run_id, expected, alive_now
        self.bound = bound
        self.gone: dict[str, tuple[float, int]] = {}   # role -> (since, period)
        self.last: dict[str, int | None] = {}           # agent role -> its UAVs' last complete POSE period
        self.done: list[dict] = []

    def skip(self, seconds: float) -> None:
        """``seconds`` during which this process was not scheduled: not counted towards the bound."""
        self.gone = {r: (t + seconds, k) for r, (t, k) in self.gone.items()}

    @staticmethod
    def _last_pose(role: str, col) -> int | None:
        if col is None or not role.startswith("agent/agent-"):
            return None
        lo, _, hi = role[len("agent/agent-"):].partition("-")
        try:
            ok = col.have[:, int(lo):int(hi or lo) + 1].all(axis=1)
        except (ValueError, IndexError):
            return None
        idx = np.nonzero(ok)[0]
        return int(idx.max()) if len(idx) else None

    def _say(self, k: int, level: int, msg: str) -> None:
        from isac_ota.protocol.frames import Log

        print(f"isac-ota start: {msg}", file=sys.stderr, flush=True)
        try:
            self.bus.put(Log(self.run, k, 0, "launcher", time.time_ns(), level, msg, "isac_ota.start"))
        except Exception as exc:   # noqa: BLE001 - the log line is extra; the summary counts the outage
            print(f"isac-ota start: cannot publish the LOG frame: {exc}", file=sys.stderr)

    def check(self, k: int, col=None) -> None:
        """``k``: the period the run is at (the collector's frontier); ``col``: the collector, for an
        agent's last complete POSE period (the token goes a little after the process stopped)."""
        now = time.time()
        for r in sorted(self.expected):
            up = r in self.alive_now
            if not up and r not in self.gone:
                self.gone[r] = (now, k)
                last = self._last_pose(r, col)
                self.last[r] = last
                self._say(k, 30, f"role {r} gone at period {k}" + (f" (its last POSE: period {last})"
                                                                    if last is not None else "")
                          + " (its host stopped or lost the router)")
            elif up and r in self.gone:
                t, k0 = self.gone.pop(r)
                d = {"role": r, "gone_period": k0, "back_period": k, "gone_s": round(now - t, 2)}
                if self.last.get(r) is not None:
                    d["last_pose_period"] = self.last[r]
                self.done.append(d)
                self._say(k, 30, f"role {r} back at period {k} after {now - t:.1f} s (gone at period {k0})")
        late = sorted(r for r, (t, _) in self.gone.items() if now - t > self.bound)
        if late:
            self._say(k, 40, f"{', '.join(late)} gone for {self.bound:.0f} s without rejoining: ending the run")
            raise RuntimeError(f"{', '.join(late)} gone for {self.bound:.0f} s since period "
                               f"{min(self.gone[r][1] for r in late)}: ending the run (--role-gone-timeout)")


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
