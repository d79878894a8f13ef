"""Several "hosts" (network namespaces on an emulated Ethernet, tests/netns.py) running one deployment.

The coordinator on h0 (10.77.0.1), the router with air + BS + recorder on h1 (10.77.0.2: the BS and
the channel emulator then talk on the host, only the agents' frames cross the network), agents 0-4 on h2, agents
5-9 on h3; every link through the test suite's own AF_PACKET hub (delay, jitter, loss per frame and
direction).  Skipped, with the reason, where namespaces cannot be made (not root, no iproute2)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import netns
from multihost_helpers import ROOT, failure_report, lab_spawn, oversleeps, run_deployment, write_topology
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


def _run(tmp_path, delay_ms=0.0, jitter_ms=0.0, loss=0.0, extra=None, timeout=400, zenohd=False):
    lab = netns.Lab(4, delay_ms=delay_ms, jitter_ms=jitter_ms, loss=loss, seed=7)
    try:
        rtt = lab.rtt_ms(2, 0, count=5)
        topo = write_topology(tmp_path / "topo.toml", "ns1", ROUTER, HOSTS, {**SC, **(extra or {})})
        if zenohd:
            (tmp_path / "topo.toml").write_text((tmp_path / "topo.toml").read_text().replace(
                "[zenoh]\n", "[zenoh]\nzenohd = true\n"))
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


@pytest.mark.skipif(shutil.which("zenohd") is None,
                    reason="zenohd is not on PATH (`cargo install zenohd`; docs/architecture.md)")
def test_lockstep_through_zenohd_over_lossy_links(tmp_path, reference):
    """The official router (zenohd) on h1 instead of the Python router, 10 ms + 5 % loss: bit for bit."""
    s, states, rtt = _run(tmp_path, delay_ms=10.0, jitter_ms=1.0, loss=0.05, zenohd=True,
                          extra={"emulation.phase_timeout_s": 30.0})
    print(f"\nzenohd, 10 ms + U(0,1) ms each way, 5 % loss (RTT {rtt:.1f} ms): wall {s['wall_s']:.1f} s for {K} "
          f"periods; max |multi - simulate| = {np.max(np.abs(states - reference.states)):.3g}")
    assert open(tmp_path / "h1" / "router.log", errors="replace").read().count("zenohd pid") == 1
    assert np.array_equal(states, reference.states) and s["lost_slots"] == 0


def test_realtime_over_lossy_links_reports_what_it_lost(tmp_path):
    """Real time (dt = 50 ms; 20 ms of it the agents' round trip) over 10 ms + 1 % loss: the run finishes and its counts are consistent."""
    s, states, rtt = _run(tmp_path, delay_ms=10.0, jitter_ms=2.0, loss=0.01,
                          extra={"emulation.clock": "realtime", "swarm.dt": 0.05, "swarm.periods": 60})
    print(f"\nrealtime dt=50 ms over 10 ms + 1 % loss: misses {s['deadline_misses']} (bs {s['deadline_misses_bs']}), "
          f"lost slots {s['lost_slots']}, dl lost {s['dl_lost_samples']}, offsets {s['clock_offsets_ms']}")
    assert s["clock"] == "realtime"
    assert s["deadline_misses"] == s["deadline_misses_bs"] + s["deadline_misses_agents"]
    assert 0 <= s["lost_slots"] <= 6 * 60 and np.all(np.isfinite(states))
    assert s["air"]["periods_ul"] >= 60   # the channel emulator may open one more period before the STOP reaches it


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
                                           router_host="h1", start_extra=["--stall-timeout", "8"])
        t.join(10)
    finally:
        lab.close()
    assert rc == 1 and s is None
    assert "no progress for 8 s" in logs["start"] and "gone: ['agent/agent-5-9']" in logs["start"], logs["start"]


def test_the_hub_survives_a_link_set_down_and_up():
    """`ip link set <port> down` makes the hub's AF_PACKET recv fail once (ENETDOWN): the hub must go
    on (it used to die, and every link with it, for good: the likely cause of session 4's stalled
    link-down trial, whose code is gone)."""
    lab = netns.Lab(2, seed=7)
    try:
        for ns, dev in ((lab.hub_ns, "p1"), (lab.hosts[1], "eth0")):
            subprocess.run(["ip", "-n", ns, "link", "set", dev, "down"], check=True)
            subprocess.run(["ip", "-n", ns, "link", "set", dev, "up"], check=True)
            assert lab.hub.poll() is None, lab.hub_report()
            rtt = lab.rtt_ms(1, 0, count=3)
            assert 0 < rtt < 1000, rtt
    finally:
        lab.close()


def _recording_spawn(lab, procs: dict):
    """``lab_spawn`` that keeps each host's process (``procs[host]``) and its first argv
    (``procs["argv-" + host]``), so a fault thread can kill the host and start it again."""
    def spawn(host, argv, log_path):
        p = lab_spawn(lab)(host, argv, log_path)
        procs[host] = p
        procs.setdefault("argv-" + host, argv)
        return p
    return spawn


def _wait_start_sent(tmp_path, timeout: float = 240.0) -> bool:
    """Wait (bounded) until the coordinator's log says START went out; False when it never did."""
    import time

    start_log = tmp_path / "start.json"
    t_end = time.time() + timeout
    while time.time() < t_end:
        if start_log.exists() and "START sent" in start_log.read_text(errors="replace"):
            return True
        time.sleep(0.05)
    return False


def _bs_diag_times_and_poses(path):
    """From the run's MCAP: the BS DIAGs' log times and, by period, the uplink slots the BS lost plus
    the UAV uplink samples missing at the channel emulator's forced uplink close (its 'ul' marker: an agent the
    air waited out), which UAVs' POSE each period has, the launcher's LOG lines."""
    from isac_ota.mcaplog.read import LogReader
    from isac_ota.protocol.schema import Kind, Phase

    bs_t, bs_lost, air_missing, have, logs = {}, {}, {}, {}, []
    for m in LogReader(path, kinds=[Kind.DIAG, Kind.POSE, Kind.POSE_BATCH, Kind.LOG]):
        f = m.frame
        if f is None:
            continue
        if f.KIND == Kind.DIAG and f.sender == "bs" and not f.extra.get("final"):
            bs_t[f.period] = m.log_time_ns / 1e9
            bs_lost[f.period] = f.lost_slots
        elif f.KIND == Kind.DIAG and f.sender == "air" and f.phase_end is not None and f.phase_end.phase == Phase.UL:
            air_missing[f.period] = f.phase_end.missing
        elif f.KIND == Kind.POSE:
            have.setdefault(f.period, set()).add(f.uav)
        elif f.KIND == Kind.POSE_BATCH:
            have.setdefault(f.period, set()).update(int(n) for n in f.uavs)
        elif f.KIND == Kind.LOG and f.sender == "launcher":
            logs.append(f.message)
    return bs_t, bs_lost, air_missing, have, logs


@pytest.mark.timeout(900)   # every wait inside is bounded too (START 240 s, the run 300 s, each host 30 s)
def test_link_down_3s_then_a_host_killed_and_restarted(tmp_path):
    """Mid-run, h2's link (agents 0-4) drops every frame for 3 s; then h3's host (agents 5-9, its
    whole process group) is killed with SIGKILL and started again.  Lockstep: the run waits out the
    link (TCP retransmits; nothing lost, one period takes the 3 s), the restarted agents get the run's
    START from the coordinator and rejoin; the run finishes with exit 0.  The MCAP accounts for every
    gap: each period without all ten POSEs lies inside the outage the coordinator recorded (its LOG
    frames are in the log too), and the lost slots are counted."""
    import signal
    import threading
    import time

    lab = netns.Lab(4, delay_ms=5.0, seed=7)
    procs: dict = {}
    events: dict = {}

    spawn = _recording_spawn(lab, procs)

    def faults():
        if not _wait_start_sent(tmp_path):
            return
        time.sleep(1.0)
        events["down"] = time.time()
        lab.link_down(2, 3.0)
        time.sleep(3.0 + 1.0)
        events["kill"] = time.time()
        os.killpg(procs["h3"].pid, signal.SIGKILL)
        procs["h3"].wait(10)
        time.sleep(0.5)
        events["restart"] = time.time()
        procs["h3-again"] = lab_spawn(lab)("h3", procs["argv-h3"], str(tmp_path / "h3-again.log"))

    # a period crosses h2's and h3's links twice (uplink to the channel emulator on h1, downlink back): >= 10 ms, so
    # 1200 periods last >= 12 s, past the faults (done ~5.5 s after START, + the restart) on any machine
    K = 1200
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns5", ROUTER, HOSTS,
                              {**SC, "swarm.periods": K, "emulation.phase_timeout_s": 1.0})
        t = threading.Thread(target=faults, daemon=True)
        t.start()
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], spawn, timeout=300,
                                                      router_host="h1", start_extra=["--stall-timeout", "60"])
        t.join(30)
        again = procs.get("h3-again")
        if again is not None:
            try:
                again.wait(30)
            except subprocess.TimeoutExpired:
                pass
    finally:
        lab.close()
    hub = lab.hub_report()
    print(f"\nhub: {hub}")
    assert "restart" in events, events
    assert rc == 0 and s is not None, logs["start"][-4000:]
    assert again is not None and again.returncode == 0, open(tmp_path / "h3-again.log").read()[-3000:]
    # the link was really down (frames dropped at the hub), and lockstep waited it out
    import re

    m = re.search(r"dropped while a link was down (\d+)", hub)
    assert "p2 down for 3 s" in hub and m and int(m.group(1)) > 0, hub
    outs = s["role_outages"]
    assert [o["role"] for o in outs] == ["agent/agent-5-9"], outs   # the link did not cost h2 its session
    o = outs[0]
    assert 0 < o["gone_period"] <= o["back_period"] < K, o
    assert "role agent/agent-5-9 gone at period" in logs["start"] and "back at period" in logs["start"]
    # what the outages cost: uplink samples the channel emulator closed without (the BS waits for the channel emulator's close,
    # so it loses no slot of its own: lost_slots counts those) and slots the BS lost
    lost = s["lost_slots"] + s["air"]["ul_missing"]
    assert lost > 0 and s["periods_with_control"] > o["back_period"] - o["gone_period"]
    # the log: every period with a UAV's POSE missing is inside the recorded outage; the outage is in it
    bs_t, bs_lost, air_missing, have, launcher_logs = _bs_diag_times_and_poses(str(tmp_path / "ns5.mcap"))
    cost = {k: bs_lost.get(k, 0) + air_missing.get(k, 0) for k in set(bs_lost) | set(air_missing)}
    gaps = sorted(k for k in range(K + 1) if have.get(k, set()) != set(range(N)))
    down = [k for k, t in bs_t.items() if events["down"] <= t <= events["down"] + 4.0]
    print(f"link down 3 s + h3 killed/restarted: wall {s['wall_s']:.1f} s, outage {o}, lost slots "
          f"{s['lost_slots']} + missing at the channel emulator {s['air']['ul_missing']} (DIAGs in the log: "
          f"{sum(cost.values())}; in the 3 s link outage {sum(cost.get(k, 0) for k in down)} over periods {down[:1]}..{down[-1:]}), periods without every POSE "
          f"in the log: {len(gaps)} ({gaps[:1]}..{gaps[-1:]})")
    # (no gap at all when the restart beat the phase timeout: lockstep waited for it; measured at load 3-5)
    assert all(o["gone_period"] - 2 <= k <= o["back_period"] + 2 for k in gaps), (gaps, o)
    assert any("gone at period" in m for m in launcher_logs) and any("back at period" in m for m in launcher_logs)
    # the link outage (longer than the 1 s phase timeout): what it cost is in the channel emulator's / BS's DIAGs
    assert down and sum(cost.get(k, 0) for k in down) > 0, (down, {k: cost.get(k) for k in down})
    assert sum(cost.values()) == lost
    assert len(bs_t) == K and np.all(np.isfinite(states[K]))
    # and `analyze` says the log is not whole, with the same count
    a = subprocess.run([sys.executable, "-m", "deploy.cli", "analyze", str(tmp_path / "ns5.mcap"), "--out",
                        str(tmp_path / "an"), "--no-plots", "--json"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    c = json.loads(a.stdout.strip().splitlines()[-1])["completeness"]
    print(f"analyze: {c['issues']}")
    # analyze closes a period LAG = 3 periods after the newest POSE: a restarted agent's late POSE may
    # count its period as incomplete too (measured: 9 for 8), never fewer than the log's gaps
    assert len(gaps) <= K - c["periods_full"] <= o["back_period"] - o["gone_period"] + 3, c
    if K - c["periods_full"]:
        assert not c["complete"] and f"{K - c['periods_full']} of {K} periods without every UAV's POSE" in c["issues"], c


@pytest.mark.timeout(900)
@pytest.mark.slow   # 30-45 s; the lockstep link-down + host restart test covers the point in the suite
def test_the_router_host_killed_and_restarted(tmp_path):
    """h1 (router + air + BS + recorder) is killed with SIGKILL mid-run and started again: its router
    stops with it (an orphaned router held the port: the new one could not listen), every client
    reconnects to the new router, the channel emulator and BS rejoin at the period the run is at, the recorder
    writes a second part (never overwriting the first), the run finishes with exit 0.  The two logs
    account for every gap: each period without a BS DIAG or without all POSEs lies inside the
    outages the coordinator recorded (its LOG frames are in the second part)."""
    import signal
    import threading
    import time

    lab = netns.Lab(4, delay_ms=5.0, seed=7)
    procs: dict = {}
    events: dict = {}

    spawn = _recording_spawn(lab, procs)

    def faults():
        if not _wait_start_sent(tmp_path):
            return
        time.sleep(3.0)
        os.killpg(procs["h1"].pid, signal.SIGKILL)
        procs["h1"].wait(10)
        time.sleep(1.0)
        events["restart"] = time.time()
        procs["h1-again"] = lab_spawn(lab)("h1", procs["argv-h1"], str(tmp_path / "h1-again.log"))

    K = 1200
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns6", ROUTER, HOSTS,
                              {**SC, "swarm.periods": K, "emulation.phase_timeout_s": 1.0})
        t = threading.Thread(target=faults, daemon=True)
        t.start()
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], spawn, timeout=300,
                                                      router_host="h1", start_extra=["--stall-timeout", "60", "--role-gone-timeout", "120"])
        t.join(30)
    finally:
        lab.close()
    report = failure_report(tmp_path, logs)
    assert "restart" in events, (events, report)
    again = (tmp_path / "h1-again.log").read_text(errors="replace")
    assert "recording to" in again and "ns6.part2.mcap" in again, report
    # the restarted host logs apart (h1/part2): the killed router's and roles' logs stay in h1/
    assert (tmp_path / "h1" / "part2" / "air.log").exists() and "final" in (tmp_path / "h1" / "air.log").read_text(), report
    assert "role air/air back at period" in logs["start"], report
    assert rc == 0 and s is not None, report
    assert host_rc["h2"] == 0 and host_rc["h3"] == 0, (host_rc, report)
    outs = {o["role"]: o for o in s["role_outages"]}
    for r in ("air/air", "bs/bs", "recorder/0"):
        assert r in outs and outs[r]["gone_period"] <= outs[r]["back_period"] < K, s["role_outages"]
    lo = min(o["gone_period"] for o in outs.values())
    bs_t, have, launcher_logs, n_parts = {}, {}, [], 0
    for part in ("ns6.mcap", "ns6.part2.mcap"):
        from isac_ota.mcaplog.read import LogReader

        r = LogReader(tmp_path / part)
        for _ in r:
            pass
        assert r.complete, (part, r.error)   # both closed with a footer (the orphaned recorder too)
        n_parts += 1
        b, _, _, h, lg = _bs_diag_times_and_poses(str(tmp_path / part))
        bs_t.update(b)
        launcher_logs += lg
        for k, v in h.items():
            have.setdefault(k, set()).update(v)
    no_bs = [k for k in range(K) if k not in bs_t]
    gaps = [k for k in range(K + 1) if have.get(k, set()) != set(range(N))]
    # the restarted BS's final DIAG (in the second part) says where it joined: the log's own account of
    # the BS's gap (the coordinator's periods are coarse here: it was cut off from the router itself)
    from isac_ota.mcaplog.read import LogReader
    from isac_ota.protocol.schema import Kind

    finals = [m.frame for m in LogReader(tmp_path / "ns6.part2.mcap", kinds=[Kind.DIAG])
              if m.frame is not None and m.frame.sender == "bs" and m.frame.extra.get("final")]
    assert finals, "the restarted BS's final DIAG"
    joined = int(finals[-1].extra["stats"]["joined_at"])
    last_before = max(k for k in bs_t if k < joined)
    print(f"\nrouter host killed/restarted: wall {s['wall_s']:.1f} s, outages {s['role_outages']}, periods without "
          f"a BS DIAG {no_bs}, without all POSEs {gaps}, lost slots {s['lost_slots']}")
    print(f"the BS: last period in the first part {last_before}, joined again at {joined}")
    assert n_parts == 2 and no_bs == list(range(last_before + 1, joined)), (no_bs, last_before, joined, oversleeps(tmp_path))
    # the log's gap may begin a few periods before the coordinator's first "gone" (a liveliness token
    # goes ~0.2 s after its process, ~4 periods here; measured: the recorder's last BS DIAG 48, gone at 50)
    assert lo <= last_before + 4 and all(lo - 4 <= k <= joined + 2 for k in gaps), (gaps, lo, joined, oversleeps(tmp_path))
    assert any("air/air back at period" in m for m in launcher_logs), launcher_logs
    assert np.all(np.isfinite(states[K]))


@pytest.mark.timeout(600)
@pytest.mark.slow   # 30-45 s; the lockstep link-down + host restart test covers the point in the suite
def test_realtime_link_down_then_a_host_killed_and_restarted(tmp_path):
    """The same faults in real time (dt = 50 ms, 400 periods, 2 ms links): h2's link down 3 s, then
    h3's host killed and started again.  The run finishes (exit 0), the restarted agents rejoin on
    the schedule (START with t0 and the period from the coordinator), every loss is counted: the
    summary's lost slots = the BS DIAGs' in the log, and the log's periods without all POSEs lie in
    the recorded outage."""
    import signal
    import threading
    import time

    lab = netns.Lab(4, delay_ms=2.0, seed=7)
    procs: dict = {}
    events: dict = {}

    spawn = _recording_spawn(lab, procs)

    def faults():
        if not _wait_start_sent(tmp_path):
            return
        time.sleep(2.0)   # the schedule starts RT_LEAD_S after START
        lab.link_down(2, 3.0)
        time.sleep(4.0)
        os.killpg(procs["h3"].pid, signal.SIGKILL)
        procs["h3"].wait(10)
        time.sleep(0.5)
        events["restart"] = time.time()
        procs["h3-again"] = lab_spawn(lab)("h3", procs["argv-h3"], str(tmp_path / "h3-again.log"))

    K = 400
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns7", ROUTER, HOSTS,
                              {**SC, "swarm.periods": K, "emulation.clock": "realtime", "swarm.dt": 0.05})
        t = threading.Thread(target=faults, daemon=True)
        t.start()
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], spawn, timeout=300,
                                                      router_host="h1")
        t.join(30)
        again = procs.get("h3-again")
        if again is not None:
            try:
                again.wait(30)
            except subprocess.TimeoutExpired:
                pass
    finally:
        lab.close()
    hub = lab.hub_report()
    assert "restart" in events, events
    assert rc == 0 and s is not None, logs["start"][-4000:]
    assert again is not None and again.returncode == 0, (tmp_path / "h3-again.log").read_text()[-3000:]
    assert "p2 down for 3 s" in hub, hub
    outs = s["role_outages"]
    assert [o["role"] for o in outs] == ["agent/agent-5-9"], outs
    o = outs[0]
    assert 0 < o["gone_period"] < o["back_period"] < K, o
    bs_t, bs_lost, _, have, launcher_logs = _bs_diag_times_and_poses(str(tmp_path / "ns7.mcap"))
    gaps = sorted(k for k in range(K + 1) if have.get(k, set()) != set(range(N)))
    print(f"\nrealtime link down 3 s + h3 killed/restarted: outage {o}, lost slots {s['lost_slots']}, misses "
          f"{s['deadline_misses']}, dl lost {s['dl_lost_samples']}, periods with control "
          f"{s['periods_with_control']} of {K}, final error {s['final_state_error']:.3g}; periods without every POSE "
          f"in the log {len(gaps)} ({gaps[:1]}..{gaps[-1:]}); {hub.splitlines()[-1]}")
    assert s["lost_slots"] > 0 and sum(bs_lost.values()) == s["lost_slots"]
    # the token goes ~0.2 s (4 periods here) after the agents stopped: the outage starts after their
    # last complete POSE period, which the coordinator records with it
    assert o["last_pose_period"] <= o["gone_period"], o
    assert gaps and all(o["last_pose_period"] < k <= o["back_period"] + 2 for k in gaps), (gaps, o)
    assert any("its last POSE: period" in m for m in launcher_logs), launcher_logs
    assert s["periods_with_control"] > K // 2 and np.all(np.isfinite(states[K])) and not s["finals_missing"]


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
    assert "role agent/agent-5-9 gone at period" in log and "role agent/agent-5-9 back at period" in log
    out = s["role_outages"]
    assert [o["role"] for o in out] == ["agent/agent-5-9"], out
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


def test_a_foreign_agent_claiming_uavs_0_4_is_rejected_by_the_roster(tmp_path, reference):
    """Unsecured run (issue 15 section 3, issue 16 "duplicate UAV ids from two senders"): a foreign session
    in the coordinator's namespace claims UAVs 0-4 under a process name of its own, publishing their
    POSE_BATCH and UPLINK_BATCH one and two periods ahead of the real agents (first arrival).  The
    coordinator's START carries the roster from the topology; the channel emulator takes a UAV's frames only from the
    process hosting it, and the coordinator a UAV's POSE likewise: every foreign frame is rejected and
    counted, and the run is `simulate` bit for bit (was: the coordinator kept the intruder's POSEs,
    first arrival)."""
    lab = netns.Lab(4, delay_ms=1.0, seed=7)
    count = tmp_path / "intruder.count"
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns7", ROUTER, HOSTS, SC)
        evil = lab.popen(lab.hosts[0], [sys.executable, os.path.join(ROOT, "tests", "ns_intruder.py"), "--connect",
                                        ROUTER[0], "--run", "ns7", "--uavs", "0-4", "--name", "agent-0-4-x",
                                        "--count-out", str(count)], str(tmp_path / "intruder.log"), cwd=ROOT)
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in HOSTS], lab_spawn(lab),
                                                      timeout=300, router_host="h1")
        evil.terminate()
        evil.wait(10)
    finally:
        lab.close()
    assert rc == 0 and s is not None, "\n".join(f"--- {k}\n{v[-3000:]}" for k, v in logs.items())
    sent = int(count.read_text() or 0)
    rej_air, rej_pose = s["air"].get("rejected_roster", 0), s.get("poses_rejected_roster", -1)
    print(f"\nforeign agent claiming UAVs 0-4: {sent} frames sent, the channel emulator rejected {rej_air} (roster), the "
          f"coordinator {rej_pose} POSEs; max |multi - simulate| = {np.max(np.abs(states - reference.states)):.3g}")
    assert sent > 20, open(tmp_path / "intruder.log", errors="replace").read()[-2000:]
    assert rej_air > 0 and rej_pose > 0, (s["air"], rej_pose)
    assert np.array_equal(states, reference.states)
    assert s["lost_slots"] == 0


@pytest.mark.timeout(900)
@pytest.mark.slow   # ~40-90 s
def test_the_air_and_bs_host_killed_and_restarted(tmp_path):
    """The channel emulator and the BS on a host of their own (h4; the router and the recorder on h1) killed with
    SIGKILL mid-run and the host started again (`isac-ota host` on it): the agents hold their period while
    the channel emulator is gone (lockstep), the restarted air and BS get the run's START with the period the run is
    at and rejoin there, the run completes with exit 0 and the outage counted (`role_outages`)."""
    import signal
    import threading
    import time

    hosts = [("h1", "10.77.0.2", ["router", "recorder"]), ("h2", "10.77.0.3", ["agent:0-4"]),
             ("h3", "10.77.0.4", ["agent:5-9"]), ("h4", "10.77.0.5", ["air", "bs"])]
    lab = netns.Lab(5, delay_ms=2.0, seed=7)
    procs: dict = {}
    events: dict = {}

    spawn = _recording_spawn(lab, procs)

    def faults():
        if not _wait_start_sent(tmp_path):
            return
        time.sleep(3.0)
        os.killpg(procs["h4"].pid, signal.SIGKILL)
        procs["h4"].wait(10)
        events["killed"] = time.time()
        time.sleep(1.0)
        procs["h4-again"] = lab_spawn(lab)("h4", procs["argv-h4"], str(tmp_path / "h4-again.log"))

    K = 600
    try:
        topo = write_topology(tmp_path / "topo.toml", "ns8", ROUTER, hosts,
                              {**SC, "swarm.periods": K, "emulation.phase_timeout_s": 1.0})
        t = threading.Thread(target=faults, daemon=True)
        t.start()
        rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, [h for h, _, _ in hosts], spawn, timeout=400,
                                                      router_host="h1", start_extra=["--role-gone-timeout", "120"])
        t.join(30)
        again = procs.get("h4-again")
        if again is not None:
            try:
                again.wait(30)
            except Exception:   # noqa: BLE001 - reported below
                pass
    finally:
        lab.close()
    assert "killed" in events, events
    assert rc == 0 and s is not None, logs["start"][-4000:] + open(tmp_path / "h4-again.log", errors="replace").read()[-2000:]
    assert host_rc["h2"] == 0 and host_rc["h3"] == 0, host_rc
    outs = {o["role"]: o for o in s["role_outages"]}
    assert set(outs) == {"air/air", "bs/bs"}, s["role_outages"]
    for o in outs.values():
        assert 0 < o["gone_period"] <= o["back_period"] < K and o["gone_s"] > 0.5, o
    gone = min(o["gone_period"] for o in outs.values())
    back = max(o["back_period"] for o in outs.values())
    print(f"\nair + BS host killed/restarted: outages {s['role_outages']}; control in {s['periods_with_control']} of "
          f"{K} periods; lost slots {s['lost_slots']}; wall {s['wall_s']:.1f} s")
    # the agents held while the channel emulator was gone: control in every period but a few around the outage
    assert s["periods_with_control"] >= K - (back - gone) - 5, (s["periods_with_control"], outs)
    assert again is not None and again.returncode == 0, open(tmp_path / "h4-again.log", errors="replace").read()[-2000:]
