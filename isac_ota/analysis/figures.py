"""`isac-ota figures`: regenerate the paper's Figs. 3 to 9 (Section VI) as PNG plus figures.json.

One batch of offline simulations (``isac_ota.sim.simulate``) feeds every figure:

* Fig. 3  state error vs time: ISAC-OTA Nt=Nr=30 and 60 (gamma_SNR = 20 dB), the Tx-power OTA
          baseline (a RECONSTRUCTION of the paper's ref. [9641840], see docs/model.md) at the same
          Nr as each ISAC-OTA curve, and LQR;
* Fig. 4  mean absolute state error vs Nt=Nr (10..60), gamma_SNR = 20 dB, LQR for reference;
* Fig. 5  mean absolute state error vs gamma_SNR (10..70 dB) for a few Nr, LQR for reference;
* Fig. 6  uplink MUSIC sensing error vs Nr (same runs as Fig. 4), the paper's stated numbers;
* Fig. 7  downlink MUSIC sensing error vs gamma_SNR (same runs as Fig. 5);
* Fig. 8  four UAVs' reference paths and actual xy positions (reference.kind = 'paths',
          Nr = 60, gamma_SNR = 20 dB);
* Fig. 9  the last period's uplink and downlink MUSIC spectra of the Fig. 8 run, alpha_o marked.

Runs are independent, so they go to a process pool (``--jobs``; BLAS threads pinned to 1 in the
workers); a tqdm bar on stderr counts simulated periods across all runs.  Every plotted number,
the scenario settings and each run's status land in figures.json.  A run whose downlink is
infeasible (gamma_SNR above what the echo channel allows) is recorded as such and drawn as a gap,
never as a number.  Each point of Figs. 4 and 5 is labelled with what solved its periods' downlink
(``DownlinkSolution.method``: S = screened, the SNR-free optimum; D = P2-1's dual, certified;
A = the SCA; T = stopped at the real-time deadline), the counts are in figures.json ("solved_by").
Degenerate figures are not drawn (figures.json "skipped" says why): Figs. 5 and 7 with the ideal
downlink (no solver and no echo: gamma_SNR changes nothing, there is no downlink estimate; the
gamma sweep is then not run) or with a single gamma_SNR.  ``--quick`` is a tiny version (N = 6,
few periods) for tests.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from isac_ota.constants import BLAS_THREAD_VARS, pin_blas_threads

# Numbers the paper states in the text of Section VI (nothing else is readable: the figure files
# are not part of the source).  Used as markers on the figures and in figures.json.
PAPER_STATED = {
    "fig6_uplink_sensing_error_rad": [
        {"antennas": 10, "value": 0.45, "relation": "="},
        {"antennas": 30, "value": 0.2, "relation": "~"},
        {"antennas": 60, "value": 0.05, "relation": "<"},
    ],
    "fig7_downlink_sensing_error_rad": {"value": 0.035, "relation": "~",
                                        "text": "overall lower sensing error than the uplink (0.035 < 0.05)"},
    "fig5_claim": "with 60 BS antennas the mean absolute state error is nearly identical to LQR's for gamma_SNR <= 50 dB",
    "fig4_claim": "mean absolute state error decreases as Nt = Nr grows (10..60)",
    "fig3_claim": "ISAC-OTA converges faster and to lower error than Tx-power OTA; Nr = 60 > N is comparable to LQR",
    "fig9_alpha_o_rad": 0.7854,
}

FIG_NAMES = {
    "fig3": "fig3_state_error_vs_time.png",
    "fig4": "fig4_state_error_vs_antennas.png",
    "fig5": "fig5_state_error_vs_gamma_snr.png",
    "fig6": "fig6_uplink_sensing_error_vs_antennas.png",
    "fig7": "fig7_downlink_sensing_error_vs_gamma_snr.png",
    "fig8": "fig8_paths_xy.png",
    "fig9": "fig9_music_spectrum.png",
}


# ------------------------------------------------------------------------------------ CLI

def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (PNGs and figures.json)")
    p.add_argument("--quick", action="store_true", help="tiny version for tests (N=6, few periods)")
    p.add_argument("--uavs", type=int, metavar="N", help="number of UAVs (default 50; quick 6)")
    p.add_argument("--periods", type=int, metavar="K", help="control periods per run (default 600 = 12 s; quick 250)")
    p.add_argument("--paths-periods", type=int, metavar="K",
                   help="periods of the Fig. 8/9 paths run (default 1500 = 30 s, so the UAVs visibly settle "
                        "onto their paths; quick: same as --periods)")
    p.add_argument("--seeds", type=int, default=None, metavar="S",
                   help="seeds per point, averaged (default 1; each seed redraws positions and channels)")
    p.add_argument("--seed", type=int, default=1, metavar="S0", help="first seed (default 1)")
    p.add_argument("--jobs", type=int, default=2, metavar="J", help="parallel worker processes (default 2)")
    p.add_argument("--antennas", type=_ints, metavar="LIST", help="Nt=Nr values of Figs. 4/6 (default 10,20,...,60)")
    p.add_argument("--gamma-snr", type=_floats, metavar="LIST", help="gamma_SNR dB values of Figs. 5/7 (default 10,20,...,70)")
    p.add_argument("--gamma-antennas", type=_ints, metavar="LIST", help="Nr values of Figs. 5/7 (default 30,60)")
    p.add_argument("--fig3-antennas", type=_ints, metavar="LIST", help="ISAC-OTA Nr values of Fig. 3 (default 30,60)")
    p.add_argument("--gamma-default", type=float, default=20.0, metavar="DB",
                   help="gamma_SNR of Figs. 3, 4, 6, 8, 9 (paper: 20 dB)")
    p.add_argument("--downlink", choices=("sca", "ideal"), default="sca", help="downlink mode (default sca)")
    p.add_argument("--downlink-solver", choices=("cvxpy", "fast"), default="fast",
                   help="P2-2 solver (default fast; cvxpy takes ~1 min per period at paper scale)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override applied to every run, e.g. --set uplink.gamma_mode=power")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ------------------------------------------------------------------------------------ plan

@dataclass
class RunSpec:
    key: str
    group: str               # 'isac' | 'lqr' | 'txpower' | 'paths'
    antennas: int
    gamma_snr_db: float
    seed: int
    overrides: dict
    keep_paths: bool = False
    keep_spectra: bool = False
    cost: float = 1.0        # for scheduling and the progress bar (periods)


@dataclass
class Plan:
    base: dict
    uavs: int
    periods: int
    seeds: list
    antennas: list
    gammas: list
    gamma_antennas: list
    fig3_antennas: list
    gamma_default: float
    paths_antennas: int
    txpower_antennas: list
    paths_periods: int
    runs: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)     # figure -> why it is not drawn


def make_plan(args) -> Plan:
    quick = bool(getattr(args, "quick", False))
    N = args.uavs or (6 if quick else 50)
    K = args.periods or (250 if quick else 600)
    S = args.seeds or 1
    seeds = [int(args.seed) + i for i in range(S)]
    if quick:
        antennas = args.antennas or [3, 4, 9, 12]
        gammas = args.gamma_snr or [10.0, 50.0]   # 50 dB is above the SNR cap at Nt=4 (~43 dB): a gap
        gamma_antennas = args.gamma_antennas or [4, 12]
        fig3_antennas = args.fig3_antennas or [4, 12]
    else:
        antennas = args.antennas or [10, 20, 30, 40, 50, 60]
        gammas = args.gamma_snr or [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]
        gamma_antennas = args.gamma_antennas or [30, 60]
        fig3_antennas = args.fig3_antennas or [30, 60]
    g0 = float(args.gamma_default)
    skipped = {}
    if args.downlink == "ideal":
        # no solver and no echo: gamma_SNR changes nothing and there is no downlink estimate
        gammas = [g0]
        skipped["fig5"] = "ideal downlink: gamma_SNR has no effect (no downlink solver), the sweep is not run"
        skipped["fig7"] = "ideal downlink: no downlink transmission, hence no echo and no downlink sensing"
    elif len(set(gammas)) < 2:
        skipped["fig5"] = skipped["fig7"] = "a single gamma_SNR: one point per curve"
    big = max(antennas + gamma_antennas + fig3_antennas)
    base = {"swarm.uavs": N, "swarm.periods": K, "downlink.mode": args.downlink,
            "downlink.solver": args.downlink_solver, "reference.kind": "formation"}
    if quick:  # 0.005 rad grid (parabolic refinement below it): MUSIC stays cheap at test size
        base["radar.music_grid"] = 629
    for item in args.set or []:
        if "=" not in item:
            from isac_ota.config import ConfigError
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        base[k.strip()] = v.strip()
    plan = Plan(base, N, K, seeds, sorted(set(antennas)), sorted(set(gammas)), sorted(set(gamma_antennas)),
                sorted(set(fig3_antennas)), g0, paths_antennas=big, txpower_antennas=sorted(set(fig3_antennas)),
                paths_periods=int(getattr(args, "paths_periods", None) or (K if quick else max(K, 1500))),
                skipped=skipped)

    def add(spec: RunSpec):
        plan.runs.setdefault(spec.key, spec)

    def isac(nr, g, s):
        return RunSpec(f"isac_nr{nr}_g{g:g}_s{s}", "isac", nr, g, s,
                       {"controller.kind": "isac-ota", "bs.antennas_rx": nr, "bs.antennas_tx": nr,
                        "downlink.gamma_snr_db": g, "seed": s}, cost=K * (1 + nr / 30))

    for s in seeds:
        for nr in plan.antennas:
            add(isac(nr, g0, s))
        for nr in plan.fig3_antennas:
            add(isac(nr, g0, s))
        if "fig5" not in skipped:
            for nr in plan.gamma_antennas:
                for g in plan.gammas:
                    add(isac(nr, g, s))
        add(RunSpec(f"lqr_s{s}", "lqr", big, g0, s,
                    {"controller.kind": "lqr", "bs.antennas_rx": big, "bs.antennas_tx": big, "seed": s}, cost=K * 0.1))
        for nr in plan.txpower_antennas:   # Fig. 3: the baseline at the Nr of each ISAC-OTA curve
            add(RunSpec(f"txpower_nr{nr}_s{s}", "txpower", nr, g0, s,
                        {"controller.kind": "txpower-ota", "bs.antennas_rx": nr, "bs.antennas_tx": nr, "seed": s},
                        cost=K * 0.5))
    s0 = seeds[0]
    add(RunSpec(f"paths_nr{big}_g{g0:g}_s{s0}", "paths", big, g0, s0,
                {"controller.kind": "isac-ota", "bs.antennas_rx": big, "bs.antennas_tx": big,
                 "downlink.gamma_snr_db": g0, "reference.kind": "paths", "seed": s0,
                 "swarm.periods": plan.paths_periods},
                keep_paths=True, keep_spectra=True, cost=plan.paths_periods * (1 + big / 30)))
    return plan


# ------------------------------------------------------------------------------------ workers

def _pin_threads() -> None:
    pin_blas_threads(force=True)
    try:  # numpy may already be imported (fork): limit its pools too when threadpoolctl exists
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except Exception:
        pass


def _finite_list(a) -> list:
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, float).ravel()]


def run_one(base: dict, spec: RunSpec) -> dict:
    """One simulation; returns a JSON-ready dict. Never raises: failures become a status."""
    from isac_ota.config import Scenario
    from isac_ota.sim import simulate

    t0 = time.perf_counter()
    out = {"key": spec.key, "group": spec.group, "antennas": spec.antennas,
           "gamma_snr_db": spec.gamma_snr_db, "seed": spec.seed, "status": "ok"}
    try:
        ov = dict(base)
        ov.update(spec.overrides)
        scenario = Scenario().with_overrides(ov)
        res = simulate(scenario, progress=False)
    except Exception as exc:  # noqa: BLE001 - recorded, reported, and shown as a gap
        name = type(exc).__name__
        out["status"] = "infeasible" if name == "DownlinkInfeasible" else "error"
        out["message"] = f"{name}: {exc}"
        if out["status"] == "error":
            out["traceback"] = traceback.format_exc(limit=6)
        out["wall_s"] = time.perf_counter() - t0
        return out
    summ = res.summary()
    out["state_error"] = [float(v) for v in summ["state_error"]]
    out["mean_abs_state_error"] = summ["mean_abs_state_error"]
    out["final_state_error"] = summ["final_state_error"]
    for k in ("sensing_error_ul_rad", "sensing_error_dl_rad", "min_sensing_snr_db", "downlink_methods",
              "sensing_missing_ul", "sensing_missing_dl"):
        if k in summ:
            out[k] = summ[k]
    out["alpha_true"] = float(res.alpha_true)
    out["timings_ms"] = summ.get("timings_ms", {})
    if spec.keep_paths:
        n = res.states.shape[1]
        idx = np.random.default_rng(spec.seed).choice(n, size=min(4, n), replace=False)
        idx = sorted(int(i) for i in idx)
        out["paths"] = {"uavs": idx,
                        "actual_xy": res.states[:, idx, :2].transpose(1, 0, 2).tolist(),
                        "reference_xy": res.references[:, idx, :2].transpose(1, 0, 2).tolist()}
    if spec.keep_spectra and res.spectra:
        out["spectra"] = {k: _finite_list(v) for k, v in res.spectra.items()}
        if res.alpha_ul:
            out["spectra"]["alpha_ul_last"] = float(res.alpha_ul[-1])
        if res.alpha_dl:
            out["spectra"]["alpha_dl_last"] = float(res.alpha_dl[-1])
    out["wall_s"] = time.perf_counter() - t0
    return out


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _worker(payload):
    base, spec = payload
    return run_one(base, spec)


def execute(plan: Plan, jobs: int, progress: bool) -> dict:
    """All runs of the plan, longest first, in ``jobs`` processes; returns {key: result}."""
    specs = sorted(plan.runs.values(), key=lambda s: -s.cost)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=int(sum(s.cost for s in specs)), desc="figures", unit="work", file=sys.stderr,
                   bar_format="{l_bar}{bar}| {percentage:3.0f}% [{elapsed}<{remaining}] {postfix}")
    results: dict = {}

    def done(r, spec):
        results[r["key"]] = r
        if bar is not None:
            bar.set_postfix_str(f"{len(results)}/{len(specs)} runs, last {spec.key} ({r['status']})")
            bar.update(int(spec.cost))

    try:
        if jobs <= 1 or len(specs) == 1:
            for spec in specs:
                done(run_one(plan.base, spec), spec)
        else:
            import concurrent.futures as cf
            import multiprocessing as mp
            saved = {v: os.environ.get(v) for v in BLAS_THREAD_VARS}
            pin_blas_threads(force=True)  # spawned workers inherit these before numpy loads
            import signal

            def _term(signum, frame):  # SIGTERM: stop like Ctrl-C, and take the workers down too
                raise KeyboardInterrupt
            old_term = signal.signal(signal.SIGTERM, _term) if _main_thread() else None
            ex = None
            try:
                ctx = mp.get_context("spawn")
                ex = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_pin_threads)
                futs = {ex.submit(_worker, (plan.base, s)): s for s in specs}
                for f in cf.as_completed(futs):
                    done(f.result(), futs[f])
                ex.shutdown(wait=True)
                ex = None
            finally:
                if ex is not None:  # interrupted: do not leave orphaned workers computing
                    procs = list(getattr(ex, "_processes", {}).values())
                    ex.shutdown(wait=False, cancel_futures=True)
                    for pr in procs:
                        if pr.is_alive():
                            pr.terminate()
                if old_term is not None:
                    signal.signal(signal.SIGTERM, old_term)
                for v, val in saved.items():
                    if val is None:
                        os.environ.pop(v, None)
                    else:
                        os.environ[v] = val
    finally:
        if bar is not None:
            bar.close()
    return results


# ------------------------------------------------------------------------------------ aggregation

def _stat(results, keys, field_):
    """mean and std over seeds of a scalar field; None where no seed has it (infeasible/error)."""
    vals = [results[k][field_] for k in keys if k in results and results[k].get("status") == "ok"
            and results[k].get(field_) is not None]
    if not vals:
        return None, None, 0
    return float(np.mean(vals)), float(np.std(vals)), len(vals)


def _status(results, keys):
    st = [results[k]["status"] for k in keys if k in results]
    if st and all(s == "ok" for s in st):
        return "ok"
    if any(s == "ok" for s in st):
        return "partial: " + ",".join(sorted(set(st)))
    return ",".join(sorted(set(st))) or "missing"


# DownlinkSolution.method -> the point label's letter (docs: S screened, D P2-1 dual, A SCA, T deadline)
METHOD_CODE = {"snr-free": "S", "p21-dual": "D", "sca": "A", "time-limit": "T"}
METHOD_NAME = {"snr-free": "screened (SNR-free optimum)", "p21-dual": "P2-1 dual (certified)", "sca": "SCA",
               "time-limit": "real-time deadline"}


def _solved_by(results, keys):
    """Periods per downlink method, summed over the point's seeds (None: no solver, e.g. ideal)."""
    tot: dict = {}
    for k in keys:
        r = results.get(k, {})
        if r.get("status") == "ok":
            for m, n in (r.get("downlink_methods") or {}).items():
                tot[m] = tot.get(m, 0) + int(n)
    return dict(sorted(tot.items())) or None


def solver_label(counts) -> str:
    """'S59 D41': the percentage of periods each method solved (largest first); '' without a solver."""
    if not counts:
        return ""
    total = sum(counts.values())
    parts = []
    for m, n in sorted(counts.items(), key=lambda kv: -kv[1]):
        base = m.split(" (")[0]
        code = METHOD_CODE.get(base, base) + ("*" if " (" in m else "")   # *: not the fast solver
        pct = 100.0 * n / total
        parts.append(f"{code}{pct:.0f}" if pct >= 0.5 else f"{code}<1")
    return " ".join(parts)


def _trace(results, keys):
    arr = [results[k]["state_error"] for k in keys if k in results and results[k].get("status") == "ok"]
    if not arr:
        return None
    return [float(v) for v in np.mean(np.array(arr), axis=0)]


def aggregate(plan: Plan, results: dict) -> dict:
    g0, seeds, K = plan.gamma_default, plan.seeds, plan.periods
    t = [k * float(plan_dt(plan)) for k in range(K)]
    isac_keys = lambda nr, g: [f"isac_nr{nr}_g{g:g}_s{s}" for s in seeds]  # noqa: E731
    lqr_keys = [f"lqr_s{s}" for s in seeds]
    txp_keys = lambda nr: [f"txpower_nr{nr}_s{s}" for s in seeds]  # noqa: E731
    lqr_mean, lqr_std, _ = _stat(results, lqr_keys, "mean_abs_state_error")
    out = {}

    # Fig. 3: each ISAC-OTA curve with the Tx-power baseline at the same Nr
    series = []
    for nr in plan.fig3_antennas:
        keys = isac_keys(nr, g0)
        series.append({"label": f"ISAC-OTA, Nt=Nr={nr}", "controller": "isac-ota", "antennas": nr,
                       "gamma_snr_db": g0, "state_error": _trace(results, keys), "status": _status(results, keys),
                       "mean_abs_state_error": _stat(results, keys, "mean_abs_state_error")[0],
                       "final_state_error": _stat(results, keys, "final_state_error")[0],
                       "solved_by": _solved_by(results, keys)})
        if nr in plan.txpower_antennas:
            tk = txp_keys(nr)
            series.append({"label": f"Tx-power OTA (reconstruction), Nr={nr}", "controller": "txpower-ota",
                           "antennas": nr, "state_error": _trace(results, tk),
                           "status": _status(results, tk), "mean_abs_state_error": _stat(results, tk, "mean_abs_state_error")[0],
                           "final_state_error": _stat(results, tk, "final_state_error")[0]})
    series.append({"label": "LQR (N ideal channels)", "controller": "lqr", "state_error": _trace(results, lqr_keys),
                   "status": _status(results, lqr_keys), "mean_abs_state_error": lqr_mean,
                   "final_state_error": _stat(results, lqr_keys, "final_state_error")[0]})
    out["fig3"] = {"time_s": t, "series": series}

    # Figs. 4 and 6 (same runs)
    f4 = {"antennas": plan.antennas, "gamma_snr_db": g0, "mean_abs_state_error": [], "std": [], "status": [],
          "final_state_error": [], "lqr_mean_abs_state_error": lqr_mean, "lqr_std": lqr_std, "uavs": plan.uavs,
          "solved_by": []}
    f6 = {"antennas": plan.antennas, "gamma_snr_db": g0, "sensing_error_ul_rad": [], "std": [], "status": [],
          "paper_stated": PAPER_STATED["fig6_uplink_sensing_error_rad"], "uavs": plan.uavs}
    for nr in plan.antennas:
        keys = isac_keys(nr, g0)
        f4["solved_by"].append(_solved_by(results, keys))
        m, s, _ = _stat(results, keys, "mean_abs_state_error")
        f4["mean_abs_state_error"].append(m)
        f4["std"].append(s)
        f4["final_state_error"].append(_stat(results, keys, "final_state_error")[0])
        f4["status"].append(_status(results, keys))
        m, s, _ = _stat(results, keys, "sensing_error_ul_rad")
        f6["sensing_error_ul_rad"].append(m)
        f6["std"].append(s)
        f6["status"].append(_status(results, keys))
    out["fig4"], out["fig6"] = f4, f6

    # Figs. 5 and 7 (same runs)
    f5 = {"gamma_snr_db": plan.gammas, "series": [], "lqr_mean_abs_state_error": lqr_mean,
          "paper_claim": PAPER_STATED["fig5_claim"]}
    f7 = {"gamma_snr_db": plan.gammas, "series": [], "paper_stated": PAPER_STATED["fig7_downlink_sensing_error_rad"]}
    for nr in plan.gamma_antennas:
        e5 = {"antennas": nr, "mean_abs_state_error": [], "std": [], "status": [], "min_sensing_snr_db": [],
              "solved_by": []}
        e7 = {"antennas": nr, "sensing_error_dl_rad": [], "std": [], "status": [], "solved_by": []}
        for g in plan.gammas:
            keys = isac_keys(nr, g)
            st = _status(results, keys)
            e5["solved_by"].append(_solved_by(results, keys))
            e7["solved_by"].append(e5["solved_by"][-1])
            m, s, _ = _stat(results, keys, "mean_abs_state_error")
            e5["mean_abs_state_error"].append(m)
            e5["std"].append(s)
            e5["status"].append(st)
            e5["min_sensing_snr_db"].append(_stat(results, keys, "min_sensing_snr_db")[0])
            m, s, _ = _stat(results, keys, "sensing_error_dl_rad")
            e7["sensing_error_dl_rad"].append(m)
            e7["std"].append(s)
            e7["status"].append(st)
        f5["series"].append(e5)
        f7["series"].append(e7)
    out["fig5"], out["fig7"] = f5, f7
    if "fig7" not in plan.skipped and not any(v is not None for e in f7["series"] for v in e["sensing_error_dl_rad"]):
        plan.skipped["fig7"] = "no downlink sensing estimate in any run"
    for name in plan.skipped:
        out[name]["skipped"] = plan.skipped[name]

    # Figs. 8 and 9 (the paths run)
    pk = f"paths_nr{plan.paths_antennas}_g{g0:g}_s{seeds[0]}"
    pr = results.get(pk, {})
    out["fig8"] = {"antennas": plan.paths_antennas, "gamma_snr_db": g0, "seed": seeds[0],
                   "periods": plan.paths_periods, "time_s": plan.paths_periods * float(plan_dt(plan)), "status": pr.get("status", "missing"),
                   "uavs": pr.get("paths", {}).get("uavs"), "actual_xy": pr.get("paths", {}).get("actual_xy"),
                   "reference_xy": pr.get("paths", {}).get("reference_xy"),
                   "mean_abs_state_error": pr.get("mean_abs_state_error"),
                   "final_state_error": pr.get("final_state_error")}
    sp = pr.get("spectra", {})
    out["fig9"] = {"antennas": plan.paths_antennas, "gamma_snr_db": g0, "status": pr.get("status", "missing"),
                   "alpha_o_rad": pr.get("alpha_true"), "paper_alpha_o_rad": PAPER_STATED["fig9_alpha_o_rad"],
                   "grid_rad": sp.get("grid"), "uplink_db": sp.get("ul"), "downlink_db": sp.get("dl"),
                   "alpha_ul_last": sp.get("alpha_ul_last"), "alpha_dl_last": sp.get("alpha_dl_last"),
                   "sensing_error_ul_rad": pr.get("sensing_error_ul_rad"),
                   "sensing_error_dl_rad": pr.get("sensing_error_dl_rad")}
    return out


def plan_dt(plan: Plan) -> float:
    from isac_ota.config import Scenario
    return Scenario().with_overrides({k: v for k, v in plan.base.items()}).swarm.dt


# ------------------------------------------------------------------------------------ plotting

def _nan(v):
    return np.array([np.nan if x is None else x for x in v], float)


def plot_all(figs: dict, out_dir: str, plan: Plan) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "font.size": 9, "axes.grid": True, "grid.alpha": 0.3})
    N = plan.uavs
    paths = {}
    suffix = f"N={N}, K={plan.periods}, seeds={len(plan.seeds)}"

    def save(fig, name):
        p = os.path.join(out_dir, FIG_NAMES[name])
        fig.tight_layout(rect=(0, 0.03, 1, 1) if getattr(fig, "_isac_key", False) else None)
        fig.savefig(p)
        plt.close(fig)
        paths[name] = p

    def solver_labels(ax, xs, ys, labels):
        """Each point's 'what solved it' label (S screened, D P2-1 dual, A SCA, T deadline)."""
        shown = False
        for x, y, lab in zip(xs, ys, labels):
            if lab and np.isfinite(y):
                ax.annotate(lab, (x, y), textcoords="offset points", xytext=(0, 5), ha="center", fontsize=5.5,
                            color="0.3")
                shown = True
        return shown

    def solver_key(ax):
        fig = ax.figure
        fig.text(0.01, 0.005, "point labels: % of periods whose downlink was solved by S screened (SNR-free "
                 "optimum), D P2-1 dual (certified), A SCA, T deadline", fontsize=5.5, color="0.3", va="bottom")
        fig._isac_key = True

    # Fig. 3: ISAC-OTA solid, the Tx-power baseline at the same Nr dashed in the same colour, LQR dotted
    f3 = figs["fig3"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    nr_color = {}
    for s in f3["series"]:
        if s["state_error"] is None:
            continue
        if s["controller"] == "lqr":
            style, c = ":", "k"
        else:
            c = nr_color.setdefault(s.get("antennas"), colors[len(nr_color) % len(colors)])
            style = "-" if s["controller"] == "isac-ota" else "--"
        ax.semilogy(f3["time_s"], s["state_error"], style, color=c, lw=1.4, label=s["label"])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean |x_k - x_ref| (m, m/s)")
    ax.set_title(f"Fig. 3: state error vs time ({suffix})", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, "fig3")

    # Fig. 4
    f4 = figs["fig4"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    ax.errorbar(f4["antennas"], _nan(f4["mean_abs_state_error"]), yerr=_nan(f4["std"]) if len(plan.seeds) > 1 else None,
                fmt="o-", capsize=3, label=f"ISAC-OTA, gamma_SNR={f4['gamma_snr_db']:g} dB")
    if solver_labels(ax, f4["antennas"], _nan(f4["mean_abs_state_error"]),
                     [solver_label(c) for c in f4.get("solved_by", [])]):
        solver_key(ax)
    if f4["lqr_mean_abs_state_error"] is not None:
        ax.axhline(f4["lqr_mean_abs_state_error"], color="k", ls=":", label="LQR")
    ax.axvline(N, color="gray", ls="--", lw=0.8, label=f"Nr = N = {N}")
    ax.set_xlabel("number of BS antennas Nt = Nr")
    ax.set_ylabel("mean absolute state error")
    ax.set_title(f"Fig. 4: state error vs antennas ({suffix})", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, "fig4")

    # Fig. 5
    f5 = figs["fig5"]
    g = np.array(f5["gamma_snr_db"], float)
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    labelled = False
    for s in f5["series"]:
        y = _nan(s["mean_abs_state_error"])
        line, = ax.plot(g, y, "o-", label=f"ISAC-OTA, Nt=Nr={s['antennas']}")
        labelled |= solver_labels(ax, g, y, [solver_label(c) for c in s.get("solved_by", [])])
        bad = [gi for gi, st in zip(g, s["status"]) if not st.startswith("ok") and not st.startswith("partial")]
        if bad:
            ax.plot(bad, [np.nanmin(y) if np.isfinite(y).any() else 1.0] * len(bad), "x", ms=9, color=line.get_color(),
                    label=f"Nr={s['antennas']}: infeasible / failed")
    if f5["lqr_mean_abs_state_error"] is not None:
        ax.axhline(f5["lqr_mean_abs_state_error"], color="k", ls=":", label="LQR")
    if labelled:
        solver_key(ax)
    ax.set_xlabel("minimum sensing SNR gamma_SNR (dB)")
    ax.set_ylabel("mean absolute state error")
    ax.set_title(f"Fig. 5: state error vs gamma_SNR ({suffix})", fontsize=9)
    ax.legend(fontsize=8)
    if "fig5" in plan.skipped:
        plt.close(fig)
    else:
        save(fig, "fig5")

    # Fig. 6
    f6 = figs["fig6"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    ax.errorbar(f6["antennas"], _nan(f6["sensing_error_ul_rad"]), yerr=_nan(f6["std"]) if len(plan.seeds) > 1 else None,
                fmt="o-", capsize=3, label="ISAC-OTA (this model)")
    first = True
    for p in f6["paper_stated"]:
        mk = "v" if p["relation"] == "<" else "s"
        ax.plot([p["antennas"]], [p["value"]], mk, color="tab:red", ms=8, mfc="none", mew=1.5,
                label="paper, stated in text (v: upper bound)" if first else None)
        first = False
    ax.axvline(N, color="gray", ls="--", lw=0.8, label=f"Nr = N = {N}")
    ax.set_yscale("log")
    ax.set_xlabel("number of BS antennas Nr")
    ax.set_ylabel("mean |alpha_hat - alpha_o|, uplink (rad)")
    ax.set_title(f"Fig. 6: uplink sensing error vs antennas ({suffix})", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, "fig6")

    # Fig. 7
    f7 = figs["fig7"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for s in f7["series"]:
        y = _nan(s["sensing_error_dl_rad"])
        ax.plot(g, y, "o-", label=f"ISAC-OTA, Nt=Nr={s['antennas']}")
    ax.axhline(f7["paper_stated"]["value"], color="tab:red", ls="--", lw=1.0, label="paper, stated: ~0.035 rad")
    ax.set_yscale("log")
    ax.set_xlabel("minimum sensing SNR gamma_SNR (dB)")
    ax.set_ylabel("mean |alpha_hat - alpha_o|, downlink (rad)")
    ax.set_title(f"Fig. 7: downlink sensing error vs gamma_SNR ({suffix})", fontsize=9)
    ax.legend(fontsize=8)
    if "fig7" in plan.skipped:
        plt.close(fig)
    else:
        save(fig, "fig7")

    # Fig. 8
    f8 = figs["fig8"]
    fig, ax = plt.subplots(figsize=(5.0, 4.4))
    if f8.get("actual_xy"):
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for i, (uav, act, ref) in enumerate(zip(f8["uavs"], f8["actual_xy"], f8["reference_xy"])):
            act, ref = np.array(act), np.array(ref)
            c = colors[i % len(colors)]
            ax.plot(ref[:, 0], ref[:, 1], "--", color=c, lw=1.0, alpha=0.8)
            ax.plot(act[:, 0], act[:, 1], "-", color=c, lw=1.5, label=f"UAV {uav}")
            ax.plot(act[0, 0], act[0, 1], "o", color=c, ms=5)
            ax.plot(ref[0, 0], ref[0, 1], "s", color=c, ms=4, mfc="none")
        ax.plot([], [], "k--", lw=1.0, label="reference path")
        ax.plot([], [], "k-", lw=1.5, label="actual position")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Fig. 8: 4 of {N} UAVs, Nr={f8['antennas']}, gamma_SNR={f8['gamma_snr_db']:g} dB, "
                 f"{f8['time_s']:g} s (o: start, s: path start)", fontsize=8)
    ax.legend(fontsize=7)
    save(fig, "fig8")

    # Fig. 9
    f9 = figs["fig9"]
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    if f9.get("grid_rad"):
        gr = np.array(f9["grid_rad"], float)
        for key, lab in (("uplink_db", "uplink (a = W_S psi)"), ("downlink_db", "downlink (a = psi)")):
            if f9.get(key):
                ax.plot(gr, _nan(f9[key]), lw=1.2, label=lab)
        if f9.get("alpha_o_rad") is not None:
            ax.axvline(f9["alpha_o_rad"], color="k", ls="--", lw=0.9, label=f"alpha_o = {f9['alpha_o_rad']:.4f} rad")
    ax.set_xlim(0, np.pi)
    ax.set_xlabel("angle alpha (rad), [0, pi] (cos is even: [pi, 2pi) mirrors it)")
    ax.set_ylabel("MUSIC output 1/||F_perp^H a||^2 (dB)")
    ax.set_title(f"Fig. 9: MUSIC spectrum, last period, Nr={f9['antennas']}, gamma_SNR={f9['gamma_snr_db']:g} dB",
                 fontsize=8)
    ax.legend(fontsize=8)
    save(fig, "fig9")
    return paths


# ------------------------------------------------------------------------------------ entry

def run(args) -> int:
    t0 = time.perf_counter()
    plan = make_plan(args)
    os.makedirs(args.out, exist_ok=True)
    from isac_ota.config import Scenario
    base_scenario = Scenario().with_overrides(plan.base)  # validates --set before any run starts
    progress = not getattr(args, "no_progress", False)
    print(f"isac-ota figures: {len(plan.runs)} runs (N={plan.uavs}, K={plan.periods}, seeds={plan.seeds}, "
          f"jobs={args.jobs}) -> {args.out}", file=sys.stderr)
    results = execute(plan, max(1, int(args.jobs)), progress)
    figs = aggregate(plan, results)
    pngs = plot_all(figs, args.out, plan)
    for name in plan.skipped:   # a skipped figure's PNG left by an earlier run would contradict figures.json
        stale = os.path.join(args.out, FIG_NAMES[name])
        if os.path.exists(stale):
            os.remove(stale)
            print(f"isac-ota figures: removed the stale {FIG_NAMES[name]} ({plan.skipped[name]})", file=sys.stderr)
    wall = time.perf_counter() - t0
    failed = {k: r.get("message") for k, r in results.items() if r["status"] == "error"}
    infeasible = {k: r.get("message") for k, r in results.items() if r["status"] == "infeasible"}
    doc = {
        "meta": {
            "command": "isac-ota figures " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["figures"] else None,
            "quick": bool(args.quick), "uavs": plan.uavs, "periods": plan.periods, "seeds": plan.seeds,
            "jobs": int(args.jobs), "wall_s": wall,
            "cpu_s_sum_of_runs": float(sum(r.get("wall_s", 0.0) for r in results.values())),
            "antennas": plan.antennas, "gamma_snr_db": plan.gammas, "gamma_antennas": plan.gamma_antennas,
            "fig3_antennas": plan.fig3_antennas, "paths_periods": plan.paths_periods, "gamma_default_db": plan.gamma_default,
            "overrides_all_runs": plan.base,
            "scenario_base": base_scenario.to_dict(),
            "txpower_note": "Tx-power OTA is the project's RECONSTRUCTION of ref. [9641840] (docs/model.md, Baselines)",
            "figures": {k: os.path.basename(v) for k, v in pngs.items()},
            "skipped": dict(plan.skipped),
            "solver_codes": {METHOD_CODE[m]: METHOD_NAME[m] for m in METHOD_CODE},
            "errors": failed, "infeasible": infeasible,
        },
        "paper_stated": PAPER_STATED,
        **figs,
        "runs": {k: {kk: vv for kk, vv in r.items() if kk not in ("state_error", "paths", "spectra", "traceback")}
                 for k, r in sorted(results.items())},
    }
    with open(os.path.join(args.out, "figures.json"), "w") as fh:
        json.dump(_clean(doc), fh, indent=1, allow_nan=False, default=_json_default)
    print(f"isac-ota figures: wrote {len(pngs)} PNGs and figures.json to {args.out} in {wall:.1f} s "
          f"({len(infeasible)} infeasible, {len(failed)} failed runs)", file=sys.stderr)
    for k, r in results.items():
        if r["status"] == "error":
            print(f"  run {k} failed: {r.get('message')}\n{r.get('traceback', '')}", file=sys.stderr)
    return 1 if failed else 0


def _clean(o):
    """Non-finite floats become None (JSON null) everywhere, recursively."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    return o


def _json_default(o):
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
