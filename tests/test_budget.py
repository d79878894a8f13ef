"""The latency budget of a real-time period (isac_ota/runtime/budget.py) and the start-up check of
the measured round trip against it (deploy/launch.round_trip_warnings)."""
from __future__ import annotations

import pytest

from deploy.launch import round_trip_warnings
from isac_ota.config import Scenario
from isac_ota.runtime.budget import budget_warnings, latency_budget, loop_round_trip_ms

RT = Scenario().with_overrides({"emulation.clock": "realtime"})


def test_budget_at_the_defaults_is_the_documented_table():
    b = latency_budget(RT)   # docs/architecture.md, "Latency budget": dt = 20 ms
    assert b == {"agent_to_air": 5.25, "air_to_bs": 2.0, "bs_solve": 2.0, "bs_to_air_to_agent": 2.4,
                 "round_trip": 15.65}
    assert latency_budget(RT.with_overrides({"swarm.dt": 0.1}))["round_trip"] == pytest.approx(78.25)


def test_loop_round_trip_from_the_clock_round_trips():
    # coordinator beside the channel emulator (one host): the agent's and the BS's round trips add up
    assert loop_round_trip_ms({"air": 0.2, "bs": 0.3, "agent-0-4": 20.4}) == pytest.approx(20.2 + 0.1)
    # coordinator on its own host h0, air + BS on h1, agents on h2 (10 ms one way per link): 20 ms
    assert loop_round_trip_ms({"air": 20.0, "bs": 20.0, "agent-0-4": 40.0, "agent-5-9": 38.0}) == pytest.approx(20.0)
    assert loop_round_trip_ms({"air": 1.0, "agent-0": 2.0}) is None     # no BS measured
    assert loop_round_trip_ms({"air": 1.0, "bs": 1.0}) is None          # no agent measured


def test_measured_round_trip_over_the_budget_warns():
    assert budget_warnings(RT, round_trip_ms=15.0) == []
    w = budget_warnings(RT, round_trip_ms=20.0)
    assert len(w) == 1 and w[0].startswith("measured round trip 20.0 ms > the period's budget 15.65 ms")
    assert budget_warnings(Scenario(), round_trip_ms=1e3) == []   # lockstep waits for every frame


class _Clock:
    def __init__(self, reports):
        self.reports = reports


def test_round_trip_warnings_at_start(capsys):
    slow = _Clock({"air": {"delay_ms": 0.3}, "bs": {"delay_ms": 0.4}, "agent-0-1": {"delay_ms": 21.0}})
    est = round_trip_warnings(RT, slow, {"air", "bs", "agent-0-1"}, "isac-ota run", wait_s=0.0)
    err = capsys.readouterr().err
    assert est == pytest.approx(20.8)
    assert "isac-ota run: warning: measured round trip 20.8 ms > the period's budget 15.65 ms" in err
    assert "agent-0-1 21.00 ms" in err
    fast = _Clock({"air": {"delay_ms": 0.3}, "bs": {"delay_ms": 0.4}, "agent-0-1": {"delay_ms": 0.5}})
    assert round_trip_warnings(RT, fast, {"air", "bs", "agent-0-1"}, "x", wait_s=0.0) == pytest.approx(0.3)
    assert capsys.readouterr().err == ""
    # a role that never reported: said, not silently skipped
    assert round_trip_warnings(RT, _Clock({"air": {"delay_ms": 0.3}}), {"air", "bs", "agent-0-1"}, "x",
                               wait_s=0.1) is None
    assert "not measured at start (no clock report from ['agent-0-1', 'bs'])" in capsys.readouterr().err
