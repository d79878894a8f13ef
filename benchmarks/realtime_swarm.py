"""Real-time benchmark: N agents at dt = 20 ms on this machine, every role its own process.

    python benchmarks/realtime_swarm.py [--uavs 50] [--periods 300] [--agents-per-process 10]
                                        [--downlink ideal] [--antennas 60] [-- extra run args]

Runs ``isac-ota run --clock realtime`` and prints deadline misses, lost slots and the p50/p99
period latency (agent side: period start -> control applied) plus the BS's median timings.
The downlink defaults to 'ideal' because the SCA solve does not fit a 20 ms period yet
(pass --downlink sca to measure it).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--periods", type=int, default=300)
    p.add_argument("--antennas", type=int, default=60)
    p.add_argument("--agents-per-process", type=int, default=10)
    p.add_argument("--downlink", default="ideal", choices=("ideal", "sca"))
    p.add_argument("--dt", type=float, default=0.02)
    p.add_argument("--json", action="store_true")
    p.add_argument("--modes", default="batch,unbatched",
                   help="comma list: batch (emulation.batch=true), unbatched (the per-UAV/per-slot baseline)")
    args, extra = p.parse_known_args(argv)
    rows = []
    for mode in args.modes.split(","):
        r = run_one(args, extra + ["--set", f"emulation.batch={'true' if mode == 'batch' else 'false'}"])
        if r is None:
            return 1
        r["mode"] = mode
        rows.append(r)
    if args.json:
        print(json.dumps(rows))
    else:
        keys = ["mode", "deadline_misses", "deadline_misses_bs", "deadline_misses_agents", "lost_slots",
                "dl_lost_samples", "late_frames_air", "period_latency_ms_p50", "period_latency_ms_p99", "run_wall_s"]
        print(f"N={args.uavs} K={args.periods} dt={1e3 * args.dt:.0f} ms downlink={args.downlink} cpus={os.cpu_count()}")
        for k in keys:
            print(f"{k:<24}" + "".join(f"{(round(r[k], 2) if isinstance(r[k], float) else r[k])!s:>16}" for r in rows))
    return 0


def run_one(args, extra):
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--clock", "realtime", "--json", "--no-record",
           "--uavs", str(args.uavs), "--periods", str(args.periods), "--antennas", str(args.antennas),
           "--agents-per-process", str(args.agents_per_process), "--downlink", args.downlink,
           "--set", f"swarm.dt={args.dt}", *[a for a in extra if a != "--"]]
    t0 = time.time()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stderr[-3000:], file=sys.stderr)
        return None
    s = json.loads(r.stdout.strip().splitlines()[-1])
    res = {
        "uavs": s["uavs"], "periods": s["periods"], "dt_ms": 1e3 * args.dt, "antennas": s["antennas"],
        "agent_processes": -(-args.uavs // args.agents_per_process), "downlink": args.downlink,
        "deadline_misses": s["deadline_misses"], "deadline_misses_bs": s["deadline_misses_bs"],
        "deadline_misses_agents": s["deadline_misses_agents"], "lost_slots": s["lost_slots"],
        "dl_lost_samples": s["dl_lost_samples"], "late_frames_air": s["air"].get("late"),
        "ul_missing_air": s["air"].get("ul_missing"),
        "period_latency_ms_p50": s["period_latency_ms_p50"], "period_latency_ms_p99": s["period_latency_ms_p99"],
        "bs_timings_ms": s["timings_ms"], "mean_abs_state_error": s["mean_abs_state_error"],
        "run_wall_s": s["wall_s"], "total_wall_s": time.time() - t0, "cpus": os.cpu_count(),
    }
    return res


if __name__ == "__main__":
    sys.exit(main())
