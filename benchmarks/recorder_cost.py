"""The recorder's cost per frame (isac_ota/recorder/recorder.py), without the network.

    python benchmarks/recorder_cost.py [--uavs 50] [--antennas 60] [--periods 20] [--repeat 3]

Captures every frame (key, bytes) of a few lockstep periods of the whole loop in memory
(``deploy.inmemory.run_cores``: the frames a real run publishes, at the run's sizes), then feeds
them, period after period, to ``Recorder._record`` (what its writer thread does per frame: key parse,
decode, MCAP add_message, the Foxglove channels) and times it with ``time.process_time`` (CPU, not
wall: the machine is shared), for each chunk size and compression, with and without the Foxglove
channels.  Prints CPU ms per period and per frame, bytes per period on disk, and the flush (chunk
write) share.  The recorder's defaults are chosen from this table
(benchmarks/realtime_swarm_results.txt).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


class _Session:
    """The part of a Zenoh session ``Recorder.start`` uses (nothing is received through it here)."""

    class _Ent:
        def undeclare(self):
            pass

    def declare_subscriber(self, *a, **k):
        return self._Ent()

    def liveliness(self):
        return self

    def declare_token(self, *a, **k):
        return self._Ent()


def capture(sc) -> list:
    """[(period, key, bytes)] of every frame of a lockstep in-memory run of ``sc``."""
    import deploy.inmemory as im
    from isac_ota.protocol.rejects import RejectCounter

    frames = []

    class Tap(RejectCounter):
        def decode(self, kind_or_key, data, **kw):
            f = super().decode(kind_or_key, data, **kw)
            if f is not None:
                frames.append((f.period, kw.get("key", kind_or_key), bytes(data)))
            return f

    orig = im.RejectCounter
    im.RejectCounter = Tap
    try:
        im.run_cores(sc, run="bench")
    finally:
        im.RejectCounter = orig
    return frames


def measure(sc, frames, chunk_size: int, compression: str, foxglove: bool, periods: int) -> dict:
    from isac_ota.recorder.recorder import Recorder

    tmp = tempfile.mkdtemp(prefix="isac-rec-")
    path = os.path.join(tmp, "r.mcap")
    rec = Recorder(_Session(), "bench", path, sc.to_dict(), chunk_size=chunk_size, compression=compression,
                   foxglove=foxglove)
    rec.start()
    rec._q.put(None)          # the writer thread is not used here: this loop is it
    rec._thread.join()
    rec._thread = None
    c0 = time.process_time()
    for _, key, data in frames:
        rec._record(key, data, time.time_ns())
    c1 = time.process_time()
    rec.close()   # the last chunk, the summary and the footer: once per run
    c2 = time.process_time()
    size = os.path.getsize(path)
    os.remove(path)
    os.rmdir(tmp)
    return {"chunk_kib": chunk_size // 1024, "compression": compression, "foxglove": foxglove,
            "cpu_ms_per_period": 1e3 * (c1 - c0) / periods, "us_per_frame": 1e6 * (c1 - c0) / len(frames),
            "close_ms": 1e3 * (c2 - c1), "kib_per_period": size / 1024 / periods, "messages": rec.messages,
            "rejects": rec.rejects.total}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--antennas", type=int, default=60)
    p.add_argument("--periods", type=int, default=20)
    p.add_argument("--repeat", type=int, default=3, help="best of")
    p.add_argument("--replay", type=int, default=10, help="feed the captured periods this many times")
    p.add_argument("--foxglove", default="False,True", help="comma list: without / with the Foxglove channels")
    p.add_argument("--chunks", default="64,256,1024,4096", help="chunk sizes, KiB")
    p.add_argument("--compressions", default="zstd,lz4,none")
    p.add_argument("--frames-cache", metavar="FILE.pkl", help="keep the captured frames here (and reuse them)")
    a = p.parse_args(argv)
    from isac_ota.config import Scenario

    sc = Scenario().with_overrides({"swarm.uavs": a.uavs, "swarm.periods": a.periods, "bs.antennas_rx": a.antennas,
                                    "bs.antennas_tx": a.antennas, "downlink.solver": "fast"})
    t = time.time()
    cache = a.frames_cache
    if cache and os.path.exists(cache):
        import pickle
        with open(cache, "rb") as fh:
            frames = pickle.load(fh)
    else:
        frames = capture(sc)
        if cache:
            import pickle
            with open(cache, "wb") as fh:
                pickle.dump(frames, fh)
    frames = frames * a.replay   # the same periods again: a longer stream, steadier figures
    kinds: dict = {}
    for _, key, data in frames:
        kinds[key.split("/")[2]] = kinds.get(key.split("/")[2], 0) + len(data)
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  load {os.getloadavg()[0]:.1f}  "
          f"N={a.uavs} antennas={a.antennas} K={a.periods} x {a.replay}: {len(frames)} frames "
          f"({len(frames) / a.periods / a.replay:.0f}/period, {sum(kinds.values()) / 1024 / a.periods / a.replay:.0f} KiB/period; "
          f"captured in {time.time() - t:.1f} s)")
    print(f"{'chunk KiB':>9} {'compr':>5} {'fox':>4} {'CPU ms/period':>13} {'us/frame':>9} {'close ms':>8} {'KiB/period':>10}")
    for fox in (x.strip() == "True" for x in a.foxglove.split(",")):
        for comp in a.compressions.split(","):
            for ck in (int(x) for x in a.chunks.split(",")):
                best = min((measure(sc, frames, ck * 1024, comp, fox, a.periods * a.replay) for _ in range(a.repeat)),
                           key=lambda r: r["cpu_ms_per_period"])
                assert best["rejects"] == 0 and best["messages"] == len(frames)
                print(f"{ck:>9} {comp:>5} {str(fox):>4} {best['cpu_ms_per_period']:>13.2f} "
                      f"{best['us_per_frame']:>9.1f} {best['close_ms']:>8.1f} {best['kib_per_period']:>10.1f}",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
