"""The platform's own scheduling stalls, measured beside a real-time run.

A virtual machine can freeze all its vCPUs for tens of milliseconds (this project's 2-vCPU Firecracker
VM does so a few times a second even when idle); a 20 ms period cannot be kept across such a freeze
whatever the emulation does.  ``isac-ota run --clock realtime`` therefore starts this probe as one more
process: it sleeps ``--tick-ms`` at a time and writes every wake-up more than ``--late-ms`` late as a
line ``<wall time s> <lateness ms>`` (flushed at once, so the launcher can read it at any time).
``attribute_misses`` then splits the run's deadline misses into those a stall explains and the rest.

A late wake-up is also what the run's own load looks like: with more runnable threads than cores the
probe waits its turn too.  So the probe also samples, every ``--cpu-ms``, the CPU time (utime + stime
of /proc/<pid>/stat: every thread of the process, in clock ticks) of the run's processes (``--pids
name=pid,...``) into ``--cpu-out``; a miss is put on the platform only when the run's own CPU use over
the miss's window was below ``RUN_BUSY`` of the machine's capacity (cores x window).

    python -m isac_ota.runtime.platform_probe --out stalls.txt [--seconds 5] [--pids bs=123,air=124 --cpu-out cpu.txt]
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time

LATE_MS = 5.0
RUN_BUSY = 0.9   # the run's own CPU use at or above this share of the cores: a stall is its own load
CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class CpuSampler:
    """Writes ``<wall time s> <cpu s of process 1> ...`` lines (a gone process keeps its last value)
    after a ``# name1 name2 ...`` header.  Each process's stat file stays open and is re-read in place
    (pread), and the lines go out once a second: opening 7 files and flushing a line 100 times a
    second was most of the probe's CPU (0.45 s in 10 s, against 0.16 s for the sleep loop alone)."""

    FLUSH_S = 1.0

    def __init__(self, pids: dict, out):
        self.names, self.pids = list(pids), [int(v) for v in pids.values()]
        self.last = [0.0] * len(self.pids)
        self.out = out
        self.fds: list[int | None] = [self._open(p) for p in self.pids]
        self._flushed = time.monotonic()
        out.write("# " + " ".join(self.names) + "\n")
        out.flush()

    @staticmethod
    def _open(pid: int) -> int | None:
        try:
            return os.open(f"/proc/{pid}/stat", os.O_RDONLY)
        except OSError:
            return None

    def _read(self, i: int) -> float | None:
        fd = self.fds[i]
        if fd is None:
            return None
        try:
            fields = os.pread(fd, 4096, 0).rsplit(b")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / CLK_TCK   # fields 14, 15 of proc(5)
        except (OSError, IndexError, ValueError):   # the process is gone (ESRCH): keep its last value
            os.close(fd)
            self.fds[i] = None
            return None

    def sample(self) -> None:
        t = time.time()
        for i in range(len(self.pids)):
            v = self._read(i)
            if v is not None:
                self.last[i] = v
        self.out.write(f"{t:.6f} " + " ".join(f"{v:.2f}" for v in self.last) + "\n")
        if time.monotonic() - self._flushed >= self.FLUSH_S:
            self.out.flush()
            self._flushed = time.monotonic()

    def close(self) -> None:
        for fd in self.fds:
            if fd is not None:
                os.close(fd)
        self.fds = [None] * len(self.fds)
        self.out.flush()


def probe(seconds: float, tick_s: float = 0.001, late_ms: float = LATE_MS, out=None,
          cpu: CpuSampler | None = None, cpu_every_s: float = 0.01) -> list:
    """Sleep ``tick_s`` at a time for ``seconds`` (forever when <= 0, until SIGTERM); returns (and
    writes to ``out``) ``[(wall time s, lateness ms), ...]`` for wake-ups more than ``late_ms`` late.
    With ``cpu``, samples the run's processes' CPU time every ``cpu_every_s`` too."""
    stop = []
    if seconds <= 0:
        try:
            signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        except ValueError:   # not the main thread
            pass
    events = []
    t_end = time.perf_counter() + seconds if seconds > 0 else float("inf")
    next_cpu = 0.0
    while not stop and time.perf_counter() < t_end:
        t = time.perf_counter()
        if cpu is not None and t >= next_cpu:
            next_cpu = t + cpu_every_s
            cpu.sample()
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


def read_cpu(path: str):
    """(names, times (T,), cumulative cpu s (T, P)) from a ``CpuSampler`` file; torn lines ignored."""
    import numpy as np

    names, rows = [], []
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith("#"):
                    names = line[1:].split()
                    continue
                parts = line.split()
                if names and len(parts) == len(names) + 1:
                    try:
                        rows.append([float(x) for x in parts])
                    except ValueError:
                        pass
    except FileNotFoundError:
        pass
    a = np.array(rows, float).reshape(-1, len(names) + 1)
    return names, a[:, 0], a[:, 1:]


def cpu_between(cpu, lo: float, hi: float):
    """CPU seconds each process used in [lo, hi] (the cumulative samples interpolated at both ends)."""
    import numpy as np

    names, t, c = cpu
    if len(t) < 2:
        return np.zeros(len(names))
    return np.array([np.interp(hi, t, c[:, i]) - np.interp(lo, t, c[:, i]) for i in range(len(names))])


def run_busy_share(cpu, lo: float, hi: float, cpus: int | None = None) -> float:
    """The run's own CPU use over [lo, hi] as a share of the machine's capacity (cores x span)."""
    cpus = cpus or os.cpu_count() or 1
    return float(cpu_between(cpu, lo, hi).sum()) / (cpus * max(hi - lo, 1e-9))


def attribute_misses(miss_periods, t0: float, dt: float, events: list, before: int = 2, after: int = 1,
                     min_ms: float = LATE_MS, cpu=None, cpus: int | None = None,
                     busy: float = RUN_BUSY) -> tuple[list, list]:
    """Split missed periods k into (explained, unexplained): explained when a platform stall longer
    than ``min_ms`` overlaps [t0 + (k - before) dt, t0 + (k + after) dt] (a stall late in period
    k - 2 can still push period k's downlink past its deadline; one in k + 1 cannot matter) and,
    given the run's CPU samples ``cpu`` (``read_cpu``), the run itself used less than ``busy`` of
    the ``cpus`` cores over that window (else the "stall" is the run's own load: unexplained)."""
    spans = sorted((t, t + ms / 1e3) for t, ms in events if ms > min_ms)
    explained: list = []
    unexplained: list = []
    for k in miss_periods:
        lo, hi = t0 + (k - before) * dt, t0 + (k + after) * dt
        hit = any(a < hi and b > lo for a, b in spans)
        if hit and cpu is not None and run_busy_share(cpu, lo, hi, cpus) >= busy:
            hit = False
        (explained if hit else unexplained).append(k)
    return explained, unexplained


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="file for the stall lines (default: stdout)")
    p.add_argument("--seconds", type=float, default=0.0, help="probe length (0: until SIGTERM)")
    p.add_argument("--tick-ms", type=float, default=1.0)
    p.add_argument("--late-ms", type=float, default=LATE_MS)
    p.add_argument("--pids", default="", metavar="NAME=PID,...", help="processes whose CPU time to sample")
    p.add_argument("--cpu-out", help="file for the CPU samples (with --pids)")
    p.add_argument("--cpu-ms", type=float, default=10.0, help="CPU sampling interval")
    a = p.parse_args(argv)
    if a.tick_ms <= 0 or a.late_ms <= 0 or a.cpu_ms <= 0:
        p.error("--tick-ms, --late-ms and --cpu-ms must be > 0")
    try:
        pids = {k: int(v) for k, v in (x.split("=", 1) for x in a.pids.split(",") if x)}
    except ValueError:
        p.error(f"--pids {a.pids!r}: want NAME=PID,...")
    if pids and not a.cpu_out:
        p.error("--pids needs --cpu-out")
    if pids:
        pids["probe"] = os.getpid()   # the probe is part of the run's load too
    fh = open(a.out, "w") if a.out else sys.stdout
    cfh = open(a.cpu_out, "w") if pids else None
    sampler = CpuSampler(pids, cfh) if pids else None
    try:
        probe(a.seconds, a.tick_ms / 1e3, a.late_ms, fh, sampler, a.cpu_ms / 1e3)
    finally:
        if a.out:
            fh.close()
        if sampler is not None:
            sampler.close()
        if cfh is not None:
            cfh.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
