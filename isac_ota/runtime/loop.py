"""The process loop every role runs around its pure core (``ProcessLoop``), and its timing."""
from __future__ import annotations

import logging
import time

from isac_ota.runtime.bus import Bus

log = logging.getLogger("isac_ota.bus")

CONFIG_SENDER = "launcher"   # the only sender whose CONTROL CONFIG a role applies (not authenticated:
                             # with message signing, the launcher's key)


def quiet_gc() -> None:
    """Keep the cyclic GC off the period: collect once, then freeze everything alive (the imports,
    the scenario, the cores: tens of thousands of objects that a full collection would traverse,
    10 ms alone and several times that on a loaded 2-core machine, every ~25 periods) into the
    permanent generation, and make full collections rare.  The loops allocate few cycles."""
    import gc

    gc.collect()
    gc.freeze()
    g0, g1, _ = gc.get_threshold()
    gc.set_threshold(max(g0, 5000), g1, 1000)


class LoopTiming:
    """Per-phase time of a process loop (perf_counter): count, total and max per phase (frame kind
    handled, poll, flush), plus the longest stalls (a phase > 5 ms, or a wake-up > 2 ms late) with
    their wall time, for the final DIAG (``extra.loop``)."""

    STALL_S = 0.005

    def __init__(self, keep: int = 20):
        self.phases: dict[str, list] = {}
        self.stalls: list = []
        self.keep = keep

    def add(self, phase: str, dt: float, at: float) -> None:
        v = self.phases.get(phase)
        if v is None:
            v = self.phases[phase] = [0, 0.0, 0.0]
        v[0] += 1
        v[1] += dt
        if dt > v[2]:
            v[2] = dt
        if dt > self.STALL_S:
            self.event(phase, at, dt)

    def event(self, phase: str, at: float, dt: float) -> None:
        self.stalls.append((dt, at, phase))
        if len(self.stalls) > 4 * self.keep:
            self.stalls = sorted(self.stalls, reverse=True)[: self.keep]
        v = self.phases.setdefault("stalls_" + phase, [0, 0.0, 0.0])
        v[0] += 1
        v[1] += dt
        v[2] = max(v[2], dt)

    def report(self) -> dict:
        ph = {k: {"n": n, "total_ms": round(1e3 * t, 2), "mean_ms": round(1e3 * t / max(n, 1), 4),
                  "max_ms": round(1e3 * m, 2)} for k, (n, t, m) in sorted(self.phases.items())}
        top = sorted(self.stalls, reverse=True)[: self.keep]
        return {"phases": ph, "stalls": [[round(at, 4), p, round(1e3 * dt, 2)] for dt, at, p in top]}


class ProcessLoop:
    """Single-threaded loop: decode inbox frames -> core.on_frame; core.poll on deadlines; publish
    the core's (due, frame) outputs in (due, insertion) order.  CONTROL frames: START (config
    ``t0_ns`` for the realtime schedule), STOP (exit), CONFIG (``on_config(dict)``).

    ``core`` provides start(now, t0, config), on_frame(f, now), poll(now), next_deadline(), done
    (config: the START's, e.g. the roster and, for a late joiner, the period ``k`` the run is at) and,
    optionally, idle(now): work off the critical path, run after each turn's frames are sent.
    The loop exits on STOP, on SIGTERM/SIGINT, or ``idle_exit_s`` after the core is done
    without a STOP (so an orphaned process never lingers)."""

    MAX_ROUNDS = 16   # drains handled back to back before the deadlines get their turn

    def __init__(self, bus: Bus, core, *, on_config=None, idle_exit_s: float = 60.0,
                 start_timeout_s: float = 600.0):

        self.bus = bus
        self.core = core
        self.on_config = on_config
        self.idle_exit_s = idle_exit_s
        self.start_timeout_s = start_timeout_s
        self.heap: list = []
        self._seq = 0
        self.stop = False
        self.stopped_by = ""
        self.errors = 0
        self.handled = 0   # decoded frames handed to the core (or CONTROL): = bus.received at the end
        self.got_start = False
        self.config_rejected = 0   # CONTROL CONFIG frames refused (bad values, or not from the launcher)
        self.timing = LoopTiming()

    def _push(self, outs) -> None:
        import heapq

        for due, frame in outs:
            self._seq += 1
            heapq.heappush(self.heap, (due, self._seq, frame))

    def _flush(self, now: float) -> None:
        import heapq

        while self.heap and self.heap[0][0] <= now:
            _, _, frame = heapq.heappop(self.heap)
            frame.t_send_ns = time.time_ns()
            self.bus.put(frame)

    def _ask_start(self, now: float) -> None:
        """The run's START from the launcher's ``start`` queryable (docs/protocol.md), if it was sent
        already: what a role (re)started mid-run needs (t0, roster, the period the run is at)."""
        ask = getattr(self.bus, "request_start", None)
        if ask is None:
            return
        try:
            f = ask()
        except Exception:   # noqa: BLE001 - no launcher (a role started alone): wait for START
            log.debug("START request failed", exc_info=True)
            return
        if f is not None:
            log.warning("joined a running run: START (period %s) from the launcher", (f.config or {}).get("k"))
            self._control(f, now)

    def _control(self, f, now: float) -> None:
        from isac_ota.protocol.frames import Command

        if f.command == Command.START:
            if self.got_start:   # the broadcast repeats; a late joiner may hear both
                return
            self.got_start = True
            t0 = None
            if f.config and "t0_ns" in f.config:
                t0 = float(f.config["t0_ns"]) / 1e9
            self._push(self.core.start(now, t0, f.config or {}))
        elif f.command == Command.STOP:
            self.stop = True
            self.stopped_by = "STOP"
        elif f.command == Command.CONFIG and self.on_config is not None and f.config:
            if f.sender != CONFIG_SENDER:   # run-time changes come from the run's launcher only
                log.warning("CONFIG from %r rejected (only %r changes a run)", f.sender, CONFIG_SENDER)
                self.config_rejected += 1
                return
            try:
                self.on_config(f.config)
            except Exception as exc:  # a bad run-time change must not kill the process
                log.warning("CONFIG rejected: %s", exc)
                self.config_rejected += 1

    def run(self) -> int:
        import signal

        def _sig(signum, frame):
            self.stop = True
            self.stopped_by = signal.Signals(signum).name

        for s in (signal.SIGTERM, signal.SIGINT):
            try:
                signal.signal(s, _sig)
            except ValueError:  # not the main thread (tests)
                pass

        from isac_ota.runtime.role import launcher_gone

        t_begin = time.time()
        done_at = None
        next_parent_check = t_begin + 1.0
        idle = getattr(self.core, "idle", None)   # optional: work off the critical path (ChannelEmulatorCore.idle)
        tm = self.timing
        self._ask_start(time.time())   # a late joiner (a restarted role) gets the run's START now
        next_ask = t_begin + 2.0
        quiet_gc()
        while not self.stop:
            now = time.time()
            if now >= next_parent_check:   # orphaned (the launcher was killed): stop
                next_parent_check = now + 1.0
                if launcher_gone():   # a launcher's child only: a role started alone has none
                    self.stopped_by = "orphaned"
                    break
            wake = now + 0.05
            d = self.core.next_deadline()
            if d is not None:
                wake = min(wake, d)
            if self.heap:
                wake = min(wake, self.heap[0][0])
            frames = self.bus.drain(max(0.0, wake - now))
            t_in = time.time()
            if not frames and wake >= now and t_in - wake > 0.002:   # woke up late: the OS did not schedule us
                tm.event("oversleep", wake, t_in - wake)
            rounds = 0
            while frames:
                rounds += 1
                self._handle(frames)
                # frames that came in while these were handled (e.g. during the channel emulator's
                # channel draw) arrived before the deadline poll() is about to enforce: handle them
                # first, but at most MAX_ROUNDS drains (a flood must not starve the deadlines); what
                # is still queued then stays in the inbox, undecoded, for the next turn
                if rounds >= self.MAX_ROUNDS or self.bus.inbox.empty():
                    break
                frames = self.bus.drain(0.0)
            now = time.time()
            c0 = time.perf_counter()
            self._push(self.core.poll(now))
            c1 = time.perf_counter()
            self._flush(now)
            c2 = time.perf_counter()
            tm.add("poll", c1 - c0, now)
            tm.add("flush", c2 - c1, now)
            if idle is not None:   # the core's work off the critical path, after this turn's frames are out
                try:
                    idle(now)
                except Exception:   # noqa: BLE001 - counted and logged; the loop goes on
                    self.errors += 1
                    log.exception("idle work failed")
                tm.add("idle", time.perf_counter() - c2, now)
            if self.core.done and not self.heap:
                done_at = done_at or now
                if now - done_at > self.idle_exit_s:
                    self.stopped_by = "idle"
                    break
            if not self.got_start and now >= next_ask:
                next_ask = now + 2.0
                self._ask_start(now)
            if not getattr(self.core, "started", True) and now - t_begin > self.start_timeout_s:
                self.stopped_by = "no START"
                return 3
        self._flush(float("inf"))
        return 0

    def _handle(self, frames) -> None:
        from isac_ota.protocol.schema import Kind

        tm = self.timing
        for f in frames:
            self.handled += 1
            now = time.time()
            c0 = time.perf_counter()
            try:
                if f.KIND == Kind.CONTROL:
                    self._control(f, now)
                else:
                    self._push(self.core.on_frame(f, now))
            except Exception:
                self.errors += 1
                log.exception("frame %s period %s slot %s failed", f.KIND.name, f.period, f.slot)
            c1 = time.perf_counter()
            self._flush(now)
            tm.add(f.KIND.name, c1 - c0, now)
            tm.add("flush", time.perf_counter() - c1, now)
