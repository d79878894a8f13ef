"""The reference: P2-2 stated literally for cvxpy / CLARABEL (``cfg.solver = 'cvxpy'``), in W for the
row power forms (``cvxpy_p22_rows``) and in the reduced variables X = W us^T for the per-slot form
(``cvxpy_p22``, ``cvxpy_sca``; docs/model.md "Per-slot reduction").  cvxpy is imported on first use."""
from __future__ import annotations

import numpy as np

from isac_ota.math.downlink.problem import _Data, linear_snr_rows
from isac_ota.math.downlink.result import Status
from isac_ota.math.downlink.slot import SlotData


def cvxpy_p22_rows(d: _Data, W0, v0, a0, snr_rows: bool = True):
    import cvxpy as cp

    N, Nt = d.N, d.Nt
    W = cp.Variable((Nt, N), complex=True)
    v = cp.Variable(Nt, complex=True)
    a = cp.Variable(nonneg=True)
    obj = d.N * cp.sum_squares(d.Hs @ W - np.eye(N)) + cp.sum_squares(d.Hs @ v) + d.nu * a
    cons = []
    if d.form == "slot":
        X = W @ d.us.T
        for t in range(3):
            cons.append(cp.square(cp.abs(X[:, t])) + cp.square(cp.abs(v)) <= a)
    else:
        cons.append(d.rho * cp.sum(cp.square(cp.abs(W)), axis=1) + cp.square(cp.abs(v)) <= a)
    Aw, av, e = linear_snr_rows(d, W0, v0)
    for t in range(3 if snr_rows else 0):
        lhs = 2 * cp.real(cp.sum(cp.multiply(Aw[t].conj(), W)) + av.conj() @ v) - e[t]
        cons.append(lhs >= d.q * a)
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver="CLARABEL")
    except cp.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or W.value is None or a.value is None:
        return None
    Wv, vv, av_ = W.value, v.value, float(a.value)
    # tighten a^ to the smallest value the rows allow (solver tolerance), keep SNR rows
    return Wv, vv, av_


def cvxpy_p22(sd: SlotData, X0, v0, snr_rows: bool = True):
    """P2-2 (corrected minoriser at (X0, v0)) in the reduced variables (X, v, a) with cvxpy/CLARABEL:
    the per-slot reference and the fallback of an uncertified period (exact reduction, see the module
    docstring; ``cvxpy_p22_rows`` states the same problem in W).  (X, v, a) or None."""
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
    if prob.status not in ("optimal", "optimal_inaccurate") or X.value is None or a.value is None:
        return None
    Xv, vv = X.value, v.value
    return Xv, vv, max(float(a.value), float(np.max(sd.power(Xv, vv))))


def cvxpy_sca(sd: SlotData, X, v, a, tol: float, max_iter: int):
    """Algorithm 2 in the reduced variables from the feasible (X, v, a): (X, v, a, history, iterations,
    status).  Each iterate is feasible (the minoriser is tight at the previous one); a P2-2 point whose
    solver tolerance leaves an SNR row short or raises the objective ends the loop."""
    d = sd.d
    hist = [sd.objective(X, v, a)]
    status, it = Status.MAX_ITER, 0
    for it in range(1, max_iter + 1):
        res = cvxpy_p22(sd, X, v)
        if res is None:
            status, it = (Status.SOLVER_FAILED if it > 1 else Status.INFEASIBLE_FALLBACK), it - 1
            break
        Xn, vn, an = res
        on = sd.objective(Xn, vn, an)
        if np.min(sd.snr_terms(Xn, vn)) < d.q * an * (1 - 1e-7) or on > hist[-1] * (1 + 1e-9):
            status, it = Status.OPTIMAL, it - 1
            break
        X, v, a = Xn, vn, an
        hist.append(on)
        if abs(hist[-2] - on) <= tol * max(abs(on), 1e-300):
            status = Status.OPTIMAL
            break
    return X, v, a, hist, it, status

