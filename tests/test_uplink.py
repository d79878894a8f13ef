"""Uplink W_R / W_S against the paper's definitions, built the slow way at small sizes."""
import numpy as np
import pytest

from isac_ota.math import uplink as ul
from isac_ota.math.channels import radar_response, steering
from isac_ota.math.dynamics import swarm_matrices, uav_lqr, dare


def _instance(N=3, Nr=5, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    H = scale * (rng.standard_normal((Nr, N)) + 1j * rng.standard_normal((Nr, N)))
    alpha = 0.7854
    return H, steering(alpha, Nr), alpha


def _brute_force_WR(H, psi_r, Nt, sigma2, dt=0.02, q=(1, 1, 1, .1, .1, .1), r=(1, 1, 1), form="corrected"):
    """Minimise the Frobenius bound (ineq) over vec(W) by dense least squares."""
    Nr, N = H.shape
    A, B = swarm_matrices(N, dt)
    Q, R = np.kron(np.eye(N), np.diag(q)), np.kron(np.eye(N), np.diag(r))
    P = dare(A, B, Q, R)
    Phi = np.block([[B.T @ P @ B + R, B.T @ P], [P @ B, P]])
    Psi = np.linalg.cholesky(Phi).conj().T          # Phi = Psi^H Psi
    Psi1, Psi2 = Psi[:, : 3 * N], Psi[:, 3 * N:]
    G = radar_response(1.0, 0.7854, Nr, Nt)
    Xi = np.kron(G, np.eye(6))
    Gp = ul.gamma_perp(psi_r)
    Ups = Gp @ np.kron(H, np.eye(6))
    # vec(Psi1 W X) = (X^T kron Psi1) vec(W), column-major vec
    M = np.vstack([np.kron(Ups.T, Psi1), np.sqrt(sigma2) * np.kron(Gp.T, Psi1)])
    rhs = -np.concatenate([(Psi2 @ A).flatten(order="F"), np.zeros(Gp.shape[1] * Psi1.shape[0])])
    w, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    W = w.reshape((3 * N, Gp.shape[0]), order="F")
    obj = ul.objective_ineq(W, Ups, Gp, Psi1, Psi2, A, sigma2)
    return W @ Gp, Xi, (Ups, Gp, Psi1, Psi2, A), obj


@pytest.mark.parametrize("sigma2", [1e-2, 0.3])
def test_WR_matches_brute_force_least_squares(sigma2):
    H, psi_r, _ = _instance()
    WR_bf, _, _, _ = _brute_force_WR(H, psi_r, 4, sigma2)
    Kbar, _ = uav_lqr(0.02, (1, 1, 1, .1, .1, .1), (1, 1, 1))
    WR = ul.W_R(ul.combiner(H, psi_r, sigma2), Kbar)
    assert np.linalg.norm(WR - WR_bf) <= 1e-9 * np.linalg.norm(WR_bf)


def test_WR_nulls_the_echo():
    for N, Nr in [(3, 5), (4, 8), (6, 5)]:
        H, psi_r, _ = _instance(N, Nr, seed=N)
        Kbar, _ = uav_lqr(0.02, (1, 1, 1, .1, .1, .1), (1, 1, 1))
        Xi = np.kron(radar_response(1e-4, 0.7854, Nr, 7), np.eye(6))
        WR = ul.W_R(ul.combiner(H, psi_r, 1e-11), Kbar)
        assert np.linalg.norm(WR @ Xi) <= 1e-9 * np.linalg.norm(WR) * np.linalg.norm(Xi)


def test_both_combiner_forms_agree_with_each_other():
    """The N x N push-through form and the (Nr-1) form are the same matrix."""
    H, psi_r, _ = _instance(4, 9, seed=3)
    G0 = ul.gamma0(psi_r)
    T = G0 @ H
    C_small = T.conj().T @ np.linalg.solve(T @ T.conj().T + 0.1 * np.eye(8), G0)
    assert np.allclose(ul.combiner(H, psi_r, 0.1), C_small, atol=1e-12)


def test_printed_form_is_worse_on_the_bound():
    H, psi_r, _ = _instance(3, 5, seed=11)
    sigma2 = 0.3
    _, _, (Ups, Gp, Psi1, Psi2, A), obj_best = _brute_force_WR(H, psi_r, 4, sigma2)
    Kbar, _ = uav_lqr(0.02, (1, 1, 1, .1, .1, .1), (1, 1, 1))
    C_pr = ul.combiner(H, psi_r, sigma2, form="printed")
    W_pr = -np.kron(C_pr, Kbar) @ Gp.conj().T   # W such that W_R = W Gamma_perp
    obj_pr = ul.objective_ineq(W_pr, Ups, Gp, Psi1, Psi2, A, sigma2)
    assert obj_pr > obj_best * (1 + 1e-6)


def test_control_from_slots_equals_WR_times_stacked_r():
    H, psi_r, _ = _instance(3, 5, seed=5)
    Kbar, _ = uav_lqr(0.02, (1, 1, 1, .1, .1, .1), (1, 1, 1))
    C = ul.combiner(H, psi_r, 1e-3)
    rng = np.random.default_rng(1)
    R = rng.standard_normal((5, 6)) + 1j * rng.standard_normal((5, 6))
    r = R.reshape(-1)  # antenna-major stacking (NOTES 2)
    u_full = np.real(ul.W_R(C, Kbar) @ r).reshape(3, 3)
    assert np.allclose(ul.control_from_slots(C, Kbar, R), u_full, atol=1e-12)


def test_sensing_matrix_nulls_uav_channels():
    H, _, _ = _instance(4, 10, seed=2)
    d = ul.sensing_dim(10, 4)
    assert d == 6
    W_S = ul.sensing_matrix(H, d)
    assert W_S.shape == (6, 10)
    assert np.linalg.norm(W_S @ H) < 1e-12 * np.linalg.norm(H)
    assert np.allclose(W_S @ W_S.conj().T, np.eye(6), atol=1e-12)
    assert ul.sensing_dim(10, 50) == 2


@pytest.mark.parametrize("M", [1, 2, 3, 7, 60, 266])
def test_channel_matrix_is_the_sum_of_path_steering_vectors(M):
    """h_n = sum_l rho_{n,l} psi(theta_{n,l}, M) [1], entry by entry, for any array size (the fast
    form builds the powers e^m by doubling)."""
    from isac_ota.math.channels import LinkDraw, channel_matrix

    rng = np.random.default_rng(7)
    n, L = 5, 4
    link = LinkDraw(rng.normal(size=(n, L)) + 1j * rng.normal(size=(n, L)), rng.uniform(0, np.pi, (n, L)))
    ref = np.stack([sum(link.rho[i, l] * steering(link.theta[i, l], M) for l in range(L)) for i in range(n)], axis=1)
    H = channel_matrix(link, M)
    assert H.shape == (M, n)
    np.testing.assert_allclose(H, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
