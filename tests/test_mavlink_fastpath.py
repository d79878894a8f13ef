"""isac_ota.protocol.mavlink's fast paths against pymavlink (issue 14 section 1): ``parse`` yields the same
messages as pymavlink's robust parser on the same byte stream (split anywhere, garbage, MAVLink 1,
bad CRCs, unknown incompat flags, signed frames), ``decode`` the same message objects as
``MAVLink.decode``, ``send_v2`` the same bytes and counters as ``MAVLink.send``."""
import random

import pytest

from isac_ota.protocol import mavlink as wire
from isac_ota.protocol.mavlink import mavlink


class _Sink:
    def __init__(self):
        self.out = bytearray()

    def write(self, b):
        self.out += b


def _mav(sysid=1, comp=1, robust=True):
    m = mavlink.MAVLink(_Sink(), srcSystem=sysid, srcComponent=comp)
    m.robust_parsing = robust
    return m


def _messages(rng):
    R = mavlink
    f = rng.uniform
    yield R.MAVLink_set_position_target_local_ned_message(
        rng.randrange(2**32), rng.randrange(256), 1, R.MAV_FRAME_LOCAL_NED, rng.choice([0, 0b110000111, 0xFFF, 0b111111000]),
        f(-50, 50), f(-50, 50), f(-20, 0), f(-3, 3), f(-3, 3), f(-1, 1), f(-2, 2), f(-2, 2), 0.0, 0.0, 0.0)
    yield R.MAVLink_command_long_message(rng.randrange(256), 1, rng.choice([400, 176, 511, 512, 31010]), 0,
                                         f(0, 1), f(0, 100), 0.0, 0.0, 0.0, 0.0, f(0, 10))
    yield R.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    yield R.MAVLink_set_mode_message(1, 1, rng.randrange(20))
    yield R.MAVLink_request_data_stream_message(1, 1, 6, 10, 1)
    yield R.MAVLink_statustext_message(4, b"PreArm: something")
    yield R.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 3.0, 9)
    yield R.MAVLink_local_position_ned_message(rng.randrange(2**32), f(-9, 9), 0.0, f(-9, 0), 0.0, 0.0, 0.0)


def _stream(rng, n=300, signing_key=None):
    tx = _mav(sysid=255, comp=190)
    if signing_key is not None:
        tx.signing.secret_key = signing_key
        tx.signing.sign_outgoing = True
        tx.signing.link_id = 1
        tx.signing.timestamp = 1000
    frames = []
    for _ in range(n):
        for m in _messages(rng):
            if rng.random() < 0.3:
                continue
            b = bytearray(m.pack(tx, force_mavlink1=rng.random() < 0.05 and signing_key is None))
            tx.seq = (tx.seq + 1) % 256
            r = rng.random()
            if r < 0.03:
                b[-1] ^= 0x5A                       # bad CRC (or signature)
            elif r < 0.05:
                frames.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9))))   # garbage
            elif r < 0.06 and b[0] == 0xFD:
                b[2] |= 0x04                        # unknown incompat flag
            frames.append(bytes(b))
    return b"".join(frames)


def _fields(m):
    return (m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(),
            m.to_dict() if m.get_type() != "BAD_DATA" else None, bytes(m.get_msgbuf()),
            bytes(m.get_payload() or b""), m.get_crc(), m._signed, m._header.__dict__)


def _link(key=None, accept=None):
    mav = _mav()
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.allow_unsigned_callback = accept
    return mav


def _reference(data, chunks, key=None, accept=None):
    mav = _link(key, accept)
    out = []
    for ch in chunks(data):
        m = mav.parse_char(ch)
        while m is not None:
            if m.get_type() != "BAD_DATA":
                out.append(_fields(m))
            m = mav.parse_char(b"")
    return out, mav


def _fast(data, chunks, key=None, accept=None):
    mav = _link(key, accept)
    out = []
    for ch in chunks(data):
        out += [_fields(m) for m in wire.parse(mav, ch)]
    return out, mav


def _chunker(rng, mode):
    def chunks(data):
        if mode == "whole":
            yield data
            return
        i = 0
        while i < len(data):
            k = 1 if mode == "bytes" else rng.randrange(1, 200)
            yield data[i:i + k]
            i += k
    return chunks


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("mode", ["whole", "random", "bytes"])
def test_parse_yields_what_pymavlink_yields(seed, mode):
    data = _stream(random.Random(seed), n=120 if mode == "bytes" else 300)
    want, ref = _reference(data, _chunker(random.Random(seed), mode))
    got, mav = _fast(data, _chunker(random.Random(seed), mode))
    assert len(want) > 500
    assert got == want
    assert mav.total_packets_received == len(want)
    assert mav.total_bytes_received == ref.total_bytes_received == len(data)


@pytest.mark.parametrize("own_key", [True, False])
def test_parse_on_a_signed_link_as_pymavlink(own_key):
    """A link with a key: pymavlink's own decode (signature check, the unsigned callback) decides."""
    key = bytes(range(32))
    data = _stream(random.Random(7), signing_key=key if own_key else bytes(32))
    data += _stream(random.Random(8))                       # unsigned frames on the signed link
    seen_ref, seen_fast = [], []
    want, ref = _reference(data, _chunker(random.Random(9), "random"), key,
                           lambda _m, i: seen_ref.append(i) or i == 109)
    got, mav = _fast(data, _chunker(random.Random(9), "random"), key,
                     lambda _m, i: seen_fast.append(i) or i == 109)
    assert got == want and seen_fast == seen_ref
    assert (mav.signing.goodsig_count, mav.signing.badsig_count) == (ref.signing.goodsig_count,
                                                                    ref.signing.badsig_count)
    if own_key:
        assert mav.signing.goodsig_count > 100


def test_decode_is_pymavlink_decode():
    rng = random.Random(3)
    tx = _mav(sysid=7, comp=3)
    for _ in range(200):
        for m in _messages(rng):
            b = bytearray(m.pack(tx))
            assert _fields(wire.decode(_mav(), bytearray(b))) == _fields(_mav().decode(bytearray(b)))
    b = bytearray(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(tx))
    b[-2] ^= 1
    with pytest.raises(mavlink.MAVError):
        wire.decode(_mav(), b)


def test_send_v2_is_mav_send():
    rng = random.Random(5)
    a, b = _mav(sysid=9, comp=1), _mav(sysid=9, comp=1)
    a.seq = b.seq = 250
    L = mavlink.MAVLink_local_position_ned_message
    for k in range(600):
        vals = (rng.randrange(2**32), *(rng.choice([0.0, -0.0, rng.uniform(-100, 100)]) for _ in range(6)))
        if k % 50 == 0:
            vals = (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        a.send(L(*vals))
        assert wire.send_v2(b, L.msgid if hasattr(L, "msgid") else 32, L.crc_extra, L.unpacker.pack(*vals))
    assert bytes(b.file.out) == bytes(a.file.out)
    assert (b.seq, b.total_packets_sent, b.total_bytes_sent) == (a.seq, a.total_packets_sent, a.total_bytes_sent)
    b.signing.sign_outgoing = True
    assert not wire.send_v2(b, 32, L.crc_extra, L.unpacker.pack(*vals))
