"""Batched frames (emulation.batch): the protocol kinds, and the channel emulator, BS and agent cores run
in-process over encode/decode in lockstep reproduce `simulate` bit for bit, batched or not."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from deploy import inmemory as warm
from isac_ota.config import Scenario
from isac_ota.protocol import frames as fr
from isac_ota.protocol import keys
from isac_ota.protocol.rejects import RejectCounter
from isac_ota.protocol.schema import Kind
from isac_ota.sim import simulate

RUN = "b"


def small(**ov):
    base = {"swarm.uavs": 6, "swarm.periods": 12, "bs.antennas_rx": 12, "bs.antennas_tx": 12,
            "downlink.mode": "ideal", "radar.music_grid": 256, "seed": 4}
    base.update(ov)
    return Scenario().with_overrides(base)


def run_cores(sc, groups=((0, 2), (3, 5))):
    """deploy.inmemory.run_cores on two agents; every frame must decode."""
    states, cores, seen, rejected = warm.run_cores(sc, groups, run=RUN)
    assert rejected == 0
    return states, cores, seen


@pytest.mark.parametrize("batch", [True, False])
def test_cores_lockstep_equal_simulate(batch):
    sc = small(**{"emulation.batch": batch})
    states, (air, bs, agents), seen = run_cores(sc)
    ref = simulate(sc, progress=False)
    assert float(np.max(np.abs(states - ref.states))) == 0.0
    if batch:
        assert seen[Kind.UPLINK_BATCH] == 2 * sc.swarm.periods and Kind.UPLINK_TX not in seen
        assert seen[Kind.UAV_RX_BATCH] == 2 * sc.swarm.periods and Kind.UAV_RX not in seen
        assert seen[Kind.BS_RX_BATCH] == sc.swarm.periods and Kind.BS_RX not in seen
        assert seen[Kind.DL_TX_BATCH] == sc.swarm.periods and Kind.DL_TX not in seen
        assert seen[Kind.POSE_BATCH] == 2 * (sc.swarm.periods + 1) and Kind.POSE not in seen
    else:
        assert not any(k in seen for k in fr.BATCH_KINDS)
    assert all(a.stats["deadline_misses"] == 0 and a.stats["dl_lost"] == 0 for a in agents)


def test_cores_batched_loss_counts_per_link_and_slot():
    """Loss draws are per link and slot: batched or not, the same samples are lost and counted."""
    ov = {"emulation.ul_loss": 0.2, "emulation.ul_uav_loss": 0.1, "emulation.dl_loss": 0.15}
    res = {}
    for batch in (True, False):
        sc = small(**ov, **{"emulation.batch": batch})
        states, (air, bs, agents), _ = run_cores(sc)
        res[batch] = (states, dict(air.stats), bs.stats["lost_slots"], sum(a.stats["dl_lost"] for a in agents))
    sb, air_b, lost_b, dl_b = res[True]
    su, air_u, lost_u, dl_u = res[False]
    assert air_b["ul_uav_lost"] == air_u["ul_uav_lost"] > 0
    assert air_b["ul_lost_slots"] == air_u["ul_lost_slots"] == lost_b == lost_u > 0
    assert air_b["dl_lost"] == air_u["dl_lost"] == dl_b == dl_u > 0
    assert float(np.max(np.abs(sb - su))) == 0.0


# ------------------------------------------------------------------------------ protocol

def valid_batches(n=3, nr=12, nt=12):
    u = np.arange(2, 2 + n)
    return {
        f"ul/txb/agent-2-{1 + n}": fr.UplinkBatch(RUN, 1, 0, f"agent-2-{1 + n}", 1, u, np.ones((n, 6), np.complex64)),
        f"dl/rxb/agent-2-{1 + n}": fr.UavRxBatch(RUN, 1, 0, "air", 1, f"agent-2-{1 + n}", u,
                                                 np.ones((n, 3), np.complex64), np.array([1, 0.5, 2j]),
                                                 np.ones((n, 3), bool)),
        f"poseb/agent-2-{1 + n}": fr.PoseBatch(RUN, 1, 0, f"agent-2-{1 + n}", 1, u, np.ones((n, 6)), np.zeros((n, 6)),
                                               np.ones((n, 3))),
        "ul/rxb": fr.BsRxBatch(RUN, 1, 0, "air", 1, np.array([0, 2, 5]), np.ones((nr, 3), np.complex64)),
        "dl/txb": fr.DlTxBatch(RUN, 1, 0, "bs", 1, np.ones((nt, 3), np.complex64), np.ones(3)),
    }


def bad_batches(n=3, nr=12, nt=12):
    """(key suffix, bytes, expected reason) of malformed batch frames."""
    out = []
    for key, f in valid_batches(n, nr, nt).items():
        good = fr.encode(f)
        out.append((key, fr.seal(fr.to_message(f, version=99)), "version"))
        out.append((key, good[: len(good) // 2], None))   # truncated or parse
        out.append((key, good[:-1] + bytes([good[-1] ^ 0xFF]), "parse"))
        g = copy.copy(f)
        if f.KIND == Kind.POSE_BATCH:
            g.states = np.full((n, 6), np.nan)
        else:
            g.samples = np.full_like(f.samples, np.nan)
        out.append((key, fr.seal(fr.to_message(g)), "nan"))
        g = copy.copy(f)
        if f.KIND == Kind.POSE_BATCH:
            g.references = np.zeros((n, 5))
        else:
            g.samples = np.ones((f.samples.shape[0], f.samples.shape[1] + 1), np.complex64)
        out.append((key, fr.seal(fr.to_message(g)), "size"))
        if hasattr(f, "uavs"):
            g = copy.copy(f)
            g.uavs = f.uavs[::-1].copy()
            out.append((key, fr.seal(fr.to_message(g)), "range"))
            g = copy.copy(f)
            g.uavs = np.array([2, 3, 99])
            out.append((key, fr.seal(fr.to_message(g)), "range"))
        if hasattr(f, "slots"):
            g = copy.copy(f)
            g.slots = np.array([0, 2, 6])
            out.append((key, fr.seal(fr.to_message(g)), "range"))
        if hasattr(f, "received"):
            g = copy.copy(f)
            g.received = np.ones((n, 2), bool)
            out.append((key, fr.seal(fr.to_message(g)), "size"))
            g = copy.copy(f)
            g.scale = np.array([1, np.nan, 1])
            out.append((key, fr.seal(fr.to_message(g)), "nan"))
    # on the wrong key: a batch for another agent, a batch from another sender
    f = valid_batches(n, nr, nt)[f"dl/rxb/agent-2-{1 + n}"]
    out.append(("dl/rxb/agent-9", fr.encode(f), "key"))
    f = valid_batches(n, nr, nt)[f"ul/txb/agent-2-{1 + n}"]
    out.append(("ul/txb/agent-9", fr.encode(f), "key"))
    return out


def test_batch_frames_roundtrip_and_keys():
    for key, f in valid_batches().items():
        full = f"isac/{RUN}/{key}"
        assert keys.key_for(f) == full and keys.kind_of_key(full) == f.KIND
        g = fr.decode(full, fr.encode(f), dims=fr.Dims(8, 12, 12))
        assert g == f
    assert fr.decode(Kind.UAV_RX_BATCH, fr.encode(valid_batches()["dl/rxb/agent-2-4"])).scale.dtype == np.complex128


def test_malformed_batches_rejected_and_counted():
    rej = RejectCounter("t", log_first=0)
    bad = bad_batches()
    for key, data, reason in bad:
        full = f"isac/{RUN}/{key}"
        assert rej.decode(full, data, dims=fr.Dims(8, 12, 12), key=full) is None, key
        if reason is not None:
            before = rej.count(reason=reason)
            rej.decode(full, data, dims=fr.Dims(8, 12, 12), key=full)
            assert rej.count(reason=reason) == before + 1, (key, reason, rej.as_dict())
    assert rej.total == len(bad) + sum(r is not None for _, _, r in bad)
    assert {"version", "parse", "nan", "size", "range", "key"} <= set(rej.by_reason())


def test_warm_up_leaves_the_run_untouched():
    # the real-time warm-up runs the whole loop in memory on a throwaway copy: it needs no network,
    # and a run after it is bit-for-bit the run without it (no shared state in the cores or streams)
    sc = small(**{"downlink.mode": "sca", "downlink.solver": "fast", "emulation.clock": "realtime"})
    before = simulate(sc.with_overrides({"emulation.clock": "lockstep"}), progress=False)
    assert warm.warm_up(sc, periods=2) > 0
    after, _, seen, rejected = warm.run_cores(sc.with_overrides({"emulation.clock": "lockstep"}))
    assert rejected == 0 and seen[Kind.DL_TX_BATCH] == sc.swarm.periods
    assert float(np.max(np.abs(after - before.states))) == 0.0
