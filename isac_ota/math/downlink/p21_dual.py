"""P2-1 itself through its Lagrange dual (row power forms, the TRUE quadratic SNR rows): ``_NCDual``
(Nt power multipliers, 3 SNR multipliers), maximised by ``_nc_ipm`` (Mehrotra, the v-domain row
carried with a slack); a closed gap certifies a global optimum (``_p21_attempt``), else the SCA runs.
Derivation: docs/model.md "The downlink solver: derivations", "P2-1 through its own dual"."""
from __future__ import annotations

import math

import numpy as np

from isac_ota.math.downlink.linalg import (_dpotrf, _dpotrs, _herm_upper, _inv3, _max_step_all, _potrf, _potri,
                                           _potrs_c, _sym3_max_eig)
from isac_ota.math.downlink.problem import Run, _Data, _objective, p21_objective
from isac_ota.math.downlink.result import IPMInfo, Method, SolveInfo
from isac_ota.math.downlink.starts import _steer_point

_P21_TOL = 1e-6           # stop: certified relative duality gap (= the acceptance level)
_P21_ACCEPT = 1e-6        # accept the P2-1 dual's point below this gap, else fall back to the SCA
# P2-1 dual start: lam shrunk until the domain margin is <= _M0, so the IPM starts off the edge where
# its first steps would be tiny (a warm start from last period's multipliers sits right on it)
_M0 = 0.9
# P2-1 dual line search: a trial whose x*(z) has a power row above _BLOW times the level y is halved
# (c50/c60 replays: 1.5 certified 250/300 and 221/300 periods, 10: 237 and fewer, none: 233 / 178)
_BLOW = 1.5
# the v row's curvature term -tau Hess(gv) enters the Newton matrix only when its multiplier tau
# (= |b^H v|^2) exceeds this fraction of nu y: below it the term changes the step by O(tau) and costs
# an Nt x Nt inverse per iteration (60 dB replay: median 16.0 -> 13.4 ms, the same certified periods;
# the certificate does not depend on it)
_GV_HESS = 1e-3


class _NCDual:
    """Lagrange dual of P2-1 itself (row power forms).  Multipliers z = (mu (Nt), lam (3)) >= 0 with
    E^T z = nu0 (stationarity in a).  For fixed z the Lagrangian in W,

        N||Hs W - I||^2 + rho sum mu_m ||w_m||^2 - sum_t lam_t |b^H W us_t|^2,

    is a convex quadratic iff beta lam_max(L M L) < 1 (beta = b^H X b, X = (N A + rho diag mu)^-1,
    M = us us^T, L = diag sqrt(lam)); its minimiser is W = X N Hs^H + X b r^T with r = us^T (lam o c)
    and the echo amplitudes c = b^H W us^T from the 3 x 3 system (I - beta M Lam) c = b^H X N Hs^H us^T.
    The v part, ||Hs v||^2 + sum mu |v_m|^2 - (sum lam) |b^H v|^2, is bounded (minimum 0 at v = 0) iff
    Z = A + diag mu - (sum lam) b b^H >= 0: the dual is  max phi_W(z)  s.t. z >= 0, E^T z = nu0, Z >= 0,
    a concave maximisation whose value lower-bounds P2-1 at every dual-feasible z (weak duality)."""

    def __init__(self, d: _Data, A):
        self.d, self.A = d, A
        self.Nt, self.N = d.Nt, d.N
        self.E = np.concatenate([np.ones(d.Nt), -d.q * np.ones(3)])
        self.NA = d.N * A
        self.NHH = d.N * d.Hs.conj().T
        self.di = np.diag_indices(d.Nt)
        self.bc = d.b.conj()
        self.b = np.ascontiguousarray(d.b, complex)
        self.M = d.us @ d.us.T
        self.Mt = tuple(tuple(r) for r in self.M.tolist())     # Python floats for _sym3_max_eig
        self.Mh = np.linalg.cholesky(self.M + 1e-300 * np.eye(3)) if np.linalg.matrix_rank(self.M) == 3 else None

    def domain(self, z):
        """The cheap half of ``evaluate``: None when z is outside the dual domain, else the two
        Cholesky factors and the scalars the domain test needs (no inverse, no minimiser), so a
        rejected line-search trial costs two factorisations."""
        Nt, rho = self.Nt, self.d.rho
        mu, lam = z[:Nt], z[Nt:]
        if np.min(mu) <= 0 or np.min(lam) < 0:
            return None
        K = self.NA.copy()
        K.flat[::Nt + 1] += rho * mu
        cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        Xb = _potrs_c(cK, self.b, lower=False)[0]
        beta = float(np.real(self.bc @ Xb))
        wdom = beta * _sym3_max_eig(self.Mt, lam)
        self.margin = wdom
        if wdom >= 1 - 1e-12:
            return None
        # v block: Z = A + diag mu - sum(lam) b b^H >= 0  <=>  g = 1 - sum(lam) b^H Kv^-1 b > 0
        Kv = self.A.copy()
        Kv.flat[::Nt + 1] += mu
        cv, info = _potrf(Kv, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        y = _potrs_c(cv, self.b, lower=False)[0]
        fv = float(np.real(self.bc @ y))
        L = float(lam.sum())
        g = 1.0 - L * fv
        self.margin = max(wdom, L * fv)
        if not fv > 0:
            return None
        # the v row gv = 1/fv - sum(lam) may be < 0 here: the IPM carries it with a slack, and
        # ``_nc_phi`` bounds the v part then (no line-search cut-backs at the concave v-domain edge)
        return dict(cK=cK, Xb=Xb, beta=beta, cv=cv, y=y, fv=fv, g=g, z=z)

    def evaluate(self, z, hess=True):
        """None when z is outside the dual domain; else W, c, p, phi (= phi_W) and, with hess, the
        gradient / Hessian of -phi_W and of the barrier pieces."""
        dm = self.domain(z)
        return None if dm is None else self.complete(dm, hess)

    def complete(self, dm, hess=True):
        """``evaluate`` from the factors of ``domain``: the minimiser W, its rows and echoes, and the
        derivatives."""
        d, Nt, rho = self.d, self.Nt, self.d.rho
        z, Xb, beta = dm["z"], dm["Xb"], dm["beta"]
        lam = z[Nt:]
        Xu, info = _potri(dm["cK"], lower=False, overwrite_c=True)
        if info != 0:
            return None
        X = _herm_upper(Xu)
        rW0 = Xb.conj() @ self.NHH                      # b^H X N Hs^H  (N,)
        cf = d.us @ rW0                                 # (3,)
        S = np.eye(3) - beta * self.M * lam[None, :]    # I - beta M Lam
        try:
            Si = _inv3(S)
        except np.linalg.LinAlgError:
            return None
        c = Si @ cf
        r = d.us.T @ (lam * c)
        W = X @ self.NHH
        W += Xb[:, None] * r[None, :]
        p = rho * np.einsum("ij,ij->i", W, W.conj()).real
        l = c.real ** 2 + c.imag ** 2
        out = dict(W=W, c=c, p=p, l=l, X=X, Si=Si, **dm)
        return self.hessian(out) if hess else out

    def hessian(self, out):
        """Add the gradient and Hessian of -phi_W to a ``complete(..., hess=False)`` result."""
        d, Nt, rho = self.d, self.Nt, self.d.rho
        W, c, X, Xb, beta = out["W"], out["c"], out["X"], out["Xb"], out["beta"]
        lam = out["z"][Nt:]
        n = Nt + 3
        # -phi_W: gradient (-p, l); Hessian 2 Re tr(J_i^H Q^-1 J_j), Q^-1 = X + rank-3 (Woodbury)
        H = np.empty((n, n))
        Om = W @ W.conj().T
        H[:Nt, :Nt] = 2 * rho * rho * np.real(X * Om.T)
        Gm = c[:, None] * d.us
        Y = W @ Gm.conj().T
        B = -2 * rho * np.real(Xb[:, None] * Y.conj())
        C = 2 * beta * np.real(Gm.conj() @ Gm.T)
        H[:Nt, Nt:] = B
        H[Nt:, :Nt] = B.T
        H[Nt:, Nt:] = C
        Kap = np.empty((n, 3), complex)
        Kap[:Nt] = rho * Xb.conj()[:, None] * (W @ d.us.T)
        Kap[Nt:] = -(c[:, None] * beta) * self.M
        T = lam[:, None] * out["Si"]                   # Lam S^-1
        T = 0.5 * (T + T.T)
        H += 2 * np.real(Kap.conj() @ T @ Kap.T)
        out["grad"] = np.concatenate([-out["p"], out["l"]])
        out["H"] = H
        return out


def _nc_phi(d: _Data, ev) -> float:
    """phi(z) = L(x*(z), z): the dual value, a lower bound on the (scaled) P2-1 optimum."""
    z = ev["z"]
    R = d.Hs @ ev["W"]
    R[np.diag_indices(d.N)] -= 1.0
    return float(d.N * np.vdot(R, R).real) + float(z[:d.Nt] @ ev["p"]) - float(z[d.Nt:] @ ev["l"])


def _nc_ipm(d: _Data, run: Run, z0, tol=1e-7, max_iter=80, tau0=None):
    """Maximise the P2-1 dual (``_NCDual``) by a primal-dual (Mehrotra) interior-point method.

    Minimise F0 = -phi_W(z) s.t. z >= 0 (slacks s), E^T z = nu0 (multiplier y, = a at the solution) and
    the v-domain row gv(z) = 1/(b^H Kv^-1 b) - sum(lam) >= 0 (concave; multiplier tau = |b^H v|^2).
    The primal point: W = W*(z), v = sqrt(tau) Kv^-1 b / (b^H Kv^-1 b), a = max power row; steered onto
    the true SNR if a row is short (``_steer_point``); the stop is the CERTIFIED relative duality gap
    f(x) - phi(z) <= tol f (phi(z) lower-bounds P2-1 at every dual-feasible z).  Returns
    (W, v, a, info) or None."""
    dual = _NCDual(d, run.gram(d))
    if dual.Mh is None:
        return None
    Nt = d.Nt
    n = Nt + 3
    E = dual.E
    nu0 = d.nu
    zu = np.concatenate([np.full(Nt, nu0 / Nt), np.full(3, nu0 / (max(d.q, 1e-300) * Nt))])
    zu[:Nt] = (nu0 + d.q * zu[Nt:].sum()) / Nt
    z = np.maximum(np.asarray(z0, float), 0.0) if z0 is not None and len(z0) == n else zu.copy()
    z = 0.95 * z + 0.05 * zu
    z[:Nt] *= (nu0 + d.q * float(z[Nt:].sum())) / float(z[:Nt].sum())   # E^T z = nu0, mu > 0
    ev = dual.domain(z)
    k = 0
    while (ev is None or dual.margin > _M0) and k < 30:
        # outside the domain or hugging its edge (e.g. last period's multipliers on this period's
        # channel): shrink lam by the margin (beta lam_max(L M L) < 1 and sum(lam) b^H Kv^-1 b < 1),
        # rebalance mu
        z[Nt:] *= min(0.9, _M0 / max(getattr(dual, "margin", 2.0), 1e-300))
        z[:Nt] *= (nu0 + d.q * float(z[Nt:].sum())) / float(z[:Nt].sum())
        ev = dual.domain(z)       # the domain test only; the minimiser once the start is chosen
        k += 1
    if ev is not None:
        ev = dual.complete(ev)
    if ev is None:
        return None

    def gv_parts(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        gval = 1.0 / fv - float(z[Nt:].sum())
        grad = np.concatenate([ay / fv ** 2, -np.ones(3)])
        return gval, grad

    def gv_hess(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        Xv, _ = _potri(ev["cv"], lower=False, overwrite_c=False)
        Xv = _herm_upper(Xv)
        Hf = 2 * np.real(np.conj(yv)[:, None] * Xv * yv[None, :])
        Hm = 2 * np.outer(ay, ay) / fv ** 3 - Hf / fv ** 2
        Hg = np.zeros((n, n))
        Hg[:Nt, :Nt] = Hm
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
    n_eval = 1
    blow = 0
    sg = gval
    deadline = run.deadline
    clock = run.opts.clock
    for it in range(1, max_iter + 1):
        if deadline is not None and clock() >= deadline:
            run.expired = True
            # the current iterate steered onto the SNR: usually far better than the start points
            vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
            cand = _steer_point(d, ev["W"], vv)
            if cand[0] is not None:
                fp = _objective(d, *cand)
                if best is None or fp < best[3]:
                    best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
            break
        gval, ggrad = gv_parts(ev)
        rg = gval - sg           # the v row gv(z) = sg, sg > 0, is a residual of the Newton system
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        W = ev["W"]
        pw = ev["p"] + np.abs(vv) ** 2
        ap = float(np.max(pw))
        feas = np.min(ev["l"] + abs(np.vdot(d.b, vv)) ** 2) >= d.q * ap * (1 + 1e-9)
        compl = float(z @ s) + tau * sg
        cand = None
        near = compl <= 1e2 * tol * nu0 * max(abs(y), ap) or it == max_iter
        if (near or feas) and (gval >= 0 or best is not None):
            # gv < 0: v^H Z v >= gv ||v||^2 >= gv Nt a_max with a_max = f_best / nu (any point better
            # than the best one has nu a <= f), so the bound stays valid
            ev["phi"] = _nc_phi(d, ev) + (min(gval, 0.0) * Nt * best[3] / nu0 if gval < 0 and best is not None else 0.0)
            phib = max(phib, ev["phi"])
        if feas:
            cand = (W, vv, ap)
        elif near:
            # near the optimum (complementarity small): the steered point certifies the gap
            cand = _steer_point(d, W, vv)
            if cand[0] is None:
                cand = None
        if cand is not None:
            fp = _objective(d, *cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
        if best is not None and best[3] - phib <= tol * abs(best[3]):
            break
        # the W-domain boundary (beta lam_max(L M L) -> 1; x*(z) blows up, a >> y): the P2-1 dual
        # does not close its gap there (seen as a stall); give up early, the SCA takes over
        # (replay of a 300-period 60 dB trajectory: 3 iterations with a > 5 y on the edge flag 116 of the
        # 147 attempts that never close, at iteration ~19 instead of ~28, and 3 of 232 that do)
        blow = blow + 1 if (ap > 5 * abs(y) and getattr(dual, "margin", 0.0) > 0.999) else 0
        if blow >= 3:
            break
        # residuals
        r1 = ev["grad"] - s - tau * ggrad + y * E
        mu_c = (float(z @ s) + tau * sg) / (n + 1)
        H0 = ev["H"] - tau * gv_hess(ev) if tau > _GV_HESS * nu0 * abs(y) else ev["H"]
        Mx = H0 + np.diag(s / z) + (tau / sg) * np.outer(ggrad, ggrad)
        L, info = _dpotrf(Mx, lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rz, rt):
            # rz = target z*s - (z s) terms; rt = target tau*sg - tau sg; the v row linearised,
            # gv + ggrad dz = sg + dsg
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
            zn = z + alpha * dz
            zn[:Nt] += (nu0 - float(E @ zn)) / Nt
            if np.min(zn) > 0:
                dm = dual.domain(zn)      # a rejected trial costs two factorisations only
                n_eval += 1
                if dm is not None:
                    en = dual.complete(dm, hess=False)
                    # x*(z) blowing up (z running into the W-domain edge, where phi -> -inf): shorter step
                    if en is not None and (float(np.max(en["p"])) <= _BLOW * max(abs(y + alpha * dy), ap) or alpha < 1e-3):
                        en = dual.hessian(en)     # only for the accepted trial
                        break
                en = None
            alpha *= 0.5
        if en is None:
            break
        z, s, tau, y, ev = zn, s + alpha * ds, tau + alpha * dtau, y + alpha * dy, en
        sg += alpha * dsg
    if best is None:
        return None
    Wb, vb, ab, fb, zb, taub = best
    return Wb, vb, ab, IPMInfo(z=zb, tau=taub, gap=(fb - phib) / abs(fb), iters=it, evals=n_eval, f=fb)


def _p21_attempt(d: _Data, run: Run, z0, hist, info: SolveInfo, tau0=None):
    """Solve P2-1 through its own dual (``_nc_ipm``); accept the point when its certified relative gap
    is <= _P21_ACCEPT and it does not raise the history.  Returns (W, v, a) or None (SCA fallback; the
    multipliers found are kept for the warm start either way)."""
    res = _nc_ipm(d, run, z0, tol=_P21_TOL, tau0=tau0)
    if res is None:
        info.method = Method.SCA        # the SCA fallback runs
        return None
    W, v, a, inf = res
    info.ipm_iters += inf.iters
    info.z_nc = inf.z
    info.tau_nc = inf.tau
    f = p21_objective(d, W, v, a)
    info.offer(W, v, a, f)          # feasible (or steered onto the SNR): a time-limit answer
    # a dual value above a feasible objective is no bound (the 3x3 echo system near singular at the
    # W-domain edge): it certifies nothing, so the SCA decides
    valid = inf.gap >= -1e-9
    below = not hist or f <= hist[-1] * (1 + 1e-9)
    if not (valid and inf.gap <= _P21_ACCEPT and below):
        info.method = Method.SCA        # the SCA fallback runs
        return None
    hist.append(f)
    info.gap = inf.gap
    info.method = Method.P21_DUAL
    return W, v, a

