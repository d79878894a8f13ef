"""The wire protocol (pure: no network): versioned protobuf frames, the key space, reject counting.

    from isac_ota.protocol import encode, decode, FrameError, BsRx, keys
    data = encode(BsRx("run1", k, t, "air", time.time_ns(), samples))
    frame = decode(keys.ul_rx("run1"), data)      # or decode(Kind.BS_RX, data)

Spec: docs/protocol.md.
"""
from . import keys
from .frames import (DL_SLOTS, FRAME_CLASSES, MAX_PERIOD, REASONS, SUPPORTED_VERSIONS, UL_SLOTS, BsRadarTx,
                     BsRx, ChannelState, Control, Diag, Dims, DlTx, Echo, Frame, FrameError, Log, Phase, PhaseEnd, Pose,
                     Sensing, UavRx, UplinkTx, UplinkBatch, UavRxBatch, PoseBatch, BsRxBatch,
                     DlTxBatch, BsRadarTxBatch, BATCH_KINDS, decode, encode, peek_header, seal, to_message)
from .rejects import RejectCounter
from .schema import (MAGIC, PACKAGE, PROTOCOL_VERSION, Command, Kind, SampleType, file_descriptor_set,
                     kind_of_schema, message_class, proto_source, schema_name)

__all__ = [
    "keys", "encode", "decode", "FrameError", "RejectCounter", "Dims", "Frame", "FRAME_CLASSES",
    "UplinkTx", "BsRx", "BsRadarTx", "DlTx", "UavRx", "Echo", "ChannelState", "Pose", "Sensing", "Diag",
    "Control", "Log", "PhaseEnd", "Phase", "UplinkBatch", "UavRxBatch", "PoseBatch", "BsRxBatch", "DlTxBatch", "BsRadarTxBatch", "BATCH_KINDS",
    "Kind", "Command", "SampleType", "PROTOCOL_VERSION", "SUPPORTED_VERSIONS",
    "PACKAGE", "MAGIC", "REASONS", "UL_SLOTS", "DL_SLOTS", "MAX_PERIOD", "file_descriptor_set",
    "message_class", "schema_name", "kind_of_schema", "proto_source", "to_message", "seal", "peek_header",
]
