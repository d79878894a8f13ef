"""MUSIC: the continuous (grid-free) estimator against the grid peak, brute force and the noise,
and the BS's uplink sensing on the slots actually received."""
import numpy as np
import pytest
import scipy.optimize as so

from isac_ota import controller as ctl
from isac_ota.config import Scenario
from isac_ota.math import music as mu
from isac_ota.math import uplink as ul
from isac_ota.math.channels import draw_channels, steering
from isac_ota.reference import initial_state, make_reference

GRID = mu.angle_grid(3142)          # the default grid: 1e-3 rad
OFF_GRID = 0.7854 + 4.3e-4          # between two grid points (the parabola's bias is largest there)


def _noisy(rng, alpha, M, T, snr_db):
    s = rng.standard_normal(T) + 1j * rng.standard_normal(T)
    n = (rng.standard_normal((M, T)) + 1j * rng.standard_normal((M, T))) / np.sqrt(2)
    return np.outer(steering(alpha, M), s) + 10 ** (-snr_db / 20) * n


def test_noise_free_downlink_music_finds_object():
    Nr, alpha = 16, 0.7854
    s = np.exp(1j * np.arange(3))
    X = np.outer(steering(alpha, Nr), s)
    res = mu.music(X, mu.steer_for(GRID, Nr), GRID)
    assert abs(res.alpha - alpha) < 0.01
    assert res.spectrum_db.shape == GRID.shape
    cont = mu.UlaMusic(GRID, Nr).estimate(X)
    assert abs(cont.alpha - alpha) < 1e-9


def test_noise_free_uplink_music_after_nulling():
    rng = np.random.default_rng(0)
    Nr, N, alpha = 20, 8, 0.7854
    H = rng.standard_normal((Nr, N)) + 1j * rng.standard_normal((Nr, N))
    W_S = ul.sensing_matrix(H, ul.sensing_dim(Nr, N))
    x = rng.standard_normal((N, 6))
    s = rng.standard_normal(6) + 1j * rng.standard_normal(6)
    R = H @ x * 1e3 + np.outer(steering(alpha, Nr), s)   # strong UAV interference
    res = mu.music(W_S @ R, mu.steer_for(GRID, Nr, W_S), GRID)
    assert abs(res.alpha - alpha) < 0.01
    for normalize in (True, False):
        cont = mu.UlaMusic(GRID, Nr).estimate(W_S @ R, W_S, normalize=normalize)
        assert abs(cont.alpha - alpha) < 1e-8


def test_grid_peak_is_biased_off_grid_and_the_continuous_optimum_is_not():
    """Noise-free, the object between two grid points: the grid peak + parabola misses by ~1e-4
    rad (a fixed bias, the floor of the old Figs. 6/7); the continuous estimate is exact."""
    Nr = 60
    X = np.outer(steering(OFF_GRID, Nr), np.exp(1j * np.arange(3)))
    grid_err = abs(mu.music(X, mu.steer_for(GRID, Nr), GRID).alpha - OFF_GRID)
    cont_err = abs(mu.UlaMusic(GRID, Nr).estimate(X).alpha - OFF_GRID)
    assert grid_err > 3e-5
    assert cont_err < 1e-9


def test_error_follows_the_noise():
    """Mean error over 40 draws falls ~10x per 20 dB (the noise's sqrt(1/SNR)); the grid's stops at
    its bias."""
    rng = np.random.default_rng(4)
    Nr, um = 30, mu.UlaMusic(GRID, 30)
    steer = mu.steer_for(GRID, Nr)
    err = {}
    for snr in (10, 30, 50, 70):
        draws = [_noisy(rng, OFF_GRID, Nr, 3, snr) for _ in range(40)]
        err[snr] = (np.mean([abs(um.estimate(X).alpha - OFF_GRID) for X in draws]),
                    np.mean([abs(mu.music(X, steer, GRID).alpha - OFF_GRID) for X in draws]))
    for lo, hi in ((10, 30), (30, 50), (50, 70)):
        assert 5.0 < err[lo][0] / err[hi][0] < 20.0, err
    assert err[70][0] < 1e-6
    assert err[70][1] > 3e-5 and err[50][1] / err[70][1] < 1.5   # the grid's floor


@pytest.mark.parametrize("case", range(40))
def test_continuous_estimate_is_the_brute_force_optimum(case):
    """Against a bounded scalar search on the explicitly computed MUSIC output around the peak of
    a 40001-point grid (uplink and downlink, normalised or not, Nr 10..60, SNR 10..90 dB)."""
    rng = np.random.default_rng(100 + case)
    Nr = int(rng.choice([10, 30, 60]))
    alpha = float(rng.uniform(0.15, np.pi - 0.15))
    snr = float(rng.choice([10, 30, 60, 90]))
    uplink = bool(case % 2)
    normalize = case % 3 != 0
    X = _noisy(rng, alpha, Nr, 6 if uplink else 3, snr)
    W = None
    if uplink:
        N = int(rng.integers(1, Nr - 1))
        H = rng.standard_normal((Nr, N)) + 1j * rng.standard_normal((Nr, N))
        W = ul.sensing_matrix(H, ul.sensing_dim(Nr, N))
        X = W @ (X + H @ rng.standard_normal((N, 6)) * 10)
    res = mu.UlaMusic(GRID, Nr).estimate(X, W, normalize=normalize)
    Wm = np.eye(Nr) if W is None else W
    f = mu.signal_subspace(X)[:, 0]

    def q(a):
        A = Wm @ steering(a, Nr)
        n2 = np.sum(np.abs(A) ** 2, axis=0)
        p = n2 - np.abs(f.conj() @ A) ** 2
        return p / n2 if normalize else p

    fine = np.linspace(0.0, np.pi, 40001)
    i = int(np.argmin(q(fine)))
    bf = so.minimize_scalar(lambda a: float(q(np.array([a]))[0]), method="bounded",
                            bounds=(fine[max(i - 1, 0)], fine[min(i + 1, len(fine) - 1)]),
                            options={"xatol": 1e-12})
    assert abs(res.alpha - bf.x) < 1e-7
    assert float(q(np.array([res.alpha]))[0]) <= bf.fun + 1e-12
    # the reported spectrum is the MUSIC output on the grid, as the grid estimator computes it
    ref = mu.music(X, Wm @ steering(GRID, Nr), GRID, normalize=normalize).spectrum_db
    np.testing.assert_allclose(res.spectrum_db, ref, atol=1e-6)


@pytest.mark.parametrize("alpha", [0.02, 0.3, np.pi / 2, np.pi - 0.3, np.pi - 0.02])
def test_continuous_estimate_over_the_whole_range(alpha):
    X = np.outer(steering(alpha, 24), np.exp(1j * np.arange(3)))
    assert abs(mu.UlaMusic(GRID, 24).estimate(X).alpha - alpha) < 1e-6


def test_music_rejects_bad_input():
    with pytest.raises(ValueError, match="d >= 2"):
        mu.music(np.ones((1, 3)), np.ones((1, 5)), np.linspace(0, 1, 5))
    um = mu.UlaMusic(GRID, 8)
    X = np.ones((8, 3), complex)
    X[2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        um.estimate(X)
    with pytest.raises(ValueError, match="rows"):
        um.estimate(np.ones((7, 3)))
    with pytest.raises(ValueError, match="W must be"):
        um.estimate(np.ones((3, 3)), np.ones((3, 7)))
    with pytest.raises(ValueError, match="T >= 1"):
        um.estimate(np.ones((8, 0)))


# ------------------------------------------------------------------------ the BS's uplink sensing

def _scenario(**ov):
    base = {"swarm.uavs": 4, "swarm.periods": 3, "bs.antennas_rx": 12, "bs.antennas_tx": 12,
            "downlink.mode": "ideal"}
    base.update(ov)
    return Scenario().with_overrides(base)


def _slots(sc, bs, k):
    """Period k's 6 received slots (Nr, 6) and channel state, from the model (as simulate)."""
    x = initial_state(sc)
    ref = make_reference(sc, sc.swarm.periods)
    gamma = ctl.uplink_gamma(sc, x - ref.x[0])
    tx = np.stack([ctl.uav_uplink_samples(sc, n, k, x[n] - ref.x[k][n], gamma) for n in range(sc.swarm.uavs)])
    ch = draw_channels(sc, x[:, :3], k)
    radar, noise = bs.radar_uplink_tx(k), ctl.uplink_noise(sc, k)
    R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar[:, t], noise[:, t]) for t in range(6)])
    return R, ctl.channel_estimate(sc, ch, k), gamma, ch.alpha


def test_uplink_sensing_uses_the_received_slots_only():
    """A lost slot is replaced by last period's for the control; its UAV signals went through last
    period's channel, which this period's W_S does not null. The estimate uses the received slots:
    it equals MUSIC on them and stays accurate, where MUSIC on the replaced slots does not."""
    sc = _scenario()
    bs = ctl.BSController(sc, sc.swarm.uavs)
    R0, csi0, gamma, alpha = _slots(sc, bs, 0)
    bs.uplink(csi0, R0, gamma=gamma)
    R1, csi1, _, _ = _slots(sc, bs, 1)
    got = np.array([True, False, True, True, False, True])
    up = bs.uplink(csi1, np.where(got, R1, 0), received=got, gamma=gamma)
    assert up.lost_slots == 2 and up.sensing_slots == 4
    H = gamma * csi1.H_ul.astype(np.complex128)
    W_S = ul.sensing_matrix(H, ul.sensing_dim(12, 4))
    want = bs.music.estimate(W_S @ R1[:, got].astype(np.complex128), W_S)
    assert up.alpha_ul == want.alpha
    assert abs(up.alpha_ul - alpha) < 1e-3
    # what the estimate was before: MUSIC on the slots the control used (two of last period's)
    R_used = np.where(got, R1, R0).astype(np.complex128)
    replaced = bs.music.estimate(W_S @ R_used, W_S)
    assert abs(replaced.alpha - alpha) > 100 * abs(up.alpha_ul - alpha)
    # and the control still uses the replacement
    full = ctl.BSController(sc, sc.swarm.uavs)
    full.last_slots = R0.astype(np.complex128)
    np.testing.assert_array_equal(full.uplink(csi1, R_used, gamma=gamma).u, up.u)


def test_uplink_with_too_few_slots_has_no_estimate():
    sc = _scenario(**{"radar.min_snapshots": 3})
    bs = ctl.BSController(sc, sc.swarm.uavs)
    R, csi, gamma, alpha = _slots(sc, bs, 0)
    got = np.array([False, True, False, False, True, False])
    up = bs.uplink(csi, R, received=got, gamma=gamma)
    assert np.isnan(up.alpha_ul) and up.music is None and up.spectrum_db is None and up.sensing_slots == 2
    assert np.all(np.isfinite(up.u))                     # the control is unaffected
    got[2] = True
    up = bs.uplink(csi, R, received=got, gamma=gamma)
    assert abs(up.alpha_ul - alpha) < 1e-3 and up.sensing_slots == 3
    assert bs.sense_downlink(np.ones((12, 2), complex)) is None      # 2 echoes < 3
    assert bs.sense_downlink(R[:, :3]) is not None


def test_grid_estimator_switch():
    sc = _scenario(**{"radar.music_estimator": "grid"})
    bs = ctl.BSController(sc, sc.swarm.uavs)
    R, csi, gamma, alpha = _slots(sc, bs, 0)
    up = bs.uplink(csi, R, gamma=gamma)
    H = gamma * csi.H_ul.astype(np.complex128)
    W_S = ul.sensing_matrix(H, ul.sensing_dim(12, 4))
    want = mu.music(W_S @ R.astype(np.complex128), W_S @ steering(bs.grid, 12), bs.grid)
    assert up.alpha_ul == want.alpha
