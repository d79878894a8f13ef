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


def test_channels_prepared_ahead_give_the_same_period_bit_for_bit(monkeypatch):
    """BSController.prepare_channels (what the real-time BS runs when CHANNEL_STATE arrives, before
    BS_RX): the period computed from it equals the one computed inline, bit for bit, at paper scale
    and with the SNR row active; and the prepared work is what the period uses (the combiner and the
    channels-only downlink data are not computed again)."""
    from isac_ota.math import downlink as dl
    from isac_ota.math import uplink as ul
    from isac_ota.math.downlink import problem

    methods = set()
    for kw in ({"swarm.uavs": 20, "bs.antennas_rx": 24, "bs.antennas_tx": 24},
               {"downlink.gamma_snr_db": 40}, {"downlink.gamma_snr_db": 45}):   # snr-free, sca, p21-dual
        sc = _sc(**kw)
        bs, _, csi, R, gamma = _inputs(sc)
        inline = bs_period(bs, 0, csi, R, None, gamma)
        bs2 = ctl.BSController(sc, sc.swarm.uavs)
        bs2.prepare_channels(csi, gamma)
        with monkeypatch.context() as m:
            def refuse(*a, **k):
                raise AssertionError("computed again")
            m.setattr(ul, "combiner", refuse)
            m.setattr(problem.ChannelPrep, "__init__", refuse)
            ahead = bs_period(bs2, 0, csi, R, None, gamma)
        assert np.array_equal(ahead.up.u, inline.up.u)
        assert np.array_equal(ahead.down.zeta, inline.down.zeta) and np.array_equal(ahead.down.scale, inline.down.scale)
        assert ahead.solver() == inline.solver() and ahead.method() == inline.method()
        # the work done ahead is in the reported times (a DIAG times the work, not where it ran)
        assert ahead.up.t_control_ms >= bs2._pre[4] > 0 and ahead.down.t_solve_ms >= bs2._pre[5] > 0
        methods.add(inline.method())
        assert isinstance(bs2._pre[3], dl.ChannelPrep)
    assert methods == {"snr-free", "sca", "p21-dual"}
    # another period's channels: not used (computed inline, same result as a fresh controller)
    sc = _sc()
    bs, _, csi, R, gamma = _inputs(sc)
    _, _, csi1, _, _ = _inputs(sc, k=1)
    bs.prepare_channels(csi1, gamma)
    p = bs_period(bs, 0, csi, R, None, gamma)
    q = bs_period(ctl.BSController(sc, 3), 0, csi, R, None, gamma)
    assert np.array_equal(p.down.zeta, q.down.zeta) and np.array_equal(p.up.u, q.up.u)
