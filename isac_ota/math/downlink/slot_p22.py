"""Per-slot convex problems through their duals: the SNR-free problem (``free_ipm``, 3 Nt power
multipliers), one SCA step's P2-2 (``p22_ipm``, 3 Nt + 3) and Algorithm 2 on it (``fast_sca``)."""
from __future__ import annotations

import time

import numpy as np

from isac_ota.math.downlink.linalg import _herm_upper, _potrf, _potri, _potrs_c
from isac_ota.math.downlink.ipm import p22_ipm_loop, simplex_ipm
from isac_ota.math.downlink.result import IPMInfo, Status
from isac_ota.math.downlink.slot import _MAX_ITER, _TOL, SlotBudget, SlotData, _fits, _note_iter, _x_kinv_x

def free_ipm(sd: SlotData, z0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER, clock=time.perf_counter):
    """The SNR-free problem (no sensing rows, v = 0): min f(X, 0, a) s.t. |X_mt|^2 <= a, a convex QCQP
    whose dual (3 Nt multipliers mu, sum(mu) = nu) is maximised by a Mehrotra interior-point method;
    x*(mu) is primal feasible with a = max p, so the gap nu a - mu.p is exact.  (X, a, info)."""
    d = sd.d
    P = sd.P
    nu0 = d.nu
    lam0 = np.zeros(3)
    zu = np.full(P, nu0 / P)
    z = zu.copy() if z0 is None or len(z0) != P else 0.95 * np.maximum(np.asarray(z0, float), 0.0) + 0.05 * zu
    z *= nu0 / z.sum()
    if not _fits(deadline, P, clock=clock):
        return None

    def evaluate(z):
        dm = sd.domain(np.concatenate([z, lam0]))
        if dm is None:
            return None
        ev = sd.complete(dm)
        if ev is not None:
            ev["H"] = ev["H"][:P, :P]        # lam = 0: the mu block only
        return ev

    t_it = clock()
    ev = evaluate(z)
    if ev is None:
        return None
    _note_iter(P, clock() - t_it)
    best, it, interrupted = simplex_ipm(evaluate, z, ev, nu0, tol, max_iter,
                                        lambda: _fits(deadline, P, clock=clock), clock,
                                        lambda sec: _note_iter(P, sec), "X")
    X, a, zb, gap = best
    f = sd.objective(X, np.zeros(d.Nt, complex), a)
    return X, a, IPMInfo(z=zb, gap=gap / max(abs(f), 1e-300), iters=it, f=f, interrupted=interrupted)


def _p22_eval(sd: SlotData, z, lin, hess=True):
    """P2-2's dual at z = (mu (3 Nt), lam (3)) for the corrected minoriser lin = (c0, dv0, e0):
    rows 2 Re{conj(c0_t) b^H x_t + conj(dv0) b^H v} - e0_t >= q a.  The minimiser is
    x = K^-1 (g + B (lam o c0)) and v = Kv^-1 b dv0 sum(lam) (no W-domain: K > 0 for mu > 0)."""
    d, P, Nt = sd.d, sd.P, sd.d.Nt
    mu, lam = z[:P], z[P:]
    if np.min(mu) <= 0 or np.min(lam) < 0:
        return None
    c0, dv0, e0 = lin
    K = sd.NKp.copy()
    K4 = K.reshape(Nt, 3, Nt, 3)
    m3 = mu.reshape(Nt, 3)
    for t in range(3):
        K4[:, t, :, t] += (sd.Vh * m3[:, t][None, :]) @ sd.V
    cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
    if info != 0:
        return None
    Kv = sd.A.copy()
    Kv[sd.dv] += m3.sum(axis=1)
    cv, info = _potrf(Kv, lower=False, clean=False, overwrite_a=True)
    if info != 0:
        return None
    KBp = _potrs_c(cK, sd.Bp, lower=False)[0]
    xp = _potrs_c(cK, sd.gp, lower=False)[0] + KBp @ (lam * c0)
    X = sd.V @ xp.reshape(Nt, 3)
    x = X.reshape(-1)
    yv = _potrs_c(cv, d.b, lower=False)[0]
    v = yv * (dv0 * lam.sum())
    av2 = np.abs(v) ** 2
    p = x.real ** 2 + x.imag ** 2 + np.repeat(av2, 3)
    c = d.b.conj() @ X
    bv = complex(np.vdot(d.b, v))
    l = 2 * np.real(np.conj(c0) * c + np.conj(dv0) * bv) - e0
    out = dict(X=X, x=x, v=v, p=p, l=l, c=c)
    if hess:
        KB = (sd.V @ KBp.reshape(Nt, 9)).reshape(P, 3)
        Kvi = _herm_upper(_potri(cv, lower=False, overwrite_c=False)[0])
        Beta = sd.BpH @ KBp
        fv = float(np.real(np.vdot(d.b, yv)))
        n = P + 3
        H = np.empty((n, n))
        xc = x.conj()
        H[:P, :P] = _x_kinv_x(sd, cK, x)
        Hv = 2 * np.real(v.conj()[:, None] * Kvi * v[None, :])
        H[:P, :P] += np.repeat(np.repeat(Hv, 3, axis=0), 3, axis=1)
        Hml = -2 * np.real(xc[:, None] * KB * c0[None, :]) - np.repeat(2 * np.real(v.conj() * yv * dv0), 3)[:, None]
        H[:P, P:] = Hml
        H[P:, :P] = Hml.T
        H[P:, P:] = 2 * np.real(c0.conj()[:, None] * Beta * c0[None, :]) + 2 * abs(dv0) ** 2 * fv
        out["H"] = H
    return out


def p22_ipm(sd: SlotData, X0, v0, a0, z0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER,
            clock=time.perf_counter):
    """P2-2 (the convex problem of one SCA step, linearised at the feasible (X0, v0, a0)) through its
    dual: 3 Nt + 3 multipliers, Mehrotra predictor-corrector.  The primal point is x*(z) or, when a
    linearised SNR row is short, the point of the segment to (X0, v0) where it holds (rows convex /
    affine along it).  Returns (X, v, a, info) with the relative duality gap of that point."""
    d = sd.d
    P = sd.P
    n = P + 3
    nu0, q = d.nu, d.q
    c0 = d.b.conj() @ X0
    dv0 = complex(np.vdot(d.b, v0))
    e0 = np.abs(c0) ** 2 + abs(dv0) ** 2
    lin = (c0, dv0, e0)
    l0 = 2 * np.real(np.conj(c0) * c0 + np.conj(dv0) * dv0) - e0          # = e0: the rows at x0
    E = sd.E
    zu = np.concatenate([np.full(P, nu0 / P), np.full(3, nu0 / (max(q, 1e-300) * P))])
    zu[:P] = (nu0 + q * zu[P:].sum()) / P
    z = zu.copy() if z0 is None or len(z0) != n else 0.95 * np.maximum(np.asarray(z0, float), 0.0) + 0.05 * zu
    z[:P] += (nu0 - float(E @ z)) / P
    if np.min(z[:P]) <= 0:
        z = zu.copy()

    def candidate(ev, z):
        Xp, vp = ev["X"], ev["v"]
        ap = float(np.max(ev["p"]))
        lv = ev["l"]
        if np.min(lv) < q * ap:
            # x*(z) a little short of a linearised SNR row: the candidates are the point of the segment
            # to (X0, v0) where the rows hold, and x*(z) steered onto the TRUE rows (what the SCA
            # needs; the minoriser is below them); the better one, against P2-2's dual value
            th = 1.0
            for t in range(3):
                num = l0[t] / q - a0
                den = (ap - lv[t] / q) + num
                if den > 0:
                    th = min(th, num / den)
            th = max(0.0, min(1.0, th * (1 - 1e-12)))
            Xm, vm = th * Xp + (1 - th) * X0, th * vp + (1 - th) * v0
            am = float(np.max(sd.power(Xm, vm)))
            cands = [(Xm, vm, am, sd.objective(Xm, vm, am))]
            st = sd.steer(Xp, vp)
            if st[0] is not None:
                cands.append((*st, sd.objective(*st)))
            Xp, vp, ap, fp = min(cands, key=lambda c: c[3])
            phi = sd.objective(ev["X"], ev["v"], 0.0) + float(z[:P] @ ev["p"]) - float(z[P:] @ lv)
            return Xp, vp, ap, fp, fp - phi
        return Xp, vp, ap, None, nu0 * ap - float(z[:P] @ ev["p"]) + float(z[P:] @ lv)

    res = p22_ipm_loop(lambda z: _p22_eval(sd, z, lin), candidate, sd.objective, z, E, P, nu0, tol, max_iter,
                       SlotBudget(deadline, P, clock), clock_first=False, stall_stop=False, clip_predictor=True,
                       central_lift=True)
    if res is None:
        return None
    (Xp, vp, ap, fp, zb, gap), it, interrupted = res
    return Xp, vp, ap, IPMInfo(z=zb, gap=gap / max(abs(fp), 1e-300), iters=it, interrupted=interrupted)


def fast_sca(sd: SlotData, X, v, a, tol: float, max_iter: int, deadline=None, z0=None, clock=time.perf_counter):
    """Algorithm 2 with every P2-2 solved by ``p22_ipm`` (inexact early, 1e-7 at the end, the row
    forms' rule), warm-started by the previous multipliers; each iterate feasible, the history
    non-increasing.  (X, v, a, history, iterations, status, z, ipm iterations)."""
    d = sd.d
    hist = [sd.objective(X, v, a)]
    status, it, n_ipm = Status.MAX_ITER, 0, 0
    ipm_tol = 1e-4
    z = z0
    for it in range(1, max_iter + 1):
        if not _fits(deadline, sd.P, 2.0, clock=clock):
            status, it = Status.TIME_LIMIT, it - 1
            break
        res = p22_ipm(sd, X, v, a, z0=z, deadline=deadline, tol=ipm_tol, clock=clock)
        if res is None:
            status, it = (Status.SOLVER_FAILED if it > 1 else Status.INFEASIBLE_FALLBACK), it - 1
            break
        Xn, vn, an, inf = res
        n_ipm += inf.iters
        z = inf.z
        an = max(an, float(np.max(sd.power(Xn, vn))))
        on = sd.objective(Xn, vn, an)
        if np.min(sd.snr_terms(Xn, vn)) < d.q * an * (1 - 1e-12) or on > hist[-1] * (1 + 1e-12):
            if ipm_tol > 1e-7 and not inf.interrupted:
                # an inexact P2-2 (gap up to ipm_tol) can land above the current point near convergence:
                # solve this step exactly before calling the point a fixed point
                ipm_tol = 1e-7
                continue
            status, it = (Status.TIME_LIMIT if inf.interrupted else Status.OPTIMAL), it - 1
            break
        X, v, a = Xn, vn, an
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if ipm_tol > 1e-7:
                ipm_tol = 1e-7
                continue
            status = Status.OPTIMAL
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    return X, v, a, hist, it, status, z, n_ipm

