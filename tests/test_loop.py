"""The process loop (isac_ota/runtime/loop.py) around a fake bus and a fake core: every frame it
decodes is handled, even when frames keep arriving for many more drains than one turn allows."""
from __future__ import annotations

import queue
import threading
import types

from isac_ota.protocol.frames import Command, Control
from isac_ota.protocol.schema import Kind
from isac_ota.runtime.loop import ProcessLoop


class FakeBus:
    """The part of ``Bus`` the loop uses: an inbox of (already decoded) frames, drain, put."""

    def __init__(self):
        self.inbox: queue.Queue = queue.Queue()
        self.received = 0
        self.sent: list = []

    def drain(self, timeout: float, limit: int = 100000):
        out = []
        try:
            out.append(self.inbox.get(timeout=max(0.0, timeout)))
        except queue.Empty:
            return out
        while len(out) < limit:
            try:
                out.append(self.inbox.get_nowait())
            except queue.Empty:
                break
        self.received += len(out)
        return out

    def put(self, frame) -> None:
        self.sent.append(frame)


def pose(i: int):
    return types.SimpleNamespace(KIND=Kind.POSE, period=i, slot=0)


class ChainCore:
    """Each frame handled brings the next one into the inbox (as frames that come in while the channel emulator
    draws a channel do), so the loop sees ``n`` drains in a row with one frame each; a STOP follows
    the last.  Records the order of frames and polls."""

    started = True
    done = False

    def __init__(self, bus: FakeBus, n: int):
        self.bus, self.n = bus, n
        self.events: list = []

    def start(self, now, t0=None):
        return []

    def on_frame(self, f, now):
        self.events.append(("frame", f.period))
        nxt = f.period + 1
        self.bus.inbox.put(pose(nxt) if nxt < self.n else Control("run", 0, 0, "launcher", 0, Command.STOP))
        return []

    def poll(self, now):
        self.events.append(("poll", None))
        return []

    def next_deadline(self):
        return None


def run_loop(loop: ProcessLoop) -> int:
    rc = []
    th = threading.Thread(target=lambda: rc.append(loop.run()), daemon=True)   # no signal handlers
    th.start()
    th.join(10.0)
    assert not th.is_alive(), "the loop did not stop"
    return rc[0]


def test_frames_beyond_the_drain_bound_are_handled_not_dropped():
    n = 5 * ProcessLoop.MAX_ROUNDS + 3   # far more back-to-back drains than one turn handles
    bus = FakeBus()
    core = ChainCore(bus, n)
    loop = ProcessLoop(bus, core, idle_exit_s=0.0)
    bus.inbox.put(pose(0))
    assert run_loop(loop) == 0
    assert loop.stopped_by == "STOP"
    handled = [k for what, k in core.events if what == "frame"]
    assert handled == list(range(n))             # every POSE, in order, none lost at a round boundary
    assert loop.handled == bus.received == n + 1   # + the STOP
    # the bound still holds: the deadlines are polled between turns of a flood
    first_poll = core.events.index(("poll", None))
    assert first_poll == ProcessLoop.MAX_ROUNDS


def test_a_batch_of_queued_frames_is_handled_whole():
    bus = FakeBus()

    class Sink(ChainCore):
        def on_frame(self, f, now):
            self.events.append(("frame", f.period))
            return []

    core = Sink(bus, 0)
    for i in range(1000):
        bus.inbox.put(pose(i))
    bus.inbox.put(Control("run", 0, 0, "launcher", 0, Command.STOP))
    loop = ProcessLoop(bus, core, idle_exit_s=0.0)
    assert run_loop(loop) == 0
    assert [k for what, k in core.events if what == "frame"] == list(range(1000))
    assert loop.handled == bus.received == 1001


# ------------------------------------------------------------------------------ start-up route check

def test_route_check_waits_for_every_process_on_the_run_keys():
    """``wait_routes`` returns only once every process hears every other on the run's keys, and
    names the missing routes when one never joins (liveliness alone would have passed)."""
    import pytest

    from deploy.launch import wait_routes
    from isac_ota.config import Scenario
    from isac_ota.runtime.bus import LOOPBACK, Bus, free_port

    sc = Scenario().with_overrides({"swarm.uavs": 2})
    hub = f"tcp/{LOOPBACK}:{free_port()}"
    launcher = Bus(sc, "rt", "launcher", listen=hub)
    a = Bus(sc, "rt", "air", listen=f"tcp/{LOOPBACK}:0", connect=hub)
    b = Bus(sc, "rt", "bs", listen=f"tcp/{LOOPBACK}:0", connect=hub)
    try:
        a.alive("air", "air")   # joins the check; b has not yet
        with pytest.raises(RuntimeError, match="bs"):
            wait_routes(launcher, {"air", "bs"}, timeout=1.0)
        b.alive("bs", "bs")
        assert wait_routes(launcher, {"air", "bs"}, timeout=10.0) < 10.0
    finally:
        for bus in (b, a, launcher):
            bus.close()


# ------------------------------------------------------------------------------ per-kind latency

def test_latency_report_splits_transport_from_inbox_wait():
    """The final DIAG's ``extra.latency``: transport = callback time - the frame's t_send_ns, inbox wait =
    decode time - callback time, per kind received; a frame without t_send_ns adds no transport."""
    import time

    from isac_ota.config import Scenario
    from isac_ota.protocol import encode, keys
    from isac_ota.runtime.bus import LOOPBACK, Bus

    bus = Bus(Scenario(), "rt", "bs", listen=f"tcp/{LOOPBACK}:0")
    try:
        now = time.time_ns()
        sent = Control("rt", 0, 0, "launcher", now - 30_000_000, Command.STOP)
        key = keys.key_for(sent, bus.prefix, "all")
        assert bus.decode(key, encode(sent), now - 10_000_000) is not None   # 20 ms on the wire, 10 ms queued
        unstamped = Control("rt", 0, 0, "launcher", 0, Command.STOP)
        assert bus.decode(key, encode(unstamped), time.time_ns()) is not None
        rep = bus.latency_report()["CONTROL"]
        assert rep["n"] == 2
        assert 9.9 <= rep["transport_ms"] <= 10.1           # (20 + 0) / 2
        assert 19.9 <= rep["transport_max_ms"] <= 20.1
        assert 5.0 <= rep["wait_ms"] <= 8.0                 # (10 + ~0) / 2
        assert 10.0 <= rep["wait_max_ms"] <= 13.0
    finally:
        bus.close()


def test_idle_work_runs_after_the_turns_frames_are_sent_and_never_stops_the_loop():
    # ProcessLoop calls core.idle(now) after each turn's flush (the channel emulator draws the next period's
    # channels there): the frames a turn produced are already out when it runs; a failing idle is counted
    bus = FakeBus()

    class IdleCore(ChainCore):
        def __init__(self, bus, n):
            super().__init__(bus, n)
            self.seen_sent: list = []

        def on_frame(self, f, now):
            super().on_frame(f, now)
            return [(now, types.SimpleNamespace(KIND=Kind.DIAG, period=f.period, t_send_ns=0))]

        def idle(self, now):
            self.seen_sent.append(len(bus.sent))
            if len(self.seen_sent) == 1:
                raise RuntimeError("boom")

    core = IdleCore(bus, 2 * ProcessLoop.MAX_ROUNDS + 3)   # at least three turns
    loop = ProcessLoop(bus, core, idle_exit_s=0.0)
    bus.inbox.put(pose(0))
    assert run_loop(loop) == 0 and loop.stopped_by == "STOP"
    assert core.seen_sent and core.seen_sent[0] >= 1        # the first turn's DIAG went out before idle
    assert len(core.seen_sent) >= 3 and core.seen_sent == sorted(core.seen_sent)   # on after the failure
    assert loop.errors == 1
