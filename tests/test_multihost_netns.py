"""Several "hosts" (network namespaces on an emulated Ethernet, tests/netns.py) running one deployment.

The coordinator on h0 (10.77.0.1), the router with air + BS + recorder on h1 (10.77.0.2: the BS and
the air then talk on the host, only the agents' frames cross the network), agents 0-4 on h2, agents
5-9 on h3; every link through the test suite's own AF_PACKET hub (delay, jitter, loss per frame and
direction).  Skipped, with the reason, where namespaces cannot be made (not root, no iproute2)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import netns
from multihost_helpers import ROOT, lab_spawn, run_deployment, write_topology
from isac_ota.config import Scenario
from isac_ota.sim import simulate

_WHY = netns.can_create()
pytestmark = pytest.mark.skipif(bool(_WHY), reason=_WHY or "")

N, K = 10, 60
SC = {"swarm.uavs": N, "swarm.periods": K, "downlink.mode": "ideal", "vehicle.backend": "integrator", "seed": 3}
ROUTER = ["tcp/10.77.0.2:7447"]
HOSTS = [("h1", "10.77.0.2", ["router", "air", "bs", "recorder"]),
         ("h2", "10.77.0.3", ["agent:0-4"]), ("h3", "10.77.0.4", ["agent:5-9"])]


@pytest.fixture(scope="module")
def reference():
    return simulate(Scenario().with_overrides(SC), progress=False)


def _run(tmp_path, delay_ms=0.0, jitter_ms=0.0, loss=0.0, extra=None, timeout=400):
    lab = netns.Lab(4, delay_ms=delay_ms, jitter_ms=jitter_ms, loss=loss, seed=7)
    try:
        rtt = lab.rtt_ms(2, 0, count=5)
        topo = write_topology(tmp_path / "topo.toml", "ns1", ROUTER, HOSTS, {**SC, **(extra or {})})
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], lab_spawn(lab),
                                                      timeout=timeout, router_host="h1")
    finally:
        lab.close()
    assert not [ns for ns in lab.hosts if ns in subprocess.run(["ip", "netns", "list"], capture_output=True,
                                                               text=True).stdout]
    assert rc == 0 and s is not None, "\n".join(f"--- {k}\n{v[-3000:]}" for k, v in logs.items())
    assert all(c == 0 for h, c in host_rc.items() if h != "h1"), host_rc   # h1's router: stopped by the test
    return s, states, rtt


def test_lockstep_over_four_hosts_is_simulate_bit_for_bit(tmp_path, reference):
    """lockstep over hosts == single host == `simulate`, exactly (integrator vehicles)."""
    s, states, rtt = _run(tmp_path)
    single = tmp_path / "single.npy"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--json", "--no-record", "--states-out", str(single),
                        "--uavs", str(N), "--periods", str(K), "--downlink", "ideal", "--vehicle", "integrator",
                        "--seed", "3", "--agents-per-process", "5"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    one = np.load(single)
    print(f"\n4 namespaces, bare hub (RTT {rtt:.2f} ms): wall {s['wall_s']:.1f} s; max |multi - simulate| = "
          f"{np.max(np.abs(states - reference.states)):.3g}, max |multi - single| = {np.max(np.abs(states - one)):.3g}; "
          f"clock offsets {s['clock_offsets_ms']}")
    assert np.array_equal(states, reference.states)
    assert np.array_equal(states, one)
    assert s["lost_slots"] == 0 and s["deadline_misses"] == 0 and not s["finals_missing"]
    assert set(s["clock_offsets_ms"]) == {"air", "bs", "agent-0-4", "agent-5-9"}
    for n, v in s["clock_offsets_ms"].items():   # one kernel clock: the true offset is 0, the estimate's error
        assert abs(v) <= s["clock_delays_ms"][n] / 2 + 0.05, (n, v)   # at most half the round trip
    assert os.path.getsize(tmp_path / "ns1.mcap") > 0


def test_lockstep_unchanged_by_delay_and_loss(tmp_path, reference):
    """10 ms each way + 5 % frame loss on every link: TCP retransmits, lockstep waits; the same
    trajectory, bit for bit, only slower."""
    s, states, rtt = _run(tmp_path, delay_ms=10.0, jitter_ms=1.0, loss=0.05,
                          extra={"emulation.phase_timeout_s": 30.0})
    print(f"\n10 ms + U(0,1) ms each way, 5 % loss (RTT {rtt:.1f} ms): wall {s['wall_s']:.1f} s for {K} periods; "
          f"max |multi - simulate| = {np.max(np.abs(states - reference.states)):.3g}")
    assert rtt > 19.0
    assert np.array_equal(states, reference.states)
    assert s["lost_slots"] == 0 and s["state_error"] == reference.summary()["state_error"]


def test_realtime_over_lossy_links_reports_what_it_lost(tmp_path):
    """Real time (dt = 50 ms; 20 ms of it the agents' round trip) over 10 ms + 1 % loss: the run finishes and its counts are consistent."""
    s, states, rtt = _run(tmp_path, delay_ms=10.0, jitter_ms=2.0, loss=0.01,
                          extra={"emulation.clock": "realtime", "swarm.dt": 0.05, "swarm.periods": 60})
    print(f"\nrealtime dt=50 ms over 10 ms + 1 % loss: misses {s['deadline_misses']} (bs {s['deadline_misses_bs']}), "
          f"lost slots {s['lost_slots']}, dl lost {s['dl_lost_samples']}, offsets {s['clock_offsets_ms']}")
    assert s["clock"] == "realtime"
    assert s["deadline_misses"] == s["deadline_misses_bs"] + s["deadline_misses_agents"]
    assert 0 <= s["lost_slots"] <= 6 * 60 and np.all(np.isfinite(states))
    assert s["air"]["periods_ul"] >= 60   # the air may open one more period before the STOP reaches it


def test_realtime_refused_when_an_offset_exceeds_the_bound(tmp_path):
    """A bound no real path can meet (1 ns): the coordinator refuses with the offsets, and every host's
    roles stop (the STOP it sends) instead of waiting for a START."""
    lab = netns.Lab(4, seed=7)
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns2", ROUTER, HOSTS,
                              {**SC, "emulation.clock": "realtime", "emulation.clock_offset_max_ms": 1e-6})
        rc, s, _, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], lab_spawn(lab), timeout=120,
                                                 router_host="h1")
    finally:
        lab.close()
    assert rc == 2 and s is None
    assert "refusing to start" in logs["start"] and "exceeds emulation.clock_offset_max_ms" in logs["start"]
    assert all(c == 0 for h, c in host_rc.items()), host_rc   # they exited on the STOP, not killed


def _watch_then(logs_path, action, after_s: float):
    """Run ``action`` ``after_s`` after the coordinator says START sent (a thread)."""
    import threading
    import time

    def work():
        t_end = time.time() + 300
        while time.time() < t_end:
            try:
                if "START sent" in open(logs_path, errors="replace").read():
                    break
            except OSError:
                pass
            time.sleep(0.05)
        time.sleep(after_s)
        action()

    t = threading.Thread(target=work, daemon=True)
    t.start()
    return t


def test_a_host_stopped_mid_run_stops_the_run_with_its_roles_named(tmp_path):
    """h3's host (agents 5-9) is stopped mid-run: lockstep cannot go on; the coordinator stops the run
    and names the roles that are gone, instead of hanging."""
    import signal

    lab = netns.Lab(4, delay_ms=2.0, seed=7)
    procs = {}

    def spawn(host, argv, log_path):
        p = lab_spawn(lab)(host, argv, log_path)
        procs[host] = p
        return p

    try:
        topo = write_topology(tmp_path / "topo.toml", "ns4", ROUTER, HOSTS,
                              {**SC, "swarm.periods": 2000, "emulation.phase_timeout_s": 2.0})
        t = _watch_then(str(tmp_path / "start.json"), lambda: os.killpg(procs["h3"].pid, signal.SIGTERM), 1.0)
        rc, s, _, logs, _ = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], spawn, timeout=200,
                                           router_host="h1", start_extra=["--role-gone-timeout", "8"])
        t.join(10)
    finally:
        lab.close()
    assert rc == 1 and s is None
    assert "agent/agent-5-9 gone (liveliness token lost) at period" in logs["start"], logs["start"]
    assert "agent/agent-5-9 gone for 8 s since period" in logs["start"], logs["start"]


def _role_pids(run: str, role: str, ids: str | None = None) -> list[int]:
    """PIDs of `deploy.cli <role> --run <run>` (every namespace shares the PID space)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            a = open(f"/proc/{d}/cmdline", "rb").read().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "deploy.cli" in a and role in a and run in a and (ids is None or ids in a):
            out.append(int(d))
    return out


def test_kill9_and_restart_of_a_role_on_another_host(tmp_path):
    """The agents of h3 killed with -9 mid-run and started again by hand in h3's namespace (what an
    operator does on that host): the coordinator says the role is gone, the restarted agent gets the
    run's START from the coordinator (t0, the period the run is at) and rejoins; the run completes
    with exit 0 and the outage counted (was: the coordinator had no START for a late joiner: the
    run crawled at one phase timeout per period until the stall check ended it)."""
    import signal
    import time

    lab = netns.Lab(4, delay_ms=2.0, seed=7)
    done: dict = {}

    def kill_and_restart():
        pids = _role_pids("ns5", "agent", "5-9")
        done["killed"] = pids
        for p in pids:
            os.kill(p, signal.SIGKILL)
        time.sleep(1.0)
        done["restarted"] = lab.popen(lab.hosts[3], [sys.executable, "-m", "deploy.cli", "agent", "--run", "ns5",
                                                     "--scenario-json", str(tmp_path / "h3" / "scenario.json"),
                                                     "--ids", "5-9"], str(tmp_path / "restarted.log"), cwd=ROOT)

    try:
        topo = write_topology(tmp_path / "topo.toml", "ns5", ROUTER, HOSTS,
                              {**SC, "swarm.periods": 600, "emulation.phase_timeout_s": 0.5})
        t = _watch_then(str(tmp_path / "start.json"), kill_and_restart, 3.0)
        rc, s, _, logs, _ = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], lab_spawn(lab), timeout=300,
                                           router_host="h1", start_extra=["--role-gone-timeout", "60"])
        t.join(10)
        restarted = done.get("restarted")
        if restarted is not None:
            restarted.wait(30)
    finally:
        lab.close()
    log = logs["start"]
    assert len(done.get("killed", [])) == 1, done
    assert rc == 0 and s is not None, log[-4000:] + open(tmp_path / "restarted.log", errors="replace").read()[-3000:]
    assert "agent/agent-5-9 gone (liveliness token lost) at period" in log and "agent/agent-5-9 back at period" in log
    out = s["role_outages"]
    assert [o["role"] for o in out] == ["agent-5-9"], out
    print(f"\nagent-5-9 killed on h3 and restarted: outage {out[0]}; periods with control "
          f"{s['periods_with_control']} of {s['periods']}; wall {s['wall_s']:.1f} s")
    assert 0 < out[0]["gone_period"] <= out[0]["back_period"] < s["periods"]
    assert s["periods_with_control"] > out[0]["gone_period"] + 100, (s["periods_with_control"], out)
    assert restarted.returncode == 0, open(tmp_path / "restarted.log", errors="replace").read()[-3000:]


def test_realtime_over_a_delayed_link_warns_and_flags_no_control(tmp_path):
    """10 ms one way on every link (the fault campaign's case) at dt = 20 ms: the coordinator warns
    before START that the measured round trip exceeds the period's budget, and the run in which no
    control arrived exits 1 saying so (was: 6000 of 6000 downlink samples lost, exit 0, no warning)."""
    lab = netns.Lab(4, delay_ms=10.0, seed=7)
    try:
        rtt = lab.rtt_ms(2, 1, count=3)
        topo = write_topology(tmp_path / "topo.toml", "ns6", ROUTER, HOSTS,
                              {**SC, "emulation.clock": "realtime", "swarm.periods": 100})
        rc, s, _, logs, _ = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], lab_spawn(lab), timeout=200,
                                           router_host="h1")
    finally:
        lab.close()
    log = logs["start"]
    print(f"\n10 ms one way (TCP connect RTT h2 -> h1 {rtt:.1f} ms): rc {rc}; start-up round trip estimate "
          f"{s and s.get('startup_round_trip_ms')} ms; control {s and s.get('periods_with_control')}, dl lost "
          f"{s and s.get('dl_lost_samples')}")
    assert rtt > 19.0
    assert "isac-ota start: warning: measured round trip" in log and "> the period's budget 15.65 ms" in log, log[-3000:]
    assert log.index("measured round trip") < log.index("START sent")   # at start, not after the run
    assert rc == 1 and "no control ever reached a UAV" in log, log[-3000:]
    assert s is not None and s["periods_with_control"] == 0 and s["startup_round_trip_ms"] > 15.65
