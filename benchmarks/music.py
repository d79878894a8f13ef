"""MUSIC at the BS: the grid peak (+ parabola, the old estimator) against the continuous optimum
(``radar.music_estimator = continuous``, the default): error and cost per estimate.

Part 1, synthetic (no closed loop): one object at an off-grid angle (0.7854 + 4.3e-4 rad, between
two points of the default 3142-point grid), per Nr: the downlink (3 echo snapshots, a = psi) and
the uplink (6 slots, N UAVs nulled by W_S = the d = Nr - N least left singular vectors), mean
absolute error over --draws noise draws per SNR, and the median wall time of one estimate (MUSIC
only: W_S is Algorithm 1's, timed separately).

Part 2, closed loop (``isac_ota.sim.simulate``, N = 50, the default scenario otherwise): the
downlink and uplink sensing errors of the runs behind Figs. 6/7 at the issue's check points
(Nr = 60 at 60 dB; Nr = 30 at 10 and 70 dB) with both estimators.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/music.py [--draws 200] [--periods 100] [--no-loop]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from isac_ota.math import music as mu
from isac_ota.math import uplink as ul
from isac_ota.math.channels import steering

ALPHA = 0.7854 + 4.3e-4


def _draw(rng, M, T, snr_db, H=None):
    s = rng.standard_normal(T) + 1j * rng.standard_normal(T)
    n = (rng.standard_normal((M, T)) + 1j * rng.standard_normal((M, T))) / np.sqrt(2)
    X = np.outer(steering(ALPHA, M), s) + 10 ** (-snr_db / 20) * n
    if H is not None:   # UAV interference, 30 dB above the echo
        X = X + H @ (30.0 * rng.standard_normal((H.shape[1], T)))
    return X


def _time(f, reps):
    f()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def synthetic(draws: int, uavs: int, reps: int) -> None:
    grid = mu.angle_grid(3142)
    rng = np.random.default_rng(1)
    snrs = (10, 30, 50, 70)
    print(f"== synthetic: alpha = {ALPHA:.6f} rad (off the 3142-point grid), {draws} draws per point")
    print(f"{'link':>8} {'Nr':>3} {'estimator':>10} " + " ".join(f"{'err@' + str(s) + 'dB':>11}" for s in snrs)
          + f" {'10/70 dB':>9} {'ms/est':>7}")
    for M in (30, 60):
        um = mu.UlaMusic(grid, M)
        psi = steering(grid, M)
        H = rng.standard_normal((M, uavs)) + 1j * rng.standard_normal((M, uavs)) if uavs < M else None
        W = ul.sensing_matrix(H, M - uavs) if H is not None else None
        for link in ("downlink", "uplink"):
            if link == "uplink" and W is None:
                continue
            T = 3 if link == "downlink" else 6
            data = {s: [_draw(rng, M, T, s, H if link == "uplink" else None) for _ in range(draws)] for s in snrs}
            if W is not None and link == "uplink":
                data = {s: [W @ X for X in xs] for s, xs in data.items()}
            Wl = W if link == "uplink" else None
            ests = {"grid": lambda X: mu.music(X, Wl @ psi if Wl is not None else psi, grid).alpha,
                    "continuous": lambda X: um.estimate(X, Wl).alpha}
            for name, f in ests.items():
                err = [float(np.mean([abs(f(X) - ALPHA) for X in data[s]])) for s in snrs]
                X0 = data[snrs[1]][0]
                if name == "grid":   # as the BS ran it: the steering table W_S psi built per period
                    ms = _time(lambda: mu.music(X0, Wl @ psi if Wl is not None else psi, grid), reps)
                else:
                    ms = _time(lambda: um.estimate(X0, Wl), reps)
                print(f"{link:>8} {M:3d} {name:>10} " + " ".join(f"{e:11.2e}" for e in err)
                      + f" {err[0] / err[-1]:9.1f} {ms:7.3f}")
        if W is not None:
            print(f"{'':>8} {M:3d}   W_S (QR of the {M}x{uavs} H, Algorithm 1): "
                  f"{_time(lambda: ul.sensing_matrix(H, M - uavs), reps):.3f} ms")


def closed_loop(periods: int) -> None:
    from isac_ota.config import Scenario
    from isac_ota.sim import simulate

    print(f"\n== closed loop: simulate, N = 50, {periods} periods, default scenario otherwise")
    print(f"{'Nr':>3} {'gamma':>6} {'estimator':>10} {'DL error':>10} {'UL error':>10} {'sensing ms':>10}")
    res = {}
    for nr, g in ((60, 60.0), (60, 10.0), (30, 10.0), (30, 70.0)):
        for est in ("grid", "continuous"):
            sc = Scenario().with_overrides({"swarm.uavs": 50, "swarm.periods": periods, "bs.antennas_rx": nr,
                                            "bs.antennas_tx": nr, "downlink.gamma_snr_db": g,
                                            "radar.music_estimator": est})
            s = simulate(sc, progress=False).summary()
            res[(nr, g, est)] = s["sensing_error_dl_rad"]
            print(f"{nr:3d} {g:6.0f} {est:>10} {s['sensing_error_dl_rad']:10.2e} {s['sensing_error_ul_rad']:10.2e} "
                  f"{s['timings_ms'].get('sensing', float('nan')):10.3f}")
    for est in ("grid", "continuous"):
        print(f"{est}: Nr=60 60 dB DL error {res[(60, 60.0, est)]:.2e} (target <= 3e-5); "
              f"Nr=30 10 -> 70 dB falls {res[(30, 10.0, est)] / res[(30, 70.0, est)]:.1f}x (target >= 3x)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--draws", type=int, default=200, help="noise draws per synthetic point")
    p.add_argument("--uavs", type=int, default=50, help="UAVs nulled in the synthetic uplink")
    p.add_argument("--reps", type=int, default=500, help="timed repetitions per estimator")
    p.add_argument("--periods", type=int, default=100, help="closed-loop periods per run")
    p.add_argument("--no-loop", action="store_true", help="synthetic part only")
    a = p.parse_args()
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    synthetic(a.draws, a.uavs, a.reps)
    if not a.no_loop:
        closed_loop(a.periods)
    print(f"load average at the end {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
