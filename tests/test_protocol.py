"""Wire protocol: round trips of every kind, the key space, and rejection of malformed frames."""
import logging
import math
import os
import random
import threading

import numpy as np

from isac_ota.protocol import frames as fr
import pytest
from google.protobuf import descriptor_pb2

from isac_ota.protocol import (DL_SLOTS, FRAME_CLASSES, MAX_PERIOD, REASONS, UL_SLOTS, BsRadarTx, BsRx, ChannelState,
                               Command, Control, Diag, Dims, DlTx, Echo, FrameError, Kind, Log, Pose,
                               RejectCounter, Sensing, UavRx, UplinkTx, decode, encode, file_descriptor_set, keys,
                               kind_of_schema, proto_source, schema_name, seal, to_message)

RUN = "run-1"
NR, NT, N = 8, 6, 4
rng = np.random.default_rng(7)


def c(shape):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)


def samples():
    """One frame of every kind (complex values exactly representable in complex64)."""
    t = 1_700_000_000_000_000_000
    return [
        UplinkTx(RUN, 3, 5, "agent-0", t, complex(np.complex64(1.25 - 0.5j)), 2),
        BsRx(RUN, 3, 0, "air", t, c(NR)),
        BsRadarTx(RUN, 3, 1, "bs", t, c(NT), beam_angle=0.7853981633974483),
        DlTx(RUN, 3, 2, "bs", t, c(NT), a=0.125 + 2.5j),
        UavRx(RUN, 3, 1, "air", t, complex(np.complex64(-3 + 4j)), 3, 0.25 - 1.5j),
        Echo(RUN, 3, 0, "air", t, c(NR)),
        ChannelState(RUN, 3, 0, "air", t, c((NR, N)), c((N, NT)), c((NR, NT)), csi_error_std=0.05),
        Pose(RUN, 3, 0, "agent-0", t, 1, np.arange(6.0) * 1.1, np.arange(6.0) * -0.3, np.array([0.1, 0.2, 0.3])),
        Pose(RUN, 4, 0, "agent-0", t, 1, np.arange(6.0), np.zeros(6)),
        Sensing(RUN, 3, 0, "bs", t, 0.78, 0.79, 12.5, np.linspace(0, 1, 64, dtype=np.float32), None, 0.0, math.pi),
        Diag(RUN, 3, 0, "bs", t, 1.0, 2.0, 3.0, 4.0, 11.0, 20.0, 1, 7, True, 2, "optimal", 5, -1.5,
             {"note": "x", "p99": 3.25}),
        Diag(RUN, 3, 0, "air", t, lost_slots=1, lost_slots_total=4,
             phase_end=fr.PhaseEnd(fr.Phase.UL, sent=(0, 1, 2, 4, 5), uav_lost=2, missing=1, late_total=3)),
        Diag(RUN, 3, 0, "air", t, phase_end=fr.PhaseEnd(fr.Phase.DL, late_total=3, lost=((2, 1), (0, 2)),
                                                         slots=(0, 1, 2), echo=(0, 2))),
        Control(RUN, 0, 0, "launcher", t, Command.START, config={"swarm": {"uavs": 4}}),
        Control(RUN, 0, 0, "launcher", t, Command.START, 199, {"k": 3}),   # as the launcher sends it: K - 1
        Control(RUN, 0, 0, "launcher", t, Command.CONFIG, config={"ul_loss": 0.25}),
        Log(RUN, 3, 0, "bs", t, logging.WARNING, "slot 2 lost ünïcode", "bs_controller", "bs.py", 42, seq=9),
        # batched kinds (emulation.batch)
        fr.UplinkBatch(RUN, 3, 0, "agent-0", t, np.array([0, 2]), c((2, 6))),
        fr.UavRxBatch(RUN, 3, 0, "air", t, "agent-0", np.array([0, 2]), c((2, 3)), np.array([0.5, 1 + 1j, 0]),
                      np.array([[True, False, True], [True, True, True]])),
        fr.PoseBatch(RUN, 3, 0, "agent-0", t, np.array([1]), np.arange(6.0)[None], np.zeros((1, 6))),
        fr.BsRxBatch(RUN, 3, 0, "air", t, np.array([0, 1, 4]), c((NR, 3))),
        fr.DlTxBatch(RUN, 3, 0, "bs", t, c((NT, 3)), np.array([1.0, 2.0, 0.5j])),
        fr.BsRadarTxBatch(RUN, 3, 0, "bs", t, c((NT, 6)), 0.25),
    ]


@pytest.mark.parametrize("frame", samples(), ids=lambda f: f.KIND.name)
def test_round_trip_every_kind(frame):
    data = encode(frame)
    back = decode(frame.KIND, data)
    assert type(back) is type(frame) and back == frame
    # by key, as a subscriber sees it, and by kind name
    assert decode(keys.key_for(frame), data) == frame
    assert decode(frame.KIND.name, data) == frame
    for name in ("samples", "h_ul", "h_dl", "g"):
        if hasattr(frame, name):
            assert getattr(back, name).shape == getattr(frame, name).shape
            assert getattr(back, name).dtype == np.complex64
            getattr(back, name)[...] = 0  # decoded arrays are writable copies


def test_every_kind_has_a_sample_and_a_schema():
    assert {f.KIND for f in samples()} == set(Kind) == set(FRAME_CLASSES)
    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set())
    names = {f"{fds.file[0].package}.{m.name}" for m in fds.file[0].message_type}
    for k in Kind:
        assert schema_name(k) in names and kind_of_schema(schema_name(k)) == k
    assert "message UplinkTx {" in proto_source()


def test_complex128_wire_is_exact():
    x = rng.standard_normal(NR) + 1j * rng.standard_normal(NR)  # complex128, not representable in c64
    f = BsRx(RUN, 0, 0, "air", 1, x)
    back = decode(Kind.BS_RX, encode(f, dtype=np.complex128))
    assert back.samples.dtype == np.complex128 and np.array_equal(back.samples, x)
    lossy = decode(Kind.BS_RX, encode(f))
    assert lossy.samples.dtype == np.complex64 and np.allclose(lossy.samples, x, rtol=1e-6)


def test_dims_check_shapes_against_the_run():
    f = BsRx(RUN, 0, 0, "air", 1, c(NR))
    decode(Kind.BS_RX, encode(f), dims=Dims(N, NR, NT))
    with pytest.raises(FrameError) as e:
        decode(Kind.BS_RX, encode(f), dims=Dims(N, NR + 1, NT))
    assert e.value.reason == "size"
    cs = ChannelState(RUN, 0, 0, "air", 1, c((NR, N)), c((N, NT)), c((NR, NT)))
    with pytest.raises(FrameError) as e:
        decode(Kind.CHANNEL_STATE, encode(cs), dims=Dims(N + 1, NR, NT))
    assert e.value.reason == "size"


# -- malformed frames --------------------------------------------------------------------------------

def reason(kind_or_key, data, **kw):
    with pytest.raises(FrameError) as e:
        decode(kind_or_key, data, **kw)
    assert e.value.reason in REASONS
    return e.value.reason


@pytest.mark.parametrize("frame", samples(), ids=lambda f: f.KIND.name)
def test_wrong_version(frame):
    assert reason(frame.KIND, seal(to_message(frame, version=2))) == "version"
    assert reason(frame.KIND, seal(to_message(frame, version=0))) == "version"


@pytest.mark.parametrize("frame", samples(), ids=lambda f: f.KIND.name)
def test_truncated_at_every_length(frame):
    data = encode(frame)
    for cut in range(0, len(data)):
        r = reason(frame.KIND, data[:cut])
        assert r == "truncated", (cut, len(data), r)


@pytest.mark.parametrize("frame", samples(), ids=lambda f: f.KIND.name)
def test_corrupt_byte_is_parse(frame):
    data = bytearray(encode(frame))
    for pos in range(len(data) - 6, 0, -max(1, len(data) // 25)):
        bad = bytearray(data)
        bad[pos] ^= 0x5A
        assert reason(frame.KIND, bytes(bad)) in ("parse", "version", "kind", "truncated"), pos
    # a flip inside the samples / payload (after the header) is caught by the CRC
    bad = bytearray(data)
    bad[-8] ^= 0x01
    assert reason(frame.KIND, bytes(bad)) == "parse"


def test_random_bytes_are_parse():
    r = random.Random(1)
    for n in list(range(1, 64)) + [100, 1000, 10000]:
        for _ in range(5):
            data = bytes(r.getrandbits(8) for _ in range(n))
            for k in Kind:
                assert reason(k, data) == "parse", (n, k)
    assert reason(Kind.BS_RX, os.urandom(4096)) == "parse"
    assert reason(Kind.BS_RX, b"") == "truncated"
    assert reason(Kind.BS_RX, object()) == "parse"


def nan_frames():
    t = 1
    bad = c(NR)
    bad[3] = np.nan
    yield BsRx(RUN, 0, 0, "air", t, bad)
    yield BsRx(RUN, 0, 0, "air", t, np.full(NR, np.inf, np.complex64))
    yield UplinkTx(RUN, 0, 0, "agent-0", t, complex(np.nan, 0), 0)
    yield DlTx(RUN, 0, 0, "bs", t, c(NT), a=complex(0, np.inf))
    yield ChannelState(RUN, 0, 0, "air", t, c((NR, N)), np.full((N, NT), np.nan, np.complex64), c((NR, NT)))
    yield Pose(RUN, 0, 0, "agent-0", t, 0, np.array([0, 0, np.nan, 0, 0, 0.0]), np.zeros(6))
    yield Sensing(RUN, 0, 0, "bs", t, np.nan, 0.1, 1.0)
    yield Sensing(RUN, 0, 0, "bs", t, 0.1, 0.1, 1.0, np.array([1, np.inf], np.float32))
    yield Diag(RUN, 0, 0, "bs", t, t_solve_ms=np.nan)


@pytest.mark.parametrize("frame", list(nan_frames()), ids=lambda f: f.KIND.name)
def test_nan_rejected(frame):
    with pytest.raises(FrameError) as e:
        encode(frame)  # the sender refuses too
    assert e.value.reason == "nan"
    assert reason(frame.KIND, encode(frame, validate=False)) == "nan"


def test_wrong_size():
    f = BsRx(RUN, 0, 0, "air", 1, c(NR))
    m = to_message(f)
    m.samples.data = m.samples.data[:-8]  # one sample short of the declared shape
    assert reason(Kind.BS_RX, seal(m)) == "size"
    m = to_message(f)
    del m.samples.shape[:]
    m.samples.shape.extend([NR, 1])  # 2-D where 1-D is expected
    assert reason(Kind.BS_RX, seal(m)) == "size"
    m = to_message(UplinkTx(RUN, 0, 0, "agent-0", 1, 1j, 0))
    m.samples.data += m.samples.data
    del m.samples.shape[:]
    m.samples.shape.append(2)  # an uplink transmission carries exactly one sample
    assert reason(Kind.UPLINK_TX, seal(m)) == "size"
    cs = ChannelState(RUN, 0, 0, "air", 1, c((NR, N)), c((N + 1, NT)), c((NR, NT)))  # N disagrees
    assert reason(Kind.CHANNEL_STATE, encode(cs, validate=False)) == "size"
    p = Pose(RUN, 0, 0, "agent-0", 1, 0, np.zeros(5), np.zeros(6))
    assert reason(Kind.POSE, encode(p, validate=False)) == "size"
    m = to_message(f)
    m.samples.dtype = 7
    assert reason(Kind.BS_RX, seal(m)) == "range"


def test_wrong_kind_for_key():
    data = encode(BsRx(RUN, 0, 0, "air", 1, c(NR)))
    assert reason(keys.ul_tx(RUN, 0), data) == "kind"
    assert reason(keys.dl_echo(RUN), data) == "kind"
    assert reason(Kind.ECHO, data) == "kind"
    assert reason(keys.alive(RUN, "bs", "0"), data) == "key"
    assert reason("isac/run-1/nothing/here", data) == "key"
    assert reason("other/run-1/ul/rx", data) == "key"
    assert reason("NOT_A_KIND", data) == "kind"


def test_frame_disagreeing_with_key():
    up = encode(UplinkTx(RUN, 0, 0, "agent-0", 1, 1j, 1))
    assert reason(keys.ul_tx(RUN, 2), up) == "key"          # uav 1 on uav 2's key
    assert reason(keys.ul_tx("run-2", 1), up) == "key"      # another run
    d = encode(Diag(RUN, 0, 0, "bs", 1))
    assert reason(keys.diag(RUN, "air"), d) == "key"        # sender != process of the key
    assert decode(keys.diag(RUN, "bs"), d).sender == "bs"


def test_ranges():
    t = 1
    for f in [BsRx(RUN, 0, UL_SLOTS, "air", t, c(NR)), DlTx(RUN, 0, DL_SLOTS, "bs", t, c(NT), 1),
              Pose(RUN, 0, 1, "agent-0", t, 0, np.zeros(6), np.zeros(6)),
              BsRx(RUN, MAX_PERIOD + 1, 0, "air", t, c(NR)), BsRx(RUN, 0, 0, "air", -5, c(NR)),
              BsRx(RUN, 0, 0, "bad/sender", t, c(NR)), BsRx("", 0, 0, "air", t, c(NR)),
              UplinkTx(RUN, 0, 0, "agent-0", t, 1j, 10**6), Log(RUN, 0, 0, "bs", t, 1000, "x"),
              Diag(RUN, 0, 0, "bs", t, t_period_ms=-1.0)]:
        assert reason(f.KIND, encode(f, validate=False)) == "range", f
    m = to_message(Control(RUN, 0, 0, "launcher", t, Command.STOP))
    m.command = 99
    assert reason(Kind.CONTROL, seal(m)) == "range"
    assert decode(Kind.BS_RX, encode(BsRx(RUN, 0, UL_SLOTS - 1, "air", t, c(NR)))).slot == UL_SLOTS - 1


def test_bad_json_is_parse():
    m = to_message(Control(RUN, 0, 0, "launcher", 1, Command.CONFIG))
    m.config_json = "{not json"
    assert reason(Kind.CONTROL, seal(m)) == "parse"
    m.config_json = '{"x": NaN}'
    assert reason(Kind.CONTROL, seal(m)) == "parse"
    m.config_json = "[1, 2]"
    assert reason(Kind.CONTROL, seal(m)) == "parse"


# -- keys --------------------------------------------------------------------------------------------

def test_key_space_round_trip():
    cases = {
        keys.ul_tx(RUN, 12): (Kind.UPLINK_TX, {"uav": 12}), keys.ul_rx(RUN): (Kind.BS_RX, {}),
        keys.ul_radar(RUN): (Kind.BS_RADAR_TX, {}), keys.dl_tx(RUN): (Kind.DL_TX, {}),
        keys.dl_rx(RUN, 0): (Kind.UAV_RX, {"uav": 0}), keys.dl_echo(RUN): (Kind.ECHO, {}),
        keys.csi(RUN): (Kind.CHANNEL_STATE, {}), keys.pose(RUN, 3): (Kind.POSE, {"uav": 3}),
        keys.sense(RUN): (Kind.SENSING, {}), keys.diag(RUN, "bs"): (Kind.DIAG, {"process": "bs"}),
        keys.ctl(RUN): (Kind.CONTROL, {"target": "all"}), keys.log(RUN, "air"): (Kind.LOG, {"process": "air"}),
        keys.alive(RUN, "agent", "2"): (None, {"role": "agent", "ident": "2"}),
    }
    for key, (kind, attrs) in cases.items():
        assert key.startswith(f"isac/{RUN}/")
        info = keys.parse_key(key)
        assert info.run == RUN and info.kind == kind and keys.kind_of_key(key) == kind
        for a, v in attrs.items():
            assert getattr(info, a) == v
    assert keys.ul_tx(RUN, 1) == "isac/run-1/ul/tx/1"
    assert keys.everything(RUN) == "isac/run-1/**"
    assert keys.alive_all(RUN, "agent") == "isac/run-1/alive/agent/*"
    lab = keys.ul_rx(RUN, prefix="lab/isac")
    assert lab == "lab/isac/run-1/ul/rx" and keys.parse_key(lab, "lab/isac").kind == Kind.BS_RX
    for bad in ["isac/run-1/ul/tx/01", "isac/run-1/ul/tx/x", "isac/run-1/ul", "isac//ul/rx", "isac/run-1",
                "isac/run-1/diag/a/b", "foo/run-1/ul/rx", "isac/run-1/ul/rx/extra"]:
        with pytest.raises(ValueError):
            keys.parse_key(bad)
        assert keys.kind_of_key(bad) is None
    for bad_args in [lambda: keys.ul_tx("a/b", 1), lambda: keys.ul_tx(RUN, -1), lambda: keys.ul_tx(RUN, "1"),
                     lambda: keys.diag(RUN, "x*"), lambda: keys.root(RUN, prefix="")]:
        with pytest.raises(ValueError):
            bad_args()


# -- reject counting ---------------------------------------------------------------------------------

def test_reject_counter_counts_by_kind_and_reason_thread_safe(caplog):
    rc = RejectCounter("test", log_first=3)
    good = encode(BsRx(RUN, 0, 0, "air", 1, c(NR)))
    caplog.set_level(logging.WARNING, logger="isac_ota.protocol")

    def work():
        for _ in range(500):
            assert rc.decode(keys.ul_rx(RUN), good) is not None
            assert rc.decode(keys.ul_rx(RUN), good[:-3]) is None
            assert rc.decode(keys.ul_tx(RUN, 0), good) is None

    threads = [threading.Thread(target=work) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert rc.total == 4000
    assert rc.as_dict() == {"BS_RX": {"truncated": 2000}, "UPLINK_TX": {"kind": 2000}}
    assert rc.count(Kind.UPLINK_TX) == 2000 and rc.count(reason="truncated") == 2000
    assert rc.by_reason() == {"truncated": 2000, "kind": 2000}
    assert len([r for r in caplog.records if "reject" in r.getMessage()]) == 3  # only the first few
    caplog.clear()
    rc.log_samples()
    rc.log_summary(level=logging.WARNING)
    assert len(caplog.records) == 4
    rc.reject(None, "key", "isac/zzz", "unknown")
    assert rc.as_dict()["unknown"] == {"key": 1}


def test_docs_carry_the_current_schema():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    assert proto_source().strip() in doc, "docs/protocol.md: regenerate the .proto block from proto_source()"


def test_docs_generated_blocks_are_current():
    from isac_ota.protocol import docgen
    assert docgen.main(["--check"]) == 0, "python -m isac_ota.protocol.docgen"


def test_key_space_table_covers_every_kind_and_round_trips():
    assert [s.kind for s in keys.KEY_SPACE] and {s.kind for s in keys.KEY_SPACE} == set(Kind)
    for f in samples():
        key = keys.key_for(f, target="bs")
        assert f.key(target="bs") == key
        info = keys.parse_key(key)
        assert info.kind == f.KIND and info.run == f.run
        spec = keys.KEY_OF_KIND[f.KIND]
        if spec.param == "uav":
            assert info.uav == f.uav
        elif spec.param == "process":
            assert info.process == f.sender
        elif spec.param == "target":
            assert info.target == (f.agent if spec.attr else "bs")


def test_phase_end_is_typed_and_checked():
    end = fr.PhaseEnd(fr.Phase.DL, lost=((3, 1),), slots=(0, 1, 2), echo=(0, 1, 2))
    back = decode(Kind.DIAG, encode(Diag(RUN, 1, 0, "air", 1, phase_end=end)))
    assert back.phase_end == end and back.phase_end.dl_lost == 1 and back.extra == {}
    assert decode(Kind.DIAG, encode(Diag(RUN, 1, 0, "bs", 1))).phase_end is None
    with pytest.raises(FrameError) as e:   # a UAV beyond the run's N
        decode(Kind.DIAG, encode(Diag(RUN, 1, 0, "air", 1, phase_end=end)), dims=Dims(n=3))
    assert e.value.reason == "range"
    for bad, why in ((fr.PhaseEnd(fr.Phase.UL, sent=(6,)), "range"), (fr.PhaseEnd(fr.Phase.DL, echo=(3,)), "range"),
                     (fr.PhaseEnd(fr.Phase.UL, sent=tuple(range(6)) + (0,)), "size")):
        with pytest.raises(FrameError) as e:
            encode(Diag(RUN, 1, 0, "air", 1, phase_end=bad))
        assert e.value.reason == why
    m = to_message(Diag(RUN, 1, 0, "air", 1, phase_end=end))
    m.phase_end.phase = 7
    assert reason(Kind.DIAG, seal(m)) == "range"
    m = to_message(Diag(RUN, 1, 0, "air", 1, phase_end=end))
    m.phase_end.lost_slots.append(0)
    assert reason(Kind.DIAG, seal(m)) == "size"


def test_phase_end_of_logs_before_the_typed_field_reads_the_same():
    """A DIAG written before PhaseEnd carried the end of a phase in extra_json; decode maps it."""
    old_ul = Diag(RUN, 2, 0, "air", 1, lost_slots=1, extra={"phase": "ul", "sent": [0, 2, 3, 4, 5], "ul_uav_lost": 1,
                                                            "ul_missing": 0, "late_total": 2})
    old_dl = Diag(RUN, 2, 0, "air", 1, extra={"phase": "dl", "dl_lost": 1, "lost": [[1, 2]], "slots": [0, 1, 2],
                                              "echo": [0, 1], "other": 5})
    ul = decode(Kind.DIAG, encode(old_ul))
    assert ul.phase_end == fr.PhaseEnd(fr.Phase.UL, sent=(0, 2, 3, 4, 5), uav_lost=1, late_total=2) and ul.extra == {}
    dl = decode(Kind.DIAG, encode(old_dl))
    assert dl.phase_end == fr.PhaseEnd(fr.Phase.DL, lost=((1, 2),), slots=(0, 1, 2), echo=(0, 1))
    assert dl.extra == {"other": 5}


def test_each_role_subscribes_to_what_the_key_space_says():
    """keys.subscriptions (KEY_SPACE's received_by): the keys the BS, channel emulator, agent and launcher
    processes subscribe to (what their mains listed by hand before)."""
    r, pre = "R", "lab/isac"
    assert sorted(keys.subscriptions("bs", r, pre)) == sorted([
        keys.ul_rx(r, pre), keys.csi(r, pre), keys.dl_echo(r, pre), keys.diag(r, "air", pre), keys.ctl_all(r, pre),
        keys.ul_rxb(r, pre)])
    assert sorted(keys.subscriptions("air", r, pre)) == sorted([
        keys.ul_tx_all(r, pre), keys.ul_radar(r, pre), keys.dl_tx(r, pre), keys.pose_all(r, pre), keys.ctl_all(r, pre),
        keys.ul_txb_all(r, pre), keys.dl_txb(r, pre), keys.pose_batch_all(r, pre), keys.ul_radarb(r, pre)])
    assert sorted(keys.subscriptions("agent", r, pre, uavs=[3, 4], process="agent-3-4")) == sorted([
        keys.dl_rx(r, 3, pre), keys.dl_rx(r, 4, pre), keys.diag(r, "air", pre), keys.ctl_all(r, pre),
        keys.dl_rxb(r, "agent-3-4", pre)])
    assert sorted(keys.subscriptions("launcher", r, pre)) == sorted([
        keys.pose_all(r, pre), keys.pose_batch_all(r, pre), f"{keys.root(r, pre)}/diag/*", keys.sense(r, pre),
        f"{keys.root(r, pre)}/log/*"])
    with pytest.raises(ValueError):
        keys.subscriptions("agent", r, pre, uavs=[3])   # its own UAV_RX_BATCH key needs its process id
    with pytest.raises(ValueError):
        keys.subscriptions("channel-emulator", r, pre)   # a role id (air), not a command name
    assert keys.subscriptions("replay", r, pre) == []


def test_in_memory_routes_deliver_what_zenoh_would():
    """keys.matcher over a role's subscriptions (deploy.inmemory.routes): per UAV, per process, one sender; the
    agents get the downlink through the channel emulator only (UAV_RX), never the BS's DL_TX."""
    from deploy.inmemory import routes

    agent = keys.matcher(keys.subscriptions("agent", RUN, uavs=[3], process="agent-3-3"))
    assert agent(keys.dl_rx(RUN, 3)) and not agent(keys.dl_rx(RUN, 4)) and not agent(keys.dl_rx("other", 3))
    assert agent(keys.diag(RUN, "air")) and not agent(keys.diag(RUN, "bs"))
    assert agent(keys.ctl(RUN, "bs")) and agent(keys.dl_rxb(RUN, "agent-3-3")) and not agent(keys.dl_rxb(RUN, "agent-0-2"))
    assert not agent(keys.dl_tx(RUN)) and not agent(keys.ul_tx(RUN, 3))
    with pytest.raises(ValueError):
        keys.matcher([keys.everything(RUN)])

    class Core:   # what routes needs of an agent core
        def __init__(self, name, uavs=()):
            self.sender, self.uavs = name, list(uavs)

    air, bs, a = Core("air"), Core("bs"), Core("agent-0-3", range(4))
    to = routes(RUN, air, bs, [a])
    assert [c for _, c in to] == [air, bs, a]
    for f in samples():
        got = {c.sender for receives, c in to if receives(f.key(target="all"))}
        want = {("agent-0-3" if s.role == "agent" else s.role) for s in keys.KEY_OF_KIND[f.KIND].received_by
                if s.role in ("air", "bs", "agent") and s.only in (None, keys.OWN, f.sender)}
        if f.KIND == Kind.UAV_RX_BATCH and f.agent != "agent-0-3":
            want.discard("agent-0-3")
        assert got == want, f.KIND.name


def test_per_kind_attributes_drive_the_bus_and_the_decoders():
    """SIGNAL_PATH (the Bus's high-priority, drop-in-real-time frames; what analyze skips), DOWNLINK_TX (N samples
    in the ideal downlink: dims_of), BATCH (BATCH_KINDS): on the frame classes, read by their callers."""
    from isac_ota.analysis.analyze import KINDS
    from isac_ota.config import Scenario
    from isac_ota.runtime.bus import dims_of

    record = {Kind.POSE, Kind.POSE_BATCH, Kind.SENSING, Kind.DIAG, Kind.CONTROL, Kind.LOG}
    assert {k for k, c in FRAME_CLASSES.items() if c.SIGNAL_PATH} == set(Kind) - record
    assert set(KINDS) == record
    assert fr.BATCH_KINDS == {k for k in Kind if k.name.endswith("_BATCH")}
    for mode, nt in (("ideal", 5), ("sca", 8)):
        d = dims_of(Scenario().with_overrides({"swarm.uavs": 5, "bs.antennas_rx": 7, "bs.antennas_tx": 8,
                                               "downlink.mode": mode}))
        assert set(d) == set(Kind)
        assert d[Kind.DL_TX] == d[Kind.DL_TX_BATCH] == Dims(5, 7, nt)
        assert d[Kind.BS_RADAR_TX] == d[Kind.CHANNEL_STATE] == Dims(5, 7, 8)


def test_a_removed_command_is_out_of_range():
    """Command 3 (was STEP, never sent) is reserved: a frame carrying it is rejected as ``range``; the .proto
    reserves its number and name."""
    assert 3 not in Command._value2member_map_ and not hasattr(Command, "STEP")
    m = to_message(Control(RUN, 0, 0, "launcher", 1, Command.STOP))
    m.command = 3
    with pytest.raises(FrameError) as e:
        decode(Kind.CONTROL, seal(m))
    assert e.value.reason == "range"
    assert 'reserved 3;\n  reserved "CMD_STEP";' in proto_source()
