"""A foreign session (run inside a namespace by tests/test_multihost_netns.py): it claims UAVs lo-hi.

Connects to the router as a Zenoh client, follows the run's POSE_BATCH frames and, for every period k it
sees, publishes a POSE_BATCH and an UPLINK_BATCH of periods k+1 and k+2 for UAVs lo..hi under its own
process name (not in the run's roster): ahead of the real agents' frames, so without a per-sender
roster check at the channel emulator its samples are the ones superposed (first arrival).  Writes the number of frames
sent to ``--count-out`` at exit (SIGTERM)."""
import argparse
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from isac_ota.protocol import keys
from isac_ota.protocol.frames import PoseBatch, UplinkBatch, decode, encode


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--uavs", default="0-4")
    p.add_argument("--name", default="intruder")
    p.add_argument("--count-out", required=True)
    a = p.parse_args()
    lo, hi = (int(x) for x in a.uavs.split("-"))
    uavs = np.arange(lo, hi + 1, dtype=np.int64)
    m = len(uavs)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", f'["{a.connect}"]')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    s = None
    while s is None:
        try:
            s = zenoh.open(cfg)
        except Exception:   # noqa: BLE001 - the router not up yet
            time.sleep(0.2)
    sent = [0]
    done_k: set = set()
    lock = threading.Lock()
    stop = threading.Event()

    def on_pose(sample):
        try:
            f = decode(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:   # noqa: BLE001
            return
        if f is None or f.sender == a.name:
            return
        for k in (f.period + 1, f.period + 2):
            with lock:
                if k in done_k:
                    continue
                done_k.add(k)
            bad = np.full((m, 6), 5.0)
            s.put(keys.pose_batch(a.run, a.name), encode(PoseBatch(a.run, k, 0, a.name, time.time_ns(), uavs, bad, bad)))
            s.put(keys.ul_txb(a.run, a.name), encode(UplinkBatch(a.run, k, 0, a.name, time.time_ns(), uavs,
                                                                 np.full((m, 6), 50 + 50j, np.complex64))))
            sent[0] += 2

    sub = s.declare_subscriber(keys.pose_batch_all(a.run), on_pose)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.is_set():
        stop.wait(0.2)
        with open(a.count_out, "w") as fh:
            fh.write(str(sent[0]))
    sub.undeclare()
    s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
