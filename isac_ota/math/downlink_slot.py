"""P2-1 with the per-slot per-antenna power rows (``power_form='per-slot'``, NOTES 10) through its own
Lagrange dual: 3 Nt power multipliers + 3 SNR multipliers, a primal-dual interior-point method.

Reduction (exact).  The per-slot rows |[W u_t]_m|^2 + |v_m|^2 <= a and the SNR rows see W only through
the 3 slot transmissions X = W us^T (Nt x 3).  With M = us us^T = C C^T (Cholesky, rank 3) and the
orthonormal rows Ub = C^-1 us, every W with W us^T = X is W = X C^-T Ub + Z (I - P) (P = Ub^T Ub), and

    N ||Hs W - I||^2 = N ||Hs X C^-T - Ub^T||^2 + N ||Hs Z (I - P) - (I - P)||^2.

The second term does not touch any constraint: its minimum, at Z = Hs^+ (zero forcing on the part of C^N
no slot carries; W_perp u_t = 0, so it radiates nothing), is c_perp = N ||(I - Hs Hs^+)(I - P)||^2 (0 when
Hs has full row rank).  So P2-1 (scaled, see ``downlink._prepare``) is, in X (Nt x 3 complex), v, a:

    min  f(X, v, a) = N ||Hs X C^-T - Ub^T||^2 + c_perp + ||Hs v||^2 + nu a
    s.t. |X_mt|^2 + |v_m|^2 <= a          (3 Nt rows, multipliers mu_mt)
         |b^H X_t|^2 + |b^H v|^2 >= q a    (3 rows, multipliers lam_t)

Dual.  Stationarity in a gives sum(mu) - q sum(lam) = nu.  In vec(X) (antenna-major, index 3 m + t) the
Lagrangian's X part is x^H Q x - 2 Re(g^H x) with Q = K - B Lam B^H, K = N kron(A, M^-1) + diag(mu),
B = kron(b, I_3), g = N vec(Hs^H us^T M^-1).  Its minimiser (Woodbury, rank 3):
x = K^-1 g + K^-1 B (Lam e), with the echo amplitudes e = b^H X_t from (I - Beta Lam) e = B^H K^-1 g,
Beta = B^H K^-1 B (3 x 3); it exists iff lam_max(Lam^1/2 Beta Lam^1/2) < 1.  The v part is the row
forms' (``downlink._NCDual``) with mu_m replaced by sum_t mu_mt.  The dual function phi is concave; its
gradient is (p, -l) at x*(z) and the Hessian of -phi is 2 Re(k_i^H Q^-1 k_j), k_mt = x_mt e_(m,t),
k_t = -e_t B_t.  Every feasible point's objective minus phi(z) bounds its distance to the global optimum:
the point returned with relative gap <= ``_TOL`` is a CERTIFIED optimum.

Cost per interior-point iteration: one (3 Nt) x (3 Nt) complex Cholesky and inverse (the Hessian needs
Q^-1), an Nt x Nt Cholesky for v and a (3 Nt + 3) real Cholesky.  The loop checks the clock and a
bounded number of iterations (``_MAX_ITER``); without a certificate the best feasible point found is
returned with its measured gap (``method = 'p21-dual-uncertified'``), so the work is bounded either way.

Slot relaxations of the SNR-free problem (``SlotRelax``, ``relax_ipm``, ``free_relaxed``): keeping the
power rows of S < 3 slots only leaves an S Nt-multiplier problem (ordered so the kept slots come first
in the Cholesky factor, they involve only their own columns of Y = X C^-T); the free columns are fixed
up to Hs's null space, which a small phase-I barrier uses to meet the dropped rows.  When it does, the
point is feasible with the relaxation's objective and the relaxation's dual value (a lower bound on the
full problem) certifies it.  Measured: tight for one slot in 37 of 40 closed-loop periods at N = 50,
Nt = 60, for two slots in the other 3 (docs/model.md).
"""
from __future__ import annotations

import functools
import math
import time

import numpy as np
import scipy.linalg as sla

_TOL = 1e-7           # stop: certified relative duality gap
_ACCEPT = 1e-6        # a point with a gap above this is reported 'uncertified'
_MAX_ITER = 60        # interior-point iteration bound (a period's work is bounded without a deadline too)
_M0 = 0.9             # start off the W-domain edge (as downlink._M0)
_BLOW = 1.5           # line search: halve a step whose x*(z) has a power row above _BLOW x the level

# Real time: a loop stops when the NEXT iteration would end past the deadline (not when the deadline has
# passed: one iteration is ~5 ms at Nt = 60, a quarter of a period).  Per 3 Nt, a running estimate of one
# iteration's wall time, carried across solves so the first iteration of a period is predicted too.
_ITER_S: dict = {}
_SAFETY = 1.25


def _note_iter(P, seconds: float) -> None:
    old = _ITER_S.get(P)
    _ITER_S[P] = seconds if old is None else 0.7 * old + 0.3 * seconds


def _fits(deadline, P, n_iter: float = 1.0) -> bool:
    """True when ``n_iter`` more iterations (of the estimated cost for this size) end before ``deadline``."""
    if deadline is None:
        return True
    return time.perf_counter() + _SAFETY * n_iter * _ITER_S.get(P, 0.0) <= deadline


_potrf, _potri, _potrs = sla.lapack.get_lapack_funcs(("potrf", "potri", "potrs"), (np.zeros(1, complex),))
_dpotrf, _dpotrs = sla.lapack.get_lapack_funcs(("potrf", "potrs"), (np.zeros(1),))


class SlotData:
    """The per-slot reduction of one period's scaled problem ``d`` (a ``downlink._Data``)."""

    def __init__(self, d):
        self.d = d
        _N, Nt = d.N, d.Nt
        us = d.us
        M = us @ us.T
        self.ok = False
        ev = np.linalg.eigvalsh(M)
        if not (ev[0] > 1e-10 * max(ev[-1], 1e-300)):
            return                           # slots linearly dependent (e.g. N < 3): not this path
        self.C = np.linalg.cholesky(M)       # M = C C^T, lower
        self.Ub = sla.solve_triangular(self.C, us, lower=True)      # (3, N) orthonormal rows
        Gi = np.linalg.inv(M)
        self.Gi = 0.5 * (Gi + Gi.T)
        Hs = d.Hs
        self.A = Hs.conj().T @ Hs
        # x*(z) is solved in the eigenbasis of A (x = kron(V, I_3) x'): there the N A part is exactly
        # zero on A's null space (Nt - N dimensions per slot), so a slot whose power rows are all
        # inactive (mu -> 0) is factored at its own scale, not at eps ||N A|| (measured: x*(z) off by
        # 1e-4 relative and phi above feasible objectives in the original basis)
        sig, V = np.linalg.eigh(self.A)
        sig = np.where(sig > 1e-12 * max(sig[-1], 1e-300), sig, 0.0)
        self.sig = sig
        self.V, self.Vh = V, V.conj().T
        self.Nsig = d.N * sig
        self.P = 3 * Nt
        self.E = np.concatenate([np.ones(self.P), -d.q * np.ones(3)])
        self.di = np.diag_indices(self.P)
        self.dv = np.diag_indices(Nt)
        self.c_perp = None
        self.ok = True

    # the (3 Nt)-sized data of the full duals, built on first use (a period the slot relaxations
    # certify never needs them)
    @functools.cached_property
    def NKp(self):
        Nt = self.d.Nt
        NKp = np.zeros((Nt, 3, Nt, 3), complex)          # N kron(diag(sig), M^-1): 3 x 3 blocks
        NKp[np.arange(Nt), :, np.arange(Nt), :] = self.Nsig[:, None, None] * self.Gi[None]
        return NKp.reshape(3 * Nt, 3 * Nt)

    @functools.cached_property
    def gp(self):
        d = self.d
        return d.N * (self.Vh @ (d.Hs.conj().T @ (d.us.T @ self.Gi))).reshape(-1)

    @functools.cached_property
    def Bp(self):
        Nt = self.d.Nt
        Bp = np.zeros((Nt, 3, 3), complex)               # kron(V^H b, I_3)
        Bp[:, np.arange(3), np.arange(3)] = (self.Vh @ self.d.b)[:, None]
        return Bp.reshape(3 * Nt, 3)

    @functools.cached_property
    def BpH(self):
        return self.Bp.conj().T

    # -- the primal side ------------------------------------------------------------------------
    def objective(self, X, v, a) -> float:
        """Scaled P2-1 objective of (X, v, a) with the optimal W_perp (c_perp: see the docstring)."""
        d = self.d
        Y = sla.solve_triangular(self.C, X.T, lower=True).T          # X C^-T
        R = d.Hs @ Y - self.Ub.T
        Hv = d.Hs @ v
        return float(d.N * np.vdot(R, R).real + self.perp() + np.vdot(Hv, Hv).real + d.nu * a)

    def perp(self) -> float:
        if self.c_perp is None:
            self.Wperp()
        return self.c_perp

    def Wperp(self):
        """Z (I - P) with Z = Hs^+: the part of W no slot radiates (W_perp u_t = 0)."""
        if getattr(self, "_wp", None) is None:
            d = self.d
            IP = np.eye(d.N) - self.Ub.T @ self.Ub
            pos = self.sig > 0
            if np.count_nonzero(pos) and self.sig[pos].min() > 1e-10 * self.sig.max():
                # Hs^+ from A's eigendecomposition (already at hand; an SVD costs ~0.8 ms at N = 50):
                # measured within 1.1e-9 of pinv at cond(A) <= 1.7e7 (N = 256); W_perp radiates
                # nothing either way and the objective sees the error squared
                Hp = (self.V[:, pos] / self.sig[pos]) @ (self.Vh[pos] @ d.Hs.conj().T)
            else:
                Hp = np.linalg.pinv(d.Hs)
            self._wp = Hp @ IP
            R = d.Hs @ self._wp - IP
            self.c_perp = float(d.N * np.vdot(R, R).real)
        return self._wp

    def W_of(self, X):
        """The scaled W (Nt x N) of the slot transmissions X: W us^T = X."""
        Y = sla.solve_triangular(self.C, X.T, lower=True).T
        return Y @ self.Ub + self.Wperp()

    def power(self, X, v):
        return np.abs(X) ** 2 + (np.abs(v) ** 2)[:, None]

    def snr_terms(self, X, v):
        c = self.d.b.conj() @ X
        return np.abs(c) ** 2 + abs(np.vdot(self.d.b, v)) ** 2

    def best_scale(self, X, v, a):
        """All rows are invariant under (X, v, a) -> (c X, c v, c^2 a): the c minimising f."""
        d = self.d
        Y = sla.solve_triangular(self.C, X.T, lower=True).T
        HY, Hv = d.Hs @ Y, d.Hs @ v
        den = d.N * np.vdot(HY, HY).real + np.vdot(Hv, Hv).real + d.nu * a
        cs = d.N * float(np.sum(self.Ub.T * HY).real) / den if den > 0 else 1.0
        if cs > 0:
            return cs * X, cs * v, cs * cs * a
        return X, v, a

    def steer(self, X, v):
        """A feasible point near (X, v): X_t + beta b e_t with e_t the phase of b^H X_t, so every echo
        amplitude grows to |c_t| + beta; the smallest feasible beta is 0 or a root of one (m, t) row's
        quadratic; then best-scaled.  (X, v, a) or (None, None, None)."""
        d = self.d
        c = d.b.conj() @ X
        ac = np.abs(c)
        e = np.where(ac > 0, c / np.maximum(ac, 1e-300), 1.0)
        v = np.asarray(v, complex)
        dv2 = abs(np.vdot(d.b, v)) ** 2
        p0 = self.power(X, v)                                       # (Nt, 3)
        p1 = 2 * np.real(np.conj(X) * (d.b[:, None] * e[None, :]))
        p2 = np.repeat((np.abs(d.b) ** 2)[:, None], 3, axis=1)
        qq = d.q * (1 + 1e-9)
        cm = float(np.min(ac))
        A2 = 1.0 - qq * p2
        B1 = 2.0 * cm - qq * p1
        C0 = cm * cm + dv2 - qq * p0
        disc = B1 * B1 - 4.0 * A2 * C0
        okd = disc >= 0
        sq = np.sqrt(np.where(okd, disc, 0.0))
        qr = -0.5 * (B1 + np.where(B1 >= 0, sq, -sq))
        with np.errstate(divide="ignore", invalid="ignore"):
            roots = np.concatenate([np.where(okd, qr / A2, np.nan).ravel(), np.where(okd, C0 / qr, np.nan).ravel()])
        roots = roots[np.isfinite(roots) & (roots > 0)]
        cands = np.concatenate([[0.0], np.sort(roots) * (1 + 1e-12)])
        bb = cands[:, None, None]
        snr = np.min((ac[None, :] + cands[:, None]) ** 2, axis=1) + dv2
        pmax = np.max((p0[None] + bb * (p1[None] + bb * p2[None])).reshape(cands.size, -1), axis=1)
        okv = snr >= d.q * pmax * (1 + 1e-9)
        if not okv.any():
            return None, None, None
        beta = float(cands[int(np.argmax(okv))])
        Xs = X + beta * d.b[:, None] * e[None, :]
        a = float(np.max(self.power(Xs, v)))
        return self.best_scale(Xs, v, a)

    def ridge(self, c: float):
        """x*(mu) of the SNR-free dual at uniform multipliers mu = c (a regularised zero forcing of the slot
        transmissions): in A's eigenbasis K' is block diagonal, N sig_i M^-1 + c I per eigenvalue, so it
        costs Nt 3 x 3 solves instead of a (3 Nt) factorisation.  Returns X (Nt x 3)."""
        Nt = self.d.Nt
        blocks = self.Nsig[:, None, None] * self.Gi[None] + c * np.eye(3)[None]
        xp = np.linalg.solve(blocks.astype(complex), self.gp.reshape(Nt, 3, 1))[..., 0]
        return self.V @ xp

    def feasible(self, X, v, a) -> bool:
        return bool(np.min(self.snr_terms(X, v)) >= self.d.q * a * (1 + 1e-9)
                    and np.max(self.power(X, v)) <= a * (1 + 1e-12))

    # -- the dual side --------------------------------------------------------------------------
    def domain(self, z):
        """None outside the dual domain, else the factors the rest of the evaluation needs."""
        d, P = self.d, self.P
        mu, lam = z[:P], z[P:]
        if np.min(mu) <= 0 or np.min(lam) < 0:
            return None
        Nt = d.Nt
        K = self.NKp.copy()
        K4 = K.reshape(Nt, 3, Nt, 3)
        m3 = mu.reshape(Nt, 3)
        for t in range(3):
            K4[:, t, :, t] += (self.Vh * m3[:, t][None, :]) @ self.V
        cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        KB = _potrs(cK, self.Bp, lower=False)[0]
        Beta = self.BpH @ KB
        Beta = 0.5 * (Beta + Beta.conj().T)
        sl = np.sqrt(lam)
        wdom = float(np.linalg.eigvalsh(sl[:, None] * Beta * sl[None, :])[-1])
        self.margin = wdom
        if wdom >= 1 - 1e-12:
            return None
        Kv = self.A.copy()
        Kv[self.dv] += mu.reshape(d.Nt, 3).sum(axis=1)
        cv, info = _potrf(Kv, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        y = _potrs(cv, d.b, lower=False)[0]
        fv = float(np.real(np.vdot(d.b, y)))
        L = float(lam.sum())
        self.margin = max(wdom, L * fv)
        if not fv > 0:
            return None
        return dict(cK=cK, KB=KB, Beta=Beta, cv=cv, y=y, fv=fv, z=z)

    def complete(self, dm, hess=True):
        P = self.P
        z = dm["z"]
        lam = z[P:]
        Kg = _potrs(dm["cK"], self.gp, lower=False)[0]
        e0 = self.BpH @ Kg
        S = np.eye(3) - dm["Beta"] * lam[None, :]
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return None
        e = Si @ e0
        X = self.V @ (Kg + dm["KB"] @ (lam * e)).reshape(self.d.Nt, 3)
        x = X.reshape(-1)
        p = x.real ** 2 + x.imag ** 2
        l = e.real ** 2 + e.imag ** 2
        out = dict(X=X, x=x, c=e, p=p, l=l, Si=Si, **dm)
        return self.hessian(out) if hess else out

    def hessian(self, out):
        P = self.P
        lam = out["z"][P:]
        x, e, Beta = out["x"], out["c"], out["Beta"]
        # K^-1 in the original basis from the accurate factor of K' (x = kron(V, I_3) x'): an inverse
        # of K itself is off in A's null space by eps ||N A|| / mu^2, which derails the Newton steps
        # once inactive rows' mu -> 0
        Nt = self.d.Nt
        Ki = _orig_inverse(self, out["cK"])
        KB = (self.V @ out["KB"].reshape(Nt, 9)).reshape(P, 3)
        T = lam[:, None] * out["Si"]
        T = 0.5 * (T + T.conj().T)
        Qx = Ki + KB @ T @ KB.conj().T
        xc = x.conj()
        n = P + 3
        H = np.empty((n, n))
        H[:P, :P] = 2 * np.real(xc[:, None] * Qx * x[None, :])
        QB = KB @ (np.eye(3) + T @ Beta)
        Hml = 2 * np.real(-xc[:, None] * QB * e[None, :])
        H[:P, P:] = Hml
        H[P:, :P] = Hml.T
        H[P:, P:] = 2 * np.real(e.conj()[:, None] * (Beta + Beta @ T @ Beta) * e[None, :])
        out["grad"] = np.concatenate([-out["p"], out["l"]])
        out["H"] = H
        return out

    def phi(self, ev) -> float:
        """The dual value L(x*(z), v = 0, z): a lower bound on the scaled P2-1 optimum."""
        z, P = ev["z"], self.P
        return self.objective(ev["X"], np.zeros(self.d.Nt, complex), 0.0) + float(z[:P] @ ev["p"]) - float(z[P:] @ ev["l"])


_UPPER: dict = {}


def _herm_upper(X):
    n = X.shape[0]
    m = _UPPER.get(n)
    if m is None:
        m = _UPPER[n] = np.triu(np.ones((n, n), bool))
    return np.where(m, X, X.conj().T)


def _orig_inverse(sd: SlotData, cK):
    """K^-1 in the original basis from the Cholesky factor of K' (x = kron(V, I_3) x'):
    kron(V, I_3) K'^-1 kron(V, I_3)^H as two (Nt x Nt) x (Nt x 9 Nt) products."""
    Nt, P = sd.d.Nt, sd.P
    Kpi = _herm_upper(_potri(cK, lower=False, overwrite_c=False)[0])
    Y1 = (sd.V @ Kpi.reshape(Nt, 9 * Nt)).reshape(P, Nt, 3)         # [(m,t), j, s]
    Y2 = Y1.transpose(0, 2, 1).reshape(3 * P, Nt) @ sd.Vh           # [(m,t), s, n]
    return Y2.reshape(P, 3, Nt).transpose(0, 2, 1).reshape(P, P)


def _max_step(*pairs) -> float:
    x = np.concatenate([p[0] for p in pairs])
    dx = np.concatenate([p[1] for p in pairs])
    neg = dx < 0
    if not neg.any():
        return np.inf
    return float(np.min(x[neg] / -dx[neg]))


def slot_ipm(sd: SlotData, z0=None, tau0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER):
    """Maximise the per-slot P2-1 dual (the structure of ``downlink._nc_ipm``: Mehrotra predictor-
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
    if not _fits(deadline, P):
        return None
    t_it = time.perf_counter()
    ev = sd.domain(z)
    k = 0
    while (ev is None or sd.margin > _M0) and k < 30:
        if not _fits(deadline, P, 0.5):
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
        _note_iter(P, time.perf_counter() - t_it)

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
        t_it = time.perf_counter()
        if not _fits(deadline, P):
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
            ev["phi"] = sd.phi(ev) + (min(gval, 0.0) * Nt * best[3] / nu0 if gval < 0 else 0.0)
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
        al = min(1.0, _max_step((z, dz), (s, ds), (ts, dts)))
        mu_aff = (float((z + al * dz) @ (s + al * ds)) + (tau + al * dtau) * (sg + al * dsg)) / (n + 1)
        sigma = min(1.0, (mu_aff / mu_c) ** 3) if mu_c > 0 else 0.0
        dz, ds, dtau, dy, dsg = solve(sigma * mu_c - z * s - dz * ds, sigma * mu_c - tau * sg - dtau * dsg)
        ts, dts = np.array([tau, sg]), np.array([dtau, dsg])
        alpha = min(1.0, 0.99 * _max_step((z, dz), (s, ds), (ts, dts)))
        en = None
        for _ in range(30):
            if not _fits(deadline, P, 0.5):      # a trial point costs about half an iteration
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
        _note_iter(P, time.perf_counter() - t_it)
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
    return Xb, vb, ab, dict(z=zb, tau=taub, gap=gap, iters=it, f=fb, interrupted=interrupted)


def free_ipm(sd: SlotData, z0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER):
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
    if not _fits(deadline, P):
        return None

    def evaluate(z):
        dm = sd.domain(np.concatenate([z, lam0]))
        return None if dm is None else sd.complete(dm)

    t_it = time.perf_counter()
    ev = evaluate(z)
    if ev is None:
        return None
    _note_iter(P, time.perf_counter() - t_it)
    E = np.ones(P)
    a = float(np.max(ev["p"]))
    y = a
    s = np.maximum(y - ev["p"], 1e-3 * a)
    best = None
    it = 0
    interrupted = False
    for it in range(1, max_iter + 1):
        ap = float(np.max(ev["p"]))
        gap = nu0 * ap - float(z @ ev["p"])
        if best is None or gap < best[3]:
            best = (ev["X"], ap, z.copy(), gap)
        if gap <= tol * nu0 * ap:          # nu a <= f: a conservative scale
            break
        if not _fits(deadline, P):
            interrupted = True
            break
        t_it = time.perf_counter()
        H = ev["H"][:P, :P]
        g = -ev["p"]
        rd = g - s + y * E
        mu_c = float(z @ s) / P
        L, info = _dpotrf(H + np.diag(s / z), lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rc):
            Mi = _dpotrs(L, -rd - rc / z, lower=True)[0]
            dy = float(E @ Mi) / EMiE
            dz = Mi - dy * Mi_E
            return dz, (-rc - s * dz) / z, dy

        dz, ds, dy = solve(z * s)
        al = _max_step((z, dz), (s, ds))
        al = min(al, 1.0)
        mu_aff = float((z + al * dz) @ (s + al * ds)) / P
        sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
        dz, ds, dy = solve(z * s + dz * ds - sigma * mu_c)
        alpha = min(1.0, 0.99 * _max_step((z, dz), (s, ds)))
        zn = z + alpha * dz
        zn *= nu0 / zn.sum()
        en = evaluate(zn)
        if en is None:
            break
        z, s, y, ev = zn, s + alpha * ds, y + alpha * dy, en
        _note_iter(P, time.perf_counter() - t_it)
    X, a, zb, gap = best
    f = sd.objective(X, np.zeros(d.Nt, complex), a)
    return X, a, dict(z=zb, gap=gap / max(abs(f), 1e-300), iters=it, f=f, interrupted=interrupted)


def cvxpy_p22(sd: SlotData, X0, v0, snr_rows: bool = True):
    """P2-2 (corrected minoriser at (X0, v0)) in the reduced variables (X, v, a) with cvxpy/CLARABEL:
    the per-slot reference and the fallback of an uncertified period (exact reduction, see the module
    docstring; ``downlink._cvxpy_p22`` states the same problem in W).  (X, v, a) or None."""
    import cvxpy as cp

    d = sd.d
    Nt = d.Nt
    X = cp.Variable((Nt, 3), complex=True)
    v = cp.Variable(Nt, complex=True)
    a = cp.Variable(nonneg=True)
    Cit = np.linalg.inv(sd.C).T                          # C^-T
    obj = (d.N * cp.sum_squares(d.Hs @ X @ Cit - sd.Ub.T) + cp.sum_squares(d.Hs @ v) + d.nu * a)
    cons = [cp.square(cp.abs(X[:, t])) + cp.square(cp.abs(v)) <= a for t in range(3)]
    if snr_rows:
        bH = d.b.conj()
        c0 = bH @ X0
        dv = np.vdot(d.b, v0)
        for t in range(3):
            lin = 2 * cp.real(np.conj(c0[t]) * (bH @ X[:, t]) + np.conj(dv) * (bH @ v)) - abs(c0[t]) ** 2 - abs(dv) ** 2
            cons.append(lin >= d.q * a)
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver="CLARABEL")
    except cp.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or X.value is None:
        return None
    Xv, vv = X.value, v.value
    return Xv, vv, max(float(a.value), float(np.max(sd.power(Xv, vv))))


def cvxpy_sca(sd: SlotData, X, v, a, tol: float, max_iter: int):
    """Algorithm 2 in the reduced variables from the feasible (X, v, a): (X, v, a, history, iterations,
    status).  Each iterate is feasible (the minoriser is tight at the previous one); a P2-2 point whose
    solver tolerance leaves an SNR row short or raises the objective ends the loop."""
    d = sd.d
    hist = [sd.objective(X, v, a)]
    status, it = "max_iter", 0
    for it in range(1, max_iter + 1):
        res = cvxpy_p22(sd, X, v)
        if res is None:
            status, it = ("solver-failed" if it > 1 else "infeasible-fallback"), it - 1
            break
        Xn, vn, an = res
        on = sd.objective(Xn, vn, an)
        if np.min(sd.snr_terms(Xn, vn)) < d.q * an * (1 - 1e-7) or on > hist[-1] * (1 + 1e-9):
            status, it = "optimal", it - 1
            break
        X, v, a = Xn, vn, an
        hist.append(on)
        if abs(hist[-2] - on) <= tol * max(abs(on), 1e-300):
            status = "optimal"
            break
    return X, v, a, hist, it, status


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
    KBp = _potrs(cK, sd.Bp, lower=False)[0]
    xp = _potrs(cK, sd.gp, lower=False)[0] + KBp @ (lam * c0)
    X = sd.V @ xp.reshape(Nt, 3)
    x = X.reshape(-1)
    yv = _potrs(cv, d.b, lower=False)[0]
    v = yv * (dv0 * lam.sum())
    av2 = np.abs(v) ** 2
    p = x.real ** 2 + x.imag ** 2 + np.repeat(av2, 3)
    c = d.b.conj() @ X
    bv = complex(np.vdot(d.b, v))
    l = 2 * np.real(np.conj(c0) * c + np.conj(dv0) * bv) - e0
    out = dict(X=X, x=x, v=v, p=p, l=l, c=c)
    if hess:
        Ki = _orig_inverse(sd, cK)
        KB = (sd.V @ KBp.reshape(Nt, 9)).reshape(P, 3)
        Kvi = _herm_upper(_potri(cv, lower=False, overwrite_c=False)[0])
        Beta = sd.BpH @ KBp
        fv = float(np.real(np.vdot(d.b, yv)))
        n = P + 3
        H = np.empty((n, n))
        xc = x.conj()
        H[:P, :P] = 2 * np.real(xc[:, None] * Ki * x[None, :])
        Hv = 2 * np.real(v.conj()[:, None] * Kvi * v[None, :])
        H[:P, :P] += np.repeat(np.repeat(Hv, 3, axis=0), 3, axis=1)
        Hml = -2 * np.real(xc[:, None] * KB * c0[None, :]) - np.repeat(2 * np.real(v.conj() * yv * dv0), 3)[:, None]
        H[:P, P:] = Hml
        H[P:, :P] = Hml.T
        H[P:, P:] = 2 * np.real(c0.conj()[:, None] * Beta * c0[None, :]) + 2 * abs(dv0) ** 2 * fv
        out["H"] = H
    return out


def p22_ipm(sd: SlotData, X0, v0, a0, z0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER):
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
    if not _fits(deadline, P):
        return None
    t_it = time.perf_counter()
    ev = _p22_eval(sd, z, lin)
    if ev is None:
        return None
    _note_iter(P, time.perf_counter() - t_it)
    y = float(np.max(ev["p"]))
    g = np.concatenate([-ev["p"], ev["l"]])
    s = np.maximum(y * E - g, 1e-3 * max(abs(y), 1e-300))
    best = None
    it = 0
    interrupted = False
    for it in range(1, max_iter + 1):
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
            gap = fp - phi
        else:
            gap = nu0 * ap - float(z[:P] @ ev["p"]) + float(z[P:] @ lv)
            fp = None
        if best is None or gap < best[5]:
            best = (Xp, vp, ap, fp, z.copy(), gap)
        fscale = nu0 * ap if fp is None else fp
        if gap <= tol * fscale:
            break
        if not _fits(deadline, P):
            interrupted = True
            break
        t_it = time.perf_counter()
        H = ev["H"]
        g = np.concatenate([-ev["p"], lv])
        rd = g - s + y * E
        mu_c = float(z @ s) / n
        L, info = _dpotrf(H + np.diag(s / z), lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rc):
            Mi = _dpotrs(L, -rd - rc / z, lower=True)[0]
            dy = float(E @ Mi) / EMiE
            dz = Mi - dy * Mi_E
            return dz, (-rc - s * dz) / z, dy

        dz, ds, dy = solve(z * s)
        al = min(1.0, _max_step((z, dz), (s, ds)))
        mu_aff = float((z + al * dz) @ (s + al * ds)) / n
        sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
        dz, ds, dy = solve(z * s + dz * ds - sigma * mu_c)
        alpha = min(1.0, 0.99 * _max_step((z, dz), (s, ds)))
        zn = z + alpha * dz
        corr = (nu0 - float(E @ zn)) / P
        if np.min(zn[:P]) + corr > 0:
            zn[:P] += corr
        en = _p22_eval(sd, zn, lin)
        if en is None:
            break
        sn = s + alpha * ds
        # stay near the central path: no pair z_i s_i below 1e-3 of the mean (else z_i and s_i collapse
        # together, seen at 1e-50, and the method stalls); the dual residual absorbs the lift
        sn = np.maximum(sn, 1e-3 * float(zn @ sn) / n / zn)
        z, s, y, ev = zn, sn, y + alpha * dy, en
        _note_iter(P, time.perf_counter() - t_it)
    Xp, vp, ap, fp, zb, gap = best
    if fp is None:
        fp = sd.objective(Xp, vp, ap)
    return Xp, vp, ap, dict(z=zb, gap=gap / max(abs(fp), 1e-300), iters=it, interrupted=interrupted)


def fast_sca(sd: SlotData, X, v, a, tol: float, max_iter: int, deadline=None, z0=None):
    """Algorithm 2 with every P2-2 solved by ``p22_ipm`` (inexact early, 1e-7 at the end, the row
    forms' rule), warm-started by the previous multipliers; each iterate feasible, the history
    non-increasing.  (X, v, a, history, iterations, status, z, ipm iterations)."""
    d = sd.d
    hist = [sd.objective(X, v, a)]
    status, it, n_ipm = "max_iter", 0, 0
    ipm_tol = 1e-4
    z = z0
    for it in range(1, max_iter + 1):
        if not _fits(deadline, sd.P, 2.0):
            status, it = "time-limit", it - 1
            break
        res = p22_ipm(sd, X, v, a, z0=z, deadline=deadline, tol=ipm_tol)
        if res is None:
            status, it = ("solver-failed" if it > 1 else "infeasible-fallback"), it - 1
            break
        Xn, vn, an, inf = res
        n_ipm += inf["iters"]
        z = inf["z"]
        an = max(an, float(np.max(sd.power(Xn, vn))))
        on = sd.objective(Xn, vn, an)
        if np.min(sd.snr_terms(Xn, vn)) < d.q * an * (1 - 1e-12) or on > hist[-1] * (1 + 1e-12):
            status, it = ("time-limit" if inf["interrupted"] else "optimal"), it - 1
            break
        X, v, a = Xn, vn, an
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if ipm_tol > 1e-7:
                ipm_tol = 1e-7
                continue
            status = "optimal"
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    return X, v, a, hist, it, status, z, n_ipm


# -- the slot relaxations of the SNR-free problem ---------------------------------------------------
class SlotRelax:
    """The SNR-free problem with the power rows of S < 3 slots only (a relaxation: its dual value
    lower-bounds the full problem).  Order the slots ``perm`` (the S kept first), M = C C^T (Cholesky
    in that order), Y = X C^-T: the objective N ||Hs Y - Ub^T||^2 is separable in the columns of Y,
    and the kept slots X_S = Y_S C_S^T (C_S the leading S x S block) involve Y_0..Y_{S-1} only.  So the
    relaxation is the problem of ``SlotData`` on S slots (S Nt multipliers, K = N kron(A, M_S^-1) +
    diag(mu), solved in A's eigenbasis) while the other columns Y_j sit at any minimiser of their
    terms: Hs^+ Ub_j plus an arbitrary part in Hs's null space.  ``complete`` uses that freedom to
    meet the other slots' rows; when it does at the relaxation's a, the point is feasible for the full
    problem with the relaxation's objective, so the relaxation's gap certifies it."""

    def __init__(self, sd: SlotData, perm, S: int):
        d = sd.d
        self.sd, self.perm, self.S = sd, [int(t) for t in perm], S
        usp = d.us[self.perm]
        self.Cp = np.linalg.cholesky(usp @ usp.T)
        Ubp = sla.solve_triangular(self.Cp, usp, lower=True)
        Msi = np.linalg.inv(usp[:S] @ usp[:S].T)
        Msi = 0.5 * (Msi + Msi.T)
        self.Msi = Msi
        self.G = d.N * (d.Hs.conj().T @ (usp[:S].T @ Msi))           # linear term (Nt x S)
        pos = sd.sig > 0
        # the free columns' minimisers: Hs^+ ub_j (min norm) + Vn c_j, Vn = Hs's null space
        HsU = sd.Vh[pos] @ (d.Hs.conj().T @ Ubp[S:].T)
        self.Yzf = sd.V[:, pos] @ (HsU / sd.sig[pos][:, None])        # (Nt, 3 - S)
        self.Vn = sd.V[:, ~pos]
        self.n = S * d.Nt
        # K = N kron(A, M_S^-1) + diag(mu) in the original basis: unlike the full problem, a kept slot has
        # active rows (the relaxation is only used when tight), so K stays well conditioned (measured:
        # x*(mu) within 1e-8 of the eigenbasis solve at N = 50, same outcomes and gaps on the replayed
        # periods; the gap certificate is second order in that error) and the eigenbasis maps (several
        # (S Nt) x Nt^2 products a step) are skipped
        self.orig = _RELAX_ORIG_BASIS
        if self.orig:
            self.Kq = d.N * np.kron(sd.A, Msi).astype(complex)
            self.dn = np.diag_indices(self.n)

    def evaluate(self, mu):
        """x*(mu) of the relaxation's Lagrangian: X_S (Nt x S), p = |X_S|^2 (antenna-major) and the
        Hessian of -phi (as ``SlotData.hessian`` with lam = 0)."""
        sd, S = self.sd, self.S
        Nt = sd.d.Nt
        if np.min(mu) <= 0:
            return None
        if self.orig:
            K = self.Kq.copy()
            K[self.dn] += mu
            cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
            if info != 0:
                return None
            x = _potrs(cK, self.G.reshape(-1), lower=False)[0]
            Ki = _herm_upper(_potri(cK, lower=False, overwrite_c=False)[0])
            return dict(x=x, XS=x.reshape(Nt, S), p=x.real ** 2 + x.imag ** 2,
                        H=2 * np.real(x.conj()[:, None] * Ki * x[None, :]))
        if getattr(self, "NKp", None) is None:      # the eigenbasis data, on first use
            self.NKp = (sd.d.N * np.kron(np.diag(sd.sig), self.Msi)).astype(complex)
            self.gp = (sd.Vh @ self.G).reshape(-1)
        K = self.NKp.copy()
        K4 = K.reshape(Nt, S, Nt, S)
        m = mu.reshape(Nt, S)
        for t in range(S):
            K4[:, t, :, t] += (sd.Vh * m[:, t][None, :]) @ sd.V
        cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        XS = sd.V @ _potrs(cK, self.gp, lower=False)[0].reshape(Nt, S)
        x = XS.reshape(-1)
        p = x.real ** 2 + x.imag ** 2
        Kpi = _herm_upper(_potri(cK, lower=False, overwrite_c=False)[0])
        if S == 1:
            Ki = sd.V @ Kpi @ sd.Vh
        else:                                # kron(V, I_S) K'^-1 kron(V, I_S)^H
            Y1 = (sd.V @ Kpi.reshape(Nt, S * S * Nt)).reshape(self.n, Nt, S)
            Y2 = Y1.transpose(0, 2, 1).reshape(S * self.n, Nt) @ sd.Vh
            Ki = Y2.reshape(self.n, S, Nt).transpose(0, 2, 1).reshape(self.n, self.n)
        H = 2 * np.real(x.conj()[:, None] * Ki * x[None, :])
        return dict(x=x, XS=XS, p=p, H=H)

    def slots(self, XS, th):
        """The full X (Nt x 3, original slot order) from the kept slots XS and the null-space parts
        th (k per free column)."""
        Cp, S, k = self.Cp, self.S, self.Vn.shape[1]
        Nt = XS.shape[0]
        YS = sla.solve_triangular(Cp[:S, :S], XS.T, lower=True).T      # XS C_S^-T
        Y = np.concatenate([YS, self.Yzf + self.Vn @ th.reshape(3 - S, k).T], axis=1)
        Xp = Y @ Cp.T
        X = np.empty((Nt, 3), complex)
        X[:, self.perm] = Xp
        return X

    def complete(self, XS, a, q=None, max_newton=25):
        """Null-space parts of the free columns (the objective does not see them) such that the free
        slots' power rows hold at a and, with ``q``, every slot's SNR row |b^H X_s|^2 >= q a (the kept
        slots' are fixed by XS; the free ones through the convex restriction Re(conj(e_s) b^H X_s) >=
        sqrt(q a), e_s the phase at th = 0).  Phase I by a barrier method on  min tau  s.t.
        g_i(th) <= tau  (rows normalised: |e_m|^2 / a - 1 and 1 - Re(.)/sqrt(q a)), stopping as soon as
        every row holds (or min tau > 0 is certain).  At most ``max_newton`` Newton steps: measured, every
        successful completion of the replayed periods (352, N = 10 / 50 / 256) took <= 5, failing ones
        ran to the old bound of 80 (up to ~20 ms).  Returns (X, ok, smax): the full X, whether all the
        rows asked for hold, and the largest power row of the free slots."""
        d = self.sd.d
        Cp, Vn, S = self.Cp, self.Vn, self.S
        Nt, k = XS.shape[0], Vn.shape[1]
        F = 3 - S                                                      # free slots
        n = F * k
        X0 = self.slots(XS, np.zeros(n, complex))
        r = X0[:, self.perm[S:]].T.reshape(-1)                         # free slots' rows, slot-major
        # d X_p[:, s] / d th_j = Cp[s, j] Vn (s, j >= S): B, (F Nt) x (F k), block lower triangular
        B = np.kron(Cp[S:, S:], Vn) if k else np.zeros((F * Nt, 0), complex)
        snr_rows = q is not None
        bH = d.b.conj()
        if snr_rows:
            if np.min(np.abs(bH @ XS) ** 2) < q * a * (1 + 1e-8):
                return X0, False, float(np.max(np.abs(r) ** 2))
            rb = (r.reshape(F, Nt) @ bH)                               # b^H X_s at th = 0, free s
            ph = np.where(np.abs(rb) > 0, rb / np.maximum(np.abs(rb), 1e-300), 1.0)
            sq = math.sqrt(q * a) * (1 + 1e-8)
            Lc = (ph.conj()[:, None] * np.einsum("m,smn->sn", bH, B.reshape(F, Nt, n))) / sq
            l0 = np.real(ph.conj() * rb) / sq
        th = np.zeros(n, complex)

        def rows(th):
            e = r + B @ th
            gp = (e.real ** 2 + e.imag ** 2) / a - 1.0
            if not snr_rows:
                return e, gp
            return e, np.concatenate([gp, 1.0 - (l0 + np.real(Lc @ th))])

        e, g = rows(th)
        best = (float(np.max(g)), th.copy())
        if best[0] > 0 and k:
            tau = best[0] + 0.1 * max(1.0, abs(best[0]))
            R = g.size
            tb = R / 0.05                                # barrier weight: tau - tau* ~ R / tb
            Bc = B.conj()
            P = F * Nt
            for _ in range(max_newton):
                f = tau - g
                w = 1.0 / f
                ge = Bc * e[:, None]
                gr = (2.0 / a) * np.concatenate([ge.real, ge.imag], axis=1)      # power rows' gradients
                if snr_rows:
                    gr = np.concatenate([gr, -np.concatenate([Lc.real, -Lc.imag], axis=1)])
                Sm = (Bc.T * ((2.0 / a) * w[:P])[None, :]) @ B
                Hm = np.empty((2 * n + 1, 2 * n + 1))
                Hm[:2 * n, :2 * n] = np.block([[Sm.real, -Sm.imag], [Sm.imag, Sm.real]]) + (gr.T * w ** 2) @ gr
                ht = -(gr.T @ (w ** 2))
                Hm[:2 * n, 2 * n] = ht
                Hm[2 * n, :2 * n] = ht
                Hm[2 * n, 2 * n] = float(np.sum(w ** 2))
                gv = np.concatenate([gr.T @ w, [tb - float(np.sum(w))]])
                try:
                    step = -np.linalg.solve(Hm, gv)
                except np.linalg.LinAlgError:
                    break
                dth = step[:n] + 1j * step[n:2 * n]
                dtau = float(step[2 * n])
                dec = float(-gv @ step)
                F0 = tb * tau - float(np.sum(np.log(f)))
                al = 1.0
                for _ls in range(40):
                    thn, taun = th + al * dth, tau + al * dtau
                    en, gn = rows(thn)
                    fn = taun - gn
                    if np.min(fn) > 0 and tb * taun - float(np.sum(np.log(fn))) <= F0 - 0.25 * al * dec:
                        break
                    al *= 0.5
                else:
                    break
                th, tau, e, g = thn, taun, en, gn
                gm = float(np.max(g))
                if gm < best[0]:
                    best = (gm, th.copy())
                if gm <= 0:
                    break
                if dec < 0.1:                                # centred: tighten the barrier
                    if R / tb < 1e-10 or tau - R / tb > 1e-3:
                        break                                # (min tau >= tau - R / tb > 0: infeasible)
                    tb *= 8.0
        X = self.slots(XS, best[1])
        smax = float(np.max(np.abs(X[:, self.perm[S:]]) ** 2))
        ok = smax <= a
        if snr_rows:
            ok = ok and bool(np.min(np.abs(bH @ X) ** 2) >= q * a * (1 + 1e-9))
        return X, ok, smax


def relax_ipm(rl: SlotRelax, nu0: float, tol=_TOL, max_iter=_MAX_ITER, deadline=None):
    """Maximise a slot relaxation's dual (S Nt multipliers, sum(mu) = nu): the Mehrotra loop of
    ``free_ipm``.  (XS, a, mu, nu a - mu.p, iterations) of the best point, or None."""
    n = rl.n
    key = ("relax", n)                   # its own cost estimate: S Nt x S Nt systems
    z = np.full(n, nu0 / n)
    if not _fits(deadline, key):
        return None
    t_it = time.perf_counter()
    ev = rl.evaluate(z)
    if ev is None:
        return None
    _note_iter(key, time.perf_counter() - t_it)
    E = np.ones(n)
    a = float(np.max(ev["p"]))
    y = a
    s = np.maximum(y - ev["p"], 1e-3 * a)
    best = None
    it = 0
    for it in range(1, max_iter + 1):
        ap = float(np.max(ev["p"]))
        gap = nu0 * ap - float(z @ ev["p"])
        if best is None or gap < best[3]:
            best = (ev["XS"], ap, z.copy(), gap)
        if gap <= tol * nu0 * ap:
            break
        if not _fits(deadline, key):
            break
        t_it = time.perf_counter()
        H = ev["H"]
        g = -ev["p"]
        rd = g - s + y * E
        mu_c = float(z @ s) / n
        L, info = _dpotrf(H + np.diag(s / z), lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rc):
            Mi = _dpotrs(L, -rd - rc / z, lower=True)[0]
            dy = float(E @ Mi) / EMiE
            dz = Mi - dy * Mi_E
            return dz, (-rc - s * dz) / z, dy

        dz, ds, dy = solve(z * s)
        al = min(_max_step((z, dz), (s, ds)), 1.0)
        mu_aff = float((z + al * dz) @ (s + al * ds)) / n
        sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
        dz, ds, dy = solve(z * s + dz * ds - sigma * mu_c)
        alpha = min(1.0, 0.99 * _max_step((z, dz), (s, ds)))
        zn = z + alpha * dz
        zn *= nu0 / zn.sum()
        en = rl.evaluate(zn)
        if en is None:
            break
        z, s, y, ev = zn, s + alpha * ds, y + alpha * dy, en
        _note_iter(key, time.perf_counter() - t_it)
    XS, a, zb, gap = best
    return XS, a, zb, gap, it


_RELAX_ORIG_BASIS = True      # relaxations in the original basis (measured: same outcomes and gaps, 1.3-2.6x faster)
# the relaxations tried, in order: (kept slots by decreasing ||us_t||, as indices into that order)
_RELAX_ORDER = ((0,), (1,), (0, 1))


def free_relaxed(sd: SlotData, deadline=None, tol=_TOL, order=_RELAX_ORDER):
    """The SNR-free problem through its slot relaxations (``SlotRelax``): one slot's rows (the two
    slots of largest ||us_t||, in turn), then those two slots' rows.  Measured on closed-loop periods
    (N = 50, Nt = 60, 20 dB): the full problem's optimal power multipliers sit on one slot's rows in
    ~90 % of periods (the multiplier matrix has a single non-zero column), on two in the rest, so a
    relaxation is tight and the other slots' rows are met in Hs's null space at no cost.

    Returns None (no relaxation applies: Hs has no null space, or a deadline) or a dict: X, a
    (power-feasible iff ``power_ok``), the relaxation's multipliers z embedded in ``free_ipm``'s
    (Nt, 3) layout (flattened), gap (relative, certified: (f - phi) / f with phi the relaxation's
    dual value, a lower bound on the full problem), ``power_ok`` (the free slots' rows met: X is the
    SNR-free optimum within gap), ``snr_ok`` (every slot's SNR row met too), iterations, ``kept``."""
    d = sd.d
    if int(np.count_nonzero(sd.sig == 0)) == 0:
        return None                          # Hs without a null space: nothing to complete with
    zero = np.zeros(d.Nt, complex)
    by_norm = [int(t) for t in np.argsort(-np.linalg.norm(d.us, axis=1), kind="stable")]
    iters = 0
    out = None
    for kept in order:
        # a few of its iterations and the completion must fit (an interrupted relaxation still gives
        # a feasible point when its completion meets the power rows)
        if not _fits(deadline, ("relax", len(kept) * d.Nt), 3.0):
            break
        S = len(kept)
        first = [by_norm[i] for i in kept]
        rl = SlotRelax(sd, first + [t for t in range(3) if t not in first], S)
        res = relax_ipm(rl, d.nu, tol=tol, deadline=deadline)
        if res is None:
            continue
        XS, a, mu, gap_abs, it = res
        iters += it
        X, ok_all, _ = rl.complete(XS, a, q=d.q)          # every row: power and SNR
        power_ok = ok_all
        if not ok_all:                                    # is the relaxation tight (power rows alone)?
            X, power_ok, _ = rl.complete(XS, a)
        f = sd.objective(X, zero, a)
        z = np.zeros((d.Nt, 3))
        z[:, first] = mu.reshape(d.Nt, S)
        cand = dict(X=X, a=a, z=z.reshape(-1), gap=gap_abs / max(abs(f), 1e-300), f=f, power_ok=power_ok,
                    snr_ok=bool(ok_all), iters=iters, kept=tuple(first))
        if power_ok:
            return cand
        out = cand
    return out
