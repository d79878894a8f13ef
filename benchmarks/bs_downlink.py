"""Solver-only benchmark of the downlink SCA (Algorithm 2) at paper scale.

N = 50 UAVs, Nt = Nr = 60, gamma_SNR in {20, 50, 60} dB, geometric channels (L = 10 paths,
rho ~ sqrt(1e-3 d^-2.5), d ~ U(20, 100) m), u ~ 30 N(0, 1).  Prints the median / p99 solve time of the
'fast' solver (default power_form 'normalised') over the instances, the 'cvxpy' reference on a few of them (about 5 s per SCA iteration),
the time ratio, the relative objective gap and the worst constraint violation.

    .venv/bin/python benchmarks/bs_downlink.py [--instances 100] [--cvxpy 3] [--N 50] [--Nt 60]
"""
from __future__ import annotations

import argparse
import time

from isac_ota.constants import pin_blas_threads

pin_blas_threads()   # 60 x 60 matrices: threads only add contention

import numpy as np  # noqa: E402

from isac_ota.config import DownlinkConfig
from isac_ota.math import downlink as dl

SIGMA2 = 1e-11


def psi(theta, M):
    return np.exp(1j * np.pi * np.arange(M) * np.cos(theta))


def instance(N, Nt, Nr, seed, L=10, beta=1.1e-4, alpha=np.pi / 4):
    rng = np.random.default_rng(seed)
    H = np.zeros((N, Nt), complex)
    for n in range(N):
        d = rng.uniform(20.0, 100.0)
        for l in range(L):
            amp = np.sqrt(1e-3 * d ** (-2.5 if l == 0 else -3.0))
            H[n] += amp * (rng.standard_normal() + 1j * rng.standard_normal()) / np.sqrt(2) * psi(rng.uniform(0, np.pi), Nt)
    G = beta * np.outer(psi(alpha, Nr), psi(alpha, Nt))
    u = 30.0 * rng.standard_normal((3, N))
    return u, H, G


def violation(sol, u, gamma, p_bs=1.0, form="normalised"):
    """Worst relative violation of the configured per-antenna power rows and of the sensing SNR."""
    if form == "per-slot":
        pw = np.max(np.abs(sol.W_T @ u.T) ** 2 + (np.abs(sol.v) ** 2)[:, None]) / p_bs - 1.0
    else:
        pw = np.max(np.sum(np.abs(sol.W_T) ** 2, axis=1) + np.abs(sol.v) ** 2) / p_bs - 1.0
    sn = 1.0 - np.min(sol.snr) / gamma
    return max(pw, sn, 0.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument("--cvxpy", type=int, default=3, help="instances per gamma also solved with cvxpy")
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--Nt", type=int, default=60)
    ap.add_argument("--gammas", default="20,50,60")
    args = ap.parse_args()
    for gdb in [float(g) for g in args.gammas.split(",")]:
        gamma = 10 ** (gdb / 10)
        times, viol, iters, gaps, ctimes = [], [], [], [], []
        for k in range(args.instances):
            u, H, G = instance(args.N, args.Nt, args.Nt, 1000 * int(gdb) + k)
            t0 = time.perf_counter()
            sol = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, DownlinkConfig(solver="fast"), warm=None)
            times.append(1e3 * (time.perf_counter() - t0))
            viol.append(violation(sol, u, gamma))
            iters.append(sol.iterations)
            if k < args.cvxpy:
                t0 = time.perf_counter()
                ref = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, DownlinkConfig(solver="cvxpy"))
                ctimes.append(1e3 * (time.perf_counter() - t0))
                gaps.append((sol.objective - ref.objective) / ref.objective)
                viol.append(violation(ref, u, gamma))
        t = np.array(times)
        line = (f"gamma={gdb:4.0f} dB  fast: median {np.median(t):8.2f} ms  p99 {np.percentile(t, 99):8.2f} ms  "
                f"SCA iters median {np.median(iters):.0f}  worst violation {max(viol):.2e}")
        if ctimes:
            line += (f"\n              cvxpy: median {np.median(ctimes):8.0f} ms (n={len(ctimes)})  ratio "
                     f"{np.median(ctimes) / np.median(t[:len(ctimes)]):.1f}x  rel objective gap fast-cvxpy: "
                     f"max |.| {np.max(np.abs(gaps)):.2e} (signed {', '.join(f'{g:+.1e}' for g in gaps)})")
        print(line, flush=True)


if __name__ == "__main__":
    main()
