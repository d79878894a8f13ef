import math

import pytest

from isac_ota.config import ConfigError, Scenario


def test_defaults_are_table_one():
    s = Scenario()
    assert s.swarm.uavs == 50 and s.swarm.dt == 0.02
    assert s.swarm.q_diag == (1, 1, 1, 0.1, 0.1, 0.1) and s.swarm.r_diag == (1, 1, 1)
    assert s.swarm.init_xy_range == (0, 100) and s.swarm.init_z == 0
    assert s.uplink.uav_tx_power == 0.1 and s.uplink.gamma_ul == 100
    assert s.channel.bs_position == (0, 0, 5) and s.bs.antennas_rx == s.bs.antennas_tx
    assert s.bs.p_bs == 1.0 and s.channel.paths == 10 and s.channel.c0 == 1e-3
    assert (s.channel.eta_los, s.channel.eta_nlos) == (2.5, 3.0)
    assert s.radar.object_position == (10, 10, 1)
    assert math.isclose(s.sigma2, 1e-11)
    # the corrected readings are the defaults
    assert s.channel.angle_convention == "corrected" and s.uplink.w_form == "corrected"
    assert s.radar.beta_mode == "amplitude" and s.downlink.power_form == "per-slot"
    assert s.downlink.snr_noise == "Nr" and s.downlink.taylor == "corrected"


@pytest.mark.parametrize("key,value,needle", [
    ("swarm.uavs", 0, "swarm.uavs"),
    ("swarm.dt", -1, "swarm.dt = -1"),
    ("bs.antennas_rx", 1.5, "bs.antennas_rx"),
    ("downlink.solver", "gurobi", "choose one of fast, cvxpy"),
    ("bs.p_bs", 0.0, "bs.p_bs = 0.0 is out of range: must be in (0, 1e+06]"),
    ("swarm.q_diag", (1, 1, 1), "must have 6 values"),
    ("radar.rcs_factor", float("nan"), "must be finite"),
    ("emulation.ul_loss", 1.5, "emulation.ul_loss"),
])
def test_bad_values_name_field_and_range(key, value, needle):
    with pytest.raises(ConfigError) as exc:
        Scenario().with_overrides({key: value})
    assert needle in str(exc.value)


def test_unknown_keys_rejected():
    with pytest.raises(ConfigError, match="unknown key"):
        Scenario.from_dict({"swarm": {"uav": 3}})
    with pytest.raises(ConfigError, match="unknown scenario section"):
        Scenario.from_dict({"swrm": {}})


def test_cross_field_reciprocal_needs_square_array():
    with pytest.raises(ConfigError, match="reciprocal"):
        Scenario().with_overrides({"channel.downlink_nlos": "reciprocal", "bs.antennas_tx": 30})


def test_toml_round_trip(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('seed = 7\n[swarm]\nuavs = 12\n[bs]\nantennas_rx = 16\nantennas_tx = 16\n[downlink]\nmode = "ideal"\n')
    s = Scenario.from_toml(p)
    assert (s.seed, s.swarm.uavs, s.bs.antennas_rx, s.downlink.mode) == (7, 12, 16, "ideal")
    assert Scenario.from_dict(s.to_dict()) == s
    bad = tmp_path / "bad.toml"
    bad.write_text("[swarm\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        Scenario.from_toml(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        Scenario.from_toml(tmp_path / "missing.toml")


def test_string_overrides_are_coerced():
    s = Scenario().with_overrides({"swarm.uavs": "7", "radar.music_normalize": "false", "swarm.r_diag": "2,2,2"})
    assert s.swarm.uavs == 7 and s.radar.music_normalize is False and s.swarm.r_diag == (2, 2, 2)
