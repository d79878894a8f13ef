"""The one BS period (isac_ota/period.py) that the simulator, the BS process, the log re-run and the
benchmark call: the same numbers as BSController's steps by hand, lost slots as a mask, a failed
solve as a value."""
import numpy as np

from isac_ota import controller as ctl
from isac_ota.config import Scenario
from isac_ota.constants import NO_ESTIMATE, UL_SLOTS
from isac_ota.math.channels import draw_channels
from isac_ota.period import bs_period, sense_echo, sensing_value, uplink_slots
from isac_ota.reference import initial_state, make_reference


def _inputs(sc, k=0):
    x = initial_state(sc)
    e = x - make_reference(sc, 1).x[0]
    gamma = ctl.run_gamma(sc)
    ch = draw_channels(sc, x[:, :3], k)
    bs = ctl.BSController(sc, sc.swarm.uavs)
    tx = np.stack([ctl.uav_uplink_samples(sc, n, k, e[n], gamma) for n in range(sc.swarm.uavs)])
    radar, noise = bs.radar_uplink_tx(k), ctl.uplink_noise(sc, k)
    R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar[:, t], noise[:, t])
                         for t in range(UL_SLOTS)])
    return bs, ch, ctl.channel_estimate(sc, ch, k), R, gamma


def _sc(**kw):
    return Scenario().with_overrides({"swarm.uavs": 3, "bs.antennas_rx": 8, "bs.antennas_tx": 8,
                                      "downlink.solver": "fast", **kw})


def test_bs_period_is_the_controllers_steps():
    sc = _sc()
    bs, ch, csi, R, gamma = _inputs(sc)
    p = bs_period(bs, 0, csi, R, None, gamma)
    bs2 = ctl.BSController(sc, 3)
    up = bs2.uplink(csi, R, gamma=gamma)
    down = bs2.downlink(0, csi, up.u)
    assert p.error is None and np.array_equal(p.up.u, up.u) and p.up.alpha_ul == up.alpha_ul
    assert np.array_equal(p.down.zeta, down.zeta) and np.array_equal(p.down.scale, down.scale)
    assert p.snr_db == 10 * np.log10(np.min(down.solution.snr)) and p.method()
    echo = np.column_stack([ctl.air_echo_slot(ch.G, down.zeta[:, t], ctl.echo_noise(sc, 0)[:, t]) for t in range(3)])
    assert sense_echo(bs, {t: echo[:, t] for t in range(3)}).alpha == bs2.sense_downlink(echo).alpha
    assert sense_echo(bs, {}) is None


def test_lost_slots_are_a_mask_and_counted():
    sc = _sc(**{"downlink.mode": "ideal"})
    bs, _, csi, R, gamma = _inputs(sc)
    R2, received = uplink_slots({t: R[:, t] for t in (0, 1, 2, 4)}, 8)
    assert received.tolist() == [True, True, True, False, True, False] and not R2[:, 3].any()
    assert uplink_slots({t: R[:, t] for t in range(UL_SLOTS)}, 8)[1] is None
    p = bs_period(bs, 0, csi, R2, received, gamma)
    assert p.up.lost_slots == 2 and p.solver() == ("ideal", 0, 0.0) and sensing_value(p.snr_db) == NO_ESTIMATE


def test_a_failed_solve_is_returned_not_raised():
    sc = _sc(**{"bs.p_bs": 1e-12, "downlink.gamma_snr_db": 80})   # no power for the SNR: infeasible
    bs, _, csi, R, gamma = _inputs(sc)
    p = bs_period(bs, 0, csi, R, None, gamma)
    assert p.down is None and isinstance(p.error, ValueError) and p.solver()[0] == "failed"
