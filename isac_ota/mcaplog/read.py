"""Reading a recorded log: messages decoded to frame objects, streaming, tolerant of damage.

    reader = LogReader("run.mcap")
    for m in reader:                       # LogMessage(topic, kind, log_time_ns, ..., frame)
        ...
    reader.complete                        # True when the footer was reached
    reader.error, reader.error_offset      # what stopped the read, and the byte offset of that record

The file is scanned record by record (one record in memory at a time, chunks are small), so a log
larger than memory is read in bounded memory, and a file cut short (a SIGKILLed recorder) or
damaged (bad CRC, garbage) yields every message before the bad record; ``skip_corrupt=True``
skips a damaged chunk whose framing is intact and goes on.
"""
from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass
from typing import Any, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          Message, MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.reader import SeekingReader
from mcap.stream_reader import breakup_chunk

from isac_ota.mcaplog.channels import key_of_topic
from isac_ota.protocol import Frame, FrameError, Kind, RejectCounter, decode, keys, kind_of_schema

MAGIC = b"\x89MCAP0\r\n"
_READERS: dict[int, Any] = {
    Opcode.ATTACHMENT: Attachment.read, Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.DATA_END: DataEnd.read, Opcode.FOOTER: Footer.read, Opcode.HEADER: Header.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read, Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read, Opcode.SCHEMA: Schema.read, Opcode.STATISTICS: Statistics.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}


class LogError(Exception):
    """A log that cannot be read at all (not an MCAP file). ``offset`` is where it failed."""

    def __init__(self, message: str, offset: int = 0):
        super().__init__(f"{message} (offset {offset})")
        self.offset = offset


@dataclass
class LogMessage:
    topic: str                  # the MCAP topic (``/diag/bs``; older logs: the whole key)
    kind: Kind | None
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes                 # the frame's wire bytes as received
    frame: Frame | None         # decoded frame (None when decode=False or the frame is invalid)
    channel_id: int
    offset: int                 # file offset of the record (chunk) holding the message
    key: str = ""               # the Zenoh key it was recorded from (``isac/<run>/diag/bs``); "" if none


class LogReader:
    """Iterate a log's messages. Attributes fill in as the file is read: ``schemas``, ``channels``
    (id -> mcap record), ``metadata`` (name -> dict; repeated names keep the last), ``header``,
    ``complete``, ``error``, ``error_offset``, ``good_offset`` (end of the last good record),
    ``messages`` (count yielded), ``rejects`` (frames that failed to decode)."""

    def __init__(self, path, *, decode: bool = True, topics=None, kinds=None, validate_crcs: bool = True,
                 skip_corrupt: bool = False, prefix: str | None = None):
        self.path = str(path)
        self.decode = decode
        self.topics = set(topics) if topics else None
        self.kinds = {Kind(k) if not isinstance(k, str) else Kind[k] for k in kinds} if kinds else None
        self.validate_crcs = validate_crcs
        self.skip_corrupt = skip_corrupt
        self.prefix = prefix or keys.DEFAULT_PREFIX
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.header: Header | None = None
        self.statistics: Statistics | None = None
        self.complete = False
        self.error: str | None = None
        self.error_offset: int | None = None
        self.corrupt_chunks: list[int] = []
        self.good_offset = 0
        self.messages = 0
        self.orphans = 0
        self.rejects = RejectCounter("read", log_first=3)
        self._kinds: dict[int, Kind | None] = {}
        self._keys: dict[int, str] = {}

    @property
    def truncated(self) -> bool:
        """True if the read stopped before the footer (cut or damaged file)."""
        return not self.complete

    def _fail(self, offset: int, message: str) -> None:
        self.error, self.error_offset = message, offset

    def __iter__(self) -> Iterator[LogMessage]:
        with open(self.path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            magic = fh.read(8)
            if magic != MAGIC:
                if MAGIC.startswith(magic):
                    self._fail(0, f"file ends inside the magic ({size} bytes)")
                    return
                raise LogError(f"{self.path}: not an MCAP file", 0)
            if self.skip_corrupt:
                self._preload_channels(fh)
                fh.seek(8)
            offset = self.good_offset = 8
            while True:
                head = fh.read(9)
                if len(head) < 9:
                    self._fail(offset, "no footer: the file ends here (writer stopped before closing)"
                               if not head else f"file ends inside a record header ({size} bytes)")
                    return
                opcode, length = struct.unpack("<BQ", head)
                if length > size - offset - 9:
                    self._fail(offset, f"record (opcode 0x{opcode:02x}) of {length} bytes runs past the "
                                       f"end of the file ({size} bytes): truncated")
                    return
                body = fh.read(length)
                try:
                    records = self._parse(opcode, body)
                except Exception as exc:  # any decoding failure is corruption at this record
                    if self.skip_corrupt and opcode == Opcode.CHUNK:
                        self.corrupt_chunks.append(offset)
                        if self.error is None:
                            self._fail(offset, f"corrupt chunk skipped: {exc}")
                        offset += 9 + length
                        continue
                    self._fail(offset, f"corrupt record (opcode 0x{opcode:02x}): {exc}")
                    return
                for rec in records:
                    msg = self._handle(rec, offset)
                    if msg is not None:
                        self.messages += 1
                        yield msg
                offset += 9 + length
                self.good_offset = offset
                if opcode == Opcode.FOOTER:
                    tail = fh.read(8)
                    if tail != MAGIC:
                        self._fail(offset, "footer not followed by the closing magic")
                        return
                    self.complete = True
                    if self.error is None:
                        self.error_offset = None
                    return

    def _preload_channels(self, fh) -> None:
        """The schemas and channels of a closed file's summary section (mcap's own summary reader), before
        the scan: the writer puts a channel's record in the chunk of its first message, so a skipped
        corrupt chunk would otherwise orphan every later message on the channels it introduced (the
        summary repeats them all).  A file without a readable summary (cut short, damaged there) is
        scanned as before."""
        try:
            fh.seek(0)
            summary = SeekingReader(fh).get_summary()
            if summary is None:
                return
            for rec in [*summary.schemas.values(), *summary.channels.values()]:
                self._handle(rec, 0)
        except Exception:   # a damaged summary: the scan finds what it can, as without one
            self.schemas.clear()
            self.channels.clear()
            self._kinds.clear()
            self._keys.clear()

    def _parse(self, opcode: int, body: bytes) -> list:
        if opcode == 0:
            raise ValueError(f"invalid opcode 0x{opcode:02x}")
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.MESSAGE:
            return [Message.read(stream, len(body))]
        reader = _READERS.get(opcode)
        if reader is None:  # unknown record type: skipped, as the spec says
            return []
        rec = reader(stream)
        if isinstance(rec, Chunk):
            return breakup_chunk(rec, validate_crc=self.validate_crcs)
        return [rec]

    def _handle(self, rec, offset: int) -> LogMessage | None:
        if isinstance(rec, Message):
            ch = self.channels.get(rec.channel_id)
            if ch is None:  # its channel record was lost (only in a damaged file)
                self.orphans += 1
                return None
            if self.topics is not None and ch.topic not in self.topics and self._keys.get(rec.channel_id) not in self.topics:
                return None
            kind = self._kinds.get(rec.channel_id)
            if self.kinds is not None and kind not in self.kinds:
                return None
            frame = None
            if self.decode and kind is not None:
                try:
                    frame = decode(kind, rec.data)
                except FrameError as exc:
                    self.rejects.count_error(exc, ch.topic)
                    return None
            return LogMessage(ch.topic, kind, rec.log_time, rec.publish_time, rec.sequence, rec.data, frame,
                              rec.channel_id, offset, self._keys.get(rec.channel_id, ""))
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
            schema = self.schemas.get(rec.schema_id)
            kind = kind_of_schema(schema.name) if schema is not None else None
            key = key_of_topic(rec.topic, rec.metadata)
            prefix = rec.metadata.get("prefix") or self.prefix
            self._kinds[rec.id] = kind if kind is not None else keys.kind_of_key(key, prefix)
            self._keys[rec.id] = key if self._kinds[rec.id] is not None else ""
        elif isinstance(rec, Metadata):
            self.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Header):
            self.header = rec
        elif isinstance(rec, Statistics):
            self.statistics = rec
        return None

    def read_all(self) -> list[LogMessage]:
        return list(self)


def read_log(path, **kwargs) -> tuple[list[LogMessage], LogReader]:
    """All messages of a log (for small logs and tests) and the reader with its findings."""
    reader = LogReader(path, **kwargs)
    return reader.read_all(), reader


def summarize(path, **kwargs) -> dict:
    """Per-topic message counts and the reader's findings, in bounded memory."""
    reader = LogReader(path, decode=kwargs.pop("decode", True), **kwargs)
    counts: dict[str, int] = {}
    for m in reader:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return {"path": reader.path, "messages": reader.messages, "counts": counts, "complete": reader.complete,
            "error": reader.error, "error_offset": reader.error_offset, "good_offset": reader.good_offset,
            "metadata": reader.metadata, "rejects": reader.rejects.as_dict()}
