"""Baselines: LQR, MPC on OSQP, and the (reconstructed) Tx-power OTA controller."""
from __future__ import annotations

import numpy as np
import pytest

from isac_ota.config import Scenario
from isac_ota.math.baselines import MPC, TxPowerOTA, lqr_control
from isac_ota.math.channels import Channels, draw_channels
from isac_ota.math.dynamics import dlqr, step, swarm_matrices, uav_lqr

DT = 0.02
Q = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1)
R = (1.0, 1.0, 1.0)


def scenario(n, nr, **extra):
    ov = {"swarm.uavs": n, "bs.antennas_rx": nr, "bs.antennas_tx": nr}
    ov.update(extra)
    return Scenario().with_overrides(ov)


def start(n, seed=0):
    """Initial error: x, y ~ U(0, 100), z = 0, at rest; reference a grid at 10 m (x = e + ref)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 6))
    x[:, :2] = rng.uniform(0.0, 100.0, (n, 2))
    cols = int(np.ceil(np.sqrt(n)))
    ref = np.zeros((n, 6))
    ref[:, 0] = 50.0 + 10.0 * (np.arange(n) % cols - (cols - 1) / 2)
    ref[:, 1] = 50.0 + 10.0 * (np.arange(n) // cols - (cols - 1) / 2)
    ref[:, 2] = 10.0
    return x, ref


def closed_loop(control, n, periods, seed=0):
    """Hold-formation loop: u = control(e, x, k); returns per-period mean |e| (periods + 1,)."""
    x, ref = start(n, seed)
    err = [np.abs(x - ref).mean()]
    for k in range(periods):
        u = control(x - ref, x, k)
        x = step(x, u, DT)
        err.append(np.abs(x - ref).mean())
    return np.array(err)


def test_lqr_control_is_block_diagonal_lqr():
    Kbar, _ = uav_lqr(DT, Q, R)
    e = np.random.default_rng(1).standard_normal((4, 6))
    A, B = swarm_matrices(4, DT)
    K, _ = dlqr(A, B, np.kron(np.eye(4), np.diag(Q)), np.kron(np.eye(4), np.diag(R)))
    u = lqr_control(e, Kbar)
    assert u.shape == (4, 3)
    np.testing.assert_allclose(u.ravel(), -K @ e.ravel(), atol=1e-10)


@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_mpc_long_horizon_unbounded_matches_lqr(form):
    n = 5
    Kbar, _ = uav_lqr(DT, Q, R)
    mpc = MPC(DT, Q, R, horizon=60, accel_max=1e3, form=form)
    x, ref = start(n, 3)
    e_m, e_l = x - ref, x - ref
    for _ in range(25):
        u_m, u_l = mpc.control(e_m), lqr_control(e_l, Kbar)
        np.testing.assert_allclose(u_m, u_l, atol=1e-6, rtol=0)
        assert mpc.last_active_first == 0 and mpc.last_active_horizon == 0
        e_m, e_l = step(e_m, u_m, DT), step(e_l, u_l, DT)
    np.testing.assert_allclose(e_m, e_l, atol=1e-6, rtol=0)


def test_mpc_tight_bounds_respected_and_counted():
    n, umax = 6, 2.0
    mpc = MPC(DT, Q, R, horizon=20, accel_max=umax)
    ref_sparse = MPC(DT, Q, R, horizon=20, accel_max=umax, form="sparse")
    x, ref = start(n, 4)
    e = x - ref
    Kbar, _ = uav_lqr(DT, Q, R)
    active = 0
    for _ in range(40):
        u = mpc.control(e)
        assert np.all(np.abs(u) <= umax + 1e-12)
        # the two QP forms agree (same problem)
        np.testing.assert_allclose(u, ref_sparse.control(e), atol=1e-5)
        active += mpc.last_active_first
        e = step(e, u, DT)
    assert active > 0 and mpc.stats["active_first"] == active
    assert mpc.stats["active_horizon"] >= active
    # bounds bind: the unconstrained LQR input would exceed them
    x, ref = start(n, 4)
    assert np.abs(lqr_control(x - ref, Kbar)).max() > 5 * umax


def test_mpc_rejects_bad_arguments():
    with pytest.raises(ValueError):
        MPC(DT, Q, R, horizon=0, accel_max=1.0)
    with pytest.raises(ValueError):
        MPC(DT, Q, R, horizon=5, accel_max=0.0)
    with pytest.raises(ValueError):
        MPC(DT, Q, R, horizon=5, accel_max=1.0, terminal="bogus")


def _orthogonal_channels(n, nr):
    F = np.exp(2j * np.pi * np.outer(np.arange(nr), np.arange(n)) / nr) * 1e-3
    F = F * (1.0 + np.arange(n))[None, :]          # unequal gains, orthogonal columns
    return Channels(F, F.T.copy(), np.zeros((nr, nr)), 0.0, 0.0)


def test_txpower_orthogonal_channels_is_lqr():
    n, nr = 4, 8
    sc = scenario(n, nr, **{"bs.sigma2_dbw": -300.0})
    ctl = TxPowerOTA(sc)
    ch = _orthogonal_channels(n, nr)
    e = np.random.default_rng(2).standard_normal((n, 6))
    np.testing.assert_allclose(ctl.control(e, ch, 0), lqr_control(e, ctl.Kbar), atol=1e-9)


@pytest.mark.parametrize("combiner", ["normalised", "fixed"])
def test_txpower_control_matches_operator_model(combiner):
    """control() (simulated slots + matched filter) equals -(M kron Kbar) e without noise."""
    n, nr = 6, 8
    sc = scenario(n, nr, **{"bs.sigma2_dbw": -300.0})
    ctl = TxPowerOTA(sc, combiner=combiner)
    x, _ = start(n, 5)
    ch = draw_channels(sc, x[:, :3], 0)
    e = np.random.default_rng(3).standard_normal((n, 6))
    u = ctl.control(e, ch, 0)
    M = ctl.operator(ch.H_ul, ctl.last_powers)
    np.testing.assert_allclose(u, -M @ (e @ ctl.Kbar.T), rtol=1e-9, atol=1e-12)
    assert np.all(ctl.last_powers > 0) and np.all(ctl.last_powers <= 1 + 1e-12)
    if combiner == "normalised":
        np.testing.assert_allclose(np.diag(M), 1.0)


def test_txpower_cost_reduction_is_exact():
    """J(p1) - J(p2) from the dense one-step LQ cost equals b(||M1-I||^2 - ||M2-I||^2)."""
    n, nr = 3, 5
    sc = scenario(n, nr, **{"bs.sigma2_dbw": -300.0})
    ctl = TxPowerOTA(sc)
    x, _ = start(n, 6)
    H = draw_channels(sc, x[:, :3], 0).H_ul
    A, B = swarm_matrices(n, DT)
    K = np.kron(np.eye(n), ctl.Kbar)
    P = np.kron(np.eye(n), ctl.Pbar)
    Rr = np.eye(3 * n)

    def J(p):
        G = np.kron(ctl.operator(H, p), np.eye(3)) @ K      # u = -G e
        Acl = A - B @ G
        return np.trace(Acl.T @ P @ Acl + G.T @ Rr @ G)      # Sigma = I

    def fro(p):
        return np.sum((ctl.operator(H, p) - np.eye(n)) ** 2)

    p_opt = ctl.powers(H)
    p1 = np.ones(n)
    assert J(p_opt) <= J(p1) + 1e-12
    np.testing.assert_allclose(J(p1) - J(p_opt), ctl.b * (fro(p1) - fro(p_opt)), rtol=1e-8)


def _txpower_vs_lqr(n, nr, periods, combiner="normalised"):
    sc = scenario(n, nr)
    ctl = TxPowerOTA(sc, combiner=combiner)
    tx = closed_loop(lambda e, x, k: ctl.control(e, draw_channels(sc, x[:, :3], k), k), n, periods)
    Kbar, _ = uav_lqr(DT, Q, R)
    lq = closed_loop(lambda e, x, k: lqr_control(e, Kbar), n, periods)
    return tx, lq


def test_txpower_stable_but_much_slower_than_lqr():
    tx, lq = _txpower_vs_lqr(10, 16, 600)
    assert np.all(np.isfinite(tx))
    assert tx.max() < 2.0 * tx[0]                  # bounded
    assert tx[-1] < 0.2 * tx[0]                    # converging ...
    assert tx[-1] < tx[300] < tx[150]              # ... and still decreasing late
    assert tx[-1] > 10.0 * lq[-1]                  # ... but far slower than LQR


def test_txpower_fixed_combiner_stable():
    tx, lq = _txpower_vs_lqr(10, 16, 600, combiner="fixed")
    assert np.all(np.isfinite(tx)) and tx.max() < 2.0 * tx[0]
    assert tx[-1] < 0.5 * tx[0] and tx[-1] > 10.0 * lq[-1]


def test_txpower_honours_gamma_mode():
    """uplink.gamma_mode = power: gamma = sqrt(P_UAV)/max|Kbar e0| (the peak acceleration a UAV
    sends), not the paper's 100; the matched filter's noise grows by gamma_paper / gamma_power."""
    n, nr = 6, 8
    x, ref = start(n, 7)
    e0 = x - ref
    paper = TxPowerOTA(scenario(n, nr), combiner="fixed")
    power = TxPowerOTA(scenario(n, nr, **{"uplink.gamma_mode": "power"}), combiner="fixed", initial_error=e0)
    assert paper.gamma == 100.0
    peak = np.max(np.abs(e0 @ power.Kbar.T))
    assert power.gamma == pytest.approx(np.sqrt(0.1) / peak) and power.gamma < 0.01
    quiet = TxPowerOTA(scenario(n, nr, **{"bs.sigma2_dbw": -300.0}), combiner="fixed")
    ch = draw_channels(scenario(n, nr), x[:, :3], 0)
    u0 = quiet.control(e0, ch, 0)                                  # the noise-free matched filter
    u_paper, u_power = paper.control(e0, ch, 0), power.control(e0, ch, 0)
    assert not np.allclose(u_paper, u_power)
    # fixed combiner: the powers do not depend on gamma, so only the noise term scales, by 1/gamma
    np.testing.assert_allclose(u_power - u0, (u_paper - u0) * (paper.gamma / power.gamma), rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="initial error"):
        TxPowerOTA(scenario(n, nr, **{"uplink.gamma_mode": "power"}))


def test_txpower_gamma_mode_changes_the_simulated_run():
    from isac_ota.sim import simulate
    runs = {}
    for mode in ("paper", "power"):
        sc = scenario(6, 8, **{"controller.kind": "txpower-ota", "swarm.periods": 300, "uplink.gamma_mode": mode})
        runs[mode] = simulate(sc, progress=False).state_error
    assert runs["paper"][0] == runs["power"][0]           # same start
    # ~90 dB less uplink SNR (gamma ~3e-3 instead of 100): noisier controls, other powers
    assert abs(runs["power"][-1] - runs["paper"][-1]) > 0.03 * runs["paper"][-1]
