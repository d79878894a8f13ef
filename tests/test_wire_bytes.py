"""The wire bytes of every existing kind are frozen: a fixed frame of each kind, encoded in complex64
and complex128, must give exactly the bytes recorded in tests/data/wire_bytes_v1.json (written by
``python tests/test_wire_bytes.py --write`` on main's code before the protocol refactor of issue 13).
A refactor of encoding may change code, never bytes; a new kind adds entries, an existing entry changes
only with a protocol version bump (docs/protocol.md, Versioning).  CONTROL.step went with Command.STEP
(nothing ever sent it; its number is reserved)."""
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from isac_ota.protocol import frames as fr
from isac_ota.protocol.schema import Command

GOLDEN = Path(__file__).resolve().parent / "data" / "wire_bytes_v1.json"
RUN, T = "run-w", 1_700_000_000_123_456_789


def _c(rng, shape):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex128)


def fixed_frames() -> dict:
    """name -> frame: one (or more) fixed frame of every kind existing before issue 13's refactor."""
    rng = np.random.default_rng(2026)
    nr, nt, n = 5, 4, 3
    return {
        "UPLINK_TX": fr.UplinkTx(RUN, 7, 5, "agent-0-2", T, 1.25 - 0.5j, 2, seq=3),
        "BS_RX": fr.BsRx(RUN, 7, 0, "air", T, _c(rng, nr)),
        "BS_RADAR_TX": fr.BsRadarTx(RUN, 7, 1, "bs", T, _c(rng, nt), beam_angle=0.7853981633974483),
        "DL_TX": fr.DlTx(RUN, 7, 2, "bs", T, _c(rng, nt), a=0.125 + 2.5j),
        "UAV_RX": fr.UavRx(RUN, 7, 1, "air", T, -3 + 4j, 1, 0.25 - 1.5j),
        "ECHO": fr.Echo(RUN, 7, 0, "air", T, _c(rng, nr)),
        "CHANNEL_STATE": fr.ChannelState(RUN, 7, 0, "air", T, _c(rng, (nr, n)), _c(rng, (n, nt)),
                                         _c(rng, (nr, nt)), csi_error_std=0.05),
        "POSE": fr.Pose(RUN, 7, 0, "agent-0-2", T, 1, np.arange(6.0) * 1.1, np.arange(6.0) * -0.3,
                        np.array([0.1, 0.2, 0.3])),
        "POSE.nocontrol": fr.Pose(RUN, 8, 0, "agent-0-2", T, 0, np.arange(6.0), np.zeros(6)),
        "SENSING": fr.Sensing(RUN, 7, 0, "bs", T, 0.78, 0.79, 12.5, np.linspace(0, 1, 16, dtype=np.float32),
                              None, 0.0, math.pi),
        "DIAG": fr.Diag(RUN, 7, 0, "bs", T, 1.0, 2.0, 3.0, 4.0, 11.0, 20.0, 1, 7, True, 2, "optimal", 5, -1.5,
                        {"note": "x", "p99": 3.25}),
        "DIAG.empty": fr.Diag(RUN, 7, 0, "agent-0-2", T),
        # added with the typed end of phase (issue 13): no bytes on main to compare with, frozen from here on
        "DIAG.phase_ul": fr.Diag(RUN, 7, 0, "air", T, lost_slots=1, lost_slots_total=2,
                                 phase_end=fr.PhaseEnd(fr.Phase.UL, sent=(0, 1, 3, 4, 5), uav_lost=1, late_total=4)),
        "DIAG.phase_dl": fr.Diag(RUN, 7, 0, "air", T, phase_end=fr.PhaseEnd(fr.Phase.DL, lost=((2, 1),),
                                                                             slots=(0, 1, 2), echo=(0, 2))),
        "CONTROL.start": fr.Control(RUN, 0, 0, "launcher", T, Command.START, config={"swarm": {"uavs": 3}}),
        "LOG": fr.Log(RUN, 7, 0, "bs", T, logging.WARNING, "slot 2 lost ünïcode", "bs_controller", "bs.py", 42,
                      seq=9),
        "UPLINK_BATCH": fr.UplinkBatch(RUN, 7, 0, "agent-0-2", T, np.array([0, 2]), _c(rng, (2, 6))),
        "UAV_RX_BATCH": fr.UavRxBatch(RUN, 7, 0, "air", T, "agent-0-2", np.array([0, 2]), _c(rng, (2, 3)),
                                      np.array([0.5, 1 + 1j, 0]), np.array([[True, False, True], [True, True, True]])),
        "POSE_BATCH": fr.PoseBatch(RUN, 7, 0, "agent-0-2", T, np.array([0, 1]), np.arange(12.0).reshape(2, 6),
                                   np.zeros((2, 6)), np.ones((2, 3))),
        "BS_RX_BATCH": fr.BsRxBatch(RUN, 7, 0, "air", T, np.array([0, 1, 4]), _c(rng, (nr, 3))),
        "DL_TX_BATCH": fr.DlTxBatch(RUN, 7, 0, "bs", T, _c(rng, (nt, 3)), np.array([1.0, 2.0, 0.5j])),
        # added 2026-12-22 (the BS's 6 radar slots in one frame): frozen from here on
        "BS_RADAR_TX_BATCH": fr.BsRadarTxBatch(RUN, 7, 0, "bs", T, _c(rng, (nt, 6)), 0.3),
    }


def encodings() -> dict:
    out = {}
    for name, f in fixed_frames().items():
        out[name + "/c64"] = fr.encode(f).hex()
        out[name + "/c128"] = fr.encode(f, dtype=np.complex128).hex()
    return out


GOLD = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}


@pytest.mark.parametrize("name", sorted(GOLD))
def test_wire_bytes_unchanged(name):
    got = encodings()[name]
    assert got == GOLD[name], f"{name}: the wire bytes changed"


def test_every_golden_kind_still_encodes():
    assert GOLD, f"{GOLDEN} missing"
    assert set(GOLD) <= set(encodings())


if __name__ == "__main__" and "--write" in sys.argv:
    GOLDEN.write_text(json.dumps(encodings(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
