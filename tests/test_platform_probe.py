"""The platform stall probe and the attribution of deadline misses to platform stalls."""
import subprocess
import sys
import time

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
    time.sleep(0.5)
    p.terminate()
    assert p.wait(5) == 0
    assert out.exists()
    assert all(ms > 5.0 for _, ms in read_events(str(out)))
