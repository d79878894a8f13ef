"""Mutual TLS and the router's access control (deploy/security.py, deploy/router.py), on loopback.

A test CA from `isac-ota certs`; a deployment in client mode through a TLS router; an intruder who
even holds a valid certificate of the run (agent-0-1's) publishes CONTROL STOP / CONFIG and another
agent's uplink during the run: the router drops every one of them (0 frames reach a role, none in the
log), the run is the simulator's bit for bit.  The same intruder on the unsecured deployment stops it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from multihost_helpers import ROOT, local_spawn, run_deployment, write_topology
from isac_ota.config import ConfigError, Scenario
from isac_ota.runtime.bus import free_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl command makes the test CA")

N, K = 4, 40
SC = {"swarm.uavs": N, "swarm.periods": K, "downlink.mode": "ideal", "vehicle.backend": "integrator", "seed": 3}
HOSTS = [("h1", "127.0.0.1", ["router", "air", "bs", "recorder"]), ("h2", "127.0.0.1", ["agent:0-1"]),
         ("h3", "127.0.0.1", ["agent:2-3"])]
NAMES = ["agent-0-1", "agent-2-3", "air", "bs", "launcher", "recorder", "router"]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "certs", "--out", str(out), "--names", ",".join(NAMES)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return out


def test_certs_have_one_cn_per_process(certs):
    for n in NAMES:
        p = subprocess.run(["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / f"{n}.pem")],
                           capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        subj = subprocess.run(["openssl", "x509", "-in", str(certs / f"{n}.pem"), "-noout", "-subject"],
                              capture_output=True, text=True).stdout
        assert subj.strip().endswith(f"CN = {n}"), subj
        assert oct(os.stat(certs / f"{n}.key").st_mode & 0o777) == "0o600"


def _tls(certs, name):
    from isac_ota.runtime.session import tls_settings

    return tls_settings(str(certs / "ca.pem"), str(certs / "{name}.pem"), str(certs / "{name}.key"), name=name)


def _client(certs, name, ep):
    import zenoh

    from isac_ota.runtime.session import build_config

    return zenoh.open(build_config("client", connect=ep, tls=_tls(certs, name) if name else None,
                                   extra={"connect/timeout_ms": 3000}))


def test_router_acl_lets_each_process_put_only_its_own_keys(certs):
    """An agent's session may put its UAVs' uplink; the BS's downlink, CONTROL and another agent's UAV
    are dropped at the router.  Plain TCP and a TLS session without a certificate get no link."""
    import zenoh

    from deploy.router import open_python_router, router_config
    from deploy.security import access_control

    ep = f"tls/127.0.0.1:{free_port()}"
    acl = access_control(["agent-0-1", "agent-2-3", "bs", "air", "launcher"], run="r")
    router = open_python_router(router_config([ep], _tls(certs, "router"), acl))
    try:
        bs = _client(certs, "bs", ep)
        got = []
        sub = bs.declare_subscriber("isac/r/**", lambda s: got.append(str(s.key_expr)))
        agent = _client(certs, "agent-0-1", ep)
        time.sleep(0.5)
        for k in ("isac/r/ul/tx/0", "isac/r/pose/1", "isac/r/dl/txb", "isac/r/ctl/all", "isac/r/ul/tx/3",
                  "isac/r/dl/rxb/agent-2-3", "isac/r/diag/bs", "isac/r/diag/agent-0-1"):
            agent.put(k, b"x")
        time.sleep(1.0)
        assert sorted(got) == ["isac/r/diag/agent-0-1", "isac/r/pose/1", "isac/r/ul/tx/0"]
        from isac_ota.runtime.session import build_config

        with pytest.raises(zenoh.ZError):       # TLS without a client certificate: mTLS refuses the link
            zenoh.open(build_config("client", connect=ep, tls={"root_ca_certificate": str(certs / "ca.pem")},
                                    extra={"connect/timeout_ms": 3000}))
        with pytest.raises(zenoh.ZError):       # plain TCP on the TLS port
            _client(certs, None, ep.replace("tls/", "tcp/"))
        sub.undeclare()
        agent.close()
        bs.close()
    finally:
        router.close()


def test_acl_needs_mtls_and_a_topology():
    import argparse

    from deploy.router import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(ConfigError, match="needs --topology"):
        config_from_args(p.parse_args(["--access-control"]))


def _intruder(certs, ep, run, stop, sent, name="agent-0-1"):
    """Publish what a hostile session would, every 20 ms, until ``stop``."""
    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import Command, Control, UplinkTx, encode

    s = None
    while s is None and not stop.is_set():   # until the router is up
        try:
            s = _client(certs, name, ep)
        except Exception:   # noqa: BLE001 - zenoh.ZError: not listening yet
            stop.wait(0.2)
    if s is None:
        return
    frames = [(keys.ctl(run, "all"), Control(run, 0, 0, "intruder", 1, Command.STOP)),
              (keys.ctl(run, "all"), Control(run, 0, 0, "intruder", 1, Command.CONFIG, 0,
                                             {"emulation": {"ul_loss": 1.0, "dl_loss": 1.0}})),
              (keys.ul_tx(run, 3), UplinkTx(run, 5, 0, "intruder", 3, 50 + 50j, 0))]
    while not stop.is_set():
        for key, f in frames:
            s.put(key, encode(f))
            sent[0] += 1
        stop.wait(0.02)
    s.close()


def _deploy(tmp_path, certs, secured: bool, run: str, start_extra=(), zenohd: bool = False):
    port = free_port()
    ep = f"{'tls' if secured else 'tcp'}/127.0.0.1:{port}"
    tls = {"ca": str(certs / "ca.pem"), "cert": str(certs / "{name}.pem"), "key": str(certs / "{name}.key"),
           "access_control": True, "log_denials": True} if secured else None
    topo = write_topology(tmp_path / "topo.toml", run, [ep], HOSTS, SC, tls=tls)
    if zenohd:   # the official router instead of the Python package's router mode
        (tmp_path / "topo.toml").write_text((tmp_path / "topo.toml").read_text().replace("[zenoh]\n",
                                                                                         "[zenoh]\nzenohd = true\n"))
    stop, sent = threading.Event(), [0]

    def attack():
        try:
            _intruder(certs, ep, run, stop, sent, name="agent-0-1" if secured else None)
        except Exception as exc:   # noqa: BLE001 - reported by the assertion on `sent`
            sent.append(repr(exc))

    t = threading.Thread(target=attack, daemon=True)
    t.start()
    try:
        res = run_deployment(topo, tmp_path, ["h1", "h2", "h3"], local_spawn, timeout=200, router_host="h1",
                             start_extra=start_extra)
    finally:
        stop.set()
        t.join(10)
    return res, sent


@pytest.mark.parametrize("router", ["python", pytest.param("zenohd", marks=pytest.mark.skipif(
    shutil.which("zenohd") is None, reason="zenohd is not on PATH (`cargo install zenohd`; docs/architecture.md)"))])
def test_secured_run_accepts_no_foreign_frame(tmp_path, certs, router):
    from isac_ota.mcaplog.read import read_log
    from isac_ota.sim import simulate

    (rc, s, states, logs, _), sent = _deploy(tmp_path, certs, True, "sec1", start_extra=["--stall-timeout", "60"],
                                             zenohd=router == "zenohd")
    assert rc == 0 and s is not None, "\n".join(f"--- {k}\n{v[-3000:]}" for k, v in logs.items())
    assert sent[0] > 30, sent
    ref = simulate(Scenario().with_overrides(SC), progress=False)
    assert np.array_equal(states, ref.states)
    assert all(v == 0 for v in s["rejects"].values()), s["rejects"]
    router_log = open(tmp_path / "h1" / "router.log", errors="replace").read()
    refused = [l for l in router_log.splitlines() if "unauthorized to Put" in l and "CertCommonName(agent-0-1)" in l]
    assert refused and any("ctl/all" in l for l in refused) and any("ul/tx/3" in l for l in refused)
    msgs, _ = read_log(str(tmp_path / "sec1.mcap"))
    assert msgs and not [m for m in msgs if m.frame is not None and m.frame.sender == "intruder"]
    print(f"\nsecured run (mTLS + ACL, {router} router): intruder with agent-0-1's certificate sent {sent[0]} frames, 0 accepted, "
          f"{len(refused)} refusals in the router's log; "
          f"wall {s['wall_s']:.1f} s, bit for bit `simulate`")


def test_unsecured_run_is_stopped_by_the_same_intruder(tmp_path, certs):
    """The control experiment: without TLS / access control the intruder's STOP reaches the roles."""
    (rc, s, _, logs, _), sent = _deploy(tmp_path, certs, False, "open1", start_extra=["--stall-timeout", "8", "--start-timeout", "30"])
    assert sent[0] > 0
    assert rc != 0 and s is None


def test_each_process_may_put_the_keys_the_key_space_says_it_sends():
    """publish_keys reads keys.published_paths (KEY_SPACE's sent_by): the same puts as the lists it wrote out
    before, plus its own DIAG and LOG; liveliness tokens only its own."""
    from deploy.security import publish_keys

    r = "isac/r"
    want = {
        "air": ["ul/rx", "ul/rxb", "dl/rx/*", "dl/rxb/*", "dl/echo", "csi"],
        "bs": ["dl/tx", "dl/txb", "ul/radar", "ul/radarb", "sense"],
        "agent-2-3": ["ul/tx/2", "ul/tx/3", "pose/2", "pose/3", "ul/txb/agent-2-3", "poseb/agent-2-3"],
        "launcher": ["ctl/*"],
        "recorder": [],
    }
    for name, puts in want.items():
        got, alive = publish_keys(name, "r")
        assert sorted(got) == sorted(f"{r}/{p}" for p in puts + [f"diag/{name}", f"log/{name}"]), name
    assert publish_keys("agent-2-3", "r")[1] == [f"{r}/alive/agent/agent-2-3", f"{r}/alive/uav/2", f"{r}/alive/uav/3"]
    assert publish_keys("air")[0][0].startswith("isac/*/")   # the default: every run
    with pytest.raises(ValueError):
        publish_keys("router")
