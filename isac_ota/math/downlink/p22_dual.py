"""P2-2 (one SCA step, row power forms) through its Lagrange dual (``P22Dual``: Nt power multipliers and
3 SNR multipliers) maximised by a Mehrotra interior-point method (``_dual_ipm``); the SNR-free problem
(``_fast_free``) and the Anderson-accelerated SCA (``_fast_sca``) on top of it.  Derivation:
docs/model.md "The downlink solver: derivations", "P2-2 through its dual"."""
from __future__ import annotations

import time

import numpy as np

from isac_ota.math.downlink.ipm import Deadline, p22_ipm_loop
from isac_ota.math.downlink.linalg import _hpd_inv
from isac_ota.math.downlink.problem import (Run, _Data, objective, _power, _row_value, linear_snr_rows, _snr_terms,
                                            p21_objective)
from isac_ota.math.downlink.result import IPMInfo, SolveInfo, Status

class P22Dual:
    """The Lagrange dual of P2-2 (row power forms) at one linearisation point.

    Scaled P2-2:  min f0(W, v) + nu0 a   s.t.  p_m = rho ||w_m||^2 + |v_m|^2 <= a      (m = 1..Nt)
                                               l_t = 2 Re{b^H W conj(g_t)} + 2 Re{conj(dv) b^H v} - e_t >= q a
    with f0 = N ||Hs W - I||^2 + ||Hs v||^2 and the rows of ``Gm`` the g_t (``k`` = 0 or 3 SNR rows;
    corrected minoriser: g_t = c_t us_t, c_t = b^H W0 us_t, dv = b^H v0, e_t = |c_t|^2 + |dv|^2).
    Multipliers z = (mu (Nt), nu (k)) >= 0; stationarity in a gives E^T z = nu0 with E = [1; -q].
    For fixed z the minimiser is (two Nt x Nt Hermitian solves)

        (N A + rho diag mu) W = N Hs^H + b r^T,  r = sum_t nu_t g_t;   (A + diag mu) v = b dv sum(nu)

    (A = Hs^H Hs), phi(z) = L(x*(z), z), grad phi = (p(x*), -l(x*)) and the Hessian is closed form.
    """

    def __init__(self, d: _Data, A, Gm=None, e=None, dv=0.0):
        self.d, self.A = d, A
        self.Nt, self.N = d.Nt, d.N
        self.k = 0 if Gm is None else Gm.shape[0]
        self.Gm = np.zeros((0, d.N), complex) if Gm is None else Gm
        self.e = np.zeros(0) if e is None else np.asarray(e, float)
        self.dv = complex(dv)
        self.use_v = self.k > 0 and abs(self.dv) > 0
        self.E = np.concatenate([np.ones(self.Nt), -d.q * np.ones(self.k)])
        self.NA = d.N * A
        self.NHH = d.N * d.Hs.conj().T
        self.NH = d.N * d.Hs
        self.di = np.diag_indices(self.Nt)
        self.zero_v = np.zeros(self.Nt, complex)
        self.zero_l = np.zeros(0)
        self.bc = d.b.conj()
        self.GmH = self.Gm.conj().T          # (N, k)

    def evaluate(self, z, hess=True):
        d, Nt, k, rho = self.d, self.Nt, self.k, self.d.rho
        mu, nu = z[:Nt], z[Nt:]
        K = self.NA.copy()
        K[self.di] += rho * mu
        X = _hpd_inv(K)
        W = X @ self.NHH
        if k:
            Xb = X @ d.b
            r = nu @ self.Gm
            W += np.outer(Xb, r)
        Wr, Wi = W.real, W.imag
        pw = rho * (np.einsum("ij,ij->i", Wr, Wr) + np.einsum("ij,ij->i", Wi, Wi))
        v = self.zero_v
        if k:
            Y = W @ self.GmH                                       # (Nt, k)
            lv = 2 * np.real(self.bc @ Y) - self.e
            if self.use_v:
                Kv = self.A.copy()
                Kv[self.di] += mu
                Xv = _hpd_inv(Kv)
                Xvb = Xv @ d.b
                S = self.dv * nu.sum()
                v = Xvb * S
                pw = pw + np.abs(v) ** 2
                bv = complex(self.bc @ v)
                lv = lv + 2 * np.real(np.conj(self.dv) * bv)
        else:
            lv = self.zero_l
        out = dict(W=W, v=v, p=pw, l=lv)
        if hess:
            n = Nt + k
            H = np.empty((n, n))
            Om = W @ W.conj().T
            H[:Nt, :Nt] = 2 * rho * rho * np.real(X * Om.T)
            if self.use_v:
                H[:Nt, :Nt] += 2 * np.real(Xv * np.outer(v.conj(), v))
            if k:
                B = -2 * rho * np.real(Xb[:, None] * Y.conj())              # (Nt, k)
                bXb = float(np.real(self.bc @ Xb))
                C = 2 * bXb * np.real(self.Gm.conj() @ self.Gm.T)          # [s, t] = 2 bXb Re{g_t^T conj(g_s)}
                if self.use_v:
                    B = B - 2 * np.real(Xvb * np.conj(v) * self.dv)[:, None]
                    C = C + 2 * abs(self.dv) ** 2 * float(np.real(self.bc @ Xvb))
                H[:Nt, Nt:] = B
                H[Nt:, :Nt] = B.T
                H[Nt:, Nt:] = C
            out["H"] = H
        return out

def _primal(d: _Data, ev, x0):
    """A feasible primal point from the dual's minimiser: a = max p; if an SNR row is short, move toward
    the (feasible) linearisation point x0 = (W0, v0, a0) along the segment (p convex, l affine)."""
    W, v, p, lv = ev["W"], ev["v"], ev["p"], ev["l"]
    a = float(np.max(p))
    if lv.size == 0 or np.min(lv) >= d.q * a:
        return W, v, a, 0.0
    W0, v0, a0, l0 = x0
    # theta: largest in [0, 1] with theta a + (1 - theta) a0 <= min_t (theta l_t + (1 - theta) l0_t) / q
    if np.min(l0 - d.q * a0) < 0:       # x0 is not feasible for this P2-2 (accelerated linearisation)
        return W, v, a, 1.0
    th = 1.0
    for t in range(lv.size):
        num = l0[t] / d.q - a0
        den = (a - lv[t] / d.q) + num
        if den > 0:
            th = min(th, num / den)
    th = max(0.0, min(1.0, th * (1 - 1e-12)))
    Wt, vt = th * W + (1 - th) * W0, th * v + (1 - th) * v0
    at = float(np.max(_power(d, Wt, vt)))
    return Wt, vt, at, 1.0 - th


def _dual_ipm(d: _Data, dual: P22Dual, x0, z0=None, tol=1e-7, max_iter=60, deadline=None, clock=time.perf_counter):
    """Maximise phi over {z >= 0, E^T z = nu0} by a primal-dual (Mehrotra) interior-point method.

    KKT of min -phi: -grad phi - s + y E = 0, E^T z = nu0, z s = 0; at the solution y = a and s the
    primal slacks (a - p_m, l_t - q a).  Stop when the duality gap of the recovered feasible primal
    point, f(x, a) - phi(z) (phi(z) is a lower bound since z stays dual feasible), is <= tol f.
    """
    Nt, k = dual.Nt, dual.k
    n = Nt + k
    E = dual.E
    nu0 = d.nu
    if z0 is None or z0.size != n:
        z = np.concatenate([np.full(Nt, nu0 / Nt), np.zeros(k)])
        if k:
            z[Nt:] = nu0 / (d.q * Nt) if d.q > 0 else nu0 / Nt
            z[:Nt] = (nu0 + d.q * z[Nt:].sum()) / Nt
    else:
        z = np.maximum(np.asarray(z0, float), 0.0)
        zu = np.concatenate([np.full(Nt, nu0 / Nt), np.full(k, nu0 / (max(d.q, 1e-300) * Nt))])
        if k:
            zu[:Nt] = (nu0 + d.q * zu[Nt:].sum()) / Nt
        z = 0.95 * z + 0.05 * zu
        # restore E^T z = nu0 on the mu block
        z[:Nt] += (nu0 - float(E @ z)) / Nt
        if np.min(z[:Nt]) <= 0:
            z = zu

    def candidate(ev, z):
        Wp, vp, ap, moved = _primal(d, ev, x0) if k else (ev["W"], ev["v"], float(np.max(ev["p"])), 0.0)
        if moved:
            fp = objective(d, Wp, vp, ap)
            phi = (objective(d, ev["W"], ev["v"], 0.0) + float(z[:Nt] @ ev["p"]) - float(z[Nt:] @ ev["l"]))
            return Wp, vp, ap, fp, fp - phi
        # x = x*(z) itself: f - phi = nu0 a - mu.p + nu.l (no cancellation)
        return Wp, vp, ap, None, nu0 * ap - float(z[:Nt] @ ev["p"]) + float(z[Nt:] @ ev["l"])

    res = p22_ipm_loop(dual.evaluate, candidate, lambda W, v, a: objective(d, W, v, a), z, E, Nt, nu0, tol, max_iter,
                       Deadline(deadline, clock), clock_first=True, stall_stop=True, clip_predictor=False,
                       central_lift=False)
    assert res is not None           # the row forms' dual evaluates everywhere on the simplex
    (Wp, vp, ap, fp, zb, gap), it, interrupted = res
    return Wp, vp, ap, IPMInfo(z=zb, gap=gap / max(abs(fp), 1e-300), iters=it, interrupted=interrupted)


def _fast_p22(d: _Data, W0, v0, a0, run: Run, z0=None, tol=1e-7):
    """P2-2 (row power forms) linearised at (W0, v0) through its dual; returns (W, v, a, info)."""
    Aw, av, e = linear_snr_rows(d, W0, v0)
    # every Aw_t is rank one, b g_t^T:  g_t = Aw_t^T conj(b)  (||b|| = 1)
    Gm = np.einsum("tmn,m->tn", Aw, d.b.conj())
    dv = np.vdot(d.b, v0)
    dual = P22Dual(d, run.gram(d), Gm, e, dv)
    l0 = _row_value(Aw, av, e, W0, v0)
    return _dual_ipm(d, dual, (W0, v0, a0, l0), z0=z0, tol=tol)


def _fast_p22_at(d: _Data, c0, dv0, x0, run: Run, z0=None, tol=1e-7):
    """P2-2 linearised at the echo amplitudes c0 (3,) and b^H v0 = dv0 (corrected minoriser, valid for
    any c0); x0 = (W, v, a) is a point of P2-1 used for the feasibility repair when it is feasible."""
    Gm = c0[:, None] * d.us
    e = np.abs(c0) ** 2 + abs(dv0) ** 2
    dual = P22Dual(d, run.gram(d), Gm, e, dv0)
    W0, v0, a0 = x0
    l0 = 2 * np.real(np.conj(c0) * (d.b.conj() @ (W0 @ d.us.T)) + np.conj(dv0) * np.vdot(d.b, v0)) - e
    return _dual_ipm(d, dual, (W0, v0, a0, l0), z0=z0, tol=tol, deadline=run.deadline, clock=run.opts.clock)


def _lin_params(d: _Data, W, v) -> np.ndarray:
    c = d.b.conj() @ (W @ d.us.T)
    dv = np.vdot(d.b, v)
    return np.concatenate([c.real, c.imag, [dv.real, dv.imag]])


def _fast_sca(d: _Data, W, v, a, hist, tol, max_iter, run: Run, z_sca, info: SolveInfo):
    """The SCA of Algorithm 2 with Anderson acceleration of the linearisation point.

    The P2-2 of an iteration depends on the current point only through y = (c_t = b^H W u_t, b^H v)
    (8 reals): the SCA is the fixed-point map y -> y(x*(y)).  Anderson (depth 3) extrapolates y; the
    minoriser is valid at ANY y, so the accelerated P2-2's solution is checked against the true SNR and
    accepted only when it is feasible and lowers the objective; otherwise the plain SCA step is taken
    from the current point, so the history stays non-increasing and every iterate is feasible."""
    Ys: list[np.ndarray] = []
    Fs: list[np.ndarray] = []
    ipm_tol = 1e-4
    n_ipm = 0
    status = Status.MAX_ITER
    it = 0
    y = _lin_params(d, W, v)
    n_acc = 0
    deadline = run.deadline
    clock = run.opts.clock
    for it in range(1, max_iter + 1):
        if deadline is not None and clock() >= deadline:
            run.expired = True          # the current iterate is feasible: it is the answer
            status = Status.TIME_LIMIT
            it -= 1
            break
        cand = []
        if len(Ys) >= 2:
            Gr = np.array(Fs) - np.array(Ys)            # residuals g_i = F(y_i) - y_i
            dG, dF = np.diff(Gr, axis=0), np.diff(np.array(Fs), axis=0)
            gam = np.linalg.lstsq(dG.T, Gr[-1], rcond=None)[0]
            cand.append(Fs[-1] - gam @ dF)
        cand.append(y)                                 # the plain SCA step
        accepted = None
        for j, yc in enumerate(cand):
            c0 = yc[0:3] + 1j * yc[3:6]
            dv0 = complex(yc[6], yc[7])
            Wn, vn, an, inf = _fast_p22_at(d, c0, dv0, (W, v, a), run, z0=z_sca, tol=ipm_tol)
            n_ipm += inf.iters
            an = max(an, float(np.max(_power(d, Wn, vn))))
            if np.min(_snr_terms(d, Wn, vn)) < d.q * an * (1 - 1e-9):
                continue
            on = p21_objective(d, Wn, vn, an)
            if on > hist[-1] * (1 + 1e-12):
                continue
            accepted = (yc, Wn, vn, an, on, inf)
            n_acc += j == 0 and len(cand) == 2
            break
        if accepted is None:
            # no candidate improved: converged, or (deadline) the P2-2 solves were cut short
            status = Status.TIME_LIMIT if deadline is not None and clock() >= deadline else Status.OPTIMAL
            it -= 1
            break
        yc, W, v, a, on, inf = accepted
        z_sca = inf.z
        info.gap = inf.gap
        y_new = _lin_params(d, W, v)
        Ys.append(yc)
        Fs.append(y_new)
        if len(Ys) > 4:
            Ys.pop(0)
            Fs.pop(0)
        y = y_new
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if ipm_tol > 1e-7:
                ipm_tol = 1e-7
                continue
            status = Status.OPTIMAL
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    info.ipm_iters += n_ipm
    info.accelerated = n_acc
    return W, v, a, it, status, z_sca


def _fast_free(d: _Data, run: Run, z0=None, tol=1e-7):
    """The SNR-free problem (k = 0, v = 0): per-antenna-power regularised zero forcing, Nt multipliers."""
    dual = P22Dual(d, run.gram(d))
    return _dual_ipm(d, dual, (None, None, None, None), z0=z0, tol=tol, deadline=run.deadline, clock=run.opts.clock)

