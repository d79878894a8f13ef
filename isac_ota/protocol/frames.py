"""Frame objects, ``encode`` and ``decode`` (pure: no network, no I/O).

A frame on the wire is the protobuf serialization of its kind's message (``schema.py``), fields in
field-number order (what every protobuf library emits), followed by a 6-byte trailer that is
itself a protobuf field: ``crc32`` (field 2047, fixed32) = zlib CRC-32 of all the bytes before it.
The trailer lets a decoder tell a truncated frame from a corrupt one; a protobuf decoder that knows
nothing of it (Foxglove) just sees one more field.

``decode`` checks, in this order, and raises ``FrameError(reason)`` at the first failure:

=============  ==========================================================================
reason         meaning
=============  ==========================================================================
``key``        the key is not in the key space, or disagrees with the frame (run, uav, sender)
``parse``      not a frame of this protocol (no magic), corrupt bytes, CRC mismatch, bad UTF-8,
               bad JSON in a JSON field
``truncated``  the bytes end early (header cut, or the CRC trailer missing)
``version``    header.version is not a supported version
``kind``       header.kind is not the kind the key / caller expects
``range``      period, slot, uav, level, command, enum value, string id or time out of range
``size``       a declared shape wrong for the kind (or the run's dims), data length != shape,
               wrong number of state entries, oversized strings or spectra
``nan``        a non-finite value (NaN or inf) in samples or any float field
=============  ==========================================================================
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import struct
import sys
import zlib
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np
from google.protobuf.message import DecodeError

from isac_ota.constants import DL_SLOTS, UL_SLOTS

from . import keys
from .schema import (CRC_FIELD, MAGIC, PROTOCOL_VERSION, Command, HeaderMsg, Kind, Phase,
                     SampleType, message_class)

SUPPORTED_VERSIONS = frozenset({PROTOCOL_VERSION})
REASONS = ("key", "parse", "truncated", "version", "kind", "range", "size", "nan")

MAX_PERIOD = 10_000_000  # scenario swarm.periods upper bound
MAX_UAVS = 10_000  # scenario swarm.uavs upper bound
MAX_ANTENNAS = 4096  # scenario bs.antennas_* upper bound
MAX_GRID = 10_000_000  # scenario radar.music_grid upper bound
MAX_TEXT = 65_536  # characters in a log message / JSON field
PERIOD_LOOKAHEAD = 8  # a role accepts frames at most this many periods ahead of where the run is
                      # (its window: a frame for period 9,999,999 must not move any state)
ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")  # run and sender ids (one key chunk)
_LITTLE = sys.byteorder == "little"
_GOOD_IDS: set = set()  # ids already matched (a run has few); bounded below

_TRAILER_TAG = b"\xfd\x7f"  # varint of (CRC_FIELD << 3) | 5 (fixed32 wire type)
assert CRC_FIELD == 2047
_MAX_HEADER = 512  # bytes; a header is ~40 + len(run) + len(sender)
_TRAILER_LEN = len(_TRAILER_TAG) + 4
_MAGIC_LE = struct.pack("<I", MAGIC)

class FrameError(ValueError):
    """A frame that fails validation. ``reason`` is one of ``REASONS``; ``detail`` is for humans."""

    def __init__(self, reason: str, detail: str = "", kind: Kind | None = None):
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        self.kind = kind


class Dims(NamedTuple):
    """The run's dimensions; pass to ``decode(..., dims=)`` to also check shapes against them.
    Any entry may be None (not checked)."""
    n: int | None = None    # N, UAVs
    nr: int | None = None   # Nr, BS receive antennas
    nt: int | None = None   # Nt, BS transmit antennas


# ------------------------------------------------------------------------------------------------
# frame objects: each kind's class carries its own encoding (``_fill``: frame -> message fields),
# validation and conversion back (``_read``: checked message -> frame), header slot range (``SLOTS``),
# size bound (``_payload_bytes``) and what the processes do with it (``SIGNAL_PATH``, ``DOWNLINK_TX``,
# ``BATCH``); its key, publisher and subscribers are its row of ``keys.KEY_SPACE``.  Adding a kind =
# a message in schema.py, a class here (in FRAME_CLASSES), a row in keys.KEY_SPACE, docs regenerated.
# ------------------------------------------------------------------------------------------------

@dataclass(eq=False)
class Frame:
    """Common envelope. ``period`` k and ``slot`` t are 0-based (the paper's t = slot + 1)."""
    KIND: ClassVar[Kind]
    SLOTS: ClassVar[int] = 1   # header.slot must be < SLOTS (uplink kinds 6, downlink kinds 3, others 0 only)
    SIGNAL_PATH: ClassVar[bool] = False   # samples or channel state of a period's slots: the Bus publishes it at
                                          # high priority and, in real time, drops it rather than send it late
    DOWNLINK_TX: ClassVar[bool] = False   # samples are the BS's downlink transmission: one per transmit antenna (Nt),
                                          # one per UAV (N) in the ideal downlink (decoded with those dims)
    BATCH: ClassVar[bool] = False         # a whole period in one frame (emulation.batch): header.slot 0
    run: str
    period: int
    slot: int
    sender: str
    t_send_ns: int
    seq: int = field(default=0, kw_only=True)

    @property
    def kind(self) -> Kind:
        return self.KIND

    def key(self, prefix: str = keys.DEFAULT_PREFIX, target: str = "all") -> str:
        """The key this frame is published on (``keys.key_for``)."""
        return keys.key_for(self, prefix, target)

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(np.asarray(a), np.asarray(b)):
                    return False
            elif a != b:
                return False
        return True

    # -- per-kind hooks (overridden by every kind) --
    def _fill(self, m, st: SampleType) -> None:
        """Write the kind-specific fields into message ``m`` (``st``: the wire sample type)."""
        raise NotImplementedError  # pragma: no cover

    @classmethod
    def _read(cls, m, env: tuple, seq: int, d: Dims, keyinfo) -> Frame:
        """Validate the kind-specific fields of the (header-checked) message ``m``; the frame object."""
        raise NotImplementedError  # pragma: no cover

    @classmethod
    def _payload_bytes(cls, n: int | None, nr: int | None, nt: int | None) -> int | None:
        """Upper bound of the kind-specific bytes at the run's dims (None: no dims-dependent bound)."""
        return None


def _check_uav(m, d: Dims, keyinfo) -> None:
    if m.uav >= MAX_UAVS or (d.n is not None and m.uav >= d.n):
        raise FrameError("range", f"uav {m.uav} out of range")
    if keyinfo is not None and keyinfo.uav != m.uav:
        raise FrameError("key", f"frame of uav {m.uav} on key of uav {keyinfo.uav}")


def _one_sample(a) -> complex:
    """The single complex sample of a shape-[1] ComplexArray (UPLINK_TX, UAV_RX), checked cheaply."""
    if tuple(a.shape) != (1,):
        raise FrameError("size", f"samples: shape {list(a.shape)}, expected [1]")
    if a.dtype not in (SampleType.C64, SampleType.C128):
        raise FrameError("range", f"samples: unknown sample type {a.dtype}")
    fmt = "<ff" if a.dtype == SampleType.C64 else "<dd"
    if len(a.data) != struct.calcsize(fmt):
        raise FrameError("size", f"samples: {len(a.data)} bytes for one sample")
    re_, im_ = struct.unpack(fmt, a.data)
    if not (math.isfinite(re_) and math.isfinite(im_)):
        raise FrameError("nan", "samples has non-finite samples")
    return complex(re_, im_)


_C, _F8 = 16, 9   # bytes per complex128 sample; per packed double (with slack)


@dataclass(eq=False)
class UplinkTx(Frame):
    """One UAV's transmission in uplink slot t of period k: gamma * y[t] (one complex sample)."""
    KIND: ClassVar[Kind] = Kind.UPLINK_TX
    SLOTS: ClassVar[int] = UL_SLOTS
    SIGNAL_PATH: ClassVar[bool] = True
    sample: complex
    uav: int

    def _fill(self, m, st):
        m.uav = int(self.uav)
        _put_array(m.samples, np.array([self.sample]), st)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        _check_uav(m, d, keyinfo)
        return cls(*env, _one_sample(m.samples), int(m.uav), seq=seq)


@dataclass(eq=False)
class _ReceivedAtBS(Frame):
    """One slot received at the BS's Nr antennas: samples complex (Nr,) (BS_RX, ECHO)."""
    SIGNAL_PATH: ClassVar[bool] = True
    samples: np.ndarray

    def _fill(self, m, st):
        _put_array(m.samples, self.samples, st)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        return cls(*env, _array("samples", m.samples, 1, (d.nr,)), seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nr is None else nr * _C


@dataclass(eq=False)
class BsRx(_ReceivedAtBS):
    """The BS's received superposition for uplink slot t: samples complex (Nr,)."""
    KIND: ClassVar[Kind] = Kind.BS_RX
    SLOTS: ClassVar[int] = UL_SLOTS


@dataclass(eq=False)
class _RadarEmission(Frame):
    """The BS's radar emission during uplink slots: samples complex (Nt,) one slot (BS_RADAR_TX) or
    (Nt, 6) the whole period (BS_RADAR_TX_BATCH), and the beam's angle."""
    SIGNAL_PATH: ClassVar[bool] = True
    SLOTS_PER_FRAME: ClassVar[int] = 1
    samples: np.ndarray
    beam_angle: float = 0.0

    def _fill(self, m, st):
        _put_array(m.samples, self.samples, st)
        m.beam_angle = float(self.beam_angle)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        shape = (d.nt,) if cls.SLOTS_PER_FRAME == 1 else (d.nt, cls.SLOTS_PER_FRAME)
        arr = _array("samples", m.samples, len(shape), shape)
        _finite("beam_angle", m.beam_angle)
        return cls(*env, arr, m.beam_angle, seq=seq)


@dataclass(eq=False)
class BsRadarTx(_RadarEmission):
    """The BS's radar emission during uplink slot t: samples complex (Nt,)."""
    KIND: ClassVar[Kind] = Kind.BS_RADAR_TX
    SLOTS: ClassVar[int] = UL_SLOTS

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nt is None else nt * _C


@dataclass(eq=False)
class DlTx(Frame):
    """The BS's downlink transmission for downlink slot t: samples complex (Nt,), receive scaling a."""
    KIND: ClassVar[Kind] = Kind.DL_TX
    SLOTS: ClassVar[int] = DL_SLOTS
    SIGNAL_PATH: ClassVar[bool] = True
    DOWNLINK_TX: ClassVar[bool] = True
    samples: np.ndarray
    a: complex

    def _fill(self, m, st):
        _put_array(m.samples, self.samples, st)
        a = complex(self.a)
        m.a_re, m.a_im = a.real, a.imag

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        arr = _array("samples", m.samples, 1, (d.nt,))
        _finite("a", m.a_re, m.a_im)
        return cls(*env, arr, complex(m.a_re, m.a_im), seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nt is None else nt * _C


@dataclass(eq=False)
class UavRx(Frame):
    """One UAV's received downlink sample z[t] for slot t and the slot's receive scaling a, both as the
    channel emulator delivers them (the agent takes a from here, not from the BS's DL_TX: one path, through the channel emulator)."""
    KIND: ClassVar[Kind] = Kind.UAV_RX
    SLOTS: ClassVar[int] = DL_SLOTS
    SIGNAL_PATH: ClassVar[bool] = True
    sample: complex
    uav: int
    a: complex = 0j

    def _fill(self, m, st):
        m.uav = int(self.uav)
        _put_array(m.samples, np.array([self.sample]), st)
        a = complex(self.a)
        m.a_re, m.a_im = a.real, a.imag

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        _check_uav(m, d, keyinfo)
        z = _one_sample(m.samples)
        _finite("a", m.a_re, m.a_im)
        return cls(*env, z, int(m.uav), complex(m.a_re, m.a_im), seq=seq)


@dataclass(eq=False)
class Echo(_ReceivedAtBS):
    """The downlink radar echo at the BS for downlink slot t: samples complex (Nr,)."""
    KIND: ClassVar[Kind] = Kind.ECHO
    SLOTS: ClassVar[int] = DL_SLOTS


@dataclass(eq=False)
class ChannelState(Frame):
    """Channel state for the BS for period k: H_ul (Nr, N), H_dl (N, Nt), G (Nr, Nt)."""
    KIND: ClassVar[Kind] = Kind.CHANNEL_STATE
    SIGNAL_PATH: ClassVar[bool] = True
    h_ul: np.ndarray
    h_dl: np.ndarray
    g: np.ndarray
    csi_error_std: float = 0.0

    def _fill(self, m, st):
        _put_array(m.h_ul, self.h_ul, st)
        _put_array(m.h_dl, self.h_dl, st)
        _put_array(m.g, self.g, st)
        m.csi_error_std = float(self.csi_error_std)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        h_ul = _array("h_ul", m.h_ul, 2, (d.nr, d.n))
        nr, n = h_ul.shape
        h_dl = _array("h_dl", m.h_dl, 2, (n, d.nt))
        nt = h_dl.shape[1]
        g = _array("g", m.g, 2, (nr, nt))
        if nr > MAX_ANTENNAS or nt > MAX_ANTENNAS or n > MAX_UAVS:
            raise FrameError("size", f"dims Nr={nr}, N={n}, Nt={nt} beyond limits")
        _finite("csi_error_std", m.csi_error_std)
        if m.csi_error_std < 0:
            raise FrameError("range", f"csi_error_std {m.csi_error_std} < 0")
        return cls(*env, h_ul, h_dl, g, m.csi_error_std, seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nr is None or n is None or nt is None else (nr * n + n * nt + nr * nt) * _C


@dataclass(eq=False)
class Pose(Frame):
    """Ground truth of one UAV at period k: state (6,), reference (6,), optional control (3,)."""
    KIND: ClassVar[Kind] = Kind.POSE
    uav: int
    state: np.ndarray
    reference: np.ndarray
    control: np.ndarray | None = None

    def _fill(self, m, st):
        m.uav = int(self.uav)
        m.state.extend(_opt(self.state, np.float64).tolist())
        m.reference.extend(_opt(self.reference, np.float64).tolist())
        m.control.extend(_opt(self.control, np.float64).tolist())

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        _check_uav(m, d, keyinfo)
        state = _floats("state", m.state, (6,))
        ref = _floats("reference", m.reference, (6,))
        ctl = _floats("control", m.control, (0, 3))
        return cls(*env, int(m.uav), state, ref, ctl if len(ctl) else None, seq=seq)


@dataclass(eq=False)
class Sensing(Frame):
    """Sensing estimates for period k; MUSIC spectra optional (float32 on the wire)."""
    KIND: ClassVar[Kind] = Kind.SENSING
    alpha_ul: float
    alpha_dl: float
    snr_db: float
    spectrum_ul: np.ndarray | None = None
    spectrum_dl: np.ndarray | None = None
    grid_start: float = 0.0
    grid_stop: float = math.pi

    def _fill(self, m, st):
        m.alpha_ul, m.alpha_dl, m.snr_db = float(self.alpha_ul), float(self.alpha_dl), float(self.snr_db)
        m.spectrum_ul.extend(_opt(self.spectrum_ul, np.float32).tolist())
        m.spectrum_dl.extend(_opt(self.spectrum_dl, np.float32).tolist())
        m.grid_start, m.grid_stop = float(self.grid_start), float(self.grid_stop)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        _finite("sensing", m.alpha_ul, m.alpha_dl, m.snr_db, m.grid_start, m.grid_stop)
        sul = _floats("spectrum_ul", m.spectrum_ul, (), np.float32, MAX_GRID)
        sdl = _floats("spectrum_dl", m.spectrum_dl, (), np.float32, MAX_GRID)
        return cls(*env, m.alpha_ul, m.alpha_dl, m.snr_db, sul if len(sul) else None,
                   sdl if len(sdl) else None, m.grid_start, m.grid_stop, seq=seq)


@dataclass(frozen=True)
class PhaseEnd:
    """The channel emulator's end of a phase of period k (sender ``air``), carried in its DIAG (``Diag.phase_end``): the BS closes its
    uplink on ``Phase.UL`` (every slot in ``sent`` in), the agents apply and the BS closes its echo on
    ``Phase.DL`` (every sample not in ``lost`` of the ``slots``, every echo in ``echo``)."""
    phase: Phase
    sent: tuple[int, ...] = ()                 # UL: slots delivered to the BS
    uav_lost: int = 0                          # UL: UAV samples lost on their links
    missing: int = 0                           # UL: UAV samples never received
    late_total: int = 0                        # the channel emulator's late frames so far
    lost: tuple[tuple[int, int], ...] = ()     # DL: (uav, slot) pairs the channel emulator will not deliver
    slots: tuple[int, ...] = ()                # DL: slots the channel emulator passed on
    echo: tuple[int, ...] = ()                 # DL: slots whose echo went out

    @property
    def dl_lost(self) -> int:
        """DL: the number of downlink samples lost."""
        return len(self.lost)

    def _fill(self, m) -> None:
        m.phase = int(self.phase)
        m.sent.extend(int(t) for t in self.sent)
        m.uav_lost, m.missing, m.late_total = int(self.uav_lost), int(self.missing), int(self.late_total)
        m.lost_uavs.extend(int(n) for n, _ in self.lost)
        m.lost_slots.extend(int(t) for _, t in self.lost)
        m.slots.extend(int(t) for t in self.slots)
        m.echo.extend(int(t) for t in self.echo)

    @classmethod
    def _read(cls, m, d: Dims) -> PhaseEnd:
        if m.phase not in Phase._value2member_map_:
            raise FrameError("range", f"phase_end.phase {m.phase}")
        sent, slots, echo = _slot_list("sent", m.sent, UL_SLOTS), _slot_list("slots", m.slots, DL_SLOTS), \
            _slot_list("echo", m.echo, DL_SLOTS)
        if len(m.lost_uavs) != len(m.lost_slots):
            raise FrameError("size", f"phase_end: {len(m.lost_uavs)} lost_uavs, {len(m.lost_slots)} lost_slots")
        hi = MAX_UAVS if d.n is None else d.n
        if len(m.lost_uavs) > hi * DL_SLOTS:
            raise FrameError("size", f"phase_end: {len(m.lost_uavs)} lost pairs")
        if any(n >= hi for n in m.lost_uavs) or any(t >= DL_SLOTS for t in m.lost_slots):
            raise FrameError("range", "phase_end: lost pair out of range")
        return cls(Phase(m.phase), sent, int(m.uav_lost), int(m.missing), int(m.late_total),
                   tuple(zip(map(int, m.lost_uavs), map(int, m.lost_slots))), slots, echo)

    @classmethod
    def from_legacy_extra(cls, extra: dict) -> PhaseEnd | None:
        """The end of a phase as DIAGs written before the typed field carried it (``extra.phase`` 'ul' / 'dl'
        and its JSON keys), or None: old logs read the same."""
        try:
            phase = {"ul": Phase.UL, "dl": Phase.DL}[extra["phase"]]
            return cls(phase, tuple(int(t) for t in extra.get("sent", ())), int(extra.get("ul_uav_lost", 0)),
                       int(extra.get("ul_missing", 0)), int(extra.get("late_total", 0)),
                       tuple((int(n), int(t)) for n, t in extra.get("lost", ())),
                       tuple(int(t) for t in extra.get("slots", ())), tuple(int(t) for t in extra.get("echo", ())))
        except (KeyError, TypeError, ValueError):
            return None


_LEGACY_PHASE_KEYS = ("phase", "sent", "ul_uav_lost", "ul_missing", "late_total", "dl_lost", "lost", "slots", "echo")


def _slot_list(name: str, values, slots: int) -> tuple[int, ...]:
    if len(values) > slots:
        raise FrameError("size", f"phase_end.{name}: {len(values)} entries > {slots}")
    if any(t >= slots for t in values):
        raise FrameError("range", f"phase_end.{name}: slot out of range")
    return tuple(int(t) for t in values)


_DIAG_FLOATS = ("t_uplink_ms", "t_sensing_ms", "t_solve_ms", "t_downlink_ms", "t_period_ms", "snr_db", "objective")
_DIAG_INTS = ("lost_slots", "lost_slots_total", "deadline_misses_total", "solver_iterations")


@dataclass(eq=False)
class Diag(Frame):
    """Diagnostics for period k (timings in ms, SNR, lost slots, deadline misses, solver status)."""
    KIND: ClassVar[Kind] = Kind.DIAG
    t_uplink_ms: float = 0.0
    t_sensing_ms: float = 0.0
    t_solve_ms: float = 0.0
    t_downlink_ms: float = 0.0
    t_period_ms: float = 0.0
    snr_db: float = 0.0
    lost_slots: int = 0
    lost_slots_total: int = 0
    deadline_miss: bool = False
    deadline_misses_total: int = 0
    solver_status: str = ""
    solver_iterations: int = 0
    objective: float = 0.0
    extra: dict = field(default_factory=dict)   # free-form report fields (final stats, reasons); nothing decides on them
    phase_end: PhaseEnd | None = None            # the channel emulator's end of a phase (typed)

    def _fill(self, m, st):
        for name in _DIAG_FLOATS:
            setattr(m, name, float(getattr(self, name)))
        for name in _DIAG_INTS:
            setattr(m, name, int(getattr(self, name)))
        m.deadline_miss = bool(self.deadline_miss)
        m.solver_status = self.solver_status
        m.extra_json = json.dumps(self.extra, sort_keys=True, allow_nan=False) if self.extra else ""
        if self.phase_end is not None:
            self.phase_end._fill(m.phase_end)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        times = (m.t_uplink_ms, m.t_sensing_ms, m.t_solve_ms, m.t_downlink_ms, m.t_period_ms)
        _finite("diag", *times, m.snr_db, m.objective)
        if min(times) < 0:
            raise FrameError("range", "negative timing")
        extra = _json("extra_json", m.extra_json) or {}
        if m.HasField("phase_end"):
            phase_end = PhaseEnd._read(m.phase_end, d)
        elif "phase" in extra:   # written before the typed field (protocol 1 logs): read the same
            phase_end = PhaseEnd.from_legacy_extra(extra)
            if phase_end is not None:
                extra = {k: v for k, v in extra.items() if k not in _LEGACY_PHASE_KEYS}
        else:
            phase_end = None
        return cls(*env, *times, m.snr_db, m.lost_slots, m.lost_slots_total, m.deadline_miss,
                   m.deadline_misses_total, _text("solver_status", m.solver_status),
                   m.solver_iterations, m.objective, extra, phase_end, seq=seq)


@dataclass(eq=False)
class Control(Frame):
    """Run control: START / STOP / CONFIG (config = scenario dict); START's target_period is the run's last period."""
    KIND: ClassVar[Kind] = Kind.CONTROL
    command: Command
    target_period: int = 0
    config: dict | None = None

    def _fill(self, m, st):
        m.command = int(self.command)
        m.target_period = int(self.target_period)
        m.config_json = (json.dumps(self.config, sort_keys=True, allow_nan=False)
                         if self.config is not None else "")

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        if m.command not in Command._value2member_map_:
            raise FrameError("range", f"command {m.command}")
        if m.target_period > MAX_PERIOD:
            raise FrameError("range", f"target_period {m.target_period}")
        return cls(*env, Command(m.command), m.target_period, _json("config_json", m.config_json), seq=seq)


@dataclass(eq=False)
class Log(Frame):
    """One process log line (level: Python logging level)."""
    KIND: ClassVar[Kind] = Kind.LOG
    level: int
    message: str
    logger: str = ""
    file: str = ""
    line: int = 0

    def _fill(self, m, st):
        m.level, m.message = int(self.level), self.message
        m.logger, m.file, m.line = self.logger, self.file, int(self.line)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        if m.level > 100:
            raise FrameError("range", f"level {m.level}")
        return cls(*env, m.level, _text("message", m.message), _text("logger", m.logger),
                   _text("file", m.file), m.line, seq=seq)


# -- batched kinds (emulation.batch): one frame per period and agent process instead of one per
#    UAV and slot; the per-UAV / per-slot kinds above stay valid and interoperate.

def _uavs(m, d: Dims) -> np.ndarray:
    return _index_list("uavs", m.uavs, MAX_UAVS, d.n if d.n is not None else MAX_UAVS)


@dataclass(eq=False)
class UplinkBatch(Frame):
    """All uplink samples of period k of one agent process's UAVs: samples complex (n, 6)."""
    KIND: ClassVar[Kind] = Kind.UPLINK_BATCH
    SIGNAL_PATH: ClassVar[bool] = True
    BATCH: ClassVar[bool] = True
    uavs: np.ndarray          # (n,) int, strictly increasing
    samples: np.ndarray       # (n, 6) complex64: row i = gamma * y[0..5] of uavs[i]

    def _fill(self, m, st):
        m.uavs.extend(np.asarray(self.uavs).tolist())
        _put_array(m.samples, self.samples, st)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        uavs = _uavs(m, d)
        return cls(*env, uavs, _array("samples", m.samples, 2, (len(uavs), UL_SLOTS)), seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if n is None else n * (UL_SLOTS * _C + 5)


@dataclass(eq=False)
class UavRxBatch(Frame):
    """The downlink of period k for one agent process: z (n, 3), per-slot scaling (3,), received mask."""
    KIND: ClassVar[Kind] = Kind.UAV_RX_BATCH
    SIGNAL_PATH: ClassVar[bool] = True
    BATCH: ClassVar[bool] = True
    agent: str                # the receiving agent process (its key: dl/rxb/<agent>)
    uavs: np.ndarray          # (n,) int
    samples: np.ndarray       # (n, 3) complex64, 0 where not received
    scale: np.ndarray         # (3,) complex128: a (or a s_t) of each slot, 0 for a slot never sent
    received: np.ndarray      # (n, 3) bool

    def _fill(self, m, st):
        m.uavs.extend(np.asarray(self.uavs).tolist())
        _put_array(m.samples, self.samples, st)
        _put_array(m.scale, self.scale, SampleType.C128)   # exact: a is a double in DL_TX too
        m.received.extend(np.asarray(self.received, bool).ravel().tolist())
        m.agent = self.agent

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        uavs = _uavs(m, d)
        n = len(uavs)
        agent = m.agent
        if not ID_RE.match(agent):
            raise FrameError("range", f"agent id {agent!r}")
        if keyinfo is not None and keyinfo.target != agent:
            raise FrameError("key", f"batch for {agent!r} on key of {keyinfo.target!r}")
        arr = _array("samples", m.samples, 2, (n, DL_SLOTS))
        scale = _array("scale", m.scale, 1, (DL_SLOTS,))
        if len(m.received) != n * DL_SLOTS:
            raise FrameError("size", f"received: {len(m.received)} entries, expected {n * DL_SLOTS}")
        received = np.array(m.received, dtype=bool).reshape(n, DL_SLOTS)
        return cls(*env, agent, uavs, arr, scale, received, seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if n is None else n * (DL_SLOTS * _C + 5 + DL_SLOTS) + DL_SLOTS * _C + 64


@dataclass(eq=False)
class PoseBatch(Frame):
    """Ground truth of one agent process's UAVs at period k: states, references (n, 6), controls (n, 3)."""
    KIND: ClassVar[Kind] = Kind.POSE_BATCH
    BATCH: ClassVar[bool] = True
    uavs: np.ndarray
    states: np.ndarray
    references: np.ndarray
    controls: np.ndarray | None = None

    def poses(self) -> list[Pose]:
        """The equivalent per-UAV POSE frames."""
        env = (self.run, self.period, self.slot, self.sender, self.t_send_ns)
        return [Pose(*env, int(n), self.states[i], self.references[i],
                     None if self.controls is None else self.controls[i], seq=self.seq)
                for i, n in enumerate(self.uavs)]

    def _fill(self, m, st):
        m.uavs.extend(np.asarray(self.uavs).tolist())
        m.states.extend(_opt(self.states, np.float64).tolist())
        m.references.extend(_opt(self.references, np.float64).tolist())
        m.controls.extend(_opt(self.controls, np.float64).tolist())

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        uavs = _uavs(m, d)
        n = len(uavs)
        states = _floats("states", m.states, (6 * n,)).reshape(n, 6)
        refs = _floats("references", m.references, (6 * n,)).reshape(n, 6)
        ctl = _floats("controls", m.controls, (0, 3 * n))
        return cls(*env, uavs, states, refs, ctl.reshape(n, 3) if len(ctl) else None, seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if n is None else n * (15 * _F8 + 5)


@dataclass(eq=False)
class BsRxBatch(Frame):
    """The BS's received superpositions of period k: samples complex (Nr, m) for the m delivered ``slots``."""
    KIND: ClassVar[Kind] = Kind.BS_RX_BATCH
    SIGNAL_PATH: ClassVar[bool] = True
    BATCH: ClassVar[bool] = True
    slots: np.ndarray         # (m,) int, strictly increasing, < 6
    samples: np.ndarray       # (Nr, m) complex64

    def _fill(self, m, st):
        m.slots.extend(np.asarray(self.slots).tolist())
        _put_array(m.samples, self.samples, st)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        slots = _index_list("slots", m.slots, UL_SLOTS, UL_SLOTS)
        arr = _array("samples", m.samples, 2, (d.nr, len(slots)))
        return cls(*env, slots, arr, seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nr is None else nr * UL_SLOTS * _C + 64


@dataclass(eq=False)
class DlTxBatch(Frame):
    """The BS's 3 downlink transmissions of period k: samples complex (Nt, 3), per-slot scaling (3,)."""
    KIND: ClassVar[Kind] = Kind.DL_TX_BATCH
    SIGNAL_PATH: ClassVar[bool] = True
    DOWNLINK_TX: ClassVar[bool] = True
    BATCH: ClassVar[bool] = True
    samples: np.ndarray
    scale: np.ndarray         # (3,) complex128

    def _fill(self, m, st):
        _put_array(m.samples, self.samples, st)
        _put_array(m.scale, self.scale, SampleType.C128)

    @classmethod
    def _read(cls, m, env, seq, d, keyinfo):
        arr = _array("samples", m.samples, 2, (d.nt, DL_SLOTS))
        return cls(*env, arr, _array("scale", m.scale, 1, (DL_SLOTS,)), seq=seq)

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nt is None else nt * DL_SLOTS * _C + DL_SLOTS * _C


@dataclass(eq=False)
class BsRadarTxBatch(_RadarEmission):
    """The BS's radar emission during the 6 uplink slots of period k: samples complex (Nt, 6)."""
    KIND: ClassVar[Kind] = Kind.BS_RADAR_TX_BATCH
    BATCH: ClassVar[bool] = True
    SLOTS_PER_FRAME: ClassVar[int] = UL_SLOTS

    @classmethod
    def _payload_bytes(cls, n, nr, nt):
        return None if nt is None else nt * UL_SLOTS * _C + 16


FRAME_CLASSES: dict[Kind, type[Frame]] = {c.KIND: c for c in (
    UplinkTx, BsRx, BsRadarTx, DlTx, UavRx, Echo, ChannelState, Pose, Sensing, Diag, Control, Log,
    UplinkBatch, UavRxBatch, PoseBatch, BsRxBatch, DlTxBatch, BsRadarTxBatch)}
assert set(FRAME_CLASSES) == set(Kind), "every Kind needs its frame class"

BATCH_KINDS = frozenset(k for k, c in FRAME_CLASSES.items() if c.BATCH)   # a whole period in one frame


# ------------------------------------------------------------------------------------------------
# encode
# ------------------------------------------------------------------------------------------------

def _put_array(dst, arr, dtype: SampleType) -> None:
    npdt = "<c8" if dtype == SampleType.C64 else "<c16"
    a = np.ascontiguousarray(arr, dtype=npdt)
    dst.dtype = int(dtype)
    dst.shape.extend(a.shape)
    dst.data = a.tobytes()


def _opt(arr, dtype) -> np.ndarray:
    return np.zeros(0, dtype) if arr is None else np.ascontiguousarray(arr, dtype=dtype).ravel()


def to_message(frame: Frame, *, dtype=np.complex64, version: int = PROTOCOL_VERSION):
    """The protobuf message of ``frame`` (no validation, no trailer). ``dtype`` is the wire sample
    type: ``np.complex64`` (default) or ``np.complex128`` (exact, for bit-identical lockstep runs)."""
    st = SampleType.C128 if np.dtype(dtype) == np.complex128 else SampleType.C64
    if np.dtype(dtype) not in (np.complex64, np.complex128):
        raise ValueError(f"dtype must be complex64 or complex128, got {dtype}")
    kind = frame.KIND
    m = message_class(kind)()
    h = m.header
    h.magic = MAGIC
    h.version = version
    h.kind = int(kind)
    h.run = frame.run
    h.period = int(frame.period)
    h.slot = int(frame.slot)
    h.sender = frame.sender
    h.t_send_ns = int(frame.t_send_ns)
    h.seq = int(frame.seq)
    frame._fill(m, st)
    return m


def seal(message) -> bytes:
    """Serialize a frame message and append the CRC trailer: the bytes that go on the wire."""
    body = message.SerializeToString()
    return body + _TRAILER_TAG + struct.pack("<I", zlib.crc32(body))


def encode(frame: Frame, *, dtype=np.complex64, validate: bool = True) -> bytes:
    """Wire bytes of ``frame``. With ``validate`` (default) the result is checked as ``decode``
    would and a bad frame raises ``FrameError`` at the sender instead of being dropped downstream."""
    m = to_message(frame, dtype=dtype)
    if validate:
        _check(frame.KIND, m, None, None)
    return seal(m)


# ------------------------------------------------------------------------------------------------
# decode
# ------------------------------------------------------------------------------------------------

def _varint(data: bytes, pos: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if pos >= len(data):
            raise FrameError("truncated", "inside a length prefix")
        b = data[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 35:
            raise FrameError("parse", "bad varint")


def peek_header(data: bytes):
    """Parse and check only the envelope: magic and version. Returns the Header message.
    Raises FrameError('parse' | 'truncated' | 'version')."""
    if not data:
        raise FrameError("truncated", "empty")
    if data[0] != 0x0A:
        raise FrameError("parse", "does not start with a header")
    hlen, pos = _varint(data, 1)
    want = b"\x0d" + _MAGIC_LE  # field 1 of the header: fixed32 magic
    if not want.startswith(data[pos:pos + 5]) or hlen < 5 or hlen > _MAX_HEADER:
        raise FrameError("parse", "bad magic")
    if pos + hlen > len(data):
        raise FrameError("truncated", f"header needs {pos + hlen} bytes, got {len(data)}")
    try:
        h = HeaderMsg.FromString(data[pos:pos + hlen])
    except DecodeError as exc:
        raise FrameError("parse", f"header: {exc}") from None
    if h.magic != MAGIC:
        raise FrameError("parse", "bad magic")
    if h.version not in SUPPORTED_VERSIONS:
        raise FrameError("version", f"version {h.version}, supported {sorted(SUPPORTED_VERSIONS)}")
    return h


_ENVELOPE = _MAX_HEADER + 256   # header, shapes, tags, scalars, CRC trailer: generous


def max_bytes(kind: Kind, dims: Dims | None) -> int | None:
    """The largest encoding of ``kind`` a run of ``dims`` can produce (complex128 samples, every
    optional field set), or None when it does not depend on the dims or they are unknown."""
    if dims is None:
        return None
    b = FRAME_CLASSES[Kind(kind)]._payload_bytes(*dims)
    return None if b is None else b + _ENVELOPE


def decode(kind_or_key, data, *, dims: Dims | None = None, prefix: str | None = None) -> Frame:
    """Validate ``data`` completely and return its frame object, or raise ``FrameError(reason)``.

    ``kind_or_key``: a ``Kind`` (or its int / name) or a received Zenoh key (``isac/<run>/...``),
    which also checks the frame against the key (run, uav, sender). ``dims``: the run's (N, Nr, Nt)
    to check shapes against. ``prefix``: the key prefix (default ``keys.DEFAULT_PREFIX``)."""
    keyinfo = None
    if isinstance(kind_or_key, str) and "/" in kind_or_key:
        try:
            keyinfo = keys.parse_key(kind_or_key, prefix=prefix or keys.DEFAULT_PREFIX)
        except ValueError as exc:
            raise FrameError("key", str(exc)) from None
        if keyinfo.kind is None:
            raise FrameError("key", f"{kind_or_key} carries no frames")
        kind = keyinfo.kind
    else:
        try:
            kind = Kind[kind_or_key] if isinstance(kind_or_key, str) else Kind(kind_or_key)
        except (KeyError, ValueError):
            raise FrameError("kind", f"unknown kind {kind_or_key!r}") from None
    if not isinstance(data, bytes):
        try:
            data = bytes(data)
        except TypeError:
            raise FrameError("parse", f"not bytes: {type(data).__name__}", kind) from None
    try:
        h = peek_header(data)
        if h.kind != kind:
            got = Kind(h.kind).name if h.kind in Kind._value2member_map_ else str(h.kind)
            raise FrameError("kind", f"frame is {got}, expected {kind.name}")
        limit = max_bytes(kind, dims)
        if limit is not None and len(data) > limit:   # before the CRC and the parse: a 200 MB frame costs nothing
            raise FrameError("size", f"{len(data)} bytes > {limit} for {kind.name} at the run's dims {tuple(dims or ())}")
        if len(data) < _TRAILER_LEN or data[-_TRAILER_LEN:-4] != _TRAILER_TAG:
            raise FrameError("truncated", "no CRC trailer")
        body = data[:-_TRAILER_LEN]
        if zlib.crc32(body) != struct.unpack("<I", data[-4:])[0]:
            raise FrameError("parse", "CRC mismatch")
        try:
            m = message_class(kind).FromString(body)
        except DecodeError as exc:
            raise FrameError("parse", str(exc)) from None
        return _check(kind, m, dims, keyinfo)
    except FrameError as exc:
        exc.kind = kind
        raise


# ------------------------------------------------------------------------------------------------
# validation (shared by encode and decode) and conversion to frame objects
# ------------------------------------------------------------------------------------------------

def _finite(name: str, *values) -> None:
    for v in values:
        if not math.isfinite(v):
            raise FrameError("nan", f"{name} = {v}")


def _array(name: str, a, ndim: int, expect: tuple) -> np.ndarray:
    """ComplexArray -> numpy (writable copy), checking dtype, shape (vs expect: ints or None) and values."""
    if a.dtype not in (SampleType.C64, SampleType.C128):
        raise FrameError("range", f"{name}: unknown sample type {a.dtype}")
    shape = tuple(a.shape)
    if len(shape) != ndim:
        raise FrameError("size", f"{name}: shape {list(shape)}, expected {ndim} dimension(s)")
    for d, e in zip(shape, expect):
        if d < 1 or (e is not None and d != e):
            raise FrameError("size", f"{name}: shape {list(shape)}, expected {list(expect)}")
    npdt = np.dtype("<c8") if a.dtype == SampleType.C64 else np.dtype("<c16")
    count = math.prod(shape)
    if len(a.data) != count * npdt.itemsize:
        raise FrameError("size", f"{name}: {len(a.data)} bytes for shape {list(shape)} of {npdt}")
    if count == 1:  # the per-UAV kinds: skip numpy's per-call overhead
        re_, im_ = struct.unpack("<ff" if a.dtype == SampleType.C64 else "<dd", a.data)
        if not (math.isfinite(re_) and math.isfinite(im_)):
            raise FrameError("nan", f"{name} has non-finite samples")
        return np.array([complex(re_, im_)], dtype=npdt.newbyteorder("=")).reshape(shape)
    arr = np.frombuffer(a.data, dtype=npdt).reshape(shape)
    arr = arr.copy() if _LITTLE else arr.astype(npdt.newbyteorder("="))
    if not np.isfinite(arr).all():
        raise FrameError("nan", f"{name} has non-finite samples")
    return arr


def _floats(name: str, values, sizes: tuple, dtype=np.float64, limit: int | None = None) -> np.ndarray:
    arr = np.array(values, dtype=dtype)
    if (sizes and len(arr) not in sizes) or (limit is not None and len(arr) > limit):
        raise FrameError("size", f"{name}: {len(arr)} entries, expected {sizes or f'<= {limit}'}")
    if not np.isfinite(arr).all():
        raise FrameError("nan", f"{name} has non-finite entries")
    return arr


def _text(name: str, s: str) -> str:
    if len(s) > MAX_TEXT:
        raise FrameError("size", f"{name}: {len(s)} characters > {MAX_TEXT}")
    return s


def _no_constant(c):
    raise ValueError(f"{c} is not allowed")


def _json(name: str, s: str):
    if not s:
        return None
    _text(name, s)
    try:
        value = json.loads(s, parse_constant=_no_constant)
    except ValueError as exc:
        raise FrameError("parse", f"{name}: {exc}") from None
    if not isinstance(value, dict):
        raise FrameError("parse", f"{name}: not a JSON object")
    return value


def _check(kind: Kind, m, dims: Dims | None, keyinfo) -> Frame:
    h = m.header
    if h.magic != MAGIC:
        raise FrameError("parse", "bad magic")
    if h.version not in SUPPORTED_VERSIONS:
        raise FrameError("version", f"version {h.version}")
    if h.kind != kind:
        raise FrameError("kind", f"header kind {h.kind}, expected {kind.name}")
    for what, ident in (("run", h.run), ("sender", h.sender)):
        if ident not in _GOOD_IDS:
            if not ID_RE.match(ident):
                raise FrameError("range", f"{what} id {ident!r} (1..64 of A-Z a-z 0-9 _ . -)")
            if len(_GOOD_IDS) < 100_000:
                _GOOD_IDS.add(ident)
    if h.period > MAX_PERIOD:
        raise FrameError("range", f"period {h.period} > {MAX_PERIOD}")
    cls = FRAME_CLASSES[kind]
    if h.slot >= cls.SLOTS:
        raise FrameError("range", f"slot {h.slot} not in [0, {cls.SLOTS}) for {kind.name}")
    if h.t_send_ns < 0:
        raise FrameError("range", f"t_send_ns {h.t_send_ns} < 0")
    if keyinfo is not None:
        if keyinfo.run != h.run:
            raise FrameError("key", f"frame run {h.run!r} on key of run {keyinfo.run!r}")
        if keyinfo.process is not None and keyinfo.process != h.sender:
            raise FrameError("key", f"frame sender {h.sender!r} on key of {keyinfo.process!r}")
    return cls._read(m, (h.run, h.period, h.slot, h.sender, h.t_send_ns), h.seq, dims or Dims(), keyinfo)


def _index_list(name: str, values, limit: int, hi: int | None) -> np.ndarray:
    """A repeated uint32 of indices: 1..limit entries, strictly increasing, each < hi (if given)."""
    n = len(values)
    if n < 1 or n > limit:
        raise FrameError("size", f"{name}: {n} entries, expected 1..{limit}")
    arr = np.array(values, dtype=np.int64)
    if n > 1 and not bool(np.all(arr[1:] > arr[:-1])):
        raise FrameError("range", f"{name} not strictly increasing")
    top = int(arr[-1])
    if top >= limit if hi is None else top >= hi:
        raise FrameError("range", f"{name}: {top} out of range")
    return arr
