"""Unit tests of the emulation's pure cores (no network): impairments, the channel emulator, the BS, the agents,
and the three cores wired through an in-memory bus (encode/decode round trip) against simulate."""
from __future__ import annotations

import collections

import numpy as np
import pytest

from bs_controller.core import BSCore
from isac_ota.controller import object_geometry as geometry, run_gamma
from channel_emulator.core import ChannelEmulatorCore
from channel_emulator.impairments import Impairments
from isac_ota import controller as ctl
from isac_ota.config import EmulationConfig, Scenario
from isac_ota.math.channels import Channels, draw_channels
from isac_ota.protocol import frames as fr
from isac_ota.protocol.schema import Kind, Phase
from isac_ota.reference import initial_state, make_reference
from isac_ota.sim import simulate
from uav_agent.agent import AgentCore
from isac_ota.runtime.role import parse_ids
from uav_agent.vehicles.integrator import IntegratorVehicle


def small(**ov):
    base = {"swarm.uavs": 4, "swarm.periods": 8, "bs.antennas_rx": 12, "bs.antennas_tx": 12,
            "downlink.mode": "ideal", "radar.music_grid": 256,
            "emulation.batch": False}   # the per-UAV / per-slot kinds (tests/test_batch.py: batched)
    base.update(ov)
    return Scenario().with_overrides(base)


# ------------------------------------------------------------------------------ impairments

def test_bernoulli_rate_and_determinism():
    em = EmulationConfig(ul_loss=0.1, dl_loss=0.3)
    a, b = Impairments(em, seed=7), Impairments(em, seed=7)
    ul = np.array([a.lost_mask("ul", k) for k in range(4000)])
    dl = np.array([a.lost_mask("dl/3", k) for k in range(4000)])
    assert abs(ul.mean() - 0.1) < 0.01 and abs(dl.mean() - 0.3) < 0.015
    assert np.array_equal(ul, [b.lost_mask("ul", k) for k in range(4000)])
    c = Impairments(em, seed=8)
    assert not np.array_equal(ul, [c.lost_mask("ul", k) for k in range(4000)])
    # links are independent streams
    assert not np.array_equal(dl, [a.lost_mask("dl/4", k) for k in range(4000)])


def test_gilbert_elliott_rate_and_bursts():
    em = EmulationConfig(loss_model="gilbert-elliott", ge_p_good_bad=0.05, ge_p_bad_good=0.25,
                         ge_loss_bad=1.0, ge_loss_good=0.0)
    imp = Impairments(em, seed=3)
    seq = np.concatenate([imp.lost_mask("ul/0", k) for k in range(5000)])
    pi_bad = 0.05 / (0.05 + 0.25)
    assert abs(seq.mean() - pi_bad) < 0.03
    # bursty: mean run length of losses ~ 1 / p_bad_good = 4 (Bernoulli at the same rate: ~1.2)
    runs, cur = [], 0
    for v in seq:
        if v:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    assert 3.0 < np.mean(runs) < 5.0


def test_latency_fixed_plus_jitter_and_runtime_change():
    imp = Impairments(EmulationConfig(latency_ms=5.0, jitter_ms=2.0), seed=1)
    d = np.array([[imp.delay_s("dl/0", k, t) for t in range(3)] for k in range(500)])
    assert d.min() >= 0.005 and d.max() <= 0.007 and d.std() > 0
    assert imp.delay_s("dl/0", 10, 1) == Impairments(EmulationConfig(latency_ms=5.0, jitter_ms=2.0), 1).delay_s("dl/0", 10, 1)
    imp.update({"latency_ms": 0.0, "jitter_ms": 0.0, "links": {"dl/2": {"loss": 1.0, "latency_ms": 9.0}}})
    assert imp.delay_s("dl/0", 3, 0) == 0.0 and imp.delay_s("dl/2", 3, 0) == pytest.approx(0.009)
    assert imp.lost_mask("dl/2", 3).all() and not imp.lost_mask("dl/1", 3).any()


def _stacked(imp, links, k):
    return (np.stack([imp.lost_mask(link, k) for link in links]),
            np.array([[imp.delay_s(link, k, t) for t in range(3)] for link in links]))


@pytest.mark.parametrize("em", [EmulationConfig(), EmulationConfig(dl_loss=0.2, latency_ms=3.0, jitter_ms=1.5),
                                EmulationConfig(loss_model="gilbert-elliott", ge_p_good_bad=0.2)])
def test_link_matrices_are_the_per_link_draws_stacked(em):
    """lost_matrix / delays_s (the emulator's one call per slot for all N links) equal the per-link calls,
    also once a run-time update overrides one link of the group (the shared-parameter shortcut must not
    outlive it)."""
    imp = Impairments(em, seed=5)
    links = [f"dl/{n}" for n in range(8)]
    for k in range(20):
        lost, d = _stacked(imp, links, k)
        assert np.array_equal(imp.lost_matrix(links, k), lost) and np.array_equal(imp.delays_s(links, k), d)
    imp.update({"links": {"dl/5": {"model": "bernoulli", "loss": 1.0, "latency_ms": 9.0}}})
    lost, d = _stacked(imp, links, 21)
    assert lost[5].all() and d[5].min() >= 0.009
    assert np.array_equal(imp.lost_matrix(links, 21), lost) and np.array_equal(imp.delays_s(links, 21), d)


# ------------------------------------------------------------------------------ the channel emulator

def _uplink_inputs(sc, k):
    N = sc.swarm.uavs
    x = initial_state(sc)
    ref = make_reference(sc, sc.swarm.periods)
    gamma = run_gamma(sc)
    tx = np.stack([ctl.uav_uplink_samples(sc, n, k, x[n] - ref.x[k][n], gamma) for n in range(N)])
    radar = ctl.BSController(sc, N).radar_uplink_tx(k)
    return x, ref, tx, radar


def _feed_uplink(air, sc, k, x, ref, tx, radar, now=0.0, skip=()):
    out = []
    for n in range(sc.swarm.uavs):
        out += air.on_frame(fr.Pose("r", k, 0, "agent", 0, n, x[n], ref.x[k][n]), now)
    for t in range(6):
        out += air.on_frame(fr.BsRadarTx("r", k, t, "bs", 0, radar[:, t]), now)
        for n in range(sc.swarm.uavs):
            if (n, t) not in skip:
                out += air.on_frame(fr.UplinkTx("r", k, t, "agent", 0, complex(tx[n, t]), n), now)
    return out


def test_air_uplink_slots_equal_the_model():
    sc = small()
    k = 0
    x, ref, tx, radar = _uplink_inputs(sc, k)
    air = ChannelEmulatorCore(sc, "r")
    out = _feed_uplink(air, sc, k, x, ref, tx, radar)
    kinds = [f.KIND for _, f in out]
    assert kinds[0] == Kind.CHANNEL_STATE and kinds.count(Kind.BS_RX) == 6 and kinds[-1] == Kind.DIAG
    ch = draw_channels(sc, x[:, :3], k)
    noise = ctl.uplink_noise(sc, k)
    rx = [f for _, f in out if f.KIND == Kind.BS_RX]
    for f in rx:
        want = ctl.air_uplink_slot(ch.H_ul, tx[:, f.slot], ch.G, radar[:, f.slot], noise[:, f.slot])
        assert np.array_equal(f.samples, want)
    csi = [f for _, f in out if f.KIND == Kind.CHANNEL_STATE][0]
    assert np.array_equal(csi.h_ul, ctl.channel_estimate(sc, ch, k).H_ul)
    assert out[-1][1].phase_end == fr.PhaseEnd(Phase.UL, sent=tuple(range(6)))
    assert out[-1][1].extra == {}   # the end of the phase is typed, nothing left in the JSON


def test_air_draws_the_next_periods_channels_ahead_with_the_same_numbers():
    # idle(): the NLoS part and the uplink noise of the next period, off the critical path (once the
    # current period's downlink is done); the period's BS_RX and CHANNEL_STATE are bit for bit those
    # drawn at its POSE
    sc = small()
    outs = []
    for ahead in (False, True):
        air = ChannelEmulatorCore(sc, "r")
        got = []
        for k in range(2):
            x, ref, tx, radar = _uplink_inputs(sc, k)
            if ahead:
                air.idle(0.0)
            got.append(_feed_uplink(air, sc, k, x, ref, tx, radar))
            if ahead:   # not while the period's downlink is open (the BS solves then)
                n = air.stats["drawn_ahead"]
                air.idle(0.0)
                assert air.stats["drawn_ahead"] == n
                air.periods[k].dl_done = True
        outs.append((got, air.stats["drawn_ahead"]))
    (plain, n0), (pre, n1) = outs
    assert n0 == 0 and n1 == 2
    for a, b in zip(plain, pre):
        fa, fb = [f for _, f in a if f.KIND in (Kind.BS_RX, Kind.CHANNEL_STATE)], \
                 [f for _, f in b if f.KIND in (Kind.BS_RX, Kind.CHANNEL_STATE)]
        assert len(fa) == len(fb) == 7
        for u, v in zip(fa, fb):
            assert u.KIND == v.KIND
            arrs = ("samples",) if u.KIND == Kind.BS_RX else ("h_ul", "h_dl", "g")
            assert all(np.array_equal(getattr(u, n), getattr(v, n)) for n in arrs)


def test_channels_from_a_part_drawn_ahead_equal_the_path_sum():
    # draw_channels = LoS from the geometry + the period's NLoS part (draw_nlos) scaled by the path loss:
    # the sum over all paths of channel_matrix (to rounding), and the same bits with the part given
    from isac_ota.math import channels as C

    for over in ({}, {"channel.downlink_nlos": "reciprocal"}, {"channel.downlink_nlos": "printed"},
                 {"channel.nlos": "static"}, {"channel.paths": 1}):
        sc = small(**over)
        x = initial_state(sc)[:, :3]
        ch = C.draw_channels(sc, x, 3)
        again = C.draw_channels(sc, x, 3, nlos=C.draw_nlos(sc, x.shape[0], 3))
        assert np.array_equal(ch.H_ul, again.H_ul) and np.array_equal(ch.H_dl, again.H_dl)
        c = sc.channel
        args = (x, c.bs_position, c.paths, c.c0, c.eta_los, c.eta_nlos)
        dp = 0 if c.nlos == "static" else 3
        ul = C.draw_links(*args, C.stream(sc.seed, "channel_ul", dp), c.angle_convention)
        H_ul = C.channel_matrix(ul, sc.bs.antennas_rx)
        assert np.abs(ch.H_ul - H_ul).max() <= 1e-14 * np.abs(H_ul).max()
        if c.downlink_nlos != "reciprocal":
            rng = C.stream(sc.seed, "channel_dl", dp)
            nl = (C.LinkDraw(C.crandn(rng, (x.shape[0], c.paths - 1)), ul.theta[:, 1:])
                  if c.downlink_nlos == "printed" and c.paths > 1 else None)
            H_dl = C.channel_matrix(C.draw_links(*args, rng, c.angle_convention, nlos=nl), sc.bs.antennas_tx).T
            assert np.abs(ch.H_dl - H_dl).max() <= 1e-14 * np.abs(H_dl).max()
    with pytest.raises(ValueError, match="NLoS part"):
        C.draw_channels(sc, x, 3, nlos=C.draw_nlos(small(**{"channel.paths": 4}), x.shape[0] + 1, 3))


def test_air_slot_loss_latency_and_timeout():
    sc = small(**{"emulation.ul_loss": 0.5, "emulation.latency_ms": 3.0, "emulation.phase_timeout_s": 1.0})
    x, ref, tx, radar = _uplink_inputs(sc, 0)
    air = ChannelEmulatorCore(sc, "r")
    lost = air.imp.lost_mask("ul", 0)
    out = _feed_uplink(air, sc, 0, x, ref, tx, radar, now=10.0, skip={(1, 5)})
    rx = [(due, f) for due, f in out if f.KIND == Kind.BS_RX]
    assert sorted(f.slot for _, f in rx) == [t for t in range(5) if not lost[t]]
    assert all(due == pytest.approx(10.003) for due, _ in rx)          # latency scheduled
    assert air.poll(10.5) == []                                        # slot 5 waits for UAV 1
    out = air.poll(11.01)                                              # ... until the phase timeout
    marker = out[-1][1]
    assert marker.KIND == Kind.DIAG and marker.phase_end.missing == 1
    assert marker.phase_end.sent == tuple(t for t in range(6) if not lost[t])
    assert out[-1][0] >= max(d for d, _ in rx + out[:-1])               # marker after every BS_RX
    # a frame for the closed phase is late: counted, dropped
    assert air.on_frame(fr.UplinkTx("r", 0, 5, "agent", 0, 1j, 1), 11.1) == [] and air.stats["late"] == 1


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_air_final_pose_does_not_open_period_K(clock):
    """The agents' last POSE carries period K (the state after period K - 1): the channel emulator draws no
    channel for it, opens no period, sends nothing, and its period counts stay K (issue 14 §3)."""
    sc = small(**{"emulation.clock": clock})
    K = sc.swarm.periods
    air = ChannelEmulatorCore(sc, "r")
    air.start(0.0, 0.0)
    x, ref, tx, radar = _uplink_inputs(sc, K - 1)
    out = _feed_uplink(air, sc, K - 1, x, ref, tx, radar)
    assert any(f.KIND == Kind.CHANNEL_STATE and f.period == K - 1 for _, f in out)
    out = []
    for n in range(sc.swarm.uavs):
        out += air.on_frame(fr.Pose("r", K, 0, "agent", 0, n, x[n], ref.x[K][n]), 0.0)
    assert out == [] and K not in air.periods
    for now in (0.0, K * sc.swarm.dt + 1.0, 1e6):   # no deadline of a period K ever fires
        assert all(f.period < K for _, f in air.poll(now))
    assert K not in air.periods and air.stats["periods_ul"] == 1 and air.stats["rejected_window"] == 0
    # any other frame beyond the run is counted and dropped
    assert air.on_frame(fr.UplinkTx("r", K, 0, "agent", 0, 1j, 0), 0.0) == []
    assert air.stats["rejected_window"] == 1 and K not in air.periods


def test_air_downlink_loss_and_marker():
    sc = small(**{"emulation.dl_loss": 0.4, "downlink.mode": "ideal"})
    x, ref, tx, radar = _uplink_inputs(sc, 0)
    air = ChannelEmulatorCore(sc, "r")
    _feed_uplink(air, sc, 0, x, ref, tx, radar)
    zeta = (np.arange(12).reshape(4, 3) + 1j).astype(np.complex64)
    out = []
    for t in range(3):
        out += air.on_frame(fr.DlTx("r", 0, t, "bs", 0, zeta[:, t], 1.0), 0.0)
    rx = [f for _, f in out if f.KIND == Kind.UAV_RX]
    lost = [[n, t] for t in range(3) for n in range(4) if air.imp.lost(f"dl/{n}", 0, t)]
    assert len(rx) == 12 - len(lost)
    for f in rx:
        assert f.sample == complex(zeta[f.uav, f.slot])
    marker = out[-1][1]
    assert marker.phase_end.phase == Phase.DL and sorted(marker.phase_end.lost) == sorted(map(tuple, lost))


# ------------------------------------------------------------------------------ the BS

def _bs_inputs(sc, k):
    """The BS's inputs of period k from the model: the 6 received slots (Nr, 6) and the channel state."""
    x, ref, tx, radar = _uplink_inputs(sc, k)
    ch = draw_channels(sc, x[:, :3], k)
    noise = ctl.uplink_noise(sc, k)
    R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar[:, t], noise[:, t]) for t in range(6)])
    return R, ctl.channel_estimate(sc, ch, k)


def test_bs_missing_slot_handled_and_counted():
    sc = small()
    k = 0
    R, csi = _bs_inputs(sc, k)
    bs = BSCore(sc, "r")
    out = bs.start(0.0)
    assert [f.KIND for _, f in out] == [Kind.BS_RADAR_TX] * 6
    out = bs.on_frame(fr.ChannelState("r", k, 0, "air", 0, csi.H_ul, csi.H_dl, csi.G), 0.0)
    # the channels-only work was done on arrival, before any uplink slot (off the BS_RX -> DL_TX path)
    assert bs.bs._pre is not None and bs.bs._pre[0] is bs.up.csi
    for t in (0, 1, 3, 4, 5):
        out += bs.on_frame(fr.BsRx("r", k, t, "air", 0, R[:, t]), 0.0)
    assert not any(f.KIND == Kind.DL_TX for _, f in out)       # still waiting for slot 2
    out = bs.on_frame(fr.Diag("r", k, 0, "air", 0, phase_end=fr.PhaseEnd(Phase.UL, sent=(0, 1, 3, 4, 5))), 0.0)
    dl = [f for _, f in out if f.KIND == Kind.DL_TX]
    diag = [f for _, f in out if f.KIND == Kind.DIAG][0]
    assert len(dl) == 3 and diag.lost_slots == 1 and bs.stats["lost_slots"] == 1 and not diag.deadline_miss
    ref_bs = ctl.BSController(sc, sc.swarm.uavs)
    beta, alpha = geometry(sc)
    recv = np.array([True, True, False, True, True, True])
    R2 = R.copy()
    R2[:, 2] = 0
    up = ref_bs.uplink(Channels(csi.H_ul, csi.H_dl, csi.G, beta, alpha), R2, received=recv, gamma=run_gamma(sc))
    assert np.array_equal(np.column_stack([f.samples for f in dl]), ctl.wire(up.u))
    # next period opened at once (lockstep); its deadline passes without frames -> counted, no hang
    assert bs.up.k == 1
    out = bs.poll(100.0)
    assert bs.stats["deadline_misses"] == 1 and bs.up is not None and bs.up.k == 2


def test_bs_uplink_sensing_without_enough_slots_reports_no_estimate():
    """Too few received slots (radar.min_snapshots): SENSING carries alpha_ul = NO_ESTIMATE (and
    encodes), the control still goes out; a complete period estimates again."""
    from isac_ota.constants import NO_ESTIMATE
    sc = small(**{"radar.min_snapshots": 6})
    bs = BSCore(sc, "r")
    bs.start(0.0)
    sensing = []
    for k, slots in ((0, (0, 1, 3, 4, 5)), (1, tuple(range(6)))):
        R, csi = _bs_inputs(sc, k)
        out = bs.on_frame(fr.ChannelState("r", k, 0, "air", 0, csi.H_ul, csi.H_dl, csi.G), 0.0)
        for t in slots:
            out += bs.on_frame(fr.BsRx("r", k, t, "air", 0, R[:, t]), 0.0)
        if len(slots) < 6:
            out += bs.on_frame(fr.Diag("r", k, 0, "air", 0, phase_end=fr.PhaseEnd(Phase.UL, sent=tuple(slots))), 0.0)
        assert sum(f.KIND == Kind.DL_TX for _, f in out) == 3
        sensing += [f for _, f in out if f.KIND == Kind.SENSING]
    assert [f.period for f in sensing] == [0, 1]
    assert sensing[0].alpha_ul == NO_ESTIMATE
    assert fr.decode(Kind.SENSING, fr.encode(sensing[0])).alpha_ul == NO_ESTIMATE
    _, alpha = geometry(sc)
    assert abs(sensing[1].alpha_ul - alpha) < 1e-2


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_bs_gives_the_solver_its_dl_deadline(clock, monkeypatch):
    # real time: the downlink solver is told when the DL_TX must leave (rt_dl_deadline - rt_solve_margin
    # of dt after the period start, in perf_counter time); a solve stopped there sends its best feasible
    # point and the DIAG says 'time-limit'.  Lockstep is never time-limited (deterministic).
    import time

    sc = small(**{"downlink.mode": "sca", "downlink.solver": "fast", "emulation.clock": clock,
                  "downlink.gamma_snr_db": 45.0,          # SNR-active: step 0 alone is not optimal
                  "swarm.dt": 0.02})
    k = 0
    R, csi = _bs_inputs(sc, k)
    bs = BSCore(sc, "r")
    seen = []
    orig = bs.bs.downlink

    def spy(period, csi_, u, deadline=None):
        seen.append((time.perf_counter(), deadline))
        return orig(period, csi_, u, deadline=time.perf_counter() - 1.0 if deadline is not None else None)

    monkeypatch.setattr(bs.bs, "downlink", spy)
    now = 0.004                       # 4 ms into period 0 (t0 = 0)
    out = bs.start(now, t0=0.0)
    out += bs.on_frame(fr.ChannelState("r", k, 0, "air", 0, csi.H_ul, csi.H_dl, csi.G), now)
    for t in range(6):
        out += bs.on_frame(fr.BsRx("r", k, t, "air", 0, R[:, t]), now)
    out += bs.poll(now)               # realtime: the DIAG follows the deferred uplink sensing
    assert len(seen) == 1
    called, deadline = seen[0]
    diag = [f for _, f in out if f.KIND == Kind.DIAG and f.period == k][0]
    assert len([f for _, f in out if f.KIND == Kind.DL_TX]) == 3        # sent either way
    if clock == "lockstep":
        assert deadline is None and diag.solver_status != "time-limit"
    else:
        budget = (sc.emulation.rt_dl_deadline - sc.emulation.rt_solve_margin) * sc.swarm.dt - now
        assert budget - 0.005 <= deadline - called <= budget + 1e-6
        assert diag.solver_status == "time-limit"


def test_agent_failsafe_and_missing_samples():
    sc = small(**{"emulation.phase_timeout_s": 0.5, "emulation.failsafe_s": 3.5})
    ids = parse_ids("1-2", 4)
    x0 = initial_state(sc)
    veh = {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in ids}
    ag = AgentCore(sc, "r", ids, veh, "agent-1-2")
    out = ag.start(0.0)
    assert sum(f.KIND == Kind.POSE for _, f in out) == 2 and sum(f.KIND == Kind.UPLINK_TX for _, f in out) == 12
    # period 0: 5 of 6 samples (each with its slot's scaling a, through the channel emulator), then the channel emulator's marker
    # says UAV 2 slot 1 was lost; a DL_TX straight from the BS is not the agents' business (ignored)
    for t in range(3):
        ag.on_frame(fr.DlTx("r", 0, t, "bs", 0, np.zeros(4, np.complex64), 7.0), 0.1)
    for n, t in ((1, 0), (1, 1), (1, 2), (2, 0), (2, 2)):
        ag.on_frame(fr.UavRx("r", 0, t, "air", 0, 1.0 + 0j, n, 1.0 + 0j), 0.1)
    out = ag.on_frame(fr.Diag("r", 0, 0, "air", 0, phase_end=fr.PhaseEnd(Phase.DL, lost=((2, 1),), slots=(0, 1, 2))), 0.1)
    diag = [f for _, f in out if f.KIND == Kind.DIAG][0]
    assert diag.lost_slots == 1 and not diag.deadline_miss and ag.k == 1
    assert np.allclose(veh[2]._u, [[1.0, 0.0, 1.0]])     # the lost sample counts as z = 0
    # nothing arrives any more: periods time out (lockstep: 3 phase timeouts, a silent air), then the
    # failsafe holds the vehicles
    now = 0.1
    assert ag.next_deadline() == 0.1 + 3 * 0.5
    for _ in range(3):
        now += 1.6
        ag.poll(now)
    assert ag.stats["deadline_misses"] == 3 and ag.stats["failsafe"] == 2 * 1 and veh[1].holding


def test_agent_takes_its_rows_of_a_downlink_batch():
    """A UAV_RX_BATCH holding other agents' UAVs too (and not all of ours): each hosted UAV gets its own
    row, u = Re{a z} + feed-forward with z = 0 where a sample was not received, and the batch's missing
    UAV gets no control."""
    sc = small()
    ids = [1, 2, 3]
    x0 = initial_state(sc)
    veh = {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in ids}
    ag = AgentCore(sc, "r", ids, veh, "agent-x")
    ag.start(0.0)
    uavs = np.array([0, 1, 3])                          # our UAV 2 absent, 0 another agent's
    z = (np.arange(9).reshape(3, 3) + 1j * np.arange(12, 21).reshape(3, 3)).astype(np.complex64)
    rec = np.array([[1, 1, 1], [1, 0, 1], [0, 1, 1]], bool)
    scale = np.array([0.5, 2.0 - 1.0j, -1.0])
    out = ag.on_frame(fr.UavRxBatch("r", 0, 0, "air", 0, "agent-x", uavs, np.where(rec, z, 0), scale, rec), 0.1)
    assert [f for _, f in out if f.KIND == Kind.DIAG]                  # the period closed
    for n, j in ((1, 1), (3, 2)):
        want = np.real(scale * np.where(rec[j], z[j], 0).astype(complex)) + ag.ref.a[0][n]
        assert np.array_equal(ag.last_u[n], want), n
    assert ag.stats["controlled"] == 2 and ag.stats["dl_lost"] == 1 + 1 + 3


def test_agent_control_per_uav_from_the_period_scalings():
    """Each UAV's control is Re{a z} with the period's slot scalings a (a slot whose scaling never came
    gives none; complex scalings kept complex) plus its reference feed-forward: computed once for the
    process's UAVs, the same numbers as UAV by UAV."""
    sc = small()
    ids = parse_ids("0-3", 4)
    x0 = initial_state(sc)
    veh = {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in ids}
    ag = AgentCore(sc, "r", ids, veh, "agent-0-3")
    ag.start(0.0)
    scal = {0: 0.8 + 0.0j, 2: 0.5 + 0.25j}              # slot 1: no sample, so no scaling, for anyone
    z = {(n, t): complex(0.3 * n - 0.2 * t, 0.1 * t + 0.05 * n) for n in ids for t in (0, 2)}
    for (n, t), zz in z.items():
        if (n, t) != (3, 2):                                 # UAV 3 also misses slot 2
            ag.on_frame(fr.UavRx("r", 0, t, "air", 0, zz, n, scal[t]), 0.1)
    lost = tuple((n, 1) for n in ids) + ((3, 2),)
    ag.on_frame(fr.Diag("r", 0, 0, "air", 0, phase_end=fr.PhaseEnd(Phase.DL, lost=lost, slots=(0, 1, 2))), 0.1)
    assert ag.k == 1 and ag.stats["controlled"] == 4
    a = np.array([scal[0], np.nan, scal[2]], dtype=complex)
    aa = np.where(np.isnan(a), 0, a)
    for n in ids:
        zn = np.array([z[n, 0], 0.0, 0.0 if n == 3 else z[n, 2]])
        want = ctl.uav_acceleration(zn, aa) + ag.ref.a[0][n]
        assert veh[n]._u.ravel().tolist() == np.asarray(want, float).tolist(), n


def test_parse_ids():
    assert parse_ids("0-3,7", 10) == [0, 1, 2, 3, 7] and parse_ids("all", 3) == [0, 1, 2]
    with pytest.raises(ValueError):
        parse_ids("5-12", 10)


# ------------------------------------------------------------------------------ all cores, in memory

def run_in_memory(sc):
    """The three cores connected by an in-memory bus; every frame goes through encode/decode."""
    N = sc.swarm.uavs
    air, bs = ChannelEmulatorCore(sc, "r"), BSCore(sc, "r")
    x0 = initial_state(sc)
    veh = {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in range(N)}
    agents = [AgentCore(sc, "r", [0, 1], veh, "agent-0-1"), AgentCore(sc, "r", list(range(2, N)), veh, "agent-2")]
    routes = {
        Kind.POSE: [air], Kind.UPLINK_TX: [air], Kind.BS_RADAR_TX: [air], Kind.DL_TX: [air, *agents],
        Kind.BS_RX: [bs], Kind.CHANNEL_STATE: [bs], Kind.ECHO: [bs], Kind.UAV_RX: agents,
        Kind.DIAG: [bs, *agents], Kind.SENSING: [],
    }
    q = collections.deque()
    poses = np.full((sc.swarm.periods + 1, N, 6), np.nan)
    dims = fr.Dims(N, sc.bs.antennas_rx, N if sc.downlink.mode == "ideal" else sc.bs.antennas_tx)
    for c in (bs, *agents):
        q.extend(c.start(0.0))
    while q:
        _, f = q.popleft()
        f2 = fr.decode(f.KIND, fr.encode(f), dims=dims if f.KIND == Kind.DL_TX else fr.Dims(N, sc.bs.antennas_rx, sc.bs.antennas_tx))
        if f2.KIND == Kind.POSE:
            poses[f2.period, f2.uav] = f2.state
        if f2.KIND == Kind.DIAG and f2.sender != "air":
            continue
        for c in routes[f2.KIND]:
            q.extend(c.on_frame(f2, 0.0))
    bs.poll(0.0)
    assert all(a.done for a in agents) and bs.done
    return poses


@pytest.mark.parametrize("mode", ["ideal"])
def test_cores_in_memory_equal_simulate(mode):
    sc = small(**{"swarm.periods": 12, "downlink.mode": mode})
    poses = run_in_memory(sc)
    ref = simulate(sc, progress=False)
    assert np.array_equal(poses, ref.states)


def test_air_window_moves_past_a_period_that_never_opened():
    """Real time: a period nobody sent for (or whose frames all came stale) never finishes; the channel
    emulator's window must move past it once 128 later periods finished, so its set of finished periods
    stays bounded (it grew with the run, one pass over it every poll)."""
    sc = small(**{"emulation.clock": "realtime", "swarm.periods": 600})
    dt = sc.swarm.dt
    air = ChannelEmulatorCore(sc, "r")
    air.start(0.0, 0.0)
    x, ref, tx, radar = _uplink_inputs(sc, 0)
    sizes = []
    for k in range(500):
        if k == 7:
            continue                       # period 7: no frame at all
        t = k * dt + 1e-4
        _feed_uplink(air, sc, k, x, ref, tx, radar, now=t)
        air.poll(k * dt + 0.999 * dt)     # every deadline of period k has passed (no downlink: closed empty)
        sizes.append(len(air.finished))
    assert 7 not in air.periods
    assert max(sizes) <= 257 and air.low > 400, (max(sizes), air.low)
    assert air.on_frame(fr.Pose("r", 7, 0, "agent", 0, 0, x[0], ref.x[7][0]), 500 * dt) == []   # still over
