"""The recorder library: every frame under ``<prefix>/<run>/**`` into one MCAP file.

* one MCAP channel per Zenoh key (topic = key), message encoding ``protobuf``, with the protocol's
  ``FileDescriptorSet`` as its schema (one schema record per kind, named ``isac_ota.v1.<Msg>``),
  channel metadata ``kind``, ``protocol_version``, ``run``, ``prefix`` and ``uav`` / ``process`` /
  ``target`` where the key has one;
* the writer thread takes the frames in batches (``batch_s``, 50 ms: it sleeps that long once the queue is
  empty), so it wakes ~20 times a second instead of once a frame;
* the message data is the frame's bytes exactly as received (so a replay republishes them
  bit-identically); ``log_time`` = receive time (ns, ``time.time_ns()`` in the Zenoh callback),
  ``publish_time`` = the frame's ``t_send_ns``, ``sequence`` = per-channel count;
* only valid frames are recorded: every received frame is decoded (``decode(key, data)``), a reject
  is counted by (kind, reason) and dropped; the counts go into the ``rejects`` metadata record
  at close;
* metadata ``run_config`` (``{"json": <scenario JSON>, "run": ..., "prefix": ...}``) is written at
  start when a scenario is given, else from the first CONTROL frame carrying a config;
  ``recorder_stats`` and ``rejects`` are written at close;
* chunks (lz4, 1 MiB) are cut at ``chunk_size`` bytes and at least every ``flush_interval`` seconds and
  flushed to the OS, so a SIGKILLed recorder leaves a file readable up to its last flush
  (``isac_ota.mcaplog.read`` reads such a file).  Chosen by measurement (benchmarks/recorder_cost.py,
  N=50, 60 antennas, Foxglove channels on, 2026-12-15): lz4 + 1 MiB costs ~1.2 ms CPU per period
  (~60 us a frame, 20 frames a period), zstd + 256 KiB ~3.3 ms, for 68 vs 63 KiB a period on disk
  (none: 99 KiB); the 0.5 s flush cuts a chunk every ~25 periods, so 1 MiB chunks fill ~2 times
  between flushes;
* ``foxglove=True`` also writes Foxglove-native channels derived from the frames (the swarm as a
  ``foxglove.SceneUpdate`` in the frame ``swarm``, ``foxglove.PosesInFrame``, LOG frames as
  ``foxglove.Log``, per-UAV error / BS SNR as JSON; see ``isac_ota/analysis/foxglove.py``); off by default;
  ``foxglove_hz`` thins the swarm's channels to that rate (``isac-ota record`` and ``run``: 10 Hz in a
  real-time run, every 5th period at dt = 20 ms, every period in lockstep; the frames are all recorded);
* a CONTROL STOP frame on ``ctl/all`` or ``ctl/recorder`` (or ``ctl/<process id>``) requests a stop
  (after ``linger`` s, for late frames): ``wait()`` returns; the owner then calls ``close()``;
* never overwrites: ``start()`` refuses an existing file (``FileExistsError``);
* a write error (ENOSPC: a full disk) is said at once: logged, on stderr and as a LOG frame
  ``log/recorder`` (level ERROR, message ``recorder: cannot write ...``); from then on the frames
  are counted as ``not_recorded`` (in the final DIAG ``diag/recorder`` the recorder publishes at
  close, and in ``summary()``), not silently dropped.

The Zenoh callback only queues ``(key, bytes, receive time)``; a writer thread owns the MCAP writer.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import Counter

import zenoh
from mcap.writer import CompressionType, Writer

from isac_ota.protocol import PROTOCOL_VERSION, Command, Kind, RejectCounter, keys

from isac_ota.mcaplog.channels import McapChannels

log = logging.getLogger("recorder")

LIBRARY = "isac-ota recorder"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class Recorder:
    """Record a run. ``session`` is an open Zenoh session (the caller owns and closes it).

    ``start()`` opens the file, subscribes and declares the liveliness token
    ``<prefix>/<run>/alive/recorder/<ident>`` (so a launcher that sees the token knows the
    subscription is in place). ``close()`` undeclares, drains what was received, writes the
    summary metadata and the MCAP footer. Usable as a context manager.
    """

    def __init__(self, session, run: str, path: str, scenario_dict: dict | None = None, *,
                 prefix: str = keys.DEFAULT_PREFIX, ident: str = "0", flush_interval: float = 0.5,
                 chunk_size: int = 1024 * 1024, compression: str = "lz4", linger: float = 0.2,
                 liveliness: bool = True, foxglove: bool = False, foxglove_hz: float | None = None,
                 batch_s: float = 0.05):
        self.session = session
        self.run = run
        self.path = str(path)
        self.scenario = scenario_dict
        self.prefix = prefix
        self.ident = ident
        self.flush_interval = flush_interval
        self.chunk_size = chunk_size
        self.compression = _COMPRESSION[compression]
        self.linger = linger
        self.liveliness = liveliness
        self.batch_s = batch_s
        self.foxglove_hz = foxglove_hz
        self.root = keys.root(run, prefix)
        self.rejects = RejectCounter("recorder")
        self.counts: Counter = Counter()  # messages per topic
        self.messages = 0
        self.deletes = 0
        self.queue_max = 0
        self.wakeups = 0    # the writer's waits on an empty queue (one a frame without batching)
        self.stop_requested = threading.Event()
        self._stop_reason = ""
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._sub = None
        self._token = None
        self._file = None
        self._writer: Writer | None = None
        self._channels: McapChannels | tuple = ()   # the file's channel table, once it is open
        self._config_written = False
        self._closed = False
        self._started_ns = 0
        self._stop_at: float | None = None
        self.flushes = 0
        self.foxglove = foxglove
        self._fox = None          # (FoxgloveDeriver, FoxgloveWriter) once the file is open
        self.foxglove_messages = 0
        self.write_error: str | None = None   # the first OSError writing the file (ENOSPC, EIO)
        self.not_recorded = 0                 # frames received but not in the file after that error

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> "Recorder":
        try:   # never overwrite a log: a restarted recorder with the same --out must not erase the run
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists: refusing to overwrite a log (choose another --out, "
                                  "or move the old one away)") from None
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=self.compression)
        self._channels = McapChannels(self._writer, self.prefix)
        self._writer.start(profile="", library=LIBRARY)
        self._started_ns = time.time_ns()
        if self.scenario is not None:
            self._write_config(self.scenario, source="argument")
        if self.foxglove:
            from isac_ota.mcaplog.foxglove import FoxgloveDeriver, FoxgloveWriter
            self._fox = (FoxgloveDeriver(self.scenario, hz=self.foxglove_hz), FoxgloveWriter(self._writer))
        self._file.flush()
        self._thread = threading.Thread(target=self._loop, name="recorder-writer", daemon=True)
        self._thread.start()
        self._sub = self.session.declare_subscriber(keys.everything(self.run, self.prefix), self._on_sample)
        if self.liveliness:
            self._token = self.session.liveliness().declare_token(
                keys.alive(self.run, "recorder", self.ident, self.prefix))
        log.info("recording %s/** to %s", self.root, self.path)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a CONTROL stop was received (and the linger passed); True if so."""
        return self.stop_requested.wait(timeout)

    def close(self) -> None:
        """Stop receiving, write everything received, the summary metadata and the footer."""
        if self._closed:
            return
        self._closed = True
        for ent in (self._token, self._sub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # session already closed
                    pass
        self._token = self._sub = None
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
        self._finish()
        log.info("recorded %d messages on %d channels to %s (%d rejected)", self.messages,
                 len(self._channels), self.path, self.rejects.total)
        self.rejects.log_summary(log)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # -- receive path (Zenoh thread) ---------------------------------------------------------------
    def _on_sample(self, sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                self.deletes += 1
                return
            self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except Exception:  # never let an exception escape into Zenoh
            log.exception("recorder callback")

    # -- writer thread ----------------------------------------------------------------------------
    def _loop(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            now = time.monotonic()
            timeout = max(0.0, last_flush + self.flush_interval - now) if dirty else self.flush_interval
            if self._stop_at is not None:
                timeout = min(timeout, max(0.0, self._stop_at - now))
            if self._q.empty():
                self.wakeups += 1   # a wait the next frame (or the timeout) ends: a thread switch
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = ()
            if item is None:
                return
            if item and self.write_error is not None:   # the file is dead: count, do not pretend
                self.not_recorded += 1
                item = ()
            if item:
                self.queue_max = max(self.queue_max, self._q.qsize() + 1)
                try:
                    dirty |= self._record(*item)
                except OSError as exc:
                    self._write_failed(exc)
                    self.not_recorded += 1
                except Exception:
                    log.exception("recording a frame on %s", item[0])
                if self.batch_s > 0 and self._q.empty():
                    # let the next frames gather: one wake-up per batch, not per frame (~15 a period, each a
                    # thread switch and a GIL hand-off against the Zenoh threads, on cores the run shares)
                    time.sleep(self.batch_s)
            now = time.monotonic()
            if dirty and now - last_flush >= self.flush_interval and self.write_error is None:
                try:
                    self._writer.flush()
                except OSError as exc:   # the frames of the unwritten chunk are lost with it
                    self._write_failed(exc)
                self.flushes += 1
                last_flush, dirty = now, False
            elif not dirty and now - last_flush >= self.flush_interval:
                last_flush = now
            if self._stop_at is not None and now >= self._stop_at and not self.stop_requested.is_set():
                if dirty and self.write_error is None:
                    try:
                        self._writer.flush()
                    except OSError as exc:
                        self._write_failed(exc)
                    self.flushes += 1
                    last_flush, dirty = now, False
                self.stop_requested.set()

    def _write_failed(self, exc: OSError) -> None:
        """Say it at once (log, stderr, a LOG frame on the run): the run's owner decides to go on."""
        if self.write_error is not None:
            return
        self.write_error = f"{type(exc).__name__}: {exc}"
        msg = f"recorder: cannot write {self.path}: {self.write_error}; frames from now on are not recorded"
        log.error("%s", msg)
        import sys
        print(msg, file=sys.stderr, flush=True)
        try:
            from isac_ota.protocol.frames import Log, encode
            self.session.put(keys.log(self.run, "recorder", self.prefix),
                             encode(Log(self.run, 0, 0, "recorder", time.time_ns(), logging.ERROR, msg, "recorder")))
        except Exception:   # reporting must not kill the writer thread
            log.exception("LOG frame")

    def _record(self, key: str, data: bytes, recv_ns: int) -> bool:
        try:
            info = keys.parse_key(key, self.prefix)
        except ValueError as exc:
            self.rejects.reject(None, "key", key, str(exc))
            return False
        if info.kind is None:
            return False
        frame = self.rejects.decode(key, data, prefix=self.prefix, key=key)
        if frame is None:
            return False
        cid = self._channels.id(key, info)
        self._writer.add_message(channel_id=cid, log_time=recv_ns, data=data,
                                 publish_time=frame.t_send_ns, sequence=self.counts[key] + 1)
        self.counts[key] += 1   # counted once written (a write error counts it as not recorded)
        self.messages += 1
        if info.kind == Kind.CONTROL:
            self._on_control(frame, info)
        if self._fox is not None:
            try:
                self.foxglove_messages += self._fox[1].write(self._fox[0].on_frame(frame, recv_ns))
            except Exception:  # a derived channel must never cost a recorded frame
                log.exception("foxglove channels for %s", key)
        return True

    def _on_control(self, frame, info) -> None:
        if frame.config and not self._config_written:
            self._write_config(frame.config, source=f"control:{frame.sender}")
        if frame.command == Command.STOP and info.target in ("all", "recorder", self.ident) \
                and self._stop_at is None:
            self._stop_reason = f"CONTROL STOP from {frame.sender} on {info.target}"
            log.info("%s; stopping in %.2f s", self._stop_reason, self.linger)
            self._stop_at = time.monotonic() + self.linger

    def _write_config(self, scenario: dict, source: str) -> None:
        from isac_ota.config import redact_secrets

        scenario = redact_secrets(scenario) if isinstance(scenario, dict) else scenario
        self._writer.add_metadata("run_config", {
            "json": json.dumps(scenario, sort_keys=True, default=str), "run": self.run, "prefix": self.prefix,
            "protocol_version": str(PROTOCOL_VERSION), "source": source})
        self._config_written = True

    def _finish(self) -> None:
        try:
            self._finish_file()
        except OSError as exc:
            self._write_failed(exc)
            try:
                self._file.close()
            except OSError:
                pass
            self._writer = None
        self._publish_final()

    def _publish_final(self) -> None:
        """The recorder's final DIAG (``diag/recorder``, extra.final): what it recorded and what not."""
        try:
            from isac_ota.protocol.frames import Diag, encode
            stats = {"messages": self.messages, "not_recorded": self.not_recorded, "write_error": self.write_error,
                     "path": self.path}
            self.session.put(keys.diag(self.run, "recorder", self.prefix),
                             encode(Diag(self.run, 0, 0, "recorder", time.time_ns(),
                                         extra={"final": True, "stats": stats, "rejects": self.rejects.as_dict(),
                                                "rejects_total": self.rejects.total})))
        except Exception:   # the session may be closed already
            pass

    def _finish_file(self) -> None:
        w = self._writer
        if w is None:
            return
        if self._fox is not None:
            try:
                self.foxglove_messages += self._fox[1].write(self._fox[0].flush())
            except Exception:
                log.exception("foxglove channels at close")
        w.add_metadata("rejects", {"total": str(self.rejects.total), "json": json.dumps(self.rejects.as_dict()),
                                   **{f"{k}/{r}": str(n) for k, d in self.rejects.as_dict().items()
                                      for r, n in d.items()}})
        w.add_metadata("recorder_stats", {
            "messages": str(self.messages), "channels": str(len(self._channels)),
            "rejects": str(self.rejects.total), "deletes_ignored": str(self.deletes),
            "queue_max": str(self.queue_max), "writer_wakeups": str(self.wakeups),
            "started_ns": str(self._started_ns),
            "stopped_ns": str(time.time_ns()), "stop_reason": self._stop_reason or "closed",
            "counts_json": json.dumps(dict(self.counts), sort_keys=True),
            "not_recorded": str(self.not_recorded), "write_error": self.write_error or "",
            **({"foxglove_messages": str(self.foxglove_messages)} if self.foxglove else {})})
        w.finish()
        self._file.close()
        self._writer = None

    # -- introspection ----------------------------------------------------------------------------
    def summary(self) -> dict:
        return {"path": self.path, "messages": self.messages, "channels": len(self._channels),
                "counts": dict(self.counts), "rejects": self.rejects.as_dict(),
                "rejects_total": self.rejects.total, "queue_max": self.queue_max,
                "not_recorded": self.not_recorded, "write_error": self.write_error}
