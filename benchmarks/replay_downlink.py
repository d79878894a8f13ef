"""Replay captured downlink inputs through solve_downlink with the per-slot form (cold, no warm start):
   python replay.py cases.pkl [n] [--prof] [--deadline-ms D]"""
import sys, pickle, time, numpy as np, os
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from isac_ota.config import Scenario
from isac_ota.math import downlink as dl
cases = pickle.load(open(sys.argv[1], "rb"))
n = int(sys.argv[2]) if len(sys.argv) > 2 and not sys.argv[2].startswith("--") else 10
cfg = Scenario().with_overrides({"downlink.power_form": "per-slot", "downlink.solver": "fast", "downlink.mode": "sca"}).downlink
dlms = None
if "--deadline-ms" in sys.argv:
    dlms = float(sys.argv[sys.argv.index("--deadline-ms") + 1])
def go():
    res = []
    warm = None
    for c in cases[:n]:
        t0 = time.perf_counter(); c0 = time.process_time()
        dead = None if dlms is None else t0 + dlms / 1e3
        sol = dl.solve_downlink(c["u_slots"], c["H_dl"], c["G"], c["sigma2"], c["gamma_snr"], c["p_bs"], cfg,
                                warm=warm if "--warm" in sys.argv else None, deadline=dead)
        warm = sol
        res.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0), sol.method, sol.ipm_iterations, sol.objective))
    return res
if "--prof" in sys.argv:
    import cProfile, pstats
    cProfile.run("r = go()", "/tmp/prof.out")
    pstats.Stats("/tmp/prof.out").sort_stats("tottime").print_stats(18)
else:
    r = go()
for x in r:
    print(f"{x[0]:8.2f} ms wall {x[1]:8.2f} cpu {x[2]:14s} ipm {x[3]:3d} f {x[4]:.9g}")
