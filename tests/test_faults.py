"""Issue 16, the fault campaign: each defect it found, as a test that failed before the fix.

Several-host cases (network namespaces) are done on loopback here: a role is killed and started
again by hand on the same machine, and slow links are the channel emulator's own latency impairment."""
import json

import pytest

from isac_ota.config import ConfigError, Scenario


# -- configuration ---------------------------------------------------------------------------------

@pytest.mark.parametrize("value,needle", [
    ('{"dl/0": {"loss": "x"}}', "dl/0.loss = 'x' must be a finite number"),   # was: air raises on every DL_TX
    ('{"dl/0": {"loss": 7}}', "out of range"),                                   # was: accepted
    ("{bad json", "not valid JSON"),                                             # was: traceback at the channel emulator's start
    ({"dl/60": {"loss": 0.5}}, "names UAV 60, but swarm.uavs = 50"),
    ({"up/1": {"loss": 0.5}}, "unknown link 'up/1'"),
    ({"dl/1": {"los": 0.5}}, "unknown key 'los'"),
])
def test_link_overrides_validated_at_the_edge(value, needle):
    with pytest.raises(ConfigError, match="emulation.link_overrides") as exc:
        Scenario().with_overrides({"emulation.link_overrides": value})
    assert needle in str(exc.value)


def test_link_overrides_and_home_list_native_toml(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[swarm]\nuavs = 2\n[emulation.link_overrides]\n"dl/1" = {loss = 0.5, latency = 2}\n'
                 '[vehicle]\nhomes = "list"\nhome_list = [[0, 0, -2], [0, 10, -2]]\n')
    sc = Scenario.from_toml(p)
    assert json.loads(sc.emulation.link_overrides) == {"dl/1": {"loss": 0.5, "latency_ms": 2.0}}
    assert json.loads(sc.vehicle.home_list) == [[0, 0, -2], [0, 10, -2]]
    assert Scenario.from_dict(sc.to_dict()) == sc            # the launcher's JSON round trip
    old = Scenario().with_overrides({"swarm.uavs": 2, "emulation.link_overrides": '{"dl/1": {"loss": 0.5}}'})
    assert json.loads(old.emulation.link_overrides) == {"dl/1": {"loss": 0.5}}   # deprecated form still read
    from channel_emulator.impairments import Impairments
    assert Impairments(sc.emulation, 1).params("dl/1").latency_ms == 2.0


@pytest.mark.parametrize("value,needle", [
    ([[0, 0, 0]], "holds 1 homes"), ([[0, 0]] * 50, "3 finite numbers"), ("[[0, 0, nan]]", "not valid JSON"),
])
def test_home_list_validated(value, needle):
    with pytest.raises(ConfigError, match="vehicle.home_list") as exc:
        Scenario().with_overrides({"vehicle.homes": "list", "vehicle.home_list": value})
    assert needle in str(exc.value)


@pytest.mark.parametrize("prefix", ["a/**", "a/*", "", "a//b", "a/$x", "a b"])
def test_prefix_must_be_key_safe(prefix):
    with pytest.raises(ConfigError, match="emulation.prefix"):   # was: a launcher traceback
        Scenario().with_overrides({"emulation.prefix": prefix})
    assert Scenario().with_overrides({"emulation.prefix": "lab/isac-2"}).emulation.prefix == "lab/isac-2"


def test_non_utf8_toml_is_a_config_error(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes("[swarm]\n# caf\xe9\nuavs = 3\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):      # was: UnicodeDecodeError traceback
        Scenario.from_toml(p)


def test_run_refuses_what_the_machine_cannot_start():
    from deploy.launch import check_capacity
    sc = Scenario().with_overrides({"swarm.uavs": 10000})
    # 1000 agent processes + one vehicle host + channel emulator, BS and recorder
    with pytest.raises(ConfigError, match="1004 processes") as exc:   # was: accepted
        check_capacity(sc, 10, available_mb=20000.0)
    assert "MB available" in str(exc.value) and "--agents-per-process" in str(exc.value)
    with pytest.raises(ConfigError, match="2003 processes"):          # a vehicle host per agent process too
        check_capacity(sc, 10, 10, available_mb=20000.0)
    check_capacity(Scenario(), 10, available_mb=20000.0)     # the default run fits
    check_capacity(sc, 0, available_mb=20000.0)              # the default: all in one process fits


# -- hostile or absurd frames ------------------------------------------------------------------------

import numpy as np  # noqa: E402

from isac_ota.protocol import frames as fr  # noqa: E402
from isac_ota.protocol.schema import Kind  # noqa: E402


def _small(**ov):
    base = {"swarm.uavs": 4, "bs.antennas_rx": 8, "bs.antennas_tx": 8, "downlink.mode": "ideal",
            "vehicle.backend": "integrator", "swarm.periods": 40}
    base.update(ov)
    return Scenario().with_overrides(base)


def _run_cores(sc, groups, inject=(), roster=None, start_config=None, freeze=None):
    """Air, BS and agents in memory on a fake clock (10 ms a step; every core polled every step),
    with ``inject`` = [(period, frame for the channel emulator)] hostile frames, each sent once the channel emulator is at that period,
    and ``freeze`` = (agent index, period, seconds): once that agent is at the period it is neither polled
    nor handed frames for that long (SIGSTOP); what came for it meanwhile is handed over after, in order."""
    from bs_controller.core import BSCore
    from channel_emulator.core import ChannelEmulatorCore
    from isac_ota.protocol import keys
    from isac_ota.reference import initial_state
    from deploy.inmemory import routes
    from isac_ota.runtime.bus import dims_of
    from uav_agent.agent import AgentCore
    from uav_agent.vehicles.integrator import IntegratorVehicle

    N, K = sc.swarm.uavs, sc.swarm.periods
    x0 = initial_state(sc)
    air, bs = ChannelEmulatorCore(sc, "r"), BSCore(sc, "r")
    agents = [AgentCore(sc, "r", list(range(lo, hi + 1)),
                        {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in range(lo, hi + 1)}, f"agent-{lo}-{hi}")
              for lo, hi in groups]
    dims = dims_of(sc)
    q = []
    have = np.zeros((K + 1, N), bool)

    to = routes("r", air, bs, agents)

    def emit(outs):
        for _, f in outs:
            q.append((keys.key_for(f), fr.decode(keys.key_for(f), fr.encode(f), dims=dims[f.KIND])))

    cfg = dict(start_config or {})
    if roster:
        cfg["roster"] = roster
    emit(air.start(0.0, 0.0, cfg))
    emit(bs.start(0.0, 0.0, cfg))
    for a in agents:
        emit(a.start(0.0, 0.0, cfg))
    inject = sorted(inject, key=lambda x: x[0])
    held: list = []
    window = [None, None]

    def frozen(a, now):
        if freeze is None or a is not agents[freeze[0]]:
            return False
        if window[0] is None and a.k >= freeze[1]:
            window[:] = [now, now + freeze[2]]
        return window[0] is not None and window[0] <= now < window[1]

    for step in range(20 * K + 2000):
        now = 0.01 * step
        if held and not frozen(agents[freeze[0]], now):
            for f in held:
                emit(agents[freeze[0]].on_frame(f, now))
            held = []
        while q:
            while inject and inject[0][0] <= air.low:
                q.insert(0, (None, inject.pop(0)[1]))
            key, f = q.pop(0)
            if f is None:
                continue
            k = f.KIND
            if k == Kind.POSE_BATCH and key is not None:   # the agents' own
                have[f.period, f.uavs] = True
            for receives, c in to:
                if not (c is air if key is None else receives(key)):   # injected (no key): for the channel emulator
                    continue
                if c is not air and c is not bs and frozen(c, now):
                    held.append(f)
                else:
                    emit(c.on_frame(f, now))
        for c in (air, bs, *agents):
            if not frozen(c, now):
                emit(c.poll(now))
        if all(a.done for a in agents) and not inject:
            break
    return have, air, bs, agents


def _pose_batch(k, uavs, sender):
    n = len(uavs)
    return fr.PoseBatch("r", k, 0, sender, 0, np.array(uavs, np.int64), np.zeros((n, 6)), np.zeros((n, 6)))


def test_a_pose_batch_far_ahead_moves_no_state():
    """One POSE_BATCH with period 9,999,999 (and ones just inside K but far ahead): rejected and
    counted; the run completes (was: the channel emulator's window floor followed the largest period seen and
    it rejected every frame after ~256 periods, a zombie run)."""
    sc = _small(**{"swarm.periods": 300, "emulation.phase_timeout_s": 0.5})
    bad = [(3, _pose_batch(9_999_999, [0, 1, 2, 3], "agent-0-3")), (5, _pose_batch(299, [0, 1, 2, 3], "agent-0-3")),
           (7, _pose_batch(200, [0, 1, 2, 3], "agent-0-3")), (9, _pose_batch(2**32 - 1, [0], "agent-0-3"))]
    have, air, bs, agents = _run_cores(sc, [(0, 3)], inject=bad)
    assert have.all(), f"periods without POSE: {np.nonzero(~have.all(axis=1))[0][:10]}"
    assert all(a.done for a in agents)
    assert air.stats["rejected_window"] == 4
    assert air.stats["periods_dl"] == 300
    assert bs.stats["late"] == 0 and bs.stats["skipped"] == 0


def test_bs_late_counts_end_of_phase_markers_apart():
    """A clean run: the channel emulator's 'ul' marker after a complete uplink is normal, not late (was: 100-450
    'late' per clean run hid the real ones)."""
    sc = _small()
    have, air, bs, agents = _run_cores(sc, [(0, 3)])
    assert have.all()
    assert bs.stats["late"] == 0
    assert bs.stats["late_markers"] == sc.swarm.periods


def test_air_roster_rejects_frames_for_a_uav_from_another_sender():
    """Duplicate UAV ids from two senders: with the run's roster (from START) the channel emulator takes UAV n's
    frames only from the agent process hosting it (was: the first arrival)."""
    sc = _small()
    roster = {"agent-0-1": [0, 1], "agent-2-3": [2, 3]}
    evil = [(s, _pose_batch(k, [2, 3], "agent-0-1")) for s, k in ((0, 0), (1, 1), (2, 2))]
    evil += [(3, fr.UplinkBatch("r", 2, 0, "intruder", 0, np.array([0, 1]), np.ones((2, 6), np.complex64)))]
    have, air, bs, agents = _run_cores(sc, [(0, 1), (2, 3)], inject=evil, roster=roster)
    assert all(a.done for a in agents)
    assert air.stats["rejected_roster"] == 4
    # without a roster (roles started on their own) the channel emulator cannot tell: the old behaviour
    have, air, bs, agents = _run_cores(sc, [(0, 1), (2, 3)], inject=evil)
    assert air.stats["rejected_roster"] == 0


def test_oversized_channel_state_rejected_by_size_before_parsing():
    """A well-formed CHANNEL_STATE far larger than the run's dims is refused on its length (was:
    a full protobuf parse of 200 MB first)."""
    dims = fr.Dims(50, 60, 60)
    big = fr.ChannelState("r", 0, 0, "air", 0, np.zeros((60, 20000), np.complex64), np.zeros((20000, 60), np.complex64),
                          np.zeros((60, 60), np.complex64))
    data = fr.encode(big, validate=False)
    assert len(data) > 19_000_000
    with pytest.raises(fr.FrameError) as exc:
        fr.decode(Kind.CHANNEL_STATE, data, dims=dims)
    assert exc.value.reason == "size" and "bytes >" in exc.value.detail
    # every frame of a real run at these dims, in complex128 with every field, fits its bound
    ok = fr.ChannelState("r", 0, 0, "air", 0, np.zeros((60, 50), complex), np.zeros((50, 60), complex),
                         np.zeros((60, 60), complex))
    assert fr.decode(Kind.CHANNEL_STATE, fr.encode(ok), dims=dims).h_ul.shape == (60, 50)
    for f in (fr.UplinkBatch("r", 0, 0, "a", 0, np.arange(50), np.ones((50, 6), complex)),
              fr.PoseBatch("r", 0, 0, "a", 0, np.arange(50), np.ones((50, 6)), np.ones((50, 6)), np.ones((50, 3))),
              fr.DlTxBatch("r", 0, 0, "bs", 0, np.ones((60, 3), complex), np.ones(3, complex)),
              fr.BsRxBatch("r", 0, 0, "air", 0, np.arange(6), np.ones((60, 6), complex))):
        assert fr.decode(f.KIND, fr.encode(f), dims=dims) is not None


def test_control_config_checked_with_the_scenario_rules():
    from isac_ota.config import check_emulation_change
    sc = _small()
    assert check_emulation_change(sc, {"ul_loss": 0.2, "links": {"dl/1": {"loss": 1}}}) == \
        {"ul_loss": 0.2, "links": {"dl/1": {"loss": 1.0}}}
    for bad, needle in (({"ul_loss": 7}, "out of range"), ({"links": {"dl/0": {"loss": "x"}}}, "finite number"),
                        ({"links": {"dl/9": {"loss": 1}}}, "names UAV 9"), ({"periods": 1}, "cannot change periods"),
                        ({}, "non-empty")):
        with pytest.raises(ConfigError, match=needle):
            check_emulation_change(sc, bad)


def test_control_config_only_from_the_launcher():
    from isac_ota.protocol.frames import Command, Control
    from isac_ota.runtime.loop import ProcessLoop
    applied = []
    loop = ProcessLoop(bus=None, core=None, on_config=applied.append)
    loop._control(Control("r", 0, 0, "agent-0-9", 0, Command.CONFIG, 0, {"ul_loss": 1, "dl_loss": 1}), 0.0)
    assert applied == [] and loop.config_rejected == 1
    loop._control(Control("r", 0, 0, "launcher", 0, Command.CONFIG, 0, {"ul_loss": 0.1}), 0.0)
    assert applied == [{"ul_loss": 0.1}]


# -- nothing lost in silence ---------------------------------------------------------------------------

def test_recorder_write_error_said_at_once(tmp_path):
    """ENOSPC in the writer thread (injected): the recorder says so at once, as a LOG frame on the
    run (and stderr), and counts every later frame as not recorded (was: the writer thread died at
    the first error, the liveliness token stayed up, the error appeared only at the end)."""
    import errno
    import threading
    import time

    import zenoh

    from isac_ota.protocol import keys
    from isac_ota.protocol.frames import UplinkTx, decode, encode
    from isac_ota.recorder.recorder import Recorder
    from zenoh_helpers import free_port, zconf

    ep = f"tcp/127.0.0.1:{free_port()}"
    pub = zenoh.open(zconf(listen=ep))
    sub = zenoh.open(zconf(connect=ep))
    logs, got = [], threading.Event()

    def on_log(sample):
        logs.append(decode(str(sample.key_expr), sample.payload.to_bytes()))
        got.set()

    watcher = pub.declare_subscriber(keys.log("r", "recorder"), on_log)
    rec = Recorder(sub, "r", str(tmp_path / "x.mcap"), flush_interval=0.05).start()
    try:
        time.sleep(1.0)
        calls = [0]
        real = rec._writer.add_message

        def add_message(**kw):
            calls[0] += 1
            if calls[0] > 20:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(**kw)

        rec._writer.add_message = add_message
        for i in range(100):
            pub.put(keys.ul_tx("r", 0), encode(UplinkTx("r", i, 0, "agent-0", 1, 1j, 0)))
        assert got.wait(10.0), "no LOG frame"
        assert "recorder: cannot write" in logs[0].message and "No space left" in logs[0].message
        assert rec.write_error and "No space left" in rec.write_error
        t_end = time.time() + 10
        while rec.messages + rec.not_recorded < 100 and time.time() < t_end:
            time.sleep(0.05)
        assert rec.messages == 20 and rec.not_recorded >= 80   # 80 frames (+ its own LOG frame)
    finally:
        rec.close()
        watcher.undeclare()
        sub.close()
        pub.close()
    assert rec.summary()["not_recorded"] in (80, 81)


def test_analyze_flags_an_incomplete_run(tmp_path, capsys):
    """`analyze` says 'N periods, 0 lost' only of a whole run: a log with periods missing against K,
    a process's final DIAG missing, or no footer is flagged and exits 1 (was: '0 lost', exit 0,
    of a log whose periods 0-114 were overwritten)."""
    from deploy.cli import main
    from deploy.synth import LogWriter, synth_run
    from isac_ota.mcaplog.read import LogReader

    sc = _small(**{"swarm.periods": 30})
    whole = tmp_path / "whole.mcap"
    synth_run(sc, whole, "r", agents_per_process=2)
    assert main(["analyze", str(whole), "--out", str(tmp_path / "a0"), "--no-plots"]) == 0
    assert "INCOMPLETE" not in capsys.readouterr().out

    def rewrite(path, keep, footer=True):
        w = LogWriter(path, "r", sc.to_dict())
        for m in LogReader(whole):
            if keep(m):
                w.write_raw(m.key, m.data, m.log_time_ns, m.publish_time_ns)
        if footer:
            w.close()
        else:
            w.writer.flush() if hasattr(w.writer, "flush") else None
            w._fh.flush()
        return path

    cases = {
        "periods": (lambda m: m.frame.period >= 10 or m.kind not in (Kind.POSE, Kind.DIAG), True,
                    "10 of 30 periods without every UAV's POSE"),
        "finals": (lambda m: not (m.kind == Kind.DIAG and m.frame.sender == "bs" and m.frame.extra.get("final")), True,
                   "no final DIAG from bs"),
        "footer": (lambda m: True, False, "no footer"),
    }
    for name, (keep, footer, needle) in cases.items():
        p = rewrite(tmp_path / f"{name}.mcap", keep, footer)
        rc = main(["analyze", str(p), "--out", str(tmp_path / name), "--no-plots"])
        cap = capsys.readouterr()
        assert rc == 1, (name, cap.err)
        assert needle in cap.err and "INCOMPLETE" in cap.out, (name, cap.err, cap.out)
        s = json.load(open(tmp_path / name / "summary.json"))
        assert s["completeness"]["complete"] is False


def test_realtime_air_drops_a_frozen_backlog_counted():
    """The channel emulator SIGSTOPped in real time works off its inbox after SIGCONT: frames of periods whose
    downlink closed by the schedule before they came are counted ``stale`` and open no period (was:
    every backlog period drew its channel and sent a CHANNEL_STATE nobody waited for, while the live
    periods missed); a frame of the live period still opens it."""
    from channel_emulator.core import ChannelEmulatorCore
    from isac_ota.protocol.schema import Kind

    sc = _small(**{"emulation.clock": "realtime", "swarm.periods": 600})
    air = ChannelEmulatorCore(sc, "r")
    dt = sc.swarm.dt
    air.start(0.0, 100.0, {"roster": {"agent-0-3": [0, 3]}})
    now = 100.0 + 150.5 * dt   # resumed 3 s into the run: period 150 is live
    for k in range(140, 150):
        assert air.on_frame(_pose_batch(k, [0, 1, 2, 3], "agent-0-3"), now) == []
    assert air.stats["stale"] == 10 and not air.periods
    out = air.on_frame(_pose_batch(150, [0, 1, 2, 3], "agent-0-3"), now)
    assert [f.KIND for _, f in out] == [Kind.CHANNEL_STATE] and list(air.periods) == [150]
    assert air.stats["stale"] == 10


def test_lockstep_frozen_agent_costs_the_others_no_period():
    """Lockstep, one agent process frozen (SIGSTOP) for 3 s with phase_timeout 0.5 s: the channel emulator closes
    each uplink without it at its timeout, and the BS and the other agent must wait for that close
    (was: the BS opened each period before the channel emulator and timed out a few ms before the channel emulator's forced
    close, sent its downlink blind, and the channel emulator, not having drawn that period's channels, dropped the
    whole period: no control for any UAV in ~13 periods of 600, the healthy agent's too, and the
    BS late for ~20 periods after the freeze; tests/test_faults_e2e.py's SIGSTOP case)."""
    sc = _small(**{"swarm.periods": 60, "emulation.phase_timeout_s": 0.5})
    have, air, bs, agents = _run_cores(sc, [(0, 1), (2, 3)], freeze=(1, 20, 3.0))
    healthy, frozen = agents
    assert air.stats["dl_without_channel"] == 0, air.stats
    assert air.stats["periods_ul"] == air.stats["periods_dl"] == 60, air.stats
    # the healthy agent applied control in every period, its deadline never ran out
    assert healthy.stats["controlled"] == 2 * 60 and healthy.stats["deadline_misses"] == 0, healthy.stats
    # the frozen one's uplink is missing in the periods of its freeze (each a phase timeout at the
    # air: 2 UAVs x 6 slots a period), its backlog is late, and it is back in step after
    missing = air.stats["ul_missing"]
    assert missing % 12 == 0 and 3 <= missing // 12 <= 8 and air.stats["late"] >= missing, air.stats
    assert frozen.stats["periods"] == 60 and frozen.stats["deadline_misses"] == 0, frozen.stats
    assert bs.stats["deadline_misses"] == 0, bs.stats
    assert all(a.done for a in agents)


def test_realtime_agent_behind_schedule_skips_to_the_live_period():
    """A real-time agent that comes back 3 s late (SIGSTOP, a starved CPU) skips the periods whose
    apply time passed, each counted (deadline miss, its 3 samples per UAV lost, a DIAG saying
    'skipped'), and its in-process vehicles step through them; its next uplink is for the live
    period.  Was: it worked off every missed period one by one, each late, and never caught up
    (the default real-time stack ran 50-130 periods behind the wall clock, issue 14)."""
    from isac_ota.protocol.schema import Kind
    from uav_agent.agent import AgentCore
    from uav_agent.vehicles.integrator import IntegratorVehicle
    from isac_ota.reference import initial_state

    sc = _small(**{"emulation.clock": "realtime", "swarm.periods": 600})
    dt = sc.swarm.dt
    x0 = initial_state(sc)
    veh = {n: IntegratorVehicle(x0[n], dt) for n in (0, 1)}
    steps = {0: 0, 1: 0}
    for n, v in veh.items():
        v.step = (lambda orig, n: (lambda d=None: (steps.__setitem__(n, steps[n] + 1), orig(d))))(v.step, n)
    a = AgentCore(sc, "r", [0, 1], veh, "agent-0-1")
    t0 = 100.0
    a.start(t0 - 0.01, t0, {})
    out = a.poll(t0)                      # period 0 begins on time
    assert any(f.KIND == Kind.UPLINK_BATCH and f.period == 0 for _, f in out)
    now = t0 + 150.5 * dt                 # frozen since: period 150 is live, its apply (0.97) ahead
    out = a.poll(now)                     # period 0's deadline passed: applied as lost, 1..149 skipped
    diags = [f for _, f in out if f.KIND == Kind.DIAG]
    assert [f.period for f in diags] == list(range(150))
    assert all(f.deadline_miss for f in diags) and all(f.extra.get("skipped") for f in diags[1:])
    ul = [f for _, f in out if f.KIND == Kind.UPLINK_BATCH]
    assert [f.period for f in ul] == [150]      # the live period's uplink, nothing for the skipped ones
    assert a.stats["skipped"] == 149 and a.stats["deadline_misses"] == 150
    assert a.stats["dl_lost"] == 150 * 2 * 3 and a.stats["periods"] == 150
    assert steps == {0: 150, 1: 150}            # the vehicles lived through every period
    # on time again: the next period runs normally (its uplink at its start, no skip)
    out = a.poll(t0 + 150.99 * dt)
    assert a.stats["skipped"] == 149
