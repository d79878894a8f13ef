"""Real-time benchmark: N agents at dt = 20 ms on this machine, every role its own process.

    python benchmarks/realtime_swarm.py [--uavs 10,50] [--periods 300] [--downlinks ideal,sca]
                                        [--before REV] [--after-exclude PATHS] [--save FILE.json]
                                        [-- extra run args]

Runs ``isac-ota run --clock realtime --vehicle integrator`` for every N and downlink (ideal, and SCA
with the fast solver) and prints deadline misses, lost slots and the p50/p99 period latency (agent
side: period start -> control applied).  With ``--before REV`` (e.g. HEAD) the same matrix also runs
on that git revision (exported with ``git archive`` to a temporary tree) and the table shows
before/after side by side.

First it probes the platform: one idle process sleeping 1 ms at a time for ``--probe-s`` seconds,
counting wake-ups more than 5 ms late.  On a Firecracker VM (this machine) the vCPUs stall for
10-70 ms a few times a second even idle; each such stall costs one to three 20 ms periods whatever
the code does, so the deadline misses have a floor set by the machine, not by the emulation.

``--case full`` runs the full default stack instead: ``isac-ota run --clock realtime`` with nothing
stripped (built-in MAVLink vehicles in one host process, one agent process, the recorder
with its Foxglove channels, the SCA downlink), and adds a CPU table: CPU ms per period of each kind of
process (fleet, agent, air, BS, recorder, launcher, probe), from the run's own probe (utime + stime of
/proc/<pid>/stat over the run's periods).

    python benchmarks/realtime_swarm.py --case full --uavs 50 --periods 3000 [--before REV]

``speed_unit_ms`` is the machine's speed around each run (a fixed pure-Python unit's median CPU time
before and after it, averaged; larger = slower).  The same code's figures spread widely on this VM
(58-1360 BS misses of 3000 within an hour), so ``--repeat R`` runs each tree R times, alternating, and
the table shows every run's figure.

Last recorded figures: benchmarks/realtime_swarm_results.txt (table) and .json (every run).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOWNLINKS = {"ideal": ["--downlink", "ideal"], "sca": ["--downlink", "sca", "--downlink-solver", "fast"],
             "default": []}
CPU_GROUPS = ("fleet", "agent", "air", "bs", "recorder", "launcher", "probe")
ROWS = ["deadline_misses", "deadline_misses_bs", "bs_misses_not_stall", "bs_misses_not_stall_cpu_unchecked",
        "bs_misses_pct_no_stall20", "platform_stalls_gt20ms",
        "deadline_misses_agents", "skipped_bs", "lost_slots",
        "dl_lost_samples", "late_frames_air", "period_latency_ms_p50", "period_latency_ms_p99",
        "bs_solve_ms", "downlink_time_limited", "run_cpu_share", "speed_unit_ms", "exit_ok"]


def cpu_group(name: str) -> str:
    """The CPU table's row of a process name of the run (vehicles-0-9 -> fleet, agent-0-9 -> agent)."""
    return {"vehicles": "fleet"}.get(name.split("-")[0], name.split("-")[0])


def probe(seconds: float) -> dict:
    """Late wake-ups of an idle sleeper (the platform's scheduling hiccups; isac_ota/runtime/platform_probe.py)."""
    from isac_ota.runtime.platform_probe import probe as run_probe, stats

    s = stats(run_probe(seconds), seconds)
    return {"seconds": seconds, "late_wakeups_gt5ms_per_s": s["stalls_gt5ms_per_s"],
            "late_wakeups_gt20ms": s["stalls_gt20ms"], "worst_ms": s["worst_ms"]}


def speed_unit_ms(seconds: float = 1.5) -> float:
    """The machine's speed now: the median thread-CPU time of a fixed pure-Python work unit, repeated for
    ``seconds``, beside each run.  On this 2-vCPU VM a 3e6-iteration loop took 0.31-0.47 s in
    consecutive runs on the idle machine (12:50 UTC, 2026-12-22), and real-time runs of the same code
    gave 58-1360 BS misses of 3000 within the hour; this unit, taken idle before and after each run,
    read 5.2-5.4 ms for runs with 670 and 1360 misses alike: it does not explain the spread (the
    slowdown shows under load: the same code's CPU ms a period rose from 31.3 to 33.6-35.9)."""
    import statistics

    def unit() -> float:
        c = time.thread_time()
        x = 0
        for i in range(100_000):
            x += i * i
        return 1e3 * (time.thread_time() - c)

    t_end = time.perf_counter() + seconds
    v = [unit()]
    while time.perf_counter() < t_end:
        v.append(unit())
    return round(statistics.median(v), 3)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", default="10,50", help="comma list of N")
    p.add_argument("--periods", type=int, default=300)
    p.add_argument("--antennas", type=int, default=60)
    p.add_argument("--agents-per-process", type=int, default=50,
                   help="UAVs per agent process (50: one process; on 2 cores fewer processes keep the period better)")
    p.add_argument("--downlinks", default="ideal,sca", help="comma list: ideal, sca (SCA, fast solver)")
    p.add_argument("--dt", type=float, default=0.02)
    p.add_argument("--vehicle", default="integrator", choices=("integrator", "builtin"))
    p.add_argument("--case", default="matrix", choices=("matrix", "full"),
                   help="matrix: the stripped configuration per N and downlink; full: the default stack "
                        "(builtin vehicles in one host, recorder + Foxglove, SCA, one agent process)")
    p.add_argument("--before", metavar="REV", help="also run git revision REV (e.g. HEAD) and compare")
    p.add_argument("--after-exclude", metavar="PATHS",
                   help="run 'after' on HEAD plus the working tree's changes except these comma-separated "
                        "paths (e.g. a file someone else is editing)")
    p.add_argument("--probe-s", type=float, default=5.0, help="platform probe length (0: none)")
    p.add_argument("--repeat", type=int, default=1,
                   help="run each tree this many times, alternating before / after (the machine's speed drifts: "
                        "one run says little; the table shows every run's figure)")
    p.add_argument("--save", metavar="FILE.json", help="write every figure to this JSON file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--keep-mcap", metavar="DIR", help="--case full: keep each run's MCAP log in DIR "
                                                      "(for benchmarks/rt_timeline.py)")
    args, extra = p.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    plat = probe(args.probe_s) if args.probe_s > 0 else None
    trees = [("after", ROOT if not args.after_exclude else export("HEAD", args.after_exclude))]
    if args.before:
        trees.insert(0, ("before", export(args.before)))
    results = []
    if args.case == "full":
        args.downlinks, args.vehicle = "default", "builtin"
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    for n in [int(x) for x in args.uavs.split(",")]:
        for dl in args.downlinks.split(","):
            for rep in range(args.repeat):
                for label, tree in trees:
                    r = run_one(args, n, dl, tree, extra)
                    r.update({"tree": label, "rev": args.before if label == "before" else "worktree", "rep": rep})
                    results.append(r)
                    print(f"  {label:<6} N={n:<3} {dl:<5} misses {r['deadline_misses']} lost {r['lost_slots']} "
                          f"p50 {r['period_latency_ms_p50']} p99 {r['period_latency_ms_p99']} "
                          f"speed unit {r['speed_unit_ms']} ms", file=sys.stderr)
    out = {"platform": plat, "periods": args.periods, "dt_ms": 1e3 * args.dt, "cpus": os.cpu_count(),
           "vehicle": args.vehicle, "case": args.case, "load_before": os.getloadavg(), "runs": results,
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    if args.save:
        with open(args.save, "w") as fh:
            json.dump(out, fh, indent=1)
    if args.json:
        print(json.dumps(out))
    else:
        print_table(out, [t for t, _ in trees])
    return 0 if all(r["exit_ok"] for r in results) else 1


def export(rev: str, worktree_but: str | None = None) -> str:
    """A temporary tree of git revision ``rev``; with ``worktree_but`` (comma-separated paths) the
    working tree's uncommitted changes are applied on top, except those paths."""
    tmp = tempfile.mkdtemp(prefix="isac-bench-")
    arch = subprocess.run(["git", "-C", ROOT, "archive", rev], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", tmp], input=arch.stdout, check=True)
    if worktree_but is not None:
        excl = [f":!{x.strip()}" for x in worktree_but.split(",") if x.strip()]
        diff = subprocess.run(["git", "-C", ROOT, "diff", "--binary", rev, "--", ".", *excl],
                              capture_output=True, check=True)
        if diff.stdout:
            subprocess.run(["git", "apply", "-"], cwd=tmp, input=diff.stdout, check=True)
        for f in subprocess.run(["git", "-C", ROOT, "ls-files", "--others", "--exclude-standard"],
                                capture_output=True, text=True, check=True).stdout.split():
            if f.endswith(".py") and not any(f == x[2:] for x in excl):
                os.makedirs(os.path.dirname(os.path.join(tmp, f)) or tmp, exist_ok=True)
                with open(os.path.join(ROOT, f), "rb") as a, open(os.path.join(tmp, f), "wb") as b:
                    b.write(a.read())
    return tmp


def print_table(out: dict, labels: list) -> None:
    pl = out["platform"]
    print(f"K={out['periods']} dt={out['dt_ms']:.0f} ms cpus={out['cpus']} vehicle={out['vehicle']}"
          + (f"  platform: {pl['late_wakeups_gt5ms_per_s']}/s idle wake-ups >5 ms late, "
             f"{pl['late_wakeups_gt20ms']} >20 ms, worst {pl['worst_ms']} ms in {pl['seconds']:.0f} s" if pl else ""))
    cols = sorted({(r["uavs"], r["downlink"]) for r in out["runs"]}, key=lambda c: (c[0], c[1] != "ideal"))
    by: dict = {}
    for r in out["runs"]:
        by.setdefault((r["uavs"], r["downlink"], r["tree"]), []).append(r)

    def cell(rs, get) -> str:   # every repeat's figure, '/'-joined
        vals = [get(r) for r in rs] or [None]
        return "/".join(str(round(v, 2) if isinstance(v, float) else ("" if v is None else v)) for v in vals)

    w = 14 * max((len(v) for v in by.values()), default=1)
    print(f"{'':<34}" + "".join(f"{f'N={n} {dl}':>{w * len(labels)}}" for n, dl in cols))
    print(f"{'':<34}" + "".join(f"{lab:>{w}}" for _ in cols for lab in labels))
    for k in ROWS:
        line = f"{k:<34}"
        for n, dl in cols:
            for lab in labels:
                line += f"{cell(by.get((n, dl, lab), []), lambda r: r.get(k)):>{w}}"
        print(line)
    if any(r.get("cpu_ms") for r in out["runs"]):
        print("CPU ms per period (utime + stime from period 0 to the last POSE, per period; the capacity is "
              f"{out['cpus']} x {out['dt_ms']:.0f} = {out['cpus'] * out['dt_ms']:.0f} ms)")
        for g in (*CPU_GROUPS, "total"):
            line = f"  {g:<32}"
            for n, dl in cols:
                for lab in labels:
                    line += f"{cell(by.get((n, dl, lab), []), lambda r: (r.get('cpu_ms') or {}).get(g)):>{w}}"
            print(line)


def run_one(args, n: int, dl: str, tree: str, extra) -> dict:
    common = ["--uavs", str(n), "--periods", str(args.periods), "--antennas", str(args.antennas),
              "--set", f"swarm.dt={args.dt}"]
    mcap = None
    if args.case == "full":   # nothing stripped: the launcher's defaults
        mcap = os.path.join(tempfile.mkdtemp(prefix="isac-bench-"), "run.mcap")
        cmd = [sys.executable, "-m", "deploy.cli", "run", "--clock", "realtime", "--json", "--out", mcap,
               *common, *extra]
    else:
        cmd = [sys.executable, "-m", "deploy.cli", "run", "--clock", "realtime", "--json", "--no-record",
               *common, "--agents-per-process", str(args.agents_per_process), *DOWNLINKS[dl],
               "--vehicle", args.vehicle, *extra]
    env = dict(os.environ)
    env["PYTHONPATH"] = tree + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    speed0 = speed_unit_ms()
    t0 = time.time()
    load0 = os.getloadavg()
    r = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env=env)
    t_wall = round(time.time() - t0, 1)
    load1 = os.getloadavg()
    speed1 = speed_unit_ms()
    res = {"uavs": n, "downlink": dl, "periods": args.periods, "dt_ms": 1e3 * args.dt, "exit_ok": False,
           "total_wall_s": t_wall, "load_before": load0, "load_after": load1,
           "speed_unit_ms": round(0.5 * (speed0 + speed1), 3), "speed_unit_ms_before_after": [speed0, speed1]}
    if mcap:
        res["mcap_bytes"] = os.path.getsize(mcap) if os.path.exists(mcap) else None
        if os.path.exists(mcap) and getattr(args, "keep_mcap", None):
            os.makedirs(args.keep_mcap, exist_ok=True)
            res["mcap"] = os.path.join(args.keep_mcap, f"{os.path.basename(tree.rstrip('/'))}-n{n}-{int(t0)}.mcap")
            os.replace(mcap, res["mcap"])
        elif os.path.exists(mcap):
            os.remove(mcap)
    try:
        s = json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        s = {}
    if "antennas" not in s:      # the run failed before its summary (start-up): say why, keep the row
        print(r.stderr[-3000:], file=sys.stderr)
        return {**res, **{k: None for k in ROWS if k not in res}}
    bs_final = s.get("process_errors", {})
    res.update({
        "exit_ok": r.returncode == 0 and all(v == 0 for v in s.get("exit_codes", {}).values()),
        "antennas": s["antennas"], "agent_processes": 1 if args.case == "full" else -(-n // args.agents_per_process),
        "deadline_misses": s["deadline_misses"], "deadline_misses_bs": s["deadline_misses_bs"],
        "deadline_misses_agents": s["deadline_misses_agents"], "lost_slots": s["lost_slots"],
        "skipped_bs": s.get("bs_skipped"),
        "dl_lost_samples": s["dl_lost_samples"], "late_frames_air": s["air"].get("late"),
        "ul_missing_air": s["air"].get("ul_missing"),
        "period_latency_ms_p50": s["period_latency_ms_p50"], "period_latency_ms_p99": s["period_latency_ms_p99"],
        "bs_solve_ms": s["timings_ms"].get("downlink"), "bs_timings_ms": s["timings_ms"],
        "downlink_time_limited": s.get("downlink_time_limited"),
        "miss_periods_bs": s.get("deadline_miss_periods_bs"),
        # BS misses no platform stall explains (the run's own probe, isac_ota/runtime/platform_probe.py)
        "bs_misses_not_stall": len(s.get("deadline_miss_periods_bs_unexplained", [])) if "platform_stalls" in s else None,
        "miss_periods_bs_not_stall": s.get("deadline_miss_periods_bs_unexplained"),
        "platform_stalls_gt20ms": s.get("platform_stalls", {}).get("stalls_gt20ms"),
        "platform_stalls": s.get("platform_stalls"),
        "bs_misses_not_stall_cpu_unchecked": (s["deadline_misses_bs"] - s["deadline_misses_bs_explained_stalls_only"]
                                 if "deadline_misses_bs_explained_stalls_only" in s else None),
        "mean_abs_state_error": s["mean_abs_state_error"], "run_wall_s": s["wall_s"],
        "process_errors": bs_final, "run_cpu_share": s.get("run_cpu_share"),
        "cpu_ms_per_process": s.get("cpu_ms_per_period"),
    })
    # the target's figure: BS misses in periods whose window saw no platform stall > 20 ms
    if "platform_stalls" in s and s.get("deadline_miss_periods_bs") is not None:
        res["bs_misses_pct_no_stall20"] = round(100.0 * len(s.get("deadline_miss_periods_bs_no_stall20", [])) /
                                                max(1, s.get("periods_no_stall20") or args.periods), 2)
    if s.get("cpu_ms_per_period"):
        cpu: dict = {}
        for name, ms in s["cpu_ms_per_period"].items():
            cpu[cpu_group(name)] = cpu.get(cpu_group(name), 0.0) + ms
        cpu["total"] = sum(s["cpu_ms_per_period"].values())
        res["cpu_ms"] = cpu
    return res


if __name__ == "__main__":
    sys.exit(main())
