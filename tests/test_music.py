import numpy as np

from isac_ota.math import music as mu
from isac_ota.math import uplink as ul
from isac_ota.math.channels import steering


def test_noise_free_downlink_music_finds_object():
    Nr, alpha = 16, 0.7854
    s = np.exp(1j * np.arange(3))
    X = np.outer(steering(alpha, Nr), s)
    grid = mu.angle_grid(3142)
    res = mu.music(X, mu.steer_for(grid, Nr), grid)
    assert abs(res.alpha - alpha) < 0.01
    assert res.spectrum_db.shape == grid.shape


def test_noise_free_uplink_music_after_nulling():
    rng = np.random.default_rng(0)
    Nr, N, alpha = 20, 8, 0.7854
    H = rng.standard_normal((Nr, N)) + 1j * rng.standard_normal((Nr, N))
    W_S = ul.sensing_matrix(H, ul.sensing_dim(Nr, N))
    x = rng.standard_normal((N, 6))
    s = rng.standard_normal(6) + 1j * rng.standard_normal(6)
    R = H @ x * 1e3 + np.outer(steering(alpha, Nr), s)   # strong UAV interference
    grid = mu.angle_grid(3142)
    res = mu.music(W_S @ R, mu.steer_for(grid, Nr, W_S), grid)
    assert abs(res.alpha - alpha) < 0.01


def test_music_needs_two_dimensions():
    import pytest
    with pytest.raises(ValueError, match="d >= 2"):
        mu.music(np.ones((1, 3)), np.ones((1, 5)), np.linspace(0, 1, 5))
