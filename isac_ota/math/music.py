"""MUSIC angle estimation (Appendix A, eq. (MUSIC output)).

Sigma = sum_t xi[t] xi[t]^H (NOTES 15); the noise subspace F_perp is all but the M largest
eigenvectors; the estimate is the angle that maximises 1 / ||F_perp^H a(alpha)||^2 on [0, pi]
(NOTES 1: cos is even, [0, 2 pi) only mirrors). With ``normalize`` a(alpha) is scaled to unit norm,
which matters in the uplink where a = W_S psi has an angle-dependent norm (nulling shrinks it near
the UAVs).

Two estimators:

* ``music_ula`` (the BS's): the array is the ULA, a(alpha) = W psi(alpha, M) (W = W_S in the
  uplink, the identity in the downlink). With u = pi cos(alpha) both ||F_perp^H a||^2 and ||a||^2
  are real trigonometric polynomials of degree M-1 in u (the root-MUSIC polynomial on the unit
  circle), whose coefficients are the autocorrelations of the rows of W and of F_s^H W (one FFT
  each). The spectrum is evaluated on the grid from the coefficients (no d x M x G product), the
  grid peak locates the right lobe, and a safeguarded Newton iteration on the derivative finds the
  continuous maximum inside the peak's grid cell: the estimate carries no grid bias, its error is
  the noise's (tests/test_music.py, benchmarks/music.py).
* ``music`` (generic steering table): grid peak plus a parabola through the log spectrum; kept for
  arbitrary arrays and as the old baseline (``radar.music_refine = parabola``). Its parabola has a
  bias of up to ~1.5e-4 rad on the default 1e-3 rad grid, which floors the error at high SNR.
"""
from __future__ import annotations

import numpy as np

from isac_ota.math.channels import steering


def angle_grid(points: int) -> np.ndarray:
    return np.linspace(0.0, np.pi, int(points))


class MusicResult:
    """alpha (rad), the grid and the MUSIC output on it (``spectrum_db``, 10 log10; computed on first
    access when the estimator did not need it), and the refinement's Newton iterations."""

    __slots__ = ("alpha", "grid", "_spec", "iterations")

    def __init__(self, alpha: float, grid: np.ndarray, spectrum_db, iterations: int = 0):
        self.alpha = float(alpha)
        self.grid = grid
        self._spec = spectrum_db          # (G,) array, or a zero-argument callable returning it
        self.iterations = int(iterations)

    @property
    def spectrum_db(self) -> np.ndarray:
        if callable(self._spec):
            self._spec = self._spec()
        return self._spec

    def __repr__(self) -> str:
        return f"MusicResult(alpha={self.alpha!r}, grid=<{len(self.grid)}>, iterations={self.iterations})"


def _check(X: np.ndarray, sources: int) -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] < 1:
        raise ValueError(f"MUSIC needs snapshots as a (d, T) array with T >= 1, got shape {X.shape}")
    if X.shape[0] - sources <= 0:
        raise ValueError("MUSIC needs at least sources + 1 dimensions (d >= 2 for one object)")
    if not np.all(np.isfinite(X)):
        raise ValueError("MUSIC snapshots contain non-finite values")
    return X


def signal_subspace(X: np.ndarray, sources: int = 1) -> np.ndarray:
    """F_s (d, sources): the eigenvectors of Sigma = X X^H of the ``sources`` largest eigenvalues,
    from the thin SVD of X (d x T, T <= 6 here: cheaper than the d x d eigendecomposition)."""
    if sources <= X.shape[1]:
        U, _, _ = np.linalg.svd(X, full_matrices=False)
        return U[:, :sources]
    w, V = np.linalg.eigh(X @ X.conj().T)   # more sources than snapshots: Sigma is rank deficient
    return V[:, V.shape[1] - sources:]


def music(snapshots: np.ndarray, steer_grid: np.ndarray, grid: np.ndarray, sources: int = 1,
          normalize: bool = True, refine: bool = True) -> MusicResult:
    """snapshots (d, T): xi[t] as columns; steer_grid (d, G): a(alpha) on ``grid``. Grid peak, then
    (``refine``) a parabola through the log spectrum of the peak and its two neighbours."""
    X = _check(snapshots, sources)
    F_s = signal_subspace(X, sources)
    # ||F_perp^H a||^2 = ||a||^2 - ||F_s^H a||^2 (F_perp, F_s complementary orthonormal bases):
    # `sources` inner products per grid point instead of d - sources (floored at 1e-15 ||a||^2, the
    # cancellation's noise level)
    norm2 = np.sum(np.abs(steer_grid) ** 2, axis=0)
    proj = norm2 - np.sum(np.abs(F_s.conj().T @ steer_grid) ** 2, axis=0)
    proj = np.maximum(proj, 1e-15 * norm2)
    if normalize:
        proj = proj / np.maximum(norm2, 1e-300)
    spec = 1.0 / np.maximum(proj, 1e-300)
    i = int(np.argmax(spec))
    alpha = float(grid[i])
    if refine and 0 < i < len(grid) - 1:
        y0, y1, y2 = np.log(spec[i - 1 : i + 2])
        den = y0 - 2 * y1 + y2
        if den < 0:
            alpha += 0.5 * (y0 - y2) / den * (grid[1] - grid[0])
    return MusicResult(alpha, grid, 10 * np.log10(spec))


# ---------------------------------------------------------------------------- ULA, continuous

def _autocorr(P: np.ndarray, M: int) -> np.ndarray:
    """c (M,) complex with sum_i |sum_n P[i, n] e^{j n u}|^2 = Re{c_0 + 2 sum_{k>=1} c_k e^{-j k u}}:
    c_k = sum_i sum_n P[i, n] conj(P[i, n + k]), the rows' summed autocorrelation (via one FFT)."""
    L = 1 << int(np.ceil(np.log2(max(2 * M - 1, 2))))
    F = np.fft.fft(P, n=L, axis=1)
    r = np.fft.ifft(np.sum(np.abs(F) ** 2, axis=0))
    return np.conj(r[:M])


class UlaMusic:
    """MUSIC for a(alpha) = W psi(alpha, M), psi the M-element half-wavelength ULA.

    With u = pi cos(alpha) (alpha in [0, pi] covers u in [-pi, pi], the whole circle) and z = e^{ju}:
    W psi = sum_n W[:, n] z^n, so ||a||^2 = sum_i |p_i(z)|^2 and ||F_s^H a||^2 = sum_s |q_s(z)|^2,
    p_i the rows of W and q_s those of F_s^H W; each is Re{c_0 + 2 sum_k c_k z^-k}, c the rows'
    summed autocorrelation. The MUSIC cost q(u) = ||F_perp^H a||^2 / ||a||^2 (or the numerator alone,
    unnormalised) is then a ratio of two trigonometric polynomials of degree M-1 (the root-MUSIC
    polynomial on the unit circle), evaluated with its first two derivatives at O(M) cost anywhere.

    Search: q on a uniform u grid of L = ``search`` points (one FFT; default >= 32 per 2 pi / M, so
    each main lobe holds >= 64 samples and, by Bernstein's inequality for the degree-(M-1)
    numerator, a lobe's sample lies within (M-1)^2 (pi/L)^2 / 2 < 0.005 of its minimum), then a
    safeguarded Newton iteration on q' in the bracket of each sampled local minimum, best sample
    first, while a sample is within that margin of the best refined minimum (at most 4); the lowest
    refined minimum wins. One source: the estimate is the single maximum. The grid
    (``radar.music_grid``) only sets where the reported spectrum is evaluated
    (``MusicResult.spectrum_db``, computed on first access).
    """

    def __init__(self, grid: np.ndarray, M: int, search: int | None = None, max_newton: int = 30):
        self.grid = np.asarray(grid, float)
        self.M = int(M)
        if self.M < 2:
            raise ValueError("MUSIC on a ULA needs M >= 2 elements")
        self.L = int(search) if search else 1 << int(np.ceil(np.log2(32 * self.M)))
        if self.L < 2 * self.M - 1:
            raise ValueError(f"search grid of {self.L} points is below 2 M - 1 = {2 * self.M - 1}")
        self.max_newton = int(max_newton)
        self.margin = 0.5 * (self.M - 1) ** 2 * (np.pi / self.L) ** 2
        self._k = np.arange(self.M, dtype=float)
        self._basis: tuple[np.ndarray, np.ndarray] | None = None   # (cos, sin) of the display grid, built on first use

    # -- the polynomial ---------------------------------------------------------------------------
    def _coeffs(self, F_s: np.ndarray, W: np.ndarray | None, normalize: bool) -> np.ndarray:
        """(2, M) complex: row 0 the numerator ||F_perp^H a||^2, row 1 the denominator ||a||^2
        (a constant 1 when not normalising); k >= 1 terms already doubled."""
        M = self.M
        C = np.zeros((2, M), complex)
        if W is None:
            C[1, 0] = M                                          # ||psi||^2 = M
            C[0] = -_autocorr(F_s.conj().T, M)
        else:
            C[1] = _autocorr(W, M)
            C[0] = -_autocorr(F_s.conj().T @ W, M)
        C[0] += C[1]
        C[:, 1:] *= 2.0
        if not normalize:
            C[1] = 0.0
            C[1, 0] = 1.0
        return C

    def _values(self, C: np.ndarray, u: float):
        """(q, q', q'') at u of q = f_0 / f_1, f_i(u) = sum_k Re{C[i, k] e^{-j k u}}."""
        k = self._k
        e = C * np.exp(-1j * k * u)
        ke = k * e
        n, d = np.sum(e.real, axis=1)
        n1, d1 = np.sum(ke.imag, axis=1)
        n2, d2 = -np.sum((k * ke).real, axis=1)
        q = n / d
        q1 = (n1 - q * d1) / d
        return q, q1, (n2 - 2.0 * q1 * d1 - q * d2) / d

    def _newton(self, C: np.ndarray, a: float, b: float, u: float) -> tuple[float, float, int]:
        """Minimise q on [a, b] (q'(a) < 0 < q'(b)) from u: Newton on q', bisection when a step
        leaves the bracket or the curvature is not positive. Returns (q, u, iterations)."""
        q, g, h = self._values(C, u)
        best_q, best_u = q, u
        it = 0
        tol = 1e-9    # in u: alpha to ~1e-9 rad, at the rounding level of q' near the minimum
        for it in range(1, self.max_newton + 1):
            if h > 0 and abs(g) <= tol * h:
                break      # the Newton step is below the tolerance: u is the minimum
            un = u - g / h if h > 0 else 0.5 * (a + b)
            if not (a < un < b):
                un = 0.5 * (a + b)
            u = un
            q, g, h = self._values(C, u)
            if q < best_q:
                best_q, best_u = q, u
            if g < 0:
                a = u
            else:
                b = u
            if b - a <= tol:
                break
        return best_q, best_u, it

    def _spectrum_db(self, C: np.ndarray) -> np.ndarray:
        if self._basis is None:
            ku = self._k[:, None] * (np.pi * np.cos(self.grid))[None, :]
            self._basis = (np.cos(ku), np.sin(ku))
        cos, sin = self._basis
        f = C.real @ cos + C.imag @ sin                      # (2, G): Re{c e^{-jku}}
        den = np.maximum(f[1], 1e-300)
        q = np.maximum(f[0], 1e-15 * den) / den
        return -10.0 * np.log10(q)

    # -- one estimate -----------------------------------------------------------------------------
    def estimate(self, snapshots: np.ndarray, W: np.ndarray | None = None, sources: int = 1,
                 normalize: bool = True) -> MusicResult:
        """snapshots (d, T) = W r[t] (or r[t] when W is None, d = M); W (d, M). The angle in [0, pi]
        that maximises the MUSIC output (the continuous optimum, no grid)."""
        X = _check(snapshots, sources)
        if W is not None and (np.ndim(W) != 2 or W.shape != (X.shape[0], self.M)):
            raise ValueError(f"W must be ({X.shape[0]}, {self.M}), got {np.shape(W)}")
        if W is None and X.shape[0] != self.M:
            raise ValueError(f"downlink snapshots must have {self.M} rows, got {X.shape[0]}")
        F_s = signal_subspace(X, sources)
        C = self._coeffs(F_s, W, normalize)
        L = self.L
        f = np.fft.fft(C, n=L, axis=1).real                  # f_i(u_l), u_l = 2 pi l / L
        den = np.maximum(f[1], 1e-300)
        q = np.maximum(f[0], 0.0) / den
        h = 2.0 * np.pi / L
        cand = np.flatnonzero((q <= np.roll(q, 1)) & (q <= np.roll(q, -1)))
        best = (np.inf, 0.0)
        iters = 0
        if cand.size:
            # in increasing order of the sample; a lobe whose sample exceeds the best refined
            # minimum by more than the sampling margin cannot hold the maximum
            for l in cand[np.argsort(q[cand])][:4]:
                if q[l] - self.margin >= best[0]:
                    break
                u0 = l * h
                if self._brackets(C, u0, h):
                    ql, ul, it = self._newton(C, u0 - h, u0 + h, u0)
                else:   # no sign change of q' around the sample (a flat stretch): keep the sample
                    ql, ul, it = q[l], u0, 0
                iters += it
                if ql < best[0]:
                    best = (ql, ul)
        else:   # not reached (a circular sequence has a minimum); u = 0, alpha = pi/2
            best = (q[0], 0.0)
        u = (best[1] + np.pi) % (2.0 * np.pi) - np.pi
        alpha = float(np.arccos(np.clip(u / np.pi, -1.0, 1.0)))
        return MusicResult(alpha, self.grid, lambda: self._spectrum_db(C), iters)

    def _brackets(self, C: np.ndarray, u0: float, h: float) -> bool:
        return self._values(C, u0 - h)[1] < 0.0 < self._values(C, u0 + h)[1]


def steer_for(grid: np.ndarray, M: int, W_S: np.ndarray | None = None) -> np.ndarray:
    """a(alpha) on the grid: W_S psi(alpha, Nr) (uplink) or psi(alpha, Nr) (downlink)."""
    P = steering(grid, M)
    return P if W_S is None else W_S @ P
