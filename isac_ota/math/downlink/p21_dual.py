"""P2-1 itself through its Lagrange dual (row power forms, the TRUE quadratic SNR rows): ``NCDual``
(Nt power multipliers, 3 SNR multipliers), maximised by ``nc_ipm`` (Mehrotra, the v-domain row
carried with a slack); a closed gap certifies a global optimum (``p21_attempt``), else the SCA runs.
Derivation: docs/model.md "The downlink solver: derivations", "P2-1 through its own dual"."""
from __future__ import annotations

import numpy as np

from isac_ota.math.downlink.ipm import Deadline, p21_ipm
from isac_ota.math.downlink.linalg import _herm_upper, _inv3, _potrf, _potri, _potrs_c, sym3_max_eig
from isac_ota.math.downlink.problem import Run, _Data, objective, p21_objective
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


class NCDual:
    """Lagrange dual of P2-1 itself (row power forms).  Multipliers z = (mu (Nt), lam (3)) >= 0 with
    E^T z = nu0 (stationarity in a).  For fixed z the Lagrangian in W,

        N||Hs W - I||^2 + rho sum mu_m ||w_m||^2 - sum_t lam_t |b^H W us_t|^2,

    is a convex quadratic iff beta lam_max(L M L) < 1 (beta = b^H X b, X = (N A + rho diag mu)^-1,
    M = us us^T, L = diag sqrt(lam)); its minimiser is W = X N Hs^H + X b r^T with r = us^T (lam o c)
    and the echo amplitudes c = b^H W us^T from the 3 x 3 system (I - beta M Lam) c = b^H X N Hs^H us^T.
    The v part, ||Hs v||^2 + sum mu |v_m|^2 - (sum lam) |b^H v|^2, is bounded (minimum 0 at v = 0) iff
    Z = A + diag mu - (sum lam) b b^H >= 0: the dual is  max phi_W(z)  s.t. z >= 0, E^T z = nu0, Z >= 0,
    a concave maximisation whose value lower-bounds P2-1 at every dual-feasible z (weak duality)."""

    rep = 1           # one power row per antenna
    point = "W"       # the primal in an evaluation
    margin: float     # the domain margin of the last ``domain`` call (set there)

    def __init__(self, d: _Data, A):
        self.d, self.A = d, A
        self.Nt, self.N = d.Nt, d.N
        self.P = d.Nt
        self.E = np.concatenate([np.ones(d.Nt), -d.q * np.ones(3)])
        self.NA = d.N * A
        self.NHH = d.N * d.Hs.conj().T
        self.di = np.diag_indices(d.Nt)
        self.bc = d.b.conj()
        self.b = np.ascontiguousarray(d.b, complex)
        self.M = d.us @ d.us.T
        self.Mt = tuple(tuple(r) for r in self.M.tolist())     # Python floats for sym3_max_eig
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
        wdom = beta * sym3_max_eig(self.Mt, lam)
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
        # ``phi`` bounds the v part then (no line-search cut-backs at the concave v-domain edge)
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


    def phi(self, ev) -> float:
        """phi(z) = L(x*(z), z): the dual value, a lower bound on the (scaled) P2-1 optimum."""
        d = self.d
        z = ev["z"]
        R = d.Hs @ ev["W"]
        R[np.diag_indices(d.N)] -= 1.0
        return float(d.N * np.vdot(R, R).real) + float(z[:d.Nt] @ ev["p"]) - float(z[d.Nt:] @ ev["l"])

    def steer(self, W, v):
        """(W, v) steered onto the true SNR (``starts._steer_point``)."""
        return _steer_point(self.d, W, v)

    def objective(self, W, v, a) -> float:
        return objective(self.d, W, v, a)


def nc_ipm(d: _Data, run: Run, z0, tol=1e-7, max_iter=80, tau0=None):
    """Maximise the P2-1 dual (``NCDual``) by ``ipm.p21_ipm`` (the stop at ``run.deadline`` sets
    ``run.expired``).  Returns (W, v, a, info) or None."""
    dual = NCDual(d, run.gram(d))
    if dual.Mh is None:
        return None
    res = p21_ipm(dual, d, z0, tau0, tol, max_iter, Deadline(run.deadline, run.opts.clock), _M0, _BLOW, _GV_HESS)
    if res is None:
        return None
    (Wb, vb, ab, fb, zb, taub), phib, it, n_eval, interrupted = res
    if interrupted:
        run.expired = True
    return Wb, vb, ab, IPMInfo(z=zb, tau=taub, gap=(fb - phib) / abs(fb), iters=it, evals=n_eval, f=fb)


def p21_attempt(d: _Data, run: Run, z0, hist, info: SolveInfo, tau0=None):
    """Solve P2-1 through its own dual (``nc_ipm``); accept the point when its certified relative gap
    is <= _P21_ACCEPT and it does not raise the history.  Returns (W, v, a) or None (SCA fallback; the
    multipliers found are kept for the warm start either way)."""
    res = nc_ipm(d, run, z0, tol=_P21_TOL, tau0=tau0)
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

