"""Feasible starts of P2-1 (scaled): the generic initial point (regularised zero forcing and an aligned
sensing beam, best-scaled), a point steered onto the SNR target from the SNR-free optimum
(``_steer_point``), last period's point (``_warm_point``) and the SCA's candidates in order
(``_sca_starts``)."""
from __future__ import annotations

import math

import numpy as np

from isac_ota.math.downlink.linalg import steer_candidates
from isac_ota.math.downlink.problem import _Data, _power, _snr_terms
from isac_ota.math.downlink.result import DownlinkInfeasible, WarmStart

def initial_point(d: _Data):
    """A feasible point of P2-1: regularised ZF + an aligned sensing beam, best-scaled.

    All rows are invariant under (W, v, a) -> (cW, cv, c^2 a), so the unit-power point is rescaled by
    the c that minimises the objective.
    """
    W, v, a = _initial_unit(d)
    HW, Hv = d.Hs @ W, d.Hs @ v
    den = d.N * np.vdot(HW, HW).real + np.vdot(Hv, Hv).real + d.nu * a
    cs = d.N * np.trace(HW).real / den if den > 0 else 1.0
    if cs > 0:
        W, v, a = cs * W, cs * v, cs * cs * a
    return W, v, a


def _initial_unit(d: _Data):
    """Unit-power (a^ = 1) feasible point."""
    Hs, N, Nt = d.Hs, d.N, d.Nt
    reg = 1e-3 * np.trace(Hs @ Hs.conj().T).real / N
    W = Hs.conj().T @ np.linalg.solve(Hs @ Hs.conj().T + reg * np.eye(N), np.eye(N))
    pw = _power(d, W, np.zeros(Nt))
    W = W / math.sqrt(float(np.max(pw)))
    s = _snr_terms(d, W, np.zeros(Nt))
    B = float(np.sum(np.abs(d.b))) ** 2
    phase_b = np.where(np.abs(d.b) > 0, d.b / np.maximum(np.abs(d.b), 1e-300), 1.0)
    q = d.q * (1 + 1e-9)
    if np.min(s) >= q:
        return W, np.zeros(Nt, complex), 1.0
    smin = float(np.min(s))
    if q <= B:
        theta = min(1.0, max(0.0, (q - smin) / max(B - smin, 1e-300)) * (1 + 1e-9))
        theta = min(theta, 1.0)
        return W * math.sqrt(1 - theta), math.sqrt(theta) * phase_b, 1.0
    # row form with gamma above the v-only cap: light the target through W = b z^H / sqrt(rho)
    best = None
    for z in list(d.us) + [d.us.sum(0)] + _equalisers(d.us):
        nz = np.linalg.norm(z)
        if nz == 0:
            continue
        z = z / nz
        Ws = np.outer(phase_b, z.conj()) / math.sqrt(d.rho)
        val = float(np.min(_snr_terms(d, Ws, np.zeros(Nt))))
        if best is None or val > best[0]:
            best = (val, Ws)
    if best is None:
        raise DownlinkInfeasible("no feasible initial point found for the row power form")
    Ws = best[1]
    for theta in np.linspace(0.0, 1.0, 41)[1:]:
        Wc = (1 - theta) * W + theta * Ws
        Wc = Wc / math.sqrt(float(np.max(_power(d, Wc, np.zeros(Nt)))))
        if np.min(_snr_terms(d, Wc, np.zeros(Nt))) >= q:
            return Wc, np.zeros(Nt, complex), 1.0
    raise DownlinkInfeasible("no feasible initial point found for the row power form")


def _equalisers(us):
    M = us @ us.T
    if np.linalg.matrix_rank(M) < 3:
        return []
    Mi = np.linalg.inv(M)
    ph = np.linspace(0, 2 * np.pi, 73)[:-1]
    e2, e3 = np.meshgrid(np.exp(1j * ph), np.exp(1j * ph), indexing="ij")
    val = (Mi[0, 0] + Mi[1, 1] + Mi[2, 2] + 2 * Mi[0, 1] * np.real(e2) + 2 * Mi[0, 2] * np.real(e3)
           + 2 * Mi[1, 2] * np.real(np.conj(e2) * e3))
    i = np.unravel_index(np.argmin(val), val.shape)
    e = np.array([1.0, e2[i], e3[i]])
    # z with z^H u_t = conj(e_t) c : z = U^T Mi conj(e)
    return [us.T @ (Mi @ e.conj())]


def _steer_point(d: _Data, Wf, vf):
    """A feasible point near the SNR-free optimum Wf: W = Wf + beta b z^H with z^H us_t = e_t, the phase
    of c_t = b^H Wf us_t, so every slot's echo amplitude grows to |c_t| + beta; the smallest feasible
    beta is 0 or a root of one antenna's quadratic (row forms; bisection for the per-slot form), then
    the point is best-scaled (all rows are scale invariant)."""
    c = d.b.conj() @ (Wf @ d.us.T)
    M = d.us @ d.us.T
    if np.linalg.matrix_rank(M) < 3:
        return None, None, None
    e = np.where(np.abs(c) > 0, c / np.maximum(np.abs(c), 1e-300), 1.0)
    z = d.us.T @ np.linalg.solve(M, np.conj(e))          # us_t^T z = conj(e_t)  ->  z^H us_t = e_t
    D = np.outer(d.b, z.conj())
    v0 = np.asarray(vf, complex)
    # along W = Wf + beta D every echo amplitude is |c_t| + beta and (row forms) every power row is a
    # quadratic in beta: ok(beta) costs O(Nt + 3) instead of a product with us
    ac = np.abs(c)
    dv2 = abs(np.vdot(d.b, v0)) ** 2
    p0 = _power(d, Wf, v0)
    scale = float(np.sqrt(np.max(p0)))
    if d.form == "rows":
        p1 = 2 * d.rho * np.real(np.conj(d.b) * (Wf @ z))
        p2 = d.rho * np.abs(d.b) ** 2 * float(np.vdot(z, z).real)

        def ok_all(betas):   # ok() on a whole set of beta at once
            bb = betas[:, None]
            snr = np.min((ac[None, :] + bb) ** 2, axis=1) + dv2
            return snr >= d.q * np.max(p0[None, :] + bb * (p1[None, :] + bb * p2[None, :]), axis=1) * (1 + 1e-9)

        # for beta >= 0 the weakest slot is the one with the smallest |c_t|, so ok(beta) is
        # f_m(beta) = (|c|min + beta)^2 + |b^H v|^2 - q' (p0 + beta p1 + beta^2 p2)_m >= 0 for every
        # antenna m: the smallest feasible beta is 0 or a root of one f_m (taken just above the root)
        cands = steer_candidates(d.q, float(np.min(ac)), dv2, p0, p1, p2)
        okv = ok_all(cands)
        if not okv.any():
            return None, None, None
        hi = float(cands[int(np.argmax(okv))])
    else:
        def ok(beta):
            W = Wf + beta * D
            return np.min(_snr_terms(d, W, v0)) >= d.q * float(np.max(_power(d, W, v0))) * (1 + 1e-9)

        hi = scale
        for _ in range(60):
            if ok(hi):
                break
            hi *= 2.0
        else:
            return None, None, None
        lo = 0.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if ok(mid):
                hi = mid
            else:
                lo = mid
            if hi - lo <= 1e-10 * hi:
                break
    W = Wf + hi * D
    a = float(np.max(_power(d, W, v0)))
    HW, Hv = d.Hs @ W, d.Hs @ v0
    den = d.N * np.vdot(HW, HW).real + np.vdot(Hv, Hv).real + d.nu * a
    cs = d.N * np.trace(HW).real / den if den > 0 else 1.0
    if cs > 0:
        W, v0, a = cs * W, cs * v0, cs * cs * a
    return W, v0, a


def _sca_starts(d: _Data, Wf, vf, ws: WarmStart | None):
    """Feasible starts besides the initial point, in order: the SNR-free optimum steered onto the
    target, last period's point (as is if still feasible, else steered for this period's channel and u)."""
    out = []
    if Wf is not None:
        out.append(_steer_point(d, Wf, vf))
    if ws is not None:
        pt = _warm_point(d, ws)
        out.append(pt if pt[0] is not None else _steer_point(d, ws.W, ws.v))
    return [pt for pt in out if pt[0] is not None]


def _warm_point(d: _Data, w: WarmStart):
    W, v = w.W, w.v
    a = float(np.max(_power(d, W, v)))
    if not a > 0 or np.min(_snr_terms(d, W, v)) < d.q * a * (1 + 1e-9):
        return None, None, None
    return W, v, a

