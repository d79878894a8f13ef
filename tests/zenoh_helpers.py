"""Loopback Zenoh set-up shared by the tests: free ports, peer configs with multicast scouting off,
waiting for a liveliness token."""
import json
import time

import zenoh

from isac_ota.runtime.bus import free_port  # noqa: F401  (re-exported for the tests)


def zconf(listen=None, connect=None):
    conf = {"mode": "peer", "listen": {"endpoints": [listen or "tcp/127.0.0.1:0"]},
            "scouting": {"multicast": {"enabled": False}}}
    if connect:
        conf["connect"] = {"endpoints": [connect]}
    return zenoh.Config.from_json5(json.dumps(conf))


def wait_alive(session, key, timeout=10.0):
    """Return once a liveliness token matches ``key``; TimeoutError(key) after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(key)
