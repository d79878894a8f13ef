"""The live view's library: every frame under ``<prefix>/<run>/**`` through the recorder's Foxglove
deriver (``isac_ota.mcaplog.foxglove``) onto a Foxglove WebSocket server (the official ``foxglove-sdk``).

Foxglove (``Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765``) then sees the same
channels as a recorded log's ``/tf``, ``/foxglove/swarm``, ``/foxglove/metrics``, ... while the run
goes, so the layout ``docs/foxglove-layout.json`` serves both.  The server binds loopback by default.

The Zenoh callback only queues ``(bytes, key, receive time)``; one thread decodes, derives and sends
(a frame that fails to decode is counted by kind and reason, as the recorder does).  All channels are
advertised at start (a client sees them before the first frame), and the static part of the scene
(``/tf``, the BS and the sensed object) is sent again every ``static_every`` s, so a client that
connects mid-run still sees the BS and the object.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time

import zenoh

from isac_ota.mcaplog.foxglove import _JSON_SCHEMAS, SCHEMAS, TOPICS, FoxgloveDeriver, to_bytes
from isac_ota.protocol import RejectCounter, keys

log = logging.getLogger("foxglove_live")


class LiveView:
    """``start()`` opens the server (``self.port`` is the bound port), subscribes and declares
    ``<prefix>/<run>/alive/foxglove/<ident>``; ``close()`` undoes it all."""

    def __init__(self, session, run: str, scenario_dict: dict | None = None, *, host: str = "127.0.0.1",
                 port: int = 8765, prefix: str = keys.DEFAULT_PREFIX, ident: str = "0",
                 static_every: float = 1.0, liveliness: bool = True):
        self.session, self.run, self.scenario = session, run, scenario_dict
        self.host, self.port, self.prefix, self.ident = host, port, prefix, ident
        self.static_every = static_every
        self.liveliness = liveliness
        self.rejects = RejectCounter("foxglove-live")
        self.frames = 0
        self.messages = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._ctx = self._server = self._sub = self._token = self._thread = None
        self._channels: dict = {}

    def start(self) -> "LiveView":
        import foxglove

        self._ctx = foxglove.Context()
        self._der = FoxgloveDeriver(self.scenario)
        pb = self._der.pb
        # Every channel exists before the server starts, so a client gets them all in its first advertise.
        # A channel added while a client is connected is advertised to it before the server can resolve
        # its id (foxglove-sdk 0.30.3: the client's subscribe came back "Unknown channel ID: 2" in 1 of 10
        # runs, and that client never received the channel: the live-view test's flake).
        for topic in TOPICS:
            self._channel(topic, pb[SCHEMAS[topic]]() if topic in SCHEMAS else {})
        self._server = foxglove.start_server(name=f"isac-ota {self.run}", host=self.host, port=self.port,
                                             context=self._ctx)
        self.port = self._server.port
        self._thread = threading.Thread(target=self._loop, name="foxglove-live", daemon=True)
        self._thread.start()
        self._sub = self.session.declare_subscriber(keys.everything(self.run, self.prefix), self._on_sample)
        if self.liveliness:
            self._token = self.session.liveliness().declare_token(
                keys.alive(self.run, "foxglove", self.ident, self.prefix))
        log.info("Foxglove WebSocket server on ws://%s:%d for %s/**", self.host, self.port,
                 keys.root(self.run, self.prefix))
        return self

    def _channel(self, topic: str, msg):
        import foxglove

        ch = self._channels.get(topic)
        if ch is None:
            if isinstance(msg, dict):
                schema = foxglove.Schema(name="isac_ota." + topic.strip("/").replace("/", "."), encoding="jsonschema",
                                         data=json.dumps(_JSON_SCHEMAS[topic]).encode())
                enc = "json"
            else:
                from mcap_protobuf.schema import build_file_descriptor_set
                schema = foxglove.Schema(name=msg.DESCRIPTOR.full_name, encoding="protobuf",
                                         data=build_file_descriptor_set(type(msg)).SerializeToString())
                enc = "protobuf"
            ch = self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=enc,
                                                          context=self._ctx, metadata={"run": self.run})
        return ch

    def _on_sample(self, sample) -> None:
        try:
            if sample.kind == zenoh.SampleKind.PUT:
                self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except Exception:  # never let an exception escape into Zenoh
            log.exception("foxglove-live callback")

    def send(self, items) -> None:
        for topic, msg, t_ns in items:
            self._channel(topic, msg).log(to_bytes(msg), log_time=int(t_ns))
            self.messages += 1

    def _loop(self) -> None:
        last_static = 0.0
        while True:
            try:
                item = self._q.get(timeout=self.static_every)
            except queue.Empty:
                item = ()
            if item is None:
                return
            try:
                now = time.monotonic()
                if now - last_static >= self.static_every:
                    self.send(self._der.start(time.time_ns()))
                    last_static = now
                if item:
                    key, data, t_ns = item
                    if keys.kind_of_key(key, self.prefix) is None:
                        continue   # liveliness and foreign keys
                    frame = self.rejects.decode(key, data, prefix=self.prefix, key=key)
                    if frame is not None:
                        self.frames += 1
                        self.send(self._der.on_frame(frame, t_ns))
            except Exception:   # a bad frame must not end the view
                log.exception("foxglove-live: %s", item[0] if item else "static scene")

    def close(self) -> None:
        for ent in (self._token, self._sub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
        self._token = self._sub = None
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
            self._thread = None
            try:
                self.send(self._der.flush())
            except Exception:
                log.exception("foxglove-live flush")
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
