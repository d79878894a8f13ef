"""Real time across "hosts" (network namespaces) with delay, jitter and loss on every link: the table
in docs/architecture.md ("Several hosts ... measured").

    sudo python benchmarks/multihost_netns.py [--uavs 10] [--periods 200] [--dt 0.02 0.05] [--out FILE.json]

Layout as tests/test_multihost_netns.py: coordinator on h0; router + air + BS (+ no recorder, to keep
the load down) on h1; agents 0..N/2-1 on h2, the rest on h3; every link through tests/netns.py's
AF_PACKET hub (delay + U(0, jitter) per frame and direction, Bernoulli loss per frame).  The agents'
frames cross the network once each way (agent -> router/air on h1), so an uplink slot arrives one
link delay late and the control one link delay after the BS sends it.  Per configuration it prints
the measured round trip (TCP connect), deadline misses (BS, agents), lost uplink slots, lost
downlink samples, the final state error and the machine's load average; lockstep rows show the
trajectory is unchanged (max |x - x_simulate|).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import netns  # noqa: E402
from multihost_helpers import lab_spawn, run_deployment, write_topology  # noqa: E402


def one(tmp: Path, n: int, k: int, dt: float, clock: str, delay: float, jitter: float, loss: float,
        offset_bound_ms: float = 20.0) -> dict:
    half = n // 2
    hosts = [("h1", "10.77.0.2", ["router", "air", "bs"]), ("h2", "10.77.0.3", [f"agent:0-{half - 1}"]),
             ("h3", "10.77.0.4", [f"agent:{half}-{n - 1}"])]
    sc = {"swarm.uavs": n, "swarm.periods": k, "downlink.mode": "ideal", "vehicle.backend": "integrator",
          "seed": 3, "swarm.dt": dt, "emulation.clock": clock, "emulation.phase_timeout_s": 60.0,
          "emulation.clock_offset_max_ms": offset_bound_ms}
    tmp.mkdir(parents=True, exist_ok=True)
    lab = netns.Lab(4, delay_ms=delay, jitter_ms=jitter, loss=loss, seed=11)
    try:
        rtt = lab.rtt_ms(2, 1, count=7)
        topo = write_topology(tmp / "topo.toml", f"b{int(time.time())}", ["tcp/10.77.0.2:7447"], hosts, sc)
        load0 = os.getloadavg()[0]
        rc, s, states, logs, _ = run_deployment(topo, tmp, ["h1", "h2", "h3"], lab_spawn(lab), timeout=900,
                                                router_host="h1")
        load1 = os.getloadavg()[0]
    finally:
        lab.close()
    row = {"clock": clock, "dt_ms": 1e3 * dt, "delay_ms": delay, "jitter_ms": jitter, "loss": loss,
           "rtt_ms": round(rtt, 2), "rc": rc, "load": round((load0 + load1) / 2, 1)}
    if s is None:
        row["error"] = logs.get("start", "")[-500:]
        return row
    row.update({"wall_s": round(s["wall_s"], 2), "deadline_misses_bs": s["deadline_misses_bs"],
                "deadline_misses_agents": s["deadline_misses_agents"], "lost_slots": s["lost_slots"],
                "dl_lost_samples": s["dl_lost_samples"], "final_state_error": round(s["final_state_error"], 4),
                "clock_offsets_ms": s["clock_offsets_ms"]})
    if clock == "lockstep":
        from isac_ota.config import Scenario
        from isac_ota.sim import simulate

        ref = simulate(Scenario().with_overrides({kk: v for kk, v in sc.items() if kk != "emulation.clock"}),
                       progress=False)
        row["max_abs_diff_vs_simulate"] = float(np.max(np.abs(states - ref.states)))
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", type=int, default=10)
    ap.add_argument("--periods", type=int, default=200)
    ap.add_argument("--dt", type=float, nargs="+", default=[0.02, 0.05])
    ap.add_argument("--delays", type=float, nargs="+", default=[2.0, 10.0, 30.0])
    ap.add_argument("--losses", type=float, nargs="+", default=[0.0, 0.01, 0.05])
    ap.add_argument("--jitter-frac", type=float, default=0.2, help="jitter = this fraction of the delay")
    ap.add_argument("--lockstep", action="store_true", help="also one lockstep row per delay (5 %% loss)")
    ap.add_argument("--offset-bound-ms", type=float, default=20.0,
                    help="emulation.clock_offset_max_ms: one kernel clock here, but the measurement's error grows "
                         "with the jitter's asymmetry (30 ms + U(0, 6) ms links: over the 2 ms default)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--tmp", default="/tmp/isac-multihost-bench")
    a = ap.parse_args()
    import signal

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))   # so the namespaces are deleted (finally)
    why = netns.can_create()
    if why:
        print(f"cannot run: {why}", file=sys.stderr)
        return 2
    rows = []
    cfgs = [("realtime", dt, d, a.jitter_frac * d, l) for dt in a.dt for d in a.delays for l in a.losses]
    if a.lockstep:
        cfgs += [("lockstep", a.dt[0], d, a.jitter_frac * d, 0.05) for d in a.delays]
    print(f"{'clock':9} {'dt':>4} {'delay':>5} {'jit':>4} {'loss':>5} {'rtt':>6} {'missBS':>6} {'missAg':>6} "
          f"{'lostUL':>6} {'lostDL':>6} {'final':>8} {'wall':>6} {'load':>5}")
    for i, (clock, dt, d, j, l) in enumerate(cfgs):
        r = one(Path(a.tmp) / f"c{i}", a.uavs, a.periods, dt, clock, d, j, l, a.offset_bound_ms)
        rows.append(r)
        if "error" in r:
            print(f"{clock:9} {r['dt_ms']:4.0f} {d:5.0f} {j:4.1f} {l:5.2f} {r['rtt_ms']:6.1f}  failed rc={r['rc']}")
            continue
        extra = f"  diff {r['max_abs_diff_vs_simulate']:.3g}" if "max_abs_diff_vs_simulate" in r else ""
        print(f"{clock:9} {r['dt_ms']:4.0f} {d:5.0f} {j:4.1f} {l:5.2f} {r['rtt_ms']:6.1f} {r['deadline_misses_bs']:6d} "
              f"{r['deadline_misses_agents']:6d} {r['lost_slots']:6d} {r['dl_lost_samples']:6d} "
              f"{r['final_state_error']:8.4f} {r['wall_s']:6.1f} {r['load']:5.1f}{extra}", flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"uavs": a.uavs, "periods": a.periods, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
