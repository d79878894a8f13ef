"""`isac-ota start`'s collection loop (deploy/coordinator.py ``collect``) on a fake bus and a fake clock:
never silent after START.  Issue 15: a router-host restart run's coordinator log ended at "START sent"
and said nothing more (no outage, no reason to stop), so nobody could tell what it waited for."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from deploy.coordinator import Outages, Terminated, Watchdog, _term_raises, collect, waiting_for
from deploy.launch import Collector
from isac_ota.config import Scenario
from isac_ota.protocol.frames import Command, Control, Diag, Pose

N, K = 4, 20
SC = {"swarm.uavs": N, "swarm.periods": K, "downlink.mode": "ideal", "vehicle.backend": "integrator", "seed": 3}
EXPECTED = {"air/air", "bs/bs", "agent/agent-0-3"}
ROSTER = {"agent-0-3": [0, 3]}


class FakeBus:
    """drain() advances the fake clock by its timeout and hands out what ``feed`` queued for that time;
    no liveliness query, no session: a loop that asked Zenoh which roles live would fail here."""

    def __init__(self):
        self.t = 1000.0
        self.put_frames: list = []
        self.feed: list = []   # (time, frame), in time order
        self.cost_s = 0.0      # fake time one frame's decode takes
        self.jumps: list = []  # (at, seconds): a drain that returns that much late

    def clock(self) -> float:
        return self.t

    def drain(self, timeout: float, limit: int = 100000):   # Bus.drain's signature and default bound
        self.t += timeout
        if self.jumps and self.t >= self.jumps[0][0]:   # this process not scheduled for that long
            self.t += self.jumps.pop(0)[1]
        n = 0
        while n < len(self.feed) and n < limit and self.feed[n][0] <= self.t:
            n += 1
        due, self.feed = self.feed[:n], self.feed[n:]
        self.t += self.cost_s * n   # decoding takes time
        return [f for _, f in due]

    def put(self, frame):
        self.put_frames.append(frame)


def _start():
    return Control("r1", 0, 0, "launcher", 0, Command.START, K - 1, {"t0_ns": 0, "roster": ROSTER})


def _pose(k: int, n: int):
    return Pose("r1", k, 0, "agent-0-3", 0, n, np.zeros(6), np.zeros(6))


def _setup(alive):
    bus = FakeBus()
    col = Collector(Scenario().with_overrides(SC), ROSTER)
    return bus, col, Outages(bus, "r1", EXPECTED, alive)


def test_no_pose_after_start_is_said_and_ends_the_run_naming_the_gone_roles():
    """START sent, no POSE ever comes (the agents never got it), the channel emulator's token is gone: START is
    repeated every second, every 15 s one line says which UAVs' period-0 POSE is missing and which
    role is gone, and after the stall timeout the run ends with that reason - from the subscriber's
    view of the tokens, without a Zenoh query (FakeBus has none)."""
    alive = EXPECTED - {"air/air"}
    bus, col, outages = _setup(alive)
    said: list = []
    with pytest.raises(RuntimeError) as exc:
        collect(bus, col, _start(), outages, EXPECTED, alive, K, 60.0, clock=bus.clock, say=said.append)
    msg = str(exc.value)
    assert msg.startswith("no progress for 60 s (no POSE of period 0 from UAVs 0-3 yet, START sent "), msg
    assert "gone: ['air/air'] (their host stopped or lost the router)" in msg
    starts = [f for f in bus.put_frames if isinstance(f, Control) and f.command == Command.START]
    assert 55 <= len(starts) <= 61, len(starts)   # about once a second
    assert len(said) == 3 and all("no POSE of period 0 from UAVs 0-3 yet" in m and "air/air" in m for m in said), said
    assert said[0].startswith("waiting 15 s for a new period")


def test_a_run_that_stops_progressing_says_where_it_stands():
    """Periods 0-2 complete, then nothing: START is no longer repeated once every UAV began, the status
    line names the last complete period and the UAVs whose next POSE is missing; the run ends on the
    stall timeout (no control reached a UAV: no agent DIAG here)."""
    alive = set(EXPECTED)
    bus, col, outages = _setup(alive)
    bus.feed = [(1001.5 + 0.5 * k, _pose(k, n)) for k in range(3) for n in range(N)]
    bus.feed.append((1003.5, _pose(3, 1)))
    said: list = []
    with pytest.raises(RuntimeError, match=r"no period with control reaching a UAV for 30 s \(the BS at period -1, "
                                           r"the agents at 2, of 20\)"):
        collect(bus, col, _start(), outages, EXPECTED, alive, K, 30.0, status_s=10.0, clock=bus.clock,
                say=said.append)
    starts = [f for f in bus.put_frames if isinstance(f, Control) and f.command == Command.START]
    assert len(starts) == 1   # repeated once (at 1001 s), not after period 0's POSEs were all in (1001.5 s)
    assert said and all("period 2 of 20 complete" in m and "period 3 lacks the POSEs of UAVs 0, 2-3" in m
                        for m in said), said


def test_waiting_for_names_ranges():
    col = Collector(Scenario().with_overrides({**SC, "swarm.uavs": 8}), None)
    col.have[0, [0, 1, 2, 6]] = True
    assert waiting_for(col, K, [], 3) == "no POSE of period 0 from UAVs 3-5, 7 yet, START sent 3 times"


def test_a_stuck_loop_prints_every_threads_stack(tmp_path):
    """The watchdog: a loop that does not come back within its bound gets every thread's stack written
    (here the test's own frame), instead of a log that just stops."""
    path = tmp_path / "stacks.txt"
    with open(path, "w") as fh:
        w = Watchdog(0.3, file=fh)
        try:
            time.sleep(0.8)   # "stuck": no pet
        finally:
            w.close()
    text = path.read_text()
    assert "Timeout (0:00:00.300000)!" in text and "test_a_stuck_loop_prints_every_threads_stack" in text, text
    with open(path, "w") as fh:   # petted often enough: nothing
        w = Watchdog(0.5, file=fh)
        try:
            for _ in range(8):
                time.sleep(0.1)
                w.pet(force=True)
        finally:
            w.close()
    assert path.read_text() == ""


def test_sigterm_stops_the_run_with_a_reason():
    """SIGTERM used to end `start` silently (the default action): it now unwinds like Ctrl-C, so the
    coordinator sends STOP and says why it stopped."""
    old = signal.getsignal(signal.SIGTERM)
    try:
        _term_raises()
        with pytest.raises(Terminated, match="SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
    finally:
        signal.signal(signal.SIGTERM, old)


def test_a_backlog_of_frames_does_not_hold_back_the_outage_check():
    """5000 frames queued at once (a coordinator starved of CPU, a burst after a reconnect), 1 ms each
    to decode, and the channel emulator's token gone: the outage is said within a turn of the loop's bounded drain,
    not after the whole backlog (5 s: with Bus.drain's 100000 bound one turn decoded everything first,
    and a starved coordinator said nothing after "START sent")."""
    alive = EXPECTED - {"air/air"}
    bus, col, _ = _setup(alive)
    seen: list = []

    class Watch(Outages):
        def check(self, k, col=None):
            if self.gone:
                seen.append(bus.t)
            super().check(k, col)

    outages = Watch(bus, "r1", EXPECTED, alive)
    bus.cost_s = 0.001
    bus.feed = [(1000.0, _pose(1 + i // N, i % N)) for i in range(5000)]
    with pytest.raises(RuntimeError):
        collect(bus, col, _start(), outages, EXPECTED, alive, K, 20.0, clock=bus.clock, say=lambda m: None)
    assert "air/air" in outages.gone
    assert seen and seen[0] - 1000.0 < 1.5, seen[:3]   # the second check: after at most 2 bounded turns


def test_a_process_not_scheduled_for_longer_than_the_stall_timeout_is_not_a_stall():
    """Every process of the run frozen 70 s at once (measured in this VM's loop: 25-66 s, the tests'
    processes run SCHED_IDLE beside benchmarks): the coordinator's 50 ms wait returns 70 s late.  That
    is not 70 s without progress or control (it ended such a run: "no period with control reaching a
    UAV for 60 s", exit 1); the freeze is said and left out, and the stall bound still holds after it."""
    alive = set(EXPECTED)
    bus, col, outages = _setup(alive)
    feed = []
    for k in range(12):
        t = 1000.5 + 0.5 * k + (71.0 if k >= 6 else 0.0)   # the roles send again 1 s after the wake
        feed += [(t, _pose(k, n)) for n in range(N)]
        feed.append((t, Diag("r1", k, 0, "agent-0-3", 0, extra={"uavs": [0, 3]})))
    bus.feed = sorted(feed, key=lambda x: x[0])
    bus.jumps = [(1003.6, 70.0)]
    said: list = []
    with pytest.raises(RuntimeError, match=r"for 60 s \(the BS at period -1, the agents at 11, of 20\)"):
        collect(bus, col, _start(), outages, EXPECTED, alive, K, 60.0, clock=bus.clock, say=said.append)
    assert col.progress() == 11
    assert bus.t > 1077.0 + 60.0, bus.t   # the bound counted from the last progress after the freeze
    frozen = [m for m in said if "not scheduled for 70 s" in m]
    assert len(frozen) == 1, said


@pytest.mark.parametrize("roster", [ROSTER, {"agent-0-1": [0, 1], "agent-2-3": [2, 3]}, None])
def test_collector_takes_a_pose_batch_as_its_poses_one_by_one(roster):
    """A POSE_BATCH row by row as the equivalent POSEs: the roster's foreign rows counted and dropped,
    a period's first pose of a UAV kept (a repeat ignored), out-of-range periods ignored, and the
    return value (the period now complete) the same."""
    from isac_ota.protocol.frames import PoseBatch

    rng = np.random.default_rng(2)
    sc = Scenario().with_overrides(SC)
    batches = []
    for k in (0, 0, 1, 1, K, K + 3):
        for sender in ("agent-0-3", "agent-0-1", "agent-2-3", "intruder"):
            uavs = np.sort(rng.choice(N, size=rng.integers(1, N + 1), replace=False))
            batches.append(PoseBatch("r1", k, 0, sender, 0, uavs, rng.normal(size=(len(uavs), 6)),
                                     rng.normal(size=(len(uavs), 6)), None))
    a, b = Collector(sc, roster), Collector(sc, roster)
    for f in batches:
        done_a = a.add(f)
        done_b = False
        for p in f.poses():
            done_b = b.add(p) or done_b
        assert done_a == done_b
    assert a.rejected_roster == b.rejected_roster and (roster is None or a.rejected_roster > 0)
    assert np.array_equal(a.have, b.have) and np.array_equal(a.states, b.states, equal_nan=True)
