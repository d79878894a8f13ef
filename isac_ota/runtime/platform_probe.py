"""The platform's own scheduling stalls, measured beside a real-time run.

A virtual machine can freeze all its vCPUs for tens of milliseconds (this project's 2-vCPU Firecracker
VM does so a few times a second even when idle); a 20 ms period cannot be kept across such a freeze
whatever the emulation does.  ``isac-ota run --clock realtime`` therefore starts this probe as one more
process: it sleeps ``--tick-ms`` at a time and writes every wake-up more than ``--late-ms`` late as a
line ``<wall time s> <lateness ms>`` (flushed at once, so the launcher can read it at any time).
``attribute_misses`` then splits the run's deadline misses into those a stall explains and the rest.

    python -m isac_ota.runtime.platform_probe --out stalls.txt [--seconds 5]
"""
from __future__ import annotations

import argparse
import signal
import sys
import time

LATE_MS = 5.0


def probe(seconds: float, tick_s: float = 0.001, late_ms: float = LATE_MS, out=None) -> list:
    """Sleep ``tick_s`` at a time for ``seconds`` (forever when <= 0, until SIGTERM); returns (and
    writes to ``out``) ``[(wall time s, lateness ms), ...]`` for wake-ups more than ``late_ms`` late."""
    stop = []
    if seconds <= 0:
        try:
            signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        except ValueError:   # not the main thread
            pass
    events = []
    t_end = time.perf_counter() + seconds if seconds > 0 else float("inf")
    while not stop and time.perf_counter() < t_end:
        t = time.perf_counter()
        time.sleep(tick_s)
        late = 1e3 * (time.perf_counter() - t - tick_s)
        if late > late_ms:
            ev = (time.time() - late / 1e3, late)   # when the stall began
            events.append(ev)
            if out is not None:
                out.write(f"{ev[0]:.6f} {ev[1]:.3f}\n")
                out.flush()
    return events


def stats(events: list, seconds: float | None = None) -> dict:
    """Counts of an event list as the benchmark and the run summary print them."""
    late = [ms for _, ms in events]
    out = {"stalls_gt5ms": sum(ms > 5 for ms in late), "stalls_gt20ms": sum(ms > 20 for ms in late),
           "worst_ms": round(max(late), 1) if late else 0.0}
    if seconds:
        out["seconds"] = round(seconds, 2)
        out["stalls_gt5ms_per_s"] = round(out["stalls_gt5ms"] / seconds, 2)
    return out


def read_events(path: str) -> list:
    """The (wall time, lateness ms) lines a probe wrote; a torn last line is ignored."""
    events = []
    try:
        with open(path) as fh:
            for line in fh:
                parts = line.split()
                if len(parts) == 2:
                    try:
                        events.append((float(parts[0]), float(parts[1])))
                    except ValueError:
                        pass
    except FileNotFoundError:
        pass
    return events


def attribute_misses(miss_periods, t0: float, dt: float, events: list, before: int = 2, after: int = 1,
                     min_ms: float = LATE_MS) -> tuple[list, list]:
    """Split missed periods k into (explained, unexplained): explained when a platform stall longer
    than ``min_ms`` overlaps [t0 + (k - before) dt, t0 + (k + after) dt] (a stall late in period
    k - 2 can still push period k's downlink past its deadline; one in k + 1 cannot matter)."""
    spans = sorted((t, t + ms / 1e3) for t, ms in events if ms > min_ms)
    explained, unexplained = [], []
    for k in miss_periods:
        lo, hi = t0 + (k - before) * dt, t0 + (k + after) * dt
        hit = any(a < hi and b > lo for a, b in spans)
        (explained if hit else unexplained).append(k)
    return explained, unexplained


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="file for the stall lines (default: stdout)")
    p.add_argument("--seconds", type=float, default=0.0, help="probe length (0: until SIGTERM)")
    p.add_argument("--tick-ms", type=float, default=1.0)
    p.add_argument("--late-ms", type=float, default=LATE_MS)
    a = p.parse_args(argv)
    if a.tick_ms <= 0 or a.late_ms <= 0:
        p.error("--tick-ms and --late-ms must be > 0")
    fh = open(a.out, "w") if a.out else sys.stdout
    try:
        probe(a.seconds, a.tick_ms / 1e3, a.late_ms, fh)
    finally:
        if a.out:
            fh.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
