"""Issue 16, the fault campaign: each defect it found, as a test that failed before the fix.

Several-host cases (network namespaces) are done on loopback here: a role is killed and started
again by hand on the same machine, and slow links are the air's own latency impairment."""
import json
import os

import pytest

from isac_ota.config import ConfigError, Scenario


# -- configuration ---------------------------------------------------------------------------------

@pytest.mark.parametrize("value,needle", [
    ('{"dl/0": {"loss": "x"}}', "dl/0.loss = 'x' must be a finite number"),   # was: air raises on every DL_TX
    ('{"dl/0": {"loss": 7}}', "out of range"),                                   # was: accepted
    ("{bad json", "not valid JSON"),                                             # was: traceback at the air's start
    ({"dl/60": {"loss": 0.5}}, "names UAV 60, but swarm.uavs = 50"),
    ({"up/1": {"loss": 0.5}}, "unknown link 'up/1'"),
    ({"dl/1": {"los": 0.5}}, "unknown key 'los'"),
])
def test_link_overrides_validated_at_the_edge(value, needle):
    with pytest.raises(ConfigError, match="emulation.link_overrides") as exc:
        Scenario().with_overrides({"emulation.link_overrides": value})
    assert needle in str(exc.value)


def test_link_overrides_and_home_list_native_toml(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[swarm]\nuavs = 2\n[emulation.link_overrides]\n"dl/1" = {loss = 0.5, latency = 2}\n'
                 '[vehicle]\nhomes = "list"\nhome_list = [[0, 0, -2], [0, 10, -2]]\n')
    sc = Scenario.from_toml(p)
    assert json.loads(sc.emulation.link_overrides) == {"dl/1": {"loss": 0.5, "latency_ms": 2.0}}
    assert json.loads(sc.vehicle.home_list) == [[0, 0, -2], [0, 10, -2]]
    assert Scenario.from_dict(sc.to_dict()) == sc            # the launcher's JSON round trip
    old = Scenario().with_overrides({"swarm.uavs": 2, "emulation.link_overrides": '{"dl/1": {"loss": 0.5}}'})
    assert json.loads(old.emulation.link_overrides) == {"dl/1": {"loss": 0.5}}   # deprecated form still read
    from channel_emulator.impairments import Impairments
    assert Impairments(sc.emulation, 1).params("dl/1").latency_ms == 2.0


@pytest.mark.parametrize("value,needle", [
    ([[0, 0, 0]], "holds 1 homes"), ([[0, 0]] * 50, "3 finite numbers"), ("[[0, 0, nan]]", "not valid JSON"),
])
def test_home_list_validated(value, needle):
    with pytest.raises(ConfigError, match="vehicle.home_list") as exc:
        Scenario().with_overrides({"vehicle.homes": "list", "vehicle.home_list": value})
    assert needle in str(exc.value)


@pytest.mark.parametrize("prefix", ["a/**", "a/*", "", "a//b", "a/$x", "a b"])
def test_prefix_must_be_key_safe(prefix):
    with pytest.raises(ConfigError, match="emulation.prefix"):   # was: a launcher traceback
        Scenario().with_overrides({"emulation.prefix": prefix})
    assert Scenario().with_overrides({"emulation.prefix": "lab/isac-2"}).emulation.prefix == "lab/isac-2"


def test_non_utf8_toml_is_a_config_error(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes("[swarm]\n# caf\xe9\nuavs = 3\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):      # was: UnicodeDecodeError traceback
        Scenario.from_toml(p)


def test_run_refuses_what_the_machine_cannot_start():
    from deploy.launch import check_capacity
    sc = Scenario().with_overrides({"swarm.uavs": 10000})
    with pytest.raises(ConfigError, match="1000 agent|2003 processes") as exc:   # was: accepted
        check_capacity(sc, 10, available_mb=20000.0)
    assert "MB available" in str(exc.value) and "--agents-per-process" in str(exc.value)
    check_capacity(Scenario(), 10, available_mb=20000.0)     # the default run fits
    check_capacity(sc, 10000, available_mb=20000.0)          # all in one process fits
