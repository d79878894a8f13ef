"""Replay captured per-period downlink inputs through ``solve_downlink`` (per-slot power form, fast solver).

Capture (the closed loop of benchmarks/bs_period.py, inputs of every downlink solve pickled):
    .venv/bin/python benchmarks/downlink_replay.py capture N NT GAMMA_DB PERIODS OUT.pkl [--power-form F]
        (the closed loop's own power form: normalised by default, the fast loop the old captures used;
        per-slot gives the inputs the per-slot BS actually sees)
Replay (cold unless --warm: then each period gets the previous period's solution, as the BS does):
    .venv/bin/python benchmarks/downlink_replay.py replay CASES.pkl [n] [--warm] [--prof] [--deadline-ms D]
        [--opt NAME=VALUE ...]      (SolverOptions fields, e.g. --opt slot_beam=0 for an A/B on the same inputs)
Prints one line a period (wall ms, CPU ms, method, interior-point iterations, objective) and a summary
(median / p99 of wall and CPU ms, methods).  BLAS is pinned to one thread (see bs_period.py).
"""
from __future__ import annotations

import os
import sys

from isac_ota.constants import pin_blas_threads

pin_blas_threads()   # before numpy loads (isac_ota.constants imports only os)

import pickle  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402

from isac_ota.config import Scenario  # noqa: E402
from isac_ota.math import downlink as dl  # noqa: E402


def capture(argv):
    sys.path.insert(0, os.path.dirname(__file__))
    import bs_period as B

    N, Nt, gdb, periods, out = int(argv[0]), int(argv[1]), float(argv[2]), int(argv[3]), argv[4]
    form = argv[argv.index("--power-form") + 1] if "--power-form" in argv else "normalised"
    rec = []
    orig = dl.solve_downlink

    def wrap(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, warm=None, deadline=None):
        rec.append(dict(u_slots=u_slots.copy(), H_dl=H_dl.copy(), G=G.copy(), sigma2=sigma2,
                        gamma_snr=gamma_snr, p_bs=p_bs))
        return orig(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, warm=warm, deadline=deadline)

    dl.solve_downlink = wrap
    sc = Scenario().with_overrides({"swarm.uavs": N, "bs.antennas_rx": Nt, "bs.antennas_tx": Nt,
                                    "downlink.gamma_snr_db": gdb, "downlink.solver": "fast",
                                    "downlink.mode": "sca", "downlink.power_form": form, "seed": 1})
    B.run(sc, periods, 0, "capture")
    with open(out, "wb") as fh:
        pickle.dump(rec, fh)
    print(len(rec), "cases ->", out)


def replay(argv):
    with open(argv[0], "rb") as fh:
        cases = pickle.load(fh)
    n = int(argv[1]) if len(argv) > 1 and not argv[1].startswith("--") else len(cases)
    cfg = Scenario().with_overrides({"downlink.power_form": "per-slot", "downlink.solver": "fast",
                                     "downlink.mode": "sca"}).downlink
    dlms = float(argv[argv.index("--deadline-ms") + 1]) if "--deadline-ms" in argv else None
    opts = {}
    for i, a in enumerate(argv):
        if a == "--opt":
            k, val = argv[i + 1].split("=", 1)
            opts[k] = bool(int(val)) if val in ("0", "1") else type(getattr(dl.SolverOptions(), k))(val)
    options = dl.SolverOptions(**opts)
    rows = []
    warm = None
    for c in cases[:n]:
        t0, c0 = time.perf_counter(), time.process_time()
        dead = None if dlms is None else t0 + dlms / 1e3
        sol = dl.solve_downlink(c["u_slots"], c["H_dl"], c["G"], c["sigma2"], c["gamma_snr"], c["p_bs"], cfg,
                                warm=warm if "--warm" in argv else None, deadline=dead,
                                options=options)
        warm = sol
        rows.append((1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0), str(sol.method),
                     sol.ipm_iterations, sol.objective))
    for r in rows:
        print(f"{r[0]:8.2f} ms wall {r[1]:8.2f} cpu {r[2]:14s} ipm {r[3]:3d} f {r[4]:.9g}")
    w = np.array([r[0] for r in rows])
    c = np.array([r[1] for r in rows])
    print(f"# {len(rows)} periods: wall median {np.median(w):.2f} p99 {np.percentile(w, 99):.2f} ms; "
          f"cpu median {np.median(c):.2f} p99 {np.percentile(c, 99):.2f} ms; "
          f"ipm median {np.median([r[3] for r in rows]):.0f}; methods {dict(Counter(r[2] for r in rows))}; "
          f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in ("capture", "replay"):
        sys.exit(__doc__)
    if sys.argv[1] == "capture":
        capture(sys.argv[2:])
    elif "--prof" in sys.argv:
        import cProfile
        import pstats

        cProfile.run("replay(sys.argv[2:])", "/tmp/downlink_replay.prof")
        pstats.Stats("/tmp/downlink_replay.prof").sort_stats("tottime").print_stats(18)
    else:
        replay(sys.argv[2:])
