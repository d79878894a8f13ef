"""`isac-ota run`: the distributed emulation on this machine, every role its own OS process.

Starts the recorder, the channel emulator (role id ``air``), the BS and the agents (``--agents-per-process``
UAVs each) as ``python -m deploy.cli <role> ...`` children in their own process groups, all in
Zenoh peer mode on loopback (the launcher listens on a free 127.0.0.1 port; every child connects
to it and listens on 127.0.0.1:0; gossip meshes them; multicast scouting is off).  Waits for all
liveliness tokens, sends CONTROL START, collects POSE / DIAG / SENSING until the final POSE (K)
of every UAV, sends CONTROL STOP, waits for the children to exit (killing any that hang), and
prints a summary (``--json``: the keys of ``simulate --json`` plus mcap, lost_slots,
deadline_misses, period_latency_ms_p50/p99).  Ctrl-C and SIGTERM stop everything cleanly (the
recorder closes its file with a footer) and print what ran.

Faults: a role killed mid-run (by a signal) may be started again by hand (``isac-ota bs --run ID
--scenario-json ... --connect ...``): it gets the run's START from the launcher's ``start``
queryable (t0, the roster, the period ``k`` the run is at) and rejoins; the outage is counted in the
summary (``role_outages``).  A role gone (dead or its liveliness token lost) longer than
``--role-gone-timeout`` ends the run with exit 1; so does a run in which no control ever reached a
UAV.  The recorder's write error (a full disk) stops the run unless ``--on-record-error continue``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from isac_ota.constants import pin_blas_threads
from isac_ota.runtime.role import endpoint_list
from isac_ota.runtime.scenario_args import add_scenario_arguments, scenario_from_args
from isac_ota.summary import RunSummary, link_counts, print_summary, sensing_error
from isac_ota.recorder.run import FOXGLOVE_HZ_REALTIME, positive_rate


def add_arguments(p):
    add_scenario_arguments(p)
    g = p.add_argument_group("emulation")
    g.add_argument("--clock", choices=("lockstep", "realtime"), help="clock mode (default: scenario, lockstep)")
    g.add_argument("--out", metavar="LOG.mcap", help="MCAP log (default: run-<id>.mcap in the current directory)")
    g.add_argument("--no-record", action="store_true", help="do not start the recorder")
    g.add_argument("--ul-loss", type=float, metavar="P", help="loss probability of an uplink slot at the BS")
    g.add_argument("--ul-uav-loss", type=float, metavar="P", help="loss probability of a UAV's uplink sample")
    g.add_argument("--dl-loss", type=float, metavar="P", help="loss probability of a UAV's downlink sample")
    g.add_argument("--latency-ms", type=float, metavar="MS", help="fixed one-way latency the channel emulator adds")
    g.add_argument("--jitter-ms", type=float, metavar="MS", help="uniform latency jitter")
    g.add_argument("--phase-timeout", type=float, metavar="S", help="lockstep phase timeout")
    g.add_argument("--agents-per-process", type=int, default=0, metavar="M",
                   help="UAVs hosted per agent process (0, the default: all in one; at N=50 on 2 cores, real time, "
                        "one process used ~6 CPU ms a period, five of 10 UAVs 13)")
    g.add_argument("--vehicles-per-host", type=int, default=0, metavar="M",
                   help="built-in vehicles served per vehicle-host process (0, the default: all in one host; one "
                        "event loop steps them all: at N=50 one host used 4.3 CPU ms a period, five 13.8)")
    g.add_argument("--run", dest="run_id", metavar="ID", help="run id (default: generated, r<date>-<time>-<pid>)")
    g.add_argument("--run-id", dest="run_id", help=argparse.SUPPRESS)   # the old spelling
    g.add_argument("--connect", type=endpoint_list, action="extend", metavar="ENDPOINTS",
                   help="Zenoh endpoints for every process, comma-separated (repeatable; multi-host)")
    g.add_argument("--listen", type=endpoint_list, action="extend", metavar="ENDPOINTS",
                   help="the launcher's listen endpoints, comma-separated (default tcp/127.0.0.1:<free>)")
    g.add_argument("--states-out", metavar="FILE.npy", help="write the (K+1, N, 6) state trajectory from the POSE frames")
    g.add_argument("--start-timeout", type=float, default=60.0, metavar="S", help="wait this long for every process to be alive")
    g.add_argument("--stall-timeout", type=float, default=None, metavar="S", help="abort when no period completes for S (default: 3 phase timeouts + 10 s)")
    g.add_argument("--role-gone-timeout", type=float, default=30.0, metavar="S",
                   help="end the run when a role is gone (killed, or its liveliness token lost) this long "
                        "without rejoining (default 30 s)")
    g.add_argument("--on-record-error", choices=("stop", "continue"), default="stop",
                   help="the recorder cannot write (a full disk): stop the run (default) or go on unrecorded")
    g.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    g.add_argument("--log-level", default="WARNING", help="children's log level")
    g.add_argument("--keep-logs", action="store_true", help="keep the children's stderr logs")
    g.add_argument("--no-foxglove", action="store_true", help="record without the derived Foxglove channels")
    g.add_argument("--foxglove-hz", type=positive_rate, default=None, metavar="HZ",
                   help=f"the recorded swarm's Foxglove channels at this rate (default: {FOXGLOVE_HZ_REALTIME:g} in "
                        "real time, every period in lockstep; every frame is recorded whatever this says; "
                        "`isac-ota record --help`)")
    g.add_argument("--foxglove-live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve the run live to Foxglove on ws://127.0.0.1:PORT (Foxglove WebSocket protocol; "
                        "PORT defaults to 8765)")
    g.add_argument("--no-probe", action="store_true",
                   help="realtime: do not run the platform stall probe beside the run (isac_ota/runtime/platform_probe.py)")
    v = p.add_argument_group("vehicles")
    v.add_argument("--vehicle", choices=("builtin", "integrator", "mavlink"), default=None,
                   help="builtin (default): built-in MAVLink vehicles in their own process(es), lockstep "
                        "with the clock; integrator: in-process double integrator (bit for bit `simulate`); "
                        "mavlink: external SITL / autopilots at vehicle.connection")
    v.add_argument("--vehicle-connection", metavar="TEMPLATE",
                   help="mavlink: connection string template of UAV i, e.g. 'tcp:127.0.0.1:{port}' "
                        "({i}, {port} = vehicle.base_port + vehicle.port_step*i, {sysid}); = --set vehicle.connection=")
    v.add_argument("--vehicle-fault", action="append", default=[], metavar="KIND:UAV:T",
                   help="builtin: fault drill in the vehicle host, silence:UAV:T (heartbeat loss) or "
                        "restart:UAV:T (reboot), T s of that vehicle's clock (repeatable)")


def build_scenario(args):
    sc = scenario_from_args(args)
    ov = {
        "emulation.clock": args.clock,
        "emulation.ul_loss": args.ul_loss,
        "emulation.ul_uav_loss": args.ul_uav_loss,
        "emulation.dl_loss": args.dl_loss,
        "emulation.latency_ms": args.latency_ms,
        "emulation.jitter_ms": args.jitter_ms,
        "emulation.phase_timeout_s": args.phase_timeout,
        "vehicle.backend": getattr(args, "vehicle", None),
        "vehicle.connection": getattr(args, "vehicle_connection", None),
    }
    if getattr(args, "downlink_solver", None) is None:
        try:
            import importlib.util
            if importlib.util.find_spec("isac_ota.math.downlink") is not None:
                ov["downlink.solver"] = "fast"
        except ImportError:
            pass
    sc = sc.with_overrides(ov)
    from isac_ota.runtime.role import check_controller
    check_controller(sc, "run")
    check_capacity(sc, getattr(args, "agents_per_process", 0), getattr(args, "vehicles_per_host", 0))
    return sc


PROCESS_MB = 75.0   # resident size of one role process (Python + numpy + zenoh; the fault campaign's
                    # measure of an agent process): what N / --agents-per-process processes need


def mem_available_mb() -> float | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_capacity(sc, agents_per_process: int, vehicles_per_host: int = 0,
                   available_mb: float | None = None) -> None:
    """Refuse a run this machine cannot start: the agent processes (and, for built-in vehicles, the
    vehicle hosts) plus the channel emulator, BS and recorder at ``PROCESS_MB`` each against MemAvailable."""
    from isac_ota.config import ConfigError

    n_agents = len(agent_ranges(sc.swarm.uavs, agents_per_process))
    n_hosts = len(vehicle_host_ranges(sc.swarm.uavs, vehicles_per_host)) if sc.vehicle.backend == "builtin" else 0
    n_proc = n_agents + n_hosts + 3
    need = n_proc * PROCESS_MB
    have = mem_available_mb() if available_mb is None else available_mb
    if have is not None and need > have:
        raise ConfigError(
            f"swarm.uavs = {sc.swarm.uavs} with --agents-per-process {agents_per_process} starts {n_proc} "
            f"processes of ~{PROCESS_MB:.0f} MB = {need:.0f} MB, but this machine has {have:.0f} MB available; "
            f"host more UAVs per agent process (--agents-per-process) or run fewer UAVs")


RT_LEAD_S = 3.0   # realtime: period 0 starts this long after START; the Zenoh peers are still meshing
                  # and the first frames on each key are slow for the first ~1-2 s (at N=50 a 1 s
                  # lead missed periods 0-12)


def agent_ranges(n: int, per: int) -> list[tuple[int, int]]:
    """The UAV ranges of the agent processes, ``per`` UAVs each (0: all in one)."""
    per = n if per <= 0 else per
    return [(lo, min(n, lo + per) - 1) for lo in range(0, n, per)]


class Terminated(Exception):
    """SIGTERM to the launcher: stop as on Ctrl-C."""


class Child:
    def __init__(self, name: str, argv: list[str], logdir: str, alive_id: str | None = None):
        self.name = name
        self.alive_id = alive_id      # its liveliness token alive/<role>/<id>, when it has one
        self.gone_since: float | None = None
        self.gone_period = -1
        self.replaced = False         # killed, and a role started by hand took its place
        self.saw_down = False
        self.stopped_since: float | None = None   # SIGSTOP (or a debugger): /proc state T since then
        self.stopped_period = -1
        self.log_path = os.path.join(logdir, f"{name}.log")
        self.log = open(self.log_path, "wb")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        pin_blas_threads(env)   # one BLAS thread per process: N processes share few cores
        from isac_ota.runtime.role import LAUNCHER_ENV
        env[LAUNCHER_ENV] = str(os.getpid())   # the child stops when this launcher is gone
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", *argv], stdout=self.log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, env=env)

    def tail(self, n: int = 2000) -> str:
        try:
            with open(self.log_path, "rb") as fh:
                return fh.read()[-n:].decode(errors="replace")
        except OSError:
            return ""


def run(args) -> int:
    from isac_ota.runtime.bus import LOOPBACK, Bus, free_port
    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import Command, Control

    sc = build_scenario(args)
    N, K, em = sc.swarm.uavs, sc.swarm.periods, sc.emulation
    run_id = args.run_id or f"r{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    out = None if args.no_record else os.path.abspath(args.out or f"run-{run_id}.mcap")
    if out and os.path.exists(out):   # never overwrite a log
        print(f"isac-ota run: {out} exists: refusing to overwrite a log (choose another --out)", file=sys.stderr)
        return 2
    from isac_ota.runtime.budget import budget_warnings
    for w in budget_warnings(sc):
        print(f"isac-ota run: warning: {w}", file=sys.stderr, flush=True)
    tmp = tempfile.mkdtemp(prefix=f"isac-{run_id}-")
    scen_path = os.path.join(tmp, "scenario.json")
    with open(scen_path, "w") as fh:
        json.dump(sc.to_dict(), fh)

    if args.connect:
        hub_listen, child_connect = args.listen, ",".join(args.connect)
    else:
        hub = ",".join(args.listen) if args.listen else f"tcp/{LOOPBACK}:{free_port()}"
        hub_listen, child_connect = hub, hub
    bus = Bus(sc, run_id, "launcher", listen=hub_listen, connect=args.connect)
    pre = em.prefix
    if args.agents_per_process < 0:
        raise SystemExit(f"isac-ota run: --agents-per-process {args.agents_per_process}: must be >= 0 (0: all in one)")
    ranges = agent_ranges(N, args.agents_per_process)
    roster = {(f"agent-{lo}" if lo == hi else f"agent-{lo}-{hi}"): [lo, hi] for lo, hi in ranges}
    state: dict = {"start": None, "col": None}   # what the START queryable answers a late joiner with

    serve_late_start(bus, run_id, K, state)
    alive_now: set = set()
    _watch_alive(bus, run_id, pre, alive_now)
    prev_term = signal.getsignal(signal.SIGTERM)

    def _on_term(signum, frame):
        raise Terminated()

    try:
        signal.signal(signal.SIGTERM, _on_term)
    except ValueError:   # not the main thread
        pass
    from isac_ota.runtime.clocksync import ClockService, scenario_sha
    clock = ClockService(bus.session, run_id, pre, scenario_sha(sc))   # the roles' clock offsets (their final DIAG)
    for k in keys.subscriptions("launcher", run_id, pre):
        bus.subscribe(k)

    common = ["--run", run_id, "--scenario-json", scen_path, "--connect", child_connect,
              "--log-level", args.log_level]
    if not args.connect:
        common += ["--listen", f"tcp/{LOOPBACK}:0"]
    children: list[Child] = []
    vehicle_hosts: list[Child] = []   # built-in vehicles: stopped after the Zenoh roles
    expected = {"air/air", "bs/bs"}
    t_launch = time.time()
    summary: dict = {}
    rc = 0
    try:
        if out:
            # --linger: the recorder outlives the STOP until the launcher ends it (SIGTERM) after the
            # other roles exited, so their final DIAGs (published after STOP) are in the log
            rec = ["record", "--run", run_id, "--out", out, "--prefix", pre, "--connect", child_connect,
                   "--no-multicast", "--config", scen_path, "--id", "0", "--log-level", args.log_level,
                   "--linger", "60"]
            if not getattr(args, "no_foxglove", False):
                rec += ["--foxglove"] + ([] if args.foxglove_hz is None else ["--foxglove-hz", repr(args.foxglove_hz)])
            if not args.connect:
                rec += ["--listen", f"tcp/{LOOPBACK}:0"]
            children.append(Child("recorder", rec, tmp, "recorder/0"))
            expected.add("recorder/0")
        if args.foxglove_live is not None:
            fx = ["foxglove-live", "--run", run_id, "--port", str(args.foxglove_live), "--prefix", pre,
                  "--connect", child_connect, "--no-multicast", "--config", scen_path, "--log-level", args.log_level]
            if not args.connect:
                fx += ["--listen", f"tcp/{LOOPBACK}:0"]
            children.append(Child("foxglove", fx, tmp, "foxglove/0"))
            expected.add("foxglove/0")
        children.append(Child("air", ["channel-emulator", *common], tmp, "air/air"))
        children.append(Child("bs", ["bs", *common], tmp, "bs/bs"))
        vurls = _start_vehicle_hosts(sc, args, scen_path, tmp, vehicle_hosts)
        for lo, hi in ranges:
            ident = f"agent-{lo}" if lo == hi else f"agent-{lo}-{hi}"
            va = ["--vehicle-urls", ",".join(vurls[n] for n in range(lo, hi + 1))] if vurls else []
            children.append(Child(ident, ["agent", *common, "--ids", f"{lo}-{hi}", *va], tmp, f"agent/{ident}"))
            expected.add(f"agent/{ident}")

        start_timeout = args.start_timeout
        if sc.vehicle.backend != "integrator":   # agents are alive once their vehicles are airborne
            start_timeout = max(start_timeout, sc.vehicle.start_timeout_s + 30.0)
        _wait_alive(bus, children, expected, start_timeout, run_id, pre)
        probe = None
        if em.clock == "realtime" and not getattr(args, "no_probe", False):
            # the platform's own freezes, measured beside the run, so the summary can tell the misses
            # a frozen VM explains from those the emulation causes
            probe_path = os.path.join(tmp, "stalls.txt")
            # ... and the CPU time of every process of the run, so a "stall" that is the run's own load
            # (more runnable threads than cores) is not put on the platform
            pids = ",".join(f"{c.name}={c.proc.pid}" for c in [*children, *vehicle_hosts]) + f",launcher={os.getpid()}"
            probe = subprocess.Popen([sys.executable, "-m", "isac_ota.runtime.platform_probe", "--out", probe_path,
                                      "--pids", pids, "--cpu-out", os.path.join(tmp, "cpu.txt")],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        routes_s = wait_routes(bus, _senders(expected), start_timeout)
        rtt = None
        if em.clock == "realtime":   # the measured round trips against the period's budget, before START
            rtt = round_trip_warnings(sc, clock, _senders(expected), "isac-ota run")
        t_start_wall = time.time()
        t0_ns = int((t_start_wall + (RT_LEAD_S if em.clock == "realtime" else 0.0)) * 1e9)
        start = Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1,
                        {"t0_ns": t0_ns, "roster": roster})
        col = Collector(sc, roster)
        state["col"], state["start"] = col, start
        bus.put(start)
        from isac_ota.runtime.loop import quiet_gc
        quiet_gc()
        stall = args.stall_timeout or (3 * em.phase_timeout_s + 10.0)
        last_progress = time.time()
        last_start = time.time()
        bar = progress_bar(K, em.clock, quiet=args.json)
        t_turn, backlog = time.monotonic(), False
        while not col.complete():
            # one turn every TURN_S, taking what arrived meanwhile: no wake-up per frame (the launcher is
            # off the period's path, its CPU is not: see TURN_S)
            if not backlog:
                time.sleep(max(0.0, t_turn + TURN_S - time.monotonic()))
            t_turn = time.monotonic()
            frames = bus.drain(0.0, limit=DRAIN_LIMIT)
            backlog = bus.inbox.qsize() > 0   # more than a turn's worth waiting: the next turn at once
            for f in frames:
                if col.add(f):
                    last_progress = time.time()
            now = time.time()
            if bar is not None:
                bar.update(col.progress() + 1 - bar.n)
                bar.set_postfix_str(col.misses_so_far(), refresh=False)
            if not col.begun() and now - last_start > 1.0:
                start.t_send_ns = time.time_ns()
                bus.put(start)   # repeated until every agent has begun (processes ignore duplicates)
                last_start = now
            if any(c.gone_since is not None or c.stopped_since is not None for c in children):
                last_progress = now   # a role is gone: its bound (--role-gone-timeout) applies, not the stall
            if now - last_progress > stall:
                raise RuntimeError(f"no progress for {stall:.0f} s (period {col.progress()} of {K})")
            _check_roles(children, alive_now, col, now, args.role_gone_timeout)
            if col.record_error and args.on_record_error == "stop":
                raise RuntimeError(f"{col.record_error}: stopping the run (--on-record-error continue goes on "
                                   "unrecorded)")
        t_end_wall = time.time()
        if bar is not None:
            bar.close()
    except (KeyboardInterrupt, Terminated) as exc:
        how = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        print(f"isac-ota run: {how}, stopping the processes", file=sys.stderr)
        rc = 143 if isinstance(exc, Terminated) else 130
        col = locals().get("col")
        if col is not None:   # what arrived before the signal but after the last turn (TURN_S) counts too
            for f in bus.drain(0.0, limit=DRAIN_LIMIT):
                col.add(f)
    except RuntimeError as exc:
        print(f"isac-ota run: {exc}", file=sys.stderr)
        rc = 1
        col = locals().get("col")
    finally:
        if locals().get("bar") is not None:
            bar.close()
        probe = locals().get("probe")
        if probe is not None and probe.poll() is None:
            probe.terminate()
        codes = _stop(bus, children, run_id, locals().get("col"))
        codes.update(_stop(None, vehicle_hosts, run_id, None, grace=0.0))
        if probe is not None:
            try:
                probe.wait(5.0)
            except subprocess.TimeoutExpired:
                probe.kill()
    bus.close()
    try:
        signal.signal(signal.SIGTERM, prev_term)
    except (ValueError, TypeError):
        pass
    if rc:
        for c in children:
            if c.proc.returncode not in (0, None) and rc not in (130, 143):
                print(f"--- {c.name} (rc={c.proc.returncode}) ---\n{c.tail()}", file=sys.stderr)
        _print_what_ran(locals().get("col"), children, out, K, args.json)
        return rc
    summary = col.summary()
    summary["role_outages"] = col.outages
    summary["role_freezes"] = col.freezes
    if sc.vehicle.signing == "on" and vehicle_hosts:
        summary["vehicle_signing"] = vehicle_signing_summary(tmp)
    summary["not_recorded"] = col.not_recorded()
    if probe is not None:
        summary.update(platform_summary(summary, probe_path, t0_ns / 1e9, sc.swarm.dt, t_end_wall - t_start_wall,
                                        cpu_path=os.path.join(tmp, "cpu.txt"), periods=K, t_end=t_end_wall))
    summary.update({"mcap": out, "foxglove": bool(out) and not getattr(args, "no_foxglove", False), "run": run_id, "clock": em.clock, "exit_codes": codes,
                    "wall_s": t_end_wall - t_start_wall, "launch_s": t_start_wall - t_launch, "routes_s": routes_s,
                    "startup_round_trip_ms": rtt,
                    "logs": tmp if args.keep_logs else None})
    if args.states_out:
        np.save(args.states_out, col.states)
    replaced = {c.name for c in children if c.replaced}   # killed on purpose, its stand-in finished the run
    bad = {k: v for k, v in codes.items() if v != 0 and k not in replaced}
    if bad:
        for c in children:
            if codes.get(c.name) not in (0,):
                print(f"--- {c.name} (rc={codes.get(c.name)}) ---\n{c.tail()}", file=sys.stderr)
        rc = 1
    rc = control_verdict(summary, N, K, "isac-ota run") or rc
    if summary.get("not_recorded"):
        print(f"isac-ota run: {summary['not_recorded']} frames were not recorded "
              f"({summary.get('record_error') or 'recorder write error'})", file=sys.stderr)
        rc = rc or 1
    if not args.keep_logs:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        print_summary(summary)
    return rc


# frames decoded per turn of a launcher's loop (`run`, `start`): a backlog (a launcher starved of CPU, a burst
# after a reconnect) is worked off over several turns, each followed by the role, outage and stall checks.
# Bus.drain's own bound (100000) let one turn decode for minutes first: the checks, and so every line after
# "START sent", waited (issue 15).  No throughput cost: the next turn's get returns at once while frames wait.
DRAIN_LIMIT = 500
# the launcher's turn: it collects POSE_BATCH, SENSE and DIAG for the summary and the progress bar and checks
# the roles, none of it urgent.  Woken by every frame (drain with a 50 ms timeout) it took ~5 turns a period,
# 2.3 ms of CPU a period in the default real-time stack (N = 50, dt = 20 ms, 2 cores: CPU the roles on the
# period's path wait for); one turn every 50 ms: see benchmarks/realtime_swarm_results.txt (session 12)
TURN_S = 0.05


def control_verdict(summary: dict, N: int, K: int, who: str) -> int:
    """1 (and why, on stderr) when no control ever reached a UAV; a warning when most downlink
    samples were lost or late; else 0."""
    if summary.get("periods_with_control") == 0:
        print(f"{who}: no control ever reached a UAV: every downlink sample of the {K} periods was lost "
              f"or late ({summary['dl_lost_samples']} lost). In real time check the latency budget "
              "(docs/architecture.md)", file=sys.stderr)
        return 1
    total_dl = 3 * N * K
    if summary.get("periods_with_control") and summary["dl_lost_samples"] > total_dl // 2:
        print(f"{who}: warning: {summary['dl_lost_samples']} of {total_dl} downlink samples lost or late; "
              f"control reached the UAVs in {summary['periods_with_control']} of {K} periods", file=sys.stderr)
    return 0


def progress_bar(periods: int, clock: str, quiet: bool = False):
    """A tqdm bar on stderr (periods done, misses so far, ETA) when both stdout and stderr are a
    terminal and the output is not --json; None otherwise (logs and pipes get nothing extra)."""
    if quiet or not (sys.stdout.isatty() and sys.stderr.isatty()):
        return None
    from tqdm import tqdm

    try:   # a terminal that reports no size (0 x 0: some ptys) would get no bar at all
        sized = min(os.get_terminal_size(sys.stderr.fileno())) > 0
    except OSError:
        sized = False
    return tqdm(total=periods, desc=f"{clock} periods", unit="period", file=sys.stderr, leave=False,
                dynamic_ncols=sized, ncols=None if sized else 100, nrows=None if sized else 24,
                mininterval=0.25, postfix="deadline misses bs 0 agents 0")


def platform_summary(summary: dict, probe_path: str, t0: float, dt: float, seconds: float,
                     cpu_path: str | None = None, periods: int = 0, t_end: float | None = None) -> dict:
    """The run's platform stalls and which BS deadline misses they explain (``platform_probe``)."""
    from isac_ota.runtime.platform_probe import RUN_BUSY, attribute_misses, cpu_between, read_cpu, read_events, stats

    events = read_events(probe_path)
    misses = summary.get("deadline_miss_periods_bs", [])
    cpu = read_cpu(cpu_path) if cpu_path else None
    if cpu is not None and len(cpu[1]) < 2:
        cpu = None
    explained, unexplained = attribute_misses(misses, t0, dt, events, cpu=cpu)
    out = {"platform_stalls": stats(events, seconds),
           "deadline_misses_bs_explained": len(explained),
           "deadline_miss_periods_bs_unexplained": unexplained,
           # the same misses put on the platform by the stalls alone (the run's own load not checked)
           "deadline_misses_bs_explained_stalls_only": len(attribute_misses(misses, t0, dt, events)[0]),
           "run_busy_limit": RUN_BUSY if cpu is not None else None}
    if periods:   # the target's denominator: periods whose window saw no stall > 20 ms
        calm = attribute_misses(range(periods), t0, dt, events, min_ms=20.0)[1]
        out["periods_no_stall20"] = len(calm)
        out["deadline_miss_periods_bs_no_stall20"] = attribute_misses(misses, t0, dt, events, min_ms=20.0)[1]
    if cpu is not None and periods:   # from period 0 to the last final POSE (a run that fell behind took longer)
        lo, hi = t0, max(t0 + periods * dt, t_end or 0.0)
        used = cpu_between(cpu, lo, hi)
        out["cpu_ms_per_period"] = {n: round(1e3 * float(v) / periods, 3) for n, v in zip(cpu[0], used)}
        out["run_cpu_share"] = round(float(used.sum()) / ((os.cpu_count() or 1) * (hi - lo)), 3)
    return out


def vehicle_host_ranges(n_uavs: int, per_host: int) -> list:
    """The UAV ranges of the built-in vehicle hosts: ``per_host`` each, 0 = all in one host."""
    if per_host < 0:
        raise SystemExit(f"isac-ota run: --vehicles-per-host {per_host}: must be >= 0 (0: all in one host)")
    return agent_ranges(n_uavs, per_host or n_uavs)


def _start_vehicle_hosts(sc, args, scen_path, tmp, hosts: list, timeout: float = 30.0) -> dict | None:
    """vehicle.backend = builtin: `isac-ota vehicle --fleet` processes serving the built-in vehicles on
    free loopback ports, ``--vehicles-per-host`` each (default all in one: its one event loop is cheaper
    than several competing for 2 cores); returns {uav: connection string}."""
    if sc.vehicle.backend != "builtin":
        return None
    faults = [a for f in getattr(args, "vehicle_fault", []) or [] for a in ("--fault", f)]
    files = []
    for lo, hi in vehicle_host_ranges(sc.swarm.uavs, getattr(args, "vehicles_per_host", 0)):
        path = os.path.join(tmp, f"vehicles-{lo}-{hi}.json")
        stats = os.path.join(tmp, f"vehicles-{lo}-{hi}.stats.json")
        hosts.append(Child(f"vehicles-{lo}-{hi}", ["vehicle", "--fleet", "--scenario-json", scen_path,
                                                   "--ids", f"{lo}-{hi}", "--urls-out", path,
                                                   "--stats-out", stats, *faults], tmp))
        files.append(path)
    urls: dict = {}
    t_end = time.time() + timeout
    while files:
        for path in list(files):
            if os.path.exists(path):
                with open(path) as fh:
                    urls.update({int(k): v for k, v in json.load(fh).items()})
                files.remove(path)
        dead = [c for c in hosts if c.proc.poll() is not None]
        if dead:
            raise RuntimeError(f"vehicle host {dead[0].name} exited rc={dead[0].proc.returncode}\n{dead[0].tail()}")
        if files and time.time() > t_end:
            raise RuntimeError(f"vehicle hosts not serving after {timeout:.0f} s: {files}")
        time.sleep(0.05)
    return urls


def serve_late_start(bus, run_id: str, K: int, state: dict) -> None:
    """Answer a role started again mid-run (its START request) with the run's START and the period the
    run is at; ``state`` holds the START sent ("start") and the collector ("col"), None until then."""
    from isac_ota.protocol.frames import Command, Control

    def answer_start():
        st, col_ = state["start"], state["col"]
        if st is None:
            return None
        k = col_.frontier() if col_ is not None else 0
        return Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1, {**st.config, "k": k})

    bus.serve_start(answer_start)


def round_trip_warnings(sc, clock, senders, who: str, wait_s: float = 10.0) -> float | None:
    """Wait (at most ``wait_s``) for the clock-sync reports of ``senders`` (their round trips to this
    coordinator), estimate the loop's round trip from them (budget.loop_round_trip_ms) and print the
    start-up warnings of ``budget_warnings`` with it; returns the estimate (None: not measured, said)."""
    from isac_ota.runtime.budget import budget_warnings, loop_round_trip_ms

    t_end = time.time() + wait_s
    while time.time() < t_end and not set(senders) <= set(clock.reports):
        time.sleep(0.05)
    delays = {n: r.get("delay_ms") for n, r in clock.reports.items() if n in senders}
    est = loop_round_trip_ms(delays)
    if est is None:
        missing = sorted(set(senders) - set(delays))
        print(f"{who}: warning: the loop's round trip was not measured at start (no clock report from "
              f"{missing}): the latency budget is not checked", file=sys.stderr, flush=True)
        return None
    for w in budget_warnings(sc, round_trip_ms=est):
        if w.startswith("measured round trip"):
            w += " (round trips to the coordinator: " + ", ".join(
                f"{n} {float(v):.2f} ms" for n, v in sorted(delays.items())) + ")"
            print(f"{who}: warning: {w}", file=sys.stderr, flush=True)
    return est


def vehicle_signing_summary(tmp: str) -> dict:
    """The built-in vehicles' MAVLink signing counts (their hosts' --stats-out files, written at exit):
    messages ignored as unsigned or wrongly signed, setpoints among them, per UAV where any."""
    per: dict = {}
    for name in sorted(os.listdir(tmp)):
        if name.startswith("vehicles-") and name.endswith(".stats.json"):
            try:
                with open(os.path.join(tmp, name)) as fh:
                    per.update(json.load(fh))
            except (OSError, ValueError):
                continue
    return {"vehicles": len(per), "rejected": sum(v["rejected"] for v in per.values()),
            "rejected_setpoints": sum(v["rejected_setpoints"] for v in per.values()),
            "rejected_by_uav": {n: v["rejected"] for n, v in per.items() if v["rejected"]}}


def _watch_alive(bus, run_id: str, prefix: str, alive_now: set) -> None:
    """Keep ``alive_now`` = the run's live tokens (``<role>/<id>``), from a liveliness subscriber."""
    import zenoh

    from isac_ota.protocol import keys

    root = f"{prefix}/{run_id}/alive/"

    def cb(sample):
        try:
            k = str(sample.key_expr)[len(root):]
            if sample.kind == zenoh.SampleKind.DELETE:
                alive_now.discard(k)
            else:
                alive_now.add(k)
        except Exception:   # never raise into zenoh
            pass

    bus._subs.append(bus.session.liveliness().declare_subscriber(keys.alive_all(run_id, prefix=prefix), cb,
                                                                 history=True))


def proc_state(pid: int) -> str:
    """The state letter of /proc/<pid>/stat ('R', 'S', 'T' stopped, 't' traced, 'Z'), '' if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            data = fh.read()
        return data[data.rindex(b")") + 2:][:1].decode()
    except (OSError, ValueError):
        return ""


def _check_stopped(c, col, now: float, bound: float) -> None:
    """A child frozen (SIGSTOP: state T) is said at once, its freeze counted when it continues
    (``col.freezes``); frozen longer than ``bound`` s it ends the run, as a role gone does."""
    frozen = proc_state(c.proc.pid) in ("T", "t")
    if frozen and c.stopped_since is None:
        c.stopped_since, c.stopped_period = now, col.frontier()
        print(f"isac-ota run: {c.name} is stopped (SIGSTOP) at period {c.stopped_period}; waiting up to "
              f"{bound:.0f} s for it to continue (SIGCONT)", file=sys.stderr, flush=True)
    elif not frozen and c.stopped_since is not None:
        back = col.frontier()
        col.freezes.append({"role": c.name, "stopped_period": c.stopped_period, "continued_period": back,
                            "stopped_s": round(now - c.stopped_since, 2)})
        print(f"isac-ota run: {c.name} continued at period {back} after {now - c.stopped_since:.1f} s stopped",
              file=sys.stderr, flush=True)
        c.stopped_since = None
    elif frozen and now - c.stopped_since > bound:
        raise RuntimeError(f"{c.name} stopped (SIGSTOP) for {bound:.0f} s since period {c.stopped_period} "
                           f"(of {col.K}): ending the run (--role-gone-timeout)")


def _check_roles(children, alive_now: set, col, now: float, bound: float) -> None:
    """A child that exited by itself ends the run at once (as before); one killed by a signal, or
    whose liveliness token is gone, has ``bound`` s to come back (a role started by hand with the
    same id): then its outage is counted, else the run ends.  A child stopped (SIGSTOP) has the
    same bound to continue (``_check_stopped``)."""
    check_frozen = now - col._t_frozen_check >= 0.2
    if check_frozen:
        col._t_frozen_check = now
    for c in children:
        if check_frozen and c.proc.poll() is None:
            _check_stopped(c, col, now, bound)
        rc = c.proc.poll()
        if rc is not None and rc >= 0 and not c.replaced:
            raise RuntimeError(f"process {c.name} exited early rc={rc}\n{c.tail()}")
        if c.alive_id is None:
            continue
        up = c.alive_id in alive_now
        if c.gone_since is not None and not up:
            c.saw_down = True   # the old token is gone: a token from now on is the stand-in's
        if c.gone_since is None and (not up or (rc is not None and not c.replaced)):
            c.gone_since, c.gone_period, c.saw_down = now, col.frontier(), not up
            why = f"killed (signal {-rc})" if rc is not None else "liveliness token lost"
            print(f"isac-ota run: {c.name} {why} at period {c.gone_period}; waiting up to {bound:.0f} s for it "
                  "to rejoin (start it again with the same id)", file=sys.stderr, flush=True)
        elif c.gone_since is not None and up and c.saw_down:
            if rc is not None:
                c.replaced = True
            back = col.frontier()
            col.outages.append({"role": c.name, "gone_period": c.gone_period, "back_period": back,
                                "gone_s": round(now - c.gone_since, 2)})
            print(f"isac-ota run: {c.name} back at period {back} after {now - c.gone_since:.1f} s",
                  file=sys.stderr, flush=True)
            c.gone_since = None
        elif c.gone_since is not None and now - c.gone_since > bound:
            raise RuntimeError(f"{c.name} gone for {bound:.0f} s since period {c.gone_period} (of {col.K}): "
                               f"ending the run (--role-gone-timeout)")


def _print_what_ran(col, children, out, K: int, as_json: bool) -> None:
    """After an interrupt or an error: what ran, so nothing ends in silence."""
    done = col.progress() + 1 if col is not None else 0
    info = {"interrupted": True, "periods_done": done, "periods": K, "mcap": out,
            "role_outages": col.outages if col is not None else [],
            "role_freezes": col.freezes if col is not None else [],
            "not_recorded": col.not_recorded() if col is not None else 0,
            "exit_codes": {c.name: c.proc.returncode for c in children}}
    if col is not None and done:
        info["dl_lost_samples"] = int(sum(col.agent_lost.values()))
        info["periods_with_control"] = len(col.controlled)
    if as_json:
        json.dump(info, sys.stdout)
        sys.stdout.write("\n")
    print(f"isac-ota run: ran {done} of {K} periods"
          + (f", {info['periods_with_control']} with control" if "periods_with_control" in info else "")
          + (f"; {info['not_recorded']} frames not recorded" if info["not_recorded"] else "")
          + (f"; log {out}" if out else ""), file=sys.stderr)
    print(f"isac-ota run: exit codes {info['exit_codes']}", file=sys.stderr)


def _wait_alive(bus, children, expected, timeout, run_id, prefix) -> None:
    t_end = time.time() + timeout
    seen: set = set()
    root = f"{prefix}/{run_id}/alive/"
    while time.time() < t_end:
        seen = {k[len(root):] for k in bus.alive_list(timeout=0.5) if k.startswith(root)}
        if expected <= seen:
            return
        dead = [c for c in children if c.proc.poll() is not None]
        if dead:
            raise RuntimeError("process(es) exited during start-up: " + ", ".join(
                f"{c.name} rc={c.proc.returncode}" for c in dead) + "\n" + dead[0].tail())
        time.sleep(0.2)
    raise RuntimeError(f"not alive after {timeout:.0f} s: {sorted(expected - seen)}")


def _senders(expected) -> set:
    """The Bus senders among the liveliness names 'role/ident' (the recorder and foxglove-live have their own sessions)."""
    return {ident for name in expected for role, ident in [name.split("/", 1)] if role not in ("recorder", "foxglove")}


def wait_routes(bus, senders: set, timeout: float, round_s: float = 0.25) -> float:
    """Block until every process in ``senders`` and the launcher hear each other on the run's keys
    (``Bus.mesh_join``: one round = a nonce; each process says whom it heard in it); returns the
    seconds it took.  RuntimeError after ``timeout`` naming the routes still missing."""
    import queue as _queue

    need = set(senders) | {bus.sender}
    inbox: _queue.SimpleQueue = _queue.SimpleQueue()
    sub = bus.session.declare_subscriber(bus.mesh_key("heard", "*"),
                                         lambda s: inbox.put(s.payload.to_bytes()))
    if getattr(bus, "mesh_state", None) is None:
        bus.mesh_join()
    t_begin = time.time()
    nonce, heard = 0, {}
    try:
        while time.time() - t_begin < timeout:
            nonce += 1
            heard = {}
            bus.session.put(bus.mesh_key("round", bus.sender), str(nonce))
            t_round = time.time() + round_s
            round_s = min(2.0, 1.5 * round_s)   # a loaded machine: give later rounds longer
            while time.time() < t_round:
                try:
                    msg = json.loads(inbox.get(timeout=0.02))
                    if msg.get("nonce") == nonce and msg.get("from") in need:   # heard lists only grow
                        heard[msg["from"]] = heard.get(msg["from"], set()) | set(msg.get("heard", []))
                except _queue.Empty:
                    pass
                except (ValueError, TypeError, AttributeError):   # not our JSON: ignore
                    pass
                mine = bus.mesh_state
                heard[bus.sender] = set(mine["heard"]) if mine["nonce"] == nonce else set()
                if all(need <= heard.get(p, set()) for p in need):
                    return time.time() - t_begin
    finally:
        try:
            sub.undeclare()
        except Exception:
            pass
    missing = sorted(f"{a} <- {b}" for a in need for b in need - heard.get(a, set()))
    raise RuntimeError(f"not every process hears every other after {timeout:.0f} s: "
                       f"{', '.join(missing[:12])}{' ...' if len(missing) > 12 else ''}")


def _stop(bus, children, run_id, col, grace: float = 15.0) -> dict:
    """CONTROL STOP to all, wait for exits (collecting final DIAGs), SIGTERM then SIGKILL stragglers."""
    from isac_ota.protocol.frames import Command, Control

    try:
        bus.put(Control(run_id, 0, 0, "launcher", time.time_ns(), Command.STOP))
    except Exception:
        pass
    t_end = time.time() + grace
    roles = [c for c in children if c.name != "recorder"]   # the recorder last: it records their final DIAGs
    while time.time() < t_end and any(c.proc.poll() is None for c in roles):
        try:
            for f in bus.drain(0.05):
                if col is not None:
                    col.add(f)
        except Exception:
            time.sleep(0.05)
    if len(roles) < len(children) and bus is not None:
        try:   # the last final DIAGs on their way to the recorder
            for f in bus.drain(0.5):
                if col is not None:
                    col.add(f)
        except Exception:
            pass
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        live = [c for c in children if c.proc.poll() is None]
        if not live:
            break
        if sig == signal.SIGTERM and any(c.name == "recorder" for c in live):
            wait = 30.0   # the recorder writes what it has queued and the footer: a KILL would lose both
        for c in live:
            try:
                os.killpg(c.proc.pid, sig)
            except ProcessLookupError:
                pass
        t_end = time.time() + wait
        while time.time() < t_end and any(c.proc.poll() is None for c in live):
            time.sleep(0.05)
    try:  # final DIAGs still queued
        for f in bus.drain(0.1):
            if col is not None:
                col.add(f)
    except Exception:
        pass
    codes = {}
    for c in children:
        codes[c.name] = c.proc.returncode
        c.log.close()
    return codes


class Collector:
    """What the launcher hears: POSE (states), DIAG (BS, agents, channel emulator, finals), SENSING."""

    def __init__(self, sc, roster: dict | None = None):
        from isac_ota.controller import object_geometry
        from isac_ota.reference import make_reference

        self.sc = sc
        self.N, self.K = sc.swarm.uavs, sc.swarm.periods
        # the run's roster ({agent process: [lo, hi]}): a UAV's POSE only from the process hosting it
        # (as the channel emulator takes its uplink); another sender's is counted in ``rejected_roster``, not kept
        self.owner: list | None = None
        if roster:
            self.owner = [None] * self.N
            for proc, (lo, hi) in roster.items():
                for n in range(max(0, int(lo)), min(self.N - 1, int(hi)) + 1):
                    self.owner[n] = str(proc)
        # sender -> the UAVs it hosts, for a POSE_BATCH's rows at once
        self._owned = {p: np.array([o == p for o in self.owner]) for p in set(self.owner) - {None}} \
            if self.owner is not None else {}
        self.rejected_roster = 0
        self.states = np.full((self.K + 1, self.N, 6), np.nan)
        self.refs = make_reference(sc, self.K).x
        self.have = np.zeros((self.K + 1, self.N), bool)
        self.alpha_true = object_geometry(sc)[1]
        self.alpha_ul: dict[int, float] = {}
        self.alpha_dl: dict[int, float] = {}
        self.snr: dict[int, float] = {}
        self.bs_diag: dict[int, object] = {}
        self.agent_lat: dict[int, float] = {}
        self.agent_miss: dict[str, int] = {}
        self.agent_miss_k: dict[int, int] = {}   # period -> agent processes that missed it
        self.agent_lost: dict[str, int] = {}
        self.finals: dict[str, dict] = {}
        self.air_diag: dict = {}
        self.ideal = sc.downlink.mode == "ideal"
        self.vehicle_events: list = []   # [period, uav, 'gone' | 'rejoined'] from the agents' LOG frames
        self.top = -1                    # the latest period any BS / agent DIAG reported
        self.controlled: set = set()     # periods in which control reached at least one UAV
        self.outages: list = []          # roles gone and back (launch._check_roles)
        self.freezes: list = []          # roles stopped (SIGSTOP) and continued (launch._check_stopped)
        self._t_frozen_check = 0.0
        self.record_error: str | None = None   # the recorder's write error (its LOG frame), at once

    def add(self, f) -> bool:
        from isac_ota.protocol.schema import Kind

        k = f.period
        if f.KIND == Kind.POSE_BATCH:   # as its POSEs one by one would be, without making 50 frames
            uavs = np.asarray(f.uavs, np.int64)
            inside = (uavs >= 0) & (uavs < self.N)
            if self.owner is not None:
                mine = self._owned.get(f.sender)
                owned = mine[np.clip(uavs, 0, self.N - 1)] if mine is not None else np.zeros(len(uavs), bool)
                foreign = inside & ~owned
                self.rejected_roster += int(foreign.sum())
                inside &= ~foreign
            if not 0 <= k <= self.K:
                return False
            new = inside.copy()
            new[inside] = ~self.have[k, uavs[inside]]
            if not new.any():
                return False
            self.states[k, uavs[new]] = f.states[new]
            self.have[k, uavs[new]] = True
            return bool(self.have[k].all())
        if f.KIND == Kind.POSE:
            if self.owner is not None and 0 <= f.uav < self.N and self.owner[f.uav] != f.sender:
                self.rejected_roster += 1
                return False
            if 0 <= k <= self.K and 0 <= f.uav < self.N and not self.have[k, f.uav]:
                self.states[k, f.uav] = f.state
                self.have[k, f.uav] = True
                return bool(self.have[k].all())
        elif f.KIND == Kind.SENSING:
            self.alpha_ul[k] = f.alpha_ul
            if f.alpha_dl >= 0:
                self.alpha_dl[k] = f.alpha_dl
            if f.snr_db != -1.0:
                self.snr[k] = f.snr_db
        elif f.KIND == Kind.DIAG:
            if f.extra.get("final"):
                self.finals[f.sender] = f.extra
            elif f.sender == "bs":
                self.bs_diag[k] = f
                self.top = max(self.top, k)
            elif f.sender.startswith("agent"):
                self.top = max(self.top, k)
                lo, hi = (f.extra.get("uavs") or [0, -1])[:2]
                if not f.extra.get("a_missing") and f.lost_slots < 3 * (int(hi) - int(lo) + 1):
                    self.controlled.add(k)
                self.agent_lat[k] = max(self.agent_lat.get(k, 0.0), f.t_period_ms)
                if f.deadline_miss:
                    self.agent_miss_k[k] = self.agent_miss_k.get(k, 0) + 1
                self.agent_miss[f.sender] = f.deadline_misses_total
                self.agent_lost[f.sender] = f.lost_slots_total
            elif f.sender == "air" and f.phase_end is not None:
                self.air_diag[f.phase_end.phase] = f
        elif f.KIND == Kind.LOG and f.sender == "recorder" and f.message.startswith("recorder: cannot write"):
            if self.record_error is None:
                self.record_error = f.message
                print(f"isac-ota run: {f.message}", file=sys.stderr, flush=True)
        elif f.KIND == Kind.LOG and f.message.startswith("UAV ") and f.message.endswith(("gone", "rejoined")):
            _, uav, what = f.message.split(" ", 2)
            self.vehicle_events.append([int(k), int(uav), what])
            print(f"isac-ota run: {f.sender}: {f.message} (period {k})", file=sys.stderr, flush=True)
        return False

    def misses_so_far(self) -> str:
        bs = sum(1 for x in self.bs_diag.values() if x.deadline_miss)
        return f"deadline misses bs {bs} agents {len(self.agent_miss_k)}"

    def begun(self) -> bool:
        return bool(self.have[0].all())

    def frontier(self) -> int:
        """The period the run is at (a late joiner starts there): after the latest reported one."""
        return min(self.K, max(self.top + 1, self.progress(), 0))

    def not_recorded(self) -> int:
        st = self.finals.get("recorder", {}).get("stats", {})
        return int(st.get("not_recorded", 0) or 0)

    def progress(self) -> int:
        full = np.nonzero(self.have.all(axis=1))[0]
        return int(full.max()) if len(full) else -1

    def complete(self, grace_s: float = 2.0) -> bool:
        """Every final POSE and the BS's last DIAG are in; the last SENSING (after the echo) too,
        or ``grace_s`` passed since (a period whose downlink failed has no SENSING)."""
        import time as _t

        if not (bool(self.have[self.K].all()) and (self.K - 1) in self.bs_diag):
            return False
        if (self.K - 1) in self.alpha_ul:
            return True
        self._t_final = getattr(self, "_t_final", None) or _t.time()
        return _t.time() - self._t_final > grace_s

    def summary(self) -> dict:
        K = self.K
        e = self.states[:K] - self.refs[:K]
        # a period some agent skipped in real time (behind the schedule) has no POSE for its UAVs: the
        # means are over the (period, UAV) states that were reported; the count of the others is listed
        seen = np.isfinite(e).all(axis=2)
        err = np.abs(e)
        per_k = ([float(v) for v in np.mean(err, axis=(1, 2))] if seen.all() else
                 [float(np.mean(err[k][seen[k]])) if seen[k].any() else float("nan") for k in range(K)])
        finite = [v for v in per_k if np.isfinite(v)]

        def _mean(a):   # nan when no POSE was heard at all (printed as such)
            return float(np.mean(a)) if np.size(a) else float("nan")

        s = RunSummary(self.sc.controller.kind, self.N, self.sc.bs.antennas_rx, K,
                       state_error=per_k,
                       mean_abs_state_error=float(np.mean(per_k)) if seen.all() else _mean(err[seen]),
                       final_state_error=finite[-1] if finite else float("nan"),
                       # the same mean, split by unit: position entries (m) and velocity entries (m/s)
                       mean_abs_position_error_m=_mean(err[:, :, :3] if seen.all() else err[seen][:, :3]),
                       mean_abs_velocity_error_mps=_mean(err[:, :, 3:] if seen.all() else err[seen][:, 3:]))
        s.extra["poses_missing"] = int((~seen).sum())
        s.sensing_error_ul_rad, s.sensing_missing_ul = sensing_error(self.alpha_ul.values(), self.alpha_true)
        s.sensing_error_dl_rad, _ = sensing_error(self.alpha_dl.values(), self.alpha_true)
        s.sensing_missing_ul = s.sensing_missing_ul or None
        if self.snr:
            s.min_sensing_snr_db = float(min(self.snr.values()))
        d = [x for x in self.bs_diag.values() if x.solver_status not in ("skipped", "failed")]
        pw = [x.extra["dl_power_w_max"] for x in d if "dl_power_w_max" in x.extra]
        if pw:
            s.dl_power_w_max = float(max(pw))
        if d:
            s.timings_ms = {"uplink": float(np.median([x.t_uplink_ms for x in d])),
                            "sensing": float(np.median([x.t_sensing_ms for x in d])),
                            "downlink": float(np.median([x.t_solve_ms for x in d])),
                            "bs_period": float(np.median([x.t_period_ms for x in d]))}
        s.links = link_counts(self.bs_diag[max(self.bs_diag)] if self.bs_diag else None, self.agent_miss, self.agent_lost)
        lat = np.array([self.agent_lat[k] for k in sorted(self.agent_lat)])
        s.period_latency_ms_p50 = float(np.percentile(lat, 50)) if len(lat) else None
        s.period_latency_ms_p99 = float(np.percentile(lat, 99)) if len(lat) else None
        out = s.extra
        out["deadline_miss_periods_bs"] = sorted(k for k, x in self.bs_diag.items() if x.deadline_miss)
        out["deadline_miss_periods_agents"] = sorted(self.agent_miss_k)
        out["bs_skipped"] = int(self.finals.get("bs", {}).get("stats", {}).get("skipped", 0))
        # real time: periods agent processes skipped because their apply time passed before they began
        out["agent_periods_skipped"] = int(sum(v.get("stats", {}).get("skipped", 0) for p, v in self.finals.items()
                                               if p.startswith("agent")))
        # real time: periods whose downlink solve hit its deadline and sent the best feasible point
        out["downlink_time_limited"] = int(sum(1 for x in self.bs_diag.values() if x.solver_status == "time-limit"))
        air = self.finals.get("air", {}).get("stats", {})
        out["air"] = air
        out["rejects"] = {p: v.get("rejects_total", 0) for p, v in self.finals.items()}
        out["rejects_by_process"] = {p: v.get("rejects", {}) for p, v in self.finals.items()}
        out["process_errors"] = {p: v.get("errors", 0) for p, v in self.finals.items()}
        # frames each process decoded / handed to its core / still queued when it stopped (finish())
        out["frames"] = {p: {"received": v.get("received"), "handled": v.get("handled"),
                             "queued_at_exit": v.get("queued_at_exit")} for p, v in self.finals.items()}
        out["frames_unhandled"] = int(sum(v.get("unhandled") or 0 for v in self.finals.values()))
        out["vehicle"] = self.sc.vehicle.backend
        out["vehicle_events"] = self.vehicle_events
        out["uavs_gone"] = sorted({n for v in self.finals.values() for n in v.get("stats", {}).get("uavs_gone", [])})
        out["uavs_rejoined"] = sorted({n for _, n, what in self.vehicle_events if what == "rejoined"})
        # commands the agents clipped to each vehicle's achievable acceleration / speed (vehicle.limits)
        clipped = {int(n): int(c) for v in self.finals.values() for n, c in v.get("stats", {}).get("clipped", {}).items()}
        out["clipped_commands"] = {str(n): clipped[n] for n in sorted(clipped)}
        out["clipped_commands_total"] = int(sum(clipped.values()))
        out["vehicles_handed_back"] = {n: w for v in self.finals.values()
                                       for n, w in v.get("stats", {}).get("handed_back", {}).items()}
        out["periods_with_control"] = len(self.controlled)
        out["poses_rejected_roster"] = self.rejected_roster   # POSEs from a sender not hosting the UAV
        rs = self.finals.get("recorder", {}).get("stats", {})
        out["record_error"] = self.record_error or rs.get("write_error")
        return s.to_dict()
