"""The protobuf schema of the wire protocol, built in Python at import (no generated code).

One ``.proto`` file, ``isac_ota/v1/frames.proto``, package ``isac_ota.v1``: one message per traffic
kind, each starting with ``Header header = 1``, plus the shared ``ComplexArray`` and the enums.
The descriptors live in a private ``DescriptorPool`` so they cannot clash with anything else
loaded in the process.  ``file_descriptor_set()`` is what an MCAP schema record carries
(encoding ``protobuf``), so Foxglove and the ``mcap-protobuf-support`` decoder read logs without
this package.  ``proto_source()`` renders the same schema as ``.proto`` text (docs/protocol.md).

Field numbers are forever: a field may be added (new number), never renumbered or re-typed
without bumping ``PROTOCOL_VERSION`` and the package name (see docs/protocol.md, Versioning).
"""
from __future__ import annotations

import enum

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "isac_ota.v1"
FILE_NAME = "isac_ota/v1/frames.proto"
PROTOCOL_VERSION = 1
MAGIC = 0x49534143  # b"ISAC" read as a big-endian u32; on the wire a little-endian fixed32
CRC_FIELD = 2047  # fixed32 crc32 trailer field present in every frame message (see frames.py)


class Kind(enum.IntEnum):
    """Traffic kinds; values are the ``isac_ota.v1.Kind`` enum numbers on the wire."""
    UPLINK_TX = 1
    BS_RX = 2
    BS_RADAR_TX = 3
    DL_TX = 4
    UAV_RX = 5
    ECHO = 6
    CHANNEL_STATE = 7
    POSE = 8
    SENSING = 9
    DIAG = 10
    CONTROL = 11
    LOG = 12
    # batched kinds (protocol 1, added: a decoder that does not know them rejects them as 'kind')
    UPLINK_BATCH = 13
    UAV_RX_BATCH = 14
    POSE_BATCH = 15
    BS_RX_BATCH = 16
    DL_TX_BATCH = 17
    BS_RADAR_TX_BATCH = 18


class SampleType(enum.IntEnum):
    C64 = 0   # complex64: little-endian float32 pairs (re, im)
    C128 = 1  # complex128: little-endian float64 pairs (re, im)


class Phase(enum.IntEnum):
    """The phase a ``PhaseEnd`` closes (``isac_ota.v1.Phase``)."""
    UL = 1   # uplink: the BS may close its uplink of the period
    DL = 2   # downlink: the agents may apply, the BS may close its echo


class Command(enum.IntEnum):
    START = 1
    STOP = 2
    CONFIG = 4   # 3 (STEP) is reserved: nothing ever sent it


# message name per kind (schema name in MCAP is PACKAGE + "." + this)
MESSAGE_NAMES = {
    Kind.UPLINK_TX: "UplinkTx",
    Kind.BS_RX: "BsRx",
    Kind.BS_RADAR_TX: "BsRadarTx",
    Kind.DL_TX: "DlTx",
    Kind.UAV_RX: "UavRx",
    Kind.ECHO: "Echo",
    Kind.CHANNEL_STATE: "ChannelState",
    Kind.POSE: "Pose",
    Kind.SENSING: "Sensing",
    Kind.DIAG: "Diag",
    Kind.CONTROL: "Control",
    Kind.LOG: "Log",
    Kind.UPLINK_BATCH: "UplinkBatch",
    Kind.UAV_RX_BATCH: "UavRxBatch",
    Kind.POSE_BATCH: "PoseBatch",
    Kind.BS_RX_BATCH: "BsRxBatch",
    Kind.DL_TX_BATCH: "DlTxBatch",
    Kind.BS_RADAR_TX_BATCH: "BsRadarTxBatch",
}

_F = descriptor_pb2.FieldDescriptorProto
_T = {
    "double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "int64": _F.TYPE_INT64, "uint64": _F.TYPE_UINT64,
    "uint32": _F.TYPE_UINT32, "fixed32": _F.TYPE_FIXED32, "bool": _F.TYPE_BOOL, "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# (name, number, type, repeated, comment); type is a scalar name, "enum:X" or "msg:X"
_COMMON_TAIL = [("crc32", CRC_FIELD, "fixed32", False,
                 "CRC-32 (zlib) of every byte before this field; always the last 6 bytes of a frame")]
_HEADER_FIELD = ("header", 1, "msg:Header", False, "")

_MESSAGES: dict[str, tuple[str, list]] = {
    "Header": ("Common envelope of every frame.", [
        ("magic", 1, "fixed32", False, "0x49534143 ('ISAC')"),
        ("version", 2, "uint32", False, "PROTOCOL_VERSION"),
        ("kind", 3, "enum:Kind", False, "must match the message type and the key"),
        ("run", 4, "string", False, "run id, as in the key"),
        ("period", 5, "uint64", False, "control period k (0-based)"),
        ("slot", 6, "uint32", False, "slot t (0-based): uplink 0..5, downlink 0..2, else 0"),
        ("sender", 7, "string", False, "sending process id, e.g. 'bs', 'air', 'agent-0'"),
        ("t_send_ns", 8, "int64", False, "send time, ns since the Unix epoch (time.time_ns())"),
        ("seq", 9, "uint64", False, "optional per-sender sequence number (0 = unused)"),
    ]),
    "ComplexArray": ("A complex array: row-major, little-endian interleaved (re, im).", [
        ("dtype", 1, "enum:SampleType", False, "SAMPLE_C64 (8 bytes/sample) or SAMPLE_C128 (16)"),
        ("shape", 2, "uint32", True, "declared shape; len(data) == prod(shape) * itemsize"),
        ("data", 3, "bytes", False, "packed samples"),
    ]),
    "UplinkTx": ("One UAV's uplink transmission in slot t of period k.", [
        _HEADER_FIELD,
        ("uav", 2, "uint32", False, "UAV index n (0-based)"),
        ("samples", 3, "msg:ComplexArray", False, "shape [1]: gamma * y[t]"),
    ]),
    "BsRx": ("The BS's received superposition for uplink slot t.", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nr]"),
    ]),
    "BsRadarTx": ("The BS's radar emission during uplink slot t.", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nt]"),
        ("beam_angle", 3, "double", False, "look direction (rad)"),
    ]),
    "DlTx": ("The BS's downlink transmission for downlink slot t.", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nt]: W_T u~[t] + v s[t]"),
        ("a_re", 3, "double", False, "receive scaling a (real part)"),
        ("a_im", 4, "double", False, "receive scaling a (imaginary part)"),
    ]),
    "UavRx": ("One UAV's received downlink sample for slot t.", [
        _HEADER_FIELD,
        ("uav", 2, "uint32", False, "UAV index n (0-based)"),
        ("samples", 3, "msg:ComplexArray", False, "shape [1]: z[t]"),
        ("a_re", 4, "double", False, "the slot's receive scaling a (real part), as the channel emulator delivers it"),
        ("a_im", 5, "double", False, "the slot's receive scaling a (imaginary part)"),
    ]),
    "Echo": ("The downlink radar echo at the BS for downlink slot t.", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nr]"),
    ]),
    "ChannelState": ("Channel state for the BS, period k.", [
        _HEADER_FIELD,
        ("h_ul", 2, "msg:ComplexArray", False, "shape [Nr, N]"),
        ("h_dl", 3, "msg:ComplexArray", False, "shape [N, Nt]"),
        ("g", 4, "msg:ComplexArray", False, "shape [Nr, Nt]"),
        ("csi_error_std", 5, "double", False, "relative std of the estimate error (0 = perfect)"),
    ]),
    "Pose": ("Ground-truth state of one UAV at period k.", [
        _HEADER_FIELD,
        ("uav", 2, "uint32", False, "UAV index n (0-based)"),
        ("state", 3, "double", True, "6: x, y, z, vx, vy, vz"),
        ("reference", 4, "double", True, "6: reference state"),
        ("control", 5, "double", True, "0 or 3: the control applied at period k"),
    ]),
    "Sensing": ("The BS's sensing estimates for period k.", [
        _HEADER_FIELD,
        ("alpha_ul", 2, "double", False, "uplink angle estimate (rad)"),
        ("alpha_dl", 3, "double", False, "downlink angle estimate (rad)"),
        ("snr_db", 4, "double", False, "achieved sensing SNR (dB)"),
        ("spectrum_ul", 5, "float", True, "optional uplink MUSIC spectrum on the grid"),
        ("spectrum_dl", 6, "float", True, "optional downlink MUSIC spectrum on the grid"),
        ("grid_start", 7, "double", False, "first grid angle (rad)"),
        ("grid_stop", 8, "double", False, "last grid angle (rad)"),
    ]),
    "PhaseEnd": ("The channel emulator's end of a phase of period k (in its DIAG): what it delivered, so receivers close at once.", [
        ("phase", 1, "enum:Phase", False, "PHASE_UL or PHASE_DL"),
        ("sent", 2, "uint32", True, "UL: the slots delivered to the BS (BS_RX / BS_RX_BATCH), < 6"),
        ("uav_lost", 3, "uint32", False, "UL: UAV samples lost on their links this period"),
        ("missing", 4, "uint32", False, "UL: UAV samples never received by the channel emulator this period"),
        ("late_total", 5, "uint64", False, "frames the channel emulator dropped as late since the start of the run"),
        ("lost_uavs", 6, "uint32", True, "DL: the lost (uav, slot) pairs, uav part (the channel emulator will not deliver them)"),
        ("lost_slots", 7, "uint32", True, "DL: the lost (uav, slot) pairs, slot part (< 3; as long as lost_uavs)"),
        ("slots", 8, "uint32", True, "DL: the slots the channel emulator received from the BS and passed on (< 3)"),
        ("echo", 9, "uint32", True, "DL: the slots whose ECHO the channel emulator sent the BS (< 3)"),
    ]),
    "Diag": ("BS (or any process's) diagnostics for period k.", [
        _HEADER_FIELD,
        ("t_uplink_ms", 2, "double", False, "uplink phase duration"),
        ("t_sensing_ms", 3, "double", False, "sensing (W_S, MUSIC) duration"),
        ("t_solve_ms", 4, "double", False, "downlink solver duration"),
        ("t_downlink_ms", 5, "double", False, "downlink phase duration"),
        ("t_period_ms", 6, "double", False, "whole period latency"),
        ("snr_db", 7, "double", False, "achieved downlink SNR (dB)"),
        ("lost_slots", 8, "uint32", False, "uplink slots missing this period"),
        ("lost_slots_total", 9, "uint64", False, "since the start of the run"),
        ("deadline_miss", 10, "bool", False, "this period missed its deadline"),
        ("deadline_misses_total", 11, "uint64", False, "since the start of the run"),
        ("solver_status", 12, "string", False, "'optimal', 'max_iter', 'time-limit' (real-time deadline: best feasible point), 'failed', 'skipped', 'ideal'"),
        ("solver_iterations", 13, "uint32", False, "SCA iterations"),
        ("objective", 14, "double", False, "solver objective"),
        ("extra_json", 15, "string", False, "free-form, untyped report fields, a JSON object (or empty); nothing decides on them"),
        ("phase_end", 16, "msg:PhaseEnd", False, "set only by the channel emulator (sender 'air'): the end of a phase (decides when the BS and agents close it)"),
    ]),
    "Control": ("Run control.", [
        _HEADER_FIELD,
        ("command", 2, "enum:Command", False, "START, STOP or CONFIG"),
        ("target_period", 3, "uint64", False, "START: the run's last period K - 1 (the launcher sets it; no process reads it)"),
        ("config_json", 4, "string", False, "CONFIG / START: the scenario as JSON (or empty)"),
    ]),
    "Log": ("One process log line.", [
        _HEADER_FIELD,
        ("level", 2, "uint32", False, "Python logging level (10 debug .. 50 critical)"),
        ("logger", 3, "string", False, "logger name"),
        ("message", 4, "string", False, "the formatted message"),
        ("file", 5, "string", False, "source file (or empty)"),
        ("line", 6, "uint32", False, "source line (or 0)"),
    ]),
    "UplinkBatch": ("All uplink samples of period k from one agent process (emulation.batch).", [
        _HEADER_FIELD,
        ("uavs", 2, "uint32", True, "the n UAV indices, strictly increasing"),
        ("samples", 3, "msg:ComplexArray", False, "shape [n, 6]: row i = gamma * y[0..5] of uavs[i]"),
    ]),
    "UavRxBatch": ("The downlink of period k for one agent process's UAVs (emulation.batch).", [
        _HEADER_FIELD,
        ("uavs", 2, "uint32", True, "the n UAV indices, strictly increasing"),
        ("samples", 3, "msg:ComplexArray", False, "shape [n, 3]: z[0..2] of uavs[i] (0 where lost)"),
        ("scale", 4, "msg:ComplexArray", False, "shape [3]: the receive scaling of each slot (a or a s_t; 0 for a slot never sent)"),
        ("received", 5, "bool", True, "n*3 row-major: sample delivered (false = lost on dl/<n>, or slot never sent)"),
        ("agent", 6, "string", False, "the receiving agent process (= the key's <process>)"),
    ]),
    "PoseBatch": ("Ground truth of one agent process's UAVs at period k (emulation.batch).", [
        _HEADER_FIELD,
        ("uavs", 2, "uint32", True, "the n UAV indices, strictly increasing"),
        ("states", 3, "double", True, "n*6 row-major"),
        ("references", 4, "double", True, "n*6 row-major"),
        ("controls", 5, "double", True, "0 or n*3 row-major: the controls applied at period k"),
    ]),
    "BsRxBatch": ("The BS's received superpositions of the uplink slots of period k (emulation.batch).", [
        _HEADER_FIELD,
        ("slots", 2, "uint32", True, "the m delivered slots, strictly increasing (lost slots left out)"),
        ("samples", 3, "msg:ComplexArray", False, "shape [Nr, m]: column j = slot slots[j]"),
    ]),
    "DlTxBatch": ("The BS's 3 downlink transmissions of period k (emulation.batch).", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nt, 3] (ideal downlink: [N, 3])"),
        ("scale", 3, "msg:ComplexArray", False, "shape [3]: the receive scaling of each slot"),
    ]),
    "BsRadarTxBatch": ("The BS's radar emission during the 6 uplink slots of period k (emulation.batch).", [
        _HEADER_FIELD,
        ("samples", 2, "msg:ComplexArray", False, "shape [Nt, 6]: column t = slot t"),
        ("beam_angle", 3, "double", False, "look direction (rad)"),
    ]),
}

_ENUMS = {
    "Kind": [("KIND_UNSPECIFIED", 0)] + [(k.name, k.value) for k in Kind],
    "SampleType": [("SAMPLE_C64", 0), ("SAMPLE_C128", 1)],
    "Phase": [("PHASE_UNSPECIFIED", 0)] + [("PHASE_" + p.name, p.value) for p in Phase],
    "Command": [("COMMAND_UNSPECIFIED", 0)] + [("CMD_" + c.name, c.value) for c in Command],
}
# enum values removed: (number, name), never to be reused (docs/protocol.md, Versioning)
_RESERVED = {"Command": [(3, "CMD_STEP")]}

_FRAME_MESSAGES = set(MESSAGE_NAMES.values())


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    for ename, values in _ENUMS.items():
        e = fdp.enum_type.add(name=ename)
        for vname, num in values:
            e.value.add(name=vname, number=num)
        for num, vname in _RESERVED.get(ename, ()):
            e.reserved_range.add(start=num, end=num)   # inclusive, for enums
            e.reserved_name.append(vname)
    for mname, (_, fields) in _MESSAGES.items():
        m = fdp.message_type.add(name=mname)
        allf = list(fields) + (_COMMON_TAIL if mname in _FRAME_MESSAGES else [])
        for name, num, typ, repeated, _c in allf:
            f = m.field.add(name=name, number=num,
                            label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
            if typ.startswith("msg:"):
                f.type = _F.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{typ[4:]}"
            elif typ.startswith("enum:"):
                f.type = _F.TYPE_ENUM
                f.type_name = f".{PACKAGE}.{typ[5:]}"
            else:
                f.type = _T[typ]
    return fdp


_FILE_PROTO = _build_file()
_POOL = descriptor_pool.DescriptorPool()
_FILE_DESC = _POOL.Add(_FILE_PROTO)

HeaderMsg = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.Header"))
ComplexArrayMsg = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.ComplexArray"))
MESSAGE_CLASSES = {
    kind: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))
    for kind, name in MESSAGE_NAMES.items()
}
_SCHEMA_TO_KIND = {f"{PACKAGE}.{name}": kind for kind, name in MESSAGE_NAMES.items()}


def message_class(kind: Kind):
    """The protobuf message class of ``kind``."""
    return MESSAGE_CLASSES[Kind(kind)]


def schema_name(kind: Kind) -> str:
    """Full protobuf name of ``kind``'s message, the MCAP schema name (e.g. 'isac_ota.v1.BsRx')."""
    return f"{PACKAGE}.{MESSAGE_NAMES[Kind(kind)]}"


def kind_of_schema(name: str) -> Kind | None:
    """Inverse of ``schema_name`` (None for a name outside this package version)."""
    return _SCHEMA_TO_KIND.get(name)


def file_descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` of the protocol (no dependencies): an MCAP protobuf schema."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.add().CopyFrom(_FILE_PROTO)
    return fds.SerializeToString()


def proto_source() -> str:
    """The schema as ``.proto`` text (for docs and for users of other languages)."""
    out = ['syntax = "proto3";', f"package {PACKAGE};", ""]
    for ename, values in _ENUMS.items():
        out.append(f"enum {ename} {{")
        out += [f"  {v} = {n};" for v, n in values]
        for num, vname in _RESERVED.get(ename, ()):
            out += [f"  reserved {num};", f'  reserved "{vname}";']
        out += ["}", ""]
    for mname, (doc, fields) in _MESSAGES.items():
        out.append(f"// {doc}")
        out.append(f"message {mname} {{")
        allf = list(fields) + (_COMMON_TAIL if mname in _FRAME_MESSAGES else [])
        for name, num, typ, repeated, comment in allf:
            t = typ.split(":", 1)[1] if ":" in typ else typ
            line = f"  {'repeated ' if repeated else ''}{t} {name} = {num};"
            out.append(line + (f"  // {comment}" if comment else ""))
        out += ["}", ""]
    return "\n".join(out)
