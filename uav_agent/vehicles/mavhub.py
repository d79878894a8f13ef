"""One thread and one selector for every MAVLink link of a process (issue 14 section 1).

Every :class:`~uav_agent.vehicles.mavlink.MavlinkVehicle` of the process attaches its link to the
process's hub (:func:`hub`) instead of running a reader and a keep-alive thread of its own: the hub
waits on one selector over all the links' sockets (and a wake-up pipe) until a socket is readable or
the earliest keep-alive duty of any vehicle is due, never polling.

Reading: what the socket has is read in one ``recv`` (pymavlink's reader asks for the next header, then
the rest, one syscall each), split into frames on the raw header (MAVLink 1 and 2, signed or not), and
only the message ids the agent uses (``WANTED``) are decoded, by pymavlink's own ``decode`` (CRC,
signature, unpacking as before); the others are skipped undecoded.  A frame with a bad CRC is skipped
whole, as pymavlink's parser does.

Keep-alive: each vehicle's ``_keep(now)`` does what its keeper thread did (GCS heartbeat at 1 Hz, the
setpoint re-sent after ``keepalive`` s, the zero-velocity hold when the agent stopped commanding) and
returns when it is next due; the hub runs the due ones together (a wake-up up to ``SLACK`` s late
collects neighbours due at nearly the same time).
"""
from __future__ import annotations

import os
import selectors
import struct
import threading
import time

from isac_ota.protocol.mavlink import crc16, mavlink

# HEARTBEAT, SYS_STATUS, PARAM_VALUE, LOCAL_POSITION_NED, COMMAND_ACK, STATUSTEXT: what _dispatch reads
WANTED = frozenset({0, 1, 22, 32, 77, 253})
MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
_H2 = struct.Struct("<BBBBBBBHB")                 # MAVLink 2 header
_CRC = struct.Struct("<H")
_LPN = mavlink.MAVLink_local_position_ned_message
_LPN_ID, _LPN_EXTRA = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, bytes((_LPN.crc_extra,))
_LPN_STRUCT, _LPN_SIZE = _LPN.unpacker, _LPN.unpacker.size
SLACK = 0.002           # s: timers due within this of the earliest run in the same wake-up
MAX_WAIT = 1.0          # s: the longest select (a safety net; every change of a due time wakes the hub)


class FrameSplitter:
    """Frames out of a byte stream on their raw header; ``feed(data)`` -> [(msgid, frame bytes)] of the
    wanted ids (others counted in ``skipped``)."""

    __slots__ = ("buf", "wanted", "skipped", "garbage")

    def __init__(self, wanted=WANTED):
        self.buf = bytearray()
        self.wanted = wanted
        self.skipped = 0
        self.garbage = 0

    def feed(self, data) -> list:
        buf = self.buf
        buf += data
        out = []
        i, n = 0, len(buf)
        wanted = self.wanted
        while i < n:
            c = buf[i]
            if c != MAGIC_V2 and c != MAGIC_V1:
                j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                j = min(j for j in (j1, j2, n) if j >= 0)
                self.garbage += j - i
                i = j
                continue
            if c == MAGIC_V2:
                if n - i < 10:
                    break
                flags = buf[i + 2]
                if flags & ~1:                  # unknown incompat flags: not a frame start (pymavlink: bad data)
                    i += 1
                    self.garbage += 1
                    continue
                flen = 12 + buf[i + 1] + (13 if flags & 1 else 0)
                if n - i < flen:
                    break
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            else:
                if n - i < 6:
                    break
                flen = 8 + buf[i + 1]
                if n - i < flen:
                    break
                msgid = buf[i + 5]
            if msgid in wanted:
                out.append((msgid, buf[i:i + flen]))
            else:
                self.skipped += 1
            i += flen
        if i:
            del buf[:i]
        return out


class MavlinkHub:
    """The process's MAVLink event loop (one daemon thread, started with the first link)."""

    def __init__(self):
        self._sel = selectors.DefaultSelector()
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._sel.register(self._rfd, selectors.EVENT_READ, None)
        self._lock = threading.Lock()
        self._ops: list = []                  # (attach | detach, vehicle, link) for the hub thread
        self._vehicles: set = set()           # every vehicle with keep-alive duties
        self._links: dict = {}                # fd -> (vehicle, link, FrameSplitter)
        self._next = 0.0                      # earliest due keep-alive duty (monotonic)
        self._woken = False
        self._thread: threading.Thread | None = None
        self.wakeups = 0
        self.frames = 0

    # ---------------------------------------------------------------- any thread
    def attach(self, vehicle, link) -> None:
        """Read ``link`` for ``vehicle`` (replaces the vehicle's previous link) and run its keep-alive."""
        with self._lock:
            self._ops.append(("attach", vehicle, link))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, daemon=True, name="mavlink-hub")
                self._thread.start()
        self.wake()

    def detach(self, vehicle, link=None) -> None:
        """Stop reading ``link`` (all of the vehicle's links when None); with link None also stop the
        vehicle's keep-alive."""
        with self._lock:
            self._ops.append(("detach", vehicle, link))
        self.wake()

    def due(self, t: float) -> None:
        """A vehicle's keep-alive is due at t: wake the hub if it would sleep past it."""
        if t < self._next:
            self._next = t
            self.wake()

    def wake(self) -> None:
        if not self._woken:
            self._woken = True
            try:
                os.write(self._wfd, b"\0")
            except (BlockingIOError, OSError):
                pass

    # ---------------------------------------------------------------- hub thread
    def _apply_ops(self) -> None:
        with self._lock:
            ops, self._ops = self._ops, []
        for op, v, link in ops:
            if op == "attach":
                self._drop(v, None, keep_vehicle=True)
                fd = link.fd
                try:
                    self._sel.register(fd, selectors.EVENT_READ, fd)
                except (ValueError, KeyError, OSError):
                    v._on_link_lost(link)
                    continue
                self._links[fd] = (v, link, FrameSplitter())
                self._vehicles.add(v)
                self._next = 0.0
            else:
                self._drop(v, link, keep_vehicle=link is not None)

    def _drop(self, v, link, keep_vehicle: bool) -> None:
        for fd, (vv, lk, _) in list(self._links.items()):
            if vv is v and (link is None or lk is link):
                del self._links[fd]
                try:
                    self._sel.unregister(fd)
                except (KeyError, ValueError, OSError):
                    pass
        if not keep_vehicle:
            self._vehicles.discard(v)

    def _run(self) -> None:
        while True:
            self._apply_ops()
            now = time.monotonic()
            if now >= self._next:
                nxt = now + MAX_WAIT
                for v in list(self._vehicles):
                    try:
                        t = v._keep(now)
                    except Exception:   # noqa: BLE001 - one vehicle's duty must not stop the others
                        t = now + 0.1
                    if t < nxt:
                        nxt = t
                self._next = nxt
            wait = max(0.0, self._next - time.monotonic() + SLACK)
            try:
                events = self._sel.select(min(wait, MAX_WAIT))
            except OSError:
                events = []
            self.wakeups += 1
            for key, _ in events:
                fd = key.data
                if fd is None:
                    self._woken = False
                    self._next = 0.0                # a due time moved earlier: look at every vehicle
                    try:
                        while os.read(self._rfd, 4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                    continue
                entry = self._links.get(fd)
                if entry is not None:
                    self._read(fd, *entry)

    def _read(self, fd, v, link, splitter: FrameSplitter) -> None:
        try:
            if link.first_byte:
                data = link.recv(65536)
                if data:
                    link.auto_mavlink_version(data)
            else:
                data = link.recv(65536)
        except Exception:   # noqa: BLE001 - reset, closed: the link is lost
            data = None
        if not data:
            # EOF (pymavlink's TCP link calls handle_eof, the vehicle's _on_link_lost), a reset, or an
            # empty read of a datagram socket; a stream that reports readable with nothing is gone
            if data is None or v._link_down or link is not v._link or not _is_datagram(link):
                self._drop(v, link, keep_vehicle=True)
                if data is None:
                    v._on_link_lost(link)
            return
        if link is not v._link:
            self._drop(v, link, keep_vehicle=True)
            return
        mav = link.mav
        plain = mav.signing.secret_key is None
        for msgid, frame in splitter.feed(data):
            if msgid == _LPN_ID and plain and frame[0] == MAGIC_V2 and frame[2] == 0:
                t = local_position(frame)
                if t is not None:               # None: bad CRC, skipped as pymavlink does
                    self.frames += 1
                    v._position(frame[5], *t)
                continue
            try:
                m = mav.decode(frame)
            except mavlink.MAVError:
                continue                        # bad CRC / signature: skipped whole, as pymavlink does
            self.frames += 1
            _post(link, m)
            v._dispatch(m)


def local_position(frame) -> tuple | None:
    """An unsigned MAVLink 2 LOCAL_POSITION_NED frame -> (time_boot_ms, x, y, z, vx, vy, vz), CRC checked
    (None if bad): the stream's bulk, unpacked without pymavlink's message object (~6x the cost);
    the field order is the wire order for this message."""
    plen = frame[1]
    body = bytes(frame[1:10 + plen])
    if crc16(body + _LPN_EXTRA) != frame[10 + plen] | frame[11 + plen] << 8:
        return None
    return _LPN_STRUCT.unpack(body[9:].ljust(_LPN_SIZE, b"\0")[:_LPN_SIZE])


def send_packed(link, msgid: int, crc_extra: int, payload: bytes) -> bool:
    """Send a message given its packed payload (wire order), as ``link.mav.send`` would: MAVLink 2,
    trailing zeros stripped, the link's sequence number, system and component; False (nothing sent)
    when pymavlink must do it (signing, MAVLink 1, a send callback)."""
    mav = link.mav
    if mav.signing.sign_outgoing or mav.send_callback is not None or float(mavlink.WIRE_PROTOCOL_VERSION) != 2.0:
        return False
    payload = payload.rstrip(b"\0") or payload[:1]
    buf = _H2.pack(MAGIC_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                   msgid & 0xFFFF, msgid >> 16) + payload
    buf += _CRC.pack(crc16(buf[1:] + bytes((crc_extra,))))      # x25crc's value, without its object
    link.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return True


def _post(link, m) -> None:
    """What pymavlink's ``post_message`` did that matters on the wire: lock the link onto the first
    vehicle HEARTBEAT's system, and sign with the link id of the vehicle's signed messages when ours is 0."""
    if link.sysid == 0 and m._type == "HEARTBEAT" and link.probably_vehicle_heartbeat(m):
        link.sysid = m.get_srcSystem()
    if m._signed:
        sg = link.mav.signing
        if (sg.link_id == 0 and m.get_link_id() != 0 and link.target_system == m.get_srcSystem()
                and link.target_component == m.get_srcComponent()):
            sg.link_id = m.get_link_id()


def _is_datagram(link) -> bool:
    import socket

    port = getattr(link, "port", None)
    return isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM


_HUB: MavlinkHub | None = None
_HUB_LOCK = threading.Lock()


def hub() -> MavlinkHub:
    """The process's hub (created on first use)."""
    global _HUB
    with _HUB_LOCK:
        if _HUB is None:
            _HUB = MavlinkHub()
        return _HUB
