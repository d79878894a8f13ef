"""The interior-point loops shared by the duals.  ``simplex_ipm``: the SNR-free duals; ``p21_ipm``: the
two P2-1 duals (``p21_dual.NCDual`` row forms, ``slot.SlotData`` per slot); ``p22_ipm_loop``: the two
P2-2 duals (``p22_dual._dual_ipm``, ``slot_p22.p22_ipm``); ``_newton_step``: the Mehrotra step on the
simplex of ``simplex_ipm`` and ``p22_ipm_loop``; ``Budget`` / ``Deadline``: the clock of a loop.

``simplex_ipm``: maximise a concave phi(mu) over the simplex
{mu >= 0, sum(mu) = nu0} by Mehrotra's predictor-corrector (``slot_p22.free_ipm``: 3 Nt multipliers;
``slot_relax.relax_ipm``: S Nt).  The gradient of -phi is -p (the power rows at x*(mu)), its Hessian H;
x*(mu) is primal feasible with a = max p, so the gap nu0 a - mu.p is exact."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from isac_ota.math.downlink.linalg import _dpotrf, _dpotrs, _herm_upper, _max_step_all, _potri


def _newton_step(H: np.ndarray, rd: np.ndarray, z: np.ndarray, s: np.ndarray, E: np.ndarray,
                 clip: Callable[[float], float]):
    """One Mehrotra predictor-corrector step on {z >= 0, E^T z = const} for the KKT residual rd (the
    Newton matrix H + diag(s / z), the equality's multiplier y eliminated by its Schur complement);
    ``clip`` limits the predictor's step.  (dz, ds, dy, alpha) or None when the factorisation fails.
    Only H's upper triangle is read (the relaxation's Hessian leaves its lower one unspecified); the
    predictor's solve and E's share one triangular solve."""
    n = z.size
    mu_c = float(z @ s) / n
    M = H.copy()
    M.flat[::n + 1] += s / z
    U, info = _dpotrf(M, lower=False, clean=False, overwrite_a=True)
    if info != 0:
        return None
    rhs = np.empty((n, 2))
    rhs[:, 0] = E
    np.subtract(-rd, s, out=rhs[:, 1])              # the predictor: rc = z s, rc / z = s
    both = _dpotrs(U, rhs, lower=False, overwrite_b=True)[0]
    Mi_E = both[:, 0]
    EMiE = float(E @ Mi_E)

    def finish(Mi, rc):
        dy = float(E @ Mi) / EMiE
        dz = Mi - dy * Mi_E
        return dz, (-rc - s * dz) / z, dy

    # predictor
    dz, ds, dy = finish(both[:, 1], z * s)
    al = clip(_max_step2(z, dz, s, ds))
    mu_aff = float((z + al * dz) @ (s + al * ds)) / n
    sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
    # corrector
    rc = z * s + dz * ds - sigma * mu_c
    dz, ds, dy = finish(_dpotrs(U, -rd - rc / z, lower=False)[0], rc)
    return dz, ds, dy, min(1.0, 0.99 * _max_step2(z, dz, s, ds))


def _max_step2(z: np.ndarray, dz: np.ndarray, s: np.ndarray, ds: np.ndarray) -> float:
    """``_max_step_all((z, dz), (s, ds))`` without the concatenation or the boolean gathers (two calls a
    Newton step): -max(z_i / dz_i) over dz_i < 0 is min(z_i / -dz_i) exactly (negation is exact)."""
    r = np.divide(z, dz, out=np.full(z.shape, -np.inf), where=dz < 0).max()
    t = np.divide(s, ds, out=np.full(s.shape, -np.inf), where=ds < 0).max()
    return -float(max(r, t))


def _below_one(al: float) -> float:
    return min(al, 1.0)


def _one_or_below(al: float) -> float:
    return min(1.0, al)


def _as_is(al: float) -> float:
    return al


def simplex_ipm(evaluate: Callable[[np.ndarray], dict | None], z: np.ndarray, ev: dict, nu0: float, tol: float,
                max_iter: int, fits: Callable[[], bool], clock: Callable[[], float],
                note: Callable[[float], None], point: str) -> tuple[tuple[Any, float, np.ndarray, float], int, bool]:
    """From the dual-feasible z (sum nu0) and its evaluation ev (dict with 'p', 'H' and the primal
    point under ``point``): ((point, a, z, gap) of the smallest gap, iterations, interrupted).  Stops on
    gap <= tol nu0 a, when ``fits()`` says the next iteration would miss the deadline (interrupted), on
    a failed factorisation or an evaluation outside the domain; ``note`` gets each iteration's time."""
    n = z.size
    E = np.ones(n)
    a = float(np.max(ev["p"]))
    y = a
    s = np.maximum(y - ev["p"], 1e-3 * a)
    best = None
    it = 0
    interrupted = False
    for it in range(1, max_iter + 1):
        ap = float(ev["p"].max())
        gap = nu0 * ap - float(z @ ev["p"])
        if best is None or gap < best[3]:
            best = (ev[point], ap, z.copy(), gap)
        if gap <= tol * nu0 * ap:          # nu a <= f: a conservative scale
            break
        if not fits():
            interrupted = True
            break
        t_it = clock()
        rd = -ev["p"] - s + y * E
        step = _newton_step(ev["H"], rd, z, s, E, _below_one)
        if step is None:
            break
        dz, ds, dy, alpha = step
        zn = z + alpha * dz
        zn *= nu0 / zn.sum()
        en = evaluate(zn)
        if en is None:
            break
        z, s, y, ev = zn, s + alpha * ds, y + alpha * dy, en
        note(clock() - t_it)
    assert best is not None          # set on the first iteration
    return best, it, interrupted


class P21Dual(Protocol):
    """What ``p21_ipm`` needs of a P2-1 dual (``p21_dual.NCDual`` on the row forms, ``slot.SlotData``
    per slot).  Multipliers z = (mu (P power rows), lam (3 SNR rows)), E^T z = nu0; ``rep`` power rows
    per antenna (1 row form, 3 per slot: the v-row's antenna terms are repeated that often); ``point``
    the key of the primal W / X in an evaluation."""
    P: int
    E: np.ndarray
    rep: int
    point: str
    margin: float

    def domain(self, z: np.ndarray) -> dict | None: ...
    def complete(self, dm: dict, hess: bool = True) -> dict | None: ...
    def hessian(self, out: dict) -> dict: ...
    def phi(self, ev: dict) -> float: ...
    def steer(self, X: np.ndarray, v: np.ndarray) -> tuple: ...
    def objective(self, X: np.ndarray, v: np.ndarray, a: float) -> float: ...


class Budget:
    """The clock of one P2-1 dual solve: no deadline by default (every check passes, the clock is
    never read).  ``begin`` before the start, ``start_fits`` per start shrink, ``tick`` at an
    iteration's top (its time for ``note``), ``expired`` before an iteration, ``trial_fits`` per
    line-search trial."""

    def begin(self) -> bool:
        return True

    def start_fits(self) -> bool:
        return True

    def tick(self) -> float:
        return 0.0

    def expired(self) -> bool:
        return False

    def trial_fits(self) -> bool:
        return True

    def note(self, t0: float) -> None:
        return None


def _rep(x: np.ndarray, k: int) -> np.ndarray:
    return x if k == 1 else np.repeat(x, k)


def p21_ipm(dual: P21Dual, d: Any, z0, tau0, tol: float, max_iter: int, budget: Budget, m0: float, blow_at: float,
            gv_hess_at: float, accept: float | None = None):
    """Maximise a P2-1 dual by a primal-dual (Mehrotra) interior-point method (derivation: docs/model.md,
    "P2-1 through its own dual", "Per-slot reduction").

    Minimise F0 = -phi_W(z) s.t. z >= 0 (slacks s), E^T z = nu0 (multiplier y, = a at the solution) and
    the v-domain row gv(z) = 1/(b^H Kv^-1 b) - sum(lam) >= 0 (concave; multiplier tau = |b^H v|^2).
    The primal point: x*(z), v = sqrt(tau) Kv^-1 b / (b^H Kv^-1 b), a = max power row; steered onto
    the true SNR if a row is short (``dual.steer``); the stop is the CERTIFIED relative duality gap
    f(x) - phi(z) <= tol f (phi(z) lower-bounds P2-1 at every dual-feasible z).  ``m0``: start off the
    domain edge; ``blow_at``: line-search cut of a blowing-up x*(z); ``gv_hess_at``: tau level above
    which the v row's curvature enters the Newton matrix; ``accept``: when given and the gap is above
    it at the end, the last iterate steered onto the SNR is a candidate too.  Returns None (no start or
    no point) or (best = (x, v, a, f, z, tau), phib, iterations, evaluations, interrupted)."""
    Nt, P, rep = d.Nt, dual.P, dual.rep
    n = P + 3
    E = dual.E
    nu0 = d.nu
    zu = np.concatenate([np.full(P, nu0 / P), np.full(3, nu0 / (max(d.q, 1e-300) * P))])
    zu[:P] = (nu0 + d.q * zu[P:].sum()) / P
    z = np.maximum(np.asarray(z0, float), 0.0) if z0 is not None and len(z0) == n else zu.copy()
    z = 0.95 * z + 0.05 * zu
    z[:P] *= (nu0 + d.q * float(z[P:].sum())) / float(z[:P].sum())   # E^T z = nu0, mu > 0
    if not budget.begin():
        return None
    t_it = budget.tick()
    ev = dual.domain(z)
    k = 0
    while (ev is None or dual.margin > m0) and k < 30:
        # outside the domain or hugging its edge (e.g. last period's multipliers on this period's
        # channel): shrink lam by the margin (beta lam_max(L M L) < 1 and sum(lam) b^H Kv^-1 b < 1),
        # rebalance mu
        if not budget.start_fits():
            return None
        z[P:] *= min(0.9, m0 / max(getattr(dual, "margin", 2.0), 1e-300))
        z[:P] *= (nu0 + d.q * float(z[P:].sum())) / float(z[:P].sum())
        ev = dual.domain(z)       # the domain test only; the minimiser once the start is chosen
        k += 1
    if ev is not None:
        ev = dual.complete(ev)
    if ev is None:
        return None
    if k == 0:
        budget.note(t_it)

    def gv_parts(ev, z):
        ay = np.abs(ev["y"]) ** 2
        fv = ev["fv"]
        return 1.0 / fv - float(z[P:].sum()), np.concatenate([_rep(ay / fv ** 2, rep), -np.ones(3)])

    def gv_hess(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        Xv, _ = _potri(ev["cv"], lower=False, overwrite_c=False)
        Xv = _herm_upper(Xv)
        Hf = 2 * np.real(np.conj(yv)[:, None] * Xv * yv[None, :])
        Hm = 2 * np.outer(ay, ay) / fv ** 3 - Hf / fv ** 2
        Hg = np.zeros((n, n))
        Hg[:P, :P] = Hm if rep == 1 else np.repeat(np.repeat(Hm, rep, axis=0), rep, axis=1)
        return Hg

    def steered(ev, z, tau, best):
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        cand = dual.steer(ev[dual.point], vv)
        if cand[0] is not None:
            fp = dual.objective(*cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
        return best

    a = float(np.max(ev["p"]))
    y = a
    gval, ggrad = gv_parts(ev, z)
    tau = 1e-6 * nu0 * a / max(gval, 1e-300) if not tau0 else 0.95 * tau0 + 1e-6 * nu0 * a / max(gval, 1e-300)
    s = y * E + ev["grad"] - tau * ggrad
    s = np.maximum(s, 1e-3 * max(abs(y), 1e-300) * np.abs(E))
    best = None
    phib = -np.inf
    it = 0
    n_eval = 1
    blow = 0
    sg = gval
    interrupted = False
    for it in range(1, max_iter + 1):
        t_it = budget.tick()
        if budget.expired():
            interrupted = True
            # the current iterate steered onto the SNR: usually far better than the start points
            best = steered(ev, z, tau, best)
            break
        gval, ggrad = gv_parts(ev, z)
        rg = gval - sg           # the v row gv(z) = sg, sg > 0, is a residual of the Newton system
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        X = ev[dual.point]
        pw = ev["p"] + _rep(np.abs(vv) ** 2, rep)
        ap = float(np.max(pw))
        feas = np.min(ev["l"] + abs(np.vdot(d.b, vv)) ** 2) >= d.q * ap * (1 + 1e-9)
        compl = float(z @ s) + tau * sg
        cand = None
        near = compl <= 1e2 * tol * nu0 * max(abs(y), ap) or it == max_iter
        if (near or feas) and (gval >= 0 or best is not None):
            # gv < 0: v^H Z v >= gv ||v||^2 >= gv Nt a_max with a_max = f_best / nu (any point better
            # than the best one has nu a <= f), so the bound stays valid
            ev["phi"] = dual.phi(ev) + (min(gval, 0.0) * Nt * best[3] / nu0 if gval < 0 and best is not None else 0.0)
            phib = max(phib, ev["phi"])
        if feas:
            cand = (X, vv, ap)
        elif near:
            # near the optimum (complementarity small): the steered point certifies the gap
            cand = dual.steer(X, vv)
            if cand[0] is None:
                cand = None
        if cand is not None:
            fp = dual.objective(*cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
        if best is not None and best[3] - phib <= tol * abs(best[3]):
            break
        # the W-domain boundary (beta lam_max(L M L) -> 1; x*(z) blows up, a >> y): the P2-1 dual
        # does not close its gap there (seen as a stall); give up early, the SCA takes over
        blow = blow + 1 if (ap > 5 * abs(y) and getattr(dual, "margin", 0.0) > 0.999) else 0
        if blow >= 3:
            break
        # residuals
        r1 = ev["grad"] - s - tau * ggrad + y * E
        mu_c = (float(z @ s) + tau * sg) / (n + 1)
        H0 = ev["H"] - tau * gv_hess(ev) if tau > gv_hess_at * nu0 * abs(y) else ev["H"]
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
            if not budget.trial_fits():      # a trial point costs about half an iteration
                interrupted = True
                break
            zn = z + alpha * dz
            zn[:P] += (nu0 - float(E @ zn)) / P
            if np.min(zn) > 0:
                dm = dual.domain(zn)      # a rejected trial costs two factorisations only
                n_eval += 1
                if dm is not None:
                    en = dual.complete(dm, hess=False)
                    # x*(z) blowing up (z running into the W-domain edge, where phi -> -inf): shorter step
                    if en is not None and (float(np.max(en["p"])) <= blow_at * max(abs(y + alpha * dy), ap) or alpha < 1e-3):
                        en = dual.hessian(en)     # only for the accepted trial
                        break
                en = None
            alpha *= 0.5
        if en is None:
            break
        z, s, tau, y, ev = zn, s + alpha * ds, tau + alpha * dtau, y + alpha * dy, en
        sg += alpha * dsg
        budget.note(t_it)
    if accept is not None and (best is None or best[3] - phib > accept * abs(best[3])):
        # no certificate (typically the dual optimum on the W-domain edge, where Q is singular): the
        # last iterate steered onto the SNR is a feasible candidate too
        best = steered(ev, z, tau, best)
    if best is None:
        return None
    return best, phib, it, n_eval, interrupted


class Deadline(Budget):
    """An iteration starts while ``deadline`` has not passed (the row forms' IPMs)."""

    def __init__(self, deadline, clock):
        self.deadline, self.clock = deadline, clock

    def expired(self) -> bool:
        return self.deadline is not None and self.clock() >= self.deadline


def p22_ipm_loop(evaluate: Callable[[np.ndarray], dict | None], candidate: Callable[[dict, np.ndarray], tuple],
                 objective: Callable[..., float], z: np.ndarray, E: np.ndarray, P: int, nu0: float, tol: float,
                 max_iter: int, budget: Budget, *, clock_first: bool, stall_stop: bool, clip_predictor: bool,
                 central_lift: bool) -> tuple[tuple, int, bool] | None:
    """Maximise a P2-2 dual phi over {z >= 0, E^T z = nu0} (P power multipliers first) by Mehrotra's
    predictor-corrector, from the start z (``p22_dual._dual_ipm`` row forms, ``slot_p22.p22_ipm`` per slot).

    KKT of min -phi: -grad phi - s + y E = 0, E^T z = nu0, z s = 0; at the solution y = a and s the
    primal slacks.  ``evaluate(z)``: dict with 'p', 'l', 'H' (or None: no start / stop);
    ``candidate(ev, z)``: the primal point recovered from x*(z) and its duality gap, (x, v, a, f or None,
    gap); stop when gap <= tol f (f = nu0 a when None).  The forms differ in: the deadline checked
    before the gap test (``clock_first``) or after it; a stop after 3 stalled iterations near the
    rounding floor (``stall_stop``); the predictor step clipped at 1 (``clip_predictor``); slacks lifted
    to the central path's neighbourhood (``central_lift``).  Returns None when the start does not
    evaluate (or fit), else ((x, v, a, f, z, gap) of the smallest gap, iterations, interrupted)."""
    n = z.size
    if not budget.begin():
        return None
    t_it = budget.tick()
    ev = evaluate(z)
    if ev is None:
        return None
    budget.note(t_it)
    y = float(np.max(ev["p"]))
    g = np.concatenate([-ev["p"], ev["l"]])
    s = np.maximum(y * E - g, 1e-3 * max(abs(y), 1e-300))
    best = None
    best_gap = np.inf
    stall = 0
    it = 0
    interrupted = False
    for it in range(1, max_iter + 1):
        Xp, vp, ap, fp, gap = candidate(ev, z)
        if best is None or gap < best[5]:
            best = (Xp, vp, ap, fp, z.copy(), gap)
        if clock_first and budget.expired():
            interrupted = True  # under a deadline: the caller checks the point's true SNR
            break
        fscale = nu0 * ap if fp is None else fp      # nu0 a <= f: a conservative scale
        if gap <= tol * fscale:
            break
        if stall_stop:
            stall = stall + 1 if (gap > 0.5 * best_gap and gap < 1e-4 * fscale) else 0
            best_gap = min(best_gap, gap)
            if stall >= 3:          # rounding floor (cond(N A + diag mu) ~ 1/min mu): keep the best point
                break
        if not clock_first and budget.expired():
            interrupted = True
            break
        t_it = budget.tick()
        rd = np.concatenate([-ev["p"], ev["l"]]) - s + y * E
        step = _newton_step(ev["H"], rd, z, s, E, _one_or_below if clip_predictor else _as_is)
        if step is None:
            break
        dz, ds, dy, alpha = step
        zn = z + alpha * dz
        corr = (nu0 - float(E @ zn)) / P      # keep E^T z = nu0 exactly (rounding)
        if np.min(zn[:P]) + corr > 0:
            zn[:P] += corr
        en = evaluate(zn)
        if en is None:
            break
        sn = s + alpha * ds
        if central_lift:
            # stay near the central path: no pair z_i s_i below 1e-3 of the mean (else z_i and s_i
            # collapse together, seen at 1e-50, and the method stalls); the dual residual absorbs the lift
            sn = np.maximum(sn, 1e-3 * float(zn @ sn) / n / zn)
        z, s, y, ev = zn, sn, y + alpha * dy, en
        budget.note(t_it)
    assert best is not None          # set on the first iteration
    Xp, vp, ap, fp, zb, gap = best
    if fp is None:
        fp = objective(Xp, vp, ap)
    return (Xp, vp, ap, fp, zb, gap), it, interrupted
