"""Loopback Zenoh set-up shared by the tests: free ports, peer configs with multicast scouting off."""
import json

import zenoh

from isac_ota.runtime.bus import free_port  # noqa: F401  (re-exported for the tests)


def zconf(listen=None, connect=None):
    conf = {"mode": "peer", "listen": {"endpoints": [listen or "tcp/127.0.0.1:0"]},
            "scouting": {"multicast": {"enabled": False}}}
    if connect:
        conf["connect"] = {"endpoints": [connect]}
    return zenoh.Config.from_json5(json.dumps(conf))
