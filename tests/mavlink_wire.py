"""What the agent puts on the wire to a vehicle, normalised for comparison across code versions.

``capture(mode, signing)`` runs a short lockstep flight (built-in vehicle over UDP, through the sniffer):
start, 12 acceleration commands each followed by a step, a hold, 3 steps.  Every agent->vehicle frame
is kept as hex with only what a clock decides masked: the sequence byte, the CRC, the signature's
link id, timestamp and hash, and time_boot_ms of SET_POSITION_TARGET_LOCAL_NED; the confirmation byte of
COMMAND_LONG is masked too (a retry under load), and MAV_CMD_USER_1's param2 (the step number,
which counts the bring-up's steps).  HEARTBEATs (1 Hz on the wall clock) are reported
apart as the set of their normalised frames.  Bring-up: consecutive repeats collapsed and the lockstep
steps (MAV_CMD_USER_1) dropped (how many depends on the wall clock); the control phase: every frame in
order (velaccel: the velocity fields masked, as the velocity reference starts at the measured velocity,
which depends on how many steps the bring-up took)."""
from __future__ import annotations

import numpy as np

HB, CMD_LONG, SP_LOCAL = 0, 76, 84
USER_1 = 31010
KEY = bytes(range(32))


def normalise(buf: bytes, mask_vel: bool = False) -> str:
    b = bytearray(buf)
    if b[0] == 0xFD:
        plen, flags, hl = b[1], b[2], 10
        msgid = b[7] | b[8] << 8 | b[9] << 16
        b[4] = 0
        end = hl + plen
        b[end:end + 2] = b"\0\0"
        if flags & 1:                                 # signature: link id (pymavlink numbers the links
            b[end + 2:end + 15] = bytes(13)          # of a process in set-up order), timestamp, hash
        if msgid == SP_LOCAL:
            b[hl:hl + min(4, plen)] = bytes(min(4, plen))
            if mask_vel and plen >= 28:              # velaccel: v_ref starts at the measured velocity
                b[hl + 16:hl + 28] = bytes(12)
        if msgid == CMD_LONG and plen >= 33:
            b[hl + 32] = 0
        if msgid == CMD_LONG and plen >= 30:
            if b[hl + 28] | b[hl + 29] << 8 == USER_1:
                b[hl + 4:hl + 8] = bytes(4)          # the step's sequence number (bring-up steps)
    return b.hex()


def _command(buf: bytes) -> int | None:
    b = bytes(buf)
    if b[0] != 0xFD or (b[7] | b[8] << 8 | b[9] << 16) != CMD_LONG:
        return None
    p = b[10:10 + b[1]] + bytes(33)
    return p[28] | p[29] << 8


def capture(mode: str = "accel", signing: bool = False) -> dict:
    from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle
    from isac_ota.vehicle_sim.model import ModelParams
    from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer
    from isac_ota.vehicle_sim.sniff import UdpSniffer

    key = KEY if signing else None
    srv = VehicleServer("udpin:127.0.0.1:0", sysid=7, lockstep=True, home=(0, 0, 0),
                        options=ServerOptions(ekf_ready_delay=0.2, signing_key=key,
                                              model=ModelParams(vel_max_up=4.0))).start()
    sniff = UdpSniffer(srv.address).start()
    v = MavlinkVehicle(sniff.url, offset=(0, 0, 0), sysid=7,
                       options=MavlinkOptions(lockstep=True, takeoff_alt=2.0, setpoint_mode=mode,
                                              control_period=0.1, signing_key=key,
                                              progress=lambda s: None))
    try:
        v.start(timeout=30)
        n0 = len(sniff.from_agent)
        for i in range(12):
            v.command_accel(np.array([0.5 * np.sin(i), 0.25 * np.cos(i), -0.1 * i]))
            v.step(0.1)
        v.hold()
        for _ in range(3):
            v.step(0.1)
        frames = [bytes(m.get_msgbuf()) for m in sniff.from_agent]
    finally:
        v.close()
        sniff.close()
        srv.close()
    hb = sorted({normalise(f) for f in frames if f[0] == 0xFD and (f[7] | f[8] << 8 | f[9] << 16) == HB})
    up: list[str] = []
    for f in frames[:n0]:
        if (f[7] | f[8] << 8 | f[9] << 16) == HB or _command(f) == USER_1:
            continue
        h = normalise(f)
        if not up or up[-1] != h:
            up.append(h)
    ctl = [normalise(f, mask_vel=mode == "velaccel") for f in frames[n0:] if (f[7] | f[8] << 8 | f[9] << 16) != HB]
    return {"heartbeats": hb, "bring_up": up, "control": ctl}


if __name__ == "__main__":     # python tests/mavlink_wire.py > golden.json (on the reference code)
    import json

    print(json.dumps({f"{m}-{'signed' if s else 'plain'}": capture(m, s)
                      for m in ("accel", "velaccel") for s in (False, True)}, indent=0))
