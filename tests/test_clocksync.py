"""Clock offsets to the coordinator, NTP style on the run's keys (isac_ota/runtime/clocksync.py)."""
from __future__ import annotations

import time

import pytest
import zenoh

from zenoh_helpers import free_port, zconf
from isac_ota.config import Scenario
from isac_ota.runtime.clocksync import ClockService, check, measure, report, scenario_sha


@pytest.fixture
def pair():
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(zconf(listen=ep))
    b = zenoh.open(zconf(connect=ep))
    time.sleep(0.3)
    yield a, b
    b.close()
    a.close()


def test_measures_a_skewed_coordinator_clock(pair):
    """A coordinator whose clock runs 50 ms ahead: the role measures +50 ms within half its round trip."""
    coord, role = pair
    svc = ClockService(coord, "r", "isac", "abc", clock=lambda: time.time_ns() + 50_000_000)
    time.sleep(0.3)   # the queryable's declaration reaches the role
    res = measure(role, "r", "isac")
    assert res is not None and res["rounds"] == 8 and res["coordinator_sha"] == "abc"
    assert abs(res["offset_ms"] - 50.0) <= res["delay_ms"] / 2 + 0.05
    report(role, "r", "isac", "bs", {**res}, "abc")
    time.sleep(0.2)
    assert svc.reports["bs"]["offset_ms"] == res["offset_ms"]
    assert check(svc.reports, {"bs"}, 2.0, "abc", realtime=True)[0].startswith("bs: clock offset +")
    assert check(svc.reports, {"bs"}, 2.0, "abc", realtime=False) == []   # lockstep does not need clocks
    assert check(svc.reports, {"bs"}, 100.0, "abc", realtime=True) == []
    svc.close()


def test_no_coordinator_is_none_and_malformed_reports_are_counted(pair):
    coord, role = pair
    assert measure(role, "r2", "isac", rounds=1, timeout=0.3) is None
    svc = ClockService(coord, "r2", "isac", "abc")
    time.sleep(0.3)
    for _ in role.get("isac/r2/clock", payload=b"not json", timeout=1.0):
        pass
    time.sleep(0.2)
    assert svc.rejected == 1 and svc.reports == {}
    svc.close()


def test_check_names_missing_roles_and_another_scenario():
    reports = {"air": {"offset_ms": 0.1, "delay_ms": 0.2, "sha": "x"}}
    p = check(reports, {"air", "bs"}, 2.0, "y", realtime=True)
    assert any("bs: no clock offset" in m for m in p) and any("air: runs another scenario" in m for m in p)


def test_scenario_sha_ignores_per_host_paths_not_physics():
    a = Scenario()
    assert scenario_sha(a) == scenario_sha(a.with_overrides({"emulation.zenoh_connect": "tcp/10.0.0.1:7447",
                                                             "emulation.tls_cert": "/x/{name}.pem",
                                                             "emulation.clock": "realtime"}))
    assert scenario_sha(a) != scenario_sha(a.with_overrides({"swarm.uavs": 11}))
