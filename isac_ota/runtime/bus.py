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
from typing import Any

from isac_ota.protocol import keys
from isac_ota.protocol.frames import FRAME_CLASSES, Dims, encode
from isac_ota.protocol.rejects import RejectCounter
from isac_ota.protocol.schema import Kind

log = logging.getLogger("isac_ota.bus")

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def make_config(emulation, listen=None, connect=None, name: str = ""):
    """zenoh.Config from EmulationConfig; ``listen``/``connect`` (str or list) override it.
    Without any listen endpoint a peer listens on tcp/127.0.0.1:0 (loopback only).  One helper for
    every command: ``isac_ota.runtime.session``."""
    from isac_ota.runtime.session import emulation_config

    return emulation_config(emulation, listen, connect, name=name)


def zenoh_config(connect=(), listen=(), multicast: bool = False, mode: str = "peer", config_file: str | None = None,
                 tls: dict | None = None):
    """A Zenoh config for the commands without a scenario (record, replay): the same loopback-only,
    multicast-off defaults as the roles (``session.build_config``); multicast scouting only on request."""
    from isac_ota.runtime.session import build_config

    return build_config(mode, listen, connect, multicast=multicast, config_file=config_file, tls=tls)


def _direct(cb):
    import zenoh

    return zenoh.handlers.Callback(cb, indirect=False)


def open_session(emulation, listen=None, connect=None, name: str = ""):
    import zenoh

    return zenoh.open(make_config(emulation, listen, connect, name=name))


def dims_of(scenario, ideal_downlink: bool | None = None) -> dict[Kind, Dims]:
    """The Dims each kind is decoded with: the run's (N, Nr, Nt), except that the kinds carrying the BS's
    downlink transmission (``Frame.DOWNLINK_TX``) have N samples, not Nt, in the ideal downlink."""
    N, nr, nt = scenario.swarm.uavs, scenario.bs.antennas_rx, scenario.bs.antennas_tx
    ideal = scenario.downlink.mode == "ideal" if ideal_downlink is None else ideal_downlink
    full, dl = Dims(N, nr, nt), Dims(N, nr, N if ideal else nt)
    return {k: dl if c.DOWNLINK_TX else full for k, c in FRAME_CLASSES.items()}


class Bus:
    """A process's Zenoh session: queue-fed subscribers, frame publishing, liveliness."""

    def __init__(self, scenario, run: str, sender: str, *, listen=None, connect=None,
                 session=None, name: str | None = None):
        em = scenario.emulation
        self.scenario = scenario
        self.run = run
        self.prefix = em.prefix
        self.sender = sender
        self.session = session or open_session(em, listen, connect, name=sender)
        self._own_session = session is None
        self.inbox: queue.Queue = queue.Queue()
        self.rejects = RejectCounter(name or sender)
        self._subs: list = []
        self._pubs: dict[str, Any] = {}
        self._pub_cache: dict[tuple, Any] = {}
        self.realtime = em.clock == "realtime"
        self._token = None
        self._dims = dims_of(scenario)
        self.sent = 0
        self.received = 0
        self.closed = False
        self.clock = None   # this process's clock offset to the coordinator (runtime/clocksync.py)
        # per kind: [n, transport total, transport max, inbox wait total, inbox wait max] (s): transport =
        # the Zenoh callback's time minus the frame's t_send_ns (one clock on one host), wait = the loop's
        # decode minus the callback: where a hop's milliseconds go (final DIAG ``extra.latency``)
        self.latency: dict[str, list] = {}

    # -- receive ------------------------------------------------------------------------------
    def subscribe(self, key_expr: str) -> None:
        inbox = self.inbox

        def cb(sample):
            try:
                inbox.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
            except Exception:  # never let a callback raise into zenoh
                pass

        # indirect=False: the callback (a queue put) runs on Zenoh's receiving thread instead of one
        # Python thread per subscriber (an agent process has ~55), each message a thread hop and a GIL handoff
        self._subs.append(self.session.declare_subscriber(key_expr, _direct(cb)))

    def decode(self, key: str, data: bytes, t_cb_ns: int = 0):
        """The frame on ``key`` or None (counted in ``rejects``); ``t_cb_ns``: when the Zenoh callback queued it."""
        kind = keys.kind_of_key(key, self.prefix)
        if kind is None:
            self.rejects.reject(None, "key", key, "not in the key space")
            return None
        f = self.rejects.decode(key, data, dims=self._dims[kind], prefix=self.prefix, key=key)
        if f is not None and f.run != self.run:
            self.rejects.reject(kind, "key", key, f"run {f.run!r}")
            return None
        if f is not None:
            self.received += 1
            if t_cb_ns:
                self._note_latency(f, t_cb_ns)
        return f

    def _note_latency(self, f, t_cb_ns: int) -> None:
        name = f.KIND.name
        v = self.latency.get(name)
        if v is None:
            v = self.latency[name] = [0, 0.0, 0.0, 0.0, 0.0]
        tr = max(0.0, (t_cb_ns - f.t_send_ns) * 1e-9) if f.t_send_ns else 0.0
        wait = max(0.0, (time.time_ns() - t_cb_ns) * 1e-9)
        v[0] += 1
        v[1] += tr
        v[3] += wait
        if tr > v[2]:
            v[2] = tr
        if wait > v[4]:
            v[4] = wait

    def latency_report(self) -> dict:
        """Per kind received: mean / max ms from the sender's put to our Zenoh callback (transport) and from
        the callback to the loop's decode (inbox wait)."""
        return {k: {"n": n, "transport_ms": round(1e3 * tr / max(n, 1), 3), "transport_max_ms": round(1e3 * trm, 2),
                    "wait_ms": round(1e3 * w / max(n, 1), 3), "wait_max_ms": round(1e3 * wm, 2)}
                for k, (n, tr, trm, w, wm) in sorted(self.latency.items())}

    def get(self, timeout: float):
        """Next decoded frame (or None on timeout or reject)."""
        try:
            item = self.inbox.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        return self.decode(*item)

    def drain(self, timeout: float, limit: int = 100000):
        """Decoded frames: wait up to ``timeout`` for the first, then take what is queued."""
        out = []
        f = self.get(timeout)
        if f is not None:
            out.append(f)
        for _ in range(limit):
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                break
            f = self.decode(*item)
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
        control BLOCK (never drop locally) except realtime signal-path frames (``Frame.SIGNAL_PATH``;
        DROP: a frame that cannot go out now would be late anyway, and the receivers count it lost).
        POSE / DIAG / CONTROL always BLOCK (DROP in realtime lost final POSEs in tests)."""
        import zenoh

        signal = FRAME_CLASSES[kind].SIGNAL_PATH
        cc = zenoh.CongestionControl.DROP if self.realtime and signal else zenoh.CongestionControl.BLOCK
        prio = zenoh.Priority.INTERACTIVE_HIGH if signal else zenoh.Priority.DATA
        pub = self.session.declare_publisher(key, express=True, congestion_control=cc, priority=prio)
        self._pubs[key] = pub
        return pub

    def put_raw(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    # -- the run's START, on request (late joiners) --------------------------------------------
    def serve_start(self, answer) -> None:
        """Launcher: answer gets on ``<prefix>/<run>/start`` with ``answer()`` (the START CONTROL
        frame, or None before the run started: no reply)."""
        key = keys.start_request(self.run, self.prefix)

        def on_query(query):
            try:
                f = answer()
                if f is not None:
                    query.reply(key, encode(f, validate=False))
            except Exception:   # never raise into zenoh
                log.exception("START request")

        self._subs.append(self.session.declare_queryable(key, on_query))

    def request_start(self, timeout: float = 2.0):
        """The run's START (a Control frame) from the launcher, or None (not started yet, no launcher)."""
        for reply in self.session.get(keys.start_request(self.run, self.prefix), timeout=timeout):
            try:
                data = reply.ok.payload.to_bytes()
            except Exception:   # an error reply
                continue
            f = self.rejects.decode(Kind.CONTROL, data, key=keys.start_request(self.run, self.prefix))
            if f is not None and f.run == self.run:
                return f
        return None

    # -- liveliness ---------------------------------------------------------------------------
    def alive(self, role: str, ident: str) -> None:
        self._token = self.session.liveliness().declare_token(keys.alive(self.run, role, ident, self.prefix))
        self.mesh_join()

    # -- start-up route check -----------------------------------------------------------------
    def mesh_key(self, what: str, sender: str) -> str:
        """``<prefix>/<run>/alive/mesh-<what>/<sender>``: under ``alive/`` (not frames; the recorder and
        the decoders ignore the branch) so the check adds nothing to the log."""
        if sender == "*":
            return keys.alive(self.run, f"mesh-{what}", "x", self.prefix)[:-1] + "*"
        return keys.alive(self.run, f"mesh-{what}", sender, self.prefix)

    def mesh_join(self) -> None:
        """Take part in the launcher's route check (``deploy/launch.py``, ``wait_routes``).  Liveliness
        only says a process exists; a frame published before a peer's subscription has reached the
        publisher is dropped without a trace (a whole lockstep period lost at start-up).  So: on the
        launcher's ``mesh-round`` (a nonce) every process publishes ``mesh-hello/<self>``; on every
        hello it hears it publishes ``mesh-heard/<self>`` = the processes it heard in that round.
        These subscriptions are declared after the role's own (declarations travel in order), so a
        hello from A heard by B proves B's frames reach A's earlier subscriptions too."""
        import threading

        lock = threading.Lock()
        state = {"nonce": -1, "heard": set()}
        me = self.sender
        session = self.session
        hello_key, heard_key = self.mesh_key("hello", me), self.mesh_key("heard", me)
        self.mesh_state = state

        def nonce_of(sample) -> int:
            return int(sample.payload.to_bytes().decode())

        def on_round(sample):
            try:
                n = nonce_of(sample)
                with lock:
                    if n > state["nonce"]:
                        state["nonce"], state["heard"] = n, {me}
                session.put(hello_key, str(n))
            except Exception:   # never raise into zenoh; the launcher repeats the round
                pass

        def on_hello(sample):
            try:
                n, sender = nonce_of(sample), str(sample.key_expr).rsplit("/", 1)[1]
                with lock:
                    if n < state["nonce"]:
                        return
                    if n > state["nonce"]:   # a peer's hello came before the launcher's round
                        state["nonce"], state["heard"] = n, {me}
                    state["heard"].add(sender)
                    msg = json.dumps({"nonce": n, "from": me, "heard": sorted(state["heard"])})
                session.put(heard_key, msg)
            except Exception:
                pass

        self._subs.append(session.declare_subscriber(self.mesh_key("hello", "*"), on_hello))
        self._subs.append(session.declare_subscriber(self.mesh_key("round", "*"), on_round))
        from isac_ota.runtime.clocksync import sync_in_background

        sync_in_background(self, self.sender)

    def alive_list(self, timeout: float = 1.0) -> list[str]:
        out = []
        for reply in self.session.liveliness().get(keys.alive_all(self.run, prefix=self.prefix), timeout=timeout):
            try:
                out.append(str(reply.ok.key_expr))
            except Exception:
                pass
        return out

    def close(self) -> None:
        self.closed = True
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
