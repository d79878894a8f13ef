"""The agent's MAVLink hub (uav_agent/vehicles/mavhub.py): raw-header framing, the fast paths give
pymavlink's bytes and values, one thread for any number of vehicles."""
import threading

import numpy as np
import pytest

from isac_ota.protocol.mavlink import mavlink
from uav_agent.vehicles import mavhub
from uav_agent.vehicles.mavlink import SP_CRC_EXTRA, SP_STRUCT

pytestmark = pytest.mark.timeout(60)


class Sink:
    def __init__(self):
        self.out = []

    def write(self, b):
        self.out.append(bytes(b))


class Link:
    def __init__(self, src=255, comp=190):
        self.sink = Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=src, srcComponent=comp)

    def write(self, b):
        self.sink.write(b)


def _send(enc, m):
    b = bytes(m.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    return b


def test_send_packed_is_pymavlink_bytes():
    ref, fast = Link(), Link()
    rng = np.random.default_rng(1)
    cases = [(3135, (0, 0, 0), (0, 0, 0), tuple(rng.normal(size=3))),
             (3527, (0, 0, 0), (0, 0, 0), (0, 0, 0)),                      # hold: trailing zeros stripped
             (3576, tuple(rng.normal(size=3)), (0, 0, 0), (0, 0, 0)),
             (3079, (0, 0, 0), tuple(rng.normal(size=3)), tuple(rng.normal(size=3)))]
    for i in range(300):                                                    # sequence numbers wrap
        mask, pos, vel, acc = cases[i % len(cases)]
        ms = 1000 * i + 7
        ref.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            ms, 7, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *map(float, pos), *map(float, vel),
            *map(float, acc), 0.0, 0.0))
        assert mavhub.send_packed(fast, 84, SP_CRC_EXTRA, SP_STRUCT.pack(
            ms, *map(float, pos), *map(float, vel), *map(float, acc), 0.0, 0.0, mask, 7, 1,
            mavlink.MAV_FRAME_LOCAL_NED))
    assert fast.sink.out == ref.sink.out
    assert (fast.mav.seq, fast.mav.total_packets_sent, fast.mav.total_bytes_sent) == \
        (ref.mav.seq, ref.mav.total_packets_sent, ref.mav.total_bytes_sent)


def test_send_packed_leaves_signing_to_pymavlink():
    lk = Link()
    lk.mav.signing.secret_key, lk.mav.signing.sign_outgoing = bytes(32), True
    assert not mavhub.send_packed(lk, 84, SP_CRC_EXTRA, bytes(SP_STRUCT.size))
    assert lk.sink.out == []


def test_local_position_fast_path_equals_decode():
    enc = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    dec = mavlink.MAVLink(None)
    rng = np.random.default_rng(2)
    for vals in [(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)] + \
            [(int(rng.integers(0, 2**32)), *rng.normal(size=6)) for _ in range(50)]:
        f = bytearray(_send(enc, mavlink.MAVLink_local_position_ned_message(*vals)))
        m = dec.decode(bytearray(f))
        assert mavhub.local_position(f) == (m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz)
        bad = bytearray(f)
        bad[12] ^= 0x40
        assert mavhub.local_position(bad) is None


def test_splitter_keeps_wanted_frames_across_reads_and_skips_the_rest():
    enc = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0)        # id 30: not used
    lpn = mavlink.MAVLink_local_position_ned_message(9, 1, 2, 3, 4, 5, 6)
    ack = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190)
    v1 = bytes(mavlink.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(enc, force_mavlink1=True))
    stream = b"\x00garbage" + _send(enc, hb) + _send(enc, att) + _send(enc, lpn) + v1 + _send(enc, ack)
    sp = mavhub.FrameSplitter()
    got = []
    for i in range(0, len(stream), 7):                                      # arbitrary read boundaries
        got += sp.feed(stream[i:i + 7])
    assert [mid for mid, _ in got] == [0, 32, 0, 77]
    assert sp.skipped == 1 and sp.garbage == 8 and not sp.buf
    dec = mavlink.MAVLink(None)
    assert [dec.decode(f).get_type() for _, f in got] == ["HEARTBEAT", "LOCAL_POSITION_NED", "HEARTBEAT",
                                                           "COMMAND_ACK"]


def test_one_thread_for_many_vehicles(cleanup):
    """Ten vehicles brought up in one process: one MAVLink thread in all (was two per vehicle)."""
    from mavlink_helpers import mavlink_client
    from isac_ota.vehicle_sim.model import ModelParams
    from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer

    before = {t.name for t in threading.enumerate()}
    srvs = [VehicleServer("tcpin:127.0.0.1:0", sysid=i + 1, options=ServerOptions(
        ekf_ready_delay=0.2, model=ModelParams(vel_max_up=4.0))).start() for i in range(10)]
    cleanup += srvs
    vs = [mavlink_client(s, sysid=i + 1, settle_time=0.2) for i, s in enumerate(srvs)]
    cleanup += vs
    th = [threading.Thread(target=v.start, args=(30,)) for v in vs]
    for t in th:
        t.start()
    for t in th:
        t.join(40)
    assert all(v.healthy() for v in vs)
    names = [t.name for t in threading.enumerate() if t.name not in before]
    assert not any(n.startswith("mav-") for n in names)
    assert sum(n == "mavlink-hub" for n in [t.name for t in threading.enumerate()]) == 1
    for v in vs:
        v.command_accel([0.2, 0.0, 0.0])
    assert all(np.isfinite(v.state()).all() for v in vs)
