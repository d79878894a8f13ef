"""Peak memory of `isac-ota analyze` on long N=50 logs (the figure quoted in docs/analysis.md).

    python benchmarks/analyze_memory.py [--uavs 50] [--minutes 10 1] [--dt 0.02] [--keep DIR]

Synthesises, per requested length, a log of a real-time run (every period: N POSE, 6N UPLINK_TX,
6 BS_RADAR_TX, CHANNEL_STATE, 6 BS_RX, 3 DL_TX, 3N UAV_RX, 3 ECHO, SENSING, the BS's, the channel emulator's
and every agent process's DIAG; Nr = Nt = 60, the paper's sizes) with ``deploy.synth.LogWriter``
(bulky sample frames are pre-encoded once and reused: analyze never decodes them, but they are in
the file, compressed, and the reader has to go through them), then runs ``isac-ota analyze --json``
on it in a fresh child process and reports that child's peak RSS (``resource.getrusage`` in the child),
wall time, file size and message count.  Bounded memory = the same peak RSS for 1 and 10 minutes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.synth import LogWriter  # noqa: E402
from isac_ota.config import Scenario  # noqa: E402
from isac_ota.protocol import (BsRadarTx, BsRx, ChannelState, Diag, DlTx, Echo, Phase, PhaseEnd, Pose, Sensing, UavRx,  # noqa: E402
                               UplinkTx, encode, keys)


def synth_long(path: str, n: int, periods: int, dt: float, nr: int = 60) -> int:
    sc = Scenario().with_overrides({"swarm.uavs": n, "swarm.periods": periods, "swarm.dt": dt,
                                    "bs.antennas_rx": nr, "bs.antennas_tx": nr, "emulation.clock": "realtime"})
    run = "bench"
    w = LogWriter(path, run, sc.to_dict())
    rng = np.random.default_rng(0)

    def c(*shape):
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)

    t0 = 1_700_000_000_000_000_000
    tmpl = {  # (key, bytes) pre-encoded bulky frames
        "ul": [(keys.ul_tx(run, u), encode(UplinkTx(run, 0, t, "agent", t0, complex(c(1)[0]), u)))
               for u in range(n) for t in range(6)],
        "radar": [(keys.ul_radar(run), encode(BsRadarTx(run, 0, t, "bs", t0, c(nr)))) for t in range(6)],
        "csi": [(keys.csi(run), encode(ChannelState(run, 0, 0, "air", t0, c(nr, n), c(n, nr), c(nr, nr))))],
        "rx": [(keys.ul_rx(run), encode(BsRx(run, 0, t, "air", t0, c(nr)))) for t in range(6)],
        "dl": [(keys.dl_tx(run), encode(DlTx(run, 0, t, "bs", t0, c(nr), 1.0))) for t in range(3)],
        "uavrx": [(keys.dl_rx(run, u), encode(UavRx(run, 0, t, "air", t0, complex(c(1)[0]), u)))
                  for t in range(3) for u in range(n)],
        "echo": [(keys.dl_echo(run), encode(Echo(run, 0, t, "air", t0, c(nr)))) for t in range(3)],
    }
    agents = [f"agent-{lo}-{min(n, lo + 10) - 1}" for lo in range(0, n, 10)]
    dt_ns = int(dt * 1e9)
    x = rng.uniform(0, 100, (n, 6))
    ref = np.zeros((n, 6))
    for k in range(periods + 1):
        t = t0 + k * dt_ns
        x += 0.01 * rng.standard_normal((n, 6))
        for u in range(n):
            f = Pose(run, k, 0, agents[u // 10], t, u, x[u], ref[u])
            w.write_raw(keys.pose(run, u), encode(f), t + 1000, t)
        if k == periods:
            break
        for group in ("ul", "radar", "csi", "rx", "dl", "uavrx", "echo"):
            for key, data in tmpl[group]:
                t += 2000
                w.write_raw(key, data, t, t - 500)
        for f in (Diag(run, k, 0, "bs", t, 0.1, 0.5, 3.0, 0.0, 4.0, 25.0, 0, 0, False, 0, "optimal", 3, 1.0),
                  Diag(run, k, 0, "air", t, phase_end=PhaseEnd(Phase.UL, sent=(0, 1, 2, 3, 4, 5))),
                  Diag(run, k, 0, "air", t, phase_end=PhaseEnd(Phase.DL, slots=(0, 1, 2), echo=(0, 1, 2))),
                  Sensing(run, k, 0, "bs", t, 0.785, 0.786, 25.0),
                  *[Diag(run, k, 0, a, t, t_period_ms=12.0) for a in agents]):
            w.write(f, t + 3000)
    w.close()
    return w.messages


_WRAP = ("import resource, sys\nfrom deploy.cli import main\nrc = main(sys.argv[1:])\n"
         "print('PEAK_RSS_KIB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
         "sys.exit(rc)")


def measure(path: str) -> dict:
    """Run analyze in a fresh child; its own peak RSS (ru_maxrss, KiB on Linux)."""
    out = tempfile.mkdtemp(prefix="analyze-bench-")
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _WRAP, "analyze", path, "--out", out, "--json"],
                       cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(p.stderr)
    peak = int([ln for ln in p.stderr.splitlines() if ln.startswith("PEAK_RSS_KIB")][-1].split()[1])
    s = json.loads(p.stdout)
    return {"peak_rss_mib": peak / 1024, "wall_s": wall, "periods": s["periods"],
            "mean_abs_state_error": s["mean_abs_state_error"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", type=int, default=50)
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 10.0])
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--keep", metavar="DIR", help="keep the synthesised logs here")
    args = ap.parse_args()
    d = args.keep or tempfile.mkdtemp(prefix="analyze-bench-logs-")
    os.makedirs(d, exist_ok=True)
    rows = []
    for minutes in sorted(args.minutes):
        periods = int(round(minutes * 60 / args.dt))
        path = os.path.join(d, f"n{args.uavs}-{minutes:g}min.mcap")
        t = time.perf_counter()
        msgs = synth_long(path, args.uavs, periods, args.dt)
        synth_s = time.perf_counter() - t
        r = measure(path)
        r.update({"minutes": minutes, "uavs": args.uavs, "messages": msgs,
                  "file_mib": os.path.getsize(path) / 2**20, "synth_s": synth_s})
        rows.append(r)
        print(json.dumps(r), flush=True)
        if not args.keep:
            os.remove(path)
    print(f"{'minutes':>8} {'periods':>8} {'messages':>10} {'file MiB':>9} {'peak RSS MiB':>13} {'analyze s':>10}")
    for r in rows:
        print(f"{r['minutes']:>8g} {r['periods']:>8} {r['messages']:>10} {r['file_mib']:>9.0f} "
              f"{r['peak_rss_mib']:>13.0f} {r['wall_s']:>10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
