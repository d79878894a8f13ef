"""Transmitted downlink power: ``dl_power_w_max`` (max over slots and antennas of the expected
per-antenna power |[W_T u[t]]_m|^2 + |v_m|^2) in the solution, the BS DIAG, the simulate and run
summaries; the per-slot default keeps it at P_BS, the paper's normalised row form does not."""
from __future__ import annotations

import numpy as np
import pytest

from bs_controller.core import BSCore
from deploy.launch import Collector
from isac_ota import controller as ctl
from isac_ota.config import DownlinkConfig, Scenario
from isac_ota.math import downlink as dl
from isac_ota.math.channels import draw_channels
from isac_ota.protocol import frames as fr
from isac_ota.protocol.schema import Kind
from isac_ota.reference import initial_state, make_reference
from isac_ota.sim import simulate

from test_downlink import SIGMA2, instance


def small(**ov):
    base = {"swarm.uavs": 4, "swarm.periods": 4, "bs.antennas_rx": 12, "bs.antennas_tx": 12,
            "downlink.mode": "sca", "downlink.gamma_snr_db": 20.0, "radar.music_grid": 256,
            "emulation.batch": False}
    base.update(ov)
    return Scenario().with_overrides(base)


@pytest.mark.parametrize("form", ["per-slot", "normalised"])
def test_slot_power_recomputed_from_the_precoder(form):
    u, H, G = instance(8, 12, 2)
    sol = dl.solve_downlink(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(power_form=form))
    s = np.array([0.3 + 0.4j, -1.0, 0.5j])
    zeta = sol.zeta(u, s)                                   # what goes on the air, (Nt, 3)
    data = zeta - np.outer(sol.v, s)                        # W_T u~[t] / s_t
    p = np.abs(data) ** 2 + (np.abs(sol.v) ** 2)[:, None]
    assert np.allclose(sol.slot_power(u), p, rtol=1e-12, atol=0)
    assert sol.dl_power_w_max(u) == pytest.approx(p.max(), rel=1e-12)
    if form == "per-slot":
        assert sol.dl_power_w_max(u) <= 1.0 * (1 + 1e-9)
    else:   # the row form on unit-power symbols: the radiated slots exceed P_BS (docs/model.md)
        assert sol.dl_power_w_max(u) > 1.5


def test_bs_diag_carries_the_power_recomputed_from_its_dl_tx_frames():
    """One BS period in memory: DIAG extra dl_power_w_max equals the power recomputed from the DL_TX
    samples it sent (zeta[t] - v s[t], s the run's radar waveform, v from the same solve offline)."""
    sc = small()
    k, N = 0, sc.swarm.uavs
    x = initial_state(sc)
    ref = make_reference(sc, 1)
    gamma = ctl.uplink_gamma(sc, x - ref.x[0])
    e = x - ref.x[0]
    tx = np.stack([ctl.uav_uplink_samples(sc, n, k, e[n], gamma) for n in range(N)])
    bsm = ctl.BSController(sc, N)
    radar = bsm.radar_uplink_tx(k)
    ch = draw_channels(sc, x[:, :3], k)
    noise = ctl.uplink_noise(sc, k)
    R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar[:, t], noise[:, t]) for t in range(6)])
    csi = ctl.channel_estimate(sc, ch, k)
    bs = BSCore(sc, "r")
    out = bs.start(0.0)
    out += bs.on_frame(fr.ChannelState("r", k, 0, "air", 0, csi.H_ul, csi.H_dl, csi.G), 0.0)
    for t in range(6):
        out += bs.on_frame(fr.BsRx("r", k, t, "air", 0, R[:, t]), 0.0)
    dltx = sorted((f for _, f in out if f.KIND == Kind.DL_TX), key=lambda f: f.slot)
    diag = [f for _, f in out if f.KIND == Kind.DIAG and f.sender == "bs"][0]
    assert len(dltx) == 3 and "dl_power_w_max" in diag.extra
    zeta = np.column_stack([f.samples for f in dltx]).astype(np.complex128)
    up = bsm.uplink(csi, R, gamma=gamma)
    sol = bsm.downlink(k, csi, up.u).solution
    s = bsm.radar_waveform(k)[ctl.UL_SLOTS:]
    p = np.abs(zeta - np.outer(sol.v, s)) ** 2 + (np.abs(sol.v) ** 2)[:, None]
    assert diag.extra["dl_power_w_max"] == pytest.approx(float(p.max()), rel=1e-5)   # complex64 samples
    assert diag.extra["dl_power_w_max"] <= sc.bs.p_bs * (1 + 1e-6)


def test_simulate_and_run_summaries_report_the_max():
    sc = small()
    res = simulate(sc, progress=False)
    out = res.summary()
    assert len(res.dl_power_w) == sc.swarm.periods
    assert out["dl_power_w_max"] == max(res.dl_power_w) <= sc.bs.p_bs * (1 + 1e-9)
    col = Collector(sc)
    for k, p in enumerate([0.5, 0.9, 0.7]):
        col.add(fr.Diag("r", k, 0, "bs", 0, solver_status="optimal", extra={"dl_power_w_max": p}))
    col.add(fr.Diag("r", 3, 0, "bs", 0, solver_status="failed", extra={"reason": "x"}))
    assert col.summary()["dl_power_w_max"] == 0.9
    ideal = small(**{"downlink.mode": "ideal"})
    assert "dl_power_w_max" not in simulate(ideal, progress=False).summary()
