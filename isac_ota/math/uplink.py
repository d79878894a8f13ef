"""Uplink post-processing: Gamma_perp, Upsilon, W_R (control) and W_S (sensing), Section IV.

Stacking (NOTES 2): r_k = vec([r[1..6]]^T), antenna-major: r[6 i + t] is slot t of antenna i.
The uplink map is then (H kron I6) gamma x_k with x stacked UAV-major.

Echo (NOTES 3): Xi = G kron I6 and col(Xi) = span(psi_r) kron C^6, so Gamma_perp = Gamma0 kron I6
with Gamma0 the (Nr-1) x Nr orthonormal row basis of the complement of psi_r (NOTES 4).

W_R (NOTES 5, corrected): W = -(R + B^H P B)^-1 B^H P A Upsilon^H (Upsilon Upsilon^H + sigma^2 I)^-1
and W_R = W Gamma_perp. With K = I_N kron Kbar this is W_R = -(C kron Kbar),
C = H^H Gamma0^H (Gamma0 H H^H Gamma0^H + sigma^2 I)^-1 Gamma0
  = (H^H P_perp H + sigma^2 I)^-1 H^H P_perp,  P_perp = I - psi psi^H / Nr.
The printed eq. (W) lacks a conjugate on the first Kronecker factor; it gives
C_printed = H^H Gamma0^H conj(S0)^-1 Gamma0 (basis dependent; Gamma0 as computed here).
Nothing of Kronecker size is built: only N x Nr or (Nr-1) x (Nr-1) solves.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla


def gamma0(psi_r: np.ndarray) -> np.ndarray:
    """(Nr-1, Nr) orthonormal rows spanning the orthogonal complement of psi_r (NOTES 4)."""
    Nr = psi_r.shape[0]
    q, _ = np.linalg.qr(psi_r.reshape(Nr, 1), mode="complete")
    return q[:, 1:].conj().T


def gamma_perp(psi_r: np.ndarray) -> np.ndarray:
    """Gamma_perp = Gamma0 kron I6, (6Nr-6) x 6Nr. For tests and small sizes only."""
    return np.kron(gamma0(psi_r), np.eye(6))


def upsilon(H: np.ndarray, psi_r: np.ndarray) -> np.ndarray:
    """Upsilon = Gamma_perp (H kron I6) (H including gamma). For tests and small sizes only."""
    return np.kron(gamma0(psi_r) @ H, np.eye(6))


def combiner(H: np.ndarray, psi_r: np.ndarray, sigma2: float, form: str = "corrected") -> np.ndarray:
    """C (N, Nr) with W_R = -(C kron Kbar). H is gamma * H_ul (Nr, N); psi_r the echo direction."""
    Nr, N = H.shape
    if form == "corrected":
        if N <= Nr - 1:
            # push-through form: one N x N solve
            PH = H - np.outer(psi_r, psi_r.conj() @ H) / Nr
            M = H.conj().T @ PH + sigma2 * np.eye(N)
            return np.linalg.solve(M, PH.conj().T)
        G0 = gamma0(psi_r)
        T = G0 @ H
        S0 = T @ T.conj().T + sigma2 * np.eye(Nr - 1)
        return T.conj().T @ np.linalg.solve(S0, G0)
    if form == "printed":
        G0 = gamma0(psi_r)
        T = G0 @ H
        S0 = T @ T.conj().T + sigma2 * np.eye(Nr - 1)
        return T.conj().T @ np.linalg.solve(S0.conj(), G0)
    raise ValueError(f"unknown W_R form {form!r}; choose corrected or printed")


def W_R(C: np.ndarray, Kbar: np.ndarray) -> np.ndarray:
    """The full control-centric matrix W_R = -(C kron Kbar), (3N, 6Nr). Small sizes only."""
    return -np.kron(C, Kbar)


def control_from_slots(C: np.ndarray, Kbar: np.ndarray, R_slots: np.ndarray) -> np.ndarray:
    """u = Re{W_R r} (NOTES 6) without building W_R: R_slots (Nr, 6) holds r[1..6] as columns.
    Returns (N, 3): u^(n) = -Re{Kbar (C R)[n, :]^T}."""
    return -np.real(C @ R_slots) @ Kbar.T


def sensing_dim(Nr: int, N: int, requested: int = 0) -> int:
    """d for W_S: requested, else Nr - N when that leaves room for MUSIC, else 2 (NOTES 16)."""
    if requested:
        return int(requested)
    return max(Nr - N, min(2, Nr))


def sensing_matrix(H: np.ndarray, d: int) -> np.ndarray:
    """W_S = D^H with D the d left singular vectors of H_ul of least singular values (Section IV-B).

    With the default d = Nr - N and H of full column rank these span the orthogonal complement of
    range(H) (singular values 0), which a complete QR gives at a fifth of the SVD's cost; MUSIC only
    sees the subspace (its spectrum is invariant under a unitary change of basis of W_S's rows)."""
    Nr, N = H.shape
    if 0 < N < Nr and d == Nr - N:
        Q, Rq = sla.qr(H, mode="full", check_finite=False)
        dg = np.abs(np.diagonal(Rq))
        if dg.min() > 1e-10 * dg.max():
            return Q[:, N:].conj().T
    U, _, _ = np.linalg.svd(H, full_matrices=True)
    return U[:, U.shape[1] - d:].conj().T


def objective_ineq(Wmat, Ups, Gp, Psi1, Psi2, A, sigma2) -> float:
    """The Frobenius bound (ineq): ||Psi1 W Upsilon + Psi2 A||_F^2 + sigma^2 ||Psi1 W Gamma_perp||_F^2."""
    a = Psi1 @ Wmat @ Ups + Psi2 @ A
    b = Psi1 @ Wmat @ Gp
    return float(np.linalg.norm(a) ** 2 + sigma2 * np.linalg.norm(b) ** 2)
