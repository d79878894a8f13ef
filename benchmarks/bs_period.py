"""The BS control period on a real simulated trajectory: fast path vs the cvxpy reference.

For each gamma_SNR the closed loop (isac_ota.sim's period: UAV uplink -> channel emulator -> bs.uplink (W_R, u, W_S,
MUSIC) -> bs.downlink (Algorithm 2) -> channel emulator -> UAVs) runs for --periods periods with the 'fast' downlink
solver, timing bs.uplink and bs.downlink of every period (the BS period = uplink + downlink).  On
--cvxpy sampled periods the same downlink inputs are re-solved with the cvxpy reference (about a minute a
period at N=50, Nt=60; 0 skips it) for the objective gap and the time ratio.  The worst constraint
violation (relative; per-antenna power rows of the configured form, and the sensing SNR) is over every
fast period and every reference solve.  --sweep times the same loop at other sizes (N = Nt = Nr).

BLAS threads: the solver's matrices are 60 x 60; multithreaded OpenBLAS on a loaded 2-core machine
costs ~10x.  The script pins BLAS to one thread unless --blas-threads says otherwise.

    .venv/bin/python benchmarks/bs_period.py [--periods 300] [--cvxpy 4] [--gammas 20,50,60]
    .venv/bin/python benchmarks/bs_period.py --sweep 10,25,50,100,200 --periods 40 --cvxpy 0
    .venv/bin/python benchmarks/bs_period.py --uavs 256 --antennas 266 --gammas 20 --periods 5 --cvxpy 0

The default power form is the per-slot one (what each antenna radiates, the config default); the column
'P max W' is the largest expected per-antenna power of any transmitted slot (dl_power_w_max) over the
run, against P_BS = 1 W.  'peak MiB' is the process's peak resident memory after the case.
"""
from __future__ import annotations

import argparse
import sys

from isac_ota.constants import pin_blas_threads


def _pin_blas(argv):
    n = "1"
    for i, a in enumerate(argv):
        if a == "--blas-threads" and i + 1 < len(argv):
            n = argv[i + 1]
        elif a.startswith("--blas-threads="):
            n = a.split("=", 1)[1]
    pin_blas_threads(n=n)


_pin_blas(sys.argv)

import os  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from isac_ota import controller as ctl  # noqa: E402
from isac_ota.config import Scenario  # noqa: E402
from isac_ota.math import downlink as dl  # noqa: E402
from isac_ota.math.channels import draw_channels  # noqa: E402
from isac_ota.math.dynamics import step  # noqa: E402
from isac_ota.period import bs_period  # noqa: E402
from isac_ota.reference import initial_state, make_reference  # noqa: E402


def violation(sol, u_slots, gamma, p_bs, form):
    """Worst relative constraint violation of a DownlinkSolution (0 when feasible)."""
    if form == "per-slot":
        pw = np.max(np.abs(sol.W_T @ u_slots.T) ** 2 + (np.abs(sol.v) ** 2)[:, None])
    else:
        pw = np.max(np.sum(np.abs(sol.W_T) ** 2, axis=1) + np.abs(sol.v) ** 2)
    return max(pw / p_bs - 1.0, 1.0 - float(np.min(sol.snr)) / gamma, 0.0)


def run(scenario, periods, n_cvxpy, label):
    sw = scenario.swarm
    N = sw.uavs
    ref = make_reference(scenario, periods)
    x = initial_state(scenario)
    bs = ctl.BSController(scenario, N)
    gamma_ul = ctl.uplink_gamma(scenario, x - ref.x[0])
    gamma, p_bs, form = scenario.gamma_snr, scenario.bs.p_bs, scenario.downlink.power_form
    t_bs_cpu: list = []
    t_up, t_dn, t_bs, t_cpu, viol, screened, ipm, sca, p21, pw = [], [], [], [], [], [], [], [], [], []
    samples = set(np.linspace(periods // 4, periods - 1, n_cvxpy).astype(int).tolist()) if n_cvxpy else set()
    saved = []
    meth = []
    for k in range(periods):
        e = x - ref.x[k]
        ch = draw_channels(scenario, x[:, :3], k)
        tx = np.stack([ctl.uav_uplink_samples(scenario, n, k, e[n], gamma_ul) for n in range(N)])
        radar_tx = bs.radar_uplink_tx(k)
        noise = ctl.uplink_noise(scenario, k)
        R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar_tx[:, t], noise[:, t])
                             for t in range(ctl.UL_SLOTS)])
        csi = ctl.channel_estimate(scenario, ch, k)
        t0, c0 = time.perf_counter(), time.process_time()
        p = bs_period(bs, k, csi, R, None, gamma_ul)   # the one BS period (isac_ota/period.py), as sim runs it
        t2, c2 = time.perf_counter(), time.process_time()
        if p.error is not None:
            print(f"{label}: period {k}: {p.error}", flush=True)
            return None
        up, down = p.up, p.down
        t_cpu.append(p.cpu_downlink_ms)
        t_up.append(up.t_control_ms + up.t_sensing_ms)
        t_dn.append(p.t_downlink_ms)
        t_bs.append(1e3 * (t2 - t0))
        t_bs_cpu.append(1e3 * (c2 - c0))
        sol = down.solution
        u_slots = np.asarray(up.u, float).T
        viol.append(violation(sol, u_slots, gamma, p_bs, form))
        pw.append(down.dl_power_w_max)
        screened.append(getattr(sol, "method", "") == "snr-free")
        meth.append(getattr(sol, "method", ""))
        p21.append(getattr(sol, "method", "") == "p21-dual")
        ipm.append(sol.ipm_iterations)
        sca.append(sol.iterations)
        if k in samples:
            saved.append((k, u_slots, csi.H_dl.astype(np.complex128), csi.G.astype(np.complex128), sol))
        dn = ctl.downlink_noise(scenario, k, N)
        Z = np.column_stack([ctl.air_downlink_slot(ch.H_dl, down.zeta[:, t], dn[:, t]) for t in range(ctl.DL_SLOTS)])
        u_rx = np.stack([ctl.uav_acceleration(Z[n], down.scale) for n in range(N)])
        x = step(x, u_rx + ref.a[k], sw.dt)
    err = float(np.mean(np.abs(x - ref.x[periods])))
    out = dict(label=label, t_up=np.array(t_up), t_dn=np.array(t_dn), t_bs=np.array(t_bs), t_cpu=np.array(t_cpu),
               t_bs_cpu=np.array(t_bs_cpu),
               viol=max(viol),
               screened=float(np.mean(screened)), p21=float(np.mean(p21)), ipm=np.median(ipm), sca=np.median(sca), final_err=err,
               gaps=[], t_ref=[], t_fast_ref=[], ref_viol=0.0, pmax=max(pw),
               methods={m: int(np.sum([x == m for x in meth])) for m in set(meth)},
               rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    cfg_ref = scenario.downlink.__class__(**{**scenario.downlink.__dict__, "solver": "cvxpy"})
    for k, u_slots, H, G, sol in saved:
        t0 = time.perf_counter()
        refsol = dl.solve_downlink(u_slots, H, G, scenario.sigma2, gamma, p_bs, cfg_ref)
        out["t_ref"].append(1e3 * (time.perf_counter() - t0))
        out["t_fast_ref"].append(sol.solve_ms)
        out["gaps"].append((sol.objective - refsol.objective) / abs(refsol.objective))
        out["ref_viol"] = max(out["ref_viol"], violation(refsol, u_slots, gamma, p_bs, form))
    return out


def pct(a, q):
    return float(np.percentile(a, q))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--periods", type=int, default=300)
    ap.add_argument("--cvxpy", type=int, default=4, help="sampled periods re-solved with cvxpy (per gamma)")
    ap.add_argument("--gammas", default="20,50,60", help="gamma_SNR values, dB")
    ap.add_argument("--uavs", type=int, default=50)
    ap.add_argument("--antennas", type=int, default=60, help="Nt = Nr")
    ap.add_argument("--sweep", default="", help="comma-separated N (= Nt = Nr unless --antennas-ratio) to sweep")
    ap.add_argument("--antennas-ratio", type=float, default=1.2, help="sweep: Nt = Nr = round(ratio N)")
    ap.add_argument("--power-form", default="per-slot", choices=("normalised", "printed", "per-slot"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--blas-threads", default="1")
    args = ap.parse_args()

    def scen(N, Nt, gdb):
        return Scenario().with_overrides({
            "swarm.uavs": N, "bs.antennas_rx": Nt, "bs.antennas_tx": Nt, "downlink.gamma_snr_db": gdb,
            "downlink.solver": "fast", "downlink.mode": "sca", "downlink.power_form": args.power_form,
            "seed": args.seed})

    rows = []
    if args.sweep:
        for N in [int(s) for s in args.sweep.split(",")]:
            Nt = int(round(args.antennas_ratio * N))
            for gdb in [float(g) for g in args.gammas.split(",")]:
                r = run(scen(N, Nt, gdb), args.periods, args.cvxpy, f"N={N:3d} Nt=Nr={Nt:3d} {gdb:2.0f} dB")
                if r is not None:
                    rows.append(r)
                    print_row(r)
    else:
        for gdb in [float(g) for g in args.gammas.split(",")]:
            r = run(scen(args.uavs, args.antennas, gdb), args.periods, args.cvxpy,
                    f"N={args.uavs} Nt=Nr={args.antennas} {gdb:2.0f} dB")
            if r is not None:
                rows.append(r)
                print_row(r)
    print()
    print(f"{'case':26s} {'BS period ms':>17s} {'uplink ms':>16s} {'downlink ms':>16s} {'screen':>6s} "
          f"{'P2-1':>5s} {'SCA':>4s} {'IPM':>4s} {'dl cpu':>7s} {'BS cpu':>16s} {'viol':>8s} {'P max W':>8s} {'peak MiB':>8s} | {'cvxpy ms':>9s} {'ratio':>8s} {'max|gap|':>9s} {'ref viol':>8s}")
    print(f"{'':26s} {'median':>8s} {'p99':>8s} {'median':>8s} {'p99':>7s} {'median':>8s} {'p99':>7s}"
          f"{'':32s} {'median':>8s} {'p99':>7s}")
    for r in rows:
        line = (f"{r['label']:26s} {np.median(r['t_bs']):8.2f} {pct(r['t_bs'], 99):8.2f} {np.median(r['t_up']):8.2f} "
                f"{pct(r['t_up'], 99):7.2f} {np.median(r['t_dn']):8.2f} {pct(r['t_dn'], 99):7.2f} "
                f"{100 * r['screened']:5.0f}% {100 * r['p21']:4.0f}% {r['sca']:4.0f} {r['ipm']:4.0f} {np.median(r['t_cpu']):7.2f} {np.median(r['t_bs_cpu']):8.2f} {pct(r['t_bs_cpu'], 99):7.2f} {r['viol']:8.1e} {r['pmax']:8.4f} {r['rss']:8.0f} |")
        if r["t_ref"]:
            ratio = np.median(r["t_ref"]) / np.median(r["t_fast_ref"])
            line += (f" {np.median(r['t_ref']):9.0f} {ratio:7.0f}x {np.max(np.abs(r['gaps'])):9.1e} "
                     f"{r['ref_viol']:8.1e}  signed gaps {' '.join(f'{g:+.1e}' for g in r['gaps'])}")
        print(line)
    print("\nscreen: periods where the SNR-free optimum met the true SNR (step 0 optimal); P2-1: periods solved"
          " by P2-1's own dual (certified optimum; the rest ran the SCA fallback);"
          " SCA/IPM: median SCA and interior-point iterations; dl cpu: median downlink CPU ms (process time: load-independent);"
          " BS cpu: median / p99 CPU ms of the whole BS period (uplink + downlink, process time); gap = (fast - cvxpy)/cvxpy objective;"
          " ratio = cvxpy / fast downlink solve time on the sampled periods.")


def print_row(r):
    print(f"{r['label']}: BS period median {np.median(r['t_bs']):.2f} ms p99 {pct(r['t_bs'], 99):.2f} ms "
          f"(uplink {np.median(r['t_up']):.2f}, downlink {np.median(r['t_dn']):.2f}); BS period CPU median "
          f"{np.median(r['t_bs_cpu']):.2f} ms p99 {pct(r['t_bs_cpu'], 99):.2f} ms (downlink CPU median "
          f"{np.median(r['t_cpu']):.2f}); load {os.getloadavg()[0]:.1f}; screened "
          f"{100 * r['screened']:.0f}%; P2-1 dual {100 * r['p21']:.0f}%; methods {r['methods']}; worst violation {r['viol']:.1e}; "
          f"P max {r['pmax']:.4f} W; final mean |error| {r['final_err']:.3g}; peak RSS {r['rss']:.0f} MiB"
          + (f"; cvxpy {np.median(r['t_ref']):.0f} ms, gaps {['%+.1e' % g for g in r['gaps']]}" if r["t_ref"] else ""),
          flush=True)


if __name__ == "__main__":
    main()
