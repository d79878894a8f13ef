"""Polling a condition in tests that talk to live processes (MAVLink vehicles, servers)."""
import time


def wait_for(pred, timeout, period=0.05):
    """True as soon as ``pred()`` is; after ``timeout`` s, ``pred()``'s last answer."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(period)
    return pred()
