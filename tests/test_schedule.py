"""The real-time schedule (isac_ota/runtime/schedule.py), the one the channel emulator, BS and agents use, and the
latency budget (isac_ota/runtime/budget.py) computed from the same fractions."""
import pytest

from isac_ota.config import Scenario
from isac_ota.runtime.budget import latency_budget
from isac_ota.runtime.schedule import Schedule


def test_events_in_order_at_the_configured_fractions():
    sc = Scenario()
    s = Schedule(100.0, 0.02, sc.emulation)
    k = 7
    events = [s.uplink_slot(k, t) for t in range(6)] + [s.ul_close(k), s.bs_deadline(k), s.solver_stop(k),
                                                          s.dl_deadline(k), s.dl_close(k), s.apply(k), s.echo_end(k)]
    assert events == sorted(events) and events[0] == s.start(k) == 100.14
    assert s.ul_close(k) - s.start(k) == pytest.approx(0.45 * 0.02)
    assert s.solver_stop(k) - s.start(k) == pytest.approx(0.65 * 0.02)
    assert s.apply(k) - s.start(k) == pytest.approx(0.97 * 0.02)
    assert s.echo_end(k) == pytest.approx(s.start(k + 1))
    assert s.period_at(s.start(k) + 1e-6) == k and s.period_at(s.start(k) - 1e-6) == k - 1


def test_latency_budget_is_the_schedule_s_gaps():
    sc = Scenario().with_overrides({"emulation.rt_ul_close": 0.4, "emulation.rt_apply": 0.95})
    b = latency_budget(sc)
    s = Schedule(0.0, 1e3 * sc.swarm.dt, sc.emulation)     # times in ms
    assert b["agent_to_air"] == pytest.approx(s.ul_close(0) - s.uplink_slot(0, 5), abs=1e-3)
    assert b["air_to_bs"] == pytest.approx(s.bs_deadline(0) - s.ul_close(0), abs=1e-3)
    assert b["bs_solve"] == pytest.approx(s.solver_stop(0) - s.bs_deadline(0), abs=1e-3)
    assert b["bs_to_air_to_agent"] == pytest.approx(s.apply(0) - s.dl_deadline(0), abs=1e-3)
    assert b["round_trip"] == pytest.approx(s.apply(0) - s.uplink_slot(0, 5), abs=1e-3)
