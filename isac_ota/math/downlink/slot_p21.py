"""Per-slot P2-1 through its own Lagrange dual (3 Nt power multipliers, 3 SNR multipliers):
``slot_ipm``, the Mehrotra loop of ``p21_dual._nc_ipm`` on ``SlotData``'s dual.  Derivation:
docs/model.md "The downlink solver: derivations", "Per-slot reduction"."""
from __future__ import annotations

import math
import time

import numpy as np

from isac_ota.math.downlink.linalg import _dpotrf, _dpotrs, _herm_upper, _max_step_all, _potri
from isac_ota.math.downlink.result import IPMInfo
from isac_ota.math.downlink.slot import _ACCEPT, _BLOW, _M0, _MAX_ITER, _TOL, SlotData, _fits, _note_iter

def slot_ipm(sd: SlotData, z0=None, tau0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER, clock=time.perf_counter):
    """Maximise the per-slot P2-1 dual (the structure of ``p21_dual._nc_ipm``: Mehrotra predictor-
    corrector, the v-domain row gv(z) = 1/(b^H Kv^-1 b) - sum(lam) >= 0 carried with a slack, primal
    points x*(z) or steered onto the SNR).  Returns (X, v, a, info) or None."""
    d = sd.d
    Nt, P = d.Nt, sd.P
    n = P + 3
    E = sd.E
    nu0 = d.nu
    zu = np.concatenate([np.full(P, nu0 / P), np.full(3, nu0 / (max(d.q, 1e-300) * P))])
    zu[:P] = (nu0 + d.q * zu[P:].sum()) / P
    z = np.maximum(np.asarray(z0, float), 0.0) if z0 is not None and len(z0) == n else zu.copy()
    z = 0.95 * z + 0.05 * zu
    z[:P] *= (nu0 + d.q * float(z[P:].sum())) / float(z[:P].sum())
    if not _fits(deadline, P, clock=clock):
        return None
    t_it = clock()
    ev = sd.domain(z)
    k = 0
    while (ev is None or sd.margin > _M0) and k < 30:
        if not _fits(deadline, P, 0.5, clock=clock):
            return None
        z[P:] *= min(0.9, _M0 / max(getattr(sd, "margin", 2.0), 1e-300))
        z[:P] *= (nu0 + d.q * float(z[P:].sum())) / float(z[:P].sum())
        ev = sd.domain(z)
        k += 1
    if ev is not None:
        ev = sd.complete(ev)
    if ev is None:
        return None
    if k == 0:
        _note_iter(P, clock() - t_it)

    def gv_parts(ev):
        ay = np.abs(ev["y"]) ** 2
        fv = ev["fv"]
        return 1.0 / fv - float(z[P:].sum()), np.concatenate([np.repeat(ay / fv ** 2, 3), -np.ones(3)])

    def gv_hess(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        Xv, _ = _potri(ev["cv"], lower=False, overwrite_c=False)
        Xv = _herm_upper(Xv)
        Hf = 2 * np.real(np.conj(yv)[:, None] * Xv * yv[None, :])
        Hm = 2 * np.outer(ay, ay) / fv ** 3 - Hf / fv ** 2
        Hg = np.zeros((n, n))
        Hg[:P, :P] = np.repeat(np.repeat(Hm, 3, axis=0), 3, axis=1)
        return Hg

    a = float(np.max(ev["p"]))
    y = a
    gval, ggrad = gv_parts(ev)
    tau = 1e-6 * nu0 * a / max(gval, 1e-300) if not tau0 else 0.95 * tau0 + 1e-6 * nu0 * a / max(gval, 1e-300)
    s = y * E + ev["grad"] - tau * ggrad
    s = np.maximum(s, 1e-3 * max(abs(y), 1e-300) * np.abs(E))
    best = None
    phib = -np.inf
    it = 0
    blow = 0
    sg = gval
    interrupted = False
    for it in range(1, max_iter + 1):
        t_it = clock()
        if not _fits(deadline, P, clock=clock):
            interrupted = True
            vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
            cand = sd.steer(ev["X"], vv)
            if cand[0] is not None:
                fp = sd.objective(*cand)
                if best is None or fp < best[3]:
                    best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
            break
        gval, ggrad = gv_parts(ev)
        rg = gval - sg
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        X = ev["X"]
        pw = ev["p"] + np.repeat(np.abs(vv) ** 2, 3)
        ap = float(np.max(pw))
        feas = np.min(ev["l"] + abs(np.vdot(d.b, vv)) ** 2) >= d.q * ap * (1 + 1e-9)
        compl = float(z @ s) + tau * sg
        cand = None
        near = compl <= 1e2 * tol * nu0 * max(abs(y), ap) or it == max_iter
        if (near or feas) and (gval >= 0 or best is not None):
            ev["phi"] = sd.phi(ev) + (min(gval, 0.0) * Nt * best[3] / nu0 if gval < 0 and best is not None else 0.0)
            phib = max(phib, ev["phi"])
        if feas:
            cand = (X, vv, ap)
        elif near:
            cand = sd.steer(X, vv)
            if cand[0] is None:
                cand = None
        if cand is not None:
            fp = sd.objective(*cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
        if best is not None and best[3] - phib <= tol * abs(best[3]):
            break
        blow = blow + 1 if (ap > 5 * abs(y) and getattr(sd, "margin", 0.0) > 0.999) else 0
        if blow >= 3:
            break
        r1 = ev["grad"] - s - tau * ggrad + y * E
        mu_c = (float(z @ s) + tau * sg) / (n + 1)
        H0 = ev["H"] - tau * gv_hess(ev) if tau > 1e-3 * nu0 * abs(y) else ev["H"]
        Mx = H0 + np.diag(s / z) + (tau / sg) * np.outer(ggrad, ggrad)
        L, info = _dpotrf(Mx, lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rz, rt):
            rhs = -r1 + rz / z + ggrad * ((rt - tau * rg) / sg)
            Mi = _dpotrs(L, rhs, lower=True)[0]
            dy = float(E @ Mi) / EMiE
            dz = Mi - dy * Mi_E
            ds = (rz - s * dz) / z
            dsg = rg + float(ggrad @ dz)
            dtau = (rt - tau * dsg) / sg
            return dz, ds, dtau, dy, dsg

        dz, ds, dtau, dy, dsg = solve(-z * s, -tau * sg)
        ts, dts = np.array([tau, sg]), np.array([dtau, dsg])
        al = min(1.0, _max_step_all((z, dz), (s, ds), (ts, dts)))
        mu_aff = (float((z + al * dz) @ (s + al * ds)) + (tau + al * dtau) * (sg + al * dsg)) / (n + 1)
        sigma = min(1.0, (mu_aff / mu_c) ** 3) if mu_c > 0 else 0.0
        dz, ds, dtau, dy, dsg = solve(sigma * mu_c - z * s - dz * ds, sigma * mu_c - tau * sg - dtau * dsg)
        ts, dts = np.array([tau, sg]), np.array([dtau, dsg])
        alpha = min(1.0, 0.99 * _max_step_all((z, dz), (s, ds), (ts, dts)))
        en = None
        for _ in range(30):
            if not _fits(deadline, P, 0.5, clock=clock):      # a trial point costs about half an iteration
                interrupted = True
                break
            zn = z + alpha * dz
            zn[:P] += (nu0 - float(E @ zn)) / P
            if np.min(zn) > 0:
                dm = sd.domain(zn)
                if dm is not None:
                    en = sd.complete(dm, hess=False)
                    if en is not None and (float(np.max(en["p"])) <= _BLOW * max(abs(y + alpha * dy), ap) or alpha < 1e-3):
                        en = sd.hessian(en)
                        break
                en = None
            alpha *= 0.5
        if en is None:
            break
        z, s, tau, y, ev = zn, s + alpha * ds, tau + alpha * dtau, y + alpha * dy, en
        sg += alpha * dsg
        _note_iter(P, clock() - t_it)
    if best is None or best[3] - phib > _ACCEPT * abs(best[3]):
        # no certificate (typically the dual optimum on the W-domain edge, where Q is singular): the
        # last iterate steered onto the SNR is a feasible candidate too
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        cand = sd.steer(ev["X"], vv)
        if cand[0] is not None:
            fp = sd.objective(*cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
    if best is None:
        return None
    Xb, vb, ab, fb, zb, taub = best
    gap = (fb - phib) / abs(fb) if np.isfinite(phib) else np.inf
    return Xb, vb, ab, IPMInfo(z=zb, tau=taub, gap=gap, iters=it, f=fb, interrupted=interrupted)
