"""The platform stall probe and the attribution of deadline misses to platform stalls."""
import subprocess
import sys
import time

import numpy as np
import pytest

from isac_ota.runtime.platform_probe import attribute_misses, probe, read_events, stats


def test_attribute_misses_windows():
    t0, dt = 100.0, 0.02
    # one 30 ms stall starting in period 10, one 3 ms blip (below the threshold) in period 40
    events = [(t0 + 10 * dt + 0.005, 30.0), (t0 + 40 * dt, 3.0)]
    explained, unexplained = attribute_misses([9, 10, 11, 12, 13, 40, 70], t0, dt, events)
    # the stall spans periods 10.25..11.75; the window of k is [k - 2, k + 1) periods, so it explains
    # k = 10 .. 13, not k = 9 (whose period ended before the stall began)
    assert explained == [10, 11, 12, 13]
    assert unexplained == [9, 40, 70]
    assert attribute_misses([5], t0, dt, []) == ([], [5])


def test_stats_and_read_events(tmp_path):
    ev = [(1.0, 6.0), (2.0, 25.0), (3.0, 4.0)]
    s = stats(ev, seconds=2.0)
    assert s == {"stalls_gt5ms": 2, "stalls_gt20ms": 1, "worst_ms": 25.0, "seconds": 2.0, "stalls_gt5ms_per_s": 1.0}
    p = tmp_path / "stalls.txt"
    p.write_text("1.5 7.25\n2.5 30.000\ngarbage line here\n3.5")   # a torn last line is ignored
    assert read_events(str(p)) == [(1.5, 7.25), (2.5, 30.0)]
    assert read_events(str(tmp_path / "missing.txt")) == []


def test_probe_sees_a_busy_stall():
    """A stall the probe itself suffers (here: its thread held up by a busy GIL holder) is recorded."""
    import threading

    def hog():
        t = time.perf_counter()
        while time.perf_counter() - t < 0.05:   # pure-Python loop: holds the GIL for switch intervals
            pass

    sys.setswitchinterval(0.03)
    try:
        th = threading.Thread(target=lambda: (time.sleep(0.05), hog()))
        th.start()
        ev = probe(0.2, tick_s=0.001, late_ms=5.0)
        th.join()
    finally:
        sys.setswitchinterval(0.005)
    assert ev and max(ms for _, ms in ev) > 10.0


def test_probe_process_writes_and_stops(tmp_path):
    out = tmp_path / "s.txt"
    p = subprocess.Popen([sys.executable, "-m", "isac_ota.runtime.platform_probe", "--out", str(out)])
    t_end = time.time() + 20.0   # a loaded machine takes seconds to start Python: wait for the probe
    while not out.exists() and time.time() < t_end:
        time.sleep(0.05)
    time.sleep(0.3)
    p.terminate()
    assert p.wait(5) == 0
    assert out.exists()
    assert all(ms > 5.0 for _, ms in read_events(str(out)))


def test_cpu_samples_and_own_load_is_not_a_platform_stall(tmp_path):
    """The CPU sampler sees a busy process use ~1 core; a miss during a stall is put on the platform
    only while the run's own CPU use was below RUN_BUSY of the cores."""
    from isac_ota.runtime.platform_probe import RUN_BUSY, cpu_between, read_cpu, run_busy_share

    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    out, cpu_out = tmp_path / "s.txt", tmp_path / "cpu.txt"
    try:
        p = subprocess.Popen([sys.executable, "-m", "isac_ota.runtime.platform_probe", "--out", str(out),
                              "--pids", f"busy={busy.pid}", "--cpu-out", str(cpu_out), "--seconds", "1.5"])
        assert p.wait(20) == 0
    finally:
        busy.kill()
        busy.wait()
    cpu = read_cpu(str(cpu_out))
    assert cpu[0] == ["busy", "probe"] and len(cpu[1]) > 20
    lo, hi = cpu[1][0] + 0.2, cpu[1][-1]
    used = cpu_between(cpu, lo, hi)
    # at most one core (a loaded machine gives it less; the counters are in 10 ms clock ticks)
    assert 0.0 < used[0] <= 1.05 * (hi - lo) + 0.02
    assert np.all(np.diff(cpu[2], axis=0) >= 0)                  # cumulative

    # synthetic: 2 processes; in [0, 1] s the run uses 0.2 of 2 cores, in [1, 2] s all of them
    names, t = ["a", "b"], np.linspace(0.0, 2.0, 201)
    ca = np.where(t <= 1.0, 0.2 * t, 0.2 + (t - 1.0))
    cb = np.where(t <= 1.0, 0.2 * t, 0.2 + (t - 1.0))
    syn = (names, t, np.column_stack([ca, cb]))
    assert run_busy_share(syn, 0.0, 1.0, cpus=2) == pytest.approx(0.2)
    assert run_busy_share(syn, 1.0, 2.0, cpus=2) == pytest.approx(1.0)
    dt, t0 = 0.1, 0.0
    events = [(0.45, 30.0), (1.45, 30.0)]    # one stall in each half
    explained, unexplained = attribute_misses([5, 15], t0, dt, events, cpu=syn, cpus=2)
    assert explained == [5] and unexplained == [15]          # the second is the run's own load
    assert attribute_misses([5, 15], t0, dt, events)[0] == [5, 15]   # stalls alone would excuse both
    assert RUN_BUSY < 1.0


def test_cpu_sampler_rereads_in_place_and_keeps_a_gone_process_last_value(tmp_path):
    """The sampler keeps each /proc/<pid>/stat open and re-reads it (pread): a busy child's CPU time
    grows between samples; once the child is gone its column keeps the last value and its file is
    closed; the lines are all in the file after close()."""
    import subprocess
    import sys

    from isac_ota.runtime.platform_probe import CpuSampler, read_cpu

    child = subprocess.Popen([sys.executable, "-c", "import time\nt=time.time()\nwhile time.time()-t<0.6: pass"])
    path = tmp_path / "cpu.txt"
    with open(path, "w") as fh:
        s = CpuSampler({"busy": child.pid}, fh)
        for _ in range(8):
            s.sample()
            time.sleep(0.1)
        child.wait()
        for _ in range(3):
            s.sample()
        assert s.fds == [None]          # the gone process's file is closed
        s.close()
    names, t, cpu = read_cpu(str(path))
    assert names == ["busy"] and len(t) == 11
    assert cpu[-1, 0] >= 0.2 and np.all(np.diff(cpu[:, 0]) >= 0)
    assert cpu[-1, 0] == cpu[-2, 0] == cpu[-3, 0]
