"""One Zenoh session helper for every command, loopback only by default (isac_ota/runtime/session.py)."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import pytest

from isac_ota.config import ConfigError, Scenario
from isac_ota.runtime.session import (add_session_arguments, bound_addresses, build_config, config_from_args,
                                      emulation_config, is_loopback)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _get(c, path):
    return json.loads(c.get_json(path))


def test_defaults_loopback_multicast_off():
    for c in (build_config(), emulation_config(Scenario().emulation, name="bs")):
        assert _get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
        assert _get(c, "scouting/multicast/enabled") is False
        assert _get(c, "mode") == "peer"
    assert _get(build_config("client", connect="tcp/127.0.0.1:7447"), "listen/endpoints") == []
    assert _get(build_config("router"), "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_record_and_replay_flags_default_to_loopback():
    for prog in ("record", "replay"):
        p = argparse.ArgumentParser()
        p.add_argument("--connect", action="append", default=[])
        p.add_argument("--listen", action="append", default=[])
        p.add_argument("--zenoh-config")
        add_session_arguments(p)
        c = config_from_args(p.parse_args([]), prog)
        assert _get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
        assert _get(c, "scouting/multicast/enabled") is False
        c = config_from_args(p.parse_args(["--multicast"]), prog)
        assert _get(c, "scouting/multicast/enabled") is True


def test_peer_mode_tls_fails_loudly(tmp_path):
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    with pytest.raises(ConfigError, match="peer mode"):
        build_config("peer", listen="tls/127.0.0.1:0", tls={"root_ca_certificate": str(ca)})
    with pytest.raises(ConfigError, match="without a CA"):
        build_config("client", connect="tls/127.0.0.1:7447")
    with pytest.raises(ConfigError, match="does not exist"):
        emulation_config(Scenario().with_overrides({"emulation.tls_ca": str(tmp_path / "nope.pem"),
                                                    "emulation.zenoh_mode": "client"}).emulation)


def _bound_after(cmd, wait_s=4.0):
    """Start ``cmd``, wait until it holds a TCP listener (or ``wait_s``), return its sockets."""
    p = subprocess.Popen([sys.executable, "-m", "deploy.cli", *cmd], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        t_end = time.time() + wait_s + 20.0
        socks = []
        while time.time() < t_end:
            time.sleep(0.3)
            assert p.poll() is None, p.stderr.read().decode()[-2000:]
            socks = bound_addresses(p.pid)
            if any(s[0].startswith("tcp") for s in socks):
                time.sleep(1.0)   # let every socket the session opens be open
                return bound_addresses(p.pid)
        return socks
    finally:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


@pytest.mark.parametrize("cmd", [
    ["record", "--run", "bindtest", "--out", "{tmp}/r.mcap", "--duration", "30"],
    ["bs", "--run", "bindtest", "--uavs", "2", "--downlink", "ideal"],
    ["channel-emulator", "--run", "bindtest", "--uavs", "2", "--downlink", "ideal"],
], ids=["record", "bs", "channel"])
def test_default_commands_bind_loopback_only(tmp_path, cmd):
    """What the process really holds (/proc/<pid>/fd + /proc/<pid>/net): every TCP listener and UDP
    socket on 127.0.0.1 or ::1, none on 0.0.0.0, [::] or a LAN address (multicast scouting binds UDP 7446)."""
    cmd = [c.replace("{tmp}", str(tmp_path)) for c in cmd]
    socks = _bound_after(cmd)
    assert any(s[0].startswith("tcp") for s in socks), socks
    wide = [s for s in socks if not is_loopback(s[1])]
    assert not wide, f"{cmd[0]} binds beyond loopback: {wide}"


def test_replay_binds_loopback_only(tmp_path):
    """replay publishes a (tiny) log: its session too stays on loopback."""
    log = tmp_path / "r.mcap"
    rec = ["record", "--run", "bindtest2", "--out", str(log), "--duration", "1"]
    subprocess.run([sys.executable, "-m", "deploy.cli", *rec], cwd=ROOT, check=True, capture_output=True, timeout=60)
    socks = _bound_after(["replay", str(log), "--run", "bindtest2", "--wait", "nobody", "--wait-timeout", "30"])
    assert any(s[0].startswith("tcp") for s in socks), socks
    assert not [s for s in socks if not is_loopback(s[1])], socks


def test_bound_addresses_sees_a_wide_listener():
    """The check itself can fail: a socket on 0.0.0.0 is reported as such."""
    import socket

    s = socket.socket()
    s.bind(("0.0.0.0", 0))
    s.listen()
    try:
        port = s.getsockname()[1]
        assert ("tcp", "0.0.0.0", port) in bound_addresses()
        assert not is_loopback("0.0.0.0")
    finally:
        s.close()
