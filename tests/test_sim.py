"""The offline simulator: ISAC-OTA against LQR, determinism, the CLI's JSON."""
import json
import subprocess
import sys

import numpy as np
import pytest

from isac_ota.config import Scenario
from isac_ota.sim import simulate


def _scn(**ov):
    base = {"swarm.uavs": 10, "bs.antennas_rx": 12, "bs.antennas_tx": 12, "swarm.periods": 300,
            "downlink.mode": "ideal"}
    base.update(ov)
    return Scenario().with_overrides(base)


def test_isac_ota_ideal_downlink_within_one_percent_of_lqr():
    lqr = simulate(_scn(**{"controller.kind": "lqr"}), progress=False).summary()
    isac = simulate(_scn(), progress=False).summary()
    e_l, e_i = np.array(lqr["state_error"]), np.array(isac["state_error"])
    assert abs(isac["mean_abs_state_error"] - lqr["mean_abs_state_error"]) <= 0.01 * lqr["mean_abs_state_error"]
    assert np.all(np.abs(e_i - e_l) <= 0.01 * e_l + 1e-6)
    assert e_i[-1] < 0.2 * e_i[0]  # it actually converges


def test_printed_angle_convention_cannot_separate_the_swarm():
    """NOTES 1: with NLoS in [-pi/2, pi/2) and cos, H loses rank when Nr ~ N."""
    from isac_ota.math.channels import draw_channels
    from isac_ota.reference import initial_state
    s = Scenario().with_overrides({"bs.antennas_rx": 50, "bs.antennas_tx": 50})
    x = initial_state(s)
    sv = {}
    for conv in ("corrected", "printed"):
        H = draw_channels(s.with_overrides({"channel.angle_convention": conv}), x[:, :3], 0).H_ul
        s_ = np.linalg.svd(H, compute_uv=False)
        sv[conv] = int(np.sum(s_ > 1e-8 * s_[0]))
    assert sv["corrected"] == 50 and sv["printed"] < 48


def test_deterministic_per_seed_and_seed_matters():
    a = simulate(_scn(**{"swarm.periods": 40}), progress=False)
    b = simulate(_scn(**{"swarm.periods": 40}), progress=False)
    c = simulate(_scn(**{"swarm.periods": 40, "seed": 2}), progress=False)
    assert np.array_equal(a.states, b.states)
    assert not np.allclose(a.states, c.states)


def test_uplink_sensing_error_falls_with_antennas():
    errs = []
    for M in (8, 12, 24):
        s = _scn(**{"bs.antennas_rx": M, "bs.antennas_tx": M, "swarm.periods": 40})
        errs.append(simulate(s, progress=False).summary()["sensing_error_ul_rad"])
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.05


def test_paths_reference_is_tracked():
    r = simulate(_scn(**{"reference.kind": "paths", "swarm.periods": 600}), progress=False)
    assert r.state_error[-1] < 0.05 * r.state_error[0]


def test_simulate_cli_json():
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", "--uavs", "4", "--antennas", "8",
                          "--periods", "20", "--downlink", "ideal", "--json"],
                         capture_output=True, text=True, check=True)
    d = json.loads(out.stdout)
    for key in ("controller", "uavs", "antennas", "periods", "state_error", "mean_abs_state_error",
                "sensing_error_ul_rad"):
        assert key in d
    assert d["uavs"] == 4 and d["antennas"] == 8 and len(d["state_error"]) == 20
    assert d["mean_abs_state_error"] == pytest.approx(np.mean(d["state_error"]))


def test_simulate_cli_rejects_bad_value_with_field_name():
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", "--uavs", "-3"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "swarm.uavs" in out.stderr and "[1, 10000]" in out.stderr
