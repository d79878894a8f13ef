"""The per-slot power form (``power_form='per-slot'``): the exact reduction of P2-1 to the slot
transmissions X = W us^T (``SlotData``: objective, power and SNR rows, steering, the dual's
evaluation in A's eigenbasis) and the real-time iteration budget (``_fits``, ``SlotBudget``).  Derivation:
docs/model.md "The downlink solver: derivations", "Per-slot reduction"."""
from __future__ import annotations

import functools
import math
import time

import numpy as np

from isac_ota.math.downlink.ipm import Budget
from isac_ota.math.downlink.linalg import _dsyrk, _potrf, _potrs_c, _ztrsm, steer_candidates

_TOL = 1e-7           # stop: certified relative duality gap
ACCEPT = 1e-6        # a point with a gap above this is reported 'uncertified'
_MAX_ITER = 60        # interior-point iteration bound (a period's work is bounded without a deadline too)
_M0 = 0.9             # start off the W-domain edge (as p21_dual._M0)
_BLOW = 1.5           # line search: halve a step whose x*(z) has a power row above _BLOW x the level

# Real time: a loop stops when the NEXT iteration would end past the deadline (not when the deadline has
# passed: one iteration is ~5 ms at Nt = 60, a quarter of a period).  Per 3 Nt, a running estimate of one
# iteration's wall time, carried across solves so the first iteration of a period is predicted too.
ITER_S: dict = {}
_SAFETY = 1.25


def _note_iter(P, seconds: float) -> None:
    old = ITER_S.get(P)
    ITER_S[P] = seconds if old is None else 0.7 * old + 0.3 * seconds


def _fits(deadline, P, n_iter: float = 1.0, clock=time.perf_counter) -> bool:
    """True when ``n_iter`` more iterations (of the estimated cost for this size) end before ``deadline``."""
    if deadline is None:
        return True
    est = ITER_S.get(P)
    if est is None:
        # the full 3 Nt dual not run yet in this process (most periods end in a slot relaxation): its
        # first iteration costs ~27 of the Nt-sized relaxation's ((3 Nt)^3 against Nt^3; measured ~30 at
        # Nt = 60), not 0 (a first evaluation of ~10 ms overran a 6 ms budget)
        est = 27.0 * ITER_S.get(("relax", P // 3), 0.0) if isinstance(P, int) else 0.0
    return clock() + _SAFETY * n_iter * est <= deadline


class SlotBudget(Budget):
    """A per-slot IPM's clock: the next iteration (a start shrink or a line-search trial: half of one)
    must fit before ``deadline`` by the per-size estimate (``_fits``); each iteration's time feeds it
    (``_note_iter``)."""

    def __init__(self, deadline, P, clock=time.perf_counter):
        self.deadline, self.P, self.clock = deadline, P, clock

    def begin(self) -> bool:
        return _fits(self.deadline, self.P, clock=self.clock)

    def start_fits(self) -> bool:
        return _fits(self.deadline, self.P, 0.5, clock=self.clock)

    def tick(self) -> float:
        return self.clock()

    def expired(self) -> bool:
        return not _fits(self.deadline, self.P, clock=self.clock)

    def trial_fits(self) -> bool:
        return _fits(self.deadline, self.P, 0.5, clock=self.clock)

    def note(self, t0: float) -> None:
        _note_iter(self.P, self.clock() - t0)


class SlotData:
    """The per-slot reduction of one period's scaled problem ``d`` (a ``problem._Data``)."""

    rep = 3           # the P2-1 dual's power rows per antenna (one per slot)
    point = "X"       # the primal in an evaluation
    margin: float     # the domain margin of the last ``domain`` call (set there)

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
        self.Ub = self.cinv_t(us.T).T        # (3, N) orthonormal rows
        Gi = np.linalg.inv(M)
        self.Gi = 0.5 * (Gi + Gi.T)
        self.A = d.chan.A                    # channels only: built ahead when the BS could (ChannelPrep)
        self.P = 3 * Nt
        self.E = np.concatenate([np.ones(self.P), -d.q * np.ones(3)])
        self.di = np.diag_indices(self.P)
        self.dv = np.diag_indices(Nt)
        self.c_perp = None
        self.ok = True

    def cinv_t(self, X):
        """X C^-T for X (n, 3): forward substitution with the 3 x 3 factor (a LAPACK call through
        scipy's solve_triangular costs ~20 us of validation and dispatch for these 3 columns)."""
        C = self.C
        Y = np.empty(X.shape, np.result_type(X, float))
        Y[:, 0] = X[:, 0] / C[0, 0]
        Y[:, 1] = (X[:, 1] - C[1, 0] * Y[:, 0]) / C[1, 1]
        Y[:, 2] = (X[:, 2] - C[2, 0] * Y[:, 0] - C[2, 1] * Y[:, 1]) / C[2, 2]
        return Y

    # A's eigendecomposition, on first use: the full duals (``domain``, ``NKp``, ...), the ridge and
    # the rank-deficient fallback of ``null_pinv`` need it; a period the slot relaxations certify
    # does not (measured: eigh of the 60 x 60 A 0.87 ms against the QR of Hs^H 0.33 ms, load ~4)
    @functools.cached_property
    def _eig(self):
        # x*(z) is solved in the eigenbasis of A (x = kron(V, I_3) x'): there the N A part is exactly
        # zero on A's null space (Nt - N dimensions per slot), so a slot whose power rows are all
        # inactive (mu -> 0) is factored at its own scale, not at eps ||N A|| (measured: x*(z) off by
        # 1e-4 relative and phi above feasible objectives in the original basis)
        sig, V = np.linalg.eigh(self.A)
        sig = np.where(sig > 1e-12 * max(sig[-1], 1e-300), sig, 0.0)
        return sig, V

    @functools.cached_property
    def sig(self):
        return self._eig[0]

    @functools.cached_property
    def V(self):
        return self._eig[1]

    @functools.cached_property
    def Vh(self):
        return self._eig[1].conj().T

    @functools.cached_property
    def Nsig(self):
        return self.d.N * self._eig[0]

    @functools.cached_property
    def null_qr(self):
        """(Vn, Hp) of the QR of Hs^H, or None (``problem.ChannelPrep.null_qr``: channels only; a test
        may set it to None for the eigendecomposition path)."""
        return self.d.chan.null_qr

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
        Y = self.cinv_t(X)                                          # X C^-T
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
            qr = self.null_qr
            pos = None if qr is not None else self.sig > 0
            if qr is not None:
                Hp = qr[1]
            elif np.count_nonzero(pos) and self.sig[pos].min() > 1e-10 * self.sig.max():
                # Hs^+ from A's eigendecomposition (an SVD costs ~0.8 ms at N = 50):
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
        Y = self.cinv_t(X)                                          # X C^-T
        return Y @ self.Ub + self.Wperp()

    def power(self, X, v):
        return np.abs(X) ** 2 + (np.abs(v) ** 2)[:, None]

    def snr_terms(self, X, v):
        c = self.d.b.conj() @ X
        return np.abs(c) ** 2 + abs(np.vdot(self.d.b, v)) ** 2

    def best_scale(self, X, v, a):
        """All rows are invariant under (X, v, a) -> (c X, c v, c^2 a): the c minimising f."""
        d = self.d
        Y = self.cinv_t(X)                                          # X C^-T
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
        cands = steer_candidates(d.q, float(np.min(ac)), dv2, p0, p1, p2)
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

    def beam_start(self, X):
        """A feasible point whose sensing beam carries the SNR: X scaled by s, v matched to b's phases on
        every antenna's leftover power (v_m = sqrt(1 - s^2 max_t |X_mt|^2) b_m / |b_m| at the level a = 1;
        the echo |b^H v| = sum_m |b_m| sqrt(...) is the largest those radii allow), s the largest meeting
        every slot's SNR row (bisection: the rows' slack falls with s), then best-scaled.  An SCA from a
        point with v = 0 never turns v on (the linearised row's gradient in v is b b^H v0 = 0); this start
        does (docs/model.md, "Per-slot solver").  (X, v, a) or (None, None, None) when the beam alone
        cannot meet the SNR."""
        d = self.d
        p = np.max(np.abs(X) ** 2, axis=1)
        pm = float(np.max(p))
        c = float(np.min(np.abs(d.b.conj() @ X) ** 2))
        ab = np.abs(d.b)
        ph = np.where(ab > 0, d.b / np.maximum(ab, 1e-300), 1.0)
        qq = d.q * (1 + 1e-9)

        def radii(s2):
            r = np.sqrt(np.maximum(1.0 - s2 * p, 0.0))
            return float(ab @ r) ** 2 + s2 * c, r

        if not pm > 0 or radii(0.0)[0] < qq:
            return None, None, None
        lo, hi = 0.0, 1.0 / pm
        if radii(hi)[0] >= qq:
            lo = hi
        else:
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if radii(mid)[0] >= qq:
                    lo = mid
                else:
                    hi = mid
        Xs, v = math.sqrt(lo) * X, radii(lo)[1] * ph
        a = float(np.max(self.power(Xs, v)))
        if not np.min(self.snr_terms(Xs, v)) >= d.q * a * (1 + 1e-9):
            return None, None, None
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
        KB = _potrs_c(cK, self.Bp, lower=False)[0]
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
        y = _potrs_c(cv, d.b, lower=False)[0]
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
        Kg = _potrs_c(dm["cK"], self.gp, lower=False)[0]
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
        KB = (self.V @ out["KB"].reshape(Nt, 9)).reshape(P, 3)
        T = lam[:, None] * out["Si"]
        T = 0.5 * (T + T.conj().T)
        xc = x.conj()
        n = P + 3
        H = np.empty((n, n))
        # 2 Re(conj(x_i) [Qx]_ij x_j), Qx = K^-1 + KB T KB^H: the K^-1 part by _x_kinv_x, the rank-3 part
        F = xc[:, None] * KB
        H[:P, :P] = _x_kinv_x(self, out["cK"], x) + 2 * np.real(F @ T @ F.conj().T)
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


def _x_kinv_x(sd: SlotData, cK, x):
    """2 Re(conj(x_i) [K^-1]_ij x_j) (the dual Hessian's power block) from the Cholesky factor
    K' = U^H U of K in A's eigenbasis (x = kron(V, I_3) x'): with G = kron(V, I_3)^H diag(x),
    diag(conj x) K^-1 diag(x) = G^H K'^-1 G = Z^H Z for Z = U^-H G, so one triangular solve and one
    real rank-k update (before: K'^-1 by potri, its Hermitian copy, the two basis maps back to K^-1 and
    the elementwise product: 3.4 ms against 1.4 ms at Nt = 60).  Same factor, same accuracy (the
    Hessians agree to 5e-16 relative)."""
    Nt, P = sd.d.Nt, sd.P
    X3 = x.reshape(Nt, 3)
    G = np.zeros((Nt, 3, Nt, 3), complex)
    for s in range(3):
        G[:, s, :, s] = sd.Vh * X3[:, s][None, :]
    Z = _ztrsm(1.0, cK, G.reshape(P, P), side=0, lower=0, trans_a=2, diag=0, overwrite_b=1)
    Hu = _dsyrk(2.0, np.concatenate([Z.real, Z.imag]), trans=1, lower=0)
    return np.triu(Hu) + np.triu(Hu, 1).T
