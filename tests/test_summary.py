"""The one run summary (isac_ota/summary.py): what simulate, the launcher's collector and analyze
report, with the same keys and one printer."""
import math

import pytest

from deploy.launch import Collector
from isac_ota.config import Scenario
from isac_ota.constants import NO_ESTIMATE
from isac_ota.protocol import frames as fr
from isac_ota.sim import simulate
from isac_ota.summary import RunSummary, link_counts, sensing_error, summary_lines


def small(**kw):
    return Scenario().with_overrides({"swarm.uavs": 3, "bs.antennas_rx": 8, "bs.antennas_tx": 8,
                                      "swarm.periods": 4, "downlink.mode": "ideal", **kw})


def test_sensing_error_skips_periods_without_an_estimate():
    err, missing = sensing_error([0.5, NO_ESTIMATE, float("nan"), 0.7], 0.6)
    assert err == pytest.approx(0.1) and missing == 2
    assert sensing_error([NO_ESTIMATE], 0.6) == (None, 1)


def test_link_counts_from_the_last_bs_diag_and_the_agents():
    last = fr.Diag("r", 9, 0, "bs", 0, lost_slots_total=7, deadline_misses_total=2)
    c = link_counts(last, {"agent-0-4": 1, "agent-5-9": 3}, {"agent-0-4": 5, "agent-5-9": 0})
    assert c == {"lost_slots": 7, "deadline_misses": 6, "deadline_misses_bs": 2, "deadline_misses_agents": 4,
                 "dl_lost_samples": 5}
    assert link_counts(None, {}, {})["lost_slots"] == 0


def test_to_dict_leaves_out_what_the_source_does_not_know():
    s = RunSummary("isac-ota", 3, 8, 4, mean_abs_state_error=1.0, extra={"vehicle": "integrator"})
    d = s.to_dict()
    assert "sensing_error_ul_rad" not in d and "lost_slots" not in d and "label" not in d
    assert list(d)[-1] == "vehicle"            # the source's own keys after the common ones
    s.links = link_counts(None, {}, {})
    assert s.to_dict()["lost_slots"] == 0 and "period_latency_ms_p50" in s.to_dict()


def test_collector_skips_no_estimate_as_simulate_does():
    """SENSING alpha_ul = NO_ESTIMATE is no angle: it stays out of the launcher's mean (it was averaged in)."""
    sc = small()
    col = Collector(sc)
    col.add(fr.Sensing("r", 0, 0, "bs", 0, col.alpha_true + 0.01, NO_ESTIMATE, NO_ESTIMATE))
    col.add(fr.Sensing("r", 1, 0, "bs", 0, NO_ESTIMATE, NO_ESTIMATE, NO_ESTIMATE))
    s = col.summary()
    assert s["sensing_error_ul_rad"] == pytest.approx(0.01) and s["sensing_missing_ul"] == 1


def test_one_printer_for_every_source():
    sim = simulate(small(), progress=False).summary()
    lines = "\n".join(summary_lines(sim))
    assert "state error          mean" in lines and "m and m/s mixed" in lines
    assert "BS median ms" in lines and "lost uplink slots" not in lines   # offline: no links, no losses
    col = Collector(small())
    dist = col.summary()
    dist.update({"clock": "lockstep", "run": "r1", "wall_s": 1.0, "mcap": "x.mcap", "foxglove": True})
    text = "\n".join(summary_lines(dist))
    assert "clock lockstep  run r1" in text and "lost uplink slots    0" in text and "isac-ota analyze x.mcap" in text
    assert "missing uplinks" not in text
    dist["air"] = {"ul_missing": 60}   # an agent the channel emulator waited out (lockstep): said, not only in --json
    assert "missing uplinks      60 UAV uplink samples" in "\n".join(summary_lines(dist))
    assert math.isnan(dist["mean_abs_state_error"])          # no POSE heard: nan, printed as such


def test_printed_summary_shows_the_transmitted_power():
    # issue 11: the run's largest per-antenna power is in the text a user reads, not only in --json
    s = {"controller": "isac-ota", "uavs": 2, "antennas": 8, "periods": 3, "dl_power_w_max": 0.99999999}
    text = "\n".join(summary_lines(s))
    assert "max antenna power    1.0000 W" in text
    assert "max antenna power" not in "\n".join(summary_lines({k: v for k, v in s.items() if k != "dl_power_w_max"}))
