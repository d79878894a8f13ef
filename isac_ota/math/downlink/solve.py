"""Orchestration: ``solve_downlink`` (Algorithm 2 around the duals, the deadline's best point),
``_solve_per_slot`` (the per-slot form's order: slot relaxations, the full SNR-free dual, P2-1's
dual, the SCA) and ``_finish`` (scaled -> physical, the next period's ``WarmStart``)."""
from __future__ import annotations

import math

import numpy as np

from isac_ota.math.downlink import slot_p21, slot_p22, slot_relax
from isac_ota.math.downlink.options import DEFAULT, SolverOptions
from isac_ota.math.downlink.p21_dual import p21_attempt
from isac_ota.math.downlink.p22_dual import _fast_free, _fast_p22, _fast_sca
from isac_ota.math.downlink.problem import (ChannelPrep, Run, _check_cap, _Data, prepare, repair, _snr_terms,
                                            _with_objective, p21_objective)
from isac_ota.math.downlink.reference_cvxpy import cvxpy_p22_rows, cvxpy_p22, cvxpy_sca
from isac_ota.math.downlink.result import (WARM_KEYS, DownlinkSolution, Method, SolveInfo, Status, WarmStart)
from isac_ota.math.downlink.slot import _SAFETY, ACCEPT, ITER_S, SlotData, _fits, _note_iter
from isac_ota.math.downlink.starts import initial_point, _sca_starts


def solve_downlink(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, warm: DownlinkSolution | None = None,
                   deadline: float | None = None, options: SolverOptions = DEFAULT,
                   chan: ChannelPrep | None = None) -> DownlinkSolution:
    """Algorithm 2: SCA on P2-1 via the convex problems P2-2 (docs/model.md "The downlink solver:
    derivations").

    Step 0 (both solvers): solve the SNR-free convex problem (P2-2 without the sensing rows, v = 0).
    If its solution meets the TRUE sensing SNR it is globally optimal for P2-1 and the SCA has
    converged in one solve.  Otherwise the SCA runs from a feasible point (warm or ``initial_point``).

    Raises ``DownlinkInfeasible`` (before solving) when gamma_snr exceeds the SNR cap
    gamma_max = kappa P_BS ||b||_1^2 / D (= beta^2 Nr Nt^2 P_BS / D for the ULA; per-slot form).

    ``deadline`` (a value of ``options.clock``, ``time.perf_counter`` by default; fast solver only): a real-time
    BS must send by then.
    The P2-1 dual and the SCA stop at it and the best FEASIBLE point found so far is returned with
    ``status = 'time-limit'`` (candidates: the P2-1 dual's feasible or steered points, the SNR-free
    optimum steered onto the target, last period's point, the generic initial point; the SCA's own
    iterates are feasible).  Feasibility never depends on the deadline, only optimality.

    ``chan``: a ``ChannelPrep`` of these same H_dl and G arrays, built ahead (the real-time BS, when the
    period's channel state arrived); the same result as without it.
    """
    clock = options.clock
    t_start = clock()
    d = prepare(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, chan)
    _check_cap(d, cfg, u_slots, G, sigma2)
    if not np.any(u_slots):
        return _sensing_only(d, G, gamma_snr, clock, t_start)
    solver = cfg.solver
    ws = warm.warm if (warm is not None and warm.warm is not None
                       and warm.warm.shape == (d.Nt, d.N) and warm.warm.form == d.form) else None
    if d.form == "slot":
        out = _solve_per_slot(d, cfg, G, t_start, ws, deadline, solver, options)
        if out is not None:
            return out
        # the slots' symbols are linearly dependent (e.g. N < 3): the literal cvxpy statement in W
        solver = "cvxpy"
    # the generic initial point is only needed by the cvxpy path and the SCA fallback (0.4 ms at N=50)
    hist: list = []
    W = v = a = None
    if solver != "fast":
        W, v, a = initial_point(d)
        hist = [p21_objective(d, W, v, a)]
    run = Run(options, deadline=None if deadline is None or solver != "fast" else float(deadline))
    info = SolveInfo()
    use_p21 = solver == "fast" and d.taylor == "corrected" and options.p21_dual
    Wf = vf = None

    def expired() -> bool:
        return run.deadline is not None and (run.expired or clock() >= run.deadline)

    def best_so_far() -> DownlinkSolution:
        # the deadline passed: the best feasible point known (there is always one, the initial point)
        for pt in _sca_starts(d, Wf, vf, ws):
            info.offer(*_with_objective(d, *pt))
        if info.best is None:
            W0, v0, a0 = initial_point(d)
            info.offer(W0, v0, a0, p21_objective(d, W0, v0, a0))
        assert info.best is not None
        Wb, vb, ab, fb = info.best
        info.method = Method.TIME_LIMIT
        return _finish(d, Wb, vb, ab, [fb], 0, solver, Status.TIME_LIMIT, G, t_start, clock, info, ws)

    z_nc = None if ws is None else ws.z_nc
    if use_p21 and ws is not None and z_nc is not None and z_nc.size == d.Nt + 3 and ws.active_run >= 2:
        # last period's SNR row was active: solve P2-1's dual directly from its multipliers (it also
        # covers an SNR-slack period: the lam -> 0), no step 0
        pt = p21_attempt(d, run, z_nc, hist, info, tau0=ws.tau_nc)
        if pt is not None:
            Wp, vp, ap = pt
            return _finish(d, Wp, vp, ap, hist, 1, solver, Status.OPTIMAL, G, t_start, clock, info, ws)
        if expired():
            return best_so_far()
    # ---- step 0: SNR-free problem
    if solver == "fast":
        Wf, vf, af, inf0 = _fast_free(d, run, z0=None if ws is None else ws.z_free)
        info.z_free = inf0.z
        info.gap = inf0.gap
        info.ipm_iters += inf0.iters
    else:
        res = cvxpy_p22_rows(d, W, v, a, snr_rows=False)
        Wf = None
        if res is not None:
            Wf, vf, af = repair(d, *res)
    if solver == "fast" and inf0.interrupted:
        # stopped by the deadline: not the SNR-free optimum, so no optimality claim; a candidate only
        if np.min(_snr_terms(d, Wf, vf)) >= d.q * af * (1 + 1e-9):
            info.offer(Wf, vf, af, p21_objective(d, Wf, vf, af))
        return best_so_far()
    if Wf is not None:
        of = p21_objective(d, Wf, vf, af)
        if np.min(_snr_terms(d, Wf, vf)) >= d.q * af * (1 + 1e-9) and (not hist or of <= hist[-1] * (1 + 1e-9)):
            hist.append(of)
            info.method = Method.SNR_FREE
            return _finish(d, Wf, vf, af, hist, 1, solver, Status.OPTIMAL, G, t_start, clock, info, ws)
    if expired():
        return best_so_far()
    if use_p21:
        pt = p21_attempt(d, run, np.concatenate([info.z_free, np.zeros(3)]), hist, info)
        if pt is not None:
            Wp, vp, ap = pt
            return _finish(d, Wp, vp, ap, hist, 1, solver, Status.OPTIMAL, G, t_start, clock, info, ws)
        if expired():
            return best_so_far()
    # ---- SCA from a feasible point: the SNR-free optimum steered onto the target, the warm point or
    # the generic initial point, whichever is best
    if not hist:
        W, v, a = initial_point(d)
        hist = [p21_objective(d, W, v, a)]
    for sW, sv, sa in _sca_starts(d, Wf, vf, ws):
        osp = p21_objective(d, sW, sv, sa)
        if osp < hist[0]:
            W, v, a = sW, sv, sa
            hist = [osp]
    status = Status.MAX_ITER
    it = 0
    z_sca = None if ws is None else ws.z_sca
    tol = cfg.sca_tol
    max_iter = cfg.sca_max_iter
    n_ipm = info.ipm_iters
    if solver == "fast" and d.taylor == "corrected" and options.anderson:
        W, v, a, it, status, z_sca = _fast_sca(d, W, v, a, hist, tol, max_iter, run, z_sca, info)
        info.z_sca = z_sca
        return _finish(d, W, v, a, hist, it, solver, status, G, t_start, clock, info, ws)
    ipm_tol = 1e-4
    for it in range(1, max_iter + 1):
        if solver == "fast":
            # inexact SCA: each P2-2 to a duality gap well below the last objective change (the
            # iterate is always exactly feasible, so this only affects the progress), final 1e-7
            Wn, vn, an, inf = _fast_p22(d, W, v, a, run, z0=z_sca, tol=ipm_tol)
            z_sca = inf.z
            info.gap = inf.gap
            n_ipm += inf.iters
            res = (Wn, vn, an)
        else:
            res = cvxpy_p22_rows(d, W, v, a)
        if res is None:
            status = Status.SOLVER_FAILED if it > 1 else Status.INFEASIBLE_FALLBACK
            it -= 1
            break
        Wn, vn, an = repair(d, *res)
        on = p21_objective(d, Wn, vn, an)
        if d.taylor == "corrected" and np.min(_snr_terms(d, Wn, vn)) < d.q * an * (1 - 1e-7):
            # solver tolerance left the SNR row short: keep the previous (feasible) point
            status = Status.OPTIMAL
            it -= 1
            break
        if on > hist[-1] * (1 + 1e-9):
            status = Status.OPTIMAL
            it -= 1
            break
        W, v, a = Wn, vn, an
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if solver == "fast" and ipm_tol > 1e-7:
                ipm_tol = 1e-7          # converged on inexact solves: finish with one exact solve
                continue
            status = Status.OPTIMAL
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    info.z_sca = z_sca
    info.ipm_iters = n_ipm
    return _finish(d, W, v, a, hist, it, solver, status, G, t_start, clock, info, ws)


def _finish(d: _Data, W, v, a, hist, it, solver, status, G, t_start, clock, info: SolveInfo,
            ws: WarmStart | None) -> DownlinkSolution:
    # scaled -> physical.  The symbols W_T multiplies are tx = u0 * us (raw u~, or ubar when
    # normalised, u0 = 1): W~ tx_t = u0 W^ us_t / h0  =>  W~ = W^/h0,  v~ = u0 v^/h0,
    # a~ = u0^2 a^ / (h0^2 P_BS);  W_T = W~/a, v = v~/a, a = sqrt(a~).
    aa = math.sqrt(d.u0 ** 2 * a / (d.h0 ** 2 * d.p_bs))
    W_T = W / (d.h0 * aa)
    v_T = d.u0 * v / (d.h0 * aa)
    tx = d.us * d.u0
    Gc = np.asarray(G, complex)
    X = W_T @ tx.T
    snr = (np.sum(np.abs(Gc @ X) ** 2, axis=0) + np.sum(np.abs(Gc @ v_T) ** 2)) / d.D
    if d.form == "slot":
        maxp = float(np.max(np.abs(X) ** 2 + (np.abs(v_T) ** 2)[:, None]))
    else:
        maxp = float(np.max(np.sum(np.abs(W_T) ** 2, axis=1) + np.abs(v_T) ** 2))
    if d.taylor == "printed" and np.min(snr) < d.gamma * (1 - 1e-6):
        status = Status.SNR_VIOLATED
    sol = DownlinkSolution(W_T=W_T, v=v_T, a=aa, objective=hist[-1], objective_history=list(hist),
                           snr=snr, iterations=it, solver=solver, status=Status(status), max_power=maxp,
                           slot_scale=d.slot_scale.copy(), gap=float(info.gap),
                           ipm_iterations=int(info.ipm_iters), method=Method(info.method or Method.SCA),
                           solve_ms=1e3 * (clock() - t_start))
    # SNR-active: the sensing row shaped this period's solution (the SCA's iterates end strictly
    # inside the row, so its periods count too; only a step-0 (SNR-free) optimum is not)
    active = bool(np.min(snr) <= d.gamma * (1 + 1e-6)) or info.method in (Method.P21_DUAL, Method.SCA)
    # consecutive SNR-active periods: from 2 on the next period skips step 0 (see solve_downlink)
    w = WarmStart(W=W, v=v, shape=(d.Nt, d.N), form=d.form, snr_active=active,
                  active_run=(ws.active_run + 1 if ws is not None else 1) if active else 0)
    for key in WARM_KEYS:          # dual warm starts: keep the last known multipliers
        val = getattr(info, key)
        if val is None and ws is not None:
            val = getattr(ws, key)
        if val is not None:
            setattr(w, key, val)
    sol.warm = w
    return sol


# a P2-1 dual point whose certified relative gap is at most this starts the SCA (else the beam start does)
_NEAR_CERTIFIED = 1e-4


def _solve_per_slot(d: _Data, cfg, G, t_start, ws: WarmStart | None, deadline, solver, options: SolverOptions):
    """P2-1 with the per-slot power rows (``slot``): the reduced problem in X = W us^T.

    fast: the SNR-free problem through its slot relaxations (``slot_relax.free_relaxed``: one or
    two slots' power rows, the rest met in Hs's null space), else its full dual (3 Nt multipliers); if
    its optimum meets the true SNR it is optimal ('snr-free').  Otherwise P2-1's own dual from those
    multipliers (or, after two SNR-active periods, from last period's);
    a relative gap <= 1e-6 is a certified optimum ('p21-dual').  An uncertified
    period returns the best feasible point found when a deadline is set ('time-limit'), else runs the
    SCA (Algorithm 2) with cvxpy in the reduced variables from it ('sca', at most cfg.sca_max_iter
    P2-2 solves).  cvxpy: step 0 and the SCA in the reduced variables.  None when the reduction does
    not apply (rank(us) < 3)."""
    sd = SlotData(d)
    if not sd.ok:
        return None
    sc = d.obj_scale
    clock = options.clock
    info = SolveInfo()
    zero = np.zeros(d.Nt, complex)

    def done(X, v, a, hist, it, status, method):
        info.method = method
        return _finish(d, sd.W_of(X), v, a, [sc * h for h in hist], it, solver, status, G, t_start, clock, info, ws)

    def snr_ok(X, v, a):
        # half the steering margin: ``SlotData.steer`` (P2-1's certified points come through it) lands
        # its points ON q a (1 + 1e-9), and a test at that margin rejected them by rounding (measured:
        # 9.99999861e-10) -- then a certified global optimum was dropped and the SCA ran from a v = 0
        # point into a local optimum 26-52 % higher (9 of 20 replayed 50 dB periods)
        return np.min(sd.snr_terms(X, v)) >= d.q * a * (1 + 5e-10)

    def initial():
        W0, v0, _ = initial_point(d)
        X0 = W0 @ d.us.T
        return X0, v0, float(np.max(sd.power(X0, v0)))

    cands = []          # feasible points (X, v, a, f): the answer of an uncertified, deadline-bound period

    def offer(X, v, a):
        if X is not None and snr_ok(X, v, a):
            cands.append((X, v, a, sd.objective(X, v, a)))

    def best():
        if not cands:
            offer(*initial())
        return min(cands, key=lambda c: c[3])

    if solver == "cvxpy":
        X0, v0, a0 = initial()
        f0 = sd.objective(X0, v0, a0)
        ref = cvxpy_p22(sd, X0, v0, snr_rows=False)
        if ref is not None and snr_ok(*ref) and sd.objective(*ref) <= f0 * (1 + 1e-9):
            Xr, vr, ar = ref
            return done(Xr, vr, ar, [f0, sd.objective(Xr, vr, ar)], 1, Status.OPTIMAL, Method.SNR_FREE)
        start = (X0, v0, a0, f0)
        if ref is not None:
            st = sd.steer(ref[0], ref[1])
            if st[0] is not None and sd.objective(*st) < f0:
                start = (*st, sd.objective(*st))
        X, v, a, hist, it, status = cvxpy_sca(sd, *start[:3], cfg.sca_tol, cfg.sca_max_iter)
        return done(X, v, a, hist, it, status, Method.SCA)

    ridge_key = ("ridge", d.Nt)
    ridge_left = deadline is not None

    def ridge_points():
        # real time: cheap feasible points (regularised zero forcing at uniform multipliers, ~0.1 ms each,
        # then steered or given the beam: ~0.5 ms each at Nt = 60), so a period whose budget
        # ends before a certificate still sends a good precoder (the generic initial point is ~1e3 x the
        # optimum's objective at N = 10, 20 dB).  Only for a period that ends uncertified: computed at
        # the start, they took ~2.2 ms of every real-time period's CPU (median 4.7 -> 6.9 ms on 200
        # closed-loop periods, N = 50, 20 dB) and most periods are certified
        nonlocal ridge_left
        if not ridge_left:
            return
        ridge_left = False
        c0 = d.nu / sd.P
        for c in (c0, 0.1 * c0, 10 * c0):          # c0 first: the others only while they fit
            if c != c0 and not _fits(t_end, ridge_key, clock=clock):
                break
            t_r = clock()
            Xr = sd.ridge(c)
            if snr_ok(Xr, zero, float(np.max(sd.power(Xr, zero)))):
                offer(*sd.best_scale(Xr, zero, float(np.max(sd.power(Xr, zero)))))
            else:
                offer(*sd.steer(Xr, zero))
                if options.slot_beam:
                    offer(*sd.beam_start(Xr))      # the beam on: no 23000x tail at 60 dB (docs/model.md)
            _note_iter(ridge_key, clock() - t_r)

    t_end = deadline
    # real time, an uncertified period: what follows the loops (the ridge points, the best candidate, the
    # mapping back) has its own running estimate, so the loops stop early enough for it: measured in
    # the default real-time stack, solves given ~3 ms ended ~5.5 ms after their start (p50; 391 of
    # 3000 periods' DL_TX past the deadline)
    wrap_key = ("wrapup", d.Nt)
    if deadline is not None:
        if not _fits(deadline, ("relax", d.Nt), 3.0, clock=clock):
            ridge_points()                         # no time for the solver's own points: these now
        else:
            deadline = deadline - _SAFETY * max(ITER_S.get(wrap_key, 0.0), ITER_S.get(ridge_key, 0.0))
    # the slot relaxations first (Nt x Nt systems, ~10 iterations, for one kept slot): usually
    # tight, and then certified directly or, with an SNR row short, the start of P2-1's dual;
    # else the full 3 Nt dual
    z0: np.ndarray | None
    tau0 = None
    Xf = None
    rl = slot_relax.free_relaxed(sd, deadline=deadline, clock=clock) if options.slot_relax else None
    if rl is not None:
        info.ipm_iters += rl.iters
    if rl is not None and rl.power_ok:
        Xf, af = rl.X, rl.a
        info.z_slot_free = rl.z
        info.gap = rl.gap
        if rl.snr_ok and snr_ok(Xf, zero, af) and rl.gap <= ACCEPT:
            return done(Xf, zero, af, [sd.objective(Xf, zero, af)], 1, Status.OPTIMAL, Method.SNR_FREE)
        offer(*sd.steer(Xf, zero))
        z0 = np.concatenate([rl.z, np.zeros(3)])
    else:
        fr = slot_p22.free_ipm(sd, z0=None if ws is None else ws.z_slot_free, deadline=deadline, clock=clock)
        if fr is None:
            z0 = None
        else:
            Xf, af, inf = fr
            info.z_slot_free = inf.z
            info.ipm_iters += inf.iters
            info.gap = inf.gap
            if snr_ok(Xf, zero, af) and inf.gap <= ACCEPT and not inf.interrupted:
                return done(Xf, zero, af, [sd.objective(Xf, zero, af)], 1, Status.OPTIMAL, Method.SNR_FREE)
            st = sd.steer(Xf, zero)
            offer(*st)
            z0 = np.concatenate([inf.z, np.zeros(3)])
    beam = (None, None, None)
    p21_gap = np.inf
    z_p21 = None
    if options.slot_beam and Xf is not None:
        beam = sd.beam_start(Xf)
        offer(*beam)
    if (deadline is None or clock() < deadline) and not (options.slot_beam_only and beam[0] is not None):
        res = slot_p21.slot_ipm(sd, z0=z0, tau0=tau0, deadline=deadline, clock=clock)
        if res is not None:
            X, v, a, inf = res
            info.z_slot, info.tau_slot = inf.z, inf.tau
            z_p21 = inf.z
            info.ipm_iters += inf.iters
            offer(X, v, a)
            if -1e-9 <= inf.gap <= ACCEPT and snr_ok(X, v, a):
                info.gap = inf.gap
                return done(X, v, a, [sd.objective(X, v, a)], 1, Status.OPTIMAL, Method.P21_DUAL)
            p21_gap = inf.gap
    t_wrap = clock()
    ridge_points()
    X, v, a, f = best()
    if not _fits(deadline, sd.P, 3.0, clock=clock):      # an SCA step is a few interior-point iterations
        out = done(X, v, a, [f], 0, Status.TIME_LIMIT, Method.TIME_LIMIT)
        if t_end is not None:
            _note_iter(wrap_key, clock() - t_wrap)
        return out
    if beam[0] is not None and not p21_gap <= _NEAR_CERTIFIED:
        # the SCA from the beam start (v on): from a point with v = 0 it stays at v = 0, from P2-1's
        # uncertified point (gap ~0.5) it ended in a worse local optimum on 9 of 20 replayed 50 dB
        # periods.  A nearly certified P2-1 point (within _NEAR_CERTIFIED of the global optimum) is the
        # better start: on the tests' (8, 12, 2, 8 dB) instance (gap 3e-6) the SCA from the beam ends at
        # another local optimum 6.6e-4 above it
        X, v, a = beam
    # uncertified (P2-1's Lagrangian relaxation not tight, or its dual optimum on the W-domain edge):
    # Algorithm 2 from the best feasible point, every P2-2 through its own dual
    # the first P2-2 starts from this period's P2-1 multipliers (mu, lam: the layout P2-2's dual shares),
    # else from last period's P2-2 ones: measured on 8 replayed 60 dB periods (cold), 645 -> 528 interior-point
    # iterations, objectives within -3.8e-6 .. +2.8e-5
    zs = z_p21 if z_p21 is not None else (None if ws is None else ws.z_slot_sca)
    X, v, a, hist, it, status, z, n = slot_p22.fast_sca(sd, X, v, a, cfg.sca_tol, cfg.sca_max_iter, deadline,
                                                        zs, clock=clock)
    info.z_slot_sca = z
    info.ipm_iters += n
    return done(X, v, a, hist, it, status, Method.SCA)


def _sensing_only(d: _Data, G, gamma_snr, clock, t_start) -> DownlinkSolution:
    """Every slot's control symbols are zero (no uplink slot arrived and there is no previous period's:
    a real-time period 0, or after a restart): there is nothing to precode, W_T = 0, and a = 0 makes
    the P2-1 objective zero whatever v, so v is the least-power beam that meets the sensing SNR: equal
    power on every antenna, phases matched to G's rank-one factor b (|b^H v| = sqrt(p) ||b||_1, the
    largest for a given per-antenna power p), scaled onto gamma_snr.  (The general path divided by
    the zero symbols: NaN data, and the cvxpy route took ~16 s at N=50 to say so, which stalled a
    real-time BS for the whole run.)"""
    Gc = np.asarray(G, complex)
    phase_b = np.where(np.abs(d.b) > 0, d.b / np.maximum(np.abs(d.b), 1e-300), 1.0)
    g = float(np.sum(np.abs(Gc @ phase_b) ** 2))
    p = gamma_snr * d.D / g * (1 + 1e-9) if g > 0 else 0.0   # <= P_BS: _check_cap passed
    v = math.sqrt(p) * phase_b
    snr = np.full(3, float(np.sum(np.abs(Gc @ v) ** 2)) / d.D)
    return DownlinkSolution(W_T=np.zeros((d.Nt, d.N), complex), v=v, a=0.0, objective=0.0, objective_history=[0.0],
                            snr=snr, iterations=0, solver="fast", status=Status.OPTIMAL, max_power=p,
                            slot_scale=d.slot_scale.copy(), method=Method.NO_CONTROL,
                            solve_ms=1e3 * (clock() - t_start))
