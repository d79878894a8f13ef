"""The interior-point loop shared by the SNR-free duals: maximise a concave phi(mu) over the simplex
{mu >= 0, sum(mu) = nu0} by Mehrotra's predictor-corrector (``slot_p22.free_ipm``: 3 Nt multipliers;
``slot_relax.relax_ipm``: S Nt).  The gradient of -phi is -p (the power rows at x*(mu)), its Hessian H;
x*(mu) is primal feasible with a = max p, so the gap nu0 a - mu.p is exact.

The P2-2 / P2-1 duals (``p22_dual._dual_ipm``, ``slot_p22.p22_ipm``, ``p21_dual._nc_ipm``,
``slot_p21.slot_ipm``) keep their own loops: they add SNR rows, primal repair, a v-row slack and
line searches that differ between the row forms and the per-slot form."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from isac_ota.math.downlink.linalg import _dpotrf, _dpotrs, _max_step_all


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
        ap = float(np.max(ev["p"]))
        gap = nu0 * ap - float(z @ ev["p"])
        if best is None or gap < best[3]:
            best = (ev[point], ap, z.copy(), gap)
        if gap <= tol * nu0 * ap:          # nu a <= f: a conservative scale
            break
        if not fits():
            interrupted = True
            break
        t_it = clock()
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
        al = min(_max_step_all((z, dz), (s, ds)), 1.0)
        mu_aff = float((z + al * dz) @ (s + al * ds)) / n
        sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
        dz, ds, dy = solve(z * s + dz * ds - sigma * mu_c)
        alpha = min(1.0, 0.99 * _max_step_all((z, dz), (s, ds)))
        zn = z + alpha * dz
        zn *= nu0 / zn.sum()
        en = evaluate(zn)
        if en is None:
            break
        z, s, y, ev = zn, s + alpha * ds, y + alpha * dy, en
        note(clock() - t_it)
    assert best is not None          # set on the first iteration
    return best, it, interrupted
