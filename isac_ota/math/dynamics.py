"""Swarm dynamics and the LQR gain (Section II-A, eq. (ode1)).

Plain functions on numpy arrays, named after the textbook (python-control style).
States are stacked UAV-major: x = [x^(1); ...; x^(N)], x^(n) = [p_xyz, v_xyz] (6 entries).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Abar, Bbar) of one UAV: Abar = [[I, dt I], [0, I]], Bbar = [[dt^2/2 I], [dt I]]."""
    I3 = np.eye(3)
    Abar = np.block([[I3, dt * I3], [np.zeros((3, 3)), I3]])
    Bbar = np.vstack([0.5 * dt * dt * I3, dt * I3])
    return Abar, Bbar


def swarm_matrices(n_uavs: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A = I_N kron Abar, B = I_N kron Bbar (eq. (ode1)). Dense; use only for small N."""
    Abar, Bbar = double_integrator(dt)
    return np.kron(np.eye(n_uavs), Abar), np.kron(np.eye(n_uavs), Bbar)


def dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution P of P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA (the paper's Riccati)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return 0.5 * (P + P.T)


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P) with K = (R + B'PB)^-1 B'PA, so that u = -K x is the LQR law."""
    P = dare(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def uav_lqr(dt: float, q_diag, r_diag) -> tuple[np.ndarray, np.ndarray]:
    """(Kbar, Pbar) of one UAV. With Q = I kron Qbar and R = I kron Rbar the swarm's gain is
    K = I_N kron Kbar and P = I_N kron Pbar (NOTES 5), so nothing of size 6N is ever built."""
    Abar, Bbar = double_integrator(dt)
    return dlqr(Abar, Bbar, np.diag(q_diag), np.diag(r_diag))


def step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One period of the swarm double integrator for x of shape (N, 6) and u of shape (N, 3)."""
    p, v = x[:, :3], x[:, 3:]
    return np.hstack([p + dt * v + 0.5 * dt * dt * u, v + dt * u])
