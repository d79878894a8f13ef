"""Small dense linear algebra the duals share: LAPACK Cholesky handles, the Hermitian PD inverse, the
3 x 3 inverse and largest eigenvalue in closed form, the interior-point step to the boundary."""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

_potrf, _potri, _potrs_c = sla.lapack.get_lapack_funcs(("potrf", "potri", "potrs"), (np.zeros(1, complex),))
_dpotrf, _dpotrs = sla.lapack.get_lapack_funcs(("potrf", "potrs"), (np.zeros(1),))
_ztrsm = sla.blas.get_blas_funcs("trsm", (np.zeros(1, complex),))
_dsyrk = sla.blas.get_blas_funcs("syrk", (np.zeros(1),))


def _hpd_inv(K):
    """Inverse of a Hermitian positive definite matrix (Cholesky, LAPACK potrf/potri)."""
    c, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError("not positive definite")
    X, info = _potri(c, lower=False, overwrite_c=True)
    if info != 0:
        raise np.linalg.LinAlgError("potri failed")
    return _herm_upper(X)


_UPPER: dict = {}


def _herm_upper(X):
    """The Hermitian matrix whose upper triangle (diagonal included) is that of X (LAPACK leaves the
    lower triangle unspecified)."""
    n = X.shape[0]
    m = _UPPER.get(n)
    if m is None:
        m = _UPPER[n] = np.triu(np.ones((n, n), bool))
    return np.where(m, X, X.conj().T)



def _max_step_all(*pairs) -> float:
    """min over (x, dx) pairs of the largest step keeping x + alpha dx >= 0 (inf if none limits):
    one pass over the concatenated vectors instead of a call per pair."""
    x = np.concatenate([p[0] for p in pairs])
    dx = np.concatenate([p[1] for p in pairs])
    neg = dx < 0
    if not neg.any():
        return np.inf
    return float(np.min(x[neg] / -dx[neg]))


def _inv3(S):
    """Inverse of a 3 x 3 matrix by cofactors (np.linalg.solve's call overhead is ~30 us; this runs on
    every line-search trial of the P2-1 dual)."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if det == 0:
        raise np.linalg.LinAlgError("singular 3 x 3 system")
    return np.array([[A, c * h - b * i, b * f - c * e],
                     [B, a * i - c * g, c * d - a * f],
                     [C, b * g - a * h, a * e - b * d]]) / det


def sym3_max_eig(M, lam) -> float:
    """Largest eigenvalue of L M L, L = diag(sqrt(lam)), M symmetric 3 x 3 (the trigonometric closed
    form in Python floats: a tenth of eigvalsh's call overhead, it runs on every line-search trial)."""
    (m00, m01, m02), (_, m11, m12), (_, _, m22) = M if isinstance(M, tuple) else M.tolist()
    l0, l1, l2 = (max(float(x), 0.0) for x in lam)
    a00, a11, a22 = m00 * l0, m11 * l1, m22 * l2
    a01, a02, a12 = m01 * math.sqrt(l0 * l1), m02 * math.sqrt(l0 * l2), m12 * math.sqrt(l1 * l2)
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-300:
        return q
    p = math.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = max(-1.0, min(1.0, det / (2.0 * p ** 3)))
    return q + 2.0 * p * math.cos(math.acos(r) / 3.0)




def steer_candidates(q: float, cm: float, dv2: float, p0, p1, p2) -> np.ndarray:
    """The betas where moving along the steering direction can first meet the sensing rows: 0 and,
    taken just above it, every positive root of f_m(beta) = (cm + beta)^2 + dv2 - q' (p0 + beta p1 +
    beta^2 p2)_m (q' = q (1 + 1e-9); ``p0``, ``p1``, ``p2`` one entry per power row, any shape), sorted.
    The smallest feasible beta is among them (the starts and the per-slot form's steer both search them)."""
    qq = q * (1 + 1e-9)
    A2 = 1.0 - qq * p2
    B1 = 2.0 * cm - qq * p1
    C0 = cm * cm + dv2 - qq * p0
    disc = B1 * B1 - 4.0 * A2 * C0
    okd = disc >= 0
    sq = np.sqrt(np.where(okd, disc, 0.0))
    qr = -0.5 * (B1 + np.where(B1 >= 0, sq, -sq))   # the stable form of both roots: qr / A2 and C0 / qr
    with np.errstate(divide="ignore", invalid="ignore"):
        roots = np.concatenate([np.where(okd, qr / A2, np.nan).ravel(), np.where(okd, C0 / qr, np.nan).ravel()])
    roots = roots[np.isfinite(roots) & (roots > 0)]
    return np.concatenate([[0.0], np.sort(roots) * (1 + 1e-12)])
