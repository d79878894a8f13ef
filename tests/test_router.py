"""`isac-ota router` (Python router mode, and zenohd where installed) and the deployment file."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest
import zenoh

from multihost_helpers import ROOT, local_spawn, run_deployment, write_topology
from deploy.topology import Deployment
from isac_ota.config import ConfigError
from isac_ota.runtime.bus import free_port
from isac_ota.runtime.session import build_config

HOSTS = [("h1", "127.0.0.1", ["router", "air", "bs"]), ("h2", "127.0.0.1", ["agent:0-1"]),
         ("h3", "127.0.0.1", ["agent:2-3"])]


def _topo(tmp_path, hosts=HOSTS, router=None, **kw):
    return write_topology(tmp_path / "t.toml", "t1", router or [f"tcp/127.0.0.1:{free_port()}"], hosts,
                          {"swarm.uavs": 4}, **kw)


def test_deployment_derives_one_scenario_and_the_roles(tmp_path):
    dep = Deployment.load(_topo(tmp_path))
    sc = dep.scenario()
    assert sc.swarm.uavs == 4 and sc.emulation.zenoh_mode == "client"
    assert sc.emulation.zenoh_connect == dep.router[0]
    assert dep.expected_alive() == {"air/air", "bs/bs", "agent/agent-0-1", "agent/agent-2-3"}
    assert dep.clocked() == {"air", "bs", "agent-0-1", "agent-2-3"}
    assert set(dep.senders()) == {"air", "bs", "agent-0-1", "agent-2-3", "launcher"}


@pytest.mark.parametrize("hosts,match", [
    ([("h1", "", ["air", "bs"]), ("h2", "", ["bs", "agent:0-3"])], "on both h1 and h2"),
    ([("h1", "", ["air", "bs", "agent:0-2"])], "missing: \\[3\\]"),
    ([("h1", "", ["air", "bs", "agent:0-3", "agent:3-3"])], "twice: \\[3\\]"),
    ([("h1", "", ["air", "agent:0-3"])], "no host runs 'bs'"),
    ([("h1", "", ["air", "bs", "agent:0-3", "gpu"])], "role 'gpu'"),
])
def test_bad_deployments_are_refused_with_the_reason(tmp_path, hosts, match):
    with pytest.raises(ConfigError, match=match):
        Deployment.load(_topo(tmp_path, hosts=hosts)).scenario()


def test_unknown_host_and_tls_without_tls_endpoints(tmp_path):
    dep = Deployment.load(_topo(tmp_path))
    with pytest.raises(ConfigError, match="not in"):
        dep.host("nope")
    with pytest.raises(ConfigError, match="not tls/"):
        Deployment.load(_topo(tmp_path, tls={"ca": "ca.pem"}))


def _pubsub_through(ep: str) -> list:
    a = zenoh.open(build_config("client", connect=ep))
    b = zenoh.open(build_config("client", connect=ep))
    got = []
    sub = b.declare_subscriber("isac/x/**", lambda s: got.append(s.payload.to_bytes()))
    time.sleep(0.5)
    for i in range(5):
        a.put("isac/x/k", f"m{i}".encode())
    time.sleep(0.5)
    sub.undeclare()
    a.close()
    b.close()
    return got


def _start_router(extra):
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "deploy.cli", "router", "--listen", ep, *extra], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    line = p.stderr.readline()
    assert "isac-ota router:" in line, line + (p.stderr.read() if p.poll() is not None else "")
    return p, ep


def test_python_router_routes_between_clients():
    p, ep = _start_router([])
    try:
        assert _pubsub_through(ep) == [f"m{i}".encode() for i in range(5)]
    finally:
        p.terminate()
        p.wait(10)


def test_router_config_out_is_a_valid_zenoh_config(tmp_path):
    topo = _topo(tmp_path)
    out = tmp_path / "router.json5"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "router", "--topology", topo, "--config-out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    conf = json.loads(out.read_text())
    assert conf["mode"] == "router" and conf["scouting"]["multicast"]["enabled"] is False
    assert conf["listen"]["endpoints"] == Deployment.load(topo).router
    zenoh.Config.from_file(str(out))   # what zenohd -c reads parses


@pytest.mark.skipif(shutil.which("zenohd") is None,
                    reason="zenohd is not on PATH (it builds with `cargo install zenohd`; not built in CI: the "
                           "Python router mode is what the suite tests everywhere)")
def test_zenohd_router_routes_a_deployment(tmp_path):
    """The official router: pub/sub between clients, then a whole deployment through it, lockstep bit
    for bit `simulate`."""
    import numpy as np

    from isac_ota.config import Scenario
    from isac_ota.sim import simulate

    p, ep = _start_router(["--zenohd"])
    try:
        assert _pubsub_through(ep) == [f"m{i}".encode() for i in range(5)]
    finally:
        p.terminate()
        p.wait(10)
    sc = {"swarm.uavs": 4, "swarm.periods": 20, "downlink.mode": "ideal", "vehicle.backend": "integrator", "seed": 3}
    path = tmp_path / "z.toml"
    write_topology(path, "z1", [f"tcp/127.0.0.1:{free_port()}"], HOSTS, sc)
    path.write_text(path.read_text().replace("[zenoh]\n", "[zenoh]\nzenohd = true\n"))
    rc, s, states, logs, _ = run_deployment(str(path), tmp_path, ["h1", "h2", "h3"], local_spawn, router_host="h1")
    assert rc == 0, logs
    assert np.array_equal(states, simulate(Scenario().with_overrides(sc), progress=False).states)


def test_coordinator_counts_role_outages_and_ends_after_the_bound():
    """`isac-ota start`'s outage tracker: a role whose token goes and comes back is one outage (said
    in a LOG frame of the launcher both times); one gone longer than --role-gone-timeout ends the run."""
    from deploy.coordinator import Outages
    from isac_ota.protocol.schema import Kind

    class Bus:
        def __init__(self):
            self.frames = []

        def put(self, f):
            self.frames.append(f)

    bus, alive = Bus(), {"air/air", "bs/bs"}
    o = Outages(bus, "r1", {"air/air", "bs/bs"}, alive, bound=0.3)
    o.check(5)
    assert not o.gone and not bus.frames
    alive.discard("bs/bs")
    o.check(6)
    alive.add("bs/bs")
    o.check(9)
    assert [(d["role"], d["gone_period"], d["back_period"]) for d in o.done] == [("bs/bs", 6, 9)]
    assert [f.KIND for f in bus.frames] == [Kind.LOG, Kind.LOG] and all(f.sender == "launcher" for f in bus.frames)
    assert "bs/bs gone at period 6" in bus.frames[0].message and "back at period 9" in bus.frames[1].message
    alive.discard("air/air")
    o.check(10)
    time.sleep(0.4)
    with pytest.raises(RuntimeError, match=r"air/air gone for 0 s since period 10.*--role-gone-timeout"):
        o.check(11)


def test_a_restarted_host_keeps_the_killed_instances_logs(tmp_path):
    """`isac-ota host --logs DIR` started again after its host was killed: the earlier start's process
    logs stay (a restart wrote router.log, air.log ... into DIR again and erased them: a failed
    router-host restart run kept only the restarted roles' logs); each later start logs to DIR/part<n>."""
    from deploy.host import instance_logdir

    base = tmp_path / "h1"
    assert instance_logdir(str(base)) == str(base)
    (base / "scenario.json").write_text("{}")
    (base / "air.log").write_text("the killed air's account")
    second = instance_logdir(str(base))
    assert second == str(base / "part2") and os.path.isdir(second)
    (base / "part2" / "scenario.json").write_text("{}")
    assert instance_logdir(str(base)) == str(base / "part3")
    assert (base / "air.log").read_text() == "the killed air's account"
