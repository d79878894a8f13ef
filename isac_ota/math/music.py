"""MUSIC angle estimation (Appendix A, eq. (MUSIC output)).

Sigma = sum_t xi[t] xi[t]^H (NOTES 15); the noise subspace F_perp is all but the M largest
eigenvectors; the spectrum 1 / ||F_perp^H a(alpha)||^2 is searched on [0, pi] (NOTES 1: cos is
even, [0, 2 pi) only mirrors). With ``normalize`` a(alpha) is scaled to unit norm, which matters in
the uplink where a = W_S psi has an angle-dependent norm (nulling shrinks it near the UAVs).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isac_ota.math.channels import steering


def angle_grid(points: int) -> np.ndarray:
    return np.linspace(0.0, np.pi, int(points))


@dataclass(frozen=True)
class MusicResult:
    alpha: float            # estimated angle (rad)
    grid: np.ndarray        # (G,) angles
    spectrum_db: np.ndarray  # (G,) 10 log10 of the MUSIC output


def music(snapshots: np.ndarray, steer_grid: np.ndarray, grid: np.ndarray, sources: int = 1,
          normalize: bool = True, refine: bool = True) -> MusicResult:
    """snapshots (d, T): xi[t] as columns; steer_grid (d, G): a(alpha) on ``grid``."""
    X = np.asarray(snapshots)
    Sigma = X @ X.conj().T
    w, V = np.linalg.eigh(Sigma)           # ascending
    d = V.shape[1]
    if d - sources <= 0:
        raise ValueError("MUSIC needs at least sources + 1 dimensions (d >= 2 for one object)")
    # ||F_perp^H a||^2 = ||a||^2 - ||F_s^H a||^2 (V is unitary, F_s the `sources` largest
    # eigenvectors): `sources` inner products per grid point instead of d - sources, the same
    # spectrum up to rounding (floored at 1e-15 ||a||^2, the cancellation's noise level)
    norm2 = np.sum(np.abs(steer_grid) ** 2, axis=0)
    F_s = V[:, d - sources:]
    proj = norm2 - np.sum(np.abs(F_s.conj().T @ steer_grid) ** 2, axis=0)
    proj = np.maximum(proj, 1e-15 * norm2)
    if normalize:
        proj = proj / np.maximum(norm2, 1e-300)
    spec = 1.0 / np.maximum(proj, 1e-300)
    i = int(np.argmax(spec))
    alpha = float(grid[i])
    if refine and 0 < i < len(grid) - 1:
        # parabolic interpolation of the log spectrum around the peak
        y0, y1, y2 = np.log(spec[i - 1 : i + 2])
        den = y0 - 2 * y1 + y2
        if den < 0:
            alpha += 0.5 * (y0 - y2) / den * (grid[1] - grid[0])
    return MusicResult(alpha, grid, 10 * np.log10(spec))


def steer_for(grid: np.ndarray, M: int, W_S: np.ndarray | None = None) -> np.ndarray:
    """a(alpha) on the grid: W_S psi(alpha, Nr) (uplink) or psi(alpha, Nr) (downlink)."""
    P = steering(grid, M)
    return P if W_S is None else W_S @ P
