"""One MCAP file's schema and channel table, shared by the recorder and the log synthesiser."""
from __future__ import annotations

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from isac_ota.protocol import PROTOCOL_VERSION, Kind, file_descriptor_set, keys, schema_name


class McapChannels:
    """Schema and channel ids of one MCAP file: one protobuf schema per frame kind (the serialized
    FileDescriptorSet), one channel per key with the key's metadata. Shared by the recorder and the
    log synthesiser so both lay logs out the same way."""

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
        cid = self.writer.register_channel(topic=key, message_encoding=MessageEncoding.Protobuf, schema_id=sid,
                                           metadata=meta)
        self._ids[key] = cid
        return cid
