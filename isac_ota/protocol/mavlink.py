"""The MAVLink wire protocol (autopilot side): pymavlink imported with MAVLink 2 selected, shared by
the agent's vehicle backend and the built-in vehicle (ArduPilot and PX4 SITL speak MAVLink 2).

pymavlink picks the wire protocol from the MAVLINK20 environment variable at import time and can
switch it globally when a v2 frame arrives on a v1 link; select v2 up front, once, for everyone.
"""
import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink


def enum_name(enum: str, value: int) -> str:
    e = mavlink.enums.get(enum, {})
    return e[value].name if value in e else f"{enum}({value})"


# ---- fast paths (issue 14 section 1): the same bytes and the same message objects as pymavlink, without
# its per-byte parser loop and its generic packing.  Used by the built-in vehicle's fleet loop.
import struct  # noqa: E402

_H2 = struct.Struct("<BBBBBBBHB")               # MAVLink 2 header, as MAVLink_header.pack
_CRC = struct.Struct("<H")
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)    # fastcrc, as pymavlink's x25crc uses when installed
MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
_IFLAG_SIGNED = 1


def crc16(buf: bytes) -> int:
    """CRC-16/MCRF4XX (X.25) of buf, as ``mavlink.x25crc(buf).crc``."""
    if _mcrf4xx is not None:
        return _mcrf4xx(bytes(buf), 0xFFFF)
    return mavlink.x25crc(buf).crc


def send_v2(mav, msgid: int, crc_extra: int, payload: bytes) -> bool:
    """Send a message given its packed payload (wire order) exactly as ``mav.send(msg)`` would: MAVLink 2,
    trailing zeros stripped, the link's sequence number, system and component, the same counters.
    False (nothing sent) when pymavlink must do it: signing, MAVLink 1 selected, a send callback."""
    if (mav.signing.sign_outgoing or mav.send_callback is not None
            or float(mavlink.WIRE_PROTOCOL_VERSION) != 2.0):
        return False
    payload = payload.rstrip(b"\0") or payload[:1]
    buf = _H2.pack(MAGIC_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                   msgid & 0xFFFF, msgid >> 16) + payload
    buf += _CRC.pack(crc16(buf[1:] + bytes((crc_extra,))))
    mav.file.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return True


_DECODERS: dict = {}


def _decoder(msgid: int):
    """(class, unpacker, size, field order, crc extra byte, has strings) of a message without arrays, or
    None (pymavlink's decode handles it)."""
    d = _DECODERS.get(msgid, False)
    if d is False:
        t = mavlink.mavlink_map.get(msgid)
        d = None
        if t is not None and sum(t.lengths) == len(t.lengths):
            fmt = t.unpacker.format
            d = (t, t.unpacker, t.unpacker.size, tuple(t.orders), bytes((t.crc_extra,)),
                 "s" in fmt or "c" in fmt)
        _DECODERS[msgid] = d
    return d


def decode(mav, frame: bytearray):
    """``mav.decode(frame)``: the same message object (fields, header, _msgbuf, _payload, _crc); an unsigned
    MAVLink 2 frame of a message without arrays on a link without a signing key is unpacked directly,
    everything else by pymavlink.  Raises MAVError on a bad CRC, as pymavlink does."""
    if frame[0] != MAGIC_V2 or frame[2] != 0 or mav.signing.secret_key is not None:
        return mav.decode(frame)
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    d = _decoder(msgid)
    if d is None:
        return mav.decode(frame)
    msgtype, unpacker, size, order, extra, strings = d
    mlen = frame[1]
    crc = frame[10 + mlen] | frame[11 + mlen] << 8
    if crc != crc16(bytes(frame[1:10 + mlen]) + extra) and not mavlink.MAVLINK_IGNORE_CRC:
        raise mavlink.MAVError("invalid MAVLink CRC in msgID %u 0x%04x should be 0x%04x"
                               % (msgid, crc, crc16(bytes(frame[1:10 + mlen]) + extra)))
    body = bytes(frame[10:10 + mlen])
    if mlen < size:
        body += bytes(size - mlen)
    t = unpacker.unpack(body[:size])
    fields = [t[i] for i in order]
    if strings:
        fields = [x.rstrip(b"\x00") if isinstance(x, bytes) else x for x in fields]
    try:
        m = msgtype(*fields)
    except Exception as e:
        raise mavlink.MAVError("Unable to instantiate MAVLink message of type %s : %s" % (msgtype, e))
    m._signed = False
    m._msgbuf = frame
    m._payload = frame[6:-2]
    m._crc = crc
    m._header = mavlink.MAVLink_header(msgid, 0, frame[3], mlen, frame[4], frame[5], frame[6])
    return m


def parse(mav, data) -> list:
    """Feed received bytes to ``mav``'s parser buffer and return the messages completed, in order, as
    pymavlink's robust parser (``mav.parse_char`` with robust_parsing) would yield them, BAD_DATA left
    out: a run of bytes without a frame start, a frame with unknown incompat flags, a bad CRC or a
    refused signature is dropped whole (counted in total_receive_errors).  A partial frame stays in
    ``mav.buf`` for the next call."""
    buf = mav.buf
    if mav.buf_index:
        del buf[:mav.buf_index]
        mav.buf_index = 0
    buf += data
    mav.total_bytes_received += len(data)
    out = []
    i, n = 0, len(buf)
    while i < n:
        c = buf[i]
        if c != MAGIC_V2 and c != MAGIC_V1:
            j = i + 1
            while j < n and buf[j] != MAGIC_V2 and buf[j] != MAGIC_V1:
                j += 1
            mav.total_receive_errors += 1       # one BAD_DATA per run, as pymavlink
            i = j
            continue
        if n - i < 3:
            break
        if c == MAGIC_V2:
            flags = buf[i + 2]
            flen = buf[i + 1] + 12 + (13 if flags & _IFLAG_SIGNED else 0)
        else:
            flags = 0
            flen = buf[i + 1] + 8
        if n - i < flen:
            break
        frame = buf[i:i + flen]
        i += flen
        if flags & ~_IFLAG_SIGNED:
            mav.total_receive_errors += 1
            continue
        try:
            m = decode(mav, frame)
        except mavlink.MAVError:
            mav.total_receive_errors += 1
            continue
        mav.total_packets_received += 1
        out.append(m)
    if i:
        del buf[:i]
    return out
