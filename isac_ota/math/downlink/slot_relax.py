"""Slot relaxations of the per-slot SNR-free problem: keep the power rows of one or two slots
(``SlotRelax``: S Nt multipliers), solve it (``relax_ipm``), meet the dropped rows in Hs's null space
(``SlotRelax.complete``); a completed relaxation is certified by its own dual (``free_relaxed``).
Derivation: docs/model.md "The downlink solver: derivations", "Slot relaxations"."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from isac_ota.math.downlink.linalg import _herm_upper, _potrf, _potri, _potrs_c
from isac_ota.math.downlink.ipm import simplex_ipm
from isac_ota.math.downlink.slot import _MAX_ITER, _TOL, SlotData, _fits, _note_iter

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

    def __init__(self, sd: SlotData, perm, S: int, orig_basis: bool = True):
        d = sd.d
        self.sd, self.perm, self.S = sd, [int(t) for t in perm], S
        usp = d.us[self.perm]
        self.Cp = np.linalg.cholesky(usp @ usp.T)
        Ubp = sla.solve_triangular(self.Cp, usp, lower=True, check_finite=False)
        Msi = np.linalg.inv(usp[:S] @ usp[:S].T)
        Msi = 0.5 * (Msi + Msi.T)
        self.Msi = Msi
        self.G = d.N * (d.Hs.conj().T @ (usp[:S].T @ Msi))           # linear term (Nt x S)
        # the free columns' minimisers: Hs^+ ub_j (min norm) + Vn c_j, Vn = Hs's null space (from the QR of
        # Hs^H when Hs has full row rank, else from A's eigendecomposition)
        qr = sd.null_qr
        if qr is not None:
            self.Vn, Hp = qr
            self.Yzf = Hp @ Ubp[S:].T                                  # (Nt, 3 - S)
        else:
            pos = sd.sig > 0
            HsU = sd.Vh[pos] @ (d.Hs.conj().T @ Ubp[S:].T)
            self.Yzf = sd.V[:, pos] @ (HsU / sd.sig[pos][:, None])
            self.Vn = sd.V[:, ~pos]
        self.n = S * d.Nt
        # K = N kron(A, M_S^-1) + diag(mu) in the original basis: unlike the full problem, a kept slot has
        # active rows (the relaxation is only used when tight), so K stays well conditioned (measured:
        # x*(mu) within 1e-8 of the eigenbasis solve at N = 50, same outcomes and gaps on the replayed
        # periods; the gap certificate is second order in that error) and the eigenbasis maps (several
        # (S Nt) x Nt^2 products a step) are skipped.  Measured: same outcomes and gaps, 1.3-2.6x faster;
        # orig_basis=False (A's eigenbasis, as ``SlotData``) is kept as the cross-check of the tests
        self.orig = orig_basis
        if self.orig:
            self.Kq = d.N * (sd.A * Msi[0, 0]) if S == 1 else d.N * np.kron(sd.A, Msi)      # kron's rounding
            self.dn = np.diag_indices(self.n)

    def evaluate(self, mu):
        """x*(mu) of the relaxation's Lagrangian: X_S (Nt x S), p = |X_S|^2 (antenna-major) and the
        Hessian of -phi (as ``SlotData.hessian`` with lam = 0).  In the original basis (the default) only
        H's upper triangle is set (the lower one is unspecified: ``ipm._newton_step`` reads the upper
        one only; a full copy would cost ~26 us an iteration at Nt = 60)."""
        sd, S = self.sd, self.S
        Nt = sd.d.Nt
        if mu.min() <= 0:
            return None
        if self.orig:
            K = self.Kq.copy()
            K[self.dn] += mu
            cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
            if info != 0:
                return None
            x = _potrs_c(cK, self.G.reshape(-1), lower=False)[0]
            # the upper triangle of K^-1 (potri's lower one is unspecified): the Hessian's upper
            # triangle, all ``simplex_ipm``'s Newton step reads
            Ki = _potri(cK, lower=False, overwrite_c=True)[0]
            Ki *= x[None, :]
            Ki *= x.conj()[:, None]
            return dict(x=x, XS=x.reshape(Nt, S), p=x.real ** 2 + x.imag ** 2, H=2 * Ki.real)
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
        XS = sd.V @ _potrs_c(cK, self.gp, lower=False)[0].reshape(Nt, S)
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
        YS = sla.solve_triangular(Cp[:S, :S], XS.T, lower=True, check_finite=False).T      # XS C_S^-T
        Y = np.concatenate([YS, self.Yzf + self.Vn @ th.reshape(3 - S, k).T], axis=1)
        Xp = Y @ Cp.T
        X = np.empty((Nt, 3), complex)
        X[:, self.perm] = Xp
        return X

    def complete(self, XS, a, q=None, max_newton=25, deadline=None, clock=time.perf_counter):
        """Null-space parts of the free columns (the objective does not see them) such that the free
        slots' power rows hold at a and, with ``q``, every slot's SNR row |b^H X_s|^2 >= q a (the kept
        slots' are fixed by XS; the free ones through the convex restriction Re(conj(e_s) b^H X_s) >=
        sqrt(q a), e_s the phase at th = 0).  Phase I by a barrier method on  min tau  s.t.
        g_i(th) <= tau  (rows normalised: |e_m|^2 / a - 1 and 1 - Re(.)/sqrt(q a)), stopping as soon as
        every row holds (or min tau > 0 is certain).  At most ``max_newton`` Newton steps: measured, every
        successful completion of the replayed periods (352, N = 10 / 50 / 256) took <= 5, failing ones
        ran to the old bound of 80 (up to ~20 ms).  With a ``deadline`` (real time) no Newton step starts
        after it: a failing completion after an interrupted relaxation ran 25 steps, 3 ms, twice, past
        the solver's budget (11 ms against 5 on closed-loop periods).  Returns (X, ok, smax): the full X, whether all the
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
            gr_snr = -np.concatenate([Lc.real, -Lc.imag], axis=1)      # the SNR rows' gradients (constant)
        th = np.zeros(n, complex)

        def rows(th):
            e = r + B @ th
            gp = (e.real ** 2 + e.imag ** 2) / a - 1.0
            if not snr_rows:
                return e, gp
            return e, np.concatenate([gp, 1.0 - (l0 + np.real(Lc @ th))])

        e, g = rows(th)
        best = (float(g.max()), th.copy())
        if best[0] > 0 and k:
            tau = best[0] + 0.1 * max(1.0, abs(best[0]))
            R = g.size
            tb = R / 0.05                                # barrier weight: tau - tau* ~ R / tb
            Bc = B.conj()
            P = F * Nt
            for _ in range(max_newton):
                if deadline is not None and clock() >= deadline:
                    break
                f = tau - g
                w = 1.0 / f
                ge = Bc * e[:, None]
                gr = (2.0 / a) * np.concatenate([ge.real, ge.imag], axis=1)      # power rows' gradients
                if snr_rows:
                    gr = np.concatenate([gr, gr_snr])
                Sm = (Bc.T * ((2.0 / a) * w[:P])[None, :]) @ B
                Hm = np.empty((2 * n + 1, 2 * n + 1))
                Hm[:2 * n, :2 * n] = (gr.T * w ** 2) @ gr
                Hm[:n, :n] += Sm.real
                Hm[:n, n:2 * n] -= Sm.imag
                Hm[n:2 * n, :n] += Sm.imag
                Hm[n:2 * n, n:2 * n] += Sm.real
                ht = -(gr.T @ (w ** 2))
                Hm[:2 * n, 2 * n] = ht
                Hm[2 * n, :2 * n] = ht
                Hm[2 * n, 2 * n] = float((w ** 2).sum())
                gv = np.concatenate([gr.T @ w, [tb - float(w.sum())]])
                try:
                    step = -np.linalg.solve(Hm, gv)
                except np.linalg.LinAlgError:
                    break
                dth = step[:n] + 1j * step[n:2 * n]
                dtau = float(step[2 * n])
                dec = float(-gv @ step)
                F0 = tb * tau - float(np.log(f).sum())
                al = 1.0
                for _ls in range(40):
                    thn, taun = th + al * dth, tau + al * dtau
                    en, gn = rows(thn)
                    fn = taun - gn
                    if fn.min() > 0 and tb * taun - float(np.log(fn).sum()) <= F0 - 0.25 * al * dec:
                        break
                    al *= 0.5
                else:
                    break
                th, tau, e, g = thn, taun, en, gn
                gm = float(g.max())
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


def relax_ipm(rl: SlotRelax, nu0: float, tol=_TOL, max_iter=_MAX_ITER, deadline=None, clock=time.perf_counter):
    """Maximise a slot relaxation's dual (S Nt multipliers, sum(mu) = nu): the Mehrotra loop of
    ``free_ipm``.  (XS, a, mu, nu a - mu.p, iterations) of the best point, or None."""
    n = rl.n
    key = ("relax", n)                   # its own cost estimate: S Nt x S Nt systems
    z = np.full(n, nu0 / n)
    if not _fits(deadline, key, clock=clock):
        return None
    t_it = clock()
    ev = rl.evaluate(z)
    if ev is None:
        return None
    _note_iter(key, clock() - t_it)
    best, it, _ = simplex_ipm(rl.evaluate, z, ev, nu0, tol, max_iter, lambda: _fits(deadline, key, clock=clock),
                              clock, lambda sec: _note_iter(key, sec), "XS")
    XS, a, zb, gap = best
    return XS, a, zb, gap, it


@dataclass
class Relaxed:
    """``free_relaxed``'s answer (see there)."""
    X: np.ndarray
    a: float
    z: np.ndarray
    gap: float
    f: float
    power_ok: bool
    snr_ok: bool
    iters: int
    kept: tuple[int, ...]


# the relaxations tried, in order: (kept slots by decreasing ||us_t||, as indices into that order)
_RELAX_ORDER = ((0,), (1,), (0, 1))


def free_relaxed(sd: SlotData, deadline=None, tol=_TOL, order=_RELAX_ORDER, clock=time.perf_counter):
    """The SNR-free problem through its slot relaxations (``SlotRelax``): one slot's rows (the two
    slots of largest ||us_t||, in turn), then those two slots' rows.  Measured on closed-loop periods
    (N = 50, Nt = 60, 20 dB): the full problem's optimal power multipliers sit on one slot's rows in
    ~90 % of periods (the multiplier matrix has a single non-zero column), on two in the rest, so a
    relaxation is tight and the other slots' rows are met in Hs's null space at no cost.

    Returns None (no relaxation applies: Hs has no null space, or a deadline) or a ``Relaxed``: X, a
    (power-feasible iff ``power_ok``), the relaxation's multipliers z embedded in ``free_ipm``'s
    (Nt, 3) layout (flattened), gap (relative, certified: (f - phi) / f with phi the relaxation's
    dual value, a lower bound on the full problem), ``power_ok`` (the free slots' rows met: X is the
    SNR-free optimum within gap), ``snr_ok`` (every slot's SNR row met too), iterations, ``kept``."""
    d = sd.d
    if sd.null_qr is None and int(np.count_nonzero(sd.sig == 0)) == 0:
        return None                          # Hs without a null space: nothing to complete with
    zero = np.zeros(d.Nt, complex)
    by_norm = [int(t) for t in np.argsort(-np.linalg.norm(d.us, axis=1), kind="stable")]
    iters = 0
    out: Relaxed | None = None
    for kept in order:
        # a few of its iterations and the completion must fit (an interrupted relaxation still gives
        # a feasible point when its completion meets the power rows)
        if not _fits(deadline, ("relax", len(kept) * d.Nt), 3.0, clock=clock):
            break
        S = len(kept)
        first = [by_norm[i] for i in kept]
        rl = SlotRelax(sd, first + [t for t in range(3) if t not in first], S)
        res = relax_ipm(rl, d.nu, tol=tol, deadline=deadline, clock=clock)
        if res is None:
            continue
        XS, a, mu, gap_abs, it = res
        iters += it
        X, ok_all, _ = rl.complete(XS, a, q=d.q, deadline=deadline, clock=clock)   # every row: power and SNR
        power_ok = ok_all
        if not ok_all:                                    # is the relaxation tight (power rows alone)?
            X, power_ok, _ = rl.complete(XS, a, deadline=deadline, clock=clock)
        f = sd.objective(X, zero, a)
        z = np.zeros((d.Nt, 3))
        z[:, first] = mu.reshape(d.Nt, S)
        cand = Relaxed(X=X, a=a, z=z.reshape(-1), gap=gap_abs / max(abs(f), 1e-300), f=f, power_ok=power_ok,
                       snr_ok=bool(ok_all), iters=iters, kept=tuple(first))
        if power_ok:
            return cand
        out = cand
    return out
