"""The one Zenoh session helper every process uses.

``make_config`` turns ``Scenario.emulation`` (plus --listen/--connect overrides) into a
``zenoh.Config``: peer mode (or client), multicast scouting OFF, explicit endpoints.  For local
runs the launcher listens on ``tcp/127.0.0.1:<free port>`` and every child connects to it and
listens on ``tcp/127.0.0.1:0``; gossip scouting then meshes the peers directly.

``Bus`` wraps a session for a process loop: Zenoh callbacks only push ``(key, bytes)`` into a
queue; the process's single loop thread decodes (``RejectCounter.decode``, so a malformed frame
is counted and dropped, never raised) and dispatches.  ``put`` encodes and publishes a frame on
its key (``keys.key_for``).  ``alive`` declares the liveliness token
``<prefix>/<run>/alive/<role>/<id>``.
"""
from __future__ import annotations

import json
import logging
import queue
import socket
import time

from isac_ota.protocol import keys
from isac_ota.protocol.frames import Dims, encode
from isac_ota.protocol.rejects import RejectCounter

log = logging.getLogger("isac_ota.bus")

from isac_ota.protocol.schema import Kind  # noqa: E402

_DL_TX_KINDS = (Kind.DL_TX, Kind.DL_TX_BATCH)   # N samples (not Nt) in the ideal downlink
_SAMPLE_KINDS = frozenset({Kind.UPLINK_TX, Kind.BS_RX, Kind.BS_RADAR_TX, Kind.DL_TX, Kind.UAV_RX, Kind.ECHO,
                           Kind.UPLINK_BATCH, Kind.UAV_RX_BATCH, Kind.BS_RX_BATCH, Kind.DL_TX_BATCH,
                           Kind.CHANNEL_STATE})

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _endpoints(value) -> list[str]:
    if not value:
        return []
    if isinstance(value, (list, tuple)):
        return [str(v).strip() for v in value if str(v).strip()]
    return [v.strip() for v in str(value).split(",") if v.strip()]


def make_config(emulation, listen=None, connect=None):
    """zenoh.Config from EmulationConfig; ``listen``/``connect`` (str or list) override it.
    Without any listen endpoint a process listens on tcp/127.0.0.1:0 (loopback only)."""
    import zenoh

    listen_eps = _endpoints(listen) or _endpoints(emulation.zenoh_listen)
    connect_eps = _endpoints(connect) or _endpoints(emulation.zenoh_connect)
    if not listen_eps and emulation.zenoh_mode == "peer":
        listen_eps = [f"tcp/{LOOPBACK}:0"]
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(emulation.zenoh_mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen_eps))
    c.insert_json5("connect/endpoints", json.dumps(connect_eps))
    return c


def open_session(emulation, listen=None, connect=None):
    import zenoh

    return zenoh.open(make_config(emulation, listen, connect))


def dims_of(scenario, ideal_downlink: bool | None = None) -> dict:
    """Per-kind Dims for decode: DL_TX carries N samples (not Nt) in the ideal downlink."""
    N, nr, nt = scenario.swarm.uavs, scenario.bs.antennas_rx, scenario.bs.antennas_tx
    ideal = scenario.downlink.mode == "ideal" if ideal_downlink is None else ideal_downlink
    full = Dims(N, nr, nt)
    return {"default": full, "DL_TX": Dims(N, nr, N if ideal else nt)}


class Bus:
    """A process's Zenoh session: queue-fed subscribers, frame publishing, liveliness."""

    def __init__(self, scenario, run: str, sender: str, *, listen=None, connect=None,
                 session=None, name: str | None = None):
        em = scenario.emulation
        self.scenario = scenario
        self.run = run
        self.prefix = em.prefix
        self.sender = sender
        self.session = session or open_session(em, listen, connect)
        self._own_session = session is None
        self.inbox: queue.Queue = queue.Queue()
        self.rejects = RejectCounter(name or sender)
        self._subs = []
        self._pubs: dict[str, object] = {}
        self._pub_cache: dict[tuple, object] = {}
        self.realtime = em.clock == "realtime"
        self._token = None
        self._dims = dims_of(scenario)
        self.sent = 0
        self.received = 0

    # -- receive ------------------------------------------------------------------------------
    def subscribe(self, key_expr: str) -> None:
        inbox = self.inbox

        def cb(sample):
            try:
                inbox.put((str(sample.key_expr), sample.payload.to_bytes()))
            except Exception:  # never let a callback raise into zenoh
                pass

        self._subs.append(self.session.declare_subscriber(key_expr, cb))

    def decode(self, key: str, data: bytes):
        """The frame on ``key`` or None (counted in ``rejects``)."""
        kind = keys.kind_of_key(key, self.prefix)
        if kind is None:
            self.rejects.reject(None, "key", key, "not in the key space")
            return None
        dims = self._dims["DL_TX"] if kind in _DL_TX_KINDS else self._dims["default"]
        f = self.rejects.decode(key, data, dims=dims, prefix=self.prefix, key=key)
        if f is not None and f.run != self.run:
            self.rejects.reject(kind, "key", key, f"run {f.run!r}")
            return None
        if f is not None:
            self.received += 1
        return f

    def get(self, timeout: float):
        """Next decoded frame (or None on timeout or reject)."""
        try:
            key, data = self.inbox.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        return self.decode(key, data)

    def drain(self, timeout: float, limit: int = 100000):
        """Decoded frames: wait up to ``timeout`` for the first, then take what is queued."""
        out = []
        f = self.get(timeout)
        if f is not None:
            out.append(f)
        for _ in range(limit):
            try:
                key, data = self.inbox.get_nowait()
            except queue.Empty:
                break
            f = self.decode(key, data)
            if f is not None:
                out.append(f)
        return out

    # -- send ---------------------------------------------------------------------------------
    def put(self, frame, target: str = "all") -> None:
        kind = frame.KIND
        ck = (kind, getattr(frame, "uav", None), getattr(frame, "agent", None), frame.sender, target)
        pub = self._pub_cache.get(ck)   # the key (a regex-checked string) is built once per publisher
        if pub is None:
            key = keys.key_for(frame, self.prefix, target)
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._declare(key, kind)
            self._pub_cache[ck] = pub
        pub.put(encode(frame, validate=False))
        self.sent += 1

    def _declare(self, key: str, kind):
        """One publisher per key, declared once.  express: no batching delay in Zenoh.  Congestion
        control BLOCK (never drop locally) except realtime sample frames (DROP: a frame that cannot
        go out now would be late anyway, and the receivers count it lost).  POSE / DIAG / CONTROL
        always BLOCK (DROP in realtime lost final POSEs in tests)."""
        import zenoh

        drop = self.realtime and kind in _SAMPLE_KINDS
        cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        prio = zenoh.Priority.INTERACTIVE_HIGH if kind in _SAMPLE_KINDS else zenoh.Priority.DATA
        pub = self.session.declare_publisher(key, express=True, congestion_control=cc, priority=prio)
        self._pubs[key] = pub
        return pub

    def put_raw(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    # -- liveliness ---------------------------------------------------------------------------
    def alive(self, role: str, ident: str) -> None:
        self._token = self.session.liveliness().declare_token(keys.alive(self.run, role, ident, self.prefix))

    def alive_list(self, timeout: float = 1.0) -> list[str]:
        out = []
        for reply in self.session.liveliness().get(keys.alive_all(self.run, prefix=self.prefix), timeout=timeout):
            try:
                out.append(str(reply.ok.key_expr))
            except Exception:
                pass
        return out

    def close(self) -> None:
        for obj in [self._token, *self._subs, *self._pubs.values()]:
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:
                pass
        self._subs, self._pubs, self._token = [], {}, None
        self._pub_cache = {}
        if self._own_session:
            try:
                self.session.close()
            except Exception:
                pass


def now_ns() -> int:
    return time.time_ns()


def role_arguments(p) -> None:
    """Options every role shares: run id, endpoints, the scenario as a JSON file."""
    g = p.add_argument_group("emulation")
    g.add_argument("--run", default="run", metavar="ID", help="run id (key space <prefix>/<run>/...)")
    g.add_argument("--scenario-json", metavar="FILE", help="the whole scenario as JSON (the launcher writes it)")
    g.add_argument("--connect", metavar="ENDPOINTS", help="comma-separated Zenoh endpoints to connect to")
    g.add_argument("--listen", metavar="ENDPOINTS", help="comma-separated Zenoh endpoints to listen on")
    g.add_argument("--clock", choices=("lockstep", "realtime"), help="clock mode")
    g.add_argument("--log-level", default="WARNING")


def role_scenario(args):
    """The scenario of a role: --scenario-json (from the launcher) or the usual scenario flags."""
    from isac_ota.config import Scenario

    from deploy.scenario_args import scenario_from_args

    if getattr(args, "scenario_json", None):
        with open(args.scenario_json) as fh:
            sc = Scenario.from_dict(json.load(fh))
        extra = {}
    else:
        sc = scenario_from_args(args)
        extra = {}
    if getattr(args, "clock", None):
        extra["emulation.clock"] = args.clock
    return sc.with_overrides(extra) if extra else sc


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


# ---------------------------------------------------------------------------------------------
# the process loop every role runs around its pure core
# ---------------------------------------------------------------------------------------------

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

    ``core`` provides start(now, t0), on_frame(f, now), poll(now), next_deadline(), done.
    The loop exits on STOP, on SIGTERM/SIGINT, or ``idle_exit_s`` after the core is done
    without a STOP (so an orphaned process never lingers)."""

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

    def _control(self, f, now: float) -> None:
        from isac_ota.protocol.frames import Command

        if f.command == Command.START:
            t0 = None
            if f.config and "t0_ns" in f.config:
                t0 = float(f.config["t0_ns"]) / 1e9
            self._push(self.core.start(now, t0))
        elif f.command == Command.STOP:
            self.stop = True
            self.stopped_by = "STOP"
        elif f.command == Command.CONFIG and self.on_config is not None and f.config:
            try:
                self.on_config(f.config)
            except Exception as exc:  # a bad run-time change must not kill the process
                log.warning("CONFIG rejected: %s", exc)
                self.errors += 1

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

        import os

        t_begin = time.time()
        done_at = None
        ppid = os.getppid()
        next_parent_check = t_begin + 1.0
        tm = self.timing
        quiet_gc()
        while not self.stop:
            now = time.time()
            if now >= next_parent_check:   # orphaned (the launcher was killed): stop
                next_parent_check = now + 1.0
                if ppid != 1 and os.getppid() != ppid:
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
            while frames and rounds < 16:   # bounded: a flood must not starve the deadlines
                rounds += 1
                self._handle(frames)
                # frames that came in while these were handled (e.g. during the air's channel
                # draw) arrived before the deadline poll() is about to enforce: handle them first
                frames = self.bus.drain(0.0) if not self.bus.inbox.empty() else []
            now = time.time()
            c0 = time.perf_counter()
            self._push(self.core.poll(now))
            c1 = time.perf_counter()
            self._flush(now)
            c2 = time.perf_counter()
            tm.add("poll", c1 - c0, now)
            tm.add("flush", c2 - c1, now)
            if self.core.done and not self.heap:
                done_at = done_at or now
                if now - done_at > self.idle_exit_s:
                    self.stopped_by = "idle"
                    break
            if not getattr(self.core, "started", True) and now - t_begin > self.start_timeout_s:
                self.stopped_by = "no START"
                return 3
        self._flush(float("inf"))
        return 0

    def _handle(self, frames) -> None:
        from isac_ota.protocol.schema import Kind

        if True:
            tm = self.timing
            for f in frames:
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
