"""``isac-ota analyze LOG --foxglove OUT.mcap``: a copy of a log with the Foxglove channels of
``isac_ota.mcaplog.foxglove`` added (the channels are listed there).  A log that already has them
(``isac-ota run`` records them) gets them derived afresh, once: the old ones are not copied."""
from __future__ import annotations

from isac_ota.mcaplog.foxglove import TOPICS, FoxgloveDeriver, FoxgloveWriter


def _derived(ch) -> bool:
    return ch.metadata.get("derived") == "foxglove" or ch.topic in TOPICS


def convert(src: str, dst: str, *, skip_corrupt: bool = False) -> int:
    """Copy ``src`` to ``dst`` (same schemas, channels, messages, metadata) adding the Foxglove channels;
    returns the number of Foxglove messages written.  Streaming (bounded memory)."""
    from mcap.writer import CompressionType, Writer

    from isac_ota.mcaplog.read import LogReader

    from .logmeta import read_run_config

    cfg, _ = read_run_config(src)
    reader = LogReader(src, skip_corrupt=skip_corrupt)
    fh = open(dst, "wb")
    w = Writer(fh, compression=CompressionType.ZSTD)
    w.start(profile="", library="isac-ota foxglove convert")
    fw = FoxgloveWriter(w)
    der = FoxgloveDeriver(cfg)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    meta_done: set = set()
    for m in reader:
        for name, md in reader.metadata.items():
            if name not in meta_done:
                w.add_metadata(name, md)
                meta_done.add(name)
        ch = reader.channels[m.channel_id]
        if _derived(ch):   # derived again below, from the frames
            continue
        cid = channels.get(m.channel_id)
        if cid is None:
            sc = reader.schemas.get(ch.schema_id)
            sid = 0
            if sc is not None:
                sid = schemas.get(sc.id)
                if sid is None:
                    sid = schemas[sc.id] = w.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
            cid = channels[m.channel_id] = w.register_channel(topic=ch.topic, message_encoding=ch.message_encoding,
                                                              schema_id=sid, metadata=dict(ch.metadata))
        w.add_message(channel_id=cid, log_time=m.log_time_ns, publish_time=m.publish_time_ns, data=m.data,
                      sequence=m.sequence)
        if m.frame is not None:
            fw.write(der.on_frame(m.frame, m.log_time_ns))
    fw.write(der.flush())
    for name, md in reader.metadata.items():
        if name not in meta_done:
            w.add_metadata(name, md)
    w.finish()
    fh.close()
    return fw.messages
