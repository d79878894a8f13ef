"""One MCAP file's schema and channel table, shared by the recorder and the log synthesiser."""
from __future__ import annotations

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from isac_ota.protocol import PROTOCOL_VERSION, Kind, file_descriptor_set, keys, schema_name


def topic_of_key(key: str, run: str, prefix: str) -> str:
    """The MCAP topic of a Zenoh key: the part after ``<prefix>/<run>`` with a leading slash
    (``isac/r1/diag/bs`` -> ``/diag/bs``), so a saved Foxglove layout works for every run; the run
    id and prefix are in the channel metadata (``key_of_topic`` inverts it)."""
    root = keys.root(run, prefix)
    if not key.startswith(root + "/"):
        raise ValueError(f"key {key!r} is not under {root!r}")
    return key[len(root):]


def key_of_topic(topic: str, metadata) -> str:
    """The Zenoh key a channel was recorded from: ``<prefix>/<run><topic>`` for a topic with a leading
    slash and ``run`` / ``prefix`` metadata; logs written before the topics lost the run id had
    topic = key, which is returned as it is."""
    run, prefix = metadata.get("run"), metadata.get("prefix")
    if topic.startswith("/") and run and prefix:
        return f"{prefix}/{run}{topic}"
    return topic


class McapChannels:
    """Schema and channel ids of one MCAP file: one protobuf schema per frame kind (the serialized
    FileDescriptorSet), one channel per key with the key's metadata. Shared by the recorder and the
    log synthesiser so both lay logs out the same way. The topic is ``topic_of_key`` (no run id)."""

    def __init__(self, writer: Writer, prefix: str):
        self.writer, self.prefix = writer, prefix
        self._fds = file_descriptor_set()
        self._schemas: dict[Kind, int] = {}
        self._ids: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._ids)

    def id(self, key: str, info=None) -> int:
        cid = self._ids.get(key)
        if cid is not None:
            return cid
        info = info if info is not None else keys.parse_key(key, self.prefix)
        sid = self._schemas.get(info.kind)
        if sid is None:
            sid = self.writer.register_schema(name=schema_name(info.kind), encoding=SchemaEncoding.Protobuf,
                                              data=self._fds)
            self._schemas[info.kind] = sid
        meta = {"kind": info.kind.name, "protocol_version": str(PROTOCOL_VERSION), "run": info.run,
                "prefix": self.prefix}
        for name in ("uav", "process", "target"):
            if getattr(info, name) is not None:
                meta[name] = str(getattr(info, name))
        cid = self.writer.register_channel(topic=topic_of_key(key, info.run, self.prefix), message_encoding=MessageEncoding.Protobuf, schema_id=sid,
                                           metadata=meta)
        self._ids[key] = cid
        return cid
