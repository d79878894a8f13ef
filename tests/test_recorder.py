"""Recorder over real Zenoh (loopback only) and the tolerant log reader."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from isac_ota.protocol import Command, Control, Kind, Log, UplinkTx, encode, keys, seal, to_message
from isac_ota.mcaplog.channels import key_of_topic
from isac_ota.mcaplog.read import LogError, LogReader, read_log, summarize
from isac_ota.recorder.recorder import Recorder

from test_protocol import samples  # one valid frame of every kind
from zenoh_helpers import free_port, wait_alive, zconf

ROOT = Path(__file__).resolve().parents[1]
RUN = "run-1"



@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def pub(endpoint):
    s = zenoh.open(zconf(listen=endpoint))
    yield s
    s.close()


def put(session, key, data):
    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def publish_run(session, periods=3):
    """Valid frames of every kind on their keys; returns {key: count}."""
    counts = {}
    for k in range(periods):
        for f in samples():
            if f.KIND == Kind.CONTROL:
                continue
            f.period = k
            key = keys.key_for(f)
            put(session, key, encode(f))
            counts[key] = counts.get(key, 0) + 1
    return counts


def malformed(f):
    """(reason, bytes) of each malformed variant of a frame."""
    good = encode(f, validate=False)
    m = to_message(f)
    m.header.period = 10**9
    return [("version", seal(to_message(f, version=9))), ("truncated", good[: len(good) // 2]),
            ("parse", os.urandom(len(good))), ("range", seal(m))]


def test_recorder_records_every_kind_and_counts_rejects(pub, endpoint, tmp_path):
    out = tmp_path / "log.mcap"
    sub = zenoh.open(zconf(connect=endpoint))
    scenario = {"swarm": {"uavs": 4}, "seed": 3}
    rec = Recorder(sub, RUN, str(out), scenario, flush_interval=0.1).start()
    try:
        wait_alive(pub, keys.alive(RUN, "recorder", "0"))
        counts = publish_run(pub, periods=3)
        expected_rejects = {}
        for f in samples():  # malformed frames on every key
            key = keys.key_for(f)
            for why, data in malformed(f):
                put(pub, key, data)
                expected_rejects.setdefault(f.KIND.name, {}).setdefault(why, 0)
                expected_rejects[f.KIND.name][why] += 1
            if f.KIND != Kind.BS_RX:
                put(pub, key, encode(samples()[1]))  # a valid BS_RX frame on the wrong key
                expected_rejects[f.KIND.name]["kind"] = expected_rejects[f.KIND.name].get("kind", 0) + 1
        put(pub, f"isac/{RUN}/not/a/key", b"x")
        expected_rejects["unknown"] = {"key": 1}
        put(pub, keys.ctl(RUN, "recorder"), encode(Control(RUN, 0, 0, "launcher", time.time_ns(), Command.STOP)))
        counts[keys.ctl(RUN, "recorder")] = 1
        assert rec.wait(10), "CONTROL STOP not honoured"
    finally:
        rec.close()
        sub.close()

    # the standard mcap reader: summary, schemas, counts
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summ = reader.get_summary()
        # topic = the key without <prefix>/<run> (stable across runs); the run id is channel metadata
        topics = {key_of_topic(ch.topic, ch.metadata): ch for ch in summ.channels.values()}
        assert set(topics) == set(counts)
        assert all(ch.topic.startswith("/") and RUN not in ch.topic for ch in summ.channels.values())
        assert {ch.metadata["run"] for ch in summ.channels.values()} == {RUN}
        for ch in summ.channels.values():
            schema = summ.schemas[ch.schema_id]
            assert schema.encoding == "protobuf" and schema.name.startswith("isac_ota.v1.") and schema.data
            assert ch.message_encoding == "protobuf" and ch.metadata["protocol_version"] == "1"
            assert summ.statistics.channel_message_counts[ch.id] == counts[key_of_topic(ch.topic, ch.metadata)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["run_config"]["json"]) == scenario
    assert json.loads(meta["rejects"]["json"]) == expected_rejects
    assert int(meta["recorder_stats"]["messages"]) == sum(counts.values())
    # decodable without our code (what Foxglove does): protobuf from the embedded FileDescriptorSet
    with open(out, "rb") as fh:
        n = 0
        for _schema, ch, _msg, pm in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            assert pm.header.run == RUN and pm.header.version == 1
            n += 1
    assert n == sum(counts.values())
    # our reader: frames, equal to what was sent
    msgs, r = read_log(out)
    assert r.complete and r.error is None and r.rejects.total == 0
    got = {}
    for m in msgs:
        got[m.key] = got.get(m.key, 0) + 1
        assert m.frame is not None and m.frame.KIND == m.kind and m.publish_time_ns == m.frame.t_send_ns
    assert got == counts
    ul = [m.frame for m in msgs if m.kind == Kind.UPLINK_TX]
    first = samples()[0]
    first.period = 0
    assert ul[0] == first


def _start_recorder(endpoint, out, *extra):
    cmd = [sys.executable, "-m", "isac_ota.recorder.run", "--run", RUN, "--out", str(out), "--connect", endpoint,
           "--no-multicast", "--log-level", "WARNING", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _uplinks(session, start, n):
    for i in range(start, start + n):
        put(session, keys.ul_tx(RUN, i % 4), encode(UplinkTx(RUN, i, 0, "agent-0", time.time_ns(), 1j, i % 4)))


def test_recorder_process_clean_stop_on_sigterm(pub, endpoint, tmp_path):
    out = tmp_path / "term.mcap"
    proc = _start_recorder(endpoint, out, "--flush-interval", "0.2")
    try:
        wait_alive(pub, keys.alive(RUN, "recorder", "0"))
        _uplinks(pub, 0, 200)
        put(pub, keys.log(RUN, "bs"), encode(Log(RUN, 0, 0, "bs", time.time_ns(), 20, "hello")))
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["messages"] == 201
    s = summarize(out)
    # the protocol frames, plus the Foxglove channels the recorder derives by default (/tf at the
    # first frame, the LOG frame on /foxglove/log)
    assert s["complete"] and s["counts"]["/log/bs"] == 1 and s["counts"]["/foxglove/log"] == 1
    assert s["messages"] == 201 + s["counts"]["/tf"] + s["counts"]["/foxglove/log"] + s["counts"].get("/foxglove/swarm", 0)


def test_sigkilled_recorder_leaves_a_readable_file(pub, endpoint, tmp_path):
    out = tmp_path / "killed.mcap"
    proc = _start_recorder(endpoint, out, "--flush-interval", "0.2", "--no-foxglove")
    try:
        wait_alive(pub, keys.alive(RUN, "recorder", "0"))
        _uplinks(pub, 0, 300)  # batch A: flushed before the kill
        time.sleep(1.0)
        _uplinks(pub, 300, 300)  # batch B: may be lost with the process
        time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    reader = LogReader(out)
    msgs = list(reader)
    periods = [m.frame.period for m in msgs]
    assert periods[:300] == list(range(300)), "batch A must be in the file"
    assert len(msgs) <= 600 and periods == sorted(periods)
    assert not reader.complete and reader.error is not None
    assert reader.error_offset == reader.good_offset <= out.stat().st_size
    # the standard streaming reader reads the same records up to the end of the file
    n = 0
    with open(out, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                n += type(rec).__name__ == "Message"
        except EndOfFile:
            pass
    assert n >= 300


def test_reader_reports_corruption_offset(pub, endpoint, tmp_path):
    out = tmp_path / "ok.mcap"
    sub = zenoh.open(zconf(connect=endpoint))
    rec = Recorder(sub, RUN, str(out), flush_interval=0.05, compression="none").start()
    wait_alive(pub, keys.alive(RUN, "recorder", "0"))
    for batch in range(3):  # three flushes -> at least three chunks
        _uplinks(pub, batch * 50, 50)
        time.sleep(0.3)
    rec.close()
    sub.close()
    msgs, r = read_log(out)
    assert r.complete and len(msgs) == 150
    chunk_offsets = sorted({m.offset for m in msgs})
    assert len(chunk_offsets) >= 3
    data = bytearray(out.read_bytes())
    bad_chunk = chunk_offsets[1]
    data[bad_chunk + 60] ^= 0xFF  # inside the second chunk's records: its CRC fails
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    msgs2, r2 = read_log(bad)
    assert not r2.complete and r2.error_offset == bad_chunk and "corrupt" in r2.error
    assert len(msgs2) == sum(1 for m in msgs if m.offset < bad_chunk)
    msgs3, r3 = read_log(bad, skip_corrupt=True)
    assert r3.complete and r3.corrupt_chunks == [bad_chunk]
    assert len(msgs3) == sum(1 for m in msgs if m.offset != bad_chunk)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(out.read_bytes()[: chunk_offsets[2] + 10]))
    msgs4, r4 = read_log(cut)
    assert not r4.complete and r4.error_offset == chunk_offsets[2] and "truncated" in r4.error
    assert len(msgs4) == sum(1 for m in msgs if m.offset < chunk_offsets[2])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap")
    with pytest.raises(LogError):
        read_log(junk)


def test_reader_reads_logs_whose_topic_is_the_whole_key(tmp_path):
    """Logs written before the topics lost the run id (topic = Zenoh key) read the same."""
    from mcap.writer import Writer

    from isac_ota.protocol import file_descriptor_set, schema_name

    out = tmp_path / "old.mcap"
    f = Log(RUN, 3, 0, "bs", 5, 30, "old")
    key = keys.log(RUN, "bs")
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name=schema_name(Kind.LOG), encoding="protobuf", data=file_descriptor_set())
        cid = w.register_channel(topic=key, message_encoding="protobuf", schema_id=sid,
                                 metadata={"kind": "LOG", "run": RUN, "prefix": "isac"})
        w.add_message(channel_id=cid, log_time=10, publish_time=5, data=encode(f), sequence=1)
        w.finish()
    (m,), r = read_log(out)
    assert r.complete and m.topic == key and m.key == key and m.kind == Kind.LOG and m.frame == f
    assert [x.key for x in LogReader(out, topics=[key])] == [key]


class _NoNetSession:
    """What Recorder.start needs of a Zenoh session when nothing arrives through it."""

    class _Ent:
        def undeclare(self):
            pass

    def declare_subscriber(self, *a, **k):
        return self._Ent()


@pytest.mark.parametrize("batch_s", [0.0, 0.05])
def test_recorder_writer_takes_frames_in_batches(tmp_path, batch_s):
    """The writer thread sleeps ``batch_s`` once its queue is empty, so frames arriving one by one
    (every 2.5 ms here, as a real-time run's ~15 a period) wake it a few times, not once each; every
    frame is still recorded."""
    from isac_ota.protocol.frames import Diag

    rec = Recorder(_NoNetSession(), RUN, str(tmp_path / "b.mcap"), liveliness=False, batch_s=batch_s).start()
    n = 40
    for k in range(n):
        f = Diag(RUN, k, 0, "bs", time.time_ns())
        rec._q.put((keys.key_for(f), encode(f), time.time_ns()))
        time.sleep(0.0025)
    time.sleep(0.1)
    rec.close()
    assert rec.messages == n
    if batch_s:
        assert rec.wakeups <= 6, rec.wakeups
    else:
        assert rec.wakeups >= n // 2, rec.wakeups      # the unbatched writer: about one a frame
    msgs, _ = read_log(str(tmp_path / "b.mcap"))
    assert sorted(m.frame.period for m in msgs if m.frame is not None) == list(range(n))


def test_skip_corrupt_keeps_later_messages_of_channels_the_bad_chunk_introduced(tmp_path):
    """The writer puts a channel's record in the chunk of its first message; a corrupt chunk skipped
    with ``skip_corrupt`` must not orphan that channel's messages in later chunks (a closed file's summary
    repeats every channel, and the reader takes them from there)."""
    from mcap.writer import CompressionType, Writer

    from isac_ota.protocol.frames import Diag

    path = tmp_path / "c.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("isac_ota.v1.Diag", "protobuf", b"")
        chans = {}
        # three chunks of three messages; chunk 2 introduces p1, whose messages go on in chunk 3
        for k, who in enumerate(["p0", "p0", "p0", "p1", "p1", "p1", "p1", "p2", "p1"]):
            if who not in chans:
                chans[who] = w.register_channel(f"/diag/{who}", "protobuf", sid)
            w.add_message(chans[who], k + 1, encode(Diag("r", k, 0, who, k + 1)), k + 1)
            if k % 3 == 2:
                w._Writer__finalize_chunk()   # cut the chunk here (as the recorder's flush does)
        w.finish()
    msgs, r = read_log(path)
    assert r.complete and len(msgs) == 9
    chunks = sorted({m.offset for m in msgs})
    assert len(chunks) == 3
    data = bytearray(path.read_bytes())
    data[chunks[1] + 60] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    got, r2 = read_log(bad, skip_corrupt=True)
    assert r2.corrupt_chunks == [chunks[1]] and r2.orphans == 0
    assert sorted(m.frame.period for m in got) == sorted(m.frame.period for m in msgs if m.offset != chunks[1])
    assert [m.topic for m in got] == ["/diag/p0"] * 3 + ["/diag/p1", "/diag/p2", "/diag/p1"]
