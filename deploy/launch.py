"""`isac-ota run`: the distributed emulation on this machine, every role its own OS process.

Starts the recorder, the channel emulator (air), the BS and the agents (``--agents-per-process``
UAVs each) as ``python -m deploy.cli <role> ...`` children in their own process groups, all in
Zenoh peer mode on loopback (the launcher listens on a free 127.0.0.1 port; every child connects
to it and listens on 127.0.0.1:0; gossip meshes them; multicast scouting is off).  Waits for all
liveliness tokens, sends CONTROL START, collects POSE / DIAG / SENSING until the final POSE (K)
of every UAV, sends CONTROL STOP, waits for the children to exit (killing any that hang), and
prints a summary (``--json``: the keys of ``simulate --json`` plus mcap, lost_slots,
deadline_misses, period_latency_ms_p50/p99).  Ctrl-C stops everything cleanly.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from deploy.scenario_args import add_scenario_arguments, scenario_from_args


def add_arguments(p):
    add_scenario_arguments(p)
    g = p.add_argument_group("emulation")
    g.add_argument("--clock", choices=("lockstep", "realtime"), help="clock mode (default: scenario, lockstep)")
    g.add_argument("--out", metavar="LOG.mcap", help="MCAP log (default: run-<id>.mcap in the current directory)")
    g.add_argument("--no-record", action="store_true", help="do not start the recorder")
    g.add_argument("--ul-loss", type=float, metavar="P", help="loss probability of an uplink slot at the BS")
    g.add_argument("--ul-uav-loss", type=float, metavar="P", help="loss probability of a UAV's uplink sample")
    g.add_argument("--dl-loss", type=float, metavar="P", help="loss probability of a UAV's downlink sample")
    g.add_argument("--latency-ms", type=float, metavar="MS", help="fixed one-way air latency")
    g.add_argument("--jitter-ms", type=float, metavar="MS", help="uniform latency jitter")
    g.add_argument("--phase-timeout", type=float, metavar="S", help="lockstep phase timeout")
    g.add_argument("--agents-per-process", type=int, default=10, metavar="M", help="UAVs hosted per agent process")
    g.add_argument("--run-id", metavar="ID", help="run id (default: generated)")
    g.add_argument("--connect", metavar="ENDPOINTS", help="Zenoh endpoints for every process (multi-host)")
    g.add_argument("--listen", metavar="ENDPOINTS", help="the launcher's listen endpoint (default tcp/127.0.0.1:<free>)")
    g.add_argument("--states-out", metavar="FILE.npy", help="write the (K+1, N, 6) state trajectory from the POSE frames")
    g.add_argument("--start-timeout", type=float, default=60.0, metavar="S", help="wait this long for every process to be alive")
    g.add_argument("--stall-timeout", type=float, default=None, metavar="S", help="abort when no period completes for S (default: 3 phase timeouts + 10 s)")
    g.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    g.add_argument("--log-level", default="WARNING", help="children's log level")
    g.add_argument("--keep-logs", action="store_true", help="keep the children's stderr logs")
    g.add_argument("--no-foxglove", action="store_true", help="record without the derived Foxglove channels")
    g.add_argument("--no-probe", action="store_true",
                   help="realtime: do not run the platform stall probe beside the run (deploy/platform_probe.py)")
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
    from channel_emulator.main import check_controller
    check_controller(sc, "run")
    return sc


RT_LEAD_S = 3.0   # realtime: period 0 starts this long after START; the Zenoh peers are still meshing
                  # and the first frames on each key are slow for the first ~1-2 s (at N=50 a 1 s
                  # lead missed periods 0-12)


def agent_ranges(n: int, per: int) -> list[tuple[int, int]]:
    per = max(1, per)
    return [(lo, min(n, lo + per) - 1) for lo in range(0, n, per)]


class Child:
    def __init__(self, name: str, argv: list[str], logdir: str):
        self.name = name
        self.log_path = os.path.join(logdir, f"{name}.log")
        self.log = open(self.log_path, "wb")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")   # one BLAS thread per process: N processes share few cores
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
    from deploy.zenoh_session import LOOPBACK, Bus, free_port
    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import Command, Control

    sc = build_scenario(args)
    N, K, em = sc.swarm.uavs, sc.swarm.periods, sc.emulation
    run_id = args.run_id or f"r{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    out = None if args.no_record else os.path.abspath(args.out or f"run-{run_id}.mcap")
    tmp = tempfile.mkdtemp(prefix=f"isac-{run_id}-")
    scen_path = os.path.join(tmp, "scenario.json")
    with open(scen_path, "w") as fh:
        json.dump(sc.to_dict(), fh)

    if args.connect:
        hub_listen, child_connect = args.listen, args.connect
    else:
        hub = args.listen or f"tcp/{LOOPBACK}:{free_port()}"
        hub_listen, child_connect = hub, hub
    bus = Bus(sc, run_id, "launcher", listen=hub_listen, connect=args.connect)
    pre = em.prefix
    for k in (keys.pose_all(run_id, pre), keys.pose_batch_all(run_id, pre), f"{keys.root(run_id, pre)}/diag/*",
              keys.sense(run_id, pre), f"{keys.root(run_id, pre)}/log/*"):
        bus.subscribe(k)

    common = ["--run", run_id, "--scenario-json", scen_path, "--connect", child_connect,
              "--log-level", args.log_level]
    if not args.connect:
        common += ["--listen", f"tcp/{LOOPBACK}:0"]
    children: list[Child] = []
    vehicle_hosts: list[Child] = []   # built-in vehicles: stopped after the Zenoh roles
    expected = {f"air/air", "bs/bs"}
    t_launch = time.time()
    summary: dict = {}
    rc = 0
    try:
        if out:
            rec = ["record", "--run", run_id, "--out", out, "--prefix", pre, "--connect", child_connect,
                   "--no-multicast", "--config", scen_path, "--id", "0", "--log-level", args.log_level]
            if not getattr(args, "no_foxglove", False):
                rec += ["--foxglove"]
            if not args.connect:
                rec += ["--listen", f"tcp/{LOOPBACK}:0"]
            children.append(Child("recorder", rec, tmp))
            expected.add("recorder/0")
        children.append(Child("air", ["channel", *common], tmp))
        children.append(Child("bs", ["bs", *common], tmp))
        vurls = _start_vehicle_hosts(sc, args, scen_path, tmp, vehicle_hosts)
        for lo, hi in agent_ranges(N, args.agents_per_process):
            ident = f"agent-{lo}" if lo == hi else f"agent-{lo}-{hi}"
            va = ["--vehicle-urls", ",".join(vurls[n] for n in range(lo, hi + 1))] if vurls else []
            children.append(Child(ident, ["agent", *common, "--ids", f"{lo}-{hi}", *va], tmp))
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
            probe = subprocess.Popen([sys.executable, "-m", "deploy.platform_probe", "--out", probe_path],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(0.5)  # let gossip finish meshing the peers
        t_start_wall = time.time()
        t0_ns = int((t_start_wall + (RT_LEAD_S if em.clock == "realtime" else 0.0)) * 1e9)
        start = Control(run_id, 0, 0, "launcher", time.time_ns(), Command.START, K - 1, {"t0_ns": t0_ns})
        bus.put(start)
        col = Collector(sc)
        from deploy.zenoh_session import quiet_gc
        quiet_gc()
        stall = args.stall_timeout or (3 * em.phase_timeout_s + 10.0)
        last_progress = time.time()
        last_start = time.time()
        while not col.complete():
            for f in bus.drain(0.05):
                if col.add(f):
                    last_progress = time.time()
            now = time.time()
            if not col.begun() and now - last_start > 1.0:
                start.t_send_ns = time.time_ns()
                bus.put(start)   # repeated until every agent has begun (processes ignore duplicates)
                last_start = now
            if now - last_progress > stall:
                raise RuntimeError(f"no progress for {stall:.0f} s (period {col.progress()} of {K})")
            dead = [c for c in children if c.proc.poll() is not None]
            if dead:
                raise RuntimeError("process(es) exited early: " + ", ".join(
                    f"{c.name} rc={c.proc.returncode}" for c in dead) + "\n" + dead[0].tail())
        t_end_wall = time.time()
    except KeyboardInterrupt:
        print("isac-ota run: interrupted, stopping the processes", file=sys.stderr)
        rc = 130
        col = locals().get("col")
    except RuntimeError as exc:
        print(f"isac-ota run: {exc}", file=sys.stderr)
        rc = 1
        col = locals().get("col")
    finally:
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
    if rc:
        for c in children:
            if c.proc.returncode not in (0, None):
                print(f"--- {c.name} (rc={c.proc.returncode}) ---\n{c.tail()}", file=sys.stderr)
        return rc
    summary = col.summary()
    if probe is not None:
        summary.update(platform_summary(summary, probe_path, t0_ns / 1e9, sc.swarm.dt, t_end_wall - t_start_wall))
    summary.update({"mcap": out, "run": run_id, "clock": em.clock, "exit_codes": codes,
                    "wall_s": t_end_wall - t_start_wall, "launch_s": t_start_wall - t_launch,
                    "logs": tmp if args.keep_logs else None})
    if args.states_out:
        np.save(args.states_out, col.states)
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        for c in children:
            if codes.get(c.name) not in (0,):
                print(f"--- {c.name} (rc={codes.get(c.name)}) ---\n{c.tail()}", file=sys.stderr)
        rc = 1
    if not args.keep_logs:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        _print_summary(summary)
    return rc


def platform_summary(summary: dict, probe_path: str, t0: float, dt: float, seconds: float) -> dict:
    """The run's platform stalls and which BS deadline misses they explain (``platform_probe``)."""
    from deploy.platform_probe import attribute_misses, read_events, stats

    events = read_events(probe_path)
    explained, unexplained = attribute_misses(summary.get("deadline_miss_periods_bs", []), t0, dt, events)
    return {"platform_stalls": stats(events, seconds),
            "deadline_misses_bs_explained": len(explained),
            "deadline_miss_periods_bs_unexplained": unexplained}


def _start_vehicle_hosts(sc, args, scen_path, tmp, hosts: list, timeout: float = 30.0) -> dict | None:
    """vehicle.backend = builtin: one `isac-ota vehicle --fleet` process per agent range (each serves
    that range's built-in vehicles on free loopback ports); returns {uav: connection string}."""
    if sc.vehicle.backend != "builtin":
        return None
    faults = [a for f in getattr(args, "vehicle_fault", []) or [] for a in ("--fault", f)]
    files = []
    for lo, hi in agent_ranges(sc.swarm.uavs, args.agents_per_process):
        path = os.path.join(tmp, f"vehicles-{lo}-{hi}.json")
        hosts.append(Child(f"vehicles-{lo}-{hi}", ["vehicle", "--fleet", "--scenario-json", scen_path,
                                                   "--ids", f"{lo}-{hi}", "--urls-out", path, *faults], tmp))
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


def _stop(bus, children, run_id, col, grace: float = 15.0) -> dict:
    """CONTROL STOP to all, wait for exits (collecting final DIAGs), SIGTERM then SIGKILL stragglers."""
    from isac_ota.protocol.frames import Command, Control

    try:
        bus.put(Control(run_id, 0, 0, "launcher", time.time_ns(), Command.STOP))
    except Exception:
        pass
    t_end = time.time() + grace
    while time.time() < t_end and any(c.proc.poll() is None for c in children):
        try:
            for f in bus.drain(0.05):
                if col is not None:
                    col.add(f)
        except Exception:
            time.sleep(0.05)
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        live = [c for c in children if c.proc.poll() is None]
        if not live:
            break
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
    """What the launcher hears: POSE (states), DIAG (BS, agents, air, finals), SENSING."""

    def __init__(self, sc):
        from bs_controller.core import geometry
        from isac_ota.reference import make_reference

        self.sc = sc
        self.N, self.K = sc.swarm.uavs, sc.swarm.periods
        self.states = np.full((self.K + 1, self.N, 6), np.nan)
        self.refs = make_reference(sc, self.K).x
        self.have = np.zeros((self.K + 1, self.N), bool)
        self.alpha_true = geometry(sc)[1]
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

    def add(self, f) -> bool:
        from isac_ota.protocol.schema import Kind

        k = f.period
        if f.KIND == Kind.POSE_BATCH:
            done = False
            for p in f.poses():
                done = self.add(p) or done
            return done
        if f.KIND == Kind.POSE:
            if k <= self.K and 0 <= f.uav < self.N and not self.have[k, f.uav]:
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
            elif f.sender.startswith("agent"):
                self.agent_lat[k] = max(self.agent_lat.get(k, 0.0), f.t_period_ms)
                if f.deadline_miss:
                    self.agent_miss_k[k] = self.agent_miss_k.get(k, 0) + 1
                self.agent_miss[f.sender] = f.deadline_misses_total
                self.agent_lost[f.sender] = f.lost_slots_total
            elif f.sender == "air":
                self.air_diag[f.extra.get("phase")] = f
        elif f.KIND == Kind.LOG and f.message.startswith("UAV ") and f.message.endswith(("gone", "rejoined")):
            _, uav, what = f.message.split(" ", 2)
            self.vehicle_events.append([int(k), int(uav), what])
            print(f"isac-ota run: {f.sender}: {f.message} (period {k})", file=sys.stderr, flush=True)
        return False

    def begun(self) -> bool:
        return bool(self.have[0].all())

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
        state_error = [float(v) for v in np.mean(np.abs(e), axis=(1, 2))]
        out = {
            "controller": self.sc.controller.kind,
            "uavs": self.N,
            "antennas": self.sc.bs.antennas_rx,
            "periods": K,
            "state_error": state_error,
            "mean_abs_state_error": float(np.mean(state_error)),
            "final_state_error": float(state_error[-1]),
        }
        if self.alpha_ul:
            out["sensing_error_ul_rad"] = float(np.mean([abs(a - self.alpha_true) for a in self.alpha_ul.values()]))
        if self.alpha_dl:
            out["sensing_error_dl_rad"] = float(np.mean([abs(a - self.alpha_true) for a in self.alpha_dl.values()]))
        if self.snr:
            out["min_sensing_snr_db"] = float(min(self.snr.values()))
        d = [x for x in self.bs_diag.values() if x.solver_status not in ("skipped", "failed")]
        pw = [x.extra["dl_power_w_max"] for x in d if "dl_power_w_max" in x.extra]
        if pw:
            out["dl_power_w_max"] = float(max(pw))
        out["timings_ms"] = {}
        if d:
            out["timings_ms"] = {"uplink": float(np.median([x.t_uplink_ms for x in d])),
                                 "sensing": float(np.median([x.t_sensing_ms for x in d])),
                                 "downlink": float(np.median([x.t_solve_ms for x in d])),
                                 "bs_period": float(np.median([x.t_period_ms for x in d]))}
        last = self.bs_diag[max(self.bs_diag)] if self.bs_diag else None
        out["lost_slots"] = int(last.lost_slots_total) if last else 0
        bs_miss = int(last.deadline_misses_total) if last else 0
        ag_miss = int(sum(self.agent_miss.values()))
        out["deadline_misses"] = bs_miss + ag_miss
        out["deadline_misses_bs"] = bs_miss
        out["deadline_misses_agents"] = ag_miss
        out["dl_lost_samples"] = int(sum(self.agent_lost.values()))
        out["deadline_miss_periods_bs"] = sorted(k for k, x in self.bs_diag.items() if x.deadline_miss)
        out["deadline_miss_periods_agents"] = sorted(self.agent_miss_k)
        lat = np.array([self.agent_lat[k] for k in sorted(self.agent_lat)])
        out["period_latency_ms_p50"] = float(np.percentile(lat, 50)) if len(lat) else None
        out["period_latency_ms_p99"] = float(np.percentile(lat, 99)) if len(lat) else None
        out["bs_skipped"] = int(self.finals.get("bs", {}).get("stats", {}).get("skipped", 0))
        # real time: periods whose downlink solve hit its deadline and sent the best feasible point
        out["downlink_time_limited"] = int(sum(1 for x in self.bs_diag.values() if x.solver_status == "time-limit"))
        air = self.finals.get("air", {}).get("stats", {})
        out["air"] = air
        out["rejects"] = {p: v.get("rejects_total", 0) for p, v in self.finals.items()}
        out["rejects_by_process"] = {p: v.get("rejects", {}) for p, v in self.finals.items()}
        out["process_errors"] = {p: v.get("errors", 0) for p, v in self.finals.items()}
        out["vehicle"] = self.sc.vehicle.backend
        out["vehicle_events"] = self.vehicle_events
        out["uavs_gone"] = sorted({n for v in self.finals.values() for n in v.get("stats", {}).get("uavs_gone", [])})
        out["uavs_rejoined"] = sorted({n for _, n, what in self.vehicle_events if what == "rejoined"})
        return out


def _print_summary(s: dict) -> None:
    print(f"controller {s['controller']}  clock {s['clock']}  run {s['run']}")
    print(f"uavs {s['uavs']}  antennas {s['antennas']}  periods {s['periods']}")
    print(f"mean |x - x_ref|     {s['mean_abs_state_error']:.6g}")
    print(f"final |x - x_ref|    {s['final_state_error']:.6g}")
    for key, label in (("sensing_error_ul_rad", "uplink sensing error"), ("sensing_error_dl_rad", "downlink sensing error")):
        if key in s:
            print(f"{label:<20} {s[key]:.4g} rad")
    print(f"lost uplink slots    {s['lost_slots']}   lost downlink samples {s['dl_lost_samples']}")
    print(f"deadline misses      {s['deadline_misses']} (bs {s['deadline_misses_bs']}, agents {s['deadline_misses_agents']})")
    if s.get("downlink_time_limited"):
        print(f"downlink time-limited {s['downlink_time_limited']} periods (the solver's deadline: best feasible point sent)")
    if "platform_stalls" in s:
        ps = s["platform_stalls"]
        print(f"platform stalls      {ps['stalls_gt5ms']} > 5 ms, {ps['stalls_gt20ms']} > 20 ms (worst {ps['worst_ms']} ms): "
              f"they explain {s['deadline_misses_bs_explained']} of the BS's {s['deadline_misses_bs']} misses")
    if s["period_latency_ms_p50"] is not None:
        print(f"period latency       p50 {s['period_latency_ms_p50']:.2f} ms  p99 {s['period_latency_ms_p99']:.2f} ms")
    print(f"wall time            {s['wall_s']:.2f} s  ({s['periods'] / max(s['wall_s'], 1e-9):.1f} periods/s)")
    print(f"vehicles             {s.get('vehicle')}  events {s.get('vehicle_events') or 'none'}"
          + (f"  gone at the end: {s['uavs_gone']}" if s.get("uavs_gone") else ""))
    print(f"exit codes           {s['exit_codes']}")
    if s["mcap"]:
        print(f"mcap                 {s['mcap']}")
